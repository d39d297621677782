"""Benchmark batched skin-MP inverse kinematics: mgwarp's DLS solver vs ``newton.ik`` (LM), side by side.

Problems: the shipped dual-arm robot and its default skin. Each of B problems asks K material points (MPs) to
reach their world positions at a random configuration ``robot.sample_q(B, seed, margin=0.1)``, so every target
set is reachable; both solvers start from that goal perturbed by N(0, noise) [rad], clipped to the joint limits.
K = 1 (a left-hand MP), 4 (one MP on each hand and each forearm) or 64 (spread evenly over the arm links).

Both solvers get the same targets, starts and iteration budget, and are warmed up once (kernels compiled) before
timing. A timed solve goes from host arrays to host result: upload start and targets, iterate, read q back.

- ours: ``mgwarp.ik.IKSolver.solve``: damped least squares on JᵀJ, joint limits by projection, best q kept
  (each ``iterate(n)`` replayed from one captured Warp graph, on the CPU as on CUDA).
- newton: ``newton.ik.IKSolver``, LM optimizer, analytic Jacobians, one ``IKObjectivePosition`` per MP (MPs have
  fixed link offsets) plus ``IKObjectiveJointLimit``. That limit term is a soft penalty, so Newton's q may leave
  the limits; the largest violation is reported. Its step is replayed from a captured graph too.

Accuracy is measured the same way for both: MP forward kinematics (``Kinematics.points``) at the returned q, the
largest target distance of each problem [mm], as median, 95th percentile and fractions within 0.1 mm and 1 mm.

Traversal (ours only): every problem tracks a sequence of targets whose largest MP step is 2 mm, warm-started from
the previous state with a few iterations per step; reported as states/s and tracking error.

    python tools/bench_ik.py [--device cuda:0] [--large] [--iterations 30] [--json out.json]
"""

from __future__ import annotations

import newton.ik as nik
import numpy as np
import warp as wp

from mgwarp import Robot, Skin
from mgwarp.bench import util
from mgwarp.ik import IKSolver
from mgwarp.kinematics import Kinematics

LIMB_REGIONS = ("left_hand", "right_hand", "left_forearm", "right_forearm")
NEWTON_SETTINGS = "LM, analytic Jacobian, position + joint-limit objectives, default damping schedule"


def target_points(skin: Skin, k: int) -> np.ndarray:
    """K targeted MPs: 1 (left hand), 4 (each hand and forearm), or any other K spread evenly over the arm links.

    On hands and forearms the MP farthest from the link frame's origin is taken.
    """
    if k in (1, 4):
        limbs = []
        for region in LIMB_REGIONS[:k]:
            idx = skin.region_indices(region)
            limbs.append(idx[np.argmax(np.linalg.norm(skin.local_position[idx], axis=1))])
        return np.array(limbs)
    arms = np.flatnonzero([name.startswith(("left_", "right_")) for name in skin.point_link_names()])
    return arms[np.linspace(0, len(arms) - 1, k).round().astype(int)]


def make_problems(robot: Robot, kin: Kinematics, idx, batch: int, noise: float, seed: int):
    """Start configurations ``(B, dof)`` and reachable targets ``(B, K, 3)`` [m]."""
    q_goal = robot.sample_q(batch, seed=seed, margin=0.1)
    targets = kin.points(q_goal)[:, idx]
    lo, hi = robot.joint_limits.T
    rng = np.random.default_rng(seed + 1)
    q0 = np.clip(q_goal + rng.normal(0.0, noise, q_goal.shape), lo, hi).astype(np.float32)
    return q0, np.ascontiguousarray(targets)


