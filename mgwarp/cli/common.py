"""Shared command-line plumbing of ``mgwarp``, the scene scripts and the tools.

- :func:`run_command`: user errors as one ``PROG: error: MESSAGE`` line (exit 2), Ctrl-C as one line (exit 130).
- :func:`run_tool`: a tool's ``main`` (parse, quiet Warp, :func:`run_command`).
- :func:`quiet_warp`: no Warp start-up banner or module-load lines.
- :func:`int_at_least`, :data:`positive_int`: argparse types for counts with a lower bound.
- :func:`check_device`: a Warp/torch device name that exists on this machine.
- :func:`skin_options`, :func:`robot_file_options`, :func:`start_pose_option`, :func:`load_robot`,
  :func:`load_or_sample_skin`: the robot and skin options of the verbs.

Nothing here imports Newton, Warp or torch at module level (``--help`` stays quick).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

from ..defaults import DEFAULT_SPACING

#: Exceptions that report a problem with the user's input (files, settings, data) rather than a bug.
USER_ERRORS: tuple[type[BaseException], ...] = (OSError, ValueError, KeyError)


def quiet_warp() -> None:
    """Warp logs warnings and errors only: no start-up banner, no ``Module ... load on device`` lines."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING


def run_command(prog: str, func: Callable[..., int], *args: Any, interrupted: str | None = None) -> int:
    """``func(*args)``, with :data:`USER_ERRORS` printed as ``PROG: error: MESSAGE`` (exit code 2) and Ctrl-C
    (KeyboardInterrupt) as ``PROG: interrupted`` plus the ``interrupted`` hint (exit code 130) instead of a
    traceback."""
    try:
        return func(*args)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted" + (f"; {interrupted}" if interrupted else ""), file=sys.stderr)
        return 130
    except USER_ERRORS as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2


def run_tool(parser: argparse.ArgumentParser, func: Callable[[argparse.Namespace], int], argv=None) -> int:
    """A tool's ``main``: parse ``argv``, keep Warp quiet unless ``--verbose`` is given, and run ``func(args)``
    through :func:`run_command`."""
    args = parser.parse_args(argv)
    if not getattr(args, "verbose", False):
        quiet_warp()
    return run_command(parser.prog, func, args)


def int_at_least(minimum: int) -> Callable[[str], int]:
    """argparse type: an integer >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    parse.__name__ = f"int >= {minimum}"
    return parse


#: argparse type: an integer >= 1 (counts of steps, frames, envs).
positive_int = int_at_least(1)


def check_device(device: str) -> str:
    """``device`` if Warp knows it and, for CUDA, torch can use it; else ValueError naming it."""
    import torch

    from ..devices import warp_device

    name = warp_device(device)  # ValueError naming a device Warp does not know here
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {device!r}: this torch build or machine has no CUDA")
    return name


def skin_options(parser: argparse.ArgumentParser, defaults: bool = True) -> None:
    """``--spacing``, ``--seed`` and ``--skin-exclude`` of a sampled skin (``defaults=False``: spacing and seed
    default to None, for verbs that fill them in later)."""
    if defaults:
        parser.add_argument(
            "--spacing", type=float, default=DEFAULT_SPACING, help="MP spacing [m] (default %(default)s)"
        )
        parser.add_argument("--seed", type=int, default=0, help="sampling seed (default %(default)s)")
    skin_exclude_option(parser)


def skin_exclude_option(parser: argparse.ArgumentParser) -> None:
    """``--skin-exclude PATTERN``: links that get no skin."""
    parser.add_argument(
        "--skin-exclude",
        dest="skin_exclude",
        action="append",
        metavar="LINK",
        help="a link (name or fnmatch pattern, e.g. pedestal or '*_collision*') that gets no skin (repeatable)",
    )


def robot_file_options(parser: argparse.ArgumentParser) -> None:
    """``--package-dir DIR`` (repeatable) and ``--allow-missing-meshes``: how a robot file's meshes are found."""
    parser.add_argument(
        "--package-dir",
        dest="package_dirs",
        action="append",
        metavar="DIR",
        help="folder holding a package that the robot file's package:// URIs name (repeatable; the URDF's own "
        "package tree and ROS_PACKAGE_PATH / AMENT_PREFIX_PATH are searched too)",
    )
    parser.add_argument(
        "--allow-missing-meshes",
        action="store_true",
        default=None,
        help="load a robot whose meshes cannot all be found, with a warning per mesh (those links get no skin); "
        "default: an error naming the first unresolved URI",
    )


