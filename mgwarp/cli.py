"""The ``mgwarp`` command.

    mgwarp robot info [PATH]            links, DoF, limits, MPs per region
    mgwarp skin build [PATH] --out F    sample the skin and write it
    mgwarp data generate --pairs N --out DIR   IK traversals -> pair dataset (resumable)
    mgwarp data report DIR              per-split motion-feature distributions (JSON + PNG)
    mgwarp model list                   model presets with parameter counts and FLOPs
    mgwarp train --data DIR | --on-the-fly   train MorphoGuard (checkpoints, --resume)
    mgwarp eval CKPT --data DIR         metrics on a split (loss, joint error, morphology error)
    mgwarp export robot [PATH] --out F  USD stage of a robot with its skin (+ preview PNG)
    mgwarp tasks --worlds N             the pushing tasks closed-loop in N perturbed worlds
    mgwarp demo                         the main job on the embedded defaults (CPU)

Run ``mgwarp COMMAND --help`` for the options of each command.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

from .cliutil import int_at_least, positive_int, quiet_warp, run_command
from .defaults import COLOR_BY, DEFAULT_SPACING
from .model.presets import PAPER_N_DOF, PAPER_N_POINTS
from .train_config import DISTRIBUTED_BACKENDS, ON_THE_FLY_EVAL_BATCHES, ON_THE_FLY_STEPS_PER_EPOCH, TrainConfig

#: What Ctrl-C leaves behind: every file is written atomically, every finished shard/checkpoint is kept.
INTERRUPTED = "what was written is complete — rerun with --resume to continue (mgwarp demo: rerun the same command)"


def _load_robot(path: str | None):
    from .robot import Robot

    return Robot.default() if path is None else Robot.from_file(path)


def _load_or_sample_skin(robot, skin_path: str | None, spacing: float, seed: int):
    from .skin import Skin

    if skin_path:
        return Skin.load(skin_path, robot=robot)
    return Skin.sample(robot, spacing=spacing, seed=seed)


def cmd_robot_info(args: argparse.Namespace) -> int:
    robot = _load_robot(args.path)
    print(robot.summary())
    skin = _load_or_sample_skin(robot, args.skin, args.spacing, args.seed)
    print(f"\nskin: {skin.n_points} MPs, spacing {skin.spacing * 1000:.1f} mm, seed {skin.seed}")
    for region, count in skin.counts_by_region().items():
        print(f"  {region:<28s} {count:>5d}")
    return 0


def cmd_skin_build(args: argparse.Namespace) -> int:
    from .skin import Skin

    robot = _load_robot(args.path)
    skin = Skin.sample(robot, spacing=args.spacing, seed=args.seed)
    out = Path(args.out)
    path = skin.save(out / "skin.npz" if out.is_dir() else out)
    print(f"wrote {path}: {skin.n_points} MPs on {robot.name} ({len(skin.region_names)} regions)")
    return 0


#: ``data generate`` options that default to the dataset's saved settings with ``--resume`` (else to these).
_GENERATE_DEFAULTS = {
    "pairs": 20000,
    "steps": 400,
    "ik_iterations": 3,
    "hold_pinned": False,
    "traversals_per_shard": 256,
    "store_morphology": False,
    "seed": 0,
}


def _generate_settings(args: argparse.Namespace) -> argparse.Namespace:
    """``data generate`` options with the ones not given filled in: from the dataset's manifest when resuming one
    (the saved robot and skin too), else from the defaults. Options given explicitly are kept, so that a
    difference from the saved settings is reported by ``generate_dataset``."""
    from .data.store import MANIFEST, read_manifest

    args = argparse.Namespace(**vars(args))
    saved = {}
    if args.resume and (Path(args.out) / MANIFEST).is_file():
        config = read_manifest(args.out)["config"]
        saved = {
            "pairs": config["n_pairs"],
            "steps": config["traversal"]["steps"],
            "ik_iterations": config["traversal"]["ik_iterations"],
            "hold_pinned": config["traversal"].get("hold_pinned", False),
            "traversals_per_shard": config["traversals_per_shard"],
            "store_morphology": config["store_morphology"],
            "seed": config["seed"],
        }
        if args.robot is None and config["robot"] != "default":
            args.robot = config["robot"]
        if args.skin is None and args.spacing is None:
            args.skin = str(Path(args.out) / "skin.npz")
    for key, default in _GENERATE_DEFAULTS.items():
        if getattr(args, key) is None:
            setattr(args, key, saved.get(key, default))
    if args.spacing is None:
        args.spacing = DEFAULT_SPACING
    return args


def cmd_data_generate(args: argparse.Namespace) -> int:
    import numpy as np
    import warp as wp

    from .data.store import generate_dataset
    from .data.traversal import TraversalConfig

    args = _generate_settings(args)
    try:  # fail before loading, sampling or writing anything
        wp.get_device(args.device)
    except ValueError as exc:
        raise ValueError(f"unknown Warp device {args.device!r} ({exc}); use e.g. 'cpu' or 'cuda:0'") from None
    traversal = TraversalConfig(steps=args.steps, ik_iterations=args.ik_iterations, hold_pinned=args.hold_pinned)
    robot = _load_robot(args.robot)
    robot.require_dof("data generation")
    skin = _load_or_sample_skin(robot, args.skin, args.spacing, args.seed)
    t0 = time.perf_counter()
    manifest = generate_dataset(
        args.out,
        args.pairs,
        robot=robot,
        skin=skin,
        seed=args.seed,
        traversal=traversal,
        traversals_per_shard=args.traversals_per_shard,
        device=args.device,
        resume=args.resume,
        store_morphology=args.store_morphology,
        max_shards=args.max_shards,
        workers=args.workers,
    )
    done = sum(s["n_pairs"] for s in manifest["shards"])
    by_split = np.zeros(3, dtype=np.int64)
    for shard in manifest["shards"]:
        by_split += shard["n_pairs_by_split"]
    state = "complete" if manifest["complete"] else "incomplete (run again with --resume)"
    print(f"{args.out}: {done} pairs in {len(manifest['shards'])} shards, {state}")
    print(f"  train/val/test pairs: {by_split[0]}/{by_split[1]}/{by_split[2]}; {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_data_report(args: argparse.Namespace) -> int:
    from .data.report import split_report
    from .data.store import incomplete_warning, read_manifest

    report = split_report(args.path, args.out)
    print("| feature | split | mean | std | KS p vs train |\n|---|---|---:|---:|---:|")
    for key, entry in report["features"].items():
        for split, s in entry.items():
            if s["mean"] is None:
                print(f"| {key} | {split} | (no pairs) | | |")
                continue
            p = s.get("ks_pvalue_vs_train")
            print(f"| {key} | {split} | {s['mean']:.4g} | {s['std']:.4g} | {'' if p is None else f'{p:.3f}'} |")
    print(f"plot: {Path(args.out or args.path) / 'split_distributions.png'}")
    warning = incomplete_warning(read_manifest(args.path), args.path)
    if warning:
        print(f"mgwarp: {warning}", file=sys.stderr)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The whole pipeline on the embedded defaults: data -> model -> closed-loop tasks -> tables, plots, USD."""
    import numpy as np

    from .data.pairs import SPLITS
    from .data.report import split_report
    from .data.store import DatasetError, generate_dataset, read_manifest
    from .data.stream import DatasetPairs
    from .model import CheckpointError
    from .train import evaluate, format_metrics_table, train

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    robot = _load_robot(None)
    skin = _load_or_sample_skin(robot, None, args.spacing, args.seed)
    print(f"[1/4] robot {robot.name}: {robot.dof_count} DoF, skin {skin.n_points} MPs", flush=True)
    _check_demo_skin(robot, skin)
    data_dir = out / "data"
    print(f"[2/4] dataset {data_dir}: {args.pairs} pairs", flush=True)  # headers before the work they head
    try:
        generate_dataset(
            data_dir, args.pairs, robot=robot, skin=skin, seed=args.seed, device=args.device, resume=data_dir.exists()
        )
    except DatasetError as exc:
        raise DatasetError(f"{exc}{_demo_hint(out)}") from exc
    split_report(data_dir)  # split_report.json + split_distributions.png beside the shards
    shards = read_manifest(data_dir)["shards"]
    by_split = dict(zip(SPLITS, np.sum([s["n_pairs_by_split"] for s in shards], axis=0).tolist(), strict=True))
    print(f"  by split {by_split}", flush=True)
    config = TrainConfig(
        preset=None,
        model={"width": args.width, "depth": args.depth, "encoder_hidden": 0},
        epochs=args.epochs,
        batch_size=256,
        lr=2e-3,
        warmup_steps=20,
        device=args.device,
        out_dir=str(out / "model"),
        seed=args.seed,
        data=str(data_dir),
    )
    source = DatasetPairs(data_dir, "train", batch_size=config.batch_size, device=args.device, seed=args.seed)
    val = DatasetPairs(data_dir, "val", batch_size=512, device=args.device, shuffle=False)
    resume = (out / "model" / "checkpoints").is_dir()
    epochs = f"{args.epochs} epoch{'' if args.epochs == 1 else 's'}"
    print(f"[3/4] model: MLP {args.depth} x {args.width}, {epochs} on {args.device}", flush=True)
    try:
        summary = train(config, source, val, robot, skin, resume=resume)
    except CheckpointError as exc:
        raise CheckpointError(f"{exc}{_demo_hint(out)}") from exc
    test = DatasetPairs(data_dir, "test", batch_size=512, device=args.device, shuffle=False)
    metrics = evaluate(summary["run_dir"], test, robot, skin, device=args.device)
    print("  test split:")
    print(format_metrics_table(metrics, title="test"))
    print("[4/4] closed-loop tasks: each task with the dls, learned and hybrid controllers", flush=True)
    print(f"  {_demo_tasks(robot, skin, summary['run_dir'], out, args)}")
    print(f"done in {time.perf_counter() - t0:.0f} s; outputs under {out}")
    return 0


