"""Where one on-the-fly training round's time goes: the command line of :mod:`mgwarp.bench.round`.

python tools/profile_round.py --device cuda:0                  # the CUDA default: 4096 traversals
python tools/profile_round.py --device cpu --traversals 16 --top 15
"""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Time and profile one on-the-fly training round (OnTheFlyPairs.next_round).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: python tools/profile_round.py --device cpu --traversals 16",
    )
    p.add_argument("--device", default="cpu", help="Warp device (default %(default)s)")
    p.add_argument("--traversals", type=int, help="traversals per round (default: the source's, 4096 on CUDA)")
    p.add_argument("--rounds", type=int, default=3, help="rounds, the last one profiled (default %(default)s)")
    p.add_argument("--batch-size", type=int, default=256, help="(default %(default)s)")
    p.add_argument("--top", type=int, default=28, help="profile rows to print (default %(default)s)")
    return p


def _run(args: argparse.Namespace) -> int:
    from mgwarp.bench.round import format_rounds, profile_round
    from mgwarp.cli.common import check_device

    if args.rounds < 1 or (args.traversals is not None and args.traversals < 1):
        raise ValueError("--rounds and --traversals must be >= 1")
    rows, table = profile_round(check_device(args.device), args.traversals, args.rounds, args.batch_size, args.top)
    print(format_rounds(rows))
    print(f"\nprofile of round {rows[-1]['round']}:\n{table}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from mgwarp.cli.common import run_tool

    return run_tool(build_parser(), _run, argv)


if __name__ == "__main__":
    sys.exit(main())
