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


# the clearance kernel ----------------------------------------------------------------------------------------------
AMBIGUITY = 2e-6  # [m] float32 kernel vs float64 reference: distances this close to a threshold are not compared
DIST_TOL = 2e-6  # [m]


def _brute_clearance(points, link, pairs, contact=0.02, max_distance=0.1):
    """All-pairs float64 reference: per world and pair the smallest distance and the distances themselves."""
    p = np.asarray(points, dtype=np.float64)
    n_worlds = len(p)
    dmin = np.full((n_worlds, len(pairs)), np.inf)
    low = np.zeros((n_worlds, len(pairs)), dtype=np.int64)  # MP pairs surely in contact
    high = np.zeros((n_worlds, len(pairs)), dtype=np.int64)  # ... or possibly, within the float32 ambiguity
    for k, (a, b) in enumerate(pairs):
        d = np.linalg.norm(p[:, link == a][:, :, None] - p[:, link == b][:, None, :], axis=-1)
        dmin[:, k] = d.min(axis=(1, 2))
        low[:, k] = (d < contact - AMBIGUITY).sum(axis=(1, 2))
        high[:, k] = (d < contact + AMBIGUITY).sum(axis=(1, 2))
    return dmin, low, high


def _scene_table():
    """The scene's default table and MP radius (``SceneConfig()``), for ``mgwarp.control.runner.table_depth``."""
    from mgwarp.sim import SceneConfig

    return SceneConfig()


def _check_against_brute_force(clearance, points, link, pairs, max_distance=0.1):
    import torch

    from mgwarp.control.runner import table_depth

    res = clearance.evaluate(points)
    dmin, low, high = _brute_clearance(points, link, pairs.pairs, max_distance=max_distance)
    want = np.where(dmin < max_distance, dmin, np.inf)
    sure = np.abs(dmin - max_distance) > AMBIGUITY
    got = res.pair_distance
    assert np.array_equal(np.isinf(got[sure]), np.isinf(want[sure]))
    finite = sure & np.isfinite(want)
    np.testing.assert_allclose(got[finite], want[finite], rtol=0, atol=DIST_TOL)
    assert np.all((low <= res.pair_contacts) & (res.pair_contacts <= high))
    assert np.all((low.sum(1) <= res.self_contacts) & (res.self_contacts <= high.sum(1)))
    closest = dmin.min(axis=1)
    np.testing.assert_allclose(res.self_overlap, np.maximum(0.02 - closest, 0.0), rtol=0, atol=DIST_TOL)
    near = closest < max_distance - AMBIGUITY
    np.testing.assert_allclose(res.closest_distance[near], closest[near], rtol=0, atol=DIST_TOL)
    picked = dmin[np.flatnonzero(near), res.closest_pair[near]]  # ties: any pair at the smallest distance
    np.testing.assert_allclose(picked, closest[near], rtol=0, atol=DIST_TOL)
    scene = _scene_table()
    reference = table_depth(torch.as_tensor(np.asarray(points, dtype=np.float32)), scene).numpy()
    np.testing.assert_allclose(res.table_depth, reference, rtol=0, atol=1e-6)
    return res


@pytest.fixture(scope="module")
def pairs(robot, skin):
    return self_contact_pairs(robot, skin, q_start=default_q0(robot))


def _contact_configurations(robot, n, seed):
    """Random configurations, the tasks' start pose, and the right forearm swung into the torso."""
    q = robot.sample_q(n, seed=seed)
    q[0] = default_q0(robot)
    q[1] = default_q0(robot)
    for name, value in {"right_shoulder_pitch": 0.0, "right_shoulder_roll": 0.0, "right_shoulder_yaw": 0.75}.items():
        q[1, robot.joint_names.index(name)] = value
    q[1, robot.joint_names.index("right_elbow")] = -1.5
    return q


