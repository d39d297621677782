"""Scene physics: pushing and friction, resting objects, penetration, the explosion guard, reach and speed."""

from __future__ import annotations

import numpy as np
import pytest

from mgwarp.kinematics import Kinematics
from mgwarp.sim import ObjectSpec, SceneConfig, SceneError
from mgwarp.sim import Scene as _Scene
from mgwarp.sim.config import DEFAULT_SOLVER_ITERATIONS

G = 9.81  # [m/s^2]
PUSH_SPEED = 0.1  # [m/s]
PENETRATION_TOL = 0.002  # [m] max MP penetration in a steady push at the default stiffness (measured 0.5-1.2 mm)
SLIP_TOL = (
    1.7e-5  # [m] under a held push of 0.9 mu m g a box moves 1.3 um (default) to 13 um (2 substeps); 1.1: 22-39 um
)
REST_TOL = 1e-4  # [m] drift of resting objects over 2 s (measured < 1e-5 m)


def _yaw(quat: np.ndarray) -> float:
    x, y, z, w = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _plate(center: np.ndarray, normal: np.ndarray, spacing: float = 0.02) -> np.ndarray:
    """A 3 x 3 MP plate (9, 3) centred at ``center``, perpendicular to the horizontal unit ``normal``."""
    side = np.array([-normal[1], normal[0], 0.0])
    a, b = np.meshgrid([-spacing, 0.0, spacing], [-spacing, 0.0, spacing])
    return center + a.reshape(-1, 1) * side + b.reshape(-1, 1) * np.array([0.0, 0.0, 1.0])


def _right_arm(robot, shoulder_pitch: float, elbow: float, wrist_pitch: float) -> np.ndarray:
    q = robot.neutral_q()
    for name, value in (
        ("right_shoulder_pitch", shoulder_pitch),
        ("right_elbow", elbow),
        ("right_wrist_pitch", wrist_pitch),
    ):
        q[robot.joint_names.index(name)] = value
    return q


class Scene:
    """World 0 of an ``mgwarp.sim.Scene`` with host-side steps: ``step``/``step_points`` return its ``StepInfo``
    after ``check`` (the physics tests read every step); ``settings`` are ``SceneConfig`` fields."""

    def __init__(self, robot, skin, objects, **settings):
        self.scene = _Scene(robot, skin, objects, config=SceneConfig(**settings))
        self.config = self.scene.config

    def __getattr__(self, name):
        return getattr(self.scene, name)

    @property
    def table_height(self):
        return self.config.table_height

    @property
    def contact_stiffness(self):
        return self.config.contact_stiffness

    def step(self, q):
        q = np.asarray(q, dtype=np.float32)
        if q.shape != (self.robot.dof_count,):
            raise ValueError(f"q must have shape ({self.robot.dof_count},), got {q.shape}")
        self.scene.step(q[None])
        self.scene.check()
        return self.scene.info(0)

    def step_points(self, points):
        self.scene.step_points(points)
        return self.scene.info(0)

    def object_poses(self):
        return self.scene.info(0).object_poses

    def mp_positions(self):
        return self.scene.mp_positions().numpy()[0].copy()

    @property
    def q(self):
        return self.scene.q.numpy()[0]

    @property
    def tactile(self):
        return self.scene.tactile.numpy()[0]


#: Scene settings the physics tests hold for: the defaults, Newton's collision pass once per control step, and
#: two substeps per control step (sim_dt = 5 ms, the 1-env speed setting of BENCHMARKS.md).
SETTINGS = {"default": {}, "collide_once": {"collide_every": 5}, "two_substeps": {"substeps": 2}}


@pytest.mark.parametrize("settings", SETTINGS.values(), ids=SETTINGS.keys())
def test_objects_rest_on_table(robot, skin, settings):
    """A yawed box and a cylinder left on the table for 2 s do not drift, sink or turn; no MP touches anything."""
    objects = [
        ObjectSpec("box", "box", (0.08, 0.06, 0.1), (0.45, 0.2), yaw=0.4),
        ObjectSpec("cylinder", "cylinder", (0.035, 0.08), (0.42, -0.2), mass=0.3),
    ]
    scene = Scene(robot, skin, objects, **settings)
    start = scene.object_poses()
    assert start["box"][2] == pytest.approx(scene.table_height + 0.05, abs=1e-6)
    q = robot.neutral_q()
    for _ in range(200):
        info = scene.step(q)
    for name, pose in scene.object_poses().items():
        np.testing.assert_allclose(pose[:3], start[name][:3], atol=REST_TOL, err_msg=name)
        assert abs(np.dot(pose[3:], start[name][3:])) > 1 - 1e-6, name
    assert not info.contact.any() and np.all(info.tactile == 0)
    assert info.time == pytest.approx(2.0)


