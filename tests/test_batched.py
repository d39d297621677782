"""Batched scene and closed loop: every env evolves like its own ``Scene``, envs are independent, the all-pairs
contact kernel matches the float64 reference, batched controllers match the single-env ones, graph replay matches
eager launches, and bad inputs are named."""

from __future__ import annotations

import importlib.util
import inspect
from pathlib import Path

import newton
import numpy as np
import pytest
import torch
import warp as wp

from mgwarp.batched import (
    BatchedLoop,
    BatchedScene,
    Plan,
    evaluate_batched,
    make_batched_controller,
    record_plan,
)
from mgwarp.control.controllers import DLSController, LearnedController
from mgwarp.control.tasks import make_task
from mgwarp.kernels.contact import launch_point_shape_contacts_all_pairs
from mgwarp.kinematics import Kinematics
from mgwarp.model import ModelConfig, build_model, save_model
from mgwarp.scene import ObjectSpec, Scene, SceneError
from tests import test_contact as tc
from tests.test_scene import _right_arm

# Envs are compared with a Scene driven by the same inputs. With the same contact kernel (contact="grid") a world of
# the batched model reproduces a single-world Scene bit for bit on CPU (measured 0.0). The all-pairs kernel sums the
# same contact forces in another order (per-MP atomics instead of per-shape sums); float32 rounding then flips an
# occasional stick/slip decision of the friction spring: measured 3.4e-5 m pose and 2.7e-3 N tactile differences
# after 29 steps of a 24 mm push on CPU. On CUDA atomics make every run differ at that level, Scene's included.
POSE_TOL = 5e-4  # [m] all-pairs (and anything on CUDA) vs Scene: 0.5 mm on a 24 mm push
TACTILE_TOL = 0.02  # [N] per MP (a pushing MP reads ~0.1-0.5 N)
EXACT_TOL = 1e-6  # [m], [N] same kernels, same device (CPU)
REST_TOL = 1e-4  # [m] as test_scene: objects nobody touches stay put
CONTROL_TOL = 1e-5  # [rad] batched vs single-env controller commands (batched BLAS / reduction order)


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


@pytest.fixture(scope="module")
def plan(robot, skin, push_path) -> Plan:
    """The push as a plan: 29 steps, the right-hand MP leading the push scored."""
    hand = skin.region_indices("right_hand")
    mp = hand[np.argmax(Kinematics(robot, skin).points(push_path[-1])[hand, 0])]
    return Plan(push_path[1:], np.full((len(push_path) - 1, 1), mp), push_path[0], _objects(), {"box": (0.5, -0.23)})


