"""Training step time of the backbone study's models at full size, before and after their faster paths.

Each backbone preset of ``mgwarp sweep backbone`` (``mlp_1_5m``, ``cnn_resnet18``, ``transformer_6x512``,
``gnn_gat4x128``) runs optimiser steps on one resident random batch as the sweep trains them (bf16 autocast on
CUDA, eager float32 on the CPU): median step time, samples/s, peak memory (CUDA), the time of the sweep's 20,000
steps per run and of its 3 seeds (training steps only), and beside it the FLOP-bound time: the step's FLOPs
(``mgwarp.model.profiling.training_step_flops``: forward and backward, noise head included) over the device's
dense bf16 peak (:data:`PEAK_BF16_TFLOPS`, by name). Every path a backbone still has is timed in the same
process (:data:`VARIANTS`; the last of each backbone is the one the sweep trains now, the others what it ran
before):

- every Transformer and GNN path before 2026-12-25's second pass sums the two encoders' outputs, every later one
  forms z as one product (``AdditiveFusion.fused``);
- CNN: the upsampling by ``F.interpolate`` (the path of the H100's 130 ms steps) and by the interpolation
  matrix; Conv1d on (B, C, L) tensors and (the default) 2-D convolutions on channels-last tensors; on CUDA,
  each matrix path also with ``torch.backends.cudnn.benchmark`` on (``sweep.py --cudnn-benchmark``);
- Transformer: the tokens expanded by ``repeat_interleave`` and by broadcasting, q/k/v permuted out of the qkv
  projection, the padding copied in float32 and the noise MSE on the expanded points (the paths before
  2026-12-25's second pass); and (the default) q/k/v unbound (``TransformerBlock.split``), the padding in the
  compute dtype and the noise MSE on the tokens (``TransformerBackbone.pad_in_compute_dtype``, ``mse_by``);
- GNN: the neighbours gathered in float32 and in the compute dtype, with the gather's backward an atomic
  index-add; no gathered tensor in the forward pass (``embedding_bag`` weighted sums); gathered in the compute
  dtype with the backward summed over the graph's reverse table; the sums as block-diagonal batched products of
  groups of 8 nodes (``GATLayer.aggregate = "grouped"``); and (the default) as products of the neighbour unions
  of groups of 16 nodes in Z-order (``"union"``, ``GATLayer.union_group``; groups of 8 and 32 beside it), the
  scores' product padded to 64 columns (``GATLayer.score_columns``; 8, the unpadded product, beside it).

On CUDA every path runs CUDA-graph steps (as the sweep does), and each default also eager steps. The defaults
are timed first, then (``--profile``) each default's eager step runs under ``torch.profiler`` (the kernels that
take most of its time), then the older paths and the eager steps. With ``--budget S`` a row that would start
after S seconds is skipped and listed as such, so a call's limit keeps the rows that matter most; the report
files are rewritten after every row.

    python tools/bench_backbones.py [--device cuda:0] [--backbones cnn transformer] [--steps 20]
    python tools/bench_backbones.py --profile --markdown bb.md --json bb.json   # the GPU call: one md, one json
    python tools/bench_backbones.py --quick --device cpu        # a CPU smoke run: batch 4, 256 MPs
"""

from __future__ import annotations

import contextlib
import gc
import statistics
import time
from collections.abc import Callable

import torch

from ..model import build_model, count_parameters, flops_per_sample, get_preset
from ..model.profiling import meta_model, training_step_flops
from . import util as benchutil
from .train import _step_fn, bench_training

