"""Mimic joints (URDF ``<mimic>``): q holds the independent joints; a mimic joint follows
``multiplier * q[leader] + offset`` in FK (Warp and torch), Jacobians (chain rule into the leader's column) and IK.

References: Pinocchio's own mimic model (``buildModelFromUrdf(..., mimic=True)``, urdfdom's parser) and the float64
URDF chain of ``tests/reference.py`` with the ``<mimic>`` rule read from the XML.
"""

from __future__ import annotations

import numpy as np
import pytest

from mgwarp import Robot, Skin
from mgwarp.ik import IKSolver
from mgwarp.kinematics import Kinematics

from .conftest import robot_data_file
from .reference import UrdfChain, assert_links_match_pinocchio

PANDA = "panda_description/urdf/panda_collision.urdf"
BAXTER = "baxter_description/urdf/baxter.urdf"


@pytest.fixture(scope="module")
def panda():
    return Robot.from_file(robot_data_file(PANDA))


def test_mimic_joints_are_not_in_q(panda):
    assert panda.dof_count == 8 and panda.motion_count == 9
    assert "panda_finger_joint1" in panda.joint_names and "panda_finger_joint2" not in panda.joint_names
    assert panda.mimic == {"panda_finger_joint2": ("panda_finger_joint1", 1.0, 0.0)}
    assert "panda_finger_joint2        mimic: 1 * panda_finger_joint1 + 0" in panda.summary()
    finger = panda.joint_names.index("panda_finger_joint1")
    assert panda.body_dof_mask[panda.link_index("panda_rightfinger"), finger]  # moved by its leader's dof
    q = np.zeros((2, 8), np.float32)
    q[:, finger] = [0.01, 0.03]
    np.testing.assert_array_equal(panda.coordinates(q)[:, -2:], np.float32([[0.01, 0.01], [0.03, 0.03]]))


@pytest.mark.parametrize("relative", [PANDA, BAXTER])
def test_one_joint_in_q_moves_both_fingers_as_pinocchio(relative, device):
    """Opening the leader finger alone moves both fingers by the mimic rule (Baxter: multiplier -1): link frames
    equal Pinocchio's mimic model (its q holds the independent joints too), for random configurations."""
    import pinocchio as pin  # dev dependency ("pin")

    path = robot_data_file(relative)
    robot = Robot.from_file(path)
    model = pin.buildModelFromUrdf(str(path), mimic=True)
    assert model.nq == robot.dof_count
    kin = Kinematics(robot, device=device)
    q = robot.sample_q(3, seed=2)
    X = kin.link_transforms(q)
    assert_links_match_pinocchio(model, robot, q, X)
    for follower, (leader, multiplier, _) in robot.mimic.items():  # the leader's joint alone moves both fingers
        d = robot.joint_names.index(leader)
        q0 = robot.neutral_q()
        q1 = q0.copy()
        q1[d] += 0.01 if robot.sampling_limits[d, 1] - q0[d] > 0.01 else -0.01
        moved = np.linalg.norm(kin.body_transforms(q1)[:, :3] - kin.body_transforms(q0)[:, :3], axis=1)
        lead_child = _child_link(path, leader)
        follow_child = _child_link(path, follower)
        assert moved[robot.link_index(lead_child)] == pytest.approx(0.01, abs=1e-6)
        assert moved[robot.link_index(follow_child)] == pytest.approx(0.01 * abs(multiplier), abs=1e-6)


def _child_link(path, joint: str) -> str:
    from xml.etree import ElementTree

    (el,) = [j for j in ElementTree.parse(path).getroot().findall("joint") if j.get("name") == joint]
    return el.find("child").get("link")


@pytest.fixture(scope="module")
def finger_skin(panda):
    skin = Skin.sample(panda, spacing=0.02)
    points = np.concatenate(
        [skin.region_indices(n)[:4] for n in ("panda_leftfinger", "panda_rightfinger", "panda_hand")]
    )
    return skin, points


def test_jacobian_column_of_the_leader_carries_its_mimic_joints(panda, finger_skin, device):
    """Jacobians of MPs on both fingers and the hand vs float64 central differences of the URDF chain with the
    mimic rule: the leader finger's column holds both fingers' motion (the chain rule); the torch FK agrees."""
    import torch

    skin, points = finger_skin
    chain = UrdfChain(robot_data_file(PANDA))
    q = panda.sample_q(2, seed=8, margin=0.005)
    _, J = Kinematics(panda, skin, device=device).jacobians(q, points=points)

    def fk(qb):
        return chain.points(
            dict(zip(panda.joint_names, qb, strict=True)),
            panda.link_names,
            skin.link[points],
            skin.local_position[points],
        )

    for b in range(len(q)):
        qb = q[b].astype(np.float64)
        ref = np.stack([(fk(qb + e) - fk(qb - e)) / 2e-6 for e in np.eye(len(qb)) * 1e-6], axis=-1)
        np.testing.assert_allclose(J[b], ref, atol=2e-5)
    finger = panda.joint_names.index("panda_finger_joint1")
    right = np.isin(points, skin.region_indices("panda_rightfinger"))
    assert np.abs(J[:, right, :, finger]).max() > 0.5  # prismatic: |dp/dq| = 1 for the follower's MPs too
    torch_points = Kinematics(panda, skin).torch_fk(dtype=torch.float64)(torch.from_numpy(q).double())
    np.testing.assert_allclose(torch_points.numpy(), Kinematics(panda, skin).points(q), atol=1e-5)


