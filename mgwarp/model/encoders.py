"""Morphology encoders: normalised point sets (B, N, c) -> global or per-point features."""

from __future__ import annotations

import torch
from torch import nn


def _hidden(net: nn.Module, x: torch.Tensor) -> tuple[torch.Tensor, nn.Linear]:
    """``net`` (a :func:`_mlp`) split before its last Linear layer: (that layer's input for x, the layer)."""
    if isinstance(net, nn.Linear):
        return x, net
    return net[:-1](x), net[-1]


def _mlp(in_dim: int, dim: int, hidden: int) -> nn.Module:
    if hidden == 0:
        return nn.Linear(in_dim, dim)
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, dim))


class FlatEncoder(nn.Module):
    """Flattens the point set and maps it to one feature vector (used by the ``mlp`` backbone).

    Structure: flatten (B, N*c) -> Linear(N*c, hidden) -> GELU -> Linear(hidden, dim), or a single
    Linear(N*c, dim) when ``hidden == 0``. A narrow ``hidden`` is cheap and loses little: a morphology is a
    function of the n_dof joint angles, so it lies on a low-dimensional manifold.

    Args:
        n_points: N.
        in_channels: c (3 for M0 or dM, 6 for the ``input_concat`` fusion).
        dim: Output width.
        hidden: Hidden width (0: none).
    """

    def __init__(self, n_points: int, in_channels: int, dim: int, hidden: int) -> None:
        super().__init__()
        self.net = _mlp(n_points * in_channels, dim, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, c) -> (B, dim)."""
        return self.net(x.flatten(1))

    def hidden(self, x: torch.Tensor) -> tuple[torch.Tensor, nn.Linear]:
        """The input of the last Linear layer and that layer: ``forward(x) == last(h)``."""
        return _hidden(self.net, x.flatten(1))


class PointEncoder(nn.Module):
    """Shared per-point MLP (used by the set/sequence backbones).

    Structure: Linear(c, hidden) -> GELU -> Linear(hidden, dim) on every point, or Linear(c, dim) when
    ``hidden == 0``.

    Args:
        in_channels: c.
        dim: Output width.
        hidden: Hidden width (0: none).
    """

    def __init__(self, in_channels: int, dim: int, hidden: int) -> None:
        super().__init__()
        self.net = _mlp(in_channels, dim, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, c) -> (B, N, dim)."""
        return self.net(x)

    def hidden(self, x: torch.Tensor) -> tuple[torch.Tensor, nn.Linear]:
        """The input of the last Linear layer and that layer: ``forward(x) == last(h)``."""
        return _hidden(self.net, x)
