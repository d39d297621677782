"""Scenes of many worlds: every world evolves like a scene of that world alone, worlds are independent, the
all-pairs contact kernel matches the float64 reference, graph replay matches eager launches, and bad inputs are
named."""

from __future__ import annotations

import newton
import numpy as np
import pytest
import torch
import warp as wp

from mgwarp.kernels.contact import launch_point_shape_contacts_all_pairs
from mgwarp.sim import ObjectSpec, Scene, SceneConfig, SceneError
from tests import test_contact as tc
from tests.test_scene import _right_arm

# Worlds are compared with a one-world Scene driven by the same inputs with the hash-grid contact kernel. With the
# same kernel (contact="grid") a world of a many-world Scene reproduces it bit for bit on CPU (measured 0.0). The
# all-pairs kernel sums the same contact forces in another order (per-MP atomics instead of per-shape sums); float32
# rounding then flips an occasional stick/slip decision of the friction spring: measured 3.4e-5 m pose and 2.7e-3 N
# tactile differences after 29 steps of a 24 mm push on CPU. On CUDA atomics make every run differ at that level.
POSE_TOL = 5e-4  # [m] all-pairs (and anything on CUDA) vs Scene: 0.5 mm on a 24 mm push
TACTILE_TOL = 0.02  # [N] per MP (a pushing MP reads ~0.1-0.5 N)
EXACT_TOL = 1e-6  # [m], [N] same kernels, same device (CPU)
REST_TOL = 1e-4  # [m] as test_scene: objects nobody touches stay put


@pytest.fixture(scope="module")
def push_path(robot) -> np.ndarray:
    """``test_scene``'s reach of the right hand through a box at (0.46, -0.23), from just before first contact:
    ``(30, n_dof)``, about 1 mm of hand motion per step."""
    q_from, q_to = _right_arm(robot, 0.15, -1.75, 0.03), _right_arm(robot, -0.45, -1.05, -0.07)
    return (q_from + np.linspace(0, 1, 180)[50:80, None] * (q_to - q_from)).astype(np.float32)


def _objects() -> list[ObjectSpec]:
    return [
        ObjectSpec("box", "box", (0.08, 0.08, 0.1), (0.46, -0.23)),
        ObjectSpec("cup", "cylinder", (0.03, 0.1), (0.40, 0.2), mass=0.3),
    ]


def _shifted(objects: list[ObjectSpec], offsets: np.ndarray) -> list[ObjectSpec]:
    return [
        ObjectSpec(o.name, o.kind, o.size, (o.position[0] + dx, o.position[1] + dy), o.yaw, o.mass, o.friction)
        for o, (dx, dy) in zip(objects, offsets, strict=True)
    ]


