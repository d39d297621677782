"""Workspace traversal: the robot tracks sequences of targets 2 mm apart with DLS IK, recording q at each step.

Each traversal follows its own random waypoints: configurations drawn within the joint limits. Between two
waypoints the targets of the tracked MPs (by default one on each hand and each forearm) are the MPs' positions
along the joint-space segment, resampled so that no tracked MP moves more than ``spacing`` per step: every target
set is reachable, and the IK, warm-started, tracks it to within a fraction of a millimetre. The plans are made on
the device, one thread per traversal (``kernels/traversal.py``), and many traversals run in parallel as one IK
batch; each one's randomness comes from ``(seed, traversal id)`` alone, so any traversal can be regenerated
exactly, whatever batch it runs in.
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass

import numpy as np
import warp as wp

from ..defaults import DEFAULT_TRACKED_REGIONS
from ..devices import warp_device
from ..ik import IKSolver
from ..kernels.traversal import (
    SPLITMIX_GOLDEN,
    SPLITMIX_MIX_1,
    SPLITMIX_MIX_2,
    launch_draw_waypoints,
    launch_plan_traversals,
)
from ..robot import Robot
from ..skin import Skin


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
        hold_pinned: IK holds a dof pinned at a joint limit whose step points further out and re-solves the
            others (``IKSolver(hold_pinned=...)``). Off by default, so that datasets are those recorded in
            RESULTS.md; on, the tracking error's 99th percentile falls from 57 mm to 1.8 mm (256 default
            traversals, seed 0, development CPU), the median staying at 0.005 mm.
        clearance: Collision-free traversals (off by default, so that datasets are those recorded in
            RESULTS.md). Clear means: no two MPs of links at least ``MIN_JOINTS`` movable joints apart (pairs
            checked at the tasks' start pose) closer than ``clearance_margin`` centre to centre, and no MP sphere
            over the scene's default table below its top. (1) The walk visits only drawn waypoints that are clear
            and whose joint-space segment from the previous one is clear at ``CLEAR_SAMPLES`` samples (the first
            such of ``CLEAR_CANDIDATES`` drawn per traversal; :func:`clear_waypoint_index`). (2) With
            ``clearance_ik``, the tracking IK also carries the clearance objectives
            (``IKSolver(clearance=ClearanceObjective(...))``), for the arm's free motion between samples.
        clearance_margin: MP-centre distance kept between paired links [m] (20 mm is contact).
        clearance_weight: Weight of an active clearance target in the IK (a tracked MP weighs 1).
        clearance_ik: Part (2) of ``clearance``.
    """

    steps: int = 400
    spacing: float = 0.002
    ik_iterations: int = 3
    tracked_regions: tuple[str, ...] = DEFAULT_TRACKED_REGIONS
    margin: float = 0.05
    damping: float = 1e-3
    max_step: float = 0.1
    hold_pinned: bool = False
    clearance: bool = False
    clearance_margin: float = 0.025
    clearance_weight: float = 50.0
    clearance_ik: bool = True

    def __post_init__(self) -> None:
        if self.steps < 2 or self.ik_iterations < 1:
            raise ValueError("steps must be >= 2 and ik_iterations >= 1")
        if not (self.spacing > 0 and np.isfinite(self.spacing)):
            raise ValueError(f"spacing must be a positive length [m], got {self.spacing}")

    def to_dict(self) -> dict:
        """The settings as a manifest records them (``hold_pinned`` only when on, as manifests before it)."""
        d = asdict(self)
        d["tracked_regions"] = list(self.tracked_regions)
        if not self.hold_pinned:
            del d["hold_pinned"]
        if not self.clearance:  # manifests before it, and those without it, stay as they were
            for key in ("clearance", "clearance_margin", "clearance_weight", "clearance_ik"):
                del d[key]
        return d

    def clearance_objective(self, robot: Robot, skin: Skin):
        """The IK's ``ClearanceObjective`` of ``clearance`` (None when off, or without ``clearance_ik``)."""
        if not (self.clearance and self.clearance_ik):
            return None
        from ..collision import ClearanceObjective

        pairs = clearance_pairs(robot, skin)
        w = float(self.clearance_weight)
        return ClearanceObjective(pairs, self_margin=float(self.clearance_margin), self_weight=w, table_weight=w)


