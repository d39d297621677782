"""Controllers behind one interface: the next joint command from the current and the target morphology.

- ``learned``: MorphoGuard predicts Δq from (M0, ΔM = Mg − M0).
- ``dls``: the Warp DLS IK, moving every MP towards Mg (the model-based baseline).
- ``hybrid``: the learned step, refined by a few DLS iterations towards Mg.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..ik import IKSolver
from ..robot import Robot
from ..skin import Skin

CONTROLLERS = ("learned", "dls", "hybrid")
DEFAULT_GAIN = 0.2  # fraction of the learned Δq applied per control step (``tools/probe_learned.py`` compares gains)


class Controller:
    """``command(q, m0, mg) -> q_next``: q ``(n_dof,)`` [rad or m], morphologies ``(N, 3)`` [m].

    ``max_step`` bounds each joint's change per control step (default 0.02 rad per 10 ms: 2 rad/s).
    """

    name = "base"

    def __init__(self, robot: Robot, skin: Skin, max_step: float = 0.02):
        self.robot, self.skin, self.max_step = robot, skin, max_step
        self.lower, self.upper = robot.joint_limits[:, 0], robot.joint_limits[:, 1]

    def _limit(self, q: np.ndarray, q_next: np.ndarray) -> np.ndarray:
        """Clip the step to ``max_step`` per joint and the result to the joint limits."""
        step = np.clip(q_next - q, -self.max_step, self.max_step)
        return np.clip(q + step, self.lower, self.upper).astype(np.float32)

    def command(self, q: np.ndarray, m0: np.ndarray, mg: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class DLSController(Controller):
    """DLS IK on all moving MPs towards the target morphology (``iterations`` per control step)."""

    name = "dls"

    def __init__(self, robot: Robot, skin: Skin, iterations: int = 3, damping: float = 5e-3, **kw):
        super().__init__(robot, skin, **kw)
        self.points = moving_points(robot, skin)
        self.iterations = iterations
        # a tracker: each step starts within millimetres of its targets, so the constant damping alone
        self.solver = IKSolver(robot, skin, self.points, 1, damping=damping, max_step=self.max_step, error_damping=0.0)

    def refine(self, q: np.ndarray, mg: np.ndarray, iterations: int) -> np.ndarray:
        self.solver.set_targets(mg[self.points][None].astype(np.float32))
        self.solver.reset(q[None])
        self.solver.iterate(iterations)
        return self.solver.q.numpy()[0]

    def command(self, q: np.ndarray, m0: np.ndarray, mg: np.ndarray) -> np.ndarray:
        return self._limit(q, self.refine(q, mg, self.iterations))


class LearnedController(Controller):
    """MorphoGuard: Δq = f(M0, Mg − M0) from a trained checkpoint (run folder or model file)."""

    name = "learned"

    def __init__(
        self, robot: Robot, skin: Skin, checkpoint: str | Path, device: str = "cpu", gain: float = DEFAULT_GAIN, **kw
    ):
        super().__init__(robot, skin, **kw)
        if not (np.isfinite(gain) and gain >= 0):
            raise ValueError(f"gain must be a finite fraction >= 0, got {gain}")
        self.gain = gain  # fraction of the predicted Δq applied per control step (closed-loop P gain)
        from ..train import check_run_skin, load_trained_model

        self.model = load_trained_model(checkpoint, device=device)
        n_points = self.model.config.n_points
        if n_points != skin.n_points:
            raise ValueError(f"checkpoint {checkpoint} expects {n_points} MPs, the skin has {skin.n_points}")
        check_run_skin(checkpoint, skin)
        self.device = device

    def command(self, q: np.ndarray, m0: np.ndarray, mg: np.ndarray) -> np.ndarray:
        return self.command_batch(q[None], m0[None], mg[None])[0]

    @torch.no_grad()
    def command_batch(self, q: np.ndarray, m0: np.ndarray, mg: np.ndarray) -> np.ndarray:
        """``command`` for B envs at once: q ``(B, n_dof)``, morphologies ``(B, N, 3)`` -> ``(B, n_dof)``."""
        m0_t = torch.as_tensor(m0, dtype=torch.float32, device=self.device)
        dm_t = torch.as_tensor(mg - m0, dtype=torch.float32, device=self.device)
        dq = self.model(m0_t, dm_t).cpu().numpy()
        return self._limit(q, q + self.gain * dq)


class HybridController(Controller):
    """The learned step, then ``iterations`` DLS iterations from it towards Mg."""

    name = "hybrid"

    def __init__(
        self,
        robot: Robot,
        skin: Skin,
        checkpoint: str | Path,
        iterations: int = 2,
        device: str = "cpu",
        gain: float = DEFAULT_GAIN,
        **kw,
    ):
        super().__init__(robot, skin, **kw)
        self.learned = LearnedController(robot, skin, checkpoint, device=device, gain=gain, **kw)
        self.dls = DLSController(robot, skin, iterations=iterations, **kw)
        self.iterations = iterations

    def command(self, q: np.ndarray, m0: np.ndarray, mg: np.ndarray) -> np.ndarray:
        q_learned = self.learned.command(q, m0, mg)
        return self._limit(q, self.dls.refine(q_learned, mg, self.iterations))


def moving_points(robot: Robot, skin: Skin) -> np.ndarray:
    """Indices of the MPs on bodies that some movable joint carries."""
    return np.flatnonzero(robot.body_dof_mask.any(axis=1)[skin.link])


def checkpoint_skin(checkpoint: str | Path | None, robot: Robot, default: Skin | None = None) -> Skin:
    """The skin a training run saved beside ``checkpoint`` (its model expects those MPs), else ``default``, else
    the default skin."""
    if checkpoint is not None:
        path = Path(checkpoint)
        for candidate in (path / "skin.npz", path.parent / "skin.npz", path.parent.parent / "skin.npz"):
            if candidate.is_file():
                return Skin.load(candidate, robot=robot)
    return default if default is not None else Skin.sample(robot)


def make_controller(
    name: str,
    robot: Robot,
    skin: Skin,
    checkpoint: str | Path | None = None,
    device: str = "cpu",
    gain: float = DEFAULT_GAIN,
) -> Controller:
    """Controller by name (``learned`` and ``hybrid`` need a checkpoint; ``gain`` is their learned-step gain)."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")
    if name == "dls":
        return DLSController(robot, skin)
    if checkpoint is None:
        raise ValueError(f"controller {name!r} needs --checkpoint (a training run folder or model file)")
    if name == "learned":
        return LearnedController(robot, skin, checkpoint, device=device, gain=gain)
    return HybridController(robot, skin, checkpoint, device=device, gain=gain)
