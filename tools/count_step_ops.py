"""What one closed-loop control step issues: top-level torch ops and ``wp.launch`` calls, per part of the step.

    python tools/count_step_ops.py [--task sequential] [--controller dls] [--at 150] [--compile-planner]
    python tools/count_step_ops.py --device cuda:0 --compile-planner   # also the kernels the device ran

On CUDA every torch op is at least one node of the captured step's graph, so these counts are the graph's size, the
launch-bound cost of a one-world step (BENCHMARKS.md). Counted in one world, eager, after ``--at`` steps.

``--compile-planner``: the same loop with ``ClosedLoop(compile_planner=True)`` is counted beside the eager one: its
top-level aten ops (what Inductor left to aten: extern kernels, copies, allocations; views and allocations launch
nothing) and, on the CPU, the Inductor-generated kernels it calls (``inductor kernels``, from
``cpp.enable_kernel_profile``); the planner's parts are not split then (the compiled code runs through them). On
CUDA the profiler also counts what the device ran (``device ops``: kernels, memcpys and memsets of torch, Inductor
and Warp), the nodes a captured step's graph holds.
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


def count(fn, cuda: bool = False) -> tuple[collections.Counter, int, int, int]:
    """Top-level aten ops of ``fn()`` by the innermost ``part::`` region around them, its ``wp.launch`` calls, the
    Inductor kernels it ran on the CPU (``graph_*_cpp_fused_*`` regions) and, with ``cuda``, the device's kernels,
    memcpys and memsets."""
    launches, launch = [0], wp.launch

    def counted(*a, **k):
        launches[0] += 1
        return launch(*a, **k)

    wp.launch = counted
    activities = [ProfilerActivity.CPU, *([ProfilerActivity.CUDA] if cuda else [])]
    try:
        with profile(activities=activities) as prof:
            fn()
            if cuda:
                torch.cuda.synchronize()
    finally:
        wp.launch = launch
    ops = collections.Counter()
    fused = device = 0
    for e in prof.events():
        if e.device_type == torch.autograd.DeviceType.CUDA:
            device += 1
            continue
        if "_cpp_fused_" in e.name:  # graph_<n>_cpp_fused_<ops>_<k>
            fused += 1
            continue
        if not e.name.startswith("aten::") or (e.cpu_parent is not None and e.cpu_parent.name.startswith("aten::")):
            continue
        up = e.cpu_parent
        while up is not None and not up.name.startswith("part::"):
            up = up.cpu_parent
        ops["own" if up is None else up.name[6:]] += 1
    return ops, launches[0], fused, device


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="sequential")
    parser.add_argument("--controller", default="dls")
    parser.add_argument("--device", default="cpu", help="cpu or cuda:N (default cpu)")
    parser.add_argument("--at", type=int, default=150, help="steps taken before counting (default 150)")
    parser.add_argument(
        "--compile-planner", action="store_true", help="also count the loop with the planner through torch.compile"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    cuda = wp.get_device(args.device).is_cuda
    if args.compile_planner and not cuda:
        import torch._inductor.config as inductor

        inductor.cpp.enable_kernel_profile = True  # each generated kernel a profiler region
    robot = Robot.default()
    skin = Skin.sample(robot)
    print("| planner | part | top-level torch ops | wp.launch calls | inductor kernels | device ops |")
    print("|---|---|---:|---:|---:|---:|")
    for compiled in (False, True) if args.compile_planner else (False,):
        spec = make_task(args.task, robot)
        loop = ClosedLoop(spec, robot, skin, args.controller, 1, args.device, capture=False, compile_planner=compiled)
        for _ in range(args.at):
            loop.step()
        p = loop.planner
        if not compiled:
            for name in PLANNER_PARTS:  # each planner part in its own profiler region
                method = getattr(p, name)
                setattr(p, name, functools.wraps(method)(lambda *a, _m=method, _n=name, **k: _run(_n, _m, a, k)))

        def planner(loop=loop):
            with loop._plan_stance():
                loop._plan(loop._poses)

        parts = {
            "whole step": loop.step,
            "planner": planner,
            "controller": lambda loop=loop: loop.controller.command(loop._q.clone(), loop._m, loop.planner.mg),
            "scene": loop.scene.simulate,
        }
        for label, fn in parts.items():
            with loop._streams():
                ops, launches, fused, device = count(fn, cuda)
            detail = (
                ""
                if label != "planner" or compiled
                else " (" + ", ".join(f"{k} {v}" for k, v in ops.most_common()) + ")"
            )
            print(
                f"| {'compiled' if compiled else 'eager'} | {label}{detail} | {sum(ops.values()):,} | {launches} "
                f"| {fused if compiled and not cuda else 'n/a'} | {device if cuda else 'n/a'} |"
            )


def _run(name, method, a, k):
    with record_function("part::" + name):
        return method(*a, **k)


if __name__ == "__main__":
    main()