#: Waypoints drawn per traversal from which ``clearance`` picks the clear ones.
CLEAR_CANDIDATES = 128
#: Waypoints a ``clearance`` traversal visits at most (the last one is held once they run out).
CLEAR_VISITS = 8
#: Samples of a joint-space segment checked by ``clearance`` (both ends included).
CLEAR_SAMPLES = 32


def clearance_pairs(robot: Robot, skin: Skin):
    """The self-contact link pairs of ``TraversalConfig.clearance``: links at least ``MIN_JOINTS`` movable joints
    apart, checked at the tasks' start pose (``mgwarp.control.tasks.default_q0``)."""
    from ..collision import self_contact_pairs
    from ..control.tasks import default_q0

    return self_contact_pairs(robot, skin, q_start=default_q0(robot))


def clear_waypoint_index(
    robot: Robot,
    skin: Skin,
    config: TraversalConfig,
    seed: int,
    traversal_ids,
    device: wp.context.Devicelike = "cpu",
) -> np.ndarray:
    """``(n, CLEAR_VISITS)`` int32: the drawn waypoints (indices into each traversal's ``CLEAR_CANDIDATES``) that
    a ``clearance`` traversal visits, for ``launch_plan_traversals(waypoint_index=...)``.

    Visit 0 is the first clear candidate; visit ``v`` the first clear candidate after visit ``v - 1`` whose
    straight joint-space segment from it is clear at ``CLEAR_SAMPLES`` evenly spaced samples ("clear" as in
    ``TraversalConfig.clearance``, measured by ``mgwarp.collision.Clearance``). Where no candidate is left, the
    previous visit repeats (the traversal holds still, clear). Each traversal's choice depends only on its own
    candidates: on ``(seed, id)``, not on the batch."""
    from ..collision import Clearance, Table
    from ..kinematics import Kinematics

    ids = np.asarray(traversal_ids, dtype=np.int64).reshape(-1)
    n, k, dof = len(ids), CLEAR_CANDIDATES, robot.dof_count
    cand = traversal_waypoints(robot, config, seed, ids, k, device)  # (n, k, dof)
    clearance = Clearance(
        skin, clearance_pairs(robot, skin), Table(), contact_distance=config.clearance_margin, device=device
    )
    kin = Kinematics(robot, skin, device=device)

    def clear(q: np.ndarray) -> np.ndarray:
        out = []
        for i in range(0, len(q), 8192):
            r = clearance.evaluate(kin.points(q[i : i + 8192]))
            out.append((r.self_contacts == 0) & (r.table_depth <= 0))
        return np.concatenate(out) if out else np.zeros(0, dtype=bool)

    ok = clear(cand.reshape(-1, dof)).reshape(n, k)
    index = np.zeros((n, CLEAR_VISITS), dtype=np.int32)
    index[:, 0] = np.where(ok.any(axis=1), ok.argmax(axis=1), 0)
    s = np.linspace(0.0, 1.0, CLEAR_SAMPLES)[1:-1, None]  # the ends are clear candidates
    for v in range(1, CLEAR_VISITS):
        prev = index[:, v - 1]
        index[:, v] = prev  # where nothing is found: hold
        ptr = prev + 1
        pending = np.ones(n, dtype=bool)
        while pending.any():
            after = ok & (np.arange(k)[None] >= ptr[:, None])
            nxt = np.where(after.any(axis=1), after.argmax(axis=1), k)
            pending &= nxt < k
            todo = np.flatnonzero(pending)
            if todo.size == 0:
                break
            a, b = cand[todo, prev[todo]], cand[todo, nxt[todo]]  # (m, dof)
            seg = a[:, None] + s[None] * (b - a)[:, None]  # (m, samples, dof)
            good = clear(seg.reshape(-1, dof)).reshape(len(todo), -1).all(axis=1)
            index[todo[good], v] = nxt[todo[good]]
            pending[todo[good]] = False
            ptr[todo] = nxt[todo] + 1
    return index


