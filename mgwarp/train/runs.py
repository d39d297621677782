"""The run directory: config.json (checked on resume), skin.npz, checkpoints written atomically, best.safetensors,
and starting a run fresh or from its newest checkpoint (:func:`start_run`).

A checkpoint folder is written under a temporary name and renamed when complete, so the newest ``epoch_*`` folder
is always whole; resuming continues from it and, for a deterministic source, repeats the losses of an
uninterrupted run exactly (on CPU). Loading a trained model for inference is :mod:`mgwarp.model.checkpoint`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from tqdm.auto import tqdm

from mgwarp.fileio import atomic_write, make_temp_dir, remove_stale_temp_files, sha256_file, write_text_atomic
from mgwarp.kinematics import Kinematics
from mgwarp.model import (
    CheckpointError,
    ModelConfig,
    MorphoGuard,
    build_model,
    list_checkpoints,
    load_model_file,
    save_model,
    save_weights,
)
from mgwarp.robot import Robot
from mgwarp.skin import Skin

from .config import RESUMABLE_FIELDS, TrainConfig
from .distributed import all_reduce, barrier, current_world, rank_seed
from .metrics import plot_curves, write_metrics_csv
from .sources import batch_tensors, model_device, take_batches
from .step import build_optimizer, build_scheduler, host_floats

RUN_FORMAT = "mgwarp-train/1"


CHECKPOINT_FORMAT = "mgwarp-checkpoint/1"


def _file_digest(path: Path) -> dict[str, Any]:
    return {"bytes": path.stat().st_size, "sha256": sha256_file(path)}


def _rng_state(generator: torch.Generator, device: torch.device | None = None) -> dict[str, Any]:
    """Torch RNG states: CPU, every CUDA device (only ``device``'s, when given: one process of a distributed run),
    and the noise generator (sources carry their own seeds)."""
    if device is not None:
        cuda = [torch.cuda.get_rng_state(device)] if device.type == "cuda" else []
    else:
        cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []
    return {"torch": torch.get_rng_state(), "cuda": cuda, "noise": generator.get_state()}


def _set_rng_state(
    state: dict[str, Any], generator: torch.Generator, fallback_seed: int, device: torch.device | None = None
) -> None:
    """Restores :func:`_rng_state`; a single CUDA state goes to ``device`` when that is a CUDA device."""
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        if len(state["cuda"]) == 1 and device is not None and device.type == "cuda":
            torch.cuda.set_rng_state(state["cuda"][0], device)
        else:
            torch.cuda.set_rng_state_all(state["cuda"])
    try:
        generator.set_state(state["noise"])
    except RuntimeError:  # saved on another device type
        tqdm.write("mgwarp train: noise RNG saved on another device type; reseeding it", file=sys.stderr)
        generator.manual_seed(fallback_seed)


def save_checkpoint(
    run_dir: Path,
    model: MorphoGuard,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    generator: torch.Generator,
    meta: dict[str, Any],
    keep: int,
    rank_rng: list[dict[str, Any]] | None = None,
    skin: Skin | None = None,
) -> Path:
    """Writes ``checkpoints/epoch_NNNN`` atomically and prunes all but the newest ``keep``.

    Args:
        meta: JSON-serialisable progress (``epoch`` = completed epochs, ``step``, ``history``, ...).
        rank_rng: RNG states of every rank of a distributed run (saved as ``rng_ranks``; ``rng`` is rank 0's);
            None: this process's state.
        skin: The run's skin: its fingerprint goes into the model file's metadata (checked wherever it is loaded).
    """
    root = run_dir / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob(".epoch_*"):
        shutil.rmtree(stale, ignore_errors=True)
    final = root / f"epoch_{meta['epoch']:04d}"
    tmp = make_temp_dir(root, prefix=f".{final.name}.")
    try:
        save_model(model, tmp / "model.safetensors", skin)
        state = {"optimizer": host_floats(optimizer.state_dict()), "scheduler": host_floats(scheduler.state_dict())}
        state["rng"] = rank_rng[0] if rank_rng else _rng_state(generator)
        if rank_rng:
            state["rng_ranks"] = rank_rng
        torch.save(state, tmp / "state.pt")
        files = {name: _file_digest(tmp / name) for name in ("model.safetensors", "state.pt")}
        (tmp / "meta.json").write_text(json.dumps({"format": CHECKPOINT_FORMAT, **meta, "files": files}, indent=1))
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    for old in list_checkpoints(run_dir)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing {what}") from None
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable {what} ({exc}); the file is truncated or corrupt") from exc
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: {what} is not a JSON object")
    return data


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[MorphoGuard, dict, dict]:
    """Reads a checkpoint folder written by :func:`save_checkpoint`.

    Returns:
        ``(model, state, meta)``: the model (eval mode, on ``device``), the optimizer/scheduler/RNG state (tensors
        on the CPU) and the contents of meta.json.

    Raises:
        CheckpointError: A file is missing, truncated or corrupt (the message names it).
    """
    path = Path(path)
    meta = read_json(path / "meta.json", "checkpoint metadata")
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path / 'meta.json'}: format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT}")
    for name, expected in meta.get("files", {}).items():
        file = path / name
        if not file.is_file():
            raise CheckpointError(f"{file}: missing from the checkpoint")
        if file.stat().st_size != expected["bytes"] or _file_digest(file)["sha256"] != expected["sha256"]:
            raise CheckpointError(
                f"{file}: truncated or corrupt ({file.stat().st_size} bytes, expected {expected['bytes']} with "
                f"SHA-256 {expected['sha256'][:12]}...); delete {path} to resume from an older checkpoint"
            )
    model = load_model_file(path / "model.safetensors", device)
    try:
        state = torch.load(path / "state.pt", map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"{path / 'state.pt'}: unreadable training state ({type(exc).__name__}: {exc})") from exc
    return model, state, meta


def _run_record(config: TrainConfig, model_config: ModelConfig, robot: Robot, skin: Skin) -> dict[str, Any]:
    return {
        "format": RUN_FORMAT,
        "train": config.to_dict(),
        "model": model_config.to_dict(),
        "robot": {"name": robot.name, "fingerprint": robot.fingerprint(), "n_dof": robot.dof_count},
        "skin": {"n_points": skin.n_points, "spacing": skin.spacing, "seed": skin.seed},
    }


def _check_same_run(path: Path, saved: dict[str, Any], current: dict[str, Any]) -> None:
    """Raises CheckpointError listing every setting that differs between the saved run and this one."""
    diffs = []
    for section in ("train", "model", "robot", "skin"):
        old, new = saved.get(section, {}), current[section]
        for key in sorted(set(old) | set(new)):
            if section == "train" and key in (*RESUMABLE_FIELDS, "preset", "model"):
                continue  # the resolved model config is compared instead of preset/model
            if section == "train" and key == "epochs" and isinstance(old.get(key), int) and new[key] > old[key]:
                continue  # a run may be trained longer (the schedule then spans the new total: start_run says so)
            if old.get(key) != new.get(key):
                diffs.append(f"{section}.{key}: saved {old.get(key)!r}, now {new.get(key)!r}")
    if diffs:
        raise CheckpointError(f"{path}: cannot resume, the settings differ from the saved run: " + "; ".join(diffs))


@torch.no_grad()
def fit_normalizer(model: MorphoGuard, batches: list) -> None:
    """Fits ``model.normalizer`` on the given PairBatch-like batches (concatenated on the CPU).

    In a process group the statistics are those of the union of every rank's batches (per-channel count, sum and
    sum of squares in float64, all-reduced), the same on every rank.
    """
    cpu = torch.device("cpu")
    q0, dq, m0, dm = (torch.cat(t) for t in zip(*(batch_tensors(b, cpu) for b in batches), strict=True))
    if current_world()[1] == 1:
        model.normalizer.fit(m0, dm, dq)
        return
    parts = [(name, x.reshape(-1, x.shape[-1]).double()) for name, x in (("m0", m0), ("dm", dm), ("dq", dq))]
    moments = all_reduce(
        torch.cat([t for _, x in parts for t in (x.new_tensor([len(x)]), x.sum(0), x.square().sum(0))])
    )
    stats, offset = {}, 0
    for name, x in parts:
        c = x.shape[1]
        count, total, squares = moments[offset], moments[offset + 1 : offset + 1 + c], moments[offset + 1 + c :][:c]
        mean = total / count
        stats[f"{name}_mean"], stats[f"{name}_std"] = mean, (squares / count - mean.square()).clamp(min=0.0).sqrt()
        offset += 1 + 2 * c
    model.normalizer.set_stats(**stats)


def _reference_points(kin: Kinematics, robot: Robot) -> torch.Tensor:
    """MP positions at the neutral configuration, (N, 3) [m] (the gnn backbone's graph)."""
    return torch.as_tensor(kin.points(robot.neutral_q()))


@dataclasses.dataclass
class RunState:
    """What a checkpoint restores: model, optimiser, schedule, noise RNG and progress."""

    model: MorphoGuard
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    generator: torch.Generator
    epoch: int = 0
    step: int = 0
    history: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    best_val_loss: float | None = None
    checkpoint: Path | None = None
    #: A device copy of the weights of ``best_val_loss`` not yet in best.safetensors (written with the next
    #: checkpoint, so the file always matches a state a resumed run has passed through).
    best_weights: dict[str, torch.Tensor] | None = None
    #: The run's skin, whose fingerprint every model file of the run carries.
    skin: Skin | None = None


def start_run(
    config: TrainConfig,
    train_source: Iterable,
    kin: Kinematics,
    steps_per_epoch: int,
    resume: bool,
    rank: int = 0,
    world_size: int = 1,
) -> tuple[RunState, bool]:
    """A fresh run (seeded weights, fitted normaliser) or the newest checkpoint; returns (state, resumed).

    Every rank builds the same weights (and normaliser); rank 0 writes config.json and skin.npz. Rank r > 0 seeds
    its torch RNG (dropout) and noise RNG with :func:`rank_seed`; on resume each rank restores its own saved RNG
    states, or re-derives them from (seed, rank, step) when the checkpoint was written by another world size.
    """
    robot, skin = kin.robot, kin.skin
    device, run_dir = torch.device(config.device), Path(config.out_dir)
    model_config = config.model_config(skin.n_points, robot.dof_count)
    record = _run_record(config, model_config, robot, skin)
    checkpoints = list_checkpoints(run_dir)
    if checkpoints and not resume:
        raise ValueError(f"{run_dir} already holds a run; resume it (--resume) or choose another output directory")
    saved_epochs = None
    if resume and (run_dir / "config.json").exists():
        saved_record = read_json(run_dir / "config.json", "run config")
        _check_same_run(run_dir / "config.json", saved_record, record)
        saved_epochs = saved_record.get("train", {}).get("epochs")
    if resume and rank == 0:
        for tmp in remove_stale_temp_files(run_dir):  # a killed run's half-written loss.png, metrics.csv, ...
            tqdm.write(f"mgwarp train: removed {tmp}, left by a run that was stopped while writing it", file=sys.stderr)
    saved = None
    if resume and checkpoints:
        model, saved, meta = load_checkpoint(checkpoints[-1], device)
        if model.config != model_config:
            diffs = [k for k, v in model_config.to_dict().items() if model.config.to_dict()[k] != v]
            raise CheckpointError(f"{checkpoints[-1] / 'model.safetensors'}: model config differs in {diffs}")
        if meta["steps_per_epoch"] != steps_per_epoch:
            raise CheckpointError(
                f"{checkpoints[-1] / 'meta.json'}: the run has {meta['steps_per_epoch']} steps per epoch, the "
                f"training source now gives {steps_per_epoch}"
            )
    else:
        torch.manual_seed(config.seed)
        model = build_model(model_config, _reference_points(kin, robot)).to(device)
        fit_normalizer(model, take_batches(train_source, config.norm_batches, "training"))
        if rank:
            torch.manual_seed(rank_seed(config.seed, rank))
    if rank == 0:
        write_text_atomic(run_dir / "config.json", json.dumps(record, indent=1))
        skin.save(run_dir / "skin.npz")

    model.train()
    optimizer = build_optimizer(model, config)
    scheduler = build_scheduler(optimizer, config, config.epochs * steps_per_epoch)
    generator = torch.Generator(device=device).manual_seed(rank_seed(config.seed, rank))
    state = RunState(model, optimizer, scheduler, generator, skin=skin)
    if saved is not None:
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        ranks_rng = saved.get("rng_ranks") or [saved["rng"]]
        fallback = rank_seed(config.seed + meta["step"], rank)
        if len(ranks_rng) == world_size or rank == 0:
            mine = ranks_rng[rank] if len(ranks_rng) == world_size else saved["rng"]
            _set_rng_state(mine, generator, fallback, device)
        else:
            torch.manual_seed(fallback)
            generator.manual_seed(fallback)
        if rank == 0 and len(ranks_rng) != world_size:
            tqdm.write(
                f"mgwarp train: {checkpoints[-1]} was written by {len(ranks_rng)} process(es), this run has "
                f"{world_size}: ranks without a saved RNG state re-derive it from (seed, rank, step)",
                file=sys.stderr,
            )
        state.epoch, state.step, state.history = meta["epoch"], meta["step"], meta["history"]
        state.best_val_loss, state.checkpoint = meta["best_val_loss"], checkpoints[-1]
        if saved_epochs is not None and saved_epochs != config.epochs:  # trained longer: the schedule is rescaled
            for group, base, factor in zip(
                optimizer.param_groups, scheduler.base_lrs, scheduler.lr_lambdas, strict=True
            ):
                group["lr"] = base * factor(scheduler.last_epoch)
            scheduler._last_lr = [group["lr"] for group in optimizer.param_groups]
            if rank == 0:
                tqdm.write(
                    f"mgwarp train: {run_dir} was set up for {saved_epochs} epochs and resumes for {config.epochs}: "
                    f"the warm-up + cosine schedule now spans {config.epochs} epochs, so the learning rate goes on "
                    f"from {optimizer.param_groups[0]['lr']:.3g} at step {state.step} of the longer schedule",
                    file=sys.stderr,
                )
    return state, saved is not None


def save_run(
    run_dir: Path, state: RunState, steps_per_epoch: int, keep: int, rank: int = 0, world_size: int = 1
) -> None:
    """Checkpoint, metrics.csv and loss.png of the run so far, written by rank 0 with every rank's RNG state;
    the other ranks wait at a barrier until the files are complete."""
    meta = {
        "epoch": state.epoch,
        "step": state.step,
        "steps_per_epoch": steps_per_epoch,
        "world_size": world_size,
        "history": state.history,
        "best_val_loss": state.best_val_loss,
    }
    rank_rng = None
    if world_size > 1:
        rank_rng = [None] * world_size
        dist.all_gather_object(rank_rng, _rng_state(state.generator, model_device(state.model)))
    if rank == 0:
        if state.best_weights is not None:  # before the checkpoint: a resumed run re-trains to these weights
            best, config = state.best_weights, state.model.config
            atomic_write(run_dir / "best.safetensors", lambda tmp: save_weights(best, config, tmp, state.skin))
            state.best_weights = None
        state.checkpoint = save_checkpoint(
            run_dir, state.model, state.optimizer, state.scheduler, state.generator, meta, keep, rank_rng, state.skin
        )
        write_metrics_csv(run_dir / "metrics.csv", state.history)
        plot_curves(run_dir / "loss.png", state.history)
    else:
        state.checkpoint = run_dir / "checkpoints" / f"epoch_{state.epoch:04d}"
    if world_size > 1:
        barrier()
