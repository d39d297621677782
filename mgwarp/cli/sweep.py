"""``mgwarp sweep``: the paper's model-recommendation studies (:mod:`mgwarp.studies`), one command each."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

from ..studies.config import MODES, SweepConfig
from ..studies.definitions import STUDIES

SYNOPSIS = ("mgwarp sweep STUDY [--tiny]         the paper's backbone, scale or fusion study, resumable",)


def cmd_sweep(args: argparse.Namespace) -> int:
    """Runs one study (or, with ``--estimate``, tells what is left of it); returns the exit code (1 with a message
    for invalid settings or data)."""
    try:
        settings = SweepConfig(
            **{f.name: getattr(args, f.name) for f in dataclasses.fields(SweepConfig) if hasattr(args, f.name)}
        ).resolved()
    except ValueError as exc:  # a usage error, as argparse reports one
        print(f"mgwarp sweep {args.study}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    import torch
    import warp as wp

    from ..studies import runs, sweep

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    threads = torch.get_num_threads()
    torch.set_num_threads(settings.threads or threads)
    try:
        if args.estimate:
            print(runs.estimate(settings))
            return 0
        return sweep.run_pool(settings) if settings.devices else sweep.run_study(settings)
    except (ValueError, FileNotFoundError) as exc:
        print(f"mgwarp sweep: error: {exc}", file=sys.stderr)
        return 1
    finally:
        torch.set_num_threads(threads)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Registers ``sweep {backbone,scale,fusion} [options]`` on the ``mgwarp`` command's subparsers."""
    tiny, full = MODES["tiny"], MODES["full"]

    def both(key: str) -> str:
        return f"tiny {tiny[key]}, full {full[key]}"

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--tiny",
        action="store_true",
        help="CPU sweep in minutes: tiny generated data, widths / 16, GNN k-NN 4, short runs",
    )
    common.add_argument("--seeds", type=int, metavar="N", help=f"seeds 0..N-1 per variant ({both('seeds')})")
    common.add_argument(
        "--only-seeds",
        type=int,
        nargs="+",
        metavar="S",
        help="train only these of the seeds 0..N-1 (default: all), e.g. to share a study between machines and "
        "merge the run folders; the tables list every finished run",
    )
    common.add_argument("--epochs", type=int, metavar="E", help=f"epochs per run ({both('epochs')})")
    common.add_argument(
        "--steps-per-epoch",
        type=int,
        metavar="N",
        help=f"optimiser steps per epoch, 0 = one pass over the data ({both('steps_per_epoch')})",
    )
    common.add_argument("--batch-size", type=int, metavar="N", help=f"samples per batch ({both('batch_size')})")
    common.add_argument("--lr", type=float, metavar="X", help=f"peak AdamW learning rate ({both('lr')})")
    common.add_argument("--warmup-steps", type=int, metavar="N", help=f"linear warm-up steps ({both('warmup_steps')})")
    common.add_argument("--shrink", type=int, metavar="F", help=f"divide every width by F ({both('shrink')})")
    common.add_argument(
        "--knn", type=int, metavar="K", help="neighbours of the GNN's k-NN graph (tiny 4, full: the preset's 16)"
    )
    common.add_argument(
        "--checkpoint-every", type=int, metavar="N", help=f"epochs between checkpoints ({both('checkpoint_every')})"
    )
    common.add_argument("--data", metavar="DIR", help="dataset folder (default: generated into OUT/data[-tiny])")
    common.add_argument(
        "--pairs", type=int, metavar="N", help=f"pairs of the generated dataset without --data ({both('pairs')})"
    )
    common.add_argument(
        "--data-device", default="cpu", help="Warp device generating the data without --data (default %(default)s)"
    )
    common.add_argument(
        "--data-workers",
        type=int,
        default=min(16, os.cpu_count() or 1),
        metavar="N",
        help="processes generating the data on the CPU (default: the cores, at most 16: %(default)s)",
    )
    common.add_argument(
        "--skin-spacing",
        type=float,
        metavar="M",
        help="MP spacing [m] of the generated dataset's skin (tiny 0.08, full: the default skin's 0.025)",
    )
    common.add_argument(
        "--data-only",
        action="store_true",
        help="generate (or finish) the dataset, print its hash and stop: e.g. in the background before training",
    )
    common.add_argument(
        "--estimate",
        action="store_true",
        help="print what is left of the study in OUT and the training time it would take at the rates its runs "
        "measured, from the run folders alone (no data, no training)",
    )
    common.add_argument(
        "--bench",
        metavar="FILE",
        help="with --estimate: step times of variants not yet measured, from tools/bench_backbones.py --json FILE",
    )
    common.add_argument("--out", default="runs/sweep", metavar="OUT", help="output folder (default %(default)s)")
    common.add_argument("--device", default="cpu", help="torch/Warp device, e.g. cuda:0 (default %(default)s)")
    common.add_argument(
        "--devices",
        nargs="+",
        metavar="D",
        help="train on several devices at once, one worker process each, sharing the runs (e.g. cuda:0 cuda:1, "
        "or 'all': every CUDA device); the data is made first, the tables at the end",
    )
    common.add_argument(
        "--threads",
        type=int,
        metavar="N",
        help="torch CPU threads (tiny 1: robust on shared cores; full: torch's default)",
    )
    common.add_argument(
        "--max-minutes",
        type=float,
        metavar="M",
        help="stop after the run in progress once M minutes have passed (re-run to continue)",
    )
    common.add_argument(
        "--cudnn-benchmark",
        action="store_true",
        help="let cuDNN time its convolution algorithms on CUDA (the CNN's step; not compared with finished runs)",
    )
    common.add_argument(
        "--time-limit",
        type=float,
        metavar="S",
        help="end within S seconds of the start: a run stops after the last epoch that fits, checkpointed, and "
        "the next call resumes it (default: no limit)",
    )
    common.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=True, help="per-epoch lines of each run"
    )
    common.add_argument(
        "--cuda-graph",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="replay each training step from a CUDA graph on CUDA (mgwarp train --cuda-graph; default on)",
    )
    common.add_argument(
        "--compile",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="torch.compile each run's training loss (mgwarp train --compile; default off): the same model, "
        "fused kernels; with --cuda-graph the compiled step is captured",
    )

    parser = subparsers.add_parser(
        "sweep",
        help="the paper's model-recommendation studies (backbone, scale, fusion), resumable",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Model-recommendation sweeps of the paper (backbone, scale, fusion): every variant x seed "
        "trained, resumable across sessions, tables (Markdown, CSV) and loss curves (PNG) per study.",
        epilog="examples:\n"
        "  mgwarp sweep backbone --tiny\n"
        "  mgwarp sweep scale --data data/pairs --device cuda:0 --max-minutes 20\n"
        "  mgwarp sweep fusion --help",
    )
    sub = parser.add_subparsers(dest="study", required=True, metavar="{backbone,scale,fusion}")
    parser.set_defaults(func=cmd_sweep)
    for study in STUDIES.values():
        names = [v.name for v in study.variants]
        study_parser = sub.add_parser(
            study.name,
            parents=[common],
            help=study.title,
            description=f"{study.title}. Variants: {', '.join(names)}. Runs in OUT/{study.name}/<variant>/seed<k>/; "
            f"table.md, table.csv, runs.csv and curves.png in OUT/{study.name}/.",
        )
        study_parser.add_argument(
            "--variants",
            nargs="+",
            choices=names,
            metavar="NAME",
            help=f"train only these variants (default: all of {', '.join(names)}); the tables list every variant "
            "and its finished runs",
        )