# the all-pairs contact kernel -------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_all_pairs_contacts_match_brute_force(device, seed):
    """``test_contact``'s cases (rotated shapes, COM offsets, a compound body, a static shape, two worlds, points
    on/inside/outside) through the all-pairs kernel: the float64 all-pairs reference at test_contact's tolerances,
    and the hash-grid kernel's outputs."""
    model, points, velocities, n, contact_shape, body_q, body_qd, anchor_step, anchor_local = tc._case(device, seed)
    n_worlds = contact_shape.shape[0]
    tactile = wp.full((n_worlds, n), 0.25, dtype=float, device=device)  # outputs accumulate
    depth = wp.zeros((n_worlds, n), dtype=float, device=device)
    wrench = wp.zeros((n_worlds, contact_shape.shape[1]), dtype=wp.spatial_vector, device=device)
    body_f = wp.full(model.body_count, wp.spatial_vector(1.0, 2.0, 3.0, 4.0, 5.0, 6.0), device=device)
    a_step = wp.array(anchor_step, dtype=int, device=device)
    a_local = wp.array(anchor_local, dtype=wp.vec3, device=device)
    launch_point_shape_contacts_all_pairs(
        wp.array(points.reshape(n_worlds, n, 3), dtype=wp.vec3, device=device),
        wp.array(velocities.reshape(n_worlds, n, 3), dtype=wp.vec3, device=device),
        tc.RADIUS,
        wp.array(contact_shape, dtype=int, device=device),
        model.shape_type,
        model.shape_scale,
        model.shape_transform,
        model.shape_body,
        model.shape_material_mu,
        wp.array(body_q, dtype=wp.transform, device=device),
        wp.array(body_qd, dtype=wp.spatial_vector, device=device),
        model.body_com,
        tc.KE,
        tc.KD,
        tc.KF,
        wp.array([tc.STEP], dtype=int, device=device),
        tc.WEIGHT,
        a_step,
        a_local,
        tactile,
        depth,
        wrench,
        body_f,
    )
    ref_t, ref_d, ref_w, ref_f, ref_anchor = tc._reference(
        points, velocities.astype(np.float64), n, contact_shape, model, body_q, body_qd, anchor_step, anchor_local
    )
    assert len(ref_anchor) > 100
    np.testing.assert_allclose(depth.numpy(), ref_d, atol=tc.DEPTH_TOL)
    np.testing.assert_allclose(tactile.numpy() - 0.25, ref_t, atol=tc.FORCE_TOL)
    np.testing.assert_allclose(wrench.numpy()[..., :3], ref_w[..., :3], atol=tc.SUM_TOL)
    np.testing.assert_allclose(wrench.numpy()[..., 3:], ref_w[..., 3:], atol=tc.TORQUE_TOL)
    f = body_f.numpy() - np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    np.testing.assert_allclose(f[:, :3], ref_f[:, :3], atol=tc.SUM_TOL)
    np.testing.assert_allclose(f[:, 3:], ref_f[:, 3:], atol=tc.TORQUE_TOL)
    written = np.argwhere(a_step.numpy() == tc.STEP)
    assert {tuple(x) for x in written} == set(ref_anchor), "anchors written for exactly the touching pairs"
    for w, k, j in written:
        np.testing.assert_allclose(a_local.numpy()[w, k, j], ref_anchor[(w, k, j)], atol=tc.DEPTH_TOL)
    grid = tc._launch(device, model, points, velocities, n, contact_shape, body_q, body_qd, anchor_step, anchor_local)
    np.testing.assert_allclose(tactile.numpy() - 0.25, grid[0], atol=tc.FORCE_TOL)
    np.testing.assert_array_equal(a_step.numpy(), grid[4])


def test_all_pairs_contacts_ignore_non_finite_points(device):
    """A NaN MP (a NaN command) touches nothing and leaves the body's force finite; its neighbour still pushes."""
    b = newton.ModelBuilder()
    body = b.add_body(xform=wp.transform_identity())
    b.add_shape_box(body, hx=0.05, hy=0.05, hz=0.05)
    model = b.finalize(device=device)
    points = wp.array([[[0.0, 0.0, 0.055], [np.nan, 0.0, 0.055]]], dtype=wp.vec3, device=device)
    body_f = wp.zeros(1, dtype=wp.spatial_vector, device=device)
    tactile = wp.zeros((1, 2), dtype=float, device=device)
    launch_point_shape_contacts_all_pairs(
        points,
        wp.zeros((1, 2), dtype=wp.vec3, device=device),
        0.01,
        wp.array([[0]], dtype=int, device=device),
        model.shape_type,
        model.shape_scale,
        model.shape_transform,
        model.shape_body,
        model.shape_material_mu,
        model.body_q,
        model.body_qd,
        model.body_com,
        1000.0,
        0.0,
        1000.0,
        wp.ones(1, dtype=int, device=device),
        1.0,
        wp.zeros((1, 1, 2), dtype=int, device=device),
        wp.zeros((1, 1, 2), dtype=wp.vec3, device=device),
        tactile,
        wp.zeros((1, 2), dtype=float, device=device),
        wp.zeros((1, 1), dtype=wp.spatial_vector, device=device),
        body_f,
    )
    np.testing.assert_allclose(tactile.numpy(), [[5.0, 0.0]], atol=1e-4)  # ke * 5 mm
    np.testing.assert_allclose(body_f.numpy()[0, :3], [0.0, 0.0, -5.0], atol=1e-4)


# the batched scene ------------------------------------------------------------------------------------------------
def _run_worlds(robot, skin, offsets, qs, device, capture=None, **kw) -> list[tuple[np.ndarray, np.ndarray]]:
    scene = Scene(
        robot, skin, _objects(), len(offsets), SceneConfig(**kw), device, object_offsets=offsets, capture=capture
    )
    scene.reset(qs[0])
    out = []
    for q in qs[1:]:
        scene.step(wp.array(q, dtype=float, device=device))
        out.append((scene.object_poses().numpy().copy(), scene.tactile.numpy().copy()))
    scene.check()
    return out


