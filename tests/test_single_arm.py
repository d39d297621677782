"""A robot other than the shipped one through the tasks: the single-arm ``push`` task (one region pushes one box
on a table placed from the robot's start pose) closed-loop on the Panda, start poses by joint name, and the
joint-limit margins of narrow joints (a gripper finger's 4 cm)."""

from __future__ import annotations

import numpy as np
import pytest

from mgwarp import Robot, Skin
from mgwarp.control.tasks import PUSH_LENGTH, PUSH_TABLE_DROP, START_POSES, default_q0, make_task
from mgwarp.kinematics import Kinematics

from .conftest import robot_data_file


@pytest.fixture(scope="module")
def panda():
    return Robot.from_file(robot_data_file("panda_description/urdf/panda.urdf"))


def test_start_poses_by_joint_name(robot, panda):
    q = default_q0(panda)
    for name in ("panda_joint2", "panda_joint4", "panda_joint6", "panda_joint7"):
        assert q[panda.joint_names.index(name)] == pytest.approx(START_POSES[name])
    assert q[panda.joint_names.index("panda_joint1")] == 0.0  # not named: neutral
    shipped = default_q0(robot)  # the shipped robot's start pose is as it was
    assert shipped[robot.joint_names.index("left_elbow")] == pytest.approx(-0.9)
    assert np.count_nonzero(shipped) == 4


def test_push_task_is_placed_from_the_robot(panda, robot):
    spec = make_task("push", panda, region="panda_hand")
    hand = Kinematics(panda).frame(spec.q0, "panda_hand")[:3, 3]
    assert spec.scene["table_height"] == pytest.approx(hand[2] - PUSH_TABLE_DROP, abs=1e-6)
    (box,) = spec.objects
    (push,) = spec.stages[0]
    assert push.region == "panda_hand" and push.obj == "box"
    assert np.subtract(box.position, push.target) == pytest.approx((0.0, PUSH_LENGTH))
    config = spec.scene_config()
    lo = np.subtract(config.table_center, np.divide(config.table_size[:2], 2))
    hi = np.add(config.table_center, np.divide(config.table_size[:2], 2))
    for xy in (box.position, push.target):  # start and target lie on the table
        assert np.all(np.asarray(xy) > lo) and np.all(np.asarray(xy) < hi)
    assert make_task("push", robot).stages[0][0].region == "right_hand"  # the shipped robot's default
    with pytest.raises(ValueError, match=r"task 'push' on panda needs the pushing region .*links are: panda_link0"):
        make_task("push", panda)
    with pytest.raises(ValueError, match="region applies to task 'push'"):
        make_task("sequential", robot, region="left_hand")


def test_a_push_table_under_the_floor_is_refused(tmp_path):
    """A region that starts too low for the table (Baxter's gripper at its neutral pose: 0.2 m) is named."""
    (tmp_path / "low.urdf").write_text("""<robot name="low">
  <link name="base"><collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision></link>
  <link name="tip"><collision><geometry><box size="0.05 0.05 0.05"/></geometry></collision></link>
  <joint name="j" type="revolute"><parent link="base"/><child link="tip"/><origin xyz="0.3 0 0.15"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>""")
    low = Robot.from_file(tmp_path / "low.urdf")
    with pytest.raises(ValueError, match=r"task 'push' on low: its table would stand at z = -0\.070 m .*below tip"):
        make_task("push", low, region="tip")


def test_the_panda_pushes_the_box_closed_loop(panda):
    """dls through the same Scene / planner / runner as the paper's tasks: the hand's face pushes the box 12 cm
    to within the success tolerance, without collision."""
    from mgwarp.control.runner import SUCCESS_TOLERANCE, ClosedLoop

    skin = Skin.sample(panda, spacing=0.035)
    spec = make_task("push", panda, region="panda_hand")
    result = ClosedLoop(spec, panda, skin, "dls", 1, "cpu", max_steps=600).run(progress=False)
    world = result.worlds[0]
    assert world["finished"] and world["success"], world
    assert world["object_final_error_mm"]["box"] < 1e3 * SUCCESS_TOLERANCE
    assert world["contact_error_max_mm"] is not None  # the hand was pushing (scored MPs)
    assert result.log["object_xy"][0, 0, 0, 1] - result.log["object_xy"][world["steps"] - 2, 0, 0, 1] > 0.1


def test_margins_of_narrow_joints(panda):
    """Start states keep ``margin`` from the limits, at most a quarter of a joint's range: the Panda's finger
    (0-0.04 m) gets 1 cm, the arm joints the full 0.15 rad."""
    from mgwarp.data.local import LocalPairs

    q = panda.sample_q(2000, seed=3, margin=0.15)
    lo, hi = panda.joint_limits.T
    m = np.minimum(0.15, (hi - lo) / 4)
    assert np.all(q >= lo + m - 1e-6) and np.all(q <= hi - m + 1e-6)
    finger = panda.joint_names.index("panda_finger_joint1")
    assert q[:, finger].min() < 0.011 and q[:, finger].max() > 0.029
    skin = Skin.sample(panda, spacing=0.06)
    batch = next(iter(LocalPairs(panda, skin, 64, seed=1, margin=0.05, batches=1)))
    q0 = batch.q0.numpy()
    assert np.all(q0 >= lo + np.minimum(0.05, (hi - lo) / 4) - 1e-6)
