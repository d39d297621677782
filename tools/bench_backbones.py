"""Training step time of the backbone study's models at full size, and what a full run of each would take.

Each backbone preset of ``tools/sweep.py backbone`` (``mlp_1_5m``, ``cnn_resnet18``, ``transformer_6x512``,
``gnn_gat4x128``) runs optimiser steps on one resident random batch as the sweep trains them (bf16 autocast and
CUDA-graph steps on CUDA, eager float32 on the CPU): median step time, samples/s, and the time of the sweep's
20,000 steps per run and of its 3 seeds (training steps only: validation and checkpoints are not included).
Side by side, in the same process:

- the CNN's token features brought back to length N by a matrix product (the default) and by ``F.interpolate``
  (``CNNBackbone.upsample = "interpolate"``, what the CNN ran before); the speed column is against the latter;
- the CNN's convolutions also on channels-last tensors (``CNNBackbone.layout = "channels_last"``, 2-D
  convolutions of height 1; the same results);
- the GNN's neighbour features gathered in the autocast dtype (the default) and in float32
  (``GATLayer.gather_in_compute_dtype = False``, what the GNN ran before); the same values and gradients;
- on CUDA, the CNN with ``torch.backends.cudnn.benchmark`` on (cuDNN times its convolution algorithms
  for the step's shapes) against off (PyTorch's default; ``tools/sweep.py --cudnn-benchmark`` and
  ``mgwarp train --cudnn-benchmark`` turn it on).

With ``--profile FILE``, each backbone as the sweep trains it (matrix upsampling, cuDNN benchmark off) also runs
a few eager steps under ``torch.profiler``: the kernels (on the CPU: operators) that take the most time per step,
and how much of the step's wall time the device was busy, in Markdown.

    python tools/bench_backbones.py [--device cuda:0] [--backbones cnn transformer] [--steps 20]
    python tools/bench_backbones.py --profile profile.md        # and where each step's time goes
    python tools/bench_backbones.py --quick --device cpu        # a CPU smoke run: batch 4, 256 MPs
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import benchutil  # noqa: E402
from bench_train import _step_fn, bench_training  # noqa: E402

from mgwarp.model import build_model, count_parameters, flops_per_sample, get_preset  # noqa: E402
from mgwarp.model.profiling import meta_model  # noqa: E402

#: Backbone -> the sweep's preset for it.
PRESETS = {"mlp": "mlp_1_5m", "cnn": "cnn_resnet18", "transformer": "transformer_6x512", "gnn": "gnn_gat4x128"}
#: The sweep's full-mode run: steps per run (20 epochs x 1000) and seeds.
RUN_STEPS, SEEDS = 20_000, 3
#: The default skin's material points and the shipped robot's joints.
N_POINTS, N_DOF = 1038, 14


def _variants(backbone: str, cuda: bool) -> list[dict]:
    """(upsample, layout, gather, cudnn benchmark) settings to time; the first is the reference of the speed
    column. On CUDA, the CNN's settings after the first run with cuDNN's benchmark off and on (the other
    backbones have no convolutions for it to choose)."""
    none = {"upsample": None, "layout": None, "gather": None}
    if backbone == "cnn":
        settings = [{**none, "upsample": u, "layout": lay} for u, lay in (("interpolate", "ncl"), ("matmul", "ncl"))]
        settings.append({**none, "upsample": "matmul", "layout": "channels_last"})
    elif backbone == "gnn":
        settings = [{**none, "gather": g} for g in ("float32", "compute dtype")]
    else:
        settings = [none]
    out = []
    for i, setting in enumerate(settings):
        out.append({**setting, "cudnn_benchmark": False})
        if cuda and backbone == "cnn" and i > 0:
            out.append({**setting, "cudnn_benchmark": True})
    return out


def _variant_label(row: dict) -> str:
    if row.get("upsample"):
        return f"upsample {row['upsample']}" + (", channels last" if row.get("layout") == "channels_last" else "")
    if row.get("gather"):
        return f"gather {row['gather']}"
    return "—"


@contextlib.contextmanager
def _cudnn_benchmark(on: bool):
    before = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = on
    try:
        yield
    finally:
        torch.backends.cudnn.benchmark = before


def _build(
    preset: str,
    n_points: int,
    n_dof: int,
    device: torch.device,
    upsample: str | None,
    gather: str | None = None,
    layout: str | None = None,
):
    config = get_preset(preset, n_points, n_dof)
    torch.manual_seed(0)
    reference = torch.rand(n_points, 3) if config.backbone == "gnn" else None
    model = build_model(config, reference).to(device)
    if upsample is not None:
        model.backbone.upsample = upsample
    if layout is not None:
        model.backbone.layout = layout
    if gather is not None:
        for layer in model.backbone.layers:
            layer.gather_in_compute_dtype = gather == "compute dtype"
    return model


def _random_batch(batch_size: int, n_points: int, n_dof: int, device: torch.device) -> tuple[torch.Tensor, ...]:
    """(m0 (B, N, 3), dm (B, N, 3), dq (B, n_dof)) of a fixed seed, on ``device``."""
    g = torch.Generator().manual_seed(1)
    m0 = torch.rand(batch_size, n_points, 3, generator=g)
    dm = 0.05 * torch.randn(batch_size, n_points, 3, generator=g)
    return tuple(t.to(device) for t in (m0, dm, torch.randn(batch_size, n_dof, generator=g)))


def run(
    backbones: list[str],
    device: str,
    batch_size: int = 256,
    n_points: int = N_POINTS,
    n_dof: int = N_DOF,
    steps: int = 20,
    on_row: Callable[[list[dict]], None] | None = None,
) -> list[dict]:
    """One row per (backbone, variant): ``step_ms``, ``samples_per_s``, ``speedup`` against the backbone's first
    variant, ``run_s`` / ``study_s``: ``RUN_STEPS`` steps, and ``SEEDS`` runs of them, at that step time.
    ``on_row(rows)`` is called with the rows so far after each one (e.g. to rewrite the report files)."""
    dev = torch.device(device)
    cuda = dev.type == "cuda"
    batch = _random_batch(batch_size, n_points, n_dof, dev)
    rows = []
    for backbone in backbones:
        preset = PRESETS[backbone]
        reference_ms = None
        for index, variant in enumerate(_variants(backbone, cuda)):
            benchutil.log(f"backbones: {preset} {variant}")
            config = get_preset(preset, n_points, n_dof)
            row = {"backbone": backbone, "preset": preset, **variant, "device": str(dev), "batch_size": batch_size}
            row.update(n_points=n_points, step="CUDA graph, bf16 autocast" if cuda else "eager, fp32", error=None)
            row["params_m"] = count_parameters(meta_model(config)) / 1e6
            row["gflops_per_sample"] = flops_per_sample(config) / 1e9
            model = None
            try:  # a failing variant is reported in its row and the others still run
                model = _build(preset, n_points, n_dof, dev, variant["upsample"], variant["gather"], variant["layout"])
                with _cudnn_benchmark(variant["cudnn_benchmark"]):
                    rate = bench_training(model, batch, warmup=max(2, steps // 4), steps=steps, graphed=cuda)
            except Exception as exc:
                row["error"] = f"{type(exc).__name__}: {exc}"
                benchutil.log(f"backbones: {preset} {variant} FAILED: {row['error']}")
                row.update(step_ms=None, samples_per_s=None, speedup=None, run_s=None, study_s=None)
            else:
                step_ms = 1000.0 * batch_size / rate
                reference_ms = step_ms if index == 0 else reference_ms
                row.update(step_ms=step_ms, samples_per_s=rate, speedup=reference_ms and reference_ms / step_ms)
                row.update(run_s=RUN_STEPS * step_ms / 1000.0, study_s=SEEDS * RUN_STEPS * step_ms / 1000.0)
            rows.append(row)
            if on_row is not None:
                on_row(rows)
            del model
            gc.collect()
            if cuda:
                torch.cuda.empty_cache()
    return rows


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
    """:func:`profile_step` of each backbone's sweep model (matrix upsampling, cuDNN benchmark off), or the error
    that stopped it, by preset."""
    dev = torch.device(device)
    batch = _random_batch(batch_size, n_points, n_dof, dev)
    out = {}
    for backbone in backbones:
        preset = PRESETS[backbone]
        benchutil.log(f"backbones: profiling {preset}")
        model = None
        try:
            model = _build(preset, n_points, n_dof, dev, "matmul" if backbone == "cnn" else None)
            with _cudnn_benchmark(False):
                out[preset] = profile_step(model, batch, steps)
        except Exception as exc:
            out[preset] = {"error": f"{type(exc).__name__}: {exc}"}
        del model
        gc.collect()
        if dev.type == "cuda":
            torch.cuda.empty_cache()
    return out


def format_table(rows: list[dict]) -> str:
    header = ["preset", "params", "GFLOPs/sample", "variant", "cudnn benchmark", "ms/step", "samples/s", "speed"]
    header += [f"run of {RUN_STEPS:,} steps", f"{SEEDS} seeds"]
    body = []
    for r in rows:
        head = [r["preset"], f"{r['params_m']:.2f}M", f"{r['gflops_per_sample']:.3g}", _variant_label(r)]
        head.append("on" if r["cudnn_benchmark"] else "off")
        if r["error"]:
            body.append([*head, f"failed: {r['error'][:80]}", "", "", "", ""])
            continue
        speed = "—" if r["speedup"] is None else f"{r['speedup']:.2f}x"  # the reference variant failed
        timed = [f"{r['step_ms']:.2f}", f"{r['samples_per_s']:,.0f}", speed, f"{r['run_s']:,.0f} s"]
        body.append([*head, *timed, f"{r['study_s'] / 60:,.1f} min"])
    return benchutil.markdown_table(header, body, ["l", "r", "r", "l", "l", "r", "r", "r", "r", "r"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="tools/bench_backbones.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cuda:0" if torch.cuda.is_available() else "cpu", help="torch device")
    parser.add_argument("--backbones", nargs="+", choices=list(PRESETS), default=list(PRESETS), help="default all")
    parser.add_argument("--batch-size", type=int, help="training batch (default 256, the sweep's; 4 with --quick)")
    parser.add_argument("--points", type=int, help=f"material points N (default {N_POINTS}; 256 with --quick)")
    parser.add_argument("--steps", type=int, help="timed steps per variant (default 20; 2 with --quick)")
    parser.add_argument("--quick", action="store_true", help="small settings for a CPU smoke run")
    parser.add_argument("--json", metavar="FILE", help="also write the rows and the run's metadata as JSON")
    parser.add_argument("--markdown", metavar="FILE", help="also write the table as Markdown")
    parser.add_argument(
        "--profile", metavar="FILE", help="also profile each backbone's eager step and write where its time goes"
    )
    args = parser.parse_args(argv)
    batch = args.batch_size or (4 if args.quick else 256)
    points = args.points or (256 if args.quick else N_POINTS)
    steps = args.steps or (2 if args.quick else 20)
    for name, value in (("--batch-size", batch), ("--points", points), ("--steps", steps)):
        if value < 1:
            parser.error(f"{name} must be >= 1, got {value}")
    meta = benchutil.metadata(args.device)

    def report(rows: list[dict]) -> str:  # rewritten after every row: a timeout keeps the rows that finished
        text = (
            f"{meta['device_name']} (`{args.device}`), {meta['date']}, commit {meta['git']['label']}; "
            f"batch {batch}, N = {points}, {steps} timed steps per row; training steps only.\n\n"
            f"{format_table(rows)}\n"
        )
        if args.json:
            benchutil.write_json(args.json, {"meta": meta, "rows": rows})
        if args.markdown:
            benchutil.write_text(args.markdown, text)
        return text

    rows = run(args.backbones, args.device, batch, points, N_DOF, steps, on_row=report)
    print(report(rows))
    if args.profile:
        profiles = profile(args.backbones, args.device, batch, points, N_DOF)
        sections = [
            f"## {preset}: failed: {p['error']}\n" if "error" in p else format_profile(preset, p, args.device)
            for preset, p in profiles.items()
        ]
        head = f"{meta['device_name']} (`{args.device}`), {meta['date']}, commit {meta['git']['label']}; batch {batch}"
        benchutil.write_text(args.profile, f"{head}, N = {points}; eager training steps.\n\n" + "\n".join(sections))
        if args.json:
            benchutil.write_json(args.json, {"meta": meta, "rows": rows, "profiles": profiles})
        print("\n".join(sections))
    return 0


if __name__ == "__main__":
    sys.exit(main())
