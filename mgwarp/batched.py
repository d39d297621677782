"""Many environments in one Newton model, and closed-loop control of all of them on the device.

``BatchedScene`` is ``n_envs`` copies of ``Scene``'s world (table + objects) in one Newton model, one Newton world
per environment (``ModelBuilder.replicate``); the floor is shared (world -1). Objects collide with their own
world's table and objects only (Newton's pipeline filters pairs by ``shape_world``), and the robot's MPs of
environment ``e`` touch only the contact shapes listed for world ``e`` (``kernels/contact.py``). ``SolverSteel``
(Scene's default) solves all worlds at once (world-serial rows, one fused sweep per world) and supports CUDA-graph
capture of ``step``; ``solver="xpbd"`` works too. A control step is device work only: Warp or torch input on the
device, no host synchronisation, no Python-side value checks; ``check()`` is the NaN/explosion guard, to call every
K steps.

``BatchedLoop`` is one closed-loop control step for every environment: the target morphology of the current step
of a plan, a batched controller (``BatchedDLS``: the DLS IK over the batch; ``BatchedLearned``: one model forward
over the batch), then the scene step. On CUDA the whole step is captured once and replayed (a Warp graph; with
the learned controller, a torch CUDA graph that contains the Warp launches, both on one stream); on CPU it runs
eagerly. ``evaluate_batched`` uses it for a robustness evaluation over thousands of perturbed environments.
"""

from __future__ import annotations

import contextlib
import copy
import inspect
import json
import time
import warnings
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import newton
import numpy as np
import warp as wp

from .control.controllers import Controller, DLSController, moving_points
from .control.planner import PlannerConfig, PushPlanner
from .control.tasks import TaskSpec
from .fileio import write_stream_atomic
from .ik import IKSolver
from .kernels.contact import (
    launch_advance_step_counter,
    launch_begin_contact_substep,
    launch_point_shape_contacts,
    launch_point_shape_contacts_all_pairs,
)
from .kernels.fk import launch_skin_points
from .kinematics import Kinematics
from .robot import Robot
from .scene import (
    DEFAULT_DT,
    ObjectSpec,
    Scene,
    SceneError,
    _bounding_radius,
    _volume,
    init_scene_settings,
    make_solver,
)
from .skin import Skin

wp.set_module_options({"enable_backward": False})

CONTACT_METHODS = ("all_pairs", "grid")
BATCHED_CONTROLLERS = ("dls", "learned")
PLAN_FORMAT = "mgwarp-plan-1"
NO_ANCHOR = -(2**30)  # anchor step of a pair that never touched


# kernels ----------------------------------------------------------------------------------------------------------
@wp.kernel
def flag_nonfinite_rows(
    values: wp.array2d[float],  # (n_envs, n)
    # outputs
    flags: wp.array[int],  # (n_envs,) set to 1 where a row holds NaN or inf (latched: never cleared here)
):
    e, i = wp.tid()
    if not wp.isfinite(values[e, i]):
        flags[e] = 1


@wp.kernel
def gather_body_transforms(
    body_q: wp.array[wp.transform],  # (body_count,)
    index: wp.array2d[int],  # (n_envs, n_objects) body of each object
    # outputs
    out: wp.array2d[wp.transform],  # (n_envs, n_objects)
):
    e, i = wp.tid()
    out[e, i] = body_q[index[e, i]]


@wp.kernel
def broadcast_plan_row(
    plan_points: wp.array2d[wp.vec3],  # (T, n_points) planned morphologies [m]
    step: wp.array[int],  # (1,) current plan step (the last row once past the end)
    # outputs
    out: wp.array2d[wp.vec3],  # (n_envs, n_points) this step's target morphology per env [m]
):
    e, i = wp.tid()
    t = wp.min(step[0], plan_points.shape[0] - 1)
    out[e, i] = plan_points[t, i]


@wp.kernel
def gather_points(
    points: wp.array2d[wp.vec3],  # (n_envs, n_points) [m]
    index: wp.array[int],  # (k,)
    # outputs
    out: wp.array2d[wp.vec3],  # (n_envs, k) [m]
):
    e, k = wp.tid()
    out[e, k] = points[e, index[k]]


@wp.kernel
def clamp_rows(
    q: wp.array2d[float],  # (n_envs, n_dof)
    lower: wp.array[float],  # (n_dof,)
    upper: wp.array[float],
    # outputs
    out: wp.array2d[float],  # (n_envs, n_dof)
):
    e, i = wp.tid()
    out[e, i] = wp.clamp(q[e, i], lower[i], upper[i])


@wp.kernel
def limit_joint_step(
    q: wp.array2d[float],  # (n_envs, n_dof) current configuration
    q_want: wp.array2d[float],  # (n_envs, n_dof) the controller's raw next configuration
    lower: wp.array[float],  # (n_dof,)
    upper: wp.array[float],
    max_step: float,  # largest joint change per control step [rad or m]
    # outputs
    out: wp.array2d[float],  # (n_envs, n_dof)
):
    e, i = wp.tid()
    step = wp.clamp(q_want[e, i] - q[e, i], -max_step, max_step)
    out[e, i] = wp.clamp(q[e, i] + step, lower[i], upper[i])


@wp.kernel
def record_contact_errors(
    points: wp.array2d[wp.vec3],  # (n_envs, n_points) achieved MP positions [m]
    plan_points: wp.array2d[wp.vec3],  # (T, n_points) planned morphologies [m]
    contact_mp: wp.array2d[int],  # (T, n_slots) contact MPs of each plan step, -1 = none
    step: wp.array[int],  # (1,) current plan step
    # outputs
    error: wp.array3d[float],  # (T, n_envs, n_slots) |achieved - planned| [m] (untouched where no contact)
):
    e, c = wp.tid()
    t = step[0]
    if t >= plan_points.shape[0]:
        return
    mp = contact_mp[t, c]
    if mp < 0:
        return
    error[t, e, c] = wp.length(points[e, mp] - plan_points[t, mp])


