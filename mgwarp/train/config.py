"""The settings of a training run (:class:`TrainConfig`) and of a local-moves run (:class:`LocalTrainConfig`), and
the command-line defaults of ``mgwarp train`` / ``mgwarp eval`` / ``mgwarp train-local``.

Imports no torch, so that ``--help`` can show the defaults without it.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from mgwarp.model.config import ModelConfig, is_int, is_real, require
from mgwarp.model.presets import DEFAULT_PRESET, PRESETS, get_preset

#: ``mgwarp train --on-the-fly``'s steps per epoch by default; a CUDA round feeds ~2,000.
ON_THE_FLY_STEPS_PER_EPOCH = 1000
#: ``mgwarp eval --on-the-fly``'s batches by default.
ON_THE_FLY_EVAL_BATCHES = 16
#: ``torch.distributed`` backends of ``mgwarp train --distributed``.
DISTRIBUTED_BACKENDS = ("nccl", "gloo")
#: TrainConfig fields that may differ when a run is resumed (none changes the losses or weights); all others must
#: match the saved run.
RESUMABLE_FIELDS = (
    "device",
    "out_dir",
    "progress",
    "compile",
    "cuda_graph",
    "checkpoint_every",
    "keep_checkpoints",
    "stop_by",
    "cudnn_benchmark",
)
#: ``mgwarp train``'s model preset on the CPU when neither --preset nor --config names one: the paper's smallest
#: scale (5.8M parameters; a step of 256 pairs takes ~0.21 s on one core of the 2-core development CPU, against
#: ~1.06 s for the 26M DEFAULT_PRESET).
CPU_PRESET = "small_5m"
#: Smallest value of each integer TrainConfig field.
_INT_MINIMA = {
    "epochs": 1,
    "batch_size": 1,
    "checkpoint_every": 1,
    "keep_checkpoints": 1,
    "norm_batches": 1,
    "warmup_steps": 0,
    "val_batches": 0,
    "seed": 0,
}


def default_preset(device: str) -> str:
    """The model preset ``mgwarp train`` starts a run with on ``device`` when none is given: :data:`CPU_PRESET` on
    the CPU, the paper's :data:`~mgwarp.model.presets.DEFAULT_PRESET` on a GPU."""
    return CPU_PRESET if str(device).split(":")[0] == "cpu" else DEFAULT_PRESET


