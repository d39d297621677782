"""The benchmark scripts run and their baselines agree with the kernels (no timing asserted)."""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from mgwarp.bench import backbones
from mgwarp.cli import main as mgwarp_main


def _load(name: str):
    path = Path(__file__).resolve().parents[1] / "tools" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _tiny_run(tmp_path: Path, pairs: int):
    """(robot, skin, dataset folder, run directory): a dataset of ``pairs`` pairs of 200-step traversals on an
    80 mm skin and a tiny model trained one epoch on it."""
    from mgwarp import Robot, Skin
    from mgwarp.data.store import generate_dataset
    from mgwarp.data.stream import DatasetPairs
    from mgwarp.data.traversal import TraversalConfig
    from mgwarp.train import TrainConfig, train

    robot = Robot.default()
    skin = Skin.sample(robot, spacing=0.08)
    data = tmp_path / "data"
    generate_dataset(
        data, pairs, robot, skin, traversal=TraversalConfig(steps=200), traversals_per_shard=16, progress=False
    )
    model = {"width": 32, "depth": 1, "encoder_hidden": 0}
    config = TrainConfig(
        preset=None, model=model, epochs=1, batch_size=128, out_dir=str(tmp_path / "run"), progress=False
    )
    run = train(config, DatasetPairs(data, "train", batch_size=128), None, robot, skin)["run_dir"]
    return robot, skin, data, run


def test_bench_fk_rows_agree(device, monkeypatch):
    bench = importlib.import_module("mgwarp.bench.fk")
    rows = bench.run(device, [1, 3, 7], repeats=1, spacing=0.05)
    assert [r["batch"] for r in rows] == [1, 3, 7] and rows[0]["n_points"] == 249
    for r in rows:
        assert r["max_abs_err_warp_m"] < 1e-5 and r["max_abs_err_torch_m"] < 1e-5
        # candidate layouts: every entry written (poisoned first), the same points as the float64 reference
        assert list(r["candidates"]) == list(bench.CANDIDATES)
        assert all(c["max_abs_err_m"] < 1e-5 and c["ms"] > 0 for c in r["candidates"].values())
    assert "torch/Warp" in bench.format_table(rows) and "1-D launch [ms]" in bench.format_table(rows)


def test_bench_jacobian_rows_agree(device):
    bench = importlib.import_module("mgwarp.bench.fk")
    rows = bench.run_jacobian(device, [3], [5, None], repeats=1, spacing=0.05, warmup=1)
    assert [r["n_points"] for r in rows][0] == 5
    for r in rows:
        assert r["max_abs_err_warp"] < 1e-4 and r["max_abs_err_torch"] < 1e-4 and r["max_abs_err_autodiff"] < 1e-4
        assert r["max_abs_err_warp_points_m"] < 1e-5 and r["warp_ms"] > 0
    assert "torch.func/Warp" in bench.format_jacobian_table(rows)


def test_benchutil_measure_clocks(device):
    """Every clock gives positive per-call times on every device (CUDA events on GPU), with a calibrated inner."""
    import torch

    benchutil = importlib.import_module("mgwarp.bench.util")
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


def test_bench_ddp_regenerates_until_the_train_split_is_big_enough(tmp_path, monkeypatch):
    import json

    tool = importlib.import_module("mgwarp.bench.ddp")
    made = []

    def fake_dataset(out, pairs, device, spacing, threads):  # a lumpy split: 60% of the pairs in train
        made.append(pairs)
        out.mkdir(parents=True)
        shard = {"n_pairs": pairs, "n_pairs_by_split": [int(0.6 * pairs), pairs - int(0.6 * pairs), 0]}
        (out / "manifest.json").write_text(json.dumps({"shards": [shard]}))
        return out

    monkeypatch.setattr(tool, "make_dataset", fake_dataset)
    data = tool.make_dataset_for(tmp_path / "data", 640, "cpu", None, 1)
    assert len(made) == 2 and tool.train_split_pairs(data) >= 640
    with pytest.raises(RuntimeError, match="no dataset with 640 train pairs after 1 tries"):
        tool.make_dataset_for(tmp_path / "again", 640, "cpu", None, 1, tries=1)