@pytest.mark.parametrize("settings", SETTINGS.values(), ids=SETTINGS.keys())
def test_push_moves_object_and_friction_stops_it(robot, skin, settings):
    """A moving MP plate pushes a yawed box along the push direction; the skin feels the sliding friction
    (mu m g); MP penetration stays below PENETRATION_TOL; once the plate retreats, friction stops the box."""
    yaw, mass = 0.5, 0.5
    box = ObjectSpec("box", "box", (0.08, 0.08, 0.1), (0.42, 0.05), yaw=yaw, mass=mass, friction=0.6)
    scene = Scene(robot, skin, [box], table_friction=0.4, **settings)
    d = np.array([np.cos(yaw), np.sin(yaw), 0.0])  # normal of the box's back face, pointing forward
    start = scene.object_poses()["box"]
    center = start[:3] - d * (0.04 + scene.mp_radius + 0.01)  # 1 cm gap
    plate = np.arange(9)
    points = scene.mp_positions()
    points[plate] = _plate(center, d)
    scene.step_points(points)
    tactile, penetration = [], 0.0
    steps = int(0.09 / (PUSH_SPEED * scene.control_dt))
    for k in range(steps):
        points[plate] += d * PUSH_SPEED * scene.control_dt
        info = scene.step_points(points)
        penetration = max(penetration, float(info.penetration.max()))
        if k > steps // 2:  # steady sliding
            tactile.append(info.tactile.sum())
    assert np.flatnonzero(info.contact).tolist() == plate.tolist()
    assert np.all(info.tactile[info.contact] > 0)
    np.testing.assert_allclose(info.object_wrench[0, :3] / info.object_force[0], d, atol=0.05)
    pushed = scene.object_poses()["box"]
    moved = pushed[:3] - start[:3]
    assert moved @ d > 0.07, f"box moved {moved} along {d}"
    assert np.linalg.norm(moved - (moved @ d) * d) < 0.003, f"box moved {moved}, push direction {d}"
    assert abs(_yaw(pushed[3:]) - yaw) < 0.02
    assert penetration < PENETRATION_TOL
    mu = (0.6 + 0.4) / 2  # Newton's mean of the two shapes' coefficients
    assert np.mean(tactile) == pytest.approx(mu * mass * G, rel=0.1)

    points[plate] -= d * 0.03  # retreat
    for _ in range(30):
        info = scene.step_points(points)
    stopped = scene.object_poses()["box"]
    assert not info.contact.any()
    # from 0.1 m/s at mu g = 4.9 m/s^2 it slides ~1 mm
    assert 0.0 < (stopped[:3] - pushed[:3]) @ d < 0.003
    assert np.linalg.norm(scene.object_velocities()["box"][:3]) < 1e-3


@pytest.mark.parametrize("settings", SETTINGS.values(), ids=SETTINGS.keys())
@pytest.mark.parametrize("fraction", [0.9, 1.1])
def test_static_friction_holds_below_mu_m_g_and_gives_way_above(robot, skin, settings, fraction):
    """An MP plate pressed into a box, then held still, with ``fraction`` of mu m g at its static depth. At 0.9 the
    box stays (moves < SLIP_TOL) and the skin reads 0.9 mu m g; at 1.1 it gives way (moves > SLIP_TOL) until the
    force falls to the friction limit. Steel's static friction is why it is the default solver."""
    yaw, mass = 0.5, 0.5
    box = ObjectSpec("box", "box", (0.08, 0.08, 0.1), (0.42, 0.05), yaw=yaw, mass=mass, friction=0.6)
    scene = Scene(robot, skin, [box], table_friction=0.4, **settings)
    d = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    limit = (0.6 + 0.4) / 2 * mass * G  # [N] Newton's mean friction coefficient
    plate = np.arange(9)
    overlap = fraction * limit / (plate.size * scene.contact_stiffness)  # [m] static depth (0.12-0.15 mm)
    points = scene.mp_positions()
    touching = scene.object_poses()["box"][:3] - d * (0.04 + scene.mp_radius)
    points[plate] = _plate(touching - d * 0.005, d)  # 5 mm gap
    scene.step_points(points)
    start = scene.object_poses()["box"]
    for _ in range(20):  # close the gap at 2.5 cm/s
        points[plate] += d * 0.005 / 20
        scene.step_points(points)
    approach = int(np.ceil(overlap / 2e-5))  # press in at 2 mm/s: the skin's damping adds < 0.1 N
    for _ in range(approach):
        points[plate] += d * overlap / approach
        scene.step_points(points)
    forces = [scene.step_points(points).tactile.sum() for _ in range(100)]  # hold the plate still for 1 s
    moved = (scene.object_poses()["box"][:3] - start[:3]) @ d
    force = np.mean(forces[-50:])
    assert np.linalg.norm(scene.object_velocities()["box"][:3]) < 1e-4
    if fraction < 1:
        assert moved < SLIP_TOL, f"box slipped {moved * 1e3:.4f} mm under {fraction} mu m g"
        assert force == pytest.approx(fraction * limit, rel=0.12)
    else:
        assert moved > SLIP_TOL, f"box held ({moved * 1e3:.4f} mm) under {fraction} mu m g"
        assert force < 1.02 * limit