def test_clearance_equals_brute_force(robot, skin, pairs, device):
    from mgwarp.collision import Clearance

    clearance = Clearance(skin, pairs, device=device)
    q = _contact_configurations(robot, 24, seed=3)
    points = Kinematics(robot, skin).points(q)
    res = _check_against_brute_force(clearance, points, skin.link, pairs)
    assert res.self_contacts[0] == 0 and res.table_depth[0] == 0  # the start pose is clear
    assert res.self_contacts[1] > 0 and res.in_self_contact.sum() >= 5 and (res.table_depth > 0).sum() >= 2
    assert pairs.names[res.closest_pair[1]] == ("torso", "right_forearm")
    # a skin whose MPs are not grouped by link (a shuffled subset), and a tight culling distance
    order = np.random.default_rng(0).permutation(skin.n_points)[:700]
    shuffled = skin.subset(order)
    tight = Clearance(shuffled, pairs, device=device, max_distance=0.03)
    _check_against_brute_force(tight, points[:, order], shuffled.link, pairs, max_distance=0.03)


def test_clearance_of_one_morphology_and_of_torch_tensors(robot, skin, pairs, device):
    import torch
    import warp as wp

    from mgwarp.collision import Clearance

    clearance = Clearance(skin, pairs, device=device)
    points = Kinematics(robot, skin).points(_contact_configurations(robot, 4, seed=5))
    batch = clearance.evaluate(points)
    one = clearance.evaluate(points[1])
    assert one.pair_distance.shape == (pairs.n_pairs,) and np.ndim(one.self_contacts) == 0
    np.testing.assert_array_equal(one.pair_distance, batch.pair_distance[1])
    tensor = torch.as_tensor(points, device=wp.device_to_torch(device))
    from_torch = clearance.evaluate(tensor)
    assert isinstance(from_torch.pair_distance, torch.Tensor) and from_torch.pair_distance.device == tensor.device
    np.testing.assert_array_equal(from_torch.pair_distance.cpu().numpy(), batch.pair_distance)
    np.testing.assert_array_equal(from_torch.self_contacts.cpu().numpy(), batch.self_contacts)


def test_worlds_do_not_leak_and_every_output_is_written(robot, skin, pairs, device):
    """Perturbing one world changes its results only (the others bit-identical); outputs pre-filled with
    garbage are overwritten; a world with a NaN MP reads NaN / -1 on the device path and is named by evaluate."""
    import warp as wp

    from mgwarp.collision import Clearance, ClearanceArrays

    clearance = Clearance(skin, pairs, device=device)
    q = _contact_configurations(robot, 6, seed=11)
    points = Kinematics(robot, skin).points(q)
    base = clearance.evaluate(points)
    moved = points.copy()
    moved[3] += np.random.default_rng(1).normal(scale=0.02, size=moved[3].shape).astype(np.float32)
    moved[3, skin.link == robot.link_index("right_hand")] = points[1, skin.link == robot.link_index("torso")][:1]
    out = clearance.allocate(6)
    for name in ClearanceArrays.RESULTS:
        a = getattr(out, name)
        a.fill_(7 if a.dtype == wp.int32 else 12345.0)
    clearance.launch(wp.array(moved, dtype=wp.vec3, device=device), out)
    others = [0, 1, 2, 4, 5]
    for name in ClearanceArrays.RESULTS:
        np.testing.assert_array_equal(getattr(out, name).numpy()[others], getattr(base, name)[others])
    assert out.self_contacts.numpy()[3] > 0 and out.self_contacts.numpy()[3] != base.self_contacts[3]
    _check_against_brute_force(clearance, moved, skin.link, pairs)
    bad = moved.copy()
    bad[4, 10] = np.nan
    clearance.launch(wp.array(bad, dtype=wp.vec3, device=device), out)
    assert out.self_contacts.numpy()[4] == -1 and np.isnan(out.self_overlap.numpy()[4])
    assert np.isnan(out.table_depth.numpy()[4]) and out.closest_pair.numpy()[4] == -1
    np.testing.assert_array_equal(
        out.pair_distance.numpy()[[0, 1, 2, 3, 5]], clearance.evaluate(moved).pair_distance[[0, 1, 2, 3, 5]]
    )
    with pytest.raises(ValueError, match=r"worlds \[4\] contain NaN"):
        clearance.evaluate(bad)
    with pytest.raises(ValueError, match="points must have shape"):
        clearance.evaluate(points[:, :10])
    with pytest.raises(ValueError, match="contact_distance <= max_distance"):
        Clearance(skin, pairs, contact_distance=0.2)