def _demo_hint(out: Path) -> str:
    """What to do when ``out`` holds a demo made with other options."""
    return (
        f"\n  mgwarp demo resumes from what {out} holds, so its options must match the earlier run's: "
        f"give a new folder (--out NEW_DIR) to run with other options, or rerun with the earlier ones"
    )


def _check_demo_skin(robot, skin) -> None:
    """Fail before any data or training if the tasks' planners cannot use this skin (e.g. too coarse a forearm)."""
    from .control.planner import PushPlanner
    from .control.tasks import TASKS, make_task

    for name in TASKS:
        spec = make_task(name, robot)
        shapes = {o.name: (o.kind, tuple(o.size)) for o in spec.objects}
        try:
            PushPlanner(robot, skin, shapes, spec.stages, spec.q0)
        except ValueError as e:
            raise ValueError(f"task {name!r} cannot run on this skin ({skin.spacing} m spacing): {e}") from e


def _demo_tasks(robot, skin, checkpoint, out: Path, args: argparse.Namespace) -> str:
    from .control.controllers import SHIPPED_MODEL, checkpoint_skin
    from .control.evaluate import run_tasks
    from .control.tasks import TASKS

    if checkpoint_skin(SHIPPED_MODEL, robot).point_difference(skin) is None:
        model, which = SHIPPED_MODEL, f"the shipped model ({SHIPPED_MODEL.name}, trained on local moves)"
    else:
        model, which = checkpoint, "the model trained above (the shipped one is for the default skin)"
    print(f"      learned and hybrid run {which}", flush=True)
    run_tasks(
        list(TASKS),
        ["dls", "learned", "hybrid"],
        robot,
        skin,
        out,
        device=args.device,
        checkpoint=model,
        max_steps=args.max_steps,
        log=lambda line: print(f"      {line}", flush=True),
    )
    print((out / "summary.md").read_text())
    return f"summary {out / 'summary.md'}, plots {out / 'plots'}, USD {out}/*.usd (every run)"