def _alone(robot, skin, objects, qs, device, **kw) -> list:
    """A one-world Scene (hash-grid contacts) driven by ``qs``: ``StepInfo`` per step after the first."""
    scene = Scene(robot, skin, objects, 1, SceneConfig(contact="grid", **kw), device)
    scene.reset(qs[0])
    out = []
    for q in qs[1:]:
        scene.step(q[None])
        out.append(scene.info(0))
    scene.check()
    return out


def test_each_world_evolves_like_a_scene_of_it_alone(robot, skin, push_path, device):
    """Three worlds: the hand pushes the box (world 0), the same push with both objects offset (world 1), the arm
    held still (world 2). Each world's object poses and tactile readings follow a one-world Scene with the same
    objects (offsets applied) and the same q sequence - eagerly, replayed from a captured graph, and with the
    hash-grid kernel.

    Independence: the worlds' objects overlap in space (world 1's box is 1 cm from world 0's), which would blow
    them apart if worlds collided; world 2's objects stay at rest while the others are pushed."""
    offsets = np.array([[[0.0, 0.0], [0.0, 0.0]], [[0.01, -0.005], [0.0, 0.01]], [[0.0, 0.0], [0.0, 0.0]]])
    still = np.repeat(push_path[:1], len(push_path), axis=0)
    qs = np.stack([push_path, push_path, still], axis=1)  # (T, n_worlds, n_dof)
    reference = []
    for e in range(3):
        steps = _alone(robot, skin, _shifted(_objects(), offsets[e]), qs[:, e], device)
        reference.append([(np.stack([s.object_poses[n] for n in ("box", "cup")]), s.tactile) for s in steps])
    start = reference[2][0][0]
    exact = EXACT_TOL if device == "cpu" else POSE_TOL
    runs = {
        "eager": (_run_worlds(robot, skin, offsets, qs, device, capture=False), POSE_TOL, TACTILE_TOL),
        "grid": (_run_worlds(robot, skin, offsets, qs, device, contact="grid", capture=False), exact, exact),
    }
    eager = runs["eager"][0]
    captured = _run_worlds(robot, skin, offsets, qs, device, capture=True)
    for (pose_c, tactile_c), (pose_e, tactile_e) in zip(captured, eager, strict=True):
        np.testing.assert_allclose(pose_c, pose_e, atol=exact, err_msg="graph replay vs eager")
        np.testing.assert_allclose(tactile_c, tactile_e, atol=TACTILE_TOL if device != "cpu" else EXACT_TOL)
    for label, (out, pose_tol, tactile_tol) in runs.items():
        for e in range(3):
            for t, ((pose, tactile), (ref_pose, ref_tactile)) in enumerate(zip(out, reference[e], strict=True)):
                np.testing.assert_allclose(pose[e], ref_pose, atol=pose_tol, err_msg=f"{label}, world {e}, step {t}")
                np.testing.assert_allclose(tactile[e], ref_tactile, atol=tactile_tol, err_msg=f"{label}, world {e}")
    final_pose, final_tactile = eager[-1]
    assert final_pose[0, 0, 0] - 0.46 > 0.015 and final_pose[1, 0, 0] - 0.47 > 0.005, "worlds 0 and 1 pushed the box"
    assert final_tactile[:2].sum() > 1.0
    np.testing.assert_allclose(final_pose[2, :, :3], start[:, :3], atol=REST_TOL)
    assert np.all(np.stack([tactile for _, tactile in eager])[:, 2] == 0.0), "world 2's MPs never touch anything"


def test_scene_settings_hold_in_every_world(robot, skin, push_path, device):
    """Newton's collision once per control step, two substeps and a solver option: a world of an all-pairs Scene
    (replayed on CUDA) follows a hash-grid Scene with the same settings through the push. The two sum the MP forces
    in another order, to which the box's yaw at first contact is sensitive, so the bounds are looser than
    POSE_TOL."""
    settings = {"substeps": 2, "collide_every": 2, "solver_options": {"warn_constraint_overflow": False}}
    steps = _alone(robot, skin, _objects(), push_path, device, **settings)
    reference = [np.stack([s.object_poses[n] for n in ("box", "cup")]) for s in steps]
    qs = push_path[:, None, :]
    out = _run_worlds(robot, skin, np.zeros((1, 2, 2)), qs, device, **settings)
    for t, ((pose, _), ref) in enumerate(zip(out, reference, strict=True)):  # measured <= 0.7 mm, 1.5e-3
        np.testing.assert_allclose(pose[0][:, :3], ref[:, :3], atol=2 * POSE_TOL, err_msg=f"position, step {t}")
        np.testing.assert_allclose(pose[0][:, 3:], ref[:, 3:], atol=5e-3, err_msg=f"orientation, step {t}")
    assert reference[-1][0, 0] - reference[0][0, 0] > 0.015, "the hand pushed the box"


