"""Torch batches of training pairs, from disk or generated on the fly, with M built by the Warp FK kernel.

Both sources yield ``PairBatch`` objects whose tensors are written in place by Warp (``launch_pair_batch``: two
launches per batch, on torch's current stream): no host round trip on CUDA, no copy on CPU.

For a training step replayed from a CUDA graph, both also make their full batches on the device from a device-side
cursor (``iter_in_graph`` with an ``InGraphBatches``): the graph then makes each step's batch itself, and the host
only replays it (``mgwarp.train.GraphedTrainStep.step_in_graph``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import warp as wp

from ..devices import warp_device
from ..kernels.fk import launch_pair_batch
from ..robot import Robot
from ..skin import Skin
from .pairs import IntervalMixture, round_pairs
from .store import Dataset
from .traversal import TraversalConfig, TraversalRunner


@dataclass(frozen=True)
class InGraphBatch:
    """Stands for a full batch that the step makes itself (``InGraphBatches.produce``, inside its CUDA graph)."""

    size: int


@dataclass
class PairBatch:
    """One batch of pairs, all float32 torch tensors on one device.

    Attributes:
        q0: ``(B, n_dof)`` start configuration [rad or m].
        dq: ``(B, n_dof)`` label Δq = qg − q0.
        m0: ``(B, N, 3)`` start morphology [m].
        dm: ``(B, N, 3)`` ΔM = Mg − M0 [m].
    """

    q0: torch.Tensor
    dq: torch.Tensor
    m0: torch.Tensor
    dm: torch.Tensor


def endless(source) -> Iterator:
    """The batches of ``source`` (any source with ``set_epoch``), epoch after epoch without end."""
    epoch = 0
    while True:
        source.set_epoch(epoch)
        yield from source
        epoch += 1


def _check_rank(rank: int, world_size: int) -> None:
    if not (isinstance(world_size, int) and world_size >= 1 and isinstance(rank, int) and 0 <= rank < world_size):
        raise ValueError(f"need an int world_size >= 1 and 0 <= rank < world_size, got rank={rank}, {world_size=}")


class _PairSource:
    """Turns state tensors and pair indices into PairBatch objects on one device."""

    def __init__(self, robot: Robot, skin: Skin, batch_size: int, device: wp.context.Devicelike):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        skin.check_robot(robot)
        self.robot, self.skin, self.batch_size = robot, skin, batch_size
        self.device = warp_device(device)
        self.torch_device = torch.device(wp.device_to_torch(self.device))
        self._robot_arrays = robot.arrays(self.device)
        self._skin_link, self._skin_local, _ = skin.arrays(self.device)
        self._states: tuple[tuple[int, tuple[int, ...]], wp.array] | None = None  # Warp view of the last states
        self._pair_bodies: dict[int, wp.array] = {}
        self._streams: dict[int, wp.Stream] = {}

    def _same_stream(self, sync: bool = True):
        """Run Warp launches on torch's current CUDA stream, so torch ops before and after see them in order.

        ``sync``: the stream first waits for Warp's own stream of the device (uploads); off inside a CUDA-graph
        capture, where waiting on work outside the capture is an error."""
        if self.torch_device.type != "cuda":
            return contextlib.nullcontext()
        return wp.ScopedStream(self._torch_stream(), sync_enter=sync, sync_exit=False)

    def _torch_stream(self) -> wp.Stream:
        """Torch's current CUDA stream as a Warp stream (one wrapper per stream, kept)."""
        handle = torch.cuda.current_stream(self.torch_device).cuda_stream
        stream = self._streams.get(handle)
        if stream is None:
            stream = self._streams[handle] = wp.stream_from_torch(self.torch_device)
        return stream

    def _states_view(self, q: torch.Tensor) -> wp.array:
        key = (q.data_ptr(), tuple(q.shape))
        if self._states is None or self._states[0] != key:
            self._states = (key, wp.from_torch(q, dtype=wp.float32))
        return self._states[1]

    def make_batch(self, q: torch.Tensor, pairs: torch.Tensor, morphology=None) -> PairBatch:
        """The batch of ``pairs (B, 2)`` (int64 indices into the states ``q (n_states, n_dof)``, start then goal):
        without stored ``morphology``, q0, Δq, M0 and ΔM come from two Warp launches (``launch_pair_batch``)."""
        if morphology is not None:
            start, goal = pairs[:, 0], pairs[:, 1]
            q0, qg = q[start], q[goal]
            m0 = morphology[start.cpu()].to(self.torch_device, torch.float32)  # stored M stays in host memory
            dm = morphology[goal.cpu()].to(self.torch_device, torch.float32) - m0
            return PairBatch(q0=q0, dq=qg - q0, m0=m0, dm=dm)
        b, n, d = len(pairs), self.skin.n_points, q.shape[1]
        q0 = torch.empty((b, d), device=self.torch_device)
        dq = torch.empty((b, d), device=self.torch_device)
        m0 = torch.empty((b, n, 3), device=self.torch_device)
        dm = torch.empty((b, n, 3), device=self.torch_device)
        bodies = self._pair_bodies.get(b)
        if bodies is None:
            shape = (2 * b, self.robot.body_count)
            bodies = self._pair_bodies[b] = wp.empty(shape, dtype=wp.transform, device=self.device)
        with self._same_stream():
            launch_pair_batch(
                self._robot_arrays,
                self._skin_link,
                self._skin_local,
                self._states_view(q),
                wp.from_torch(pairs.contiguous(), dtype=wp.int64),
                bodies,
                wp.from_torch(q0, dtype=wp.float32),
                wp.from_torch(dq, dtype=wp.float32),
                wp.from_torch(m0, dtype=wp.vec3),
                wp.from_torch(dm, dtype=wp.vec3),
            )
        return PairBatch(q0=q0, dq=dq, m0=m0, dm=dm)

    def in_graph_batches(self) -> InGraphBatches:
        """Device buffers for making this source's full batches inside a CUDA graph (see :meth:`iter_in_graph`)."""
        raise NotImplementedError(f"{type(self).__name__} has no in-graph batches")


