"""Progress off a terminal (mgwarp.progress): lines with what is done and an ETA, on updates and between them, and
the CLI's data generation and training with their output piped."""

from __future__ import annotations

import gc
import io
import json
import os
import re
import subprocess
import sys
import time

import pytest

from mgwarp.progress import Progress

LINE = re.compile(
    r"^(?P<desc>.+): (?P<n>[\d,]+)/(?P<total>[\d,]+) (?P<unit>\w+) \(\d+%\), \d+:\d\d elapsed, (?P<eta>.+)$"
)


def _wait_for(buffer: io.StringIO, text: str, timeout: float = 60.0) -> None:
    """Until ``text`` is in ``buffer`` (written by the progress thread), at most ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while text not in buffer.getvalue():
        assert time.monotonic() < deadline, f"no {text!r} in {timeout} s: {buffer.getvalue()!r}"
        time.sleep(0.02)


def test_a_line_at_every_update_with_interval_zero_and_a_last_one_at_close():
    out = io.StringIO()
    with Progress(4, "epoch 1/2", unit="step", interval=0, file=out) as bar:
        for _ in range(3):
            bar.update()
        bar.set_postfix(loss="0.5")
        bar.update()
    lines = out.getvalue().splitlines()  # the last update wrote the last count: close adds no line
    assert [LINE.match(line)["n"] for line in lines] == ["1", "2", "3", "4"]
    assert all(LINE.match(line)["desc"] == "epoch 1/2" and LINE.match(line)["unit"] == "steps" for line in lines)
    assert lines[0].endswith("ETA 0:00") and lines[-1].endswith("elapsed, done, loss=0.5")
    out = io.StringIO()
    with Progress(4, "data", unit="pair", interval=3600, file=out) as bar:
        bar.update(3)  # stopped early (an error, max_shards): close writes where it got
    assert out.getvalue().startswith("data: 3/4 pairs (75%), ") and len(out.getvalue().splitlines()) == 1


def test_no_lines_when_disabled_and_none_between_updates_closer_than_the_interval():
    out = io.StringIO()
    with Progress(5, "data", enabled=False, interval=0, file=out) as bar:
        bar.update(5)
    with Progress(5, "epoch 1/1", leave=False, interval=3600, file=out) as bar:
        bar.update(5)
    assert out.getvalue() == ""
    with Progress(5, "data", unit="pair", initial=2, interval=3600, file=out) as bar:
        bar.update(3)
    assert out.getvalue().startswith("data: 5/5 pairs (100%), ") and len(out.getvalue().splitlines()) == 1


def test_a_line_comes_while_one_update_takes_longer_than_the_interval():
    """The background thread writes the count (and an ETA from the units done so far) without any update."""
    out = io.StringIO()
    bar = Progress(10, "data", unit="pair", interval=0.2, file=out)
    bar.update(4)
    _wait_for(out, "data: 4/10 pairs (40%)")
    bar.close()
    first = out.getvalue().splitlines()[0]
    assert LINE.match(first)["eta"].startswith("ETA ") and "?" not in first
    bar = Progress(10, "data", unit="pair", interval=0.2, file=out)
    _wait_for(out, "data: 0/10 pairs (0%)")  # nothing done yet: still a line
    bar.close()
    assert "ETA ?" in out.getvalue()


def test_a_progress_left_without_close_stops_writing_once_collected():
    out = io.StringIO()
    bar = Progress(10, "data", interval=0.05, file=out)
    thread = bar._thread
    del bar
    gc.collect()
    thread.join(timeout=60)
    assert not thread.is_alive()


@pytest.mark.slow
def test_data_generation_and_training_log_progress_when_piped(tmp_path):
    """`mgwarp data generate` and `mgwarp train` with stdout and stderr piped into one stream: progress lines
    (here at every update) with done/total and an ETA, before the summary they lead to."""
    env = {**os.environ, "MGWARP_PROGRESS_INTERVAL": "0"}

    def mgwarp(*args: str) -> list[str]:
        done = subprocess.run(
            [sys.executable, "-m", "mgwarp.cli", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
            timeout=600,
        )
        assert done.returncode == 0, done.stdout
        return done.stdout.splitlines()

    data = tmp_path / "ds"
    generate = ["--pairs", "600", "--steps", "200", "--spacing", "0.05", "--traversals-per-shard", "4"]
    lines = mgwarp("data", "generate", "--out", str(data), *generate)
    shown = [line for line in lines if line.startswith("data: ")]
    assert [LINE.match(line)["total"] for line in shown] == ["600"] * len(shown) and len(shown) >= 2
    assert LINE.match(shown[0])["eta"].startswith("ETA ") and shown[-1].startswith("data: 600/600 pairs (100%)")
    summary = next(i for i, line in enumerate(lines) if line.startswith(f"{data}: 600 pairs"))
    assert lines.index(shown[-1]) < summary

    config = tmp_path / "tiny.json"
    config.write_text(json.dumps({"width": 16, "depth": 1, "encoder_hidden": 0}))
    train = ["--config", str(config), "--epochs", "1", "--steps-per-epoch", "3", "--batch-size", "16"]
    lines = mgwarp("train", "--data", str(data), *train, "--val-batches", "1", "--out", str(tmp_path / "run"))
    steps = [LINE.match(line) for line in lines if line.startswith("epoch 1/1: ")]
    assert [(m["n"], m["total"], m["unit"]) for m in steps] == [
        ("1", "3", "steps"),
        ("2", "3", "steps"),
        ("3", "3", "steps"),
    ]
    assert steps[0]["eta"].startswith("ETA ") and steps[-1]["eta"] == "done"
    epoch = next(i for i, line in enumerate(lines) if line.startswith("epoch 1/1  train "))
    assert lines.index(steps[-1][0]) < epoch
