"""Benchmark the closed-loop control step: one world (target: >= 1000 steps/s on an H100) and many worlds.

A control step is ``mgwarp.control.runner.ClosedLoop.step`` on the sequential task: the planner re-plans every
world from its own object poses (one batched IK solve), the controller (``dls``: 3 DLS iterations on every moving
MP; ``learned``: one MorphoGuard forward for all worlds; ``hybrid``: both), FK of the MPs, MP contact
(``all_pairs`` kernel), Newton collision + ``SolverSteel`` for every substep (5 by default), and the step's
metrics - everything on the device, no host synchronisation. Each world starts perturbed (q0 + N(0, 0.01 rad),
objects + N(0, 5 mm) and N(0, 3 deg)); world 0 is nominal.

Modes, side by side:

- ``eager``: the step's torch ops and Warp / Newton launches issued from Python every step.
- ``captured``: one torch CUDA graph replay per step (holding the Warp launches, on one stream), CUDA only (torch
  CPU ops cannot be replayed).

Timing: ``--warmup`` steps first (kernel loads; capture happens before them), then ``wp.synchronize_device``
(which waits for every stream of the device, torch's included), ``time.perf_counter``, ``--steps`` steps,
synchronize, ``time.perf_counter``. The NaN guard (``check``) runs once after the timed region.
``controller alone``: the robot's share of a step (the planner's Mg and the controller's command, no simulation),
timed the same way (eager). ``launches/step`` counts ``wp.launch`` calls in one eager step.

Planner, side by side: ``--planner eager compiled`` times every row twice, with the planner's torch ops eager and
through ``torch.compile`` (``ClosedLoop(compile_planner=True)``; compiled, and checked not to recompile, before the
capture); the table's planner column tells them apart, ``compile_s`` in the JSON is the loop's build time.

Scene settings, side by side in one run: ``--substeps 5 2`` (a row per substep count), ``--collide step``
(Newton's collision once per control step instead of every substep), ``--solver-option KEY=VALUE`` (a keyword
argument of the Newton solver, repeatable); the table's scene column names them.

    python tools/bench_control.py --device cuda:0 --envs 1 64 4096 --controller dls learned --json out.json
    python tools/bench_control.py --device cuda:0 --envs 1 --modes captured --substeps 5 2 --collide step
    python tools/bench_control.py --device cuda:0 --envs 1 4096 --modes captured --planner eager compiled
"""

from __future__ import annotations

import contextlib
import itertools
import tempfile
import time
from pathlib import Path

import numpy as np
import warp as wp

from mgwarp import Robot, Skin
from mgwarp.control.controllers import make_controller
from mgwarp.control.runner import ClosedLoop, Perturbation
from mgwarp.control.tasks import make_task
from mgwarp.sim import SceneConfig

TARGET_STEPS_PER_S = 1000.0  # one env, captured, on an H100
COLLIDE_MODES = ("substep", "step")
PLANNERS = ("eager", "compiled")  # the planner's torch ops eager, or through torch.compile
PERTURBATION = Perturbation(q0_std=0.01, object_xy_std=0.005, object_yaw_std=float(np.radians(3.0)))
TASK = "sequential"


def untrained_checkpoint(skin: Skin, robot: Robot, preset: str, folder: Path) -> Path:
    """A randomly initialised model of ``preset`` saved as a checkpoint (timing does not need trained weights)."""
    from mgwarp.model import build_model, get_preset, save_model

    path = folder / "model.safetensors"
    save_model(build_model(get_preset(preset, n_points=skin.n_points, n_dof=robot.dof_count)), path)
    return path


@contextlib.contextmanager
def _launch_log():
    """Record every ``wp.launch`` call as ``(kernel name, wall seconds)`` (Newton and mgwarp call it through the
    ``warp`` module). CPU launches run to completion before returning, so on CPU the seconds are kernel time."""
    log: list[tuple[str, float]] = []
    launch = wp.launch

    def logged(kernel, *args, **kwargs):
        t0 = time.perf_counter()
        result = launch(kernel, *args, **kwargs)
        log.append((getattr(kernel, "key", str(kernel)), time.perf_counter() - t0))
        return result

    wp.launch = logged
    try:
        yield log
    finally:
        wp.launch = launch


