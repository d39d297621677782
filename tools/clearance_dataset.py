"""Share of self-colliding and table-penetrating states in freshly generated traversals (issue 44's data check).

    python tools/clearance_dataset.py                       # 256 default traversals, seed 0 (shard 0 of a dataset)
    python tools/clearance_dataset.py --clearance           # the same traversals with TraversalConfig(clearance=True)

The traversals are those of ``mgwarp.data.traversal.run_traversals`` (ids ``0 .. n-1``, so the states of the
first shard of ``mgwarp data`` with that seed and 256 traversals per shard); every recorded state's morphology is
measured with ``mgwarp.collision.run_clearance`` (MP spheres of 10 mm radius, the pairs of links at least 3
movable joints apart checked at the tasks' start pose, the scene's default table). Prints a JSON summary and
writes it to ``--out`` if given.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def measure(
    n: int, seed: int, clearance: bool, steps: int, margin: float, weight: float, ik: bool = True, hold: bool = False
) -> dict:
    from mgwarp import Robot, Skin
    from mgwarp.collision import Table, run_clearance, self_contact_pairs
    from mgwarp.control.tasks import default_q0
    from mgwarp.data.traversal import TraversalConfig, run_traversals
    from mgwarp.kinematics import Kinematics

    robot = Robot.default()
    skin = Skin.sample(robot)
    config = TraversalConfig(
        steps=steps,
        clearance=clearance,
        clearance_margin=margin,
        clearance_weight=weight,
        clearance_ik=ik,
        hold_pinned=hold,
    )
    t0 = time.perf_counter()
    batch = run_traversals(robot, skin, np.arange(n), config, seed)
    wall = time.perf_counter() - t0
    q = batch.q.numpy()  # (steps, n, n_dof)
    err = batch.tracking_error.numpy()
    pairs = self_contact_pairs(robot, skin, q_start=default_q0(robot))
    kin = Kinematics(robot, skin)
    flat = q.reshape(-1, robot.dof_count)
    self_contacts, depth, closest = [], [], []
    for i in range(0, len(flat), 4096):
        r = run_clearance(kin.points(flat[i : i + 4096]), skin, pairs, Table())
        self_contacts.append(r.self_contacts)
        depth.append(r.table_depth)
        closest.append(r.closest_pair)
    sc = np.concatenate(self_contacts).reshape(q.shape[:2])
    td = np.concatenate(depth).reshape(q.shape[:2])
    cp = np.concatenate(closest).reshape(q.shape[:2])
    colliding = sc > 0
    table = td > 0
    either = colliding | table
    names, counts = np.unique(cp[colliding], return_counts=True)
    return {
        "traversals": n,
        "steps": steps,
        "seed": seed,
        "clearance": clearance,
        "clearance_margin": margin if clearance else None,
        "clearance_weight": weight if clearance else None,
        "clearance_ik": ik if clearance else None,
        "hold_pinned": hold,
        "states": int(q.shape[0] * q.shape[1]),
        "self_contact_share": float(colliding.mean()),
        "table_share": float(table.mean()),
        "table_share_over_1mm": float((td > 1e-3).mean()),
        "either_share": float(either.mean()),
        "traversals_with_self_contact": int(colliding.any(axis=0).sum()),
        "traversals_with_table": int(table.any(axis=0).sum()),
        "table_depth_p99_mm": float(1e3 * np.percentile(td, 99)),
        "table_depth_max_mm": float(1e3 * td.max()),
        "closest_pairs_in_contact": {
            pairs.label(int(i)): int(c) for i, c in sorted(zip(names, counts, strict=True), key=lambda x: -x[1])[:8]
        },
        "tracking_error_median_mm": float(1e3 * np.median(err)),
        "tracking_error_p95_mm": float(1e3 * np.percentile(err, 95)),
        "tracking_error_p99_mm": float(1e3 * np.percentile(err, 99)),
        "traversal_wall_s": wall,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=256, help="traversals")
    p.add_argument("--steps", type=int, default=400, help="states per traversal")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clearance", action="store_true", help="TraversalConfig(clearance=True)")
    p.add_argument("--margin", type=float, default=0.025)
    p.add_argument("--weight", type=float, default=50.0)
    p.add_argument("--no-ik", action="store_true", help="clearance: waypoint selection only, no IK term")
    p.add_argument("--hold-pinned", action="store_true", help="TraversalConfig(hold_pinned=True)")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    summary = measure(
        args.n, args.seed, args.clearance, args.steps, args.margin, args.weight, not args.no_ik, args.hold_pinned
    )
    text = json.dumps(summary, indent=1)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
