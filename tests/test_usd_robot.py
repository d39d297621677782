"""A robot from a physics USD stage (UsdPhysics rigid bodies and joints) loads through Newton's importer, which
needs newton-usd-schemas (a dependency), with the same kinematics as the same robot written as URDF; a file
that is not USD is a RobotError naming it."""

from __future__ import annotations

import numpy as np
import pytest

from mgwarp import Robot, RobotError
from mgwarp.kinematics import Kinematics

URDF = """<robot name="arm">
  <link name="base"><collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision></link>
  <link name="link"><collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision></link>
  <link name="tip"><collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="link"/><origin xyz="0 0 0.2"/>
    <axis xyz="0 1 0"/><limit lower="-1.5" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="link"/><child link="tip"/><origin xyz="0 0 0.2"/>
    <axis xyz="1 0 0"/><limit lower="-1.5" upper="1.5" effort="1" velocity="1"/></joint>
</robot>"""


def _usd_arm(path):
    """The URDF's arm as a physics USD stage: bodies at their q = 0 poses, joints anchored between them."""
    from pxr import Gf, Usd, UsdGeom, UsdPhysics

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.ArticulationRootAPI.Apply(UsdGeom.Xform.Define(stage, "/arm").GetPrim())
    for name, z in (("base", 0.0), ("link", 0.2), ("tip", 0.4)):
        body = UsdGeom.Xform.Define(stage, f"/arm/{name}")
        body.AddTranslateOp().Set(Gf.Vec3d(0, 0, z))
        UsdPhysics.RigidBodyAPI.Apply(body.GetPrim())
        UsdPhysics.MassAPI.Apply(body.GetPrim()).CreateMassAttr(1.0)
        cube = UsdGeom.Cube.Define(stage, f"/arm/{name}/box")
        cube.CreateSizeAttr(0.1)
        UsdPhysics.CollisionAPI.Apply(cube.GetPrim())
    UsdPhysics.FixedJoint.Define(stage, "/arm/root").CreateBody1Rel().SetTargets(["/arm/base"])
    for name, parent, child, axis in (("j1", "base", "link", "Y"), ("j2", "link", "tip", "X")):
        joint = UsdPhysics.RevoluteJoint.Define(stage, f"/arm/{name}")
        joint.CreateBody0Rel().SetTargets([f"/arm/{parent}"])
        joint.CreateBody1Rel().SetTargets([f"/arm/{child}"])
        joint.CreateAxisAttr(axis)
        joint.CreateLocalPos0Attr(Gf.Vec3f(0, 0, 0.2))
        joint.CreateLocalPos1Attr(Gf.Vec3f(0, 0, 0))
        joint.CreateLowerLimitAttr(-np.degrees(1.5))
        joint.CreateUpperLimitAttr(np.degrees(1.5))
    stage.GetRootLayer().Save()
    return path


def test_usd_robot_has_the_kinematics_of_the_same_urdf_robot(tmp_path):
    import newton_usd_schemas  # noqa: F401  (a dependency: a fresh install has it)

    (tmp_path / "arm.urdf").write_text(URDF)
    urdf = Robot.from_file(tmp_path / "arm.urdf")
    usd = Robot.from_file(_usd_arm(tmp_path / "arm.usda"))
    assert usd.joint_names == urdf.joint_names == ["j1", "j2"] and usd.link_names == urdf.link_names
    np.testing.assert_allclose(usd.joint_limits, urdf.joint_limits, atol=1e-5)
    q = urdf.sample_q(8, seed=4)
    np.testing.assert_allclose(Kinematics(usd).link_transforms(q), Kinematics(urdf).link_transforms(q), atol=1e-5)


def test_a_usd_file_that_is_not_usd(tmp_path):
    bad = tmp_path / "robot.usd"
    bad.write_text("not a USD stage")
    with pytest.raises(RobotError, match=r"robot\.usd: cannot load robot description \(not a USD stage that can be "):
        Robot.from_file(bad)


