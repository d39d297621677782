"""The scene scripts run headless for a few frames and write their outputs."""

from __future__ import annotations

import json
import runpy
import sys
from pathlib import Path

import pytest

SCENES = Path(__file__).resolve().parents[1] / "scenes"


@pytest.mark.parametrize(
    "task, solver, scene_args, expected",
    [
        ("sequential", "steel", ["--substeps", "2", "--collide-every", "2", "--solver-iterations", "6"], (2, 2, 6)),
        ("simultaneous", "xpbd", [], (5, 1, 4)),
        ("sequential", "steel", ["--fast"], (2, 2, 12)),
        ("simultaneous", "steel", ["--fast", "--collide-every", "1"], (2, 1, 12)),
    ],
)
def test_scene_script_runs_a_few_frames(task, solver, scene_args, expected, tmp_path, monkeypatch, capsys):
    """Scene settings (substeps, collide_every, solver_iterations) from the options, --fast with overrides."""
    usd = tmp_path / f"{task}.usda"
    argv = [f"{task}.py", "--num-frames", "15", "--out", str(tmp_path), "--output-path", str(usd), "--solver", solver]
    argv += scene_args
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as done:
        runpy.run_path(str(SCENES / f"{task}.py"), run_name="__main__")
    assert done.value.code == 0
    assert usd.is_file() and (tmp_path / f"{task}_preview.png").is_file()
    assert (tmp_path / f"{task}_dls_trajectories.png").is_file()
    assert f"| {task} | dls |" in capsys.readouterr().out
    summary = json.loads((tmp_path / f"{task}_dls_summary.json").read_text())
    assert summary["solver"] == solver
    settings = (summary["substeps"], summary["collide_every"], summary["solver_iterations"])
    assert settings == expected


def test_scene_script_help(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["sequential.py", "--help"])
    with pytest.raises(SystemExit):
        runpy.run_path(str(SCENES / "sequential.py"), run_name="__main__")
    assert "--checkpoint" in capsys.readouterr().out


def _scene(argv: list[str], monkeypatch) -> int:
    monkeypatch.setattr(sys, "argv", ["sequential.py", *argv])
    with pytest.raises(SystemExit) as done:
        runpy.run_path(str(SCENES / "sequential.py"), run_name="__main__")
    return done.value.code


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--controller", "learned", "--gain", "nan"], "gain must be a finite number >= 0"),
        (["--controller", "learned", "--checkpoint", "no/such/run"], "no model at no/such/run"),
        (["--device", "cuda:97"], "device 'cuda:97' is not available"),
    ],
)
def test_scene_script_reports_user_errors_in_one_line(argv, message, tmp_path, monkeypatch, capsys):
    assert _scene([*argv, "--num-frames", "1", "--out", str(tmp_path)], monkeypatch) == 2
    err = capsys.readouterr().err
    assert err.startswith("sequential.py: error: ") and message in err and "Traceback" not in err


@pytest.mark.parametrize("frames", ["0", "-3"])
def test_scene_script_rejects_frame_counts_below_one(frames, monkeypatch, capsys):
    assert _scene(["--num-frames", frames], monkeypatch) == 2
    assert "--num-frames: must be >= 1" in capsys.readouterr().err


def test_scene_script_help_says_what_runs_where(monkeypatch, capsys):
    assert _scene(["--help"], monkeypatch) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "device of the whole loop (scene, planner, controller)" in text and "default: the task's length" in text


@pytest.mark.slow
def test_scene_script_hides_warp_module_loads(tmp_path):
    """In a fresh process (the test process has loaded the kernels already): no ``Module ... load`` lines."""
    import subprocess

    cmd = [sys.executable, str(SCENES / "sequential.py"), "--num-frames", "1", "--out", str(tmp_path)]
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=SCENES.parent, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "| sequential | dls |" in run.stdout and "Module" not in run.stdout + run.stderr
