"""Push planner: target morphologies that move objects on the table with chosen body regions.

For every active push the planner picks a contact MP in the pushing region (the one whose outward normal best
faces the push direction), moves it over the objects to a point behind the object, and then pushes along the
line from the object to its target, re-aimed every control step from the object's measured pose. A second,
virtual point 5 cm inside the link behind the contact MP keeps the contact normal facing the push direction.

``Push.mode`` chooses how the region touches the object:

- ``"point"``: the contact MP alone, as above.
- ``"face"``: a flat face of the link (the MPs whose link-frame normal is the contact MP's) pushes flush: while
  pushing, every face MP is targeted onto the plane through the contact MP perpendicular to the pusher normal,
  which is the box face's normal turned towards the steered direction by at most ``face_turn``. A flat pusher
  turns the box with it instead of letting it spin about a point contact.
- ``"line"`` (a limb link such as a forearm): the side of the link pushes. Two virtual points on the link's
  long axis (a cylinder fitted to its MPs, ``LimbAxis``) keep the axis, seen from above, perpendicular to the
  steered push direction and centred on the box face; its height and tilt are free within the face (the arm's
  reach decides them), never so low that the link touches the table, and the arm's other MPs (wrist, hand) keep
  clear of the table top.

Face and line pushes steer at most ``flat_steer_angle`` off their push line. When both arms push, each arm's
configuration comes from its own IK solve (the solver scales every joint's step by the largest one, so in one
joint solve a slow arm would slow the other). Arms that are not pushing hold their hand and forearm still. The
planned configuration comes from the DLS IK solver; the target morphology is its FK, so ``Mg`` is always the
morphology of a feasible configuration.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..ik import IKSolver
from ..kinematics import Kinematics
from ..robot import Robot
from ..skin import Skin

APPROACH, PUSH, RETREAT, DONE = "approach", "push", "retreat", "done"
MODES = ("point", "face", "line")


@dataclass
class Push:
    """Move object ``obj`` to ``target`` (x, y) [m] by pushing it with body region ``region``."""

    obj: str
    target: tuple[float, float]
    region: str
    steer: float | None = None  # this push's steering gain (None: PlannerConfig.steer)
    mode: str = "point"  # "point", "face" or "line" (see the module docstring)
    phase: str = APPROACH
    contact_mp: int = -1  # the contact MP (line push: the side MP nearest the axis midpoint)
    contact_mps: list[int] = field(default_factory=list)  # the scored MPs: contact MP, face MPs or side MPs
    path: list[np.ndarray] = field(default_factory=list)  # remaining approach/retreat waypoints [m]
    desired: np.ndarray | None = None  # planned contact-MP (line push: axis-midpoint) position this step [m]
    direction: np.ndarray | None = None  # push direction fixed at the start (unit xy)
    aim: np.ndarray | None = None  # steered push direction of the latest push step (unit xy)
    waiting: int = 0  # control steps the planned configuration has lagged behind the desired point
    failed: bool = False  # given up: the desired contact point could not be reached


@dataclass
class PlannerConfig:
    """Speeds and clearances of the push planner (lengths in metres, per control step where marked)."""

    approach_step: float = 0.004  # per control step
    push_step: float = 0.001  # per control step
    lift: float = 0.10  # clearance above the tallest object when moving over objects
    standoff: float = 0.05  # start of a push, behind the object's face
    push_depth: float = 0.004  # planned penetration of the contact MP into the face (makes the push force)
    max_lead: float = 0.004  # how far the planned contact may run ahead of the object face
    tolerance: float = 0.005  # object position tolerance [m] that ends a push
    steer: float = 5.0  # extra gain on the sideways part of the push direction (0: aim straight at the target)
    clearance: float = 0.02  # arm MPs keep this far from objects they are not pushing [m]
    orientation_weight: float = 0.05  # weight of the virtual point that turns the contact normal to the push
    track_tolerance: float = 0.015  # approach waits while the planned MP is farther than this from its waypoint
    max_wait: int = 300  # control steps of waiting before a push is given up
    ik_iterations: int = 4
    joint_step: float = 0.005  # largest joint change per IK iteration [rad]
    damping: float = 5e-3
    rest_weight: float = 5e-5  # pull of the planned posture towards the start posture (away from limits)
    table_clearance: float | None = 0.005  # MP surfaces of line-pushing arms stay this far above the table [m]
    face_table_clearance: float | None = -0.01  # the same for face-pushing arms (< 0: the MP spheres may dip in)
    line_standoff: float = 0.03  # start of a line push, behind the object's face [m]
    flat_steer_angle: float = 0.2  # largest steering tilt of a face or line push from its push line [rad]
    line_side: float = 0.7  # a line push scores its link's MPs whose normal is within acos(0.7) of the push
    face_turn: float = 0.15  # a face push turns its flat pusher at most this far from the box face [rad]
    face_recentre: float = 0.05  # fraction of its sideways offset a face pusher slides back per step
    line_recentre: float = 0.2  # the same for a line pusher
    face_weight: float = 0.5  # IK weight of a face push's other face MPs while pushing (the contact MP: 1)
    face_normal: float = 0.95  # face push: MPs whose link-frame normal is within acos(0.95) of the contact MP's


def object_extent(kind: str, size: tuple, yaw: float, direction: np.ndarray) -> float:
    """Half-extent [m] of a box (full extents ``size``) or cylinder (radius, height) along a unit xy direction."""
    if kind == "cylinder":
        return float(size[0])
    c, s = np.cos(yaw), np.sin(yaw)
    ax, ay = np.array([c, s]), np.array([-s, c])
    return float(abs(direction @ ax) * size[0] / 2 + abs(direction @ ay) * size[1] / 2)


def _rotate(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate ``v`` ``(..., 3)`` by the unit quaternion ``quat`` (x, y, z, w)."""
    u, w = np.asarray(quat[:3], dtype=np.float64), float(quat[3])
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