def _planner_config(options: list[str]):
    """``PlannerConfig`` with ``KEY=VALUE`` overrides (values as numbers; ``none`` for None)."""
    import dataclasses

    from .control.planner import PlannerConfig

    fields = {f.name: f for f in dataclasses.fields(PlannerConfig)}
    values = {}
    for text in options:
        key, sep, value = text.partition("=")
        if not sep or key not in fields:
            raise ValueError(f"--planner-option {text!r}: expected KEY=VALUE with KEY one of {', '.join(fields)}")
        try:
            values[key] = (
                None
                if value.lower() == "none"
                else (int(value) if key in ("max_wait", "ik_iterations", "max_repushes") else float(value))
            )
        except ValueError:
            raise ValueError(f"--planner-option {text!r}: {value!r} is not a number") from None
    return PlannerConfig(**values)


def cmd_tasks(args: argparse.Namespace) -> int:
    """The pushing tasks closed-loop, each controller in ``--worlds`` perturbed worlds."""
    from .cliutil import check_device
    from .control.controllers import checkpoint_skin
    from .control.evaluate import run_tasks
    from .control.runner import Perturbation
    from .sim import SceneConfig

    device = check_device(args.device)
    robot = _load_robot(None)
    default = _load_or_sample_skin(robot, args.skin, args.spacing, args.seed)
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
    planner = _planner_config(args.planner_option)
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
    )
    print((out / "summary.md").read_text())
    print(f"summaries, per-world CSV and plots under {out}")
    return 0