def tracked_points(skin: Skin, regions: tuple[str, ...]) -> np.ndarray:
    """The MP farthest from its link origin in each region present in the skin, ``(n_tracked,)``.

    Regions missing from the skin are skipped with a warning naming them (the default regions are the shipped
    robot's: another robot has none of them); with none present, the outermost MP of the last link with skin is
    tracked, with a warning saying so (choose regions with ``TraversalConfig(tracked_regions=...)`` or
    ``data generate --tracked-region NAME``)."""
    idx, missing = [], []
    for region in regions:
        members = skin.region_indices(region) if region in skin.region_names else []
        if len(members):
            idx.append(members[np.argmax(np.linalg.norm(skin.local_position[members], axis=1))])
        else:  # not a region of this skin, or one without MPs
            missing.append(region)
    if missing:
        choose = "choose them with tracked_regions (data generate --tracked-region NAME); regions are: " + ", ".join(
            skin.region_names
        )
        if idx:
            warnings.warn(f"tracked regions {', '.join(missing)} are not in the skin: skipped; {choose}", stacklevel=2)
        else:
            last = skin.link.max()
            warnings.warn(
                f"none of the tracked regions ({', '.join(missing)}) is in the skin: tracking one MP, the outermost "
                f"of link {skin.link_names[last]}; {choose}",
                stacklevel=2,
            )
    if not idx:
        last = skin.link.max()
        members = np.flatnonzero(skin.link == last)
        idx.append(members[np.argmax(np.linalg.norm(skin.local_position[members], axis=1))])
    return np.asarray(idx, dtype=np.int64)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64's output function, elementwise on uint64 (as ``kernels/traversal.py`` computes it)."""
    with np.errstate(over="ignore"):
        z = x + np.uint64(SPLITMIX_GOLDEN)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(SPLITMIX_MIX_1)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(SPLITMIX_MIX_2)
    return z ^ (z >> np.uint64(31))


def traversal_keys(seed: int, traversal_ids) -> np.ndarray:
    """The 64-bit key ``(n,)`` uint64 of each traversal: a hash of ``(seed, id)``, all its randomness comes from."""
    ids = np.asarray(traversal_ids, dtype=np.int64).reshape(-1).astype(np.uint64)
    base = _splitmix64(np.asarray([seed], dtype=np.int64).astype(np.uint64))
    with np.errstate(over="ignore"):
        return _splitmix64(base ^ (ids * np.uint64(SPLITMIX_GOLDEN)))


def _sampling_range(robot: Robot, config: TraversalConfig, device: wp.context.Devicelike) -> tuple[wp.array, wp.array]:
    lo, hi = robot.sampling_limits.T  # continuous joints: one turn, not +/-1e10
    lo, hi = (lo + config.margin).astype(np.float32), (hi - config.margin).astype(np.float32)
    return wp.array(lo, dtype=float, device=device), wp.array(hi, dtype=float, device=device)


def traversal_waypoints(
    robot: Robot, config: TraversalConfig, seed: int, traversal_ids, count: int, device: wp.context.Devicelike = "cpu"
) -> np.ndarray:
    """The first ``count`` waypoints ``(n, count, n_dof)`` float32 of each traversal, as the planner draws them
    (waypoint 0 is the start configuration)."""
    keys = traversal_keys(seed, traversal_ids)
    lo, hi = _sampling_range(robot, config, device)
    out = wp.empty((len(keys), count, robot.dof_count), dtype=float, device=device)
    launch_draw_waypoints(wp.array(keys, dtype=wp.uint64, device=device), lo, hi, out)
    return out.numpy()


