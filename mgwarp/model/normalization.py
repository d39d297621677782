"""Per-channel standardisation of morphologies and joint motions, stored as module buffers."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

ArrayLike = np.ndarray | torch.Tensor

#: Standard deviations below this are treated as constant channels and replaced by 1.
MIN_STD = 1e-6
#: ``fit`` raises a moving joint's dq std to at least this [rad or m]: a joint that barely moves in the fitting
#: batches (the Panda's finger in traversal pairs: std 1.8e-5 m) would otherwise weigh its rare moves ~1e4x in the
#: loss and swamp every other joint (its normalised val error was 180 against 0.02-0.6 for the arm joints).
MIN_DQ_STD = 1e-3
#: Samples per chunk when computing statistics.
FIT_CHUNK = 4096


def _channel_stats(x: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Mean and (population) std over all axes but the last, in float64."""
    count, total, squares = 0, 0.0, 0.0
    for start in range(0, x.shape[0], FIT_CHUNK):
        chunk = x[start : start + FIT_CHUNK]
        chunk = chunk.detach().cpu().numpy() if isinstance(chunk, torch.Tensor) else np.asarray(chunk)
        chunk = chunk.reshape(-1, x.shape[-1]).astype(np.float64)
        count, total, squares = count + len(chunk), total + chunk.sum(0), squares + (chunk**2).sum(0)
    mean = total / count
    return mean, np.sqrt(np.maximum(squares / count - mean**2, 0.0))


class Normalizer(nn.Module):
    """Mean/std of M0 (per xyz), dM (per xyz) and dq (per DoF); identity until stats are set.

    The six statistics are buffers, so they travel with the model's ``state_dict``. Channels whose std is below
    :data:`MIN_STD` (e.g. a joint that never moves) get std 1, i.e. they are only centred; ``fit`` gives a joint
    that moves at least :data:`MIN_DQ_STD`.

    Args:
        n_dof: Number of joints.
    """

    def __init__(self, n_dof: int) -> None:
        super().__init__()
        for name, size in (("m0", 3), ("dm", 3), ("dq", n_dof)):
            self.register_buffer(f"{name}_mean", torch.zeros(size))
            self.register_buffer(f"{name}_std", torch.ones(size))

    @classmethod
    def from_stats(
        cls,
        m0_mean: ArrayLike,
        m0_std: ArrayLike,
        dm_mean: ArrayLike,
        dm_std: ArrayLike,
        dq_mean: ArrayLike,
        dq_std: ArrayLike,
    ) -> Normalizer:
        """Builds a normalizer from precomputed statistics: shapes (3,), (3,), (3,), (3,), (n_dof,), (n_dof,)."""
        return cls(len(dq_mean)).set_stats(m0_mean, m0_std, dm_mean, dm_std, dq_mean, dq_std)

    @torch.no_grad()
    def set_stats(
        self,
        m0_mean: ArrayLike,
        m0_std: ArrayLike,
        dm_mean: ArrayLike,
        dm_std: ArrayLike,
        dq_mean: ArrayLike,
        dq_std: ArrayLike,
    ) -> Normalizer:
        """Overwrites the buffers in place (shapes as in :meth:`from_stats`) and returns ``self``.

        Raises:
            ValueError: A statistic has the wrong shape, is non-finite, or a std is negative.
        """
        stats = dict(m0_mean=m0_mean, m0_std=m0_std, dm_mean=dm_mean, dm_std=dm_std, dq_mean=dq_mean, dq_std=dq_std)
        for name, value in stats.items():
            buf = getattr(self, name)
            value = torch.as_tensor(value).detach().to(device=buf.device, dtype=torch.float64)
            if value.shape != buf.shape:
                raise ValueError(f"{name} must have shape {tuple(buf.shape)}, got {tuple(value.shape)}")
            if not torch.isfinite(value).all():
                raise ValueError(f"{name} contains non-finite values")
            if name.endswith("_std"):
                if (value < 0).any():
                    raise ValueError(f"{name} must be >= 0")
                value = torch.where(value < MIN_STD, torch.ones_like(value), value)
            buf.copy_(value)
        return self

    def fit(self, m0: ArrayLike, dm: ArrayLike, dq: ArrayLike) -> Normalizer:
        """Sets the statistics from a data set and returns ``self``.

        The arrays are read in chunks of samples with float64 accumulation, so memory-mapped arrays work.

        Args:
            m0: Current morphologies, (S, N, 3) [m].
            dm: Morphology changes Mg - M0, (S, N, 3) [m].
            dq: Joint motions, (S, n_dof) [rad].
        """
        stats = {}
        for name, value, ndim, channels in (("m0", m0, 3, 3), ("dm", dm, 3, 3), ("dq", dq, 2, len(self.dq_mean))):
            if value.ndim != ndim or value.shape[-1] != channels or value.shape[0] == 0:
                raise ValueError(
                    f"{name} must have {ndim} dims, >= 1 sample and {channels} channels last, got {tuple(value.shape)}"
                )
            stats[f"{name}_mean"], stats[f"{name}_std"] = _channel_stats(value)
        std = stats["dq_std"]
        stats["dq_std"] = np.where(std < MIN_STD, std, np.maximum(std, MIN_DQ_STD))  # constant joints: set_stats
        return self.set_stats(**stats)

    def normalize_m0(self, m0: torch.Tensor) -> torch.Tensor:
        """(..., 3) [m] -> (..., 3) standardised."""
        return (m0 - self.m0_mean) / self.m0_std

    def normalize_dm(self, dm: torch.Tensor) -> torch.Tensor:
        """(..., 3) [m] -> (..., 3) standardised."""
        return (dm - self.dm_mean) / self.dm_std

    def normalize_dq(self, dq: torch.Tensor) -> torch.Tensor:
        """(..., n_dof) [rad] -> (..., n_dof) standardised."""
        return (dq - self.dq_mean) / self.dq_std

    def denormalize_dq(self, dq_n: torch.Tensor) -> torch.Tensor:
        """(..., n_dof) standardised -> (..., n_dof) [rad]."""
        return dq_n * self.dq_std + self.dq_mean
