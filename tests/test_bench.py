"""tools/bench.py (mgwarp.bench.report over mgwarp.bench.sections): the fk, libraries, jacobian and ik sections at
--quick sizes on CPU, the report's structure, the recorded agreement of Warp with its baselines, target checks and
failure isolation (no timing asserted); the library baselines (pytorch-kinematics, Pinocchio) against our FK, mimic
joints included."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mgwarp import Robot, Skin
from mgwarp.bench import libraries, util
from mgwarp.bench import sections as bench_sections
from mgwarp.kinematics import Kinematics

from .test_mimic import GRIPPER

ROOT = Path(__file__).resolve().parents[1]
SECTIONS = ["fk", "libraries", "jacobian", "ik"]
TOL_FK_M = 1e-5  # float32 MP positions vs float64 references [m]
TOL_JAC = 1e-4  # float32 Jacobian entries vs float64 central differences [m/rad]


def _tool(name: str):
    """``tools/NAME.py`` as a module (a command line over mgwarp.bench)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    cmd = [sys.executable, str(ROOT / "tools" / "bench.py"), "--quick", "--device", "cpu", "--only", ",".join(SECTIONS)]
    cmd += ["--json", str(out / "bench.json"), "--markdown", str(out / "bench.md")]
    # one torch/BLAS thread: two threads on a busy 2-core machine made the library rows 10-100x slower
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads((out / "bench.json").read_text()), (out / "bench.md").read_text(), proc