class InGraphBatches:
    """Full batches made on the device from a device-side cursor, so that a CUDA graph can make its own batch.

    ``load(q, pairs, order)`` (host side, once per epoch or round) copies the states ``q (n_states, n_dof)``, the
    pairs ``(n_pairs, 2)`` and an ``order`` of pair rows into fixed device buffers and sets the cursor to 0.
    ``produce()`` makes batch ``cursor`` -- the pairs ``order[cursor * B : (cursor + 1) * B]``, the same numbers
    as ``source.make_batch(q, pairs[order[...]])`` -- into fixed tensors and advances the cursor: three torch
    index ops and the two ``launch_pair_batch`` launches, on torch's current stream, with no host work that
    depends on the data, so a CUDA graph can capture it. Each replay then makes the next batch.

    Args:
        source: The source whose robot, skin, device and ``batch_size`` (B) the batches have.
        states: Capacity of the states buffer (rows), or a float32 ``(n_states, n_dof)`` device tensor used as
            the buffer itself (a dataset's states: ``load`` then copies nothing).
        pairs: Capacity of the pairs and order buffers (rows), or an int64 ``(n_pairs, 2)`` tensor used as is.
    """

    def __init__(self, source: _PairSource, states: int | torch.Tensor, pairs: int | torch.Tensor):
        self.source, b = source, source.batch_size
        dev, dof, n = source.torch_device, source.robot.dof_count, source.skin.n_points
        self.states = self._buffer(states, (dof,), torch.float32, "states")
        self.pairs = self._buffer(pairs, (2,), torch.int64, "pairs")
        self.n_states, self.n_pairs = self.states.shape[0], self.pairs.shape[0]
        self.order = torch.zeros(self.n_pairs, dtype=torch.int64, device=dev)
        self.cursor = torch.zeros(1, dtype=torch.int64, device=dev)
        self.batches = 0  # full batches of the last load
        self._offsets = torch.arange(b, dtype=torch.int64, device=dev)
        self._rows = torch.empty(b, dtype=torch.int64, device=dev)
        self._pair_rows = torch.empty(b, dtype=torch.int64, device=dev)
        self._batch_pairs = torch.empty((b, 2), dtype=torch.int64, device=dev)
        self.batch = PairBatch(
            q0=torch.empty((b, dof), device=dev),
            dq=torch.empty((b, dof), device=dev),
            m0=torch.empty((b, n, 3), device=dev),
            dm=torch.empty((b, n, 3), device=dev),
        )
        self._bodies = wp.empty((2 * b, source.robot.body_count), dtype=wp.transform, device=source.device)
        self._warp = (  # views made once: a graph replays fixed addresses
            wp.from_torch(self.states, dtype=wp.float32),
            wp.from_torch(self._batch_pairs, dtype=wp.int64),
            self._bodies,
            wp.from_torch(self.batch.q0, dtype=wp.float32),
            wp.from_torch(self.batch.dq, dtype=wp.float32),
            wp.from_torch(self.batch.m0, dtype=wp.vec3),
            wp.from_torch(self.batch.dm, dtype=wp.vec3),
        )
        wp.synchronize_device(source.device)  # uploads of the robot and skin arrays are done before any capture

    def _buffer(self, spec: int | torch.Tensor, row: tuple[int, ...], dtype: torch.dtype, what: str) -> torch.Tensor:
        dev = self.source.torch_device
        if not torch.is_tensor(spec):
            return torch.zeros((int(spec), *row), dtype=dtype, device=dev)
        if spec.dtype != dtype or spec.device != dev or tuple(spec.shape[1:]) != row or not spec.is_contiguous():
            raise ValueError(
                f"{what} buffer: need a contiguous {dtype} (n, {', '.join(map(str, row))}) tensor on {dev}, got "
                f"{spec.dtype} {tuple(spec.shape)} on {spec.device}"
            )
        return spec

    def load(self, q: torch.Tensor, pairs: torch.Tensor, order: torch.Tensor) -> int:
        """Copies states, pairs and an order of pair rows into the buffers; returns the full batches it holds."""
        n_states, n_pairs = q.shape[0], pairs.shape[0]
        if n_states > self.n_states or n_pairs > self.n_pairs or len(order) > self.n_pairs:
            raise ValueError(
                f"{n_states} states and {n_pairs} pairs (order of {len(order)}) exceed the in-graph buffers "
                f"({self.n_states} states, {self.n_pairs} pairs)"
            )
        if q.shape[1] != self.states.shape[1]:
            raise ValueError(f"states have {q.shape[1]} coordinates, the robot {self.states.shape[1]}")
        with self.source._same_stream():  # the copies wait for Warp's stream, which may have made q (traversals)
            if q.data_ptr() != self.states.data_ptr():
                self.states[:n_states].copy_(q)
            if pairs.data_ptr() != self.pairs.data_ptr():
                self.pairs[:n_pairs].copy_(pairs)
            self.order[: len(order)].copy_(order)
        self.cursor.zero_()
        self.batches = len(order) // self.source.batch_size
        return self.batches

    def produce(self) -> PairBatch:
        """Makes the batch at the cursor into :attr:`batch` and advances the cursor; capturable in a CUDA graph."""
        torch.add(self._offsets, self.cursor, alpha=self.source.batch_size, out=self._rows)
        torch.index_select(self.order, 0, self._rows, out=self._pair_rows)
        torch.index_select(self.pairs, 0, self._pair_rows, out=self._batch_pairs)
        src = self.source
        states, pairs, bodies, q0, dq, m0, dm = self._warp
        with src._same_stream(sync=False):
            launch_pair_batch(src._robot_arrays, src._skin_link, src._skin_local, states, pairs, bodies, q0, dq, m0, dm)
        self.cursor.add_(1)
        return self.batch


