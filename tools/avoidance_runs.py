"""Collision-free pushing, before and after: the tasks and their variants with each controller, one world each.

    python tools/avoidance_runs.py --controllers dls hybrid learned --variants none shift small --out results/avoidance
    python tools/avoidance_runs.py --no-avoidance ...      # the plans and controllers from before (avoidance off)

Each run is ``mgwarp.control.runner.ClosedLoop`` with the controller given by name (so ``dls`` and ``hybrid`` get
the default avoidance in their DLS IK), on a task of ``mgwarp.control.tasks.make_task`` changed by a variant of
``mgwarp.studies.learned.task_variant`` (``mgwarp study variants``; ``none``: the task as shipped). Prints one row
per run (steps, success, reached, self-contact steps, table dip, contact-point error median / max, final object
errors) and writes them as JSON to ``--out`` (``avoidance_on.json`` / ``avoidance_off.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from mgwarp.cli.common import quiet_warp
from mgwarp.control.runner import ClosedLoop
from mgwarp.control.tasks import make_task
from mgwarp.defaults import TASKS
from mgwarp.robot import Robot
from mgwarp.skin import Skin  # noqa: E402
from mgwarp.studies.learned import VARIANTS
from mgwarp.studies.learned import task_variant as variant

KEYS = (
    "steps",
    "success",
    "reached",
    "collision_free",
    "self_contact_steps",
    "table_depth_max_mm",
    "stray_contact_steps",
    "contact_error_median_mm",
    "contact_error_p95_mm",
    "contact_error_max_mm",
    "object_final_error_mm",
    "failed_pushes",
    "closest_pairs",
)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument("--variants", nargs="+", default=["none"], choices=["none", *VARIANTS])
    p.add_argument("--controllers", nargs="+", default=["dls"], choices=["dls", "learned", "hybrid"])
    p.add_argument("--no-avoidance", action="store_true")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    quiet_warp()
    torch.set_num_threads(1)
    robot = Robot.default()
    skin = Skin.sample(robot)
    rows = []
    for task in args.tasks:
        for name in args.variants:
            for controller in args.controllers:
                spec = make_task(task, robot)
                if name != "none":
                    spec = variant(spec, name, robot)
                t0 = time.time()
                loop = ClosedLoop(spec, robot, skin, controller, avoidance=not args.no_avoidance)
                w = loop.run(progress=False).worlds[0]
                row = {"task": task, "variant": name, "controller": controller, "avoidance": not args.no_avoidance}
                row |= {k: w[k] for k in KEYS}
                row["wall_s"] = time.time() - t0
                rows.append(row)

                def f(x):
                    return "-" if x is None else f"{x:.1f}"

                objs = ", ".join(f"{k} {f(v)}" for k, v in w["object_final_error_mm"].items())
                print(
                    f"| {task} | {name} | {controller} | {w['steps']} | {'yes' if w['success'] else 'no'} "
                    f"| {'yes' if w['reached'] else 'no'} | {w['self_contact_steps']} | {f(w['table_depth_max_mm'])} "
                    f"| {f(w['contact_error_median_mm'])} / {f(w['contact_error_max_mm'])} | {objs} "
                    f"| {w['stray_contact_steps']} |",
                    flush=True,
                )
                if args.out:
                    args.out.mkdir(parents=True, exist_ok=True)
                    path = args.out / f"avoidance_{'off' if args.no_avoidance else 'on'}.json"
                    old = json.loads(path.read_text()) if path.is_file() else []
                    keep = [r for r in old if (r["task"], r["variant"], r["controller"]) != (task, name, controller)]
                    path.write_text(json.dumps([*keep, row], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
