"""Several processes of one run (``torchrun --nproc-per-node N -m mgwarp.cli train --distributed ...``): the
torchrun environment, the process group, DistributedDataParallel, and the normaliser fitted on every rank's batches.

Inside :func:`init_distributed`, :func:`mgwarp.train.train` wraps the model in ``DistributedDataParallel`` and
expects each rank's training source to yield that rank's share of every global step (``DatasetPairs``/
``OnTheFlyPairs`` with ``rank``/``world_size``); ``config.batch_size`` is the global batch. Rank 0 alone writes the
run directory; the checkpoints hold every rank's RNG state.
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import os
import sys
from collections.abc import Iterator

import torch
import torch.distributed as dist
from tqdm.auto import tqdm

from mgwarp.model import MorphoGuard

from .config import DISTRIBUTED_BACKENDS

#: Seed offset between ranks: rank r seeds its noise RNG (and, from rank 1 on, its torch RNG) with seed + r * this.
RANK_SEED_STRIDE = 1_000_003


_TORCHRUN_VARS = ("RANK", "LOCAL_RANK", "WORLD_SIZE")


@dataclasses.dataclass(frozen=True)
class DistributedContext:
    """One process of a distributed run (see :func:`init_distributed`).

    Attributes:
        rank: Global rank, 0 .. world_size - 1; rank 0 alone writes the run directory.
        local_rank: Rank on this host; the index of its CUDA device.
        world_size: Number of processes.
        backend: ``torch.distributed`` backend, "nccl" or "gloo".
        device: Torch and Warp device of this process, ``cuda:LOCAL_RANK`` or ``cpu``.
    """

    rank: int
    local_rank: int
    world_size: int
    backend: str
    device: str


def torchrun_env() -> tuple[int, int, int] | None:
    """``(rank, local_rank, world_size)`` from the variables torchrun sets, or None when none is set.

    Raises:
        ValueError: Only some of RANK, LOCAL_RANK, WORLD_SIZE are set, or they are not consistent integers.
    """
    values = {name: os.environ.get(name) for name in _TORCHRUN_VARS}
    if all(v is None for v in values.values()):
        return None
    try:
        rank, local_rank, world_size = (int(values[name]) for name in _TORCHRUN_VARS)
    except (TypeError, ValueError):
        raise ValueError(f"incomplete or invalid torchrun environment {values}") from None
    if not (world_size >= 1 and 0 <= rank < world_size and 0 <= local_rank < world_size):
        raise ValueError(f"invalid torchrun environment {values}: need 0 <= RANK, LOCAL_RANK < WORLD_SIZE")
    return rank, local_rank, world_size


def per_rank_batch_size(global_batch: int, world_size: int) -> int:
    """Samples per step of each of ``world_size`` processes sharing a global batch of ``global_batch`` samples.

    Raises:
        ValueError: ``global_batch`` is not a multiple of ``world_size``.
    """
    if global_batch % world_size:
        lower = global_batch // world_size * world_size
        hint = f"{lower} or {lower + world_size}" if lower else str(world_size)
        raise ValueError(
            f"batch size {global_batch} (--batch-size, the global batch) is not divisible by the world size "
            f"{world_size}: each process takes batch_size / world_size samples per step; try {hint}"
        )
    return global_batch // world_size


@contextlib.contextmanager
def init_distributed(device: str = "cpu", backend: str | None = None) -> Iterator[DistributedContext]:
    """Joins the process group of a torchrun job and leaves it (``destroy_process_group``) on exit or error.

    On CUDA the process uses ``cuda:LOCAL_RANK`` for torch (``torch.cuda.set_device``) and Warp (``wp.set_device``);
    the index in ``device`` is ignored. The rendezvous comes from torchrun (MASTER_ADDR, MASTER_PORT). A process
    group that is already initialised is used as it is and left open.

    Args:
        device: ``cpu`` or ``cuda`` (``cuda:i`` alike: only the type counts).
        backend: "nccl" or "gloo" (None: nccl on CUDA, gloo on the CPU).

    Yields:
        This process's :class:`DistributedContext`.

    Raises:
        ValueError: Not under torchrun, a local rank without a GPU, or a backend that cannot serve the device.
    """
    env = torchrun_env()
    if env is None:
        raise ValueError(
            "distributed training needs the environment torchrun sets (RANK, LOCAL_RANK, WORLD_SIZE); launch "
            "`torchrun --nproc-per-node N -m mgwarp.cli train --distributed ...`"
        )
    rank, local_rank, world_size = env
    kind = torch.device(device).type
    if kind == "cuda":
        count = torch.cuda.device_count()
        if local_rank >= count:
            raise ValueError(
                f"local rank {local_rank} has no GPU: this host has {count} CUDA device(s); start at most {count} "
                "processes per host (--nproc-per-node)"
            )
        device = f"cuda:{local_rank}"
        torch.cuda.set_device(local_rank)
        import warp as wp

        wp.set_device(device)
    elif kind == "cpu":
        device = "cpu"
    else:
        raise ValueError(f"distributed training runs on cpu or cuda devices, got {device!r}")
    backend = backend or ("nccl" if kind == "cuda" else "gloo")
    if backend not in DISTRIBUTED_BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid backends: {', '.join(DISTRIBUTED_BACKENDS)}")
    if backend == "nccl" and kind != "cuda":
        raise ValueError("the nccl backend needs CUDA devices; use --backend gloo (the default) on the CPU")
    owned = not dist.is_initialized()
    if owned:
        bind = {"device_id": torch.device(device)} if backend == "nccl" else {}
        dist.init_process_group(backend=backend, rank=rank, world_size=world_size, **bind)
    try:
        yield DistributedContext(rank, local_rank, world_size, str(dist.get_backend()), device)
    finally:
        if owned and dist.is_initialized():
            dist.destroy_process_group()


def current_world() -> tuple[int, int]:
    """``(rank, world_size)`` of the current process group; ``(0, 1)`` without one."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def rank_seed(seed: int, rank: int) -> int:
    return seed + RANK_SEED_STRIDE * rank


