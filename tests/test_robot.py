"""Robot loading through Newton's importers, description, errors, packaging."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import newton
import numpy as np
import pytest

import mgwarp
from mgwarp import Robot, RobotError

from .conftest import robot_data_file
from .reference import assert_links_match_pinocchio


def test_shipped_dual_arm_robot(robot):
    assert robot.dof_count == 14
    assert robot.joint_names[:4] == ["left_shoulder_pitch", "left_shoulder_roll", "left_shoulder_yaw", "left_elbow"]
    assert all(name.startswith(("left_", "right_")) for name in robot.joint_names)
    lo, hi = robot.joint_limits.T
    assert np.all(lo < hi)
    q = robot.sample_q(100, seed=0)
    assert np.all((q >= lo) & (q <= hi))
    assert "left_forearm" in robot.link_names and "torso" in robot.link_names
    text = robot.summary()
    assert "14 DoF" in text and "left_elbow" in text


def test_human_like_link_lengths(robot):
    from mgwarp.kinematics import Kinematics

    X = Kinematics(robot).body_transforms(robot.neutral_q())
    shoulder = X[robot.link_index("left_shoulder"), :3]
    elbow = X[robot.link_index("left_forearm"), :3]
    wrist = X[robot.link_index("left_hand"), :3]
    assert np.linalg.norm(elbow - shoulder) == pytest.approx(0.30, abs=1e-6)
    assert np.linalg.norm(wrist - elbow) == pytest.approx(0.28, abs=1e-6)


def test_other_formats_load():
    panda = Robot.from_file(robot_data_file("panda_description/urdf/panda_collision.urdf"))
    assert panda.dof_count == 8 and "panda_link7" in panda.link_names  # 7 arm joints + finger 1 (finger 2 mimics it)
    assert panda.fingerprint() != Robot.default().fingerprint()


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        Robot.from_file(tmp_path / "nope.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'>")
    with pytest.raises(RobotError, match="bad.urdf"):
        Robot.from_file(bad)
    odd = tmp_path / "robot.obj"
    odd.write_text("v 0 0 0")
    with pytest.raises(RobotError, match="unknown robot file type"):
        Robot.from_file(odd)
    with pytest.raises(KeyError, match="unknown link"):
        Robot.default().link_index("tail")


def test_floating_base_is_refused_clearly():
    with pytest.raises(RobotError, match="FREE"):
        Robot.from_file(mgwarp.default_robot_path(), floating=True)


def test_kernels_live_inside_the_package(tmp_path):
    """``kernels/`` installs as ``mgwarp.kernels``; no top-level ``kernels`` module is importable."""
    code = "import importlib.util, mgwarp.kernels.fk as f; print(importlib.util.find_spec('kernels'), f.__name__)"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["None", "mgwarp.kernels.fk"]


def test_wheel_holds_every_subpackage_and_no_top_level_kernels(tmp_path):
    """A non-editable install gets every ``mgwarp`` subpackage (``kernels/`` as ``mgwarp.kernels``) and nothing else."""
    root = Path(__file__).resolve().parents[1]
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), root],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("mgwarp-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"mgwarp"}
    packages = {str(p.parent.relative_to(root)).replace("/", ".") for p in (root / "mgwarp").rglob("__init__.py")}
    packages.add("mgwarp.kernels")
    for package in packages:
        assert f"{package.replace('.', '/')}/__init__.py" in names, package
    assert "mgwarp/assets/dual_arm.urdf" in names


BOX = '<collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision>'


def _write_urdf(path: Path, joints: str, links: str = "") -> Path:
    path.write_text(
        f'<robot name="{path.stem}"><link name="base">{BOX}</link>'
        f'<link name="arm"><collision><origin xyz="0 0 0.1"/><geometry><box size="0.04 0.04 0.2"/></geometry>'
        f"</collision></link>{links}{joints}</robot>"
    )
    return path


CONTINUOUS = (
    '<joint name="spin" type="continuous"><parent link="base"/><child link="arm"/><origin xyz="0 0 0.05"/>'
    '<axis xyz="0 0 1"/></joint>'
    '<link name="hand"><collision><origin xyz="0 0 0.05"/><geometry><box size="0.04 0.04 0.1"/></geometry>'
    "</collision></link>"
    '<joint name="bend" type="revolute"><parent link="arm"/><child link="hand"/><origin xyz="0 0 0.2"/>'
    '<axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>'
)


def test_continuous_joints_are_sampled_within_one_turn(tmp_path, capsys):
    from mgwarp import Skin
    from mgwarp.cli import main
    from mgwarp.data.traversal import TraversalConfig, run_traversals
    from mgwarp.ik import IKSolver

    path = _write_urdf(tmp_path / "spinner.urdf", CONTINUOUS)
    robot = Robot.from_file(path)
    assert robot.continuous.tolist() == [True, False]
    assert np.all(np.abs(robot.joint_limits[0]) >= 1e6)  # kept as loaded: clamping to them is harmless
    np.testing.assert_array_equal(robot.sampling_limits, [[-np.pi, np.pi], [-1.0, 1.0]])
    q = robot.sample_q(500, seed=0)
    assert np.all(np.abs(q[:, 0]) <= np.pi) and np.ptp(q[:, 0]) > 5.0
    assert "continuous" in robot.summary()
    assert main(["robot", "info", str(path), "--spacing", "0.03"]) == 0
    assert "spin" in (out := capsys.readouterr().out) and "continuous" in out and "1e+10" not in out
    skin = Skin.sample(robot, spacing=0.03)
    batch = run_traversals(robot, skin, np.arange(3), TraversalConfig(steps=20, margin=0.0), seed=0)
    assert np.all(np.abs(batch.q.numpy()[:, :, 0]) < 2 * np.pi)  # not ~1e9 rad
    ik = IKSolver(robot, skin, [0], batch=2)
    ik.reset(np.array([[3.0, 0.5], [-3.0, 5.0]], dtype=np.float32))  # clipped to the limits: 5 -> 1, 3 kept
    np.testing.assert_allclose(ik.q.numpy(), [[3.0, 0.5], [-3.0, 1.0]])


def test_missing_mesh_file_is_an_error_naming_file_and_link(tmp_path):
    mesh = '<link name="gripper"><collision><geometry><mesh filename="missing.stl"/></geometry></collision></link>'
    joint = (
        '<joint name="j" type="revolute"><parent link="arm"/><child link="gripper"/><axis xyz="0 0 1"/>'
        '<limit lower="-1" upper="1" effort="1" velocity="1"/></joint>'
    )
    base = '<joint name="j0" type="fixed"><parent link="base"/><child link="arm"/></joint>'
    path = _write_urdf(tmp_path / "meshy.urdf", base + joint, links=mesh)
    with pytest.raises(RobotError, match=r"mesh file not found: .*missing\.stl \(link gripper\)"):
        Robot.from_file(path)


def test_robot_without_movable_joints_is_refused_clearly(tmp_path, capsys):
    from mgwarp import Skin
    from mgwarp.cli import main
    from mgwarp.data.store import generate_dataset
    from mgwarp.ik import IKSolver

    path = _write_urdf(
        tmp_path / "onelink.urdf", '<joint name="j0" type="fixed"><parent link="base"/><child link="arm"/></joint>'
    )
    robot = Robot.from_file(path)
    assert robot.dof_count == 0
    skin = Skin.sample(robot, spacing=0.03)
    with pytest.raises(RobotError, match="no movable joints"):
        IKSolver(robot, skin, [0], batch=1)
    with pytest.raises(RobotError, match="no movable joints"):
        generate_dataset(tmp_path / "d", 100, robot, skin, progress=False)
    assert main(["data", "generate", "--robot", str(path), "--out", str(tmp_path / "d0"), "--pairs", "1000"]) == 2
    assert "robot has no movable joints" in capsys.readouterr().err
    assert not (tmp_path / "d").exists() and not (tmp_path / "d0").exists()


def test_unresolved_package_meshes_are_an_error_naming_them(tmp_path):
    """A URDF copied out of its package tree: its ``package://`` meshes cannot be resolved. That is an error naming
    the URIs and their links (it used to load with the meshes dropped and almost no skin); ``package_dirs`` finds
    them; ``allow_missing_meshes`` loads it with a warning."""
    import shutil

    source = robot_data_file("panda_description/urdf/panda.urdf")
    copy = tmp_path / "panda.urdf"
    shutil.copy(source, copy)
    with pytest.raises(RobotError, match=r"mesh URI not resolved: package://.*\(link panda_link\d"):
        Robot.from_file(copy)
    with pytest.warns(UserWarning, match="allow_missing_meshes"):
        Robot.from_file(copy, allow_missing_meshes=True)
    found = Robot.from_file(copy, package_dirs=[str(source.parents[4])])  # the folder holding the package
    assert found.dof_count == Robot.from_file(source).dof_count


def test_shipped_robot_is_valid_urdf_for_urdfdom(robot, capfd):
    """urdfdom (ROS's and Pinocchio's parser) reads every link, joint and collision of ``dual_arm.urdf`` without an
    error (a ``<capsule>`` used to make it drop six collisions), and Pinocchio's FK of it equals ours."""
    from xml.etree import ElementTree

    import pinocchio as pin  # dev dependency ("pin")

    from mgwarp.kinematics import Kinematics

    path = str(mgwarp.default_robot_path())
    capfd.readouterr()
    model = pin.buildModelFromUrdf(path)
    geoms = pin.buildGeomFromUrdf(model, path, pin.GeometryType.COLLISION)
    err = capfd.readouterr().err
    assert "rror" not in err, err
    assert geoms.ngeoms == len(ElementTree.parse(path).getroot().findall("link/collision")) == 28
    assert model.nq == robot.dof_count
    q = robot.sample_q(4, seed=3)
    assert_links_match_pinocchio(model, robot, q, Kinematics(robot).link_transforms(q))


