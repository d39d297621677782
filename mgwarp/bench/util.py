"""Shared helpers of the benchmark scripts: timing, device facts, run metadata, target checks, Markdown.

Timing (:func:`measure`) follows one rule for every script: warm-up calls first (module loads, kernel compilation,
handle creation stay out of the numbers), then the median of several repeats, with the spread reported beside it.
Clocks:

- ``"warp"`` / ``"torch"`` on CUDA: device events (``wp.Event(enable_timing=True)`` recorded on Warp's current
  stream of the device, or ``torch.cuda.Event`` on torch's current stream) around each repeat. Short calls run
  ``inner`` times back to back between one event pair (``inner`` is calibrated so that a repeat lasts about
  ``target_s``), which amortises the launch gaps and the ~0.5 us event resolution; the time per call is the
  repeat's time over ``inner``. Run Warp and torch work of one region on one stream (:func:`same_stream`) so
  that either event type sees all of it.
- ``"wall"``, and every clock on CPU: ``time.perf_counter`` with the device synchronised (Warp and torch) before
  and after each repeat. Used on CUDA for regions that mix host work and device work on several streams
  (dataset generation, IK solves from host arrays to host results, on-the-fly batch production).

Device events only see work on the stream they are recorded on; that is why the timed regions that use them are
pure device work on one stream, and why pipelines use the synchronised wall clock.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

#: Datasheet HBM/GDDR bandwidth [TB/s] by a substring of the device name; the first match wins (specific first).
PEAK_BANDWIDTH_TBPS = (
    ("H100 PCIe", 2.0),
    ("H100 NVL", 3.9),
    ("GH200", 4.0),
    ("H100", 3.35),  # "NVIDIA H100 80GB HBM3": the SXM5 part
    ("H200", 4.8),
    ("A100-SXM4-80GB", 2.039),
    ("A100 80GB PCIe", 1.935),
    ("A100", 1.555),
    ("L40S", 0.864),
    ("RTX 4090", 1.008),
)

_T0 = time.perf_counter()


def log(message: str) -> None:
    """A progress line on stderr, stamped with seconds since the process started."""
    print(f"[bench {time.perf_counter() - _T0:7.1f}s] {message}", file=sys.stderr, flush=True)


# devices ------------------------------------------------------------------------------------------------------------
def is_cuda(device: str) -> bool:
    return str(device).startswith("cuda")


def torch_device(device: str):
    import torch

    return torch.device(device)


def synchronize(device: str) -> None:
    """Wait for all Warp and torch work on ``device`` (a no-op on CPU)."""
    if not is_cuda(device):
        return
    import torch
    import warp as wp

    wp.init()  # idempotent; a torch-only benchmark has not started Warp's runtime, and syncing it would fail
    wp.synchronize_device(device)
    torch.cuda.synchronize(torch.device(device))


def same_stream(device: str):
    """Context in which Warp launches on ``device`` go to torch's current CUDA stream (``nullcontext`` on CPU)."""
    if not is_cuda(device):
        return contextlib.nullcontext()
    import torch
    import warp as wp

    return wp.ScopedStream(wp.stream_from_torch(torch.device(device)))


def device_name(device: str) -> str:
    """Marketing name of the device: e.g. "NVIDIA H100 80GB HBM3", or the CPU model with its core count."""
    if is_cuda(device):
        index = int(str(device).partition(":")[2] or 0)
        try:
            import torch

            if torch.cuda.is_available():
                return torch.cuda.get_device_name(index)
        except Exception:  # a CPU-only torch build next to a CUDA Warp
            pass
        smi = _nvidia_smi("name", index)
        if smi:
            return smi
        import warp as wp

        return wp.get_device(device).name
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return f"{cpu} ({os.cpu_count()} logical cores)"