class DatasetPairs(_PairSource):
    """Batches of one split of a dataset folder; morphology rebuilt from q by the FK kernel (or read if stored).

    Args:
        path: Dataset folder (see ``mgwarp.data.store``).
        split: "train", "val" or "test".
        batch_size: Pairs per batch (the last batch of an epoch may be smaller).
        device: Warp/torch device of the batches.
        shuffle: Shuffle pairs each epoch, in an order fixed by ``(seed, epoch)``.
        seed: Shuffle seed.
        rank: This process's rank in a distributed run (0 .. world_size - 1).
        world_size: Processes of the run. With ``world_size > 1`` every rank shuffles alike, cuts the order into
            batches of ``batch_size`` and takes every ``world_size``-th batch from ``rank`` on, keeping whole
            rounds only: the ranks read disjoint pairs, the same number of full batches, and together their k-th
            batches hold exactly the k-th batch of ``world_size * batch_size`` pairs of a single process.
    """

    def __init__(
        self,
        path: str | Path,
        split: str = "train",
        batch_size: int = 256,
        device: wp.context.Devicelike = "cpu",
        shuffle: bool = True,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
    ):
        _check_rank(rank, world_size)
        self.dataset = Dataset(path)
        super().__init__(self.dataset.robot, self.dataset.skin, batch_size, device)
        data = self.dataset.split(split)
        if len(data.pairs) == 0:
            raise ValueError(f"split {split!r} of {path} has no pairs (generate more pairs)")
        self.split_data = data
        self.q = torch.as_tensor(data.q, device=self.torch_device)
        self.pairs = torch.as_tensor(data.pairs, device=self.torch_device)
        self.morphology = None if data.morphology is None else torch.as_tensor(data.morphology)
        self.shuffle, self.seed, self.epoch = shuffle, seed, 0
        self.rank, self.world_size = rank, world_size
        if len(self) == 0:
            raise ValueError(
                f"split {split!r} of {path} has {len(self.pairs)} pairs, fewer than one round of {world_size} x "
                f"{batch_size} (world_size x batch_size); use a smaller batch or more pairs"
            )

    def __len__(self) -> int:
        """Batches per epoch of this rank (the last one may be partial when ``world_size == 1``)."""
        if self.world_size == 1:
            return (len(self.pairs) + self.batch_size - 1) // self.batch_size
        return len(self.pairs) // (self.batch_size * self.world_size)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _order(self) -> torch.Tensor:
        n = len(self.pairs)
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(n)
        else:
            order = np.arange(n)
        return torch.as_tensor(order, device=self.torch_device)

    def __iter__(self) -> Iterator[PairBatch]:
        order = self._order()
        for k in range(len(self)):
            i = (k * self.world_size + self.rank) * self.batch_size  # global batch k * world_size + rank
            p = self.pairs[order[i : i + self.batch_size]]
            yield self.make_batch(self.q, p, self.morphology)

    def batches_of(self, pairs: np.ndarray | torch.Tensor) -> PairList:
        """Batches of other ``(n, 2)`` pairs of this split's states (start, goal indices), in the given order."""
        return PairList(self, torch.as_tensor(pairs, dtype=torch.int64))

    def in_graph_batches(self) -> InGraphBatches:
        """Buffers for :meth:`iter_in_graph`: the dataset's own states and pairs, and an order per epoch."""
        if self.morphology is not None:
            raise ValueError("a dataset with stored morphology has no in-graph batches (its M is read on the host)")
        if self.world_size != 1:
            raise ValueError("in-graph batches are for one process (world_size 1)")
        return InGraphBatches(self, self.q.float().contiguous(), self.pairs.long().contiguous())

    def iter_in_graph(self, graph_batches: InGraphBatches) -> Iterator[InGraphBatch | PairBatch]:
        """The batches of :meth:`__iter__`, in the same order: the full ones as ``InGraphBatch`` markers, made by
        ``graph_batches.produce()`` (loaded here with this epoch's order), the last, partial one as a ``PairBatch``."""
        order = self._order()
        full = graph_batches.load(self.q, self.pairs, order)
        for _ in range(full):
            yield InGraphBatch(self.batch_size)
        if full < len(self):
            yield self.make_batch(self.q, self.pairs[order[full * self.batch_size :]], self.morphology)


