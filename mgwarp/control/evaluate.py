"""Run the pushing tasks closed-loop for several controllers in ``n_worlds`` worlds each, and report them: summary
JSON per run, a markdown table, plots (object paths of every world, final-error histograms, contact error) and,
for one world, a USD stage. ``mgwarp tasks`` is this from the command line; ``mgwarp demo`` uses it for its runs.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

from ..fileio import write_text_atomic
from ..robot import Robot
from ..sim.config import SceneConfig
from ..skin import Skin
from .pushes import PlannerConfig
from .runner import SUCCESS_TOLERANCE, ClosedLoop, Perturbation, RunResult
from .tasks import TaskResult, make_task, plot_result, summary_table


def run_tasks(
    tasks: list[str],
    controllers: list[str],
    robot: Robot,
    skin: Skin,
    out: Path | None = None,
    n_worlds: int = 1,
    device: Any = "cpu",
    perturbation: Perturbation | None = None,
    scene_config: SceneConfig | None = None,
    planner_config: PlannerConfig | None = None,
    checkpoint=None,
    max_steps: int | None = None,
    usd: bool = True,
    progress: bool | None = None,
    log=print,
    capture: bool | None = None,
    avoidance: bool = True,
    region: str | None = None,
    compile_planner: bool = False,
) -> list[RunResult]:
    """Every task with every controller, ``n_worlds`` worlds each; with ``out``, files per run (see the module
    docstring; USD of world 0 when ``usd`` and ``n_worlds == 1``; ``capture`` as ``ClosedLoop``'s, recording runs
    eagerly; ``avoidance`` and ``compile_planner`` as ``ClosedLoop``'s; ``region``: the pushing region of task
    ``push``). Returns the results in (task, controller) order."""
    results = []
    for task in tasks:
        for name in controllers:
            spec = make_task(task, robot, region=region if task == "push" else None)
            record = usd and out is not None and n_worlds == 1
            loop = ClosedLoop(
                spec,
                robot,
                skin,
                name,
                n_worlds,
                device,
                scene_config,
                planner_config,
                perturbation,
                max_steps,
                capture=False if record else capture,
                checkpoint=checkpoint,
                avoidance=avoidance,
                compile_planner=compile_planner,
            )
            recorder = None
            if record:
                from ..usd import MP_FORCE_LABEL, UsdRecorder

                recorder = UsdRecorder(
                    out / f"{task}_{name}.usd", robot, skin, fps=1.0 / loop.scene.control_dt, value_label=MP_FORCE_LABEL
                )
            result = loop.run(progress=progress, recorder=recorder)
            if recorder is not None:
                recorder.close()
            results.append(result)
            s = result.summary
            log(
                f"{task} / {name}: {n_worlds} world(s), success {100 * s['success_rate']:.0f}% "
                f"(reached {100 * s['reached_rate']:.0f}%), "
                f"{s['steps_run']} steps in {s['seconds']:.1f} s"
            )
            if out is not None:
                write_run(result, spec, out)
    if out is not None:
        write_text_atomic(out / "summary.md", results_table(results))
    return results


def write_run(result: RunResult, spec, out: Path) -> list[Path]:
    """``{task}_{controller}_summary.json`` (with every world's summary), ``..._worlds.csv`` and the plots."""
    out.mkdir(parents=True, exist_ok=True)
    stem = f"{spec.name}_{result.summary['controller']}"
    paths = [out / f"{stem}_summary.json", out / f"{stem}_worlds.csv"]
    body = result.worlds[0] if result.summary["n_worlds"] == 1 else {**result.summary, "worlds": result.worlds}
    write_text_atomic(paths[0], json.dumps(body, indent=1))
    names = list(result.worlds[0]["object_final_error_mm"])
    rows = io.StringIO()
    w = csv.writer(rows)
    w.writerow(
        [
            "world",
            "success",
            "reached",
            "collision_free",
            "finished",
            "steps",
            *(f"{n}_final_error_mm" for n in names),
            "contact_error_max_mm",
            "table_depth_max_mm",
            "stray_contact_steps",
            "self_contact_steps",
        ]
    )
    for e, s in enumerate(result.worlds):
        w.writerow(
            [
                e,
                s["success"],
                s["reached"],
                s["collision_free"],
                s["finished"],
                s["steps"],
                *(s["object_final_error_mm"][n] for n in names),
                s["contact_error_max_mm"],
                s["table_depth_max_mm"],
                s["stray_contact_steps"],
                s["self_contact_steps"],
            ]
        )
    write_text_atomic(paths[1], rows.getvalue())
    if result.summary["n_worlds"] == 1:
        paths += plot_result(TaskResult.from_run(result), spec, out / "plots")
    else:
        paths.append(plot_worlds(result, spec, out / "plots"))
    return paths


def plot_worlds(result: RunResult, spec, out: Path) -> Path:
    """Object paths of every world (start o, target x) and the histogram of each object's final error, with the
    success tolerance marked; one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    out.mkdir(parents=True, exist_ok=True)
    names = [o.name for o in spec.objects]
    targets = {p.obj: p.target for stage in spec.stages for p in stage}
    fig, (ax, hx) = plt.subplots(1, 2, figsize=(10, 4.6))
    xy, steps = result.log["object_xy"], result.log["steps"]
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, n in enumerate(names):
        c = colors[i % len(colors)]
        for e in range(xy.shape[1]):
            path = xy[: max(int(steps[e]) - 1, 1), e, i]
            ax.plot(path[:, 1], path[:, 0], color=c, lw=0.6, alpha=0.35, label=n if e == 0 else None)
            ax.plot(path[0, 1], path[0, 0], "o", color=c, ms=2, alpha=0.5)
        if n in targets:
            ax.plot(targets[n][1], targets[n][0], "x", ms=10, color="k")
    ax.set_xlabel("y [m] (robot's left +)")
    ax.set_ylabel("x [m] (forward)")
    ax.invert_xaxis()
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best")
    ax.set_title(f"object paths, {len(steps)} worlds (o start, x target)")
    for i, n in enumerate(names):
        errs = [w["object_final_error_mm"][n] for w in result.worlds if w["object_final_error_mm"][n] is not None]
        if errs:
            hx.hist(errs, bins=30, alpha=0.6, color=colors[i % len(colors)], label=n)
    hx.axvline(1e3 * SUCCESS_TOLERANCE, color="k", ls="--", lw=1, label=f"success < {1e3 * SUCCESS_TOLERANCE:.0f} mm")
    hx.set_xlabel("final object error [mm]")
    hx.set_ylabel("worlds")
    hx.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    hx.legend()
    s = result.summary
    hx.set_title(f"{spec.name} / {s['controller']}: success {100 * s['success_rate']:.1f}%")
    fig.tight_layout()
    path = out / f"{spec.name}_{s['controller']}_worlds.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def results_table(results: list[RunResult]) -> str:
    """Markdown: one row per run; for one-world runs ``tasks.summary_table``'s columns, for many worlds the rates and
    the spread of the errors across worlds."""
    single = [r for r in results if r.summary["n_worlds"] == 1]
    many = [r for r in results if r.summary["n_worlds"] > 1]
    text = ""
    if single:
        text += summary_table(
            [
                TaskResult(r.summary["task"], r.summary["controller"], r.worlds[0]["steps"], r.worlds[0], {})
                for r in single
            ]
        )
    if many:
        text += ("\n" if text else "") + (
            "| task | controller | worlds | success | reached | finished | final object error median / p95 / max [mm] "
            "| contact error p95 / max [mm] | table press max, worst world [mm] | stray-contact worlds "
            "| self-contact worlds | collision-free | world-steps/s |\n"
            "|---|---|---:|---:|---:|---:|---|---|---:|---:|---:|---:|---:|\n"
        )

        def f(x):
            return "n/a" if x is None else f"{x:.1f}"

        for r in many:
            s = r.summary
            finals = "; ".join(
                f"{n} {f(v['median'])} / {f(v['p95'])} / {f(v['max'])}" for n, v in s["object_final_error_mm"].items()
            )
            c = s["contact_error_mm"]
            text += (
                f"| {s['task']} | {s['controller']} | {s['n_worlds']} | {100 * s['success_rate']:.1f}% "
                f"| {100 * s['reached_rate']:.1f}% "
                f"| {100 * s['finished_rate']:.1f}% | {finals} | {f(c['p95'])} / {f(c['max'])} "
                f"| {f(s['table_depth_max_mm']['max'])} | {s['stray_contact_worlds']} "
                f"| {s['self_contact_worlds']} | {100 * s['collision_free_rate']:.1f}% "
                f"| {s['world_steps_per_s']:,.0f} |\n"
            )
    return text
