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
    pytest.importorskip("newton_usd_schemas")  # a dependency: a fresh install has it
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
