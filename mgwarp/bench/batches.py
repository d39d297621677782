"""Batch producers of the training benchmarks (:mod:`mgwarp.bench.train`), and how a pull of one is timed.

A source gives ``(m0, dm, dq)`` batches on a device: fixed random tensors (``synthetic``), Warp FK of random
start/goal pairs (``fk``), ``OnTheFlyPairs`` IK traversals (``onthefly``, as ``mgwarp train --on-the-fly``) or
``DatasetPairs`` of a generated dataset (``dataset``, as ``mgwarp train --data DIR``): :func:`make_source`.
:func:`timed_pulls` times ``work(next_batch())`` so that an on-the-fly round is counted whole, whichever pull pays
for it; :func:`bench_data` is the production time of one batch alone.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from pathlib import Path

import torch
import warp as wp

from mgwarp.bench import util
from mgwarp.data.stream import endless
from mgwarp.model import PAPER_N_DOF, PAPER_N_POINTS

Batch = tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # m0 (B, N, 3) [m], dm (B, N, 3) [m], dq (B, n_dof) [rad]


def make_dataset_pairs(batch: int, device: torch.device, spacing: float, pairs: int, seed: int = 0):
    """``DatasetPairs`` (train split, shuffled) of a dataset of ``pairs`` pairs generated on ``device`` into a
    temporary folder, as ``mgwarp train --data DIR`` reads it (the folder goes when the process ends)."""
    import atexit
    import shutil
    import tempfile

    from mgwarp import Robot, Skin
    from mgwarp.data.store import generate_dataset
    from mgwarp.data.stream import DatasetPairs

    robot = Robot.default()
    skin = Skin.sample(robot, spacing=spacing)
    folder = Path(tempfile.mkdtemp(prefix="bench_train_data_"))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    generate_dataset(folder / "ds", pairs, robot, skin, seed=seed, device=str(device), progress=False)
    return DatasetPairs(folder / "ds", "train", batch_size=batch, device=str(device), seed=seed)


def make_source(
    kind: str,
    batch: int,
    device: torch.device,
    spacing: float,
    seed: int = 0,
    traversals: int | None = None,
    dataset_pairs: int = 200_000,
):
    """A batch producer and its sizes.

    Args:
        kind: ``synthetic`` (fixed random tensors), ``fk`` (Warp FK of random pairs), ``onthefly``
            (``OnTheFlyPairs``) or ``dataset`` (``DatasetPairs`` of a generated dataset, see
            :func:`make_dataset_pairs`).
        traversals: ``onthefly`` only: traversals per round (default: ``OnTheFlyPairs``'s, as ``mgwarp train``).
        dataset_pairs: ``dataset`` only: pairs of the generated dataset.

    Returns:
        ``(next_batch, n_points, n_dof)``; ``next_batch()`` returns (m0, dm, dq) on ``device``. For ``onthefly``,
        ``next_batch.new_round()`` makes the next pull run a new round of traversals, and
        ``next_batch.batches_per_round()`` is how many batches the last round feeds (see :func:`timed_pulls`).
        For ``onthefly`` and ``dataset``, ``next_batch.pairs`` is the source (its in-graph batches:
        :func:`mgwarp.bench.train.bench_in_graph`).
    """
    if kind == "synthetic":
        g = torch.Generator().manual_seed(seed)
        m0 = torch.rand(batch, PAPER_N_POINTS, 3, generator=g).to(device)
        dm = 0.02 * torch.randn(batch, PAPER_N_POINTS, 3, generator=g).to(device)
        dq = 0.1 * torch.randn(batch, PAPER_N_DOF, generator=g).to(device)
        return (lambda: (m0, dm, dq)), PAPER_N_POINTS, PAPER_N_DOF

    from mgwarp import Robot, Skin

    robot = Robot.default()
    skin = Skin.sample(robot, spacing=spacing)
    if kind == "onthefly":
        from mgwarp.data.stream import OnTheFlyPairs

        pairs = OnTheFlyPairs(
            robot,
            skin,
            batch,
            device=str(device),
            seed=seed,
            **({} if traversals is None else {"traversals": traversals}),
        )
        stream = iter(pairs)

        def next_batch() -> Batch:
            b = next(stream)
            return b.m0, b.dm, b.dq

        def new_round() -> None:
            nonlocal stream
            stream = iter(pairs)  # a fresh iterator starts with a new round (ids continue)

        next_batch.new_round = new_round
        next_batch.batches_per_round = lambda: len(pairs.last_pairs) // batch
        next_batch.rounds_served = lambda: pairs.rounds_served
        next_batch.pairs = pairs
        return next_batch, skin.n_points, robot.dof_count
    if kind == "dataset":
        pairs = make_dataset_pairs(batch, device, spacing, dataset_pairs, seed)
        epochs = endless(pairs)

        def next_batch() -> Batch:
            b = next(epochs)
            return b.m0, b.dm, b.dq

        next_batch.pairs = pairs
        return next_batch, pairs.skin.n_points, pairs.robot.dof_count

    from mgwarp.kinematics import Kinematics

    kin = Kinematics(robot, skin, device=str(device), check_finite=False)
    lo, hi = (torch.as_tensor(x, device=device) for x in robot.sampling_limits.T)
    g = torch.Generator(device=device).manual_seed(seed)

    def next_batch() -> Batch:
        q0 = lo + (hi - lo) * torch.rand(batch, robot.dof_count, generator=g, device=device)
        qg = torch.minimum(torch.maximum(q0 + 0.1 * torch.randn(q0.shape, generator=g, device=device), lo), hi)
        with wp.ScopedStream(wp.stream_from_torch(device)) if device.type == "cuda" else contextlib.nullcontext():
            m0 = kin.points(q0)
            mg = kin.points(qg)
        return m0, mg - m0, qg - q0

    return next_batch, skin.n_points, robot.dof_count


def timed_pulls(next_batch: Callable[[], Batch], work: Callable[[Batch], None], device, pulls: int):
    """Mean seconds per pull of ``work(next_batch())``, synchronised wall clock, and the pulls timed.

    Plain sources: the mean of ``pulls`` pulls. On-the-fly sources (``next_batch.new_round``) pay for a round of
    traversals once per round, either all at the round's first pull or, prefetched, spread over the previous
    round's pulls. So a fresh stream's first round is pulled untimed, and the second round is timed whole, from
    the pull that serves it (``next_batch.rounds_served()`` counts them) to its last: the round's cost spread
    over the ``R = next_batch.batches_per_round()`` batches it feeds, whichever way it is paid (``pulls`` unused).
    """
    new_round = getattr(next_batch, "new_round", None)
    if new_round is not None:
        new_round()
        served = next_batch.rounds_served
        work(next_batch())  # the fresh stream's first round (nothing made ahead of it)
        for _ in range(next_batch.batches_per_round() - 1):
            work(next_batch())
        first = served()
        util.synchronize(str(device))
        t0 = time.perf_counter()
        work(next_batch())
        if served() != first + 1:
            raise RuntimeError("the timed pull did not start a new round")
        pulls = next_batch.batches_per_round()
        for _ in range(pulls - 1):
            work(next_batch())
        util.synchronize(str(device))
        if served() != first + 1:
            raise RuntimeError("a round ended before its batches_per_round() pulls")
        return (time.perf_counter() - t0) / pulls, pulls
    util.synchronize(str(device))
    t0 = time.perf_counter()
    for _ in range(pulls):
        work(next_batch())
    util.synchronize(str(device))
    return (time.perf_counter() - t0) / pulls, pulls


def bench_data(next_batch: Callable[[], Batch], device: torch.device, batches: int) -> float:
    """Mean time to produce one batch [s] from ``batches`` synchronised pulls (on the fly: a whole round's mean,
    see :func:`timed_pulls`)."""
    next_batch()
    seconds, _ = timed_pulls(next_batch, lambda batch: None, device, batches)
    return seconds
