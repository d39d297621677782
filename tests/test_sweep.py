"""mgwarp sweep (mgwarp.studies): a tiny backbone sweep end to end (tables, curves, skipping finished runs) and its
statistics."""

from __future__ import annotations

import contextlib
import csv
import json
import math
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import stats as scipy_stats

from mgwarp.cli import build_parser
from mgwarp.studies import definitions, runs
from mgwarp.studies import sweep as sweep_lib
from mgwarp.studies import tables as study_tables

PAPER_COLUMNS = ("Val Loss", "Val Std", "Rel Improvement (%)", "p-value", "Sig")
#: Smallest useful sweep: 2 seeds x 1 epoch x 2 steps of 16 pairs, widths / 64, 5000 generated pairs.
TINY = ["--tiny", "--seeds", "2", "--epochs", "1", "--steps-per-epoch", "2", "--batch-size", "16", "--shrink", "64"]


def run_sweep(argv: list[str]) -> int:
    """``mgwarp sweep ARGV``, its handler called directly (a KeyboardInterrupt reaches the test)."""
    args = build_parser().parse_args(["sweep", *argv])
    return args.func(args)


def _table_header(markdown: str) -> list[str]:
    return [c.strip() for c in markdown.splitlines()[0].strip("|").split("|")]


def _run_dirs(out: Path) -> dict[Path, float]:
    """mtime of every file of every run directory."""
    return {p: p.stat().st_mtime_ns for p in (out / "backbone").glob("*/seed*/**/*") if p.is_file()}


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    args = ["backbone", *TINY, "--pairs", "5000", "--out", str(out), "--no-progress"]
    assert run_sweep(args) == 0
    return out, args


