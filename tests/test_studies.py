"""mgwarp.studies.learned's task variants: each changes one thing of a shipped task, as its docstring says."""

from __future__ import annotations

import numpy as np
import pytest

from mgwarp.studies.learned import VARIANTS, task_variant


def test_task_variants_change_one_thing_each(robot):
    from mgwarp.control.tasks import make_task

    for task in ("sequential", "simultaneous"):
        base = make_task(task, robot)

        shifted = task_variant(make_task(task, robot), "shift", robot)
        for a, b in zip(base.objects, shifted.objects, strict=True):
            assert np.allclose(np.subtract(b.position[:2], a.position[:2]), [0.02, -0.02]) and b.size == a.size
        for a, b in zip(base.stages, shifted.stages, strict=True):
            moved = [np.subtract(q.target, p.target) for p, q in zip(a, b, strict=True)]
            assert np.allclose(moved, [[0.02, -0.02]] * len(a))
        assert np.array_equal(shifted.q0, base.q0)

        small = task_variant(make_task(task, robot), "small", robot)
        for a, b in zip(base.objects, small.objects, strict=True):
            if a.kind == "box":  # 7 cm sides become 6 cm, a 12 cm side stays
                assert b.size == tuple(0.06 if s == 0.07 else s for s in a.size)
            else:  # the cylinder's radius
                assert b.size == (0.03, *a.size[1:])
            assert b.position == a.position

        lo, hi = robot.joint_limits.T
        for name, sigma in (("start_s1", 0.1), ("wide_s2", 0.3)):
            moved = task_variant(make_task(task, robot), name, robot)
            again = task_variant(make_task(task, robot), name, robot)
            dq = moved.q0 - base.q0
            assert np.array_equal(moved.q0, again.q0)  # seeded by the name
            assert np.all((lo - 1e-6 <= moved.q0) & (moved.q0 <= hi + 1e-6)) and 0 < np.abs(dq).max() < 6 * sigma
            assert moved.objects == base.objects
    assert len(set(VARIANTS)) == 6
    with pytest.raises(ValueError, match="unknown variant 'tall'; variants are start_s1"):
        task_variant(make_task("sequential", robot), "tall", robot)


def test_noise_curve_runs_every_point_and_replots(tmp_path, capsys):
    """``mgwarp study noise-curve`` for 3 steps of 2 worlds: a dls row per task and one row per (model, law,
    sigma); ``--replot`` rewrites the CSV and plot from the JSON alone; a bad --model is named."""
    import json

    from mgwarp.cli import main
    from mgwarp.control.controllers import SHIPPED_MODEL

    out = tmp_path / "noise"
    argv = ["study", "noise-curve", "--model", f"on={SHIPPED_MODEL}", "--sigmas-mm", "0", "5", "--tasks"]
    argv += ["simultaneous", "--worlds", "2", "--max-steps", "3", "--iterations", "1", "--out", str(out)]
    assert main(argv) == 0
    rows = json.loads((out / "noise_curve.json").read_text())
    assert [(r["controller"], r["iterations"], r["sigma_mm"]) for r in rows] == [
        ("dls", None, 0.0),
        ("learned_on", 1, 0.0),
        ("learned_on", 1, 5.0),
    ]
    assert all(r["worlds"] == 2 for r in rows)
    (out / "noise_curve.png").unlink()
    assert main(["study", "noise-curve", "--replot", "--out", str(out)]) == 0
    assert (out / "noise_curve.png").stat().st_size > 0 and (out / "noise_curve.csv").read_text().count("\n") == 4
    assert main(["study", "noise-curve", "--model", "no-equals-sign", "--out", str(out)]) != 0
    assert "NAME=PATH" in capsys.readouterr().err


def test_heldout_compares_training_and_fresh_states(tmp_path):
    """``mgwarp.studies.heldout.heldout_local`` on a tiny train-local run (uniform states): both losses finite
    and positive, the fresh draw another one; a folder that is no run is named."""
    from mgwarp.studies.heldout import heldout_local
    from mgwarp.train.local import LocalTrainConfig, train_local

    run = tmp_path / "run"
    train_local(LocalTrainConfig(out=str(run), steps=2, batch_size=8, width=16, depth=1, encoder_hidden=8))
    (row,) = heldout_local([run], pairs=256, out=tmp_path / "heldout.md", log=lambda line: None)
    assert row["states"] == "uniform" and row["pool"] == "endless"
    assert 0 < row["train_states"] and 0 < row["fresh_states"] and row["train_states"] != row["fresh_states"]
    assert "| run |" in (tmp_path / "heldout.md").read_text() and (tmp_path / "heldout.json").is_file()
    with pytest.raises(FileNotFoundError, match="train_local.json"):
        heldout_local([tmp_path], pairs=256)


@pytest.mark.slow
def test_heldout_evaluates_a_run_on_its_own_robot(tmp_path):
    """A train-local run of another robot (the Panda, 8 DoF) is evaluated on that robot, not the shipped one (the
    study once built every run's pairs on the shipped dual arm)."""
    from mgwarp.studies.heldout import heldout_local
    from mgwarp.train.local import LocalTrainConfig, train_local

    from .conftest import robot_data_file

    run = tmp_path / "panda"
    urdf = robot_data_file("panda_description/urdf/panda.urdf")
    cfg = LocalTrainConfig(out=str(run), robot=str(urdf), steps=2, batch_size=8, width=16, depth=1, encoder_hidden=8)
    train_local(cfg)
    (row,) = heldout_local([run], pairs=256, log=lambda line: None)
    assert np.isfinite(row["train_states"]) and np.isfinite(row["fresh_states"]) and row["train_states"] > 0
