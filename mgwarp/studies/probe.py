"""Fixed-goal probe of the learned controller: how close does iterating MorphoGuard bring the body to a reachable
target morphology at each gain, and which joints does it leave uncorrected?

    mgwarp study probe --checkpoint runs/demo/model --data runs/demo/data
    mgwarp study probe --checkpoint runs/otf --gains 0.1,0.2,0.5 --steps 300 --pairs 64

Goals: pairs (q0, qg) of the test split of ``--data`` (10-150 steps apart along a traversal, as in training), or
without ``--data`` of fresh traversals of the checkpoint's skin with their own seed. From q0, every step applies
the learned controller's law (``q += clip(gain * f(M0, Mg - M0), ±max_step)``, then the joint limits) towards the
fixed Mg = FK(qg), all pairs as one batch. The closed-loop tasks chase a moving plan instead; this probe separates
the model's own fixed point from the planner.

Writes ``OUT/probe.md`` (per gain: start and final morphology error, mean over the MPs that can move; per joint:
the final |q - qg|), ``OUT/probe.json`` and ``OUT/convergence.png`` (error against step, median and p10-p90).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mgwarp import Robot
from mgwarp.control.controllers import LearnedController, checkpoint_skin, moving_points
from mgwarp.control.learned import PolicyConfig
from mgwarp.data.pairs import IntervalMixture, build_pairs
from mgwarp.data.store import Dataset
from mgwarp.data.traversal import TraversalConfig, run_traversals
from mgwarp.fileio import atomic_write, write_text_atomic
from mgwarp.kinematics import Kinematics
from mgwarp.skin import Skin

#: Seed of the probe's own traversals (the dataset tools default to 0).
FRESH_SEED = 7_919


def goal_pairs(
    robot: Robot, skin: Skin, data: Dataset | str | None, n_pairs: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n_pairs`` start and goal configurations ``(n_pairs, n_dof)`` each and their step intervals ``(n_pairs,)``:
    from the test split of ``data`` (a dataset or its folder), else from fresh traversals of ``skin``."""
    rng = np.random.default_rng(seed)
    if data is not None:
        split = (Dataset(data) if not isinstance(data, Dataset) else data).split("test")
        pick = rng.choice(len(split.pairs), size=min(n_pairs, len(split.pairs)), replace=False)
        start, goal = split.pairs[pick].T
        return split.q[start], split.q[goal], split.interval[pick]
    config = TraversalConfig()
    mixture = IntervalMixture()
    n_traversals = max(1, -(-n_pairs // 8))  # 8 pairs per traversal keeps them varied
    batch = run_traversals(robot, skin, np.arange(n_traversals), config, seed=FRESH_SEED + seed)
    q = batch.q.numpy().transpose(1, 0, 2)  # (traversals, steps, n_dof)
    starts, goals, intervals = [], [], []
    for t in range(n_traversals):
        pairs = build_pairs(config.steps, mixture, rng)
        for s, g in pairs[rng.choice(len(pairs), size=min(8, len(pairs)), replace=False)]:
            starts.append(q[t, s]), goals.append(q[t, g]), intervals.append(g - s)
    k = min(n_pairs, len(starts))
    return np.array(starts[:k]), np.array(goals[:k]), np.array(intervals[:k])


def probe(
    controller: LearnedController, kin: Kinematics, q0: np.ndarray, qg: np.ndarray, gains: list[float], steps: int
) -> dict[float, dict]:
    """Iterate the controller towards FK(qg) from q0 for ``steps`` steps at each gain.

    Returns per gain: ``error`` ``(steps + 1, B)`` mean MP distance to Mg [m] over the movable MPs after each step,
    and ``q_final`` ``(B, n_dof)``.
    """
    moving = moving_points(controller.robot, controller.skin)
    mg = kin.points(qg.astype(np.float32))
    out = {}
    for gain in gains:
        controller.gain = gain
        q = q0.astype(np.float32).copy()
        m = kin.points(q)
        errors = [np.linalg.norm(m - mg, axis=2)[:, moving].mean(axis=1)]
        for _ in tqdm(range(steps), desc=f"gain {gain:g}", leave=False, disable=not sys.stderr.isatty()):
            q = controller.command_numpy(q, m, mg)
            m = kin.points(q)
            errors.append(np.linalg.norm(m - mg, axis=2)[:, moving].mean(axis=1))
        out[gain] = {"error": np.array(errors), "q_final": q}
    return out


def report(results: dict[float, dict], qg: np.ndarray, joint_names: list[str], header: str) -> str:
    """Markdown tables: per gain, then per joint."""
    lines = [
        header,
        "",
        "| gain | pairs | start error median [mm] | final median [mm] | final p90 [mm] | final / start (median) |",
    ]
    lines.append("|---:|---:|---:|---:|---:|---:|")
    for gain, r in results.items():
        start, final = r["error"][0], r["error"][-1]
        ratio = np.median(final / np.maximum(start, 1e-9))
        lines.append(
            f"| {gain:g} | {len(start)} | {1e3 * np.median(start):.1f} | {1e3 * np.median(final):.1f} | "
            f"{1e3 * np.percentile(final, 90):.1f} | {ratio:.2f} |"
        )
    lines += ["", "Final joint error |q - qg|, RMS over the pairs [deg]:", ""]
    lines.append("| joint | " + " | ".join(f"gain {g:g}" for g in results) + " |")
    lines.append("|---|" + "---:|" * len(results))
    for j, name in enumerate(joint_names):
        cells = [np.degrees(np.sqrt(np.mean((r["q_final"][:, j] - qg[:, j]) ** 2))) for r in results.values()]
        lines.append(f"| {name} | " + " | ".join(f"{c:.1f}" for c in cells) + " |")
    return "\n".join(lines) + "\n"


def plot(results: dict[float, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for gain, r in results.items():
        e = 1e3 * r["error"]
        steps = np.arange(len(e))
        (line,) = ax.plot(steps, np.median(e, axis=1), label=f"gain {gain:g}")
        ax.fill_between(
            steps, np.percentile(e, 10, axis=1), np.percentile(e, 90, axis=1), alpha=0.2, lw=0, color=line.get_color()
        )
    ax.set_xlabel("control step")
    ax.set_ylabel("morphology error [mm]")
    ax.set_title("learned controller on fixed goals (median, p10-p90)")
    ax.legend()
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=120))
    plt.close(fig)


def run_probe(
    checkpoint: str,
    gains: Sequence[float] = (0.2, 0.5, 1.0),
    data: str | None = None,
    skin_file: str | None = None,
    steps: int = 150,
    pairs: int = 32,
    seed: int = 0,
    device: str = "cpu",
    out: str | Path = "runs/probe",
) -> str:
    """The probe of ``checkpoint`` (a run folder or model file) at each gain on ``pairs`` goals of ``data``'s test
    split (None: fresh traversals), ``steps`` control steps each, the model on ``device``, with the skin of
    ``skin_file`` (None: the checkpoint's, else the dataset's); writes ``OUT/probe.md``, ``probe.json`` and
    ``convergence.png`` and returns the Markdown.

    Raises:
        ValueError: ``steps`` or ``pairs`` below 1, or a dataset with another skin than the model's.
    """
    if steps < 1 or pairs < 1:
        raise ValueError("--steps and --pairs must be >= 1")
    robot = Robot.default()
    dataset = Dataset(data) if data is not None else None
    if skin_file:
        skin = Skin.load(skin_file, robot=robot)
    else:
        skin = checkpoint_skin(checkpoint, robot, default=dataset.skin if dataset is not None else None)
    if dataset is not None and (difference := skin.point_difference(dataset.skin)) is not None:
        raise ValueError(f"the dataset {data} has another skin than {skin.source or checkpoint}: {difference}")
    # the one-shot law the gains are probed for: one evaluation per step, no structural zero
    law = PolicyConfig(iterations=1, gain=1.0, structural_zero=False)
    controller = LearnedController(robot, skin, checkpoint, device=device, policy=law)
    kin = Kinematics(robot, skin)
    q0, qg, intervals = goal_pairs(robot, skin, dataset, pairs, seed)
    results = probe(controller, kin, q0, qg, list(gains), steps)

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    source = f"test split of {data}" if data else f"fresh traversals (seed {FRESH_SEED + seed})"
    header = (
        f"Learned controller {checkpoint} on {len(q0)} fixed goals ({source}; intervals "
        f"{intervals.min()}-{intervals.max()} steps), {steps} steps, max step {controller.max_step} rad. "
        "Morphology error: mean distance to Mg over the movable MPs."
    )
    text = report(results, qg, robot.joint_names, header)
    write_text_atomic(out / "probe.md", text)
    record = {
        "checkpoint": str(checkpoint),
        "source": source,
        "steps": steps,
        "gains": {
            f"{g:g}": {
                "start_error_mm": (1e3 * r["error"][0]).tolist(),
                "final_error_mm": (1e3 * r["error"][-1]).tolist(),
                "median_error_mm_by_step": (1e3 * np.median(r["error"], axis=1)).tolist(),
                "joint_rms_deg": np.degrees(np.sqrt(np.mean((r["q_final"] - qg) ** 2, axis=0))).tolist(),
            }
            for g, r in results.items()
        },
    }
    write_text_atomic(out / "probe.json", json.dumps(record, indent=1))
    plot(results, out / "convergence.png")
    return text