def _command(module: str, name: str) -> Callable[[argparse.Namespace], int]:
    """The command ``module.name``, imported when it runs rather than when the parser is built: ``--help`` loads
    neither Newton, Warp nor torch."""

    def run(args: argparse.Namespace) -> int:
        return getattr(importlib.import_module(module), name)(args)

    run.__name__ = run.__qualname__ = name
    return run


def build_parser() -> argparse.ArgumentParser:
    """The ``mgwarp`` parser; building it (and ``--help``) imports no heavy module."""
    parser = argparse.ArgumentParser(prog="mgwarp", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    def skin_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--spacing", type=float, default=DEFAULT_SPACING, help="MP spacing [m] (default %(default)s)")
        p.add_argument("--seed", type=int, default=0, help="sampling seed (default %(default)s)")

    robot = sub.add_parser("robot", help="inspect a robot").add_subparsers(dest="robot_command", required=True)
    info = robot.add_parser("info", help="links, DoF, joint limits and MPs per region")
    info.add_argument("path", nargs="?", help="URDF/MJCF/USD file (default: the shipped dual-arm robot)")
    info.add_argument("--skin", help="skin file to report instead of sampling one")
    skin_options(info)
    info.set_defaults(func=cmd_robot_info)

    skin = sub.add_parser("skin", help="build skins").add_subparsers(dest="skin_command", required=True)
    build = skin.add_parser("build", help="sample MPs over a robot's collision geometry and save them")
    build.add_argument("path", nargs="?", help="URDF/MJCF/USD file (default: the shipped dual-arm robot)")
    build.add_argument("--out", required=True, help="output .npz file, or a folder to write skin.npz into")
    skin_options(build)
    build.set_defaults(func=cmd_skin_build)

    data = sub.add_parser("data", help="datasets").add_subparsers(dest="data_command", required=True)
    gen = data.add_parser("generate", help="traverse the workspace with DLS IK and store training pairs")
    resumed = "; with --resume: the dataset's"
    gen.add_argument("--pairs", type=positive_int, help=f"pairs to generate (paper: 1300000; default 20000{resumed})")
    gen.add_argument("--out", required=True, help="dataset folder")
    gen.add_argument("--robot", help=f"robot file (default: the shipped dual-arm robot{resumed})")
    gen.add_argument("--skin", help=f"skin file (default: sample one with --spacing/--seed{resumed})")
    gen.add_argument("--steps", type=positive_int, help=f"states per traversal (default 400{resumed})")
    gen.add_argument("--ik-iterations", type=positive_int, help=f"DLS iterations per step (default 3{resumed})")
    gen.add_argument(
        "--hold-pinned",
        action="store_true",
        default=None,
        help="IK holds a dof pinned at a joint limit and re-solves the others: far fewer states off their targets "
        f"near the limits (default off, as the recorded datasets{resumed})",
    )
    gen.add_argument(
        "--traversals-per-shard",
        type=positive_int,
        help=f"traversals run as one IK batch and stored per shard (default 256{resumed})",
    )
    gen.add_argument("--device", default="cpu", help="Warp device (default %(default)s)")
    gen.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    gen.add_argument("--store-morphology", action="store_true", default=None, help="also store M per state (large)")
    gen.add_argument("--max-shards", type=positive_int, help="stop after this many new shards (resume later)")
    gen.add_argument(
        "--workers",
        type=positive_int,
        default=1,
        help="processes making shards at once, --device cpu only (default %(default)s; the same files)",
    )
    gen.add_argument("--spacing", type=float, help=f"MP spacing [m] (default {DEFAULT_SPACING}{resumed} skin)")
    gen.add_argument("--seed", type=int, help=f"sampling seed (default 0{resumed})")
    gen.set_defaults(func=cmd_data_generate)
    rep = data.add_parser("report", help="per-split motion-feature distributions and KS tests")
    rep.add_argument("path", help="dataset folder")
    rep.add_argument("--out", help="output folder (default: the dataset folder)")
    rep.set_defaults(func=cmd_data_report)

    add_train_commands(sub)
    add_export_commands(sub)

    demo = sub.add_parser(
        "demo",
        help="the main job on the embedded defaults",
        description="Data -> model -> closed-loop tasks -> tables, plots and USD, on the embedded defaults. An "
        "existing --out is resumed (the dataset and training continue where they stopped), so rerunning after "
        "an interruption continues; to change --pairs, --epochs, --width, --depth, --spacing or --seed, give a "
        "new --out.",
    )
    demo.add_argument(
        "--out", default="runs/demo", help="output folder; an existing one is resumed (default %(default)s)"
    )
    demo.add_argument("--device", default="cpu", help="Warp device (default %(default)s)")
    demo.add_argument("--pairs", type=int, default=100000, help="dataset size, ~400 traversals (default %(default)s)")
    demo.add_argument("--epochs", type=int, default=2, help="training epochs (default %(default)s)")
    demo.add_argument("--width", type=int, default=256, help="MLP width (default %(default)s)")
    demo.add_argument("--depth", type=int, default=3, help="residual blocks (default %(default)s)")
    demo.add_argument("--max-steps", type=int, default=1000, help="control steps per task (default %(default)s)")
    skin_options(demo)
    demo.set_defaults(func=cmd_demo)

    from .defaults import CONTROLLERS, TASKS

    tasks = sub.add_parser(
        "tasks",
        help="the pushing tasks closed-loop in N perturbed worlds (robustness)",
        description="Each task with each controller in --worlds worlds at once (one Newton model); every world "
        "re-plans from its own object poses. World 0 starts nominal (unless --no-nominal), the others from the "
        "start configuration + N(0, --q0-std) and the objects moved by N(0, --xy-std) and turned by "
        "N(0, --yaw-std-deg). Writes TASK_CONTROLLER_summary.json, a per-world CSV, plots and summary.md; with one "
        "world also a USD stage per run.",
    )
    tasks.add_argument("--task", nargs="+", choices=TASKS, default=list(TASKS), help="tasks (default: both)")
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
    return parser


def add_train_commands(subparsers: argparse._SubParsersAction) -> None:
    """Registers ``train``, ``eval`` and ``model list`` on the ``mgwarp`` command's subparsers.

    Each sets ``func`` (``args.func(args) -> exit code``); errors are raised as ValueError / FileNotFoundError.
    """
    d = TrainConfig()
    raw = argparse.RawDescriptionHelpFormatter
    p = subparsers.add_parser(
        "train",
        help="train a MorphoGuard model",
        formatter_class=raw,
        description="Train a MorphoGuard model on dataset shards or on pairs generated on the fly, writing a run\n"
        "directory (config.json, metrics.csv, loss.png, checkpoints/).",
        epilog="examples:\n"
        "  mgwarp train --preset small_5m --data data/pairs --epochs 20 --out runs/small\n"
        "  mgwarp train --on-the-fly --steps-per-epoch 500 --device cuda:0 --out runs/otf\n"
        "  mgwarp train --out runs/small --resume      # continue with the saved settings\n"
        "  torchrun --nproc-per-node 4 -m mgwarp.cli train --distributed --data data/pairs --device cuda \\\n"
        "      --batch-size 1024 --out runs/ddp         # 4 GPUs, 256 samples per GPU and step",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--data", metavar="DIR", help="dataset folder (shards + manifest; train and val splits)")
    src.add_argument("--on-the-fly", action="store_true", help="generate pairs with Warp IK (shipped robot)")
    p.add_argument(
        "--skin", metavar="FILE", help="skin .npz for --on-the-fly (default: the run's on resume, else sampled)"
    )
    p.add_argument(
        "--preset", metavar="NAME", help=f"model preset (default {d.preset}; `mgwarp model list` shows them)"
    )
    p.add_argument("--config", metavar="FILE.json", help="model config overrides as JSON (may name a base 'preset')")
    p.add_argument("--out", default=d.out_dir, metavar="DIR", help="run directory (default %(default)s)")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint of --out")
    p.add_argument(
        "--time-limit",
        type=float,
        metavar="S",
        help="end within S seconds: stop after the last epoch that fits, checkpointed; --resume continues "
        "(default: no limit)",
    )
    p.add_argument("--epochs", type=int, metavar="N", help=f"epochs (default {d.epochs})")
    p.add_argument(
        "--steps-per-epoch",
        type=int,
        metavar="N",
        help=f"steps per epoch (default: one pass; {ON_THE_FLY_STEPS_PER_EPOCH} on the fly)",
    )
    p.add_argument(
        "--batch-size",
        type=int,
        metavar="N",
        help=f"samples per step, the global batch with --distributed (split evenly; default {d.batch_size})",
    )
    p.add_argument("--lr", type=float, metavar="X", help=f"peak AdamW learning rate (default {d.lr})")
    p.add_argument("--weight-decay", type=float, metavar="X", help=f"AdamW weight decay (default {d.weight_decay})")
    p.add_argument(
        "--warmup-steps",
        type=int,
        metavar="N",
        help=f"linear warm-up steps before the cosine decay (default {d.warmup_steps})",
    )
    p.add_argument("--min-lr-ratio", type=float, metavar="X", help=f"final lr / peak lr (default {d.min_lr_ratio})")
    p.add_argument("--grad-clip", type=float, metavar="X", help=f"max gradient norm, 0 = off (default {d.grad_clip})")
    p.add_argument("--amp", action=argparse.BooleanOptionalAction, help="bf16 autocast on CUDA (default on)")
    p.add_argument(
        "--cudnn-benchmark",
        action=argparse.BooleanOptionalAction,
        help="let cuDNN time its convolution algorithms on CUDA (default off)",
    )
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, help="torch.compile the loss (default off)")
    p.add_argument(
        "--cuda-graph",
        action=argparse.BooleanOptionalAction,
        help="on CUDA, replay each optimiser step from one captured CUDA graph (default on; no effect on CPU, "
        "with --compile or --distributed)",
    )
    p.add_argument("--seed", type=int, metavar="N", help=f"seed of weights, noise and data order (default {d.seed})")
    p.add_argument("--device", metavar="DEV", help=f"torch device, e.g. cuda:0 (default {d.device})")
    p.add_argument(
        "--val-batches", type=int, metavar="N", help=f"validation batches per epoch, 0 = all (default {d.val_batches})"
    )
    p.add_argument(
        "--norm-batches", type=int, metavar="N", help=f"batches to fit the normaliser on (default {d.norm_batches})"
    )
    p.add_argument(
        "--checkpoint-every", type=int, metavar="N", help=f"epochs between checkpoints (default {d.checkpoint_every})"
    )
    p.add_argument("--keep-checkpoints", type=int, metavar="N", help=f"checkpoints kept (default {d.keep_checkpoints})")
    p.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, help="progress bar and epoch lines (default on)"
    )
    p.add_argument(
        "--distributed",
        action="store_true",
        help="one process of a torchrun job: DistributedDataParallel on cuda:LOCAL_RANK (or the CPU), data "
        "sharded by rank, rank 0 writes the run",
    )
    p.add_argument(
        "--backend",
        choices=DISTRIBUTED_BACKENDS,
        help="torch.distributed backend (default: nccl on CUDA, gloo on the CPU)",
    )
    p.set_defaults(func=_command("mgwarp.train", "cmd_train"))

    e = subparsers.add_parser(
        "eval",
        help="evaluate a trained model",
        description="Loss, joint error [deg] and morphology error [mm] of a model, as a Markdown table.",
    )
    e.add_argument("checkpoint", metavar="CKPT", help="model .safetensors, checkpoint folder or run directory")
    src = e.add_mutually_exclusive_group()
    src.add_argument("--data", metavar="DIR", help="dataset folder")
    src.add_argument("--on-the-fly", action="store_true", help="generate pairs with Warp IK (shipped robot)")
    e.add_argument("--split", default="test", help="dataset split (default %(default)s)")
    e.add_argument("--skin", metavar="FILE", help="skin .npz for --on-the-fly (default: the run's skin.npz)")
    e.add_argument(
        "--batches",
        type=int_at_least(0),
        default=0,
        help=f"batches to evaluate, 0 = all ({ON_THE_FLY_EVAL_BATCHES} on the fly)",
    )
    e.add_argument("--batch-size", type=int, default=d.batch_size, help="samples per batch (default %(default)s)")
    e.add_argument("--device", default="cpu", help="torch device (default %(default)s)")
    e.add_argument("--seed", type=int, default=12345, help="seed of the on-the-fly pairs (default %(default)s)")
    e.add_argument("--json", metavar="FILE", help="also write the metrics as JSON")
    e.set_defaults(func=_command("mgwarp.train", "cmd_eval"))

    model = subparsers.add_parser("model", help="the MorphoGuard model zoo")
    model_sub = model.add_subparsers(dest="model_command", required=True)
    ls = model_sub.add_parser("list", help="presets with parameters and FLOPs next to the paper's")
    ls.add_argument("--n-points", type=int, default=PAPER_N_POINTS, help="material points N (default %(default)s)")
    ls.add_argument("--n-dof", type=int, default=PAPER_N_DOF, help="joints (default %(default)s)")
    ls.set_defaults(func=_command("mgwarp.train", "cmd_model_list"))