def _nvidia_smi(query: str, index: int = 0) -> str | None:
    try:
        out = subprocess.run(
            ["nvidia-smi", f"--query-gpu={query}", "--format=csv,noheader", "-i", str(index)],
            capture_output=True,
            text=True,
            timeout=20,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def peak_bandwidth(name: str) -> tuple[str, float] | None:
    """``(table key, peak bytes/s)`` of a GPU by name, or None (CPUs and GPUs missing from the table)."""
    for key, tbps in PEAK_BANDWIDTH_TBPS:
        if key.lower() in name.lower():
            return key, tbps * 1e12
    return None


def l2_cache_bytes(device: str) -> int:
    """L2 size of a CUDA device [bytes] (50 MiB when torch cannot tell); 0 on CPU."""
    if not is_cuda(device):
        return 0
    try:
        import torch

        return int(torch.cuda.get_device_properties(torch.device(device)).L2_cache_size)
    except Exception:
        return 50 << 20


# run metadata -------------------------------------------------------------------------------------------------------
def git_commit() -> dict:
    """``{"commit", "dirty", "label"}`` of the working tree (``git rev-parse --short HEAD``; "-dirty" if changed).

    Without git (a snapshot copied to another machine) a ``COMMIT`` file in the repository root or the
    ``MGWARP_COMMIT`` environment variable names the commit, and ``dirty`` is None (unknown).
    """

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(REPO), *args], capture_output=True, text=True, timeout=20, check=True
        ).stdout.strip()

    try:
        commit = git("rev-parse", "--short", "HEAD")
        dirty = bool(git("status", "--porcelain"))
        return {"commit": commit, "dirty": dirty, "label": commit + ("-dirty" if dirty else "")}
    except (OSError, subprocess.SubprocessError):
        pass
    commit = os.environ.get("MGWARP_COMMIT", "")
    if not commit and (REPO / "COMMIT").is_file():
        commit = (REPO / "COMMIT").read_text().strip()
    commit = commit or "unknown"
    return {"commit": commit, "dirty": None, "label": commit}


def versions() -> dict:
    import newton
    import torch
    import warp as wp

    out = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "warp": wp.config.version,
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "newton": newton.__version__,
    }
    return out


def metadata(device: str) -> dict:
    """Device name, date, commit and package versions of a benchmark run."""
    meta = {
        "device": str(device),
        "device_name": device_name(device),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "git": git_commit(),
        "versions": versions(),
        "host_cpu": device_name("cpu"),
    }
    if is_cuda(device):
        index = int(str(device).partition(":")[2] or 0)
        meta["driver"] = _nvidia_smi("driver_version", index)
        peak = peak_bandwidth(meta["device_name"])
        meta["peak_bandwidth_GBps"] = None if peak is None else peak[1] / 1e9
        meta["peak_bandwidth_source"] = None if peak is None else f"datasheet ({peak[0]})"
    return meta


# timing -------------------------------------------------------------------------------------------------------------
@dataclass
class Timing:
    """Per-call times of one measured region [s]: median over ``repeats`` repeats of ``inner`` back-to-back calls."""

    median_s: float
    min_s: float
    max_s: float
    p10_s: float
    p90_s: float
    repeats: int
    inner: int
    warmup: int
    clock: str
    samples_s: list[float] = field(default_factory=list, repr=False)

    @property
    def ms(self) -> float:
        return 1e3 * self.median_s

    @property
    def spread(self) -> float:
        """(p90 - p10) / median of the per-call times: differences smaller than this are noise."""
        return (self.p90_s - self.p10_s) / self.median_s if self.median_s > 0 else float("nan")

    def fields(self, prefix: str) -> dict:
        """Row fields: ``{prefix}_ms`` (median), ``{prefix}_spread`` and ``{prefix}_timing`` (all numbers)."""
        detail = {k: v for k, v in asdict(self).items() if k != "samples_s"}
        return {f"{prefix}_ms": self.ms, f"{prefix}_spread": self.spread, f"{prefix}_timing": detail}


