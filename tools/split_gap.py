"""How much of a model's validation loss is the split by traversal: one model on four kinds of pairs.

    python tools/split_gap.py --run results/sweep/fusion/additive/seed0 --data results/sweep/data
    python tools/split_gap.py --run runs/demo/model --data runs/demo/data --pairs 20000 --device cuda:0

The dataset splits by traversal (98/1/1): no validation pair shares a state with training. A split by pair, as a
reader of the paper might assume, would put neighbours of every validation pair into training. This tool
evaluates one trained model (eval mode, no noise; ``mgwarp.train.evaluate``) on:

- ``train pairs``: pairs it was trained on (a random sample of the training split);
- ``fresh pairs, train traversals``: new pairs (same interval mixture, another seed) between states of the training
  traversals that have training pairs, none of them a training pair: what a validation split by pair would
  measure;
- ``val pairs`` and ``test pairs``: the held-out traversals, as the training's validation loss.

A small gap between the first two and a large one to the last two says the model fits the trajectories it has
seen and the loss on unseen traversals is generalisation across the workspace, not memorised pairs. Writes
``OUT/split_gap.md`` and ``OUT/split_gap.json`` (default OUT: the run directory).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mgwarp.cli.common import check_device, quiet_warp, run_command
from mgwarp.data.pairs import FRESH_PAIRS_SEED, fresh_pairs, paired_traversals
from mgwarp.fileio import write_text_atomic


def split_gap(run: str, data: str, pairs: int, batch_size: int, device: str, seed: int) -> dict:
    """Metrics of the model in ``run`` on the four kinds of pairs (at most ``pairs`` of each, drawn at random)."""
    from mgwarp.data.stream import DatasetPairs
    from mgwarp.train import evaluate

    rng = np.random.default_rng(seed)
    train = DatasetPairs(data, "train", batch_size, device, shuffle=False)
    sets = {
        "train pairs": (train, train.split_data.pairs),
        "fresh pairs, train traversals": (
            train,
            fresh_pairs(train.split_data, train.dataset.mixture, FRESH_PAIRS_SEED),
        ),
    }
    for split in ("val", "test"):
        source = DatasetPairs(data, split, batch_size, device, shuffle=False)
        sets[f"{split} pairs"] = (source, source.split_data.pairs)
    rows = {}
    for name, (source, p) in sets.items():
        chosen = p if len(p) <= pairs else p[np.sort(rng.choice(len(p), pairs, replace=False))]
        batches = source.batches_of(chosen)
        metrics = evaluate(run, batches, source.robot, source.skin, device=str(source.torch_device))
        rows[name] = {**metrics, "available": int(len(p)), "traversals": int(len(paired_traversals(source.split_data)))}
        print(f"{name}: loss {metrics['loss']:.4g} on {metrics['samples']} pairs", flush=True)
    return rows


def format_table(rows: dict, run: str, data: str) -> str:
    head = "| pairs | traversals | evaluated / available | val loss (L_m) | joint error [deg] | morph error [mm] |"
    lines = [f"Model `{run}`, data `{data}`.", "", head, "|---|---:|---:|---:|---:|---:|"]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {r['traversals']} | {r['samples']:,} / {r['available']:,} | {r['loss']:.4g} | "
            f"{r['joint_err_deg']:.3f} | {r['morph_err_mm']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="split_gap.py",
        description="One trained model's loss on training pairs, fresh pairs of the training traversals, and the "
        "held-out traversals: how much of the validation loss is the split by traversal.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example:\n  python tools/split_gap.py --run runs/demo/model --data runs/demo/data",
    )
    parser.add_argument("--run", required=True, help="run directory, checkpoint folder or .safetensors model")
    parser.add_argument("--data", required=True, help="the dataset folder the model was trained on")
    parser.add_argument("--pairs", type=int, default=50_000, help="pairs evaluated per kind (default %(default)s)")
    parser.add_argument("--batch-size", type=int, default=1024, help="evaluation batch (default %(default)s)")
    parser.add_argument("--device", default="cpu", help="torch/Warp device (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the pair sampling (default %(default)s)")
    parser.add_argument("--out", help="output folder (default: the run directory, or the model file's folder)")
    args = parser.parse_args(argv)
    if args.pairs < 1 or args.batch_size < 1:
        parser.error("--pairs and --batch-size must be >= 1")

    def work() -> int:
        quiet_warp()
        device = check_device(args.device)
        rows = split_gap(args.run, args.data, args.pairs, args.batch_size, device, args.seed)
        run = Path(args.run)
        out = Path(args.out) if args.out else (run if run.is_dir() else run.parent)
        out.mkdir(parents=True, exist_ok=True)
        table = format_table(rows, args.run, args.data)
        write_text_atomic(out / "split_gap.md", table)
        write_text_atomic(out / "split_gap.json", json.dumps(rows, indent=1))
        print(table + f"written: {out / 'split_gap.md'}, {out / 'split_gap.json'}")
        return 0

    return run_command("split_gap.py", work)


if __name__ == "__main__":
    sys.exit(main())