def test_table_defaults_are_the_scenes():
    from mgwarp.collision import Table

    scene = _scene_table()
    t = Table()
    assert (t.top, t.center, t.size) == (scene.table_height, scene.table_center, scene.table_size[:2])
    assert Table.of_scene(scene) == t and Table.from_dict(t.to_dict()) == t
    with pytest.raises(ValueError, match="positive"):
        Table(size=(0.0, 1.0))


def test_monitor_accumulates_steps_on_the_device(robot, skin, pairs, device):
    """Per-step totals and history of a ClearanceMonitor equal the per-step brute-force numbers folded on the host;
    a torch tensor is viewed zero-copy; run_clearance of the same steps gives the same summary."""
    import torch
    import warp as wp

    from mgwarp.collision import Clearance, ClearanceMonitor, run_clearance

    n_worlds, n_steps = 3, 5
    q = _contact_configurations(robot, n_worlds * n_steps, seed=21)
    points = Kinematics(robot, skin).points(q).reshape(n_steps, n_worlds, skin.n_points, 3)
    clearance = Clearance(skin, pairs, device=device)
    monitor = ClearanceMonitor(clearance, n_worlds, history_steps=4)
    for t in range(n_steps):
        tensor = torch.as_tensor(points[t], device=wp.device_to_torch(device)).contiguous()
        if t == 0:
            assert wp.from_torch(tensor, dtype=wp.vec3).ptr == tensor.data_ptr()
        monitor.step(tensor if t % 2 else wp.array(points[t], dtype=wp.vec3, device=device))
    got = monitor.read()
    per_step = [clearance.evaluate(points[t]) for t in range(n_steps)]
    dmin = np.stack([_brute_clearance(points[t], skin.link, pairs.pairs)[0] for t in range(n_steps)])
    assert got["steps"] == n_steps
    want_min = np.where(dmin < 0.1, dmin, np.inf).min(axis=0)
    finite = np.isfinite(want_min)
    np.testing.assert_allclose(got["pair_min_distance"][finite], want_min[finite], rtol=0, atol=DIST_TOL)
    assert np.array_equal(np.isinf(got["pair_min_distance"]), ~finite)
    contacts = np.stack([r.self_contacts for r in per_step])  # (steps, worlds), kernel vs brute force tested above
    np.testing.assert_array_equal(got["self_contact_steps"], (contacts > 0).sum(0))
    np.testing.assert_array_equal(got["pair_contact_steps"], sum((r.pair_contacts > 0).astype(int) for r in per_step))
    overlap = np.stack([np.maximum(0.02 - d.min(axis=1), 0) for d in dmin])
    np.testing.assert_allclose(got["self_overlap_max"], overlap.max(0), rtol=0, atol=DIST_TOL)
    depth = np.stack([r.table_depth for r in per_step])
    np.testing.assert_allclose(got["table_depth_max"], depth.max(0), rtol=0, atol=1e-7)
    np.testing.assert_array_equal(got["table_press_steps"], (depth > 1e-3).sum(0))
    assert got["self_contacts"].shape == (4, n_worlds)  # the history keeps its first 4 steps
    np.testing.assert_array_equal(got["self_contacts"], contacts[:4])
    np.testing.assert_array_equal(got["closest_pair"], np.stack([r.closest_pair for r in per_step])[:4])
    np.testing.assert_array_equal(got["pair_distance"], np.stack([r.pair_distance for r in per_step])[:4])
    # one world's run through run_clearance: the same summary
    run = run_clearance(points[:, 1], skin, pairs, device=device)
    assert run.self_contacts.shape == (n_steps,) and run.pair_distance.shape == (n_steps, pairs.n_pairs)
    a, b = run.summary(pairs), monitor.summary(world=1)
    assert a == b and a["clearance_steps"] == n_steps
    assert a["closest_pairs"][0]["min_distance_mm"] == pytest.approx(1e3 * want_min[1].min(), abs=1e-3)
    monitor.reset()
    assert monitor.read()["steps"] == 0 and monitor.read()["self_contact_steps"].sum() == 0


