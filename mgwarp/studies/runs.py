"""The runs of a sweep on disk: ``OUT/<study>/<variant>/seed<k>`` folders, their locks and ``result.json`` files,
training one run, what its data and device were, and what is left of a study (:func:`estimate`)."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fcntl
import hashlib
import json
import math
import time
from collections import Counter
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from mgwarp.fileio import write_text_atomic
from mgwarp.studies.config import SweepConfig
from mgwarp.studies.definitions import STUDIES
from mgwarp.studies.tables import markdown_table
from mgwarp.train import RESUMABLE_FIELDS, TrainConfig

#: The file whose presence marks a run finished.
RESULT_FILE = "result.json"


class SweepError(ValueError):
    """A run directory that does not belong to this sweep's settings."""


def run_dir(out: str | Path, study: str, variant: str, seed: int) -> Path:
    """``OUT/<study>/<variant>/seed<k>``."""
    return Path(out) / study / variant / f"seed{seed}"


@contextlib.contextmanager
def run_lock(run: str | Path):
    """Yields whether this process holds the lock of run ``OUT/<study>/<variant>/seed<k>``, the file
    ``OUT/<study>/.locks/<variant>-seed<k>.lock`` (``fcntl.flock``, held until the block ends; the system drops
    it when the process ends, so a killed sweep leaves no stale lock). Sweeps that share an ``OUT``
    (``--devices``, or several commands on one machine) train each run once."""
    run = Path(run)
    path = run.parent.parent / ".locks" / f"{run.parent.name}-{run.name}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def finished_result(config: TrainConfig) -> dict[str, Any] | None:
    """The saved result of a finished run with these settings; None when the run has not finished.

    Raises:
        SweepError: The run finished with other settings (device and paths may differ).
    """
    path = Path(config.out_dir) / RESULT_FILE
    if not path.is_file():
        return None
    result = json.loads(path.read_text())
    saved, now = result["train"], config.to_dict()
    diffs = [f"{k}: saved {saved.get(k)!r}, now {v!r}" for k, v in now.items() if saved.get(k) != v]
    diffs = [d for d in diffs if d.split(":")[0] not in RESUMABLE_FIELDS]
    if diffs:
        raise SweepError(f"{path}: finished with other settings ({'; '.join(diffs)}); use another --out")
    return result


def train_run(
    config: TrainConfig, train_source, val_source, robot, skin, by_pair=None, stop_by: float | None = None
) -> dict[str, Any] | None:
    """Trains (or resumes) one run and writes its ``result.json`` (settings, history, wall time of this call and,
    with ``by_pair`` (:func:`by_pair_set`), the final model's ``val_loss_by_pair``). ``stop_by``: see
    ``TrainConfig.stop_by``; a run stopped by it is checkpointed, writes no result and returns None."""
    from mgwarp.train import train

    t0 = time.perf_counter()
    timed = config if stop_by is None else dataclasses.replace(config, stop_by=stop_by)
    summary = train(timed, train_source, val_source, robot, skin, resume=True)
    if summary.get("stopped"):
        return None
    result = {
        "train": config.to_dict(),
        "history": summary["history"],
        "best_val_loss": summary["best_val_loss"],
        "wall_s": time.perf_counter() - t0,
    }
    if by_pair is not None:
        result["val_loss_by_pair"] = by_pair_loss(config.out_dir, by_pair, robot, skin, config.device)
    write_result(config, result)
    return result


def train_seconds(history: list[dict[str, Any]]) -> float:
    """Seconds spent in the run's training steps, summed over its epochs (``epoch_time_s`` of each history row;
    validation and checkpoints not included). Unlike ``wall_s`` (the last call's time), it survives resumes."""
    return float(sum(row.get("epoch_time_s") or 0.0 for row in history))


def write_result(config: TrainConfig, result: dict[str, Any]) -> None:
    """``result.json`` of a run, written atomically (its presence marks the run finished)."""
    write_text_atomic(Path(config.out_dir) / RESULT_FILE, json.dumps(result, indent=1))