def _capsule_urdf(path: Path, collisions: str) -> Path:
    path.write_text(
        f'<robot name="c"><link name="base">{BOX}</link><link name="arm">{collisions}</link>'
        '<joint name="j" type="revolute"><parent link="base"/><child link="arm"/><axis xyz="0 0 1"/>'
        '<limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>'
    )
    return path


def test_capsule_written_as_cylinder_and_spheres_loads_as_one_capsule(robot, tmp_path):
    """A cylinder with a sphere of its radius on each end cap becomes one capsule shape, the same as Newton builds
    from a ``<capsule>`` element (the shipped robot: six of them); any other cylinder and spheres stay as they are."""
    gt = newton.GeoType
    types = robot.model("cpu").shape_type.numpy()
    assert (types == gt.CAPSULE).sum() == 6 and (types == gt.SPHERE).sum() == 5  # head, shoulders, wrist pitch

    rpy, centre = (0.3, -0.7, 1.1), np.array([0.02, -0.05, 0.3])
    axis = _rotation(rpy)[:, 2]
    ends = [centre + axis * s * 0.08 for s in (1, -1)]

    def origin(xyz, with_rpy=True):
        return f'<origin xyz="{" ".join(f"{v:.9f}" for v in xyz)}"' + (
            f' rpy="{" ".join(map(str, rpy))}"/>' if with_rpy else "/>"
        )

    cyl = f'<collision>{origin(centre)}<geometry><cylinder radius="0.03" length="0.16"/></geometry></collision>'

    def sphere(p, r="0.03"):
        return f'<collision>{origin(p, False)}<geometry><sphere radius="{r}"/></geometry></collision>'

    direct = f'<collision>{origin(centre)}<geometry><capsule radius="0.03" height="0.16"/></geometry></collision>'
    fused = Robot.from_file(_capsule_urdf(tmp_path / "fused.urdf", sphere(ends[0]) + cyl + sphere(ends[1])))
    want = Robot.from_file(_capsule_urdf(tmp_path / "direct.urdf", direct), fuse_capsules=False)
    a, b = fused.model("cpu"), want.model("cpu")
    assert a.shape_type.numpy().tolist() == b.shape_type.numpy().tolist() == [gt.BOX, gt.CAPSULE]
    np.testing.assert_array_equal(a.shape_scale.numpy(), b.shape_scale.numpy())
    np.testing.assert_allclose(a.shape_transform.numpy(), b.shape_transform.numpy(), atol=1e-6)

    for label, collisions in {
        "radius differs": sphere(ends[0], "0.031") + cyl + sphere(ends[1]),
        "off the end cap": sphere(ends[0] + 0.01) + cyl + sphere(ends[1]),
        "one sphere": cyl + sphere(ends[1]),
    }.items():
        kept = Robot.from_file(_capsule_urdf(tmp_path / "kept.urdf", collisions)).model("cpu").shape_type.numpy()
        assert gt.CAPSULE not in kept and (kept == gt.CYLINDER).sum() == 1, label
    plain = Robot.from_file(
        _capsule_urdf(tmp_path / "p.urdf", sphere(ends[0]) + cyl + sphere(ends[1])), fuse_capsules=False
    )
    assert plain.model("cpu").shape_type.numpy().tolist() == [gt.BOX, gt.SPHERE, gt.CYLINDER, gt.SPHERE]


def _rotation(rpy) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw as a matrix (Rz @ Ry @ Rx), independent of mgwarp.robot's helper."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", rpy).as_matrix()