def test_robot_hand_reaches_and_pushes_box(robot, skin):
    """The right hand, driven through joint commands, reaches the side of a box on the default table and pushes it
    forward; only hand MPs touch it, and it stops when the hand withdraws."""
    q_from, q_to = _right_arm(robot, 0.15, -1.75, 0.03), _right_arm(robot, -0.45, -1.05, -0.07)
    box = ObjectSpec("box", "box", (0.08, 0.08, 0.1), (0.46, -0.23))
    scene = Scene(robot, skin, [box])
    hand = skin.region_indices("right_hand")
    path = (q_from + np.linspace(0, 1, 180)[:, None] * (q_to - q_from)).astype(np.float32)
    reach = Kinematics(robot, skin).points(path)[:, hand]
    back_face = 0.46 - 0.04
    assert reach[0, :, 0].max() < back_face - scene.mp_radius  # starts clear of the box
    assert reach[-1, :, 0].max() > back_face + 0.08  # ends well past its back face
    assert reach[..., 2].min() > scene.table_height + scene.mp_radius  # above the table ...
    assert reach[..., 2].max() < scene.table_height + 0.1  # ... and below the box top, all the way
    scene.reset(q_from)
    start = scene.object_poses()["box"]
    touched = np.zeros(skin.n_points, dtype=bool)
    penetration = 0.0
    for q in path:
        info = scene.step(q)
        touched |= info.contact
        penetration = max(penetration, float(info.penetration.max()))
    moved = scene.object_poses()["box"][:3] - start[:3]
    assert moved[0] > 0.08 and abs(moved[1]) < 0.01, f"box moved {moved}"
    assert set(np.array(skin.point_link_names())[touched]) == {"right_hand"}
    assert penetration < PENETRATION_TOL
    np.testing.assert_array_equal(scene.q, path[-1])
    np.testing.assert_allclose(scene.mp_positions(), Kinematics(robot, skin).points(path[-1]), atol=1e-6)
    for _ in range(20):
        scene.step(q_to - 0.1 * (q_to - q_from))
    assert np.linalg.norm(scene.object_velocities()["box"][:3]) < 1e-3


def test_reset_restores_spec_poses(robot, skin):
    box = ObjectSpec("box", "box", (0.08, 0.08, 0.1), (0.45, 0.0))
    scene = Scene(robot, skin, [box])
    initial = scene.object_poses()["box"]
    points = scene.mp_positions()
    points[:9] = _plate(initial[:3] - np.array([0.045, 0, 0]), np.array([1.0, 0, 0]))
    scene.step_points(points)
    for _ in range(20):
        points[:9, 0] += 0.002
        scene.step_points(points)
    assert scene.object_poses()["box"][0] > initial[0] + 0.01
    q = robot.neutral_q()
    scene.reset(q)
    np.testing.assert_array_equal(scene.object_poses()["box"], initial)
    assert scene.time == 0.0 and np.all(scene.tactile == 0)
    np.testing.assert_allclose(scene.mp_positions(), Kinematics(robot, skin).points(q), atol=1e-6)
    info = scene.step(q)
    np.testing.assert_allclose(info.object_poses["box"][:3], initial[:3], atol=1e-5)


def test_guard_names_exploding_object(robot, skin):
    """MPs teleported 1 cm into a box with a far too stiff contact launch it: step raises, naming the object."""
    crate = ObjectSpec("crate", "box", (0.08, 0.08, 0.1), (0.45, 0.0), mass=0.2)
    scene = Scene(robot, skin, [crate], contact_stiffness=1e6)
    points = scene.mp_positions()
    points[:9] = _plate(np.array([0.45 - 0.04 + 0.01, 0.0, scene.table_height + 0.05]), np.array([1.0, 0, 0]))
    with pytest.raises(SceneError, match="'crate'.*speed"):
        scene.step_points(points)


def test_guard_names_non_finite_object(robot, skin):
    objects = [
        ObjectSpec("box", "box", (0.08, 0.08, 0.1), (0.45, 0.2)),
        ObjectSpec("cup", "cylinder", (0.03, 0.1), (0.45, -0.2)),
    ]
    scene = Scene(robot, skin, objects)
    cup = scene.object_bodies[0, 1]
    joint = list(scene.model.joint_child.numpy()).index(cup)  # the cup's free joint
    joint_q, body_q = scene.state.joint_q.numpy(), scene.state.body_q.numpy()
    joint_q[scene.model.joint_q_start.numpy()[joint]] = np.nan  # what Steel integrates
    body_q[cup, 0] = np.nan  # what XPBD integrates
    scene.state.joint_q.assign(joint_q)
    scene.state.body_q.assign(body_q)
    with pytest.raises(SceneError, match="'cup'.*non-finite"):
        scene.step(robot.neutral_q())