@dataclasses.dataclass
class TrainConfig:
    """Settings of a training run (JSON-serialisable; saved in the run's ``config.json``).

    Attributes:
        preset: Base model preset (:func:`~mgwarp.model.get_preset`); None: :class:`ModelConfig` defaults.
        model: ModelConfig field overrides applied on top of the preset (``n_points``/``n_dof`` come from the skin
            and robot; given here they must agree).
        epochs: Number of epochs.
        steps_per_epoch: Optimiser steps per epoch; required for infinite sources, at most ``len(source)`` for
            finite ones (None: one pass over the source).
        batch_size: Samples per step of the sources the CLI builds (in-process sources bring their own); in a
            distributed run the global batch, split evenly over the processes (it must be divisible by their number).
        lr: Peak learning rate of AdamW.
        weight_decay: AdamW weight decay, applied to weight matrices only (not biases or norms).
        warmup_steps: Steps of linear warm-up from lr / warmup_steps to lr; then cosine decay to
            ``lr * min_lr_ratio`` at the last step.
        min_lr_ratio: Final learning rate as a fraction of ``lr``.
        grad_clip: Maximum global gradient norm (0: no clipping).
        amp: bf16 autocast for the training forward pass on CUDA (ignored on CPU).
        compile: Wrap the training loss in ``torch.compile`` (default mode: Inductor's fused kernels; the first
            steps compile). With ``cuda_graph`` the compiled step is captured and replayed as the eager one is.
        cuda_graph: On CUDA, replay each optimiser step (forward, backward, clipping, AdamW) from one CUDA graph
            captured after a few eager steps (:class:`GraphedTrainStep`); ignored on CPU and in distributed
            runs. Batches of another size run eagerly. On by default (8-9x the eager samples/s of
            small_5m and medium_25m on an H100, BENCHMARKS.md).
        seed: Seed of the weights, the noise injection and dropout.
        device: Torch device, e.g. ``cpu`` or ``cuda:0``.
        out_dir: Run directory.
        val_batches: Validation batches per epoch (0: all batches of a finite validation source).
        norm_batches: Training batches used to fit the input/output normaliser before training.
        checkpoint_every: Write a checkpoint (and metrics.csv, loss.png) every this many epochs, and after the last.
        keep_checkpoints: Newest checkpoints kept in ``checkpoints/``.
        data: Description of the training data (a dataset path or ``on-the-fly``); the CLI uses it on resume.
        progress: Show a progress bar of the steps (on a terminal) and one line per epoch.
        stop_by: Wall-clock time (``time.time()``) [s] by which this call should end, or None. After each epoch,
            when one more epoch as long as the last (validation and checkpoint included) would end later, the run
            writes a checkpoint and returns with ``stopped`` set; resuming goes on from there, as from any
            checkpoint. Not compared on resume.
        cudnn_benchmark: On CUDA, let cuDNN time its convolution algorithms for the step's shapes
            (``torch.backends.cudnn.benchmark``) during the run; the CNN backbone's convolutions may run faster.
            Off by default, as in PyTorch; not compared on resume.
    """

    preset: str | None = DEFAULT_PRESET
    model: dict[str, Any] = dataclasses.field(default_factory=dict)
    epochs: int = 10
    steps_per_epoch: int | None = None
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 100
    min_lr_ratio: float = 0.01
    grad_clip: float = 1.0
    amp: bool = True
    compile: bool = False
    cuda_graph: bool = True
    seed: int = 0
    device: str = "cpu"
    out_dir: str = "runs/train"
    val_batches: int = 8
    norm_batches: int = 8
    checkpoint_every: int = 1
    keep_checkpoints: int = 2
    data: str = ""
    progress: bool = True
    stop_by: float | None = None
    cudnn_benchmark: bool = False

    def __post_init__(self) -> None:
        for name, low in _INT_MINIMA.items():
            value = getattr(self, name)
            require("TrainConfig", name, value, is_int(value) and value >= low, f"an int >= {low}")
        spe = self.steps_per_epoch
        require("TrainConfig", "steps_per_epoch", spe, spe is None or (is_int(spe) and spe >= 1), "None or an int >= 1")
        for name, check, expected in (
            ("lr", lambda v: v > 0, "> 0"),
            ("weight_decay", lambda v: v >= 0, ">= 0"),
            ("grad_clip", lambda v: v >= 0, ">= 0"),
            ("min_lr_ratio", lambda v: 0 <= v <= 1, "in [0, 1]"),
        ):
            value = getattr(self, name)
            require("TrainConfig", name, value, is_real(value) and check(value), f"a number {expected}")
        for name in ("amp", "compile", "cuda_graph", "progress", "cudnn_benchmark"):
            require("TrainConfig", name, getattr(self, name), isinstance(getattr(self, name), bool), "a bool")
        stop = self.stop_by
        require("TrainConfig", "stop_by", stop, stop is None or (is_real(stop) and stop > 0), "None or a time > 0")
        if self.preset is not None and self.preset not in PRESETS:
            raise ValueError(f"TrainConfig.preset: unknown preset {self.preset!r}; valid presets: {', '.join(PRESETS)}")
        require("TrainConfig", "model", self.model, isinstance(self.model, dict), "a dict of ModelConfig overrides")
        fields = {f.name for f in dataclasses.fields(ModelConfig)}
        unknown = sorted(set(self.model) - fields)
        if unknown:
            raise ValueError(f"TrainConfig.model: unknown ModelConfig key(s) {unknown}; valid keys: {sorted(fields)}")

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict of every field (tuples become lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Builds a config from a (possibly partial) dict; unknown keys raise ``ValueError`` naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown TrainConfig key(s) {unknown}; valid keys: {sorted(names)}")
        return cls(**data)

    def model_config(self, n_points: int, n_dof: int) -> ModelConfig:
        """The resolved model config for a skin of ``n_points`` MPs and a robot of ``n_dof`` joints.

        Raises:
            ValueError: Unknown preset or override, invalid value, or sizes that disagree with the overrides.
        """
        for name, size in (("n_points", n_points), ("n_dof", n_dof)):
            if name in self.model and self.model[name] != size:
                raise ValueError(f"TrainConfig.model.{name}={self.model[name]} but the data has {name}={size}")
        base = get_preset(self.preset, n_points, n_dof) if self.preset else ModelConfig(n_points, n_dof)
        return dataclasses.replace(base, **self.model)


#: Losses of :class:`LocalTrainConfig` (``mgwarp train-local --loss``).
LOSSES = ("joint", "rel", "morph", "rel+morph")


@dataclasses.dataclass
class LocalTrainConfig:
    """Settings of one run (saved in ``train_local.json``)."""

    out: str = "runs/local"
    data: str = "local"  # local | traversal
    steps: int = 4000
    batch_size: int = 256
    lr: float = 2e-3
    weight_decay: float = 0.01
    warmup: int = 100
    loss: str = "rel"
    train_zero: bool = True
    scale_min: float = 1e-3
    scale_max: float = 0.05
    p_move: float = 1.0
    margin: float = 0.05
    states: str = "uniform"  # uniform | around (the task start pose, jittered by state_noise) | workspace
    state_noise: float = 0.4
    uniform_share: float = 0.0  # workspace: share of the pool drawn uniformly within the joint limits instead
    width: int = 256
    depth: int = 3
    encoder_hidden: int = 128
    fusion: str = "additive"
    backbone: str = "mlp"
    noise_std: float = 0.1
    input_noise_mm: float = 0.0  # observation noise on M0 in training: sigma ~ U(0, this) per pair [mm], per MP
    lambda_g: float = 1.0
    seed: int = 0
    device: str = "cpu"
    skin_seed: int = 0
    eval_every: int = 1000
    threads: int = 0
    robot: str = ""  # robot file (URDF/MJCF/USD); "": the shipped dual-arm robot
    package_dir: str = ""  # folder holding the packages the robot file's package:// URIs name ("": its own tree)
    skin_exclude: str = ""  # links without skin, comma-separated names or fnmatch patterns (Skin.sample)
    start_pose: str = ""  # JOINT=VALUE,... the robot's start pose (Robot.set_start_pose; states=around jitters it)
    clearance: bool = False  # collision-free start states and targets only (mgwarp.train.local.pair_clearance)

    #: Fields added after runs were recorded, with the value that reproduces those runs (``from_record``).
    BEFORE = {"clearance": False}

    @classmethod
    def from_record(cls, config: dict) -> LocalTrainConfig:
        """The settings of a recorded run (``train_local.json``'s ``config``): unknown keys are ignored, and a
        field the record predates takes the value that run had (``BEFORE``), not today's default."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{**cls.BEFORE, **{k: v for k, v in config.items() if k in names}})

    def __post_init__(self) -> None:
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if self.data not in ("local", "traversal"):
            raise ValueError(f"data must be local or traversal, got {self.data!r}")
        if not 0 <= self.uniform_share < 1:
            raise ValueError(f"uniform_share must lie in [0, 1), got {self.uniform_share}")