def test_tiny_sweep_writes_tables_and_curves(tiny_sweep):
    out, _ = tiny_sweep
    study = definitions.STUDIES["backbone"]
    folder = out / "backbone"
    tables = [t for t in (folder / "table.md").read_text().split("\n\n") if t.startswith("| Variant")]
    ours, by_pair, paper = tables
    header = _table_header(ours)
    assert header[0] == "Variant" and all(c in header for c in PAPER_COLUMNS)
    assert {"Params", "FLOPs", "Seeds", "Val Std (epochs)"} <= set(header)
    body = ours.splitlines()[2:]
    assert [r.split("|")[1].strip(" *") for r in body] == [v.label for v in study.variants]
    assert len(paper.splitlines()) == 2 + len(study.variants)

    with open(folder / "table.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert all(c in rows[0] for c in PAPER_COLUMNS)
    assert [r["Key"] for r in rows] == [v.name for v in study.variants]
    base, others = rows[0], rows[1:]
    assert float(base["Rel Improvement (%)"]) == 0.0 and math.isnan(float(base["p-value"]))
    for r in others:
        assert 0.0 <= float(r["p-value"]) <= 1.0 and r["Sig"] in ("ns", "*", "**")
        assert int(r["Seeds"]) == 2 and int(r["Params"]) > 0 and int(r["FLOPs"]) > 0
        expected = 100 * (float(base["Val Loss"]) - float(r["Val Loss"])) / float(base["Val Loss"])
        assert float(r["Rel Improvement (%)"]) == pytest.approx(expected)

    assert _table_header(by_pair) == list(study_tables.PAIR_COLUMNS)
    assert len(by_pair.splitlines()) == 2 + len(study.variants)
    with open(folder / "runs.csv", newline="") as f:
        run_rows = list(csv.DictReader(f))
    assert len(run_rows) == 2 * len(study.variants)
    assert all(0 < float(r["Val Loss (pairs)"]) < math.inf for r in run_rows)
    assert {(r["Device"], r["Precision"]) for r in run_rows} == {("cpu", "float32")}
    assert f"trained on cpu (float32) {len(run_rows)} runs." in (folder / "table.md").read_text()
    with open(folder / "table_pairs.csv", newline="") as f:
        pair_rows = {r["Key"]: r for r in csv.DictReader(f)}
    for v in study.variants:  # the by-pair table's statistics of the per-run by-pair losses
        losses = [float(r["Val Loss (pairs)"]) for r in run_rows if r["Key"] == v.name]
        assert float(pair_rows[v.name]["Val Loss"]) == pytest.approx(np.mean(losses))
        assert float(pair_rows[v.name]["Val Std"]) == pytest.approx(np.std(losses, ddof=1))
        assert int(pair_rows[v.name]["Seeds"]) == 2
    base_pairs = [float(r["Val Loss (pairs)"]) for r in run_rows if r["Key"] == study.variants[0].name]
    other = [float(r["Val Loss (pairs)"]) for r in run_rows if r["Key"] == study.variants[1].name]
    expected_p = scipy_stats.ttest_ind(base_pairs, other, equal_var=False).pvalue
    assert float(pair_rows[study.variants[1].name]["p-value"]) == pytest.approx(expected_p)
    assert (folder / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for v in study.variants:
        for seed in (0, 1):
            run = runs.run_dir(out, "backbone", v.name, seed)
            assert (run / runs.RESULT_FILE).is_file() and (run / "metrics.csv").is_file()


def test_second_invocation_skips_finished_runs(tiny_sweep, capsys):
    out, args = tiny_sweep
    before = _run_dirs(out)
    capsys.readouterr()
    assert run_sweep(args) == 0
    lines = capsys.readouterr().out.splitlines()
    assert sum("skipped (finished" in line for line in lines) == 8
    assert not any(": training" in line for line in lines)
    assert _run_dirs(out) == before


def test_result_files_alone_continue_on_a_fresh_machine(tiny_sweep, tmp_path, capsys):
    """A new OUT holding only the result.json files (as carried between sessions): the data is regenerated
    bit-identically on the CPU and every finished run is skipped."""
    out, args = tiny_sweep
    for result in (out / "backbone").glob(f"*/seed*/{runs.RESULT_FILE}"):
        target = tmp_path / result.relative_to(out)
        target.parent.mkdir(parents=True)
        shutil.copy(result, target)
    capsys.readouterr()
    assert run_sweep([*args[:-3], "--out", str(tmp_path), "--no-progress"]) == 0
    assert capsys.readouterr().out.count("skipped (finished") == 8
    assert (tmp_path / "data-tiny" / "manifest.json").is_file()


def test_a_finished_run_that_lost_its_result_files_keeps_its_history_and_training_time(tiny_sweep, tmp_path, capsys):
    """result.json, metrics.csv and loss.png gone, the checkpoints kept (a machine that keeps only git-ignored
    files between calls): the run is finished again from its final checkpoint with no further step, metrics.csv
    comes back, and runs.csv's Train (s) is still the epochs' training time, not the resuming call's."""
    out, args = tiny_sweep
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    run = runs.run_dir(copy, "backbone", "mlp", 1)
    saved = json.loads((run / runs.RESULT_FILE).read_text())
    metrics = (run / "metrics.csv").read_text()
    for name in (runs.RESULT_FILE, "metrics.csv", "loss.png"):
        (run / name).unlink()
    capsys.readouterr()
    assert run_sweep([*args[:-3], "--out", str(copy), "--no-progress"]) == 0
    assert capsys.readouterr().out.count("skipped (finished") == 7
    again = json.loads((run / runs.RESULT_FILE).read_text())
    assert again["history"] == saved["history"] and again["best_val_loss"] == saved["best_val_loss"]
    assert (run / "metrics.csv").read_text() == metrics and (run / "loss.png").is_file()
    with open(copy / "backbone" / "runs.csv") as f:
        row = next(r for r in csv.DictReader(f) if r["Key"] == "mlp" and r["Seed"] == "1")
    expected = sum(r["epoch_time_s"] for r in saved["history"])
    assert expected > 0 and float(row["Train (s)"]) == pytest.approx(expected, abs=0.01)


def test_by_pair_set_holds_unseen_pairs_of_trained_traversals(tiny_sweep):
    from mgwarp.data.stream import DatasetPairs

    data = tiny_sweep[0] / "data-tiny"
    train, val = DatasetPairs(data, "train", 16, shuffle=False), DatasetPairs(data, "val", 16, shuffle=False)
    pairs = runs.by_pair_set(train, val).pairs.numpy()
    assert len(pairs) == len(val.pairs) and len(np.unique(pairs, axis=0)) == len(pairs)
    own = {tuple(p) for p in train.split_data.pairs.tolist()}
    assert not own & {tuple(p) for p in pairs.tolist()}  # no training pair
    steps = len(train.split_data.q) // len(train.split_data.traversal_id)
    assert set((pairs[:, 0] // steps).tolist()) <= set((train.split_data.pairs[:, 0] // steps).tolist())
    assert np.array_equal(runs.by_pair_set(train, val).pairs.numpy(), pairs)  # fixed


def test_runs_finished_without_the_by_pair_loss_get_it(tiny_sweep, tmp_path, capsys):
    """A finished run whose result.json lacks val_loss_by_pair (written before it existed) gets it from its
    checkpoint on the next invocation, the same value; without a checkpoint it stays unmeasured (NaN, file kept)."""
    out, args = tiny_sweep
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    first, second = (runs.run_dir(copy, "backbone", "mlp", seed) / runs.RESULT_FILE for seed in (0, 1))
    measured = json.loads(first.read_text())["val_loss_by_pair"]
    for path in (first, second):
        result = json.loads(path.read_text())
        del result["val_loss_by_pair"]
        path.write_text(json.dumps(result))
    shutil.rmtree(second.parent / "checkpoints")
    kept = second.read_text()
    assert run_sweep([*args[:-3], "--out", str(copy), "--no-progress"]) == 0
    assert ": training" not in capsys.readouterr().out
    assert json.loads(first.read_text())["val_loss_by_pair"] == pytest.approx(measured, rel=1e-6)
    assert second.read_text() == kept
    with open(copy / "backbone" / "runs.csv", newline="") as f:
        row = next(r for r in csv.DictReader(f) if r["Key"] == "mlp" and r["Seed"] == "1")
    assert math.isnan(float(row["Val Loss (pairs)"]))


def test_max_minutes_stops_after_the_current_run(tiny_sweep, tmp_path, capsys):
    data = tiny_sweep[0] / "data-tiny"
    args = ["backbone", *TINY, "--data", str(data), "--out", str(tmp_path), "--no-progress", "--max-minutes", "0"]
    assert run_sweep(args) == 0
    text = capsys.readouterr().out
    assert text.count(": training") == 1 and "1/8 runs finished (incomplete" in text
    with open(tmp_path / "backbone" / "table.csv", newline="") as f:
        seeds = [int(r["Seeds"]) for r in csv.DictReader(f)]
    assert seeds == [1, 0, 0, 0]


@pytest.mark.slow
def test_time_limit_stops_a_run_after_an_epoch_and_the_next_call_finishes_it(tiny_sweep, tmp_path, capsys):
    """--time-limit already spent: the first run stops after epoch 1 of 2 with a checkpoint and no result, no
    further run starts; the same command without the limit resumes it to the metrics of an unlimited sweep."""
    data = tiny_sweep[0] / "data-tiny"
    args = ["backbone", *TINY, "--epochs", "2", "--seeds", "1", "--variants", "mlp", "--data", str(data)]
    args += ["--no-progress"]
    assert run_sweep([*args, "--out", str(tmp_path / "whole")]) == 0
    assert run_sweep([*args, "--out", str(tmp_path / "cut"), "--time-limit", "0.001"]) == 0
    out = capsys.readouterr().out
    assert "mlp seed0: stopped after its last epoch that fitted the --time-limit" in out
    assert "0/1 runs finished (incomplete" in out
    run = tmp_path / "cut" / "backbone" / "mlp" / "seed0"
    assert not (run / "result.json").exists() and (run / "checkpoints" / "epoch_0001").is_dir()
    assert run_sweep([*args, "--out", str(tmp_path / "cut")]) == 0
    got = json.loads((run / "result.json").read_text())
    want = json.loads((tmp_path / "whole" / "backbone" / "mlp" / "seed0" / "result.json").read_text())
    assert [r["val_loss"] for r in got["history"]] == [r["val_loss"] for r in want["history"]]
    assert got["val_loss_by_pair"] == want["val_loss_by_pair"]
    assert run_sweep([*args, "--out", str(tmp_path / "x"), "--time-limit", "0"]) == 1


def test_a_sweep_killed_mid_run_has_tables_of_the_runs_it_finished(tiny_sweep, tmp_path, monkeypatch, capsys):
    """Killed while training its second run (as a device window ends), a sweep leaves tables holding the first."""
    data = tiny_sweep[0] / "data-tiny"
    args = ["backbone", *TINY, "--data", str(data), "--out", str(tmp_path), "--no-progress"]
    train_run, calls = sweep_lib.train_run, []

    def killed_on_the_second(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return train_run(*a, **k)

    monkeypatch.setattr(sweep_lib, "train_run", killed_on_the_second)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(args)
    with open(tmp_path / "backbone" / "table.csv", newline="") as f:
        assert [int(r["Seeds"]) for r in csv.DictReader(f)] == [1, 0, 0, 0]
    with open(tmp_path / "backbone" / "runs.csv", newline="") as f:
        assert [(r["Key"], r["Seed"]) for r in csv.DictReader(f)] == [("mlp", "0")]
    assert (tmp_path / "backbone" / "curves.png").is_file()


@pytest.mark.slow
def test_variants_trains_only_those_and_tables_every_finished_run(tiny_sweep, tmp_path, capsys):
    """--variants cnn trains only the CNN; a later --variants mlp trains only the MLP, and its tables also hold the
    CNN runs finished before."""
    out, args = tiny_sweep
    base = ["backbone", *TINY, "--data", str(out / "data-tiny"), "--out", str(tmp_path), "--no-progress"]
    for variants, trained, seeds in ((["cnn"], "cnn", [0, 2, 0, 0]), (["mlp"], "mlp", [2, 2, 0, 0])):
        capsys.readouterr()
        assert run_sweep([*base, "--variants", *variants]) == 0
        text = capsys.readouterr().out
        assert text.count(": training") == 2 and text.count(f"backbone {trained} seed") == 4  # training + done
        assert "2/2 runs finished (complete" in text
        with open(tmp_path / "backbone" / "table.csv", newline="") as f:
            assert [int(r["Seeds"]) for r in csv.DictReader(f)] == seeds
    with pytest.raises(SystemExit):
        run_sweep([*base, "--variants", "resnet"])
    assert "invalid choice: 'resnet'" in capsys.readouterr().err


def test_only_seeds_trains_only_those_seeds(tiny_sweep, tmp_path, capsys):
    """--only-seeds 1 trains seed 1 alone, and the seed-0 run trained later with --only-seeds 0 joins it in the
    tables; a seed outside --seeds is refused before anything runs."""
    out, _ = tiny_sweep
    base = ["backbone", *TINY, "--data", str(out / "data-tiny"), "--out", str(tmp_path), "--no-progress"]
    base += ["--variants", "cnn"]
    for seed, expected in ((1, [("cnn", "1")]), (0, [("cnn", "0"), ("cnn", "1")])):
        capsys.readouterr()
        assert run_sweep([*base, "--only-seeds", str(seed)]) == 0
        text = capsys.readouterr().out
        assert text.count(": training") == 1 and f"backbone cnn seed{seed}: training" in text
        assert "1/1 runs finished (complete" in text
        with open(tmp_path / "backbone" / "runs.csv", newline="") as f:
            assert [(r["Key"], r["Seed"]) for r in csv.DictReader(f)] == expected
    assert sorted(p.name for p in (tmp_path / "backbone" / "cnn").iterdir()) == ["seed0", "seed1"]
    with pytest.raises(SystemExit):
        run_sweep([*base, "--only-seeds", "0", "2", "5"])
    assert "--only-seeds 2 5: outside the seeds 0..1 of --seeds" in capsys.readouterr().err


def test_data_only_prepares_the_data_the_runs_were_keyed_to(tiny_sweep, tmp_path, capsys):
    """--data-only generates the dataset into a fresh OUT, trains nothing, and prints the hash the finished
    runs recorded (the same data, regenerated)."""
    out, args = tiny_sweep
    capsys.readouterr()
    assert run_sweep([*args[:-3], "--out", str(tmp_path), "--no-progress", "--data-only"]) == 0
    text = capsys.readouterr().out
    assert "data ready:" in text and ": training" not in text
    assert (tmp_path / "data-tiny" / "manifest.json").is_file() and not (tmp_path / "backbone").exists()
    result = json.loads(next((out / "backbone").glob(f"*/seed0/{runs.RESULT_FILE}")).read_text())
    assert f"({result['train']['data']})" in text


def test_runs_where_tells_merged_runs_apart():
    """Runs merged from several machines: each run's device and number format, counted in jobs order."""
    gpu = {"train": {"device": "cuda:0", "amp": True}}
    gpu_fp32 = {"train": {"device": "cuda:0", "amp": False}}
    cpu = {"train": {"device": "cpu", "amp": True}}  # amp is ignored on the CPU
    assert [runs.run_precision(r["train"]) for r in (gpu, gpu_fp32, cpu)] == ["bf16", "float32", "float32"]
    assert runs.runs_where([gpu, cpu, cpu]) == "cuda:0 (bf16) 1 run, cpu (float32) 2 runs"
    assert runs.runs_where([cpu, gpu_fp32]) == "cpu (float32) 1 run, cuda:0 (float32) 1 run"
    assert runs.runs_where([]) == "no finished run"


def test_changed_settings_are_refused(tiny_sweep, capsys):
    out, args = tiny_sweep
    assert run_sweep([*args, "--lr", "0.01"]) == 1
    assert "finished with other settings (lr:" in capsys.readouterr().err


def test_help_names_every_study(capsys):
    with pytest.raises(SystemExit) as exit_info:
        run_sweep(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert all(name in text for name in ("backbone", "scale", "fusion"))
    with pytest.raises(SystemExit):
        run_sweep(["scale", "--help"])
    assert "--max-minutes" in capsys.readouterr().out


@pytest.mark.slow
def test_gpu_sweep_script_resumes_outside_the_checkout_and_packs_the_results(tiny_sweep, tmp_path):
    """tools/remote/gpu_sweep.sh (here on the CPU): runs under SWEEP_ROOT, seeded from the tracked results; a second
    call skips the finished run; the archive holds result files but no checkpoints, weights or data."""
    import os
    import subprocess
    import tarfile

    repo = Path(__file__).resolve().parents[1]
    tracked, root, out = tmp_path / "tracked", tmp_path / "root", tmp_path / "out"
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
        "DEVICE": "cpu",
        "SWEEP_RESULTS": str(tracked),
        "SWEEP_ROOT": str(root),
        "OUT": str(out),
    }
    tiny = [*TINY[:2], "1", *TINY[3:], "--data", str(tiny_sweep[0] / "data-tiny"), "--variants", "mlp"]

    def call(rc: int = 0, **extra: str) -> str:
        done = subprocess.run(
            ["bash", "tools/remote/gpu_sweep.sh", "backbone", "0", *tiny],
            cwd=repo,
            env={**env, **extra},
            capture_output=True,
            text=True,
        )
        assert done.returncode == rc, done.stdout[-2000:] + done.stderr[-2000:]
        return done.stdout

    shown = subprocess.run(["bash", "tools/remote/gpu_sweep.sh", "--help"], cwd=repo, capture_output=True, text=True)
    assert shown.returncode == 0 and "Usage" in shown.stdout and "SWEEP_ROOT" in shown.stdout
    assert ": training" in call()
    with tarfile.open(out / "backbone.tgz") as archive:
        names = archive.getnames()
    assert "backbone/mlp/seed0/result.json" in names and "backbone/table.md" in names
    assert not [n for n in names if "checkpoint" in n or n.endswith(".safetensors") or "/tb/" in n]
    (tracked / "backbone").mkdir(parents=True)
    with tarfile.open(out / "backbone.tgz") as archive:
        archive.extractall(tracked, filter="data")
    shutil.rmtree(root / "backbone")  # a fresh machine: only the tracked results (and the data) are there
    assert "backbone mlp seed0: skipped (finished" in call()
    (out / "backbone.tgz").unlink()
    call(rc=124, LIMIT="1")  # the sweep stopped by the time limit: the archive is still written
    with tarfile.open(out / "backbone.tgz") as archive:
        assert "backbone/mlp/seed0/result.json" in archive.getnames()


def _kill_session(sid: int) -> None:
    """SIGKILL every process of session ``sid`` (``timeout`` puts its command in a process group of its own, so
    killing the session leader's group would leave the sweep running)."""
    import os
    import signal

    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError):
                if os.getsid(int(entry.name)) == sid:
                    os.kill(int(entry.name), signal.SIGKILL)


def _gated_python(folder: Path, gate: Path) -> None:
    """A ``python`` in ``folder`` that, for the detached sweep only (``.job/sweep.py``, which runs the copy of the code
    under ``.job/src``), waits until ``gate`` exists before it runs: the test decides when the sweep may start
    training, so the checks made while it runs do not race it."""
    import shlex

    folder.mkdir()
    script = folder / "python"
    script.write_text(
        "#!/usr/bin/env bash\n"
        'case "${1:-}" in */.job/sweep.py)\n'
        f"  for _ in $(seq 12000); do [ -e {shlex.quote(str(gate))} ] && break; sleep 0.05; done\n"
        f"  [ -e {shlex.quote(str(gate))} ] || {{ echo 'gated python: no go-ahead in 600 s' >&2; exit 1; }} ;;\n"
        "esac\n"
        f'exec {shlex.quote(sys.executable)} "$@"\n'
    )
    script.chmod(0o755)


@pytest.mark.slow
def test_gpu_sweep_detached_sweep_outlives_its_call_and_is_followed_by_wait(tiny_sweep, tmp_path):
    """`gpu_study_session.sh` (here on the CPU, no benchmark) makes the data and calls `gpu_sweep.sh --start`,
    which leaves a sweep running in its own session: killing the call's process group, as the lent machine does
    when a command returns, does not stop it; `--wait` follows it (status 75 while it runs), then writes the
    archive and the log; a second sweep, --send and a foreground call are refused while it runs.

    The detached sweep is held before it trains until the checks of a running sweep are done (a gate file), so
    that under any load it neither ends nor prints its epoch lines before them; then `--wait` follows it to its
    end, which the script reads from the status file the sweep's shell writes after the sweep has exited."""
    import os
    import subprocess
    import tarfile

    repo = Path(__file__).resolve().parents[1]
    root, out, gate = tmp_path / "root", tmp_path / "out", tmp_path / "go"
    _gated_python(tmp_path / "bin", gate)
    env = {
        **os.environ,
        "PATH": f"{tmp_path / 'bin'}{os.pathsep}{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
        "DEVICE": "cpu",
        "SWEEP_RESULTS": str(tmp_path / "tracked"),
        "SWEEP_ROOT": str(root),
        "PARTS_IN": str(tmp_path / "parts_in"),
        "PARTS_OUT": str(tmp_path / "parts_out"),
        "OUT": str(out),
    }
    tiny = [*TINY[:2], "1", *TINY[3:], "--data", str(tiny_sweep[0] / "data-tiny"), "--variants", "mlp"]

    def call(*args: str, rc: int = 0) -> str:
        script = ["bash", "tools/remote/gpu_sweep.sh", *args]
        done = subprocess.run(script, cwd=repo, env=env, capture_output=True, text=True)
        assert done.returncode == rc, done.stdout[-2000:] + done.stderr[-2000:]
        return done.stdout + done.stderr

    assert "SECONDS must be a whole number >= 60" in call("--start", "backbone", "10", rc=1)
    assert "no detached sweep was started" in call("--wait", "backbone", "1", rc=1)
    start = subprocess.Popen(  # the session's first call: the data, then `gpu_sweep.sh --start`
        ["bash", "tools/remote/gpu_study_session.sh", "backbone", "300", *tiny],
        cwd=repo,
        env={**env, "BENCH": "0"},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    said, _ = start.communicate(timeout=120)
    _kill_session(start.pid)  # what the lent machine does to a command's leftovers
    pid = int((root / ".job" / "pid").read_text())
    try:
        assert start.returncode == 0 and "data: status 0" in said and "started detached" in said, said
        assert "pairs-sha256:" in (out / "data.log").read_text()
        assert re.search(r"\| MLP \| 0/1 \|", (out / "estimate.md").read_text())  # held: nothing trained yet
        os.kill(pid, 0)  # still running after its call ended
        assert "still runs" in call("--wait", "backbone", "0", rc=75)
        assert (root / ".job" / "src" / "mgwarp" / "kernels").is_dir()  # the code it runs is a copy
        assert "is running: --wait for it first" in call("--start", "backbone", "300", *tiny, rc=1)
        assert "is running" in call("--send", "backbone", "0", rc=1)
        assert "is running" in call("backbone", "0", *tiny, rc=1)
        assert "of backbone, not scale" in call("--wait", "scale", "1", rc=1)
        gate.touch()  # the sweep may train now
        followed = call("--wait", "backbone", "240")
    finally:
        _kill_session(pid)
    assert "backbone mlp seed0: done" in followed and "ended with status 0" in followed
    assert "epoch 1/1  train " in followed  # a line per epoch, no step bar in the log
    assert "1/1 runs finished (complete)" in (out / "backbone.log").read_text()
    with tarfile.open(out / "backbone.tgz") as archive:
        assert "backbone/mlp/seed0/result.json" in archive.getnames()
    assert "ended with status 0" in call("--wait", "backbone", "1")  # a finished sweep: its status again


@pytest.mark.slow
def test_a_run_locked_by_another_process_is_skipped_then_trained_once_released(tiny_sweep, tmp_path, capsys):
    """A run whose lock another process holds is skipped (no result), and trained by the next call once the
    lock is released; the lock file lives in OUT/<study>/.locks, not in the run folders."""
    import multiprocessing

    out, _ = tiny_sweep
    base = ["backbone", *TINY[:2], "1", *TINY[3:], "--data", str(out / "data-tiny"), "--out", str(tmp_path)]
    base += ["--no-progress", "--variants", "mlp"]
    run = runs.run_dir(tmp_path, "backbone", "mlp", 0)
    ctx = multiprocessing.get_context("spawn")
    locked, release = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold_run_lock, args=(str(run), locked, release))
    holder.start()
    try:
        assert locked.wait(60)
        capsys.readouterr()
        assert run_sweep(base) == 0
        text = capsys.readouterr().out
        assert "mlp seed0: skipped (another process of this OUT is training it)" in text and ": training" not in text
        assert not (run / runs.RESULT_FILE).exists()
    finally:
        release.set()
        holder.join(60)
    assert run_sweep(base) == 0
    assert "mlp seed0: training" in capsys.readouterr().out and (run / runs.RESULT_FILE).is_file()
    assert (tmp_path / "backbone" / ".locks" / "mlp-seed0.lock").is_file()
    assert sorted(p.name for p in (tmp_path / "backbone" / "mlp").iterdir()) == ["seed0"]


def _hold_run_lock(run: str, locked, release) -> None:
    with runs.run_lock(run) as mine:
        assert mine
        locked.set()
        release.wait(120)


def test_run_lock_is_exclusive_within_a_process_too(tmp_path):
    run = runs.run_dir(tmp_path, "scale", "small_5m", 2)
    with runs.run_lock(run) as first, runs.run_lock(run) as second:
        assert first and not second  # flock locks belong to the open file: a second open is refused
    with runs.run_lock(run) as again:
        assert again


def test_worker_settings_replace_device_data_and_time_limit():
    """A --devices worker gets the sweep's resolved settings on its device, with the data made for it and what is
    left of the time limit, through JSON unchanged (one pass per epoch stays one pass: not resolved again)."""
    import dataclasses

    from mgwarp.studies.config import SweepConfig

    settings = SweepConfig(
        "fusion",
        seeds=2,
        devices=["cuda:0", "cuda:1"],
        time_limit=500.0,
        variants=["additive", "concat"],
        data="/d/old",
        cudnn_benchmark=True,
        steps_per_epoch=0,
    ).resolved()
    assert settings.steps_per_epoch is None and settings.epochs == 20  # the full mode's default filled in
    got = sweep_lib.worker_settings(settings, "cuda:0", "/d/new", 480.5)
    assert (got.devices, got.device, got.data, got.time_limit) == (None, "cuda:0", "/d/new", 480.5)
    back = dataclasses.replace(got, devices=["cuda:0", "cuda:1"], device="cpu", data="/d/old", time_limit=500.0)
    assert back == settings
    assert SweepConfig(**json.loads(json.dumps(dataclasses.asdict(got)))) == got  # what the worker process reads
    with pytest.raises(ValueError, match="--only-seeds 2: outside the seeds 0..1 of --seeds"):
        SweepConfig("scale", seeds=2, only_seeds=[0, 2]).resolved()


def test_devices_all_is_every_cuda_device_or_a_clear_error(monkeypatch):
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert sweep_lib.expand_devices(["all"]) == ["cuda:0", "cuda:1"]
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 0)
    with pytest.raises(ValueError, match="--devices all: torch sees no CUDA device"):
        sweep_lib.expand_devices(["all"])
    assert sweep_lib.expand_devices(["cpu", "cpu"]) == ["cpu", "cpu"]


@pytest.mark.slow
def test_devices_pool_trains_every_run_once_across_workers(tiny_sweep, tmp_path, capfd):
    """--devices cpu cpu: two worker processes share the runs through their locks; every run is trained exactly
    once, each worker's lines carry its device, and the tables written at the end hold every run."""
    out, _ = tiny_sweep
    args = ["backbone", *TINY[:2], "2", *TINY[3:], "--data", str(out / "data-tiny"), "--out", str(tmp_path)]
    args += ["--no-progress", "--variants", "mlp", "gnn", "--devices", "cpu", "cpu"]
    assert run_sweep(args) == 0
    text = capfd.readouterr().out
    for name in ("mlp", "gnn"):
        for seed in (0, 1):
            assert text.count(f"backbone {name} seed{seed}: training") == 1, text
            assert (runs.run_dir(tmp_path, "backbone", name, seed) / runs.RESULT_FILE).is_file()
    assert "[cpu #0] " in text and "[cpu #1] " in text
    assert "4/4 runs finished (complete)" in text.splitlines()[-1]
    assert "run the same command again" not in text  # a worker that ends first names the runs still in training
    assert "trained on cpu (float32) 4 runs." in (tmp_path / "backbone" / "table.md").read_text()
    with open(tmp_path / "backbone" / "runs.csv", newline="") as f:
        assert sorted((r["Key"], r["Seed"]) for r in csv.DictReader(f)) == [
            ("gnn", "0"),
            ("gnn", "1"),
            ("mlp", "0"),
            ("mlp", "1"),
        ]


def test_estimate_counts_what_is_left_from_the_run_folders_and_a_bench_file(tmp_path, capsys):
    """--estimate: finished runs (result.json), runs in progress (metrics.csv rows) and runs not started, at the
    mean epoch time the variant's runs on the --device's kind measured, or the bench file's step time of the
    sweep's own setting for a variant not yet run there."""
    mlp = tmp_path / "backbone" / "mlp"
    (mlp / "seed0").mkdir(parents=True)
    history = [{"epoch": 1, "epoch_time_s": 1.0}, {"epoch": 2, "epoch_time_s": 3.0}]
    (mlp / "seed0" / runs.RESULT_FILE).write_text(json.dumps({"history": history}))
    (mlp / "seed1").mkdir()
    (mlp / "seed1" / "metrics.csv").write_text("epoch,step,val_loss,epoch_time_s\n1,100,0.5,2.0\n")
    rows = [
        {"preset": "cnn_resnet18", "upsample": "interpolate", "cudnn_benchmark": False, "step_ms": 99.0},
        {"preset": "cnn_resnet18", "upsample": "matmul", "cudnn_benchmark": False, "step_ms": 10.0},
        {"preset": "cnn_resnet18", "upsample": "matmul", "cudnn_benchmark": True, "step_ms": 5.0},
        {"preset": "cnn_resnet18", "upsample": "matmul", "layout": "channels_last", "step_ms": 1.0},  # not the sweep's
        {"preset": "gnn_gat4x128", "upsample": None, "cudnn_benchmark": False, "step_ms": None},  # failed row
        {"preset": "transformer_6x512", "step_ms": 30.0},
    ]
    transformer = tmp_path / "backbone" / "transformer" / "seed0"  # a finished run on the other kind of device
    transformer.mkdir(parents=True)
    done_on_cpu = {"train": {"device": "cpu"}, "history": [{"epoch": e, "epoch_time_s": 500.0} for e in (1, 2)]}
    (transformer / runs.RESULT_FILE).write_text(json.dumps(done_on_cpu))
    bench = tmp_path / "bench.json"
    bench.write_text(json.dumps({"meta": {}, "rows": rows}))
    args = ["backbone", "--out", str(tmp_path), "--seeds", "3", "--epochs", "4", "--steps-per-epoch", "100"]
    assert run_sweep([*args, "--estimate", "--bench", str(bench)]) == 0
    text = capsys.readouterr().out
    assert "| MLP | 1/3 | 1/4 | 1 | 2 (cpu runs) | 14 |" in text  # (1 + 3 + 2) / 3 s per epoch x (3 + 4) epochs
    assert "| CNN | 0/3 | — | 3 | 1 (bench) | 12 |" in text  # 10 ms x 100 steps x 12 epochs
    assert "| Transformer | 1/3 | — | 2 | 500 (cpu runs) | 4,000 |" in text
    assert "| GNN | 0/3 | — | 3 | — | — |" in text
    assert "4,026 s (1.12 h) of training steps left, plus gnn (no epoch measured yet)" in text
    cuda = [*args, "--estimate", "--bench", str(bench), "--device", "cuda:0"]
    assert run_sweep(cuda) == 0  # the CPU run's epochs say nothing of a GPU: the bench's step time instead
    assert "| Transformer | 1/3 | — | 2 | 3 (bench) | 24 |" in capsys.readouterr().out
    on_cpu = tmp_path / "bench_cpu.json"
    on_cpu.write_text(json.dumps({"meta": {"device": "cpu"}, "rows": rows}))
    assert run_sweep([*cuda[:-3], str(on_cpu), "--device", "cuda:0"]) == 1
    assert "timed on cpu, but the estimate is for --device cuda:0" in capsys.readouterr().err
    (tmp_path / "other.json").write_text("[1, 2]")
    assert run_sweep([*args, "--estimate", "--bench", str(tmp_path / "other.json")]) == 1
    assert "not a tools/bench_backbones.py --json file" in capsys.readouterr().err
    assert run_sweep([*args, "--estimate", "--bench", str(bench), "--cudnn-benchmark"]) == 0
    assert "| CNN | 0/3 | — | 3 | 0.5 (bench) | 6 |" in capsys.readouterr().out
    assert not (tmp_path / "backbone" / "table.md").exists()  # nothing written, nothing trained
