"""The ``mgwarp`` command: one module per verb group, the only place of mgwarp that parses arguments.

Each module named in :data:`VERBS` defines ``register(subparsers)``, which adds its verbs to the ``mgwarp``
parser and sets each one's ``func`` (``func(args) -> exit code``), and ``SYNOPSIS``, the lines it adds to
``mgwarp --help``. A verb's module imports nothing heavy (Newton, Warp, torch) at module level: its commands import
the library when they run, so that ``mgwarp --help`` and every ``mgwarp VERB --help`` answer at once. To add a
verb, write ``mgwarp/cli/NAME.py`` with ``SYNOPSIS`` and ``register`` and add ``"NAME"`` to :data:`VERBS`.
``mgwarp.cli.scene`` is the command line of the scene scripts (``scenes/*.py``), ``mgwarp.cli.common`` the
plumbing every command shares (errors, devices, argparse types).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .common import quiet_warp, run_command

#: The verb modules of ``mgwarp.cli``, in the order ``mgwarp --help`` lists them.
VERBS = ("robot", "skin", "data", "model", "train", "eval", "export", "tasks", "demo")

#: What Ctrl-C leaves behind: every file is written atomically, every finished shard/checkpoint is kept.
INTERRUPTED = "what was written is complete — rerun with --resume to continue (mgwarp demo: rerun the same command)"


def _description(modules) -> str:
    lines = [line for module in modules for line in getattr(module, "SYNOPSIS", ())]
    return (
        "The mgwarp command: MorphoGuard whole-body control on NVIDIA Warp and Newton.\n\n"
        + "\n".join(f"    {line}" for line in lines)
        + "\n\nRun `mgwarp COMMAND --help` for the options of each command."
    )


def build_parser() -> argparse.ArgumentParser:
    """The ``mgwarp`` parser, with every verb of :data:`VERBS`; building it (and ``--help``) imports no heavy
    module."""
    modules = [importlib.import_module(f"{__name__}.{name}") for name in VERBS]
    parser = argparse.ArgumentParser(
        prog="mgwarp", description=_description(modules), formatter_class=argparse.RawTextHelpFormatter
    )
    subparsers = parser.add_subparsers(dest="command", required=True)
    for module in modules:
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """``mgwarp ARGS``: the exit code of the verb (2 for a user error, 130 for Ctrl-C)."""
    args = build_parser().parse_args(argv)
    quiet_warp()
    return run_command("mgwarp", args.func, args, interrupted=INTERRUPTED)


if __name__ == "__main__":
    sys.exit(main())