# clearance objectives in the DLS IK ---------------------------------------------------------------------------------
def _arm_into_torso(robot):
    """The start pose with the right forearm swung into the torso (and the hand into the table)."""
    return _contact_configurations(robot, 2, seed=0)[1]


def test_ik_clearance_is_zero_outside_the_margin(robot, skin, pairs, device):
    """Away from every margin the clearance term adds nothing: the solve is the plain one, bit for bit."""
    from mgwarp.collision import ClearanceObjective
    from mgwarp.ik import IKSolver

    kin = Kinematics(robot, skin)
    q0 = default_q0(robot)
    q_goal = q0 + np.float32(0.05) * np.sin(np.arange(robot.dof_count, dtype=np.float32))
    pts = skin.region_indices("right_hand")
    targets = kin.points(q_goal)[pts][None]
    plain = IKSolver(robot, skin, pts, 1, device=device, error_damping=0.0)
    avoid = IKSolver(robot, skin, pts, 1, device=device, error_damping=0.0, clearance=ClearanceObjective(pairs))
    a = plain.solve(q0[None], targets, iterations=20)
    b = avoid.solve(q0[None], targets, iterations=20)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.error, b.error)
    assert avoid.clearance.weight.numpy().max() == 0  # no MP inside a margin at the end either


def _torso_rows(robot, skin, rows: int, seed: int):
    """The right-hand targets of ``_arm_into_torso`` and ``rows`` starts 1e-5 rad apart around the start pose:
    (Kinematics, goal MPs, the hand's MP indices, starts)."""
    kin = Kinematics(robot, skin)
    starts = default_q0(robot) + np.random.default_rng(seed).uniform(-1e-5, 1e-5, (rows, robot.dof_count))
    return kin, kin.points(_arm_into_torso(robot)), skin.region_indices("right_hand"), starts.astype(np.float32)


def test_ik_clearance_ends_a_colliding_solution_clear(robot, skin, pairs, device):
    """Right-hand targets whose plain IK solution drives the forearm into the torso and the hand into the table:
    with the clearance term and ``adaptive_damping`` the last iterate (the trackers command it) is clear of every
    checked pair (brute force over all MP pairs) and dips little into the table, on every one of 64 rows started
    1e-5 rad apart (as CUDA's atomic sums perturb a solve); the hand ends close to its targets."""
    from mgwarp.collision import ClearanceObjective, Table
    from mgwarp.ik import IKSolver

    rows = 64
    kin, goal, pts, starts = _torso_rows(robot, skin, rows, seed=0)
    ends = {}
    for name, objective in (("plain", None), ("avoid", ClearanceObjective(pairs))):
        s = IKSolver(
            robot, skin, pts, rows, device=device, error_damping=0.0, clearance=objective, adaptive_damping=True
        )
        s.solve(starts, np.tile(goal[pts], (rows, 1, 1)), iterations=100)
        ends[name] = kin.points(s.q.numpy())  # the last iterate (the trackers command it)
        np.testing.assert_array_equal(s.q.numpy(), s.best_q.numpy())  # with adaptive damping it is the best one
    for name, p in ends.items():
        dmin, _, _ = _brute_clearance(p, skin.link, pairs.pairs)
        closest, depth = dmin.min(axis=1), Table().depth(p)
        if name == "plain":
            assert np.all(closest < 0.01) and np.all(depth > 0.01)  # deep in the torso and in the table
        else:
            # the 25 mm margin (a soft one-sided term), 20 mm is contact. Measured on the CPU
            # (tools/ik_clearance_rows.py, 256 rows at each of 1e-6, 1e-5 and 1e-4 rad): closest 24.76 mm at least,
            # table dip 1.10-1.26 mm (spread <= 0.16 mm), the hand 12.3 mm at most from its targets; these 64 rows:
            # 24.9 mm, 1.18 mm, 12.2 mm. Without adaptive damping the rows end anywhere on a cycle between the
            # terms' active sets: dip 2.7-3.1 mm median, 19-27 mm at most, closest 5.9 mm (the H200's two
            # identical rows: 19.0 and 3.6 mm, issue #44). Slack: 1.3 mm, 0.7 mm, 0.34 mm, 2.7 mm.
            assert np.all(closest > 0.0235) and np.all(depth < 0.002)
            assert np.ptp(depth) < 5e-4  # the rows agree
            assert np.linalg.norm(p[:, pts] - goal[pts], axis=-1).max() < 0.015


