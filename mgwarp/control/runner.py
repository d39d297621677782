"""The one closed-loop runner: planner -> controller -> scene for every world, and the metrics of each world.

A control step, for all ``n_worlds`` worlds at once and on the device: the planner re-plans from each world's own
object poses (``PushPlanner.plan``) and gives the target morphology Mg; the controller turns (q, M0, Mg) into the
next command (a world whose pushes are all done holds still); the scene moves the robot and the objects; the
metrics of the step are written into preallocated tensors (contact-point error of the scored MPs, object xy,
table depth, stray contact). On CUDA the whole step is captured once in a torch CUDA graph that holds the Warp
launches too (one stream shared by torch and Warp) and replayed; on the CPU it runs eagerly. Nothing waits for the
device but ``check`` (every ``check_every`` steps) and the end of the run.

Metrics per world (``RunResult.worlds``; the keys of a one-world run's summary):

- contact-point error: ``|achieved - planned|`` of the pushing MPs (those ``PushPlanner.scored``) [mm], over the
  steps before the world finished: median / p95 / max;
- final object error: the object's xy distance to its target when the world finished (or at the last step);
- ``reached``: the world finished, no push failed and every pushed object ends within ``SUCCESS_TOLERANCE``;
- ``success``: ``reached`` without collision: ``collision_free`` (below) and no stray-contact step;
- stray contact: steps in which an MP pushed an object that no active push is pushing;
- table press: the deepest reach of an MP sphere below the table top (over the table's footprint) and the steps
  deeper than 1 mm;
- self-contact (``mgwarp.collision``): steps in which MP spheres of link pairs at least three joints apart (the
  pair list from the kinematic tree, links touching at the start pose excluded) come closer than two radii, the
  deepest overlap and the closest pairs; ``collision_free``: no self-contact step and a table press of at most
  ``COLLISION_FREE_DEPTH``. Counted over the steps before a world finished.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import warp as wp

from ..collision import (
    Clearance,
    ClearanceMonitor,
    ClearanceObjective,
    Table,
    clearance_summary,
    self_contact_pairs,
)
from ..devices import warp_device
from ..robot import Robot
from ..sim.config import SceneConfig
from ..sim.scene import Scene
from ..skin import Skin
from .controllers import Controller, make_controller
from .planner import PushPlanner
from .pushes import PlannerConfig

SUCCESS_TOLERANCE = 0.02  # final object distance to its target counted as delivered [m]
PRESS_DEPTH = 1e-3  # a table press deeper than this counts as a press step [m]
STRAY_FORCE = 1e-3  # MP force on an object that counts as touching it [N]
COLLISION_FREE_DEPTH = 2e-3  # the deepest table press a collision-free run may have [m]


@dataclass
class Perturbation:
    """Per-world random start perturbations (world 0 starts nominal with ``nominal_world``) and observation noise.

    Attributes:
        q0_std: Std of the start configuration's noise per joint [rad] (clipped to the limits).
        object_xy_std: Std of each object's start offset per horizontal axis [m].
        object_yaw_std: Std of each object's start yaw offset [rad].
        seed: Seed of the draws.
        nominal_world: World 0 starts unperturbed (the observation noise reaches it too).
        observation_noise: Std of Gaussian noise on the morphology the controller observes, per MP coordinate,
            drawn anew every step and in every world [m] (the robot, the planner and the metrics see the true
            morphology).
    """

    q0_std: float = 0.0
    object_xy_std: float = 0.0
    object_yaw_std: float = 0.0
    seed: int = 0
    nominal_world: bool = True
    observation_noise: float = 0.0

    def draw(self, q0: np.ndarray, robot: Robot, n_worlds: int, n_objects: int) -> tuple[np.ndarray, np.ndarray]:
        """``(q0 (E, n_dof) float32, object_offsets (E, n_objects, 3) float64)``."""
        for name in ("q0_std", "object_xy_std", "object_yaw_std", "observation_noise"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"Perturbation.{name} must be a finite number >= 0, got {value}")
        rng = np.random.default_rng(self.seed)
        E, n = int(n_worlds), robot.dof_count
        lo, hi = robot.joint_limits.T
        q = np.clip(np.asarray(q0, dtype=np.float64)[None] + rng.normal(0.0, self.q0_std, (E, n)), lo, hi)
        off = np.concatenate(
            [
                rng.normal(0.0, self.object_xy_std, (E, n_objects, 2)),
                rng.normal(0.0, self.object_yaw_std, (E, n_objects, 1)),
            ],
            axis=2,
        )
        if self.nominal_world:
            q[0], off[0] = q0, 0.0
        return q.astype(np.float32), off


@dataclass
class RunResult:
    """What ``ClosedLoop.run`` measured.

    Attributes:
        summary: Settings and the statistics across worlds (JSON-ready).
        worlds: One summary per world (the keys of ``summary_table``'s rows).
        log: Per-step arrays on the host: ``contact_error`` ``(T, E, S)`` [m] (NaN where no MP was scored),
            ``scored`` ``(T, E, S)`` the scored MP indices (-1: none), ``object_xy`` ``(T, E, n_objects, 2)`` [m]
            (the poses the planner read), ``table_depth`` ``(T, E)`` [m], ``stray`` ``(T, E)`` bool, ``steps``
            ``(E,)`` each world's steps (up to and including the one in which it finished), ``step_ms`` ``(T,)``.
    """

    summary: dict
    worlds: list[dict]
    log: dict[str, np.ndarray] = field(repr=False)


class ClosedLoop:
    """A task's closed loop in ``n_worlds`` worlds: one Scene, one PushPlanner, one Controller, batched.

    Args:
        spec: The task (``mgwarp.control.tasks.TaskSpec``): objects, stages of pushes, start configuration.
        robot, skin: The robot and its skin.
        controller: A ``Controller`` for ``n_worlds`` worlds on ``device``, or a controller name
            (``dls``; ``learned`` and ``hybrid`` need ``checkpoint``).
        n_worlds: Number of worlds.
        device: Warp/torch device.
        scene_config: Physics settings (``SceneConfig()``).
        planner_config: Planner settings (``PlannerConfig()``).
        perturbation: Per-world start perturbations (none by default).
        max_steps: Steps at most (``spec.max_steps``); the logs hold this many.
        capture: Capture the step in a CUDA graph; None (default): on CUDA.
        checkpoint, gain: For controllers given by name.
        avoidance: Collision-free pushing (default): the planner plans with its clearance terms
            (``PlannerConfig.avoidance``) and a controller given by name (``dls``, ``hybrid``) gets
            ``ClearanceObjective.for_control`` in its DLS IK. False: neither (the runs from before; the planner
            config's ``avoidance`` is switched off too).
        compile_planner: Run ``PushPlanner.plan`` through ``torch.compile`` (Inductor fuses its small torch ops
            into a few kernels; its Warp launches, the IK and the FK, stay eager between the compiled graphs). It
            is compiled in the constructor (a warm-up that ``reset`` undoes), before a CUDA graph captures it; a
            later recompilation raises (``torch.compiler.set_stance("fail_on_recompile")``). Off by default.
            Loops of the same task and sizes reuse the compiled code; each other one compiles its own, up to
            dynamo's ``recompile_limit`` (8) per function in one process (not tried beyond that).
    """

    def __init__(
        self,
        spec,
        robot: Robot,
        skin: Skin,
        controller: Controller | str = "dls",
        n_worlds: int = 1,
        device: Any = "cpu",
        scene_config: SceneConfig | None = None,
        planner_config: PlannerConfig | None = None,
        perturbation: Perturbation | None = None,
        max_steps: int | None = None,
        capture: bool | None = None,
        checkpoint=None,
        gain: float | None = None,
        avoidance: bool = True,
        compile_planner: bool = False,
    ):
        self.spec, self.robot, self.skin = spec, robot, skin
        self.device = warp_device(device)
        self.n_worlds = E = int(n_worlds)
        dev = wp.get_device(self.device)
        self.capture = dev.is_cuda if capture is None else bool(capture)
        if self.capture and not dev.is_cuda:
            raise ValueError("the closed loop runs torch ops: a captured step needs a CUDA device (capture=False)")
        self.avoidance = bool(avoidance)
        c = scene_config = spec.scene_config(scene_config)  # the task's table (if it places one) over the given
        self.contact_pairs = self_contact_pairs(robot, skin, radius=c.mp_radius, q_start=spec.q0)
        self.table = Table(c.table_height, tuple(c.table_center), tuple(c.table_size[:2]))
        if isinstance(controller, str):
            kw = {} if gain is None else {"gain": gain}
            if self.avoidance:
                kw["clearance"] = ClearanceObjective.for_control(self.contact_pairs, self.table)
            controller = make_controller(controller, robot, skin, E, self.device, checkpoint=checkpoint, **kw)
        if controller.n_worlds != E or controller.device != self.device:
            raise ValueError(
                f"the controller is for {controller.n_worlds} worlds on {controller.device}; the loop has {E} on "
                f"{self.device}"
            )
        self.controller = controller
        self.perturbation = perturbation or Perturbation()
        self.q0, self.object_offsets = self.perturbation.draw(spec.q0, robot, E, len(spec.objects))
        self.max_steps = int(max_steps or spec.max_steps)
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        self.scene = Scene(
            robot, skin, spec.objects, E, scene_config, self.device, object_offsets=self.object_offsets, capture=False
        )
        shapes = {o.name: (o.kind, tuple(o.size)) for o in spec.objects}
        planner_config = planner_config or PlannerConfig()
        if not self.avoidance:
            planner_config = dataclasses.replace(planner_config, avoidance=False)
        self.planner = PushPlanner(
            robot,
            skin,
            shapes,
            spec.stages,
            self.q0,
            E,
            self.scene.mp_radius,
            planner_config,
            table_top=self.scene.table_top,
            device=self.device,
            pairs=self.contact_pairs,
            table=self.table,
        )
        self.compile_planner = bool(compile_planner)
        self._plan = self.planner.plan
        self._plan_stance = contextlib.nullcontext
        self._streams = contextlib.nullcontext
        self._torch_stream = None
        if dev.is_cuda:
            # one non-blocking stream for torch and Warp (capturable, unlike the legacy default stream); it does not
            # wait for other streams, so let the set-up work finish first
            wp.synchronize_device(dev)
            stream = torch.cuda.Stream(device=wp.device_to_torch(dev))
            wp_stream = wp.stream_from_torch(stream)
            self._streams = lambda: _both_streams(stream, wp_stream)
            self._torch_stream = stream
        self._allocate()
        clearance = Clearance(skin, self.contact_pairs, table=self.table, radius=c.mp_radius, device=self.device)
        self.clearance = ClearanceMonitor(clearance, E)
        self._replay = None
        self.reset()
        if self.compile_planner:
            self._compile_planner()
        if self.capture:
            self._replay = self._capture(self._device_step)
            self.reset()

    # buffers ----------------------------------------------------------------------------------------------------
    def _allocate(self) -> None:
        s, p, E, T = self.scene, self.planner, self.n_worlds, self.max_steps
        tdev = wp.device_to_torch(self.device)
        n_obj, S = len(self.spec.objects), max(p.n_scored, 1)
        self._poses = wp.to_torch(s.object_poses()).view(E, n_obj, 7) if n_obj else torch.zeros((E, 0, 7), device=tdev)
        self._q = wp.to_torch(s.q)
        self._m = wp.to_torch(s.mp_positions())
        self._command = wp.to_torch(s.command)
        self._tactile_obj = wp.to_torch(s._wrench)[:, :n_obj, :3] if n_obj else None
        self._t = torch.zeros((), dtype=torch.int64, device=tdev)
        sigma = float(self.perturbation.observation_noise)
        self._noise = sigma if sigma > 0 else None
        self._noise_gen = torch.Generator(device=tdev)
        self.errors = torch.full((T, E, S), float("nan"), dtype=torch.float32, device=tdev)
        self.scored = torch.full((T, E, S), -1, dtype=torch.int32, device=tdev)
        self.object_xy = torch.zeros((T, E, n_obj, 2), dtype=torch.float32, device=tdev)
        self.table_depth = torch.zeros((T, E), dtype=torch.float32, device=tdev)
        self.stray = torch.zeros((T, E), dtype=torch.bool, device=tdev)
        self.done = torch.zeros(E, dtype=torch.bool, device=tdev)  # finished before this step's plan
        self.finish_step = torch.full((E,), T, dtype=torch.int64, device=tdev)
        self.final_poses = torch.zeros((E, n_obj, 7), dtype=torch.float32, device=tdev)
        self._m_start = torch.zeros_like(self._m)
        names = [o.name for o in self.spec.objects]
        # (n_pushes, n_objects): which object each push pushes
        self._push_obj = torch.zeros((len(p.pushes), n_obj), dtype=torch.bool, device=tdev)
        for i, push in enumerate(p.pushes):
            self._push_obj[i, names.index(push.push.obj)] = True

    def _compile_planner(self) -> None:
        """``self._plan``: the planner's step through ``torch.compile``, compiled now by three planning steps (one
        eager, then two compiled; ``reset`` undoes them): the eager step makes the planner's constant tensors
        (made inside a traced step, they would change what the next step's guards see and recompile it), the
        first compiled step compiles, the second checks that the compiled code is reused. After this, a
        recompilation raises instead of compiling inside a CUDA graph's capture (or every step)."""
        compiled = torch.compile(self.planner.plan, dynamic=False)
        with self._streams():
            self.planner.plan(self._poses)
            compiled(self._poses)
            with torch.compiler.set_stance("fail_on_recompile"):
                compiled(self._poses)
        self._plan = compiled
        self._plan_stance = lambda: torch.compiler.set_stance("fail_on_recompile")
        self.reset()

    # the step ---------------------------------------------------------------------------------------------------
    def _device_step(self) -> None:
        """One control step of every world: launches only (capturable); the step index lives on the device."""
        s, p, t = self.scene, self.planner, self._t
        poses = self._poses
        q = self._q.clone()
        with self._plan_stance():
            self._plan(poses)
        newly = p.finished & ~self.done
        self.finish_step.copy_(torch.where(newly, t, self.finish_step))
        self.final_poses.copy_(torch.where(newly[:, None, None], poses, self.final_poses))
        self.done |= p.finished
        running = ~self.done
        m0 = self._m
        if self._noise is not None:
            m0 = m0 + self._noise * torch.randn(m0.shape, generator=self._noise_gen, device=m0.device, dtype=m0.dtype)
        q_next = self.controller.command(q, m0, p.mg)
        self._command.copy_(torch.where(running[:, None], q_next, q))
        s.simulate()
        # metrics of the step (only for worlds still running)
        achieved = self._m
        scored = p.scored
        idx = scored.clamp_min(0)
        rows = torch.arange(self.n_worlds, device=idx.device)[:, None]
        err = torch.linalg.vector_norm(achieved[rows, idx] - p.mg[rows, idx], dim=-1)
        valid = (scored >= 0) & running[:, None]
        at = t.view(1)
        self.errors.index_copy_(0, at, torch.where(valid, err, float("nan"))[None])
        self.scored.index_copy_(0, at, torch.where(valid, scored, -1).to(torch.int32)[None])
        self.object_xy.index_copy_(0, at, poses[..., :2][None])
        depth = table_depth(achieved, self.scene.config)
        self.table_depth.index_copy_(0, at, torch.where(running, depth, 0.0)[None])
        # a finished world holds still: its start morphology (clear by the pair list's construction) stands in
        self.clearance.step(torch.where(running[:, None, None], achieved, self._m_start))
        if self._tactile_obj is not None:
            pushing = (p.active().float() @ self._push_obj.float()) > 0  # (E, n_objects)
            force = torch.linalg.vector_norm(self._tactile_obj, dim=-1)
            stray = ((force > STRAY_FORCE) & ~pushing).any(dim=1) & running
            self.stray.index_copy_(0, at, stray[None])
        t += 1

    def _capture(self, launches):
        """Capture ``launches()`` in a torch CUDA graph that Warp joins, after one warm-up call; returns the
        replay. The warm-up call changes state: ``reset`` after capturing."""
        with self._streams():
            launches()
            graph = torch.cuda.CUDAGraph()
            if self._noise is not None:
                graph.register_generator_state(self._noise_gen)
            # torch opens the capture (its allocator must know about it); Warp joins it in the same mode
            with torch.cuda.graph(graph, stream=self._torch_stream, capture_error_mode="thread_local"):
                wp.capture_begin(
                    device=self.device, force_module_load=False, external=True, capture_mode=wp.CaptureMode.THREAD_LOCAL
                )
                try:
                    launches()
                finally:
                    wp.capture_end(device=self.device)

        def replay() -> None:
            with self._streams():
                graph.replay()

        return replay

    def reset(self, q0=None, object_offsets=None) -> None:
        """Every world back to its start (``q0`` ``(E, n_dof)`` and ``object_offsets`` as ``Scene``'s, or the
        perturbation's draw)."""
        with self._streams():
            if object_offsets is not None:
                self.object_offsets = np.asarray(object_offsets, dtype=np.float64)
            self.scene.set_object_offsets(self.object_offsets)
            if q0 is not None:
                self.q0 = np.asarray(q0, dtype=np.float32)
            self.scene.reset(self.q0)
            self.planner.reset(self.q0)
            self._noise_gen.manual_seed(int(self.perturbation.seed) + 7919)
            self._m_start.copy_(self._m)
            self._t.zero_()
            self.errors.fill_(float("nan"))
            self.scored.fill_(-1)
            self.object_xy.zero_()
            self.table_depth.zero_()
            self.stray.zero_()
            self.done.zero_()
            self.finish_step.fill_(self.max_steps)
            self.final_poses.zero_()
            self.clearance.reset()
        self.steps = 0

    def step(self) -> None:
        """One closed-loop control step of every world (graph replay on CUDA; no host synchronisation)."""
        if self.steps >= self.max_steps:
            raise RuntimeError(f"the logs hold {self.max_steps} steps: reset() before stepping again")
        if self._replay is not None:
            self._replay()
        else:
            with self._streams():
                self._device_step()
        self.scene.steps += 1
        self.steps += 1

    def check(self) -> None:
        """``Scene.check`` on the loop's stream (waits for the device)."""
        with self._streams():
            self.scene.check()

    def all_done(self) -> bool:
        """Every world has finished (waits for the device)."""
        with self._streams():
            return bool(self.done.all())

    # the run ----------------------------------------------------------------------------------------------------
    def run(
        self,
        check_every: int = 50,
        progress: bool | None = None,
        recorder=None,
        record_world: int = 0,
        reset: bool = True,
    ):
        """Run every world from its start until all have finished or ``max_steps``; returns a ``RunResult``.

        Args:
            reset: Start from the worlds' starts (default); False: go on from the steps taken so far (``step``),
                e.g. after disturbing a world (``Scene.move_object``).
            check_every: The NaN/explosion guard and the all-finished test every this many steps.
            progress: A progress bar (a line every ~10 s off a TTY); None: when more than 200 steps.
            recorder: An ``mgwarp.usd.UsdRecorder`` that gets ``record_world``'s every step (eager, host copies).
        """
        from ..progress import Progress

        if recorder is not None and self._replay is not None:
            raise ValueError("recording copies every step to the host: build the ClosedLoop with capture=False")
        if reset:
            self.reset()
        if recorder is not None:
            for o in self.spec.objects:
                recorder.add_object(o.name, o.kind, o.size)
        dev = wp.get_device(self.device)
        wp.synchronize_device(dev)
        step_ms = []
        t_start = time.perf_counter()
        if progress is None:
            progress = self.max_steps > 200
        bar = Progress(self.max_steps, f"{self.spec.name} / {self.controller.name}", unit="step", enabled=progress)
        for k in range(self.steps, self.max_steps):
            t0 = time.perf_counter()
            self.step()
            if recorder is not None:
                self._record(recorder, record_world)
            step_ms.append(1e3 * (time.perf_counter() - t0))
            bar.update(1)
            if (k + 1) % check_every == 0:
                self.check()
                if self.all_done():
                    break
        bar.close()
        self.check()
        wp.synchronize_device(dev)
        seconds = time.perf_counter() - t_start
        return self._result(seconds, np.asarray(step_ms))

    def _record(self, recorder, e: int) -> None:
        with self._streams():
            if bool(self.done[e]):  # the step in which a world finishes moves nothing
                return
            info = self.scene.info(e)
            mg = self.planner.mg[e].cpu().numpy()
            scored = self.scored[self.steps - 1, e].cpu().numpy()
            scored = scored[scored >= 0]
            achieved = self._m[e].cpu().numpy()
            targets = np.array(
                [[*p.target, info.object_poses[p.obj][2]] for stage in self.spec.stages for p in stage],
                dtype=np.float32,
            )
            recorder.record(
                (self.steps - 1) * self.scene.control_dt,
                self._q[e].cpu().numpy(),
                mp_values=info.tactile,
                object_poses=info.object_poses,
                targets=targets,
                planned_contacts=mg[scored] if scored.size else None,
                achieved_contacts=achieved[scored] if scored.size else None,
            )

    def _result(self, seconds: float, step_ms: np.ndarray) -> RunResult:
        with self._streams():
            T = self.steps
            log = {
                "contact_error": self.errors[:T].cpu().numpy(),
                "scored": self.scored[:T].cpu().numpy(),
                "object_xy": self.object_xy[:T].cpu().numpy().astype(np.float64),
                "table_depth": self.table_depth[:T].cpu().numpy().astype(np.float64),
                "stray": self.stray[:T].cpu().numpy(),
                "step_ms": step_ms,
            }
            done = self.done.cpu().numpy()
            finish = self.finish_step.cpu().numpy()
            final = np.where(done[:, None, None], self.final_poses.cpu().numpy(), self._poses.cpu().numpy()).astype(
                np.float64
            )
            failed = self.planner.failed.cpu().numpy()
            clear = self.clearance.read()
        log["steps"] = np.where(done, finish + 1, T)
        names = [o.name for o in self.spec.objects]
        targets = {p.obj: np.asarray(p.target, dtype=np.float64) for stage in self.spec.stages for p in stage}
        c = self.scene.config
        worlds = []
        for e in range(self.n_worlds):
            err = log["contact_error"][:, e]
            err = err[np.isfinite(err)]
            final_err = {
                n: float(1e3 * np.linalg.norm(final[e, i, :2] - targets[n])) if n in targets else None
                for i, n in enumerate(names)
            }
            failed_pushes = [p.push.obj for p in self.planner.pushes if failed[e, p.index]]
            cs = clearance_summary(
                self.contact_pairs,
                steps=clear["steps"],
                self_contact_steps=int(clear["self_contact_steps"][e]),
                self_overlap_max=float(clear["self_overlap_max"][e]),
                pair_min_distance=clear["pair_min_distance"][e],
                pair_contact_steps=clear["pair_contact_steps"][e],
                table_depth_max=float(clear["table_depth_max"][e]),
                table_press_steps=int(clear["table_press_steps"][e]),
                contact_distance=self.clearance.clearance.contact_distance,
                top=3,
            )
            table_max = float(1e3 * log["table_depth"][:, e].max(initial=0.0))
            reached = bool(
                done[e]
                and not failed_pushes
                and all(v < 1e3 * SUCCESS_TOLERANCE for v in final_err.values() if v is not None)
            )
            collision_free = cs["self_contact_steps"] == 0 and table_max <= 1e3 * COLLISION_FREE_DEPTH
            stray_steps = int(log["stray"][:, e].sum())
            worlds.append(
                {
                    "task": self.spec.name,
                    "controller": self.controller.name,
                    "solver": c.solver,
                    "solver_iterations": c.iterations,
                    "substeps": int(c.substeps),
                    "collide_every": int(c.collide_every),
                    "steps": int(log["steps"][e]),
                    "finished": bool(done[e]),
                    "contact_error_median_mm": float(1e3 * np.median(err)) if err.size else None,
                    "contact_error_p95_mm": float(1e3 * np.percentile(err, 95)) if err.size else None,
                    "contact_error_max_mm": float(1e3 * err.max()) if err.size else None,
                    "object_final_error_mm": final_err,
                    "success": bool(reached and collision_free and stray_steps == 0),
                    "reached": reached,
                    "failed_pushes": failed_pushes,
                    "stray_contact_steps": stray_steps,
                    "table_depth_max_mm": table_max,
                    "table_press_steps": int((log["table_depth"][:, e] > PRESS_DEPTH).sum()),
                    "self_contact_steps": cs["self_contact_steps"],
                    "self_overlap_max_mm": cs["self_overlap_max_mm"],
                    "closest_pairs": cs["closest_pairs"],
                    "collision_free": collision_free,
                    "control_step_ms_median": float(np.median(step_ms)) if step_ms.size else None,
                }
            )
        summary = self._summary(worlds, log, seconds)
        return RunResult(summary, worlds, log)

    def _summary(self, worlds: list[dict], log: dict, seconds: float) -> dict:
        err = log["contact_error"]
        err = 1e3 * err[np.isfinite(err)].astype(np.float64)
        pushed = [n for n in worlds[0]["object_final_error_mm"] if worlds[0]["object_final_error_mm"][n] is not None]
        env_steps = int(np.sum(log["steps"]))
        return {
            "task": self.spec.name,
            "controller": self.controller.name,
            "device": self.device,
            "n_worlds": self.n_worlds,
            "captured": self._replay is not None,
            "compiled_planner": self.compile_planner,
            "avoidance": self.avoidance,
            "perturbation": {
                "q0_std_rad": self.perturbation.q0_std,
                "object_xy_std_m": self.perturbation.object_xy_std,
                "object_yaw_std_rad": self.perturbation.object_yaw_std,
                "seed": self.perturbation.seed,
                "nominal_world": self.perturbation.nominal_world,
                "observation_noise_m": self.perturbation.observation_noise,
            },
            "scene": self.scene.config.to_dict(),
            "planner": dataclasses.asdict(self.planner.cfg),
            "steps_run": int(self.steps),
            "seconds": seconds,
            "world_steps_per_s": self.n_worlds * self.steps / seconds if seconds > 0 else None,
            "finished_world_steps": env_steps,
            "success_rate": float(np.mean([w["success"] for w in worlds])),
            "reached_rate": float(np.mean([w["reached"] for w in worlds])),
            "finished_rate": float(np.mean([w["finished"] for w in worlds])),
            "contact_error_mm": _stats(err),
            "world_contact_error_max_mm": _stats(
                [w["contact_error_max_mm"] for w in worlds if w["contact_error_max_mm"] is not None]
            ),
            "object_final_error_mm": {n: _stats([w["object_final_error_mm"][n] for w in worlds]) for n in pushed},
            "table_depth_max_mm": _stats([w["table_depth_max_mm"] for w in worlds]),
            "stray_contact_worlds": int(sum(w["stray_contact_steps"] > 0 for w in worlds)),
            "self_contact_worlds": int(sum(w["self_contact_steps"] > 0 for w in worlds)),
            "self_contact_steps": _stats([w["self_contact_steps"] for w in worlds]),
            "collision_free_rate": float(np.mean([w["collision_free"] for w in worlds])),
        }


def table_depth(points: torch.Tensor, config: SceneConfig) -> torch.Tensor:
    """Deepest reach [m] of an MP sphere below the table top per world, over the MPs above the table's footprint
    (0: none). ``points``: MP centres ``(E, N, 3)`` [m], spheres of ``config.mp_radius``; returns ``(E,)``."""
    (cx, cy), (sx, sy, _) = config.table_center, config.table_size
    over = ((points[..., 0] - cx).abs() <= sx / 2) & ((points[..., 1] - cy).abs() <= sy / 2)
    depth = torch.where(over, config.table_height - (points[..., 2] - config.mp_radius), 0.0)
    return depth.amax(dim=1).clamp_min(0.0)


@contextlib.contextmanager
def _both_streams(stream, wp_stream):
    with torch.cuda.stream(stream), wp.ScopedStream(wp_stream):
        yield


def _stats(x) -> dict[str, float | None]:
    """Median / p95 / max of ``x`` (None when empty)."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"median": None, "p95": None, "max": None}
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "max": float(x.max())}
