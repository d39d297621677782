"""``mgwarp train`` (MorphoGuard on dataset shards or on-the-fly pairs, checkpoints, resume, torchrun) and
``mgwarp train-local`` (the learned controller's model on short local moves)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

from ..model.presets import DEFAULT_PRESET
from ..train.config import (
    CPU_PRESET,
    DISTRIBUTED_BACKENDS,
    LOSSES,
    ON_THE_FLY_STEPS_PER_EPOCH,
    LocalTrainConfig,
    TrainConfig,
    default_preset,
)

SYNOPSIS = (
    "mgwarp train --data DIR | --on-the-fly   train MorphoGuard (checkpoints, --resume)",
    "mgwarp train-local --out DIR        train the learned controller's model on short local moves",
)

LOCAL_DESCRIPTION = """Train a MorphoGuard f(M0, dM) -> dq on the query the learned controller asks at run time: i.i.d.
moves of 1 mm to a few cm of the MPs around configurations within the joint limits (--data local), or, for
comparison, on the traversal pairs of `mgwarp train --on-the-fly` (--data traversal). The run folder gets
model.safetensors, skin.npz, train_local.json (these settings and the metrics) and metrics.csv; validation is on
fresh configurations no training pair started from.

example (the shipped model, mgwarp/assets/learned_small.json):
  mgwarp train-local --out runs/I_workspace_rel_5k --states workspace --loss rel --steps 5000 \\
      --batch-size 128 --eval-every 2500 --threads 1"""

#: ``mgwarp train-local`` help of each LocalTrainConfig field.
LOCAL_HELP = {
    "out": "run folder",
    "data": "local (i.i.d. local moves) or traversal (on-the-fly traversal pairs)",
    "steps": "optimiser steps",
    "batch_size": "pairs per step",
    "lr": "peak AdamW learning rate",
    "weight_decay": "AdamW weight decay (weight matrices only)",
    "warmup": "linear warm-up steps before the cosine decay",
    "loss": "joint, rel (per-pair relative), morph (MP error through the torch FK) or rel+morph",
    "train_zero": "train with the structural zero f(M0, dM) - f(M0, 0), as the controller uses the model",
    "scale_min": "smallest move of the MPs [m]",
    "scale_max": "largest move of the MPs [m]",
    "p_move": "share of the joints moved per pair",
    "margin": "distance of the start configurations from the joint limits [rad]",
    "states": "start states: uniform, around (the tasks' start pose, jittered) or workspace (hands over the table)",
    "state_noise": "jitter of --states around [rad]",
    "uniform_share": "--states workspace: share of the pool drawn uniformly within the joint limits instead",
    "width": "MLP width",
    "depth": "residual blocks",
    "encoder_hidden": "hidden width of the M0/dM encoders",
    "fusion": "fusion of the two encodings",
    "backbone": "backbone",
    "noise_std": "noise injection of the paper's noise-estimation loss (0: off)",
    "input_noise_mm": "observation noise on M0 in training: sigma ~ U(0, this) per pair [mm]",
    "lambda_g": "weight of the noise-estimation loss",
    "seed": "seed of weights, pairs and noise",
    "device": "torch and Warp device",
    "skin_seed": "seed of the sampled default skin",
    "eval_every": "steps between validations",
    "threads": "torch CPU threads (0: torch's default)",
    "robot": "robot file (URDF/MJCF/USD; empty: the shipped dual-arm robot)",
    "package_dir": "folder holding the packages the robot file's package:// URIs name",
    "skin_exclude": "links without skin: names or fnmatch patterns, comma-separated (e.g. 'pedestal,head_*')",
    "start_pose": "the robot's start pose, JOINT=VALUE comma-separated [rad or m] (--states around jitters it)",
    "clearance": "collision-free data: start states and targets with no self-contact and (shipped robot) no MP in "
    "the table (off by default: 15-30%% slower per step, and a worse model at the shipped budget; RESULTS.md)",
}

#: ``mgwarp train-local`` options with a fixed set of values.
LOCAL_CHOICES = {"loss": LOSSES, "data": ("local", "traversal"), "states": ("uniform", "around", "workspace")}

#: CLI options that map one-to-one onto TrainConfig fields.
_ARG_FIELDS = tuple(
    "epochs steps_per_epoch batch_size lr weight_decay warmup_steps min_lr_ratio grad_clip amp compile cuda_graph seed "
    "device "
    "val_batches norm_batches checkpoint_every keep_checkpoints progress cudnn_benchmark".split()
)
_LAUNCH = "torchrun --nproc-per-node N -m mgwarp.cli train --distributed ..."


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig of ``mgwarp train`` arguments; with ``--resume``, the saved run's config updated by the
    options given explicitly."""
    from ..model import CheckpointError
    from ..train import read_json

    saved = Path(args.out) / "config.json"
    data = None
    if args.data or args.on_the_fly:
        data = "on-the-fly" if args.on_the_fly else str(Path(args.data).resolve())
    if args.resume and saved.is_file():
        base = TrainConfig.from_dict(read_json(saved, "run config")["train"])
        base = dataclasses.replace(base, stop_by=None)  # an earlier call's time limit is not this call's
        if data is not None and base.data and data != base.data:
            raise CheckpointError(
                f"{saved}: the data differ from the saved run: saved {base.data!r}, now {data!r}; resume without "
                "--data/--on-the-fly to continue on the saved run's data, or give a new --out"
            )
    elif args.resume and data is None:
        raise ValueError(f"no run to resume in {args.out} (no config.json); start one with --data DIR or --on-the-fly")
    else:
        base = TrainConfig()
    changes: dict[str, Any] = {k: getattr(args, k) for k in _ARG_FIELDS if getattr(args, k) is not None}
    changes["out_dir"] = args.out
    if args.time_limit is not None:
        if not args.time_limit > 0:
            raise ValueError(f"--time-limit must be > 0 seconds, got {args.time_limit:g}")
        changes["stop_by"] = time.time() + args.time_limit
    if data is not None:
        changes["data"] = data
    if args.config:
        overrides = read_json(Path(args.config), "model config")
        changes["preset"] = overrides.pop("preset", None)
        changes["model"] = overrides
    if args.preset:
        changes["preset"] = args.preset
    config = dataclasses.replace(base, **changes)
    if not config.data:
        raise ValueError("give the training data: --data DIR or --on-the-fly")
    if _defaults_preset(args):
        config = dataclasses.replace(config, preset=default_preset(config.device))
    if config.data == "on-the-fly" and config.steps_per_epoch is None:
        config = dataclasses.replace(config, steps_per_epoch=ON_THE_FLY_STEPS_PER_EPOCH)
    return config