def test_ik_adaptive_damping_never_takes_a_worse_step(robot, skin, pairs, device):
    """``IKSolver(adaptive_damping=True)``: ``error_sq`` (targets and clearance terms, evaluated again at ``q``) never
    grows from one ``iterate`` to the next, while the plain steps make it grow at times; ``iterate`` ends at the
    last accepted configuration, which is the best seen. Without clearance, on reachable targets, it converges as
    the plain solve does."""
    from mgwarp.collision import ClearanceObjective
    from mgwarp.ik import IKSolver

    rows = 8
    kin, goal, pts, starts = _torso_rows(robot, skin, rows, seed=1)
    errors = {}
    for adaptive in (False, True):
        s = IKSolver(robot, skin, pts, rows, device=device, error_damping=0.0, clearance=ClearanceObjective(pairs),
                     adaptive_damping=adaptive, capture=False)  # fmt: skip
        s.set_targets(np.tile(goal[pts], (rows, 1, 1)))
        s.reset(starts)
        errors[adaptive] = []
        for _ in range(40):
            s.iterate(1)  # one step, then the evaluation (adaptive: back to the last accepted q if worse)
            q = s.q.numpy().copy()
            if adaptive:
                np.testing.assert_array_equal(q, s.adaptive[0].numpy())
                np.testing.assert_array_equal(q, s.best_q.numpy())
            s._accumulate()  # error_sq at q, evaluated again (on CUDA summed in another order: ulps apart)
            errors[adaptive].append(s.error_sq.numpy().copy())
            if adaptive:
                np.testing.assert_allclose(errors[True][-1], s.best_error_sq.numpy(), rtol=1e-5)
        torso = skin.link == robot.link_names.index("torso")  # no joint moves it: no targets with adaptive damping
        assert s.clearance.self_mask.numpy()[:, torso].max() == (0 if adaptive else 1)
    plain, searched = np.array(errors[False]), np.array(errors[True])
    assert np.any(np.diff(plain, axis=0) > 0)  # the plain steps do make it worse at times
    assert np.all(np.diff(searched, axis=0) <= 1e-5 * searched[1:]) and np.all(searched[-1] < 0.5 * searched[0])
    # reachable targets, no clearance: the same end as the plain solve
    q0 = default_q0(robot)
    q_goal = q0 + np.float32(0.05) * np.sin(np.arange(robot.dof_count, dtype=np.float32))
    targets = kin.points(q_goal)[pts][None]
    for adaptive in (False, True):
        r = IKSolver(robot, skin, pts, 1, device=device, error_damping=0.0, adaptive_damping=adaptive).solve(
            q0[None], targets, iterations=30
        )
        assert r.converged.all() and r.error.max() < 1e-5


