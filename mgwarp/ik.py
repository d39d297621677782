"""Batched damped-least-squares IK on skin material points, built on ``kernels/ik.py``.

Many independent problems at once, each asking chosen MPs (a hand point, an elbow point, or thousands of them)
to reach world positions. Joint limits are enforced by projection after every step, and a joint pinned at a limit
that the step would push further out is held there while the others are solved for (``hold_pinned``, default).
The best configuration seen is returned with a per-problem convergence flag and residual, so unreachable targets
end cleanly (never NaN).
``iterate(n)`` (n iterations of FK, accumulation and solve, and a final evaluation) is captured once per n as a
Warp graph and replayed: a CUDA graph on CUDA, an API-capture replay in native code on the CPU (both skip
Python's per-launch argument packing, and on CUDA the gaps between launches).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from .devices import warp_device
from .kernels.ik import MOMENT_COUNT, launch_accumulate, launch_solve, targeted_bodies
from .robot import Robot
from .skin import Skin


@dataclass
class IKResult:
    """Outcome of ``IKSolver.solve``, one entry per problem.

    Attributes:
        q: ``(batch, n_dof)`` best configuration found.
        error: ``(batch,)`` largest target distance at ``q`` [m].
        converged: ``(batch,)`` bool, every target within the tolerance.
        iterations: Iterations run.
    """

    q: Any
    error: Any
    converged: Any
    iterations: int


#: Default ``IKSolver(error_damping=...)``: the damping grows with the squared target error (see there).
ERROR_DAMPING = 0.1


class IKSolver:
    """DLS IK for ``batch`` problems sharing one list of targeted MPs.

    Args:
        robot: The robot.
        skin: Its skin.
        points: Indices of the targeted MPs in the skin, ``(n_targets,)``.
        batch: Number of problems solved together.
        device: Warp device.
        damping: λ [m]; ``λ²`` is added to the diagonal of ``JᵀWJ``.
        max_step: Largest change of one joint per iteration [rad or m].
        tolerance: A problem converges when every target is closer than this [m].
        rest_weight: μ [m²/rad²] of a pull towards ``rest_q`` (``set_rest``; default the joint-range centre);
            0 is plain DLS. A small μ (1e-4 … 1e-3) keeps redundant arms away from limits and straight elbows.
        capture: Replay ``iterate(n)`` from a graph captured on first use (default); False launches its kernels
            one by one (for comparison, or to step through them). The results are the same.
        hold_pinned: A dof at a joint limit whose step points further out is held there and the step solved
            again for the other dofs (one active-set pass per iteration; default). False: the step is only
            projected onto the limits, so such a dof's clamped-away step still takes its share of ``max_step``
            and can stall the problem (``tools/bench_ik.py``, 4 targets from 0.3 rad, ``error_damping=0``: 85 %
            of the problems within 1 mm against 95 % held). Dataset traversals use False, so datasets stay as
            recorded.
        error_damping: c; ``c Σw|r|²`` (the current weighted squared error [m²]) is added to the diagonal as
            well, so the damping is large far from the targets and fades near them (Sugihara's
            Levenberg-Marquardt IK). 0: the constant λ² alone. With the defaults (c = 0.1, pinned dofs held)
            99.8 % of those problems end within 1 mm. The trackers (dataset traversals, the ``dls``
            controllers, the planner), whose steps start millimetres from their targets, use 0.
        points_per_problem: Every problem has its own targeted points: ``target_body`` and ``target_local`` are
            ``(batch, n_targets)`` (set them with ``set_point_frames``; they start as ``points``' MPs) and every
            body of the robot may be targeted. False (default): one shared row of ``points``' MPs.
        clearance: A ``mgwarp.collision.ClearanceObjective``: every iteration, MPs closer than its margin to MPs
            of the links they are paired with, and MPs sunk below its table floor, get one-sided push-out
            targets accumulated into the same normal equations (``error_sq`` and ``error_max`` then include
            them). None (default): no clearance term, the solver as before.
        adaptive_damping: Levenberg-Marquardt's rule: a step is kept only where it lowers ``error_sq`` (the
            targets' and the clearance terms' weighted squared error, the energy the step descends); a step that
            does not is rejected, and the next iteration steps again from the last accepted configuration with
            ``ν diag(JᵀWJ)`` added to the normal equations (ν x4 per rejection, at least 1e-3, /4 per acceptance,
            0 below 1e-3). ``q`` then never gets worse, and the final evaluation of ``iterate`` brings a rejected
            try back to the last accepted ``q``: the last iterate is the best one. Without it (default), the
            one-sided clearance terms' switching active sets keep a nearly undamped solve (``error_damping=0``,
            λ = 1 mm, 0.2 rad steps) cycling, its last iterate anywhere on the cycle (issue #44: MP spheres 0-27 mm
            into the table over 256 rows started 1e-5 rad apart; with it, 1.1-1.3 mm, ``RESULTS.md``). With it, MPs
            of bodies no joint moves (the torso) get no clearance targets: no step sees them, yet their errors
            change as the arm moves (a row stalled, every step rejected). The energy leaves out ``rest_weight``'s
            pull: keep μ small with it. Call ``retarget`` after new targets (``solve`` does); callers of
            ``launch_iteration`` read a try that may yet be rejected.
    """

    def __init__(
        self,
        robot: Robot,
        skin: Skin,
        points,
        batch: int,
        device: wp.context.Devicelike = "cpu",
        damping: float = 1e-3,
        max_step: float = 0.2,
        tolerance: float = 1e-5,
        rest_weight: float = 0.0,
        capture: bool = True,
        hold_pinned: bool = True,
        error_damping: float = ERROR_DAMPING,
        points_per_problem: bool = False,
        clearance=None,
        adaptive_damping: bool = False,
    ):
        robot.require_dof("IK")
        skin.check_robot(robot)
        idx = np.asarray(points, dtype=np.int64).reshape(-1)
        if idx.size == 0 or idx.min() < 0 or idx.max() >= skin.n_points:
            raise ValueError(f"points must be non-empty indices in [0, {skin.n_points})")
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        for name, value in (("damping", damping), ("max_step", max_step), ("tolerance", tolerance)):
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a positive number, got {value}")
        self.robot, self.skin, self.points, self.batch = robot, skin, idx, batch
        self.device = wp.get_device(warp_device(device))
        if not np.isfinite(rest_weight) or rest_weight < 0:
            raise ValueError(f"rest_weight must be >= 0, got {rest_weight}")
        self.damping, self.max_step, self.tolerance = float(damping), float(max_step), float(tolerance)
        if not np.isfinite(error_damping) or error_damping < 0:
            raise ValueError(f"error_damping must be >= 0, got {error_damping}")
        self.error_damping = float(error_damping)
        self.rest_weight = float(rest_weight)
        dev, n, k = self.device, robot.dof_count, len(idx)
        self.arrays = robot.arrays(dev)
        rows = batch if points_per_problem else 1
        self.points_per_problem = bool(points_per_problem)
        self.target_body = wp.array(np.tile(skin.link[idx], (rows, 1)), dtype=int, device=dev)
        self.target_local = wp.array(np.tile(skin.local_position[idx], (rows, 1, 1)), dtype=wp.vec3, device=dev)
        self.lower = wp.array(robot.joint_limits[:, 0].astype(np.float32), dtype=float, device=dev)
        self.upper = wp.array(robot.joint_limits[:, 1].astype(np.float32), dtype=float, device=dev)
        self.targets = wp.zeros((batch, k), dtype=wp.vec3, device=dev)
        self.weights = wp.ones((batch, k), dtype=float, device=dev)
        self.q = wp.zeros((batch, n), dtype=float, device=dev)
        self.best_q = wp.zeros((batch, n), dtype=float, device=dev)
        self.body_q = wp.zeros((batch, robot.body_count), dtype=wp.transform, device=dev)
        if points_per_problem:  # any body may be targeted: a body's slot is its index
            bodies = np.arange(robot.body_count, dtype=np.int32)
            self.target_slot = self.target_body
        else:
            bodies, slots = targeted_bodies(skin.link[idx])
            self.target_slot = wp.array(slots[None], dtype=int, device=dev)
        self.clearance = None
        if clearance is not None:  # every body may get push-out targets: the other bodies get slots after these
            bodies = np.concatenate([bodies, np.setdiff1d(np.arange(robot.body_count), bodies)]).astype(np.int32)
            body_slot = np.empty(robot.body_count, dtype=np.int32)
            body_slot[bodies] = np.arange(robot.body_count, dtype=np.int32)
            from .collision.objective import ClearanceTerm

            moved = robot.body_motion_mask.any(axis=1) if adaptive_damping else None
            self.clearance = ClearanceTerm(clearance, skin, batch, dev, body_slot, moved=moved)
        self.targeted_body = wp.array(bodies, dtype=int, device=dev)
        self.moments = wp.zeros((batch, len(bodies), MOMENT_COUNT), dtype=float, device=dev)
        self.dof_axis = wp.zeros((batch, robot.motion_count), dtype=wp.vec3, device=dev)  # mimic joints included
        self.dof_anchor = wp.zeros((batch, robot.motion_count), dtype=wp.vec3, device=dev)
        self.jtj = wp.zeros((batch, n, n), dtype=float, device=dev)
        self.jtr = wp.zeros((batch, n), dtype=float, device=dev)
        self.chol = wp.zeros((batch, n, n), dtype=float, device=dev)
        self.step = wp.zeros((batch, n), dtype=float, device=dev)
        self.free = wp.ones((batch, n), dtype=float, device=dev)
        self.error_sq = wp.zeros(batch, dtype=float, device=dev)
        self.error_max = wp.zeros(batch, dtype=float, device=dev)
        self.best_error_sq = wp.zeros(batch, dtype=float, device=dev)
        self.best_error_max = wp.zeros(batch, dtype=float, device=dev)
        self.converged = wp.zeros(batch, dtype=int, device=dev)
        self.active = wp.ones(batch, dtype=int, device=dev)
        self.frozen = wp.zeros(batch, dtype=int, device=dev)
        centre = robot.sampling_limits.mean(axis=1).astype(np.float32)
        self.rest_q = wp.array(np.tile(centre, (batch, 1)), dtype=float, device=dev)
        self.rest_weights = wp.full(batch, self.rest_weight, dtype=float, device=dev)  # μ per problem
        self.capture = bool(capture)
        self.hold_pinned = bool(hold_pinned)
        self.adaptive = None  # (base_q, base_error_sq, base_jtj, base_jtr, nu) of launch_solve
        if adaptive_damping:
            self.adaptive = (
                wp.zeros((batch, n), dtype=float, device=dev),
                wp.full(batch, np.inf, dtype=float, device=dev),
                wp.zeros((batch, n, n), dtype=float, device=dev),
                wp.zeros((batch, n), dtype=float, device=dev),
                wp.zeros(batch, dtype=float, device=dev),
            )
        self._graphs: dict[int, Any] = {}  # iterations -> captured graph

    # one iteration ----------------------------------------------------------------------------------------------
    def _accumulate(self) -> None:
        """FK at ``q``, then the normal equations ``jtj``, ``jtr``, ``error_sq`` and ``error_max`` (with the
        clearance targets, if any)."""
        a = self.arrays
        a.body_transforms(self.q, self.body_q)
        extra = None if self.clearance is None else self.clearance.launch(self.body_q)
        launch_accumulate(
            a,
            self.target_body,
            self.target_slot,
            self.targeted_body,
            self.target_local,
            self.targets,
            self.weights,
            self.body_q,
            self.moments,
            self.dof_axis,
            self.dof_anchor,
            self.jtj,
            self.jtr,
            self.error_sq,
            self.error_max,
            extra=extra,
        )

    def _iteration(self, active: wp.array) -> None:
        self._accumulate()
        launch_solve(
            self.lower,
            self.upper,
            self.damping,
            self.rest_weights,
            self.max_step,
            self.tolerance,
            self.jtj,
            self.jtr,
            self.error_sq,
            self.error_max,
            active,
            self.rest_q,
            self.q,
            self.best_q,
            self.best_error_sq,
            self.best_error_max,
            self.chol,
            self.step,
            self.converged,
            self.free,
            hold_pinned=self.hold_pinned,
            error_damping=self.error_damping,
            adaptive=self.adaptive,
        )

    def _iterations(self, iterations: int) -> None:
        """Launch ``iterations`` DLS steps of the active problems, then one evaluation that keeps the best."""
        for _ in range(iterations):
            self._iteration(self.active)
        self._iteration(self.frozen)

    # public -----------------------------------------------------------------------------------------------------
    def set_targets(self, targets, weights=None) -> None:
        """Copy targets ``(batch, n_targets, 3)`` [m] (and weights ``(batch, n_targets)``) into the solver."""
        shape = (self.batch, len(self.points))
        t = _as_warp(targets, (*shape, 3), "targets", self.device, wp.vec3)
        wp.copy(self.targets, t)
        if weights is not None:
            w = _as_warp(weights, shape, "weights", self.device, float)
            if float(np.min(w.numpy())) < 0:
                raise ValueError("weights must be >= 0")
            wp.copy(self.weights, w)

    def set_point_frames(self, body, local) -> None:
        """Per-problem targeted points (``points_per_problem`` solvers): ``body`` ``(batch, n_targets)`` int,
        ``local`` ``(batch, n_targets, 3)`` offsets in the body frames [m]; Warp arrays or torch tensors on the
        device are copied on the device (no host synchronisation, no checks); numpy is checked and uploaded."""
        if not self.points_per_problem:
            raise ValueError("set_point_frames needs an IKSolver(points_per_problem=True)")
        shape = (self.batch, len(self.points))
        if type(body).__module__.startswith("torch"):
            wp.to_torch(self.target_body).copy_(body)
            wp.to_torch(self.target_local).copy_(local)
            return
        if isinstance(body, wp.array):
            wp.copy(self.target_body, body)
            wp.copy(self.target_local, local)
            return
        b, loc = np.asarray(body), np.asarray(local, dtype=np.float32)
        if b.shape != shape or loc.shape != (*shape, 3) or not np.isfinite(loc).all():
            raise ValueError(f"body must be {shape} and local a finite {(*shape, 3)} array")
        if b.min() < 0 or b.max() >= self.robot.body_count:
            raise ValueError(f"body indices must lie in [0, {self.robot.body_count})")
        self.target_body.assign(b.astype(np.int32))
        self.target_local.assign(loc)

    def reset(self, q0) -> None:
        """Start every problem from ``q0`` ``(batch, n_dof)`` (clipped to the limits)."""
        q = _as_warp(q0, (self.batch, self.robot.dof_count), "q0", self.device, float)
        lo, hi = self.robot.joint_limits.T
        wp.copy(self.q, wp.array(np.clip(q.numpy(), lo, hi).astype(np.float32), dtype=float, device=self.device))
        self.retarget()

    def set_rest(self, rest_q) -> None:
        """Rest posture ``(batch, n_dof)`` that ``rest_weight`` pulls towards."""
        wp.copy(self.rest_q, _as_warp(rest_q, (self.batch, self.robot.dof_count), "rest_q", self.device, float))

    def set_rest_weights(self, weights) -> None:
        """μ of each problem ``(batch,)`` (>= 0; ``rest_weight`` until set), e.g. a stronger pull towards the rest
        posture while an arm travels than while it pushes."""
        w = _as_warp(weights, (self.batch,), "rest weights", self.device, float)
        if (w.numpy() < 0).any():
            raise ValueError("rest weights must be >= 0")
        wp.copy(self.rest_weights, w)

    def retarget(self) -> None:
        """Forget convergence and best-so-far (and adaptive damping's accepted configuration and ν) after the
        targets changed, keeping q (warm start for tracking)."""
        self.converged.zero_()
        self.best_error_sq.fill_(np.inf)
        self.best_error_max.fill_(np.inf)
        if self.adaptive is not None:
            self.adaptive[1].fill_(np.inf)
            self.adaptive[4].zero_()

    def launch_iteration(self) -> None:
        """Launch one DLS iteration of the active problems directly (no graph, no host work): for callers that
        capture a larger CUDA graph around it, such as ``mgwarp.control.controllers.DLSController``."""
        self._iteration(self.active)

    def iterate(self, iterations: int) -> None:
        """Run ``iterations`` DLS steps from the current state, then evaluate the last configuration.

        With ``capture``, all of it is one graph, captured the first time this number of iterations is asked for
        and replayed after (one graph per distinct ``iterations``)."""
        iterations = int(iterations)
        if iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations}")
        if not self.capture:
            self._iterations(iterations)
            return
        graph = self._graphs.get(iterations)
        if graph is None:
            with wp.ScopedCapture(device=self.device) as capture:
                self._iterations(iterations)
            graph = self._graphs[iterations] = capture.graph
        wp.capture_launch(graph)

    def solve(self, q0, targets, weights=None, iterations: int = 50) -> IKResult:
        """Solve from ``q0`` towards ``targets``; numpy in gives numpy out, torch in gives torch out."""
        torch_out = type(targets).__module__.startswith("torch")
        self.set_targets(targets, weights)
        self.reset(q0)
        self.iterate(iterations)
        if torch_out:
            return IKResult(
                wp.to_torch(self.best_q).clone(),
                wp.to_torch(self.best_error_max).clone(),
                wp.to_torch(self.converged).clone().bool(),
                iterations,
            )
        return IKResult(
            self.best_q.numpy().copy(),
            self.best_error_max.numpy().copy(),
            self.converged.numpy().astype(bool),
            iterations,
        )


def _as_warp(x, shape: tuple[int, ...], name: str, device, dtype) -> wp.array:
    """Validate shape and finiteness, and view/copy ``x`` as a Warp array on ``device``."""
    if tuple(x.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")
    if type(x).__module__.startswith("torch"):
        import torch

        t = x.detach().to(device=wp.device_to_torch(device), dtype=torch.float32).contiguous()
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} contains NaN or inf")
        return wp.from_torch(t, dtype=dtype if dtype is not float else wp.float32)
    a = np.ascontiguousarray(np.asarray(x, dtype=np.float32))
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf")
    return wp.array(a, dtype=dtype, device=device)