@dataclass
class LimbAxis:
    """Long axis of a limb link from its MPs (link frame): midpoint, unit direction, radius and half-length [m]."""

    link: int
    centre: np.ndarray
    direction: np.ndarray
    radius: float
    half_length: float

    @classmethod
    def fit(cls, skin: Skin, region: str) -> LimbAxis:
        """Cylinder fitted to the region's MPs; the region must cover one elongated link (a capsule or cylinder).

        The axis is the direction most perpendicular to the normals of the MPs on the link's side (first guess:
        the principal axis of the positions), the radius and axis point the least-squares fit of ``p = c + R n``.
        """
        members = skin.region_indices(region)
        links = np.unique(skin.link[members])
        if links.size != 1:
            raise ValueError(f"a line push needs a region on one link; {region!r} covers links {links.tolist()}")
        if members.size < 6:
            raise ValueError(f"a line push needs at least 6 MPs in {region!r}, it has {members.size}")
        local = skin.local_position[members].astype(np.float64)
        normal = skin.local_normal[members].astype(np.float64)
        _, sv, vt = np.linalg.svd(local - local.mean(axis=0), full_matrices=False)
        if sv[0] < 1.2 * sv[1]:
            raise ValueError(f"region {region!r} is not elongated (MP spread {sv.round(3).tolist()}): no limb axis")
        u = vt[0]
        for limit in (0.5, 0.2, 0.05):  # the side MPs' normals are perpendicular to the axis
            side = np.abs(normal @ u) < limit
            if side.sum() < 4:
                break
            u = np.linalg.eigh(normal[side].T @ normal[side])[1][:, 0]
        side = np.abs(normal @ u) < 0.2
        e1 = np.linalg.svd(np.eye(3) - np.outer(u, u))[0][:, 0]
        e2 = np.cross(u, e1)
        basis = np.stack([e1, e2], axis=1)  # (3, 2): the plane perpendicular to the axis
        x, m = local[side] @ basis, normal[side] @ basis
        lhs = np.concatenate([np.tile(np.eye(2), (len(x), 1)), m.reshape(-1, 1)], axis=1)
        (c1, c2, radius), *_ = np.linalg.lstsq(lhs, x.reshape(-1), rcond=None)
        along = local @ u
        centre = basis @ np.array([c1, c2]) + u * (along.max() + along.min()) / 2
        return cls(int(links[0]), centre, u, float(radius), float(np.ptp(along) / 2))