def _same_robot(loaded, robot, q, atol=1e-5):
    """Joint names and order, mimic rules, limits, link names and link FK of ``loaded`` equal ``robot``'s."""
    assert loaded.joint_names == robot.joint_names and loaded.link_names == robot.link_names
    assert loaded.mimic.keys() == robot.mimic.keys()
    for name, (leader, multiplier, offset) in robot.mimic.items():
        assert loaded.mimic[name][0] == leader
        np.testing.assert_allclose(loaded.mimic[name][1:], (multiplier, offset), atol=1e-6)
    np.testing.assert_allclose(loaded.joint_limits, robot.joint_limits, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(loaded.continuous, robot.continuous)
    np.testing.assert_allclose(Kinematics(loaded).link_transforms(q), Kinematics(robot).link_transforms(q), atol=atol)


def test_the_exported_robot_loads_back_as_the_same_robot(tmp_path, robot, skin):
    """`export robot` writes a physics USD: the shipped robot round-trips with its links, joints, limits, FK, masses
    and inertias, and the skin sampled on it is the same skin (same fingerprint, same MPs)."""
    from mgwarp import Skin
    from mgwarp.usd import export_robot

    q = robot.sample_q(16, seed=5)
    loaded = Robot.from_file(export_robot(robot, skin, tmp_path / "robot.usda", q=q[0]))  # posed anywhere
    _same_robot(loaded, robot, q)
    a, b = loaded.model(), robot.model()
    for name in ("body_mass", "body_com", "body_inertia"):
        np.testing.assert_allclose(getattr(a, name).numpy(), getattr(b, name).numpy(), atol=1e-6, err_msg=name)
    assert loaded.fingerprint() == robot.fingerprint()
    again = Skin.sample(loaded, spacing=skin.spacing, seed=skin.seed)
    assert again.point_difference(skin) is None and again.robot_fingerprint == skin.robot_fingerprint
    np.testing.assert_allclose(Kinematics(loaded, skin).points(q), Kinematics(robot, skin).points(q), atol=1e-5)


def test_the_exported_panda_round_trips_with_its_mimic_joint_and_meshes(tmp_path):
    """The Panda (STL collision meshes, a mimic finger, a -y finger axis written as +y in a turned frame)."""
    from mgwarp import Skin
    from mgwarp.usd import export_robot

    from .conftest import robot_data_file

    panda = Robot.from_file(robot_data_file("panda_description/urdf/panda.urdf"))
    skin = Skin.sample(panda, spacing=0.05)
    loaded = Robot.from_file(export_robot(panda, skin, tmp_path / "panda.usd"))
    q = panda.sample_q(16, seed=2)
    _same_robot(loaded, panda, q)
    assert loaded.mimic == {"panda_finger_joint2": ("panda_finger_joint1", 1.0, 0.0)}
    again = Skin.sample(loaded, spacing=skin.spacing, seed=skin.seed)  # the same MPs in the same order
    np.testing.assert_array_equal(again.link, skin.link)
    np.testing.assert_allclose(again.local_position, skin.local_position, atol=1e-6)
    np.testing.assert_allclose(Kinematics(loaded, again).points(q), Kinematics(panda, skin).points(q), atol=1e-5)


ODD = """<robot name="odd">
  <link name="base"><collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision></link>
  <link name="a"><collision><origin xyz="0 0 0.1"/><geometry><cylinder radius="0.03" length="0.2"/></geometry>
    </collision></link>
  <link name="b"><collision><geometry><sphere radius="0.04"/></geometry></collision></link>
  <link name="c"><collision><geometry><box size="0.05 0.02 0.08"/></geometry></collision></link>
  <link name="d"><collision><geometry><sphere radius="0.02"/></geometry></collision></link>
  <joint name="oblique" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0.1 0 0.2" rpy="0.3 -0.2 0.9"/><axis xyz="0.3 -0.5 0.8"/>
    <limit lower="-1.2" upper="0.7" effort="1" velocity="1"/></joint>
  <joint name="spin" type="continuous"><parent link="a"/><child link="b"/><origin xyz="0 0 0.2"/>
    <axis xyz="0 0 -1"/></joint>
  <joint name="slide" type="prismatic"><parent link="b"/><child link="c"/><origin xyz="0 0.05 0" rpy="0 1.0 0"/>
    <axis xyz="-1 0 0"/><limit lower="-0.04" upper="0.09" effort="1" velocity="1"/></joint>
  <joint name="follow" type="revolute"><parent link="c"/><child link="d"/><origin xyz="0 0 0.06"/>
    <axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/>
    <mimic joint="oblique" multiplier="-2" offset="0.25"/></joint>
</robot>"""


def test_joints_with_any_axis_continuous_prismatic_and_mimic_round_trip(tmp_path):
    """USD joints turn about X, Y or Z of their frames: an oblique or negative axis is written in turned joint
    frames, with the same motion; a continuous joint has no limits; a mimic keeps multiplier and offset."""
    from mgwarp import Skin
    from mgwarp.usd import export_robot

    (tmp_path / "odd.urdf").write_text(ODD)
    robot = Robot.from_file(tmp_path / "odd.urdf")
    assert robot.joint_names == ["oblique", "spin", "slide"] and robot.continuous.tolist() == [False, True, False]
    loaded = Robot.from_file(export_robot(robot, Skin.sample(robot, spacing=0.03), tmp_path / "odd.usda"))
    _same_robot(loaded, robot, robot.sample_q(32, seed=1))
    np.testing.assert_allclose(loaded.mimic["follow"][1:], (-2.0, 0.25), atol=1e-6)


def test_robot_info_reads_the_exported_stage(tmp_path, robot, skin, capsys):
    from mgwarp.cli import main

    out = tmp_path / "robot.usda"
    assert main(["export", "robot", "--out", str(out), "--spacing", "0.06"]) == 0
    capsys.readouterr()
    assert main(["robot", "info", str(out), "--spacing", "0.06"]) == 0
    text = capsys.readouterr().out
    assert "robot robot: 16 links, 14 DoF" in text and "left_elbow" in text and "MPs" in text
    assert main(["robot", "info", "--spacing", "0.06"]) == 0
    shipped = capsys.readouterr().out
    assert text.split("joints (q order)")[1] == shipped.split("joints (q order)")[1]  # same joints, limits, skin