def kernel_breakdown(loop: ClosedLoop, device: str, steps: int) -> list[dict]:
    """Where an eager control step's time goes, per kernel: ``calls_per_step``, ``ms_per_step`` and ``share``.

    On CUDA, Warp's activity timing (CUDA events around every kernel, memcpy and memset: device time, torch kernels
    not included). On CPU, wall time of each ``wp.launch`` (:func:`_launch_log`). Sorted by time, largest first.
    """
    if wp.get_device(device).is_cuda:
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_MEMCPY | wp.TIMING_MEMSET)
        for _ in range(steps):
            loop.step()
        calls = [(r.name, r.elapsed) for r in wp.timing_end()]  # [ms]
    else:
        with _launch_log() as log:
            for _ in range(steps):
                loop.step()
        calls = [(name, 1e3 * seconds) for name, seconds in log]
    totals: dict[str, list[float]] = {}
    for name, ms in calls:
        t = totals.setdefault(name, [0, 0.0])
        t[0], t[1] = t[0] + 1, t[1] + ms
    whole = sum(ms for _, ms in calls) or 1.0
    rows = [
        {"name": name, "calls_per_step": n / steps, "ms_per_step": ms / steps, "share": ms / whole}
        for name, (n, ms) in totals.items()
    ]
    return sorted(rows, key=lambda r: -r["ms_per_step"])


def format_kernels(row: dict, top: int = 12) -> str:
    """Markdown table of the largest entries of ``row["kernels"]`` (see :func:`kernel_breakdown`)."""
    kernels = row["kernels"]
    total = sum(k["ms_per_step"] for k in kernels)
    text = (
        f"\nKernels of one eager step, {row['controller']}, {row['envs']} env(s) on {row['device_name']}: "
        f"{total:.3f} ms in {sum(k['calls_per_step'] for k in kernels):.0f} timed calls\n\n"
        "| kernel | calls/step | ms/step | share |\n|---|---:|---:|---:|\n"
    )
    for k in kernels[:top]:
        text += f"| {k['name']} | {k['calls_per_step']:.1f} | {k['ms_per_step']:.4f} | {100 * k['share']:.1f}% |\n"
    return text


def _time_calls(fn, device: str, warmup: int, calls: int) -> float:
    """Seconds of ``calls`` calls of ``fn()`` after ``warmup`` untimed ones, device synchronised at both ends."""
    for _ in range(warmup):
        fn()
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    wp.synchronize_device(device)
    return time.perf_counter() - t0


def run(
    device: str = "cpu",
    envs=(1, 64, 4096),
    steps: int = 200,
    controllers=("dls",),
    modes=("eager", "captured"),
    warmup: int = 10,
    checkpoint: str | Path | None = None,
    preset: str = "medium_25m",
    spacing: float | None = None,
    substeps: int | list[int] = 5,
    seed: int = 0,
    kernel_steps: int = 0,
    solver: str = "steel",
    solver_iterations: int | None = None,
    collide: str = "substep",
    solver_options: dict | None = None,
    planners=("eager",),
) -> list[dict]:
    """One row per (scene setting, controller, envs, mode) that applies on ``device``: steps/s, env-steps/s,
    ms/step.

    ``substeps``: one value or several (timed one after the other, side by side in the table). ``collide``:
    Newton's collision pass every ``"substep"`` (the scenes' default) or once per control ``"step"``
    (``collide_every = substeps``). ``solver`` / ``solver_iterations`` / ``solver_options``: the scene's Newton
    solver (``SceneConfig``; default Steel, 12 iterations, its own defaults).

    ``kernel_steps > 0`` adds ``kernels`` to the eager rows: :func:`kernel_breakdown` over that many more steps.
    ``planners``: ``"eager"`` and/or ``"compiled"`` (``ClosedLoop(compile_planner=True)``), a row each.
    """
    for planner in planners:
        if planner not in PLANNERS:
            raise ValueError(f"planners must be among {PLANNERS}, got {planner!r}")
    device = str(wp.get_device(device))
    is_cuda = wp.get_device(device).is_cuda
    robot = Robot.default()
    skin = Skin.sample(robot) if spacing is None else Skin.sample(robot, spacing=spacing)
    spec = make_task(TASK, robot)
    if collide not in COLLIDE_MODES:
        raise ValueError(f"collide must be one of {COLLIDE_MODES}, got {collide!r}")
    substeps_list = [int(substeps)] if np.isscalar(substeps) else [int(v) for v in substeps]
    perturbation = Perturbation(**{**PERTURBATION.__dict__, "seed": seed})
    length = warmup + 3 * steps + 2 + kernel_steps
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in controllers:
            ckpt = checkpoint
            if name != "dls" and ckpt is None:
                ckpt = untrained_checkpoint(skin, robot, preset, Path(tmp))
            for n_sub, n_envs in itertools.product(substeps_list, envs):
                config = SceneConfig(
                    substeps=n_sub,
                    collide_every=n_sub if collide == "step" else 1,
                    solver=solver,
                    solver_iterations=solver_iterations,
                    solver_options=dict(solver_options or {}),
                )
                for mode, planner in itertools.product(modes, planners):
                    captured = mode == "captured"
                    if captured and not is_cuda:
                        continue  # torch CPU ops cannot be replayed
                    controller = make_controller(name, robot, skin, n_envs, device, checkpoint=ckpt)
                    t_build = time.perf_counter()
                    loop = ClosedLoop(
                        spec,
                        robot,
                        skin,
                        controller,
                        n_envs,
                        device,
                        config,
                        perturbation=perturbation,
                        max_steps=length,
                        capture=captured,
                        compile_planner=planner == "compiled",
                    )
                    build_s = time.perf_counter() - t_build
                    loop.reset()
                    launches = None
                    if not captured:
                        with _launch_log() as log:
                            loop.step()
                        launches = len(log)
                    seconds = _time_calls(loop.step, device, warmup, steps)
                    p = loop.planner

                    def command(loop=loop, p=p, controller=controller):
                        with loop._streams(), loop._plan_stance():
                            loop._plan(loop._poses)
                            controller.command(loop._q, loop._m, p.mg)

                    command_seconds = _time_calls(command, device, 0, steps)
                    kernels = kernel_breakdown(loop, device, kernel_steps) if kernel_steps and not captured else None
                    loop.check()
                    rows.append(
                        {
                            "device": device,
                            "device_name": wp.get_device(device).name,
                            "controller": name,
                            "envs": n_envs,
                            "mode": mode,
                            "planner": planner,
                            "build_s": build_s,
                            "steps": steps,
                            "task": TASK,
                            "substeps": n_sub,
                            "collide": collide,
                            "solver": solver,
                            "solver_iterations": solver_iterations,
                            "solver_options": dict(solver_options or {}),
                            "n_points": skin.n_points,
                            "seconds": seconds,
                            "ms_per_step": 1e3 * seconds / steps,
                            "steps_per_s": steps / seconds,
                            "env_steps_per_s": n_envs * steps / seconds,
                            "launches_per_step": launches,
                            "controller_ms": 1e3 * command_seconds / steps,
                            "controller_steps_per_s": steps / command_seconds,
                            **({"kernels": kernels} if kernels else {}),
                        }
                    )
    return rows


