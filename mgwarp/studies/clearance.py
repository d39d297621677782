"""Self-contact and table clearance, measured for RESULTS.md (issue 44): of closed-loop task runs
(:func:`clearance_runs`), of freshly generated traversals (:func:`dataset_clearance`) and of the learned
controller's training pairs (:func:`local_clearance`).

    mgwarp study clearance-runs --out results/clearance             # dls, both tasks, avoidance off
    mgwarp study clearance-runs --out results/clearance --avoid     # the DLS IK with clearance objectives
    mgwarp study clearance-data                                     # 256 default traversals, seed 0
    mgwarp study clearance-data --clearance                         # the same with TraversalConfig(clearance=True)
    mgwarp study clearance-local                                    # train-local's pairs without and with --clearance

Task runs, one at a time on the CPU: each run is one world of ``mgwarp.control.runner.ClosedLoop``; its commanded
configurations are taken from the ``recorder`` hook, their morphologies rebuilt by FK and measured with
``mgwarp.collision.run_clearance`` (the runner's own summary counts the same self-contact steps). ``avoid`` gives
the controller's DLS IK the clearance objectives (``DLSController(clearance=ClearanceObjective(...))``),
``planner_avoid`` plans with the planner's avoidance (``PlannerConfig(avoidance=True)``, today's default: self and
table terms in its IK, the tasks' face heights; the ``results/clearance`` runs of 2026-12-25 were made before,
with its self term alone); without it the plans of before (``avoidance=False``). Writes
``OUT/<task>_<controller><suffix>.json`` (the run's summary plus the clearance numbers) and ``.npz`` (per-step q
and clearance) and ``_clearance.png`` (clearance over time).

Traversals: those of ``mgwarp.data.traversal.run_traversals`` (ids ``0 .. n-1``, so the states of the first shard
of ``mgwarp data`` with that seed and 256 traversals per shard); every recorded state's morphology is measured
with ``mgwarp.collision.run_clearance`` (MP spheres of 10 mm radius, the pairs of links at least 3 movable joints
apart checked at the tasks' start pose, the scene's default table).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from mgwarp.defaults import TASKS


class _QRecorder:
    """A ``run_task`` recorder that keeps the commanded configuration of every control step."""

    def __init__(self):
        self.q: list[np.ndarray] = []

    def add_object(self, *args, **kwargs) -> None:
        pass

    def record(self, t, q, **kwargs) -> None:
        self.q.append(np.asarray(q, dtype=np.float32).copy())


def avoiding_dls(
    robot, skin, pairs, margin: float, table_clearance: float, weight: float, table_weight: float | None = None, **kw
):
    """A ``dls`` controller whose IK carries the clearance objectives (self pairs and the table top)."""
    from mgwarp.collision import ClearanceObjective
    from mgwarp.control.controllers import DLSController

    objective = ClearanceObjective(
        pairs,
        self_margin=margin,
        table_clearance=table_clearance,
        self_weight=weight,
        table_weight=weight if table_weight is None else table_weight,
    )
    return DLSController(robot, skin, clearance=objective, **kw)


def clearance_runs(
    out: str | Path = "results/clearance",
    tasks: Sequence[str] = TASKS,
    avoid: bool = False,
    margin: float = 0.025,
    table_clearance: float = 0.0,
    weight: float = 50.0,
    table_weight: float | None = None,
    planner_avoid: bool = False,
    planner_weight: float = 50.0,
    planner_margin: float = 0.022,
    face_table_clearance: float | None = None,
    max_steps: int | None = None,
    suffix: str = "",
    log: Callable[[str], None] = print,
) -> list[dict]:
    """The dls closed loop of each task, its clearance measured (see the module docstring); returns the summaries.

    Args:
        out: Output folder.
        tasks: Task names.
        avoid: Clearance objectives in the controller's DLS IK.
        margin: Self margin, MP centre to centre [m].
        table_clearance: Gap kept above the table top [m].
        weight: Weight of an active clearance target.
        table_weight: Table target weight (None: ``weight``).
        planner_avoid: The planner's avoidance (``PlannerConfig(avoidance=True)``, the default of the runner).
        planner_weight: Weight of the planner's self term.
        planner_margin: Margin of the planner's self term [m].
        face_table_clearance: ``PlannerConfig.face_table_clearance`` (None: the default planner).
        max_steps: Control steps at most (None: the task's).
        suffix: Appended to every output file's stem.
        log: Where each run's line goes.
    """
    from mgwarp import Robot, Skin
    from mgwarp.collision import (
        MIN_JOINTS,
        Table,
        plot_clearance,
        run_clearance,
        self_contact_pairs,
    )
    from mgwarp.control.controllers import DLSController
    from mgwarp.control.runner import ClosedLoop
    from mgwarp.control.tasks import TaskResult, make_task
    from mgwarp.kinematics import Kinematics

    robot = Robot.default()
    skin = Skin.sample(robot)
    kin = Kinematics(robot, skin)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summaries = []
    for name in tasks:
        spec = make_task(name, robot)
        pairs = self_contact_pairs(robot, skin, min_joints=MIN_JOINTS, q_start=spec.q0)
        if avoid:
            ctrl = avoiding_dls(robot, skin, pairs, margin, table_clearance, weight, table_weight)
        else:
            ctrl = DLSController(robot, skin)
        rec = _QRecorder()
        from mgwarp.control.pushes import PlannerConfig

        planner_config = PlannerConfig(avoidance=planner_avoid, self_margin=planner_margin, self_weight=planner_weight)
        if face_table_clearance is not None:
            planner_config.face_table_clearance = face_table_clearance
        t0 = time.perf_counter()
        loop = ClosedLoop(
            spec,
            robot,
            skin,
            ctrl,
            planner_config=planner_config,
            max_steps=max_steps,
        )
        result = TaskResult.from_run(loop.run(recorder=rec))
        wall = time.perf_counter() - t0
        q = np.stack(rec.q)
        report = run_clearance(kin.points(q), skin, pairs, Table())
        summary = dict(result.summary)
        summary.update(report.summary(pairs))
        summary["wall_s"] = wall
        summary["avoid"] = (
            {
                "margin": margin,
                "table_clearance": table_clearance,
                "weight": weight,
                "table_weight": weight if table_weight is None else table_weight,
            }
            if avoid
            else None
        )
        summary["planner_avoid"] = {"margin": planner_margin, "weight": planner_weight} if planner_avoid else None
        summary["face_table_clearance"] = face_table_clearance
        stem = f"{name}_dls{'_avoid' if avoid else ''}{'_plan' if planner_avoid else ''}{suffix}"
        (out / f"{stem}.json").write_text(json.dumps(summary, indent=1))
        np.savez_compressed(out / f"{stem}.npz", q=q, **report.arrays())
        plot_clearance(report, pairs, out / f"{stem}_clearance.png", title=f"{name} / dls{suffix}")
        keys = [
            "steps",
            "success",
            "contact_error_median_mm",
            "contact_error_p95_mm",
            "object_final_error_mm",
            "self_contact_steps",
            "self_overlap_max_mm",
            "table_depth_max_mm",
            "table_press_steps",
            "closest_pairs",
        ]
        log(f"{stem} {json.dumps({k: summary.get(k) for k in keys})} {wall:.0f} s")
        summaries.append(summary)
    return summaries


def dataset_clearance(
    n: int = 256,
    seed: int = 0,
    clearance: bool = False,
    steps: int = 400,
    margin: float = 0.025,
    weight: float = 50.0,
    ik: bool = True,
    hold: bool = False,
) -> dict:
    """The clearance of ``n`` fresh traversals of ``steps`` states (``TraversalConfig(clearance=clearance,
    clearance_margin=margin, clearance_weight=weight, clearance_ik=ik, hold_pinned=hold)``, seed ``seed``): the
    share of states in self-contact and in the table, the pairs in contact, the tracking error; a JSON-able dict."""
    from mgwarp import Robot, Skin
    from mgwarp.collision import Table, run_clearance, self_contact_pairs
    from mgwarp.control.tasks import default_q0
    from mgwarp.data.traversal import TraversalConfig, run_traversals
    from mgwarp.kinematics import Kinematics

    robot = Robot.default()
    skin = Skin.sample(robot)
    config = TraversalConfig(
        steps=steps,
        clearance=clearance,
        clearance_margin=margin,
        clearance_weight=weight,
        clearance_ik=ik,
        hold_pinned=hold,
    )
    t0 = time.perf_counter()
    batch = run_traversals(robot, skin, np.arange(n), config, seed)
    wall = time.perf_counter() - t0
    q = batch.q.numpy()  # (steps, n, n_dof)
    err = batch.tracking_error.numpy()
    pairs = self_contact_pairs(robot, skin, q_start=default_q0(robot))
    kin = Kinematics(robot, skin)
    flat = q.reshape(-1, robot.dof_count)
    self_contacts, depth, closest = [], [], []
    for i in range(0, len(flat), 4096):
        r = run_clearance(kin.points(flat[i : i + 4096]), skin, pairs, Table())
        self_contacts.append(r.self_contacts)
        depth.append(r.table_depth)
        closest.append(r.closest_pair)
    sc = np.concatenate(self_contacts).reshape(q.shape[:2])
    td = np.concatenate(depth).reshape(q.shape[:2])
    cp = np.concatenate(closest).reshape(q.shape[:2])
    colliding = sc > 0
    table = td > 0
    either = colliding | table
    names, counts = np.unique(cp[colliding], return_counts=True)
    return {
        "traversals": n,
        "steps": steps,
        "seed": seed,
        "clearance": clearance,
        "clearance_margin": margin if clearance else None,
        "clearance_weight": weight if clearance else None,
        "clearance_ik": ik if clearance else None,
        "hold_pinned": hold,
        "states": int(q.shape[0] * q.shape[1]),
        "self_contact_share": float(colliding.mean()),
        "table_share": float(table.mean()),
        "table_share_over_1mm": float((td > 1e-3).mean()),
        "either_share": float(either.mean()),
        "traversals_with_self_contact": int(colliding.any(axis=0).sum()),
        "traversals_with_table": int(table.any(axis=0).sum()),
        "table_depth_p99_mm": float(1e3 * np.percentile(td, 99)),
        "table_depth_max_mm": float(1e3 * td.max()),
        "closest_pairs_in_contact": {
            pairs.label(int(i)): int(c) for i, c in sorted(zip(names, counts, strict=True), key=lambda x: -x[1])[:8]
        },
        "tracking_error_median_mm": float(1e3 * np.median(err)),
        "tracking_error_p95_mm": float(1e3 * np.percentile(err, 95)),
        "tracking_error_p99_mm": float(1e3 * np.percentile(err, 99)),
        "traversal_wall_s": wall,
    }


def local_clearance(
    kinds: Sequence[str] = ("uniform", "around", "workspace"),
    pairs: int = 4096,
    batch_size: int = 128,
    seed: int = 0,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """The collision shares of ``mgwarp train-local``'s data, per start-state kind, without and with its
    ``clearance`` (the dataset report's definitions, ``mgwarp.train.local.pair_clearance``): the share of the
    pool's states (``workspace``) and of ``pairs`` drawn pairs' starts ``q0`` and targets ``q0 + dq`` in
    self-contact, in the table, in either; the pool size, the time to build the source and per batch of
    ``batch_size`` (the training's defaults otherwise: ``LocalTrainConfig(states=kind, seed=seed)``)."""
    import torch

    from mgwarp import Robot, Skin
    from mgwarp.collision import Clearance, Table
    from mgwarp.data.traversal import clearance_pairs
    from mgwarp.kinematics import Kinematics
    from mgwarp.train.config import LocalTrainConfig
    from mgwarp.train.local import make_source

    torch.set_num_threads(1)
    robot = Robot.default()
    skin = Skin.sample(robot)
    kin = Kinematics(robot, skin)
    measure = Clearance(skin, clearance_pairs(robot, skin), Table())

    def shares(points) -> dict:
        r = measure.evaluate(points)
        s, t = np.asarray(r.self_contacts != 0), np.asarray(r.table_depth > 0)
        return {"self_contact": float(s.mean()), "table": float(t.mean()), "either": float((s | t).mean())}

    rows = []
    for kind in kinds:
        for on in (False, True):
            cfg = LocalTrainConfig(states=kind, seed=seed, batch_size=batch_size, clearance=on)
            t0 = time.perf_counter()
            source = make_source(cfg, robot, skin)
            setup = time.perf_counter() - t0
            it = iter(source)
            next(it)  # compiled and warm
            q0, q1 = [], []
            t0 = time.perf_counter()
            for _ in range(max(1, pairs // batch_size)):
                b = next(it)
                q0.append(b.q0), q1.append(b.q0 + b.dq)
            per_batch = (time.perf_counter() - t0) / len(q0)
            row = {
                "states": kind,
                "clearance": on,
                "pool_states": None if source.states is None else len(source.states),
                "pairs": len(q0) * batch_size,
                "setup_s": setup,
                "batch_ms": 1e3 * per_batch,
                "start": shares(kin.points(torch.cat(q0))),
                "target": shares(kin.points(torch.cat(q1))),
            }
            if source.states is not None:
                row["pool"] = shares(kin.points(source.states))
            if on:
                row["pairs_rejected_share"] = source.rejected / max(1, source.drawn)
            rows.append(row)
            pool = "" if "pool" not in row else f"pool {row['pool_states']}: {row['pool']['either']:.1%} colliding, "
            st, tg = row["start"], row["target"]
            log(
                f"{kind} clearance {on}: {pool}starts {st['either']:.1%} (self {st['self_contact']:.1%}, table "
                f"{st['table']:.1%}), targets {tg['either']:.1%} (self {tg['self_contact']:.1%}, table "
                f"{tg['table']:.1%}); setup {setup:.1f} s, {row['batch_ms']:.1f} ms per batch of {batch_size}"
            )
    return rows
