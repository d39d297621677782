"""Bad input a user may bring, each refused with a message naming the problem (the README's troubleshooting table):
robot files that are not robots, a robot with nothing to move, non-finite controller input, a model file away
from its run folder given a skin with the same MPs in another order."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from mgwarp import Robot, RobotError, Skin
from mgwarp.kinematics import Kinematics
from mgwarp.skin import SkinError

BOX = '<collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision>'


@pytest.mark.parametrize(
    "text, message",
    [
        ("<html/>", r"not a URDF: the root element is <html>, expected <robot>"),
        ("<robot name='x'><link name='a'>", r"not a URDF: the file is not well-formed XML"),
        ("robot", r"not a URDF: the file is not well-formed XML"),
        ("<robot name='x'/>", r"the URDF robot has no <link>"),
        (
            f"<robot name='x'><link name='a'>{BOX}</link><joint name='j' type='fixed'><parent link='a'/>"
            "<child link='hand'/></joint></robot>",
            r"joint 'j' names child link 'hand', which the URDF does not define",
        ),
    ],
)
def test_files_that_are_not_urdf_robots(tmp_path, text, message):
    path = tmp_path / "robot.urdf"
    path.write_text(text)
    with pytest.raises(RobotError, match=message):
        Robot.from_file(path)
    with pytest.raises(RobotError, match=message):
        Robot.from_file(path, fuse_capsules=False)


def test_robot_without_movable_joints_in_kinematics(tmp_path):
    path = tmp_path / "fixed.urdf"
    path.write_text(
        f"<robot name='f'><link name='base'>{BOX}</link><link name='arm'>{BOX}</link>"
        "<joint name='j0' type='fixed'><parent link='base'/><child link='arm'/></joint></robot>"
    )
    robot = Robot.from_file(path)
    with pytest.raises(RobotError, match=r"fixed\.urdf: robot has no movable joints; Kinematics .* needs at least one"):
        Kinematics(robot)


@pytest.fixture(scope="module")
def small_skin(robot):
    return Skin.sample(robot, spacing=0.08)


@pytest.mark.parametrize("name", ["dls", "hybrid", "learned"])
def test_every_controller_refuses_non_finite_input(robot, small_skin, name, tmp_path):
    """NaN in q or in the goal morphology: an error naming the world and joint (or MP), never a NaN command."""
    from mgwarp.control.controllers import make_controller

    checkpoint = None if name == "dls" else _model_file(robot, small_skin, tmp_path)
    controller = make_controller(name, robot, small_skin, checkpoint=checkpoint)
    q = robot.neutral_q()
    m = Kinematics(robot, small_skin).points(q)
    assert np.isfinite(controller.command_numpy(q, m, m)).all()
    bad = np.stack([q, q])
    bad[1, robot.joint_names.index("left_elbow")] = np.nan
    with pytest.raises(ValueError, match=rf"q contains NaN or inf \(first at world 1, joint left_elbow.*{name}"):
        controller.command_numpy(bad, np.stack([m, m]), np.stack([m, m]))
    goal = m.copy()
    goal[5, 2] = np.inf
    with pytest.raises(ValueError, match=r"mg contains NaN or inf \(first at world 0, MP 5"):
        controller.command_numpy(q, m, goal)
    with pytest.raises(ValueError, match=r"m0 must be \(1, \d+, 3\)"):
        controller.checked_command(torch.as_tensor(q)[None], torch.as_tensor(m[:3])[None], torch.as_tensor(m)[None])


def _model_file(robot, skin, folder, name="model.safetensors"):
    from mgwarp.model import build_model, save_model
    from mgwarp.model.config import ModelConfig

    config = ModelConfig(n_points=skin.n_points, n_dof=robot.dof_count, width=32, depth=1, encoder_hidden=0)
    path = folder / name
    save_model(build_model(config), path, skin)
    return path


def test_model_file_alone_refuses_a_skin_with_its_mps_in_another_order(robot, small_skin, tmp_path):
    """A model file copied out of its run folder (no skin.npz near it) still knows its skin: the same MPs in
    another order (a dataset sampled or saved differently) is refused, by the controllers and by check_run_skin."""
    from mgwarp.control.controllers import make_controller
    from mgwarp.model.checkpoint import check_run_skin

    (tmp_path / "run").mkdir()
    alone = tmp_path / "copied.safetensors"
    shutil.copy(_model_file(robot, small_skin, tmp_path / "run"), alone)
    check_run_skin(alone, small_skin)  # its own skin passes
    make_controller("learned", robot, small_skin, checkpoint=alone)
    order = np.random.default_rng(0).permutation(small_skin.n_points)
    shuffled = small_skin.subset(order)
    assert (
        sorted(shuffled.ids) == sorted(small_skin.ids)
        and shuffled.points_fingerprint() != small_skin.points_fingerprint()
    )
    message = r"is not the skin .*copied\.safetensors was trained for .* other MPs or the same MPs in another order"
    with pytest.raises(SkinError, match=message):
        check_run_skin(alone, shuffled)
    with pytest.raises(SkinError, match=message):
        make_controller("learned", robot, shuffled, checkpoint=alone)
