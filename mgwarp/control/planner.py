"""Push planner, batched over worlds: target morphologies that move objects on the table with chosen body regions.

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

A push ends when its object is there (within ``tolerance`` along the push line, or past its target), or when it
is stuck: its object has not come ``stall_progress`` closer to the target in ``stall_steps`` steps (a contact that
presses without lagging, as when the arm cannot follow the object further, would otherwise press on until the
run's step limit). It then retreats (a retreat that cannot follow its path counts as done after
``retreat_wait``), and a push that left its object farther than ``repush_tolerance`` from the target starts
again from the object's pose then, up to ``max_repushes`` times.

Face and line pushes steer at most ``flat_steer_angle`` off their push line. When two arms push, each arm's
configuration comes from its own IK problem (the solver scales every joint's step by the largest one, so in one
joint solve a slow arm would slow the other). Arms that are not pushing hold their hand and forearm still. The
planned configuration comes from the DLS IK solver; the target morphology is its FK, so ``Mg`` is always the
morphology of a feasible configuration.

Batched: every world plans from its own object poses. Each push's state (phase, contact MP, desired contact
point, approach path, waiting count) is a tensor with a leading world axis; a step is a fixed sequence of torch
operations and Warp launches on the planner's device, with no host synchronisation (so it can be captured in a
CUDA graph), and the IK problems of all worlds are one batched solve. A world's IK problem holds a slot for every
point the task could target (each push's contact, face, normal and axis points, the held points, the arm MPs
that keep clear of objects); the slots a world does not use this step have weight 0.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from ..collision import ClearanceObjective, Table, self_contact_pairs
from ..devices import warp_device
from ..ik import IKSolver
from ..kernels.fk import launch_skin_points
from ..robot import Robot
from ..skin import Skin
from .pushes import (
    APPROACH,
    DONE,
    MODES,
    PUSH,
    RETREAT,
    LimbAxis,
    PlannerConfig,
    Push,
    dot,
    object_extent,
    quat_rotate,
    quat_yaw,
    where_left,
    xy0,
)


class _PushInfo:
    """What the planner knows of one push before it starts: its object, arm, region members and slots."""

    def __init__(self, index: int, push: Push, stage: int, planner: PushPlanner):
        skin = planner.skin
        self.index, self.push, self.stage = index, push, stage
        self.mode = push.mode
        self.obj = planner.object_names.index(push.obj)
        self.kind, self.size = planner.object_kinds[self.obj], planner.object_sizes[self.obj]
        self.round = self.kind == "cylinder"
        self.target = torch.tensor(push.target, dtype=torch.float64, device=planner.torch_device)
        self.steer = planner.cfg.steer if push.steer is None else float(push.steer)
        self.arm = push.region.split("_", 1)[0]
        self.members = skin.region_indices(push.region)
        self.members_t = torch.as_tensor(self.members, device=planner.torch_device)
        self.axis = LimbAxis.fit(skin, push.region) if self.mode == "line" else None
        self.face_table = None
        if self.mode == "face":  # the face MPs of each candidate contact MP, in member order (-1: padding)
            normals = skin.local_normal[self.members]
            rows = []
            for m in self.members:
                same = self.members[normals @ skin.local_normal[m] > planner.cfg.face_normal]
                rows.append([int(j) for j in same if j != m])
            width = max(1, max(len(r) for r in rows))
            table = np.full((len(rows), width), -1, dtype=np.int64)
            for i, r in enumerate(rows):
                table[i, : len(r)] = r
            self.face_table = torch.as_tensor(table, device=planner.torch_device)
        self.n_extra = 0 if self.face_table is None else self.face_table.shape[1]
        # slots, set by the planner's layout
        self.contact_slot = self.extra_slot = self.normal_slot = self.line_slot = -1


class PushPlanner:
    """Stages of concurrent pushes for ``n_worlds`` worlds at once: the planned configuration of every world, each
    step, from that world's object poses.

    Args:
        robot, skin: The robot and its skin.
        objects: ``{name: (kind, size)}`` of every object, in the order of the poses ``plan`` gets.
        stages: List of stages; each stage is a list of ``Push`` run at the same time (the same in every world).
        q0: Starting configuration ``(n_dof,)`` or ``(n_worlds, n_dof)``; it is also each world's rest posture.
        n_worlds: Number of worlds.
        mp_radius: Radius of the MP contact spheres [m].
        config: Planner settings.
        table_top: Height of the table top [m] (default: the lowest object base at the first ``plan``).
        device: Warp/torch device of the planner's tensors and IK.
        pairs: The link pairs the plan keeps apart with ``config.avoidance`` (default:
            ``mgwarp.collision.self_contact_pairs`` at world 0's ``q0``, spheres of ``mp_radius``).
        table: The table the plan keeps clear of with ``config.avoidance`` (a ``mgwarp.collision.Table``; default:
            the scene's default table at ``table_top``; none when ``table_top`` is None).

    Attributes:
        q_plan: ``(n_worlds, n_dof)`` float32 planned configuration (torch).
        mg: ``(n_worlds, n_points, 3)`` float32 target morphology, the FK of ``q_plan`` (torch).
        finished: ``(n_worlds,)`` bool, every stage done (torch).
        scored: ``(n_worlds, n_scored)`` int64, the MPs whose tracking the contact-point error measures this step
            (pushes in their push phase: the contact MP and the face MPs of a face push, the side MPs of a line
            push), -1 where none.
    """

    def __init__(
        self,
        robot: Robot,
        skin: Skin,
        objects: dict[str, tuple[str, tuple]],
        stages: list[list[Push]],
        q0,
        n_worlds: int = 1,
        mp_radius: float = 0.01,
        config: PlannerConfig | None = None,
        table_top: float | None = None,
        device: wp.context.Devicelike = "cpu",
        pairs=None,
        table=None,
    ):
        if int(n_worlds) < 1:
            raise ValueError(f"n_worlds must be >= 1, got {n_worlds}")
        skin.check_robot(robot)
        self.robot, self.skin, self.stages = robot, skin, stages
        self.n_worlds = E = int(n_worlds)
        self.cfg = config or PlannerConfig()
        self.mp_radius = float(mp_radius)
        if table_top is None and table is not None:
            table_top = table.top
        self._clearance_objective = self._objective(q0, pairs, table, table_top) if self.cfg.avoidance else None
        self.device = warp_device(device)
        self.torch_device = wp.device_to_torch(self.device)
        self.object_names = list(objects)
        self.object_kinds = [objects[n][0] for n in self.object_names]
        self.object_sizes = [tuple(float(v) for v in objects[n][1]) for n in self.object_names]
        self._table_top = None if table_top is None else float(table_top)
        tdev, f64 = self.torch_device, torch.float64
        self._consts: dict = {}
        self._half_height = [
            s[2] / 2 if k == "box" else s[1] / 2 for k, s in zip(self.object_kinds, self.object_sizes, strict=True)
        ]
        self._half_heights = torch.tensor(
            self._half_height,
            dtype=f64,
            device=tdev,
        )
        pushes = []
        for s, stage in enumerate(stages):
            for push in stage:
                skin.region_indices(push.region)  # raises on unknown regions
                if push.obj not in objects:
                    raise KeyError(f"unknown object {push.obj!r}; objects are: {', '.join(objects)}")
                if push.mode not in MODES:
                    raise ValueError(f"push of {push.obj!r}: unknown mode {push.mode!r}; modes are {', '.join(MODES)}")
                pushes.append(_PushInfo(len(pushes), push, s, self))
        self.pushes = pushes
        self.n_stages = len(stages)
        self._push_stage = torch.tensor([p.stage for p in pushes], dtype=torch.int64, device=tdev)
        self._skin_local = torch.as_tensor(skin.local_position, dtype=torch.float32, device=tdev)
        self._skin_normal = torch.as_tensor(skin.local_normal, dtype=torch.float32, device=tdev)
        self._skin_link = torch.as_tensor(skin.link, dtype=torch.int64, device=tdev)
        self._arms_and_joints()
        self._layout()
        # device buffers of the FK
        self._robot = robot.arrays(self.device)
        self._point_link, self._point_local, self._point_normal = skin.arrays(self.device)
        self._q_wp = wp.zeros((E, robot.dof_count), dtype=float, device=self.device)
        self._body_q = wp.zeros((E, robot.body_count), dtype=wp.transform, device=self.device)
        self._points_wp = wp.zeros((E, skin.n_points), dtype=wp.vec3, device=self.device)
        self._normals_wp = wp.zeros((E, skin.n_points), dtype=wp.vec3, device=self.device)
        self._q_t = wp.to_torch(self._q_wp)
        self._body_t = wp.to_torch(self._body_q)
        self.mg = wp.to_torch(self._points_wp)
        self._normals_t = wp.to_torch(self._normals_wp)
        self.reset(q0)

    def _objective(self, q0, pairs, table, table_top):
        """The planner IK's ``ClearanceObjective`` (self and table terms over the whole skin)."""
        cfg = self.cfg
        if pairs is None:
            q_start = np.asarray(q0, dtype=np.float32).reshape(-1, self.robot.dof_count)[0]
            pairs = self_contact_pairs(self.robot, self.skin, radius=self.mp_radius, q_start=q_start)
        if table is None and table_top is not None:
            table = Table(top=float(table_top))
        return ClearanceObjective(
            pairs,
            table=table,
            radius=self.mp_radius,
            self_margin=cfg.self_margin,
            table_clearance=cfg.table_gap,
            self_weight=cfg.self_weight,
            table_weight=cfg.table_weight,
            skin=self.skin,
        )

    # static structure -------------------------------------------------------------------------------------------
    def _arms_and_joints(self) -> None:
        """The arms that push (region-name prefixes), the MPs of each, their held points and the joints that move
        them; whether the arms' IK problems can be solved apart (no joint moves two pushing arms)."""
        skin = self.skin
        self.arms = sorted({p.arm for p in self.pushes})
        prefix = np.array([name.split("_", 1)[0] for name in skin.region_names])
        self._arm_of_mp = prefix[skin.region]  # (n_points,) arm name of every MP
        hold = []  # (mp, arm): the hand's and forearm's farthest MP of every arm, as they stand
        for arm in ("left", "right"):
            for region in (f"{arm}_hand", f"{arm}_forearm"):
                if region in skin.region_names:
                    members = skin.region_indices(region)
                    hold.append((int(members[np.argmax(np.linalg.norm(skin.local_position[members], axis=1))]), arm))
        self._hold = hold
        self._avoid = np.flatnonzero(np.isin(self._arm_of_mp, self.arms))  # MPs that keep clear of objects
        joints, used = {}, np.zeros(self.robot.dof_count, dtype=np.int64)
        mask = self.robot.body_dof_mask  # (body_count, n_dof): dofs that move each body
        for arm in self.arms:
            bodies = np.unique(skin.link[self._arm_of_mp == arm])
            joints[arm] = np.flatnonzero(mask[bodies].any(axis=0))
            used[joints[arm]] += 1
        # a Python bool, not numpy's (a compiled plan branches on it: torch.compile traces numpy values as tensors)
        self._split = bool(len(self.arms) > 1 and used.max(initial=0) <= 1)
        self.n_copies = len(self.arms) if self._split else 1
        tdev = self.torch_device
        self._arm_joint_mask = torch.zeros((len(self.arms), self.robot.dof_count), dtype=torch.bool, device=tdev)
        for a, arm in enumerate(self.arms):
            self._arm_joint_mask[a, joints[arm]] = True

    def _layout(self) -> None:
        """Slots of the batched IK problem: contacts, face MPs, held MPs, clearance MPs, normal points, axis points
        (the order of the targets the single-world planner gave its solver)."""
        pts = [p for p in self.pushes if p.mode != "line"]
        lines = [p for p in self.pushes if p.mode == "line"]
        k = 0
        for p in pts:
            p.contact_slot, k = k, k + 1
        for p in pts:
            p.extra_slot, k = k, k + p.n_extra
        self._hold_slot, k = k, k + len(self._hold)
        self._avoid_slot, k = k, k + len(self._avoid)
        for p in pts:
            p.normal_slot, k = k, k + 1
        for p in lines:
            p.line_slot, k = k, k + 2
        self.n_slots = k
        self._point_pushes, self._line_pushes = pts, lines
        skin, tdev = self.skin, self.torch_device
        # slot bodies and offsets of the points that do not change per world; the rest are set every step
        body = np.zeros(k, dtype=np.int32)
        local = np.zeros((k, 3), dtype=np.float32)
        for p in pts:
            m0 = p.members[0]
            body[[p.contact_slot, p.normal_slot]] = skin.link[m0]
            body[p.extra_slot : p.extra_slot + p.n_extra] = skin.link[m0]
        hold = np.array([h for h, _ in self._hold], dtype=np.int64)
        body[self._hold_slot : self._hold_slot + len(hold)] = skin.link[hold]
        local[self._hold_slot : self._hold_slot + len(hold)] = skin.local_position[hold]
        body[self._avoid_slot : self._avoid_slot + len(self._avoid)] = skin.link[self._avoid]
        local[self._avoid_slot : self._avoid_slot + len(self._avoid)] = skin.local_position[self._avoid]
        for p in lines:
            a = p.axis
            body[p.line_slot : p.line_slot + 2] = a.link
            local[p.line_slot] = a.centre
            local[p.line_slot + 1] = a.centre + 0.6 * a.half_length * a.direction
        self._slot_body = torch.as_tensor(body, dtype=torch.int64, device=tdev)
        self._slot_local = torch.as_tensor(local, dtype=torch.float32, device=tdev)
        self._hold_mp = torch.as_tensor(hold, device=tdev)
        self._hold_arm = torch.tensor(
            [self.arms.index(a) if a in self.arms else -1 for _, a in self._hold], device=tdev
        )
        self._avoid_mp = torch.as_tensor(self._avoid, device=tdev)
        self._avoid_arm = torch.as_tensor(
            [self.arms.index(a) for a in self._arm_of_mp[self._avoid]], dtype=torch.int64, device=tdev
        )
        self._avoid_region = torch.as_tensor(skin.region[self._avoid], dtype=torch.int64, device=tdev)
        # scored MPs: a point push scores its contact MP, a face push also its face MPs, a line push its side MPs
        widths = [len(p.members) if p.mode == "line" else 1 + p.n_extra for p in self.pushes]
        self._score_start = [0, *np.cumsum(widths).tolist()]  # Python ints (a compiled step slices with them)
        self.n_scored = int(self._score_start[-1])
        # one IK problem per (world, copy): a copy per pushing arm when the arms are solved apart
        solver_skin = Skin(
            link=body,
            local_position=local,
            local_normal=np.zeros((k, 3), dtype=np.float32),
            region=np.zeros(k, dtype=np.int32),
            region_names=["control"],
            ids=np.arange(k),
            link_names=skin.link_names,
            robot_fingerprint=skin.robot_fingerprint,
            spacing=skin.spacing,
            seed=skin.seed,
        )
        cfg = self.cfg
        self.solver = IKSolver(
            self.robot,
            solver_skin,
            np.arange(k),
            self.n_worlds * self.n_copies,
            device=self.device,
            damping=cfg.damping,
            max_step=cfg.joint_step,
            rest_weight=cfg.rest_weight,
            error_damping=0.0,  # steps along a planned path: the constant damping the plans were tuned with
            points_per_problem=True,
            capture=not wp.get_device(self.device).is_cuda,  # on CUDA a caller may capture the whole step
            clearance=self._clearance_objective,
        )
        s = self.solver
        self._ik_targets = wp.to_torch(s.targets).view(self.n_worlds, self.n_copies, k, 3)
        self._ik_weights = wp.to_torch(s.weights).view(self.n_worlds, self.n_copies, k)
        self._ik_q = wp.to_torch(s.q).view(self.n_worlds, self.n_copies, -1)
        self._ik_best = wp.to_torch(s.best_q).view(self.n_worlds, self.n_copies, -1)
        self._ik_rest = wp.to_torch(s.rest_q).view(self.n_worlds, self.n_copies, -1)
        self._ik_rest_weight = wp.to_torch(s.rest_weights).view(self.n_worlds, self.n_copies)
        self._ik_body = wp.to_torch(s.target_body).view(self.n_worlds, self.n_copies, k)
        self._ik_local = wp.to_torch(s.target_local).view(self.n_worlds, self.n_copies, k, 3)
        self._ik_body.copy_(self._slot_body.to(torch.int32))
        self._ik_local.copy_(self._slot_local)
        self._lower = torch.as_tensor(self.robot.joint_limits[:, 0], dtype=torch.float32, device=tdev)
        self._upper = torch.as_tensor(self.robot.joint_limits[:, 1], dtype=torch.float32, device=tdev)

    # state ------------------------------------------------------------------------------------------------------
    def reset(self, q0) -> None:
        """Every world back to the first stage at ``q0`` ``(n_dof,)`` or ``(n_worlds, n_dof)`` (its rest posture)."""
        E, P, n = self.n_worlds, len(self.pushes), self.robot.dof_count
        tdev, f64 = self.torch_device, torch.float64
        q0 = torch.as_tensor(q0, dtype=torch.float32).to(tdev)
        if q0.shape == (n,):
            q0 = q0.expand(E, n)
        if tuple(q0.shape) != (E, n) or not bool(torch.isfinite(q0).all()):
            raise ValueError(f"q0 must be a finite ({n},) or ({E}, {n}) configuration, got {tuple(q0.shape)}")
        fresh = {
            "q_rest": q0.clone(),
            "stage": torch.zeros(E, dtype=torch.int64, device=tdev),
            "phase": torch.full((E, P), APPROACH, dtype=torch.int64, device=tdev),
            "started": torch.zeros((E, P), dtype=torch.bool, device=tdev),
            "failed": torch.zeros((E, P), dtype=torch.bool, device=tdev),
            "waiting": torch.zeros((E, P), dtype=torch.int64, device=tdev),
            "contact": torch.zeros((E, P), dtype=torch.int64, device=tdev),  # member index of the contact MP
            "desired": torch.zeros((E, P, 3), dtype=f64, device=tdev),
            "direction": torch.zeros((E, P, 2), dtype=f64, device=tdev),
            "aim": torch.zeros((E, P, 2), dtype=f64, device=tdev),
            "has_aim": torch.zeros((E, P), dtype=torch.bool, device=tdev),
            "path": torch.zeros((E, P, 3, 3), dtype=f64, device=tdev),  # waypoints path[path_at:path_end]
            "path_at": torch.zeros((E, P), dtype=torch.int64, device=tdev),
            "path_end": torch.zeros((E, P), dtype=torch.int64, device=tdev),
            # line pushes: which members touch the face
            "side": torch.zeros(
                (E, P, max((len(p.members) for p in self.pushes), default=1)), dtype=torch.bool, device=tdev
            ),
            "scored": torch.full((E, self.n_scored), -1, dtype=torch.int64, device=tdev),
            "finished": torch.zeros(E, dtype=torch.bool, device=tdev),
            "repushes": torch.zeros((E, P), dtype=torch.int64, device=tdev),
            # progress of a push: the object's closest distance to its target so far, steps since it improved
            "best": torch.full((E, P), float("inf"), dtype=f64, device=tdev),
            "stalled": torch.zeros((E, P), dtype=torch.int64, device=tdev),
            # an approach or retreat that waited relax_wait steps follows its path at relaxed_tolerance until its
            # lag is back under track_tolerance
            "relaxed": torch.zeros((E, P), dtype=torch.bool, device=tdev),
        }
        # the state lives in the same tensors from the first reset on (a captured step reads and writes them)
        for name, value in fresh.items():
            if hasattr(self, name):
                getattr(self, name).copy_(value)
            else:
                setattr(self, name, value)
        self.q_plan = self._q_t  # the planned configuration lives in the FK's input buffer
        self.q_plan.copy_(q0)
        self._fk()

    def _const(self, key, make) -> torch.Tensor:
        """A constant tensor on the planner's device, made (and uploaded) once: a step uploads nothing from the host
        (a host-to-device copy cannot be captured in a CUDA graph)."""
        t = self._consts.get(key)
        if t is None:
            t = self._consts[key] = make().to(self.torch_device)
        return t

    @torch.compiler.disable  # Warp launches: a compiled plan runs them eagerly, between its graphs
    def _ik_iterate(self) -> None:
        """The IK's iterations from the problems in its buffers (Warp launches, or the CPU graph's replay)."""
        self.solver.retarget()
        self.solver.iterate(self.cfg.ik_iterations)

    @torch.compiler.disable  # Warp launches (see _ik_iterate)
    def _fk(self) -> None:
        """Body transforms, MP positions (``mg``) and normals of ``q_plan``."""
        self._robot.body_transforms(self._q_wp, self._body_q)
        launch_skin_points(
            self._point_link, self._point_local, self._body_q, self._points_wp, self._point_normal, self._normals_wp
        )

    @property
    def table_top(self) -> float | None:
        return self._table_top

    def active(self) -> torch.Tensor:
        """``(n_worlds, n_pushes)`` bool: pushes of the world's current stage that are not done."""
        return (self._push_stage[None] == self.stage[:, None]) & (self.phase != DONE)

    # geometry ---------------------------------------------------------------------------------------------------
    def _face_point(self, p: _PushInfo, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Push direction (unit xy) and the point on the object's back face at its centre height, ``(E, 2)`` and
        ``(E, 3)``. Once a push has started, the direction steers the object back onto the line from its start to
        the target: it aims at the target and tilts against the object's sideways offset from that line (at most
        45 degrees; a face or line push at most ``flat_steer_angle``: the object turns with its flat pusher)."""
        i = p.index
        delta = p.target - pose[:, :2]
        dirn = self.direction[:, i]
        n = torch.stack([-dirn[:, 1], dirn[:, 0]], dim=-1)
        along = dot(delta, dirn).clamp_min(0.02)
        limit = along * (1.0 if p.mode == "point" else float(np.tan(self.cfg.flat_steer_angle)))
        side = torch.clamp(dot(delta, n) * (1.0 + p.steer), -limit, limit)
        steered = along[:, None] * dirn + side[:, None] * n
        delta = where_left(self.started[:, i], steered, delta)
        d = delta / torch.linalg.vector_norm(delta, dim=-1, keepdim=True).clamp_min(1e-9)
        half = object_extent(p.kind, p.size, quat_yaw(pose[:, 3:]), d)
        return d, torch.cat([pose[:, :2] - d * half[:, None], self._contact_height(p, pose)], dim=-1)

    def _contact_height(self, p: _PushInfo, pose: torch.Tensor) -> torch.Tensor:
        """``(E, 1)`` height [m] a push aims at on the object's face: its centre, a face push's ``face_height`` of
        the object's height above its base."""
        z = pose[:, 2:3]
        if p.mode != "face" or not self.cfg.avoidance:
            return z
        height = self.cfg.face_height if p.push.height is None else p.push.height
        return z + (height - 0.5) * 2.0 * self._half_height[p.obj]

    def _push_frame(self, p: _PushInfo, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Pusher normal (unit xy), the point it aims at (at the object's centre height) and the normal (unit xy)
        of the object's surface there. A point push, or any push of a cylinder: the steered direction and the face
        point of ``_face_point``. A face or line push of a box aims at the centre of the box face that faces the
        steered direction; a face pusher's normal is that face's, turned towards the steered direction by at most
        ``face_turn``, a line pusher's is the steered direction."""
        d, face = self._face_point(p, pose)
        if p.mode == "point" or p.kind != "box":
            return d, face, d
        yaw = quat_yaw(pose[:, 3:])
        quarter = torch.arange(4, dtype=torch.float64, device=d.device) * (np.pi / 2)
        k = torch.argmax(torch.cos(yaw[:, None] + quarter[None] - torch.atan2(d[:, 1], d[:, 0])[:, None]), dim=1)
        heading = yaw + k.to(torch.float64) * (np.pi / 2)
        nf = torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)
        limit = self.cfg.face_turn if p.mode == "face" else np.pi
        turn = torch.atan2(nf[:, 0] * d[:, 1] - nf[:, 1] * d[:, 0], dot(nf, d)).clamp(-limit, limit)
        n = torch.stack([torch.cos(heading + turn), torch.sin(heading + turn)], dim=-1)
        extent = self._const(("extent", p.index), lambda: torch.tensor(p.size[:2], dtype=torch.float64))[k % 2]
        return n, torch.cat([pose[:, :2] - nf * extent[:, None] / 2, self._contact_height(p, pose)], dim=-1), nf

    def _axis_points(self, p: _PushInfo) -> tuple[torch.Tensor, torch.Tensor]:
        """World midpoint and unit direction of a line push's limb axis at ``q_plan``, ``(E, 3)`` each."""
        pose = self._body_t[:, p.axis.link].to(torch.float64)
        centre = self._const(("axis_centre", p.index), lambda: torch.as_tensor(p.axis.centre)).expand(len(pose), 3)
        u = self._const(("axis_direction", p.index), lambda: torch.as_tensor(p.axis.direction)).expand(len(pose), 3)
        return pose[:, :3] + quat_rotate(pose[:, 3:], centre), quat_rotate(pose[:, 3:], u)

    def _line_band(self, p: _PushInfo, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Allowed height range [m] of a line push's axis: on the object's face, the link clear of the table."""
        half_h = self._half_height[p.obj]
        lift = p.axis.radius + self.mp_radius + (self.cfg.table_clearance or 0.0)
        low = pose[:, 2] - half_h + lift
        return low, torch.maximum(low, pose[:, 2] + half_h - p.axis.radius / 2)

    def _members_facing(self, p: _PushInfo, d: torch.Tensor) -> torch.Tensor:
        """``(E, n_members)`` normal of each region MP (at ``q_plan``) dotted with the xy direction ``d``."""
        normals = self._normals_t[:, p.members_t].to(torch.float64)
        return dot(normals, xy0(d)[:, None, :])

    def _side(self, p: _PushInfo, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A line push's link MPs whose normal faces ``d`` (the ones that touch the face; at least the one facing
        it best) as a member mask ``(E, n_members)``, and the member nearest the axis midpoint among them."""
        facing = self._members_facing(p, d)
        side = facing > self.cfg.line_side
        best = torch.nn.functional.one_hot(torch.argmax(facing, dim=1), len(p.members)).bool()
        side = torch.where(side.any(dim=1, keepdim=True), side, best)
        centre, _ = self._axis_points(p)
        dist = torch.linalg.vector_norm(self.mg[:, p.members_t].to(torch.float64) - centre[:, None], dim=-1)
        nearest = torch.argmin(torch.where(side, dist, torch.inf), dim=1)
        return side, nearest

    def _contact_mps(self, p: _PushInfo) -> torch.Tensor:
        """``(E, 1 + n_extra)`` the contact MP and its face MPs (-1: none) of a point or face push."""
        contact = p.members_t[self.contact[:, p.index]]
        if p.face_table is None:
            return contact[:, None]
        return torch.cat([contact[:, None], p.face_table[self.contact[:, p.index]]], dim=1)

    # planning ---------------------------------------------------------------------------------------------------
    def _start(self, p: _PushInfo, poses: torch.Tensor, start_now: torch.Tensor) -> None:
        """Start push ``p`` in the worlds of ``start_now``: direction, contact MP(s) and the approach path."""
        cfg, i = self.cfg, p.index
        pose = poses[:, p.obj]
        d, face, _ = self._push_frame(p, pose)  # not started yet: aimed straight at the target
        top = (poses[:, :, 2] + self._half_heights[None]).max(dim=1).values
        z_lift = top + cfg.lift
        if p.mode == "line":
            start, _ = self._axis_points(p)
            side, nearest = self._side(p, d)
            self.side[:, i, : len(p.members)] = where_left(start_now, side, self.side[:, i, : len(p.members)])
            contact = nearest
            behind = cfg.line_standoff + p.axis.radius + self.mp_radius
            pre = face - xy0(d) * behind
            pre = torch.cat([pre[:, :2], self._line_band(p, pose)[1][:, None]], dim=-1)
        else:
            contact = torch.argmax(self._members_facing(p, d), dim=1)
            start = self.mg[torch.arange(self.n_worlds, device=d.device), p.members_t[contact]].to(torch.float64)
            pre = face - xy0(d) * (cfg.standoff + self.mp_radius)
        path = torch.stack(
            [torch.cat([start[:, :2], z_lift[:, None]], -1), torch.cat([pre[:, :2], z_lift[:, None]], -1), pre], dim=1
        )
        self.direction[:, i] = where_left(start_now, d, self.direction[:, i])
        self.contact[:, i] = torch.where(start_now, contact, self.contact[:, i])
        self.path[:, i] = where_left(start_now, path, self.path[:, i])
        self.path_at[:, i] = torch.where(start_now, 0, self.path_at[:, i])
        self.path_end[:, i] = torch.where(start_now, 3, self.path_end[:, i])
        self.desired[:, i] = where_left(start_now, start, self.desired[:, i])
        self.started[:, i] |= start_now

    def _advance(self, p: _PushInfo, poses: torch.Tensor, planned: torch.Tensor, act: torch.Tensor) -> None:
        """Move push ``p``'s desired point one control step on in the worlds of ``act``; ``planned`` ``(E, 3)`` is
        where the plan has the pushing point now."""
        cfg, i, E = self.cfg, p.index, self.n_worlds
        phase, desired, waiting = self.phase[:, i], self.desired[:, i], self.waiting[:, i]
        lag = torch.linalg.vector_norm(planned - desired, dim=-1)
        moving = act & ((phase == APPROACH) | (phase == RETREAT))
        pushing = act & (phase == PUSH)

        # approach / retreat: follow the path, or wait while the IK catches up (and give up after max_wait); a
        # retreat that cannot follow its path counts as done after retreat_wait (the arm has backed off)
        tolerance = cfg.track_tolerance
        if cfg.relax_wait is not None:  # an IK held just off its waypoint (e.g. by a clearance margin) goes on
            relaxed = (self.relaxed[:, i] | (waiting >= cfg.relax_wait)) & (lag > cfg.track_tolerance)
            self.relaxed[:, i] = torch.where(act, relaxed, self.relaxed[:, i])
            tolerance = torch.where(relaxed, cfg.relaxed_tolerance, cfg.track_tolerance)
        wait = moving & (lag > tolerance)
        retreat_stuck = wait & (phase == RETREAT) & (waiting + 1 > cfg.retreat_wait)
        wait = wait & ~retreat_stuck
        give_up = wait & (waiting + 1 > cfg.max_wait)
        go = moving & ~wait
        step = torch.full((E,), cfg.approach_step, dtype=torch.float64, device=desired.device)
        d_new, at = desired.clone(), self.path_at[:, i].clone()
        rows = torch.arange(E, device=desired.device)
        for _ in range(3):  # a path has at most 3 waypoints
            todo = go & (at < self.path_end[:, i]) & (step > 0)
            way = self.path[rows, i, at.clamp(max=2)]
            to = way - d_new
            dist = torch.linalg.vector_norm(to, dim=-1)
            reach = todo & (dist <= step)
            part = todo & ~reach
            d_new = where_left(
                reach, way, where_left(part, d_new + to / dist.clamp_min(1e-12)[:, None] * step[:, None], d_new)
            )
            step = torch.where(reach, step - dist, torch.where(part, torch.zeros_like(step), step))
            at = at + reach.long()
        path_done = (go & (at >= self.path_end[:, i])) | retreat_stuck
        # a retreat that leaves the object off its target starts a new push from the object's pose now
        off = torch.linalg.vector_norm(p.target - poses[:, p.obj, :2], dim=-1) > cfg.repush_tolerance
        again = path_done & (phase == RETREAT) & off & (self.repushes[:, i] < cfg.max_repushes)
        new_phase = torch.where(give_up, DONE, phase)
        new_phase = torch.where(path_done, torch.where(phase == APPROACH, PUSH, DONE), new_phase)
        new_phase = torch.where(again, APPROACH, new_phase)
        self.started[:, i] &= ~again  # the next step's _start plans the new push (direction, contact, path)
        self.has_aim[:, i] &= ~again
        self.repushes[:, i] += again.long()
        self.failed[:, i] |= give_up & (phase == APPROACH)
        entering = path_done & (phase == APPROACH)  # a push starts: its progress is measured from here
        self.best[:, i] = torch.where(entering, float("inf"), self.best[:, i])
        self.stalled[:, i] = torch.where(entering, 0, self.stalled[:, i])
        new_wait = torch.where(wait, waiting + 1, torch.where(go, 0, waiting))
        new_desired = where_left(go, d_new, desired)
        new_at = torch.where(go, at, self.path_at[:, i])

        # push: re-aim at the object face, or retreat once the object is there (give up after max_wait lagging)
        lagging = pushing & (lag > 2 * cfg.track_tolerance)
        stop = lagging & (waiting + 1 > cfg.max_wait)
        new_wait = torch.where(lagging, waiting + 1, torch.where(pushing, 0, new_wait))
        new_phase = torch.where(stop, DONE, new_phase)
        self.failed[:, i] |= stop
        live = pushing & ~stop
        pose = poses[:, p.obj]
        d, face, nf = self._push_frame(p, pose)
        self.aim[:, i] = where_left(live, d, self.aim[:, i])
        self.has_aim[:, i] |= live
        dirn = self.direction[:, i]
        to_target = p.target - pose[:, :2]
        remaining = dot(to_target, dirn)
        aimed = remaining / torch.linalg.vector_norm(to_target, dim=-1).clamp_min(1e-9)
        # progress: a push that has not brought its object stall_progress closer for stall_steps steps is stuck
        dist = torch.linalg.vector_norm(to_target, dim=-1)
        improved = dist < self.best[:, i] - cfg.stall_progress
        self.best[:, i] = torch.where(live & improved, dist, self.best[:, i])
        stalled = torch.where(live, torch.where(improved, 0, self.stalled[:, i] + 1), self.stalled[:, i])
        self.stalled[:, i] = stalled
        stuck = live & (stalled > cfg.stall_steps)
        # there, or passed it along the push line, or stuck (then retreat, and start again while repushes are left)
        there = live & ((remaining < cfg.tolerance) | (aimed < 0.3) | stuck)
        base = planned if p.mode != "point" else desired  # a flat pusher retreats from where the plan is
        back = base - xy0(dirn) * cfg.standoff
        lift = self._const("lift", lambda: torch.tensor([0.0, 0.0, cfg.lift], dtype=torch.float64))
        retreat_path = torch.stack([back, back + lift, back + lift], dim=1)
        new_desired = where_left(there, base, new_desired)
        self.path[:, i] = where_left(there, retreat_path, self.path[:, i])
        new_at = torch.where(there, 0, new_at)
        self.path_end[:, i] = torch.where(there, 2, self.path_end[:, i])
        new_phase = torch.where(there, RETREAT, new_phase)
        on = live & ~there
        d3 = xy0(d)
        offset = self.mp_radius - cfg.push_depth + (p.axis.radius if p.mode == "line" else 0.0)
        contact = face - xy0(nf) * offset  # on the object's normal through the face point
        rel = desired - contact
        along = dot(rel, d3)
        lateral = rel - along[:, None] * d3
        along = torch.clamp(along + cfg.push_step, max=cfg.max_lead)
        recentre = {"point": 0.5, "face": cfg.face_recentre, "line": cfg.line_recentre}[p.mode]
        pushed = contact + along[:, None] * d3 + recentre * lateral  # re-aim at the face centre
        if p.mode == "line":  # the axis height is free on the face (the arm's reach decides it)
            low, high = self._line_band(p, pose)
            pushed = torch.cat([pushed[:, :2], torch.maximum(torch.minimum(planned[:, 2], high), low)[:, None]], -1)
            side, nearest = self._side(p, d)
            self.side[:, i, : len(p.members)] = where_left(on, side, self.side[:, i, : len(p.members)])
            self.contact[:, i] = torch.where(on, nearest, self.contact[:, i])
        new_desired = where_left(on, pushed, new_desired)

        self.phase[:, i] = torch.where(act, new_phase, phase)
        self.waiting[:, i] = torch.where(act, new_wait, waiting)
        self.desired[:, i] = where_left(act, new_desired, desired)
        self.path_at[:, i] = torch.where(act, new_at, self.path_at[:, i])

    def _clearance(self, poses: torch.Tensor, active: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Push-out targets ``(E, n_avoid, 3)`` and weights ``(E, n_avoid)`` (0: free) for the arm MPs inside the
        clearance zone of an object their arm is not pushing, and for the MPs of arms doing a line push (face push)
        lower than ``table_clearance`` (``face_table_clearance``) above the table top, except the pushing link of a
        line push and the scored face MPs of a face push: the wrist and hand beyond a pushing forearm stay off the
        table, a flat pushing hand keeps its MP centres above the top, and an arm doing a point push is left free
        (its hand may press into the table)."""
        cfg, E, tdev = self.cfg, self.n_worlds, self.torch_device
        targets = self.mg[:, self._avoid_mp].to(torch.float64)
        weights = torch.zeros(targets.shape[:2], dtype=torch.float32, device=tdev)
        margin = cfg.clearance + self.mp_radius
        for o, (kind, size) in enumerate(zip(self.object_kinds, self.object_sizes, strict=True)):
            # the arm that pushes this object in each world (-1: none): it may touch it
            pusher = torch.full((E,), -1, dtype=torch.int64, device=tdev)
            for p in self.pushes:
                if p.obj == o:
                    pusher = torch.where(active[:, p.index], self.arms.index(p.arm), pusher)
            exempt = self._avoid_arm[None] == pusher[:, None]
            pose = poses[:, o]
            yaw = quat_yaw(pose[:, 3:])
            c, s = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
            d = targets - pose[:, None, :3]  # to the object's frame: rotate by -yaw about z (no tiny matmuls:
            local = torch.stack(  # a float64 (E, n, 3) @ (E, 3, 3) takes milliseconds on the CPU)
                [c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], dim=-1
            )
            if kind == "box":
                half = self._const(("half", o), lambda size=size: torch.tensor(size, dtype=torch.float64)) / 2 + margin
                inside = (local.abs() < half).all(dim=-1) & ~exempt
                axis = torch.argmin(half - local.abs(), dim=-1, keepdim=True)
                pushed_out = torch.sign(local.gather(-1, axis) + 1e-12) * half[axis]
                out = local.scatter(-1, axis, pushed_out)
            else:
                radius, half_h = size[0] + margin, size[1] / 2 + margin
                rho = torch.linalg.vector_norm(local[..., :2], dim=-1)
                inside = (rho < radius) & (local[..., 2].abs() < half_h) & ~exempt
                side = (radius - rho) < (half_h - local[..., 2].abs())
                scale = radius / rho.clamp_min(1e-9)
                xy = where_left(inside & side, local[..., :2] * scale[..., None], local[..., :2])
                z = torch.where(inside & ~side, torch.sign(local[..., 2] + 1e-12) * half_h, local[..., 2])
                out = torch.cat([xy, z[..., None]], dim=-1)
            world = torch.stack([c * out[..., 0] - s * out[..., 1], s * out[..., 0] + c * out[..., 1], out[..., 2]], -1)
            targets = where_left(inside, world + pose[:, None, :3], targets)
            weights = torch.where(inside, 1.0, weights)
        clearance = {"line": cfg.table_clearance, "face": cfg.face_table_clearance}
        if self._table_top is None:
            return targets, weights
        floor = torch.full((E, len(self.arms)), -torch.inf, dtype=torch.float64, device=tdev)
        for p in sorted(self.pushes, key=lambda p: p.mode == "line"):  # a line push's clearance wins
            if clearance.get(p.mode) is not None:
                level = self._table_top + self.mp_radius + clearance[p.mode]
                a = self.arms.index(p.arm)
                floor[:, a] = torch.where(active[:, p.index], level, floor[:, a])
        # a line pusher's link and a face pusher's scored face MPs may touch the table; a point pusher's arm too
        free = torch.zeros(targets.shape[:2], dtype=torch.bool, device=tdev)
        region_of = {name: r for r, name in enumerate(self.skin.region_names)}
        for p in self.pushes:
            if p.mode == "line":
                free |= active[:, p.index : p.index + 1] & (self._avoid_region == region_of[p.push.region])[None]
            elif p.mode == "face":
                mps = self._contact_mps(p)  # (E, 1 + n_extra)
                hit = (self._avoid_mp[None, :, None] == mps[:, None, :]).any(dim=-1)
                free |= active[:, p.index : p.index + 1] & hit
        level = floor.gather(1, self._avoid_arm[None].expand(E, -1))
        low = (targets[..., 2] < level) & ~free
        targets = torch.cat([targets[..., :2], torch.where(low, level, targets[..., 2])[..., None]], dim=-1)
        return targets, torch.where(low, 1.0, weights)

    def _face_targets(self, p: _PushInfo) -> torch.Tensor:
        """``(E, n_extra, 3)`` targets of a face push's other face MPs: where they are relative to the contact MP,
        flattened onto the plane through ``desired`` perpendicular to the push direction."""
        i, rows = p.index, torch.arange(self.n_worlds, device=self.torch_device)
        d = torch.where(self.has_aim[:, i, None], self.aim[:, i], self.direction[:, i])
        d3 = xy0(d)[:, None]
        mps = self._contact_mps(p)
        pos = self.mg[rows[:, None], mps.clamp_min(0)]  # (E, 1 + n_extra, 3) float32
        offsets = (pos[:, 1:] - pos[:, :1]).to(torch.float64)
        return self.desired[:, i, None] + offsets - dot(offsets, d3)[..., None] * d3

    def plan(self, poses) -> torch.Tensor:
        """Advance every world's active pushes by one control step.

        Args:
            poses: Object poses ``(n_worlds, n_objects, 7)`` (px, py, pz, qx, qy, qz, qw) [m], torch (any float
                dtype, on the planner's device) or numpy; a dict ``{name: (7,)}`` for one world.

        Returns:
            ``q_plan`` ``(n_worlds, n_dof)``; ``mg``, ``scored`` and ``finished`` are updated too.
        """
        poses = self._poses(poses)
        E, tdev = self.n_worlds, self.torch_device
        if self._table_top is None and self.object_names:
            self._table_top = float((poses[:, :, 2] - self._half_heights[None]).min())
        for _ in range(self.n_stages):  # skip the stages whose pushes are all done
            stage_done = ~(self.active().any(dim=1))
            self.stage += (stage_done & (self.stage < self.n_stages)).long()
        self.finished.copy_(self.stage >= self.n_stages)
        rows = torch.arange(E, device=tdev)
        for p in self.pushes:
            act = self.active()[:, p.index]
            self._start(p, poses, act & ~self.started[:, p.index])
            if p.mode == "line":
                planned = self._axis_points(p)[0]
            else:
                planned = self.mg[rows, p.members_t[self.contact[:, p.index]]].to(torch.float64)
            self._advance(p, poses, planned, act)
        active = self.active() & self.started
        self._solve(poses, active)
        self._score(active)
        return self.q_plan

    def _poses(self, poses) -> torch.Tensor:
        if isinstance(poses, dict):
            poses = np.stack([np.asarray(poses[n], dtype=np.float64) for n in self.object_names])[None]
        poses = torch.as_tensor(poses).to(device=self.torch_device, dtype=torch.float64)
        shape = (self.n_worlds, len(self.object_names), 7)
        if tuple(poses.shape) != shape:
            raise ValueError(f"poses must be {shape} (worlds, objects, px py pz qx qy qz qw), got {tuple(poses.shape)}")
        return poses

    def _solve(self, poses: torch.Tensor, active: torch.Tensor) -> None:
        """One batched IK solve: every world's next planned configuration from its active pushes."""
        cfg, E, G, tdev = self.cfg, self.n_worlds, self.n_copies, self.torch_device
        A = len(self.arms)
        push_arm = self._const("push_arm", lambda: torch.tensor([self.arms.index(p.arm) for p in self.pushes]))
        busy = torch.zeros((E, A), dtype=torch.bool, device=tdev)
        for a in range(A):
            busy[:, a] = (active & (push_arm[None] == a)).any(dim=1)
        n_busy = busy.sum(dim=1)
        # copy of each arm's problem in each world: its rank among the busy arms (solved apart), or 0 (together)
        if self._split:
            copy_of_arm = torch.cumsum(busy.long(), dim=1) - 1  # (E, A)
        else:
            copy_of_arm = torch.zeros((E, A), dtype=torch.int64, device=tdev)
        g = torch.arange(G, device=tdev)
        in_copy = busy[:, None, :] & (copy_of_arm[:, None, :] == g[None, :, None])  # (E, G, A) arm solved in copy
        n_groups = n_busy if self._split else (n_busy > 0).long()
        live = g[None] < n_groups[:, None]  # (E, G) copies with a problem
        rows = torch.arange(E, device=tdev)

        targets = torch.zeros((E, self.n_slots, 3), dtype=torch.float64, device=tdev)
        weights = torch.zeros((E, G, self.n_slots), dtype=torch.float32, device=tdev)
        body = self._ik_body[:, 0].clone()
        local = self._ik_local[:, 0].clone()
        for p in self._point_pushes:
            i, a = p.index, self.arms.index(p.arm)
            mine = in_copy[:, :, a] & active[:, i, None]  # (E, G)
            mps = self._contact_mps(p)
            contact = mps[:, 0]
            targets[:, p.contact_slot] = self.desired[:, i]
            weights[:, :, p.contact_slot] = mine.float()
            body[:, p.contact_slot] = self._skin_link[contact]
            local[:, p.contact_slot] = self._skin_local[contact]
            body[:, p.normal_slot] = self._skin_link[contact]
            local[:, p.normal_slot] = self._skin_local[contact] - 0.05 * self._skin_normal[contact]
            pusher_normal = self._push_frame(p, poses[:, p.obj])[0]
            targets[:, p.normal_slot] = self.desired[:, i] - 0.05 * xy0(pusher_normal)
            w_normal, pushing = cfg.orientation_weight, self.phase[:, i] == PUSH
            if p.round and cfg.round_orientation_weight is not None:
                w_normal = torch.where(pushing, cfg.round_orientation_weight, w_normal)[:, None]
            if p.round and cfg.round_upright:  # the normal point where it is planned, at the contact's height
                at = (self.mg[rows, contact] - 0.05 * self._normals_t[rows, contact]).to(torch.float64)
                upright = torch.cat([at[:, :2], self.desired[:, i, 2:]], dim=-1)
                targets[:, p.normal_slot] = where_left(pushing, upright, targets[:, p.normal_slot])
            weights[:, :, p.normal_slot] = mine.float() * w_normal
            if p.n_extra:
                sl = slice(p.extra_slot, p.extra_slot + p.n_extra)
                extra = mps[:, 1:]
                valid = extra >= 0
                targets[:, sl] = self._face_targets(p)
                body[:, sl] = self._skin_link[extra.clamp_min(0)]
                local[:, sl] = self._skin_local[extra.clamp_min(0)]
                w = torch.where(self.phase[:, i] == PUSH, cfg.face_weight, cfg.orientation_weight)
                weights[:, :, sl] = (mine[..., None] & valid[:, None]).float() * w[:, None, None].float()
        if self._hold:
            hs = slice(self._hold_slot, self._hold_slot + len(self._hold))
            targets[:, hs] = self.mg[:, self._hold_mp].to(torch.float64)
            arm_busy = torch.where(self._hold_arm >= 0, busy[:, self._hold_arm.clamp_min(0)], False)  # (E, H)
            weights[:, :, hs] = (live[..., None] & ~arm_busy[:, None]).float()
        avs = slice(self._avoid_slot, self._avoid_slot + len(self._avoid))
        clear_t, clear_w = self._clearance(poses, active)
        targets[:, avs] = clear_t
        avoid_in_copy = in_copy.gather(2, self._avoid_arm[None, None].expand(E, G, -1))  # (E, G, n_avoid)
        weights[:, :, avs] = avoid_in_copy.float() * clear_w[:, None]
        for p in self._line_pushes:
            i, a = p.index, self.arms.index(p.arm)
            mine = (in_copy[:, :, a] & active[:, i, None]).float()
            centre, u = self._axis_points(p)
            d = torch.where(self.has_aim[:, i, None], self.aim[:, i], self.direction[:, i])
            t = torch.stack([-d[:, 1], d[:, 0], torch.zeros_like(d[:, 0])], dim=-1)
            t = torch.where((dot(u, t) >= 0)[:, None], t, -t)
            reach = 0.6 * p.axis.half_length
            end = self.desired[:, i] + reach * t
            end = torch.cat([end[:, :2], (centre[:, 2] + reach * u[:, 2])[:, None]], dim=-1)
            targets[:, p.line_slot] = self.desired[:, i]
            targets[:, p.line_slot + 1] = end
            weights[:, :, p.line_slot] = mine
            weights[:, :, p.line_slot + 1] = mine * (self.phase[:, i, None] != RETREAT).float()
        # rest: the start posture; joints of other arms rest where they are planned (no pull) when solved apart
        rest = self.q_rest[:, None].expand(E, G, -1)
        if self._split:
            own = (in_copy[..., None] & self._arm_joint_mask[None, None]).any(dim=2)  # (E, G, n_dof)
            apart = (n_groups > 1)[:, None, None]
            rest = torch.where(apart & ~own, self.q_plan[:, None], rest)
        if cfg.travel_rest_weight is not None:  # the stronger pull is the travelling arm's: idle arms rest as planned
            busy_joint = (busy[..., None] & self._arm_joint_mask[None]).any(dim=1)  # (E, n_dof)
            idle = ~busy_joint & self._arm_joint_mask.any(dim=0)[None]
            rest = torch.where(idle[:, None], self.q_plan[:, None], rest)
        if cfg.travel_rest_weight is not None:  # a problem with no arm in its push phase travels
            pushing = torch.zeros((E, A), dtype=torch.bool, device=tdev)
            for a in range(A):
                pushing[:, a] = (active & (self.phase == PUSH) & (push_arm[None] == a)).any(dim=1)
            push_copy = (in_copy & pushing[:, None, :]).any(dim=2)  # (E, G)
            self._ik_rest_weight.copy_(
                torch.where(push_copy, cfg.rest_weight, cfg.travel_rest_weight).to(self._ik_rest_weight.dtype)
            )
        self._ik_targets.copy_(targets[:, None].expand(E, G, -1, -1))
        self._ik_weights.copy_(weights)
        self._ik_body.copy_(body[:, None].expand(E, G, -1))
        self._ik_local.copy_(local[:, None].expand(E, G, -1, -1))
        self._ik_rest.copy_(rest)
        self._ik_q.copy_(torch.minimum(torch.maximum(self.q_plan, self._lower), self._upper)[:, None].expand(E, G, -1))
        self._ik_iterate()
        best = self._ik_best
        # one problem: its configuration; arms apart: each busy arm's joints from its own problem
        q_next = torch.where((n_groups == 1)[:, None], best[:, 0], self.q_plan)
        if self._split:
            for a in range(A):
                take = (busy[:, a] & (n_groups > 1))[:, None] & self._arm_joint_mask[a][None]
                q_next = torch.where(take, best[rows, copy_of_arm[:, a].clamp_min(0)], q_next)
        self.q_plan.copy_(q_next)
        self._fk()

    def _score(self, active: torch.Tensor) -> None:
        """The MPs scored this step: those of pushes in their push phase."""
        pushing = active & (self.phase == PUSH)
        self.scored.fill_(-1)
        for p in self.pushes:
            sl = slice(self._score_start[p.index], self._score_start[p.index + 1])
            if p.mode == "line":
                mps = torch.where(self.side[:, p.index, : len(p.members)], p.members_t[None], -1)
            else:
                mps = self._contact_mps(p)
            self.scored[:, sl] = torch.where(pushing[:, p.index, None], mps, -1)
