"""``mgwarp data generate`` and ``mgwarp data report``: pair datasets from IK traversals, and their splits."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..defaults import DEFAULT_SPACING, DEFAULT_TRACKED_REGIONS
from .common import (
    load_or_sample_skin,
    load_robot,
    positive_int,
    robot_file_options,
    skin_exclude_option,
    start_pose_option,
)

SYNOPSIS = (
    "mgwarp data generate --pairs N --out DIR   IK traversals -> pair dataset (resumable)",
    "mgwarp data report DIR              per-split motion-feature distributions (JSON + PNG)",
)


#: ``data generate`` options that default to the dataset's saved settings with ``--resume`` (else to these).
_GENERATE_DEFAULTS = {
    "pairs": 20000,
    "steps": 400,
    "ik_iterations": 3,
    "hold_pinned": False,
    "traversals_per_shard": 256,
    "store_morphology": False,
    "seed": 0,
    "tracked_regions": list(DEFAULT_TRACKED_REGIONS),
}


def _generate_settings(args: argparse.Namespace) -> argparse.Namespace:
    """``data generate`` options with the ones not given filled in: from the dataset's manifest when resuming one
    (the saved robot and skin too), else from the defaults. Options given explicitly are kept, so that a
    difference from the saved settings is reported by ``generate_dataset``."""
    from ..data.store import MANIFEST, read_manifest

    args = argparse.Namespace(**vars(args))
    saved = {}
    if args.resume and not (Path(args.out) / MANIFEST).is_file():
        why = "the folder does not exist" if not Path(args.out).exists() else f"it has no {MANIFEST}"
        raise ValueError(
            f"--resume: {args.out} holds no dataset to resume ({why}; a run stopped before its first shard saves "
            "nothing, not even its settings); start it again without --resume, with the options it had"
        )
    if args.resume:
        config = read_manifest(args.out)["config"]
        saved = {
            "pairs": config["n_pairs"],
            "steps": config["traversal"]["steps"],
            "ik_iterations": config["traversal"]["ik_iterations"],
            "hold_pinned": config["traversal"].get("hold_pinned", False),
            "traversals_per_shard": config["traversals_per_shard"],
            "store_morphology": config["store_morphology"],
            "seed": config["seed"],
            "tracked_regions": list(config["traversal"].get("tracked_regions", DEFAULT_TRACKED_REGIONS)),
        }
        if args.robot is None and config["robot"] != "default":
            args.robot = config["robot"]
            options = config.get("robot_options", {})  # how the robot was loaded (package dirs, missing meshes)
            if args.package_dirs is None and options.get("package_dirs"):
                args.package_dirs = list(options["package_dirs"])
            if args.allow_missing_meshes is None:
                args.allow_missing_meshes = options.get("allow_missing_meshes")
        saved_pose = config.get("robot_options", {}).get("start_pose")  # the self-contact pairs' start pose
        if args.start_pose is None and saved_pose:
            args.start_pose = [f"{k}={v!r}" for k, v in saved_pose.items()]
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

    from ..data.store import generate_dataset
    from ..data.traversal import TraversalConfig

    args = _generate_settings(args)
    try:  # fail before loading, sampling or writing anything
        wp.get_device(args.device)
    except ValueError as exc:
        raise ValueError(f"unknown Warp device {args.device!r} ({exc}); use e.g. 'cpu' or 'cuda:0'") from None
    traversal = TraversalConfig(
        steps=args.steps,
        ik_iterations=args.ik_iterations,
        hold_pinned=args.hold_pinned,
        tracked_regions=tuple(args.tracked_regions),
    )
    robot = load_robot(args.robot, args)
    robot.require_dof("data generation")
    skin = load_or_sample_skin(robot, args.skin, args.spacing, args.seed, args.skin_exclude)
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
    from ..data.report import split_report
    from ..data.store import incomplete_warning, read_manifest

    report = split_report(args.path, args.out)
    print("| feature | split | mean | std | KS p vs train |\n|---|---|---:|---:|---:|")
    for key, entry in report["features"].items():
        for split, s in entry.items():
            if s["mean"] is None:
                print(f"| {key} | {split} | (no pairs) | | |")
                continue
            p = s.get("ks_pvalue_vs_train")
            print(f"| {key} | {split} | {s['mean']:.4g} | {s['std']:.4g} | {'' if p is None else f'{p:.3f}'} |")
    for split, c in report["collisions"].items():
        if c["states"]:
            print(
                f"{split}: {100 * c['self_contact_share']:.2f}% of {c['states']} states in self-contact, "
                f"{100 * c['table_share']:.2f}% in the table"
            )
    print(f"plot: {Path(args.out or args.path) / 'split_distributions.png'}")
    warning = incomplete_warning(read_manifest(args.path), args.path)
    if warning:
        print(f"mgwarp: {warning}", file=sys.stderr)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    data = subparsers.add_parser("data", help="datasets").add_subparsers(dest="data_command", required=True)
    gen = data.add_parser("generate", help="traverse the workspace with DLS IK and store training pairs")
    resumed = "; with --resume: the dataset's"
    gen.add_argument("--pairs", type=positive_int, help=f"pairs to generate (paper: 1300000; default 20000{resumed})")
    gen.add_argument("--out", required=True, help="dataset folder")
    gen.add_argument("--robot", help=f"robot file (default: the shipped dual-arm robot{resumed})")
    robot_file_options(gen)
    start_pose_option(gen)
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
    skin_exclude_option(gen)
    gen.add_argument(
        "--tracked-region",
        dest="tracked_regions",
        action="append",
        metavar="REGION",
        help="a skin region (a link name) whose outermost MP the traversals track (repeatable; default: the shipped "
        f"robot's hands and forearms{resumed})",
    )
    gen.set_defaults(func=cmd_data_generate)
    rep = data.add_parser("report", help="per-split motion-feature distributions and KS tests")
    rep.add_argument("path", help="dataset folder")
    rep.add_argument("--out", help="output folder (default: the dataset folder)")
    rep.set_defaults(func=cmd_data_report)
