"""The settings of a sweep (:class:`SweepConfig`, what ``mgwarp sweep`` fills) and the defaults of its two modes."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

#: Defaults of the two modes; any option given on the command line wins.
MODES: dict[str, dict[str, Any]] = {
    "tiny": {
        "seeds": 3,
        "epochs": 8,
        "steps_per_epoch": 40,
        "batch_size": 64,
        "lr": 3e-3,
        "warmup_steps": 20,
        "shrink": 16,
        "knn": 4,
        "checkpoint_every": 4,
        "threads": 1,
        "pairs": 100_000,
        "skin_spacing": 0.08,
    },
    "full": {
        "seeds": 3,
        "epochs": 20,
        "steps_per_epoch": 1000,
        "batch_size": 256,
        "lr": 1e-3,
        "warmup_steps": 100,
        "shrink": 1,
        "knn": None,
        "checkpoint_every": 5,
        "threads": None,
        "pairs": 1_300_000,
        "skin_spacing": None,
    },
}


@dataclasses.dataclass
class SweepConfig:
    """The settings of one ``mgwarp sweep`` call (the command line's options; ``None``: the mode's default, see
    :data:`MODES` and :meth:`resolved`).

    Attributes:
        study: ``backbone``, ``scale`` or ``fusion`` (:data:`mgwarp.studies.definitions.STUDIES`).
        tiny: The tiny mode (CPU in minutes) instead of the full one.
        seeds: Seeds ``0 .. seeds-1`` per variant.
        only_seeds: Train only these of the seeds (None: all).
        epochs: Epochs per run.
        steps_per_epoch: Optimiser steps per epoch (None, or 0 before :meth:`resolved`: one pass over the data).
        batch_size: Samples per batch.
        lr: Peak AdamW learning rate.
        warmup_steps: Linear warm-up steps.
        shrink: Every width divided by this factor.
        knn: Neighbours of the GNN's k-NN graph (None: the preset's).
        checkpoint_every: Epochs between checkpoints.
        data: Dataset folder (None: generated into ``OUT/data[-tiny]``).
        pairs: Pairs of the generated dataset.
        data_device: Warp device generating the data.
        data_workers: Processes generating the data on the CPU.
        skin_spacing: MP spacing [m] of the generated dataset's skin (None: the default skin's).
        data_only: Generate (or finish) the dataset and stop.
        bench: A ``tools/bench_backbones.py --json`` file of step times for :func:`mgwarp.studies.runs.estimate`.
        out: Output folder ``OUT``.
        device: torch/Warp device of the runs.
        devices: Several devices, one worker process each (``["all"]``: every CUDA device); None: ``device``.
        threads: torch CPU threads (None: torch's default).
        max_minutes: Stop after the run in progress once this many minutes have passed.
        cudnn_benchmark: Let cuDNN time its convolution algorithms.
        time_limit: End within this many seconds: a run stops after the last epoch that fits, checkpointed.
        progress: Per-epoch lines of each run.
        cuda_graph: Replay each training step from a CUDA graph on CUDA.
        compile: ``torch.compile`` each run's training loss (``mgwarp train --compile``; with ``cuda_graph`` the
            compiled step is captured). The same model and loss; a training-speed setting, recorded per run.
        variants: Train only these variants (None: all).
        train_runs: False: only the tables (a ``devices`` sweep once its workers have ended).
    """

    study: str
    tiny: bool = False
    seeds: int | None = None
    only_seeds: list[int] | None = None
    epochs: int | None = None
    steps_per_epoch: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    warmup_steps: int | None = None
    shrink: int | None = None
    knn: int | None = None
    checkpoint_every: int | None = None
    data: str | None = None
    pairs: int | None = None
    data_device: str = "cpu"
    data_workers: int = dataclasses.field(default_factory=lambda: min(16, os.cpu_count() or 1))
    skin_spacing: float | None = None
    data_only: bool = False
    bench: str | None = None
    out: str = "runs/sweep"
    device: str = "cpu"
    devices: list[str] | None = None
    threads: int | None = None
    max_minutes: float | None = None
    cudnn_benchmark: bool = False
    time_limit: float | None = None
    progress: bool = True
    cuda_graph: bool = True
    compile: bool = False
    variants: list[str] | None = None
    train_runs: bool = True

    def resolved(self) -> SweepConfig:
        """A copy with the mode's defaults filled in (``steps_per_epoch`` 0 becomes None: one pass per epoch).

        Raises:
            ValueError: A seed of ``only_seeds`` outside ``0 .. seeds-1``.
        """
        defaults = MODES["tiny" if self.tiny else "full"]
        out = dataclasses.replace(self, **{k: v for k, v in defaults.items() if getattr(self, k) is None})
        if out.steps_per_epoch == 0:
            out.steps_per_epoch = None
        outside = sorted({s for s in out.only_seeds or () if not 0 <= s < out.seeds})
        if outside:
            raise ValueError(
                f"--only-seeds {' '.join(map(str, outside))}: outside the seeds 0..{out.seeds - 1} of --seeds"
            )
        return out
