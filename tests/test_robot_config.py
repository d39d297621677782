"""Per-robot settings a user chooses: links kept free of skin, the regions the data traversals track (a warning
instead of a silent fallback when the shipped robot's regions are not in a skin)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mgwarp import Skin
from mgwarp.data.traversal import tracked_points
from mgwarp.defaults import DEFAULT_TRACKED_REGIONS
from mgwarp.skin import SkinError


def test_skin_kept_off_named_links(robot):
    """exclude_links drops those links' MPs and leaves every other MP as it was (same positions, normals and
    order); a pattern that matches no link, or one that leaves no skin, is an error naming the links."""
    full = Skin.sample(robot, spacing=0.05)
    part = Skin.sample(robot, spacing=0.05, exclude_links=["torso", "head", "right_*"])
    gone = {robot.link_index(n) for n in robot.link_names if n in ("torso", "head") or n.startswith("right_")}
    keep = ~np.isin(full.link, sorted(gone))
    assert 0 < part.n_points == keep.sum() < full.n_points
    np.testing.assert_array_equal(part.link, full.link[keep])
    np.testing.assert_array_equal(part.local_position, full.local_position[keep])
    np.testing.assert_array_equal(part.local_normal, full.local_normal[keep])
    np.testing.assert_array_equal(part.ids, np.arange(part.n_points))
    assert not set(part.point_link_names()) & {"torso", "head", "right_hand"}
    with pytest.raises(SkinError, match=r"'pedestal' matches no link of robot dual_arm; links are: torso, head"):
        Skin.sample(robot, spacing=0.05, exclude_links=["pedestal"])
    with pytest.raises(SkinError, match="leave robot dual_arm without skin"):
        Skin.sample(robot, spacing=0.05, exclude_links=["*"])


def test_tracked_regions_missing_from_a_skin_are_said(robot):
    skin = Skin.sample(robot, spacing=0.05)
    with pytest.warns(UserWarning, match=r"tracked regions nose are not in the skin: skipped; choose them"):
        assert len(tracked_points(skin, ("left_hand", "nose"))) == 1
    other = Skin.sample(robot, spacing=0.05, exclude_links=["left_*", "right_hand", "right_forearm"])
    with pytest.warns(UserWarning, match=r"none of the tracked regions \(left_hand, right_hand.*\) is in the skin: "):
        assert len(tracked_points(other, DEFAULT_TRACKED_REGIONS)) == 1


def test_cli_tracked_regions_and_skin_exclusion_are_recorded(tmp_path, capsys):
    from mgwarp.cli import main

    out = tmp_path / "d"
    argv = ["data", "generate", "--out", str(out), "--pairs", "40", "--steps", "30", "--traversals-per-shard", "2"]
    argv += ["--spacing", "0.06", "--skin-exclude", "torso", "--skin-exclude", "head"]
    assert main([*argv, "--tracked-region", "left_hand", "--tracked-region", "right_wrist"]) == 0
    config = json.loads((out / "manifest.json").read_text())["config"]
    assert config["traversal"]["tracked_regions"] == ["left_hand", "right_wrist"] and len(config["tracked_points"]) == 2
    skin = Skin.load(out / "skin.npz")
    assert "torso" not in skin.point_link_names() and "head" not in skin.point_link_names()
    assert main(["data", "generate", "--out", str(out), "--resume"]) == 0  # the saved regions and skin
    assert "complete" in capsys.readouterr().out
    assert main(["skin", "build", "--out", str(tmp_path / "s.npz"), "--skin-exclude", "pedestal"]) == 2
    assert "'pedestal' matches no link" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_start_pose_is_shown_and_recorded(tmp_path, capsys):
    """``--start-pose``: ``robot info`` prints the task start pose with it, a dataset records it (its robot reloads
    with it, ``--resume`` keeps it and refuses another), a joint the robot lacks is a one-line error."""
    from mgwarp.cli import main
    from mgwarp.data.store import load_dataset_robot

    assert main(["robot", "info", "--start-pose", "left_elbow=-0.5", "--spacing", "0.08"]) == 0
    shown = capsys.readouterr().out
    assert "start pose given: left_elbow=-0.5" in shown
    assert "task start pose (neutral but 4 joints): left_shoulder_pitch=-0.900, left_elbow=-0.500" in shown
    assert main(["robot", "info", "--start-pose", "left_knee=1"]) == 2
    assert (
        "start pose: dual_arm has no joint 'left_knee'; its joints are: left_shoulder_pitch" in capsys.readouterr().err
    )
    out = tmp_path / "d"
    argv = ["data", "generate", "--out", str(out), "--pairs", "40", "--steps", "30", "--traversals-per-shard", "2"]
    assert main([*argv, "--spacing", "0.06", "--start-pose", "left_elbow=-0.5"]) == 0
    config = json.loads((out / "manifest.json").read_text())["config"]
    assert config["robot"] == "default" and config["robot_options"] == {"start_pose": {"left_elbow": -0.5}}
    assert load_dataset_robot(config["robot"], config["robot_options"]).start_pose == {"left_elbow": -0.5}
    capsys.readouterr()
    assert main(["data", "generate", "--out", str(out), "--resume", "--start-pose", "left_elbow=-0.4"]) == 2
    assert "different settings (robot_options)" in capsys.readouterr().err
    assert main(["data", "generate", "--out", str(out), "--resume"]) == 0  # the saved start pose
    assert "complete" in capsys.readouterr().out
