"""The training loop: epochs of optimiser steps, validation after each, checkpoints, the time limit
(``stop_by``), and :func:`train`, which runs it all and writes the run directory."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from tqdm.auto import tqdm

from mgwarp.data.stream import InGraphBatch
from mgwarp.kinematics import Kinematics
from mgwarp.progress import Progress
from mgwarp.robot import Robot
from mgwarp.skin import Skin

from .config import TrainConfig
from .distributed import all_reduce, check_same_steps, current_world, per_rank_batch_size, wrap_ddp
from .metrics import epoch_line, eval_metrics, eval_sums, log_scalars, plot_curves, summary_writer, write_metrics_csv
from .runs import RunState, save_run, start_run
from .sources import batch_tensors, fresh_iter, has_len, model_device, take_batches
from .step import GraphedTrainStep, scheduled_lr, train_step


def _in_graph_batches(source: Any):
    """The ``InGraphBatches`` of a source that can make its batches inside the step's CUDA graph (mgwarp's own
    sources with ``set_epoch``, ``in_graph_batches`` and ``iter_in_graph``); None for any other source, and for
    one that cannot (a dataset with stored morphology)."""
    if not all(hasattr(source, name) for name in ("set_epoch", "in_graph_batches", "iter_in_graph")):
        return None
    try:
        return source.in_graph_batches()
    except (NotImplementedError, ValueError):
        return None


def _steps_per_epoch(source: Iterable, config: TrainConfig) -> int:
    if not has_len(source):
        if config.steps_per_epoch is None:
            raise ValueError("the training source has no len() (infinite): set steps_per_epoch")
        return config.steps_per_epoch
    n = len(source)
    if n == 0:
        raise ValueError("the training source is empty")
    if config.steps_per_epoch is not None and config.steps_per_epoch > n:
        raise ValueError(f"steps_per_epoch={config.steps_per_epoch} exceeds the {n} batches of the training source")
    return config.steps_per_epoch or n


def _train_epoch(
    state: RunState,
    batches: Iterator,
    steps: int,
    config: TrainConfig,
    loss_fn: Callable,
    progress: bool,
    world_size: int = 1,
    step_fn: Callable[..., dict[str, torch.Tensor]] | None = None,
    graph_batches: Any = None,
) -> dict[str, Any]:
    """Up to ``steps`` optimiser steps on ``batches``; returns the epoch's metrics row without validation.

    ``step_fn(m0, dm, dq)``: the optimiser step (a :class:`GraphedTrainStep`); None: :func:`train_step` with
    ``loss_fn``. ``InGraphBatch`` markers among the batches are steps on the next batch of ``graph_batches``
    (``step_fn.step_in_graph``). With several ranks, the losses and samples are summed over the ranks (the row
    is that of the global batches).
    """
    model, device = state.model, model_device(state.model)
    amp = config.amp and device.type == "cuda"
    params = [p for p in model.parameters() if p.requires_grad]
    if step_fn is None:

        def step_fn(m0, dm, dq):
            return train_step(loss_fn, state.optimizer, m0, dm, dq, state.generator, amp, config.grad_clip, params)

    model.train()
    sums = torch.zeros(3, dtype=torch.float64, device=device)
    samples, done, data_time, lr = 0, 0, 0.0, scheduled_lr(state.scheduler)
    desc = f"epoch {state.epoch + 1}/{config.epochs}"
    # a step bar on a terminal, else a line with the ETA at least every ~10 s; the epoch lines are written anyway
    bar = Progress(steps, desc, unit="step", enabled=progress, leave=False)
    t_epoch = time.perf_counter()
    for _ in range(steps):
        t_data = time.perf_counter()
        batch = next(batches, None)
        if batch is None:
            break
        if isinstance(batch, InGraphBatch):
            size = batch.size
            data_time += time.perf_counter() - t_data
            lr = scheduled_lr(state.scheduler)
            losses = step_fn.step_in_graph(graph_batches)
        else:
            q0, dq, m0, dm = batch_tensors(batch, device)
            size = q0.shape[0]
            data_time += time.perf_counter() - t_data
            lr = scheduled_lr(state.scheduler)
            losses = step_fn(m0, dm, dq)
        state.scheduler.step()
        sums += torch.stack([losses["loss"], losses["loss_m"], losses["loss_g"]]).double() * size
        samples, done, state.step = samples + size, done + 1, state.step + 1
        bar.update()
        if done % 20 == 0:
            bar.set_postfix(loss=f"{float(losses['loss']):.4g}")
    bar.close()
    if done == 0:
        raise ValueError(f"the training source yielded no batches in epoch {state.epoch + 1}")
    totals = torch.cat([sums, sums.new_tensor([samples])])
    if world_size > 1:
        totals = all_reduce(totals)
    loss, loss_m, loss_g = (totals[:3] / totals[3]).tolist()
    samples = int(totals[3])
    if not math.isfinite(loss):
        raise ValueError(f"training diverged: non-finite loss in epoch {state.epoch + 1} (lower lr or set grad_clip)")
    elapsed = time.perf_counter() - t_epoch
    return {
        "epoch": state.epoch + 1,
        "step": state.step,
        "lr": lr,
        "train_loss": loss,
        "train_loss_m": loss_m,
        "train_loss_g": loss_g,
        "val_loss": None,
        "val_joint_err_deg": None,
        "val_morph_err_mm": None,
        "epoch_time_s": elapsed,
        "samples_per_s": samples / elapsed,
        "data_frac": data_time / elapsed,
    }


def train(
    config: TrainConfig,
    train_source: Iterable,
    val_source: Iterable | None,
    robot: Robot,
    skin: Skin,
    resume: bool = False,
) -> dict[str, Any]:
    """Trains a MorphoGuard model and writes the run directory ``config.out_dir``.

    Validation reads the first ``config.val_batches`` batches of ``val_source`` after every epoch; an infinite
    validation source is read once, at the start, so that every epoch sees the same batches.

    Distributed (called inside :func:`init_distributed`, or any initialised process group): ``train_source`` is this
    rank's share -- the k-th batches of all ranks together form global step k (``DatasetPairs``/``OnTheFlyPairs``
    with ``rank``/``world_size``, per-rank batch ``config.batch_size / world_size``); every rank must give the same
    number of steps. ``val_source`` is the same on every rank (global batches); rank r evaluates batches r, r + N,
    ... and the sums are all-reduced. The model is trained through ``DistributedDataParallel`` (gradients averaged
    over the ranks); rank 0 alone writes files, logs and progress bars. Every rank returns the same losses and
    metrics (the timing columns are each rank's own).

    Args:
        config: Run settings.
        train_source: PairBatch-like batches for training (see the module docstring).
        val_source: Batches for the validation metrics (None: none; the val columns stay empty).
        robot: The robot the data belongs to (FK of the morphology error, sizes, run record).
        skin: Its skin.
        resume: Continue from the newest checkpoint of ``config.out_dir``; a fresh run when there is none.

    Returns:
        ``{"run_dir", "epochs", "steps", "history", "final", "best_val_loss", "checkpoint", "stopped"}``
        (``stopped``: ended early by ``config.stop_by``, resumable); ``history`` holds one
        dict per epoch with the :data:`METRIC_COLUMNS` (losses in normalised units, errors in deg and mm; ``lr`` is
        the rate of the epoch's last step, ``data_frac`` the share of the epoch spent waiting for batches; with
        batches made inside the step's CUDA graph, only their host part: markers and on-the-fly rounds).

    Raises:
        ValueError: Invalid settings or data, an existing run without ``resume``, or (CheckpointError) an unreadable
            or mismatching checkpoint.
    """
    before = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = before or (config.cudnn_benchmark and torch.device(config.device).type == "cuda")
    try:
        return _train(config, train_source, val_source, robot, skin, resume)
    finally:
        torch.backends.cudnn.benchmark = before


def _train(
    config: TrainConfig,
    train_source: Iterable,
    val_source: Iterable | None,
    robot: Robot,
    skin: Skin,
    resume: bool,
) -> dict[str, Any]:
    """The body of :func:`train`, which sets cuDNN's benchmark mode around it."""
    device, run_dir = torch.device(config.device), Path(config.out_dir)
    rank, world_size = current_world()
    main = rank == 0
    if world_size > 1:
        per_rank_batch_size(config.batch_size, world_size)
    kin = Kinematics(robot, skin, device=str(device) if device.type == "cuda" else "cpu")
    steps_per_epoch = _steps_per_epoch(train_source, config)
    if world_size > 1:
        check_same_steps(steps_per_epoch)
    total_steps = config.epochs * steps_per_epoch
    if main and config.warmup_steps > 0 and total_steps <= config.warmup_steps + 1:
        tqdm.write(
            f"mgwarp train: the warm-up ({config.warmup_steps} steps) covers the whole run ({total_steps} steps): "
            "the learning rate never decays; lower --warmup-steps or train longer",
            file=sys.stderr,
        )
    state, resumed = start_run(config, train_source, kin, steps_per_epoch, resume, rank, world_size)
    if world_size > 1:
        ddp = wrap_ddp(state.model, main)
        loss_fn = torch.compile(ddp) if config.compile else ddp
    else:
        loss_fn = torch.compile(state.model.loss) if config.compile else state.model.loss
    step_fn, graph_batches = None, None
    if config.cuda_graph and device.type == "cuda" and world_size == 1:  # a compiled loss is captured too
        trainable = [p for p in state.model.parameters() if p.requires_grad]
        step_fn = GraphedTrainStep(loss_fn, state.optimizer, state.generator, config.amp, config.grad_clip, trainable)
        graph_batches = _in_graph_batches(train_source)
    per_epoch = has_len(train_source) or hasattr(train_source, "set_epoch")
    if hasattr(train_source, "batches_per_epoch"):  # OnTheFlyPairs: make the next epoch's first round in time
        train_source.batches_per_epoch = steps_per_epoch
    if resumed and not per_epoch and main:
        tqdm.write("mgwarp train: the training source has no set_epoch(); the resumed run reads a new stream")
    stream = None if per_epoch else iter(train_source)
    fixed_val = None
    if val_source is not None and not has_len(val_source):
        fixed_val = take_batches(val_source, config.val_batches, "validation")
    writer = summary_writer(run_dir, purge_step=state.step if resumed else None) if main else None
    progress = config.progress and main

    stopped = False
    while state.epoch < config.epochs:
        epoch_start = time.time()
        if graph_batches is not None:
            train_source.set_epoch(state.epoch)
            batches = train_source.iter_in_graph(graph_batches)
        else:
            batches = fresh_iter(train_source, state.epoch) if per_epoch else stream
        row = _train_epoch(
            state, batches, steps_per_epoch, config, loss_fn, progress, world_size, step_fn, graph_batches
        )
        if val_source is not None:
            val_batches = fixed_val or take_batches(val_source, config.val_batches, "validation")
            sums = eval_sums(state.model, kin, val_batches[rank::world_size])
            val = eval_metrics(all_reduce(sums) if world_size > 1 else sums)
            row.update(
                val_loss=val["loss"], val_joint_err_deg=val["joint_err_deg"], val_morph_err_mm=val["morph_err_mm"]
            )
            if state.best_val_loss is None or val["loss"] < state.best_val_loss:
                state.best_val_loss = val["loss"]
                if main:
                    state.best_weights = {k: v.detach().clone() for k, v in state.model.state_dict().items()}
        state.epoch += 1
        state.history.append(row)
        if writer is not None:
            log_scalars(writer, row)
        if progress:
            tqdm.write(epoch_line(row, config.epochs))
        saved = state.epoch % config.checkpoint_every == 0 or state.epoch == config.epochs
        if saved:
            save_run(run_dir, state, steps_per_epoch, config.keep_checkpoints, rank, world_size)
        if config.stop_by is not None and state.epoch < config.epochs:
            now = time.time()
            flag = [now + (now - epoch_start) > config.stop_by]
            if world_size > 1:  # rank 0's clock decides for every rank
                dist.broadcast_object_list(flag, src=0)
            if flag[0]:
                if not saved:
                    save_run(run_dir, state, steps_per_epoch, config.keep_checkpoints, rank, world_size)
                if main:
                    tqdm.write(
                        f"mgwarp train: stopped after epoch {state.epoch}/{config.epochs}: another epoch would end "
                        "past the time limit (stop_by); resume to continue",
                        file=sys.stderr,
                    )
                stopped = True
                break
    if writer is not None:
        writer.close()
    if main and state.history and not (run_dir / "metrics.csv").is_file():  # a finished run resumed without them
        write_metrics_csv(run_dir / "metrics.csv", state.history)
        plot_curves(run_dir / "loss.png", state.history)
    state.model.eval()
    return {
        "run_dir": str(run_dir),
        "epochs": len(state.history),
        "steps": state.step,
        "history": state.history,
        "final": state.history[-1] if state.history else None,
        "best_val_loss": state.best_val_loss,
        "checkpoint": str(state.checkpoint) if state.checkpoint else None,
        "stopped": stopped,
    }
