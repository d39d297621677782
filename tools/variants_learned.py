"""Task variants for the learned controller alone against dls: other start poses, object places and sizes.

python tools/variants_learned.py --checkpoint mgwarp/assets/learned_small.safetensors --variants all

Each variant changes one of the shipped tasks (``mgwarp.control.tasks.make_task``): ``start_s<seed>`` (the start
pose perturbed by N(0, 0.1 rad) per joint; ``wide_s<seed>``: 0.3 rad), ``shift`` (every object and its target
moved by (+2, -2) cm), ``small`` (boxes 6 cm instead of 7 cm, the cylinder 3 cm instead of 3.5 cm radius). Prints
one row per run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from mgwarp.cli.common import quiet_warp
from mgwarp.control.controllers import DLSController, LearnedController, checkpoint_skin
from mgwarp.control.learned import PolicyConfig
from mgwarp.control.tasks import TASKS, TaskSpec, make_task, run_task
from mgwarp.robot import Robot

VARIANTS = ("start_s1", "start_s2", "wide_s1", "wide_s2", "shift", "small")


def variant(spec: TaskSpec, name: str, robot: Robot) -> TaskSpec:
    """``spec`` changed as the module docstring says."""
    if name.startswith(("start_s", "wide_s")):
        rng = np.random.default_rng(int(name.split("_s")[-1]))
        lo, hi = robot.joint_limits.T
        sigma = 0.1 if name.startswith("start_s") else 0.3
        q0 = np.clip(spec.q0 + rng.normal(0, sigma, spec.q0.shape), lo, hi).astype(np.float32)
        return dataclasses.replace(spec, q0=q0)
    if name == "shift":
        d = np.array([0.02, -0.02])
        objects = [dataclasses.replace(o, position=tuple(np.asarray(o.position[:2]) + d)) for o in spec.objects]
        stages = [[dataclasses.replace(p, target=tuple(np.asarray(p.target) + d)) for p in s] for s in spec.stages]
        return dataclasses.replace(spec, objects=objects, stages=stages)
    if name == "small":
        objects = []
        for o in spec.objects:
            size = list(o.size)
            if o.kind == "box":  # 7 cm sides become 6 cm (the tall box keeps its 12 cm)
                size = [0.06 if abs(v - 0.07) < 1e-9 else v for v in size]
            else:
                size[0] = 0.03
            objects.append(dataclasses.replace(o, size=tuple(size)))
        return dataclasses.replace(spec, objects=objects)
    raise ValueError(f"unknown variant {name!r}; variants are {', '.join(VARIANTS)}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--variants", nargs="+", default=["all"])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--controllers", nargs="+", default=["dls", "learned"], choices=["dls", "learned"])
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    quiet_warp()
    torch.set_num_threads(1)
    robot = Robot.default()
    skin = checkpoint_skin(args.checkpoint, robot)
    controllers = {
        "dls": lambda: DLSController(robot, skin),
        "learned": lambda: LearnedController(
            robot, skin, args.checkpoint, policy=PolicyConfig(iterations=args.iterations)
        ),
    }
    names = list(VARIANTS) if args.variants == ["all"] else args.variants
    rows = []
    for task in args.tasks:
        for name in names:
            for c in args.controllers:
                spec = variant(make_task(task, robot), name, robot)  # fresh: a run changes its pushes' state
                t0 = time.time()
                s = run_task(spec, robot, skin, controllers[c]()).summary
                s["variant"], s["wall_s"] = name, time.time() - t0
                rows.append(s)
                fmt = lambda x: "-" if x is None else f"{x:.1f}"  # noqa: E731
                objs = ", ".join(f"{k} {fmt(v)}" for k, v in s["object_final_error_mm"].items())
                print(
                    f"{task} {name} {c}: success {s['success']} steps {s['steps']} contact err "
                    f"{fmt(s['contact_error_median_mm'])} / {fmt(s['contact_error_p95_mm'])} / "
                    f"{fmt(s['contact_error_max_mm'])} mm | {objs} | table {s['table_depth_max_mm']:.1f} mm | "
                    f"failed {s['failed_pushes']} stray {s['stray_contact_steps']}",
                    flush=True,
                )
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "variants.json").write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
