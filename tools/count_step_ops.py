"""What one closed-loop control step issues: top-level torch ops and ``wp.launch`` calls, per part of the step.

    python tools/count_step_ops.py [--task sequential] [--controller dls] [--at 150]

On CUDA every torch op is at least one node of the captured step's graph, so these counts are the graph's size, the
launch-bound cost of a one-world step (BENCHMARKS.md). Counted on the CPU (one world, eager), after ``--at`` steps.
"""

from __future__ import annotations

import argparse
import collections
import functools

import torch
import warp as wp
from torch.profiler import ProfilerActivity, profile, record_function

from mgwarp import Robot, Skin
from mgwarp.control.runner import ClosedLoop
from mgwarp.control.tasks import make_task

PLANNER_PARTS = ("_start", "_advance", "_solve", "_score", "_clearance", "_push_frame", "_face_targets", "_contact_mps")


def count(fn) -> tuple[collections.Counter, int]:
    """Top-level aten ops of ``fn()`` by the innermost ``part::`` region around them, and its ``wp.launch`` calls."""
    launches, launch = [0], wp.launch

    def counted(*a, **k):
        launches[0] += 1
        return launch(*a, **k)

    wp.launch = counted
    try:
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            fn()
    finally:
        wp.launch = launch
    ops = collections.Counter()
    for e in prof.events():
        if not e.name.startswith("aten::") or (e.cpu_parent is not None and e.cpu_parent.name.startswith("aten::")):
            continue
        up = e.cpu_parent
        while up is not None and not up.name.startswith("part::"):
            up = up.cpu_parent
        ops["own" if up is None else up.name[6:]] += 1
    return ops, launches[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="sequential")
    parser.add_argument("--controller", default="dls")
    parser.add_argument("--at", type=int, default=150, help="steps taken before counting (default 150)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    robot = Robot.default()
    skin = Skin.sample(robot)
    loop = ClosedLoop(make_task(args.task, robot), robot, skin, args.controller, 1, "cpu", capture=False)
    for _ in range(args.at):
        loop.step()
    p = loop.planner
    for name in PLANNER_PARTS:  # each planner part in its own profiler region
        method = getattr(p, name)
        setattr(p, name, functools.wraps(method)(lambda *a, _m=method, _n=name, **k: _run(_n, _m, a, k)))
    parts = {
        "whole step": loop.step,
        "planner": lambda: p.plan(loop._poses),
        "controller": lambda: loop.controller.command(loop._q.clone(), loop._m, p.mg),
        "scene": loop.scene.simulate,
    }
    print("| part | top-level torch ops | wp.launch calls |\n|---|---:|---:|")
    for label, fn in parts.items():
        ops, launches = count(fn)
        detail = "" if label != "planner" else " (" + ", ".join(f"{k} {v}" for k, v in ops.most_common()) + ")"
        print(f"| {label}{detail} | {sum(ops.values()):,} | {launches} |")


def _run(name, method, a, k):
    with record_function("part::" + name):
        return method(*a, **k)


if __name__ == "__main__":
    main()
