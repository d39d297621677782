"""Newton-style ``Example`` for the manipulation tasks, shared by the scripts in ``scenes/``."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..cliutil import check_device, positive_int, quiet_warp, run_command
from ..robot import Robot
from ..sim.config import SceneConfig
from ..skin import Skin
from .controllers import CONTROLLERS, checkpoint_skin, make_controller
from .tasks import make_task, plot_result, run_task, save_result, summary_table


class Example:
    """One task run headless: ``step()`` advances one control step, ``render()`` records it, ``test_final()`` checks.

    Args:
        task: "sequential" or "simultaneous".
        controller: "learned", "dls" or "hybrid".
        checkpoint: Training run folder or model file (learned and hybrid; default: the shipped model).
        device: Device of the whole loop: scene, planner, controller (``cpu`` or ``cuda:N``).
        output_path: USD file to write (optional); a preview PNG lands beside it.
        skin: Skin file matching the checkpoint (default: the checkpoint's, else the default skin).
        gain: Gain of each model evaluation (learned and hybrid; default: the policy's).
        solver: The scene's Newton solver, "steel" (default) or "xpbd" (faster; objects creep under friction, so
            their final positions are less accurate: BENCHMARKS.md).
        substeps: Solver steps per 10 ms control step (default 5).
        collide_every: Substeps between Newton's collision passes (default 1: every substep).
        solver_iterations: Solver iterations per substep (default: 12 for Steel, 4 for XPBD).
    """

    def __init__(
        self,
        task: str,
        controller: str = "dls",
        checkpoint=None,
        device: str = "cpu",
        output_path=None,
        skin=None,
        gain: float | None = None,
        solver: str = "steel",
        substeps: int = 5,
        collide_every: int = 1,
        solver_iterations: int | None = None,
    ):
        self.solver = solver
        self.scene_config = SceneConfig(
            solver=solver, substeps=int(substeps), collide_every=int(collide_every), solver_iterations=solver_iterations
        )
        self.device = device
        self.robot = Robot.default()
        self.skin = Skin.load(skin, robot=self.robot) if skin else checkpoint_skin(checkpoint, self.robot)
        self.spec = make_task(task, self.robot)
        self.controller = make_controller(
            controller, self.robot, self.skin, 1, device, checkpoint=checkpoint, gain=gain
        )
        self.output_path = Path(output_path) if output_path else None

    def run(self, num_frames: int | None = None) -> dict:
        """Runs the task for at most ``num_frames`` control steps (None: the task's ``max_steps``)."""
        if num_frames is not None and num_frames < 1:
            raise ValueError(f"num_frames must be >= 1 (or None: the task's length), got {num_frames}")
        recorder = None
        if self.output_path is not None:
            from ..usd import MP_FORCE_LABEL, UsdRecorder

            recorder = UsdRecorder(
                self.output_path,
                self.robot,
                self.skin,
                fps=1.0 / self.scene_config.control_dt,
                value_label=MP_FORCE_LABEL,
            )
        self.result = run_task(
            self.spec,
            self.robot,
            self.skin,
            self.controller,
            scene_config=self.scene_config,
            recorder=recorder,
            max_steps=num_frames,
            device=self.device,
        )
        if recorder is not None:
            recorder.close()
        return self.result.summary

    def test_final(self) -> None:
        """Every logged object position and contact error is finite."""
        xy = np.asarray(self.result.log["object_xy"])
        assert np.isfinite(xy).all(), "object positions became non-finite"
        errors = [e for row in self.result.log["contact_error"] for e in row.values()]
        assert np.isfinite(errors).all(), "contact errors became non-finite"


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
    settings = SceneConfig().fast() if args.fast else SceneConfig()
    args.substeps = settings.substeps if args.substeps is None else args.substeps
    args.collide_every = settings.collide_every if args.collide_every is None else args.collide_every
    if args.viewer == "usd" and not args.output_path:
        args.output_path = str(Path(args.out) / f"{task}_{args.controller}.usd")
    return run_command(parser.prog, _run, task, args)


def _run(task: str, args: argparse.Namespace) -> int:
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