def format_table(rows: list[dict]) -> str:
    """Markdown table: eager and captured side by side for each (device, controller, envs)."""

    def key_of(r: dict) -> tuple:
        return r["device"], scene_label(r), r["controller"], r.get("planner", "eager"), r["envs"]

    keys = []
    for r in rows:
        if key_of(r) not in keys:
            keys.append(key_of(r))
    head = (
        "| device | scene | controller | planner | envs | eager steps/s | captured steps/s | speed-up "
        "| env-steps/s (best) | ms/step (best) | launches/step | controller alone steps/s (best) |\n"
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    body = ""
    for key in keys:
        device, solver, controller, planner, envs = key
        by_mode = {r["mode"]: r for r in rows if key_of(r) == key}
        eager, captured = by_mode.get("eager"), by_mode.get("captured")
        best = max(by_mode.values(), key=lambda r: r["steps_per_s"])
        speedup = f"{captured['steps_per_s'] / eager['steps_per_s']:.1f}x" if eager and captured else "n/a"
        launches = next((r["launches_per_step"] for r in by_mode.values() if r["launches_per_step"]), None)
        body += (
            f"| {device} | {solver} | {controller} | {planner} | {envs} "
            f"| {_f(eager, 'steps_per_s')} | {_f(captured, 'steps_per_s')} "
            f"| {speedup} | {best['env_steps_per_s']:,.0f} | {best['ms_per_step']:.2f} "
            f"| {'n/a' if launches is None else launches} "
            f"| {max(r['controller_steps_per_s'] for r in by_mode.values()):,.0f} |\n"
        )
    one_env = [r for r in rows if r["envs"] == 1 and r["mode"] == "captured" and r["device"].startswith("cuda")]
    notes = "".join(
        f"\nOne env, {r['controller']}, {scene_label(r)}, {r.get('planner', 'eager')} planner, captured on "
        f"{r['device_name']}: "
        f"{r['steps_per_s']:,.0f} steps/s "
        f"({'meets' if r['steps_per_s'] >= TARGET_STEPS_PER_S else 'misses'} the {TARGET_STEPS_PER_S:,.0f} steps/s "
        f"target); the controller alone (planner + controller, no simulation) {r['controller_steps_per_s']:,.0f} "
        "steps/s."
        for r in one_env
    )
    return head + body + notes


def scene_label(row: dict) -> str:
    """The scene settings of a row in a few words: solver, substeps, collision cadence, solver options."""
    label = f"{row.get('solver', 'steel')}, {row.get('substeps', 5)} substeps"
    if row.get("collide", "substep") == "step":
        label += ", collide once"
    if row.get("solver_options"):
        label += ", " + ", ".join(f"{k}={v}" for k, v in sorted(row["solver_options"].items()))
    return label


def _f(row: dict | None, key: str) -> str:
    return "n/a" if row is None else f"{row[key]:,.0f}"
