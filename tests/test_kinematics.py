"""Batched body FK, skin-MP FK and MP Jacobians against independent references."""

from __future__ import annotations

import newton
import numpy as np
import pytest
import torch
import warp as wp

from mgwarp import Robot, Skin, default_robot_path
from mgwarp.kernels.fk import eval_skin_points_flat, launch_pair_batch, launch_skin_points
from mgwarp.kinematics import Kinematics

from .conftest import robot_data_file
from .reference import UrdfChain

FK_TOL = 2e-5  # [m] float32 kernel vs float64 reference, robot extent ~1 m
JAC_TOL = 5e-5  # [m/rad]


def _q_dict(robot: Robot, q: np.ndarray) -> dict[str, float]:
    return dict(zip(robot.joint_names, q.astype(np.float64), strict=True))


def test_body_fk_matches_newton_eval_fk(robot, device):
    """Our batched FK kernel vs Newton's eval_fk over replicated worlds."""
    batch = 8
    q = robot.sample_q(batch, seed=3)
    builder = newton.ModelBuilder()
    builder.replicate(robot.builder, batch)
    model = builder.finalize(device=device)
    state = model.state()
    newton.eval_fk(model, wp.array(q.reshape(-1), dtype=float, device=device), model.joint_qd, state)
    expected = state.body_q.numpy().reshape(batch, robot.body_count, 7)
    got = Kinematics(robot, device=device).body_transforms(q)
    # quaternions q and -q are the same rotation: compare positions and rotation matrices
    np.testing.assert_allclose(got[..., :3], expected[..., :3], atol=FK_TOL)
    dots = np.abs(np.sum(got[..., 3:] * expected[..., 3:], axis=-1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-5)


def test_skin_points_match_numpy_urdf_chain(robot, skin, device):
    """MP world positions and normals vs a float64 chain of transforms read from the URDF itself."""
    chain = UrdfChain(default_robot_path())
    q = robot.sample_q(5, seed=11)
    kin = Kinematics(robot, skin, device=device)
    pos, nrm = kin.points(q, normals=True)
    assert pos.shape == (5, skin.n_points, 3) and nrm.shape == (5, skin.n_points, 3)
    for b in range(5):
        ref = chain.points(_q_dict(robot, q[b]), robot.link_names, skin.link, skin.local_position)
        np.testing.assert_allclose(pos[b], ref, atol=FK_TOL)
        frames = chain.link_frames(_q_dict(robot, q[b]))
        R = np.stack([frames[robot.link_names[k]][:3, :3] for k in skin.link])
        np.testing.assert_allclose(nrm[b], np.einsum("nij,nj->ni", R, skin.local_normal), atol=1e-5)


def test_pair_batch_matches_numpy_urdf_chain(robot, skin, device):
    """The fused training-pair kernels (q0, dq, M0, dM of index pairs into recorded states) vs a float64 URDF
    chain, with repeated and swapped indices."""
    chain = UrdfChain(default_robot_path())
    states = robot.sample_q(7, seed=5).astype(np.float32)
    pairs = np.array([[0, 3], [6, 1], [2, 2], [3, 0], [5, 6]], dtype=np.int64)
    B, n = len(pairs), skin.n_points
    link, local, _ = skin.arrays(device)
    q0, dq = (wp.full((B, robot.dof_count), np.nan, dtype=float, device=device) for _ in range(2))
    m0, dm = (wp.full((B, n), wp.vec3(np.nan), dtype=wp.vec3, device=device) for _ in range(2))
    bodies = wp.empty((2 * B, robot.body_count), dtype=wp.transform, device=device)
    state_arr = wp.array(states, dtype=float, device=device)
    pair_arr = wp.array(pairs, dtype=wp.int64, device=device)
    launch_pair_batch(robot.arrays(device), link, local, state_arr, pair_arr, bodies, q0, dq, m0, dm)
    np.testing.assert_array_equal(q0.numpy(), states[pairs[:, 0]])
    np.testing.assert_allclose(dq.numpy(), states[pairs[:, 1]] - states[pairs[:, 0]], atol=1e-7)

    def points(q):
        return chain.points(_q_dict(robot, q), robot.link_names, skin.link, skin.local_position)

    for b, (s, g) in enumerate(pairs):
        np.testing.assert_allclose(m0.numpy()[b], points(states[s]), atol=FK_TOL)
        np.testing.assert_allclose(dm.numpy()[b], points(states[g]) - points(states[s]), atol=2 * FK_TOL)
    assert not dm.numpy()[2].any(), "a pair of one state has dM = 0 exactly"


def test_skin_points_write_every_entry(robot, skin, device):
    """A NaN-filled output buffer comes back fully written (no entry skipped by the launch)."""
    kin = Kinematics(robot, skin, device=device)
    q = torch.as_tensor(robot.sample_q(3, seed=2), device=wp.device_to_torch(device))
    out = torch.full((3, skin.n_points, 3), float("nan"), device=q.device)
    got = kin.points(q, out=out)
    assert got.data_ptr() == out.data_ptr()
    assert torch.isfinite(out).all()
    np.testing.assert_allclose(out.cpu().numpy(), kin.points(q.cpu().numpy()), atol=1e-6)


@pytest.mark.parametrize("reciprocal_error", [0.02, -0.02])
def test_skin_points_item_split_is_exact_with_an_inexact_reciprocal(robot, skin, device, reciprocal_error):
    """The 1-D launch (the CUDA layout, run here on every device) splits its index into (item, MP) from a float
    reciprocal and corrects it: with the reciprocal off by 2% (first guesses miss by up to a few items, so the
    correction loops run) it writes the same points as the launcher."""
    batch, n = 40, skin.n_points
    body_q = wp.empty((batch, robot.body_count), dtype=wp.transform, device=device)
    robot.arrays(device).body_transforms(wp.array(robot.sample_q(batch, seed=2), dtype=float, device=device), body_q)
    link = wp.array(skin.link, dtype=int, device=device)
    local = wp.array(skin.local_position, dtype=wp.vec3, device=device)
    expected = wp.empty((batch, n), dtype=wp.vec3, device=device)
    launch_skin_points(link, local, body_q, expected)
    got = wp.full((batch, n), wp.vec3(np.nan), dtype=wp.vec3, device=device)
    inputs = [link, local, body_q, (1.0 + reciprocal_error) / n]
    wp.launch(eval_skin_points_flat, dim=batch * n, inputs=inputs, outputs=[got], device=device)
    np.testing.assert_array_equal(got.numpy(), expected.numpy())


def test_jacobians_match_central_differences(robot, skin, device):
    """Kernel Jacobians vs float64 central differences of the numpy URDF chain."""
    chain = UrdfChain(default_robot_path())
    sel = np.concatenate([skin.region_indices("left_hand")[:3], skin.region_indices("right_forearm")[:3], [0]])
    q = robot.sample_q(3, seed=5)
    pos, jac = Kinematics(robot, skin, device=device).jacobians(q, points=sel)
    assert jac.shape == (3, len(sel), 3, robot.dof_count)
    eps = 1e-6
    for b in range(3):
        ref_pos = chain.points(_q_dict(robot, q[b]), robot.link_names, skin.link[sel], skin.local_position[sel])
        np.testing.assert_allclose(pos[b], ref_pos, atol=FK_TOL)
        for d in range(robot.dof_count):
            qp, qm = q[b].astype(np.float64), q[b].astype(np.float64)
            qp[d] += eps
            qm[d] -= eps
            fp = chain.points(_q_dict(robot, qp), robot.link_names, skin.link[sel], skin.local_position[sel])
            fm = chain.points(_q_dict(robot, qm), robot.link_names, skin.link[sel], skin.local_position[sel])
            np.testing.assert_allclose(jac[b, :, :, d], (fp - fm) / (2 * eps), atol=JAC_TOL)
    # a torso MP does not move with any joint
    np.testing.assert_array_equal(jac[:, -1], 0.0)


def test_jacobians_match_newton_eval_jacobian_with_com_shift(robot, skin, device):
    """Point Jacobian = linear COM Jacobian + angular Jacobian x (p - com), from Newton's eval_jacobian."""
    q = robot.sample_q(1, seed=9)[0]
    model = robot.model(device)
    state = model.state()
    newton.eval_fk(model, wp.array(q, dtype=float, device=device), model.joint_qd, state)
    J = newton.eval_jacobian(model, state).numpy()[0]  # (links*6, dofs): rows (v_com, omega) per link
    body_q = state.body_q.numpy()
    com_local = model.body_com.numpy()
    sel = np.concatenate([skin.region_indices("left_forearm")[:4], skin.region_indices("right_hand")[:4]])
    pos, jac = Kinematics(robot, skin, device=device).jacobians(q, points=sel)
    for k, i in enumerate(sel):
        body = skin.link[i]
        rot = np.array(wp.quat_to_matrix(wp.quat(*body_q[body, 3:]))).reshape(3, 3)
        com_world = body_q[body, :3] + rot @ com_local[body]
        v, w = J[6 * body : 6 * body + 3], J[6 * body + 3 : 6 * body + 6]
        expected = v + np.cross(w.T, pos[k] - com_world).T
        np.testing.assert_allclose(jac[k], expected[:, : robot.dof_count], atol=JAC_TOL)


def test_torch_zero_copy_and_devices(robot, skin, device):
    """torch in -> torch out on the same device; Warp views share the tensors' memory."""
    tdev = wp.device_to_torch(device)
    q = torch.as_tensor(robot.sample_q(4, seed=0), device=tdev)
    view = wp.from_torch(q, dtype=wp.float32)
    assert view.ptr == q.data_ptr()
    kin = Kinematics(robot, skin, device=device)
    pos = kin.points(q)
    assert isinstance(pos, torch.Tensor) and pos.device == q.device and pos.dtype == torch.float32
    assert wp.from_torch(pos, dtype=wp.vec3).ptr == pos.data_ptr()
    pos1 = kin.points(q[1])  # one configuration, no batch axis
    assert pos1.shape == (skin.n_points, 3)
    torch.testing.assert_close(pos1, pos[1])


def test_bad_inputs_give_clear_errors(robot, skin, tmp_path):
    kin = Kinematics(robot, skin)
    with pytest.raises(ValueError, match="shape"):
        kin.points(np.zeros((2, robot.dof_count + 1)))
    with pytest.raises(ValueError, match="shape"):
        kin.points(np.zeros((2, 3, robot.dof_count)))
    bad = robot.sample_q(2)
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        kin.points(bad)
    with pytest.raises(ValueError, match="NaN"):
        kin.points(torch.full((1, robot.dof_count), float("inf")))
    with pytest.raises(ValueError, match="point indices"):
        kin.jacobians(robot.sample_q(1), points=[skin.n_points])
    with pytest.raises(ValueError, match="no skin"):
        Kinematics(robot).points(robot.sample_q(1))


def test_plain_lists_are_accepted_like_numpy(robot, skin):
    kin = Kinematics(robot, skin)
    q = robot.sample_q(2, seed=3)
    np.testing.assert_array_equal(kin.points(q.tolist()), kin.points(q))
    np.testing.assert_array_equal(kin.points([0.0] * robot.dof_count), kin.points(np.zeros(robot.dof_count)))
    assert kin.points([[0.0] * robot.dof_count]).shape == (1, skin.n_points, 3)
    assert kin.jacobians(tuple(q[0]))[1].shape == (skin.n_points, 3, robot.dof_count)
    with pytest.raises(TypeError, match="numpy array, a torch tensor or a .* sequence of numbers, got list"):
        kin.points([["a"] * robot.dof_count])


@pytest.mark.parametrize(
    "relative", ["panda_description/urdf/panda_collision.urdf", "baxter_description/urdf/baxter.urdf"]
)
def test_real_robot_fk_matches_urdf_chain(relative):
    """Real robot descriptions load through Newton and our FK agrees with the float64 URDF chain."""
    path = robot_data_file(relative)
    robot = Robot.from_file(path)
    chain = UrdfChain(path)
    q = robot.sample_q(3, seed=1)
    got = Kinematics(robot).body_transforms(q)
    for b in range(3):
        frames = chain.link_frames(_q_dict(robot, q[b]))
        ref = np.stack([frames[name][:3, 3] for name in robot.link_names])
        np.testing.assert_allclose(got[b, :, :3], ref, atol=FK_TOL)


@pytest.mark.parametrize("relative", [None, "panda_description/urdf/panda_collision.urdf"])
def test_link_transforms_and_frames_match_the_urdf_chain(relative, robot, device):
    """Link frames (4x4) by index and by name vs the float64 URDF chain (shipped robot and the Panda), and vs
    Newton's eval_fk with scipy's quaternion -> matrix; numpy and torch in and out, one q or a batch."""
    from scipy.spatial.transform import Rotation

    path = default_robot_path() if relative is None else robot_data_file(relative)
    robot = robot if relative is None else Robot.from_file(path)
    chain, batch = UrdfChain(path), 4
    q = robot.sample_q(batch, seed=7)
    kin = Kinematics(robot, device=device)
    frames = kin.link_transforms(q)
    assert isinstance(frames, np.ndarray) and frames.shape == (batch, robot.body_count, 4, 4)
    for b in range(batch):
        ref = chain.link_frames(_q_dict(robot, q[b]))
        np.testing.assert_allclose(frames[b], np.stack([ref[name] for name in robot.link_names]), atol=FK_TOL)
    for k, name in enumerate(robot.link_names):
        np.testing.assert_array_equal(kin.frame(q, name), frames[:, k])
        np.testing.assert_array_equal(kin.frame(q[2], name), frames[2, k])
    assert kin.link_transforms(q[1]).shape == (robot.body_count, 4, 4)

    builder = newton.ModelBuilder()
    builder.replicate(robot.builder, batch)
    model = builder.finalize(device=device)
    state = model.state()
    joint_q = robot.coordinates(q)  # Newton's coordinates: the Panda's mimic finger too
    newton.eval_fk(model, wp.array(joint_q.reshape(-1), dtype=float, device=device), model.joint_qd, state)
    body_q = state.body_q.numpy().reshape(-1, 7).astype(np.float64)
    expected = np.tile(np.eye(4), (len(body_q), 1, 1))
    expected[:, :3, :3] = Rotation.from_quat(body_q[:, 3:]).as_matrix()  # scalar-last (x, y, z, w), as Warp
    expected[:, :3, 3] = body_q[:, :3]
    np.testing.assert_allclose(frames.reshape(-1, 4, 4), expected, atol=FK_TOL)

    dev = "cuda" if device.startswith("cuda") else "cpu"
    q_t = torch.from_numpy(q).to(dev)
    frames_t = kin.link_transforms(q_t)
    assert isinstance(frames_t, torch.Tensor) and frames_t.device == q_t.device and frames_t.dtype == torch.float32
    np.testing.assert_allclose(frames_t.cpu().numpy(), frames, atol=1e-6)
    last = robot.link_names[-1]
    np.testing.assert_allclose(kin.frame(q_t[0], last).cpu().numpy(), frames[0, -1], atol=1e-6)
    with pytest.raises(KeyError, match="unknown link 'nope'; links are: "):
        kin.frame(q, "nope")


def test_real_robot_skin_and_jacobians():
    """The Panda gets a skin on every link that has collision geometry, and its Jacobians match differences."""
    robot = Robot.from_file(robot_data_file("panda_description/urdf/panda_collision.urdf"))
    skin = Skin.sample(robot, spacing=0.03)
    counts = skin.counts_by_region()
    for link in ["panda_link1", "panda_link3", "panda_link5", "panda_link7", "panda_hand"]:
        assert counts[link] > 0
    kin = Kinematics(robot, skin)
    q = robot.sample_q(2, seed=4)
    sel = skin.region_indices("panda_link7")[:5]
    _, jac = kin.jacobians(q, points=sel)
    eps = 1e-3
    for d in range(robot.dof_count):
        qp, qm = q.copy(), q.copy()
        qp[:, d] += eps
        qm[:, d] -= eps
        fd = (kin.points(qp)[:, sel] - kin.points(qm)[:, sel]) / (2 * eps)
        np.testing.assert_allclose(jac[..., d], fd, atol=2e-3)