def _defaults_preset(args: argparse.Namespace) -> bool:
    """Whether ``mgwarp train`` picks the model preset for the device: a new run with neither --preset nor
    --config."""
    resumed = args.resume and (Path(args.out) / "config.json").is_file()
    return not (args.preset or args.config or resumed)


def cmd_train(args: argparse.Namespace) -> int:
    """``mgwarp train``; with ``--distributed``, one process of a torchrun job."""
    from ..train import init_distributed, per_rank_batch_size, torchrun_env

    env = torchrun_env()
    if not args.distributed:
        if env is not None and env[2] > 1:
            raise ValueError(
                f"started by torchrun with WORLD_SIZE={env[2]} but without --distributed: every process would train "
                f"alone into the same run directory; add --distributed ({_LAUNCH})"
            )
        if args.backend:
            raise ValueError("--backend applies to --distributed only")
        return _train_from_args(args, config_from_args(args))
    if env is None:
        raise ValueError(f"--distributed needs the environment torchrun sets (RANK, LOCAL_RANK, WORLD_SIZE): {_LAUNCH}")
    config = config_from_args(args)
    per_rank_batch_size(config.batch_size, env[2])  # fails before the rendezvous
    with init_distributed(config.device, args.backend) as ctx:
        return _train_from_args(args, dataclasses.replace(config, device=ctx.device), ctx)