def run_precision(train: dict[str, Any]) -> str:
    """The number format a run trained in, from its saved ``TrainConfig``: bf16 autocast on CUDA with ``amp``
    (``mgwarp.train`` ignores ``amp`` on the CPU), float32 otherwise."""
    import torch

    return "bf16" if torch.device(train["device"]).type == "cuda" and train.get("amp", True) else "float32"


def runs_where(results: Iterable[dict[str, Any]]) -> str:
    """Where the finished runs trained, e.g. ``cuda:0 (bf16) 1 run, cpu (float32) 2 runs``: runs merged from
    several machines or sessions are told apart in the table (each run's own device is in runs.csv)."""
    counts = Counter(f"{r['train']['device']} ({run_precision(r['train'])})" for r in results)
    return ", ".join(f"{where} {n} run{'s' if n != 1 else ''}" for where, n in counts.items()) or "no finished run"


def data_id(*sources) -> str:
    """A path- and machine-independent name of the data the runs see (their ``TrainConfig.data``): a hash of the
    states, pairs and stored morphology of the given ``DatasetPairs``, so a run trained on other data is never
    continued or skipped as finished."""
    digest = hashlib.sha256()
    for source in sources:
        for array in (source.q, source.pairs, source.morphology):
            if array is not None:
                digest.update(array.cpu().numpy().tobytes())
    return f"pairs-sha256:{digest.hexdigest()[:16]}"


def mean_predictor_loss(train, val) -> float:
    """Validation L_m of always predicting the training split's mean dq, in units of its std per joint: the
    zero-skill reference for the table (1 on the training split itself)."""

    def dq(source):
        return (source.q[source.pairs[:, 1]] - source.q[source.pairs[:, 0]]).double().cpu()

    train_dq, val_dq = dq(train), dq(val)
    return float((((val_dq - train_dq.mean(0)) / train_dq.std(0)) ** 2).mean())


def by_pair_set(train, val):
    """Batches of new pairs between states of the training split (``train``, a ``DatasetPairs``) that no run
    trains on: as many as ``val`` has pairs, drawn with the dataset's interval mixture (``fresh_pairs``, seed
    ``FRESH_PAIRS_SEED``), so the same on every machine."""
    from mgwarp.data.pairs import FRESH_PAIRS_SEED, fresh_pairs

    pairs = fresh_pairs(train.split_data, train.dataset.mixture, FRESH_PAIRS_SEED)
    n = min(len(pairs), len(val.pairs))
    chosen = np.sort(np.random.default_rng(FRESH_PAIRS_SEED).choice(len(pairs), n, replace=False))
    return train.batches_of(pairs[chosen])


def by_pair_loss(run: str | Path, by_pair, robot, skin, device: str) -> float:
    """L_m of the run's final model (its newest checkpoint) on :func:`by_pair_set`'s pairs; NaN if the run
    directory has no model (result files carried without checkpoints)."""
    from mgwarp.model import resolve_model_file
    from mgwarp.train import evaluate

    try:
        resolve_model_file(run)
    except FileNotFoundError:
        return math.nan
    return float(evaluate(run, by_pair, robot, skin, device=device)["loss"])


