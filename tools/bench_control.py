"""Benchmark the closed-loop control step: one world and many worlds.

The command line of :mod:`mgwarp.bench.control`, whose docstring says what is measured and how.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import warp as wp

from mgwarp.bench import control
from mgwarp.bench.control import COLLIDE_MODES, format_kernels, format_table, run


def _solver_option(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` of ``--solver-option``; VALUE read as JSON (true, 3, 0.5, "x"), else kept as a string."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=control.__doc__.split("\n\n")[0])
    parser.add_argument(
        "--device", help="Warp device, e.g. cuda:0 or cpu (default: cuda:0 if there is a GPU, else cpu)"
    )
    parser.add_argument(
        "--envs", type=int, nargs="+", default=[1, 64, 4096], help="batch sizes (environments) (default 1 64 4096)"
    )
    parser.add_argument(
        "--steps", type=int, default=200, help="timed control steps per configuration (default %(default)s)"
    )
    parser.add_argument(
        "--warmup", type=int, default=10, help="untimed control steps before timing (default %(default)s)"
    )
    parser.add_argument(
        "--controller",
        nargs="+",
        choices=["dls", "learned", "hybrid"],
        default=["dls"],
        help="controllers to time (default dls)",
    )
    parser.add_argument(
        "--modes",
        nargs="+",
        choices=["eager", "captured"],
        default=["eager", "captured"],
        help="eager: launches from Python every step; captured: one CUDA graph replay per step (default: both)",
    )
    parser.add_argument(
        "--planner",
        nargs="+",
        choices=control.PLANNERS,
        default=["eager"],
        help="the planner's torch ops eager and/or through torch.compile, a row each (default eager)",
    )
    parser.add_argument("--checkpoint", help="learned: run folder or model file (default: an untrained --preset)")
    parser.add_argument(
        "--preset", default="medium_25m", help="model preset of the untrained learned controller (default %(default)s)"
    )
    parser.add_argument("--spacing", type=float, help="skin MP spacing [m] (default: the default skin)")
    parser.add_argument(
        "--substeps",
        type=int,
        nargs="+",
        default=[5],
        help="solver substeps per control step; several values are timed side by side (default 5)",
    )
    parser.add_argument(
        "--collide",
        choices=COLLIDE_MODES,
        default="substep",
        help="Newton's collision pass every substep (the scenes' default) or once per control step",
    )
    parser.add_argument(
        "--solver-option",
        type=_solver_option,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a keyword argument of the Newton solver's constructor, e.g. double_buffer=true (repeatable)",
    )
    parser.add_argument(
        "--kernel-times",
        type=int,
        default=0,
        metavar="STEPS",
        help="also time every kernel of STEPS eager steps and print the largest (default 0: off)",
    )
    parser.add_argument(
        "--solver",
        choices=("steel", "xpbd"),
        default="steel",
        help="the scene's Newton solver (default %(default)s; xpbd is faster but its static friction creeps)",
    )
    parser.add_argument(
        "--solver-iterations", type=int, help="solver iterations per substep (default: 12 for steel, 4 for xpbd)"
    )
    parser.add_argument("--json", type=Path, help="write the rows as JSON")
    args = parser.parse_args(argv)
    if args.kernel_times < 0:
        parser.error("--kernel-times must be >= 0")
    wp.config.log_level = wp.LOG_WARNING  # before Warp initialises (below): no start-up banner
    if args.device is None:
        args.device = "cuda:0" if wp.get_cuda_device_count() else "cpu"
    rows = run(
        args.device,
        args.envs,
        args.steps,
        controllers=args.controller,
        modes=args.modes,
        warmup=args.warmup,
        checkpoint=args.checkpoint,
        preset=args.preset,
        spacing=args.spacing,
        substeps=args.substeps,
        kernel_steps=args.kernel_times,
        solver=args.solver,
        solver_iterations=args.solver_iterations,
        collide=args.collide,
        solver_options=dict(args.solver_option),
        planners=args.planner,
    )
    print(format_table(rows))
    for row in rows:
        if "kernels" in row:
            print(format_kernels(row))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
