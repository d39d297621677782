"""Batched DLS IK: convergence, limits, unreachable targets, and one step against a float64 numpy reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mgwarp import default_robot_path
from mgwarp.ik import IKSolver
from mgwarp.kernels.ik import targeted_bodies
from mgwarp.kinematics import Kinematics

from .reference import UrdfChain


def _targets(robot, skin, points, batch, seed, noise):
    kin = Kinematics(robot, skin)
    goal = robot.sample_q(batch, seed=seed, margin=0.2)
    start = goal + np.random.default_rng(seed).normal(0, noise, goal.shape).astype(np.float32)
    return start, kin.points(goal)[:, points], kin


@pytest.mark.parametrize("regions", [["left_hand"], ["left_hand", "right_hand", "left_forearm", "right_forearm"]])
def test_reachable_targets_within_a_tenth_of_a_millimetre(robot, skin, device, regions):
    points = np.array([skin.region_indices(r)[0] for r in regions])
    start, targets, kin = _targets(robot, skin, points, 32, seed=1, noise=0.1)
    res = IKSolver(robot, skin, points, 32, device=device).solve(start, targets, iterations=60)
    assert res.converged.all()
    assert res.error.max() < 1e-4
    np.testing.assert_allclose(kin.points(res.q)[:, points], targets, atol=1e-4)


def test_many_mp_targets(robot, skin, device):
    points = np.concatenate([skin.region_indices("left_forearm"), skin.region_indices("left_hand")])
    start, targets, _ = _targets(robot, skin, points, 8, seed=2, noise=0.1)
    res = IKSolver(robot, skin, points, 8, device=device).solve(start, targets, iterations=60)
    assert res.error.max() < 1e-4


def test_graph_replay_equals_launching_the_kernels_one_by_one(robot, skin, device):
    """The captured iterations (default, also on the CPU) give the same bits as eager launches, across retargets."""
    points = np.array([skin.region_indices("left_hand")[0], skin.region_indices("right_forearm")[0]])
    start, targets, _ = _targets(robot, skin, points, 6, seed=5, noise=0.3)
    results = []
    for capture in (True, False):
        solver = IKSolver(robot, skin, points, 6, device=device, capture=capture)
        solver.set_targets(targets)
        solver.reset(start)
        solver.iterate(3)
        solver.set_targets(targets + np.float32(0.002))  # one 2 mm tracking step, warm-started
        solver.retarget()
        solver.iterate(2)
        results.append([a.numpy().copy() for a in (solver.q, solver.best_q, solver.best_error_max, solver.converged)])
        assert sorted(solver._graphs) == ([2, 3] if capture else [])  # one graph per iteration count
    for replayed, eager in zip(*results, strict=True):
        np.testing.assert_array_equal(replayed, eager)
    assert not np.array_equal(results[0][0], start)  # the solver moved


def test_limits_hold_and_unreachable_targets_are_flagged(robot, skin, device):
    points = np.array([skin.region_indices("left_hand")[0], skin.region_indices("right_hand")[0]])
    start, targets, kin = _targets(robot, skin, points, 16, seed=3, noise=0.2)
    targets[:8] += np.array([3.0, 0.0, 0.0], dtype=np.float32)  # 3 m in front of the robot
    res = IKSolver(robot, skin, points, 16, device=device).solve(torch.as_tensor(start), torch.as_tensor(targets))
    q = res.q.cpu().numpy()
    assert np.isfinite(q).all() and np.isfinite(res.error.cpu().numpy()).all()
    lo, hi = robot.joint_limits.T
    assert np.all(q >= lo - 1e-6) and np.all(q <= hi + 1e-6)
    assert not res.converged[:8].any() and res.error[:8].min() > 1.0
    # the reported error is the error of the returned configuration
    err = np.linalg.norm(kin.points(q)[:, points] - targets, axis=-1).max(axis=1)
    np.testing.assert_allclose(err, res.error.cpu().numpy(), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(
    ("rest_weight", "error_damping"),
    [(0.0, 0.0), (1e-3, 0.0), (0.0, 0.1), (1e-3, 0.1), ((0.0, 1e-3, 5e-4, 2e-3), 0.0)],
)
def test_one_step_matches_float64_numpy_reference(robot, skin, device, rest_weight, error_damping):
    """One step equals (JᵀJ + (λ² + c|r|² + μ)I)⁻¹(Jᵀr + μ(q_rest − q)) with J from float64 central differences;
    μ per problem (``set_rest_weights``) as well as one for all."""
    per_problem = np.broadcast_to(np.asarray(rest_weight, dtype=np.float64), (4,))
    chain = UrdfChain(default_robot_path())
    points = np.array([skin.region_indices("left_hand")[0], skin.region_indices("left_forearm")[0]])
    start, targets, _ = _targets(robot, skin, points, 4, seed=4, noise=0.05)
    damping = 0.01
    solver = IKSolver(
        robot,
        skin,
        points,
        4,
        device=device,
        damping=damping,
        max_step=10.0,
        rest_weight=float(per_problem[0]),
        error_damping=error_damping,
    )
    rest = robot.sample_q(4, seed=8)
    solver.set_rest(rest)
    if np.ndim(rest_weight):
        solver.set_rest_weights(per_problem)
    solver.set_targets(targets)
    solver.reset(start)
    solver.iterate(1)  # one step, then an evaluation (which leaves q)
    got = solver.q.numpy()

    def fk(q):
        d = dict(zip(robot.joint_names, q, strict=True))
        return chain.points(d, robot.link_names, skin.link[points], skin.local_position[points]).reshape(-1)

    for b in range(4):
        q = start[b].astype(np.float64)
        J = np.stack([(fk(q + e) - fk(q - e)) / 2e-6 for e in np.eye(len(q)) * 1e-6], axis=1)
        r = targets[b].reshape(-1) - fk(q)
        mu = per_problem[b]
        A = J.T @ J + (damping**2 + error_damping * (r @ r) + mu) * np.eye(len(q))
        step = np.linalg.solve(A, J.T @ r + mu * (rest[b] - q))
        expected = np.clip(q + step, *robot.joint_limits.T)
        np.testing.assert_allclose(got[b], expected, atol=2e-4)


def test_normal_equations_match_float64_central_differences(robot, skin, device):
    """JᵀWJ, JᵀWr, Σw|r|² and max|r| of many weighted MPs, several per link on both arms, one disabled (w = 0)
    and one on the fixed torso (error only): the per-body moments give the same sums as float64 numpy with J
    from central differences of the URDF chain."""
    chain = UrdfChain(default_robot_path())
    regions = {"left_hand": 6, "left_forearm": 5, "right_hand": 4, "right_upper_arm": 3, "torso": 1}
    points = np.concatenate([skin.region_indices(name)[:count] for name, count in regions.items()])
    batch, k = 3, len(points)
    rng = np.random.default_rng(5)
    q = robot.sample_q(batch, seed=6)
    kin = Kinematics(robot, skin)
    targets = (kin.points(q)[:, points] + rng.normal(0.0, 0.02, (batch, k, 3))).astype(np.float32)
    weights = rng.uniform(0.2, 2.0, (batch, k)).astype(np.float32)
    weights[:, 2] = 0.0
    solver = IKSolver(robot, skin, points, batch, device=device)
    solver.set_targets(targets, weights)
    solver.reset(q)
    solver._accumulate()  # FK at q, then the normal equations (no clearance terms)

    def fk(qb):
        d = dict(zip(robot.joint_names, qb, strict=True))
        return chain.points(d, robot.link_names, skin.link[points], skin.local_position[points]).reshape(-1)

    for b in range(batch):
        qb = q[b].astype(np.float64)
        J = np.stack([(fk(qb + e) - fk(qb - e)) / 2e-6 for e in np.eye(len(qb)) * 1e-6], axis=1)
        r = targets[b].reshape(-1).astype(np.float64) - fk(qb)
        w = np.repeat(weights[b].astype(np.float64), 3)
        np.testing.assert_allclose(solver.jtj.numpy()[b], J.T @ (w[:, None] * J), rtol=1e-4, atol=2e-5)
        np.testing.assert_allclose(solver.jtr.numpy()[b], J.T @ (w * r), rtol=1e-4, atol=2e-6)
        dist = np.linalg.norm(r.reshape(k, 3), axis=1)
        assert solver.error_sq.numpy()[b] == pytest.approx(np.sum(weights[b] * dist**2), rel=1e-4)
        assert solver.error_max.numpy()[b] == pytest.approx(dist[weights[b] > 0].max(), rel=1e-4)


def test_targeted_bodies_in_first_seen_order():
    bodies, slots = targeted_bodies([5, 3, 5, 7, 3])
    np.testing.assert_array_equal(bodies, [5, 3, 7])
    np.testing.assert_array_equal(slots, [0, 1, 0, 2, 1])


def test_bad_inputs(robot, skin):
    points = [skin.region_indices("left_hand")[0]]
    solver = IKSolver(robot, skin, points, 2)
    with pytest.raises(ValueError, match="targets must have shape"):
        solver.solve(robot.sample_q(2), np.zeros((2, 2, 3)))
    with pytest.raises(ValueError, match="NaN"):
        solver.solve(robot.sample_q(2), np.full((2, 1, 3), np.nan))
    with pytest.raises(ValueError, match="q0 must have shape"):
        solver.solve(robot.sample_q(3), np.zeros((2, 1, 3)))
    with pytest.raises(ValueError, match="points"):
        IKSolver(robot, skin, [skin.n_points], 2)
    with pytest.raises(ValueError, match="damping"):
        IKSolver(robot, skin, points, 2, damping=-1.0)
    with pytest.raises(ValueError, match="error_damping"):
        IKSolver(robot, skin, points, 2, error_damping=float("nan"))


def test_held_dofs_step_matches_float64_numpy_reference(robot, skin, device):
    """With ``hold_pinned``, a dof at a limit whose step points out of range is held: one step equals the float64
    solve over the other dofs (J from central differences); without it, the full step projected onto the limits."""
    chain = UrdfChain(default_robot_path())
    points = np.array([skin.region_indices("left_hand")[0], skin.region_indices("left_forearm")[0]])
    batch, damping = 4, 0.01
    lo, hi = robot.joint_limits.T
    rng = np.random.default_rng(11)
    start = robot.sample_q(batch, seed=12, margin=0.3)
    goal = start + rng.normal(0.0, 0.05, start.shape).astype(np.float32)
    arm = [i for i, name in enumerate(robot.joint_names) if name.startswith("left_")]
    pinned = {0: [arm[1]], 1: [arm[3]], 2: [arm[1], arm[5]], 3: []}  # problem -> dofs started at their lower limit
    for b, dofs in pinned.items():
        for i in dofs:
            start[b, i] = lo[i]
            goal[b, i] = lo[i] - 0.2  # the targets lie beyond the limit: the free step pushes the dof out
    targets = Kinematics(robot, skin).points(goal)[:, points]

    def fk(q):
        d = dict(zip(robot.joint_names, q, strict=True))
        return chain.points(d, robot.link_names, skin.link[points], skin.local_position[points]).reshape(-1)

    for hold in (True, False):
        solver = IKSolver(
            robot,
            skin,
            points,
            batch,
            device=device,
            damping=damping,
            max_step=10.0,
            hold_pinned=hold,
            error_damping=0.0,
        )
        solver.set_targets(targets)
        solver.reset(start)
        solver.iterate(1)
        got = solver.q.numpy()
        for b in range(batch):
            q = start[b].astype(np.float64)
            J = np.stack([(fk(q + e) - fk(q - e)) / 2e-6 for e in np.eye(len(q)) * 1e-6], axis=1)
            A = J.T @ J + damping**2 * np.eye(len(q))
            rhs = J.T @ (targets[b].reshape(-1) - fk(q))
            step = np.linalg.solve(A, rhs)
            out = ((q <= lo) & (step < 0)) | ((q >= hi) & (step > 0))
            # the construction pushes some of the pinned dofs out, and no others
            assert set(np.flatnonzero(out)) <= set(pinned[b]) and out.any() == bool(pinned[b])
            projected = np.clip(q + step, lo, hi)
            if hold and out.any():
                free = ~out
                step = np.zeros_like(q)
                step[free] = np.linalg.solve(A[np.ix_(free, free)], rhs[free])
                assert np.abs(np.clip(q + step, lo, hi) - projected).max() > 1e-3  # holding changes the step
            np.testing.assert_allclose(got[b], np.clip(q + step, lo, hi), atol=2e-4)


def _four_target_problems(robot, skin, batch: int):
    """Both hands and forearms (one MP each) to the points of random goals, from the goals + N(0, 0.3 rad)."""
    points = np.array([skin.region_indices(r)[0] for r in ("left_hand", "right_hand", "left_forearm", "right_forearm")])
    goal = robot.sample_q(batch, seed=0, margin=0.1)
    lo, hi = robot.joint_limits.T
    start = np.clip(goal + np.random.default_rng(1).normal(0.0, 0.3, goal.shape), lo, hi).astype(np.float32)
    return points, start, Kinematics(robot, skin).points(goal)[:, points]


def test_holding_pinned_dofs_converges_problems_the_projection_stalls(robot, skin, device):
    """Four targets from a 0.3 rad perturbation: the projected step leaves problems stuck at a joint limit far
    from their targets; holding the pinned dofs solves more of them (measured: 83 % -> 89 % within 1 mm) and
    brings the 90th-percentile error from 23 mm to 1.2 mm."""
    points, start, targets = _four_target_problems(robot, skin, batch=64)
    errors = {}
    for hold in (False, True):
        solver = IKSolver(robot, skin, points, 64, device=device, hold_pinned=hold, error_damping=0.0)
        res = solver.solve(start, targets, iterations=30)
        errors[hold] = res.error
        assert np.all(res.q >= robot.joint_limits[:, 0] - 1e-6) and np.all(res.q <= robot.joint_limits[:, 1] + 1e-6)
    projected, held = (float((errors[h] < 1e-3).mean()) for h in (False, True))
    assert projected < 0.9  # the stall this guards against exists with these problems
    assert held >= projected + 0.04
    assert np.percentile(errors[True], 90) < 0.25 * np.percentile(errors[False], 90)


def test_error_damping_converges_the_far_starts(robot, skin, device):
    """The same four-target problems: damping that grows with the squared error (c = 0.1, the default) takes the
    large early steps that run joints into their limits out, and with the pinned dofs held nearly every problem
    ends within 1 mm (measured: 100 %, against 89 % with the constant damping alone; 98 % and 83 % without
    holding)."""
    points, start, targets = _four_target_problems(robot, skin, batch=64)
    within = {}
    for c in (0.0, 0.1):
        res = IKSolver(robot, skin, points, 64, device=device, error_damping=c).solve(start, targets, iterations=30)
        within[c] = float((res.error < 1e-3).mean())
    assert IKSolver(robot, skin, points, 1).error_damping == 0.1
    assert within[0.1] >= 0.97 and within[0.1] >= within[0.0] + 0.05


def test_points_per_problem_equal_one_solver_per_point_set(robot, skin, device):
    """A ``points_per_problem`` solver whose rows target different MPs gives each row the result of a shared-points
    solver for that row's MPs alone (same steps, to float32 rounding); the default rows equal the shared solver."""
    sets = [
        [skin.region_indices("left_hand")[0], skin.region_indices("right_forearm")[0]],
        [skin.region_indices("right_hand")[3], skin.region_indices("left_forearm")[2]],
        [skin.region_indices("torso")[0], skin.region_indices("left_hand")[5]],
    ]
    kin = Kinematics(robot, skin)
    goal = robot.sample_q(3, seed=7, margin=0.2)
    start = goal + np.random.default_rng(7).normal(0, 0.1, goal.shape).astype(np.float32)
    m_goal = kin.points(goal)
    targets = np.stack([m_goal[i, s] for i, s in enumerate(sets)])
    solver = IKSolver(robot, skin, sets[0], 3, device=device, points_per_problem=True)
    solver.set_targets(targets)
    solver.reset(start)
    solver.iterate(4)  # the default rows: sets[0] for every problem
    shared = IKSolver(robot, skin, sets[0], 3, device=device)
    shared.set_targets(targets)
    shared.reset(start)
    shared.iterate(4)
    np.testing.assert_allclose(solver.q.numpy(), shared.q.numpy(), atol=1e-5)
    solver.set_point_frames(np.stack([skin.link[s] for s in sets]), np.stack([skin.local_position[s] for s in sets]))
    solver.reset(start)
    solver.iterate(4)
    for i, s in enumerate(sets):
        alone = IKSolver(robot, skin, s, 1, device=device)
        alone.set_targets(targets[i : i + 1])
        alone.reset(start[i : i + 1])
        alone.iterate(4)
        np.testing.assert_allclose(solver.q.numpy()[i], alone.q.numpy()[0], atol=1e-5)
    assert not np.allclose(solver.q.numpy(), shared.q.numpy(), atol=1e-3)  # the point sets made a difference
    with pytest.raises(ValueError, match="body indices"):
        solver.set_point_frames(np.full((3, 2), robot.body_count), np.zeros((3, 2, 3)))
    with pytest.raises(ValueError, match="points_per_problem"):
        shared.set_point_frames(np.zeros((3, 2), int), np.zeros((3, 2, 3)))


def test_rest_weights_are_checked(robot, skin):
    """A negative, NaN or mis-shaped per-problem μ is an error naming it."""
    solver = IKSolver(robot, skin, np.array([skin.region_indices("left_hand")[0]]), 3, rest_weight=1e-4)
    np.testing.assert_allclose(solver.rest_weights.numpy(), 1e-4)
    for bad, match in (([1e-4, -1.0, 0.0], ">= 0"), ([1e-4, np.nan, 0.0], "NaN"), ([1e-4, 0.0], "shape")):
        with pytest.raises(ValueError, match=match):
            solver.set_rest_weights(np.asarray(bad))
    solver.set_rest_weights(np.array([0.0, 1e-3, 2e-3]))
    np.testing.assert_allclose(solver.rest_weights.numpy(), [0.0, 1e-3, 2e-3], rtol=1e-6)