def add_export_commands(subparsers: argparse._SubParsersAction) -> None:
    """Register ``export robot [PATH] --skin FILE --out robot.usda [--q ...]`` on the top-level subparsers."""
    export = subparsers.add_parser("export", help="write USD stages for offline viewing")
    commands = export.add_subparsers(dest="export_command", required=True)
    robot = commands.add_parser("robot", help="a static USD stage of a robot and its skin, with a PNG preview")
    robot.add_argument("path", nargs="?", help="URDF/MJCF/USD file (default: the shipped dual-arm robot)")
    robot.add_argument("--skin", help="skin file (default: sample one with --spacing/--seed)")
    robot.add_argument("--out", default="robot.usda", help="output .usda/.usd/.usdc file (default %(default)s)")
    robot.add_argument("--q", type=float, nargs="+", metavar="Q", help="joint coordinates [rad|m] (default: neutral)")
    robot.add_argument("--color-by", choices=COLOR_BY, default="region", help="MP colours (default %(default)s)")
    robot.add_argument("--spacing", type=float, default=DEFAULT_SPACING, help="MP spacing [m] (default %(default)s)")
    robot.add_argument("--seed", type=int, default=0, help="skin sampling seed (default %(default)s)")
    robot.set_defaults(func=_command("mgwarp.usd", "cmd_export_robot"))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    quiet_warp()
    return run_command("mgwarp", args.func, args, interrupted=INTERRUPTED)


if __name__ == "__main__":
    sys.exit(main())