@pytest.mark.slow
def test_bench_help_describes_every_option_without_the_warp_banner():
    import sys

    tools = Path(__file__).resolve().parents[1] / "tools"
    for name, options in [
        ("bench_control", ["--device", "--controller", "--modes"]),
        ("bench_data", ["--device", "--pairs", "--traversals-per-shard", "--batch-size", "--batches"]),
    ]:
        run = subprocess.run([sys.executable, str(tools / f"{name}.py"), "--help"], capture_output=True, text=True)
        assert run.returncode == 0 and "initialized" not in run.stdout + run.stderr, name
        lines = run.stdout.split("options:")[1].splitlines()
        for option in options:
            line = next(i for i, text in enumerate(lines) if text.strip().startswith(option))
            assert "default" in " ".join(lines[line : line + 3]), (name, option)


@pytest.mark.slow
def test_probe_learned_law_tables_and_skin_check(tmp_path, capsys):
    import dataclasses
    import json

    import torch

    from mgwarp.control.controllers import LearnedController
    from mgwarp.control.learned import PolicyConfig
    from mgwarp.kinematics import Kinematics

    tool = importlib.import_module("mgwarp.studies.probe")
    robot, skin, _, run = _tiny_run(tmp_path, 2000)

    law = PolicyConfig(iterations=1, gain=0.5, structural_zero=False)  # the one-shot law the tool probes
    controller = LearnedController(robot, skin, run, policy=law)
    kin = Kinematics(robot, skin)
    q0, qg, intervals = tool.goal_pairs(robot, skin, str(tmp_path / "data"), 4, seed=0)
    assert q0.shape == qg.shape == (4, robot.dof_count) and ((10 <= intervals) & (intervals <= 150)).all()
    m0, mg = kin.points(q0), kin.points(qg)
    batch = controller.command_numpy(q0, m0, mg)
    for i in range(4):  # the batch path is the per-env law
        assert np.allclose(batch[i], controller.command_numpy(q0[i], m0[i], mg[i]), atol=1e-6)
        with torch.no_grad():
            dq = controller.model(torch.as_tensor(m0[i])[None], torch.as_tensor(mg[i] - m0[i])[None])[0].numpy()
        expected = np.clip(q0[i] + np.clip(0.5 * dq, -0.02, 0.02), *robot.joint_limits.T)
        assert np.allclose(batch[i], expected, atol=1e-6)

    results = tool.probe(controller, kin, q0, qg, [0.0, 0.5], steps=3)
    assert results[0.0]["error"].shape == (4, 4)
    assert np.array_equal(results[0.0]["error"][-1], results[0.0]["error"][0])  # gain 0 never moves
    assert not np.array_equal(results[0.5]["q_final"], q0)

    out = tmp_path / "probe"
    argv = ["--checkpoint", run, "--data", str(tmp_path / "data"), "--gains", "0,0.5", "--steps", "2", "--pairs", "3"]
    assert mgwarp_main(["study", "probe", *argv, "--out", str(out)]) == 0
    text = (out / "probe.md").read_text()
    assert "| gain | pairs | start error median [mm] | final median [mm] |" in text
    assert all(f"| {name} |" in text for name in robot.joint_names) and (out / "convergence.png").stat().st_size > 0
    record = json.loads((out / "probe.json").read_text())
    assert record["gains"]["0"]["final_error_mm"] == record["gains"]["0"]["start_error_mm"]

    other = dataclasses.replace(skin, local_position=skin.local_position + np.float32(0.01))
    other.save(tmp_path / "other.npz")
    assert mgwarp_main(["study", "probe", *argv, "--skin", str(tmp_path / "other.npz"), "--out", str(out)]) == 2
    assert "has another skin than" in capsys.readouterr().err