@pytest.fixture(scope="module")
def checkpoint(robot, skin, tmp_path_factory) -> Path:
    """A small untrained MorphoGuard (random weights: enough to compare two code paths)."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("batched") / "model.safetensors"
    save_model(build_model(ModelConfig(n_points=skin.n_points, n_dof=robot.dof_count, width=64, depth=2)), path)
    return path


def _needs_torch_device(device: str) -> None:
    if device != "cpu" and not torch.cuda.is_available():
        pytest.skip("torch has no CUDA here")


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
def test_defaults_match_scene():
    """Every Scene parameter exists in BatchedScene with the same default."""
    ours = inspect.signature(BatchedScene.__init__).parameters
    for name, p in inspect.signature(Scene.__init__).parameters.items():
        if name in ("self", "objects", "robot", "skin", "device"):
            continue
        assert name in ours and ours[name].default == p.default, name


def _run_batched(robot, skin, offsets, qs, device, **kw) -> list[tuple[np.ndarray, np.ndarray]]:
    scene = BatchedScene(robot, skin, _objects(), len(offsets), device, object_offsets=offsets, **kw)
    scene.reset(qs[0])
    out = []
    for q in qs[1:]:
        scene.step(wp.array(q, dtype=float, device=device))
        out.append((scene.object_poses().numpy().copy(), scene.tactile.numpy().copy()))
    scene.check()
    return out


def test_each_env_evolves_like_a_single_scene(robot, skin, push_path, device):
    """Three envs: the hand pushes the box (env 0), the same push with both objects offset (env 1), the arm held
    still (env 2). Each env's object poses and tactile readings follow a Scene with the same objects (offsets
    applied) and the same q sequence - eagerly, replayed from a captured graph, and with the hash-grid kernel.

    Independence: the envs' objects overlap in space (env 1's box is 1 cm from env 0's), which would blow them
    apart if worlds collided; env 2's objects stay at rest while the others are pushed."""
    offsets = np.array([[[0.0, 0.0], [0.0, 0.0]], [[0.01, -0.005], [0.0, 0.01]], [[0.0, 0.0], [0.0, 0.0]]])
    still = np.repeat(push_path[:1], len(push_path), axis=0)
    qs = np.stack([push_path, push_path, still], axis=1)  # (T, n_envs, n_dof)
    reference = []
    for e in range(3):
        scene = Scene(robot, skin, _shifted(_objects(), offsets[e]), device=device)
        scene.reset(qs[0, e])
        steps = [scene.step(q) for q in qs[1:, e]]
        reference.append([(np.stack([s.object_poses[n] for n in ("box", "cup")]), s.tactile) for s in steps])
    start = reference[2][0][0]
    exact = EXACT_TOL if device == "cpu" else POSE_TOL
    runs = {
        "eager": (_run_batched(robot, skin, offsets, qs, device, capture=False), POSE_TOL, TACTILE_TOL),
        "grid": (_run_batched(robot, skin, offsets, qs, device, contact="grid", capture=False), exact, exact),
    }
    eager = runs["eager"][0]
    captured = _run_batched(robot, skin, offsets, qs, device, capture=True)
    for (pose_c, tactile_c), (pose_e, tactile_e) in zip(captured, eager, strict=True):
        np.testing.assert_allclose(pose_c, pose_e, atol=exact, err_msg="graph replay vs eager")
        np.testing.assert_allclose(tactile_c, tactile_e, atol=TACTILE_TOL if device != "cpu" else EXACT_TOL)
    for label, (out, pose_tol, tactile_tol) in runs.items():
        for e in range(3):
            for t, ((pose, tactile), (ref_pose, ref_tactile)) in enumerate(zip(out, reference[e], strict=True)):
                np.testing.assert_allclose(pose[e], ref_pose, atol=pose_tol, err_msg=f"{label}, env {e}, step {t}")
                np.testing.assert_allclose(tactile[e], ref_tactile, atol=tactile_tol, err_msg=f"{label}, env {e}")
    final_pose, final_tactile = eager[-1]
    assert final_pose[0, 0, 0] - 0.46 > 0.015 and final_pose[1, 0, 0] - 0.47 > 0.005, "envs 0 and 1 pushed the box"
    assert final_tactile[:2].sum() > 1.0
    np.testing.assert_allclose(final_pose[2, :, :3], start[:, :3], atol=REST_TOL)
    assert np.all(np.stack([tactile for _, tactile in eager])[:, 2] == 0.0), "env 2's MPs never touch anything"


def test_scene_settings_carry_over_to_the_batched_scene(robot, skin, push_path, device):
    """Newton's collision once per control step, two substeps and a solver option: one env of BatchedScene
    (replayed on CUDA) follows a Scene with the same settings through the push. The two sum the MP forces in
    another order (all-pairs vs hash grid), to which the box's yaw at first contact is sensitive, so the bounds are
    looser than POSE_TOL."""
    settings = {"substeps": 2, "collide_every": 2, "solver_options": {"warn_constraint_overflow": False}}
    scene = Scene(robot, skin, _objects(), device=device, **settings)
    scene.reset(push_path[0])
    reference = [np.stack([scene.step(q).object_poses[n] for n in ("box", "cup")]) for q in push_path[1:]]
    qs = push_path[:, None, :]
    out = _run_batched(robot, skin, np.zeros((1, 2, 2)), qs, device, **settings)
    for t, ((pose, _), ref) in enumerate(zip(out, reference, strict=True)):  # measured <= 0.7 mm, 1.5e-3
        np.testing.assert_allclose(pose[0][:, :3], ref[:, :3], atol=2 * POSE_TOL, err_msg=f"position, step {t}")
        np.testing.assert_allclose(pose[0][:, 3:], ref[:, 3:], atol=5e-3, err_msg=f"orientation, step {t}")
    assert reference[-1][0, 0] - reference[0][0, 0] > 0.015, "the hand pushed the box"


