"""Fixed-goal probe of the learned controller: how close does iterating MorphoGuard bring the body to a reachable
target morphology at each gain, and which joints does it leave uncorrected?

    python tools/probe_learned.py --checkpoint runs/demo/model --data runs/demo/data
    python tools/probe_learned.py --checkpoint runs/otf --gains 0.1,0.2,0.5 --steps 300 --pairs 64

Goals: pairs (q0, qg) of the test split of ``--data`` (10-150 steps apart along a traversal, as in training), or
without ``--data`` of fresh traversals of the checkpoint's skin with their own seed. From q0, every step applies
the learned controller's law (``q += clip(gain * f(M0, Mg - M0), ±max_step)``, then the joint limits) towards the
fixed Mg = FK(qg), all pairs as one batch. The closed-loop tasks chase a moving plan instead; this probe separates
the model's own fixed point from the planner.

Writes ``OUT/probe.md`` (per gain: start and final morphology error, mean over the MPs that can move; per joint:
the final |q - qg|), ``OUT/probe.json`` and ``OUT/convergence.png`` (error against step, median and p10-p90).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mgwarp import Robot
from mgwarp.cli.common import check_device, quiet_warp, run_command
from mgwarp.control.controllers import LearnedController, checkpoint_skin, moving_points
from mgwarp.control.learned import PolicyConfig
from mgwarp.data.pairs import IntervalMixture, build_pairs
from mgwarp.data.store import Dataset
from mgwarp.data.traversal import TraversalConfig, run_traversals
from mgwarp.fileio import atomic_write, write_text_atomic
from mgwarp.kinematics import Kinematics
from mgwarp.skin import Skin

FRESH_SEED = 7_919  # seed of the probe's own traversals (the dataset tools default to 0)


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


def parse_gains(text: str) -> list[float]:
    try:
        gains = [float(g) for g in text.split(",") if g.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"gains must be a comma list of numbers, got {text!r}") from None
    if not gains or not all(np.isfinite(g) and g >= 0 for g in gains):
        raise argparse.ArgumentTypeError(f"gains must be finite and >= 0, got {text!r}")
    return gains


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", required=True, help="training run folder or model file")
    parser.add_argument("--data", help="dataset folder: goals from its test split (default: fresh traversals)")
    parser.add_argument("--skin", help="skin file (default: the checkpoint's, else --data's)")
    parser.add_argument("--gains", type=parse_gains, default=[0.2, 0.5, 1.0], help="comma list (default 0.2,0.5,1)")
    parser.add_argument("--steps", type=int, default=150, help="control steps per goal (default %(default)s)")
    parser.add_argument("--pairs", type=int, default=32, help="goals (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="goal sampling seed (default %(default)s)")
    parser.add_argument("--device", default="cpu", help="torch device of the model (default %(default)s)")
    parser.add_argument("--out", default="runs/probe", help="output folder (default %(default)s)")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.pairs < 1:
        parser.error("--steps and --pairs must be >= 1")
    quiet_warp()
    return run_command(parser.prog, _run, args)


def _run(args: argparse.Namespace) -> int:
    robot = Robot.default()
    data = Dataset(args.data) if args.data is not None else None
    if args.skin:
        skin = Skin.load(args.skin, robot=robot)
    else:
        skin = checkpoint_skin(args.checkpoint, robot, default=data.skin if data is not None else None)
    if data is not None and (difference := skin.point_difference(data.skin)) is not None:
        raise ValueError(
            f"the dataset {args.data} has another skin than {skin.source or args.checkpoint}: {difference}"
        )
    # the one-shot law the gains are probed for: one evaluation per step, no structural zero
    law = PolicyConfig(iterations=1, gain=1.0, structural_zero=False)
    controller = LearnedController(robot, skin, args.checkpoint, device=check_device(args.device), policy=law)
    kin = Kinematics(robot, skin)
    q0, qg, intervals = goal_pairs(robot, skin, data, args.pairs, args.seed)
    results = probe(controller, kin, q0, qg, args.gains, args.steps)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    source = f"test split of {args.data}" if args.data else f"fresh traversals (seed {FRESH_SEED + args.seed})"
    header = (
        f"Learned controller {args.checkpoint} on {len(q0)} fixed goals ({source}; intervals "
        f"{intervals.min()}-{intervals.max()} steps), {args.steps} steps, max step {controller.max_step} rad. "
        "Morphology error: mean distance to Mg over the movable MPs."
    )
    text = report(results, qg, robot.joint_names, header)
    write_text_atomic(out / "probe.md", text)
    record = {
        "checkpoint": str(args.checkpoint),
        "source": source,
        "steps": args.steps,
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
    print(text)
    print(f"wrote {out / 'probe.md'}, {out / 'probe.json'}, {out / 'convergence.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