def all_reduce(t: torch.Tensor, op: dist.ReduceOp.RedOpType = dist.ReduceOp.SUM) -> torch.Tensor:
    """``op`` of ``t`` over the ranks, as a new tensor on t's device (through the GPU for nccl)."""
    nccl = dist.get_backend() == "nccl"
    buf = t.to(torch.device("cuda", torch.cuda.current_device()) if nccl else "cpu", copy=True)
    dist.all_reduce(buf, op=op)
    return buf.to(t.device)


def barrier() -> None:
    if dist.get_backend() == "nccl":
        dist.barrier(device_ids=[torch.cuda.current_device()])
    else:
        dist.barrier()


class _LossModule(torch.nn.Module):
    """``model.loss`` as the forward pass, so that DistributedDataParallel sees (and syncs) the training calls."""

    def __init__(self, model: MorphoGuard) -> None:
        super().__init__()
        self.model = model

    def forward(
        self, m0: torch.Tensor, dm: torch.Tensor, dq: torch.Tensor, generator: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        return self.model.loss(m0, dm, dq, generator=generator)


def wrap_ddp(model: MorphoGuard, main: bool) -> torch.nn.parallel.DistributedDataParallel:
    """The DDP-wrapped loss of ``model`` (BatchNorm layers become SyncBatchNorm on CUDA).

    Buffers are broadcast from rank 0 at every step only for BatchNorm models; the others' buffers (normaliser,
    k-NN graph) are fixed before training and identical on every rank.
    """
    device = model.normalizer.dq_mean.device
    batch_norm = any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules())
    if batch_norm:
        if device.type == "cuda":
            torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)  # replaces the children, keeps the parameters
        elif main:
            tqdm.write(
                "mgwarp train: BatchNorm statistics stay per process on the CPU (SyncBatchNorm needs CUDA); "
                "this backbone does not train exactly like one process on the global batch",
                file=sys.stderr,
            )
    ddp = torch.nn.parallel.DistributedDataParallel
    # torch >= 2.13 names broadcast_buffers forward_sync_buffers (buffers are synced at construction either way)
    sync = (
        "forward_sync_buffers" if "forward_sync_buffers" in inspect.signature(ddp).parameters else "broadcast_buffers"
    )
    return ddp(
        _LossModule(model),
        device_ids=[device.index] if device.type == "cuda" else None,
        find_unused_parameters=model.config.noise_std == 0,  # the noise head gets no gradient without noise
        gradient_as_bucket_view=True,
        **{sync: batch_norm},
    )


def check_same_steps(steps: int) -> None:
    """Raises ValueError (on every rank) unless all ranks run ``steps`` steps per epoch."""
    both = all_reduce(torch.tensor([steps, -steps], dtype=torch.int64), dist.ReduceOp.MAX).tolist()
    if both[0] != -both[1]:
        raise ValueError(
            f"the ranks' training sources give between {-both[1]} and {both[0]} steps per epoch; every rank must "
            "run the same number (shard the data with rank/world_size or set steps_per_epoch)"
        )
