"""Model-recommendation sweeps: the paper's backbone, scale and fusion studies, one command each.

    mgwarp sweep backbone --tiny                 # CPU, minutes: tiny data, widths / 16
    mgwarp sweep scale --data data/pairs --device cuda:0 --max-minutes 20

Every (variant, seed) run trains with :func:`mgwarp.train.train` in ``OUT/<study>/<variant>/seed<k>/`` and
checkpoints every ``--checkpoint-every`` epochs; an interrupted run resumes from its newest checkpoint, and a
finished run (one with ``result.json``, which is all a finished run needs) is skipped, so the same command, run
again, continues the sweep. ``--max-minutes`` stops after the run in progress once the time is spent. Runs go
seed by seed (every variant with seed 0 first), and the tables are rewritten after every run, so a partial
sweep, even one killed mid-run, already gives a table. ``--variants`` trains only the variants named (e.g. the
cheap ones on a CPU, the rest later on a GPU) and ``--only-seeds`` only the seeds named (one study shared
between machines: copy the run folders into one ``OUT``); the tables always hold every finished run of every
variant. ``--devices cuda:0 cuda:1 ...`` (or ``all``) trains on several devices at once: one worker process per
device, each run taken by one worker through its lock (:func:`mgwarp.studies.runs.run_lock`; sweeps started by
hand on one machine with the same ``OUT`` share the runs the same way).
Each study writes, in ``OUT/<study>/``:

    table.md     our tables in the shape of the paper's (held-out traversals, + extra columns; by pair), and
                 the paper's numbers below them
    table.csv    the first table's numbers, one row per variant; table_pairs.csv the second's
    runs.csv     one row per finished (variant, seed): final losses, wall time of its last call, training time
    curves.png   train and validation loss per epoch, mean over seeds, every variant

Statistics (:func:`mgwarp.studies.stats.summarize`): ``Val Loss`` is the validation loss (the motion loss L_m on
normalised dq) of the last epoch, averaged over seeds; ``Val Std`` its sample standard deviation across seeds;
``Val Std (epochs)`` the sample standard deviation of each seed's validation loss over the final phase of training
(the last quarter of the epochs, at least 3), averaged over seeds -- the paper's text reads its "Val Std" as a spread
across epochs; ``Rel Improvement (%)`` = 100 (L_baseline - L) / L_baseline, positive = lower loss than the
baseline (the paper's sign); ``p-value``: Welch's t-test (unequal variances) of the per-seed final validation
losses against the baseline's; ``Sig``: ** p < 0.01, * p < 0.05, ns otherwise. ``Train Loss`` is the last
epoch's L_m on training batches (with noise injection; the total L_m + L_g is in each run's metrics.csv).
``Params`` and ``FLOPs`` (2 x multiply-accumulates of one inference sample) are those of the model as trained.
The by-pair table has the same statistics of each run's by-pair loss: its final model's L_m on new pairs between
states of the training traversals (as many as the validation pairs; ``mgwarp.data.pairs.fresh_pairs``), what a
validation split by pair would measure, where ``Val Loss`` holds out whole traversals (the dataset's split,
98/1/1 by traversal).

``--tiny`` shrinks sizes, never the variant list: every width (``width``, ``encoder_hidden``, ``hidden_dims``)
divided by ``--shrink`` 16 (at least 4; a multiple of the heads for the transformer); depths, heads, kernel
size, patch size and cross rank kept; the GNN's k-NN graph 4 instead of 16 neighbours (its cost on CPU; on the
coarse tiny skin 4 neighbours span a larger body patch than 16 do on the full one); data generated into
``OUT/data-tiny`` with an 80 mm skin (~90 MPs) unless ``--data`` is given; 8 epochs of 40 steps of 64 pairs;
one torch thread. Without ``--tiny`` the paper's presets run at full size on ``--data`` (or on a 1.3M-pair
dataset of the default skin generated into ``OUT/data``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from mgwarp.fileio import write_text_atomic
from mgwarp.model import ModelConfig, count_parameters, flops_per_sample
from mgwarp.model.profiling import meta_model
from mgwarp.studies.config import SweepConfig
from mgwarp.studies.definitions import STUDIES, Study, Variant
from mgwarp.studies.runs import (
    by_pair_loss,
    by_pair_set,
    data_id,
    finished_result,
    mean_predictor_loss,
    run_dir,
    run_lock,
    run_precision,
    runs_where,
    train_run,
    train_seconds,
    write_result,
)
from mgwarp.studies.stats import summarize
from mgwarp.studies.tables import (
    PAIR_COLUMNS,
    TABLE_COLUMNS,
    format_markdown,
    format_paper_table,
    format_si,
    plot_curves,
    table_rows,
    write_csv,
)
from mgwarp.train import TrainConfig

#: The folder holding the mgwarp package that runs, where a ``devices`` worker starts so that it runs the same code
#: (a copy of the checkout for a detached sweep, ``tools/remote/gpu_sweep.sh --start``).
CODE_ROOT = Path(__file__).resolve().parents[2]


def prepare_data(settings: SweepConfig) -> Path:
    """The dataset folder: ``--data``, or one generated (resumably) into ``OUT/data[-tiny]`` on ``--data-device``.

    Generation on the CPU is deterministic, so a later session on a fresh machine regenerates the same pairs and
    its runs continue the sweep (see :func:`data_id`).
    """
    if settings.data:
        return Path(settings.data)
    from mgwarp import Robot, Skin
    from mgwarp.data.store import generate_dataset

    out = Path(settings.out) / ("data-tiny" if settings.tiny else "data")
    robot = Robot.default()
    skin = Skin.sample(robot, spacing=settings.skin_spacing) if settings.skin_spacing else Skin.sample(robot)
    print(f"data: {out} ({settings.pairs} pairs, {skin.n_points} MPs, generated on {settings.data_device})", flush=True)
    generate_dataset(
        out,
        settings.pairs,
        robot,
        skin,
        seed=0,
        traversals_per_shard=128,
        device=settings.data_device,
        resume=True,
        progress=settings.progress,
        workers=settings.data_workers if settings.data_device == "cpu" else 1,
    )
    return out


def run_config(settings: SweepConfig, variant: Variant, model: ModelConfig, seed: int, data: str) -> TrainConfig:
    """The TrainConfig of one (variant, seed) run."""
    fields = {k: v for k, v in model.to_dict().items() if k not in ("n_points", "n_dof")}
    return TrainConfig(
        preset=variant.preset,
        model=fields,
        epochs=settings.epochs,
        steps_per_epoch=settings.steps_per_epoch,
        batch_size=settings.batch_size,
        lr=settings.lr,
        warmup_steps=settings.warmup_steps,
        seed=seed,
        device=settings.device,
        out_dir=str(run_dir(settings.out, settings.study, variant.name, seed)),
        val_batches=0,
        checkpoint_every=min(settings.checkpoint_every, settings.epochs),
        keep_checkpoints=1,
        data=data,
        progress=settings.progress,
        cuda_graph=bool(getattr(settings, "cuda_graph", True)),
        compile=bool(getattr(settings, "compile", False)),
        cudnn_benchmark=bool(getattr(settings, "cudnn_benchmark", False)),
    )


def run_study(settings: SweepConfig) -> int:
    """Trains every (variant, seed) of ``settings.study`` not yet finished; writes the tables and curves of the
    finished runs first and again after each run."""
    from mgwarp.data.stream import DatasetPairs

    study = STUDIES[settings.study]
    if settings.time_limit is not None and not settings.time_limit > 0:
        raise ValueError(f"--time-limit must be > 0 seconds, got {settings.time_limit:g}")
    stop_by = (
        None if settings.time_limit is None else time.time() + settings.time_limit
    )  # counted from the call's start
    data = prepare_data(settings)
    val = DatasetPairs(data, "val", batch_size=settings.batch_size, device=settings.device, shuffle=False)
    robot, skin = val.robot, val.skin
    train_sources = {0: DatasetPairs(data, "train", settings.batch_size, settings.device, shuffle=True, seed=0)}
    if settings.steps_per_epoch is not None and settings.steps_per_epoch > len(train_sources[0]):
        print(f"sweep: the training split has {len(train_sources[0])} batches; one pass per epoch", flush=True)
        settings.steps_per_epoch = None
    ident = data_id(train_sources[0], val)
    if settings.data_only:
        print(f"data ready: {data} ({ident}); no runs (--data-only)", flush=True)
        return 0
    models = {
        v.name: v.model_config(skin.n_points, robot.dof_count, settings.shrink, settings.knn) for v in study.variants
    }
    sizes = {name: (count_parameters(meta_model(c)), flops_per_sample(c)) for name, c in models.items()}
    reference = mean_predictor_loss(train_sources[0], val)
    by_pair = by_pair_set(train_sources[0], val)
    chosen = set(settings.variants or [v.name for v in study.variants])
    chosen_seeds = set(range(settings.seeds) if settings.only_seeds is None else settings.only_seeds)
    print(
        f"sweep {study.name}: {len(chosen)} variants x {len(chosen_seeds)} seeds, {settings.epochs} epochs x "
        f"{settings.steps_per_epoch or 'all'} steps of {settings.batch_size}, widths / {settings.shrink}, data {data} "
        f"({skin.n_points} MPs, {len(val.pairs)} val pairs; predicting the mean dq gives val loss {reference:.4g}), "
        f"{_where(settings)}",
        flush=True,
    )
    jobs = [(seed, v) for seed in range(settings.seeds) for v in study.variants]  # unchosen ones: finished runs only
    configs = {(seed, v.name): run_config(settings, v, models[v.name], seed, ident) for seed, v in jobs}
    results: dict[tuple[int, str], dict] = {}
    pending = []  # (job number, seed, variant, config) of the chosen runs to train
    for i, (seed, v) in enumerate(jobs, 1):
        config = configs[seed, v.name]
        result = finished_result(config)
        if result is None:
            if v.name in chosen and seed in chosen_seeds:
                pending.append((i, seed, v, config))
            continue
        print(
            f"[{i}/{len(jobs)}] {study.name} {v.name} seed{seed}: skipped (finished, val loss "
            f"{result['history'][-1]['val_loss']:.4g})",
            flush=True,
        )
        if "val_loss_by_pair" not in result:  # finished before the by-pair loss was measured
            result["val_loss_by_pair"] = by_pair_loss(config.out_dir, by_pair, robot, skin, settings.device)
            if not math.isnan(result["val_loss_by_pair"]):
                write_result(config, result)
        results[seed, v.name] = result

    def write_tables() -> None:  # with the runs other processes of a shared OUT have finished since
        for key, config in configs.items():
            if key not in results and (found := finished_result(config)) is not None:
                results[key] = found
        write_outputs(settings, study, jobs, results, sizes, reference)

    write_tables()  # then after every run: current if killed
    start = time.monotonic()
    elsewhere = {}  # runs another process of this OUT held the lock of: (seed, name) -> config
    for i, seed, v, config in pending if settings.train_runs else ():
        tag = f"[{i}/{len(jobs)}] {study.name} {v.name} seed{seed}"
        with run_lock(config.out_dir) as mine:
            if not mine:
                print(f"{tag}: skipped (another process of this OUT is training it)", flush=True)
                elsewhere[seed, v.name] = config
                continue
            if (found := finished_result(config)) is not None:  # finished by another process meanwhile
                results[seed, v.name] = found
                print(f"{tag}: skipped (finished by another process)", flush=True)
                continue
            print(f"{tag}: training {format_si(sizes[v.name][0])} params -> {config.out_dir}", flush=True)
            if seed not in train_sources:  # one seed's source at a time
                train_sources = {seed: DatasetPairs(data, "train", settings.batch_size, settings.device, seed=seed)}
            result = train_run(config, train_sources[seed], val, robot, skin, by_pair, stop_by)
        if result is None:
            print(
                f"{tag}: stopped after its last epoch that fitted the --time-limit; the next call resumes it",
                flush=True,
            )
            break
        results[seed, v.name] = result
        val_loss, by_pair_val = result["history"][-1]["val_loss"], result["val_loss_by_pair"]
        print(
            f"{tag}: done in {result['wall_s']:.1f} s, val loss {val_loss:.4g} (by pair {by_pair_val:.4g})", flush=True
        )
        write_tables()
        if settings.max_minutes is not None and time.monotonic() - start >= 60 * settings.max_minutes:
            print(f"sweep {study.name}: --max-minutes {settings.max_minutes:g} reached; no further runs", flush=True)
            break
    for key, config in elsewhere.items():  # finished by the other process since?
        if (found := finished_result(config)) is not None:
            results[key] = found
    done = sum(name in chosen and seed in chosen_seeds for seed, name in results)
    todo = len(chosen) * len(chosen_seeds)
    busy = sum(key not in results for key in elsewhere)
    if done == todo:
        state = "complete"
    elif done + busy == todo:  # e.g. a --devices worker whose last runs the other workers are finishing
        state = f"the other {busy} in training by another process of this OUT"
    else:
        state = "incomplete: run the same command again to continue"
    print(f"sweep {study.name}: {done}/{todo} runs finished ({state}); tables in {Path(settings.out) / study.name}")
    return 0


def write_outputs(
    settings: SweepConfig,
    study: Study,
    jobs: list[tuple[int, Variant]],
    results: dict[tuple[int, str], dict],
    sizes: dict[str, tuple[int, int]],
    reference: float,
) -> None:
    """table.md, table.csv, runs.csv and curves.png of a study in ``OUT/<study>/`` from the finished runs'
    ``results`` keyed by (seed, variant name), in ``jobs`` order (``reference``: see :func:`mean_predictor_loss`)."""
    runs: dict[str, list[dict[str, list[float]]]] = {v.name: [] for v in study.variants}
    run_rows: list[list] = []
    for seed, v in jobs:
        result = results.get((seed, v.name))
        if result is None:
            continue
        history = result["history"]
        pair_loss = float(result.get("val_loss_by_pair", math.nan))
        runs[v.name].append(
            {"train": [r["train_loss_m"] for r in history], "val": [r["val_loss"] for r in history], "pairs": pair_loss}
        )
        last = history[-1]
        run_rows.append([v.name, seed, last["train_loss_m"], last["val_loss"], result["best_val_loss"], pair_loss])
        run_rows[-1] += [len(history), round(result["wall_s"], 2), round(train_seconds(history), 2)]
        run_rows[-1] += [result["train"]["device"], run_precision(result["train"])]
    out = Path(settings.out) / study.name
    out.mkdir(parents=True, exist_ok=True)
    tables = {}
    for metric, columns, name in (("val", TABLE_COLUMNS, "table.csv"), ("pairs", PAIR_COLUMNS, "table_pairs.csv")):
        tables[metric] = table_rows(study, summarize(runs, study.baseline.name, metric), sizes, columns)
        keyed = [[v.name, *row] for v, row in zip(study.variants, tables[metric], strict=True)]
        write_csv(out / name, ("Key", *columns), keyed)
    rows, pair_rows = tables["val"], tables["pairs"]
    run_header = (
        "Key",
        "Seed",
        "Train Loss",
        "Val Loss",
        "Best Val Loss",
        "Val Loss (pairs)",
        "Epochs",
        "Wall (s)",
        "Train (s)",
        "Device",
        "Precision",
    )
    write_csv(out / "runs.csv", run_header, run_rows)
    plot_curves(out / "curves.png", study, runs, reference)
    finished = [results[seed, v.name] for seed, v in jobs if (seed, v.name) in results]
    mode = f"tiny (widths / {settings.shrink}, GNN k-NN {settings.knn})" if settings.tiny else "full"
    if not settings.tiny and (settings.shrink != 1 or settings.knn is not None):
        mode = f"full, widths / {settings.shrink}, GNN k-NN {settings.knn or 'preset'}"
    settings = (
        f"Mode {mode}; {settings.seeds} seeds, {settings.epochs} epochs x {settings.steps_per_epoch or 'all'} steps of "
        f"{settings.batch_size} pairs, lr {settings.lr:g}; trained on {runs_where(finished)}. Zero-skill reference: "
        f"predicting the training mean dq gives val loss {reference:.4g}."
    )
    legend = (
        "Val Loss: final-epoch validation L_m (normalised dq MSE), mean over seeds; Val Std: std across seeds; "
        "Val Std (epochs): std over the last quarter (>= 3) of the epochs, mean over seeds; Rel Improvement: "
        "positive = lower loss than the baseline; p-value: Welch's t-test of the per-seed final losses against the "
        "baseline's; Sig: \\*\\* p < 0.01, \\* p < 0.05, ns; Train Loss: final-epoch training L_m; Params and "
        "FLOPs (2 x MACs per inference sample) of the model as trained; best Val Loss in bold."
    )
    pair_legend = (
        "The same runs, each final model's L_m on new pairs between states of the training traversals (as many as "
        "the validation pairs, the same for every run): what a validation split by pair would measure. Statistics "
        "as above, over the seeds measured."
    )
    text = "\n\n".join(
        [
            f"# {study.title}",
            settings,
            "## Ours: held-out traversals",
            format_markdown(rows),
            legend,
            "## Ours: by pair",
            format_markdown(pair_rows, PAIR_COLUMNS),
            pair_legend,
            "## Paper",
            format_paper_table(study),
        ]
    )
    write_text_atomic(out / "table.md", text + "\n")


def worker_settings(settings: SweepConfig, device: str, data: str | Path, time_limit: float | None) -> SweepConfig:
    """A ``devices`` worker's settings: ``settings`` on one ``device`` with the ``data`` made for it and what is
    left of the time limit, no ``devices``."""
    return dataclasses.replace(settings, devices=None, device=device, data=str(data), time_limit=time_limit)


def expand_devices(devices: Sequence[str]) -> list[str]:
    """``--devices`` as a list of torch devices (``all``: every CUDA device)."""
    if list(devices) != ["all"]:
        return list(devices)
    import torch

    n = torch.cuda.device_count()
    if n == 0:
        raise ValueError("--devices all: torch sees no CUDA device")
    return [f"cuda:{i}" for i in range(n)]


def _where(settings: SweepConfig) -> str:
    return (
        f"devices {' '.join(settings.devices)}"
        if settings.devices and not settings.train_runs
        else f"device {settings.device}"
    )


def run_pool(settings: SweepConfig) -> int:
    """``--devices``: the data made here, then one worker process per device (``CUDA_VISIBLE_DEVICES`` set to
    its GPU) running this sweep; the runs' locks share them out. Each worker's lines are printed with its device
    in front. The tables are written once every worker has ended. Returns the highest worker exit code."""
    import subprocess
    import threading

    devices = expand_devices(settings.devices)
    stop_by = None if settings.time_limit is None else time.time() + settings.time_limit
    data = prepare_data(settings)
    if settings.data_only:
        return run_study(settings)
    procs, readers = [], []

    def relay(tag: str, stream) -> None:
        for line in stream:
            print(f"[{tag}] {line}", end="", flush=True)

    try:
        for k, device in enumerate(devices):
            env = dict(os.environ)
            local = device
            if device.startswith("cuda"):  # one GPU per worker: its cuda:0
                env["CUDA_VISIBLE_DEVICES"] = device.partition(":")[2] or "0"
                local = "cuda:0"
            left = None if stop_by is None else max(1.0, stop_by - time.time())
            worker = dataclasses.asdict(worker_settings(settings, local, Path(data).resolve(), left))
            worker["out"] = str(Path(settings.out).resolve())
            cmd = [sys.executable, "-m", "mgwarp.studies.sweep", json.dumps(worker)]
            proc = subprocess.Popen(  # run from the folder holding this mgwarp: `-m` puts it first on sys.path
                cmd, env=env, cwd=CODE_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
            )
            procs.append(proc)
            reader = threading.Thread(target=relay, args=(f"{device} #{k}", proc.stdout), daemon=True)
            reader.start()
            readers.append(reader)
        codes = [proc.wait() for proc in procs]
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
        for proc in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=30)
        for reader in readers:
            reader.join(timeout=5)
    failed = [f"{d} (status {c})" for d, c in zip(devices, codes, strict=True) if c]
    if failed:
        print(f"sweep {settings.study}: workers failed: {', '.join(failed)}", file=sys.stderr, flush=True)
    settings.data, settings.train_runs, settings.devices, settings.device = str(data), False, devices, devices[0]
    code = run_study(settings)
    return max([code, *codes])


def run_worker(settings: SweepConfig) -> int:
    """A ``devices`` worker (``python -m mgwarp.studies.sweep SETTINGS_JSON``, started by :func:`run_pool`): trains
    the runs of its (resolved) settings it can lock; 1 with a message for invalid settings or data."""
    import torch
    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    if settings.threads:
        torch.set_num_threads(settings.threads)
    try:
        return run_study(settings)
    except (ValueError, FileNotFoundError) as exc:
        print(f"mgwarp sweep: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(run_worker(SweepConfig(**json.loads(sys.argv[1]))))