def test_ik_adaptive_damping_steps_match_a_numpy_reference(robot, skin, pairs, device):
    """Each iteration of adaptive damping against a float64 numpy reference of Levenberg-Marquardt's rule, fed with
    the solver's own evaluation at ``q`` (``error_sq``, ``JᵀWJ``, ``JᵀWr``): accept where ``error_sq`` is below
    the accepted one (store q and its normal equations, ν / 4, 0 below 1e-3), else back to the accepted q with
    ν x4 (at least 1e-3); then the step ``(JᵀWJ + ν diag(JᵀWJ) + λ²I) Δq = JᵀWr`` of the accepted q's equations,
    scaled to ``max_step`` and projected onto the limits."""
    from mgwarp.collision import ClearanceObjective
    from mgwarp.ik import IKSolver

    kin = Kinematics(robot, skin)
    q0 = default_q0(robot)
    goal = kin.points(_arm_into_torso(robot))
    pts = skin.region_indices("right_hand")
    rows, lam, max_step = 8, 1e-3, 0.2
    lo, hi = robot.joint_limits.T.astype(np.float64)
    starts = q0 + np.random.default_rng(2).uniform(-1e-5, 1e-5, (rows, robot.dof_count)).astype(np.float32)
    options = dict(damping=lam, max_step=max_step, error_damping=0.0, hold_pinned=False, capture=False)
    s = IKSolver(robot, skin, pts, rows, device=device, clearance=ClearanceObjective(pairs), adaptive_damping=True,
                 **options)  # fmt: skip
    s.set_targets(np.tile(goal[pts], (rows, 1, 1)))
    s.reset(starts)
    decisions = {"accepted": 0, "rejected": 0}
    for _ in range(40):
        q = s.q.numpy().astype(np.float64)
        base_q, base_e, base_jtj, base_jtr, nu = (a.numpy().astype(np.float64) for a in s.adaptive)
        s._accumulate()
        e, jtj, jtr = (a.numpy().astype(np.float64) for a in (s.error_sq, s.jtj, s.jtr))
        s._iteration(s.active)
        for b in range(rows):
            if np.isfinite(base_e[b]) and abs(e[b] - base_e[b]) <= 1e-6 * base_e[b]:
                continue  # a tie within float32 rounding: either decision is right
            if e[b] < base_e[b]:
                decisions["accepted"] += 1
                bq, bj, br, n = q[b], jtj[b], jtr[b], 0.25 * nu[b]
                n = 0.0 if n < 1e-3 else n
            else:
                decisions["rejected"] += 1
                bq, bj, br, n = base_q[b], base_jtj[b], base_jtr[b], max(4 * nu[b], 1e-3)
            np.testing.assert_allclose(s.adaptive[4].numpy()[b], n, rtol=1e-6)
            np.testing.assert_allclose(s.adaptive[0].numpy()[b], bq, rtol=0, atol=1e-6)
            # the step solves the damped equations (a backward-error check: the float32 Cholesky of these
            # equations, condition ~1e5, is accurate to ~1e-7 in this sense, not in the step itself); a ν 4x off
            # leaves a residual of ~1e-4 of |A| |Δq|
            a = bj + n * np.diag(np.diag(bj)) + lam**2 * np.eye(len(bq))
            step = s.step.numpy()[b].astype(np.float64)
            assert np.linalg.norm(a @ step - br) < 1e-5 * np.linalg.norm(a) * np.linalg.norm(step)
            step *= min(1.0, max_step / np.abs(step).max())
            np.testing.assert_allclose(s.q.numpy()[b], np.clip(bq + step, lo, hi), rtol=0, atol=1e-6)
    assert decisions["accepted"] >= 40 and decisions["rejected"] >= 10, decisions


