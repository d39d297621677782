"""Model hyper-parameters as one validated, JSON-serialisable dataclass."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from mgwarp.model.registry import BACKBONES, FUSIONS

_INT_FIELDS = ("n_points", "n_dof", "width", "depth", "heads", "patch_size", "knn", "kernel_size", "cross_rank")
_FLOAT_FIELDS = ("noise_std", "lambda_m", "lambda_g", "dropout")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Architecture and loss hyper-parameters of a :class:`~mgwarp.model.MorphoGuard`.

    The defaults are the paper's default scale, ``medium_25m`` (residual MLP, 10 blocks x 1024, additive fusion).
    How ``width`` and ``depth`` are read depends on the backbone:

    - ``mlp``: ``depth`` residual blocks of ``width``; if ``hidden_dims`` is non-empty, a plain (non-residual) MLP
      with those layer widths instead, and ``depth`` must equal ``len(hidden_dims)``.
    - ``cnn``: ``width`` is the stem channel count (stages use 1, 2, 4, 8 x width); ``depth`` blocks per stage.
    - ``transformer``: ``depth`` layers of model dimension ``width`` with ``heads`` heads over patches of
      ``patch_size`` consecutive material points.
    - ``gnn``: ``depth`` graph-attention layers of dimension ``width`` with ``heads`` heads over a ``knn``-nearest-
      neighbour graph.

    Attributes:
        n_points: Number of material points N.
        n_dof: Number of joints predicted.
        backbone: Key of :data:`~mgwarp.model.registry.BACKBONES`.
        fusion: Key of :data:`~mgwarp.model.registry.FUSIONS`.
        width: Feature width (see above); also the per-point (set backbones) or global (mlp) fused feature size.
        depth: Number of blocks/layers (see above).
        encoder_hidden: Hidden width of each morphology encoder (0: a single linear projection).
        hidden_dims: Layer widths of a plain MLP backbone (mlp only; empty for the residual MLP).
        heads: Attention heads (transformer, gnn).
        patch_size: Material points per transformer token.
        knn: Neighbours per node of the gnn graph, the node itself included.
        kernel_size: Odd 1-D kernel size of the cnn's residual blocks.
        cross_rank: Rank r of the projections in the ``cross`` fusion.
        noise_std: sigma of the Gaussian noise added to the fused morphology features during training, in units of
            the feature RMS (features are layer-normalised before the noise is added); 0 disables it.
        lambda_m: Weight lambda_1 of the motion loss L_m.
        lambda_g: Weight lambda_2 of the noise-estimation loss L_g.
        dropout: Dropout probability inside the backbone.
    """

    n_points: int
    n_dof: int
    backbone: str = "mlp"
    fusion: str = "additive"
    width: int = 1024
    depth: int = 10
    encoder_hidden: int = 512
    hidden_dims: tuple[int, ...] = ()
    heads: int = 4
    patch_size: int = 1
    knn: int = 16
    kernel_size: int = 9
    cross_rank: int = 16
    noise_std: float = 0.1
    lambda_m: float = 1.0
    lambda_g: float = 1.0
    dropout: float = 0.0

    def __post_init__(self) -> None:
        for name in _INT_FIELDS:
            value = getattr(self, name)
            require("ModelConfig", name, value, is_int(value) and value >= 1, "an int >= 1")
        hidden = self.encoder_hidden
        require("ModelConfig", "encoder_hidden", hidden, is_int(hidden) and hidden >= 0, "an int >= 0")
        for name in _FLOAT_FIELDS:
            value = getattr(self, name)
            require("ModelConfig", name, value, is_real(value) and value >= 0.0, "a finite float >= 0")
            object.__setattr__(self, name, float(value))
        require("ModelConfig", "dropout", self.dropout, self.dropout < 1.0, "a float in [0, 1)")
        require("ModelConfig", "backbone", self.backbone, self.backbone in BACKBONES, f"one of {sorted(BACKBONES)}")
        require("ModelConfig", "fusion", self.fusion, self.fusion in FUSIONS, f"one of {sorted(FUSIONS)}")
        require("ModelConfig", "kernel_size", self.kernel_size, self.kernel_size % 2 == 1, "odd")
        if self.backbone == "transformer":
            require(
                "ModelConfig", "width", self.width, self.width % self.heads == 0, f"divisible by heads={self.heads}"
            )
        if self.backbone == "gnn":
            require("ModelConfig", "knn", self.knn, self.knn <= self.n_points, f"<= n_points={self.n_points}")
        dims = self.hidden_dims
        ok = isinstance(dims, (list, tuple)) and all(is_int(d) and d >= 1 for d in dims)
        require("ModelConfig", "hidden_dims", dims, ok, "a sequence of ints >= 1")
        object.__setattr__(self, "hidden_dims", tuple(dims))
        if dims:
            require("ModelConfig", "hidden_dims", dims, self.backbone == "mlp", "empty unless backbone='mlp'")
            require("ModelConfig", "depth", self.depth, self.depth == len(dims), f"len(hidden_dims)={len(dims)}")

    def to_dict(self) -> dict[str, Any]:
        """Returns a JSON-serialisable dict holding every field."""
        out = dataclasses.asdict(self)
        out["hidden_dims"] = list(self.hidden_dims)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Builds a config from a dict written by :meth:`to_dict`.

        Args:
            data: Exactly the keys that :meth:`to_dict` writes.

        Raises:
            ValueError: A key is unknown or missing, or a value is invalid (the message names it).
        """
        if not isinstance(data, dict):
            raise ValueError(f"ModelConfig.from_dict expects a dict, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown, missing = sorted(set(data) - names), sorted(names - set(data))
        if unknown:
            raise ValueError(f"unknown ModelConfig key(s): {unknown}")
        if missing:
            raise ValueError(f"missing ModelConfig key(s): {missing}")
        return cls(**data)


def is_int(value: Any) -> bool:
    """An int that is not a bool."""
    return isinstance(value, int) and not isinstance(value, bool)


def is_real(value: Any) -> bool:
    """A finite int or float that is not a bool."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def require(owner: str, name: str, value: Any, ok: bool, expected: str) -> None:
    """Raise ``ValueError("<owner>.<name> must be <expected>, got <value>")`` unless ``ok``."""
    if not ok:
        raise ValueError(f"{owner}.{name} must be {expected}, got {value!r}")
