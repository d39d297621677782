"""Newton-style ``Example`` for the manipulation tasks, shared by the scripts in ``scenes/``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..robot import Robot
from ..sim.config import SceneConfig
from ..skin import Skin
from .controllers import checkpoint_skin, make_controller
from .tasks import make_task, run_task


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
            from ..usd import UsdRecorder

            recorder = UsdRecorder(self.output_path, self.robot, self.skin, fps=1.0 / self.scene_config.control_dt)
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
