"""Self-contact pair lists from the kinematic tree, the MP-sphere clearance kernel against brute force, and the
push-out targets that move a configuration out of self-contact through the DLS IK."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections import deque

import numpy as np
import pytest

from mgwarp import Robot, Skin
from mgwarp.collision import joints_apart, self_contact_pairs
from mgwarp.control.tasks import default_q0
from mgwarp.kinematics import Kinematics
from mgwarp.robot import default_robot_path

RADIUS = 0.01  # [m] MP sphere radius


def _urdf_joints_apart(path) -> dict[tuple[str, str], int]:
    """Movable joints between every two links, by breadth-first search over the URDF's joints (an independent
    reading of the tree: fixed joints cost 0, others 1)."""
    root = ET.parse(path).getroot()
    edges: dict[str, list[tuple[str, int]]] = {link.get("name"): [] for link in root.findall("link")}
    for j in root.findall("joint"):
        a, b = j.find("parent").get("link"), j.find("child").get("link")
        w = 0 if j.get("type") == "fixed" else 1
        edges[a].append((b, w))
        edges[b].append((a, w))
    out = {}
    for start in edges:
        cost = {start: 0}
        todo = deque([start])
        while todo:
            u = todo.popleft()
            for v, w in edges[u]:
                if v not in cost:
                    cost[v] = cost[u] + w
                    todo.append(v)
        out.update({(start, v): c for v, c in cost.items()})
    return out


def _brute_link_distance(points: np.ndarray, link: np.ndarray, a: int, b: int) -> float:
    pa, pb = points[link == a].astype(np.float64), points[link == b].astype(np.float64)
    return float(np.linalg.norm(pa[:, None] - pb[None], axis=-1).min())


# pair lists --------------------------------------------------------------------------------------------------------
def test_pairs_of_the_shipped_robot_follow_its_tree(robot, skin):
    q0 = default_q0(robot)
    pairs = self_contact_pairs(robot, skin, q_start=q0)
    reference = _urdf_joints_apart(default_robot_path())
    names = robot.link_names
    for a in range(robot.body_count):
        for b in range(robot.body_count):
            assert joints_apart(robot)[a, b] == reference[(names[a], names[b])]
    got = {frozenset(n) for n in pairs.names}
    want = {
        frozenset((names[a], names[b]))
        for a in range(robot.body_count)
        for b in range(a + 1, robot.body_count)
        if reference[(names[a], names[b])] >= 3
    }
    assert got == want  # every link carries MPs and none touches another at the start pose
    for pair in (("torso", "right_forearm"), ("torso", "right_upper_arm"), ("left_hand", "right_hand")):
        assert frozenset(pair) in got
    with pytest.raises(KeyError, match="2 movable joints apart"):
        pairs.index("torso", "right_upper_arm_top")
    with pytest.raises(KeyError, match="0 movable joints apart"):
        pairs.index("torso", "head")
    i = pairs.index("right_upper_arm", "torso")
    points = Kinematics(robot, skin).points(q0)
    np.testing.assert_allclose(
        pairs.start_distance[i], _brute_link_distance(points, skin.link, *pairs.pairs[i]), rtol=0, atol=1e-7
    )
    assert 0.050 < pairs.start_distance[i] < 0.054  # the 52 mm at the start pose
    assert np.all(pairs.start_distance >= 2 * RADIUS) and np.all(pairs.joints_apart >= 3)
    assert np.all(pairs.pairs[:, 0] < pairs.pairs[:, 1])
    assert len(pairs.excluded) + pairs.n_pairs == robot.body_count * (robot.body_count - 1) // 2
    assert "torso-right_forearm" in pairs.describe()
    # fewer joints apart, more pairs: min_joints 2 adds torso-upper_arm_top
    assert frozenset(("torso", "right_upper_arm_top")) in {frozenset(n) for n in self_contact_pairs(
        robot, skin, min_joints=2, q_start=q0).names}  # fmt: skip


def test_pairs_touching_at_the_start_pose_are_excluded(robot, skin):
    """The arms at the start pose are 52 mm and more from the torso: a touch distance of 60 mm drops the
    upper-arm-torso pairs (and only pairs that are that close), naming the distance."""
    q0 = default_q0(robot)
    base = self_contact_pairs(robot, skin, q_start=q0)
    wide = self_contact_pairs(robot, skin, q_start=q0, touch_distance=0.06)
    dropped = {frozenset(n) for n in base.names} - {frozenset(n) for n in wide.names}
    assert frozenset(("torso", "left_upper_arm")) in dropped and frozenset(("torso", "right_upper_arm")) in dropped
    assert dropped == {frozenset(base.names[i]) for i in range(base.n_pairs) if base.start_distance[i] < 0.06}
    with pytest.raises(KeyError, match=r"mm apart at the start pose \(< 60.0 mm\): touching by design"):
        wide.index("torso", "right_upper_arm")
    for bad, match in (
        (dict(min_joints=0), "min_joints"),
        (dict(radius=-1.0), "radius"),
        (dict(touch_distance=float("nan")), "touch_distance"),
        (dict(q_start=np.zeros(3)), "q_start"),
    ):
        with pytest.raises(ValueError, match=match):
            self_contact_pairs(robot, skin, **bad)


CHAIN = """<?xml version="1.0"?>
<robot name="chain">
  <link name="base"><collision><origin xyz="0 0 0.05"/><geometry><box size="0.1 0.1 0.1"/></geometry></collision></link>
  {links}
  <link name="bare"/>
  <link name="tool"><collision><origin xyz="0 0 0.02"/><geometry><sphere radius="0.02"/></geometry></collision></link>
  {joints}
  <joint name="jb" type="revolute"><parent link="base"/><child link="bare"/><origin xyz="0 0.2 0"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="jt" type="fixed"><parent link="l4"/><child link="tool"/><origin xyz="0 0 0.1"/></joint>
