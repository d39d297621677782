"""Training, checkpoints, resume, metrics and the train/eval/model CLI on a tiny in-test pair source (CPU)."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from mgwarp import Skin, train
from mgwarp.cli import build_parser
from mgwarp.model import PRESETS, CheckpointError, list_checkpoints
from mgwarp.train import TrainConfig, evaluate
from tests.train_support import TINY_MODEL, TinyPairs, kin, pairs, small_skin, tiny_config  # noqa: F401 (fixtures by name)


@pytest.mark.slow
def test_tiny_model_overfits(tmp_path, pairs, robot, small_skin):
    config = tiny_config(tmp_path, epochs=40, checkpoint_every=40, model=TINY_MODEL | {"noise_std": 0.0})
    summary = train.train(config, *pairs, robot, small_skin)
    history = summary["history"]
    assert len(history) == 40 and summary["steps"] == 40 * 4
    assert history[0]["train_loss"] / history[-1]["train_loss"] >= 10
    assert history[-1]["val_morph_err_mm"] > 0 and history[-1]["val_joint_err_deg"] > 0
    for name in ("config.json", "metrics.csv", "loss.png", "best.safetensors"):
        assert (tmp_path / name).is_file(), name
    assert len((tmp_path / "metrics.csv").read_text().splitlines()) == 41


@pytest.mark.slow
def test_resume_equals_uninterrupted_run(tmp_path, kin, pairs, robot, small_skin):
    _, val = pairs
    config = tiny_config(tmp_path / "a", epochs=4)
    full = train.train(config, TinyPairs(kin, 64, 16, seed=1), val, robot, small_skin)

    config_b = dataclasses.replace(config, out_dir=str(tmp_path / "b"))
    with pytest.raises(KeyboardInterrupt):
        train.train(config_b, TinyPairs(kin, 64, 16, seed=1, fail_at_epoch=2), val, robot, small_skin)
    assert [p.name for p in list_checkpoints(tmp_path / "b")] == ["epoch_0001", "epoch_0002"]
    with pytest.raises(ValueError, match="already holds a run"):
        train.train(config_b, TinyPairs(kin, 64, 16, seed=1), val, robot, small_skin)
    config_b = dataclasses.replace(config_b, checkpoint_every=2)  # the cadence may change on resume
    resumed = train.train(config_b, TinyPairs(kin, 64, 16, seed=1), val, robot, small_skin, resume=True)

    keys = ("step", "lr", "train_loss", "train_loss_g", "val_loss", "val_joint_err_deg", "val_morph_err_mm")
    assert [[r[k] for k in keys] for r in resumed["history"]] == [[r[k] for k in keys] for r in full["history"]]
    weights_a = load_file(Path(full["checkpoint"]) / "model.safetensors")
    weights_b = load_file(Path(resumed["checkpoint"]) / "model.safetensors")
    assert weights_a.keys() == weights_b.keys()
    assert all(torch.equal(weights_a[k], weights_b[k]) for k in weights_a)
    assert [p.name for p in list_checkpoints(tmp_path / "b")] == ["epoch_0002", "epoch_0004"]  # keep 2


@pytest.mark.slow
def test_a_run_past_its_stop_time_checkpoints_and_resumes_like_an_uninterrupted_run(
    tmp_path, kin, pairs, robot, small_skin, capsys
):
    """stop_by in the past: the run stops after its first epoch with a checkpoint (checkpoint_every is 5), and a
    resumed call without it repeats the uninterrupted run exactly."""
    _, val = pairs
    config = tiny_config(tmp_path / "a", epochs=3, checkpoint_every=5)
    full = train.train(config, TinyPairs(kin, 64, 16, seed=1), val, robot, small_skin)
    assert full["stopped"] is False
    config_b = dataclasses.replace(config, out_dir=str(tmp_path / "b"), stop_by=time.time())
    cut = train.train(config_b, TinyPairs(kin, 64, 16, seed=1), val, robot, small_skin)
    assert cut["stopped"] is True and cut["epochs"] == 1
    assert [p.name for p in list_checkpoints(tmp_path / "b")] == ["epoch_0001"]
    assert "stopped after epoch 1/3" in capsys.readouterr().err
    later = dataclasses.replace(config_b, stop_by=time.time() + 3600)  # the limit is not compared on resume
    resumed = train.train(later, TinyPairs(kin, 64, 16, seed=1), val, robot, small_skin, resume=True)
    assert resumed["stopped"] is False and resumed["epochs"] == 3
    keys = ("step", "lr", "train_loss", "val_loss", "val_morph_err_mm")
    assert [[r[k] for k in keys] for r in resumed["history"]] == [[r[k] for k in keys] for r in full["history"]]
    with pytest.raises(ValueError, match="stop_by"):
        dataclasses.replace(config, stop_by=-1.0)


@pytest.mark.slow
def test_best_weights_are_the_best_epochs_with_sparse_checkpoints(tmp_path, kin, pairs, robot, small_skin):
    """best.safetensors holds the weights of the epoch with the lowest val loss, also when checkpoints are written
    only every few epochs (the reference: the same run checkpointing every epoch, all kept)."""
    _, val = pairs
    every = tiny_config(tmp_path / "every", epochs=5, lr=3e-2, keep_checkpoints=5)
    sparse = dataclasses.replace(every, out_dir=str(tmp_path / "sparse"), checkpoint_every=4)
    ref = train.train(every, TinyPairs(kin, 64, 16, seed=1), val, robot, small_skin)
    run = train.train(sparse, TinyPairs(kin, 64, 16, seed=1), val, robot, small_skin)
    losses = [r["val_loss"] for r in run["history"]]
    assert losses == [r["val_loss"] for r in ref["history"]]
    best_epoch = int(np.argmin(losses)) + 1
    assert best_epoch not in (4, 5), "this check needs a best epoch between the checkpoints"
    expected = load_file(tmp_path / "every" / "checkpoints" / f"epoch_{best_epoch:04d}" / "model.safetensors")
    best = load_file(tmp_path / "sparse" / "best.safetensors")
    assert best.keys() == expected.keys() and all(torch.equal(best[k], expected[k]) for k in best)
    assert run["best_val_loss"] == min(losses)


@pytest.mark.slow
def test_checkpoint_round_trip_and_evaluate(tmp_path, pairs, robot, small_skin):
    summary = train.train(tiny_config(tmp_path, epochs=1), *pairs, robot, small_skin)
    ckpt = Path(summary["checkpoint"])
    model, state, meta = train.load_checkpoint(ckpt)
    assert meta["epoch"] == 1 and meta["step"] == 4 and set(state) == {"optimizer", "scheduler", "rng"}
    assert model.config.width == 64 and model.config.n_points == small_skin.n_points
    assert torch.any(model.normalizer.m0_std != 1)  # fitted before training, saved with the model
    for where in (tmp_path, ckpt, ckpt / "model.safetensors"):
        metrics = evaluate(where, pairs[1], robot, small_skin)
        assert metrics["samples"] == 32 and metrics["batches"] == 2
        assert metrics["loss"] == pytest.approx(summary["final"]["val_loss"], rel=1e-5)
        assert metrics["morph_err_mm"] == pytest.approx(summary["final"]["val_morph_err_mm"], rel=1e-5)
    table = train.format_metrics_table(metrics)
    assert "morphology error [mm]" in table and table.startswith("| metric | value |")


@pytest.mark.slow
def test_corrupt_checkpoint_and_mismatched_config_are_named(tmp_path, pairs, robot, small_skin):
    config = tiny_config(tmp_path, epochs=1)
    summary = train.train(config, *pairs, robot, small_skin)
    ckpt = Path(summary["checkpoint"])

    more = dataclasses.replace(config, lr=1e-2)
    with pytest.raises(CheckpointError, match=r"config\.json.*train\.lr: saved 0\.003, now 0\.01"):
        train.train(more, *pairs, robot, small_skin, resume=True)
    wider = dataclasses.replace(config, model=TINY_MODEL | {"width": 96})
    with pytest.raises(CheckpointError, match=r"model\.width: saved 64, now 96"):
        train.train(wider, *pairs, robot, small_skin, resume=True)

    (ckpt / "meta.json").write_text('{"format": ')
    with pytest.raises(CheckpointError, match=r"epoch_0001/meta\.json: unreadable"):
        train.train(config, *pairs, robot, small_skin, resume=True)

    model_file = ckpt / "model.safetensors"
    data = model_file.read_bytes()
    model_file.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"model\.safetensors: not a readable MorphoGuard model"):
        evaluate(model_file, pairs[1], robot, small_skin)


@pytest.mark.slow
def test_truncated_state_is_detected_on_resume(tmp_path, pairs, robot, small_skin):
    config = tiny_config(tmp_path, epochs=1)
    ckpt = Path(train.train(config, *pairs, robot, small_skin)["checkpoint"])
    state = ckpt / "state.pt"
    state.write_bytes(state.read_bytes()[:100])
    with pytest.raises(CheckpointError, match=r"epoch_0001/state\.pt: truncated or corrupt"):
        train.train(config, *pairs, robot, small_skin, resume=True)


def test_metrics_vanish_for_the_label_only(kin, pairs):
    batch = next(iter(pairs[0]))
    goal = batch.m0 + batch.dm
    exact = train.morphology_error(kin, batch.q0, batch.dq, goal)
    assert exact.shape == (16,) and float(exact.max()) < 1e-6
    assert float(train.joint_error(batch.dq, batch.dq).max()) == 0.0
    off = batch.dq + 0.05
    assert float(train.morphology_error(kin, batch.q0, off, goal).min()) > 1e-3
    assert train.joint_error(off, batch.dq) == pytest.approx(torch.full((16,), 0.05), abs=1e-6)


@pytest.mark.parametrize("epochs", [1, 2, 7])
def test_loss_curves_have_integer_epoch_ticks_and_distinguishable_lines(epochs):
    """loss.png: whole-epoch ticks only; within a panel no two curves share colour, marker and line style, nor lie
    on top of each other on the canvas; L_m, L_g, the joint error and the morphology error each have their panel
    (the total loss, nearly L_m, is not drawn over it; two errors on twin axes always coincide with two epochs)."""
    from mgwarp.train.metrics import curves_figure

    history = [
        {"epoch": e, "train_loss": 1 / e + 1e-3, "train_loss_m": 1 / e, "train_loss_g": 1e-3 / e, "val_loss": 1.2 / e}
        | {"val_joint_err_deg": 5.0 / e, "val_morph_err_mm": 20.0 / e}
        for e in range(1, epochs + 1)
    ]
    fig = curves_figure(history)
    fig.canvas.draw()
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == [
        "motion loss L_m",
        "noise-estimation loss L_g",
        "validation joint error",
        "validation morphology error",
    ]
    for ax in fig.axes:
        lo, hi = ax.get_xlim()
        ticks = [t for t in ax.get_xticks() if lo <= t <= hi]
        assert ticks and all(float(t).is_integer() for t in ticks), (ax.get_title(), ticks)
        lines = ax.get_lines()
        styles = [(line.get_color(), line.get_marker(), line.get_linestyle()) for line in lines]
        assert len(set(styles)) == len(styles), styles
        pixels = [ax.transData.transform(line.get_xydata()) for line in lines]
        for i in range(len(pixels)):
            for j in range(i):
                assert np.abs(pixels[i] - pixels[j]).max() > 3, f"{ax.get_title()}: two curves on top of each other"
    assert [len(ax.get_lines()) for ax in fig.axes] == [2, 1, 1, 1]


def test_schedule_warms_up_then_decays():
    factors = [train.lr_factor(s, 4, 20, 0.1) for s in range(20)]
    assert factors[:4] == [0.25, 0.5, 0.75, 1.0]
    assert all(a >= b for a, b in zip(factors[3:], factors[4:], strict=False))
    assert factors[-1] == pytest.approx(0.1)


def test_config_errors_are_clear(tmp_path, pairs, robot, small_skin):
    with pytest.raises(ValueError, match="TrainConfig.lr must be"):
        TrainConfig(lr=0)
    with pytest.raises(ValueError, match=r"unknown ModelConfig key\(s\) \['widht'\]"):
        TrainConfig(model={"widht": 3})
    with pytest.raises(ValueError, match="steps_per_epoch"):
        train.train(tiny_config(tmp_path, steps_per_epoch=9), *pairs, robot, small_skin)
    infinite = (b for b in pairs[0])
    with pytest.raises(ValueError, match="set steps_per_epoch"):
        train.train(tiny_config(tmp_path), infinite, None, robot, small_skin)


def _cli(argv: list[str]) -> int:
    """``mgwarp ARGV`` with its errors raised (``mgwarp.cli.main`` prints them)."""
    args = build_parser().parse_args(argv)
    return args.func(args)


def test_cli_model_list_prints_every_preset(capsys):
    assert _cli(["model", "list", "--n-points", "200", "--n-dof", "14"]) == 0
    out = capsys.readouterr().out
    assert all(f"| {name} |" in out for name in PRESETS) and "N = 200" in out


@pytest.mark.slow
def test_cli_train_resume_and_eval(tmp_path, monkeypatch, capsys, pairs, robot, small_skin):
    opened = []

    def open_sources(data, batch_size, device, seed, skin_path, split=None):
        opened.append((data, batch_size, split))
        return pairs[0], (None if split else pairs[1]), robot, small_skin

    monkeypatch.setattr(train, "open_sources", open_sources)
    config = tmp_path / "model.json"
    config.write_text(json.dumps(TINY_MODEL))
    out = tmp_path / "run"
    base = ["train", "--on-the-fly", "--config", str(config), "--out", str(out), "--no-progress"]
    assert _cli([*base, "--epochs", "1", "--steps-per-epoch", "2", "--batch-size", "16", "--warmup-steps", "1"]) == 0
    assert opened[-1] == ("on-the-fly", 16, None)
    saved = json.loads((out / "config.json").read_text())
    assert saved["train"]["steps_per_epoch"] == 2 and saved["model"]["width"] == 64
    assert _cli(["train", "--out", str(out), "--resume", "--epochs", "2", "--no-progress"]) == 0  # trained longer
    assert "2 epochs, 4 steps" in capsys.readouterr().out
    with pytest.raises(CheckpointError, match="train.epochs: saved 2, now 1"):
        _cli(["train", "--out", str(out), "--resume", "--epochs", "1"])
    assert _cli(["train", "--out", str(out), "--resume", "--no-progress"]) == 0  # saved settings, nothing left to do
    assert "2 epochs, 4 steps" in capsys.readouterr().out

    assert _cli(["eval", str(out), "--data", "somewhere", "--split", "val"]) == 0
    assert opened[-1] == ("somewhere", 256, "val")
    table = capsys.readouterr().out
    assert "| somewhere / val | value |" in table and "joint error [deg]" in table
    with pytest.raises(ValueError, match="--data DIR or --on-the-fly"):
        _cli(["train", "--out", str(tmp_path / "new")])


@pytest.mark.slow
def test_cli_time_limit_stops_and_resume_ignores_the_saved_limit(
    tmp_path, monkeypatch, capsys, pairs, robot, small_skin
):
    monkeypatch.setattr(train, "open_sources", lambda *a, **k: (pairs[0], pairs[1], robot, small_skin))
    config = tmp_path / "model.json"
    config.write_text(json.dumps(TINY_MODEL))
    out = tmp_path / "run"
    base = ["train", "--on-the-fly", "--config", str(config), "--out", str(out), "--no-progress", "--epochs", "3"]
    base += ["--steps-per-epoch", "2", "--batch-size", "16", "--warmup-steps", "1"]
    assert _cli([*base, "--time-limit", "0.001"]) == 0
    assert "stopped after epoch 1/3" in capsys.readouterr().err
    assert [p.name for p in list_checkpoints(out)] == ["epoch_0001"]
    assert json.loads((out / "config.json").read_text())["train"]["stop_by"] is not None
    assert _cli(["train", "--out", str(out), "--resume", "--no-progress"]) == 0  # the saved limit is long past
    assert [p.name for p in list_checkpoints(out)][-1] == "epoch_0003"
    with pytest.raises(ValueError, match="--time-limit must be > 0"):
        _cli([*base, "--out", str(tmp_path / "other"), "--time-limit", "-5"])


@pytest.mark.slow
def test_cli_on_real_sources(tmp_path, capsys, robot, small_skin):
    """`--data` (DatasetPairs over generated shards) and `--on-the-fly` (OnTheFlyPairs) through the CLI."""
    from mgwarp.data import store
    from mgwarp.data.traversal import TraversalConfig

    data = tmp_path / "pairs"
    store.generate_dataset(data, 400, robot, small_skin, traversal=TraversalConfig(steps=60), progress=False)
    config = tmp_path / "model.json"
    config.write_text(json.dumps(TINY_MODEL))
    common = ["--config", str(config), "--epochs", "1", "--batch-size", "32", "--no-progress", "--val-batches", "2"]
    assert _cli(["train", "--data", str(data), "--out", str(tmp_path / "ds"), *common]) == 0
    history = json.loads((list_checkpoints(tmp_path / "ds")[-1] / "meta.json").read_text())["history"]
    assert history[0]["val_morph_err_mm"] > 0
    assert _cli(["eval", str(tmp_path / "ds"), "--data", str(data), "--split", "test", "--batch-size", "32"]) == 0
    assert "morphology error [mm]" in capsys.readouterr().out

    skin_file = small_skin.save(tmp_path / "skin.npz")
    otf = ["train", "--on-the-fly", "--skin", str(skin_file), "--steps-per-epoch", "3", "--out", str(tmp_path / "otf")]
    assert _cli([*otf, *common]) == 0
    saved = json.loads((tmp_path / "otf" / "config.json").read_text())
    assert saved["train"]["data"] == "on-the-fly" and saved["skin"]["n_points"] == small_skin.n_points
    capsys.readouterr()
    assert _cli(["train", "--out", str(tmp_path / "otf"), "--resume", "--no-progress"]) == 0  # the run's skin.npz
    assert _cli(["eval", str(tmp_path / "otf"), "--on-the-fly", "--batches", "1", "--batch-size", "16"]) == 0
    assert "| on-the-fly | value |" in capsys.readouterr().out


def test_cli_train_defaults_to_a_cpu_sized_preset_on_the_cpu(tmp_path, monkeypatch, capsys, pairs, robot, small_skin):
    """A new run without --preset or --config: small_5m on the CPU, the paper's medium_25m on a GPU (what --help
    says, and the log names it); --preset, --config and a resumed run's saved preset win."""
    from mgwarp.cli.train import config_from_args

    def config(*argv: str) -> TrainConfig:
        return config_from_args(build_parser().parse_args(["train", "--on-the-fly", "--out", str(tmp_path), *argv]))

    assert TrainConfig().preset == "medium_25m"  # the library's default is the paper's
    assert config().preset == "small_5m" and config("--device", "cpu").preset == "small_5m"
    assert config("--device", "cuda:0").preset == config("--device", "cuda").preset == "medium_25m"
    assert config("--preset", "medium_25m").preset == "medium_25m"
    assert config("--device", "cuda:0", "--preset", "mlp_1_5m").preset == "mlp_1_5m"
    model = tmp_path / "model.json"
    model.write_text(json.dumps(TINY_MODEL))
    assert config("--config", str(model)).preset is None
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--help"])
    assert "small_5m on the CPU" in " ".join(capsys.readouterr().out.split())

    monkeypatch.setattr(train, "open_sources", lambda *a, **k: (pairs[0], pairs[1], robot, small_skin))
    monkeypatch.setattr(
        train,
        "train",
        lambda config, *a, **k: (
            {"run_dir": "r", "epochs": 0, "steps": 0, "final": None, "checkpoint": None} | {"preset": config.preset}
        ),
    )
    assert _cli(["train", "--on-the-fly", "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    assert "model preset small_5m, the default on cpu (medium_25m on the GPU" in capsys.readouterr().out
    saved = tmp_path / "saved"
    saved.mkdir()
    record = {"train": TrainConfig(preset="medium_10m", data="on-the-fly", out_dir=str(saved)).to_dict()}
    (saved / "config.json").write_text(json.dumps(record))
    resumed = config_from_args(build_parser().parse_args(["train", "--out", str(saved), "--resume"]))
    assert resumed.preset == "medium_10m"


@pytest.mark.slow
def test_cli_train_warns_about_an_incomplete_dataset(tmp_path, capsys, robot, small_skin):
    from mgwarp.data import store
    from mgwarp.data.traversal import TraversalConfig

    data = tmp_path / "pairs"
    traversal = TraversalConfig(steps=60)
    store.generate_dataset(data, 2000, robot, small_skin, traversal=traversal, traversals_per_shard=8, max_shards=1)
    config = tmp_path / "model.json"
    config.write_text(json.dumps(TINY_MODEL))
    common = ["--config", str(config), "--epochs", "1", "--batch-size", "32", "--no-progress", "--val-batches", "1"]
    capsys.readouterr()
    assert _cli(["train", "--data", str(data), "--out", str(tmp_path / "run"), *common]) == 0
    err = capsys.readouterr().err
    assert f"dataset {data} is incomplete: 1 of about" in err and "of 2000 pairs" in err and "--resume" in err


def test_cli_resume_names_a_missing_run_and_other_data_first(tmp_path, monkeypatch, pairs, robot, small_skin):
    def open_sources(data, batch_size, device, seed, skin_path, split=None):
        skin = Skin.load(skin_path, robot=robot) if skin_path else small_skin
        return pairs[0], (None if split else pairs[1]), robot, skin

    monkeypatch.setattr(train, "open_sources", open_sources)
    with pytest.raises(ValueError, match=r"no run to resume in \S+none \(no config\.json\)"):
        _cli(["train", "--out", str(tmp_path / "none"), "--resume"])
    config = tmp_path / "model.json"
    config.write_text(json.dumps(TINY_MODEL))
    out = tmp_path / "run"
    base = ["train", "--on-the-fly", "--config", str(config), "--out", str(out), "--no-progress", "--epochs", "1"]
    assert _cli([*base, "--steps-per-epoch", "2", "--batch-size", "16", "--warmup-steps", "1"]) == 0
    # another dataset: named before the steps-per-epoch check of its (here: too few) batches
    with pytest.raises(CheckpointError, match="the data differ from the saved run: saved 'on-the-fly', now '/"):
        _cli(["train", "--out", str(out), "--resume", "--data", str(tmp_path / "other"), "--steps-per-epoch", "9"])
    moved = dataclasses.replace(small_skin, local_position=small_skin.local_position + np.float32(0.01))
    moved_path = moved.save(tmp_path / "moved.npz")
    with pytest.raises(ValueError, match=r"the data differ from the saved run: \S+moved\.npz is not the skin"):
        _cli(["train", "--out", str(out), "--resume", "--skin", str(moved_path)])
    # eval: the same count of MPs is not enough, the run's skin.npz must match
    with pytest.raises(ValueError, match=r"moved\.npz is not the skin .*run/skin\.npz"):
        _cli(["eval", str(out), "--on-the-fly", "--skin", str(moved_path), "--batches", "1"])
    with pytest.raises(SystemExit):
        _cli(["eval", str(out), "--on-the-fly", "--batches", "-1"])


@pytest.mark.slow
def test_warmup_covering_the_whole_run_is_reported(tmp_path, pairs, robot, small_skin, capsys):
    train.train(tiny_config(tmp_path / "a", epochs=1, warmup_steps=10), *pairs, robot, small_skin)
    assert "covers the whole run (4 steps)" in capsys.readouterr().err
    train.train(tiny_config(tmp_path / "b", epochs=1, warmup_steps=2), *pairs, robot, small_skin)
    assert "covers the whole run" not in capsys.readouterr().err


def test_cudnn_benchmark_is_set_for_cuda_runs_only_and_restored(monkeypatch, tmp_path):
    seen = []
    from mgwarp.train import loop

    monkeypatch.setattr(loop, "_train", lambda config, *rest: seen.append(torch.backends.cudnn.benchmark) or {})
    before = torch.backends.cudnn.benchmark
    for device, on in (("cuda:0", True), ("cuda:0", False), ("cpu", True)):
        train.train(tiny_config(tmp_path, device=device, cudnn_benchmark=on), [], None, None, None)
    assert seen == [True, before, before] and torch.backends.cudnn.benchmark == before
    with pytest.raises(ValueError, match="cudnn_benchmark"):
        TrainConfig(cudnn_benchmark=1)
