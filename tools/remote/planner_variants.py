"""Planner settings compared at scale in one process (one Warp/torch start-up, modules loaded once).

Each variant is ``TAG`` (the defaults) or ``TAG:KEY=VALUE,KEY=VALUE`` (PlannerConfig fields); every variant runs
dls on each task in ``--worlds`` perturbed worlds (q0 + N(0, 0.02 rad), objects N(0, 5 mm) and N(0, 3 deg), world 0
nominal), as ``mgwarp tasks`` does. Writes OUT/TAG/ (the summaries, per-world CSVs dropped) and OUT/variants.md.

    python tools/remote/planner_variants.py --out $OUT base trw:travel_rest_weight=3e-4 rep2:max_repushes=2
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import time
from pathlib import Path

from mgwarp import Robot, Skin
from mgwarp.cli.tasks import planner_config_from_options
from mgwarp.control.evaluate import run_tasks
from mgwarp.control.runner import Perturbation


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("variants", nargs="+", help="TAG or TAG:KEY=VALUE,KEY=VALUE")
    ap.add_argument("--task", nargs="+", default=["sequential", "simultaneous"])
    ap.add_argument("--controller", nargs="+", default=["dls"])
    ap.add_argument("--worlds", type=int, default=1024)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--max-steps", type=int, help="fewer steps than the tasks' (a smoke test)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    robot = Robot.default()
    skin = Skin.sample(robot)
    perturbation = Perturbation(q0_std=0.02, object_xy_std=0.005, object_yaw_std=math.radians(3.0))
    rows = [
        "| variant | options | task | controller | success | reached | finished | collision-free | stray | "
        "objects off, median / p95 [mm] | s |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---|---:|",
    ]
    for variant in args.variants:
        tag, _, options = variant.partition(":")
        config = planner_config_from_options([o for o in options.split(",") if o])
        out = args.out / tag
        t0 = time.perf_counter()
        run_tasks(
            args.task,
            args.controller,
            robot,
            skin,
            out,
            n_worlds=args.worlds,
            device=args.device,
            perturbation=perturbation,
            planner_config=config,
            usd=False,
            max_steps=args.max_steps,
        )
        for f in out.glob("*.csv"):
            f.unlink()
        for task, controller in itertools.product(args.task, args.controller):
            s = json.loads((out / f"{task}_{controller}_summary.json").read_text())
            off = ", ".join(
                f"{name} {e['median']:.1f} / {e['p95']:.1f}" for name, e in s["object_final_error_mm"].items() if e
            )
            rows.append(
                f"| {tag} | {options or 'defaults'} | {s['task']} | {s['controller']} | "
                f"{100 * s['success_rate']:.1f}% | {100 * s['reached_rate']:.1f}% | "
                f"{100 * s['finished_rate']:.1f}% | {100 * s['collision_free_rate']:.1f}% | "
                f"{s['stray_contact_worlds']} | {off} | {time.perf_counter() - t0:.0f} |"
            )
        print("\n".join(rows[-len(args.task) * len(args.controller) :]), flush=True)
        (args.out / "variants.md").write_text("\n".join(rows) + "\n")


if __name__ == "__main__":
    main()