def test_precompile_cuda_writes_cubins_where_warp_looks(robot, skin, tmp_path, capsys):
    """tools/precompile_cuda.py: CUBINs under CACHE/<warp version>/<module dir>/, named as Warp's loader names
    them for a CUDA device of that arch (module hash at CUDA's default block size); bad arches are named."""
    import warp as wp

    from mgwarp.kernels import fk
    from mgwarp.kinematics import Kinematics

    pre = _load("precompile_cuda")
    Kinematics(robot, skin).points(np.zeros(robot.dof_count, np.float32))  # loads the FK module on the CPU
    module = wp.get_module(fk.__name__)
    assert module in pre.loaded_modules()
    cache_dir = wp.config.kernel_cache_dir
    try:
        (row,) = pre.compile_modules([module], [90], tmp_path, workers=1)
    finally:
        wp.config.kernel_cache_dir = cache_dir
    assert "error" not in row, row
    ident = module.get_module_identifier(block_dim=module.options["block_dim"])
    cubin = tmp_path / wp.config.version / ident / f"{ident}.sm90.cubin"
    assert cubin.stat().st_size > 1000 and [str(cubin)] == row["files"]
    try:  # a second block size (as newton.ik's tiled LM launch uses): a second binary, named for that size
        (row,) = pre.compile_modules([module], [90], tmp_path, workers=1, block_dims=lambda m: [256, 32])
    finally:
        wp.config.kernel_cache_dir = cache_dir
    ident32 = module.get_module_identifier(block_dim=32)
    assert ident32 != ident and row["files"][1] == str(tmp_path / wp.config.version / ident32 / f"{ident32}.sm90.cubin")
    assert module.options["block_dim"] == 256
    assert pre.launch_block_dims(module) == [256]
    lm = type("M", (), {"name": "_lm_solve_tiled_14_17_ce43e674", "options": {"block_dim": 256}})()
    assert pre.launch_block_dims(lm) == [32]
    assert pre.main(["--arch", "9"]) == 2
    assert "--arch takes compute capabilities" in capsys.readouterr().err


