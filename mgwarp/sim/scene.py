"""One Newton scene of ``n_worlds`` copies of the table, the objects and the robot's skin MPs.

Every world is a Newton world of one model (``ModelBuilder.replicate``); the floor is shared (world -1). Objects
collide with their own world's table and objects only (Newton's pipeline filters pairs by ``shape_world``), and the
MPs of world ``e`` touch only the contact shapes listed for world ``e`` (``kernels/contact.py``). A single
environment is ``n_worlds=1``. ``SolverSteel`` (default) solves all worlds at once and ``step`` is capturable in a
CUDA graph. A control step is device work only: Warp or torch input on the device, no host synchronisation, no
Python-side value checks; ``check()`` is the NaN/explosion guard, and ``info(world)`` the host-side view of one
world's latest step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from ..devices import warp_device
from ..kernels.contact import (
    launch_begin_contact_substep,
    launch_point_shape_contacts,
    launch_point_shape_contacts_all_pairs,
)
from ..kernels.control import launch_flag_nonfinite_rows, launch_gather_body_transforms
from ..kernels.fk import launch_skin_points
from ..robot import Robot
from ..skin import Skin
from .config import ObjectSpec, SceneConfig, SceneError, make_solver

NO_ANCHOR = -(2**30)  # anchor step of a pair that never touched


@dataclass
class StepInfo:
    """One world's latest control step, on the host (``Scene.info``).

    Attributes:
        tactile: ``(n_points,)`` normal force each MP exerts on objects and the table, mean over the substeps [N].
        contact: ``(n_points,)`` bool, the MP touched something during the step.
        penetration: ``(n_points,)`` deepest penetration of each MP during the step [m].
        object_poses: ``{name: (7,)}`` poses (px, py, pz, qx, qy, qz, qw) at the end of the step, float64.
        object_force: ``(n_objects,)`` magnitude of the mean MP force on each object [N].
        object_wrench: ``(n_objects, 6)`` mean MP wrench on each object: force [N], torque about its COM [N m].
        time: Simulated time at the end of the step [s].
    """

    tactile: np.ndarray
    contact: np.ndarray
    penetration: np.ndarray
    object_poses: dict[str, np.ndarray]
    object_force: np.ndarray
    object_wrench: np.ndarray
    time: float


class Scene:
    """``n_worlds`` independent copies of a table, its objects and the robot's skin MPs in one Newton model.

    Arrays are world-first: ``(n_worlds, n_points)``, ``(n_worlds, n_objects)``.

    Args:
        robot: The robot (stands at the origin of every world, X forward, Z up).
        skin: Its skin; every MP is a contact sphere of ``config.mp_radius``.
        objects: The objects on the table, the same in every world.
        n_worlds: Number of worlds (Newton worlds in one model).
        config: The physics settings (``SceneConfig()``: Steel, 5 substeps of 2 ms, collision every substep).
        device: Warp device (a string, ``torch.device`` or Warp device).
        object_offsets: ``(n_worlds, n_objects, 2)`` xy offsets [m], or ``(n_worlds, n_objects, 3)`` xy offsets
            and yaw offsets [rad], of each world's object start poses (default 0); see ``set_object_offsets``.
        capture: Replay ``step`` from a graph captured once; None (default): on CUDA devices with
            ``contact="all_pairs"``. CPU capture (Warp's API capture) works too and is there for tests.

    Attributes:
        model: The ``newton.Model`` (floor, n_worlds tables and object sets; not the robot).
        state: The current ``newton.State``.
        command: ``(n_worlds, n_dof)`` Warp input buffer ``simulate`` reads (``step`` copies into it).
        object_bodies: ``(n_worlds, n_objects)`` Newton body index of each object, int.
        contact_shapes: ``(n_worlds, n_objects + 1)`` Newton shape index of each object, then the table, int.
        steps: Control steps since ``reset``.
    """

    def __init__(
        self,
        robot: Robot,
        skin: Skin,
        objects: list[ObjectSpec],
        n_worlds: int = 1,
        config: SceneConfig | None = None,
        device: Any = "cpu",
        object_offsets=None,
        capture: bool | None = None,
    ):
        import newton

        if int(n_worlds) < 1:
            raise ValueError(f"n_worlds must be >= 1, got {n_worlds}")
        config = SceneConfig() if config is None else config
        config.validate()
        names = [o.name for o in objects]
        if len(set(names)) != len(names):
            raise ValueError(f"object names must be unique, got {names}")
        for o in objects:
            o.validate()
        skin.check_robot(robot)
        self.config = config
        self.robot, self.skin, self.n_worlds = robot, skin, int(n_worlds)
        self.objects, self.object_names = list(objects), names
        self.device = warp_device(device)
        is_cuda = wp.get_device(self.device).is_cuda
        self.capture = (is_cuda and config.contact == "all_pairs") if capture is None else bool(capture)
        if self.capture and config.contact == "grid":
            raise ValueError("contact='grid' passes its step counter as a launch argument: it cannot be captured")

        self.model = self._build()
        self._index_worlds()
        self.solver = make_solver(self.model, config)
        self.pipeline = newton.CollisionPipeline(self.model)
        self.contacts = self.pipeline.contacts()
        self.state, self._next = self.model.state(), self.model.state()
        self._control = self.model.control()

        dev, E, n, k = self.device, self.n_worlds, skin.n_points, self.contact_shapes.shape[1]
        self._robot = robot.arrays(dev)
        self._skin_link, self._skin_local, _ = skin.arrays(dev)
        self.command = wp.zeros((E, robot.dof_count), dtype=float, device=dev)
        self._q = wp.zeros((E, robot.dof_count), dtype=float, device=dev)
        self._robot_body_q = wp.zeros((E, robot.body_count), dtype=wp.transform, device=dev)
        self._contact_shape = wp.array(self.contact_shapes, dtype=int, device=dev)
        self._object_body = wp.array(self.object_bodies, dtype=int, device=dev)
        self._anchor_step = wp.zeros((E, k, n), dtype=int, device=dev)
        self._anchor_local = wp.zeros((E, k, n), dtype=wp.vec3, device=dev)
        self._point_start, self._point_end, self._point_q, self._point_qd = (
            wp.zeros((E, n), dtype=wp.vec3, device=dev) for _ in range(4)
        )
        self._tactile = wp.zeros((E, n), dtype=float, device=dev)
        self._depth = wp.zeros((E, n), dtype=float, device=dev)
        self._wrench = wp.zeros((E, k), dtype=wp.spatial_vector, device=dev)
        self._flat = {
            "start": self._point_start.flatten(),
            "end": self._point_end.flatten(),
            "q": self._point_q.flatten(),
            "qd": self._point_qd.flatten(),
            "tactile": self._tactile.flatten(),
            "depth": self._depth.flatten(),
            "wrench": self._wrench.flatten(),
        }
        self._object_poses = wp.zeros((E, len(self.objects)), dtype=wp.transform, device=dev)
        self._contact_step = wp.zeros(1, dtype=int, device=dev)
        self._bad_command = wp.zeros(E, dtype=int, device=dev)
        if config.contact == "grid":
            self._grid = wp.HashGrid(32, 32, 32, device=dev)
            self._point_world = wp.array(np.repeat(np.arange(E, dtype=np.int32), n), dtype=wp.int32, device=dev)
            self._grid_step = 0
        self._cell = max((o.bounding_radius for o in self.objects), default=0.05) + config.mp_radius
        self._graph = None
        self.steps = 0
        if object_offsets is not None:
            self.set_object_offsets(object_offsets)
        self.reset(robot.neutral_q())
        if self.capture:
            self._graph = _capture_graph(self.simulate, self.device)
            self.reset(robot.neutral_q())

    # settings, read from the config -----------------------------------------------------------------------------
    @property
    def control_dt(self) -> float:
        """Simulated time per control step [s]."""
        return self.config.control_dt

    @property
    def mp_radius(self) -> float:
        """Radius of each MP sphere [m]."""
        return self.config.mp_radius

    @property
    def table_top(self) -> float:
        """Height of the table top [m]."""
        return self.config.table_height

    # construction -----------------------------------------------------------------------------------------------
    def _build(self):
        """Floor (world -1), then per world: the table (a static box) and one free body per object."""
        import newton

        c = self.config
        env = newton.ModelBuilder()
        tx, ty, tz = c.table_size
        cx, cy = c.table_center
        env.add_shape_box(
            -1,
            xform=wp.transform((cx, cy, c.table_height - tz / 2), wp.quat_identity()),
            hx=tx / 2,
            hy=ty / 2,
            hz=tz / 2,
            cfg=newton.ModelBuilder.ShapeConfig(mu=c.table_friction),
            label="table",
        )
        for o in self.objects:
            center = self._start_center(o)
            xform = wp.transform(center, wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), float(o.yaw)))
            body = env.add_body(xform=xform, label=o.name)
            cfg = newton.ModelBuilder.ShapeConfig(density=o.mass / o.volume, mu=o.friction)
            if o.kind == "box":
                hx, hy, hz = (float(s) / 2 for s in o.size)
                env.add_shape_box(body, hx=hx, hy=hy, hz=hz, cfg=cfg, label=o.name)
            else:
                radius, height = (float(s) for s in o.size)
                env.add_shape_cylinder(body, radius=radius, half_height=height / 2, cfg=cfg, label=o.name)
        b = newton.ModelBuilder()
        b.add_ground_plane(cfg=newton.ModelBuilder.ShapeConfig(mu=c.table_friction))
        b.replicate(env, self.n_worlds)
        return b.finalize(device=self.device)

    def _start_center(self, o: ObjectSpec) -> tuple[float, float, float]:
        """Resting height for ``(x, y)``; an ``(x, y, z)`` start inside the table is refused."""
        c = self.config
        pos = [float(v) for v in np.asarray(o.position, dtype=np.float64).reshape(-1)]
        rest = c.table_height + o.half_height
        if len(pos) == 2:
            return (pos[0], pos[1], rest)
        tx, ty, _ = c.table_size
        over = abs(pos[0] - c.table_center[0]) <= tx / 2 and abs(pos[1] - c.table_center[1]) <= ty / 2
        if over and pos[2] < rest - 1e-4:
            raise ValueError(
                f"object {o.name!r} starts inside the table: centre z = {pos[2]:.4f} m, resting height {rest:.4f} m"
            )
        return (pos[0], pos[1], pos[2])

    def _index_worlds(self) -> None:
        """Per-world shape and body indices (a world's entities keep the per-world builder's order)."""
        E, n_obj = self.n_worlds, len(self.objects)
        shape_world, body_world = self.model.shape_world.numpy(), self.model.body_world.numpy()
        shapes = np.flatnonzero(shape_world >= 0)
        shapes = shapes[np.argsort(shape_world[shapes], kind="stable")].reshape(E, 1 + n_obj)  # table, objects
        bodies = np.flatnonzero(body_world >= 0)
        bodies = bodies[np.argsort(body_world[bodies], kind="stable")].reshape(E, n_obj)
        shape_body = self.model.shape_body.numpy()
        assert np.all(shape_body[shapes[:, 0]] == -1) and np.array_equal(shape_body[shapes[:, 1:]], bodies)
        self.object_bodies = bodies.astype(np.int32)
        self.contact_shapes = np.concatenate([shapes[:, 1:], shapes[:, :1]], axis=1).astype(np.int32)
        joint_of_body = np.full(self.model.body_count, -1, dtype=np.int64)
        joint_of_body[self.model.joint_child.numpy()] = np.arange(self.model.joint_count)
        self._object_q_start = self.model.joint_q_start.numpy()[joint_of_body[bodies]]  # free joints: (p, quat)
        self._object_qd_start = self.model.joint_qd_start.numpy()[joint_of_body[bodies]]
        self._start_xy = np.array([self._start_center(o)[:2] for o in self.objects], dtype=np.float64).reshape(n_obj, 2)
        self._start_yaw = np.array([float(o.yaw) for o in self.objects], dtype=np.float64)

    def set_object_offsets(self, object_offsets) -> None:
        """Start each world's objects at their spec pose moved by ``object_offsets``: ``(n_worlds, n_objects, 2)``
        xy [m], or ``(n_worlds, n_objects, 3)`` xy [m] and yaw about the vertical [rad].

        Takes effect at the next ``reset``. Objects stay at their spec height; one moved off the table falls.
        """
        E, n_obj = self.n_worlds, len(self.objects)
        off = np.asarray(object_offsets, dtype=np.float64)
        if off.ndim != 3 or off.shape[:2] != (E, n_obj) or off.shape[2] not in (2, 3) or not np.isfinite(off).all():
            raise ValueError(
                f"object_offsets must be a finite ({E}, {n_obj}, 2) array of xy offsets [m] or ({E}, {n_obj}, 3) "
                f"with yaw offsets [rad], got shape {off.shape}"
            )
        joint_q = self.model.joint_q.numpy().copy()
        xy = self._start_xy[None] + off[..., :2]  # float64 sums, as a scene built at position + offset would
        s = self._object_q_start
        joint_q[s] = xy[..., 0].astype(np.float32)
        joint_q[s + 1] = xy[..., 1].astype(np.float32)
        if off.shape[2] == 3:
            half = 0.5 * (self._start_yaw[None] + off[..., 2])
            joint_q[s + 3] = 0.0
            joint_q[s + 4] = 0.0
            joint_q[s + 5] = np.sin(half).astype(np.float32)
            joint_q[s + 6] = np.cos(half).astype(np.float32)
        self.model.joint_q.assign(joint_q)
        import newton

        state = self.model.state()
        newton.eval_fk(self.model, self.model.joint_q, self.model.joint_qd, state)
        wp.copy(self.model.body_q, state.body_q)

    def move_object(self, world: int, name: str, dxy) -> None:
        """Move ``world``'s object ``name`` by ``dxy`` ``(dx, dy)`` [m] now, at rest (a disturbance mid-run; the
        other worlds' states are left as they are). Host work, not the fast path."""
        if not 0 <= int(world) < self.n_worlds or name not in self.object_names:
            raise ValueError(f"no object {name!r} in world {world} (worlds 0-{self.n_worlds - 1}: {self.object_names})")
        d = np.asarray(dxy, dtype=np.float64).reshape(-1)
        if d.shape != (2,) or not np.isfinite(d).all():
            raise ValueError(f"dxy must be a finite (dx, dy) [m], got {dxy}")
        i = self.object_names.index(name)
        start, body = int(self._object_q_start[world, i]), int(self.object_bodies[world, i])
        for state in (self.state, self._next):
            joint_q = state.joint_q.numpy()
            joint_q[start : start + 2] += d.astype(np.float32)
            state.joint_q.assign(joint_q)
            joint_qd = state.joint_qd.numpy()
            qd_start = int(self._object_qd_start[world, i])
            joint_qd[qd_start : qd_start + 6] = 0.0
            state.joint_qd.assign(joint_qd)
            qd = state.body_qd.numpy()
            qd[body] = 0.0
            state.body_qd.assign(qd)
            body_q = state.body_q.numpy()
            body_q[body, :2] += d.astype(np.float32)
            state.body_q.assign(body_q)
        self._gather_poses()

    # simulation -------------------------------------------------------------------------------------------------
    def reset(self, q) -> None:
        """Put every world's robot at ``q`` ``(n_worlds, n_dof)`` or ``(n_dof,)`` (MPs at rest) and its objects at
        their start poses, at rest. Validates ``q`` on the host (reset is not on the fast path)."""
        import newton

        q = _host_array(q, np.float32)
        n = self.robot.dof_count
        if q.shape == (n,):
            q = np.broadcast_to(q, (self.n_worlds, n))
        if q.shape != (self.n_worlds, n) or not np.all(np.isfinite(q)):
            raise ValueError(f"q must be a finite ({self.n_worlds}, {n}) or ({n},) array, got shape {q.shape}")
        self.command.assign(np.ascontiguousarray(q))
        self._points_of_command()
        wp.copy(self._point_start, self._point_end)
        wp.copy(self._point_q, self._point_end)
        self._point_qd.zero_()
        wp.copy(self._q, self.command)
        for state in (self.state, self._next):
            if self.model.body_count:
                wp.copy(state.joint_q, self.model.joint_q)
                state.joint_qd.zero_()
                newton.eval_fk(self.model, state.joint_q, state.joint_qd, state)
                state.clear_forces()
        if isinstance(self.solver, newton.solvers.SolverSteel):
            self.solver.reset(self.state)
        self._anchor_step.fill_(NO_ANCHOR)
        self._contact_step.zero_()
        self._bad_command.zero_()
        self._tactile.zero_()
        self._depth.zero_()
        self._wrench.zero_()
        self._gather_poses()
        self.steps = 0

    def step(self, q_next) -> None:
        """Move every world's robot to ``q_next`` ``(n_worlds, n_dof)`` over one control step and simulate it.

        ``q_next``: a Warp float32 array or a torch tensor on this scene's device (numpy is accepted, at the cost
        of an upload). Only shapes and devices are checked; non-finite values are reported by ``check``. Nothing
        here waits for the device.
        """
        wp.copy(self.command, _device_rows(q_next, (self.n_worlds, self.robot.dof_count), self.device, "q_next"))
        if self._graph is not None:
            wp.capture_launch(self._graph)
        else:
            self.simulate()
        self.steps += 1

    def step_points(self, points_next) -> None:
        """Move the MPs to ``points_next`` ``(n_worlds, n_points, 3)`` [m] (or ``(n_points, 3)`` for one world)
        over one control step and simulate it: drive the skin from elsewhere (recorded or measured morphologies).
        ``q`` is left unchanged. Checked on the host (not the fast path).

        Raises:
            ValueError: Wrong shape or non-finite points.
            SceneError: As ``check``.
        """
        p = _host_array(points_next, np.float32)
        E, n = self.n_worlds, self.skin.n_points
        if p.shape == (n, 3) and E == 1:
            p = p[None]
        if p.shape != (E, n, 3) or not np.all(np.isfinite(p)):
            raise ValueError(
                f"points_next must be a finite ({E}, {n}, 3) array of MP positions [m], got shape {p.shape}"
            )
        self._point_end.assign(np.ascontiguousarray(p))
        self._substeps()
        self.steps += 1
        self.check()

    def simulate(self) -> None:
        """Launch one control step's device work, reading ``command``: FK of the MPs, then per substep MP motion,
        MP contacts, Newton collision and solver step. Launches only (capturable); ``step`` calls it."""
        self._points_of_command()
        launch_flag_nonfinite_rows(self.command, self._bad_command)
        self._substeps()
        wp.copy(self._q, self.command)

    def _substeps(self) -> None:
        c, f = self.config, self._flat
        substeps, weight = int(c.substeps), 1.0 / int(c.substeps)
        for s in range(substeps):
            launch_begin_contact_substep(
                f["start"],
                f["end"],
                (s + 1) / substeps,
                1.0 / c.control_dt,
                s == 0,
                f["q"],
                f["qd"],
                self.state.body_f,
                self._contact_step,
                f["tactile"],
                f["depth"],
                f["wrench"],
            )
            if self.state.particle_count:
                self.state.particle_f.zero_()
            self._contacts(weight)
            if s % int(c.collide_every) == 0:
                self.pipeline.collide(self.state, self.contacts)
            self.solver.step(self.state, self._next, self._control, self.contacts, c.sim_dt)
            if s == substeps - 1 and substeps % 2 == 1:
                self.state.assign(self._next)  # the result stays in self.state's arrays (what a graph replays)
            else:
                self.state, self._next = self._next, self.state
        wp.copy(self._point_start, self._point_end)
        self._gather_poses()

    def _points_of_command(self) -> None:
        self._robot.body_transforms(self.command, self._robot_body_q)
        launch_skin_points(self._skin_link, self._skin_local, self._robot_body_q, self._point_end)

    def _contacts(self, weight: float) -> None:
        c, m, s = self.config, self.model, self.state
        shape_args = (m.shape_type, m.shape_scale, m.shape_transform, m.shape_body, m.shape_material_mu)
        body_args = (s.body_q, s.body_qd, m.body_com)
        law = (c.contact_stiffness, c.contact_damping, c.stick_stiffness)
        outputs = (self._anchor_step, self._anchor_local, self._tactile, self._depth, self._wrench, s.body_f)
        if c.contact == "all_pairs":
            launch_point_shape_contacts_all_pairs(
                self._point_q,
                self._point_qd,
                c.mp_radius,
                self._contact_shape,
                *shape_args,
                *body_args,
                *law,
                self._contact_step,
                weight,
                *outputs,
            )
            return
        self._grid.build(self._flat["q"], self._cell, groups=self._point_world)
        self._grid_step += 1
        launch_point_shape_contacts(
            self._grid,
            self._flat["q"],
            self._flat["qd"],
            self.skin.n_points,
            c.mp_radius,
            self._contact_shape,
            *shape_args,
            *body_args,
            *law,
            self._grid_step,
            weight,
            *outputs,
        )

    def _gather_poses(self) -> None:
        if self.objects:
            launch_gather_body_transforms(self.state.body_q, self._object_body, self._object_poses)

    def check(self) -> None:
        """The NaN/explosion guard (waits for the device): raises ``SceneError`` naming the first bad world.

        Raises:
            SceneError: A command since ``reset`` was non-finite, or an object's state is non-finite or faster
                than ``max_speed`` / ``max_angular_speed``.
        """
        bad = np.flatnonzero(self._bad_command.numpy())
        if bad.size:
            raise SceneError(
                f"world {bad[0]}: a robot command q_next was non-finite (NaN or inf) in a step before "
                f"t = {self.time:.3f} s; its MPs touched nothing{_more(bad)}"
            )
        if not self.objects:
            return
        c = self.config
        q = self.state.body_q.numpy()[self.object_bodies]  # (n_worlds, n_objects, 7)
        qd = self.state.body_qd.numpy()[self.object_bodies]
        finite = np.isfinite(q).all(axis=-1) & np.isfinite(qd).all(axis=-1)
        v = np.linalg.norm(np.where(finite[..., None], qd[..., :3], 0.0), axis=-1)
        w = np.linalg.norm(np.where(finite[..., None], qd[..., 3:], 0.0), axis=-1)
        for mask, what in (
            (~finite, lambda e, i: "state became non-finite"),
            (
                v > c.max_speed,
                lambda e, i: (
                    f"speed {v[e, i]:.3g} m/s exceeds max_speed = {c.max_speed} m/s (contact too stiff for the "
                    "step, or the robot moved too far in one step)"
                ),
            ),
            (
                w > c.max_angular_speed,
                lambda e, i: (
                    f"angular speed {w[e, i]:.3g} rad/s exceeds max_angular_speed = {c.max_angular_speed} rad/s"
                ),
            ),
        ):
            worlds = np.flatnonzero(mask.any(axis=1))
            if worlds.size:
                e = int(worlds[0])
                i = int(np.flatnonzero(mask[e])[0])
                raise SceneError(
                    f"world {e}: object {self.object_names[i]!r}: {what(e, i)} at t = {self.time:.3f} s{_more(worlds)}"
                )

    # queries (device arrays, no copies: valid until the next step) ----------------------------------------------
    @property
    def time(self) -> float:
        """Simulated time since ``reset`` [s]."""
        return self.steps * self.config.control_dt

    @property
    def q(self) -> wp.array:
        """``(n_worlds, n_dof)`` current robot configurations (the last command)."""
        return self._q

    @property
    def tactile(self) -> wp.array:
        """``(n_worlds, n_points)`` normal force per MP [N] of the latest control step (mean over its substeps)."""
        return self._tactile

    @property
    def penetration(self) -> wp.array:
        """``(n_worlds, n_points)`` deepest penetration of each MP during the latest control step [m]."""
        return self._depth

    def object_poses(self) -> wp.array:
        """``(n_worlds, n_objects)`` ``wp.transform`` object poses (px, py, pz, qx, qy, qz, qw) [m] at the end of
        the latest step; ``.numpy()`` and ``wp.to_torch`` give ``(n_worlds, n_objects, 7)``."""
        return self._object_poses

    def object_wrench(self) -> wp.array:
        """``(n_worlds, n_objects)`` ``wp.spatial_vector`` mean MP wrench on each object during the latest step:
        force [N], torque about its COM [N m], world frame."""
        return self._wrench[:, : len(self.objects)]

    def mp_positions(self) -> wp.array:
        """``(n_worlds, n_points)`` ``wp.vec3`` MP world positions at the end of the latest step [m]."""
        return self._point_start

    def object_velocities(self, world: int = 0) -> dict[str, np.ndarray]:
        """``{name: (6,)}`` COM linear [m/s] and angular [rad/s] velocities of ``world``'s objects (host copy)."""
        qd = self.state.body_qd.numpy()
        return {n: qd[b].astype(np.float64) for n, b in zip(self.object_names, self.object_bodies[world], strict=True)}

    def info(self, world: int = 0) -> StepInfo:
        """Host copy of ``world``'s latest control step (waits for the device)."""
        if not 0 <= int(world) < self.n_worlds:
            raise ValueError(f"world must lie in [0, {self.n_worlds}), got {world}")
        depth = self._depth.numpy()[world].copy()
        wrench = self._wrench.numpy()[world, : len(self.objects)].astype(np.float64)
        poses = self._object_poses.numpy()[world].astype(np.float64)
        return StepInfo(
            tactile=self._tactile.numpy()[world].copy(),
            contact=depth > 0.0,
            penetration=depth,
            object_poses={n: poses[i] for i, n in enumerate(self.object_names)},
            object_force=np.linalg.norm(wrench[:, :3], axis=1),
            object_wrench=wrench,
            time=self.time,
        )


def _more(indices: np.ndarray) -> str:
    return f" (and {indices.size - 1} more worlds)" if indices.size > 1 else ""


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def _host_array(x, dtype) -> np.ndarray:
    if isinstance(x, wp.array):
        return x.numpy().astype(dtype)
    if _is_torch(x):
        return x.detach().cpu().numpy().astype(dtype)
    return np.asarray(x, dtype=dtype)


def _device_rows(x, shape: tuple[int, int], device: str, name: str) -> wp.array:
    """View a Warp array / torch tensor (or upload a numpy array) as ``shape`` float32 on ``device``: shape and
    device checks only (metadata), so no host synchronisation."""
    if isinstance(x, wp.array):
        if x.dtype != wp.float32 or str(x.device) != device:
            raise ValueError(
                f"{name} must be a float32 array on {device}, got {wp.types.type_repr(x.dtype)} on {x.device}"
            )
        a = x
    elif _is_torch(x):
        import torch

        if wp.device_from_torch(x.device) != wp.get_device(device):
            raise ValueError(f"{name} must be on {device}, got a torch tensor on {x.device}")
        t = x.detach().to(torch.float32).contiguous()
        if t.is_cuda:  # Warp's stream must not read before torch's stream has written
            wp.get_stream(device).wait_stream(wp.stream_from_torch(t.device))
        a = wp.from_torch(t, dtype=wp.float32)
    else:
        a = wp.array(np.ascontiguousarray(x, dtype=np.float32), dtype=float, device=device)
    if tuple(a.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(a.shape)}")
    return a


def _capture_graph(fn, device: str):
    """Capture ``fn()`` (Warp and Newton launches only) into a graph on ``device``, after one eager warm-up run
    (modules loaded, lazily allocated buffers made); the caller resets the state it changed."""
    fn()
    with wp.ScopedCapture(device=device) as capture:
        fn()
    return capture.graph