def estimate(settings: SweepConfig) -> str:
    """What is left of a study in ``OUT`` and how long it would take, from the folders alone (no data needed).

    Per variant: runs finished, in progress (epochs done, from each run's metrics.csv) and not started, the mean
    training-step time of an epoch measured in its runs (``epoch_time_s``: validation and checkpoints not
    included) and the seconds its remaining epochs would take at that rate. Only runs on the kind of device
    of ``--device`` (CUDA or CPU, from each run's saved settings) set the rate, so a study merged from a GPU and
    the CPU is estimated for the device it will train on. A variant with no such epoch takes its step time from
    ``settings.bench`` (a ``tools/bench_backbones.py --json`` file: the row of its preset as the sweep trains it:
    matrix upsampling and Conv1d layout for the CNN, the gather in the compute dtype for the GNN, and the
    ``--cudnn-benchmark`` setting) times the steps per epoch, marked "bench". Returns a Markdown table and a
    total.
    """
    import torch

    def kind_of(device: str) -> str:  # cuda or cpu
        return torch.device(device).type

    study = STUDIES[settings.study]
    bench = {}
    kind = kind_of(settings.device)
    if settings.bench:
        timed = json.loads(Path(settings.bench).read_text())
        if not isinstance(timed, dict) or not isinstance(timed.get("rows"), list):
            raise SweepError(f"--bench {settings.bench}: not a tools/bench_backbones.py --json file (no 'rows' list)")
        timed_on = timed.get("meta", {}).get("device")
        if timed_on and kind_of(timed_on) != kind:
            raise SweepError(
                f"--bench {settings.bench}: timed on {timed_on}, but the estimate is for --device {settings.device}; "
                f"pass a benchmark of a {kind} device or --device {timed_on}"
            )
        for row in timed["rows"]:
            if (
                row.get("step_ms")
                and row.get("upsample") in (None, "matmul")
                and row.get("layout") in (None, "ncl")
                and row.get("gather") in (None, "compute dtype")
                and (bool(row.get("cudnn_benchmark")) == bool(settings.cudnn_benchmark))
                and (bool(row.get("compiled")) == bool(settings.compile))
            ):
                bench[row["preset"]] = row["step_ms"] / 1000.0
    chosen = [v for v in study.variants if not settings.variants or v.name in settings.variants]
    seeds = sorted(range(settings.seeds) if settings.only_seeds is None else settings.only_seeds)
    rows, total, unknown = [], 0.0, []
    for v in chosen:
        finished, partial, fresh, times, left_epochs = 0, [], 0, [], 0
        for seed in seeds:
            folder = run_dir(settings.out, study.name, v.name, seed)
            device = None  # where the run trained, from its saved settings
            if (folder / RESULT_FILE).is_file():
                finished += 1
                result = json.loads((folder / RESULT_FILE).read_text())
                history, device = result["history"], result.get("train", {}).get("device")
            elif (folder / "metrics.csv").is_file():
                if (folder / "config.json").is_file():
                    device = json.loads((folder / "config.json").read_text()).get("device")
                with open(folder / "metrics.csv", newline="") as f:
                    history = [{k: float(x) for k, x in r.items() if x} for r in csv.DictReader(f)]
                partial.append(len(history))
                left_epochs += max(0, settings.epochs - len(history))
            else:
                history = []
                fresh += 1
                left_epochs += settings.epochs
            if device is None or kind_of(device) == kind:
                times += [r["epoch_time_s"] for r in history if r.get("epoch_time_s")]
        per_epoch = float(np.mean(times)) if times else None
        source = "" if per_epoch is None else f" ({kind} runs)"
        if per_epoch is None and v.preset in bench and settings.steps_per_epoch:
            per_epoch, source = bench[v.preset] * settings.steps_per_epoch, " (bench)"
        left = None if per_epoch is None else per_epoch * left_epochs
        if left is None and left_epochs:
            unknown.append(v.name)
        total += left or 0.0
        rows.append(
            [
                v.label,
                f"{finished}/{len(seeds)}",
                ", ".join(f"{e}/{settings.epochs}" for e in partial) or "—",
                fresh,
                "—" if per_epoch is None else f"{per_epoch:.3g}{source}",
                "—" if left is None else f"{left:,.0f}",
            ]
        )
    header = ["Variant", "Finished", "In progress (epochs)", "Not started", "s / epoch", "Left (s)"]
    text = markdown_table(header, rows)
    summary = f"{study.name} in {settings.out}: {total:,.0f} s ({total / 3600:.2f} h) of training steps left"
    if unknown:
        summary += f", plus {', '.join(unknown)} (no epoch measured yet)"
    return f"{text}\n\n{summary}."
