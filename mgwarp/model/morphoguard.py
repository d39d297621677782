"""The MorphoGuard network: (M0, dM) -> dq, with noise injection and a noise-estimation head for training."""

from __future__ import annotations

from functools import partial

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mgwarp.model.config import ModelConfig
from mgwarp.model.encoders import FlatEncoder, PointEncoder
from mgwarp.model.loss import morphoguard_loss
from mgwarp.model.normalization import Normalizer
from mgwarp.model.registry import BACKBONES, FUSIONS


class MorphoGuard(nn.Module):
    """Predicts the joint motion dq that moves the robot from morphology M0 to Mg = M0 + dM.

    Structure::

        M0, dM (B, N, 3) [m] --normalizer--> fusion (encoders e0, ed + fusion) --LayerNorm--> z
        z (+ eps ~ N(0, sigma^2) in training) --backbone--> g, t
        g --head (Linear)--> dq (normalised) --normalizer--> dq [rad]
        t --noise head (Linear)--> per token --backbone.expand--> eps_hat   (training only)

    z is (B, C) for the mlp backbone and (B, N, C) for the set/sequence backbones, C = ``config.width``. z is
    layer-normalised (no affine) so that sigma is relative to the feature RMS and cannot be drowned by growing
    the encoder output.

    Args:
        config: Architecture and loss settings.
        reference_points: (N, 3) material-point positions used to build the k-NN graph; required by the
            ``gnn`` backbone, ignored otherwise.
    """

    def __init__(self, config: ModelConfig, reference_points: torch.Tensor | np.ndarray | None = None) -> None:
        super().__init__()
        self.config = config
        backbone_cls = BACKBONES[config.backbone]
        if backbone_cls.per_point:
            make_encoder = partial(PointEncoder, dim=config.width, hidden=config.encoder_hidden)
        else:
            make_encoder = partial(FlatEncoder, config.n_points, dim=config.width, hidden=config.encoder_hidden)
        self.normalizer = Normalizer(config.n_dof)
        self.fusion = FUSIONS[config.fusion](make_encoder, config)
        self.backbone = backbone_cls(config, reference_points)
        self.head = nn.Linear(self.backbone.out_dim, config.n_dof)
        self.noise_head = nn.Linear(self.backbone.token_dim, config.width)

    def features(self, m0_n: torch.Tensor, dm_n: torch.Tensor) -> torch.Tensor:
        """Fused, layer-normalised morphology features z: (B, N, 3) x 2 normalised -> (B, C) or (B, N, C)."""
        z = self.fusion(m0_n, dm_n)
        return F.layer_norm(z, z.shape[-1:])

    def predict_normalized(self, m0_n: torch.Tensor, dm_n: torch.Tensor) -> torch.Tensor:
        """Noise-free prediction in normalised units, without input checks: (B, N, 3) x 2 -> (B, n_dof)."""
        g, _ = self.backbone(self.features(m0_n, dm_n))
        return self.head(g)

    def forward(self, m0: torch.Tensor, dm: torch.Tensor) -> torch.Tensor:
        """Predicts dq (never injects noise; dropout follows the train/eval mode).

        Args:
            m0: Current morphology, (B, N, 3) [m].
            dm: Morphology change Mg - M0, (B, N, 3) [m].

        Returns:
            Joint motion dq, (B, n_dof) [rad].

        Raises:
            ValueError: Wrong shapes or non-finite values.
        """
        m0, dm = self._inputs(m0, dm)
        norm = self.normalizer
        return norm.denormalize_dq(self.predict_normalized(norm.normalize_m0(m0), norm.normalize_dm(dm)))

    def loss(
        self,
        m0: torch.Tensor,
        dm: torch.Tensor,
        dq: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        """Training objective L_total = lambda_m L_m + lambda_g L_g.

        In training mode with ``noise_std > 0``, eps ~ N(0, noise_std^2) is added to z and the noise head
        predicts it from the backbone's token features: L_g = MSE(eps_hat, eps). Otherwise (eval mode, or
        ``noise_std == 0``) nothing is injected, L_g is reported as 0 and the noise head is not evaluated, so the
        total is lambda_m L_m. L_m = MSE on normalised dq.

        Args:
            m0: Current morphology, (B, N, 3) [m].
            dm: Morphology change, (B, N, 3) [m].
            dq: True joint motion, (B, n_dof) [rad].
            generator: Optional RNG for the noise (must live on the model's device).

        Returns:
            ``{"loss", "loss_m", "loss_g"}`` scalar tensors.

        Raises:
            ValueError: Wrong shapes or non-finite values.
        """
        m0, dm = self._inputs(m0, dm)
        dq = self._check("dq", dq, (m0.shape[0], self.config.n_dof))
        norm, sigma = self.normalizer, self.config.noise_std
        z = self.features(norm.normalize_m0(m0), norm.normalize_dm(dm))
        noise = None
        if self.training and sigma > 0:
            noise = sigma * torch.randn(z.shape, generator=generator, device=z.device, dtype=z.dtype)
            z = z + noise
        g, t = self.backbone(z)
        loss_g = None if noise is None else self.noise_loss(t, noise)
        cfg = self.config
        return morphoguard_loss(self.head(g), norm.normalize_dq(dq), loss_g, cfg.lambda_m, cfg.lambda_g)

    def noise_loss(self, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """L_g = MSE(eps_hat, eps), eps_hat = ``backbone.expand(noise_head(t))``: the noise head runs on the T tokens
        (see :mod:`~mgwarp.model.backbones`), and a backbone with an ``expand_mse(y, target)`` method (the
        Transformer's) forms the mean squared error of its expansion without making the expanded (B, N, C) tensor.

        Args:
            t: The backbone's token features, (B, token_dim) or (B, T, token_dim).
            noise: The noise eps injected on z, (B, C) or (B, N, C).
        """
        y = self.noise_head(t)
        expand_mse = getattr(self.backbone, "expand_mse", None)
        return F.mse_loss(self.backbone.expand(y), noise) if expand_mse is None else expand_mse(y, noise)

    def _inputs(self, m0: torch.Tensor, dm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        batch = m0.shape[0] if isinstance(m0, torch.Tensor) and m0.ndim == 3 else -1
        shape = (batch, self.config.n_points, 3)
        return self._check("m0", m0, shape), self._check("dm", dm, shape)

    def _check(self, name: str, x: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.shape != shape or shape[0] < 1:
            expected = "(B" + "".join(f", {s}" for s in shape[1:]) + ")"
            raise ValueError(
                f"{name} must have shape {expected} with B >= 1 (n_points={self.config.n_points}, "
                f"n_dof={self.config.n_dof}), got {tuple(x.shape)}"
            )
        _check_finite(name, x)
        return x.to(self.normalizer.dq_mean.dtype)


def build_model(config: ModelConfig, reference_points: torch.Tensor | np.ndarray | None = None) -> MorphoGuard:
    """Builds a :class:`MorphoGuard` (identity normaliser; set it with ``model.normalizer.fit(...)``).

    Args:
        config: Architecture and loss settings, e.g. from :func:`~mgwarp.model.presets.get_preset`.
        reference_points: (N, 3) material points for the ``gnn`` backbone's k-NN graph.
    """
    return MorphoGuard(config, reference_points)


@torch.compiler.disable
def _check_finite(name: str, x: torch.Tensor) -> None:
    """Raises on NaN or Inf in x, except during a CUDA-graph capture (a value check would synchronise). Never
    traced by ``torch.compile``: whether a capture is under way is asked at every call, so that a compiled loss
    runs the same code when its step is captured as in the eager steps before."""
    capturing = x.is_cuda and torch.cuda.is_current_stream_capturing()
    if not capturing and not torch.isfinite(x).all():
        raise ValueError(f"{name} contains non-finite values (NaN or Inf)")
