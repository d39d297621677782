"""How robustly the DLS IK with clearance ends a colliding solve clear (issue #44): many perturbed rows at once.

    python tools/ik_clearance_rows.py --rows 256 --noise 1e-6 1e-5 1e-4 --json results/ik_clearance_rows/cpu.json
    python tools/ik_clearance_rows.py --device cuda:0 ...

The problem of ``tests/test_collision.py::test_ik_clearance_ends_a_colliding_solution_clear``: right-hand targets
taken from the start pose with the right forearm swung into the torso (and the hand into the table), solved from
the start pose with ``ClearanceObjective(pairs)`` (25 mm self margin, table floor at the top plus the MP radius,
weight 50 each), ``error_damping=0``, 100 iterations. Every row starts from the start pose plus uniform noise of
the given size per joint (row 0 unperturbed), as CUDA's atomic sums perturb a solve. For each setting (the solver
as before, ``adaptive_damping``, and a few others for comparison) it prints the distribution over rows of the
last iterate's table dip (deepest MP sphere below the top), its self-clearance (closest MP centres of a checked
link pair, numpy brute force) and the hand's largest target distance; ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from mgwarp.cli.common import quiet_warp

FOR_CONTROL = {"self_margin": 0.021, "table_clearance": 0.0, "self_weight": 500.0, "table_weight": 500.0}
SETTINGS = {  # name -> (IKSolver options, ClearanceObjective options)
    "before": ({}, {}),
    "adaptive_damping": ({"adaptive_damping": True}, {}),
    "damping_5e-3": ({"damping": 5e-3}, {}),
    "max_step_0.05": ({"max_step": 0.05}, {}),
    "error_damping_0.1": ({"error_damping": 0.1}, {}),
    "rest_weight_1e-4": ({"rest_weight": 1e-4}, {}),
    # the closed loop's regime (DLSController: λ = 5 mm, 0.02 rad per step; ClearanceObjective.for_control: 21 mm,
    # weight 500), to be run with more --iterations (its 0.02 rad steps take longer to get there)
    "tracker": ({"damping": 5e-3, "max_step": 0.02}, dict(FOR_CONTROL)),
    "tracker_adaptive": ({"damping": 5e-3, "max_step": 0.02, "adaptive_damping": True}, dict(FOR_CONTROL)),
}


def _closest(points: np.ndarray, link: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Smallest MP-centre distance over the checked link pairs, per row [m] (float64 brute force)."""
    p = points.astype(np.float64)
    out = np.full(len(p), np.inf)
    for a, b in pairs:
        d = np.linalg.norm(p[:, link == a][:, :, None] - p[:, link == b][:, None], axis=-1)
        out = np.minimum(out, d.min(axis=(1, 2)))
    return out


def _stats(v: np.ndarray) -> dict:
    q = np.percentile(v, [0, 5, 50, 95, 100])
    return {"min": q[0], "p5": q[1], "median": q[2], "p95": q[3], "max": q[4], "spread": float(np.ptp(v))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--rows", type=int, default=256)
    ap.add_argument("--noise", type=float, nargs="+", default=[1e-6, 1e-5, 1e-4], help="uniform noise [rad]")
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS)[:6], choices=list(SETTINGS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    quiet_warp()
    import torch

    torch.set_num_threads(1)
    from mgwarp import Robot, Skin
    from mgwarp.collision import ClearanceObjective, Table, self_contact_pairs
    from mgwarp.control.tasks import default_q0
    from mgwarp.ik import IKSolver
    from mgwarp.kinematics import Kinematics

    robot = Robot.default()
    skin = Skin.sample(robot)
    q0 = default_q0(robot)
    pairs = self_contact_pairs(robot, skin, q_start=q0)
    kin = Kinematics(robot, skin)
    into = q0.copy()  # the test's _arm_into_torso
    for name, value in {"right_shoulder_pitch": 0.0, "right_shoulder_roll": 0.0, "right_shoulder_yaw": 0.75}.items():
        into[robot.joint_names.index(name)] = value
    into[robot.joint_names.index("right_elbow")] = -1.5
    goal = kin.points(into)
    pts = skin.region_indices("right_hand")
    table = Table()
    rows = []
    print("| setting | noise [rad] | table dip [mm] median / p95 / max | rows > 2 mm / > 3 mm | self-clearance [mm] "
          "min / p5 / median | rows < 23.5 mm | hand error [mm] median / max | s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for setting in args.settings:
        solver_options, objective_options = SETTINGS[setting]
        for noise in args.noise:
            rng = np.random.default_rng(args.seed)
            starts = q0 + rng.uniform(-noise, noise, (args.rows, robot.dof_count)).astype(np.float32)
            starts[0] = q0
            t = time.perf_counter()
            s = IKSolver(robot, skin, pts, args.rows, device=args.device,
                         clearance=ClearanceObjective(pairs, **objective_options),
                         **{"error_damping": 0.0, **solver_options})  # fmt: skip
            s.solve(starts, np.tile(goal[pts], (args.rows, 1, 1)), iterations=args.iterations)
            q = s.q.numpy()  # the last iterate
            seconds = time.perf_counter() - t
            p = kin.points(q)
            dip = table.depth(p) * 1e3
            clear = _closest(p, skin.link, pairs.pairs) * 1e3
            err = np.linalg.norm(p[:, pts] - goal[pts], axis=-1).max(axis=1) * 1e3
            row = {
                "setting": setting,
                "noise": noise,
                "rows": args.rows,
                "device": args.device,
                "dip_mm": _stats(dip),
                "dip_rows_over_2mm": int((dip > 2).sum()),
                "dip_rows_over_3mm": int((dip > 3).sum()),
                "clearance_mm": _stats(clear),
                "clearance_rows_under_23.5mm": int((clear < 23.5).sum()),
                "hand_error_mm": _stats(err),
                "last_is_best": bool(np.array_equal(q, s.best_q.numpy())),
                "seconds": seconds,
            }
            rows.append(row)
            d, c, e = row["dip_mm"], row["clearance_mm"], row["hand_error_mm"]
            print(f"| {setting} | {noise:g} | {d['median']:.2f} / {d['p95']:.2f} / {d['max']:.2f} | "
                  f"{row['dip_rows_over_2mm']} / {row['dip_rows_over_3mm']} | {c['min']:.1f} / {c['p5']:.1f} / "
                  f"{c['median']:.1f} | {row['clearance_rows_under_23.5mm']} | {e['median']:.1f} / {e['max']:.1f} | "
                  f"{seconds:.1f} |", flush=True)  # fmt: skip
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"argv": sys.argv[1:], "rows": rows}, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