def measure(
    fn: Callable[[], object],
    device: str,
    *,
    clock: str = "warp",
    warmup: int = 3,
    repeats: int = 20,
    inner: int | None = None,
    target_s: float | None = None,
    max_inner: int = 1000,
    max_total_s: float | None = None,
) -> Timing:
    """Time ``fn()``: ``warmup`` calls, then ``repeats`` repeats of ``inner`` calls each (see the module docstring).

    Args:
        fn: The region; it must not synchronise the host itself when ``clock`` is an event clock.
        device: Warp/torch device string ("cpu", "cuda:0").
        clock: "warp" or "torch" (device events on CUDA) or "wall" (synchronised perf_counter). On CPU every clock
            is the wall clock.
        warmup: Untimed calls first (at least 1 when ``inner`` is calibrated).
        repeats: Timed repeats; the median is reported.
        inner: Calls per repeat; None calibrates it to ``target_s`` per repeat (1 for latency: pass ``inner=1``).
        target_s: Calibration target per repeat (default 2 ms on CUDA, 1 ms on CPU).
        max_inner: Upper bound of the calibrated ``inner``.
        max_total_s: Stop after this much timed time once 3 repeats are done (slow baselines).
    """
    if clock not in ("warp", "torch", "wall"):
        raise ValueError(f"clock must be 'warp', 'torch' or 'wall', got {clock!r}")
    cuda = is_cuda(device)
    if not cuda:
        clock = "wall"
    timer = _event_timer(device, clock) if clock != "wall" else _wall_timer(device)
    for _ in range(max(warmup, 1 if inner is None else 0)):
        fn()
    synchronize(device)
    if inner is None:
        first = timer(fn, 1)
        target = target_s if target_s is not None else (2e-3 if cuda else 1e-3)
        inner = int(min(max_inner, max(1, math.ceil(target / max(first, 1e-9)))))
    samples, total = [], 0.0
    for _ in range(max(1, repeats)):
        t = timer(fn, inner)
        samples.append(t / inner)
        total += t
        if max_total_s is not None and len(samples) >= 3 and total > max_total_s:
            break
    synchronize(device)  # surfaces asynchronous errors of the timed work
    s = np.asarray(samples)
    name = {"warp": "cuda events (warp)", "torch": "cuda events (torch)", "wall": "perf_counter (synchronised)"}
    return Timing(
        median_s=float(np.median(s)),
        min_s=float(s.min()),
        max_s=float(s.max()),
        p10_s=float(np.percentile(s, 10)),
        p90_s=float(np.percentile(s, 90)),
        repeats=len(samples),
        inner=inner,
        warmup=warmup,
        clock=name[clock],
        samples_s=[float(x) for x in s],
    )


def _wall_timer(device: str):
    def run(fn, inner: int) -> float:
        synchronize(device)
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        synchronize(device)
        return time.perf_counter() - t0

    return run


def _event_timer(device: str, clock: str):
    if clock == "warp":
        import warp as wp

        start, end = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)

        def run(fn, inner: int) -> float:
            wp.get_stream(device).record_event(start)
            for _ in range(inner):
                fn()
            wp.get_stream(device).record_event(end)
            return wp.get_event_elapsed_time(start, end, synchronize=True) / 1e3

        return run
    import torch

    dev = torch.device(device)
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)

    def run(fn, inner: int) -> float:
        start.record(torch.cuda.current_stream(dev))
        for _ in range(inner):
            fn()
        end.record(torch.cuda.current_stream(dev))
        end.synchronize()
        return start.elapsed_time(end) / 1e3

    return run


def copy_bandwidth(nbytes: int, device: str, warmup: int = 3, repeats: int = 20) -> tuple[float, Timing]:
    """Achievable bandwidth reference: a torch copy of ``nbytes`` (float32, random data) on ``device``.

    Returns:
        ``(bytes/s counting bytes read plus bytes written, timing of one copy)``.
    """
    import torch

    n = max(1, nbytes // 4)
    dev = torch.device(device)
    src = torch.rand(n, device=dev)
    dst = torch.empty_like(src)
    timing = measure(lambda: dst.copy_(src), device, clock="torch", warmup=warmup, repeats=repeats)
    return 2 * 4 * n / timing.median_s, timing


# results ------------------------------------------------------------------------------------------------------------
def target(
    name: str,
    value: float | None,
    threshold: float,
    op: str = ">=",
    unit: str = "",
    applicable: bool = True,
    note: str = "",
) -> dict:
    """One target check: ``met`` is True only for an applicable target whose measured value passes."""
    if op not in (">=", "<="):
        raise ValueError(f"op must be '>=' or '<=', got {op!r}")
    ok = value is not None and math.isfinite(value) and (value >= threshold if op == ">=" else value <= threshold)
    return {
        "target": name,
        "value": None if value is None or not math.isfinite(value) else float(value),
        "threshold": threshold,
        "op": op,
        "unit": unit,
        "applicable": bool(applicable),
        "met": bool(applicable and ok),
        "note": note,
    }


def fmt(x, spec: str = ".3f", missing: str = "—") -> str:
    """Format a number for a Markdown cell; None/NaN become ``missing``."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return missing
    return format(x, spec)


def markdown_table(header: list[str], rows: list[list[str]], align: list[str] | None = None) -> str:
    """A GitHub Markdown table; ``align`` per column: "l" or "r" (default: first column left, others right)."""
    align = align or ["l"] + ["r"] * (len(header) - 1)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" if a == "l" else "---:" for a in align) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def to_jsonable(obj):
    """numpy scalars/arrays and NaN/inf made JSON-safe (NaN and inf become None)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(path: str | Path, obj) -> None:
    """Write ``obj`` as JSON atomically (a partial run still leaves a valid file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(to_jsonable(obj), indent=1, allow_nan=False) + "\n")
    tmp.replace(path)


def write_text(path: str | Path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