def _train_from_args(args: argparse.Namespace, config: TrainConfig, ctx=None) -> int:
    """Opens the sources of ``config.data``, trains (this rank's part, in a ``DistributedContext`` ``ctx``) and
    prints the summary."""
    from ..model import check_run_skin, run_skin_path
    from ..skin import SkinError
    from ..train import METRIC_COLUMNS, format_metrics_table, open_sources, train

    skin_path = args.skin
    if config.data == "on-the-fly" and skin_path is None and args.resume:
        skin_path = run_skin_path(args.out)
    common = (config.data, config.batch_size, config.device, config.seed, skin_path)
    if config.data != "on-the-fly" and (ctx is None or ctx.rank == 0):
        from ..data.store import incomplete_warning, read_manifest

        warning = incomplete_warning(read_manifest(config.data), config.data)
        if warning:
            print(f"mgwarp train: {warning}", file=sys.stderr)
    if ctx is None:
        train_src, val_src, robot, skin = open_sources(*common)
    else:
        train_src, val_src, robot, skin = open_sources(*common, rank=ctx.rank, world_size=ctx.world_size)
    if args.resume:
        try:
            check_run_skin(args.out, skin)
        except SkinError as exc:
            raise SkinError(f"{Path(args.out) / 'config.json'}: the data differ from the saved run: {exc}") from exc
    if _defaults_preset(args) and (ctx is None or ctx.rank == 0):
        other = DEFAULT_PRESET if config.preset == CPU_PRESET else CPU_PRESET
        print(
            f"mgwarp train: model preset {config.preset}, the default on {config.device} ({other} on the "
            f"{'GPU' if other == DEFAULT_PRESET else 'CPU'}; --preset NAME for another)",
            flush=True,
        )
    summary = train(config, train_src, val_src, robot, skin, resume=args.resume)
    if ctx is not None and ctx.rank != 0:
        return 0
    if ctx is not None:
        per_rank = config.batch_size // ctx.world_size
        print(f"{ctx.world_size} processes ({ctx.backend}), {per_rank} samples per process and step")
    final = summary["final"]
    print(f"run {summary['run_dir']}: {summary['epochs']} epochs, {summary['steps']} steps")
    if final is not None:
        print(format_metrics_table({k: final[k] for k in METRIC_COLUMNS if final[k] is not None}, "last epoch"))
    print(f"checkpoint: {summary['checkpoint']}")
    return 0


