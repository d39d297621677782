"""Newton scene: a table and rigid objects, pushed by the robot's skin material points (MPs).

The robot is kinematic: each control step sets its configuration ``q``; the MPs (``M = T(q)·P_e`` from
``Kinematics``) move linearly from the previous morphology to the new one over the substeps, with the
finite-difference velocity ``ΔM / control_dt``. The robot is not a Newton body: it acts on the objects only
through its MPs, each a sphere of radius ``mp_radius``, by the penalty contact of ``kernels/contact.py`` (normal
spring-damper, stick-slip Coulomb friction), whose wrench enters Newton's ``State.body_f``. Each MP reports the
normal force it exerts (its e-skin reading). Objects collide with the table (a static box), the floor and each
other through Newton's collision pipeline.

Solver: ``SolverSteel`` (PGS on velocities, persistent friction patches), default; it runs on CPU. Measured here at
dt = 2 ms: objects resting on the table move < 0.01 mm in 2 s, and a 0.5 kg box (mu 0.5, so mu·m·g = 2.45 N) under a
sustained 2.3 N push does not move at all, then slides at 2.6 N. ``solver="xpbd"`` (``SolverXPBD``) takes half the
time per substep (~1.2 vs ~2.4 ms here) but its friction, limited per iteration, leaks: the same box creeps 7 mm/s
under a 1.5 N push, and a cylinder resting on the box table creeps ~1 mm/s (uneven 4-point support from the
box-cylinder manifold). ``SolverSemiImplicit`` (penalty contacts) flipped the resting box within 2 s at dt = 2 ms.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass

import newton
import numpy as np
import warp as wp

from .kernels.contact import launch_begin_contact_substep, launch_point_shape_contacts
from .kinematics import Kinematics
from .robot import Robot
from .skin import Skin

OBJECT_KINDS = ("box", "cylinder")


DEFAULT_DT = 0.01  # control step [s]
#: The one-env speed setting of ``Scene`` and ``BatchedScene``: 2 solver substeps of 5 ms per control step and
#: Newton's collision pass once per control step. The physics tests hold with it (static friction a little softer:
#: a box held at 90% of its friction limit moves 13 um instead of 1.3 um); one env's captured step runs at 2.3x the
#: default's rate on an H100 (BENCHMARKS.md).
FAST_SETTINGS = {"substeps": 2, "collide_every": 2}


class SceneError(RuntimeError):
    """The simulation became invalid (an object's state non-finite or too fast)."""


@dataclass
class ObjectSpec:
    """A rigid object on the table.

    Attributes:
        name: Unique name.
        kind: ``"box"`` or ``"cylinder"`` (axis vertical).
        size: Box: full extents ``(x, y, z)`` [m]; cylinder: ``(radius, height)`` [m].
        position: ``(x, y)`` to rest on the table, or ``(x, y, z)`` of the centre [m] (at or above the table top).
        yaw: Rotation about the vertical axis [rad].
        mass: [kg].
        friction: Coulomb coefficient against the table, other objects and the MPs.
    """

    name: str
    kind: str
    size: tuple
    position: tuple
    yaw: float = 0.0
    mass: float = 0.5
    friction: float = 0.5

    @property
    def half_height(self) -> float:
        """Half the vertical extent [m]."""
        return float(self.size[2] if self.kind == "box" else self.size[1]) / 2.0

    def validate(self) -> None:
        """Raise ``ValueError`` naming the object for an unknown kind or a bad size, mass or friction."""
        if self.kind not in OBJECT_KINDS:
            raise ValueError(f"object {self.name!r}: unknown kind {self.kind!r}; expected one of {OBJECT_KINDS}")
        n = 3 if self.kind == "box" else 2
        size = np.asarray(self.size, dtype=np.float64).reshape(-1)
        if size.shape != (n,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
            what = "full extents (x, y, z)" if self.kind == "box" else "(radius, height)"
            raise ValueError(
                f"object {self.name!r}: {self.kind} size must be {n} positive lengths {what}, got {self.size}"
            )
        pos = np.asarray(self.position, dtype=np.float64).reshape(-1)
        if pos.shape not in ((2,), (3,)) or not np.all(np.isfinite(pos)):
            raise ValueError(f"object {self.name!r}: position must be (x, y) or (x, y, z) [m], got {self.position}")
        if not (np.isfinite(self.mass) and self.mass > 0):
            raise ValueError(f"object {self.name!r}: mass must be positive [kg], got {self.mass}")
        if not (np.isfinite(self.friction) and self.friction >= 0):
            raise ValueError(f"object {self.name!r}: friction must be >= 0, got {self.friction}")
        if not np.isfinite(self.yaw):
            raise ValueError(f"object {self.name!r}: yaw must be finite, got {self.yaw}")


@dataclass
class StepInfo:
    """What one control step produced.

    Attributes:
        tactile: ``(n_points,)`` normal force each MP exerts on objects and the table, mean over the substeps [N].
        contact: ``(n_points,)`` bool, the MP touched something during the step.
        penetration: ``(n_points,)`` deepest penetration of each MP during the step [m].
        object_poses: ``{name: (7,)}`` poses (px, py, pz, qx, qy, qz, qw) at the end of the step.
        object_force: ``(n_objects,)`` magnitude of the mean MP force on each object [N].
        object_wrench: ``(n_objects, 6)`` mean MP wrench on each object: force [N], torque about its COM [N m],
            world frame.
        time: Simulated time at the end of the step [s].
    """

    tactile: np.ndarray
    contact: np.ndarray
    penetration: np.ndarray
    object_poses: dict[str, np.ndarray]
    object_force: np.ndarray
    object_wrench: np.ndarray
    time: float


def init_scene_settings(
    scene,
    objects: list[ObjectSpec],
    device: wp.context.Devicelike,
    table_height: float,
    table_center: tuple[float, float],
    table_size: tuple[float, float, float],
    mp_radius: float,
    dt: float,
    substeps: int,
    contact_stiffness: float,
    contact_damping: float,
    friction_stiffness: float | None,
    max_speed: float,
    max_angular_speed: float,
    collide_every: int = 1,
    solver: str = "steel",
    solver_iterations: int | None = None,
) -> None:
    """Validate the settings shared by ``Scene`` and ``mgwarp.batched.BatchedScene`` and store them on ``scene``
    (``objects``, ``object_names``, ``device``, the table, MP, time-step, collision, contact, speed-limit and
    solver attributes; ``solver_iterations`` resolved to the solver's default when None).

    Raises:
        ValueError: A setting is out of range, object names repeat, an object spec is invalid, or the solver is
            unknown.
    """
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; expected one of {SOLVERS}")
    if solver_iterations is not None and int(solver_iterations) < 1:
        raise ValueError(f"solver_iterations must be >= 1, got {solver_iterations}")
    for name, value in (
        ("table_height", table_height),
        ("mp_radius", mp_radius),
        ("dt", dt),
        ("contact_stiffness", contact_stiffness),
        ("max_speed", max_speed),
        ("max_angular_speed", max_angular_speed),
    ):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value}")
    if not (np.isfinite(contact_damping) and contact_damping >= 0):
        raise ValueError(f"contact_damping must be >= 0, got {contact_damping}")
    if int(substeps) < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}")
    if int(collide_every) < 1:
        raise ValueError(f"collide_every must be >= 1 (substeps between Newton collision passes), got {collide_every}")
    names = [o.name for o in objects]
    if len(set(names)) != len(names):
        raise ValueError(f"object names must be unique, got {names}")
    for o in objects:
        o.validate()
    scene.objects, scene.object_names = list(objects), names
    scene.device = str(wp.get_device(device))
    scene.table_height = float(table_height)
    scene.table_center = (float(table_center[0]), float(table_center[1]))
    scene.table_size = tuple(float(s) for s in table_size)
    scene.mp_radius = float(mp_radius)
    scene.control_dt = float(dt)
    scene.substeps = int(substeps)
    scene.sim_dt = scene.control_dt / scene.substeps
    scene.collide_every = int(collide_every)
    scene.contact_stiffness = float(contact_stiffness)
    scene.contact_damping = float(contact_damping)
    scene.friction_stiffness = float(contact_stiffness if friction_stiffness is None else friction_stiffness)
    scene.max_speed, scene.max_angular_speed = float(max_speed), float(max_angular_speed)
    scene.solver_name = solver
    scene.solver_iterations = int(solver_iterations or DEFAULT_SOLVER_ITERATIONS[solver])