#: Backbone -> the sweep's preset for it.
PRESETS = {"mlp": "mlp_1_5m", "cnn": "cnn_resnet18", "transformer": "transformer_6x512", "gnn": "gnn_gat4x128"}
#: The sweep's full-mode run: steps per run (20 epochs x 1000) and seeds.
RUN_STEPS, SEEDS = 20_000, 3
#: The default skin's material points and the shipped robot's joints.
N_POINTS, N_DOF = 1038, 14
#: Dense bf16 tensor-core peak [TFLOP/s] by device name (NVIDIA datasheets; the first key the name contains).
PEAK_BF16_TFLOPS = (("H100 PCIe", 756.0), ("H100 NVL", 835.0), ("H100", 989.4), ("H200", 989.4))
#: The fields of a row that name its path (None where a backbone has no such setting).
PATH_FIELDS = (
    "upsample",
    "layout",
    "expand_by",
    "split",
    "pad",
    "mse_by",
    "aggregate",
    "gather",
    "group",
    "score_columns",
    "fused",
    "compiled",
)
#: Backbones whose default is also timed with its training loss under ``torch.compile`` (on CUDA, CUDA-graph steps:
#: ``mgwarp sweep --compile``).
COMPILED = ("cnn", "transformer", "gnn")
#: Every path of each backbone, oldest first; the last is the sweep's default. ``gather``: the GNN's gather in
#: "float32" or in the "compute dtype" (``GATLayer.gather_in_compute_dtype``), with ``aggregate = "gather"``.
VARIANTS: dict[str, list[dict]] = {
    "mlp": [{}],
    "cnn": [
        {"upsample": "interpolate", "layout": "ncl"},
        {"upsample": "matmul", "layout": "ncl"},
        {"upsample": "matmul", "layout": "channels_last"},
    ],
    "transformer": [
        {"expand_by": "repeat_interleave", "split": "permute", "pad": "float32", "mse_by": "points", "fused": False},
        {"expand_by": "broadcast", "split": "permute", "pad": "float32", "mse_by": "points", "fused": False},
        {"expand_by": "broadcast", "split": "unbind", "pad": "compute dtype", "mse_by": "tokens", "fused": True},
    ],
    "gnn": [
        {"aggregate": "gather", "gather": "float32", "fused": False},
        {"aggregate": "gather", "gather": "compute dtype", "fused": False},
        {"aggregate": "embedding_bag", "fused": False},
        {"aggregate": "gather_table", "gather": "compute dtype", "fused": False},
        {"aggregate": "grouped", "group": 8, "score_columns": 64, "fused": True},
        {"aggregate": "union", "group": 16, "score_columns": 8, "fused": True},
        {"aggregate": "union", "group": 8, "score_columns": 64, "fused": True},
        {"aggregate": "union", "group": 32, "score_columns": 64, "fused": True},
        {"aggregate": "union", "group": 16, "score_columns": 64, "fused": True},
    ],
}


def peak_bf16_flops(name: str) -> float | None:
    """Dense bf16 peak of a GPU by name [FLOP/s], or None (CPUs, GPUs missing from :data:`PEAK_BF16_TFLOPS`)."""
    for key, tflops in PEAK_BF16_TFLOPS:
        if key.lower() in name.lower():
            return tflops * 1e12
    return None


def plan(backbones: list[str], cuda: bool) -> list[dict]:
    """The rows to time, most wanted first: each backbone's default (CUDA-graph steps on CUDA), then on CUDA the
    defaults of :data:`COMPILED` with ``compiled`` (the loss under ``torch.compile``), then the older
    paths (on CUDA the CNN's matrix paths also with cuDNN's benchmark on), then on CUDA each default's eager
    steps. Each row: the path's fields (None where the backbone lacks them), ``cudnn_benchmark``, ``graphed``,
    ``default`` and ``order``: its place in the report (by backbone; eager rows first, the defaults last, so a
    reader that takes a preset's last matching row takes the default's CUDA-graph time)."""
    wanted: dict[str, list[dict]] = {"default": [], "compiled": [], "older": [], "eager": []}
    for b_index, backbone in enumerate(backbones):
        variants = VARIANTS[backbone]
        for v_index, variant in enumerate(variants):
            default = v_index == len(variants) - 1
            base = {"backbone": backbone, "preset": PRESETS[backbone], **dict.fromkeys(PATH_FIELDS), **variant}
            base["default"] = default
            with_benchmark = cuda and variant.get("upsample") == "matmul"
            for bench_on in (False, True) if with_benchmark else (False,):
                row = {**base, "cudnn_benchmark": bench_on, "graphed": cuda, "order": [b_index, 1, v_index, bench_on]}
                wanted["default" if default and not bench_on else "older"].append(row)
            if cuda and default and backbone in COMPILED:
                compiled = {**base, "compiled": True, "cudnn_benchmark": False, "graphed": True}
                # reported just before the default: a preset's last row stays the sweep's default step
                wanted["compiled"].append({**compiled, "default": False, "order": [b_index, 1, v_index - 0.5, 0]})
            if cuda and default:
                wanted["eager"].append(
                    {**base, "cudnn_benchmark": False, "graphed": False, "order": [b_index, 0, 0, 0]}
                )
    return wanted["default"] + wanted["compiled"] + wanted["older"] + wanted["eager"]


