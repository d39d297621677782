"""Benchmark dataset generation and on-the-fly batch production.

The command line of :mod:`mgwarp.bench.data`, whose docstring says what is measured and how.
"""

from __future__ import annotations

import argparse
import json
import sys

import warp as wp

from mgwarp.bench import data
from mgwarp.bench.data import format_table, run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=data.__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="Warp device, e.g. cuda:0 (default %(default)s)")
    parser.add_argument(
        "--pairs", type=int, default=100_000, help="pairs to generate in the timed run (default %(default)s)"
    )
    parser.add_argument(
        "--traversals-per-shard",
        type=int,
        default=512,
        help="IK traversals per shard file: the batch of one generation launch (default %(default)s)",
    )
    parser.add_argument("--batch-size", type=int, default=1024, help="pairs per on-the-fly batch (default %(default)s)")
    parser.add_argument(
        "--batches", type=int, default=50, help="timed on-the-fly batches, after one warm-up (default %(default)s)"
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="also generate with this many processes (--device cpu) and compare (default %(default)s: not run)",
    )
    parser.add_argument("--json", metavar="FILE", help="also write the row as JSON")
    args = parser.parse_args(argv)
    if args.workers > 1 and args.device != "cpu":
        parser.error("--workers is for --device cpu")
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    row = run(args.device, args.pairs, args.traversals_per_shard, args.batch_size, args.batches, workers=args.workers)
    print(format_table([row]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(row, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
