"""The learned controller in the closed loop, measured for RESULTS.md: both pushing tasks with the network alone
(:func:`evaluate_learned`), the tasks' variants against dls (:func:`run_variants`), and what the network adds to
``hybrid`` (:func:`hybrid_budget`). ``mgwarp study learned|variants|hybrid-budget`` runs them.

- :func:`evaluate_learned`: the one-world runner (``mgwarp.control.tasks.run_task``) drives the scene; the
  controller is the network iterated with FK feedback (no Jacobian, no IK), optionally with Gaussian noise on the
  observed M0. One row per task, ``summary.json`` in ``out``.
- :func:`run_variants`: each variant changes one of the shipped tasks (``mgwarp.control.tasks.make_task``):
  ``start_s<seed>`` (the start pose perturbed by N(0, 0.1 rad) per joint; ``wide_s<seed>``: 0.3 rad), ``shift``
  (every object and its target moved by (+2, -2) cm), ``small`` (boxes 6 cm instead of 7 cm, the cylinder 3 cm
  instead of 3.5 cm radius). One row per run, ``variants.json`` in ``out``.
- :func:`hybrid_budget`: each control step of a dls closed loop (the trajectory is dls's, 3 iterations) is probed
  from the same state: the mean and max distance of the moving MPs to the target morphology Mg after ``k`` DLS
  iterations from q (dls) and from the learned controller's command (hybrid: k = 0 is the learned step alone,
  within the per-step joint limit), k = 0..3, and their times.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mgwarp.defaults import TASKS

#: The task variants of :func:`run_variants`.
VARIANTS = ("start_s1", "start_s2", "wide_s1", "wide_s2", "shift", "small")
#: DLS iterations after the start of each step that :func:`hybrid_budget` probes.
BUDGETS = (0, 1, 2, 3)


def _f(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"


def evaluate_learned(
    checkpoint: str,
    policy,
    tasks: Sequence[str] = TASKS,
    max_steps: int | None = None,
    noise_mm: float = 0.0,
    out: str | Path | None = None,
    log: Callable[[str], None] = print,
) -> list[dict[str, Any]]:
    """Both pushing tasks with the learned controller alone.

    Args:
        checkpoint: Model file or training run folder.
        policy: The controller's ``mgwarp.control.learned.PolicyConfig``.
        tasks: Task names.
        max_steps: Control steps at most (None: the task's).
        noise_mm: Standard deviation of Gaussian noise on the observed M0 [mm] (0: none).
        out: Folder of ``summary.json`` (None: not written).
        log: Where the row of each task goes.

    Returns:
        Each task's run summary, with ``wall_s``, ``policy`` and ``checkpoint``.
    """
    import torch

    from mgwarp.control.controllers import LearnedController, checkpoint_skin
    from mgwarp.control.tasks import make_task, run_task
    from mgwarp.robot import Robot

    robot = Robot.default()
    skin = checkpoint_skin(checkpoint, robot)
    controller = LearnedController(robot, skin, checkpoint, policy=policy)
    if noise_mm > 0:
        gen = torch.Generator(device=controller.torch_device).manual_seed(0)
        inner = controller.command

        def noisy(q, m0, mg):
            noise = torch.randn(m0.shape, generator=gen, device=m0.device, dtype=m0.dtype)
            return inner(q, m0 + 1e-3 * noise_mm * noise, mg)

        controller.command = noisy
    rows = []
    for task in tasks:
        t0 = time.time()
        spec = make_task(task, robot)
        result = run_task(spec, robot, skin, controller, max_steps=max_steps)
        s = result.summary
        s["wall_s"] = time.time() - t0
        s["policy"] = policy.to_dict()
        s["checkpoint"] = str(checkpoint)
        rows.append(s)
        objs = ", ".join(f"{k} {_f(v)}" for k, v in s["object_final_error_mm"].items())
        log(
            f"{task}: steps {s['steps']} success {s['success']} contact err "
            f"{_f(s['contact_error_median_mm'])} / {_f(s['contact_error_p95_mm'])} / {_f(s['contact_error_max_mm'])} mm"
            f" | {objs} | stray {s['stray_contact_steps']} | table {s['table_depth_max_mm']:.1f} mm / "
            f"{s['table_press_steps']} | failed {s['failed_pushes']} | {s['control_step_ms_median']:.1f} ms/step, "
            f"{s['wall_s']:.0f} s"
        )
    if out:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json.dumps(rows, indent=1))
    return rows


def task_variant(spec, name: str, robot):
    """``spec`` (a ``TaskSpec``) changed as :data:`VARIANTS` ``name`` says (see the module docstring)."""
    if name.startswith(("start_s", "wide_s")):
        rng = np.random.default_rng(int(name.split("_s")[-1]))
        lo, hi = robot.joint_limits.T
        sigma = 0.1 if name.startswith("start_s") else 0.3
        q0 = np.clip(spec.q0 + rng.normal(0, sigma, spec.q0.shape), lo, hi).astype(np.float32)
        return dataclasses.replace(spec, q0=q0)
    if name == "shift":
        d = np.array([0.02, -0.02])
        objects = [dataclasses.replace(o, position=tuple(np.asarray(o.position[:2]) + d)) for o in spec.objects]
        stages = [[dataclasses.replace(p, target=tuple(np.asarray(p.target) + d)) for p in s] for s in spec.stages]
        return dataclasses.replace(spec, objects=objects, stages=stages)
    if name == "small":
        objects = []
        for o in spec.objects:
            size = list(o.size)
            if o.kind == "box":  # 7 cm sides become 6 cm (the tall box keeps its 12 cm)
                size = [0.06 if abs(v - 0.07) < 1e-9 else v for v in size]
            else:
                size[0] = 0.03
            objects.append(dataclasses.replace(o, size=tuple(size)))
        return dataclasses.replace(spec, objects=objects)
    raise ValueError(f"unknown variant {name!r}; variants are {', '.join(VARIANTS)}")


def run_variants(
    checkpoint: str,
    variants: Sequence[str] = VARIANTS,
    tasks: Sequence[str] = TASKS,
    controllers: Sequence[str] = ("dls", "learned"),
    iterations: int = 4,
    out: str | Path | None = None,
    log: Callable[[str], None] = print,
) -> list[dict[str, Any]]:
    """Every task x variant x controller (``dls``, ``learned`` with ``iterations`` evaluations per step) on one
    world; returns the run summaries (with ``variant`` and ``wall_s``) and writes ``out/variants.json``."""
    from mgwarp.control.controllers import DLSController, LearnedController, checkpoint_skin
    from mgwarp.control.learned import PolicyConfig
    from mgwarp.control.tasks import make_task, run_task
    from mgwarp.robot import Robot

    robot = Robot.default()
    skin = checkpoint_skin(checkpoint, robot)
    makers = {
        "dls": lambda: DLSController(robot, skin),
        "learned": lambda: LearnedController(robot, skin, checkpoint, policy=PolicyConfig(iterations=iterations)),
    }
    rows = []
    for task in tasks:
        for name in variants:
            for c in controllers:
                spec = task_variant(make_task(task, robot), name, robot)  # fresh: a run changes its pushes' state
                t0 = time.time()
                s = run_task(spec, robot, skin, makers[c]()).summary
                s["variant"], s["wall_s"] = name, time.time() - t0
                rows.append(s)
                objs = ", ".join(f"{k} {_f(v)}" for k, v in s["object_final_error_mm"].items())
                log(
                    f"{task} {name} {c}: success {s['success']} steps {s['steps']} contact err "
                    f"{_f(s['contact_error_median_mm'])} / {_f(s['contact_error_p95_mm'])} / "
                    f"{_f(s['contact_error_max_mm'])} mm | {objs} | table {s['table_depth_max_mm']:.1f} mm | "
                    f"failed {s['failed_pushes']} stray {s['stray_contact_steps']}"
                )
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "variants.json").write_text(json.dumps(rows, indent=1, default=str))
    return rows


def hybrid_budget(tasks: Sequence[str] = ("sequential", "simultaneous"), max_steps: int | None = None) -> dict:
    """Per task, per start (``dls``, ``hybrid``) and per budget k of :data:`BUDGETS`: the mean and max MP error
    [mm] over the dls run's steps and the median time [ms] of the start plus k iterations; and the run's steps."""
    import torch

    from mgwarp import Robot, Skin
    from mgwarp.control.controllers import DLSController, LearnedController, moving_points
    from mgwarp.control.runner import ClosedLoop
    from mgwarp.control.tasks import make_task

    robot = Robot.default()
    skin = Skin.sample(robot)
    moving = torch.as_tensor(moving_points(robot, skin))
    dls = DLSController(robot, skin)
    probe = DLSController(robot, skin)
    learned = LearnedController(robot, skin)
    fk = learned._fk
    rows: dict[str, dict] = {}

    class Probe(DLSController):
        """dls's command; every call also measures both starts at every budget."""

        def command(self, q, m0, mg):
            target = mg[:, moving]
            for name in ("dls", "hybrid"):
                t0 = time.perf_counter()
                start = q if name == "dls" else learned.command(q, m0, mg)
                t_start = time.perf_counter() - t0
                for k in BUDGETS:
                    t0 = time.perf_counter()
                    qk = start if k == 0 else probe.refine(start, mg, k).clone()
                    seconds = t_start + time.perf_counter() - t0
                    err = torch.linalg.vector_norm(fk(qk)[:, moving] - target, dim=-1)
                    log[name][k].append((float(err.mean()), float(err.max()), seconds))
            return dls.command(q, m0, mg)

    for task in tasks:
        log = {name: {k: [] for k in BUDGETS} for name in ("dls", "hybrid")}
        loop = ClosedLoop(make_task(task, robot), robot, skin, Probe(robot, skin), max_steps=max_steps)
        result = loop.run(progress=False)
        rows[task] = {
            name: {
                k: {
                    "mean_mm": 1e3 * float(np.mean([e[0] for e in log[name][k]])),
                    "max_mm": 1e3 * float(np.max([e[1] for e in log[name][k]])),
                    "ms": 1e3 * float(np.median([e[2] for e in log[name][k]])),
                }
                for k in BUDGETS
            }
            for name in ("dls", "hybrid")
        }
        rows[task]["steps"] = result.worlds[0]["steps"]
    return rows


def format_hybrid_budget(rows: dict) -> str:
    """:func:`hybrid_budget`'s numbers as a Markdown table."""
    lines = [
        "| task | start | k = 0 | k = 1 | k = 2 | k = 3 |  (mean / max MP error [mm], median ms: start + k iterations)",
        "|---|---|---|---|---|---|---|",
    ]
    for task, r in rows.items():
        for name in ("dls", "hybrid"):
            cells = " | ".join(
                f"{r[name][k]['mean_mm']:.2f} / {r[name][k]['max_mm']:.2f}, {r[name][k]['ms']:.1f}" for k in BUDGETS
            )
            lines.append(f"| {task} ({r['steps']} steps) | {name} | {cells} | |")
    return "\n".join(lines)