def _variant_label(row: dict) -> str:
    parts = []
    if row.get("upsample"):
        parts.append(f"upsample {row['upsample']}")
    if row.get("layout"):
        parts.append("channels last" if row["layout"] == "channels_last" else "Conv1d")
    if row.get("expand_by"):
        parts.append(f"expand by {row['expand_by'].replace('_', ' ')}")
    if row.get("split"):
        parts.append(f"q/k/v by {row['split']}, padding in {row['pad']}, noise MSE on {row['mse_by']}")
    if row.get("aggregate") == "gather":
        parts.append(f"gather {row['gather']}, index-add backward")
    elif row.get("aggregate") == "gather_table":
        parts.append(f"gather {row['gather']}, reverse-table backward")
    elif row.get("aggregate") == "grouped":
        parts.append(f"block-diagonal products of {row['group']} nodes, heads-first softmax")
    elif row.get("aggregate") == "union":
        parts.append(f"products of {row['group']} nodes' neighbour unions, Z-order, heads-first softmax")
    elif row.get("aggregate"):
        parts.append("embedding_bag sums")
    if row.get("score_columns"):
        parts.append(f"score product of {row['score_columns']} columns")
    if row.get("fused") is not None:
        parts.append("encoders as one product" if row["fused"] else "encoders summed")
    if row.get("compiled"):
        parts.append("torch.compile")
    return ", ".join(parts) or "—"


@contextlib.contextmanager
def _cudnn_benchmark(on: bool):
    before = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = on
    try:
        yield
    finally:
        torch.backends.cudnn.benchmark = before


def _build(preset: str, n_points: int, n_dof: int, device: torch.device | str, path: dict | None = None):
    """The preset's model on ``device`` (seed 0), with the row's path (:data:`PATH_FIELDS`) set on its modules."""
    config = get_preset(preset, n_points, n_dof)
    torch.manual_seed(0)
    reference = torch.rand(n_points, 3) if config.backbone == "gnn" else None
    model = build_model(config, reference).to(device)
    path = {k: v for k, v in (path or {}).items() if k in PATH_FIELDS and v is not None}
    if "fused" in path:
        model.fusion.fused = path["fused"]
    backbone = model.backbone
    for key in ("upsample", "layout", "expand_by", "mse_by"):
        if key in path:
            setattr(backbone, key, path[key])
    if "pad" in path:
        backbone.pad_in_compute_dtype = path["pad"] == "compute dtype"
    for block in getattr(backbone, "blocks", []) if "split" in path else []:
        block.split = path["split"]
    for layer in getattr(backbone, "layers", []):
        if "aggregate" in path:
            layer.aggregate = path["aggregate"]
        if "gather" in path:
            layer.gather_in_compute_dtype = path["gather"] == "compute dtype"
        if "score_columns" in path:
            layer.score_columns = path["score_columns"]
        if "group" in path and path.get("aggregate") == "union":
            layer.union_group = path["group"]
        elif "group" in path:
            layer.group = path["group"]
    return model


def _random_batch(batch_size: int, n_points: int, n_dof: int, device: torch.device) -> tuple[torch.Tensor, ...]:
    """(m0 (B, N, 3), dm (B, N, 3), dq (B, n_dof)) of a fixed seed, on ``device``."""
    g = torch.Generator().manual_seed(1)
    m0 = torch.rand(batch_size, n_points, 3, generator=g)
    dm = 0.05 * torch.randn(batch_size, n_points, 3, generator=g)
    return tuple(t.to(device) for t in (m0, dm, torch.randn(batch_size, n_dof, generator=g)))


