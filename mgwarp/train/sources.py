"""Training sources: PairBatch-like batches as tensors on the device, passes over a source, and the sources of a
dataset folder or of on-the-fly generation (:func:`open_sources`, what ``mgwarp train`` and ``mgwarp eval`` read).

A source is any iterable of batches with the fields of :class:`mgwarp.data.stream.PairBatch` -- ``q0`` (B, n_dof)
[rad], ``dq`` (B, n_dof) [rad], ``m0`` (B, N, 3) [m], ``dm`` (B, N, 3) [m], float32 torch tensors. A finite source
(one with ``len()``) is read afresh every epoch, after ``set_epoch(epoch)`` when it has one.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import Any

import torch

from mgwarp.robot import Robot
from mgwarp.skin import Skin

from .distributed import per_rank_batch_size


def model_device(model: torch.nn.Module) -> torch.device:
    return model.normalizer.dq_mean.device


def batch_tensors(batch: Any, device: torch.device) -> tuple[torch.Tensor, ...]:
    """(q0, dq, m0, dm) of a PairBatch-like object as float32 tensors on ``device`` (no copy if already there)."""
    out = []
    for name in ("q0", "dq", "m0", "dm"):
        if not hasattr(batch, name):
            raise TypeError(
                f"batch of type {type(batch).__name__} has no field {name!r}; sources must yield PairBatch-like "
                "objects with q0, dq, m0, dm"
            )
        out.append(torch.as_tensor(getattr(batch, name)).to(device=device, dtype=torch.float32, non_blocking=True))
    return tuple(out)


def has_len(source: Any) -> bool:
    try:
        len(source)
    except TypeError:
        return False
    return True


def fresh_iter(source: Iterable, epoch: int) -> Iterator:
    if hasattr(source, "set_epoch"):
        source.set_epoch(epoch)
    return iter(source)


def take_batches(source: Iterable, n: int, what: str) -> list:
    """The first ``n`` batches (all, for ``n == 0`` and a finite source) of a fresh pass over ``source``."""
    if n == 0 and not has_len(source):
        raise ValueError(f"the {what} source has no len(): give a number of {what} batches (> 0)")
    batches = []
    for batch in fresh_iter(source, 0):
        batches.append(batch)
        if len(batches) == n:
            break
    if not batches:
        raise ValueError(f"the {what} source yielded no batches")
    return batches


def open_sources(
    data: str,
    batch_size: int,
    device: str,
    seed: int,
    skin_path: str | None,
    split: str | None = None,
    rank: int = 0,
    world_size: int = 1,
) -> tuple[Iterable, Iterable | None, Robot, Skin]:
    """(train source, val source, robot, skin) for a dataset folder or ``on-the-fly`` generation.

    With ``split``, only that split of the dataset is opened (returned as the first source; the second is None).
    With ``world_size > 1``, ``batch_size`` is the global batch: the training source is this rank's share (batches
    of ``batch_size / world_size``), the validation source the same global batches on every rank.
    """
    per_rank = per_rank_batch_size(batch_size, world_size)
    shard = {"rank": rank, "world_size": world_size} if world_size > 1 else {}
    if data == "on-the-fly":
        from mgwarp.data.stream import OnTheFlyPairs

        robot = Robot.default()
        skin = Skin.load(skin_path, robot=robot) if skin_path else Skin.sample(robot)
        train_src = OnTheFlyPairs(robot, skin, per_rank, device=device, seed=seed, **shard)
        # validation reads a few batches: a 64-traversal round, one pair per state, on every device (the stream
        # earlier runs were validated on), not the wide rounds of training on CUDA
        val_src = None
        if not split:
            val_src = OnTheFlyPairs(
                robot,
                skin,
                batch_size,
                device=device,
                seed=seed + 1_000_003,
                traversals=64,
                pairs_per_state=1,
                prefetch=False,  # read once: no next round
            )
        return train_src, val_src, robot, skin
    from mgwarp.data.stream import DatasetPairs

    if skin_path:
        raise ValueError("--skin applies to --on-the-fly only (a dataset carries its robot and skin)")
    if split:
        src = DatasetPairs(data, split=split, batch_size=batch_size, device=device, shuffle=False, seed=seed)
        return src, None, src.robot, src.skin
    train_src = DatasetPairs(data, split="train", batch_size=per_rank, device=device, shuffle=True, seed=seed, **shard)
    try:
        val_src = DatasetPairs(data, split="val", batch_size=batch_size, device=device, shuffle=False, seed=seed)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        if rank == 0:
            print(f"mgwarp train: no validation split in {data} ({exc}); training without validation", file=sys.stderr)
        val_src = None
    return train_src, val_src, train_src.robot, train_src.skin
