"""Benchmark dataset generation (pairs/s, IK traversals written as shards) and on-the-fly batch production.

python tools/bench_data.py [--device cuda:0] [--pairs 1300000] [--traversals-per-shard 4096]
python tools/bench_data.py --workers 16 --traversals-per-shard 128   # CPU: one process and 16 side by side
"""

from __future__ import annotations

import tempfile
import time

from mgwarp import Robot, Skin
from mgwarp.bench import util
from mgwarp.data.store import generate_dataset
from mgwarp.data.stream import OnTheFlyPairs

TARGET_PAIRS = 1_300_000


def run(
    device: str,
    pairs: int,
    traversals_per_shard: int,
    batch_size: int,
    batches: int,
    robot: Robot | None = None,
    skin: Skin | None = None,
    workers: int = 1,
) -> dict:
    """Dataset generation of ``pairs`` pairs (shards written to a temporary folder) and on-the-fly batch rate.

    Generation is one run after a small warm-up dataset (kernels compiled), timed with the synchronised wall
    clock: it mixes host work (path planning, shard writes) and device work. On-the-fly: ``batches`` pulls after
    one warm-up pull, synchronised at the end. With ``workers > 1`` (CPU), the same dataset is generated again by
    that many processes (``generate_dataset(workers=)``, spawn and start-up included) and compared.
    """
    robot = robot or Robot.default()
    skin = skin or Skin.sample(robot)
    with tempfile.TemporaryDirectory() as warm:
        generate_dataset(warm, 2000, robot, skin, traversals_per_shard=8, device=device, progress=False)
    util.log(f"data: generating {pairs} pairs, {traversals_per_shard} traversals per shard")
    with tempfile.TemporaryDirectory() as out:
        util.synchronize(device)
        t0 = time.perf_counter()
        manifest = generate_dataset(
            out, pairs, robot, skin, traversals_per_shard=traversals_per_shard, device=device, progress=False
        )
        util.synchronize(device)
        t_gen = time.perf_counter() - t0
    n_states = sum(s["n_traversals"] for s in manifest["shards"]) * manifest["config"]["traversal"]["steps"]
    t_workers = None
    if workers > 1:
        util.log(f"data: the same {pairs} pairs with {workers} worker processes")
        with tempfile.TemporaryDirectory() as out:
            t0 = time.perf_counter()
            again = generate_dataset(
                out, pairs, robot, skin, traversals_per_shard=traversals_per_shard, progress=False, workers=workers
            )
            t_workers = time.perf_counter() - t0
        if [s["sha256"] for s in again["shards"]] != [s["sha256"] for s in manifest["shards"]]:
            raise RuntimeError("the worker processes wrote other shards than one process")
    util.log(f"data: {batches} on-the-fly batches of {batch_size}")
    source = iter(OnTheFlyPairs(robot, skin, batch_size, device=device, traversals=256))
    next(source)
    util.synchronize(device)
    t0 = time.perf_counter()
    for _ in range(batches):
        batch = next(source)
    util.synchronize(device)
    _ = batch.m0.sum().item()
    t_fly = time.perf_counter() - t0
    return {
        "device": device,
        "n_points": skin.n_points,
        "pairs": pairs,
        "states": n_states,
        "shards": len(manifest["shards"]),
        "traversals_per_shard": traversals_per_shard,
        "generate_s": t_gen,
        "pairs_per_s": pairs / t_gen,
        "projected_s_for_1.3M": TARGET_PAIRS / (pairs / t_gen),
        "workers": workers,
        "workers_generate_s": t_workers,
        "workers_speedup": None if t_workers is None else t_gen / t_workers,
        "onthefly_batch_size": batch_size,
        "onthefly_batches": batches,
        "onthefly_batches_per_s": batches / t_fly,
        "onthefly_pairs_per_s": batches * batch_size / t_fly,
        "clock": "perf_counter (synchronised), one generation run after a warm-up",
    }


def format_table(rows: list[dict]) -> str:
    """Markdown table of :func:`run` rows."""
    head = ["device", "MPs", "pairs", "shards", "generate [s]", "pairs/s", "1.3M pairs [s]"]
    head += ["on-the-fly pairs/s (batch)", "N processes: generate [s] (speed-up)"]
    body = [
        [
            r["device"],
            r["n_points"],
            r["pairs"],
            r.get("shards", "—"),
            f"{r['generate_s']:.1f}",
            f"{r['pairs_per_s']:.0f}",
            f"{r['projected_s_for_1.3M']:.1f}" + ("" if r["pairs"] == TARGET_PAIRS else " (projected)"),
            f"{r['onthefly_pairs_per_s']:.0f} ({r['onthefly_batch_size']})",
            "—"
            if r.get("workers_generate_s") is None
            else f"{r['workers']}: {r['workers_generate_s']:.1f} ({r['workers_speedup']:.2f}x)",
        ]
        for r in rows
    ]
    return util.markdown_table(head, body)
