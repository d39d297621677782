"""The mgwarp command: robot info, skin build, demo, errors."""

from __future__ import annotations

import argparse
import ast
import json
import subprocess
import sys

import numpy as np
import pytest

from mgwarp import Skin
from mgwarp.cli import build_parser, main


def test_robot_info(capsys):
    assert main(["robot", "info"]) == 0
    out = capsys.readouterr().out
    assert "14 DoF" in out and "left_forearm" in out and "MPs" in out


def test_skin_build_then_info_reads_it(tmp_path, capsys, robot):
    path = tmp_path / "skin.npz"
    assert main(["skin", "build", "--out", str(path), "--spacing", "0.03", "--seed", "2"]) == 0
    skin = Skin.load(path, robot=robot)
    assert skin.spacing == 0.03 and skin.seed == 2
    assert main(["robot", "info", "--skin", str(path)]) == 0
    assert f"{skin.n_points} MPs" in capsys.readouterr().out


def test_skin_build_into_an_existing_folder_writes_skin_npz(tmp_path, capsys, robot):
    assert main(["skin", "build", "--out", str(tmp_path), "--spacing", "0.06"]) == 0
    assert f"wrote {tmp_path / 'skin.npz'}" in capsys.readouterr().out
    assert Skin.load(tmp_path / "skin.npz", robot=robot).spacing == 0.06
    assert not tmp_path.with_suffix(".npz").exists()


@pytest.mark.slow
def test_demo_runs_the_whole_pipeline(tmp_path, capsys):
    args = ["demo", "--out", str(tmp_path), "--pairs", "3000", "--epochs", "1", "--width", "32", "--depth", "1"]
    assert main([*args, "--max-steps", "20", "--spacing", "0.045"]) == 0
    out = capsys.readouterr().out
    assert "[4/4]" in out and "| sequential | hybrid |" in out and "| simultaneous | dls |" in out
    shown = ast.literal_eval(out.split("by split ")[1].split("\n")[0])  # the whole dataset's split counts
    assert sum(shown.values()) == 3000 and shown["train"] > shown["val"] + shown["test"]
    assert (tmp_path / "data" / "manifest.json").is_file() and (tmp_path / "data" / "split_distributions.png").is_file()
    assert (tmp_path / "model" / "best.safetensors").is_file()
    assert (tmp_path / "sequential_hybrid.usd").is_file() and (tmp_path / "sequential_hybrid_preview.png").is_file()
    assert len(list((tmp_path / "plots").glob("*.png"))) == 12 and (tmp_path / "summary.md").is_file()


def test_demo_rejects_a_skin_its_tasks_cannot_use_before_any_work(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--pairs", "3000", "--spacing", "0.06"]) == 2
    assert "cannot run on this skin" in capsys.readouterr().err
    assert not (tmp_path / "data").exists()


def test_errors_are_reported_not_raised(tmp_path, capsys):
    assert main(["robot", "info", str(tmp_path / "missing.urdf")]) == 2
    assert "not found" in capsys.readouterr().err
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot")
    assert main(["robot", "info", str(bad)]) == 2
    assert "not a URDF: the file is not well-formed XML" in capsys.readouterr().err
    np.testing.assert_equal(main(["skin", "build", "--out", str(tmp_path / "s.npz"), "--spacing", "0"]), 2)


def test_ctrl_c_is_one_line_and_exit_code_130(monkeypatch, capsys):
    from mgwarp.cli import robot

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(robot, "cmd_robot_info", interrupted)
    assert main(["robot", "info"]) == 130
    err = capsys.readouterr().err
    assert err.startswith("mgwarp: interrupted; what was written is complete") and "--resume" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_demo_help_says_it_resumes_and_a_settings_mismatch_suggests_a_new_out(tmp_path, capsys, robot):
    import pytest

    from mgwarp.data.store import generate_dataset
    from mgwarp.data.traversal import TraversalConfig

    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    assert "is resumed" in " ".join(capsys.readouterr().out.split())
    skin = Skin.sample(robot, spacing=0.045)
    generate_dataset(tmp_path / "data", 300, robot, skin, traversal=TraversalConfig(steps=60), progress=False)
    assert main(["demo", "--out", str(tmp_path), "--pairs", "3000", "--spacing", "0.045"]) == 2
    err = capsys.readouterr().err
    assert "cannot resume" in err and "--out NEW_DIR" in err


def _verb_paths(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every command path of ``parser`` (``()``, ``("data",)``, ``("data", "generate")``, ...)."""
    paths = [path]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                paths += _verb_paths(sub, (*path, name))
    return paths


def test_help_of_every_verb_imports_neither_newton_warp_nor_torch():
    """``mgwarp --help``, each ``mgwarp VERB --help`` and ``import mgwarp`` load no heavy module (they answer in
    about 0.15 s instead of 10-16 s on the 2-core development machine, BENCHMARKS.md)."""
    paths = _verb_paths(build_parser())
    assert ("train",) in paths and ("data", "generate") in paths and ("export", "robot") in paths
    code = (
        "import contextlib, io, json, sys\n"
        "import mgwarp\n"
        "from mgwarp.cli import main\n"
        "heavy = lambda: sorted(m for m in ('newton', 'warp', 'torch') if m in sys.modules)\n"
        "found = {'import mgwarp': heavy()}\n"
        f"for path in {paths!r}:\n"
        "    with contextlib.redirect_stdout(io.StringIO()) as out, contextlib.suppress(SystemExit):\n"
        "        main([*path, '--help'])\n"
        "    assert 'usage: mgwarp' in out.getvalue(), path\n"
        "    found[' '.join(path) or '(none)'] = heavy()\n"
        "print(json.dumps(found))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    found = json.loads(done.stdout)
    assert len(found) == len(paths) + 1
    assert all(not heavy for heavy in found.values()), found
