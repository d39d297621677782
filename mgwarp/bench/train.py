"""Benchmark MorphoGuard training throughput and inference latency for each scale preset.

Training: samples/s of full optimiser steps (forward, backward, gradient clipping, AdamW; bf16 autocast on CUDA,
as ``mgwarp train`` runs them), and with ``--source fk`` or ``--source onthefly`` the share of each step spent
producing the batch (``fk``: Warp FK of random start/goal configurations; ``onthefly``: ``OnTheFlyPairs`` IK
traversals; the batch producers are :mod:`mgwarp.bench.batches`). Inference: latency of one batch of 64
(normalise -> network -> denormalise, no input checks), eager fp32 and, on CUDA, bf16 autocast, CUDA graph and
CUDA graph + bf16; the median of ``--repeats`` synchronised calls. The paper's RTX-4090 latencies are printed beside.

    python tools/bench_train.py [--device cuda:0] [--presets small_5m medium_25m] [--source fk] [--quick]
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable

import torch

from mgwarp.bench import util
from mgwarp.bench.batches import Batch, bench_data, make_source, timed_pulls
from mgwarp.model import build_model, count_parameters, get_preset
from mgwarp.train import (
    ON_THE_FLY_STEPS_PER_EPOCH,
    GraphedTrainStep,
    TrainConfig,
    build_optimizer,
    train_step,
)

#: Inference latency reported by the paper on an RTX 4090 [ms] (min, max).
PAPER_LATENCY_MS = {
    "small_5m": (0.8, 1.2),
    "medium_10m": (1.2, 1.5),
    "medium_25m": (4.5, 6.5),
    "large_50m": (7.5, 10.5),
    "large_100m": (18.0, 25.0),
    "xlarge_200m": (35.0, 50.0),
}
LATENCY_BATCH = 64


def _median_ms(fn: Callable[[], object], device: torch.device, warmup: int, repeats: int) -> float:
    """Median latency of one call [ms]: torch CUDA events around each call (synchronised wall clock on CPU)."""
    return util.measure(fn, str(device), clock="torch", warmup=warmup, repeats=repeats, inner=1).ms


def _graph(fn: Callable[[], torch.Tensor]) -> Callable[[], None]:
    """Captures ``fn`` (static inputs) in a CUDA graph; returns its replay."""
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(3):
            fn()
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        fn()
    return graph.replay


def bench_latency(model, m0: torch.Tensor, dm: torch.Tensor, warmup: int, repeats: int) -> dict[str, float]:
    """Inference latency [ms] of one batch: eager fp32, and on CUDA bf16, CUDA graph and CUDA graph + bf16."""
    device, norm = m0.device, model.normalizer

    def forward() -> torch.Tensor:
        return norm.denormalize_dq(model.predict_normalized(norm.normalize_m0(m0), norm.normalize_dm(dm)))

    def forward_bf16() -> torch.Tensor:
        with torch.autocast("cuda", dtype=torch.bfloat16, cache_enabled=False):
            return forward()

    out = {}
    with torch.no_grad():
        out["eager fp32"] = _median_ms(forward, device, warmup, repeats)
        if device.type == "cuda":
            out["bf16"] = _median_ms(forward_bf16, device, warmup, repeats)
            out["CUDA graph"] = _median_ms(_graph(forward), device, warmup, repeats)
            out["graph + bf16"] = _median_ms(_graph(forward_bf16), device, warmup, repeats)
    return out


def _step_fn(model, graphed: bool = False, compiled: bool = False) -> Callable[[Batch], None]:
    """One optimiser step on a batch, as ``mgwarp train`` runs it (bf16 autocast on CUDA, clipping, AdamW);
    ``graphed``: replayed from a CUDA graph after a few eager steps (``GraphedTrainStep``, ``mgwarp train``'s
    default on CUDA); ``compiled``: the loss under ``torch.compile`` (``mgwarp train --compile``)."""
    device = model.normalizer.dq_mean.device
    config = TrainConfig(preset=None)
    optimizer = build_optimizer(model, config)
    params = list(model.parameters())
    amp = device.type == "cuda"
    model.train()
    loss_fn = torch.compile(model.loss) if compiled else model.loss
    if graphed:
        graph_step = GraphedTrainStep(loss_fn, optimizer, amp=amp, grad_clip=config.grad_clip, params=params)

        def step(batch: Batch) -> None:
            graph_step(*batch)

        step.graphed = graph_step
        return step

    def step(batch: Batch) -> None:
        m0, dm, dq = batch
        train_step(loss_fn, optimizer, m0, dm, dq, amp=amp, grad_clip=config.grad_clip, params=params)

    return step


def bench_training(
    model, batch: Batch, warmup: int, steps: int, graphed: bool = False, compiled: bool = False
) -> float:
    """Training samples/s of optimiser steps on one resident batch (no batch production); ``compiled``: the loss
    under ``torch.compile``, compiled in the warm-up steps."""
    device = model.normalizer.dq_mean.device
    step = _step_fn(model, graphed, compiled)
    if graphed:  # the eager warm-up steps and the capture stay out of the timed steps
        warmup = max(warmup, step.graphed.warmup + 1)
    seconds = _median_ms(lambda: step(batch), device, warmup, steps) / 1000.0
    _check_graphed(step)
    return len(batch[0]) / seconds


def _check_graphed(step) -> None:
    graph_step = getattr(step, "graphed", None)
    if graph_step is not None and graph_step.failure is not None:
        raise RuntimeError(f"the CUDA-graph training step fell back to eager steps: {graph_step.failure}")


def bench_pipeline(model, next_batch: Callable[[], Batch], warmup: int, steps: int, graphed: bool = False):
    """Training samples/s of steps that each pull a fresh batch first: the mean of ``steps`` steps (on the fly: a
    whole round's mean, see :func:`~mgwarp.bench.batches.timed_pulls`), synchronised wall clock. Returns
    ``(samples/s, steps timed)``."""
    device = model.normalizer.dq_mean.device
    step = _step_fn(model, graphed)
    for _ in range(max(warmup, step.graphed.warmup + 1) if graphed else warmup):
        step(next_batch())
    sizes = []

    def work(batch: Batch) -> None:
        sizes.append(len(batch[0]))
        step(batch)

    seconds, n = timed_pulls(next_batch, work, device, steps)
    _check_graphed(step)
    return sizes[-1] / seconds, n


def bench_in_graph(model, source, warmup: int, steps: int, epoch_steps: int = ON_THE_FLY_STEPS_PER_EPOCH):
    """Training samples/s of graphed steps that make their own batch inside the graph
    (``GraphedTrainStep.step_in_graph`` on ``source.in_graph_batches()``), as ``mgwarp train`` runs a CUDA-graph
    step on mgwarp's sources. From a dataset: the mean of ``steps`` steps; an epoch's partial last batch runs
    eagerly, as in training. On the fly, in epochs of ``epoch_steps`` steps as ``mgwarp train`` reads the source
    (``set_epoch`` and a fresh stream per epoch, ``batches_per_epoch`` set): the mean over the whole second
    epoch, which pays for its rounds either at its start or, prefetched, during the first. Returns
    ``(samples/s, steps timed)``."""
    device = model.normalizer.dq_mean.device
    step = _step_fn(model, graphed=True)
    graph_step, graph_batches = step.graphed, source.in_graph_batches()
    sizes = []

    def work(item) -> None:
        if hasattr(item, "q0"):
            sizes.append(len(item.q0))
            graph_step(item.m0, item.dm, item.dq)
        else:
            sizes.append(item.size)
            graph_step.step_in_graph(graph_batches)

    if hasattr(source, "next_round"):
        source.batches_per_epoch = epoch_steps
        for epoch in (0, 1):  # the first epoch holds the warm-up and the capture
            source.set_epoch(epoch)
            items = source.iter_in_graph(graph_batches)
            if epoch == 1:
                util.synchronize(str(device))
                t0 = time.perf_counter()
            for _ in range(epoch_steps):
                work(next(items))
        util.synchronize(str(device))
        seconds, n = (time.perf_counter() - t0) / epoch_steps, epoch_steps
    else:
        epoch = [0]

        def items():
            while True:
                source.set_epoch(epoch[0])
                yield from source.iter_in_graph(graph_batches)
                epoch[0] += 1

        stream = items()
        for _ in range(max(warmup, graph_step.warmup + 1)):
            work(next(stream))
        seconds, n = timed_pulls(lambda: next(stream), work, device, steps)
    _check_graphed(step)
    if device.type == "cuda" and graph_step.replays == 0:
        raise RuntimeError("the in-graph training step never replayed its graph")
    return max(sizes) / seconds, n


def _build(name: str, n_points: int, n_dof: int, dev: torch.device):
    config = get_preset(name, n_points, n_dof)
    torch.manual_seed(0)
    reference = torch.rand(n_points, 3) if config.backbone == "gnn" else None
    return build_model(config, reference).to(dev)


def _release(dev: torch.device) -> None:
    gc.collect()
    if dev.type == "cuda":
        torch.cuda.empty_cache()


def run_train(
    presets: list[str],
    device: str,
    source: str = "onthefly",
    train_batch: int = 256,
    steps: int = 10,
    spacing: float = 0.025,
    data_batches: int = 50,
    traversals: int | None = None,
    dataset_pairs: int = 200_000,
) -> list[dict]:
    """Training with and without the Warp batch pipeline, one row per preset.

    ``resident_samples_per_s``: steps on one resident batch made by the pipeline (pre-made tensors: no batch
    production; median step, CUDA events). ``pipeline_samples_per_s``: each step pulls a fresh batch from
    ``source`` first (mean over ``steps`` steps, or a whole on-the-fly round's mean, synchronised wall clock).
    ``batch_share`` = t_batch / (t_batch + t_step), t_batch the mean production time of a batch (``data_batches``
    pulls; on the fly a whole round's mean); ``pipeline_share`` = 1 - pipeline / resident rate (the end-to-end cost).
    ``traversals``: on-the-fly traversals per round (default ``OnTheFlyPairs``'s, as ``mgwarp train`` uses).
    On CUDA with the ``onthefly`` and ``dataset`` sources, ``in_graph_samples_per_s``: graphed steps that make
    their own batch inside the graph (:func:`bench_in_graph`, what ``mgwarp train`` runs there), and
    ``in_graph_share`` = 1 - in-graph / resident rate.
    """
    dev = torch.device(device)
    next_batch, n_points, n_dof = make_source(
        source, train_batch, dev, spacing, traversals=traversals, dataset_pairs=dataset_pairs
    )
    batch = next_batch()
    util.log(f"train: batch production from {source}, {data_batches} batches of {train_batch}")
    data_s = bench_data(next_batch, dev, data_batches)
    rows = []
    for name in presets:
        util.log(f"train: {name}, batch {train_batch}, {steps} steps")
        model = _build(name, n_points, n_dof, dev)
        warmup = max(1, steps // 3)
        row = {"preset": name, "params_m": count_parameters(model) / 1e6, "device": str(dev), "source": source}
        row.update(train_batch=train_batch, n_points=n_points, steps=steps, data_batches=data_batches)
        row["round_traversals"] = traversals
        row["precision"] = "bf16 autocast" if dev.type == "cuda" else "fp32"
        graphed = dev.type == "cuda" and TrainConfig().cuda_graph  # the step mgwarp train runs by default
        row["step_kind"] = "CUDA graph" if graphed else "eager"
        row["eager_samples_per_s"] = bench_training(model, batch, warmup=warmup, steps=steps)
        row["graph_samples_per_s"] = None
        if dev.type == "cuda":
            del model
            _release(dev)
            model = _build(name, n_points, n_dof, dev)
            row["graph_samples_per_s"] = bench_training(model, batch, warmup, steps, graphed=True)
        row["resident_samples_per_s"] = row["graph_samples_per_s"] if graphed else row["eager_samples_per_s"]
        g = row["graph_samples_per_s"]
        row["graph_speedup"] = None if g is None else g / row["eager_samples_per_s"]
        row["pipeline_samples_per_s"], row["pipeline_steps"] = bench_pipeline(model, next_batch, warmup, steps, graphed)
        row["in_graph_samples_per_s"] = row["in_graph_share"] = None
        row["in_graph_no_prefetch_samples_per_s"] = row["in_graph_no_prefetch_share"] = None
        if graphed and hasattr(next_batch, "pairs"):
            del model
            _release(dev)
            model = _build(name, n_points, n_dof, dev)
            row["in_graph_samples_per_s"], _ = bench_in_graph(model, next_batch.pairs, warmup, steps)
            row["in_graph_share"] = 1.0 - row["in_graph_samples_per_s"] / row["resident_samples_per_s"]
            if getattr(next_batch.pairs, "prefetch", False):  # side by side: each round made between the steps
                del model
                _release(dev)
                model = _build(name, n_points, n_dof, dev)
                next_batch.pairs.prefetch = False
                try:
                    rate, _ = bench_in_graph(model, next_batch.pairs, warmup, steps)
                finally:
                    next_batch.pairs.prefetch = True
                row["in_graph_no_prefetch_samples_per_s"] = rate
                row["in_graph_no_prefetch_share"] = 1.0 - rate / row["resident_samples_per_s"]
        step_s = train_batch / row["resident_samples_per_s"]
        row["step_ms"], row["batch_ms"] = 1000.0 * step_s, 1000.0 * data_s
        row["batch_share"] = data_s / (data_s + step_s)
        row["pipeline_share"] = 1.0 - row["pipeline_samples_per_s"] / row["resident_samples_per_s"]
        rows.append(row)
        del model
        _release(dev)
    return rows


def _percent(share: float | None) -> float | None:
    return None if share is None else 100.0 * share


def format_train_table(rows: list[dict]) -> str:
    """Markdown table of :func:`run_train` rows."""
    head = ["preset", "source", "params [M]", "precision", "batch", "step", "eager samples/s", "graph samples/s"]
    head += ["graph/eager", "pipeline samples/s", "step [ms]", "batch [ms]", "batch share", "pipeline share"]
    head += ["in-graph samples/s", "in-graph share", "in-graph, no prefetch: samples/s", "share"]

    def maybe(value, fmt: str) -> str:
        return "—" if value is None else fmt.format(value)

    body = [
        [
            r["preset"],
            r["source"],
            f"{r['params_m']:.1f}",
            r["precision"],
            r["train_batch"],
            r["step_kind"],
            f"{r['eager_samples_per_s']:.0f}",
            "—" if r["graph_samples_per_s"] is None else f"{r['graph_samples_per_s']:.0f}",
            "—" if r["graph_speedup"] is None else f"{r['graph_speedup']:.2f}x",
            f"{r['pipeline_samples_per_s']:.0f}",
            f"{r['step_ms']:.2f}",
            f"{r['batch_ms']:.2f}",
            f"{100 * r['batch_share']:.1f}%",
            f"{100 * r['pipeline_share']:.1f}%",
            maybe(r.get("in_graph_samples_per_s"), "{:.0f}"),
            maybe(_percent(r.get("in_graph_share")), "{:.1f}%"),
            maybe(r.get("in_graph_no_prefetch_samples_per_s"), "{:.0f}"),
            maybe(_percent(r.get("in_graph_no_prefetch_share")), "{:.1f}%"),
        ]
        for r in rows
    ]
    note = (
        f"\n{rows[0]['device']}, N = {rows[0]['n_points']} MPs. Step: how "
        "mgwarp train runs a step by default, used for step [ms], the pipeline and the shares; eager and graph "
        "samples/s: the step launched op by op and replayed from a CUDA graph (GPU only), each on one "
        "pre-made batch (median, CUDA events on GPU); pipeline: each step pulls a fresh batch first "
        "(synchronised wall clock; on the fly the mean over a whole round, the second of a fresh stream, so that a "
        "round made ahead of time during the first is counted); batch share = t_batch / (t_batch + "
        f"t_step), t_batch from {rows[0]['data_batches']} pulls (on the fly a whole round); pipeline share = "
        "1 - pipeline / step rate. In-graph (CUDA, mgwarp's sources): graphed steps that make their own batch "
        "inside the graph, as mgwarp train runs them there; from a dataset timed as the pipeline, on the fly in "
        f"mgwarp train's epochs of {ON_THE_FLY_STEPS_PER_EPOCH} steps (a fresh stream each, the second epoch timed "
        "whole); in-graph share = 1 - in-graph / step rate; on the fly with the next round made during the current "
        "one (prefetch, the CUDA default) and, beside it, with each round made between two steps."
    )
    return util.markdown_table(head, body, ["l", "l", "r", "l", "r", "l"] + ["r"] * 12) + note


def run_infer(presets: list[str], device: str, repeats: int = 50, spacing: float = 0.025) -> list[dict]:
    """Inference latency at batch 64 for each preset (see :func:`bench_latency`), on real FK morphologies."""
    dev = torch.device(device)
    next_batch, n_points, n_dof = make_source("fk", LATENCY_BATCH, dev, spacing)
    m0, dm, _ = next_batch()
    rows = []
    for name in presets:
        util.log(f"infer: {name}, batch {LATENCY_BATCH}, {repeats} calls per variant")
        model = _build(name, n_points, n_dof, dev).eval()
        row = {"preset": name, "params_m": count_parameters(model) / 1e6, "device": str(dev), "batch": LATENCY_BATCH}
        row["n_points"], row["repeats"] = n_points, repeats
        row["latency_ms"] = bench_latency(model, m0, dm, warmup=max(3, repeats // 5), repeats=repeats)
        row["paper_rtx4090_ms"] = PAPER_LATENCY_MS.get(name)
        rows.append(row)
        del model
        _release(dev)
    return rows


def format_infer_table(rows: list[dict]) -> str:
    """Markdown table of :func:`run_infer` rows with the paper's RTX-4090 latency range."""
    variants = list(rows[0]["latency_ms"])
    head = ["preset", "params [M]"] + [f"{v} [ms]" for v in variants] + ["paper RTX 4090 [ms]"]
    body = []
    for r in rows:
        low, high = PAPER_LATENCY_MS.get(r["preset"], (None, None))
        cells = [r["preset"], f"{r['params_m']:.1f}"] + [f"{r['latency_ms'][v]:.3f}" for v in variants]
        body.append(cells + ["-" if low is None else f"{low}-{high}"])
    note = (
        f"\n{rows[0]['device']}, N = {rows[0]['n_points']} MPs, batch {LATENCY_BATCH}: median of {rows[0]['repeats']} "
        "calls (normalise -> network -> denormalise), each timed alone (CUDA events on GPU)."
    )
    return util.markdown_table(head, body) + note


def run(
    presets: list[str],
    device: str,
    source: str,
    train_batch: int,
    steps: int,
    repeats: int,
    spacing: float,
    data_batches: int,
) -> list[dict]:
    """One row per preset: parameters, training samples/s, batch share of the step time and latencies."""
    dev = torch.device(device)
    next_batch, n_points, n_dof = make_source(source, train_batch, dev, spacing)
    batch = next_batch()
    data_s = bench_data(next_batch, dev, data_batches) if source != "synthetic" else None
    reps = -(-LATENCY_BATCH // len(batch[0]))
    m0, dm = (x.repeat(reps, 1, 1)[:LATENCY_BATCH].contiguous() for x in batch[:2])
    rows = []
    for name in presets:
        model = _build(name, n_points, n_dof, dev)
        row = {"preset": name, "params_m": count_parameters(model) / 1e6, "device": str(dev), "source": source}
        row["train_batch"], row["n_points"], row["data_batches"] = train_batch, n_points, data_batches
        row["train_samples_per_s"] = bench_training(model, batch, warmup=max(1, steps // 3), steps=steps)
        if data_s is not None:
            step_s = train_batch / row["train_samples_per_s"]
            row["batch_ms"], row["batch_share"] = 1000.0 * data_s, data_s / (data_s + step_s)
        model.eval()
        row["latency_ms"] = bench_latency(model, m0, dm, warmup=max(1, repeats // 5), repeats=repeats)
        rows.append(row)
        del model
        _release(dev)
    return rows


def format_table(rows: list[dict]) -> str:
    """Markdown table of :func:`run` rows with the paper's RTX-4090 latency range."""
    variants = list(rows[0]["latency_ms"])
    precision = "bf16" if rows[0]["device"].startswith("cuda") else "fp32"
    share = "batch_share" in rows[0]
    head = ["preset", "params [M]", f"train samples/s (B={rows[0]['train_batch']}, {precision})"]
    head += ["batch share of step"] * share + [f"{v} [ms]" for v in variants] + ["paper RTX 4090 [ms]"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for r in rows:
        low, high = PAPER_LATENCY_MS.get(r["preset"], (None, None))
        cells = [r["preset"], f"{r['params_m']:.1f}", f"{r['train_samples_per_s']:.0f}"]
        cells += [f"{100 * r['batch_share']:.0f}%"] if share else []
        cells += [f"{r['latency_ms'][v]:.2f}" for v in variants]
        cells.append("-" if low is None else f"{low}-{high}")
        lines.append("| " + " | ".join(cells) + " |")
    r = rows[0]
    note = f"\n{r['device']}, N = {r['n_points']} MPs. Latency at batch {LATENCY_BATCH}: median of synchronised calls "
    note += "(normalise -> network -> denormalise). Training: median optimiser step on a resident batch"
    if share:
        note += f"; batch share = t_batch / (t_batch + t_step), t_batch = {r['batch_ms']:.2f} ms per batch from "
        note += f"{r['source']}, mean of {r['data_batches']} batches"
    lines.append(note + ".")
    return "\n".join(lines)