def cmd_train_local(args: argparse.Namespace) -> int:
    """``mgwarp train-local``."""
    from ..train.local import train_local

    train_local(LocalTrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(LocalTrainConfig)}))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """``train`` and ``train-local``; errors are raised as ValueError / FileNotFoundError."""
    d = TrainConfig()
    raw = argparse.RawDescriptionHelpFormatter
    p = subparsers.add_parser(
        "train",
        help="train a MorphoGuard model",
        formatter_class=raw,
        description="Train a MorphoGuard model on dataset shards or on pairs generated on the fly, writing a run\n"
        "directory (config.json, metrics.csv, loss.png, checkpoints/).",
        epilog="examples:\n"
        "  mgwarp train --preset small_5m --data data/pairs --epochs 20 --out runs/small\n"
        "  mgwarp train --on-the-fly --steps-per-epoch 500 --device cuda:0 --out runs/otf\n"
        "  mgwarp train --out runs/small --resume      # continue with the saved settings\n"
        "  torchrun --nproc-per-node 4 -m mgwarp.cli train --distributed --data data/pairs --device cuda \\\n"
        "      --batch-size 1024 --out runs/ddp         # 4 GPUs, 256 samples per GPU and step",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--data", metavar="DIR", help="dataset folder (shards + manifest; train and val splits)")
    src.add_argument("--on-the-fly", action="store_true", help="generate pairs with Warp IK (shipped robot)")
    p.add_argument(
        "--skin", metavar="FILE", help="skin .npz for --on-the-fly (default: the run's on resume, else sampled)"
    )
    p.add_argument(
        "--preset",
        metavar="NAME",
        help=f"model preset (default for a new run: {CPU_PRESET} on the CPU, the paper's {DEFAULT_PRESET} on a GPU; "
        "`mgwarp model list` shows them)",
    )
    p.add_argument("--config", metavar="FILE.json", help="model config overrides as JSON (may name a base 'preset')")
    p.add_argument("--out", default=d.out_dir, metavar="DIR", help="run directory (default %(default)s)")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint of --out")
    p.add_argument(
        "--time-limit",
        type=float,
        metavar="S",
        help="end within S seconds: stop after the last epoch that fits, checkpointed; --resume continues "
        "(default: no limit)",
    )
    p.add_argument("--epochs", type=int, metavar="N", help=f"epochs (default {d.epochs})")
    p.add_argument(
        "--steps-per-epoch",
        type=int,
        metavar="N",
        help=f"steps per epoch (default: one pass; {ON_THE_FLY_STEPS_PER_EPOCH} on the fly)",
    )
    p.add_argument(
        "--batch-size",
        type=int,
        metavar="N",
        help=f"samples per step, the global batch with --distributed (split evenly; default {d.batch_size})",
    )
    p.add_argument("--lr", type=float, metavar="X", help=f"peak AdamW learning rate (default {d.lr})")
    p.add_argument("--weight-decay", type=float, metavar="X", help=f"AdamW weight decay (default {d.weight_decay})")
    p.add_argument(
        "--warmup-steps",
        type=int,
        metavar="N",
        help=f"linear warm-up steps before the cosine decay (default {d.warmup_steps})",
    )
    p.add_argument("--min-lr-ratio", type=float, metavar="X", help=f"final lr / peak lr (default {d.min_lr_ratio})")
    p.add_argument("--grad-clip", type=float, metavar="X", help=f"max gradient norm, 0 = off (default {d.grad_clip})")
    p.add_argument("--amp", action=argparse.BooleanOptionalAction, help="bf16 autocast on CUDA (default on)")
    p.add_argument(
        "--cudnn-benchmark",
        action=argparse.BooleanOptionalAction,
        help="let cuDNN time its convolution algorithms on CUDA (default off)",
    )
    p.add_argument(
        "--compile",
        action=argparse.BooleanOptionalAction,
        help="torch.compile the loss (default off; on CUDA the compiled step is captured in the CUDA graph)",
    )
    p.add_argument(
        "--cuda-graph",
        action=argparse.BooleanOptionalAction,
        help="on CUDA, replay each optimiser step from one captured CUDA graph (default on; no effect on CPU or "
        "with --distributed)",
    )
    p.add_argument("--seed", type=int, metavar="N", help=f"seed of weights, noise and data order (default {d.seed})")
    p.add_argument("--device", metavar="DEV", help=f"torch device, e.g. cuda:0 (default {d.device})")
    p.add_argument(
        "--val-batches", type=int, metavar="N", help=f"validation batches per epoch, 0 = all (default {d.val_batches})"
    )
    p.add_argument(
        "--norm-batches", type=int, metavar="N", help=f"batches to fit the normaliser on (default {d.norm_batches})"
    )
    p.add_argument(
        "--checkpoint-every", type=int, metavar="N", help=f"epochs between checkpoints (default {d.checkpoint_every})"
    )
    p.add_argument("--keep-checkpoints", type=int, metavar="N", help=f"checkpoints kept (default {d.keep_checkpoints})")
    p.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, help="progress bar and epoch lines (default on)"
    )
    p.add_argument(
        "--distributed",
        action="store_true",
        help="one process of a torchrun job: DistributedDataParallel on cuda:LOCAL_RANK (or the CPU), data "
        "sharded by rank, rank 0 writes the run",
    )
    p.add_argument(
        "--backend",
        choices=DISTRIBUTED_BACKENDS,
        help="torch.distributed backend (default: nccl on CUDA, gloo on the CPU)",
    )
    p.set_defaults(func=cmd_train)

    local = subparsers.add_parser(
        "train-local",
        help="train the learned controller's model on short local moves",
        description=LOCAL_DESCRIPTION,
        formatter_class=raw,
    )
    for field in dataclasses.fields(LocalTrainConfig):
        flag = "--" + field.name.replace("_", "-")
        text = f"{LOCAL_HELP.get(field.name, '')} (default %(default)s)".lstrip()
        if field.type in ("bool", bool):
            local.add_argument(flag, action=argparse.BooleanOptionalAction, default=field.default, help=text)
        else:
            kind = {"int": int, "float": float, "str": str}[field.type if isinstance(field.type, str) else "str"]
            choices = LOCAL_CHOICES.get(field.name)
            local.add_argument(flag, type=kind, default=field.default, choices=choices, help=text)
    local.set_defaults(func=cmd_train_local)