def plan_traversals(
    robot: Robot,
    skin: Skin,
    points: np.ndarray,
    config: TraversalConfig,
    seed: int,
    traversal_ids,
    device: wp.context.Devicelike = "cpu",
    temporaries: list | None = None,
) -> tuple[wp.array, wp.array]:
    """Start configurations ``(n, n_dof)`` and target sequences ``(steps, n, n_tracked)`` (vec3, [m]) of traversals,
    as Warp arrays on ``device``: one planning thread per traversal (``kernels/traversal.py``), no host work.

    Traversal ``t``'s waypoints are drawn from its key (``traversal_keys(seed, t)``), uniformly within
    ``robot.sampling_limits`` shrunk by ``config.margin``. Each waypoint segment interpolates the joints linearly,
    so every target set is the morphology of a feasible configuration (straight lines in space for several MPs of
    one chain would not be). A segment is resampled so that the largest move of any tracked MP (``points``, skin
    indices) between consecutive targets is ``spacing``: the MPs' paths are measured on ``DENSE`` samples and
    targets are spaced evenly in the cumulative largest-MP move. A traversal's targets do not depend on the batch
    it is planned in.

    ``temporaries``: a list that receives the device arrays the planning kernel reads, for a caller whose stream
    does not wait for the legacy default stream (a freed Warp array goes back to the pool in that stream's order,
    so the pool could hand it out while the planning kernel, queued on the caller's stream, has yet to read it).
    """
    ids = np.asarray(traversal_ids, dtype=np.int64).reshape(-1)
    if ids.size == 0:
        raise ValueError("plan_traversals needs at least one traversal id")
    points = np.asarray(points, dtype=np.int64).reshape(-1)
    dev = wp.get_device(warp_device(device))
    link, local, _ = skin.subset(points).arrays(dev)
    lo, hi = _sampling_range(robot, config, dev)
    q_start = wp.empty((ids.size, robot.dof_count), dtype=float, device=dev)
    targets = wp.empty((config.steps, ids.size, points.size), dtype=wp.vec3, device=dev)
    keys = wp.array(traversal_keys(seed, ids), dtype=wp.uint64, device=dev)
    arrays = robot.arrays(dev)
    visits = None
    if config.clearance:  # host work (the clearance of the candidate waypoints and segments), then the plan
        visits = wp.array(clear_waypoint_index(robot, skin, config, seed, ids, dev), dtype=int, device=dev)
    launch_plan_traversals(
        arrays, link, local, lo, hi, keys, config.spacing, robot.body_count, q_start, targets, temporaries, visits
    )
    if temporaries is not None:
        temporaries.extend((link, local, lo, hi, keys) + (() if visits is None else (visits,)))
    return q_start, targets


def plan_traversal(
    robot: Robot, skin: Skin, points: np.ndarray, config: TraversalConfig, seed: int, traversal_id: int
) -> tuple[np.ndarray, np.ndarray]:
    """Start configuration ``(n_dof,)`` and target sequence ``(steps, n_tracked, 3)`` of one traversal (numpy)."""
    q_start, targets = plan_traversals(robot, skin, points, config, seed, [traversal_id])
    return q_start.numpy()[0], targets.numpy()[:, 0]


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