</robot>
"""


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """base - l1 - l2 - l3 - l4 (revolute about y, 0.1 m apart) with a tool fixed on l4 and a bare link."""
    links, joints = [], []
    for i in range(1, 5):
        links.append(
            f'<link name="l{i}"><collision><origin xyz="0 0 0.05"/><geometry><box size="0.04 0.04 0.08"/></geometry>'
            "</collision></link>"
        )
        parent = "base" if i == 1 else f"l{i - 1}"
        joints.append(
            f'<joint name="j{i}" type="revolute"><parent link="{parent}"/><child link="l{i}"/>'
            f'<origin xyz="0 0 0.1"/><axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>'
        )
    path = tmp_path_factory.mktemp("chain") / "chain.urdf"
    path.write_text(CHAIN.format(links="\n  ".join(links), joints="\n  ".join(joints)))
    robot = Robot.from_file(path)
    return robot, Skin.sample(robot, spacing=0.02)


def test_pairs_of_a_synthetic_chain(chain):
    robot, skin = chain
    n = robot.link_index
    straight = self_contact_pairs(robot, skin, q_start=np.zeros(robot.dof_count))
    got = {frozenset(x) for x in straight.names}
    assert got == {
        frozenset(x) for x in (("base", "l3"), ("base", "l4"), ("base", "tool"), ("l1", "l4"), ("l1", "tool"))
    }  # tool is 4 joints from base, 3 from l1 (the fixed joint counts 0); bare has no MPs
    assert straight.links_without_points == ["bare"]
    assert joints_apart(robot)[n("l4"), n("tool")] == 0 and joints_apart(robot)[n("base"), n("bare")] == 1
    # folded: l3 and l4 bend back down beside the base; the pairs that then touch are excluded
    q = np.zeros(robot.dof_count, dtype=np.float32)
    q[robot.joint_names.index("j2")] = 2.6
    q[robot.joint_names.index("j3")] = 0.5
    folded = self_contact_pairs(robot, skin, q_start=q)
    points = Kinematics(robot, skin).points(q)
    for pair in (("base", "l3"), ("base", "l4"), ("base", "tool"), ("l1", "l4"), ("l1", "tool")):
        d = _brute_link_distance(points, skin.link, n(pair[0]), n(pair[1]))
        if d < 2 * RADIUS:
            with pytest.raises(KeyError, match="touching by design"):
                folded.index(*pair)
        else:
            i = folded.index(*pair)
            np.testing.assert_allclose(folded.start_distance[i], d, rtol=0, atol=1e-7)
    touching = {frozenset(ex.names) for ex in folded.excluded if "touching by design" in ex.reason}
    assert touching == {frozenset(("base", "l3")), frozenset(("base", "l4"))}