def start_pose_option(parser: argparse.ArgumentParser) -> None:
    """``--start-pose JOINT=VALUE`` (repeatable): the robot's start pose of the tasks (``Robot.set_start_pose``)."""
    parser.add_argument(
        "--start-pose",
        dest="start_pose",
        action="append",
        metavar="JOINT=VALUE",
        help="start the tasks with this joint at VALUE [rad or m] (repeatable, or comma-separated); the joints "
        "not given as mgwarp.control.tasks.START_POSES has them, else neutral",
    )


def load_robot(path: str | None, args: argparse.Namespace | None = None):
    """The robot in ``path`` (URDF/MJCF/USD), or the shipped dual-arm robot for None; ``args``: the parsed
    options of :func:`robot_file_options` (package dirs, allow missing meshes) and :func:`start_pose_option`, if
    the verb has them."""
    from ..robot import Robot, parse_start_pose

    package_dirs = getattr(args, "package_dirs", None) or []
    allow = bool(getattr(args, "allow_missing_meshes", False))
    start_pose = parse_start_pose(getattr(args, "start_pose", None) or [])
    if path is None:
        if package_dirs or allow:
            raise ValueError("--package-dir and --allow-missing-meshes apply to a robot file; give one")
        return Robot.default(start_pose=start_pose)
    options = {"package_dirs": package_dirs} if package_dirs else {}
    return Robot.from_file(path, allow_missing_meshes=allow, start_pose=start_pose, **options)


def load_or_sample_skin(robot, skin_path: str | None, spacing: float, seed: int, exclude: list[str] | None = None):
    """The skin in ``skin_path``, or one sampled on ``robot`` at ``spacing`` [m] with ``seed``, without skin on
    the links ``exclude`` names (``Skin.sample(exclude_links=...)``)."""
    from ..skin import Skin

    if skin_path:
        if exclude:
            raise ValueError("--skin-exclude applies to a sampled skin, not to a skin file (--skin)")
        skin = Skin.load(skin_path, robot=robot)
    else:
        skin = Skin.sample(robot, spacing=spacing, seed=seed, exclude_links=exclude)
    report_missing_meshes(robot, skin)
    return skin


def report_missing_meshes(robot, skin) -> None:
    """Print to stderr, for a robot loaded with ``--allow-missing-meshes``, the skin each link that lost meshes
    carries (``mgwarp.skin.missing_mesh_losses``); nothing for a complete robot."""
    from ..skin import missing_mesh_losses

    rows = missing_mesh_losses(robot, skin)
    if not rows:
        return
    lost = [r for r in rows if r["collision_missing"]]
    lines = [
        f"mgwarp: warning: --allow-missing-meshes: {len(lost)} links lost collision meshes, and with them the MPs "
        f"those would carry (the skin has {skin.n_points} MPs):"
    ]
    for r in lost:
        what = (
            "no collision geometry left: all its skin is lost"
            if r["collision_left"] == 0
            else f"{r['collision_left']} collision shapes left"
        )
        meshes = f"{r['collision_missing']} collision mesh{'es' if r['collision_missing'] > 1 else ''} missing"
        lines.append(f"  {r['link']}: {r['mps']} MPs ({meshes}; {what})")
    visual = [r["link"] for r in rows if r["visual_missing"] and not r["collision_missing"]]
    if visual:
        lines.append(f"  visual meshes only, no MPs lost (skin lies on collision geometry): {', '.join(visual)}")
    print("\n".join(lines), file=sys.stderr)