def test_inputs_and_guard(robot, skin, push_path, device):
    """Warp / torch / numpy commands give the same step; wrong shapes, devices and NaN resets are named; a NaN
    command and an exploding object are reported by check() with their env (like Scene's guard)."""
    crate = ObjectSpec("crate", "box", (0.08, 0.08, 0.1), (0.46, -0.23), mass=0.2)
    scene = BatchedScene(robot, skin, [crate], 2, device, contact_stiffness=1e5)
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
        BatchedScene(robot, skin, [crate], 1, device, contact="octree")
    with pytest.raises(ValueError, match="cannot be captured"):
        BatchedScene(robot, skin, [crate], 1, device, contact="grid", capture=True)
    with pytest.raises(ValueError, match="n_envs"):
        BatchedScene(robot, skin, [crate], 0, device)

    scene.reset(q)
    bad = q.copy()
    bad[1, 3] = np.nan
    scene.step(bad)  # no host check here ...
    scene.step(q)
    with pytest.raises(SceneError, match="env 1: a robot command q_next was non-finite"):
        scene.check()  # ... the guard names the env, even after a good step
    np.testing.assert_allclose(scene.object_poses().numpy()[1], scene.object_poses().numpy()[0], atol=REST_TOL)

    scene.reset(q)
    far = q.copy()
    q_from, q_to = _right_arm(robot, 0.15, -1.75, 0.03), _right_arm(robot, -0.45, -1.05, -0.07)
    far[1] = q_from + 100 / 179 * (q_to - q_from)  # one jump of the hand 3.5 cm into the crate, far too stiff
    scene.step(far)
    with pytest.raises(SceneError, match="env 1: object 'crate'.*speed"):
        scene.check()

    scene.reset(q)
    joint_q = scene.state.joint_q.numpy()
    joint_q[scene._object_q_start[1, 0]] = np.nan  # env 1's crate, what Steel integrates
    scene.state.joint_q.assign(joint_q)
    scene.step(q)
    with pytest.raises(SceneError, match="env 1: object 'crate'.*non-finite"):
        scene.check()


# batched control --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["dls", "learned"])
def test_batched_controllers_match_single_env(robot, skin, checkpoint, device, name):
    """One batched command equals the single-env controller's command for every env."""
    _needs_torch_device(device)
    kin = Kinematics(robot, skin)
    rng = np.random.default_rng(0)
    q = robot.sample_q(4, seed=1, margin=0.3)
    goal = np.clip(q + rng.normal(0.0, 0.1, q.shape), *robot.joint_limits.T).astype(np.float32)
    m0, mg = kin.points(q), kin.points(goal)
    single = DLSController(robot, skin) if name == "dls" else LearnedController(robot, skin, checkpoint)
    expected = np.stack([single.command(q[e], m0[e], mg[e]) for e in range(4)])
    batched = make_batched_controller(name, robot, skin, 4, device, checkpoint=checkpoint)
    out = wp.zeros((4, robot.dof_count), dtype=float, device=device)
    wp_points = [wp.array(m, dtype=wp.vec3, device=device) for m in (m0, mg)]
    batched.command(wp.array(q, dtype=float, device=device), *wp_points, out)
    np.testing.assert_allclose(out.numpy(), expected, atol=CONTROL_TOL)
    assert np.abs(expected - q).max() > 1e-3, "the commands move the arm"


def _single_loop(robot, skin, plan: Plan, controller):
    """The plan tracked by a single-env controller in a Scene, as tasks.run_task scores it."""
    kin = Kinematics(robot, skin)
    scene = Scene(robot, skin, plan.objects)
    scene.reset(plan.q0)
    q, errors = plan.q0.copy(), []
    for t, q_plan in enumerate(plan.q):
        mg = kin.points(q_plan)
        q_next = controller.command(q, kin.points(q), mg)
        scene.step(q_next)
        achieved = kin.points(q_next)
        errors.append([np.linalg.norm(achieved[mp] - mg[mp]) if mp >= 0 else np.nan for mp in plan.contact_mp[t]])
        q = q_next
    return np.array(errors), scene.object_poses()


