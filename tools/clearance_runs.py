"""Self-contact and table clearance of closed-loop task runs (issue 44's measurement), one run at a time on the CPU.

    python tools/clearance_runs.py --out results/clearance                 # dls, both tasks, avoidance off
    python tools/clearance_runs.py --out results/clearance --avoid         # the DLS IK with clearance objectives

Each run is one world of ``mgwarp.control.runner.ClosedLoop``; its commanded configurations are taken from the
``recorder`` hook, their morphologies rebuilt by FK and measured with ``mgwarp.collision.run_clearance`` (the
runner's own summary counts the same self-contact steps). ``--avoid`` gives the controller's DLS IK the clearance
objectives (``DLSController(clearance=ClearanceObjective(...))``), ``--planner-avoid`` plans with the planner's
avoidance (``PlannerConfig(avoidance=True)``, today's default: self and table terms in its IK, the tasks' face
heights; the ``results/clearance`` runs of 2026-12-25 were made before, with its self term alone). Writes
``OUT/<task>_<controller><suffix>.json`` (the run's summary plus the clearance numbers) and ``.npz`` (per-step q
and clearance) and ``_clearance.png`` (clearance over time).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


class _QRecorder:
    """A ``run_task`` recorder that keeps the commanded configuration of every control step."""

    def __init__(self):
        self.q: list[np.ndarray] = []

    def add_object(self, *args, **kwargs) -> None:
        pass

    def record(self, t, q, **kwargs) -> None:
        self.q.append(np.asarray(q, dtype=np.float32).copy())


def avoiding_dls(
    robot, skin, pairs, margin: float, table_clearance: float, weight: float, table_weight: float | None = None, **kw
):
    """A ``dls`` controller whose IK carries the clearance objectives (self pairs and the table top)."""
    from mgwarp.collision import ClearanceObjective
    from mgwarp.control.controllers import DLSController

    objective = ClearanceObjective(
        pairs,
        self_margin=margin,
        table_clearance=table_clearance,
        self_weight=weight,
        table_weight=weight if table_weight is None else table_weight,
    )
    return DLSController(robot, skin, clearance=objective, **kw)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("results/clearance"))
    p.add_argument("--task", action="append", choices=["sequential", "simultaneous"])
    p.add_argument("--avoid", action="store_true", help="clearance objectives in the controller's DLS IK")
    p.add_argument("--margin", type=float, default=0.025, help="self margin, MP centre to centre [m]")
    p.add_argument("--table-clearance", type=float, default=0.0, help="gap kept above the table top [m]")
    p.add_argument("--weight", type=float, default=50.0, help="weight of an active clearance target")
    p.add_argument("--table-weight", type=float, default=None, help="table target weight (default --weight)")
    p.add_argument("--planner-avoid", action="store_true", help="self clearance in the planner's IK as well")
    p.add_argument("--planner-weight", type=float, default=50.0)
    p.add_argument("--planner-margin", type=float, default=0.022)
    p.add_argument("--face-table-clearance", type=float, default=None, help="PlannerConfig.face_table_clearance")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--suffix", default="")
    args = p.parse_args(argv)

    from mgwarp import Robot, Skin
    from mgwarp.collision import MIN_JOINTS, Table, plot_clearance, run_clearance, self_contact_pairs
    from mgwarp.control.controllers import DLSController
    from mgwarp.control.runner import ClosedLoop
    from mgwarp.control.tasks import TaskResult, make_task
    from mgwarp.kinematics import Kinematics

    robot = Robot.default()
    skin = Skin.sample(robot)
    kin = Kinematics(robot, skin)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.task or ["sequential", "simultaneous"]:
        spec = make_task(name, robot)
        pairs = self_contact_pairs(robot, skin, min_joints=MIN_JOINTS, q_start=spec.q0)
        if args.avoid:
            ctrl = avoiding_dls(robot, skin, pairs, args.margin, args.table_clearance, args.weight, args.table_weight)
        else:
            ctrl = DLSController(robot, skin)
        rec = _QRecorder()
        from mgwarp.control.planner import PlannerConfig

        planner_config = PlannerConfig(
            avoidance=args.planner_avoid, self_margin=args.planner_margin, self_weight=args.planner_weight
        )
        if args.face_table_clearance is not None:
            planner_config.face_table_clearance = args.face_table_clearance
        t0 = time.perf_counter()
        loop = ClosedLoop(
            spec,
            robot,
            skin,
            ctrl,
            planner_config=planner_config,
            max_steps=args.max_steps,
        )
        result = TaskResult.from_run(loop.run(recorder=rec))
        wall = time.perf_counter() - t0
        q = np.stack(rec.q)
        report = run_clearance(kin.points(q), skin, pairs, Table())
        summary = dict(result.summary)
        summary.update(report.summary(pairs))
        summary["wall_s"] = wall
        summary["avoid"] = (
            {
                "margin": args.margin,
                "table_clearance": args.table_clearance,
                "weight": args.weight,
                "table_weight": args.weight if args.table_weight is None else args.table_weight,
            }
            if args.avoid
            else None
        )
        summary["planner_avoid"] = (
            {"margin": args.planner_margin, "weight": args.planner_weight} if args.planner_avoid else None
        )
        summary["face_table_clearance"] = args.face_table_clearance
        stem = f"{name}_dls{'_avoid' if args.avoid else ''}{'_plan' if args.planner_avoid else ''}{args.suffix}"
        (args.out / f"{stem}.json").write_text(json.dumps(summary, indent=1))
        np.savez_compressed(args.out / f"{stem}.npz", q=q, **report.arrays())
        plot_clearance(report, pairs, args.out / f"{stem}_clearance.png", title=f"{name} / dls{args.suffix}")
        keys = [
            "steps",
            "success",
            "contact_error_median_mm",
            "contact_error_p95_mm",
            "object_final_error_mm",
            "self_contact_steps",
            "self_overlap_max_mm",
            "table_depth_max_mm",
            "table_press_steps",
            "closest_pairs",
        ]
        print(stem, json.dumps({k: summary.get(k) for k in keys}), f"{wall:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
