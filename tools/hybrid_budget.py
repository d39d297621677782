"""What the network adds to ``hybrid``: along each task's dls run, the MP error that k DLS iterations leave when they
start from the current configuration (``dls``) and from the learned step (``hybrid``), k = 0..3, and their times.

    python tools/hybrid_budget.py [--task sequential simultaneous] [--max-steps N] [--out results.json]

Each control step of a dls closed loop (the trajectory is dls's, 3 iterations) is probed from the same state: the
mean and max distance of the moving MPs to the target morphology Mg after ``k`` iterations from q (dls) and from
the learned controller's command (hybrid: k = 0 is the learned step alone, within the per-step joint limit).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", nargs="+", default=["sequential", "simultaneous"])
    parser.add_argument("--max-steps", type=int, default=None, help="control steps per task (default: the task's)")
    parser.add_argument("--out", type=Path, help="write the table's numbers as JSON")
    args = parser.parse_args(argv)

    from mgwarp import Robot, Skin
    from mgwarp.cli.common import quiet_warp
    from mgwarp.control.controllers import DLSController, LearnedController, moving_points
    from mgwarp.control.runner import ClosedLoop
    from mgwarp.control.tasks import make_task

    quiet_warp()
    robot = Robot.default()
    skin = Skin.sample(robot)
    moving = torch.as_tensor(moving_points(robot, skin))
    dls = DLSController(robot, skin)
    probe = DLSController(robot, skin)
    learned = LearnedController(robot, skin)
    fk = learned._fk
    budgets = (0, 1, 2, 3)
    rows: dict[str, dict] = {}

    class Probe(DLSController):
        """dls's command; every call also measures both starts at every budget."""

        def command(self, q, m0, mg):
            target = mg[:, moving]
            for name in ("dls", "hybrid"):
                t0 = time.perf_counter()
                start = q if name == "dls" else learned.command(q, m0, mg)
                t_start = time.perf_counter() - t0
                for k in budgets:
                    t0 = time.perf_counter()
                    qk = start if k == 0 else probe.refine(start, mg, k).clone()
                    seconds = t_start + time.perf_counter() - t0
                    err = torch.linalg.vector_norm(fk(qk)[:, moving] - target, dim=-1)
                    log[name][k].append((float(err.mean()), float(err.max()), seconds))
            return dls.command(q, m0, mg)

    for task in args.task:
        log = {name: {k: [] for k in budgets} for name in ("dls", "hybrid")}
        loop = ClosedLoop(make_task(task, robot), robot, skin, Probe(robot, skin), max_steps=args.max_steps)
        result = loop.run(progress=False)
        rows[task] = {
            name: {
                k: {
                    "mean_mm": 1e3 * float(np.mean([e[0] for e in log[name][k]])),
                    "max_mm": 1e3 * float(np.max([e[1] for e in log[name][k]])),
                    "ms": 1e3 * float(np.median([e[2] for e in log[name][k]])),
                }
                for k in budgets
            }
            for name in ("dls", "hybrid")
        }
        rows[task]["steps"] = result.worlds[0]["steps"]
    print(
        "| task | start | k = 0 | k = 1 | k = 2 | k = 3 |  (mean / max MP error [mm], median ms: start + k iterations)"
    )
    print("|---|---|---|---|---|---|---|")
    for task, r in rows.items():
        for name in ("dls", "hybrid"):
            cells = " | ".join(
                f"{r[name][k]['mean_mm']:.2f} / {r[name][k]['max_mm']:.2f}, {r[name][k]['ms']:.1f}" for k in budgets
            )
            print(f"| {task} ({r['steps']} steps) | {name} | {cells} | |")
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