@pytest.mark.parametrize("name", ["dls", "learned"])
def test_evaluate_batched_replays_a_plan(robot, skin, plan, checkpoint, device, name):
    """Env 0 (nominal) reproduces the single-env closed loop (contact-point errors, final object error); perturbed
    envs differ; per-env and summary statistics are consistent; the loop is captured by default (dls on the CPU
    too, learned only on CUDA) and on the CPU the captured dls loop equals eager."""
    _needs_torch_device(device)
    single = DLSController(robot, skin) if name == "dls" else LearnedController(robot, skin, checkpoint)
    errors, final = _single_loop(robot, skin, plan, single)
    kw = dict(n_envs=3, device=device, checkpoint=checkpoint, q0_std=0.02, object_offset_std=0.005, seed=1)
    result = evaluate_batched(robot, skin, plan, name, **kw)
    T = len(plan.q)
    assert result.contact_error.shape == (T, 3, 1)
    # dls: the same float32 IK as DLSController (measured equal on CPU); learned: batched vs one-sample forwards
    dls_tol = 1e-6 if device == "cpu" else 1e-5
    np.testing.assert_allclose(result.contact_error[:, 0], errors, atol=POSE_TOL if name == "learned" else dls_tol)
    ref_final = 1e3 * np.linalg.norm(final["box"][:2] - np.asarray(plan.object_targets["box"]))
    assert result.per_env["object_final_error_mm"][0, 0] == pytest.approx(ref_final, abs=1e3 * POSE_TOL)
    assert not np.allclose(result.contact_error[:, 1], result.contact_error[:, 0])
    s = result.summary
    assert s["n_envs"] == 3 and s["steps"] == T and s["objects"] == ["box"] and s["controller"] == name
    for stats in (s["contact_error_mm"], s["env_contact_error_max_mm"], s["object_final_error_mm"]["box"]):
        assert stats["median"] <= stats["p95"] <= stats["max"]
    assert s["contact_error_mm"]["max"] == pytest.approx(np.nanmax(result.per_env["contact_error_max_mm"]))
    assert result.per_env["success"].shape == (3,) and 0.0 <= s["success_rate"] <= 1.0
    assert s["captured"] == (name == "dls" or device != "cpu")
    if name == "dls" and device == "cpu":
        eager = evaluate_batched(robot, skin, plan, name, capture=False, **kw)
        np.testing.assert_array_equal(eager.contact_error, result.contact_error)
        assert not eager.summary["captured"]


def test_loop_rejects_a_capturing_scene_and_mismatched_controllers(robot, skin, plan):
    scene = BatchedScene(robot, skin, plan.objects, 2, capture=False)
    with pytest.raises(ValueError, match="same n_envs"):
        BatchedLoop(scene, make_batched_controller("dls", robot, skin, 3), plan)
    with pytest.raises(ValueError, match="unknown batched controller"):
        make_batched_controller("pid", robot, skin, 2)
    with pytest.raises(ValueError, match="checkpoint"):
        make_batched_controller("learned", robot, skin, 2)


def test_captured_command_equals_eager(robot, skin, plan, device):
    """``capture_launches(loop.command)`` replays the controller's share of a step: the same command as eager
    (bit-equal on CPU; on CUDA the JᵀJ atomics add in a varying order), the scene (q, plan step) untouched."""
    scene = BatchedScene(robot, skin, plan.objects, 2, device, capture=False)
    loop = BatchedLoop(scene, make_batched_controller("dls", robot, skin, 2, device), plan, capture=False)
    loop.reset(plan.q0 + np.float32(0.01))
    loop.command()
    eager = scene.command.numpy().copy()
    q_before = scene.q.numpy().copy()
    replay = loop.capture_launches(loop.command)
    scene.command.zero_()
    replay()
    np.testing.assert_allclose(scene.command.numpy(), eager, rtol=0, atol=0 if device == "cpu" else 1e-5)
    assert not np.allclose(eager, q_before), "the command moves the robot"
    np.testing.assert_array_equal(scene.q.numpy(), q_before)
    assert loop.step_index == 0


def test_evaluate_batched_needs_one_env_or_more(robot, skin):
    with pytest.raises(ValueError, match="n_envs must be an int >= 1, got 0"):
        evaluate_batched(robot, skin, None, n_envs=0)


def test_record_plan(robot, skin):
    """A few planner steps of the sequential task: one configuration per step, contact slots, spec untouched."""
    spec = make_task("sequential", robot)
    plan = record_plan(spec, robot, skin, max_steps=4)
    assert plan.q.shape == (4, robot.dof_count) and np.all(np.isfinite(plan.q))
    assert plan.contact_mp.shape[0] == 4 and np.all(plan.contact_mp == -1), "approaching: nothing scored yet"
    assert plan.object_targets == {"box_a": (0.30, 0.08), "cylinder_b": (0.44, 0.04)}
    assert plan.reference["steps"] == 4
    assert all(p.phase == "approach" and p.contact_mp == -1 for stage in spec.stages for p in stage)
    np.testing.assert_array_equal(plan.q0, spec.q0)


