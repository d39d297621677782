"""``mgwarp export robot``: a static USD stage of a robot and its skin, with a PNG preview."""

from __future__ import annotations

import argparse
import sys

from ..defaults import COLOR_BY, DEFAULT_SPACING
from .common import load_or_sample_skin, load_robot, robot_file_options, skin_exclude_option

SYNOPSIS = ("mgwarp export robot [PATH] --out F  USD stage of a robot with its skin (+ preview PNG)",)


def _outside_limits(robot, q) -> str:
    """The joints of ``q`` outside ``robot``'s limits, as ``name = value not in [lower, upper]`` ("" if none)."""
    import numpy as np

    tol = 1e-6
    lower, upper = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    bad = np.flatnonzero(~((q >= lower - tol) & (q <= upper + tol)))
    return "; ".join(f"{robot.joint_names[j]} = {q[j]:g} not in [{lower[j]:g}, {upper[j]:g}]" for j in bad)


def cmd_export_robot(args: argparse.Namespace) -> int:
    """``mgwarp export robot``: a static USD stage of a robot and its skin."""
    import numpy as np

    from ..usd import export_robot

    robot = load_robot(args.path, args)
    skin = load_or_sample_skin(robot, args.skin, args.spacing, args.seed, args.skin_exclude)
    if args.q is not None and len(args.q) != robot.dof_count:
        raise ValueError(
            f"--q needs {robot.dof_count} values for {robot.name} ({', '.join(robot.joint_names)}), got {len(args.q)}"
        )
    q = None if args.q is None else np.asarray(args.q, dtype=np.float64)
    if q is not None:
        outside = _outside_limits(robot, q)
        if outside:
            print(f"mgwarp export robot: warning: --q is outside the joint limits: {outside}", file=sys.stderr)
    path = export_robot(robot, skin, args.out, q=q, color_by=args.color_by)
    print(f"wrote {path} ({robot.body_count} links, {skin.n_points} MPs) and {path.stem}_preview.png beside it")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """``export robot [PATH] --skin FILE --out robot.usda [--q ...]``."""
    export = subparsers.add_parser("export", help="write USD stages for offline viewing")
    commands = export.add_subparsers(dest="export_command", required=True)
    robot = commands.add_parser("robot", help="a static USD stage of a robot and its skin, with a PNG preview")
    robot.add_argument("path", nargs="?", help="URDF/MJCF/USD file (default: the shipped dual-arm robot)")
    robot_file_options(robot)
    robot.add_argument("--skin", help="skin file (default: sample one with --spacing/--seed)")
    robot.add_argument("--out", default="robot.usda", help="output .usda/.usd/.usdc file (default %(default)s)")
    robot.add_argument("--q", type=float, nargs="+", metavar="Q", help="joint coordinates [rad|m] (default: neutral)")
    robot.add_argument("--color-by", choices=COLOR_BY, default="region", help="MP colours (default %(default)s)")
    robot.add_argument("--spacing", type=float, default=DEFAULT_SPACING, help="MP spacing [m] (default %(default)s)")
    robot.add_argument("--seed", type=int, default=0, help="skin sampling seed (default %(default)s)")
    skin_exclude_option(robot)
    robot.set_defaults(func=cmd_export_robot)