@pytest.mark.parametrize("term", ["self", "table"])
def test_ik_clearance_gradient_matches_finite_differences(robot, skin, pairs, term, device):
    """The clearance term's JᵀWr equals −∂E/∂q by central differences, E the term's energy with its active set
    and (self term) each MP's partner held at their positions at q: ``½ Σ w (m − |x_i(q) − y_i|)²`` over the MPs
    inside the margin, ``½ Σ w (floor − z_i(q))²`` over those below the floor; the IK's own targets weigh 0."""
    from mgwarp.collision import ClearanceObjective, Table
    from mgwarp.ik import IKSolver

    kin = Kinematics(robot, skin)
    q = _arm_into_torso(robot).astype(np.float64)
    q[robot.joint_names.index("right_elbow")] += 0.3  # a few MPs inside the margin, not too many
    w, m, table = 7.0, 0.03, Table()
    objective = (
        ClearanceObjective(pairs, table=None, self_margin=m, self_weight=w)
        if term == "self"
        else ClearanceObjective(pairs, self_points=[], table_clearance=0.004, table_weight=w)
    )
    s = IKSolver(robot, skin, [0], 1, device=device, error_damping=0.0, clearance=objective)
    s.weights.zero_()
    s.reset(q[None].astype(np.float32))
    s._accumulate()
    jtr = s.jtr.numpy()[0].astype(np.float64)
    p = kin.points(q.astype(np.float32)).astype(np.float64)
    if term == "self":
        partner = {int(a): int(b) for a, b in pairs.pairs} | {int(b): int(a) for a, b in pairs.pairs}
        active, anchor = [], []
        for i in range(skin.n_points):
            links = [x for x, y in pairs.pairs if y == skin.link[i]] + [y for x, y in pairs.pairs if x == skin.link[i]]
            others = np.flatnonzero(np.isin(skin.link, links))
            if others.size:
                d = np.linalg.norm(p[others] - p[i], axis=1)
                if d.min() < m:
                    active.append(i)
                    anchor.append(p[others[np.argmin(d)]])
        assert partner and 4 <= len(active) < 200
        active, anchor = np.array(active), np.array(anchor)

        def energy(x):
            return 0.5 * w * np.sum((m - np.linalg.norm(x[active] - anchor, axis=1)) ** 2)
    else:
        floor = table.top + RADIUS + 0.004
        over = (np.abs(p[:, 0] - table.center[0]) <= table.size[0] / 2) & (
            np.abs(p[:, 1] - table.center[1]) <= table.size[1] / 2
        )
        active = np.flatnonzero(over & (p[:, 2] < floor))
        assert len(active) >= 4

        def energy(x):
            return 0.5 * w * np.sum((floor - x[active, 2]) ** 2)

    h = 1e-3
    grad = np.zeros(robot.dof_count)
    for k in range(robot.dof_count):
        e = np.zeros(robot.dof_count)
        e[k] = h
        hi = kin.points((q + e).astype(np.float32)).astype(np.float64)
        lo = kin.points((q - e).astype(np.float32)).astype(np.float64)
        grad[k] = (energy(hi) - energy(lo)) / (2 * h)
    assert np.abs(jtr).max() > 1e-3
    np.testing.assert_allclose(jtr, -grad, rtol=0, atol=2e-3 * np.abs(grad).max())


# collision-free traversals ------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_clearance_dataset_has_no_state_in_self_contact_or_in_the_table(robot, skin, tmp_path):
    """A small dataset generated with TraversalConfig(clearance=True): every stored state is clear by brute force
    (no MP pair of a checked link pair closer than 20 mm, no MP sphere below the table top over it), while the
    same traversals without it collide; the manifest records the settings, and a default config's does not."""
    from mgwarp.collision import Table
    from mgwarp.data.store import Dataset, generate_dataset
    from mgwarp.data.traversal import TraversalConfig, clearance_pairs

    pairs = clearance_pairs(robot, skin)
    kin = Kinematics(robot, skin)

    def states(config, name):
        generate_dataset(
            tmp_path / name, 300, robot, skin, seed=3, traversal=config, traversals_per_shard=4, progress=False
        )
        data = Dataset(tmp_path / name)
        q = np.concatenate([data.split(s).q for s in ("train", "val", "test")])
        return data, kin.points(q)

    plain_cfg = TraversalConfig(steps=80)
    clear_cfg = TraversalConfig(steps=80, clearance=True)
    plain, p_plain = states(plain_cfg, "plain")
    clear, p_clear = states(clear_cfg, "clear")
    assert len(p_clear) == len(p_plain) >= 300 and clear.n_pairs == plain.n_pairs == 300
    brute = {}
    for points, want_clear in ((p_clear, True), (p_plain, False)):
        x = points.astype(np.float64)
        closest = np.full(len(x), np.inf)
        for a, b in pairs.pairs:  # all MP pairs of every checked link pair, |xa|² + |xb|² - 2 xa·xb in float64
            xa, xb = x[:, skin.link == a], x[:, skin.link == b]
            d2 = (xa**2).sum(-1)[:, :, None] + (xb**2).sum(-1)[:, None, :] - 2 * xa @ xb.transpose(0, 2, 1)
            closest = np.minimum(closest, np.sqrt(np.maximum(d2.min(axis=(1, 2)), 0.0)))
        in_contact = closest < 2 * RADIUS
        in_table = Table().depth(points) > 0
        brute[want_clear] = (in_contact, in_table)
        if want_clear:
            assert not in_contact.any() and not in_table.any()
        else:
            assert in_contact.mean() > 0.05  # today's traversals collide
    from mgwarp.data.report import collision_shares

    for data, want_clear in ((clear, True), (plain, False)):  # the dataset report's shares of the train states
        shares = collision_shares(data, "train", max_states=10**6)
        n = len(data.split("train").q)
        in_contact, in_table = (x[:n] for x in brute[want_clear])  # the states are stored train, val, test
        assert shares["states"] == n > 0
        assert shares["self_contact_share"] == pytest.approx(in_contact.mean(), abs=1e-12)
        assert shares["table_share"] == pytest.approx(in_table.mean(), abs=1e-12)
    traversal = clear.config["traversal"]
    assert traversal["clearance"] is True and traversal["clearance_margin"] == 0.025
    assert "clearance" not in plain.config["traversal"]