# the scene --------------------------------------------------------------------------------------------------------
class BatchedScene:
    """``n_envs`` independent copies of ``Scene`` (table, objects, the robot's skin MPs) in one Newton model.

    Parameters after ``object_offsets`` mean what they mean for ``Scene`` and have its defaults (a test keeps them
    in step). Arrays are batch-first: ``(n_envs, n_points)``, ``(n_envs, n_objects)``.

    Args:
        robot, skin, objects: As for ``Scene``; every env has the same objects.
        n_envs: Number of environments (Newton worlds).
        device: Warp device.
        object_offsets: ``(n_envs, n_objects, 2)`` xy offsets of each env's object start positions [m]
            (default 0); see ``set_object_offsets``.
        contact: ``"all_pairs"`` (default): each MP tests its world's contact shapes (capturable, no broad phase);
            ``"grid"``: ``Scene``'s hash-grid kernel, eager only (its step counter is a launch argument).
        capture: Replay ``step`` from a graph captured once; ``None`` (default): on CUDA devices. CPU capture
            (Warp's API capture) works for Warp and Newton launches and is there for tests.

    Attributes:
        model: The ``newton.Model`` (floor, n_envs tables and object sets; not the robot).
        state: The current ``newton.State``.
        command: ``(n_envs, n_dof)`` Warp input buffer ``simulate`` reads (``step`` copies into it).
        object_bodies: ``(n_envs, n_objects)`` Newton body index of each object, int.
        contact_shapes: ``(n_envs, n_objects + 1)`` Newton shape index of each object, then the table, int.
        steps: Control steps since ``reset``.
    """

    def __init__(
        self,
        robot: Robot,
        skin: Skin,
        objects: list[ObjectSpec],
        n_envs: int,
        device: wp.context.Devicelike = "cpu",
        object_offsets=None,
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
        contact: str = "all_pairs",
        capture: bool | None = None,
    ):
        if int(n_envs) < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        if contact not in CONTACT_METHODS:
            raise ValueError(f"unknown contact method {contact!r}; expected one of {CONTACT_METHODS}")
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
        skin.check_robot(robot)
        self.robot, self.skin, self.n_envs = robot, skin, int(n_envs)
        self.contact = contact
        is_cuda = wp.get_device(self.device).is_cuda
        self.capture = is_cuda if capture is None else bool(capture)
        if self.capture and contact == "grid":
            raise ValueError("contact='grid' passes its step counter as a launch argument: it cannot be captured")

        self.model = self._build(float(table_friction))
        self._index_worlds()
        self.solver = make_solver(self.model, self.solver_name, self.solver_iterations, solver_options)
        self.pipeline = newton.CollisionPipeline(self.model)
        self.contacts = self.pipeline.contacts()
        self.state, self._next = self.model.state(), self.model.state()
        self._control = self.model.control()

        dev, E, n, k = self.device, self.n_envs, skin.n_points, self.contact_shapes.shape[1]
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
        self._flat = {
            "start": self._point_start.flatten(),
            "end": self._point_end.flatten(),
            "q": self._point_q.flatten(),
            "qd": self._point_qd.flatten(),
        }
        self._tactile = wp.zeros((E, n), dtype=float, device=dev)
        self._depth = wp.zeros((E, n), dtype=float, device=dev)
        self._wrench = wp.zeros((E, k), dtype=wp.spatial_vector, device=dev)
        self._flat.update(tactile=self._tactile.flatten(), depth=self._depth.flatten(), wrench=self._wrench.flatten())
        self._object_poses = wp.zeros((E, len(self.objects)), dtype=wp.transform, device=dev)
        self._contact_step = wp.zeros(1, dtype=int, device=dev)
        self._bad_command = wp.zeros(E, dtype=int, device=dev)
        if contact == "grid":
            self._grid = wp.HashGrid(32, 32, 32, device=dev)
            self._point_world = wp.array(np.repeat(np.arange(E, dtype=np.int32), n), dtype=wp.int32, device=dev)
            self._grid_step = 0
        self._cell = max((_bounding_radius(o) for o in self.objects), default=0.05) + self.mp_radius
        self._graph = None
        self.steps = 0
        if object_offsets is not None:
            self.set_object_offsets(object_offsets)
        self.reset(robot.neutral_q())
        if self.capture:
            self._graph = capture_graph(self.simulate, self.device, warm_up=True)
            self.reset(robot.neutral_q())

    # construction -----------------------------------------------------------------------------------------------
    def _build(self, table_friction: float) -> newton.Model:
        """Floor (world -1), then per world: the table (a static box) and one free body per object.

        The per-world builder mirrors ``Scene._build`` (same shapes, order and materials).
        """
        env = newton.ModelBuilder()
        tx, ty, tz = self.table_size
        cx, cy = self.table_center
        env.add_shape_box(
            -1,
            xform=wp.transform((cx, cy, self.table_height - tz / 2), wp.quat_identity()),
            hx=tx / 2,
            hy=ty / 2,
            hz=tz / 2,
            cfg=newton.ModelBuilder.ShapeConfig(mu=table_friction),
            label="table",
        )
        for o in self.objects:
            center = self._start_center(o)
            xform = wp.transform(center, wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), float(o.yaw)))
            body = env.add_body(xform=xform, label=o.name)
            cfg = newton.ModelBuilder.ShapeConfig(density=o.mass / _volume(o), mu=o.friction)
            if o.kind == "box":
                hx, hy, hz = (float(s) / 2 for s in o.size)
                env.add_shape_box(body, hx=hx, hy=hy, hz=hz, cfg=cfg, label=o.name)
            else:
                radius, height = (float(s) for s in o.size)
                env.add_shape_cylinder(body, radius=radius, half_height=height / 2, cfg=cfg, label=o.name)
        b = newton.ModelBuilder()
        b.add_ground_plane(cfg=newton.ModelBuilder.ShapeConfig(mu=table_friction))
        b.replicate(env, self.n_envs)
        return b.finalize(device=self.device)

    def _start_center(self, o: ObjectSpec) -> tuple[float, float, float]:
        """As ``Scene._start_center``: resting height for ``(x, y)``, and no start inside the table."""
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

    def _index_worlds(self) -> None:
        """Per-world shape and body indices (a world's entities keep the per-world builder's order)."""
        E, n_obj = self.n_envs, len(self.objects)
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
        self._object_q_start = self.model.joint_q_start.numpy()[joint_of_body[bodies]]  # free joints: (px, py, ...)
        self._start_xy = np.array([self._start_center(o)[:2] for o in self.objects], dtype=np.float64).reshape(n_obj, 2)

    def set_object_offsets(self, object_offsets) -> None:
        """Start each env's objects at their spec position + ``object_offsets`` ``(n_envs, n_objects, 2)`` [m].

        Takes effect at the next ``reset``. Objects stay at their spec height; one moved off the table falls.
        """
        shape = (self.n_envs, len(self.objects), 2)
        off = np.asarray(object_offsets, dtype=np.float64)
        if off.shape != shape or not np.all(np.isfinite(off)):
            raise ValueError(f"object_offsets must be a finite {shape} array of xy offsets [m], got {off.shape}")
        joint_q = self.model.joint_q.numpy().copy()
        xy = self._start_xy[None] + off  # float64 sums, as Scene would build objects at position + offset
        joint_q[self._object_q_start] = xy[..., 0].astype(np.float32)
        joint_q[self._object_q_start + 1] = xy[..., 1].astype(np.float32)
        self.model.joint_q.assign(joint_q)
        state = self.model.state()
        newton.eval_fk(self.model, self.model.joint_q, self.model.joint_qd, state)
        wp.copy(self.model.body_q, state.body_q)

    # simulation -------------------------------------------------------------------------------------------------
    def reset(self, q) -> None:
        """Put every env's robot at ``q`` ``(n_envs, n_dof)`` or ``(n_dof,)`` (MPs at rest) and its objects at their
        start poses, at rest. Validates ``q`` on the host (reset is not on the fast path)."""
        q = _host_array(q, np.float32)
        n = self.robot.dof_count
        if q.shape == (n,):
            q = np.broadcast_to(q, (self.n_envs, n))
        if q.shape != (self.n_envs, n) or not np.all(np.isfinite(q)):
            raise ValueError(f"q must be a finite ({self.n_envs}, {n}) or ({n},) array, got shape {q.shape}")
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
        """Move every env's robot to ``q_next`` ``(n_envs, n_dof)`` over one control step and simulate it.

        ``q_next``: a Warp float32 array or a torch tensor on this scene's device (numpy is accepted for
        convenience, at the cost of an upload). Only shapes and devices are checked; non-finite values are
        reported by ``check``. Nothing here waits for the device.
        """
        wp.copy(self.command, _device_q(q_next, (self.n_envs, self.robot.dof_count), self.device))
        if self._graph is not None:
            wp.capture_launch(self._graph)
        else:
            self.simulate()
        self.steps += 1

    def simulate(self) -> None:
        """Launch one control step's device work, reading ``command``: FK of the MPs, then per substep MP motion,
        MP contacts, Newton collision and solver step. Launches only: capturable; ``step`` calls it."""
        self._points_of_command()
        launch_flag_nonfinite_rows(self.command, self._bad_command)
        weight, f = 1.0 / self.substeps, self._flat
        for s in range(self.substeps):
            launch_begin_contact_substep(
                f["start"],
                f["end"],
                (s + 1) / self.substeps,
                1.0 / self.control_dt,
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
            if s % self.collide_every == 0:
                self.pipeline.collide(self.state, self.contacts)
            self.solver.step(self.state, self._next, self._control, self.contacts, self.sim_dt)
            if s == self.substeps - 1 and self.substeps % 2 == 1:
                self.state.assign(self._next)  # the result stays in self.state's arrays (what a graph replays)
            else:
                self.state, self._next = self._next, self.state
        wp.copy(self._point_start, self._point_end)
        wp.copy(self._q, self.command)
        self._gather_poses()

    def _points_of_command(self) -> None:
        self._robot.body_transforms(self.command, self._robot_body_q)
        launch_skin_points(self._skin_link, self._skin_local, self._robot_body_q, self._point_end)

    def _contacts(self, weight: float) -> None:
        m, s = self.model, self.state
        shape_args = (m.shape_type, m.shape_scale, m.shape_transform, m.shape_body, m.shape_material_mu)
        body_args = (s.body_q, s.body_qd, m.body_com)
        law = (self.contact_stiffness, self.contact_damping, self.friction_stiffness)
        outputs = (self._anchor_step, self._anchor_local, self._tactile, self._depth, self._wrench, s.body_f)
        if self.contact == "all_pairs":
            launch_point_shape_contacts_all_pairs(
                self._point_q,
                self._point_qd,
                self.mp_radius,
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
            self.mp_radius,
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
            wp.launch(
                gather_body_transforms,
                dim=self._object_body.shape,
                inputs=[self.state.body_q, self._object_body],
                outputs=[self._object_poses],
                device=self.device,
            )

    def check(self) -> None:
        """The NaN/explosion guard (waits for the device): raises ``SceneError`` naming the first bad env.

        Raises:
            SceneError: A command since ``reset`` was non-finite, or an object's state is non-finite or faster
                than ``max_speed`` / ``max_angular_speed``.
        """
        bad = np.flatnonzero(self._bad_command.numpy())
        if bad.size:
            raise SceneError(
                f"env {bad[0]}: a robot command q_next was non-finite (NaN or inf) in a step before "
                f"t = {self.time:.3f} s; its MPs touched nothing{_more(bad)}"
            )
        if not self.objects:
            return
        q = self.state.body_q.numpy()[self.object_bodies]  # (n_envs, n_objects, 7)
        qd = self.state.body_qd.numpy()[self.object_bodies]
        finite = np.isfinite(q).all(axis=-1) & np.isfinite(qd).all(axis=-1)
        v = np.linalg.norm(np.where(finite[..., None], qd[..., :3], 0.0), axis=-1)
        w = np.linalg.norm(np.where(finite[..., None], qd[..., 3:], 0.0), axis=-1)
        for mask, what in (
            (~finite, lambda e, i: "state became non-finite"),
            (v > self.max_speed, lambda e, i: f"speed {v[e, i]:.3g} m/s exceeds max_speed = {self.max_speed} m/s"),
            (
                w > self.max_angular_speed,
                lambda e, i: (
                    f"angular speed {w[e, i]:.3g} rad/s exceeds max_angular_speed = {self.max_angular_speed} rad/s"
                ),
            ),
        ):
            envs = np.flatnonzero(mask.any(axis=1))
            if envs.size:
                e = int(envs[0])
                i = int(np.flatnonzero(mask[e])[0])
                raise SceneError(
                    f"env {e}: object {self.object_names[i]!r}: {what(e, i)} at t = {self.time:.3f} s{_more(envs)}"
                )

    # queries (device arrays, no copies: valid until the next step) ----------------------------------------------
    @property
    def time(self) -> float:
        """Simulated time since ``reset`` [s]."""
        return self.steps * self.control_dt

    @property
    def q(self) -> wp.array:
        """``(n_envs, n_dof)`` current robot configurations (the last command)."""
        return self._q

    @property
    def tactile(self) -> wp.array:
        """``(n_envs, n_points)`` normal force per MP [N] of the latest control step (mean over its substeps)."""
        return self._tactile

    @property
    def penetration(self) -> wp.array:
        """``(n_envs, n_points)`` deepest penetration of each MP during the latest control step [m]."""
        return self._depth

    def object_poses(self) -> wp.array:
        """``(n_envs, n_objects)`` ``wp.transform`` object poses (px, py, pz, qx, qy, qz, qw) [m] at the end of the
        latest step; ``.numpy()`` and ``wp.to_torch`` give ``(n_envs, n_objects, 7)``."""
        return self._object_poses

    def object_wrench(self) -> wp.array:
        """``(n_envs, n_objects)`` ``wp.spatial_vector`` mean MP wrench on each object during the latest step:
        force [N], torque about its COM [N m], world frame."""
        return self._wrench[:, : len(self.objects)]

    def mp_positions(self) -> wp.array:
        """``(n_envs, n_points)`` ``wp.vec3`` MP world positions at the end of the latest step [m]."""
        return self._point_start


def launch_flag_nonfinite_rows(values: wp.array, flags: wp.array) -> None:
    """``flags[e] = 1`` for every row ``e`` of ``values`` ``(n_envs, n)`` holding NaN or inf."""
    wp.launch(flag_nonfinite_rows, dim=values.shape, inputs=[values], outputs=[flags], device=values.device)


def _more(indices: np.ndarray) -> str:
    return f" (and {indices.size - 1} more envs)" if indices.size > 1 else ""


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def _host_array(x, dtype) -> np.ndarray:
    if isinstance(x, wp.array):
        return x.numpy().astype(dtype)
    if _is_torch(x):
        return x.detach().cpu().numpy().astype(dtype)
    return np.asarray(x, dtype=dtype)


def _device_q(x, shape: tuple[int, int], device: str) -> wp.array:
    """View a Warp array / torch tensor (or upload a numpy array) as ``shape`` float32 on ``device``: shape and
    device checks only (metadata), so no host synchronisation."""
    if isinstance(x, wp.array):
        if x.dtype != wp.float32 or str(x.device) != device:
            raise ValueError(
                f"q_next must be a float32 array on {device}, got {wp.types.type_repr(x.dtype)} on {x.device}"
            )
        a = x
    elif _is_torch(x):
        import torch

        if wp.device_from_torch(x.device) != wp.get_device(device):
            raise ValueError(f"q_next must be on {device}, got a torch tensor on {x.device}")
        t = x.detach().to(torch.float32).contiguous()
        if t.is_cuda:  # Warp's stream must not read before torch's stream has written
            wp.get_stream(device).wait_stream(wp.stream_from_torch(t.device))
        a = wp.from_torch(t, dtype=wp.float32)
    else:
        a = wp.array(np.ascontiguousarray(x, dtype=np.float32), dtype=float, device=device)
    if tuple(a.shape) != shape:
        raise ValueError(f"q_next must have shape {shape}, got {tuple(a.shape)}")
    return a


def capture_graph(fn, device: str, warm_up: bool = True):
    """Capture ``fn()`` (Warp and Newton launches only) into a graph on ``device``.

    ``warm_up`` first runs ``fn`` once eagerly, so modules are loaded and lazily allocated buffers exist before
    capture (as Newton's examples do); the caller resets the state it changed.
    """
    if warm_up:
        fn()
    with wp.ScopedCapture(device=device) as capture:
        fn()
    return capture.graph


# batched controllers ----------------------------------------------------------------------------------------------
class BatchedController:
    """``command(q, m0, mg, q_out)`` for every env at once, on the device: ``q`` ``(n_envs, n_dof)``, morphologies
    ``(n_envs, n_points)`` ``wp.vec3`` [m], result into ``q_out`` ``(n_envs, n_dof)``. Launches only, no host
    synchronisation, no allocation of Warp arrays (capturable).

    ``max_step`` bounds each joint's change per control step, as ``Controller.max_step``.
    """

    name = "base"
    uses_torch = False

    def __init__(self, robot: Robot, skin: Skin, n_envs: int, device: wp.context.Devicelike, max_step: float = 0.02):
        self.robot, self.skin, self.n_envs, self.max_step = robot, skin, int(n_envs), float(max_step)
        self.device = str(wp.get_device(device))
        self.lower = wp.array(robot.joint_limits[:, 0].astype(np.float32), dtype=float, device=self.device)
        self.upper = wp.array(robot.joint_limits[:, 1].astype(np.float32), dtype=float, device=self.device)

    def command(self, q: wp.array, m0: wp.array, mg: wp.array, q_out: wp.array) -> None:
        raise NotImplementedError


class BatchedDLS(BatchedController):
    """``DLSController`` over the batch: ``iterations`` DLS steps of one ``IKSolver(batch=n_envs)`` on all moving
    MPs, warm-started from ``q`` every control step, then the per-step joint limit."""

    name = "dls"

    def __init__(self, robot, skin, n_envs, device="cpu", iterations: int = 3, damping: float = 5e-3, **kw):
        super().__init__(robot, skin, n_envs, device, **kw)
        self.points = moving_points(robot, skin)
        self.iterations = int(iterations)
        self.solver = IKSolver(  # a tracker, as DLSController: the constant damping alone
            robot,
            skin,
            self.points,
            self.n_envs,
            device=self.device,
            damping=damping,
            max_step=self.max_step,
            error_damping=0.0,
        )
        self._points = wp.array(self.points.astype(np.int32), dtype=int, device=self.device)

    def command(self, q, m0, mg, q_out) -> None:
        s = self.solver
        wp.launch(
            gather_points, dim=s.targets.shape, inputs=[mg, self._points], outputs=[s.targets], device=self.device
        )
        wp.launch(clamp_rows, dim=q.shape, inputs=[q, s.lower, s.upper], outputs=[s.q], device=self.device)
        s.converged.zero_()  # IKSolver.retarget (the best-so-far is not used: the last iterate is the command)
        for _ in range(self.iterations):
            s.launch_iteration()
        wp.launch(
            limit_joint_step,
            dim=q.shape,
            inputs=[q, s.q, self.lower, self.upper, self.max_step],
            outputs=[q_out],
            device=self.device,
        )


class BatchedLearned(BatchedController):
    """``LearnedController`` over the batch: one forward of the MorphoGuard model for all envs, Δq scaled by
    ``gain``, then the per-step joint limit; torch ops on torch views of the Warp arrays (zero-copy).

    The model's input checks (a host sync) are skipped: ``check`` catches non-finite states instead.
    """

    name = "learned"
    uses_torch = True

    def __init__(
        self, robot, skin, n_envs, device="cpu", checkpoint: str | Path | None = None, gain: float = 0.2, **kw
    ):
        super().__init__(robot, skin, n_envs, device, **kw)
        import torch

        from .train import check_run_skin, load_trained_model

        if checkpoint is None:
            raise ValueError("the learned controller needs a checkpoint (a training run folder or model file)")
        self.gain = float(gain)
        self.torch_device = wp.device_to_torch(self.device)
        self.model = load_trained_model(checkpoint, device=self.torch_device)
        if self.model.config.n_points != skin.n_points:
            raise ValueError(
                f"checkpoint {checkpoint} expects {self.model.config.n_points} MPs, the skin has {skin.n_points}"
            )
        check_run_skin(checkpoint, skin)
        self._dtype = self.model.normalizer.dq_mean.dtype
        self._lower_t = wp.to_torch(self.lower)
        self._upper_t = wp.to_torch(self.upper)
        self._torch = torch

    def command(self, q, m0, mg, q_out) -> None:
        torch, model = self._torch, self.model
        with torch.no_grad():
            m0_t, mg_t, q_t = wp.to_torch(m0), wp.to_torch(mg), wp.to_torch(q)
            norm = model.normalizer
            m0_n = norm.normalize_m0(m0_t.to(self._dtype))
            dm_n = norm.normalize_dm((mg_t - m0_t).to(self._dtype))
            dq = norm.denormalize_dq(model.predict_normalized(m0_n, dm_n)).to(torch.float32)
            want = q_t + self.gain * dq  # LearnedController: _limit(q, q + gain * dq)
            step = torch.clamp(want - q_t, -self.max_step, self.max_step)
            wp.to_torch(q_out).copy_(torch.minimum(torch.maximum(q_t + step, self._lower_t), self._upper_t))


def make_batched_controller(
    name: str, robot: Robot, skin: Skin, n_envs: int, device="cpu", checkpoint=None, **kw
) -> BatchedController:
    """Batched controller by name: ``dls`` or ``learned`` (needs ``checkpoint``)."""
    if name == "dls":
        return BatchedDLS(robot, skin, n_envs, device, **kw)
    if name == "learned":
        return BatchedLearned(robot, skin, n_envs, device, checkpoint=checkpoint, **kw)
    raise ValueError(f"unknown batched controller {name!r}; choose one of {', '.join(BATCHED_CONTROLLERS)}")


# plans ------------------------------------------------------------------------------------------------------------
@dataclass
class Plan:
    """A planned configuration sequence to replay as target morphologies.

    Attributes:
        q: ``(T, n_dof)`` planned configuration of each control step.
        contact_mp: ``(T, n_slots)`` MPs whose planned position is scored at each step (pushes in their push
            phase), -1 = none.
        q0: ``(n_dof,)`` start configuration.
        objects: The objects of the scene the plan was made for.
        object_targets: ``{name: (x, y)}`` where each pushed object should end [m].
        reference: Summary of the single-env run that recorded the plan (``record_plan``), else empty.
    """

    q: np.ndarray
    contact_mp: np.ndarray
    q0: np.ndarray
    objects: list[ObjectSpec]
    object_targets: dict[str, tuple[float, float]]
    reference: dict = field(default_factory=dict)

    def __post_init__(self):
        self.q = np.ascontiguousarray(self.q, dtype=np.float32)
        cm = np.asarray(self.contact_mp, dtype=np.int32)
        self.contact_mp = np.ascontiguousarray(
            cm.reshape(len(self.q), -1) if cm.size else np.full((len(self.q), 1), -1, dtype=np.int32)
        )
        self.q0 = np.asarray(self.q0, dtype=np.float32)
        if self.q.ndim != 2 or len(self.q) == 0 or self.q0.shape != (self.q.shape[1],):
            raise ValueError(f"plan q must be (T >= 1, n_dof) with q0 (n_dof,), got {self.q.shape} and {self.q0.shape}")
        if not (np.all(np.isfinite(self.q)) and np.all(np.isfinite(self.q0))):
            raise ValueError("plan q and q0 must be finite")

    def save(self, path: str | Path) -> Path:
        """Write the plan to one ``.npz`` file (arrays, and the objects, targets and reference as JSON), atomically."""
        path = Path(path)
        meta = {
            "format": PLAN_FORMAT,
            "objects": [asdict(o) for o in self.objects],
            "object_targets": {k: list(v) for k, v in self.object_targets.items()},
            "reference": self.reference,
        }
        arrays = {"q": self.q, "contact_mp": self.contact_mp, "q0": self.q0}
        arrays["meta"] = np.frombuffer(json.dumps(meta, default=float).encode(), dtype=np.uint8)
        write_stream_atomic(path, lambda f: np.savez(f, **arrays))
        return path

    @classmethod
    def load(cls, path: str | Path, n_dof: int | None = None) -> Plan:
        """Read a plan written by :meth:`save`; ``ValueError`` naming the file for a missing, corrupt or foreign
        file, or (with ``n_dof``) a plan made for a robot with another number of joints."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in ("q", "contact_mp", "q0", "meta")}
            meta = json.loads(arrays.pop("meta").tobytes().decode())
            if meta.get("format") != PLAN_FORMAT:
                raise ValueError(f"format {meta.get('format')!r}, expected {PLAN_FORMAT!r}")
            objects = [
                ObjectSpec(**{**o, "size": tuple(o["size"]), "position": tuple(o["position"])}) for o in meta["objects"]
            ]
            targets = {k: tuple(float(x) for x in v) for k, v in meta["object_targets"].items()}
            plan = cls(arrays["q"], arrays["contact_mp"], arrays["q0"], objects, targets, meta.get("reference", {}))
        except FileNotFoundError:
            raise ValueError(f"plan file {path} does not exist") from None
        except (OSError, KeyError, TypeError, ValueError, json.JSONDecodeError, zipfile.BadZipFile) as e:
            raise ValueError(f"plan file {path} is not a readable mgwarp plan: {e}") from None
        if n_dof is not None and plan.q.shape[1] != n_dof:
            raise ValueError(f"plan file {path} is for {plan.q.shape[1]} joints, the robot has {n_dof}")
        return plan


def record_plan(
    spec: TaskSpec,
    robot: Robot,
    skin: Skin,
    controller: Controller | None = None,
    scene_kwargs: dict | None = None,
    planner_config: PlannerConfig | None = None,
    max_steps: int | None = None,
) -> Plan:
    """Run a task closed-loop in one ``Scene`` (as ``tasks.run_task`` does, default controller ``dls``) and record
    the planner's configuration and scored contact MPs at every step. ``spec`` is not modified."""
    controller = controller or DLSController(robot, skin)
    stages = copy.deepcopy(spec.stages)
    scene = Scene(robot, skin, spec.objects, **(scene_kwargs or {}))
    kin = Kinematics(robot, skin)
    shapes = {o.name: (o.kind, tuple(o.size)) for o in spec.objects}
    extra = {}
    if "table_top" in inspect.signature(PushPlanner).parameters:  # as run_task builds it
        extra["table_top"] = scene.table_height
    planner = PushPlanner(robot, skin, shapes, stages, spec.q0, scene.mp_radius, planner_config, **extra)
    scene.reset(spec.q0)
    q = spec.q0.copy()
    plan_q, contacts, errors = [], [], []
    for _ in range(max_steps or spec.max_steps):
        q_plan, planned = planner.plan(scene.object_poses())
        if planner.finished:
            break
        mg = kin.points(q_plan)
        q_next = controller.command(q, kin.points(q), mg)
        scene.step(q_next)
        active = sorted(int(mp) for mp in planned)  # the scored contact MPs (pushes in their push phase)
        achieved = kin.points(q_next)
        errors += [float(np.linalg.norm(achieved[mp] - mg[mp])) for mp in active]
        plan_q.append(q_plan)
        contacts.append(active)
        q = q_next
    if not plan_q:
        raise ValueError(f"task {spec.name!r}: the planner finished before the first step")
    slots = max(1, max(len(c) for c in contacts))
    contact_mp = np.full((len(plan_q), slots), -1, dtype=np.int32)
    for t, c in enumerate(contacts):
        contact_mp[t, : len(c)] = c
    targets = {p.obj: tuple(float(v) for v in p.target) for stage in spec.stages for p in stage}
    final = scene.object_poses()
    reference = {
        "controller": controller.name,
        "steps": len(plan_q),
        "contact_error_mm": _stats_mm(np.asarray(errors)),
        "object_final_error_mm": {
            n: 1e3 * float(np.linalg.norm(final[n][:2] - np.asarray(t))) for n, t in targets.items()
        },
    }
    return Plan(np.array(plan_q), contact_mp, spec.q0, list(spec.objects), targets, reference)


# the closed loop --------------------------------------------------------------------------------------------------
class BatchedLoop:
    """One closed-loop control step for every env: Mg = the plan's morphology at the current step, the controller's
    command from (q, M0, Mg), the scene step, and the contact-point errors of the step's scored MPs.

    The plan step index lives on the device, so the step has no inputs: it is captured once and replayed (on the
    CPU too with a Warp-only controller, by Warp's API capture; torch CPU ops cannot be replayed). With a torch
    controller the capture is a torch CUDA graph that also holds the Warp launches, on a dedicated
    stream shared by torch and Warp (``wp.stream_from_torch``). The scene must not capture on its own.

    Args:
        scene: The batched scene (``capture=False``).
        controller: A batched controller with the scene's ``n_envs`` and device.
        plan: The plan to replay; its last configuration is held once the plan is over.
        capture: ``None`` (default): on CUDA, and on the CPU for Warp-only controllers (``dls``); False: eager.

    Attributes:
        contact_error: ``(T, n_envs, n_slots)`` |achieved − planned| of the scored MPs [m], NaN where none.
        step_index: Control steps since ``reset``.
    """

    def __init__(self, scene: BatchedScene, controller: BatchedController, plan: Plan, capture: bool | None = None):
        if scene.capture:
            raise ValueError("build the BatchedScene with capture=False: the loop captures the whole step")
        if controller.n_envs != scene.n_envs or controller.device != scene.device:
            raise ValueError("the controller and the scene must have the same n_envs and device")
        if plan.q.shape[1] != scene.robot.dof_count:
            raise ValueError(f"plan q has {plan.q.shape[1]} DoF, the robot {scene.robot.dof_count}")
        self.scene, self.controller, self.plan = scene, controller, plan
        dev = wp.get_device(scene.device)
        default = dev.is_cuda or not controller.uses_torch
        self.capture = default if capture is None else bool(capture)
        if self.capture and controller.uses_torch and not dev.is_cuda:
            raise ValueError("torch CPU ops cannot be replayed from a Warp CPU capture: use capture=False on CPU")
        E, n, T = scene.n_envs, scene.skin.n_points, len(plan.q)
        if plan.contact_mp.max() >= n:
            raise ValueError(f"plan contact MPs must be skin indices < {n}, got {plan.contact_mp.max()}")
        kin = Kinematics(scene.robot, scene.skin, scene.device)
        self._plan_points = wp.array(kin.points(plan.q), dtype=wp.vec3, device=scene.device)  # (T, n_points)
        self._contact_mp = wp.array(plan.contact_mp, dtype=int, device=scene.device)
        self._t = wp.zeros(1, dtype=int, device=scene.device)
        self._targets = wp.zeros((E, n), dtype=wp.vec3, device=scene.device)
        self._error = wp.zeros((T, E, plan.contact_mp.shape[1]), dtype=float, device=scene.device)
        self._replay = None
        self._streams = contextlib.nullcontext
        if dev.is_cuda and controller.uses_torch:
            import torch

            # one non-blocking stream for torch and Warp (capturable, unlike the legacy default stream); it does not
            # wait for other streams, so let the set-up work (model upload, scene arrays) finish first
            wp.synchronize_device(dev)
            stream = torch.cuda.Stream(device=wp.device_to_torch(dev))
            wp_stream = wp.stream_from_torch(stream)
            self._streams = lambda: _both_streams(torch, stream, wp_stream)
            self._torch_stream = stream
        self.step_index = 0
        self.reset(plan.q0)
        if self.capture:
            self._replay = self.capture_launches(self._device_step)
            self.reset(plan.q0)

    def capture_launches(self, launches: Callable[[], None]) -> Callable[[], None]:
        """Capture the device work of ``launches()`` once, after one warm-up call (modules, lazy buffers, cuBLAS
        handles), and return a function that replays it on the loop's stream. A Warp graph, or with a torch
        controller a torch CUDA graph that Warp joins. The warm-up call changes state: ``reset`` after capturing.
        """
        dev = self.scene.device
        if self.controller.uses_torch and not wp.get_device(dev).is_cuda:
            raise ValueError("torch CPU ops cannot be replayed from a Warp CPU capture")
        if not self.controller.uses_torch:
            graph = capture_graph(launches, dev, warm_up=True)
            return lambda: wp.capture_launch(graph)
        import torch

        with self._streams():
            launches()

            torch_graph = torch.cuda.CUDAGraph()
            # torch opens the capture (its allocator must know about it); Warp joins it in the same mode
            with torch.cuda.graph(torch_graph, stream=self._torch_stream, capture_error_mode="thread_local"):
                wp.capture_begin(
                    device=dev, force_module_load=False, external=True, capture_mode=wp.CaptureMode.THREAD_LOCAL
                )
                try:
                    launches()
                finally:
                    wp.capture_end(device=dev)

        def replay() -> None:
            with self._streams():
                torch_graph.replay()

        return replay

    def command(self) -> None:
        """Launch the controller's share of a step: Mg from the plan, then the command from (q, M0, Mg) into
        ``scene.command``. Launches only (capturable); what a robot would compute per control cycle."""
        s = self.scene
        wp.launch(
            broadcast_plan_row,
            dim=self._targets.shape,
            inputs=[self._plan_points, self._t],
            outputs=[self._targets],
            device=s.device,
        )
        self.controller.command(s.q, s.mp_positions(), self._targets, s.command)

    def _device_step(self) -> None:
        s, dev = self.scene, self.scene.device
        self.command()
        s.simulate()
        wp.launch(
            record_contact_errors,
            dim=(s.n_envs, self._error.shape[2]),
            inputs=[s.mp_positions(), self._plan_points, self._contact_mp, self._t],
            outputs=[self._error],
            device=dev,
        )
        launch_advance_step_counter(self._t)

    def reset(self, q0, object_offsets=None) -> None:
        """Start every env at ``q0`` ``(n_envs, n_dof)`` or ``(n_dof,)`` at plan step 0 (optionally new offsets)."""
        with self._streams():
            if object_offsets is not None:
                self.scene.set_object_offsets(object_offsets)
            self.scene.reset(q0)
            self._t.zero_()
            self._error.fill_(float("nan"))
        self.step_index = 0

    def step(self) -> None:
        """One closed-loop control step of every env (graph replay on CUDA; no host synchronisation)."""
        if self._replay is not None:
            self._replay()
        else:
            with self._streams():
                self._device_step()
        self.scene.steps += 1
        self.step_index += 1

    def check(self) -> None:
        """``scene.check()`` on the loop's stream."""
        with self._streams():
            self.scene.check()

    @property
    def contact_error(self) -> np.ndarray:
        with self._streams():
            return self._error.numpy().copy()


@contextlib.contextmanager
def _both_streams(torch, stream, wp_stream):
    with torch.cuda.stream(stream), wp.ScopedStream(wp_stream):
        yield


# robustness evaluation --------------------------------------------------------------------------------------------
@dataclass
class BatchedResult:
    """Outcome of ``evaluate_batched``.

    Attributes:
        summary: Settings and statistics across envs (JSON-ready).
        contact_error: ``(T, n_envs, n_slots)`` contact-point errors [m], NaN where no MP was scored.
        per_env: ``contact_error_{median,p95,max}_mm`` ``(n_envs,)`` (NaN for an env without scored MPs),
            ``object_final_error_mm`` ``(n_envs, n_targets)`` in ``summary["objects"]`` order, ``success``
            ``(n_envs,)`` (every pushed object within ``success_tolerance``), ``q0`` and ``object_offsets``.
    """

    summary: dict
    contact_error: np.ndarray
    per_env: dict[str, np.ndarray]


def evaluate_batched(
    robot: Robot,
    skin: Skin,
    plan: Plan,
    controller: str | BatchedController = "dls",
    n_envs: int = 64,
    device: wp.context.Devicelike = "cpu",
    checkpoint: str | Path | None = None,
    q0_std: float = 0.0,
    object_offset_std: float = 0.0,
    object_offsets=None,
    seed: int = 0,
    nominal_env: bool = True,
    scene_kwargs: dict | None = None,
    controller_kwargs: dict | None = None,
    check_every: int = 50,
    capture: bool | None = None,
    success_tolerance: float = 0.02,
) -> BatchedResult:
    """Robustness of a controller over ``n_envs`` perturbed copies of one planned task.

    What this is, and is not: the push planner (``control/planner.py``) is per-env Python and is not vectorised.
    Every env replays the same plan — the configurations one planner run produced (``record_plan``) or any given
    ``(T, n_dof)`` sequence — as its target morphologies, open loop with respect to the planner: nothing is
    re-planned from the env's own object poses. Per env, the robot starts at ``plan.q0 + N(0, q0_std)`` [rad]
    (clipped to the limits) and the objects at their start + ``object_offsets`` (or ``N(0, object_offset_std)``
    [m] per axis). The contact-point error (planned vs achieved position of the plan's scored contact MPs, as in
    ``tasks.run_task``) measures how well the controller tracks the plan from perturbed starts; the final object
    errors also measure how far an un-replanned push misses when the object is not where the plan expected it.
    With ``nominal_env`` env 0 is unperturbed: it reproduces the recorded run (``plan.reference``).

    Args:
        controller: ``"dls"``, ``"learned"`` (needs ``checkpoint``) or a ``BatchedController``.
        check_every: Run the NaN/explosion guard every this many steps (and at the end); raises ``SceneError``.
        capture: As ``BatchedLoop``.
        success_tolerance: Final object distance to its target counted as a success [m].
    """
    if isinstance(n_envs, bool) or not isinstance(n_envs, int | np.integer) or n_envs < 1:
        raise ValueError(f"n_envs must be an int >= 1, got {n_envs!r}")
    rng = np.random.default_rng(seed)
    E, n_obj, n_dof = int(n_envs), len(plan.objects), robot.dof_count
    lo, hi = robot.joint_limits.T
    q0 = np.clip(plan.q0[None] + rng.normal(0.0, q0_std, (E, n_dof)), lo, hi).astype(np.float32)
    if object_offsets is None:
        object_offsets = rng.normal(0.0, object_offset_std, (E, n_obj, 2))
    object_offsets = np.array(object_offsets, dtype=np.float64)
    if nominal_env:
        q0[0], object_offsets[0] = plan.q0, 0.0
    device = str(wp.get_device(device))
    scene = BatchedScene(
        robot, skin, plan.objects, E, device, object_offsets=object_offsets, capture=False, **(scene_kwargs or {})
    )
    if isinstance(controller, str):
        controller = make_batched_controller(
            controller, robot, skin, E, device, checkpoint=checkpoint, **(controller_kwargs or {})
        )
    loop = BatchedLoop(scene, controller, plan, capture=capture)
    loop.reset(q0)
    T = len(plan.q)
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for t in range(T):
        loop.step()
        if check_every and (t + 1) % check_every == 0:
            loop.check()
    loop.check()
    seconds = time.perf_counter() - t0

    err = loop.contact_error  # (T, E, slots)
    with loop._streams():
        poses = scene.object_poses().numpy().astype(np.float64)  # (E, n_obj, 7)
    names = [o.name for o in plan.objects]
    pushed = [n for n in names if n in plan.object_targets]
    final = (
        np.stack(
            [np.linalg.norm(poses[:, names.index(n), :2] - np.asarray(plan.object_targets[n]), axis=1) for n in pushed],
            axis=1,
        )
        if pushed
        else np.zeros((E, 0))
    )
    per_env_err = err.transpose(1, 0, 2).reshape(E, -1)
    scored = np.isfinite(per_env_err).any(axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: envs without scored MPs
        env_median = 1e3 * np.nanmedian(per_env_err, axis=1)
        env_p95 = 1e3 * np.nanpercentile(per_env_err, 95, axis=1)
        env_max = 1e3 * np.nanmax(per_env_err, axis=1)
    success = np.all(final < success_tolerance, axis=1)
    summary = {
        "controller": controller.name,
        "device": device,
        "n_envs": E,
        "steps": T,
        "q0_std_rad": float(q0_std),
        "object_offset_std_m": float(object_offset_std),
        "nominal_env": bool(nominal_env),
        "objects": pushed,
        "captured": loop.capture,
        "seconds": seconds,
        "env_steps_per_s": E * T / seconds,
        "contact_error_mm": _stats_mm(err[np.isfinite(err)]),
        "env_contact_error_max_mm": _stats(env_max[scored]),
        "object_final_error_mm": {n: _stats(1e3 * final[:, i]) for i, n in enumerate(pushed)},
        "success_rate": float(np.mean(success)),
        "envs_with_scored_contacts": int(scored.sum()),
        "reference": plan.reference,
    }
    per_env = {
        "contact_error_median_mm": env_median,
        "contact_error_p95_mm": env_p95,
        "contact_error_max_mm": env_max,
        "object_final_error_mm": 1e3 * final,
        "success": success,
        "q0": q0,
        "object_offsets": object_offsets,
    }
    return BatchedResult(summary, err, per_env)


def _stats(x: np.ndarray) -> dict[str, float | None]:
    """Median / p95 / max of ``x`` (None when empty)."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"median": None, "p95": None, "max": None}
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "max": float(x.max())}


def _stats_mm(x_m: np.ndarray) -> dict[str, float | None]:
    return _stats(1e3 * np.asarray(x_m, dtype=np.float64))


__all__ = [
    "BATCHED_CONTROLLERS",
    "BatchedController",
    "BatchedDLS",
    "BatchedLearned",
    "BatchedLoop",
    "BatchedResult",
    "BatchedScene",
    "Plan",
    "capture_graph",
    "evaluate_batched",
    "make_batched_controller",
    "record_plan",
]
