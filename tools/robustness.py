"""Closed-loop robustness of the pushing tasks: the full loop (planner re-planning from the env's own object poses
every step, controller, Newton scene) over skin samplings and perturbed object starts, one run at a time.

    python tools/robustness.py                                   # both tasks, dls, 5 skins x 3 starts, CPU
    python tools/robustness.py --task simultaneous --controller hybrid --checkpoint runs/demo/train

Runs: for skin seed s (``Skin.sample(robot, seed=s)``; with ``--checkpoint`` the checkpoint's own skin, one seed)
and trial t, trial 0 starts the objects where the task puts them and trial t > 0 moves each object by a uniform
offset in [-offset, offset] along x and y and turns it by a uniform yaw in [-yaw, yaw] (seeded by (s, t), so a
rerun draws the same starts). Each finished run is one row of ``OUT/runs.csv`` (rewritten atomically after every
run); rerunning the same command skips the rows it has, so an interrupted study resumes. ``OUT/table.md`` sums
the rows up per task and controller: successes (every push finished, every object within 20 mm of its target),
final object errors, contact-point error and how deep MP spheres dipped below the table top.

This is the per-env CPU loop of ``mgwarp.control.tasks.run_task``; ``mgwarp.batched.evaluate_batched`` is the
GPU-scale alternative (thousands of envs replaying one recorded plan, without re-planning).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mgwarp import Robot, Skin
from mgwarp.cliutil import check_device, positive_int, quiet_warp, run_command
from mgwarp.control.controllers import CONTROLLERS, Controller, checkpoint_skin, make_controller
from mgwarp.control.planner import PlannerConfig
from mgwarp.control.tasks import TASKS, make_task, run_task
from mgwarp.fileio import write_text_atomic

FIELDS = [
    "task",
    "controller",
    "skin_seed",
    "trial",
    "offsets_mm",
    "yaws_deg",
    "success",
    "steps",
    "object_errors_mm",
    "contact_error_max_mm",
    "table_depth_max_mm",
    "stray_contact_steps",
]


def perturbed_spec(task: str, robot: Robot, skin_seed: int, trial: int, offset: float, yaw: float):
    """The task with its objects moved by ``offset`` [m] and turned by ``yaw`` [rad] at most (none for trial 0).

    Returns the spec, the offsets ``(n_objects, 2)`` [m] and the yaws ``(n_objects,)`` [rad] applied.
    """
    spec = make_task(task, robot)
    n = len(spec.objects)
    if trial == 0:
        return spec, np.zeros((n, 2)), np.zeros(n)
    rng = np.random.default_rng([skin_seed, trial])
    offsets = rng.uniform(-offset, offset, size=(n, 2))
    yaws = rng.uniform(-yaw, yaw, size=n)
    spec.objects = [
        dataclasses.replace(o, position=(o.position[0] + dx, o.position[1] + dy, *o.position[2:]), yaw=o.yaw + dyaw)
        for o, (dx, dy), dyaw in zip(spec.objects, offsets, yaws, strict=True)
    ]
    return spec, offsets, yaws


def planner_overrides(items: list[str]) -> PlannerConfig:
    """``PlannerConfig`` with ``FIELD=VALUE`` overrides (a number, ``none``, or a comma list for a tuple field)."""
    fields = {f.name for f in dataclasses.fields(PlannerConfig)}
    values = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or name not in fields:
            raise ValueError(f"--planner {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(fields))}")
        default = getattr(PlannerConfig(), name)
        try:
            if isinstance(default, tuple):
                values[name] = tuple(t for t in text.split(",") if t)
            else:
                values[name] = None if text.lower() == "none" else type(default or 0.0)(text)
        except ValueError:
            raise ValueError(f"--planner {item!r}: {text!r} is not a number") from None
    return PlannerConfig(**values)


def _mm(value: float | None) -> str:
    return "nan" if value is None else f"{value:.2f}"


def read_rows(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if rows and set(rows[0]) != set(FIELDS):
        raise SystemExit(f"{path}: not a robustness runs file (columns {sorted(rows[0])}); use another --out")
    return rows


def rows_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def summarize(rows: list[dict]) -> str:
    """Markdown table: one row per (task, controller)."""
    out = (
        "| task | controller | runs | success | final object error [mm] median / max | contact err max [mm] "
        "| table dip max [mm] | stray-contact runs |\n|---|---|---:|---:|---|---:|---:|---:|\n"
    )
    for task, controller in sorted({(r["task"], r["controller"]) for r in rows}):
        group = [r for r in rows if (r["task"], r["controller"]) == (task, controller)]
        errors = np.array([float(e) for r in group for e in r["object_errors_mm"].split(";")])
        contact = [float(r["contact_error_max_mm"]) for r in group if r["contact_error_max_mm"] != ""]
        contact_max = f"{max(contact):.2f}" if contact else "n/a"  # no scored contact in any run (as run_task's table)
        out += (
            f"| {task} | {controller} | {len(group)} | {sum(r['success'] == 'True' for r in group)} "
            f"| {np.nanmedian(errors):.1f} / {np.nanmax(errors):.1f} | {contact_max} "
            f"| {max(float(r['table_depth_max_mm']) for r in group):.1f} "
            f"| {sum(int(r['stray_contact_steps']) > 0 for r in group)} |\n"
        )
    return out


def main(argv: list[str] | None = None) -> int:
    fmt = argparse.RawTextHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=fmt)
    parser.add_argument("--task", choices=[*TASKS, "all"], default="all", help="(default %(default)s)")
    parser.add_argument("--controller", choices=CONTROLLERS, default="dls", help="(default %(default)s)")
    parser.add_argument("--checkpoint", help="training run folder or model file (learned, hybrid): its skin is used")
    parser.add_argument("--skin-seeds", type=int, default=5, help="skin samplings, seeds 0..N-1 (default 5)")
    parser.add_argument("--trials", type=int, default=3, help="object starts per skin, trial 0 unperturbed (default 3)")
    parser.add_argument(
        "--offset", type=float, default=0.005, help="largest object offset per axis [m] (default 0.005)"
    )
    parser.add_argument("--yaw", type=float, default=3.0, help="largest object yaw change [deg] (default 3)")
    parser.add_argument(
        "--max-steps",
        type=positive_int,
        metavar="N",
        help="control steps per run at most, >= 1 (default: the task's length, until every push is done)",
    )
    parser.add_argument(
        "--planner",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a PlannerConfig field, e.g. table_clearance=none, table_clearance_modes=line (repeatable)",
    )
    parser.add_argument("--device", default="cpu", help="torch device of a learned model (default cpu)")
    parser.add_argument("--out", type=Path, default=Path("runs/robustness"), help="(default %(default)s)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    quiet_warp()
    for name in ("skin_seeds", "trials"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if not (np.isfinite(args.offset) and args.offset >= 0 and np.isfinite(args.yaw) and args.yaw >= 0):
        parser.error("--offset and --yaw must be finite and >= 0")
    if args.controller != "dls" and args.checkpoint is None:
        parser.error(f"--controller {args.controller} needs --checkpoint")
    if args.checkpoint is not None and args.skin_seeds != 1:
        print("a checkpoint fixes the skin: --skin-seeds 1", file=sys.stderr)
        args.skin_seeds = 1

    try:
        planner_config = planner_overrides(args.planner)
    except ValueError as e:
        parser.error(str(e))
    return run_command(parser.prog, _run, args, planner_config, interrupted="rerun the same command to resume")


def _run(args: argparse.Namespace, planner_config: PlannerConfig) -> int:
    device = check_device(args.device)
    robot = Robot.default()
    tasks = list(TASKS) if args.task == "all" else [args.task]
    args.out.mkdir(parents=True, exist_ok=True)
    runs_path = args.out / "runs.csv"
    rows = read_rows(runs_path)
    done = {(r["task"], r["controller"], int(r["skin_seed"]), int(r["trial"])) for r in rows}
    todo = [
        (t, s, k)
        for s in range(args.skin_seeds)
        for t in tasks
        for k in range(args.trials)
        if (t, args.controller, s, k) not in done
    ]
    if len(todo) < args.skin_seeds * len(tasks) * args.trials:
        print(f"{runs_path}: resuming, {len(todo)} of {args.skin_seeds * len(tasks) * args.trials} runs to go")
    controllers: dict[int, tuple[Skin, Controller]] = {}  # skin seed -> (skin, controller), built once per skin
    bar = tqdm(todo, unit="run", disable=args.no_progress)
    for task, seed, trial in bar:
        bar.set_description(f"{task} skin {seed} trial {trial}")
        if seed not in controllers:
            skin = checkpoint_skin(args.checkpoint, robot) if args.checkpoint else Skin.sample(robot, seed=seed)
            controller = make_controller(args.controller, robot, skin, checkpoint=args.checkpoint, device=device)
            controllers[seed] = skin, controller
        skin, controller = controllers[seed]
        spec, offsets, yaws = perturbed_spec(task, robot, seed, trial, args.offset, np.radians(args.yaw))
        s = run_task(spec, robot, skin, controller, planner_config=planner_config, max_steps=args.max_steps).summary
        row = {
            "task": task,
            "controller": args.controller,
            "skin_seed": seed,
            "trial": trial,
            "offsets_mm": ";".join(f"{1e3 * v:.2f}" for v in offsets.reshape(-1)),
            "yaws_deg": ";".join(f"{np.degrees(v):.2f}" for v in yaws),
            "success": s["success"],
            "steps": s["steps"],
            "object_errors_mm": ";".join(_mm(e) for e in s["object_final_error_mm"].values()),
            "contact_error_max_mm": "" if s["contact_error_max_mm"] is None else f"{s['contact_error_max_mm']:.4f}",
            "table_depth_max_mm": f"{s['table_depth_max_mm']:.2f}",
            "stray_contact_steps": s["stray_contact_steps"],
        }
        rows.append({k: str(v) for k, v in row.items()})  # as read back from runs.csv
        write_text_atomic(runs_path, rows_csv(rows))
    table = summarize(rows)
    write_text_atomic(args.out / "table.md", table)
    print(table, end="")
    print(f"rows: {runs_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
