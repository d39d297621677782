"""``mgwarp model list``: the model presets with their parameters and FLOPs next to the paper's."""

from __future__ import annotations

import argparse

from ..model.presets import PAPER_N_DOF, PAPER_N_POINTS

SYNOPSIS = ("mgwarp model list                   model presets with parameter counts and FLOPs",)


def cmd_model_list(args: argparse.Namespace) -> int:
    """``mgwarp model list``."""
    from ..model import format_model_table

    print(format_model_table(args.n_points, args.n_dof))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    model = subparsers.add_parser("model", help="the MorphoGuard model zoo")
    commands = model.add_subparsers(dest="model_command", required=True)
    ls = commands.add_parser("list", help="presets with parameters and FLOPs next to the paper's")
    ls.add_argument("--n-points", type=int, default=PAPER_N_POINTS, help="material points N (default %(default)s)")
    ls.add_argument("--n-dof", type=int, default=PAPER_N_DOF, help="joints (default %(default)s)")
    ls.set_defaults(func=cmd_model_list)
