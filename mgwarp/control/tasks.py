"""Multi-object manipulation tasks of the paper, their closed-loop runner, metrics and plots.

- ``sequential``: two objects; the first, once delivered, stands next to the second's path, so the arm must go
  over and around it to reach and push the second.
- ``simultaneous``: two objects pushed at the same time by two body parts: the side of the left forearm sweeps a
  tall box sideways towards the midline (a line push) while the flat fingertips of the right hand push a small box
  forward (a face push).
- ``push``: one arm, one box: a skin region (``region``, e.g. a single arm's hand) pushes a 12 cm tall box 12 cm
  sideways on a table placed for the robot (the simplest closed-loop task, for any robot with a start pose in
  ``START_POSES``, its own ``Robot.start_pose`` or its neutral one; see ``push_task``).

Each control step: the planner gives the target morphology Mg (FK of its planned configuration), the controller
turns (M0, Mg) into the next joint command, and the scene moves the robot and the objects. The contact-point
error is the distance between the planned position of each pushing MP (in Mg) and where it ends up.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..defaults import TASK_CHOICES
from ..robot import Robot
from ..sim.config import ObjectSpec, SceneConfig
from ..skin import Skin
from .controllers import Controller
from .pushes import PlannerConfig, Push


@dataclass
class TaskSpec:
    """Objects, their targets (as stages of pushes), the start configuration and the task's scene settings.

    Attributes:
        scene: ``SceneConfig`` fields the task sets (e.g. ``table_height``, ``table_center`` for a table placed
            for the robot), applied over the scene configuration a run is given; empty: the default table.
    """

    name: str
    objects: list[ObjectSpec]
    stages: list[list[Push]]
    q0: np.ndarray
    max_steps: int = 1500
    scene: dict = field(default_factory=dict)

    def scene_config(self, config: SceneConfig | None = None) -> SceneConfig:
        """``config`` (default ``SceneConfig()``) with this task's ``scene`` settings."""
        return replace(config or SceneConfig(), **self.scene)


#: Start poses of the tasks by joint name [rad or m] (joints not named stay at the neutral 0, clipped to the limits;
#: a robot's own ``Robot.start_pose``, e.g. ``--start-pose JOINT=VALUE``, goes over them): the shipped robot's arms
#: raised in front of the body, elbows bent, hands above the table; the Panda's "ready" pose (hand pointing down in
#: front of the base); Baxter's arms turned forward (s0 -/+ 45 deg from their 45-degree mounts), upper arms raised,
#: elbows bent, the wrists level and pointing forward (grippers ahead), each wrist 0.81 m ahead and 0.34 m above the
#: base frame (the ``push`` table 0.12 m above it), the two mirrored.
START_POSES = {
    "left_shoulder_pitch": -0.9,
    "right_shoulder_pitch": -0.9,
    "left_elbow": -0.9,
    "right_elbow": -0.9,
    "panda_joint2": -0.785,
    "panda_joint4": -2.356,
    "panda_joint6": 1.571,
    "panda_joint7": 0.785,
    "left_s0": -0.785,
    "left_s1": -0.8,
    "left_e1": 1.6,
    "left_w1": -0.8,
    "right_s0": 0.785,
    "right_s1": -0.8,
    "right_e1": 1.6,
    "right_w1": -0.8,
}


def default_q0(robot: Robot) -> np.ndarray:
    """The tasks' start configuration: the robot's own ``start_pose`` and ``START_POSES`` for the joints they name
    (the robot's first), the neutral ``q`` for the others, clipped to the limits."""
    q = robot.neutral_q()
    for name, value in {**START_POSES, **robot.start_pose}.items():
        if name in robot.joint_names:
            q[robot.joint_names.index(name)] = value
    lo, hi = robot.joint_limits.T
    return np.clip(q, lo, hi).astype(np.float32)


#: ``push_task``'s geometry [m]: the box's full extents (12 cm tall: a hand whose fingers reach below its skin can
#: push 65% up its face without pressing them into the table; 10 cm deep along the push: no tipping, half-depth
#: 5 cm > friction 0.5 x 8 cm contact height), how far below the pushing link's origin at the start pose the table
#: top lies, the box's start offset from that origin (forward x, sideways y) and the push along -y.
PUSH_BOX, PUSH_TABLE_DROP, PUSH_START, PUSH_LENGTH = (0.08, 0.10, 0.12), 0.22, (0.08, 0.12), 0.12


