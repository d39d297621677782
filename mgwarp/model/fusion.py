"""Fusion of the current morphology M0 and the morphology change dM into one feature.

Every fusion owns its encoder(s), built by ``make_encoder(in_channels)`` (a :class:`FlatEncoder` for the mlp
backbone, a :class:`PointEncoder` otherwise), and maps normalised M0, dM of shape (B, N, 3) to features of
shape (B, C) or (B, N, C), C = ``config.width``. All fusions act on the last axis, so they serve both layouts.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

if TYPE_CHECKING:
    from mgwarp.model.config import ModelConfig

EncoderFactory = Callable[[int], nn.Module]


class AdditiveFusion(nn.Module):
    """The paper's choice: z = e0(M0) + ed(dM).

    The two encoders' last Linear layers and the sum are one product (``fused = True``, an attribute; the same
    parameters and values): z = [h0, hd] @ [W0, Wd]^T + (b0 + bd) for their hidden features h0, hd, one (B, N, C)
    output instead of two and their sum (for the per-point encoders, the largest tensors of a step but the
    backbone's), one pass over z's gradient for the weights' and inputs' gradients instead of two.
    ``fused = False`` runs the encoders and adds their outputs.
    """

    #: Form z as one product of the encoders' concatenated hidden features (True) or add their outputs (False).
    fused: bool = True

    def __init__(self, make_encoder: EncoderFactory, config: ModelConfig) -> None:
        super().__init__()
        self.enc_m0, self.enc_dm = make_encoder(3), make_encoder(3)

    def forward(self, m0: torch.Tensor, dm: torch.Tensor) -> torch.Tensor:
        if not self.fused:
            return self.enc_m0(m0) + self.enc_dm(dm)
        (h0, out0), (hd, outd) = self.enc_m0.hidden(m0), self.enc_dm.hidden(dm)
        weight = torch.cat((out0.weight, outd.weight), dim=1)
        return F.linear(torch.cat((h0, hd), dim=-1), weight, out0.bias + outd.bias)


class ConcatFusion(nn.Module):
    """z = Linear(2C, C)([e0(M0), ed(dM)])."""

    def __init__(self, make_encoder: EncoderFactory, config: ModelConfig) -> None:
        super().__init__()
        self.enc_m0, self.enc_dm = make_encoder(3), make_encoder(3)
        self.proj = nn.Linear(2 * config.width, config.width)

    def forward(self, m0: torch.Tensor, dm: torch.Tensor) -> torch.Tensor:
        return self.proj(torch.cat([self.enc_m0(m0), self.enc_dm(dm)], dim=-1))


class InputConcatFusion(nn.Module):
    """Early fusion: one encoder on the per-point concatenation, z = e([M0, dM]) with 6 input channels."""

    def __init__(self, make_encoder: EncoderFactory, config: ModelConfig) -> None:
        super().__init__()
        self.enc = make_encoder(6)

    def forward(self, m0: torch.Tensor, dm: torch.Tensor) -> torch.Tensor:
        return self.enc(torch.cat([m0, dm], dim=-1))


class CrossFusion(nn.Module):
    """Bilinear cross-interaction of low-rank projections, on top of the additive path.

    a = P0 e0 and b = Pd ed (rank r each); z = e0 + ed + Linear(r*r, C)(vec(a b^T)).
    """

    def __init__(self, make_encoder: EncoderFactory, config: ModelConfig) -> None:
        super().__init__()
        r = config.cross_rank
        self.enc_m0, self.enc_dm = make_encoder(3), make_encoder(3)
        self.proj_m0, self.proj_dm = nn.Linear(config.width, r), nn.Linear(config.width, r)
        self.out = nn.Linear(r * r, config.width)

    def forward(self, m0: torch.Tensor, dm: torch.Tensor) -> torch.Tensor:
        e0, ed = self.enc_m0(m0), self.enc_dm(dm)
        outer = self.proj_m0(e0).unsqueeze(-1) * self.proj_dm(ed).unsqueeze(-2)  # (..., r, r)
        return e0 + ed + self.out(outer.flatten(-2))


class FiLMFusion(nn.Module):
    """Parallel branches; the dM branch modulates the M0 branch: (g, b) = Linear(C, 2C)(ed), z = e0 (1 + g) + b."""

    def __init__(self, make_encoder: EncoderFactory, config: ModelConfig) -> None:
        super().__init__()
        self.enc_m0, self.enc_dm = make_encoder(3), make_encoder(3)
        self.film = nn.Linear(config.width, 2 * config.width)

    def forward(self, m0: torch.Tensor, dm: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.film(self.enc_dm(dm)).chunk(2, dim=-1)
        return self.enc_m0(m0) * (1 + gamma) + beta


class AdaptiveNormFusion(nn.Module):
    """Adaptive LayerNorm: (g, b) = Linear(C, 2C)(ed), z = LayerNorm(e0) (1 + g) + b (norm without affine)."""

    def __init__(self, make_encoder: EncoderFactory, config: ModelConfig) -> None:
        super().__init__()
        self.enc_m0, self.enc_dm = make_encoder(3), make_encoder(3)
        self.norm = nn.LayerNorm(config.width, elementwise_affine=False)
        self.modulation = nn.Linear(config.width, 2 * config.width)

    def forward(self, m0: torch.Tensor, dm: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.modulation(self.enc_dm(dm)).chunk(2, dim=-1)
        return self.norm(self.enc_m0(m0)) * (1 + gamma) + beta
