"""Benchmark batched skin-MP inverse kinematics: mgwarp's DLS solver vs ``newton.ik`` (LM).

The command line of :mod:`mgwarp.bench.ik`, whose docstring says what is measured and how.
"""

from __future__ import annotations

import argparse
import json

import newton
import warp as wp

from mgwarp import Robot, Skin
from mgwarp.bench import ik
from mgwarp.bench.ik import format_tables, run, run_traverse


def main() -> None:
    parser = argparse.ArgumentParser(description=ik.__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="Warp device (default %(default)s; cuda:0 on a GPU)")
    parser.add_argument("--batches", type=int, nargs="+", default=[64, 1024])
    parser.add_argument("--large", action="store_true", help="also batch 4096")
    parser.add_argument("--targets", type=int, nargs="+", default=[1, 4, 64], help="K: MPs per problem (1, 4, N)")
    parser.add_argument("--iterations", type=int, default=30, help="iteration budget of both solvers")
    parser.add_argument("--noise", type=float, default=0.3, help="start = goal + N(0, noise) [rad]")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--damping", type=float, help="ours: damping λ [m] (default: IKSolver's)")
    parser.add_argument("--max-step", type=float, help="ours: largest joint change per iteration [rad]")
    parser.add_argument(
        "--hold-pinned",
        choices=("on", "off"),
        help="ours: hold dofs pinned at a limit and re-solve the step (default: IKSolver's)",
    )
    parser.add_argument(
        "--error-damping", type=float, help="ours: c of the c*sum(w|r|^2) damping term (default: IKSolver's)"
    )
    parser.add_argument("--traverse-steps", type=int, default=50, help="0 skips the traversal")
    parser.add_argument("--traverse-iterations", type=int, default=3)
    parser.add_argument("--spacing", type=float, default=0.002, help="traversal target step [m]")
    parser.add_argument("--json", help="also write the rows to this JSON file")
    args = parser.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    if args.device.startswith("cuda") and not wp.is_cuda_available():
        parser.error(f"{args.device} requested but Warp sees no CUDA device")
    batches = args.batches + ([4096] if args.large and 4096 not in args.batches else [])
    robot = Robot.default()
    skin = Skin.sample(robot)
    options = {k: v for k, v in (("damping", args.damping), ("max_step", args.max_step)) if v is not None}
    if args.hold_pinned is not None:
        options["hold_pinned"] = args.hold_pinned == "on"
    if args.error_damping is not None:
        options["error_damping"] = args.error_damping
    common = {"device": args.device, "batches": batches, "n_targets": args.targets, "seed": args.seed}
    common.update(robot=robot, skin=skin, options=options)
    rows = run(iterations=args.iterations, noise=args.noise, repeats=args.repeats, **common)
    traverse = []
    if args.traverse_steps > 0:
        traverse = run_traverse(
            steps=args.traverse_steps,
            iterations=args.traverse_iterations,
            spacing=args.spacing,
            **common,
        )
    print(f"newton {newton.__version__}, warp {wp.config.version}, {skin.n_points} MPs\n")
    print(format_tables(rows, traverse))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"solve": rows, "traverse": traverse}, f, indent=1)


if __name__ == "__main__":
    main()