def push_task(robot: Robot, region: str | None = None, mode: str = "face") -> TaskSpec:
    """``push``: the link ``region`` (its skin region; default ``right_hand``) pushes a box ``PUSH_LENGTH`` along -y
    (a face push: the region's MPs facing the push, at 65% of the box's height: a hand's flat face, or the side of
    a wrist's cylinder, as Baxter's ``left_wrist`` from its start pose in ``START_POSES``).

    Placed from the robot's start pose (``default_q0``): the table top ``PUSH_TABLE_DROP`` below the pushing link's
    origin, centred ahead of it; the box starts ``PUSH_START`` from that origin (forward, to the robot's left) and
    ends ``PUSH_LENGTH`` to the right of its start. The pushing arm goes over, behind and down to it as in the
    paper's tasks (``PushPlanner``).

    Raises:
        ValueError: No ``region`` given and the robot has no ``right_hand`` (the message lists its links), the
            table would not stand above the floor (the region starts less than ``PUSH_TABLE_DROP`` above it), or a
            link the region carries (a gripper below a wrist) would start at or below the table top.
    """
    from ..kinematics import Kinematics

    if region is None:
        if "right_hand" not in robot.link_names:
            raise ValueError(
                f"task 'push' on {robot.name} needs the pushing region (a link with skin, e.g. its hand): "
                f"region=... (mgwarp tasks --region LINK); links are: {', '.join(robot.link_names)}"
            )
        region = "right_hand"
    q0 = default_q0(robot)
    origins = Kinematics(robot).body_transforms(q0)[:, :3].astype(np.float64)  # (body_count, 3) link origins
    body = robot.link_index(region)
    origin = origins[body]
    top = float(origin[2] - PUSH_TABLE_DROP)
    pose = "start from a pose that holds {} higher (Robot.set_start_pose, --start-pose JOINT=VALUE)"
    if top <= 0:
        raise ValueError(
            f"task 'push' on {robot.name}: its table would stand at z = {top:.3f} m ({PUSH_TABLE_DROP} m below "
            f"{region} at the start pose), not above the scene's floor (z = 0); " + pose.format(region)
        )
    carried = [b for b in range(robot.body_count) if b != body and _carries(robot.body_parent, body, b)]
    low = [robot.link_names[b] for b in carried if origins[b, 2] <= top]
    if low:  # e.g. a wrist that pushes with its gripper hanging below it
        raise ValueError(
            f"task 'push' on {robot.name}: {region} carries {', '.join(low)}, at the start pose at or below the "
            f"table top (z = {top:.3f} m, {PUSH_TABLE_DROP} m below {region}); push with the lowest link or "
            + pose.format("them")
        )
    start = (float(origin[0] + PUSH_START[0]), float(origin[1] + PUSH_START[1]))
    target = (start[0], start[1] - PUSH_LENGTH)
    objects = [ObjectSpec("box", "box", PUSH_BOX, start)]
    stages = [[Push("box", target, region, mode=mode, height=0.65 if mode == "face" else None)]]
    scene = {"table_height": top, "table_center": (float(origin[0] + 0.15), float(origin[1]))}
    return TaskSpec("push", objects, stages, q0, max_steps=1500, scene=scene)


def _carries(body_parent: np.ndarray, link: int, other: int) -> bool:
    """Whether ``other`` lies below ``link`` in the kinematic tree (moves with it)."""
    while other >= 0:
        other = int(body_parent[other])
        if other == link:
            return True
    return False