def _yaw(quat: np.ndarray) -> float:
    x, y, z, w = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


class PushPlanner:
    """Stages of concurrent pushes; returns the planned configuration and target morphology each step.

    Args:
        robot, skin: The robot and its skin.
        objects: ``{name: (kind, size)}`` of every object on the table.
        stages: List of stages; each stage is a list of ``Push`` run at the same time.
        q0: Starting configuration ``(n_dof,)``.
        mp_radius: Radius of the MP contact spheres [m].
        config: Planner settings.
        table_top: Height of the table top [m] (default: the lowest object base at the first ``plan``).
    """

    def __init__(
        self,
        robot: Robot,
        skin: Skin,
        objects: dict[str, tuple[str, tuple]],
        stages: list[list[Push]],
        q0: np.ndarray,
        mp_radius: float = 0.01,
        config: PlannerConfig | None = None,
        table_top: float | None = None,
    ):
        self.robot, self.skin, self.objects, self.stages = robot, skin, objects, stages
        self.cfg = config or PlannerConfig()
        self.mp_radius = mp_radius
        self.table_top = table_top
        self.kin = Kinematics(robot, skin)
        self.q_plan = np.asarray(q0, dtype=np.float32).copy()
        self.q_rest = self.q_plan.copy()
        self.stage = 0
        self._solvers: dict[tuple, IKSolver] = {}
        self._axes: dict[str, LimbAxis] = {}
        self._joints: dict[tuple, dict[str, np.ndarray]] = {}
        for stage in stages:
            for push in stage:
                skin.region_indices(push.region)  # raises on unknown regions
                if push.obj not in objects:
                    raise KeyError(f"unknown object {push.obj!r}; objects are: {', '.join(objects)}")
                if push.mode not in MODES:
                    raise ValueError(f"push of {push.obj!r}: unknown mode {push.mode!r}; modes are {', '.join(MODES)}")
                if push.mode == "line" and push.region not in self._axes:
                    self._axes[push.region] = LimbAxis.fit(skin, push.region)

    # geometry ---------------------------------------------------------------------------------------------------
    def _face_point(self, push: Push, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Push direction (unit xy) and the point on the object's back face at its centre height.

        Once a push has started, the direction steers the object back onto the line from its start to the
        target: it aims at the target and tilts against the object's sideways offset from that line (at most
        45 degrees; a face or line push at most ``flat_steer_angle``: the object turns with its flat pusher).
        """
        kind, size = self.objects[push.obj]
        target = np.asarray(push.target, dtype=np.float64)
        delta = target - pose[:2]
        if push.direction is not None:
            n = np.array([-push.direction[1], push.direction[0]])
            along = max(delta @ push.direction, 0.02)
            steer = self.cfg.steer if push.steer is None else push.steer
            limit = along * (1.0 if push.mode == "point" else np.tan(self.cfg.flat_steer_angle))  # at most 45 deg
            side = np.clip((delta @ n) * (1.0 + steer), -limit, limit)
            delta = along * push.direction + side * n
        d = delta / max(np.linalg.norm(delta), 1e-9)
        half = object_extent(kind, size, _yaw(pose[3:]), d)
        return d, np.array([*(pose[:2] - d * half), pose[2]])

    def _push_frame(self, push: Push, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pusher normal (unit xy), the point it aims at (at the object's centre height) and the normal (unit xy)
        of the object's surface there.

        A point push, or any push of a cylinder: the steered direction and the face point of ``_face_point``. A
        face or line push of a box aims at the centre of the box face that faces the steered direction; a face
        pusher's normal is that face's, turned towards the steered direction by at most ``face_turn`` (a flat pusher
        turns the box with it), a line pusher's is the steered direction (its rounded side would only slew with
        the box).
        """
        d, face = self._face_point(push, pose)
        kind, size = self.objects[push.obj]
        if push.mode == "point" or kind != "box":
            return d, face, d
        yaw = _yaw(pose[3:])
        k = int(np.argmax([np.cos(yaw + j * np.pi / 2 - np.arctan2(d[1], d[0])) for j in range(4)]))
        heading = yaw + k * np.pi / 2
        nf = np.array([np.cos(heading), np.sin(heading)])
        limit = self.cfg.face_turn if push.mode == "face" else np.pi  # a line pusher holds the steered heading
        turn = np.clip(np.arctan2(nf[0] * d[1] - nf[1] * d[0], nf @ d), -limit, limit)
        n = np.array([np.cos(heading + turn), np.sin(heading + turn)])
        return n, np.array([*(pose[:2] - nf * size[k % 2] / 2), pose[2]]), nf

    def _half_height(self, name: str) -> float:
        kind, size = self.objects[name]
        return float(size[2] if kind == "box" else size[1]) / 2

    def _arm(self, region: str) -> str:
        return region.split("_", 1)[0]

    def _hold_points(self, busy_arms: set[str]) -> list[int]:
        """Hand and forearm MPs of the arms that are not pushing (held where they are)."""
        idx = []
        for arm in ("left", "right"):
            if arm in busy_arms:
                continue
            for region in (f"{arm}_hand", f"{arm}_forearm"):
                if region in self.skin.region_names:
                    members = self.skin.region_indices(region)
                    idx.append(int(members[np.argmax(np.linalg.norm(self.skin.local_position[members], axis=1))]))
        return idx

    def _choose_contact(self, push: Push, d: np.ndarray) -> int:
        members = self.skin.region_indices(push.region)
        _, normals = self.kin.points(self.q_plan, normals=True)
        d3 = np.array([d[0], d[1], 0.0])
        return int(members[np.argmax(normals[members] @ d3)])

    def _arm_points(self, arms: set[str]) -> list[int]:
        """MPs of every region of the given arms (candidates for obstacle clearance)."""
        regions = [i for i, name in enumerate(self.skin.region_names) if name.split("_", 1)[0] in arms]
        return np.flatnonzero(np.isin(self.skin.region, regions)).tolist()

    def _axis_points(self, q: np.ndarray, push: Push) -> tuple[np.ndarray, np.ndarray]:
        """World midpoint and unit direction of a line push's limb axis at configuration ``q``."""
        axis = self._axes[push.region]
        pose = self.kin.body_transforms(q)[axis.link].astype(np.float64)
        return pose[:3] + _rotate(pose[3:], axis.centre), _rotate(pose[3:], axis.direction)

    def _line_band(self, push: Push, pose: np.ndarray) -> tuple[float, float]:
        """Allowed height range [m] of a line push's axis: on the object's face, the link clear of the table."""
        axis, half_h = self._axes[push.region], self._half_height(push.obj)
        lift = axis.radius + self.mp_radius + (self.cfg.table_clearance or 0.0)
        low = pose[2] - half_h + lift
        return low, max(low, pose[2] + half_h - axis.radius / 2)

    def _line_targets(self, push: Push, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """IK targets of a line push's two axis points: the midpoint at ``desired``, and a point along the axis
        kept horizontal-ish and parallel to the face (its height follows the plan, so the arm may tilt it)."""
        axis = self._axes[push.region]
        centre, u = self._axis_points(q, push)
        d = push.direction if push.aim is None else push.aim
        t = np.array([-d[1], d[0], 0.0])
        t = t if u @ t >= 0 else -t
        reach = 0.6 * axis.half_length
        end = push.desired + reach * t
        end[2] = centre[2] + reach * u[2]
        return push.desired.astype(np.float64), end

    def _side_mps(self, push: Push, d: np.ndarray) -> list[int]:
        """MPs of a line push's link whose normal faces ``d`` (the ones that touch the face), nearest first."""
        members = self.skin.region_indices(push.region)
        points, normals = self.kin.points(self.q_plan, normals=True)
        d3 = np.array([d[0], d[1], 0.0])
        side = members[normals[members] @ d3 > self.cfg.line_side]
        if side.size == 0:
            side = members[[int(np.argmax(normals[members] @ d3))]]
        centre, _ = self._axis_points(self.q_plan, push)
        return side[np.argsort(np.linalg.norm(points[side] - centre, axis=1))].tolist()

    def _clearance_targets(
        self, points: np.ndarray, idx: list[int], active: list[Push], poses: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Push-out targets and weights for arm MPs inside the clearance zone of an object that arm is not pushing,
        and for the MPs of arms doing a line push (face push) lower than ``table_clearance``
        (``face_table_clearance``) above the table top, except the pushing link of a line push and the scored face
        MPs of a face push: the wrist and hand beyond a pushing forearm stay off the table, a flat pushing hand
        keeps its MP centres above the top (the defaults; holding it higher makes face pushes fail on some skins),
        and an arm doing a point push is left free (its hand may press into the table).

        Returns targets ``(len(idx), 3)`` and weights ``(len(idx),)`` (0: the MP is free).
        """
        targets, weights = points[idx].astype(np.float64), np.zeros(len(idx), dtype=np.float32)
        arm_of_point = np.array([self.skin.region_names[r].split("_", 1)[0] for r in self.skin.region[idx]])
        pushed_by = {p.obj: self._arm(p.region) for p in active}
        margin = self.cfg.clearance + self.mp_radius
        for name, (kind, size) in self.objects.items():
            pose = poses[name]
            yaw = _yaw(pose[3:])
            c, s_ = np.cos(yaw), np.sin(yaw)
            R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
            local = (targets - pose[:3]) @ R
            exempt = arm_of_point == pushed_by.get(name, "")  # an arm may touch the object it pushes
            if kind == "box":
                half = np.asarray(size, dtype=np.float64) / 2 + margin
                inside = np.all(np.abs(local) < half, axis=1) & ~exempt
                gap = half - np.abs(local)
                axis = np.argmin(gap, axis=1)
                out = local.copy()
                rows = np.flatnonzero(inside)
                out[rows, axis[rows]] = np.sign(local[rows, axis[rows]] + 1e-12) * half[axis[rows]]
            else:
                radius, half_h = size[0] + margin, size[1] / 2 + margin
                rho = np.linalg.norm(local[:, :2], axis=1)
                inside = (rho < radius) & (np.abs(local[:, 2]) < half_h) & ~exempt
                out = local.copy()
                side = (radius - rho) < (half_h - np.abs(local[:, 2]))
                scale = radius / np.maximum(rho, 1e-9)
                out[inside & side, :2] *= scale[inside & side, None]
                top = inside & ~side
                out[top, 2] = np.sign(local[top, 2] + 1e-12) * half_h
            rows = np.flatnonzero(inside)
            targets[rows] = out[rows] @ R.T + pose[:3]
            weights[rows] = 1.0
        clearance = {"line": self.cfg.table_clearance, "face": self.cfg.face_table_clearance}
        floors = {}  # arm -> lowest MP centre height [m]; a line push's clearance wins over a face push's
        for p in sorted(active, key=lambda p: p.mode == "line"):
            if clearance.get(p.mode) is not None and self.table_top is not None:
                floors[self._arm(p.region)] = self.table_top + self.mp_radius + clearance[p.mode]
        if floors:
            # a line pusher's link and a face pusher's scored face MPs may touch the table; a point pusher's arm too
            lines = [self.skin.region_names.index(p.region) for p in active if p.mode == "line"]
            faces = [mp for p in active if p.mode == "face" for mp in p.contact_mps]
            floor = np.array([floors.get(a, -np.inf) for a in arm_of_point])
            low = (targets[:, 2] < floor) & ~np.isin(self.skin.region[idx], lines) & ~np.isin(idx, faces)
            targets[low, 2] = floor[low]
            weights[low] = 1.0
        return targets.astype(np.float32), weights

    # planning ---------------------------------------------------------------------------------------------------
    def active(self) -> list[Push]:
        return [] if self.stage >= len(self.stages) else [p for p in self.stages[self.stage] if p.phase != DONE]

    @property
    def finished(self) -> bool:
        return self.stage >= len(self.stages)

    def _start(self, push: Push, poses: dict[str, np.ndarray], mp_pos: np.ndarray) -> None:
        pose = poses[push.obj]
        d, face, _ = self._push_frame(push, pose)
        push.direction = d
        top = max(poses[o][2] + self._half_height(o) for o in self.objects)
        z_lift = top + self.cfg.lift
        if push.mode == "line":
            axis = self._axes[push.region]
            start, _ = self._axis_points(self.q_plan, push)
            push.contact_mps = self._side_mps(push, d)
            push.contact_mp = push.contact_mps[0]
            behind = self.cfg.line_standoff + axis.radius + self.mp_radius
            pre = face - np.array([*d, 0.0]) * behind
            pre[2] = self._line_band(push, pose)[1]
        else:
            push.contact_mp = self._choose_contact(push, d)
            push.contact_mps = [push.contact_mp]
            if push.mode == "face":
                members = self.skin.region_indices(push.region)
                normals = self.skin.local_normal
                same = members[normals[members] @ normals[push.contact_mp] > self.cfg.face_normal]
                push.contact_mps += [int(i) for i in same if i != push.contact_mp]
            start = mp_pos[push.contact_mp].astype(np.float64)
            pre = face - np.array([*d, 0.0]) * (self.cfg.standoff + self.mp_radius)
        push.path = [np.array([*start[:2], z_lift]), np.array([*pre[:2], z_lift]), pre]
        push.desired = start

    def _face_targets(self, push: Push, mp_pos: np.ndarray) -> list[np.ndarray]:
        """Targets of a face push's other face MPs: where they are relative to the contact MP, flattened onto the
        plane through ``desired`` perpendicular to the push direction."""
        d = push.direction if push.aim is None else push.aim
        d3 = np.array([d[0], d[1], 0.0])
        offsets = mp_pos[push.contact_mps[1:]] - mp_pos[push.contact_mp]
        return [push.desired + o - (o @ d3) * d3 for o in offsets.astype(np.float64)]

    def _advance(self, push: Push, poses: dict[str, np.ndarray], planned: np.ndarray) -> None:
        """Move ``push.desired`` one control step on; ``planned`` is where the plan has the pushing point now."""
        cfg = self.cfg
        if push.phase in (APPROACH, RETREAT):
            if np.linalg.norm(planned - push.desired) > cfg.track_tolerance:
                push.waiting += 1  # the IK has not caught up with the path: wait, or give up
                if push.waiting > cfg.max_wait:
                    push.phase, push.failed = DONE, push.phase == APPROACH
                return
            push.waiting = 0
            step = cfg.approach_step
            while push.path and step > 0:
                to = push.path[0] - push.desired
                dist = np.linalg.norm(to)
                if dist <= step:
                    push.desired = push.path.pop(0)
                    step -= dist
                else:
                    push.desired = push.desired + to / dist * step
                    step = 0
            if not push.path:
                push.phase = PUSH if push.phase == APPROACH else DONE
            return
        if np.linalg.norm(planned - push.desired) > 2 * cfg.track_tolerance:
            push.waiting += 1  # the arm cannot follow the push (limits, reach): give up after max_wait steps
            if push.waiting > cfg.max_wait:
                push.phase, push.failed = DONE, True
                return
        else:
            push.waiting = 0
        pose = poses[push.obj]
        d, face, nf = self._push_frame(push, pose)
        push.aim = d
        to_target = np.asarray(push.target) - pose[:2]
        remaining = to_target @ push.direction
        aim = to_target @ push.direction / max(np.linalg.norm(to_target), 1e-9)
        if remaining < cfg.tolerance or aim < 0.3:  # there, or passed it along the push line
            if push.mode != "point":
                push.desired = np.asarray(planned, dtype=np.float64).copy()  # retreat from where the plan is
            back = push.desired - np.array([*push.direction, 0.0]) * cfg.standoff
            push.path = [back, back + np.array([0.0, 0.0, cfg.lift])]
            push.phase = RETREAT
            return
        d3 = np.array([*d, 0.0])
        offset = self.mp_radius - cfg.push_depth  # MP centre touching the face, slightly in
        if push.mode == "line":
            offset += self._axes[push.region].radius  # the axis is one link radius further back
        contact = face - np.array([*nf, 0.0]) * offset  # on the object's normal through the face point
        along = (push.desired - contact) @ d3
        lateral = (push.desired - contact) - along * d3
        along = min(along + cfg.push_step, cfg.max_lead)
        recentre = {"point": 0.5, "face": cfg.face_recentre, "line": cfg.line_recentre}[push.mode]
        push.desired = contact + along * d3 + recentre * lateral  # re-aim at the face centre
        if push.mode == "line":  # the axis height is free on the face (the arm's reach decides it)
            push.desired[2] = np.clip(planned[2], *self._line_band(push, pose))
            push.contact_mps = self._side_mps(push, d)
            push.contact_mp = push.contact_mps[0]

    def _solver(
        self, contacts: list[int], extras: list[int], hold: list[int], avoid: list[int], lines: list[str]
    ) -> IKSolver:
        """IK on: contact MPs, other face MPs, held MPs, clearance MPs, a virtual point behind each contact MP (its
        normal), and two virtual axis points per line push (midpoint, a point along the axis)."""
        key = (tuple(contacts), tuple(extras), tuple(hold), tuple(avoid), tuple(lines))
        if key not in self._solvers:
            s = self.skin
            idx = np.array(contacts + extras + hold + avoid, dtype=np.int64)
            axes = [self._axes[r] for r in lines]
            link = [s.link[idx], s.link[contacts]] + [np.array([a.link, a.link]) for a in axes]
            local = [s.local_position[idx], s.local_position[contacts] - 0.05 * s.local_normal[contacts]]
            local += [np.array([a.centre, a.centre + 0.6 * a.half_length * a.direction]) for a in axes]
            normal = [s.local_normal[idx], s.local_normal[contacts]] + [np.zeros((2, 3)) for _ in axes]
            n = len(idx) + len(contacts) + 2 * len(axes)
            control_skin = Skin(
                link=np.concatenate(link).astype(np.int32),
                local_position=np.concatenate(local).astype(np.float32),
                local_normal=np.concatenate(normal).astype(np.float32),
                region=np.zeros(n, dtype=np.int32),
                region_names=["control"],
                ids=np.arange(n),
                link_names=s.link_names,
                robot_fingerprint=s.robot_fingerprint,
                spacing=s.spacing,
                seed=s.seed,
            )
            solver = IKSolver(
                self.robot,
                control_skin,
                np.arange(n),
                1,
                damping=self.cfg.damping,
                max_step=self.cfg.joint_step,
                rest_weight=self.cfg.rest_weight,
                error_damping=0.0,  # steps along a planned path: the constant damping the plans were tuned with
            )
            solver.set_rest(self.q_rest[None])
            self._solvers[key] = solver
        return self._solvers[key]

    def _arm_joints(self, arms: set[str]) -> dict[str, np.ndarray]:
        """Joints (indices into ``q``) that move each arm's MPs; empty when two arms share a joint."""
        key = tuple(sorted(arms))
        if key not in self._joints:
            moving = {}
            for arm in key:
                jac = np.abs(np.asarray(self.kin.jacobians(self.q_rest, self._arm_points({arm}))[1]))
                moving[arm] = np.flatnonzero(jac.reshape(-1, self.robot.dof_count).sum(axis=0) > 0)
            counts = np.bincount(np.concatenate(list(moving.values())), minlength=self.robot.dof_count)
            self._joints[key] = {} if counts.max(initial=0) > 1 else moving
        return self._joints[key]

    def _solve(
        self,
        group: list[Push],
        hold: list[int],
        poses: dict[str, np.ndarray],
        mp_pos: np.ndarray,
        still: np.ndarray | None = None,
    ) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """Plan the next configuration for one group of pushes (and the held MPs); returns it and the scored
        contact points of its point and face pushes in their push phase. Joints ``still`` have their rest at the
        current plan (no pull: the solver scales its whole step by the largest joint change)."""
        points = [p for p in group if p.mode != "line"]
        lines = [p for p in group if p.mode == "line"]
        contacts = [p.contact_mp for p in points]
        extras = [mp for p in points for mp in p.contact_mps[1:]]
        avoid = self._arm_points({self._arm(p.region) for p in group})
        solver = self._solver(contacts, extras, hold, avoid, [p.region for p in lines])
        clear_targets, clear_weights = self._clearance_targets(mp_pos, avoid, group, poses)
        face = [x for p in points for x in self._face_targets(p, mp_pos)]
        want = [p.desired for p in points] + face + [mp_pos[h] for h in hold]
        normal_dir = [p.desired - 0.05 * np.array([*self._push_frame(p, poses[p.obj])[0], 0.0]) for p in points]
        line_targets = [x for p in lines for x in self._line_targets(p, self.q_plan)]
        targets = np.concatenate(
            [np.array(want).reshape(-1, 3), clear_targets, np.array(normal_dir).reshape(-1, 3)]
            + [np.array(line_targets).reshape(-1, 3)]
        ).astype(np.float32)[None]
        weights = np.ones(targets.shape[:2], dtype=np.float32)
        n_want, n_avoid = len(want), len(avoid)
        face_w = [self.cfg.face_weight if p.phase == PUSH else self.cfg.orientation_weight for p in points]
        face_w = np.repeat(face_w, [len(p.contact_mps) - 1 for p in points])  # firm only while pushing
        weights[0, len(points) : len(points) + len(face)] = face_w
        weights[0, n_want : n_want + n_avoid] = clear_weights
        weights[0, n_want + n_avoid : n_want + n_avoid + len(points)] = self.cfg.orientation_weight  # a hint
        for i, p in enumerate(lines):  # a retreating limb may turn as it likes
            if p.phase == RETREAT:
                weights[0, targets.shape[1] - 2 * len(lines) + 2 * i + 1] = 0.0
        rest = self.q_rest.copy()
        if still is not None:
            rest[still] = self.q_plan[still]
        solver.set_rest(rest[None])
        res = solver.solve(self.q_plan[None], targets, weights=weights, iterations=self.cfg.ik_iterations)
        scored = dict(zip(contacts + extras, [p.desired for p in points] + face, strict=True))
        planned = {mp: scored[mp].astype(np.float32) for p in points if p.phase == PUSH for mp in p.contact_mps}
        return res.q[0], planned

    def plan(self, poses: dict[str, np.ndarray]) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """Advance every active push by one control step.

        Args:
            poses: Current object poses ``{name: (7,)}`` (px, py, pz, qx, qy, qz, qw).

        Returns:
            The planned configuration ``(n_dof,)`` and the planned contact points ``{MP index: (3,)}`` of pushes in
            their push phase (the points whose tracking the contact-point error measures: the contact MP, every
            face MP of a face push, every side MP of a line push).
        """
        if self.table_top is None and poses:
            self.table_top = min(float(poses[o][2]) - self._half_height(o) for o in self.objects)
        while not self.finished and not self.active():
            self.stage += 1
        if self.finished:
            return self.q_plan.copy(), {}
        mp_pos = self.kin.points(self.q_plan)
        for push in self.active():
            if push.contact_mp < 0:
                self._start(push, poses, mp_pos)
            at = self._axis_points(self.q_plan, push)[0] if push.mode == "line" else mp_pos[push.contact_mp]
            self._advance(push, poses, at)
        active = [p for p in self.active() if p.desired is not None]
        busy = {self._arm(p.region) for p in active}
        planned: dict[int, np.ndarray] = {}
        groups = [[p for p in active if self._arm(p.region) == arm] for arm in sorted(busy)]
        if len(groups) > 1 and not self._arm_joints(busy):
            groups = [active]  # the arms share joints: one solve
        q_next = self.q_plan.copy()
        hold = self._hold_points(busy)  # none when every arm pushes
        for group in groups:
            if len(groups) == 1:
                q_next, scored = self._solve(group, hold, poses, mp_pos)
            else:  # each busy arm moves only its own joints
                joints = self._arm_joints(busy)[self._arm(group[0].region)]
                q_group, scored = self._solve(group, hold, poses, mp_pos, np.setdiff1d(np.arange(len(q_next)), joints))
                q_next[joints] = q_group[joints]
            planned.update(scored)
        self.q_plan = q_next
        lines = [p for p in active if p.mode == "line" and p.phase == PUSH]
        if lines:
            mg = self.kin.points(self.q_plan)
            planned.update({mp: mg[mp] for p in lines for mp in p.contact_mps})
        return self.q_plan.copy(), planned
