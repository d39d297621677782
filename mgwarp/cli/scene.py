"""The command line of the scene scripts (``scenes/sequential.py``, ``scenes/simultaneous.py``): one pushing task
headless with Newton-style flags (``--device``, ``--viewer usd``, ``--output-path``, ``--num-frames``) over
:class:`mgwarp.control.example.Example`."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..defaults import CONTROLLERS
from .common import check_device, positive_int, quiet_warp, run_command


def main(task: str, argv: list[str] | None = None) -> int:
    """The scene script of ``task``: user errors as one ``PROG: error: MESSAGE`` line (exit code 2)."""
    parser = argparse.ArgumentParser(description=f"The {task} multi-object pushing task, headless.")
    parser.add_argument(
        "--device",
        default="cpu",
        help="device of the whole loop (scene, planner, controller), e.g. cuda:0 (default %(default)s)",
    )
    parser.add_argument("--controller", choices=CONTROLLERS, default="dls", help="(default %(default)s)")
    parser.add_argument(
        "--checkpoint", help="training run folder or model file (learned, hybrid; default: the shipped model)"
    )
    parser.add_argument("--skin", help="skin file (default: the checkpoint's, else the default skin)")
    parser.add_argument(
        "--gain", type=float, help="gain of each model evaluation (learned, hybrid; default: the policy's, 1.0)"
    )
    parser.add_argument(
        "--solver",
        choices=["steel", "xpbd"],
        default="steel",
        help="the scene's Newton solver (default %(default)s; xpbd is faster, but objects creep under friction)",
    )
    parser.add_argument(
        "--substeps", type=positive_int, help="solver steps per 10 ms control step (default 5; --fast: 2)"
    )
    parser.add_argument(
        "--collide-every",
        type=positive_int,
        metavar="N",
        help="substeps between Newton's collision passes (default 1: every substep; --fast: once per step)",
    )
    parser.add_argument(
        "--fast",
        action="store_true",
        help="the one-world speed setting SceneConfig.fast(): 2 substeps, collision once per control step "
        "(--substeps and --collide-every still override it)",
    )
    parser.add_argument(
        "--solver-iterations",
        type=positive_int,
        metavar="N",
        help="solver iterations per substep (default: 12 for steel, 4 for xpbd)",
    )
    parser.add_argument("--viewer", choices=["null", "usd"], default="null", help="usd: write --output-path")
    parser.add_argument("--output-path", help="USD stage to write (.usd, .usda or .usdc; implies --viewer usd)")
    parser.add_argument(
        "--num-frames",
        type=positive_int,
        metavar="N",
        help="control steps at most, >= 1 (default: the task's length, until every push is done)",
    )
    parser.add_argument("--out", default=f"runs/{task}", help="folder for the summary and plots")
    parser.add_argument("--verbose", action="store_true", help="show Warp's start-up and module-load messages")
    args = parser.parse_args(argv)
    if not args.verbose:
        quiet_warp()
    from ..sim.config import SceneConfig

    settings = SceneConfig().fast() if args.fast else SceneConfig()
    args.substeps = settings.substeps if args.substeps is None else args.substeps
    args.collide_every = settings.collide_every if args.collide_every is None else args.collide_every
    if args.viewer == "usd" and not args.output_path:
        args.output_path = str(Path(args.out) / f"{task}_{args.controller}.usd")
    return run_command(parser.prog, _run, task, args)


def _run(task: str, args: argparse.Namespace) -> int:
    from ..control.example import Example
    from ..control.tasks import plot_result, save_result, summary_table

    device = check_device(args.device)
    example = Example(
        task,
        args.controller,
        args.checkpoint,
        device,
        args.output_path,
        args.skin,
        args.gain,
        args.solver,
        args.substeps,
        args.collide_every,
        args.solver_iterations,
    )
    example.run(args.num_frames)
    example.test_final()
    out = Path(args.out)
    plots = plot_result(example.result, example.spec, out)
    save_result(example.result, out)
    print(summary_table([example.result]))
    print("plots: " + ", ".join(str(p) for p in plots) + (f"; USD: {args.output_path}" if args.output_path else ""))
    return 0
