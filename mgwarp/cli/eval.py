"""``mgwarp eval``: loss, joint error and morphology error of a trained model on a split."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..train.config import ON_THE_FLY_EVAL_BATCHES, TrainConfig
from .common import int_at_least

SYNOPSIS = ("mgwarp eval CKPT --data DIR         metrics on a split (loss, joint error, morphology error)",)


def cmd_eval(args: argparse.Namespace) -> int:
    """``mgwarp eval``."""
    from ..fileio import write_text_atomic
    from ..model import run_skin_path
    from ..train import evaluate, format_metrics_table, open_sources

    if bool(args.data) == bool(args.on_the_fly):
        raise ValueError("give the evaluation data: --data DIR or --on-the-fly")
    data = "on-the-fly" if args.on_the_fly else args.data
    skin_path = args.skin or (run_skin_path(args.checkpoint) if args.on_the_fly else None)
    source, _, robot, skin = open_sources(data, args.batch_size, args.device, args.seed, skin_path, split=args.split)
    max_batches = args.batches or (ON_THE_FLY_EVAL_BATCHES if args.on_the_fly else None)
    metrics = evaluate(args.checkpoint, source, robot, skin, args.device, max_batches, progress=True)
    title = "on-the-fly" if args.on_the_fly else f"{Path(args.data).name} / {args.split}"
    print(format_metrics_table(metrics, title))
    if args.json:
        write_text_atomic(Path(args.json), json.dumps(metrics, indent=1))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    e = subparsers.add_parser(
        "eval",
        help="evaluate a trained model",
        description="Loss, joint error [deg] and morphology error [mm] of a model, as a Markdown table.",
    )
    e.add_argument("checkpoint", metavar="CKPT", help="model .safetensors, checkpoint folder or run directory")
    src = e.add_mutually_exclusive_group()
    src.add_argument("--data", metavar="DIR", help="dataset folder")
    src.add_argument("--on-the-fly", action="store_true", help="generate pairs with Warp IK (shipped robot)")
    e.add_argument("--split", default="test", help="dataset split (default %(default)s)")
    e.add_argument("--skin", metavar="FILE", help="skin .npz for --on-the-fly (default: the run's skin.npz)")
    e.add_argument(
        "--batches",
        type=int_at_least(0),
        default=0,
        help=f"batches to evaluate, 0 = all ({ON_THE_FLY_EVAL_BATCHES} on the fly)",
    )
    batch = TrainConfig().batch_size
    e.add_argument("--batch-size", type=int, default=batch, help="samples per batch (default %(default)s)")
    e.add_argument("--device", default="cpu", help="torch device (default %(default)s)")
    e.add_argument("--seed", type=int, default=12345, help="seed of the on-the-fly pairs (default %(default)s)")
    e.add_argument("--json", metavar="FILE", help="also write the metrics as JSON")
    e.set_defaults(func=cmd_eval)