class TraversalRunner:
    """Runs rounds of ``n`` traversals one after another with one IK solver, step by step if asked.

    ``start(ids)`` plans a round (the planning kernel) and resets the solver; ``advance(k)`` tracks its next ``k``
    targets; ``result()`` is the finished round. A round's numbers are those of :func:`run_traversals` on the same
    ids, however the round is cut into ``advance`` calls and whatever ran before it (the solver is reset by
    ``start``). The recorded states go to ``slots`` buffers in turn, so a round can be recorded while the
    previous one's states are still being read (``slots=2``); each ``start`` reuses the oldest buffer.

    Everything is launched on Warp's current stream: the caller may give a round its own stream (as
    ``mgwarp.data.stream.OnTheFlyPairs`` does to make the next round while the current one trains).

    Args:
        robot, skin: The robot and its skin.
        n: Traversals per round.
        config: Traversal settings.
        seed: Seed of the traversals' randomness (with each traversal's id).
        device: Warp device.
        slots: Buffers of recorded states (1 or more).
    """

    def __init__(
        self,
        robot: Robot,
        skin: Skin,
        n: int,
        config: TraversalConfig,
        seed: int,
        device: wp.context.Devicelike = "cpu",
        slots: int = 1,
    ):
        if n < 1 or slots < 1:
            raise ValueError(f"need n >= 1 traversals and slots >= 1, got {n=}, {slots=}")
        self.robot, self.skin, self.n, self.config, self.seed = robot, skin, int(n), config, seed
        self.device = wp.get_device(warp_device(device))
        self.points = tracked_points(skin, config.tracked_regions)
        dev, steps, dof = self.device, config.steps, robot.dof_count
        self.solver = IKSolver(
            robot,
            skin,
            self.points,
            self.n,
            device=dev,
            damping=config.damping,
            max_step=config.max_step,
            hold_pinned=config.hold_pinned,
            error_damping=0.0,  # the constant damping of every recorded dataset; 2 mm steps start near the target
            clearance=config.clearance_objective(robot, skin),
        )
        self._records = [  # (q, tracking error) of a round
            (
                wp.empty((steps, self.n, dof), dtype=float, device=dev),
                wp.empty((steps, self.n), dtype=float, device=dev),
            )
            for _ in range(slots)
        ]
        self._starts = 0
        self._ids: np.ndarray | None = None
        self._targets: wp.array | None = None
        self._retired: tuple[wp.Event, list[wp.array]] | None = None
        self.step = 0  # tracked steps of the current round

    @property
    def steps_left(self) -> int:
        """Steps of the current round still to track (0 when it is finished or none was started)."""
        return 0 if self._ids is None else self.config.steps - self.step

    def start(self, traversal_ids) -> None:
        """Plan the round of ``traversal_ids`` (``n`` ids) and start the solver from its start configurations."""
        ids = np.asarray(traversal_ids, dtype=np.int64).reshape(-1)
        if ids.size != self.n:
            raise ValueError(f"a round of this runner has {self.n} traversals, got {ids.size} ids")
        self._release_retired()
        retired = [self._targets] if self._targets is not None else []  # last read by the previous round
        q_start, self._targets = plan_traversals(
            self.robot, self.skin, self.points, self.config, self.seed, ids, self.device, temporaries=retired
        )
        wp.copy(self.solver.q, q_start)  # drawn inside the joint limits: no clipping (and no host round trip)
        self.solver.retarget()
        retired.append(q_start)
        if self.device.is_cuda:  # kept until the stream has passed them (see _release_retired)
            self._retired = (wp.get_stream(self.device).record_event(), retired)
        self._ids, self.step = ids, 0
        self._slot = self._records[self._starts % len(self._records)]
        self._starts += 1

    def _release_retired(self) -> None:
        """Free the arrays the last ``start`` retired, once the stream has passed the event recorded after them.

        Warp frees an array on the legacy default stream, which a non-blocking stream (a round stream made by
        torch) does not wait for: dropped while the round's kernels were still queued, the memory could go to a
        new allocation (a batch's scratch) and be written under them. Those kernels are the previous round's
        planning and, for its targets, the round before's tracking: long done when the next round starts, so the
        wait is short."""
        if self._retired is not None:
            wp.synchronize_event(self._retired[0])
            self._retired = None

    def advance(self, steps: int | None = None) -> int:
        """Track the next ``steps`` targets of the round (default: all that are left); returns the steps left."""
        if self._ids is None:
            raise RuntimeError("no round started (call start first)")
        n, k, dof, s = self.n, len(self.points), self.robot.dof_count, self.solver
        q_record, err_record = self._slot
        end = self.config.steps if steps is None else min(self.config.steps, self.step + max(int(steps), 0))
        for t in range(self.step, end):
            wp.copy(s.targets, self._targets, src_offset=t * n * k, count=n * k)
            s.retarget()  # problems that met the last target must move again
            s.iterate(self.config.ik_iterations)
            wp.copy(q_record, s.q, dest_offset=t * n * dof, count=n * dof)
            wp.copy(err_record, s.error_max, dest_offset=t * n, count=n)
        self.step = end
        return self.steps_left

    def result(self) -> TraversalBatch:
        """The current round, once every step is tracked (its arrays are the slot's buffers, reused later)."""
        if self._ids is None or self.steps_left:
            raise RuntimeError(f"the round is not finished ({self.steps_left} steps left)")
        return TraversalBatch(self._ids, *self._slot)


def run_traversals(
    robot: Robot,
    skin: Skin,
    traversal_ids: np.ndarray,
    config: TraversalConfig,
    seed: int,
    device: wp.context.Devicelike = "cpu",
) -> TraversalBatch:
    """Run the given traversals in parallel and record every step (planned with FK on ``device`` too)."""
    ids = np.asarray(traversal_ids, dtype=np.int64).reshape(-1)
    runner = TraversalRunner(robot, skin, len(ids), config, seed, device)
    runner.start(ids)
    runner.advance()
    return runner.result()
