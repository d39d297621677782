"""Multi-process training throughput: samples/s of ``mgwarp train --distributed`` at 1, 2, 4, 8 processes.

For each world size N, ``torchrun --standalone --nproc-per-node N -m mgwarp.cli train --distributed`` trains the
same model on the same dataset with a fixed batch per process (weak scaling: global batch = N x
``--batch-per-rank``) for ``--warmup-epochs`` + ``--epochs`` epochs of ``--steps`` steps. The warm-up epochs
(kernel loading, allocator, cuBLAS heuristics, ``torch.compile``) are dropped; samples/s is the mean
``samples_per_s`` of the timed epochs in ``metrics.csv`` (global samples over the wall time of rank 0's training
loop, batch production and gradient all-reduce included; validation and checkpoints are outside it). Scaling
efficiency = samples/s(N) / (N x samples/s(1)). Without ``--data`` a dataset of just enough pairs is generated
first (``mgwarp data generate``).

    python tools/bench_ddp.py                                   # 1 2 4 8 processes, as many as there are GPUs
    python tools/bench_ddp.py --preset medium_25m --batch-per-rank 512 --world-sizes 1 2 4 8
    python tools/bench_ddp.py --device cpu --world-sizes 1 2 --tiny --batch-per-rank 32 --steps 20   # gloo, CPU
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

#: A model small enough for CPU runs (``--tiny``).
TINY_MODEL = {"preset": None, "backbone": "mlp", "width": 64, "depth": 2, "encoder_hidden": 32}
WORLD_SIZES = (1, 2, 4, 8)
#: Share of a generated dataset's pairs assumed to land in the train split (98/1/1 by traversal, lumpy when small).
TRAIN_SHARE = 0.8


def _python_env(device: str, threads: int | None) -> dict[str, str]:
    env = dict(os.environ)
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    if device == "cpu":
        env["CUDA_VISIBLE_DEVICES"] = ""
    return env


def _check(cmd: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    run = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({run.returncode}):\n{run.stdout[-2000:]}\n{run.stderr[-4000:]}")
    return run


def make_dataset(out: Path, pairs: int, device: str, spacing: float | None, threads: int | None) -> Path:
    """Generates a dataset of ``pairs`` pairs (traversals of 200 steps) with ``mgwarp data generate``."""
    cmd = [sys.executable, "-m", "mgwarp.cli", "data", "generate", "--pairs", str(pairs), "--out", str(out)]
    cmd += ["--steps", "200", "--device", "cuda:0" if device == "cuda" else "cpu"]
    if spacing is not None:
        cmd += ["--spacing", str(spacing)]
    _check(cmd, _python_env(device, threads))
    return out


def train_split_pairs(data: Path) -> int:
    """Pairs in the train split of the dataset folder ``data`` (from its manifest)."""
    manifest = json.loads((data / "manifest.json").read_text())
    return sum(int(s["n_pairs_by_split"][0]) for s in manifest["shards"])


def make_dataset_for(
    out: Path, need_train: int, device: str, spacing: float | None, threads: int | None, tries: int = 6
) -> Path:
    """A generated dataset in ``out`` whose train split holds at least ``need_train`` pairs.

    The split is drawn per traversal, so a dataset of a few traversals may put far less than 98% of its pairs in
    the train split: the dataset is regenerated, larger, until the train split is big enough.
    """
    pairs = math.ceil(need_train / TRAIN_SHARE)
    for _ in range(tries):
        print(f"generating {pairs} pairs in {out} ...", file=sys.stderr)
        make_dataset(out, pairs, device, spacing, threads)
        have = train_split_pairs(out)
        if have >= need_train:
            return out
        print(f"  its train split has {have} pairs, {need_train} needed: generating more", file=sys.stderr)
        shutil.rmtree(out)
        pairs = math.ceil(1.2 * pairs * need_train / max(have, 1))
    raise RuntimeError(f"no dataset with {need_train} train pairs after {tries} tries (last: {pairs} pairs)")


def run_world_size(
    world_size: int,
    data: Path,
    out: Path,
    device: str,
    model: dict,
    batch_per_rank: int,
    steps: int,
    epochs: int,
    warmup_epochs: int,
    threads: int | None,
    backend: str | None = None,
    compile_loss: bool = False,
) -> dict:
    """One torchrun job of ``world_size`` processes; returns its row (samples/s of the timed epochs, ...)."""
    config = out / "model.json"
    config.write_text(json.dumps(model))
    run_dir = out / f"run_{world_size}"
    total = warmup_epochs + epochs
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={world_size}"]
    cmd += ["-m", "mgwarp.cli", "train", "--distributed", "--data", str(data), "--config", str(config)]
    cmd += ["--device", device, "--batch-size", str(batch_per_rank * world_size), "--epochs", str(total)]
    cmd += ["--steps-per-epoch", str(steps), "--warmup-steps", "1", "--val-batches", "1", "--norm-batches", "1"]
    cmd += ["--checkpoint-every", str(total), "--no-progress", "--out", str(run_dir)]
    cmd += ["--compile" if compile_loss else "--no-compile"]
    if backend:
        cmd += ["--backend", backend]
    t0 = time.perf_counter()
    launch = _check(cmd, _python_env(device, threads))
    wall = time.perf_counter() - t0
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))[warmup_epochs:]
    rates = [float(r["samples_per_s"]) for r in rows]
    backend_used = "nccl" if "(nccl)" in launch.stdout else "gloo" if "(gloo)" in launch.stdout else "-"
    return {
        "world_size": world_size,
        "device": device,
        "backend": backend_used if world_size > 1 else "-",
        "batch_per_rank": batch_per_rank,
        "global_batch": batch_per_rank * world_size,
        "timed_steps": steps * epochs,
        "samples_per_s": sum(rates) / len(rates),
        "data_frac": sum(float(r["data_frac"]) for r in rows) / len(rows),
        "job_wall_s": wall,
    }


def add_efficiency(rows: list[dict]) -> list[dict]:
    """Sets ``efficiency`` = samples/s(N) / (N x samples/s(1)) on every row (None without a 1-process row)."""
    base = next((r["samples_per_s"] for r in rows if r["world_size"] == 1), None)
    for r in rows:
        r["efficiency"] = None if base is None else r["samples_per_s"] / (r["world_size"] * base)
    return rows


def format_table(rows: list[dict]) -> str:
    """Markdown table, one row per world size."""
    lines = [
        "| processes | device | backend | global batch | samples/s | samples/s per process | scaling efficiency "
        "| data share | job wall [s] |",
        "|---:|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        eff = "—" if r.get("efficiency") is None else f"{100 * r['efficiency']:.0f}%"
        lines.append(
            f"| {r['world_size']} | {r['device']} | {r['backend']} | {r['global_batch']} | {r['samples_per_s']:.0f} "
            f"| {r['samples_per_s'] / r['world_size']:.0f} | {eff} | {100 * r['data_frac']:.0f}% "
            f"| {r['job_wall_s']:.1f} |"
        )
    return "\n".join(lines)


def _machine(device: str) -> str:
    import torch

    if device == "cuda":
        return f"{torch.cuda.device_count()} x {torch.cuda.get_device_name(0)}"
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
