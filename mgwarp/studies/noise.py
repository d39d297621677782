"""The learned controller against observation noise: success and contact error vs sigma, per model and law.

    mgwarp study noise-curve --device cuda:0 --worlds 256 --model on=mgwarp/assets/learned_small.safetensors \
        --model off=runs/I_noiseoff_5k/model.safetensors --iterations 4 1 --out runs/noise
    mgwarp study noise-curve --replot --out runs/noise      # CSV and plot from a (cut) run's noise_curve.json

Every world of a run starts nominal (no start perturbation); the morphology the controller observes carries
Gaussian noise of std sigma per MP coordinate, drawn anew every step and in every world
(``Perturbation.observation_noise``), so a run of E worlds is E noise draws. ``dls`` works from q (its FK), not from
the observed morphology: it is run once per task, noise-free, as the reference. Writes ``noise_curve.json`` (after
every run), ``noise_curve.csv`` and ``noise_curve.png`` (success rate and median contact error against sigma).
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path


def noise_curve(
    models: dict[str, str],
    out: str | Path,
    sigmas_mm: Sequence[float] = (0.0, 1.0, 2.0, 5.0, 10.0),
    iterations: Sequence[int] = (4,),
    tasks: Sequence[str] = ("sequential", "simultaneous"),
    worlds: int = 64,
    device: str = "cpu",
    seed: int = 0,
    max_steps: int | None = None,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """One closed loop of ``worlds`` worlds per (task, model, evaluations per step, sigma), plus dls per task;
    returns the rows (also written under ``out``)."""
    import torch

    from ..control.controllers import LearnedController, checkpoint_skin, make_controller
    from ..control.learned import PolicyConfig
    from ..control.runner import ClosedLoop, Perturbation
    from ..control.tasks import make_task
    from ..robot import Robot

    if not models:
        raise ValueError("noise_curve needs at least one model (NAME=PATH)")
    torch.set_num_threads(1)
    robot = Robot.default()
    skin = checkpoint_skin(next(iter(models.values())), robot)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []

    def record(task: str, name: str, iters: int | None, sigma: float, loop: ClosedLoop) -> None:
        t0 = time.time()
        s = loop.run(progress=False).summary
        row = {
            "task": task,
            "controller": name,
            "iterations": iters,
            "sigma_mm": sigma,
            "worlds": s["n_worlds"],
            "success_rate": s["success_rate"],
            "finished_rate": s["finished_rate"],
            "contact_error_median_mm": s["contact_error_mm"]["median"],
            "contact_error_p95_mm": s["contact_error_mm"]["p95"],
            "contact_error_max_mm": s["contact_error_mm"]["max"],
            "table_depth_max_mm": s["table_depth_max_mm"]["max"],
            "wall_s": round(time.time() - t0, 1),
        }
        rows.append(row)
        log(" ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
        (out / "noise_curve.json").write_text(json.dumps(rows, indent=1))

    for task in tasks:
        spec = make_task(task, robot)
        ref = make_controller("dls", robot, skin, worlds, device)
        record(task, "dls", None, 0.0, ClosedLoop(spec, robot, skin, ref, worlds, device, max_steps=max_steps))
        for name, path in models.items():
            for iters in iterations:
                policy = PolicyConfig(iterations=int(iters))
                controller = LearnedController(robot, skin, path, worlds, device, policy=policy)
                for sigma in sigmas_mm:
                    pert = Perturbation(observation_noise=1e-3 * sigma, seed=seed)
                    loop = ClosedLoop(
                        spec, robot, skin, controller, worlds, device, perturbation=pert, max_steps=max_steps
                    )
                    record(task, f"learned_{name}", int(iters), float(sigma), loop)
    write_noise_curve(rows, out)
    return rows


def write_noise_curve(rows: list[dict], out: str | Path) -> None:
    """``noise_curve.csv`` and ``noise_curve.png`` of ``rows`` in ``out``."""
    out = Path(out)
    if not rows:
        raise ValueError(f"no rows to write in {out}")
    with (out / "noise_curve.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    _plot(rows, out / "noise_curve.png")


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    models = list(dict.fromkeys(r["controller"] for r in rows if r["iterations"]))
    colors = {m: f"C{i}" for i, m in enumerate(models)}
    fig, axes = plt.subplots(2, len(tasks), figsize=(5.5 * len(tasks), 7.5), squeeze=False)
    for j, task in enumerate(tasks):
        curves = list(dict.fromkeys((r["controller"], r["iterations"]) for r in rows if r["task"] == task))
        for name, iters in curves:
            if iters is None:
                continue
            pts = sorted(
                (r["sigma_mm"], r) for r in rows if (r["task"], r["controller"], r["iterations"]) == (task, name, iters)
            )
            x = [p[0] for p in pts]
            label = f"{name.removeprefix('learned_')}: {iters} eval/step"
            kw = {
                "color": colors[name],
                "ls": "-" if iters > 1 else "--",
                "marker": "o" if models.index(name) % 2 == 0 else "s",
                "ms": 8 if models.index(name) % 2 == 0 else 5,
                "fillstyle": "full" if models.index(name) % 2 == 0 else "none",
            }
            axes[0, j].plot(x, [100 * p[1]["success_rate"] for p in pts], label=label, **kw)
            axes[1, j].plot(x, [p[1]["contact_error_median_mm"] for p in pts], label=label, **kw)
        for r in rows:
            if r["task"] == task and r["controller"] == "dls":
                axes[0, j].axhline(100 * r["success_rate"], color="k", lw=0.8, ls=":", label="dls (noise-free, from q)")
        axes[0, j].set(title=f"{task}: success", xlabel="observation noise sigma [mm]", ylabel="worlds succeeding [%]")
        axes[1, j].set(
            title=f"{task}: contact-point error",
            xlabel="observation noise sigma [mm]",
            ylabel="median over steps and worlds [mm]",
            yscale="log",
        )
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.suptitle("learned controller vs observation noise (model name: the paper's noise loss on / off in training)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