def ordered(rows: list[dict]) -> list[dict]:
    """The rows in report order, each with ``speedup`` against its backbone's oldest path of the same kind of
    step (CUDA graph or eager, cuDNN benchmark off); None where that row failed or was not timed."""
    rows = sorted(rows, key=lambda r: r["order"])
    for row in rows:
        oldest = [
            r
            for r in rows
            if r["preset"] == row["preset"] and r["graphed"] == row["graphed"] and not r["cudnn_benchmark"]
        ]
        reference = oldest[0].get("step_ms") if oldest else None
        row["speedup"] = reference / row["step_ms"] if reference and row.get("step_ms") else None
    return rows


def run(
    backbones: list[str],
    device: str,
    batch_size: int = 256,
    n_points: int = N_POINTS,
    n_dof: int = N_DOF,
    steps: int = 20,
    on_row: Callable[[list[dict]], None] | None = None,
    rows: list[dict] | None = None,
    done: list[dict] | None = None,
    budget_s: float | None = None,
    t0: float | None = None,
    rounds: int = 1,
) -> list[dict]:
    """Times ``rows`` (default: :func:`plan` of ``backbones``): each gets ``step_ms``, ``samples_per_s``,
    ``run_s`` / ``study_s`` (``RUN_STEPS`` steps, and ``SEEDS`` runs of them, at that step time), ``tflop_per_step``,
    ``flop_bound_ms`` (None without a known peak), ``peak_mem_gib`` (CUDA), ``wall_s``, or ``error``. With
    ``rounds`` > 1 every row is timed once per round, the rows taking turns (so that a load that comes and goes on
    a shared machine falls on all of them alike): ``step_ms`` is the median of the rounds' medians, each kept in
    ``step_ms_rounds``. A timing that would start ``budget_s`` after ``t0`` is skipped (a row with no timing says
    so in ``error``). Returns ``done`` plus these rows, :func:`ordered`; ``on_row`` gets that list after each
    timing (e.g. to rewrite the report files)."""
    if rounds < 1:
        raise ValueError(f"run: rounds must be >= 1, got {rounds}")
    dev = torch.device(device)
    cuda = dev.type == "cuda"
    t0 = time.perf_counter() if t0 is None else t0
    peak = peak_bf16_flops(benchutil.device_name(str(dev))) if cuda else None
    batch = _random_batch(batch_size, n_points, n_dof, dev)
    sizes: dict[str, tuple[float, float, float]] = {}
    prepared = []
    for row in plan(backbones, cuda) if rows is None else rows:
        row = {**row, "device": str(dev), "batch_size": batch_size, "n_points": n_points, "error": None}
        preset = row["preset"]
        row["step"] = ("CUDA graph" if row["graphed"] else "eager") + (", bf16 autocast" if cuda else ", fp32")
        if preset not in sizes:
            config = get_preset(preset, n_points, n_dof)
            params = count_parameters(meta_model(config)) / 1e6
            sizes[preset] = (params, flops_per_sample(config) / 1e9, training_step_flops(config, batch_size) / 1e12)
        row["params_m"], row["gflops_per_sample"], row["tflop_per_step"] = sizes[preset]
        row["flop_bound_ms"] = None if peak is None else 1e3 * row["tflop_per_step"] * 1e12 / peak
        row.update(dict.fromkeys(("step_ms", "samples_per_s", "run_s", "study_s", "peak_mem_gib")), wall_s=0.0)
        row["step_ms_rounds"] = []
        prepared.append(row)

    def report(final: bool = False) -> list[dict]:  # copies: a row not timed yet is listed as such
        untimed = "skipped: not timed yet"
        if final and budget_s is not None:
            untimed = f"skipped: the budget of {budget_s:g} s was spent"
        shown = [{**r, "error": r["error"] or (None if r["step_ms_rounds"] else untimed)} for r in prepared]
        return ordered(list(done or []) + shown)

    for _ in range(rounds):
        for row in prepared:
            start = time.perf_counter()
            if (budget_s is not None and start - t0 > budget_s) or row["error"]:
                continue  # out of time, or failed in an earlier round
            benchutil.log(
                f"backbones: {row['preset']} {_variant_label(row)} ({row['step']}, cudnn benchmark "
                f"{row['cudnn_benchmark']})"
            )
            model = None
            try:  # a failing row is reported as such and the others still run
                if cuda:
                    torch.cuda.reset_peak_memory_stats(dev)
                model = _build(row["preset"], n_points, n_dof, dev, row)
                with _cudnn_benchmark(row["cudnn_benchmark"]):
                    rate = bench_training(
                        model,
                        batch,
                        warmup=max(2, steps // 4),
                        steps=steps,
                        graphed=row["graphed"],
                        compiled=bool(row.get("compiled")),
                    )
            except Exception as exc:
                row["error"] = f"{type(exc).__name__}: {exc}"
                benchutil.log(f"backbones: {row['preset']} FAILED: {row['error']}")
            else:
                row["step_ms_rounds"].append(1000.0 * batch_size / rate)
                step_ms = float(statistics.median(row["step_ms_rounds"]))
                row.update(step_ms=step_ms, samples_per_s=1000.0 * batch_size / step_ms)
                row.update(run_s=RUN_STEPS * step_ms / 1000.0, study_s=SEEDS * RUN_STEPS * step_ms / 1000.0)
                if cuda:
                    memory = torch.cuda.max_memory_allocated(dev) / 2**30
                    row["peak_mem_gib"] = max(memory, row["peak_mem_gib"] or 0.0)
            row["wall_s"] += time.perf_counter() - start
            if on_row is not None:
                on_row(report())
            del model
            gc.collect()
            if cuda:
                torch.cuda.empty_cache()
    return report(final=True)


def _self_time_us(event, cuda: bool) -> float:
    """An aggregated profiler event's self time on the device [us] (CPU time for CPU runs)."""
    if not cuda:
        return float(event.self_cpu_time_total)
    return float(getattr(event, "self_device_time_total", None) or getattr(event, "self_cuda_time_total", 0.0))


def profile_step(model, batch: tuple[torch.Tensor, ...], steps: int = 3, top: int = 12) -> dict:
    """Where an eager training step's time goes: ``steps`` steps (after 2 warm-up steps) under ``torch.profiler``.

    Returns ``{"step_ms", "busy_ms", "kind", "rows"}``: the wall time of one step, the device's busy time per step
    (sum of the kernels' self times; None on the CPU), what the rows are (``kind``), and the ``top`` entries by
    self time, each ``{"name", "ms_per_step", "share", "calls_per_step"}`` (share of all entries' time).
    """
    from torch.profiler import ProfilerActivity, profile

    device = batch[0].device
    cuda = device.type == "cuda"
    step = _step_fn(model, graphed=False)
    for _ in range(2):
        step(batch)
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    sync()
    with profile(activities=activities) as prof:
        t0 = time.perf_counter()
        for _ in range(steps):
            step(batch)
        sync()
        wall = time.perf_counter() - t0
    events = prof.key_averages()
    timed = [e for e in events if _self_time_us(e, cuda) > 0]
    kind = "operator (CPU self time)"
    if cuda:  # kernels, copies and memsets: the events that run on the device
        kernels = [e for e in timed if getattr(e, "device_type", None) == torch.autograd.DeviceType.CUDA]
        # a profiler that lists no device events: the operators' own device time
        timed, kind = (kernels, "kernel") if kernels else (timed, "operator (device self time)")
    timed.sort(key=lambda e: _self_time_us(e, cuda), reverse=True)
    total_us = sum(_self_time_us(e, cuda) for e in timed)
    rows = [
        {
            "name": e.key,
            "ms_per_step": _self_time_us(e, cuda) / 1000.0 / steps,
            "share": _self_time_us(e, cuda) / total_us if total_us else 0.0,
            "calls_per_step": e.count / steps,
        }
        for e in timed[:top]
    ]
    busy_ms = total_us / 1000.0 / steps if cuda else None
    return {"step_ms": 1000.0 * wall / steps, "busy_ms": busy_ms, "kind": kind, "rows": rows}


def format_profile(preset: str, profiled: dict, device: str) -> str:
    """One backbone's profile as a Markdown section."""
    busy = profiled["busy_ms"]
    lines = [
        f"### {preset}",
        "",
        f"Eager step (profiled): {profiled['step_ms']:.2f} ms wall"
        + (f", device busy {busy:.2f} ms ({100 * busy / profiled['step_ms']:.0f}%)" if busy is not None else "")
        + f" on `{device}`.",
        "",
    ]
    body = [
        [
            r["name"][:90].replace("|", "/"),
            f"{r['ms_per_step']:.3f}",
            f"{100 * r['share']:.1f}%",
            f"{r['calls_per_step']:g}",
        ]
        for r in profiled["rows"]
    ]
    table = benchutil.markdown_table([profiled["kind"], "ms/step", "share", "calls/step"], body, ["l", "r", "r", "r"])
    return "\n".join(lines) + "\n" + table + "\n"


def profile(backbones: list[str], device: str, batch_size: int, n_points: int, n_dof: int, steps: int = 3) -> dict:
    """:func:`profile_step` of each backbone's sweep model (its default path, cuDNN benchmark off), or the error
    that stopped it, by preset."""
    dev = torch.device(device)
    batch = _random_batch(batch_size, n_points, n_dof, dev)
    out = {}
    for backbone in backbones:
        preset = PRESETS[backbone]
        benchutil.log(f"backbones: profiling {preset}")
        model = None
        try:
            model = _build(preset, n_points, n_dof, dev, VARIANTS[backbone][-1])
            with _cudnn_benchmark(False):
                out[preset] = profile_step(model, batch, steps)
        except Exception as exc:
            out[preset] = {"error": f"{type(exc).__name__}: {exc}"}
        del model
        gc.collect()
        if dev.type == "cuda":
            torch.cuda.empty_cache()
    return out


def _num(value, spec: str) -> str:
    return "" if value is None else format(value, spec)


def format_table(rows: list[dict]) -> str:
    header = ["preset", "path", "step", "cudnn benchmark", "ms/step", "samples/s", "speed", "FLOP-bound ms"]
    header += ["of peak", "peak memory", f"run of {RUN_STEPS:,} steps", f"{SEEDS} seeds"]
    body = []
    for r in rows:
        path = _variant_label(r) + (" (default)" if r.get("default") and len(VARIANTS[r["backbone"]]) > 1 else "")
        head = [r["preset"], path, r["step"].split(",")[0], "on" if r["cudnn_benchmark"] else "off"]
        if r["error"]:
            skipped = r["error"].startswith("skipped")
            body.append([*head, r["error"][:80] if skipped else f"failed: {r['error'][:80]}"])
            body[-1] += [""] * (len(header) - len(body[-1]))
            continue
        speed = "—" if r.get("speedup") is None else f"{r['speedup']:.2f}x"
        bound = r.get("flop_bound_ms")
        share = "" if bound is None else f"{100 * bound / r['step_ms']:.0f}%"
        memory = "" if r.get("peak_mem_gib") is None else f"{r['peak_mem_gib']:.1f} GiB"
        timed = [f"{r['step_ms']:.2f}", f"{r['samples_per_s']:,.0f}", speed, _num(bound, ".2f"), share, memory]
        body.append([*head, *timed, f"{r['run_s']:,.0f} s", f"{r['study_s'] / 60:,.1f} min"])
    align = ["l", "l", "l", "l"] + ["r"] * (len(header) - 4)
    return benchutil.markdown_table(header, body, align)


def format_sizes(rows: list[dict], peak: float | None) -> str:
    """One line per preset: parameters, inference GFLOPs per sample, TFLOPs per training step, FLOP-bound time."""
    lines, seen = [], set()
    for r in rows:
        if r["preset"] in seen:
            continue
        seen.add(r["preset"])
        bound = "" if peak is None else f", FLOP-bound {1e3 * r['tflop_per_step'] * 1e12 / peak:.2f} ms"
        lines.append(
            f"- {r['preset']}: {r['params_m']:.2f}M parameters, {r['gflops_per_sample']:.3g} GFLOPs per sample "
            f"(inference), {r['tflop_per_step']:.3g} TFLOPs per training step at batch {r['batch_size']}{bound}"
        )
    return "\n".join(lines)