def test_ik_normal_equations_with_a_mimic_joint(panda, finger_skin, device):
    """JᵀWJ and JᵀWr of the IK kernels (motions summed per dof) equal float64 central differences of the chain."""
    skin, points = finger_skin
    chain = UrdfChain(robot_data_file(PANDA))
    batch, k = 2, len(points)
    rng = np.random.default_rng(1)
    q = panda.sample_q(batch, seed=9, margin=0.005)
    targets = (Kinematics(panda, skin).points(q)[:, points] + rng.normal(0, 0.01, (batch, k, 3))).astype(np.float32)
    weights = rng.uniform(0.5, 2.0, (batch, k)).astype(np.float32)
    solver = IKSolver(panda, skin, points, batch, device=device)
    solver.set_targets(targets, weights)
    solver.reset(q)
    solver._accumulate()  # FK at q, then the normal equations (no clearance terms)

    def fk(qb):
        d = dict(zip(panda.joint_names, qb, strict=True))
        return chain.points(d, panda.link_names, skin.link[points], skin.local_position[points]).reshape(-1)

    for b in range(batch):
        qb = q[b].astype(np.float64)
        J = np.stack([(fk(qb + e) - fk(qb - e)) / 2e-6 for e in np.eye(len(qb)) * 1e-6], axis=1)
        r = targets[b].reshape(-1).astype(np.float64) - fk(qb)
        w = np.repeat(weights[b].astype(np.float64), 3)
        np.testing.assert_allclose(solver.jtj.numpy()[b], J.T @ (w[:, None] * J), rtol=1e-4, atol=2e-5)
        np.testing.assert_allclose(solver.jtr.numpy()[b], J.T @ (w * r), rtol=1e-4, atol=2e-6)
    result = IKSolver(panda, skin, points, batch, device=device).solve(
        q + 0.02, Kinematics(panda, skin).points(q)[:, points]
    )
    assert np.all(np.asarray(result.error) < 1e-3)


GRIPPER = """<robot name="gripper">
  <link name="palm"><collision><geometry><box size="0.1 0.1 0.02"/></geometry></collision></link>
  <link name="left"><collision><origin xyz="0 0 0.03"/><geometry><box size="0.01 0.02 0.06"/></geometry>
    </collision></link>
  <link name="right"><collision><origin xyz="0 0 0.03"/><geometry><box size="0.01 0.02 0.06"/></geometry>
    </collision></link>
  <link name="tip"><collision><geometry><sphere radius="0.01"/></geometry></collision></link>
  <joint name="open" type="prismatic"><parent link="palm"/><child link="left"/><origin xyz="0.02 0 0.01"/>
    <axis xyz="1 0 0"/><limit lower="0.01" upper="0.05" effort="1" velocity="1"/></joint>
  <joint name="mirror" type="prismatic"><parent link="palm"/><child link="right"/><origin xyz="-0.02 0 0.01"/>
    <axis xyz="1 0 0"/><limit lower="-0.2" upper="0.2" effort="1" velocity="1"/>
    <mimic joint="open" multiplier="-2" offset="0.03"/></joint>
  <joint name="bend" type="revolute"><parent link="right"/><child link="tip"/><origin xyz="0 0 0.06"/>
    <axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/>
    <mimic joint="open" multiplier="10" offset="-0.2"/></joint>
</robot>"""


def test_multiplier_and_offset_of_a_synthetic_gripper(tmp_path, device):
    """Two mimic joints of one leader with multipliers -2 and 10 and non-zero offsets (a prismatic and a revolute
    follower): FK equals the float64 URDF chain and the Jacobian its central differences; the skin sampler's
    neutral frames (Newton's eval_fk of ``Robot.coordinates``) equal our FK's (a q without the mimic coordinates
    would leave Newton reading past the array)."""
    from mgwarp.skin import _neutral_body_frames

    path = tmp_path / "gripper.urdf"
    path.write_text(GRIPPER)
    robot = Robot.from_file(path)
    assert robot.joint_names == ["open"] and set(robot.mimic) == {"mirror", "bend"}
    assert robot.mimic["mirror"] == ("open", -2.0, pytest.approx(0.03))
    assert robot.mimic["bend"] == ("open", 10.0, pytest.approx(-0.2))
    chain = UrdfChain(path)
    kin = Kinematics(robot, device=device)
    q = np.array([[0.01], [0.027], [0.05]], np.float32)
    X = kin.link_transforms(q)
    for b in range(len(q)):
        ref = chain.link_frames({"open": float(q[b, 0])})
        np.testing.assert_allclose(X[b], np.stack([ref[n] for n in robot.link_names]), atol=1e-6)
    np.testing.assert_allclose(_neutral_body_frames(robot), kin.link_transforms(robot.neutral_q()), atol=1e-6)
    skin = Skin.sample(robot, spacing=0.01)
    tip = skin.region_indices("tip")
    _, J = Kinematics(robot, skin, device=device).jacobians(q, points=tip)
    for b in range(len(q)):

        def fk(v):
            return chain.points({"open": v}, robot.link_names, skin.link[tip], skin.local_position[tip])

        ref = (fk(float(q[b, 0]) + 1e-6) - fk(float(q[b, 0]) - 1e-6)) / 2e-6
        np.testing.assert_allclose(J[b, :, :, 0], ref, atol=1e-4)
