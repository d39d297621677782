"""Bad input a user may bring, each refused with a message naming the problem (the README's troubleshooting table):
robot files that are not robots, a robot with nothing to move, non-finite controller input, a model file away
from its run folder given a skin with the same MPs in another order."""

from __future__ import annotations

import re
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


def test_data_generate_resume_of_a_folder_without_a_dataset(tmp_path, capsys):
    """A kill before the first shard leaves nothing: --resume then says so (it used to start a fresh dataset on
    the default settings, not the killed run's)."""
    from mgwarp.cli import main

    missing = tmp_path / "never"
    assert main(["data", "generate", "--resume", "--out", str(missing), "--pairs", "100"]) == 2
    err = capsys.readouterr().err
    assert f"--resume: {missing} holds no dataset to resume (the folder does not exist" in err
    assert len(err.strip().splitlines()) == 1 and not missing.exists()
    (tmp_path / "empty").mkdir()
    assert main(["data", "generate", "--resume", "--out", str(tmp_path / "empty")]) == 2
    assert "holds no dataset to resume (it has no manifest.json" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_panda_outside_its_package_tree(tmp_path, capsys):
    """The Panda URDF copied out of its package tree: every verb that takes a robot file exits non-zero with one
    error line naming the first unresolved URI; with --package-dir the robot is the original one (the same
    skin of hundreds of MPs, the same FK); --allow-missing-meshes loads it with a warning."""
    from mgwarp.cli import main

    from .conftest import robot_data_file

    source = robot_data_file("panda_description/urdf/panda.urdf")
    copy = tmp_path / "panda.urdf"
    shutil.copy(source, copy)
    share = str(source.parents[4])  # the folder holding the package example-robot-data
    first = "package://example-robot-data/robots/panda_description/meshes/visual/link0.dae (link panda_link0)"
    for argv in (
        ["robot", "info", str(copy)],
        ["skin", "build", str(copy), "--out", str(tmp_path / "s.npz")],
        ["data", "generate", "--robot", str(copy), "--out", str(tmp_path / "d"), "--pairs", "10"],
        ["export", "robot", str(copy), "--out", str(tmp_path / "r.usda")],
    ):
        assert main(argv) == 2, argv
        err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("mgwarp")]
        assert len(err) == 1 and err[0].startswith(f"mgwarp: error: {copy}: mesh URI not resolved: {first}"), err
    assert not (tmp_path / "d").exists() and not (tmp_path / "s.npz").exists()

    assert main(["robot", "info", str(source)]) == 0
    reference = capsys.readouterr().out.split("skin:")[1]
    assert main(["robot", "info", str(copy), "--package-dir", share]) == 0
    assert capsys.readouterr().out.split("skin:")[1] == reference  # the same MPs per link
    assert int(reference.split()[0]) > 600
    found, original = Robot.from_file(copy, package_dirs=[share]), Robot.from_file(source)
    q = original.sample_q(4, seed=1)
    np.testing.assert_array_equal(Kinematics(found).link_transforms(q), Kinematics(original).link_transforms(q))
    from mgwarp.data.store import Dataset, generate_dataset
    from mgwarp.data.traversal import TraversalConfig

    data = tmp_path / "panda_data"  # the dataset records how its robot loads, and loads it again so
    skin = Skin.sample(found, spacing=0.05)
    generate_dataset(
        data, 100, found, skin, traversal=TraversalConfig(steps=60), traversals_per_shard=8, progress=False
    )
    assert Dataset(data).robot.fingerprint() == found.fingerprint() == original.fingerprint()
    with pytest.warns(UserWarning, match=rf"mesh URI not resolved: {re.escape(first)}.*loaded without them"):
        assert main(["robot", "info", str(copy), "--allow-missing-meshes"]) == 0
    out, err = capsys.readouterr()
    assert "skin:" in out
    # the MPs lost per link: every link whose collision mesh is missing is named with the MPs it carries now (0:
    # no collision geometry left); exactly the links that carry MPs in the full skin and none here
    full = dict(line.split() for line in reference.strip().splitlines()[1:])
    degraded = dict(line.split() for line in out.split("skin:")[1].strip().splitlines()[1:])
    lost = {name for name in full if int(full[name]) > 0 and int(degraded[name]) == 0}
    assert len(lost) == 9 and sum(int(full[n]) - int(degraded[n]) for n in full) > 600
    warned = [line for line in err.splitlines() if line.startswith("  panda_")]
    assert {line.split(":")[0].strip() for line in warned} == lost, err
    assert all(
        "0 MPs (1 collision mesh missing; no collision geometry left: all its skin is lost)" in line for line in warned
    )
    assert (
        f"{len(lost)} links lost collision meshes" in err
        and f"the skin has {int(out.split('skin:')[1].split()[0])} MPs" in err
    )
    assert (
        "visual meshes only, no MPs lost (skin lies on collision geometry): panda_leftfinger, panda_rightfinger" in err
    )


def test_missing_mesh_losses_per_link(tmp_path):
    """allow_missing_meshes: each link that lost a mesh is listed with the kind of mesh, the collision shapes it
    keeps and its MPs (a link without collision geometry has none; missing visual meshes cost none)."""
    from mgwarp.skin import missing_mesh_losses

    (tmp_path / "arm.urdf").write_text("""<robot name="arm">
  <link name="base"><collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision></link>
  <link name="both"><collision><geometry><mesh filename="meshes/gone.stl"/></geometry></collision>
    <collision><origin xyz="0 0 0.1"/><geometry><sphere radius="0.04"/></geometry></collision></link>
  <link name="bare"><collision><geometry><mesh filename="meshes/also_gone.stl"/></geometry></collision></link>
  <link name="looks"><visual><geometry><mesh filename="meshes/paint.stl"/></geometry></visual>
    <collision><geometry><box size="0.05 0.05 0.05"/></geometry></collision></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="both"/><origin xyz="0 0 0.2"/>
    <axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="both"/><child link="bare"/><origin xyz="0 0 0.3"/>
    <axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="j3" type="revolute"><parent link="bare"/><child link="looks"/><origin xyz="0 0 0.3"/>
    <axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>""")
    with pytest.raises(RobotError, match=r"mesh file not found: .*gone\.stl \(link both\)"):
        Robot.from_file(tmp_path / "arm.urdf")
    with pytest.warns(UserWarning, match="loaded without them"):
        robot = Robot.from_file(tmp_path / "arm.urdf", allow_missing_meshes=True)
    skin = Skin.sample(robot, spacing=0.02)
    rows = {r["link"]: r for r in missing_mesh_losses(robot, skin)}
    assert list(rows) == ["both", "bare", "looks"]
    counts = np.bincount(skin.link, minlength=robot.body_count)
    assert rows["both"] == {
        "link": "both",
        "collision_missing": 1,
        "visual_missing": 0,
        "collision_left": 1,
        "mps": int(counts[robot.link_index("both")]),
    }
    assert rows["both"]["mps"] > 0 and rows["bare"]["mps"] == 0 and rows["bare"]["collision_left"] == 0
    assert rows["looks"]["visual_missing"] == 1 and rows["looks"]["collision_missing"] == 0 and rows["looks"]["mps"] > 0
    assert missing_mesh_losses(Robot.default(), Skin.sample(Robot.default(), spacing=0.06)) == []
