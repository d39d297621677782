"""Workspace traversal: the robot tracks sequences of targets 2 mm apart with DLS IK, recording q at each step.

Each traversal follows its own random waypoints: configurations drawn within the joint limits. Between two
waypoints the targets of the tracked MPs (by default one on each hand and each forearm) are the MPs' positions
along the joint-space segment, resampled so that no tracked MP moves more than ``spacing`` per step: every target
set is reachable, and the IK, warm-started, tracks it to within a fraction of a millimetre. Many traversals run in
parallel as one IK batch; each one's randomness comes from ``(seed, traversal id)`` alone, so any traversal can
be regenerated exactly, whatever batch it runs in.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import warp as wp

from ..ik import IKSolver
from ..kinematics import Kinematics
from ..robot import Robot
from ..skin import Skin

DEFAULT_TRACKED_REGIONS = ("left_hand", "right_hand", "left_forearm", "right_forearm")


@dataclass(frozen=True)
class TraversalConfig:
    """Settings of a workspace traversal.

    Attributes:
        steps: Recorded states per traversal.
        spacing: Largest move of a tracked MP between consecutive targets [m].
        ik_iterations: DLS iterations per step (warm-started from the previous step).
        tracked_regions: Regions whose outermost MP is tracked (regions missing from a skin are skipped).
        margin: Waypoints are drawn this far inside the joint limits [rad or m].
        damping: DLS damping λ [m].
        max_step: Largest joint change per IK iteration [rad or m].
    """

    steps: int = 400
    spacing: float = 0.002
    ik_iterations: int = 3
    tracked_regions: tuple[str, ...] = DEFAULT_TRACKED_REGIONS
    margin: float = 0.05
    damping: float = 1e-3
    max_step: float = 0.1

    def __post_init__(self) -> None:
        if self.steps < 2 or self.ik_iterations < 1:
            raise ValueError("steps must be >= 2 and ik_iterations >= 1")
        if not (self.spacing > 0 and np.isfinite(self.spacing)):
            raise ValueError(f"spacing must be a positive length [m], got {self.spacing}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["tracked_regions"] = list(self.tracked_regions)
        return d


def tracked_points(skin: Skin, regions: tuple[str, ...]) -> np.ndarray:
    """The MP farthest from its link origin in each region present in the skin, ``(n_tracked,)``."""
    idx = []
    for region in regions:
        if region in skin.region_names:
            members = skin.region_indices(region)
            idx.append(members[np.argmax(np.linalg.norm(skin.local_position[members], axis=1))])
    if not idx:
        # robots without the dual-arm regions: track the outermost MP of the last link that has skin
        last = skin.link.max()
        members = np.flatnonzero(skin.link == last)
        idx.append(members[np.argmax(np.linalg.norm(skin.local_position[members], axis=1))])
    return np.asarray(idx, dtype=np.int64)


DENSE = 128  # samples per waypoint segment used to measure the tracked MPs' paths


def plan_traversals(
    robot: Robot, kin: Kinematics, points: np.ndarray, config: TraversalConfig, seed: int, traversal_ids
) -> tuple[np.ndarray, np.ndarray]:
    """Start configurations ``(n, n_dof)`` and target sequences ``(steps, n, n_tracked, 3)`` of traversals.

    Traversal ``t`` draws its start and its waypoints (8 at a time, as many as it needs) from
    ``default_rng([seed, t])``. Each waypoint segment interpolates the joints linearly, so every target set is the
    morphology of a feasible configuration (straight lines in space for several MPs of one chain would not be).
    A segment is resampled so that the largest move of any tracked MP between consecutive targets is
    ``spacing``: the MPs' paths are measured on ``DENSE`` samples and targets are spaced evenly in the cumulative
    largest-MP-move. The FK runs for all traversals at once (one ``kin.points`` call per stage and segment
    index), so a traversal's targets do not depend on the batch it is planned in.
    """
    ids = [int(t) for t in np.asarray(traversal_ids, dtype=np.int64).reshape(-1)]
    if not ids:
        raise ValueError("plan_traversals needs at least one traversal id")
    n, steps, dof = len(ids), config.steps, robot.dof_count
    lo, hi = robot.sampling_limits.T  # continuous joints: one turn, not +/-1e10
    lo, hi = lo + config.margin, hi - config.margin
    rngs = [np.random.default_rng([seed, t]) for t in ids]
    q_start = np.stack([rng.uniform(lo, hi).astype(np.float32) for rng in rngs])
    waypoints = [[q_start[i], *rng.uniform(lo, hi, size=(8, dof)).astype(np.float32)] for i, rng in enumerate(rngs)]
    first = kin.points(q_start)[:, points]
    out = [[first[i : i + 1]] for i in range(n)]
    count = np.ones(n, dtype=np.int64)
    s = np.linspace(0.0, 1.0, DENSE + 1)
    segment = 0
    while (active := np.flatnonzero(count < steps)).size:
        for i in active:  # a traversal that used all its waypoints draws 8 more
            if segment + 1 >= len(waypoints[i]):
                waypoints[i].extend(rngs[i].uniform(lo, hi, size=(8, dof)).astype(np.float32))
        qa = np.stack([waypoints[i][segment] for i in active])
        qb = np.stack([waypoints[i][segment + 1] for i in active])
        dense = qa[:, None] + s[None, :, None] * (qb - qa)[:, None]  # (m, DENSE+1, dof) float64
        p = kin.points(dense.reshape(-1, dof))[:, points].astype(np.float64).reshape(len(active), DENSE + 1, -1, 3)
        # cumulative largest-MP move along each segment, (m, DENSE + 1) [m], and targets per segment
        moves = np.cumsum(np.linalg.norm(np.diff(p, axis=1), axis=3).max(axis=2), axis=1)
        reach = np.concatenate([np.zeros((len(active), 1)), moves], axis=1)
        k = np.maximum(1, np.ceil(reach[:, -1] / config.spacing).astype(np.int64))
        take = np.minimum(k, steps - count[active])  # a segment's targets past the traversal's end are never used
        s_all = np.concatenate(
            [
                np.interp(np.linspace(0.0, r[-1], n + 1)[1 : t + 1], r, s)
                for r, n, t in zip(reach, k.tolist(), take.tolist(), strict=True)
            ]
        )
        row = np.repeat(np.arange(len(active)), take)
        sampled = (qa[row] + s_all[:, None] * (qb[row] - qa[row])).astype(np.float32)
        count[active] += take
        targets = kin.points(sampled)[:, points]
        for i, t in zip(active, np.split(targets, np.cumsum(take)[:-1]), strict=True):
            out[i].append(t)
        segment += 1
    targets = np.stack([np.concatenate(o) for o in out], axis=1).astype(np.float32)  # (steps, n, K, 3)
    return q_start, np.ascontiguousarray(targets)


def plan_traversal(
    robot: Robot, kin: Kinematics, points: np.ndarray, config: TraversalConfig, seed: int, traversal_id: int
) -> tuple[np.ndarray, np.ndarray]:
    """Start configuration ``(n_dof,)`` and target sequence ``(steps, n_tracked, 3)`` of one traversal."""
    q_start, targets = plan_traversals(robot, kin, points, config, seed, [traversal_id])
    return q_start[0], targets[:, 0]


@dataclass
class TraversalBatch:
    """Traversals run together.

    Attributes:
        traversal_ids: ``(n,)`` int64.
        q: ``(steps, n, n_dof)`` Warp float32 array of recorded configurations [rad or m] on the device.
        tracking_error: ``(steps, n)`` Warp float32 array, largest tracked-MP distance to its target [m].
    """

    traversal_ids: np.ndarray
    q: wp.array
    tracking_error: wp.array


def run_traversals(
    robot: Robot,
    skin: Skin,
    traversal_ids: np.ndarray,
    config: TraversalConfig,
    seed: int,
    device: wp.context.Devicelike = "cpu",
) -> TraversalBatch:
    """Run the given traversals in parallel and record every step (planned with FK on ``device`` too)."""
    ids = np.asarray(traversal_ids, dtype=np.int64)
    points = tracked_points(skin, config.tracked_regions)
    dev = wp.get_device(device)
    kin = Kinematics(robot, skin.subset(points), device=dev)  # planning needs the tracked MPs only
    q_start, targets = plan_traversals(robot, kin, np.arange(len(points)), config, seed, ids)  # (steps, n, K, 3)
    n, k, steps = len(ids), len(points), config.steps
    solver = IKSolver(robot, skin, points, n, device=dev, damping=config.damping, max_step=config.max_step)
    solver.reset(q_start)
    all_targets = wp.array(targets, dtype=wp.vec3, device=dev)
    q_record = wp.empty((steps, n, robot.dof_count), dtype=float, device=dev)
    err_record = wp.empty((steps, n), dtype=float, device=dev)
    for t in range(steps):
        wp.copy(solver.targets, all_targets, src_offset=t * n * k, count=n * k)
        solver.retarget()  # problems that met the last target must move again
        solver.iterate(config.ik_iterations)
        wp.copy(q_record, solver.q, dest_offset=t * n * robot.dof_count, count=n * robot.dof_count)
        wp.copy(err_record, solver.error_max, dest_offset=t * n, count=n)
    return TraversalBatch(ids, q_record, err_record)
