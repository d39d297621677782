"""Batched evaluation of a pushing task: thousands of perturbed envs replaying one recorded plan on one device.

    python tools/eval_batched.py --device cuda:0                       # sequential, dls, 4096 envs on a GPU
    python tools/eval_batched.py --task simultaneous --envs 16 --device cpu
    python tools/eval_batched.py --controller learned --checkpoint runs/demo/train --fast
    python tools/eval_batched.py --record-only --device cpu                 # record, then replay elsewhere with
    python tools/eval_batched.py --device cuda:0 --plan runs/eval_batched/{task}_plan.npz

One planner run (``record_plan``, on the CPU) records the task, or ``--plan`` reads one recorded before (every run
writes its plan to ``OUT/<task>_plan.npz``); ``mgwarp.batched.evaluate_batched`` then replays it in ``--envs``
environments at once (robot start ``+ N(0, --q0-std)`` [rad], objects moved by ``N(0, --offset-std)`` [m] per axis;
env 0 unperturbed), captured as one graph per control step (CUDA; on the CPU for dls). Writes
``OUT/<task>_<controller>_summary.json`` (settings, throughput, error statistics) and
``OUT/<task>_<controller>_envs.png`` (per-env histograms), and prints a Markdown row per task.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from mgwarp import Robot, Skin
from mgwarp.cliutil import check_device, positive_int, run_tool
from mgwarp.fileio import write_text_atomic

TASKS = ("sequential", "simultaneous")


def evaluate(args: argparse.Namespace, task: str) -> dict:
    """One task: the recorded plan replayed over ``args.envs`` envs; returns the summary (also written to OUT)."""
    import warp as wp

    from mgwarp.batched import Plan, evaluate_batched, record_plan
    from mgwarp.control.controllers import checkpoint_skin
    from mgwarp.control.tasks import make_task
    from mgwarp.scene import FAST_SETTINGS

    robot = Robot.default()
    skin = Skin.load(args.skin, robot=robot) if args.skin else checkpoint_skin(args.checkpoint, robot)
    scene_kwargs = dict(FAST_SETTINGS) if args.fast else {}
    stem = f"{task}_{args.controller}"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.plan:
        plan_file = Path(args.plan.format(task=task))
        plan = Plan.load(plan_file, robot.dof_count)
        if args.max_steps:
            plan = Plan(
                plan.q[: args.max_steps],
                plan.contact_mp[: args.max_steps],
                plan.q0,
                plan.objects,
                plan.object_targets,
                plan.reference,
            )
        _say(f"{task}: {len(plan.q)} steps from {plan_file}")
    else:
        t0 = time.perf_counter()
        plan = record_plan(make_task(task, robot), robot, skin, scene_kwargs=scene_kwargs, max_steps=args.max_steps)
        plan_file = plan.save(out / f"{task}_plan.npz")
        _say(f"{task}: recorded {len(plan.q)} steps on the CPU in {time.perf_counter() - t0:.1f} s -> {plan_file}")
    if args.record_only:
        return {}
    envs = args.envs or (4096 if wp.get_device(args.device).is_cuda else 16)
    _say(f"{task}: replaying over {envs} envs on {args.device} ({args.controller})")
    result = evaluate_batched(
        robot,
        skin,
        plan,
        args.controller,
        n_envs=envs,
        device=args.device,
        checkpoint=args.checkpoint,
        q0_std=args.q0_std,
        object_offset_std=args.offset_std,
        seed=args.seed,
        scene_kwargs=scene_kwargs,
    )
    summary = {"task": task, "scene": "fast" if args.fast else "default", **result.summary}
    _say(f"{task}: {summary['steps']} steps x {envs} envs in {summary['seconds']:.1f} s")
    write_text_atomic(out / f"{stem}_summary.json", json.dumps(summary, indent=1, default=float) + "\n")
    plot_envs(out / f"{stem}_envs.png", summary, result.per_env)
    return summary


def _say(text: str) -> None:
    """A progress line, flushed at once (a run cut off by a time limit still shows how far it got)."""
    print(text, flush=True)


def plot_envs(path: Path, summary: dict, per_env: dict) -> None:
    """Histograms over envs: max contact-point error and final error of each pushed object [mm]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objects = summary["objects"]
    fig, axes = plt.subplots(1, 1 + len(objects), figsize=(4.2 * (1 + len(objects)), 3.4), squeeze=False)
    err = per_env["contact_error_max_mm"]
    err = err[np.isfinite(err)]
    if err.size:
        axes[0, 0].hist(err, bins=40, color="tab:blue")
    else:
        axes[0, 0].text(0.5, 0.5, "no scored contacts yet", ha="center", va="center", transform=axes[0, 0].transAxes)
    axes[0, 0].set(xlabel="max contact-point error per env [mm]", ylabel="envs")
    for k, name in enumerate(objects):
        axes[0, k + 1].hist(per_env["object_final_error_mm"][:, k], bins=40, color="tab:orange")
        axes[0, k + 1].set(xlabel=f"{name} final error [mm]")
    fig.suptitle(
        f"{summary['task']}, {summary['controller']}, {summary['n_envs']} envs on {summary['device']}: "
        f"success {100 * summary['success_rate']:.1f}%"
    )
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def table(summaries: list[dict]) -> str:
    """One Markdown row per evaluated task."""
    head = (
        "| task | controller | scene | device | envs | steps | env-steps/s | contact err median / p95 / max [mm] "
        "| success | object final error median / p95 [mm] |\n|---|---|---|---|---:|---:|---:|---|---:|---|"
    )
    rows = []
    for s in summaries:
        c = s["contact_error_mm"]
        contact = "n/a" if c["median"] is None else f"{c['median']:.2f} / {c['p95']:.2f} / {c['max']:.2f}"
        objects = ", ".join(
            f"{n} {v['median']:.1f} / {v['p95']:.1f}" for n, v in s["object_final_error_mm"].items() if v["median"]
        )
        rows.append(
            f"| {s['task']} | {s['controller']} | {s['scene']} | {s['device']} | {s['n_envs']} | {s['steps']} "
            f"| {s['env_steps_per_s']:,.0f} | {contact} | {100 * s['success_rate']:.1f}% | {objects} |"
        )
    return "\n".join([head, *rows])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Batched evaluation: many perturbed envs replay one recorded plan of a pushing task.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  python tools/eval_batched.py --device cuda:0\n"
        "  python tools/eval_batched.py --task simultaneous --envs 16 --device cpu",
    )
    p.add_argument("--task", nargs="+", choices=TASKS, default=["sequential"], help="task(s) (default sequential)")
    p.add_argument("--controller", choices=["dls", "learned"], default="dls", help="(default %(default)s)")
    p.add_argument("--checkpoint", help="training run folder or model file (learned)")
    p.add_argument("--skin", help="skin file (default: the checkpoint's, else the default skin)")
    p.add_argument("--envs", type=positive_int, help="environments (default 4096 on CUDA, 16 on the CPU)")
    p.add_argument("--device", default=None, help="Warp device, e.g. cuda:0 (default: cuda:0 if there is one)")
    p.add_argument("--q0-std", type=float, default=0.02, help="robot start perturbation [rad] (default %(default)s)")
    p.add_argument(
        "--offset-std", type=float, default=0.005, help="object start offset per axis [m] (default %(default)s)"
    )
    p.add_argument(
        "--max-steps", type=positive_int, metavar="N", help="control steps of the plan at most (default: the task)"
    )
    p.add_argument(
        "--plan",
        metavar="FILE",
        help="replay a recorded plan instead of recording one ('{task}' in FILE stands for the task name); "
        "every run writes its recorded plan to OUT/<task>_plan.npz",
    )
    p.add_argument("--record-only", action="store_true", help="record the plans (OUT/<task>_plan.npz) and stop")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbations (default %(default)s)")
    p.add_argument("--fast", action="store_true", help="mgwarp.scene.FAST_SETTINGS (2 substeps, collision once)")
    p.add_argument("--out", default="runs/eval_batched", help="output folder (default %(default)s)")
    p.add_argument("--verbose", action="store_true", help="show Warp's start-up and module-load messages")
    return p


def _run(args: argparse.Namespace) -> int:
    import warp as wp

    if args.controller == "learned" and not args.checkpoint:
        raise ValueError("--controller learned needs --checkpoint")
    if args.q0_std < 0 or args.offset_std < 0:
        raise ValueError("--q0-std and --offset-std must be >= 0")
    if args.device is None:
        args.device = "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
    args.device = check_device(args.device)
    summaries = [evaluate(args, task) for task in args.task]
    if args.record_only:
        print(f"plans in {args.out}")
        return 0
    print(table(summaries))
    print(f"summaries and plots in {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_tool(build_parser(), _run, argv)


if __name__ == "__main__":
    sys.exit(main())