def test_plan_files_round_trip_and_bad_files_are_named(robot, plan, tmp_path):
    path = plan.save(tmp_path / "plan.npz")
    back = Plan.load(path, robot.dof_count)
    np.testing.assert_array_equal(back.q, plan.q)
    np.testing.assert_array_equal(back.contact_mp, plan.contact_mp)
    np.testing.assert_array_equal(back.q0, plan.q0)
    assert back.objects == plan.objects and back.object_targets == plan.object_targets
    n = robot.dof_count
    with pytest.raises(ValueError, match=f"is for {n} joints, the robot has {n + 1}"):
        Plan.load(path, n + 1)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="bad.npz is not a readable mgwarp plan"):
        Plan.load(bad)
    np.savez(bad, q=plan.q)
    with pytest.raises(ValueError, match="bad.npz is not a readable mgwarp plan"):
        Plan.load(bad)
    with pytest.raises(ValueError, match="missing.npz does not exist"):
        Plan.load(tmp_path / "missing.npz")


def test_bench_control_runs(device):
    path = Path(__file__).resolve().parents[1] / "tools" / "bench_control.py"
    spec = importlib.util.spec_from_file_location("bench_control", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    rows = bench.run(device, [1, 2], steps=2, warmup=1, spacing=0.05)
    assert [(r["envs"], r["mode"]) for r in rows] == [(1, "eager"), (1, "captured"), (2, "eager"), (2, "captured")]
    assert all(
        r["steps_per_s"] > 0 and r["env_steps_per_s"] == pytest.approx(r["envs"] * r["steps_per_s"]) for r in rows
    )
    assert rows[0]["launches_per_step"] > 10
    assert all(r["controller_steps_per_s"] > r["steps_per_s"] for r in rows), "the controller is part of a step"
    table = bench.format_table(rows)
    assert "| dls | 2 |" in table and "captured steps/s" in table and "controller alone" in table


def test_bench_control_kernel_breakdown(device):
    path = Path(__file__).resolve().parents[1] / "tools" / "bench_control.py"
    spec = importlib.util.spec_from_file_location("bench_control", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    (row,) = bench.run(device, [1], steps=2, warmup=1, spacing=0.05, modes=("eager",), kernel_steps=3)
    kernels = row["kernels"]
    names = [k["name"] for k in kernels]
    assert any("solve_damped_step" in n for n in names) and any("assemble_normal_equations" in n for n in names)
    assert sum(k["share"] for k in kernels) == pytest.approx(1.0)
    assert [k["ms_per_step"] for k in kernels] == sorted((k["ms_per_step"] for k in kernels), reverse=True)
    launches = sum(k["calls_per_step"] for k in kernels)
    if wp.get_device(device).is_cuda:
        assert launches >= row["launches_per_step"]  # memcpy and memset are timed too
    else:
        assert launches == pytest.approx(row["launches_per_step"])
    assert kernels[0]["name"] in bench.format_kernels(row)


def test_bench_control_scene_settings_side_by_side(capsys):
    """Several substep counts, collision once per step and a solver option from the command line: one row each,
    labelled in the table; fewer launches with fewer substeps and with one collision pass."""
    path = Path(__file__).resolve().parents[1] / "tools" / "bench_control.py"
    spec = importlib.util.spec_from_file_location("bench_control", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    common = ["--device", "cpu", "--envs", "1", "--steps", "2", "--warmup", "1", "--spacing", "0.05"]
    common += ["--modes", "eager"]
    assert bench.main([*common, "--substeps", "3", "2", "--solver-option", "warn_constraint_overflow=false"]) == 0
    out = capsys.readouterr().out
    assert "| steel, 3 substeps, warn_constraint_overflow=False | dls | 1 |" in out
    assert "| steel, 2 substeps, warn_constraint_overflow=False | dls | 1 |" in out
    every = bench.run("cpu", [1], steps=2, warmup=1, spacing=0.05, modes=("eager",), substeps=[3, 2])
    once = bench.run("cpu", [1], steps=2, warmup=1, spacing=0.05, modes=("eager",), substeps=3, collide="step")
    assert every[0]["launches_per_step"] > every[1]["launches_per_step"] > 0
    assert once[0]["launches_per_step"] < every[0]["launches_per_step"] and once[0]["collide"] == "step"
    with pytest.raises(SystemExit):
        bench.main([*common, "--solver-option", "no_equals_sign"])
    with pytest.raises(ValueError, match="SolverSteel has no option"):
        bench.run("cpu", [1], steps=1, warmup=0, spacing=0.05, modes=("eager",), solver_options={"bogus": 1})
