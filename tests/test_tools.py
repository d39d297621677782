"""The benchmark scripts run and their baselines agree with the kernels (no timing asserted)."""

from __future__ import annotations

import importlib.util
from pathlib import Path


def _load(name: str):
    path = Path(__file__).resolve().parents[1] / "tools" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_fk_rows_agree(device):
    bench = _load("bench_fk")
    rows = bench.run(device, [1, 3], repeats=1, spacing=0.05)
    assert [r["batch"] for r in rows] == [1, 3]
    for r in rows:
        assert r["max_abs_err_warp_m"] < 1e-5 and r["max_abs_err_torch_m"] < 1e-5
    assert "torch/Warp" in bench.format_table(rows)


def test_bench_jacobian_rows_agree(device):
    bench = _load("bench_fk")
    rows = bench.run_jacobian(device, [3], [5, None], repeats=1, spacing=0.05, warmup=1)
    assert [r["n_points"] for r in rows][0] == 5
    for r in rows:
        assert r["max_abs_err_warp"] < 1e-4 and r["max_abs_err_torch"] < 1e-4 and r["max_abs_err_autodiff"] < 1e-4
        assert r["max_abs_err_warp_points_m"] < 1e-5 and r["warp_ms"] > 0
    assert "torch.func/Warp" in bench.format_jacobian_table(rows)


def test_benchutil_measure_clocks(device):
    """Every clock gives positive per-call times on every device (CUDA events on GPU), with a calibrated inner."""
    import torch

    benchutil = _load("benchutil")
    x = torch.rand(1 << 16, device=device)
    with benchutil.same_stream(device):  # Warp events then see torch's work: one stream
        for clock in ("warp", "torch", "wall"):
            t = benchutil.measure(lambda: x.mul_(1.0), device, clock=clock, warmup=1, repeats=3)
            assert t.repeats == 3 and t.inner >= 1 and 0 < t.min_s <= t.median_s <= t.max_s
            assert ("events" in t.clock) == (device != "cpu" and clock != "wall")
    one = benchutil.measure(lambda: x.mul_(1.0), device, clock="torch", warmup=0, repeats=2, inner=1)
    assert one.inner == 1 and one.warmup == 0
    assert {"warp_ms", "warp_spread", "warp_timing"} == one.fields("warp").keys()


def test_dual_arm_asset_is_generated_by_its_tool():
    tool = _load("make_dual_arm")
    shipped = Path(__file__).resolve().parents[1] / "mgwarp" / "assets" / "dual_arm.urdf"
    assert tool.make_urdf() == shipped.read_text()