SOLVERS = ("steel", "xpbd")
#: Solver iterations per substep when a scene does not name them.
DEFAULT_SOLVER_ITERATIONS = {"steel": 12, "xpbd": 4}


def make_solver(model: newton.Model, solver: str, iterations: int, options: dict | None) -> newton.solvers.SolverBase:
    """The Newton solver of a scene: ``"steel"`` (``SolverSteel``) or ``"xpbd"`` (``SolverXPBD``) with
    ``iterations`` per step (``DEFAULT_SOLVER_ITERATIONS``: 12 and 4); ``options`` are further keyword arguments of
    its constructor.

    Raises:
        ValueError: An unknown solver, or an option its constructor does not take.
    """
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; expected one of {SOLVERS}")
    cls = newton.solvers.SolverSteel if solver == "steel" else newton.solvers.SolverXPBD
    options = dict(options or {})
    known = set(inspect.signature(cls.__init__).parameters) - {"self", "model", "iterations"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"{cls.__name__} has no option(s) {unknown}; it takes {sorted(known)}")
    return cls(model, iterations=int(iterations), **options)


class Scene:
    """A table, rigid objects and the robot's skin MPs, simulated by a Newton solver.

    One environment; the contact arrays are already shaped ``(n_worlds, ...)`` with ``n_worlds = 1``, and the MP
    hash grid is grouped by world, so replicated environments can share the kernels.

    Args:
        robot: The robot (stands at the origin, X forward, Z up).
        skin: Its skin; every MP is a contact sphere.
        objects: The objects, in the order of ``StepInfo.object_force``.
        device: Warp device.
        table_height: Height of the table top [m].
        table_center: ``(x, y)`` of the table top's centre [m].
        table_size: Table ``(depth x, width y, thickness)`` [m].
        table_friction: Coulomb coefficient of the table top.
        mp_radius: Radius of each MP sphere [m].
        dt: Control step: simulated time per ``step`` [s] (``control_dt``).
        substeps: Solver steps per control step.
        contact_stiffness: Normal stiffness per MP [N/m]. The MP forces are explicit: keep
            ``sim_dt * sqrt(n * contact_stiffness / m)`` well below 2 for ``n`` MPs pressing an object of mass ``m``.
        contact_damping: Normal and tangential damping per MP [N s/m]; acts on the MP velocity ``ΔM / control_dt``,
            so move the robot with ``reset`` rather than by a jump of ``step``.
        friction_stiffness: Stick stiffness of the MP friction spring per MP [N/m] (default: ``contact_stiffness``).
        solver: ``"steel"`` (``SolverSteel``) or ``"xpbd"`` (``SolverXPBD``; faster, but static friction creeps).
        solver_iterations: Solver iterations per substep (default: 12 for Steel, 4 for XPBD).
        solver_options: Further keyword arguments of the solver's constructor (e.g. ``{"double_buffer": True}``).
        max_speed: Largest allowed object speed [m/s]; beyond it ``step`` raises ``SceneError``.
        max_angular_speed: Largest allowed object angular speed [rad/s].
        collide_every: Substeps between Newton's collision passes (object-table and object-object contacts):
            1 (default) every substep; ``substeps``: once per control step, at its start (the solver then works
            with contact points held in the bodies' frames for the rest of the step). The MP contacts are found
            every substep either way.

    Attributes:
        model: The ``newton.Model`` (table, floor, objects; not the robot).
        state: The current ``newton.State``.
        control_dt: Simulated time per control step [s].
        sim_dt: Solver step [s].
        solver_iterations: Solver iterations per substep.
        q: Current robot configuration ``(n_dof,)``.
        time: Simulated time since ``reset`` [s].
        object_names: Object names in order.
    """

    def __init__(
        self,
        robot: Robot,
        skin: Skin,
        objects: list[ObjectSpec],
        device: wp.context.Devicelike = "cpu",
        table_height: float = 0.75,
        table_center: tuple[float, float] = (0.45, 0.0),
        table_size: tuple[float, float, float] = (0.5, 1.0, 0.05),
        table_friction: float = 0.5,
        mp_radius: float = 0.01,
        dt: float = DEFAULT_DT,
        substeps: int = 5,
        contact_stiffness: float = 2000.0,
        contact_damping: float = 5.0,
        friction_stiffness: float | None = None,
        solver: str = "steel",
        solver_iterations: int | None = None,
        max_speed: float = 8.0,
        max_angular_speed: float = 100.0,
        solver_options: dict | None = None,
        collide_every: int = 1,
    ):
        init_scene_settings(
            self,
            objects,
            device,
            table_height,
            table_center,
            table_size,
            mp_radius,
            dt,
            substeps,
            contact_stiffness,
            contact_damping,
            friction_stiffness,
            max_speed,
            max_angular_speed,
            collide_every,
            solver,
            solver_iterations,
        )
        self.robot, self.skin = robot, skin
        self.kinematics = Kinematics(robot, skin, self.device)

        self.model, self.object_bodies, contact_shapes = self._build(float(table_friction))
        self.solver = make_solver(self.model, self.solver_name, self.solver_iterations, solver_options)
        self.pipeline = newton.CollisionPipeline(self.model)
        self.contacts = self.pipeline.contacts()
        self.state, self._next = self.model.state(), self.model.state()
        self._control = self.model.control()

        dev, n = self.device, skin.n_points
        self._contact_shape = wp.array(np.asarray([contact_shapes], dtype=np.int32), dtype=int, device=dev)
        k = len(contact_shapes)
        self._anchor_step = wp.zeros((1, k, n), dtype=int, device=dev)
        self._anchor_local = wp.zeros((1, k, n), dtype=wp.vec3, device=dev)
        self._point_world = wp.zeros(n, dtype=wp.int32, device=dev)
        self._point_start = wp.zeros(n, dtype=wp.vec3, device=dev)
        self._point_end = wp.zeros(n, dtype=wp.vec3, device=dev)
        self._point_q = wp.zeros(n, dtype=wp.vec3, device=dev)
        self._point_qd = wp.zeros(n, dtype=wp.vec3, device=dev)
        self._tactile = wp.zeros((1, n), dtype=float, device=dev)
        self._depth = wp.zeros((1, n), dtype=float, device=dev)
        self._wrench = wp.zeros((1, k), dtype=wp.spatial_vector, device=dev)
        self._step_sums = (self._tactile.flatten(), self._depth.flatten(), self._wrench.flatten())  # flat views
        self._grid = wp.HashGrid(32, 32, 32, device=dev)
        radii = [_bounding_radius(o) for o in self.objects]
        self._cell = max(radii, default=0.05) + self.mp_radius
        self._step_count = 0  # the contact step, passed to the grid kernel by value
        self._no_counter = wp.empty(0, dtype=int, device=dev)
        self.reset(robot.neutral_q())

    # construction -----------------------------------------------------------------------------------------------
    def _build(self, table_friction: float) -> tuple[newton.Model, list[int], list[int]]:
        """Floor, table (a static box) and one free body per object."""
        b = newton.ModelBuilder()
        b.add_ground_plane(cfg=newton.ModelBuilder.ShapeConfig(mu=table_friction))
        tx, ty, tz = self.table_size
        cx, cy = self.table_center
        table = b.add_shape_box(
            -1,
            xform=wp.transform((cx, cy, self.table_height - tz / 2), wp.quat_identity()),
            hx=tx / 2,
            hy=ty / 2,
            hz=tz / 2,
            cfg=newton.ModelBuilder.ShapeConfig(mu=table_friction),
            label="table",
        )
        bodies, shapes = [], []
        for o in self.objects:
            center = self._start_center(o)
            xform = wp.transform(center, wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), float(o.yaw)))
            body = b.add_body(xform=xform, label=o.name)
            cfg = newton.ModelBuilder.ShapeConfig(density=o.mass / _volume(o), mu=o.friction)
            if o.kind == "box":
                hx, hy, hz = (float(s) / 2 for s in o.size)
                shapes.append(b.add_shape_box(body, hx=hx, hy=hy, hz=hz, cfg=cfg, label=o.name))
            else:
                radius, height = (float(s) for s in o.size)
                shapes.append(b.add_shape_cylinder(body, radius=radius, half_height=height / 2, cfg=cfg, label=o.name))
            bodies.append(body)
        return b.finalize(device=self.device), bodies, [*shapes, table]

    def _start_center(self, o: ObjectSpec) -> tuple[float, float, float]:
        pos = [float(v) for v in np.asarray(o.position, dtype=np.float64).reshape(-1)]
        rest = self.table_height + o.half_height
        if len(pos) == 2:
            return (pos[0], pos[1], rest)
        tx, ty, _ = self.table_size
        over = abs(pos[0] - self.table_center[0]) <= tx / 2 and abs(pos[1] - self.table_center[1]) <= ty / 2
        if over and pos[2] < rest - 1e-4:
            raise ValueError(
                f"object {o.name!r} starts inside the table: centre z = {pos[2]:.4f} m, resting height {rest:.4f} m"
            )
        return (pos[0], pos[1], pos[2])

    # simulation -------------------------------------------------------------------------------------------------
    def reset(self, q) -> None:
        """Put the robot at ``q`` ``(n_dof,)`` (MPs at rest) and every object at its spec pose, at rest."""
        points = self._points_of(q)
        for a in (self._point_start, self._point_end, self._point_q):
            a.assign(points)
        self._point_qd.zero_()
        for state in (self.state, self._next):
            if self.model.body_count:
                wp.copy(state.joint_q, self.model.joint_q)
                state.joint_qd.zero_()
                newton.eval_fk(self.model, state.joint_q, state.joint_qd, state)
                state.clear_forces()
        if isinstance(self.solver, newton.solvers.SolverSteel):
            self.solver.reset(self.state)
        self._anchor_step.fill_(-(2**30))
        self._tactile.zero_()
        self._depth.zero_()
        self._wrench.zero_()
        self.q = np.asarray(q, dtype=np.float32).copy()
        self.time = 0.0

    def step(self, q_next) -> StepInfo:
        """Move the robot to ``q_next`` ``(n_dof,)`` over one control step and simulate it.

        Raises:
            ValueError: ``q_next`` has the wrong shape or is not finite.
            SceneError: An object's state became non-finite or faster than the limits.
        """
        info = self.step_points(self._points_of(q_next))
        self.q = np.asarray(q_next, dtype=np.float32).copy()
        return info

    def step_points(self, points_next) -> StepInfo:
        """Move the MPs to ``points_next`` ``(n_points, 3)`` [m] over one control step and simulate it.

        ``step`` calls this with the FK of ``q_next``; call it directly to drive the MPs from elsewhere (recorded
        or measured morphologies). ``q`` is left unchanged.
        """
        points_next = np.asarray(points_next, dtype=np.float32)
        n = self.skin.n_points
        if points_next.shape != (n, 3) or not np.all(np.isfinite(points_next)):
            raise ValueError(f"points_next must be a finite ({n}, 3) array of MP positions, got {points_next.shape}")
        self._point_end.assign(points_next)
        m, weight = self.model, 1.0 / self.substeps
        for s in range(self.substeps):
            launch_begin_contact_substep(
                self._point_start,
                self._point_end,
                (s + 1) / self.substeps,
                1.0 / self.control_dt,
                s == 0,
                self._point_q,
                self._point_qd,
                self.state.body_f,
                self._no_counter,
                *self._step_sums,
            )
            self._grid.build(self._point_q, self._cell, groups=self._point_world)
            self._step_count += 1
            launch_point_shape_contacts(
                self._grid,
                self._point_q,
                self._point_qd,
                n,
                self.mp_radius,
                self._contact_shape,
                m.shape_type,
                m.shape_scale,
                m.shape_transform,
                m.shape_body,
                m.shape_material_mu,
                self.state.body_q,
                self.state.body_qd,
                m.body_com,
                self.contact_stiffness,
                self.contact_damping,
                self.friction_stiffness,
                self._step_count,
                weight,
                self._anchor_step,
                self._anchor_local,
                self._tactile,
                self._depth,
                self._wrench,
                self.state.body_f,
            )
            if s % self.collide_every == 0:
                self.pipeline.collide(self.state, self.contacts)
            self.solver.step(self.state, self._next, self._control, self.contacts, self.sim_dt)
            self.state, self._next = self._next, self.state
        wp.copy(self._point_start, self._point_end)
        self.time += self.control_dt
        self._check_objects()
        depth = self._depth.numpy()[0].copy()
        wrench = self._wrench.numpy()[0, : len(self.objects)].astype(np.float64)
        return StepInfo(
            tactile=self.tactile,
            contact=depth > 0.0,
            penetration=depth,
            object_poses=self.object_poses(),
            object_force=np.linalg.norm(wrench[:, :3], axis=1),
            object_wrench=wrench,
            time=self.time,
        )

    def _check_objects(self) -> None:
        if not self.objects:
            return
        q = self.state.body_q.numpy()[self.object_bodies]
        qd = self.state.body_qd.numpy()[self.object_bodies]
        for i, name in enumerate(self.object_names):
            if not (np.all(np.isfinite(q[i])) and np.all(np.isfinite(qd[i]))):
                raise SceneError(f"object {name!r}: state became non-finite at t = {self.time:.3f} s")
            v, w = float(np.linalg.norm(qd[i, :3])), float(np.linalg.norm(qd[i, 3:]))
            if v > self.max_speed:
                raise SceneError(
                    f"object {name!r}: speed {v:.3g} m/s exceeds max_speed = {self.max_speed} m/s at "
                    f"t = {self.time:.3f} s (contact too stiff for the step, or the robot moved too far in one step)"
                )
            if w > self.max_angular_speed:
                raise SceneError(
                    f"object {name!r}: angular speed {w:.3g} rad/s exceeds max_angular_speed = "
                    f"{self.max_angular_speed} rad/s at t = {self.time:.3f} s"
                )

    def _points_of(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=np.float32)
        if q.shape != (self.robot.dof_count,):
            raise ValueError(f"q must have shape ({self.robot.dof_count},), got {q.shape}")
        return self.kinematics.points(q)

    # queries ----------------------------------------------------------------------------------------------------
    @property
    def tactile(self) -> np.ndarray:
        """``(n_points,)`` normal force per MP [N] of the latest control step (mean over its substeps)."""
        return self._tactile.numpy()[0].copy()

    def object_poses(self) -> dict[str, np.ndarray]:
        """``{name: (7,)}`` object poses (px, py, pz, qx, qy, qz, qw) [m], float64."""
        if not self.objects:
            return {}
        q = self.state.body_q.numpy()
        return {n: q[b].astype(np.float64) for n, b in zip(self.object_names, self.object_bodies, strict=True)}

    def object_velocities(self) -> dict[str, np.ndarray]:
        """``{name: (6,)}`` COM linear [m/s] and angular [rad/s] velocities, world frame, float64."""
        if not self.objects:
            return {}
        qd = self.state.body_qd.numpy()
        return {n: qd[b].astype(np.float64) for n, b in zip(self.object_names, self.object_bodies, strict=True)}

    def mp_positions(self) -> np.ndarray:
        """``(n_points, 3)`` MP world positions at the end of the latest step [m]."""
        return self._point_start.numpy().copy()


def _volume(o: ObjectSpec) -> float:
    if o.kind == "box":
        return float(np.prod(o.size))
    radius, height = o.size
    return math.pi * float(radius) ** 2 * float(height)


def _bounding_radius(o: ObjectSpec) -> float:
    half = np.asarray(o.size, dtype=np.float64) / 2.0
    if o.kind == "box":
        return float(np.linalg.norm(half))
    return float(math.hypot(o.size[0], half[1]))
