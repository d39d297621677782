"""tools/remote/run_transfer.py: an unfinished run packed into parts, checked, and resumed on another machine."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mgwarp.cli import build_parser
from mgwarp.cli import main as mgwarp_main

REPO = Path(__file__).resolve().parents[1]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO / "tools" / "remote" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


transfer = _load("run_transfer")


def _fake_run(run: Path, epochs: tuple[int, ...] = (3, 4), finished: bool = False) -> None:
    """A run directory of the layout mgwarp.train writes, with random contents (the tool does not parse them)."""
    rng = __import__("random").Random(len(str(run)))
    run.mkdir(parents=True)
    (run / "config.json").write_text('{"train": {}}')
    (run / "metrics.csv").write_text("epoch\n1\n")
    (run / "best.safetensors").write_bytes(rng.randbytes(70_000))
    (run / "tb").mkdir()
    (run / "tb" / "events").write_bytes(b"x" * 10)
    for e in epochs:
        ck = run / "checkpoints" / f"epoch_{e:04d}"
        ck.mkdir(parents=True)
        (ck / "model.safetensors").write_bytes(rng.randbytes(50_000))
        (ck / "state.pt").write_bytes(rng.randbytes(90_000))
        (ck / "meta.json").write_text(json.dumps({"epoch": e}))
    (run / "checkpoints" / ".epoch_0009.tmp").mkdir()  # an unfinished write is not a checkpoint
    if finished:
        (run / "result.json").write_text("{}")


def test_pack_splits_the_newest_checkpoint_and_unpack_restores_it(tmp_path):
    study = tmp_path / "a" / "backbone"
    _fake_run(study / "cnn" / "seed0")
    _fake_run(study / "mlp" / "seed0", finished=True)
    parts = tmp_path / "parts"
    manifests = transfer.pack_study(study, parts, part_mib=0.05)
    assert [m.name for m in manifests] == ["backbone-cnn-seed0.manifest.json"]
    manifest = json.loads(manifests[0].read_text())
    assert manifest["run"] == "backbone/cnn/seed0" and manifest["epoch"] == 4
    assert len(manifest["parts"]) >= 5 and all(p["bytes"] <= 0.05 * (1 << 20) for p in manifest["parts"])
    # packing again for the same checkpoint keeps the parts; a newer checkpoint replaces them
    before = {p: p.stat().st_mtime_ns for p in parts.iterdir()}
    transfer.pack_study(study, parts, part_mib=0.05)
    assert {p: p.stat().st_mtime_ns for p in parts.iterdir()} == before

    groups = transfer.batches(list(parts.iterdir()), max_files=3, max_mib=0.12)
    assert groups[0][0].name.endswith(".manifest.json")
    assert sum(len(g) for g in groups) == len(manifest["parts"]) + 1
    assert all(len(g) <= 3 and sum(p.stat().st_size for p in g) <= 0.12 * (1 << 20) for g in groups)
    for i, group in enumerate(groups):  # as the lent machine returns them: a folder per call
        call = ["batch", str(parts), str(i), "--dest", str(tmp_path / f"call{i}"), "--max-files", "3"]
        assert transfer.main([*call, "--max-mib", "0.12"]) == 0
        assert sorted(p.name for p in (tmp_path / f"call{i}").iterdir()) == sorted(p.name for p in group)
    assert transfer.main(["batch", str(parts), str(len(groups)), "--dest", str(tmp_path / "x")]) == 1
    fetched = [tmp_path / f"call{i}" for i in range(len(groups))]

    root = tmp_path / "b"
    assert transfer.unpack(fetched, root) == ["backbone/cnn/seed0: resumable from epoch 4 (0.2 MiB)"]
    src, dst = study / "cnn" / "seed0", root / "backbone" / "cnn" / "seed0"
    got = sorted(p.relative_to(dst).as_posix() for p in dst.rglob("*") if p.is_file())
    assert got == [
        "best.safetensors",
        "checkpoints/epoch_0004/meta.json",
        "checkpoints/epoch_0004/model.safetensors",
        "checkpoints/epoch_0004/state.pt",
        "config.json",
        "metrics.csv",
    ]
    for name in got:
        assert (dst / name).read_bytes() == (src / name).read_bytes(), name
    assert not list(dst.parent.glob(".*incoming*"))
    # the same parts again, or older ones, leave a run at that epoch or later alone
    assert "already at epoch 4 here" in transfer.unpack(fetched, root)[0]
    (dst / "result.json").write_text("{}")
    assert "finished here already" in transfer.unpack(fetched, root)[0]


def test_missing_or_corrupt_parts_are_named_and_nothing_changes(tmp_path):
    study = tmp_path / "a" / "backbone"
    _fake_run(study / "cnn" / "seed1")
    parts = tmp_path / "parts"
    (manifest,) = transfer.pack_study(study, parts, part_mib=0.05)
    root = tmp_path / "b"
    _fake_run(root / "backbone" / "cnn" / "seed1", epochs=(1,))  # an older state already there
    old = {p: p.read_bytes() for p in (root / "backbone").rglob("*") if p.is_file()}

    third = parts / "backbone-cnn-seed1.part.002"
    data = third.read_bytes()
    third.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    with pytest.raises(transfer.TransferError, match=r"part\.002: corrupt part of run backbone/cnn/seed1"):
        transfer.unpack([parts], root)
    third.unlink()
    with pytest.raises(transfer.TransferError, match=r"1 of \d+ parts missing \(backbone-cnn-seed1\.part\.002\)"):
        transfer.unpack([parts], root)
    assert transfer.main(["stage", str(parts), "--out", str(tmp_path / "up")]) == 1  # checked before carrying
    assert not (tmp_path / "up").exists()
    manifest.write_text("{not json")
    with pytest.raises(transfer.TransferError, match="unreadable manifest"):
        transfer.unpack([parts], root)
    assert {p: p.read_bytes() for p in (root / "backbone").rglob("*") if p.is_file()} == old
    with pytest.raises(transfer.TransferError, match="no complete checkpoint"):
        transfer.pack_run(tmp_path / "nothing", "backbone/x/seed0", parts)


def test_stage_groups_checked_parts_into_folders_under_the_carry_size(tmp_path, capsys):
    study = tmp_path / "a" / "backbone"
    _fake_run(study / "gnn" / "seed2")
    parts = tmp_path / "parts"
    transfer.pack_study(study, parts, part_mib=0.05)
    up = tmp_path / "up"
    assert transfer.main(["stage", str(parts), "--out", str(up), "--carry-mib", "0.1"]) == 0
    folders = sorted(up.iterdir())
    assert len(folders) >= 3 and all(sum(p.stat().st_size for p in f.iterdir()) <= 0.1 * (1 << 20) for f in folders)
    assert "bash tools/remote/gpu_sweep.sh --receive" in capsys.readouterr().out
    assert transfer.unpack(folders, tmp_path / "b")[0].startswith("backbone/gnn/seed2: resumable from epoch 4")


@pytest.mark.slow
def test_a_run_cut_off_on_one_machine_finishes_on_another_as_if_never_stopped(tmp_path, monkeypatch):
    """A tiny sweep run killed after its first of two epochs is sent by `gpu_sweep.sh --send`, staged, received
    into a fresh machine's folders and resumed by the next `gpu_sweep.sh` call there: its metrics are those of
    the same run trained without a stop."""
    import mgwarp.train.runs

    tiny = ["--tiny", "--seeds", "1", "--epochs", "2", "--steps-per-epoch", "2", "--batch-size", "16", "--shrink", "64"]
    tiny += ["--pairs", "5000", "--variants", "mlp", "--no-progress"]
    reference = tmp_path / "reference"
    assert mgwarp_main(["sweep", "backbone", *tiny, "--out", str(reference), "--checkpoint-every", "1"]) == 0
    data = reference / "data-tiny"

    save, saved = mgwarp.train.runs.save_checkpoint, []

    def killed_after_the_first(*args, **kwargs):
        saved.append(save(*args, **kwargs))
        raise KeyboardInterrupt  # the call's time ran out

    monkeypatch.setattr(mgwarp.train.runs, "save_checkpoint", killed_after_the_first)
    machine_a = tmp_path / "machine_a"
    with pytest.raises(KeyboardInterrupt):
        cut = ["sweep", "backbone", *tiny, "--out", str(machine_a), "--data", str(data), "--checkpoint-every", "1"]
        args = build_parser().parse_args(cut)
        args.func(args)  # not through mgwarp's main, which would turn the interrupt into status 130
    monkeypatch.setattr(mgwarp.train.runs, "save_checkpoint", save)
    assert [p.name for p in saved] == ["epoch_0001"]

    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}", "DEVICE": "cpu"}

    def script(*args: str, **extra: str) -> str:
        done = subprocess.run(["bash", "tools/remote/gpu_sweep.sh", *args], cwd=REPO, env={**env, **extra},
                              capture_output=True, text=True)  # fmt: skip
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
        return done.stdout

    out = tmp_path / "out"
    sent = script("--send", "backbone", "0", SWEEP_ROOT=str(machine_a), OUT=str(out), PARTS_OUT=str(tmp_path / "p"))
    assert "all sent" in sent and (out / "backbone-mlp-seed0.manifest.json").is_file()
    up = tmp_path / "up"
    assert transfer.main(["stage", str(out), "--out", str(up)]) == 0
    machine_b, parts_in = tmp_path / "machine_b", tmp_path / "parts_in"
    for folder in sorted(up.iterdir()):
        assert "received" in script("--receive", str(folder), PARTS_IN=str(parts_in))
    tracked = tmp_path / "tracked"
    tracked.mkdir()
    log = script("backbone", "0", *tiny, "--data", str(data), SWEEP_ROOT=str(machine_b), OUT=str(out),
                 PARTS_IN=str(parts_in), SWEEP_RESULTS=str(tracked))  # fmt: skip
    assert "backbone/mlp/seed0: resumable from epoch 1" in log

    def metrics(root: Path) -> list[dict[str, str]]:
        with open(root / "backbone" / "mlp" / "seed0" / "metrics.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        return [{k: v for k, v in r.items() if k not in ("epoch_time_s", "samples_per_s", "data_frac")} for r in rows]

    assert len(metrics(machine_b)) == 2
    assert metrics(machine_b) == metrics(reference)
    result = json.loads((machine_b / "backbone" / "mlp" / "seed0" / "result.json").read_text())
    want = json.loads((reference / "backbone" / "mlp" / "seed0" / "result.json").read_text())
    assert result["val_loss_by_pair"] == want["val_loss_by_pair"] and result["best_val_loss"] == want["best_val_loss"]


def test_a_failed_swap_puts_the_older_run_back(tmp_path, monkeypatch):
    study = tmp_path / "a" / "backbone"
    _fake_run(study / "cnn" / "seed0")
    parts = tmp_path / "parts"
    transfer.pack_study(study, parts)
    root = tmp_path / "b"
    _fake_run(root / "backbone" / "cnn" / "seed0", epochs=(1,))
    old = {p: p.read_bytes() for p in (root / "backbone").rglob("*") if p.is_file()}
    replace, calls = os.replace, []

    def second_fails(src, dst):
        calls.append(dst)
        if len(calls) == 2:  # the staged run onto the destination
            raise OSError("disk full")
        replace(src, dst)

    monkeypatch.setattr(transfer.os, "replace", second_fails)
    with pytest.raises(OSError, match="disk full"):
        transfer.unpack([parts], root)
    monkeypatch.setattr(transfer.os, "replace", replace)
    assert {p: p.read_bytes() for p in (root / "backbone").rglob("*") if p.is_file()} == old
    assert not list((root / "backbone" / "cnn").glob(".*incoming*"))
