"""``mgwarp skin build``: sample the MPs of a robot's skin and save them."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import load_robot, report_missing_meshes, robot_file_options, skin_options

SYNOPSIS = ("mgwarp skin build [PATH] --out F    sample the skin and write it",)


def cmd_skin_build(args: argparse.Namespace) -> int:
    from ..skin import Skin

    robot = load_robot(args.path, args)
    skin = Skin.sample(robot, spacing=args.spacing, seed=args.seed, exclude_links=args.skin_exclude)
    report_missing_meshes(robot, skin)
    out = Path(args.out)
    path = skin.save(out / "skin.npz" if out.is_dir() else out)
    print(f"wrote {path}: {skin.n_points} MPs on {robot.name} ({len(skin.region_names)} regions)")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    skin = subparsers.add_parser("skin", help="build skins")
    commands = skin.add_subparsers(dest="skin_command", required=True)
    build = commands.add_parser("build", help="sample MPs over a robot's collision geometry and save them")
    build.add_argument("path", nargs="?", help="URDF/MJCF/USD file (default: the shipped dual-arm robot)")
    robot_file_options(build)
    build.add_argument("--out", required=True, help="output .npz file, or a folder to write skin.npz into")
    skin_options(build)
    build.set_defaults(func=cmd_skin_build)