def test_profile_round_times_rounds_and_names_the_hot_functions(capsys):
    """tools/profile_round.py on the CPU with two small rounds: a row per round, and the profile of the last."""
    prof = _load("profile_round")
    assert prof.main(["--device", "cpu", "--traversals", "2", "--rounds", "2", "--top", "10"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert [r.split("|")[1].strip() for r in rows] == ["0", "1"]
    assert all(int(r.split("|")[2]) == 2 for r in rows)
    assert "profile of round 1" in out and "next_round" in out and "advance" in out
    assert prof.main(["--device", "cpu", "--rounds", "0"]) == 2
    assert "--rounds and --traversals must be >= 1" in capsys.readouterr().err


@pytest.mark.slow
def test_split_gap_fresh_pairs_and_table(tmp_path, capsys):
    from mgwarp.data.pairs import FRESH_PAIRS_SEED, IntervalMixture, fresh_pairs
    from mgwarp.data.stream import DatasetPairs
    from mgwarp.train import evaluate

    tool = importlib.import_module("mgwarp.studies.split_gap")
    robot, skin, data, run = _tiny_run(tmp_path, 3000)

    source = DatasetPairs(data, "train", batch_size=64, shuffle=False)
    fresh = fresh_pairs(source.split_data, IntervalMixture(), seed=5)
    own = {tuple(p) for p in source.split_data.pairs.tolist()}
    assert len(fresh) > 0.8 * len(source.split_data.pairs) and not own & {tuple(p) for p in fresh.tolist()}
    interval = fresh[:, 1] - fresh[:, 0]
    assert ((10 <= interval) & (interval <= 150)).all()
    assert np.array_equal(fresh[:, 0] // 200, fresh[:, 1] // 200)  # within one traversal
    paired = set((source.split_data.pairs[:, 0] // 200).tolist())
    assert len(paired) < len(source.split_data.traversal_id)  # the dataset, cut at 3000 pairs, stores unpaired ones
    assert set((fresh[:, 0] // 200).tolist()) == paired  # fresh pairs only where the model trained

    rows = tool.split_gap(run, str(data), pairs=10**6, batch_size=64, device="cpu", seed=0)
    assert list(rows) == ["train pairs", "fresh pairs, train traversals", "val pairs", "test pairs"]
    reference = evaluate(run, source, robot, skin)  # every training pair, in the dataset's order
    assert rows["train pairs"]["samples"] == len(source.split_data.pairs)
    assert rows["train pairs"]["loss"] == pytest.approx(reference["loss"], rel=1e-6)
    fresh_default = fresh_pairs(source.split_data, IntervalMixture(), FRESH_PAIRS_SEED)
    assert rows["fresh pairs, train traversals"]["samples"] == len(fresh_default) > 0
    assert rows["train pairs"]["traversals"] == rows["fresh pairs, train traversals"]["traversals"] == len(paired)

    gap = ["study", "split-gap", "--run", run, "--data", str(data), "--pairs", "100", "--out", str(tmp_path / "gap")]
    assert mgwarp_main(gap) == 0
    table = (tmp_path / "gap" / "split_gap.md").read_text()
    assert "| fresh pairs, train traversals |" in table and "| 100 / " in table
    assert json.loads((tmp_path / "gap" / "split_gap.json").read_text())["val pairs"]["samples"] <= 100
    assert mgwarp_main(["study", "split-gap", "--run", str(tmp_path / "missing"), "--data", str(data)]) == 2
    assert "missing" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_data_compares_worker_processes_with_one(robot):
    from mgwarp import Skin

    bench = importlib.import_module("mgwarp.bench.data")
    skin = Skin.sample(robot, spacing=0.08)
    row = bench.run("cpu", 3000, 4, batch_size=64, batches=1, robot=robot, skin=skin, workers=2)
    assert row["workers"] == 2 and row["workers_generate_s"] > 0 and row["shards"] > 1
    assert row["workers_speedup"] == pytest.approx(row["generate_s"] / row["workers_generate_s"])
    assert "2: " in bench.format_table([row])


def test_gpu_model_join_checks_the_parts(tmp_path):
    """`tools/remote/gpu_model.sh --join` rebuilds the model file the GPU call split into 15 MiB parts, or refuses."""
    import subprocess

    script = Path(__file__).resolve().parents[1] / "tools" / "remote" / "gpu_model.sh"
    data = np.random.default_rng(0).bytes(33 * 2**20)  # three parts: 15 + 15 + 3 MiB
    (tmp_path / "best.safetensors").write_bytes(data)
    digest = subprocess.run(["sha256sum", "best.safetensors"], cwd=tmp_path, check=True, capture_output=True)
    (tmp_path / "best.sha256").write_bytes(digest.stdout)
    subprocess.run(["split", "-b", "15M", "-d", "best.safetensors", "best.safetensors.part."], cwd=tmp_path, check=True)
    (tmp_path / "best.safetensors").unlink()
    assert len(list(tmp_path.glob("best.safetensors.part.*"))) == 3
    assert subprocess.run(["bash", str(script), "--join", str(tmp_path)], capture_output=True).returncode == 0
    assert (tmp_path / "best.safetensors").read_bytes() == data
    (tmp_path / "best.safetensors.part.02").unlink()  # a part missing
    done = subprocess.run(["bash", str(script), "--join", str(tmp_path)], capture_output=True, text=True)
    assert done.returncode == 1 and "do not make the file" in done.stderr
    usage = subprocess.run(["bash", str(script), "--help"], capture_output=True, text=True)
    assert usage.returncode == 0 and "--join DIR" in usage.stdout


@pytest.mark.slow
def test_bench_backbones_times_every_cnn_path_and_projects_a_full_run(tmp_path, capsys):
    bench = backbones
    out = tmp_path / "bb.json"
    assert (
        _load("bench_backbones").main(
            ["--quick", "--device", "cpu", "--backbones", "cnn", "--points", "64", "--json", str(out)]
        )
        == 0
    )
    rows = json.loads(out.read_text())["rows"]
    assert [(r["preset"], r["upsample"], r["layout"], r["cudnn_benchmark"], r["default"]) for r in rows] == [
        ("cnn_resnet18", "interpolate", "ncl", False, False),
        ("cnn_resnet18", "matmul", "ncl", False, False),
        ("cnn_resnet18", "matmul", "channels_last", False, True),
    ]
    assert rows[0]["speedup"] == 1.0
    for r in rows:
        assert r["step_ms"] > 0 and r["n_points"] == 64 and r["batch_size"] == 4 and not r["graphed"]
        assert r["speedup"] == pytest.approx(rows[0]["step_ms"] / r["step_ms"])
        assert r["run_s"] == pytest.approx(bench.RUN_STEPS * r["step_ms"] / 1000)
        assert r["study_s"] == pytest.approx(bench.SEEDS * r["run_s"])
        assert r["tflop_per_step"] > 3 * 4 * r["gflops_per_sample"] / 1e3 * 0.9  # about 3x the forward, x batch 4
        assert r["flop_bound_ms"] is None and r["peak_mem_gib"] is None  # no bf16 peak, no CUDA memory on the CPU
    report = capsys.readouterr().out
    assert "- cnn_resnet18: 11.24M parameters" in report
    assert "| cnn_resnet18 | upsample interpolate, Conv1d | eager | off |" in report
    assert "| cnn_resnet18 | upsample matmul, channels last (default) | eager | off |" in report
    model = bench._build("cnn_resnet18", 64, 14, "cpu", {"upsample": "interpolate", "layout": "ncl"})
    assert (model.backbone.upsample, model.backbone.layout) == ("interpolate", "ncl")
    assert type(model.backbone).layout == "channels_last"  # set on the module, not its class


@pytest.mark.slow
def test_bench_backbones_times_every_gnn_path(tmp_path):
    bench = backbones
    seen = []  # the report is rewritten after every row
    on_row = lambda r: seen.append([x["error"] for x in r])  # noqa: E731
    rows = bench.run(["gnn"], "cpu", batch_size=2, n_points=32, steps=1, on_row=on_row)
    assert [errors.count(None) for errors in seen] == [1, 2, 3, 4, 5, 6, 7, 8, 9]
    assert seen[0] == ["skipped: not timed yet"] * 8 + [None]  # the default first, listed last
    assert [(r["aggregate"], r["gather"], r["group"], r["score_columns"], r["error"]) for r in rows] == [
        ("gather", "float32", None, None, None),
        ("gather", "compute dtype", None, None, None),
        ("embedding_bag", None, None, None, None),
        ("gather_table", "compute dtype", None, None, None),
        ("grouped", None, 8, 64, None),
        ("union", None, 16, 8, None),
        ("union", None, 8, 64, None),
        ("union", None, 32, 64, None),
        ("union", None, 16, 64, None),
    ]
    assert rows[0]["speedup"] == 1.0 and all(r["step_ms"] > 0 for r in rows)
    table = bench.format_table(rows)
    assert "| gather compute dtype, index-add backward, encoders summed |" in table
    assert "| embedding_bag sums, encoders summed |" in table
    default = "products of 16 nodes' neighbour unions, Z-order, heads-first softmax, score product of 64 columns, "
    default += "encoders as one product"
    assert f"| {default} (default) |" in table
    model = bench._build("gnn_gat4x128", 32, 14, "cpu", {"aggregate": "gather", "gather": "float32", "fused": False})
    assert [(layer.aggregate, layer.gather_in_compute_dtype) for layer in model.backbone.layers] == [
        ("gather", False)
    ] * 4
    assert not model.fusion.fused and type(model.fusion).fused
    model = bench._build("gnn_gat4x128", 32, 14, "cpu", {"aggregate": "grouped", "group": 4})
    assert [(layer.aggregate, layer.group) for layer in model.backbone.layers] == [("grouped", 4)] * 4
    model = bench._build("gnn_gat4x128", 32, 14, "cpu", {"aggregate": "union", "group": 32, "score_columns": 8})
    assert [(layer.aggregate, layer.union_group, layer.score_columns) for layer in model.backbone.layers] == [
        ("union", 32, 8)
    ] * 4


def test_bench_backbones_plan_times_the_defaults_first_and_reports_them_last_per_preset():
    """On CUDA: the defaults' CUDA-graph rows first, then the CNN's and GNN's defaults compiled, then the older
    paths (the CNN's matrix paths also with cuDNN's benchmark on), then the defaults' eager rows; in the report
    each preset's eager row comes first and its default's CUDA-graph row last (a reader taking a preset's last
    matching row takes the sweep's time)."""
    bench = backbones
    wanted = bench.plan(["mlp", "cnn", "gnn"], cuda=True)
    first = [(r["preset"], r["graphed"]) for r in wanted[:3]]
    assert first == [("mlp_1_5m", True), ("cnn_resnet18", True), ("gnn_gat4x128", True)]
    assert all(r["default"] and not r["cudnn_benchmark"] and not r["compiled"] for r in wanted[:3])
    compiled = [(r["preset"], r["graphed"], r["default"]) for r in wanted if r["compiled"]]
    assert (
        compiled
        == [("cnn_resnet18", True, False), ("gnn_gat4x128", True, False)]
        == [(r["preset"], r["graphed"], r["default"]) for r in wanted[3:5]]
    )
    assert not any(r["compiled"] for r in bench.plan(["cnn", "gnn"], cuda=False))
    assert [r["graphed"] for r in wanted[-3:]] == [False] * 3 and all(r["default"] for r in wanted[-3:])
    cnn = [r for r in wanted if r["backbone"] == "cnn"]
    assert sorted((r["upsample"], r["layout"], r["cudnn_benchmark"], r["graphed"]) for r in cnn) == [
        ("interpolate", "ncl", False, True),
        ("matmul", "channels_last", False, False),
        ("matmul", "channels_last", False, True),
        ("matmul", "channels_last", False, True),  # compiled
        ("matmul", "channels_last", True, True),
        ("matmul", "ncl", False, True),
        ("matmul", "ncl", True, True),
    ]
    timed = [{**r, "step_ms": 1.0 + i} for i, r in enumerate(wanted)]
    for preset in ("mlp_1_5m", "cnn_resnet18", "gnn_gat4x128"):
        mine = [r for r in bench.ordered(timed) if r["preset"] == preset]
        assert not mine[0]["graphed"] and mine[-1]["default"] and mine[-1]["graphed"] and not mine[-1]["compiled"]
    assert [r["graphed"] for r in bench.plan(["cnn"], cuda=False)] == [False] * 3


def test_bench_backbones_skips_the_rows_past_its_budget(capsys):
    bench = backbones
    rows = bench.run(["mlp", "gnn"], "cpu", batch_size=2, n_points=32, steps=1, budget_s=0.0)
    assert [r["error"] for r in rows] == ["skipped: the budget of 0 s was spent"] * 10
    assert all(r["step_ms"] is None and r["speedup"] is None for r in rows)
    assert bench.format_table(rows).count("| skipped: skipped: the budget") == 0
    assert bench.format_table(rows).count("| skipped: the budget of 0 s was spent |") == 10


def test_bench_backbones_rounds_take_turns_and_report_the_median(monkeypatch):
    bench = backbones
    calls, times = [], iter([10.0, 50.0, 30.0, 25.0, 20.0, 20.0, 40.0, 50.0])  # samples/s of each timing in order

    def timed(model, batch, **kwargs):
        calls.append(type(model.backbone).__name__)
        return next(times)

    monkeypatch.setattr(bench, "bench_training", timed)
    rows = bench.run(["mlp", "transformer"], "cpu", batch_size=2, n_points=16, steps=1, rounds=2)
    assert calls == ["MLPBackbone"] + ["TransformerBackbone"] * 3 + ["MLPBackbone"] + ["TransformerBackbone"] * 3
    by_path = {(r["preset"], r["expand_by"], r["split"]): r for r in rows}
    mlp = by_path["mlp_1_5m", None, None]
    assert mlp["step_ms_rounds"] == [200.0, 100.0] and mlp["step_ms"] == 150.0  # 2 samples / (10, 20) per s
    assert by_path["transformer_6x512", "broadcast", "unbind"]["step_ms_rounds"] == [40.0, 100.0]  # the default first
    repeat = by_path["transformer_6x512", "repeat_interleave", "permute"]
    assert repeat["step_ms_rounds"] == pytest.approx([2000 / 30, 50.0])
    assert by_path["transformer_6x512", "broadcast", "permute"]["step_ms_rounds"] == pytest.approx([80.0, 40.0])
    with pytest.raises(ValueError, match="rounds must be >= 1"):
        bench.run(["mlp"], "cpu", rounds=0)


def test_bench_backbones_states_the_flop_bound_time_at_the_named_gpus_bf16_peak():
    bench = backbones
    assert bench.peak_bf16_flops("NVIDIA H100 80GB HBM3") == pytest.approx(989.4e12)
    assert bench.peak_bf16_flops("NVIDIA H100 PCIe") == pytest.approx(756e12)
    assert bench.peak_bf16_flops("NVIDIA H200") == pytest.approx(989.4e12)
    assert bench.peak_bf16_flops("AMD EPYC (2 logical cores)") is None
    row = {"preset": "cnn_resnet18", "backbone": "cnn", "default": True, "step": "CUDA graph, bf16 autocast"}
    row.update(dict.fromkeys(bench.PATH_FIELDS), upsample="matmul", layout="channels_last", cudnn_benchmark=False)
    row.update(error=None, step_ms=4.0, samples_per_s=64000.0, speedup=2.0, flop_bound_ms=1.0, peak_mem_gib=3.25)
    row.update(run_s=80.0, study_s=240.0)
    line = bench.format_table([row]).splitlines()[-1]
    assert "| 4.00 | 64,000 | 2.00x | 1.00 | 25% | 3.2 GiB | 80 s | 4.0 min |" in line


@pytest.mark.slow
def test_gpu_backbones_script_writes_one_markdown_and_one_json(tmp_path):
    """`tools/remote/gpu_backbones.sh` here on the CPU, with no time for any row (BUDGET 0) and no data: the report and
    its JSON in $OUT, every row and profile listed as skipped, and nothing else there."""
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "OUT": str(tmp_path / "out"), "SWEEP_ROOT": str(tmp_path / "sweep"), "DEVICE": "cpu"}
    env["DATA"] = "0"
    done = subprocess.run(
        ["bash", "tools/remote/gpu_backbones.sh", "0"], cwd=root, env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["backbones.json", "backbones.md"]
    report = json.loads((tmp_path / "out" / "backbones.json").read_text())
    assert len(report["rows"]) == 16 and all(r["error"].startswith("skipped") for r in report["rows"])
    assert set(report["profiles"]) == {"mlp_1_5m", "cnn_resnet18", "transformer_6x512", "gnn_gat4x128"}
    assert "bench_backbones.py: status 0" in done.stdout and "| skipped: the budget of 0 s was spent |" in done.stdout
    bad = subprocess.run(
        ["bash", "tools/remote/gpu_backbones.sh", "soon"], cwd=root, env=env, capture_output=True, text=True
    )
    assert bad.returncode == 1 and "BUDGET must be a whole number" in bad.stderr


@pytest.mark.slow
def test_bench_backbones_reports_a_failing_variant_and_runs_the_others(tmp_path, monkeypatch, capsys):
    bench = backbones
    real = bench.bench_training

    def fails_for_interpolate(model, *args, **kwargs):
        if getattr(model.backbone, "upsample", None) == "interpolate":
            raise RuntimeError("out of memory")
        return real(model, *args, **kwargs)

    monkeypatch.setattr(bench, "bench_training", fails_for_interpolate)
    rows = bench.run(["cnn", "mlp"], "cpu", batch_size=2, n_points=32, steps=1)
    assert [(r["preset"], r["error"]) for r in rows] == [
        ("cnn_resnet18", "RuntimeError: out of memory"),
        ("cnn_resnet18", None),
        ("cnn_resnet18", None),
        ("mlp_1_5m", None),
    ]
    assert rows[1]["step_ms"] > 0 and rows[1]["speedup"] is None and rows[3]["speedup"] == 1.0
    table = bench.format_table(rows)
    assert "failed: RuntimeError: out of memory" in table
    matmul = next(line for line in table.splitlines() if "| upsample matmul, Conv1d |" in line)
    assert matmul.split("|")[7].strip() == "—"  # no speed against a reference that failed


def test_bench_backbones_profile_lists_where_a_step_spends_its_time(tmp_path):
    out, report = tmp_path / "bb.json", tmp_path / "profile.md"
    args = ["--quick", "--device", "cpu", "--backbones", "mlp", "--points", "32", "--steps", "1"]
    assert _load("bench_backbones").main([*args, "--json", str(out), "--profile", str(report)]) == 0
    profiled = json.loads(out.read_text())["profiles"]["mlp_1_5m"]
    assert profiled["step_ms"] > 0 and profiled["busy_ms"] is None and profiled["kind"] == "operator (CPU self time)"
    rows = profiled["rows"]
    assert 1 <= len(rows) <= 12 and all(r["ms_per_step"] > 0 and 0 < r["share"] <= 1 for r in rows)
    assert [r["ms_per_step"] for r in rows] == sorted((r["ms_per_step"] for r in rows), reverse=True)
    assert sum(r["share"] for r in rows) <= 1 + 1e-9
    assert any(r["name"] in ("aten::addmm", "aten::mm") for r in rows)  # an MLP's time is in its products
    text = report.read_text()
    assert "### mlp_1_5m" in text and "| operator (CPU self time) | ms/step | share | calls/step |" in text


def test_bench_backbones_profile_reports_a_failure_by_preset(monkeypatch):
    bench = backbones

    def fails(*args, **kwargs):
        raise RuntimeError("out of memory")

    monkeypatch.setattr(bench, "profile_step", fails)
    assert bench.profile(["mlp"], "cpu", 2, 16, 14) == {"mlp_1_5m": {"error": "RuntimeError: out of memory"}}


def _bench_control():
    return importlib.import_module("mgwarp.bench.control")


def test_bench_control_runs(device):
    """Rows per (worlds, mode): eager everywhere, captured on CUDA; the controller is part of a step."""
    bench = _bench_control()
    rows = bench.run(device, [1, 2], steps=2, warmup=1, spacing=0.05)
    modes = ["eager", "captured"] if wp.get_device(device).is_cuda else ["eager"]
    assert [(r["envs"], r["mode"]) for r in rows] == [(e, m) for e in (1, 2) for m in modes]
    assert all(
        r["steps_per_s"] > 0 and r["env_steps_per_s"] == pytest.approx(r["envs"] * r["steps_per_s"]) for r in rows
    )
    assert rows[0]["launches_per_step"] > 10
    table = bench.format_table(rows)
    assert "| dls | eager | 2 |" in table and "captured steps/s" in table and "controller alone" in table


@pytest.mark.slow
def test_bench_control_times_the_compiled_planner_beside_the_eager_one():
    """``planners=("eager", "compiled")``: a row each, told apart in the table, the compiled one built with
    ``compile_planner`` (its build time holds the compile); an unknown planner is named."""
    bench = _bench_control()
    rows = bench.run("cpu", [1], steps=2, warmup=1, spacing=0.05, modes=("eager",), planners=("eager", "compiled"))
    assert [r["planner"] for r in rows] == ["eager", "compiled"]
    assert rows[1]["build_s"] > rows[0]["build_s"] and all(r["steps_per_s"] > 0 for r in rows)
    table = bench.format_table(rows)
    assert "| dls | eager | 1 |" in table and "| dls | compiled | 1 |" in table
    with pytest.raises(ValueError, match="planners must be among"):
        bench.run("cpu", [1], steps=1, warmup=0, spacing=0.05, planners=("jit",))


@pytest.mark.slow
def test_bench_control_kernel_breakdown_and_scene_settings(capsys):
    """Kernel shares sum to one, the IK kernels are among them; several substep counts and a solver option from
    the command line give one labelled row each, fewer launches with fewer substeps and one collision pass."""
    bench = _bench_control()
    (row,) = bench.run("cpu", [1], steps=2, warmup=1, spacing=0.05, modes=("eager",), kernel_steps=2)
    kernels = row["kernels"]
    names = [k["name"] for k in kernels]
    assert any("solve_damped_step" in n for n in names) and any("assemble_normal_equations" in n for n in names)
    assert sum(k["share"] for k in kernels) == pytest.approx(1.0)
    assert [k["ms_per_step"] for k in kernels] == sorted((k["ms_per_step"] for k in kernels), reverse=True)
    assert kernels[0]["name"] in bench.format_kernels(row)
    common = ["--device", "cpu", "--envs", "1", "--steps", "2", "--warmup", "1", "--spacing", "0.05"]
    tool = _load("bench_control")
    assert tool.main([*common, "--substeps", "3", "2", "--solver-option", "warn_constraint_overflow=false"]) == 0
    out = capsys.readouterr().out
    assert "| steel, 3 substeps, warn_constraint_overflow=False | dls | eager | 1 |" in out
    every = bench.run("cpu", [1], steps=2, warmup=1, spacing=0.05, modes=("eager",), substeps=[3, 2])
    once = bench.run("cpu", [1], steps=2, warmup=1, spacing=0.05, modes=("eager",), substeps=3, collide="step")
    assert every[0]["launches_per_step"] > every[1]["launches_per_step"] > 0
    assert once[0]["launches_per_step"] < every[0]["launches_per_step"] and once[0]["collide"] == "step"
    with pytest.raises(SystemExit):
        tool.main([*common, "--solver-option", "no_equals_sign"])
    with pytest.raises(ValueError, match="SolverSteel has no option"):
        bench.run("cpu", [1], steps=1, warmup=0, spacing=0.05, modes=("eager",), solver_options={"bogus": 1})


def test_learned_oneshot_rates_the_shipped_model_on_both_pools(capsys):
    """tools/learned_oneshot.py: one row per pool (plain, collision-free) and model; the shipped model's median
    one-shot residual there is below 0.15 (RESULTS.md: 0.092 and 0.089)."""
    from mgwarp.control.controllers import SHIPPED_MODEL

    _load("learned_oneshot").main([f"shipped={SHIPPED_MODEL}"])
    rows = [line for line in capsys.readouterr().out.splitlines() if "one-shot median" in line]
    assert [r.split(":")[0] for r in rows] == ["fresh plain workspace pool", "fresh collision-free workspace pool"]
    assert all(float(r.split("median ")[1].split(",")[0]) < 0.15 for r in rows)