def _finite_positive(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


def _check_meta(meta: dict) -> None:
    assert meta["device"] == "cpu" and meta["device_name"]
    assert meta["date"][:4].isdigit() and "T" in meta["date"]
    assert isinstance(meta["git"]["commit"], str) and meta["git"]["commit"]
    assert meta["git"]["dirty"] in (True, False, None)
    assert {"warp", "torch", "newton", "numpy", "python"} <= meta["versions"].keys()


@pytest.mark.slow
def test_report_structure(run):
    report, markdown, proc = run
    _check_meta(report["meta"])
    assert list(report["sections"]) == SECTIONS
    for name, sec in report["sections"].items():
        assert sec["name"] == name and sec["status"] == "ok", sec.get("error")
        _check_meta(sec["meta"])
        assert isinstance(sec["rows"], list) and sec["rows"], name
        assert sec["seconds"] >= 0 and sec["markdown"].startswith("|")
        for t in sec["targets"]:
            assert t["section"] == name
    assert report["targets"] == [t for sec in report["sections"].values() for t in sec["targets"]]
    assert "section fk: ok" in proc.stderr and "section fk" not in proc.stdout  # progress lines go to stderr
    assert proc.stdout == markdown


@pytest.mark.slow
def test_fk_rows_agree_with_baselines(run):
    report, _, _ = run
    bench = bench_sections
    rows = report["sections"]["fk"]["rows"]
    assert [r["batch"] for r in rows] == bench.SIZES["quick"]["fk"]["batches"]
    for r in rows:
        errors = ("max_abs_err_warp_m", "max_abs_err_torch_m", "max_abs_err_numpy_m", "max_abs_err_q_to_points_m")
        for key in (*errors, "max_abs_diff_warp_torch_m"):
            assert 0.0 <= r[key] < TOL_FK_M, (key, r[key])
        for key in ("warp_ms", "warp_q_to_points_ms", "torch_ms", "numpy_ms", "copy_ms", "warp_GBps", "copy_GBps"):
            assert _finite_positive(r[key]), (key, r[key])
        assert r["torch_over_warp"] == pytest.approx(r["torch_ms"] / r["warp_ms"])
        assert r["warp_timing"]["repeats"] >= 1 and r["warp_timing"]["inner"] >= 1
        assert r["warp_frac_of_peak"] is None  # CPU: no peak table entry
        assert r["bytes_moved"] > r["batch"] * r["n_points"] * 12


@pytest.mark.slow
def test_library_rows_agree_with_our_fk(run):
    """Every installed library has a row at each fk batch size whose MPs agree with Warp's to 1e-6 m; a library that
    is not installed has one "not installed" row (pytorch-kinematics is in the bench extra, Pinocchio in dev)."""
    report, markdown, _ = run
    sec = report["sections"]["libraries"]
    rows, batches = sec["rows"], bench_sections.SIZES["quick"]["fk"]["batches"]
    for library in libraries.LIBRARIES:
        mine = [r for r in rows if r["library"] == library]
        if libraries.installed(library) is None:
            assert [r["status"] for r in mine] == ["not installed"]
            continue
        assert [r["batch"] for r in mine] == batches and all(r["status"] == "ok" for r in mine), mine
        for r in mine:
            assert r["device"] == "cpu" and 0.0 <= r["max_abs_diff_m"] <= bench_sections.LIBRARY_AGREEMENT_M, r
            assert _finite_positive(r["library_ms"]) and _finite_positive(r["warp_ms"])
            assert r["library_over_warp"] == pytest.approx(r["library_ms"] / r["warp_ms"])
        assert f"| {library} {libraries.installed(library)} | cpu |" in markdown
    assert {t["target"].split(" within")[0] for t in sec["targets"]} == {
        f"q -> MP agrees with {lib}" for lib in libraries.LIBRARIES
    }


def _library_points(library: str, robot, skin, q: np.ndarray, device: str) -> np.ndarray:
    if library == "pytorch-kinematics":
        return libraries.TorchKinematicsPoints(robot, skin, device)(torch.as_tensor(q, device=device)).cpu().numpy()
    return libraries.PinocchioPoints(robot, skin)(q.astype(np.float64))


@pytest.mark.parametrize("library", list(libraries.LIBRARIES))
def test_library_points_agree_with_our_fk(library, robot, skin, device):
    """The baselines are independent FKs of the same URDF (pytorch-kinematics in float32, Pinocchio in float64): the
    MPs they place equal Kinematics.points to 1e-6 m for random configurations of the shipped robot (Pinocchio
    computes on the CPU whatever the device of ours)."""
    assert libraries.installed(library) is not None, f"{library} is a dev dependency (pip install -e '.[dev]')"
    q = robot.sample_q(32, seed=5)
    ours = Kinematics(robot, skin, device=device).points(q)
    got = _library_points(library, robot, skin, q, device)
    assert got.shape == ours.shape == (32, skin.n_points, 3)
    assert np.abs(got - ours).max() <= bench_sections.LIBRARY_AGREEMENT_M


@pytest.mark.parametrize("library", list(libraries.LIBRARIES))
def test_library_points_follow_mimic_joints(library, tmp_path):
    """A gripper whose two mimic joints follow one leader with multipliers -2 and 10 and offsets: each library sees
    the followers as ordinary joints and is given ``multiplier * q + offset``; its MPs equal ours, and without the
    mimic rule (followers at the leader's value) they would not."""
    assert libraries.installed(library) is not None, f"{library} is a dev dependency (pip install -e '.[dev]')"
    path = tmp_path / "gripper.urdf"
    path.write_text(GRIPPER)
    robot = Robot.from_file(path)
    skin = Skin.sample(robot, spacing=0.01)
    q = np.array([[0.01], [0.027], [0.05]], np.float32)
    ours = Kinematics(robot, skin).points(q)
    assert np.abs(_library_points(library, robot, skin, q, "cpu") - ours).max() <= bench_sections.LIBRARY_AGREEMENT_M
    plain = {name: (leader, 1.0, 0.0) for name, (leader, _, _) in robot.mimic.items()}
    robot.mimic = plain  # the library's input without the mimic rule
    assert np.abs(_library_points(library, robot, skin, q, "cpu") - ours).max() > 1e-3


def test_library_joint_columns_name_unknown_joints(robot):
    cols, scale, offset = libraries.joint_columns(robot, robot.joint_names[::-1])
    np.testing.assert_array_equal(cols, np.arange(robot.dof_count)[::-1])
    assert (scale == 1).all() and (offset == 0).all()
    with pytest.raises(ValueError, match="joint 'elbow_typo'"):
        libraries.joint_columns(robot, ["elbow_typo"])


def test_missing_library_gives_a_row_not_a_crash(robot, skin, monkeypatch):
    monkeypatch.setattr(libraries, "installed", lambda library: None)
    ctx = bench_sections.Context("cpu", quick=True, _robot=robot, _skin=skin)
    rows: list = []
    bench_sections.run_libraries(ctx, rows)
    assert [(r["library"], r["status"]) for r in rows] == [(lib, "not installed") for lib in libraries.LIBRARIES]
    table = libraries.format_table(rows)
    assert table.count("not installed") == len(libraries.LIBRARIES)
    targets = bench_sections.targets_libraries(ctx, rows)
    assert all(not t["applicable"] and not t["met"] and t["note"] == "not installed" for t in targets)


@pytest.mark.slow
def test_jacobian_rows_agree_with_baselines(run):
    report, _, _ = run
    rows = report["sections"]["jacobian"]["rows"]
    n_points = report["sections"]["fk"]["rows"][0]["n_points"]
    assert {r["n_points"] for r in rows} == {16, n_points}
    for r in rows:
        for key in ("max_abs_err_warp", "max_abs_err_torch", "max_abs_err_autodiff", "max_abs_diff_warp_torch"):
            assert 0.0 <= r[key] < TOL_JAC, (key, r[key])
        assert r["max_abs_err_warp_points_m"] < TOL_FK_M
        for key in ("warp_ms", "torch_ms", "autodiff_ms", "warp_jacobians_per_s"):
            assert _finite_positive(r[key]), (key, r[key])


@pytest.mark.slow
def test_ik_rows_compare_both_solvers(run):
    report, _, _ = run
    rows = report["sections"]["ik"]["rows"]
    solve = [r for r in rows if r["table"] == "solve"]
    assert {r["solver"] for r in solve} == {"ours", "newton"}
    assert all(_finite_positive(r["ms_per_solve"]) and 0 <= r["within_1mm"] <= 1 for r in solve)
    assert any(r["table"] == "traverse" for r in rows)


@pytest.mark.slow
def test_targets_have_booleans(run):
    report, markdown, _ = run
    fk = report["sections"]["fk"]["targets"]
    assert len(fk) == 2 and all(not t["applicable"] and t["met"] is False for t in fk)  # GPU-only targets on CPU
    assert fk[0]["value"] > 0  # the torch/Warp ratio is still reported
    for t in report["targets"]:
        assert isinstance(t["target"], str) and isinstance(t["met"], bool) and isinstance(t["applicable"], bool)
        assert t["value"] is None or math.isfinite(t["value"])
    assert "## Targets" in markdown and "| fk | skin FK >= 10x torch" in markdown
    assert "## fk: " in markdown and "torch/Warp" in markdown and "torch.func/Warp" in markdown


def test_target_helper_and_peak_table():
    benchutil = util
    assert benchutil.target("t", 0.4, 0.5, "<=", "ms")["met"] is True
    assert benchutil.target("t", 0.6, 0.5, "<=", "ms")["met"] is False
    assert benchutil.target("t", 12.0, 10.0, ">=", "x", applicable=False)["met"] is False
    assert benchutil.target("t", None, 10.0)["met"] is False
    assert benchutil.target("t", float("nan"), 10.0)["value"] is None
    assert benchutil.peak_bandwidth("NVIDIA H100 80GB HBM3")[1] == pytest.approx(3.35e12)
    assert benchutil.peak_bandwidth("NVIDIA H100 PCIe")[1] == pytest.approx(2.0e12)
    assert benchutil.peak_bandwidth("NVIDIA H200")[1] == pytest.approx(4.8e12)
    assert benchutil.peak_bandwidth("NVIDIA GH200 480GB")[0] == "GH200"
    assert benchutil.peak_bandwidth("Intel(R) Xeon(R)") is None


def test_control_rate_from_rows():
    bench = bench_sections
    rows = [
        {"envs": 1, "mode": "eager", "controller": "dls", "steps_per_s": 300.0, "ms_per_step": 3.3},
        {"envs": 1, "mode": "captured", "controller": "dls", "steps_per_s": 1500.0, "ms_per_step": 0.67},
        {"envs": 64, "mode": "captured", "controller": "dls", "steps_per_s": 5000.0, "ms_per_step": 0.2},
    ]
    hz, where = bench.control_rate_hz(rows)
    assert hz == 1500.0 and "captured" in where
    assert bench.control_rate_hz([{"envs": 1, "ms_per_step": 2.0}])[0] == pytest.approx(500.0)
    assert bench.control_rate_hz([{"envs": 8, "steps_per_s": 9.0}]) == (None, "")
    fast = {"envs": 1, "mode": "captured", "steps_per_s": 2000.0, "substeps": 2, "collide": "step"}
    assert bench.control_rate_hz([*rows, fast], substeps=5, collide="substep")[0] == 1500.0
    assert bench.control_rate_hz([*rows, fast], substeps=2, collide="step")[0] == 2000.0


def test_fast_scene_row_is_the_scenes_fast_setting():
    from mgwarp.sim import SceneConfig

    fast, config = bench_sections.FAST_SCENE, SceneConfig().fast()
    assert config.collide_every == config.substeps == fast["substeps"]
    assert fast["collide"] == "step"  # bench_control: collide_every = substeps


def test_failing_section_is_reported_and_others_run(tmp_path, monkeypatch):
    bench = bench_sections

    def boom(ctx, rows):
        rows.append({"partial": 1})
        raise RuntimeError("kernel exploded")

    def fine(ctx, rows):
        rows.append({"x": 1.0})
        return ["a note"]

    sections = {
        "fk": bench.Section("fk", "broken", boom, lambda rows: "| x |", bench.targets_fk),
        "data": bench.Section("data", "fine", fine, lambda rows: "| x |\n|---:|\n| 1 |", bench._no_targets),
    }
    monkeypatch.setattr(bench, "make_sections", lambda: sections)
    out = tmp_path / "r.json"
    assert _tool("bench").main(["--device", "cpu", "--only", "fk,data", "--json", str(out)]) == 1
    report = json.loads(out.read_text())
    fk, data = report["sections"]["fk"], report["sections"]["data"]
    assert fk["status"] == "error" and "kernel exploded" in fk["error"] and fk["rows"] == [{"partial": 1}]
    assert len(fk["targets"]) == 2 and all(t["met"] is False and "section failed" in t["note"] for t in fk["targets"])
    assert data["status"] == "ok" and data["notes"] == ["a note"]


def test_synchronize_and_measure_work_before_warp_starts(device):
    """A torch-only benchmark (tools/bench_backbones.py) times with ``util.measure`` in a process where Warp's
    runtime was never started: synchronising must not need it (it once failed every CUDA row with
    ``'NoneType' object has no attribute 'get_device'``)."""
    code = (
        "import torch\n"
        "from mgwarp.bench import util\n"
        f"dev = {device!r}\n"
        "x = torch.ones(64, 64, device=dev)\n"
        "util.synchronize(dev)\n"
        "t = util.measure(lambda: x @ x, dev, clock='torch', warmup=1, repeats=3, inner=1)\n"
        "assert t.repeats == 3 and t.median_s > 0, t\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.strip().endswith("ok"), done.stderr[-2000:]