def target_errors(kin: Kinematics, idx, q: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Largest target distance of each problem at ``q`` [m]."""
    return np.linalg.norm(kin.points(q)[:, idx] - targets, axis=-1).max(axis=1)


class NewtonIK:
    """``newton.ik.IKSolver`` (LM, analytic Jacobians) on the same MPs, with a ``solve`` like ours."""

    def __init__(self, robot: Robot, skin: Skin, idx, batch: int, device: str):
        model = robot.model(device)
        self.device = wp.get_device(device)
        self.targets = wp.zeros((len(idx), batch), dtype=wp.vec3, device=device)  # one row per objective
        objectives = [
            nik.IKObjectivePosition(int(skin.link[i]), wp.vec3(*skin.local_position[i]), self.targets[k])
            for k, i in enumerate(idx)
        ]
        objectives.append(nik.IKObjectiveJointLimit(model.joint_limit_lower, model.joint_limit_upper))
        self.solver = nik.IKSolver(
            model, batch, objectives, optimizer=nik.IKOptimizer.LM, jacobian_mode=nik.IKJacobianType.ANALYTIC
        )
        self.q_in = wp.zeros((batch, robot.dof_count), dtype=float, device=device)
        self.q_out = wp.zeros_like(self.q_in)
        self._graphs: dict[int, object] = {}

    def _step(self, iterations: int) -> None:
        if iterations not in self._graphs:
            with wp.ScopedCapture(device=self.device) as capture:
                self.solver.step(self.q_in, self.q_out, iterations=iterations)
            self._graphs[iterations] = capture.graph
        wp.capture_launch(self._graphs[iterations])

    def solve(self, q0: np.ndarray, targets: np.ndarray, iterations: int) -> np.ndarray:
        wp.copy(self.q_in, wp.array(q0, dtype=float, device=self.device))
        per_objective = np.ascontiguousarray(targets.transpose(1, 0, 2))
        wp.copy(self.targets, wp.array(per_objective, dtype=wp.vec3, device=self.device))
        self._step(iterations)
        return self.q_out.numpy().copy()


def _timed(fn, device: str, repeats: int):
    """Timing of ``fn()`` (synchronised wall clock: host arrays in, host result out) after one warm-up call, and
    its last result."""
    last = []

    def call():
        last[:] = [fn()]

    timing = util.measure(call, device, clock="wall", warmup=1, repeats=repeats, inner=1)
    return timing, last[0]


def _row(solver, settings, device, k, batch, iterations, timing, err, q, limits, start_err) -> dict:
    lo, hi = limits.T
    err_mm = 1e3 * err
    seconds = timing.median_s
    return {
        "device": device,
        "solver": solver,
        "settings": settings,
        "n_targets": k,
        "batch": batch,
        "iterations": iterations,
        "ms_per_solve": 1e3 * seconds,
        "spread": timing.spread,
        "repeats": timing.repeats,
        "solves_per_s": batch / seconds,
        "start_err_median_mm": float(1e3 * np.median(start_err)),
        "err_median_mm": float(np.median(err_mm)),
        "err_p95_mm": float(np.percentile(err_mm, 95)),
        "within_0.1mm": float(np.mean(err_mm < 0.1)),
        "within_1mm": float(np.mean(err_mm < 1.0)),
        "limit_violation_rad": float(np.max(np.maximum(lo - q, 0.0) + np.maximum(q - hi, 0.0))),
    }


def run(
    device: str = "cpu",
    batches=(64, 1024),
    n_targets=(1, 4, 64),
    iterations: int = 30,
    noise: float = 0.3,
    repeats: int = 5,
    seed: int = 0,
    robot: Robot | None = None,
    skin: Skin | None = None,
    options: dict | None = None,
) -> list[dict]:
    """One ``ours`` and one ``newton`` row per (K, batch): timing and final target errors.

    ``options`` go to ``mgwarp.ik.IKSolver`` (``damping``, ``max_step``, ``tolerance``).
    """
    robot = robot or Robot.default()
    skin = skin or Skin.sample(robot)
    kin = Kinematics(robot, skin, device=device)
    limits = robot.joint_limits
    rows = []
    for k in n_targets:
        idx = target_points(skin, k)
        for batch in batches:
            util.log(f"ik: K={k}, batch {batch}, {iterations} iterations")
            q0, targets = make_problems(robot, kin, idx, batch, noise, seed)
            start_err = target_errors(kin, idx, q0, targets)
            ours = IKSolver(robot, skin, idx, batch, device=device, **(options or {}))
            t, res = _timed(lambda o=ours, q=q0, x=targets: o.solve(q, x, iterations=iterations), device, repeats)
            err = target_errors(kin, idx, res.q, targets)
            settings = (
                f"DLS, damping {ours.damping:g} m + {ours.error_damping:g} x squared error, max step "
                f"{ours.max_step:g} rad, pinned dofs {'held' if ours.hold_pinned else 'projected'}"
            )
            rows.append(_row("ours", settings, device, k, batch, iterations, t, err, res.q, limits, start_err))
            theirs = NewtonIK(robot, skin, idx, batch, device)
            t, q = _timed(lambda n=theirs, q=q0, x=targets: n.solve(q, x, iterations), device, repeats)
            err = target_errors(kin, idx, q, targets)
            rows.append(_row("newton", NEWTON_SETTINGS, device, k, batch, iterations, t, err, q, limits, start_err))
    return rows


def make_path(robot: Robot, kin: Kinematics, idx, batch: int, steps: int, spacing: float, seed: int):
    """Joint-space lines (bouncing off the limits), stepped so the largest MP moves about ``spacing`` per step.

    Each step is scaled with the MP Jacobians (first order) and capped at ``max_joint_step`` [rad] of joint motion.
    Returns the first configuration ``(B, dof)`` and the targets ``(steps + 1, B, K, 3)`` [m].
    """
    max_joint_step = 0.05
    lo, hi = robot.joint_limits.T
    rng = np.random.default_rng(seed)
    q = robot.sample_q(batch, seed=seed, margin=0.3)
    d = rng.normal(size=q.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    path = [q]
    for _ in range(steps):
        d = np.where((q + max_joint_step * d < lo) | (q + max_joint_step * d > hi), -d, d)
        _, jac = kin.jacobians(q, points=idx)  # (B, K, 3, dof)
        speed = np.linalg.norm(np.einsum("bkin,bn->bki", jac, d), axis=-1).max(axis=1)
        scale = np.minimum(spacing / np.maximum(speed, 1e-9), max_joint_step)
        q = np.clip(q + scale[:, None] * d, lo, hi).astype(np.float32)
        path.append(q)
    targets = kin.points(np.concatenate(path))[:, idx].reshape(steps + 1, batch, len(idx), 3)
    return path[0], np.ascontiguousarray(targets)


def _traverse_row(solver, path, q0, step_mm, device, k, batch, steps, iterations) -> dict:
    """Time one warm-started tracking of ``path`` ``(steps + 1, B, K, 3)`` by ``solver``; its table row."""
    errors = wp.zeros(steps * batch, dtype=float, device=device)

    def traverse():
        solver.reset(q0)
        for i in range(1, steps + 1):
            solver.set_targets(path[i])
            solver.retarget()
            solver.iterate(iterations)
            wp.copy(errors, solver.best_error_max, dest_offset=(i - 1) * batch, count=batch)

    timing, _ = _timed(traverse, device, repeats=1)
    t = timing.median_s
    err_mm = 1e3 * errors.numpy()
    return {
        "device": device,
        "solver": "ours",
        "replay": "graph" if solver.capture else "launches",
        "n_targets": k,
        "batch": batch,
        "steps": steps,
        "iterations_per_step": iterations,
        "step_median_mm": float(np.median(step_mm)),
        "step_max_mm": float(step_mm.max()),
        "ms_per_step": 1e3 * t / steps,
        "states_per_s": steps * batch / t,
        "err_median_mm": float(np.median(err_mm)),
        "err_p95_mm": float(np.percentile(err_mm, 95)),
        "within_0.1mm": float(np.mean(err_mm < 0.1)),
        "within_1mm": float(np.mean(err_mm < 1.0)),
    }


def run_traverse(
    device: str = "cpu",
    batches=(64, 1024),
    n_targets=(1, 4, 64),
    steps: int = 50,
    iterations: int = 3,
    spacing: float = 0.002,
    seed: int = 0,
    robot: Robot | None = None,
    skin: Skin | None = None,
    options: dict | None = None,
) -> list[dict]:
    """Ours tracking target sequences: ``set_targets`` + ``iterate(iterations)`` per step, warm-started; each
    (K, batch) twice, iterations replayed from the captured graph and launched kernel by kernel."""
    import torch

    robot = robot or Robot.default()
    skin = skin or Skin.sample(robot)
    kin = Kinematics(robot, skin, device=device)
    tdev = torch.device(wp.device_to_torch(device))
    rows = []
    for k in n_targets:
        idx = target_points(skin, k)
        for batch in batches:
            util.log(f"ik traverse: K={k}, batch {batch}, {steps} steps")
            q0, path = make_path(robot, kin, idx, batch, steps, spacing, seed)
            step_mm = 1e3 * np.linalg.norm(np.diff(path, axis=0), axis=-1).max(axis=-1)
            path_t = torch.as_tensor(path, device=tdev)
            for capture in (True, False):
                solver = IKSolver(robot, skin, idx, batch, device=device, capture=capture, **(options or {}))
                rows.append(_traverse_row(solver, path_t, q0, step_mm, device, k, batch, steps, iterations))
    return rows


def format_tables(rows: list[dict], traverse: list[dict] | None = None) -> str:
    out = [
        "| device | solver | K | batch | iters | ms/solve | solves/s | start median [mm] | median [mm] | p95 [mm] "
        "| ≤0.1 mm | ≤1 mm | limit viol. [rad] |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    out += [
        f"| {r['device']} | {r['solver']} | {r['n_targets']} | {r['batch']} | {r['iterations']} "
        f"| {r['ms_per_solve']:.2f} | {r['solves_per_s']:,.0f} | {r['start_err_median_mm']:.1f} "
        f"| {r['err_median_mm']:.4f} | {r['err_p95_mm']:.3f} | {r['within_0.1mm']:.0%} | {r['within_1mm']:.0%} "
        f"| {r['limit_violation_rad']:.3f} |"
        for r in rows
    ]
    out += ["", "| K | batch | speed ours/newton | ≤1 mm ours | ≤1 mm newton |", "|---:|---:|---:|---:|---:|"]
    pairs = {}
    for r in rows:
        pairs.setdefault((r["n_targets"], r["batch"]), {})[r["solver"]] = r
    for (k, batch), p in pairs.items():
        if {"ours", "newton"} <= p.keys():
            o, n = p["ours"], p["newton"]
            ratio = n["ms_per_solve"] / o["ms_per_solve"]
            out.append(f"| {k} | {batch} | {ratio:.1f}x | {o['within_1mm']:.0%} | {n['within_1mm']:.0%} |")
    if traverse:
        out += [
            "",
            "| device | replay | K | batch | steps | iters/step | step median/max [mm] | ms/step | states/s "
            "| median [mm] | p95 [mm] | ≤0.1 mm | ≤1 mm |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        out += [
            f"| {r['device']} | {r['replay']} | {r['n_targets']} | {r['batch']} | {r['steps']} "
            f"| {r['iterations_per_step']} "
            f"| {r['step_median_mm']:.2f}/{r['step_max_mm']:.2f} | {r['ms_per_step']:.2f} | {r['states_per_s']:,.0f} "
            f"| {r['err_median_mm']:.4f} | {r['err_p95_mm']:.3f} | {r['within_0.1mm']:.0%} | {r['within_1mm']:.0%} |"
            for r in traverse
        ]
        by_key = {}
        for r in traverse:
            by_key.setdefault((r["n_targets"], r["batch"]), {})[r["replay"]] = r
        ratios = [(key, p) for key, p in by_key.items() if {"graph", "launches"} <= p.keys()]
        if ratios:
            out += ["", "| K | batch | speed graph/launches | same errors |", "|---:|---:|---:|---:|"]
            for (k, batch), p in ratios:
                g, e = p["graph"], p["launches"]
                same = all(g[f] == e[f] for f in ("err_median_mm", "err_p95_mm", "within_1mm"))
                speed = e["ms_per_step"] / g["ms_per_step"]
                out.append(f"| {k} | {batch} | {speed:.2f}x | {'yes' if same else 'no'} |")
    return "\n".join(out)
