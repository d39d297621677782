"""Baxter (dual arm, example-robot-data) through the single-arm ``push`` task: its start pose in ``START_POSES``
holds the left wrist above a table that stands above the floor, collision-free (no MP in the table, in the box or
in self-contact by the pair list of its neutral pose), and dls pushes the box closed-loop; a start pose a user gives
(``Robot.from_file(start_pose=)``, ``--start-pose``) is the one the tasks start from."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from mgwarp import Robot, Skin
from mgwarp.collision import Table, link_distances, self_contact_pairs
from mgwarp.control.tasks import PUSH_TABLE_DROP, START_POSES, default_q0, make_task
from mgwarp.kinematics import Kinematics
from mgwarp.robot import RobotError, parse_start_pose

from .conftest import robot_data_file

BAXTER = "baxter_description/urdf/baxter.urdf"
#: Baxter's fixed pedestal and collision-only head links get no skin (as in RESULTS.md).
EXCLUDE = ["pedestal", "collision_head_link_*"]
#: baxter_interface's "neutral" arm pose: the gripper hangs 0.14 m below the wrist.
GRIPPER_DOWN = {"left_s0": -0.785, "left_s1": -0.55, "left_e1": 0.75, "left_w1": 1.26}


@pytest.fixture(scope="module")
def baxter():
    return Robot.from_file(robot_data_file(BAXTER))


@pytest.mark.slow
def test_baxter_push_task_starts_collision_free(baxter):
    spec = make_task("push", baxter, region="left_wrist")
    assert [k for k in START_POSES if k in baxter.joint_names]  # Baxter's own entries
    q0 = spec.q0
    for name in ("left_s1", "right_s1", "left_e1"):
        assert q0[baxter.joint_names.index(name)] == pytest.approx(START_POSES[name])
    assert q0[baxter.joint_names.index("left_s0")] == -q0[baxter.joint_names.index("right_s0")]  # mirrored
    kin = Kinematics(baxter)
    wrist = kin.frame(q0, "left_wrist")
    top = spec.scene["table_height"]
    assert top == pytest.approx(wrist[2, 3] - PUSH_TABLE_DROP, abs=1e-6)
    assert 0.05 < top < wrist[2, 3]  # above the floor (z = 0), below the wrist
    assert wrist[:3, 2] @ (1, 0, 0) > 0.99  # the wrist points forward: the gripper ahead, not below it
    skin = Skin.sample(baxter, spacing=0.04, exclude_links=EXCLUDE)
    points = Kinematics(baxter, skin).points(q0)
    radius = spec.scene_config().mp_radius
    table = Table.of_scene(spec.scene_config())
    assert table.depth(points, radius) == 0.0  # no MP sphere reaches into the table
    over = (np.abs(points[:, :2] - table.center) <= np.divide(table.size, 2)).all(axis=1)
    assert over.sum() > 50 and points[over, 2].min() - radius > top + 0.05  # the arm over the table, clear of it
    (box,) = spec.objects
    half = np.divide(box.size, 2)
    centre = np.array([*box.position, top + half[2]])
    gap = np.linalg.norm(np.maximum(np.abs(points - centre) - half, 0.0), axis=1)  # distance to the box [m]
    assert gap.min() > radius + 0.02
    pairs = self_contact_pairs(baxter, skin, radius=radius, q_start=baxter.neutral_q())  # arms out sideways
    d = link_distances(skin, points)[pairs.pairs[:, 0], pairs.pairs[:, 1]]
    assert pairs.n_pairs > 100 and d.min() > 2 * radius, pairs.names[int(np.argmin(d))]


@pytest.mark.slow
def test_a_start_pose_given_by_the_user_is_applied(baxter, tmp_path):
    """``from_file(start_pose=)`` and ``--start-pose`` start the tasks there (the table moves with the wrist);
    bad names and values are refused naming them; a gripper hanging below the pushing wrist is refused."""
    from mgwarp.cli.common import load_robot

    path = robot_data_file(BAXTER)
    given = Robot.from_file(path, start_pose={"left_s1": -0.95, "left_e1": 1.7})
    assert given.start_pose == {"left_s1": -0.95, "left_e1": 1.7}
    assert given.load_options["start_pose"] == given.start_pose  # what a dataset records to reload it
    q0 = default_q0(given)
    assert q0[given.joint_names.index("left_s1")] == pytest.approx(-0.95)
    assert q0[given.joint_names.index("left_w1")] == pytest.approx(START_POSES["left_w1"])  # not given: kept
    wrist = Kinematics(given).frame(q0, "left_wrist")[2, 3]
    spec = make_task("push", given, region="left_wrist")
    assert np.array_equal(spec.q0, q0)
    assert spec.scene["table_height"] == pytest.approx(wrist - PUSH_TABLE_DROP, abs=1e-6)
    assert spec.scene["table_height"] != pytest.approx(make_task("push", baxter, "left_wrist").scene["table_height"])
    args = argparse.Namespace(start_pose=["left_s1=-0.95", "left_e1=1.7"], package_dirs=None)
    assert load_robot(str(path), args).start_pose == given.start_pose  # the CLI's --start-pose
    assert parse_start_pose("a=1, b=-0.5") == {"a": 1.0, "b": -0.5}
    with pytest.raises(ValueError, match=r"expected JOINT=VALUE .*got 'left_s1'"):
        parse_start_pose(["left_s1"])
    with pytest.raises(RobotError, match=r"baxter has no joint 'left_s9'; its joints are: head_pan, right_s0"):
        given.set_start_pose({"left_s9": 0.0})
    with pytest.raises(RobotError, match=r"left_e1 = 3 is outside its limits \[-0\.05, 2\.618\]"):
        given.set_start_pose({"left_e1": 3.0})
    with pytest.raises(RobotError, match="r_gripper_r_finger_joint is a mimic joint .*set r_gripper_l_finger_joint"):
        given.set_start_pose({"r_gripper_r_finger_joint": 0.01})
    given.set_start_pose(GRIPPER_DOWN)
    with pytest.raises(
        ValueError, match=r"left_wrist carries left_gripper, l_gripper_l_finger_tip, .*at or below the table"
    ):
        make_task("push", given, region="left_wrist")
    given.set_start_pose({})
    assert "start_pose" not in given.load_options and given.start_pose == {}


@pytest.mark.slow
def test_baxter_pushes_the_box_closed_loop(baxter):
    """dls through the same Scene / planner / runner as the paper's tasks (a 50 mm skin: 611 MPs, ~15 s): the side
    of the left wrist pushes the box 12 cm to within the success tolerance, without collision."""
    from mgwarp.control.runner import SUCCESS_TOLERANCE, ClosedLoop

    skin = Skin.sample(baxter, spacing=0.05, exclude_links=EXCLUDE)
    spec = make_task("push", baxter, region="left_wrist")
    result = ClosedLoop(spec, baxter, skin, "dls", 1, "cpu", max_steps=500).run(progress=False)
    world = result.worlds[0]
    assert world["finished"] and world["success"] and world["collision_free"], world
    assert world["object_final_error_mm"]["box"] < 1e3 * SUCCESS_TOLERANCE
    assert world["contact_error_max_mm"] is not None  # the wrist was pushing (scored MPs)
    moved = result.log["object_xy"][0, 0, 0, 1] - result.log["object_xy"][world["steps"] - 2, 0, 0, 1]
    assert moved > 0.1