def test_clear_waypoints_depend_on_the_traversal_alone(robot, skin):
    """The waypoints a clearance traversal visits are clear and do not depend on the batch it is planned in; a
    plan without a visit list is the plan of the identity list."""
    import warp as wp

    from mgwarp.collision import Clearance, Table
    from mgwarp.data.traversal import (
        CLEAR_VISITS,
        TraversalConfig,
        clear_waypoint_index,
        clearance_pairs,
        plan_traversals,
        tracked_points,
        traversal_waypoints,
    )
    from mgwarp.kernels.traversal import launch_plan_traversals

    config = TraversalConfig(steps=50, clearance=True)
    both = clear_waypoint_index(robot, skin, config, 5, [3, 8])
    alone = clear_waypoint_index(robot, skin, config, 5, [8])
    np.testing.assert_array_equal(both[1], alone[0])
    assert both.shape == (2, CLEAR_VISITS) and np.all(np.diff(both, axis=1) >= 0)
    cand = traversal_waypoints(robot, config, 5, [3, 8], int(both.max()) + 1)
    visited = cand[np.arange(2)[:, None], both]
    r = Clearance(skin, clearance_pairs(robot, skin), Table(), contact_distance=0.025).evaluate(
        Kinematics(robot, skin).points(visited.reshape(-1, robot.dof_count))
    )
    assert np.all(r.self_contacts == 0) and np.all(r.table_depth == 0)
    # the kernel with an explicit identity list gives the default plan
    plain = TraversalConfig(steps=50)
    points = tracked_points(skin, plain.tracked_regions)
    q0, targets = plan_traversals(robot, skin, points, plain, 5, [3, 8])
    from mgwarp.data.traversal import _sampling_range, traversal_keys

    link, local, _ = skin.subset(points).arrays("cpu")
    lo, hi = _sampling_range(robot, plain, "cpu")
    q1 = wp.empty_like(q0)
    t1 = wp.empty_like(targets)
    ident = wp.array(np.tile(np.arange(64, dtype=np.int32), (2, 1)), dtype=int)
    keys = wp.array(traversal_keys(5, [3, 8]), dtype=wp.uint64)
    launch_plan_traversals(robot.arrays("cpu"), link, local, lo, hi, keys, plain.spacing, robot.body_count, q1, t1,
                           waypoint_index=ident)  # fmt: skip
    np.testing.assert_array_equal(q0.numpy(), q1.numpy())
    np.testing.assert_array_equal(targets.numpy(), t1.numpy())


def test_plot_clearance_writes_a_png(robot, skin, pairs, tmp_path):
    from mgwarp.collision import plot_clearance, run_clearance

    points = Kinematics(robot, skin).points(_contact_configurations(robot, 6, seed=2))
    run = run_clearance(points, skin, pairs)
    plot_clearance(run, pairs, tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 1000
