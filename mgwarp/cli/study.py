"""``mgwarp study``: the measurements behind RESULTS.md's tables (:mod:`mgwarp.studies`), one verb each."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..defaults import TASKS
from .common import check_device, positive_int

SYNOPSIS = ("mgwarp study NAME                   the measurements behind RESULTS.md (mgwarp study --help)",)


def cmd_learned(args: argparse.Namespace) -> int:
    """``mgwarp study learned``."""
    import torch

    from ..control.learned import PolicyConfig
    from ..studies.learned import evaluate_learned

    torch.set_num_threads(args.threads)
    policy = PolicyConfig(
        iterations=args.iterations,
        gain=args.gain,
        structural_zero=not args.no_zero,
        query_scale=args.query_scale,
        max_step=args.max_step,
    )
    log = lambda line: print(line, flush=True)  # noqa: E731
    evaluate_learned(args.checkpoint, policy, args.tasks, args.max_steps, args.noise_mm, args.out, log)
    return 0


def cmd_variants(args: argparse.Namespace) -> int:
    """``mgwarp study variants``."""
    import torch

    from ..studies.learned import VARIANTS, run_variants

    torch.set_num_threads(1)
    names = list(VARIANTS) if args.variants == ["all"] else args.variants
    log = lambda line: print(line, flush=True)  # noqa: E731
    run_variants(args.checkpoint, names, args.tasks, args.controllers, args.iterations, args.out, log)
    return 0


def cmd_hybrid_budget(args: argparse.Namespace) -> int:
    """``mgwarp study hybrid-budget``."""
    import json

    from ..studies.learned import format_hybrid_budget, hybrid_budget

    rows = hybrid_budget(args.task, args.max_steps)
    print(format_hybrid_budget(rows))
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))
    return 0


def parse_gains(text: str) -> list[float]:
    """argparse type: a comma list of finite gains >= 0."""
    try:
        gains = [float(g) for g in text.split(",") if g.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"gains must be a comma list of numbers, got {text!r}") from None
    if not gains or not all(math.isfinite(g) and g >= 0 for g in gains):
        raise argparse.ArgumentTypeError(f"gains must be finite and >= 0, got {text!r}")
    return gains


def cmd_probe(args: argparse.Namespace) -> int:
    """``mgwarp study probe``."""
    from ..studies.probe import run_probe

    device = check_device(args.device)
    out = Path(args.out)
    text = run_probe(args.checkpoint, args.gains, args.data, args.skin, args.steps, args.pairs, args.seed, device, out)
    print(text)
    print(f"wrote {out / 'probe.md'}, {out / 'probe.json'}, {out / 'convergence.png'}")
    return 0


def cmd_split_gap(args: argparse.Namespace) -> int:
    """``mgwarp study split-gap``."""
    from ..studies.split_gap import run_split_gap

    device = check_device(args.device)
    print(run_split_gap(args.run, args.data, args.pairs, args.batch_size, device, args.seed, args.out))
    return 0


def cmd_clearance_runs(args: argparse.Namespace) -> int:
    """``mgwarp study clearance-runs``."""
    from ..studies.clearance import clearance_runs

    clearance_runs(
        args.out,
        args.task or list(TASKS),
        avoid=args.avoid,
        margin=args.margin,
        table_clearance=args.table_clearance,
        weight=args.weight,
        table_weight=args.table_weight,
        planner_avoid=args.planner_avoid,
        planner_weight=args.planner_weight,
        planner_margin=args.planner_margin,
        face_table_clearance=args.face_table_clearance,
        max_steps=args.max_steps,
        suffix=args.suffix,
        log=lambda line: print(line, flush=True),
    )
    return 0


def cmd_clearance_data(args: argparse.Namespace) -> int:
    """``mgwarp study clearance-data``."""
    import json

    from ..studies.clearance import dataset_clearance

    summary = dataset_clearance(
        args.n, args.seed, args.clearance, args.steps, args.margin, args.weight, not args.no_ik, args.hold_pinned
    )
    text = json.dumps(summary, indent=1)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


def cmd_clearance_local(args: argparse.Namespace) -> int:
    """``mgwarp study clearance-local``."""
    import json

    from ..studies.clearance import local_clearance

    rows = local_clearance(args.states, args.pairs, args.batch_size, args.seed, log=lambda s: print(s, flush=True))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(rows, indent=1))
    return 0


def cmd_noise_curve(args: argparse.Namespace) -> int:
    """``mgwarp study noise-curve``."""
    import json

    from ..studies.noise import noise_curve, write_noise_curve

    if args.replot:
        write_noise_curve(json.loads((Path(args.out) / "noise_curve.json").read_text()), args.out)
        print(f"wrote {args.out}/noise_curve.csv, noise_curve.png")
        return 0
    models = {}
    for item in args.model:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--model expects NAME=PATH, got {item!r}")
        models[name] = path
    if not models:
        raise ValueError("--model NAME=PATH is required (repeatable) unless --replot")
    log = lambda line: print(line, flush=True)  # noqa: E731
    device = check_device(args.device)
    noise_curve(
        models,
        args.out,
        args.sigmas_mm,
        args.iterations,
        args.tasks,
        args.worlds,
        device,
        args.seed,
        args.max_steps,
        log,
    )
    print(f"wrote {args.out}/noise_curve.json, .csv, .png")
    return 0


def cmd_heldout(args: argparse.Namespace) -> int:
    """``mgwarp study heldout``."""
    from ..studies.heldout import heldout_local

    heldout_local(args.runs, args.pairs, args.seed, args.out, lambda line: print(line, flush=True))
    return 0


def _add(commands: argparse._SubParsersAction, name: str, func, help: str, module: str) -> argparse.ArgumentParser:
    """A ``mgwarp study NAME`` parser whose description is ``mgwarp.studies.MODULE``'s docstring, read from its
    file: ``--help`` imports nothing heavy."""
    import ast
    import importlib.util

    source = Path(importlib.util.find_spec(f"mgwarp.studies.{module}").origin).read_text()
    doc = ast.get_docstring(ast.parse(source))
    p = commands.add_parser(name, help=help, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.set_defaults(func=func)
    return p


def register(subparsers: argparse._SubParsersAction) -> None:
    study = subparsers.add_parser("study", help="the measurements behind RESULTS.md's tables")
    commands = study.add_subparsers(dest="study_command", required=True)

    p = _add(commands, "learned", cmd_learned, "both pushing tasks with the learned controller alone", "learned")
    p.add_argument("--checkpoint", required=True, help="model file or training run folder")
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS, help="default: both")
    p.add_argument("--iterations", type=int, default=4, help="network evaluations per step (default %(default)s)")
    p.add_argument("--gain", type=float, default=1.0, help="(default %(default)s)")
    p.add_argument("--no-zero", action="store_true", help="no structural zero")
    p.add_argument("--query-scale", type=float, default=1.0, help="(default %(default)s)")
    p.add_argument("--max-step", type=float, default=0.02, help="per-step joint limit [rad] (default %(default)s)")
    p.add_argument("--max-steps", type=int, default=None, help="control steps at most (default: the task's)")
    p.add_argument("--noise-mm", type=float, default=0.0, help="Gaussian noise on the observed M0 [mm]")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default %(default)s)")
    p.add_argument("--out", default=None, help="folder of summary.json (default: not written)")

    p = _add(commands, "variants", cmd_variants, "task variants: learned vs dls", "learned")
    p.add_argument("--checkpoint", required=True, help="model file or training run folder")
    p.add_argument("--variants", nargs="+", default=["all"], help="start_s1 ... small, or all (default)")
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS, help="default: both")
    p.add_argument("--controllers", nargs="+", default=["dls", "learned"], choices=["dls", "learned"])
    p.add_argument("--iterations", type=int, default=4, help="network evaluations per step (default %(default)s)")
    p.add_argument("--out", default=None, help="folder of variants.json (default: not written)")

    p = _add(commands, "hybrid-budget", cmd_hybrid_budget, "what the network adds to hybrid", "learned")
    p.add_argument("--task", nargs="+", default=["sequential", "simultaneous"], help="default: both")
    p.add_argument("--max-steps", type=int, default=None, help="control steps per task (default: the task's)")
    p.add_argument("--out", type=Path, help="write the table's numbers as JSON")

    p = _add(commands, "probe", cmd_probe, "the learned controller on fixed goals, per gain and joint", "probe")
    p.add_argument("--checkpoint", required=True, help="training run folder or model file")
    p.add_argument("--data", help="dataset folder: goals from its test split (default: fresh traversals)")
    p.add_argument("--skin", help="skin file (default: the checkpoint's, else --data's)")
    p.add_argument("--gains", type=parse_gains, default=[0.2, 0.5, 1.0], help="comma list (default 0.2,0.5,1)")
    p.add_argument("--steps", type=positive_int, default=150, help="control steps per goal (default %(default)s)")
    p.add_argument("--pairs", type=positive_int, default=32, help="goals (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="goal sampling seed (default %(default)s)")
    p.add_argument("--device", default="cpu", help="torch device of the model (default %(default)s)")
    p.add_argument("--out", default="runs/probe", help="output folder (default %(default)s)")

    p = _add(commands, "split-gap", cmd_split_gap, "one model on four kinds of pairs", "split_gap")
    p.add_argument("--run", required=True, help="run directory, checkpoint folder or .safetensors model")
    p.add_argument("--data", required=True, help="the dataset folder the model was trained on")
    p.add_argument("--pairs", type=positive_int, default=50_000, help="pairs evaluated per kind (default %(default)s)")
    p.add_argument("--batch-size", type=positive_int, default=1024, help="evaluation batch (default %(default)s)")
    p.add_argument("--device", default="cpu", help="torch/Warp device (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the pair sampling (default %(default)s)")
    p.add_argument("--out", help="output folder (default: the run directory, or the model file's folder)")

    p = _add(commands, "clearance-runs", cmd_clearance_runs, "clearance of the closed-loop task runs", "clearance")
    p.add_argument("--out", type=Path, default=Path("results/clearance"), help="(default %(default)s)")
    p.add_argument("--task", action="append", choices=TASKS, help="a task (repeatable; default: both)")
    p.add_argument("--avoid", action="store_true", help="clearance objectives in the controller's DLS IK")
    p.add_argument("--margin", type=float, default=0.025, help="self margin, MP centre to centre [m]")
    p.add_argument("--table-clearance", type=float, default=0.0, help="gap kept above the table top [m]")
    p.add_argument("--weight", type=float, default=50.0, help="weight of an active clearance target")
    p.add_argument("--table-weight", type=float, default=None, help="table target weight (default --weight)")
    p.add_argument("--planner-avoid", action="store_true", help="self clearance in the planner's IK as well")
    p.add_argument("--planner-weight", type=float, default=50.0, help="(default %(default)s)")
    p.add_argument("--planner-margin", type=float, default=0.022, help="[m] (default %(default)s)")
    p.add_argument("--face-table-clearance", type=float, default=None, help="PlannerConfig.face_table_clearance")
    p.add_argument("--max-steps", type=int, default=None, help="control steps at most (default: the task's)")
    p.add_argument("--suffix", default="", help="appended to the output files' stems")

    p = _add(commands, "clearance-data", cmd_clearance_data, "clearance of fresh traversals", "clearance")
    p.add_argument("--n", type=int, default=256, help="traversals (default %(default)s)")
    p.add_argument("--steps", type=int, default=400, help="states per traversal (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="(default %(default)s)")
    p.add_argument("--clearance", action="store_true", help="TraversalConfig(clearance=True)")
    p.add_argument("--margin", type=float, default=0.025, help="[m] (default %(default)s)")
    p.add_argument("--weight", type=float, default=50.0, help="(default %(default)s)")
    p.add_argument("--no-ik", action="store_true", help="clearance: waypoint selection only, no IK term")
    p.add_argument("--hold-pinned", action="store_true", help="TraversalConfig(hold_pinned=True)")
    p.add_argument("--out", type=Path, help="also write the JSON summary here")

    p = _add(commands, "clearance-local", cmd_clearance_local, "collision shares of train-local's data", "clearance")
    kinds = ["uniform", "around", "workspace"]
    p.add_argument("--states", nargs="+", default=kinds, choices=kinds, help="start-state kinds (default: all)")
    p.add_argument("--pairs", type=int, default=4096, help="pairs drawn per setting (default %(default)s)")
    p.add_argument("--batch-size", type=int, default=128, help="(default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="(default %(default)s)")
    p.add_argument("--out", type=Path, help="also write the JSON rows here")

    p = _add(commands, "noise-curve", cmd_noise_curve, "the learned controller against observation noise", "noise")
    p.add_argument("--model", action="append", default=[], metavar="NAME=PATH", help="a model (repeatable)")
    p.add_argument("--sigmas-mm", type=float, nargs="+", default=[0.0, 1.0, 2.0, 5.0, 10.0], help="noise std [mm]")
    p.add_argument("--iterations", type=positive_int, nargs="+", default=[4], help="evaluations per step")
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS, help="default: both")
    p.add_argument("--worlds", type=positive_int, default=64, help="noise draws per point (default %(default)s)")
    p.add_argument("--device", default="cpu", help="cpu or cuda:N (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise (default %(default)s)")
    p.add_argument("--max-steps", type=positive_int, default=None, help="control steps per run (default: the task's)")
    p.add_argument("--replot", action="store_true", help="only the CSV and plot from --out's noise_curve.json")
    p.add_argument("--out", default="runs/noise", help="output folder (default %(default)s)")

    p = _add(commands, "heldout", cmd_heldout, "local-pair models: training-state vs fresh-state loss", "heldout")
    p.add_argument("runs", nargs="+", type=Path, help="mgwarp train-local run folders")
    p.add_argument("--pairs", type=positive_int, default=2048, help="pairs per evaluation (default %(default)s)")
    p.add_argument("--seed", type=int, default=777, help="seed of the evaluation moves (default %(default)s)")
    p.add_argument("--out", type=Path, help="write the table (markdown) and a JSON beside it")
