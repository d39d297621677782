"""Multi-object manipulation tasks of the paper, their closed-loop runner, metrics and plots.

- ``sequential``: two objects; the first, once delivered, stands next to the second's path, so the arm must go
  over and around it to reach and push the second.
- ``simultaneous``: two objects pushed at the same time by two body parts: the side of the left forearm sweeps a
  tall box sideways towards the midline (a line push) while the flat fingertips of the right hand push a small box
  forward (a face push).

Each control step: the planner gives the target morphology Mg (FK of its planned configuration), the controller
turns (M0, Mg) into the next joint command, and the scene moves the robot and the objects. The contact-point
error is the distance between the planned position of each pushing MP (in Mg) and where it ends up.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..kinematics import Kinematics
from ..robot import Robot
from ..scene import ObjectSpec, Scene
from ..skin import Skin
from .controllers import Controller
from .planner import PlannerConfig, Push, PushPlanner

TASKS = ("sequential", "simultaneous")


@dataclass
class TaskSpec:
    """Objects, their targets (as stages of pushes) and the start configuration."""

    name: str
    objects: list[ObjectSpec]
    stages: list[list[Push]]
    q0: np.ndarray
    max_steps: int = 1500


def default_q0(robot: Robot) -> np.ndarray:
    """Arms raised in front of the body, elbows bent, hands above the table."""
    q = robot.neutral_q()
    for name, value in {
        "left_shoulder_pitch": -0.9,
        "right_shoulder_pitch": -0.9,
        "left_elbow": -0.9,
        "right_elbow": -0.9,
    }.items():
        if name in robot.joint_names:
            q[robot.joint_names.index(name)] = value
    lo, hi = robot.joint_limits.T
    return np.clip(q, lo, hi).astype(np.float32)


def make_task(name: str, robot: Robot) -> TaskSpec:
    """One of the paper's two tasks with default objects and targets on the scene's default table."""
    if name == "sequential":  # box_a, once delivered, stands between the robot and cylinder_b's push line
        objects = [
            ObjectSpec("box_a", "box", (0.07, 0.07, 0.07), (0.30, 0.22)),
            ObjectSpec("cylinder_b", "cylinder", (0.035, 0.08), (0.44, -0.10)),
        ]
        stages = [
            [Push("box_a", (0.30, 0.08), "left_hand", mode="face")],
            [Push("cylinder_b", (0.44, 0.04), "right_hand", mode="face")],
        ]
    elif name == "simultaneous":  # the left forearm and the right hand push one box each, at the same time
        # The shipped arm cannot lay its forearm (4 cm radius) on a 7 cm box on this table: with the wrist and hand
        # clear of the table, the forearm's axis comes no lower than 0.82-0.85 m (7-10 cm above the top) over the
        # table, lying forward along x near its front edge; a forward (+x) push with its side is out of reach. So it
        # sweeps box_a sideways (-y), and box_a is 12 cm tall (its face reaches the forearm) and 12 cm deep along
        # the push (no tipping under a push 9-10 cm up: half-depth 6 cm > mu 0.5 x 10 cm).
        objects = [
            ObjectSpec("box_a", "box", (0.07, 0.12, 0.12), (0.24, 0.17)),
            ObjectSpec("box_b", "box", (0.07, 0.07, 0.07), (0.36, -0.20)),
        ]
        stages = [
            [
                Push("box_a", (0.24, 0.07), "left_forearm", steer=3.0, mode="line"),
                Push("box_b", (0.46, -0.20), "right_hand", steer=3.0, mode="face"),
            ]
        ]
    else:
        raise ValueError(f"unknown task {name!r}; tasks are {', '.join(TASKS)}")
    return TaskSpec(name, objects, stages, default_q0(robot))


@dataclass
class TaskResult:
    """Per-step logs and the summary of one run."""

    task: str
    controller: str
    steps: int
    summary: dict
    log: dict = field(repr=False)


def run_task(
    spec: TaskSpec,
    robot: Robot,
    skin: Skin,
    controller: Controller,
    scene_kwargs: dict | None = None,
    planner_config: PlannerConfig | None = None,
    recorder=None,
    max_steps: int | None = None,
) -> TaskResult:
    """Run a task closed-loop; ``recorder`` (an ``mgwarp.usd.UsdRecorder`` at ``fps = 1 / control_dt``) gets every
    control step."""
    scene = Scene(robot, skin, spec.objects, **(scene_kwargs or {}))
    kin = Kinematics(robot, skin)
    names = [o.name for o in spec.objects]
    shapes = {o.name: (o.kind, tuple(o.size)) for o in spec.objects}
    planner = PushPlanner(
        robot, skin, shapes, spec.stages, spec.q0, scene.mp_radius, planner_config, table_top=scene.table_height
    )
    scene.reset(spec.q0)
    if recorder is not None:
        for o in spec.objects:
            recorder.add_object(o.name, o.kind, o.size)
    q = spec.q0.copy()
    log: dict[str, list] = {
        "t": [],
        "contact_error": [],
        "object_xy": [],
        "step_ms": [],
        "stray_contact": [],
        "table_depth": [],
    }
    limit = max_steps or spec.max_steps
    step = 0
    for step in range(limit):
        poses = scene.object_poses()
        t0 = time.perf_counter()
        q_plan, planned = planner.plan(poses)
        if planner.finished:
            break
        m0, mg = kin.points(q), kin.points(q_plan)
        q_next = controller.command(q, m0, mg)
        log["step_ms"].append(1e3 * (time.perf_counter() - t0))
        info = scene.step(q_next)
        achieved = kin.points(q_next)
        active = sorted(planned)  # the scored contact MPs of pushes in their push phase
        errors = {int(mp): float(np.linalg.norm(achieved[mp] - mg[mp])) for mp in active}
        log["table_depth"].append(table_depth(scene, achieved))
        log["t"].append(step * scene.control_dt)
        log["contact_error"].append(errors)
        log["object_xy"].append([poses[n][:2].tolist() for n in names])
        pushing = {p.obj for p in planner.active()}
        stray = [n for i, n in enumerate(names) if n not in pushing and info.object_force[i] > 1e-3]
        log["stray_contact"].append(stray)
        if recorder is not None:
            planned_points = mg[active] if active else None
            recorder.record(
                step * scene.control_dt,
                q_next,
                mp_values=info.tactile,
                object_poses=scene.object_poses(),
                targets=np.array([[*p.target, poses[p.obj][2]] for s in spec.stages for p in s], dtype=np.float32),
                planned_contacts=planned_points,
                achieved_contacts=achieved[active] if active else None,
            )
        q = q_next
    final = scene.object_poses()
    targets = {p.obj: np.asarray(p.target) for stage in spec.stages for p in stage}
    final_err = {n: float(np.linalg.norm(final[n][:2] - targets[n])) if n in targets else None for n in names}
    err = np.array([e for row in log["contact_error"] for e in row.values()])
    summary = {
        "task": spec.name,
        "controller": controller.name,
        "solver": scene.solver_name,
        "solver_iterations": scene.solver_iterations,
        "substeps": scene.substeps,
        "collide_every": scene.collide_every,
        "steps": step + 1,
        "finished": planner.finished,
        "contact_error_median_mm": float(1e3 * np.median(err)) if err.size else None,
        "contact_error_p95_mm": float(1e3 * np.percentile(err, 95)) if err.size else None,
        "contact_error_max_mm": float(1e3 * err.max()) if err.size else None,
        "object_final_error_mm": {n: None if e is None else 1e3 * e for n, e in final_err.items()},
        "success": bool(
            planner.finished
            and not any(p.failed for stage in spec.stages for p in stage)
            and all(e is not None and e < 0.02 for e in final_err.values())
        ),
        "failed_pushes": [p.obj for stage in spec.stages for p in stage if p.failed],
        "stray_contact_steps": int(sum(bool(s) for s in log["stray_contact"])),
        "table_depth_max_mm": float(1e3 * max(log["table_depth"], default=0.0)),
        "table_press_steps": int(sum(d > 1e-3 for d in log["table_depth"])),
        "control_step_ms_median": float(np.median(log["step_ms"])) if log["step_ms"] else None,
    }
    return TaskResult(spec.name, controller.name, step + 1, summary, log)


def table_depth(scene: Scene, points: np.ndarray) -> float:
    """Deepest reach [m] of an MP sphere below the table top, over the MPs above the table's footprint (0: none).

    ``points``: MP centres ``(N, 3)`` [m]; each MP is a sphere of ``scene.mp_radius``.
    """
    (cx, cy), (sx, sy, _) = scene.table_center, scene.table_size
    over = (np.abs(points[:, 0] - cx) <= sx / 2) & (np.abs(points[:, 1] - cy) <= sy / 2)
    depth = scene.table_height - (points[over, 2] - scene.mp_radius)
    return float(max(depth.max(initial=0.0), 0.0))


def summary_table(results: list[TaskResult]) -> str:
    """Markdown table of task summaries."""
    head = (
        "| task | controller | steps | success | contact err median / p95 / max [mm] | final object error [mm] "
        "| stray-contact steps | table press max [mm] / steps > 1 mm | control step [ms] |\n"
        "|---|---|---:|---|---|---|---:|---|---:|\n"
    )

    def f(x):
        return "n/a" if x is None else f"{x:.1f}"

    rows = ""
    for r in results:
        s = r.summary
        finals = ", ".join(f"{n} {f(e)}" for n, e in s["object_final_error_mm"].items())
        rows += (
            f"| {s['task']} | {s['controller']} | {s['steps']} | {'yes' if s['success'] else 'no'} "
            f"| {f(s['contact_error_median_mm'])} / {f(s['contact_error_p95_mm'])} / {f(s['contact_error_max_mm'])} "
            f"| {finals} | {s['stray_contact_steps']} | {f(s['table_depth_max_mm'])} / {s['table_press_steps']} "
            f"| {f(s['control_step_ms_median'])} |\n"
        )
    return head + rows


def plot_result(result: TaskResult, spec: TaskSpec, out: Path) -> list[Path]:
    """Object trajectories (the paper's Fig. 6) and contact-point error over time (Fig. 7) as PNGs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    names = [o.name for o in spec.objects]
    xy = np.array(result.log["object_xy"])  # (steps, n_objects, 2)
    fig, ax = plt.subplots(figsize=(5, 5))
    targets = {p.obj: p.target for stage in spec.stages for p in stage}
    for i, n in enumerate(names):
        if len(xy):
            ax.plot(xy[:, i, 1], xy[:, i, 0], label=n)
            ax.plot(xy[0, i, 1], xy[0, i, 0], "o", color=ax.lines[-1].get_color())
        if n in targets:
            ax.plot(targets[n][1], targets[n][0], "x", markersize=10, color="k")
    ax.set_xlabel("y [m] (robot's left +)")
    ax.set_ylabel("x [m] (forward)")
    ax.invert_xaxis()
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    ax.set_title(f"{result.task} / {result.controller}: object paths (o start, x target)")
    fig.tight_layout()
    traj = out / f"{result.task}_{result.controller}_trajectories.png"
    fig.savefig(traj, dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.2))
    t = np.array(result.log["t"])
    for mp in sorted({mp for row in result.log["contact_error"] for mp in row}):
        series = [(ti, row[mp]) for ti, row in zip(t, result.log["contact_error"], strict=True) if mp in row]
        ts, es = zip(*series, strict=True)
        ax.plot(ts, 1e3 * np.array(es), ".", markersize=2, label=f"MP {mp}")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("contact-point error [mm]")
    ax.set_title(f"{result.task} / {result.controller}")
    if ax.lines:
        ax.legend(markerscale=4)
    fig.tight_layout()
    err_png = out / f"{result.task}_{result.controller}_contact_error.png"
    fig.savefig(err_png, dpi=110)
    plt.close(fig)
    return [traj, err_png]


def save_result(result: TaskResult, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{result.task}_{result.controller}_summary.json"
    path.write_text(json.dumps(result.summary, indent=1))
    return path
