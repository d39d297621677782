"""Benchmark MorphoGuard training throughput and inference latency for each scale preset.

The command line of :mod:`mgwarp.bench.train`, whose docstring says what is measured and how.
"""

from __future__ import annotations

import argparse
import json

import torch
import warp as wp

from mgwarp.bench import train
from mgwarp.bench.train import format_table, run
from mgwarp.model import SCALE_PRESETS


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=train.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda:0" if torch.cuda.is_available() else "cpu", help="torch device")
    parser.add_argument("--presets", nargs="+", default=list(SCALE_PRESETS), help="presets (default: the six scales)")
    parser.add_argument(
        "--source",
        choices=("synthetic", "fk", "onthefly", "dataset"),
        default="synthetic",
        help="training batches: fixed random tensors, Warp FK of random pairs, OnTheFlyPairs, or DatasetPairs of a "
        "generated 200k-pair dataset",
    )
    parser.add_argument("--batch-size", type=int, help="training batch (default 256; 8 with --quick)")
    parser.add_argument("--steps", type=int, help="timed training steps (default 10; 1 with --quick)")
    parser.add_argument("--repeats", type=int, help="timed inference calls (default 50; 3 with --quick)")
    parser.add_argument("--spacing", type=float, default=0.025, help="skin spacing of the fk/onthefly sources [m]")
    parser.add_argument("--data-batches", type=int, help="batches timed for the batch share (default 100; 5 quick)")
    parser.add_argument("--quick", action="store_true", help="tiny settings (a CPU smoke run)")
    parser.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = parser.parse_args(argv)
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    batch = args.batch_size or (8 if args.quick else 256)
    steps = args.steps or (1 if args.quick else 10)
    repeats = args.repeats or (3 if args.quick else 50)
    data_batches = args.data_batches or (5 if args.quick else 100)
    rows = run(args.presets, args.device, args.source, batch, steps, repeats, args.spacing, data_batches)
    print(format_table(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