class PairList:
    """Batches of given ``(n, 2)`` pairs of a ``DatasetPairs`` split's states, in order (see
    ``DatasetPairs.batches_of``)."""

    def __init__(self, source: DatasetPairs, pairs: torch.Tensor):
        if pairs.ndim != 2 or pairs.shape[1] != 2:
            raise ValueError(f"pairs must be (n, 2) state indices, got shape {tuple(pairs.shape)}")
        if len(pairs) and (int(pairs.min()) < 0 or int(pairs.max()) >= len(source.q)):
            raise ValueError(f"pair indices must lie in [0, {len(source.q)}), the split's states")
        self.source, self.pairs = source, pairs.to(source.torch_device)

    def __len__(self) -> int:
        return (len(self.pairs) + self.source.batch_size - 1) // self.source.batch_size

    def __iter__(self) -> Iterator[PairBatch]:
        b = self.source.batch_size
        for k in range(len(self)):
            yield self.source.make_batch(self.source.q, self.pairs[k * b : (k + 1) * b], self.source.morphology)


class OnTheFlyPairs(_PairSource):
    """An endless stream of batches from traversals generated on the device, never touching disk.

    Each round runs ``traversals`` traversals in parallel (ids continue from round to round), builds their pairs
    with the interval mixture (``pairs_per_state`` intervals drawn per start state, the rule of ``build_pairs``,
    see ``round_pairs``), and yields shuffled batches that use each pair once. A round stays on the device:
    planning and IK in Warp kernels, the pairs' draws and the shuffle by torch generators seeded from ``(seed,
    epoch, round, rank)``, so the stream is reproducible from ``seed`` on a given device type (torch's CPU and
    CUDA generators differ). The recorded q is viewed by ``wp.to_torch`` without a copy.

    Defaults by device: on CPU 512 traversals and one pair per state; on CUDA 4096 traversals and 4 pairs per
    state. Wide rounds matter twice. For the model: a batch drawn from few traversals is correlated, and the
    normaliser is fitted on the first batches; the same model and step budget reached a fixed-goal error of
    10.6 mm with 512-traversal rounds and 19.9 mm with 64 (RESULTS.md). For speed: a round of 64 left an H100
    waiting on batches for 91% of a training step (a round is some 600 dependent IK launches whatever its width);
    the CUDA defaults measured 5-6% of a step (BENCHMARKS.md, commit eeedd1e).

    With ``prefetch`` (the default on CUDA) the next round is made while the current one's batches train: on its
    own CUDA stream, a few tracking steps launched with each batch served, so that it is done after about
    ``PREFETCH_SHARE`` of the current round's batches. The GPU then runs the traversals beside the training steps
    instead of between them. ``batches_per_epoch`` (``mgwarp train`` sets it to its steps per epoch) says when
    the consumer moves on to the next epoch (``set_epoch``): if that comes first, the next epoch's first round is
    the one made ahead. The batches are the same with or without prefetch; without it, each round's first batch
    waits for the whole round, and so does a stream's first round with it, unless it was made ahead.

    In a distributed run each rank passes its ``rank`` and the ``world_size``: the ranks run disjoint traversal ids
    (round r of rank k runs ids ``((epoch * 1_000_003 + r) * world_size + k) * traversals + ...``), so their streams
    are distinct and each is reproducible from ``(seed, rank, world_size)``; ``world_size = 1`` is the
    single-process stream.

    After each round is served, ``last_traversals`` is its ``TraversalBatch`` (its arrays are reused two rounds
    later), ``last_pairs`` its ``(n_pairs, 2)`` pairs of state indices (``step * traversals + row``), and
    ``rounds_served`` counts the rounds served.
    """

    #: With prefetch, the next round is scheduled to be done after this share of the current round's batches.
    PREFETCH_SHARE = 0.75

    def __init__(
        self,
        robot: Robot,
        skin: Skin,
        batch_size: int,
        device: wp.context.Devicelike = "cpu",
        seed: int = 0,
        traversals: int | None = None,
        traversal: TraversalConfig | None = None,
        mixture: IntervalMixture | None = None,
        rank: int = 0,
        world_size: int = 1,
        pairs_per_state: int | None = None,
        prefetch: bool | None = None,
        batches_per_epoch: int | None = None,
    ):
        _check_rank(rank, world_size)
        super().__init__(robot, skin, batch_size, device)
        is_cuda = self.torch_device.type == "cuda"
        traversals = (4096 if is_cuda else 512) if traversals is None else int(traversals)
        pairs_per_state = (4 if is_cuda else 1) if pairs_per_state is None else int(pairs_per_state)
        if traversals < 1 or pairs_per_state < 1:
            raise ValueError(f"need traversals >= 1 and pairs_per_state >= 1, got {traversals}, {pairs_per_state}")
        self.seed, self.traversals, self.pairs_per_state = seed, traversals, pairs_per_state
        self.rank, self.world_size = rank, world_size
        self.traversal = traversal or TraversalConfig(steps=200)
        self.mixture = mixture or IntervalMixture()
        self.prefetch = is_cuda if prefetch is None else bool(prefetch)
        self.batches_per_epoch = batches_per_epoch
        self.round = 0  # rounds of this epoch served
        self.epoch = 0
        self.rounds_served = 0  # rounds served, all epochs
        self._runner: TraversalRunner | None = None
        self._held: tuple[int, int] | None = None  # (epoch, round) the runner holds, started and not yet served
        # rounds run on a stream of their own; torch's streams are non-blocking (they do not wait for the legacy
        # default stream that training may run on), Warp's are not
        self._round_stream = wp.stream_from_torch(torch.cuda.Stream(self.torch_device)) if is_cuda else None

    def set_epoch(self, epoch: int) -> None:
        """Restart the stream at a point fixed by ``(seed, epoch)``: a resumed run sees the same batches."""
        self.epoch = int(epoch)
        self.round = 0

    def _on_round_stream(self):
        return contextlib.nullcontext() if self._round_stream is None else wp.ScopedStream(self._round_stream)

    def _start_round(self, epoch: int, number: int) -> None:
        """Plan round ``number`` (1, 2, ...) of ``epoch`` on the round stream and reset the solver to its start."""
        # disjoint ids per (epoch, round, rank)
        first = ((epoch * 1_000_003 + number - 1) * self.world_size + self.rank) * self.traversals
        with self._on_round_stream():
            if self._runner is None:
                self._runner = TraversalRunner(  # two slots: a round records while the last one is read
                    self.robot, self.skin, self.traversals, self.traversal, self.seed, self.device, slots=2
                )
            self._runner.start(np.arange(first, first + self.traversals))
            if self._round_stream is not None:  # recording reuses a slot: wait until its readers are done
                self._round_stream.wait_stream(self._torch_stream())
        self._held = (epoch, number)

    def _advance_round(self, steps: int | None = None) -> None:
        with self._on_round_stream():
            self._runner.advance(steps)

    def _serve_round(self, epoch: int, number: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Finish round ``number`` of ``epoch`` (started ahead if the runner holds it) and make its states, pairs
        and shuffled order ready on torch's current stream: ``(n_states, n_dof)`` states (a view of Warp memory),
        pairs, order."""
        if self._held != (epoch, number):
            self._start_round(epoch, number)
        self._advance_round()
        batch = self._runner.result()
        self._held = None
        if self._round_stream is not None:
            self._torch_stream().wait_event(self._round_stream.record_event())
        if epoch == self.epoch:
            self.round = number
        self.last_traversals = batch
        self.rounds_served += 1
        q = wp.to_torch(batch.q)  # (steps, n, dof), zero-copy
        steps, n = q.shape[0], q.shape[1]
        draws = (n, steps, self.pairs_per_state)
        uniform = torch.rand(draws, generator=self._generator(1, epoch, number), dtype=torch.float64, device=q.device)
        self.last_pairs = round_pairs(uniform, steps, self.mixture)
        order = torch.randperm(
            len(self.last_pairs), generator=self._generator(2, epoch, number), device=self.torch_device
        )
        return q.reshape(steps * n, -1), self.last_pairs, order

    def next_round(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Run the next round of the epoch: states ``(n_states, n_dof)`` (a view of Warp memory) and pairs.

        The states' memory is reused two rounds later (copy them to keep them longer)."""
        q, pairs, _ = self._serve_round(self.epoch, self.round + 1)
        return q, pairs

    def _rounds(self) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor, Callable[[], None]]]:
        """The stream's rounds from the epoch's next one: ``(states, pairs, order, served)``; ``served()`` is
        called once per batch served and, with prefetch, launches the share of tracking steps of the round that
        comes next: the epoch's next round or, if ``batches_per_epoch`` ends the epoch first, the next epoch's
        first round."""
        epoch, number, batches_served = self.epoch, self.round + 1, 0
        while True:
            q, pairs, order = self._serve_round(epoch, number)
            batches = len(pairs) // self.batch_size
            served: Callable[[], None] = _nothing
            if self.prefetch:
                left = None if self.batches_per_epoch is None else self.batches_per_epoch - batches_served
                if left is not None and left <= batches:  # the epoch ends within this round
                    self._start_round(epoch + 1, 1)
                    served = _PrefetchSchedule(self, max(left, 1))
                else:
                    self._start_round(epoch, number + 1)
                    served = _PrefetchSchedule(self, batches)
            yield q, pairs, order, served
            batches_served += batches
            number += 1

    def __iter__(self) -> Iterator[PairBatch]:
        for q, pairs, order, served in self._rounds():
            for i in range(0, len(pairs) - self.batch_size + 1, self.batch_size):
                batch = self.make_batch(q, pairs[order[i : i + self.batch_size]])
                served()
                yield batch

    def in_graph_batches(self) -> InGraphBatches:
        """Buffers for :meth:`iter_in_graph`, sized for the largest round (every start state keeps all its
        ``pairs_per_state`` intervals)."""
        steps = self.traversal.steps
        return InGraphBatches(self, steps * self.traversals, steps * self.traversals * self.pairs_per_state)

    def iter_in_graph(self, graph_batches: InGraphBatches) -> Iterator[InGraphBatch]:
        """The batches of :meth:`__iter__`, in the same order, as ``InGraphBatch`` markers: each round is loaded
        into ``graph_batches`` (states, pairs, shuffled order) and its batches are made by ``produce()``."""
        for q, pairs, order, served in self._rounds():
            for _ in range(graph_batches.load(q, pairs, order)):
                served()
                yield InGraphBatch(self.batch_size)

    def _generator(self, purpose: int, epoch: int, number: int) -> torch.Generator:
        """A torch generator on the device for round ``number`` (1, 2, ...) of ``epoch``: seeded from
        ``(seed, epoch, number, rank, world_size, purpose)``."""
        key = (self.seed, epoch, number, self.rank, self.world_size, purpose)
        g = torch.Generator(device=self.torch_device)
        g.manual_seed(int(np.random.SeedSequence(key).generate_state(1, np.uint64)[0] >> np.uint64(1)))
        return g


def _nothing() -> None:
    pass


class _PrefetchSchedule:
    """Called once per batch served from a round of ``batches``: launches the next round's tracking steps so
    that it is done after ``PREFETCH_SHARE`` of them."""

    def __init__(self, source: OnTheFlyPairs, batches: int):
        self.source = source
        self.per_batch = source.traversal.steps / max(1.0, source.PREFETCH_SHARE * batches)
        self.due = 0.0

    def __call__(self) -> None:
        self.due += self.per_batch
        if self.due >= 1.0 and self.source._runner.steps_left:
            steps = int(self.due)
            self.source._advance_round(steps)
            self.due -= steps