def test_invalid_inputs_are_named(robot, skin):
    ok = ObjectSpec("a", "box", (0.05, 0.05, 0.05), (0.45, 0.0))
    bad = [
        (ObjectSpec("b", "sphere", (0.05,), (0.45, 0.1)), "'b'.*kind"),
        (ObjectSpec("c", "box", (0.05, 0.05), (0.45, 0.1)), "'c'.*size"),
        (ObjectSpec("d", "cylinder", (0.03, -0.1), (0.45, 0.1)), "'d'.*size"),
        (ObjectSpec("e", "box", (0.05, 0.05, 0.05), (0.45, 0.1), mass=0.0), "'e'.*mass"),
        (ObjectSpec("f", "box", (0.05, 0.05, 0.05), (0.45, 0.1, 0.76)), "'f'.*inside the table"),
        (ObjectSpec("a", "box", (0.05, 0.05, 0.05), (0.45, 0.1)), "unique"),
    ]
    for spec, message in bad:
        with pytest.raises(ValueError, match=message):
            Scene(robot, skin, [ok, spec])
    scene = Scene(robot, skin, [ok])
    with pytest.raises(ValueError, match="q must have shape"):
        scene.step(np.zeros(3))
    with pytest.raises(ValueError, match="points_next"):
        scene.step_points(np.full((skin.n_points, 3), np.nan))


def test_default_table_is_in_reach_and_clear_of_the_robot(robot, skin):
    """At q = 0 no MP touches the table; the hands reach object sides over x 0.35-0.5 m at object height (table top
    to 10 cm above it), the forearms only up to x ~0.33 m."""
    scene = Scene(robot, skin, [])
    assert not scene.step(robot.neutral_q()).contact.any()
    kin = Kinematics(robot, skin)
    top = scene.table_height

    def at_object_height(q, region, x_min, x_max):
        p = kin.points(q)[skin.region_indices(region)]
        return int(np.sum((p[:, 0] > x_min) & (p[:, 0] < x_max) & (p[:, 2] > top + 0.01) & (p[:, 2] < top + 0.1)))

    assert at_object_height(_right_arm(robot, -0.2, -1.25, -0.6), "right_hand", 0.35, 0.5) > 10
    assert at_object_height(_right_arm(robot, -0.45, -1.05, -0.07), "right_hand", 0.43, 0.53) > 10
    q = robot.neutral_q()
    q[robot.joint_names.index("left_shoulder_pitch")] = -0.8
    q[robot.joint_names.index("left_elbow")] = -0.1
    assert at_object_height(q, "left_forearm", 0.3, 0.35) >= 3


def test_xpbd_solver_option_pushes(robot, skin):
    box = ObjectSpec("box", "box", (0.08, 0.08, 0.1), (0.45, 0.0))
    scene = Scene(robot, skin, [box], solver="xpbd")
    start = scene.object_poses()["box"]
    points = scene.mp_positions()
    points[:9] = _plate(start[:3] - np.array([0.045 + scene.mp_radius, 0, 0]), np.array([1.0, 0, 0]))
    scene.step_points(points)  # plate in place, 5 mm behind the box
    for _ in range(30):
        points[:9, 0] += 0.001
        info = scene.step_points(points)
    assert info.contact[:9].any()
    assert scene.object_poses()["box"][0] - start[0] > 0.02
    with pytest.raises(ValueError, match="unknown solver"):
        Scene(robot, skin, [box], solver="mujoco")


def test_solver_options_reach_the_solver_and_unknown_ones_are_named(robot, skin):
    box = ObjectSpec("box", "box", (0.08, 0.08, 0.1), (0.45, 0.0))
    scene = Scene(robot, skin, [box], solver_iterations=5, solver_options={"enable_restitution": False})
    assert scene.solver._enable_restitution is False and scene.solver._iterations == 5  # Steel's own fields
    assert scene.config.iterations == 5
    scene.step(robot.neutral_q())
    assert Scene(robot, skin, [box]).solver._iterations == DEFAULT_SOLVER_ITERATIONS["steel"]
    with pytest.raises(ValueError, match=r"SolverSteel has no option\(s\) \['restitution'\]"):
        Scene(robot, skin, [box], solver_options={"restitution": False})
    with pytest.raises(ValueError, match="collide_every must be >= 1"):
        Scene(robot, skin, [box], collide_every=0)
