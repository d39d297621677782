"""Multi-process training (torchrun + DistributedDataParallel, gloo on the CPU): equivalence with one process on the
global batch, rank 0 writing alone, exact distributed resume, rank sharding of the sources, launch errors.

Each distributed run is ``python -m torch.distributed.run --standalone --nproc-per-node 2 -m mgwarp.cli train
--distributed ...`` in a subprocess with ``OMP_NUM_THREADS=1`` (torchrun picks a free port with ``--standalone``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from mgwarp import Skin
from mgwarp.cli import main
from mgwarp.model import list_checkpoints
from mgwarp.train import per_rank_batch_size

WORLD = 2
GLOBAL_BATCH = 32  # 16 per rank
#: Relative tolerance of weights and metrics, DDP on 2 ranks vs one process: float32 sums in another order.
RTOL = 1e-5
#: noise_std 0: the injected noise is drawn per rank and cannot match one process drawing for the whole batch.
TINY = {"backbone": "mlp", "width": 64, "depth": 2, "encoder_hidden": 32}
COMMON = ["--epochs", "2", "--steps-per-epoch", "4", "--warmup-steps", "2", "--norm-batches", "2"]
COMMON += ["--val-batches", "2", "--batch-size", str(GLOBAL_BATCH), "--no-progress", "--seed", "5"]
METRICS = ("train_loss", "train_loss_m", "train_loss_g", "val_loss", "val_joint_err_deg", "val_morph_err_mm")


@pytest.fixture(scope="module")
def small_skin(robot):
    return Skin.sample(robot, spacing=0.06)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, robot, small_skin) -> Path:
    """~2900 train and ~50 val pairs: two val batches of the global batch, the second partial, one per rank."""
    from mgwarp.data.store import Dataset, generate_dataset
    from mgwarp.data.traversal import TraversalConfig

    path = tmp_path_factory.mktemp("ddp") / "pairs"
    generate_dataset(path, 3000, robot, small_skin, traversal=TraversalConfig(steps=60), progress=False)
    assert GLOBAL_BATCH < len(Dataset(path).split("val").pairs) < 2 * GLOBAL_BATCH  # uneven validation shares
    return path


def _model_json(folder: Path, **overrides) -> str:
    path = folder / f"model_{len(list(folder.glob('model_*.json')))}.json"
    path.write_text(json.dumps(TINY | overrides))
    return str(path)


def torchrun(args: list[str], cwd: Path, nproc: int = WORLD) -> subprocess.CompletedProcess:
    """``mgwarp train --distributed ARGS`` on ``nproc`` CPU processes; fails the test with the output on error."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}"]
    cmd += ["-m", "mgwarp.cli", "train", "--distributed", *args]
    env = os.environ | {"OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    run = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, f"{' '.join(cmd)} failed:\n{run.stdout[-3000:]}\n{run.stderr[-6000:]}"
    return run


def _weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return load_file(list_checkpoints(run_dir)[-1] / "model.safetensors")


def _history(run_dir: Path) -> list[dict]:
    return json.loads((list_checkpoints(run_dir)[-1] / "meta.json").read_text())["history"]


def _files(run_dir: Path) -> list[str]:
    """Relative paths of the files in a run directory (a TensorBoard events file counts as ``tb``)."""
    paths = (p.relative_to(run_dir) for p in run_dir.rglob("*") if p.is_file())
    return sorted(str(p.parent) if p.parent.name == "tb" else str(p) for p in paths)


@pytest.fixture(scope="module")
def runs(tmp_path_factory, dataset):
    """The same training on 2 ranks x 16 samples (torchrun) and on 1 process x 32 samples (in process)."""
    root = tmp_path_factory.mktemp("runs")
    model = _model_json(root, noise_std=0.0)
    ddp = torchrun(["--data", str(dataset), "--config", model, "--out", str(root / "ddp"), *COMMON], root)
    assert main(["train", "--data", str(dataset), "--config", model, "--out", str(root / "one"), *COMMON]) == 0
    return root / "ddp", root / "one", ddp


@pytest.mark.slow
def test_two_ranks_train_like_one_process_on_the_global_batch(runs):
    ddp, one, _ = runs
    a, b = _weights(ddp), _weights(one)
    assert a.keys() == b.keys()
    for name in a:  # weights, biases and the normaliser buffers (fitted on the union of the ranks' batches)
        diff, scale = (a[name].double() - b[name].double()).norm(), b[name].double().norm()
        assert diff <= RTOL * scale + 1e-12, f"{name}: |ddp - one| = {diff:.3g}, |one| = {scale:.3g}"
    assert torch.any(a["normalizer.m0_std"] != 1)
    history_a, history_b = _history(ddp), _history(one)
    assert [r["step"] for r in history_a] == [r["step"] for r in history_b] == [4, 8]
    for row_a, row_b in zip(history_a, history_b, strict=True):
        assert row_a["lr"] == row_b["lr"]
        for key in METRICS:
            assert row_a[key] == pytest.approx(row_b[key], rel=RTOL, abs=1e-12), key
    assert history_a[-1]["train_loss"] < history_a[0]["train_loss"]


@pytest.mark.slow
def test_only_rank_zero_writes_the_run(runs):
    ddp, one, launch = runs
    files = _files(ddp)
    assert files == _files(one)  # one config, skin, metrics.csv, loss.png, best, checkpoint set and TensorBoard log
    assert files.count("tb") == 1 and not [f for f in files if any(part[0] == "." for part in Path(f).parts)]
    assert [p.name for p in list_checkpoints(ddp)] == ["epoch_0001", "epoch_0002"]
    meta = json.loads((list_checkpoints(ddp)[-1] / "meta.json").read_text())
    assert meta["world_size"] == WORLD
    assert len((ddp / "metrics.csv").read_text().splitlines()) == 3
    assert launch.stdout.count("run ") == 1 and "2 processes (gloo), 16 samples per process and step" in launch.stdout
    saved = json.loads((ddp / "config.json").read_text())
    assert saved["train"]["batch_size"] == GLOBAL_BATCH and saved["train"]["device"] == "cpu"


@pytest.mark.slow
def test_distributed_resume_equals_the_uninterrupted_run(tmp_path, dataset):
    """With noise injection and dropout on, so that every rank's RNG state must come back from the checkpoint."""
    model = _model_json(tmp_path, dropout=0.1)
    args = ["--data", str(dataset), "--config", model, *COMMON, "--epochs", "3", "--keep-checkpoints", "3"]
    full = tmp_path / "full"
    torchrun([*args, "--out", str(full)], tmp_path)
    state = torch.load(list_checkpoints(full)[0] / "state.pt", weights_only=True)
    assert len(state["rng_ranks"]) == WORLD
    assert not torch.equal(state["rng_ranks"][0]["noise"], state["rng_ranks"][1]["noise"])
    assert torch.equal(state["rng"]["noise"], state["rng_ranks"][0]["noise"])

    cut = tmp_path / "cut"  # what a run killed during epoch 2 leaves: the first checkpoint only
    shutil.copytree(full, cut)
    for later in list_checkpoints(cut)[1:]:
        shutil.rmtree(later)
    (cut / "best.safetensors").unlink()
    torchrun(["--out", str(cut), "--resume", "--no-progress"], tmp_path)  # the saved settings

    a, b = _weights(full), _weights(cut)
    assert all(torch.equal(a[name], b[name]) for name in a)
    keys = ("step", "lr", *METRICS)
    assert [[r[k] for k in keys] for r in _history(cut)] == [[r[k] for k in keys] for r in _history(full)]
    assert [p.name for p in list_checkpoints(cut)] == ["epoch_0001", "epoch_0002", "epoch_0003"]

    stopped = tmp_path / "stopped"  # a time limit already spent: rank 0's clock stops every rank after epoch 1
    torchrun([*args, "--out", str(stopped), "--time-limit", "0.001"], tmp_path)
    assert [p.name for p in list_checkpoints(stopped)] == ["epoch_0001"]
    torchrun(["--out", str(stopped), "--resume", "--no-progress"], tmp_path)
    assert [[r[k] for k in keys] for r in _history(stopped)] == [[r[k] for k in keys] for r in _history(full)]
    c = _weights(stopped)
    assert all(torch.equal(a[name], c[name]) for name in a)


def test_dataset_shards_are_disjoint_and_make_up_the_global_batch(dataset):
    from mgwarp.data.stream import DatasetPairs

    one = DatasetPairs(dataset, "train", batch_size=16, seed=3)
    ranks = [DatasetPairs(dataset, "train", batch_size=8, seed=3, rank=r, world_size=2) for r in range(2)]
    n = len(one.pairs)
    assert len(one) == -(-n // 16) and len(ranks[0]) == len(ranks[1]) == n // 16
    for source in (one, *ranks):
        source.set_epoch(1)
    for k, (full, *parts) in enumerate(zip(one, *ranks, strict=False)):
        for name in ("q0", "dq", "m0", "dm"):
            assert torch.equal(torch.cat([getattr(p, name) for p in parts]), getattr(full, name)), (k, name)
    with pytest.raises(ValueError, match="fewer than one round of 2 x 4096"):
        DatasetPairs(dataset, "train", batch_size=4096, rank=1, world_size=2)
    with pytest.raises(ValueError, match="rank=2"):
        DatasetPairs(dataset, "train", batch_size=8, rank=2, world_size=2)


def test_on_the_fly_ranks_run_distinct_traversals(robot, small_skin):
    from mgwarp.data.stream import OnTheFlyPairs
    from mgwarp.data.traversal import TraversalConfig

    def ids(rank: int, world_size: int) -> list[int]:
        small = TraversalConfig(steps=60)
        source = OnTheFlyPairs(
            robot, small_skin, 8, traversals=2, traversal=small, seed=1, rank=rank, world_size=world_size
        )
        source.set_epoch(1)
        next(iter(source))
        return source.last_traversals.traversal_ids.tolist()

    single, rank0, rank1 = ids(0, 1), ids(0, 2), ids(1, 2)
    assert single == [2_000_006, 2_000_007]  # world_size 1: the single-process stream, unchanged
    assert not set(rank0) & set(rank1) and rank0 == [4_000_012, 4_000_013] and rank1 == [4_000_014, 4_000_015]


def test_launch_errors_are_clear(tmp_path, monkeypatch, capsys, dataset):
    for name in ("RANK", "LOCAL_RANK", "WORLD_SIZE"):
        monkeypatch.delenv(name, raising=False)
    assert per_rank_batch_size(1024, 8) == 128
    with pytest.raises(ValueError, match=r"batch size 30 .*not divisible by the world size 4.*try 28 or 32"):
        per_rank_batch_size(30, 4)
    base = ["train", "--data", str(dataset), "--out", str(tmp_path / "run"), "--no-progress"]
    assert main([*base, "--distributed"]) == 2
    assert "--distributed needs the environment torchrun sets" in capsys.readouterr().err
    for name, value in (("RANK", "0"), ("LOCAL_RANK", "0"), ("WORLD_SIZE", "2")):
        monkeypatch.setenv(name, value)
    assert main([*base, "--distributed", "--batch-size", "15"]) == 2  # checked before the rendezvous
    err = capsys.readouterr().err
    assert "batch size 15 (--batch-size, the global batch) is not divisible by the world size 2" in err
    assert "try 14 or 16" in err
    assert main(base) == 2
    assert "WORLD_SIZE=2 but without --distributed" in capsys.readouterr().err
    assert not torch.distributed.is_initialized() and not (tmp_path / "run").exists()


def test_bench_ddp_table_and_help(capsys):
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "tools" / "bench_ddp.py"
    spec = importlib.util.spec_from_file_location("bench_ddp", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    rows = [
        {"world_size": n, "device": "cpu", "backend": "gloo", "global_batch": 32 * n, "samples_per_s": rate}
        | {"data_frac": 0.1, "job_wall_s": 10.0}
        for n, rate in ((1, 1000.0), (2, 1500.0))
    ]
    table = bench.format_table(bench.add_efficiency(rows))
    assert rows[1]["efficiency"] == pytest.approx(0.75)
    assert "| 2 | cpu | gloo | 64 | 1500 | 750 | 75% | 10% | 10.0 |" in table and "scaling efficiency" in table
    with pytest.raises(SystemExit) as exit_info:
        bench.main(["--help"])
    assert exit_info.value.code == 0 and "--world-sizes" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    assert "--distributed" in capsys.readouterr().out
