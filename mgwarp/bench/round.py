"""Where one on-the-fly training round's time goes (``OnTheFlyPairs.next_round``): host and device, and a profile.

    python tools/profile_round.py --device cuda:0                  # the CUDA default: 4096 traversals
    python tools/profile_round.py --device cpu --traversals 16 --top 15

Runs ``--rounds`` rounds (the first ones compile and warm up), timing each one's host time (until
``next_round`` returns) and its time with the device work finished; the last round runs under ``cProfile`` and
the functions with the largest cumulative time are printed. A round's cost, spread over the batches it feeds, is
what an on-the-fly training step waits for beyond a stored dataset's batch (BENCHMARKS.md).
"""

from __future__ import annotations

import cProfile
import io
import pstats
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


def format_rounds(rows: list[dict]) -> str:
    """:func:`profile_round`'s rows as a Markdown table."""
    lines = [
        "| round | traversals | pairs | batches | host [s] | with device [s] | per batch [ms] |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['round']} | {r['traversals']} | {r['pairs']:,} | {r['batches']:,} | {r['host_s']:.3f} "
            f"| {r['total_s']:.3f} | {r['ms_per_batch']:.3f} |"
        )
    return "\n".join(lines)
