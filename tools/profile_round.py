"""Where one on-the-fly training round's time goes (``OnTheFlyPairs.next_round``): host and device, and a profile.

    python tools/profile_round.py --device cuda:0                  # the CUDA default: 4096 traversals
    python tools/profile_round.py --device cpu --traversals 16 --top 15

Runs ``--rounds`` rounds (the first ones compile and warm up), timing each one's host time (until
``next_round`` returns) and its time with the device work finished; the last round runs under ``cProfile`` and
the functions with the largest cumulative time are printed. A round's cost, spread over the batches it feeds, is
what an on-the-fly training step waits for beyond a stored dataset's batch (BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time


def profile_round(device: str, traversals: int | None, rounds: int, batch_size: int, top: int) -> tuple[list, str]:
    """Time ``rounds`` rounds; returns one row per round and the cProfile table of the last one."""
    import warp as wp

    from mgwarp import Robot, Skin
    from mgwarp.data.stream import OnTheFlyPairs

    robot = Robot.default()
    source = OnTheFlyPairs(
        robot,
        Skin.sample(robot),
        batch_size,
        device=device,
        **({} if traversals is None else {"traversals": traversals}),
    )
    rows, profile = [], cProfile.Profile()
    for r in range(rounds):
        wp.synchronize_device(device)
        last = r == rounds - 1
        t0 = time.perf_counter()
        if last:
            profile.enable()
        _, pairs = source.next_round()
        host = time.perf_counter() - t0
        wp.synchronize_device(device)
        total = time.perf_counter() - t0
        if last:
            profile.disable()
        batches = len(pairs) // batch_size
        rows.append(
            {"round": r, "traversals": source.traversals, "pairs": len(pairs), "batches": batches, "host_s": host}
            | {"total_s": total, "ms_per_batch": 1e3 * total / max(batches, 1)}
        )
    text = io.StringIO()
    pstats.Stats(profile, stream=text).sort_stats("cumulative").print_stats(top)
    return rows, text.getvalue()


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
    from mgwarp.cli.common import check_device

    if args.rounds < 1 or (args.traversals is not None and args.traversals < 1):
        raise ValueError("--rounds and --traversals must be >= 1")
    rows, table = profile_round(check_device(args.device), args.traversals, args.rounds, args.batch_size, args.top)
    print("| round | traversals | pairs | batches | host [s] | with device [s] | per batch [ms] |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['round']} | {r['traversals']} | {r['pairs']:,} | {r['batches']:,} | {r['host_s']:.3f} "
            f"| {r['total_s']:.3f} | {r['ms_per_batch']:.3f} |"
        )
    print(f"\nprofile of round {rows[-1]['round']}:\n{table}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from mgwarp.cli.common import run_tool

    return run_tool(build_parser(), _run, argv)


if __name__ == "__main__":
    sys.exit(main())