def make_task(name: str, robot: Robot, region: str | None = None) -> TaskSpec:
    """One of the paper's two tasks with default objects and targets on the scene's default table, or ``push``
    (``push_task``, with ``region``)."""
    if name == "push":
        return push_task(robot, region)
    if region is not None:
        raise ValueError(f"task {name!r} has its own pushing regions; region applies to task 'push'")
    if name == "sequential":  # box_a, once delivered, stands between the robot and cylinder_b's push line
        objects = [
            ObjectSpec("box_a", "box", (0.07, 0.07, 0.07), (0.30, 0.22)),
            ObjectSpec("cylinder_b", "cylinder", (0.035, 0.08), (0.44, -0.10)),
        ]
        # the hands push 65% up the objects' faces: at mid-height the wrists, kept clear of the table, cannot follow
        # the boxes to their targets (a hand at 50% reaches them only by dipping 10-15 mm into the table)
        stages = [
            [Push("box_a", (0.30, 0.08), "left_hand", mode="face", height=0.65)],
            [Push("cylinder_b", (0.44, 0.04), "right_hand", mode="face", height=0.65)],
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
        raise ValueError(f"unknown task {name!r}; tasks are {', '.join(TASK_CHOICES)}")
    return TaskSpec(name, objects, stages, default_q0(robot))


@dataclass
class TaskResult:
    """Per-step logs and the summary of one run."""

    task: str
    controller: str
    steps: int
    summary: dict
    log: dict = field(repr=False)

    @classmethod
    def from_run(cls, result) -> TaskResult:
        """World 0 of a ``runner.RunResult``, with per-step logs of the steps before it finished: ``t`` [s],
        ``contact_error`` ``{mp: error [m]}`` per step, ``object_xy``, ``table_depth`` [m], ``stray_contact``,
        ``step_ms``."""
        summary = result.worlds[0]
        n = summary["steps"] - 1 if summary["finished"] else summary["steps"]  # the finishing step moves nothing
        err, scored = result.log["contact_error"][:n, 0], result.log["scored"][:n, 0]
        dt = result.summary["scene"]["control_dt"]
        log = {
            "t": [k * dt for k in range(n)],
            "contact_error": [
                {int(mp): float(e) for mp, e in zip(s_row, e_row, strict=True) if mp >= 0}
                for s_row, e_row in zip(scored, err, strict=True)
            ],
            "object_xy": result.log["object_xy"][:n, 0].tolist(),
            "table_depth": result.log["table_depth"][:n, 0].tolist(),
            "stray_contact": result.log["stray"][:n, 0].tolist(),
            "step_ms": result.log["step_ms"][:n].tolist(),
        }
        return cls(summary["task"], summary["controller"], summary["steps"], summary, log)


def run_task(
    spec: TaskSpec,
    robot: Robot,
    skin: Skin,
    controller: Controller | str,
    scene_config: SceneConfig | None = None,
    planner_config: PlannerConfig | None = None,
    recorder=None,
    max_steps: int | None = None,
    device: str = "cpu",
    checkpoint=None,
    progress: bool | None = None,
    avoidance: bool = True,
) -> TaskResult:
    """Run a task closed-loop in one world (``ClosedLoop`` with ``n_worlds=1``; ``avoidance`` as its); ``recorder``
    (an ``mgwarp.usd.UsdRecorder`` at ``fps = 1 / control_dt``) gets every control step."""
    from .runner import ClosedLoop

    loop = ClosedLoop(
        spec,
        robot,
        skin,
        controller,
        1,
        device,
        scene_config,
        planner_config,
        max_steps=max_steps,
        capture=False if recorder is not None else None,
        checkpoint=checkpoint,
        avoidance=avoidance,
    )
    return TaskResult.from_run(loop.run(progress=progress, recorder=recorder))


def summary_table(results: list[TaskResult]) -> str:
    """Markdown table of task summaries: ``success`` (the objects reached without collision) beside ``reached``
    (the objects within the tolerance, collisions or not)."""
    head = (
        "| task | controller | steps | success | reached | contact err median / p95 / max [mm] "
        "| final object error [mm] | stray-contact steps | table press max [mm] / steps > 1 mm | self-contact steps "
        "| control step [ms] |\n"
        "|---|---|---:|---|---|---|---|---:|---|---:|---:|\n"
    )

    def f(x):
        return "n/a" if x is None else f"{x:.1f}"

    rows = ""
    for r in results:
        s = r.summary
        finals = ", ".join(f"{n} {f(e)}" for n, e in s["object_final_error_mm"].items())
        rows += (
            f"| {s['task']} | {s['controller']} | {s['steps']} | {'yes' if s['success'] else 'no'} "
            f"| {_yes(s.get('reached'))} "
            f"| {f(s['contact_error_median_mm'])} / {f(s['contact_error_p95_mm'])} / {f(s['contact_error_max_mm'])} "
            f"| {finals} | {s['stray_contact_steps']} | {f(s['table_depth_max_mm'])} / {s['table_press_steps']} "
            f"| {s.get('self_contact_steps', 'n/a')} | {f(s['control_step_ms_median'])} |\n"
        )
    return head + rows


def _yes(flag) -> str:
    return "n/a" if flag is None else ("yes" if flag else "no")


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
