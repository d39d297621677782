"""One controller family, batched over worlds: the next joint command from the current and the target morphology.

- ``dls``: the Warp DLS IK, moving every MP towards Mg (the model-based baseline).
- ``learned``: MorphoGuard predicts Δq from (M0, ΔM = Mg − M0), iterated with the skin's FK as feedback
  (``mgwarp.control.learned``); no Jacobian, no IK.
- ``hybrid``: the learned step, refined by a few DLS iterations towards Mg.

Every controller works on torch tensors on its device, world-first: ``command(q (E, n_dof), m0 (E, N, 3),
mg (E, N, 3)) -> q_next (E, n_dof)``; a single environment is a batch of one. A command is device work only (torch
ops and Warp launches, no host synchronisation, no allocation of Warp arrays), so a runner can capture it in a
CUDA graph; on CUDA, run it on a stream that torch and Warp share (``mgwarp.control.runner`` does).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch
import warp as wp

from ..defaults import CONTROLLERS
from ..devices import warp_device
from ..ik import IKSolver
from ..robot import Robot
from ..skin import Skin
from .learned import LearnedPolicy, PolicyConfig

#: The shipped model of the learned controller (``mgwarp/assets/learned_small.json`` says how it was trained).
SHIPPED_MODEL = Path(__file__).resolve().parents[1] / "assets" / "learned_small.safetensors"
DEFAULT_MAX_STEP = 0.02  # largest joint change per control step [rad or m]: 2 rad/s at 10 ms


class Controller:
    """Base: ``command(q, m0, mg) -> q_next``, all ``(n_worlds, ...)`` torch tensors on ``torch_device`` [rad, m].

    ``max_step`` bounds each joint's change per control step; the result is clipped to the joint limits.

    Attributes:
        uses_torch: The command runs torch kernels (a CPU capture of Warp launches cannot replay it).
    """

    name = "base"
    uses_torch = True

    def __init__(
        self, robot: Robot, skin: Skin, n_worlds: int = 1, device: Any = "cpu", max_step: float = DEFAULT_MAX_STEP
    ):
        if int(n_worlds) < 1:
            raise ValueError(f"n_worlds must be >= 1, got {n_worlds}")
        if not (np.isfinite(max_step) and max_step > 0):
            raise ValueError(f"max_step must be a positive number [rad per step], got {max_step}")
        skin.check_robot(robot)
        self.robot, self.skin, self.n_worlds, self.max_step = robot, skin, int(n_worlds), float(max_step)
        self.device = warp_device(device)
        self.torch_device = wp.device_to_torch(self.device)
        self.lower = torch.as_tensor(robot.joint_limits[:, 0], dtype=torch.float32, device=self.torch_device)
        self.upper = torch.as_tensor(robot.joint_limits[:, 1], dtype=torch.float32, device=self.torch_device)

    def limit(self, q: torch.Tensor, q_want: torch.Tensor) -> torch.Tensor:
        """``clip(q + clip(q_want - q, ±max_step), joint limits)``."""
        step = torch.clamp(q_want - q, -self.max_step, self.max_step)
        return torch.minimum(torch.maximum(q + step, self.lower), self.upper)

    def command(self, q: torch.Tensor, m0: torch.Tensor, mg: torch.Tensor) -> torch.Tensor:
        """The next command (device work only, unchecked: the fast path a runner captures; its guard is the
        scene's ``check``). ``command_numpy`` and ``checked_command`` check their inputs first."""
        raise NotImplementedError

    def check_inputs(self, q: torch.Tensor, m0: torch.Tensor, mg: torch.Tensor) -> None:
        """Raise ``ValueError`` for inputs of the wrong shape or with NaN/inf, naming the first bad entry (world
        and joint, or world and MP): every controller refuses them instead of commanding NaN."""
        n, k = self.robot.dof_count, self.skin.n_points
        if q.ndim != 2 or q.shape[1] != n or q.shape[0] < 1:
            raise ValueError(f"q must be (n_worlds, {n}) for robot {self.robot.name}, got {tuple(q.shape)}")
        for name, m in (("m0", m0), ("mg", mg)):
            if tuple(m.shape) != (q.shape[0], k, 3):
                raise ValueError(f"{name} must be ({q.shape[0]}, {k}, 3) (worlds, MPs, xyz), got {tuple(m.shape)}")
        for name, x in (("q", q), ("m0", m0), ("mg", mg)):
            bad = torch.nonzero(~torch.isfinite(x))
            if len(bad):
                world, index = int(bad[0, 0]), int(bad[0, 1])
                where = f"joint {self.robot.joint_names[index]}" if name == "q" else f"MP {index}"
                raise ValueError(
                    f"{name} contains NaN or inf (first at world {world}, {where}; {len(bad)} entries): "
                    f"the {self.name} controller refuses non-finite input"
                )

    def checked_command(self, q: torch.Tensor, m0: torch.Tensor, mg: torch.Tensor) -> torch.Tensor:
        """``command`` after ``check_inputs`` (host syncs: not for a captured loop)."""
        self.check_inputs(q, m0, mg)
        return self.command(q, m0, mg)

    def command_numpy(self, q: np.ndarray, m0: np.ndarray, mg: np.ndarray) -> np.ndarray:
        """``command`` for host arrays: ``(n_dof,)`` / ``(N, 3)`` for one world, or batched; numpy out.

        Raises:
            ValueError: Wrong shapes, or NaN/inf in ``q``, ``m0`` or ``mg`` (``check_inputs``).
        """
        one = np.ndim(q) == 1
        t = [torch.as_tensor(np.asarray(a, dtype=np.float32), device=self.torch_device) for a in (q, m0, mg)]
        if one:
            t = [a[None] for a in t]
        with torch.no_grad():
            out = self.checked_command(*t)
        out = out.cpu().numpy()
        return out[0] if one else out


class DLSController(Controller):
    """``iterations`` DLS steps of one ``IKSolver(batch=n_worlds)`` on all moving MPs towards Mg, warm-started from
    ``q`` every control step, then the per-step joint limit. ``clearance``: a ``mgwarp.collision.ClearanceObjective``
    for the IK (self and table clearance as one-sided objectives; None: off)."""

    name = "dls"
    uses_torch = True

    def __init__(
        self,
        robot: Robot,
        skin: Skin,
        n_worlds: int = 1,
        device: Any = "cpu",
        iterations: int = 3,
        damping: float = 5e-3,
        max_step: float = DEFAULT_MAX_STEP,
        clearance=None,
    ):
        super().__init__(robot, skin, n_worlds, device, max_step)
        if int(iterations) < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        self.points = moving_points(robot, skin)
        self.iterations = int(iterations)
        # a tracker: each step starts within millimetres of its targets, so the constant damping alone; launched
        # one iteration at a time (no graph of its own: the runner may capture the whole step)
        self.solver = IKSolver(
            robot,
            skin,
            self.points,
            self.n_worlds,
            device=self.device,
            damping=damping,
            max_step=self.max_step,
            error_damping=0.0,
            capture=False,
            clearance=clearance,
        )
        self._points_t = torch.as_tensor(self.points, dtype=torch.int64, device=self.torch_device)
        self._targets = wp.to_torch(self.solver.targets)
        self._q = wp.to_torch(self.solver.q)

    def refine(self, q: torch.Tensor, mg: torch.Tensor, iterations: int) -> torch.Tensor:
        """``iterations`` DLS steps from ``q`` towards ``mg``; returns the solver's ``q`` (a view: copy to keep)."""
        self._targets.copy_(mg[:, self._points_t])
        self._q.copy_(torch.minimum(torch.maximum(q, self.lower), self.upper))
        self.solver.converged.zero_()  # IKSolver.retarget (the last iterate is the command, not the best-so-far)
        for _ in range(int(iterations)):
            self.solver.launch_iteration()
        return self._q

    def command(self, q, m0, mg):
        return self.limit(q, self.refine(q, mg, self.iterations))


class LearnedController(Controller):
    """MorphoGuard alone: the iterated policy of ``mgwarp.control.learned`` (``PolicyConfig``: model evaluations
    per step, each followed by the skin's FK, with the structural zero) running a trained checkpoint (run folder or
    model file), for all worlds at once. No Jacobian and no IK: the Warp FK kernel of the skin is the only
    kinematics. The policy's input checks are skipped on this path (host syncs): the runner's ``check`` catches
    non-finite states. ``gain`` (when given) replaces ``policy.gain``; ``policy.max_step`` bounds the command."""

    name = "learned"

    def __init__(
        self,
        robot: Robot,
        skin: Skin,
        checkpoint: str | Path | None = None,
        n_worlds: int = 1,
        device: Any = "cpu",
        gain: float | None = None,
        max_step: float | None = None,
        policy: PolicyConfig | None = None,
    ):
        policy = policy or PolicyConfig()
        changes = {k: v for k, v in (("gain", gain), ("max_step", max_step)) if v is not None}
        if changes:
            # PolicyConfig checks them
            policy = dataclasses.replace(policy, **changes)
        super().__init__(robot, skin, n_worlds, device, policy.max_step)
        from ..model.checkpoint import check_run_skin, load_trained_model

        checkpoint = SHIPPED_MODEL if checkpoint is None else checkpoint
        self.checkpoint = checkpoint
        self.model = load_trained_model(checkpoint, device=self.torch_device)
        if self.model.config.n_points != skin.n_points:
            raise ValueError(
                f"checkpoint {checkpoint} expects {self.model.config.n_points} MPs, the skin has {skin.n_points}"
            )
        check_run_skin(checkpoint, skin)
        self._dtype = self.model.normalizer.dq_mean.dtype
        self.policy = LearnedPolicy(self._model, self._fk, self.lower, self.upper, policy)
        self._robot = robot.arrays(self.device)
        self._link, self._local, _ = skin.arrays(self.device)
        self._fk_rows = 0

    @property
    def gain(self) -> float:
        """The policy's gain (each model evaluation's share of its predicted move)."""
        return self.policy.config.gain

    @gain.setter
    def gain(self, value: float) -> None:
        self.policy.config = dataclasses.replace(self.policy.config, gain=float(value))

    def _model(self, m0: torch.Tensor, dm: torch.Tensor) -> torch.Tensor:
        norm = self.model.normalizer
        m0_n, dm_n = norm.normalize_m0(m0.to(self._dtype)), norm.normalize_dm(dm.to(self._dtype))
        return norm.denormalize_dq(self.model.predict_normalized(m0_n, dm_n)).to(torch.float32)

    def _fk(self, q: torch.Tensor) -> torch.Tensor:
        """The skin's FK by the Warp kernels into buffers made once per batch size (capturable)."""
        from ..kernels.fk import launch_skin_points

        if self._fk_rows != q.shape[0]:
            rows = self._fk_rows = q.shape[0]
            self._q_wp = wp.zeros((rows, self.robot.dof_count), dtype=float, device=self.device)
            self._body_wp = wp.zeros((rows, self.robot.body_count), dtype=wp.transform, device=self.device)
            self._m_wp = wp.zeros((rows, self.skin.n_points), dtype=wp.vec3, device=self.device)
            self._q_view, self._m_view = wp.to_torch(self._q_wp), wp.to_torch(self._m_wp)
        self._q_view.copy_(q)
        self._robot.body_transforms(self._q_wp, self._body_wp)
        launch_skin_points(self._link, self._local, self._body_wp, self._m_wp)
        return self._m_view

    def delta(self, m0: torch.Tensor, mg: torch.Tensor) -> torch.Tensor:
        """One evaluation's joint move ``(E, n_dof)`` for the move ``m0 -> mg`` (structural zero as configured)."""
        with torch.no_grad():
            return self.policy.predict(m0.float(), mg.float())

    def command(self, q, m0, mg):
        return self.limit(q, self.policy.step(q, m0, mg, check=False))


class HybridController(Controller):
    """The learned step, then ``iterations`` DLS iterations from it towards Mg, then the per-step joint limit.
    ``clearance``: the DLS iterations' ``mgwarp.collision.ClearanceObjective`` (None: off)."""

    name = "hybrid"

    def __init__(
        self,
        robot: Robot,
        skin: Skin,
        checkpoint: str | Path | None = None,
        n_worlds: int = 1,
        device: Any = "cpu",
        iterations: int = 2,
        gain: float | None = None,
        max_step: float = DEFAULT_MAX_STEP,
        policy: PolicyConfig | None = None,
        clearance=None,
    ):
        super().__init__(robot, skin, n_worlds, device, max_step)
        self.learned = LearnedController(robot, skin, checkpoint, n_worlds, device, gain, max_step, policy)
        self.dls = DLSController(
            robot, skin, n_worlds, device, iterations=iterations, max_step=max_step, clearance=clearance
        )
        self.iterations = int(iterations)

    def command(self, q, m0, mg):
        q_learned = self.learned.command(q, m0, mg)
        return self.limit(q, self.dls.refine(q_learned, mg, self.iterations))


def moving_points(robot: Robot, skin: Skin) -> np.ndarray:
    """Indices of the MPs on bodies that some movable joint carries."""
    return np.flatnonzero(robot.body_dof_mask.any(axis=1)[skin.link])


def checkpoint_skin(checkpoint: str | Path | None, robot: Robot, default: Skin | None = None) -> Skin:
    """The skin saved with ``checkpoint`` (``MODEL.skin.npz`` beside a model file, or its training run's
    skin.npz: its model expects those MPs), else ``default``, else the default skin."""
    from ..model.checkpoint import run_skin_path

    if checkpoint is not None:
        path = Path(checkpoint)
        saved = run_skin_path(path)
        candidates = [Path(saved)] if saved else []
        candidates += [path / "skin.npz", path.parent / "skin.npz", path.parent.parent / "skin.npz"]
        for candidate in candidates:
            if candidate.is_file():
                return Skin.load(candidate, robot=robot)
    return default if default is not None else Skin.sample(robot)


def make_controller(
    name: str,
    robot: Robot,
    skin: Skin,
    n_worlds: int = 1,
    device: Any = "cpu",
    checkpoint: str | Path | None = None,
    gain: float | None = None,
    max_step: float = DEFAULT_MAX_STEP,
    policy: PolicyConfig | None = None,
    clearance=None,
) -> Controller:
    """Controller by name for ``n_worlds`` worlds. ``learned`` and ``hybrid`` run ``checkpoint`` (default: the
    shipped model, ``SHIPPED_MODEL``) with the run-time law ``policy`` (``PolicyConfig()``; ``gain`` replaces its
    gain). ``clearance``: the ``mgwarp.collision.ClearanceObjective`` of the DLS IK of ``dls`` and ``hybrid``
    (None: off; ``learned`` has no IK)."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")
    if name == "dls":
        return DLSController(robot, skin, n_worlds, device, max_step=max_step, clearance=clearance)
    if name == "learned":
        return LearnedController(robot, skin, checkpoint, n_worlds, device, gain, max_step, policy)
    return HybridController(
        robot, skin, checkpoint, n_worlds, device, gain=gain, max_step=max_step, policy=policy, clearance=clearance
    )