def test_inputs_and_guard(robot, skin, push_path, device):
    """Warp / torch / numpy commands give the same step; wrong shapes, devices and NaN resets are named; a NaN
    command and an exploding object are reported by check() with their world."""
    crate = ObjectSpec("crate", "box", (0.08, 0.08, 0.1), (0.46, -0.23), mass=0.2)
    scene = Scene(robot, skin, [crate], 2, SceneConfig(contact_stiffness=1e5), device)
    q = np.stack([push_path[0], push_path[0]])
    poses = []
    inputs = [q, wp.array(q, dtype=float, device=device)]
    if device == "cpu" or torch.cuda.is_available():
        inputs.append(torch.as_tensor(q, device=wp.device_to_torch(device)))
    for x in inputs:
        scene.reset(q)
        scene.step(x)
        poses.append(scene.object_poses().numpy().copy())
    for p in poses[1:]:
        np.testing.assert_allclose(p, poses[0], atol=EXACT_TOL)
    with pytest.raises(ValueError, match=r"q_next must have shape \(2, 14\)"):
        scene.step(wp.zeros((3, robot.dof_count), dtype=float, device=device))
    with pytest.raises(ValueError, match="float32"):
        scene.step(wp.zeros((2, robot.dof_count), dtype=wp.float64, device=device))
    if device != "cpu":
        with pytest.raises(ValueError, match="q_next must be"):
            scene.step(wp.zeros((2, robot.dof_count), dtype=float, device="cpu"))
    with pytest.raises(ValueError, match="finite"):
        scene.reset(np.full(robot.dof_count, np.nan))
    with pytest.raises(ValueError, match="object_offsets"):
        scene.set_object_offsets(np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="unknown contact"):
        SceneConfig(contact="octree")
    with pytest.raises(ValueError, match="cannot be captured"):
        Scene(robot, skin, [crate], 1, SceneConfig(contact="grid"), device, capture=True)
    with pytest.raises(ValueError, match="n_worlds"):
        Scene(robot, skin, [crate], 0, device=device)

    scene.reset(q)
    bad = q.copy()
    bad[1, 3] = np.nan
    scene.step(bad)  # no host check here ...
    scene.step(q)
    with pytest.raises(SceneError, match="world 1: a robot command q_next was non-finite"):
        scene.check()  # ... the guard names the env, even after a good step
    np.testing.assert_allclose(scene.object_poses().numpy()[1], scene.object_poses().numpy()[0], atol=REST_TOL)

    scene.reset(q)
    far = q.copy()
    q_from, q_to = _right_arm(robot, 0.15, -1.75, 0.03), _right_arm(robot, -0.45, -1.05, -0.07)
    far[1] = q_from + 100 / 179 * (q_to - q_from)  # one jump of the hand 3.5 cm into the crate, far too stiff
    scene.step(far)
    with pytest.raises(SceneError, match="world 1: object 'crate'.*speed"):
        scene.check()

    scene.reset(q)
    joint_q = scene.state.joint_q.numpy()
    joint_q[scene._object_q_start[1, 0]] = np.nan  # world 1's crate, what Steel integrates
    scene.state.joint_q.assign(joint_q)
    scene.step(q)
    with pytest.raises(SceneError, match="world 1: object 'crate'.*non-finite"):
        scene.check()


def test_yaw_offsets_turn_each_worlds_objects(robot, skin, device):
    """``object_offsets`` with a yaw column: world 1's box starts turned by the offset about its own centre."""
    box = ObjectSpec("box", "box", (0.08, 0.06, 0.1), (0.45, 0.0), yaw=0.2)
    offsets = np.array([[[0.0, 0.0, 0.0]], [[0.01, -0.02, 0.3]]])
    scene = Scene(robot, skin, [box], 2, device=device, object_offsets=offsets)
    poses = scene.object_poses().numpy()
    np.testing.assert_allclose(poses[:, 0, :2], [[0.45, 0.0], [0.46, -0.02]], atol=1e-6)
    yaw = 2 * np.arctan2(poses[:, 0, 5], poses[:, 0, 6])
    np.testing.assert_allclose(yaw, [0.2, 0.5], atol=1e-6)
    with pytest.raises(ValueError, match="object_offsets"):
        scene.set_object_offsets(np.zeros((2, 1, 4)))
