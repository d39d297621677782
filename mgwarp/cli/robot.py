"""``mgwarp robot info``: a robot's links, DoF, limits and MPs per region."""

from __future__ import annotations

import argparse

from .common import load_or_sample_skin, load_robot, robot_file_options, skin_options, start_pose_option

SYNOPSIS = ("mgwarp robot info [PATH]            links, DoF, limits, start pose, MPs per region",)


def cmd_robot_info(args: argparse.Namespace) -> int:
    from ..control.tasks import default_q0

    robot = load_robot(args.path, args)
    print(robot.summary())
    q0, neutral = default_q0(robot), robot.neutral_q()
    moved = [f"{n}={v:.3f}" for n, v, z in zip(robot.joint_names, q0, neutral, strict=True) if v != z]
    print(f"task start pose (neutral but {len(moved)} joints): " + (", ".join(moved) if moved else "neutral"))
    skin = load_or_sample_skin(robot, args.skin, args.spacing, args.seed, args.skin_exclude)
    print(f"\nskin: {skin.n_points} MPs, spacing {skin.spacing * 1000:.1f} mm, seed {skin.seed}")
    for region, count in skin.counts_by_region().items():
        print(f"  {region:<28s} {count:>5d}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    robot = subparsers.add_parser("robot", help="inspect a robot")
    commands = robot.add_subparsers(dest="robot_command", required=True)
    info = commands.add_parser("info", help="links, DoF, joint limits and MPs per region")
    info.add_argument("path", nargs="?", help="URDF/MJCF/USD file (default: the shipped dual-arm robot)")
    robot_file_options(info)
    start_pose_option(info)
    info.add_argument("--skin", help="skin file to report instead of sampling one")
    skin_options(info)
    info.set_defaults(func=cmd_robot_info)
