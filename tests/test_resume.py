"""Resume semantics users expect: a run trained longer (``--epochs`` larger), incompatible changes still refused,
the temporary files of a killed run removed, a model file carrying its skin's fingerprint."""

from __future__ import annotations

import dataclasses
import json

import pytest

from mgwarp import train
from mgwarp.model import CheckpointError
from mgwarp.model.checkpoint import model_skin_metadata, resolve_model_file
from mgwarp.train.step import lr_factor
from tests.train_support import TinyPairs, kin, small_skin, tiny_config  # noqa: F401 (fixtures by name)


@pytest.mark.slow
def test_a_finished_run_trains_longer_and_cleans_a_killed_writers_temp_files(tmp_path, kin, robot, small_skin, capsys):
    """2 epochs, then resumed with epochs=4: the first two epochs are kept as they were, the next two follow the
    warm-up + cosine schedule of 4 epochs (16 steps) from where the run stood; fewer epochs than saved, or another
    learning rate, is refused; a ``.loss.png.*.tmp`` left by a kill -9 is removed on resume."""
    config = tiny_config(tmp_path / "run", epochs=2)
    first = train.train(config, TinyPairs(kin, 64, 16, seed=1), None, robot, small_skin)
    assert [r["step"] for r in first["history"]] == [4, 8]
    stale = tmp_path / "run" / ".loss.png.k3j2h1x0.tmp"
    stale.write_bytes(b"half a png")
    longer = dataclasses.replace(config, epochs=4)
    resumed = train.train(longer, TinyPairs(kin, 64, 16, seed=1), None, robot, small_skin, resume=True)
    err = capsys.readouterr().err
    assert not stale.exists() and f"removed {stale}" in err
    assert "set up for 2 epochs and resumes for 4" in err
    history = resumed["history"]
    assert len(history) == 4 and history[:2] == first["history"]
    for row, total in zip(history, (8, 8, 16, 16), strict=True):
        want = config.lr * lr_factor(row["step"] - 1, config.warmup_steps, total, config.min_lr_ratio)
        assert row["lr"] == pytest.approx(want, rel=1e-6), row
    assert json.loads((tmp_path / "run" / "config.json").read_text())["train"]["epochs"] == 4
    with pytest.raises(CheckpointError, match=r"train\.epochs: saved 4, now 3"):
        train.train(
            dataclasses.replace(config, epochs=3), TinyPairs(kin, 64, 16, seed=1), None, robot, small_skin, True
        )
    with pytest.raises(CheckpointError, match=r"train\.lr: saved 0\.003, now 0\.01"):
        train.train(dataclasses.replace(longer, lr=1e-2), TinyPairs(kin, 64, 16, seed=1), None, robot, small_skin, True)
    meta = model_skin_metadata(resolve_model_file(tmp_path / "run"))
    assert meta == {
        "points_fingerprint": small_skin.points_fingerprint(),
        "n_points": small_skin.n_points,
        "robot_fingerprint": robot.fingerprint(),
    }
