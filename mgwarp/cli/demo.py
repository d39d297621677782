"""``mgwarp demo``: the whole pipeline on the embedded defaults (data -> model -> closed-loop tasks)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .common import load_or_sample_skin, load_robot, skin_options

SYNOPSIS = ("mgwarp demo                         the main job on the embedded defaults (CPU)",)


def cmd_demo(args: argparse.Namespace) -> int:
    """The whole pipeline on the embedded defaults: data -> model -> closed-loop tasks -> tables, plots, USD."""
    import numpy as np

    from ..data.pairs import SPLITS
    from ..data.report import split_report
    from ..data.store import DatasetError, generate_dataset, read_manifest
    from ..data.stream import DatasetPairs
    from ..model import CheckpointError
    from ..train import evaluate, format_metrics_table, train
    from ..train.config import TrainConfig

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    robot = load_robot(None)
    skin = load_or_sample_skin(robot, None, args.spacing, args.seed, args.skin_exclude)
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
    from ..control.planner import PushPlanner
    from ..control.tasks import make_task
    from ..defaults import TASKS

    for name in TASKS:
        spec = make_task(name, robot)
        shapes = {o.name: (o.kind, tuple(o.size)) for o in spec.objects}
        try:
            PushPlanner(robot, skin, shapes, spec.stages, spec.q0)
        except ValueError as e:
            raise ValueError(f"task {name!r} cannot run on this skin ({skin.spacing} m spacing): {e}") from e


def _demo_tasks(robot, skin, checkpoint, out: Path, args: argparse.Namespace) -> str:
    from ..control.controllers import SHIPPED_MODEL, checkpoint_skin
    from ..control.evaluate import run_tasks
    from ..defaults import TASKS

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


def register(subparsers: argparse._SubParsersAction) -> None:
    demo = subparsers.add_parser(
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
