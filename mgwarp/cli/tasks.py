"""``mgwarp tasks``: the pushing tasks closed-loop, each controller in N perturbed worlds."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING

from ..defaults import CONTROLLERS, TASK_CHOICES, TASKS
from .common import (
    check_device,
    load_or_sample_skin,
    load_robot,
    positive_int,
    robot_file_options,
    skin_options,
    start_pose_option,
)

SYNOPSIS = ("mgwarp tasks --worlds N             the pushing tasks closed-loop in N perturbed worlds",)

if TYPE_CHECKING:
    from ..control.pushes import PlannerConfig


def planner_config_from_options(options: list[str]) -> PlannerConfig:
    """``PlannerConfig`` with ``KEY=VALUE`` overrides (each value parsed as its field's type: int, float, bool as
    true/false, ``none`` for a field that may be None)."""
    import dataclasses

    from ..control.pushes import PlannerConfig

    fields = {f.name: f for f in dataclasses.fields(PlannerConfig)}
    values = {}
    for text in options:
        key, sep, value = text.partition("=")
        if not sep or key not in fields:
            raise ValueError(f"--planner-option {text!r}: expected KEY=VALUE with KEY one of {', '.join(fields)}")
        kind = str(fields[key].type)
        try:
            if value.lower() == "none" and "None" in kind:
                values[key] = None
            elif kind.startswith("bool"):
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(value)
                values[key] = value.lower() in ("true", "1")
            else:
                values[key] = int(value) if kind.startswith("int") else float(value)
        except ValueError:
            raise ValueError(f"--planner-option {text!r}: {value!r} is not a valid {kind}") from None
    return PlannerConfig(**values)


def cmd_tasks(args: argparse.Namespace) -> int:
    """The pushing tasks closed-loop, each controller in ``--worlds`` perturbed worlds."""
    from ..control.controllers import checkpoint_skin
    from ..control.evaluate import run_tasks
    from ..control.runner import Perturbation
    from ..sim import SceneConfig

    device = check_device(args.device)
    robot = load_robot(args.robot, args)
    if args.region is not None and args.task != ["push"]:
        raise ValueError("--region chooses the pushing region of --task push (the paper's tasks have their own)")
    default = load_or_sample_skin(robot, args.skin, args.spacing, args.seed, args.skin_exclude)
    skin = checkpoint_skin(args.checkpoint, robot, default)
    perturbation = Perturbation(
        q0_std=args.q0_std,
        object_xy_std=args.xy_std,
        object_yaw_std=math.radians(args.yaw_std_deg),
        seed=args.perturb_seed,
        nominal_world=not args.no_nominal,
        observation_noise=1e-3 * args.obs_noise_mm,
    )
    config = SceneConfig().fast() if args.fast else SceneConfig()
    planner = planner_config_from_options(args.planner_option)
    out = Path(args.out)
    print(f"{len(args.task)} task(s) x {len(args.controller)} controller(s), {args.worlds} world(s) each on {device}")
    run_tasks(
        args.task,
        args.controller,
        robot,
        skin,
        out,
        n_worlds=args.worlds,
        device=device,
        perturbation=perturbation,
        scene_config=config,
        planner_config=planner,
        checkpoint=args.checkpoint,
        max_steps=args.max_steps,
        usd=not args.no_usd,
        log=lambda line: print(line, flush=True),
        capture=False if args.eager else None,
        avoidance=not args.no_avoidance,
        region=args.region,
        compile_planner=args.compile_planner,
    )
    print((out / "summary.md").read_text())
    print(f"summaries, per-world CSV and plots under {out}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    tasks = subparsers.add_parser(
        "tasks",
        help="the pushing tasks closed-loop in N perturbed worlds (robustness)",
        description="Each task with each controller in --worlds worlds at once (one Newton model); every world "
        "re-plans from its own object poses. World 0 starts nominal (unless --no-nominal), the others from the "
        "start configuration + N(0, --q0-std) and the objects moved by N(0, --xy-std) and turned by "
        "N(0, --yaw-std-deg). Writes TASK_CONTROLLER_summary.json, a per-world CSV, plots and summary.md; with one "
        "world also a USD stage per run.",
    )
    tasks.add_argument(
        "--task",
        nargs="+",
        choices=TASK_CHOICES,
        default=list(TASKS),
        help="tasks (default: the paper's two; push: one region pushes one box, for any robot)",
    )
    tasks.add_argument("--robot", help="robot file (default: the shipped dual-arm robot)")
    robot_file_options(tasks)
    start_pose_option(tasks)
    tasks.add_argument("--region", help="--task push: the skin region (link) that pushes (default right_hand)")
    tasks.add_argument("--controller", nargs="+", choices=CONTROLLERS, default=["dls"], help="default: dls")
    tasks.add_argument("--checkpoint", help="model file or training run folder (learned, hybrid)")
    tasks.add_argument("--worlds", type=positive_int, default=1, help="worlds per run (default %(default)s)")
    tasks.add_argument("--q0-std", type=float, default=0.0, help="start configuration noise [rad] (default 0)")
    tasks.add_argument("--xy-std", type=float, default=0.0, help="object start offset per axis [m] (default 0)")
    tasks.add_argument("--yaw-std-deg", type=float, default=0.0, help="object start yaw noise [deg] (default 0)")
    tasks.add_argument("--no-nominal", action="store_true", help="perturb world 0 too")
    tasks.add_argument(
        "--obs-noise-mm",
        type=float,
        default=0.0,
        help="Gaussian noise on the morphology the controller observes, per MP coordinate and step [mm] (default 0)",
    )
    tasks.add_argument("--perturb-seed", type=int, default=0, help="seed of the perturbations (default 0)")
    tasks.add_argument("--max-steps", type=positive_int, help="control steps per run (default: the task's 1500)")
    tasks.add_argument("--fast", action="store_true", help="SceneConfig.fast(): 2 substeps, one collision pass")
    tasks.add_argument("--no-usd", action="store_true", help="no USD stage for one-world runs")
    tasks.add_argument("--eager", action="store_true", help="no CUDA-graph capture of the step (CUDA)")
    tasks.add_argument(
        "--compile-planner",
        action="store_true",
        help="the planner's torch ops through torch.compile, compiled before the capture (ClosedLoop(compile_planner))",
    )
    tasks.add_argument(
        "--no-avoidance",
        action="store_true",
        help="the plans and controllers from before collision-free pushing (ClosedLoop(avoidance=False))",
    )
    tasks.add_argument(
        "--planner-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a PlannerConfig field, e.g. steer=3 or tolerance=0.003 (repeatable)",
    )
    tasks.add_argument("--device", default="cpu", help="cpu or cuda:N (default %(default)s)")
    tasks.add_argument("--out", default="runs/tasks", help="output folder (default %(default)s)")
    tasks.add_argument("--skin", help="skin file (default: the checkpoint's, else the default skin)")
    skin_options(tasks)
    tasks.set_defaults(func=cmd_tasks)
