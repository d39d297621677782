"""Benchmark skin-MP forward kinematics and MP point Jacobians.

The command line of :mod:`mgwarp.bench.fk`, whose docstring says what is measured and how.
"""

from __future__ import annotations

import argparse

import warp as wp

from mgwarp import Robot, Skin
from mgwarp.bench import fk, util
from mgwarp.bench.fk import format_jacobian_table, format_table, run, run_jacobian


def main() -> None:
    parser = argparse.ArgumentParser(description=fk.__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="Warp/torch device (default %(default)s)")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 4096], help="batch sizes (default 1 64 4096)")
    parser.add_argument("--repeats", type=int, default=30, help="timed calls per row, median reported (default 30)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed calls before timing (default 3)")
    parser.add_argument("--spacing", type=float, default=0.025, help="skin spacing [m] (default: ~1,000 MPs)")
    parser.add_argument("--jacobian", action="store_true", help="also benchmark the point Jacobians")
    parser.add_argument("--jacobian-points", type=int, nargs="+", default=[64, 0], help="K per row; 0 = all MPs")
    parser.add_argument("--json", help="also write the rows to this JSON file")
    args = parser.parse_args()
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    robot = Robot.default()
    skin = Skin.sample(robot, spacing=args.spacing)
    rows = run(args.device, args.batches, args.repeats, args.spacing, robot, skin, warmup=args.warmup)
    print(format_table(rows))
    out = {"fk": rows}
    if args.jacobian:
        ks = [k or None for k in args.jacobian_points]
        out["jacobian"] = run_jacobian(args.device, args.batches, ks, args.repeats, robot=robot, skin=skin)
        print()
        print(format_jacobian_table(out["jacobian"]))
    if args.json:
        util.write_json(args.json, out if args.jacobian else rows)


if __name__ == "__main__":
    main()
