"""The one closed loop: batched controllers equal one-world ones, a world of a batch runs as it would alone, worlds
re-plan from their own object poses, the metrics, perturbations and bad inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from mgwarp import Skin
from mgwarp.control.controllers import make_controller
from mgwarp.control.runner import ClosedLoop, Perturbation
from mgwarp.control.tasks import make_task, run_task
from mgwarp.kinematics import Kinematics
from mgwarp.model import ModelConfig, build_model, save_model

# A world of a batch against the same world alone, on the CPU: the planner's IK, the controllers and the scene work
# row by row (per-world kernels, per-row torch ops), measured bit-equal. CUDA atomics sum the contact forces in a
# varying order, so there the bound is the scene tests' POSE_TOL.
WORLD_TOL = {"cpu": 1e-6, "cuda": 5e-4}  # [m]
CONTROL_TOL = 1e-5  # [rad] batched vs one-world commands (batched reductions)


@pytest.fixture(scope="module")
def checkpoint(robot, skin, tmp_path_factory):
    """A small untrained MorphoGuard (random weights: enough to compare two code paths)."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("runner") / "model.safetensors"
    save_model(build_model(ModelConfig(n_points=skin.n_points, n_dof=robot.dof_count, width=64, depth=2)), path)
    return path


def _tol(device: str) -> float:
    return WORLD_TOL["cpu" if device == "cpu" else "cuda"]


@pytest.mark.parametrize("name", ["dls", "learned", "hybrid"])
def test_batched_commands_equal_one_world_commands(robot, skin, checkpoint, device, name):
    """One command for 4 worlds equals 4 one-world commands; each moves the robot towards Mg."""
    kin = Kinematics(robot, skin)
    rng = np.random.default_rng(0)
    q = robot.sample_q(4, seed=1, margin=0.3)
    goal = np.clip(q + rng.normal(0.0, 0.1, q.shape), *robot.joint_limits.T).astype(np.float32)
    m0, mg = kin.points(q), kin.points(goal)
    batched = make_controller(name, robot, skin, 4, device, checkpoint=checkpoint).command_numpy(q, m0, mg)
    one = make_controller(name, robot, skin, 1, device, checkpoint=checkpoint)
    alone = np.stack([one.command_numpy(q[e], m0[e], mg[e]) for e in range(4)])
    np.testing.assert_allclose(batched, alone, atol=CONTROL_TOL)
    assert np.abs(batched - q).max() > 1e-3, "the commands move the arm"
    assert np.abs(batched - q).max() <= one.max_step + 1e-6, "at most max_step per joint"


def _sequential_first_push(robot):
    spec = make_task("sequential", robot)
    spec.stages = spec.stages[:1]  # box_a, pushed by the left hand
    return spec


@pytest.mark.slow
def test_a_world_of_a_batch_runs_as_it_would_alone(robot, skin, device):
    """Three worlds (world 0 nominal, 1 and 2 perturbed) for 160 steps, through the approach and into the push:
    world 2's logs equal a one-world loop started where world 2 starts."""
    spec = _sequential_first_push(robot)
    perturbation = Perturbation(q0_std=0.02, object_xy_std=0.005, object_yaw_std=np.radians(3), seed=4)
    batch = ClosedLoop(spec, robot, skin, "dls", 3, device, perturbation=perturbation, max_steps=160)
    many = batch.run(progress=False)
    alone = ClosedLoop(spec, robot, skin, "dls", 1, device, max_steps=160)
    alone.reset(batch.q0[2:3], batch.object_offsets[2:3])
    one = alone.run(progress=False)
    tol = _tol(device)
    np.testing.assert_allclose(many.log["object_xy"][:, 2], one.log["object_xy"][:, 0], atol=tol)
    np.testing.assert_array_equal(many.log["scored"][:, 2], one.log["scored"][:, 0])
    np.testing.assert_allclose(many.log["contact_error"][:, 2], one.log["contact_error"][:, 0], atol=tol)
    assert (many.log["scored"][:, 2] >= 0).any(), "world 2 reached its push phase"
    assert not np.allclose(many.log["object_xy"][:, 0], many.log["object_xy"][:, 2]), "the worlds differ"
    np.testing.assert_allclose(many.log["object_xy"][0, 0, 0], [0.30, 0.22], atol=1e-6)  # world 0 nominal


@pytest.mark.slow
def test_every_world_replans_from_its_own_object_poses(robot, skin):
    """World 1's box starts 2 cm off and turned 5 deg; world 0's box is moved 15 mm / 10 mm in the middle of its
    push (``Scene.move_object``). Each world's planner re-aims from its own box's pose and delivers it; the summary
    counts both."""
    spec = _sequential_first_push(robot)
    loop = ClosedLoop(spec, robot, skin, "dls", 2, max_steps=700)
    offsets = np.zeros((2, 2, 3))
    offsets[1, 0] = (0.02, -0.015, np.radians(5))
    loop.reset(object_offsets=offsets)
    for _ in range(200):
        loop.step()
    assert (loop.scored[199, 0] >= 0).any(), "world 0 is pushing when its box is moved"
    before = loop.scene.object_poses().numpy()[0, 0, :2].copy()
    loop.scene.move_object(0, "box_a", (0.015, -0.010))
    np.testing.assert_allclose(loop.scene.object_poses().numpy()[0, 0, :2], before + (0.015, -0.010), atol=1e-6)
    result = loop.run(progress=False, reset=False)
    for w in result.worlds:
        assert w["finished"] and w["success"] and not w["failed_pushes"], w
        assert w["object_final_error_mm"]["box_a"] < 15.0, w
        assert w["contact_error_max_mm"] < 10.0 and w["stray_contact_steps"] == 0, w
    xy = result.log["object_xy"][:, :, 0]
    np.testing.assert_allclose(xy[0, 1] - xy[0, 0], (0.02, -0.015), atol=1e-6)
    np.testing.assert_allclose(xy[200, 0] - xy[199, 0], (0.015, -0.010), atol=2e-3)  # the move, and one step
    s = result.summary
    assert s["n_worlds"] == 2 and s["success_rate"] == 1.0 and s["finished_rate"] == 1.0
    assert s["object_final_error_mm"]["box_a"]["max"] == pytest.approx(
        max(w["object_final_error_mm"]["box_a"] for w in result.worlds)
    )
    assert result.log["steps"].tolist() == [w["steps"] for w in result.worlds]
    with pytest.raises(ValueError, match="no object"):
        loop.scene.move_object(2, "box_a", (0.0, 0.0))


def test_run_task_is_a_one_world_loop(robot, skin):
    """``run_task`` returns the one world's summary and per-step logs of the steps before it finished."""
    spec = make_task("simultaneous", robot)
    result = run_task(spec, robot, skin, "dls", max_steps=60)
    s = result.summary
    assert s["steps"] == 60 and not s["finished"] and not s["success"]
    assert len(result.log["t"]) == len(result.log["object_xy"]) == 60
    assert set(s) >= {"contact_error_median_mm", "object_final_error_mm", "table_depth_max_mm", "stray_contact_steps"}


@pytest.mark.slow
def test_success_needs_a_collision_free_run_and_reached_keeps_the_object_bound(robot, skin):
    """The simultaneous task with dls as before (``avoidance=False``) and by default: the old plan delivers both
    boxes (``reached``) with the right forearm in the torso and the hand in the table, so it is no ``success``; the
    default plan delivers them collision-free (measured on the CPU: 137 self-contact steps and a 9.2 mm table dip
    before, 0 and 0.0 mm now)."""
    old = run_task(make_task("simultaneous", robot), robot, skin, "dls", avoidance=False).summary
    assert old["reached"] and not old["success"] and not old["collision_free"], old
    assert old["self_contact_steps"] > 50 and old["table_depth_max_mm"] > 5.0, old
    new = run_task(make_task("simultaneous", robot), robot, skin, "dls").summary
    assert new["success"] and new["reached"] and new["collision_free"], new
    assert new["self_contact_steps"] == 0 and new["table_depth_max_mm"] <= 2.0 and new["stray_contact_steps"] == 0
    assert new["contact_error_max_mm"] < 5.0, new


def test_perturbations_are_drawn_within_the_limits_and_world_zero_is_nominal(robot):
    spec = make_task("sequential", robot)
    q0, off = Perturbation(q0_std=0.5, object_xy_std=0.01, object_yaw_std=0.1, seed=1).draw(spec.q0, robot, 50, 2)
    lo, hi = robot.joint_limits.T
    assert q0.shape == (50, robot.dof_count) and off.shape == (50, 2, 3)
    assert np.all(q0 >= lo - 1e-6) and np.all(q0 <= hi + 1e-6)
    np.testing.assert_array_equal(q0[0], spec.q0)
    assert np.all(off[0] == 0) and 0.005 < off[1:, :, :2].std() < 0.015 and 0.05 < off[1:, :, 2].std() < 0.15
    with pytest.raises(ValueError, match="q0_std"):
        Perturbation(q0_std=-1.0).draw(spec.q0, robot, 2, 2)


@pytest.mark.slow
def test_observation_noise_reaches_the_controller_only_and_repeats(robot, skin, device):
    """``Perturbation.observation_noise``: the controller sees M + N(0, sigma) per MP coordinate, new every step;
    the learned controller (the shipped model; its first evaluation reads M0) commands otherwise than without
    noise; a reset draws the same noise again. (dls works from q alone: the noise does not reach it.)"""
    spec = _sequential_first_push(robot)
    sigma = 0.004
    controller = make_controller("learned", robot, skin, 2, device)
    loop = ClosedLoop(
        spec,
        robot,
        skin,
        controller,
        2,
        device,
        perturbation=Perturbation(observation_noise=sigma),
        max_steps=30,
        capture=False,
    )
    seen = []
    inner = controller.command

    def spy(q, m0, mg):
        seen.append((m0 - loop._m).detach().cpu().numpy())
        return inner(q, m0, mg)

    controller.command = spy
    a = loop.run(progress=False)
    noise = np.stack(seen)
    assert noise.shape[0] == 30 and abs(noise.std() / sigma - 1) < 0.02 and abs(noise.mean()) < 1e-4
    assert not np.allclose(noise[0], noise[1]) and not np.allclose(noise[:, 0], noise[:, 1])  # new per step, world
    assert a.summary["perturbation"]["observation_noise_m"] == sigma
    q_noisy = loop._q.cpu().numpy().copy()
    clean = ClosedLoop(spec, robot, skin, "learned", 2, device, max_steps=30, capture=False)
    clean.run(progress=False)
    assert np.abs(q_noisy - clean._q.cpu().numpy()).max() > 1e-5, "the noisy observations changed the commands"
    seen.clear()
    b = loop.run(progress=False)
    # the reset re-seeds the draw. On CUDA, Newton's contact atomics leave the morphology of a rerun 1 ulp (1.2e-7 m
    # at 1 m) off in places (measured on an H200), and the observed noise is (M + n) - M in float32; on the CPU
    # both runs are bit-identical
    cuda = wp.get_device(device).is_cuda
    same = (
        (lambda x, y: np.testing.assert_allclose(x, y, rtol=0, atol=2.5e-7)) if cuda else np.testing.assert_array_equal
    )
    same(np.stack(seen), noise)
    near = (lambda x, y: np.testing.assert_allclose(x, y, rtol=0, atol=1e-5)) if cuda else np.testing.assert_array_equal
    near(a.log["object_xy"], b.log["object_xy"])
    with pytest.raises(ValueError, match="observation_noise"):
        ClosedLoop(spec, robot, skin, "dls", 1, device, perturbation=Perturbation(observation_noise=float("nan")))
    if wp.get_device(device).is_cuda:  # the draw inside the captured graph: repeats after a reset, and acts
        captured = ClosedLoop(
            spec, robot, skin, "learned", 2, device, perturbation=Perturbation(observation_noise=sigma), max_steps=30
        )
        assert captured._replay is not None
        c1 = captured.run(progress=False)
        q1 = captured._q.cpu().numpy().copy()
        c2 = captured.run(progress=False)
        near(q1, captured._q.cpu().numpy())
        near(c1.log["object_xy"], c2.log["object_xy"])
        assert np.abs(q1 - clean._q.cpu().numpy()).max() > 1e-5


def test_bad_loops_are_named(robot, skin, device):
    spec = make_task("sequential", robot)
    with pytest.raises(ValueError, match="controller is for 2 worlds"):
        ClosedLoop(spec, robot, skin, make_controller("dls", robot, skin, 2, device), 3, device)
    with pytest.raises(ValueError, match="expects 1038 MPs"):
        ClosedLoop(spec, robot, Skin.sample(robot, spacing=0.05), "learned", 1, device)  # the shipped model's skin
    with pytest.raises(ValueError, match="unknown controller"):
        ClosedLoop(spec, robot, skin, "pid", 1, device)
    if not wp.get_device(device).is_cuda:
        with pytest.raises(ValueError, match="needs a CUDA device"):
            ClosedLoop(spec, robot, skin, "dls", 1, device, capture=True)
    loop = ClosedLoop(spec, robot, skin, "dls", 1, device, max_steps=2)
    loop.step()
    loop.step()
    with pytest.raises(RuntimeError, match="reset"):
        loop.step()


def test_captured_loop_equals_eager_on_cuda(robot, skin, device):
    """On CUDA the whole step (planner, controller, scene, metrics) is one graph replay; it gives what the eager
    step gives (atomics aside). On the CPU the loop is eager (torch CPU ops cannot be replayed): nothing to
    compare, so the test checks that the CPU loop is not captured."""
    spec = _sequential_first_push(robot)
    eager = ClosedLoop(spec, robot, skin, "dls", 2, device, max_steps=40, capture=False)
    if not wp.get_device(device).is_cuda:
        assert ClosedLoop(spec, robot, skin, "dls", 1, device, max_steps=2)._replay is None
        return
    captured = ClosedLoop(spec, robot, skin, "dls", 2, device, max_steps=40)
    assert captured._replay is not None
    a, b = eager.run(progress=False), captured.run(progress=False)
    np.testing.assert_allclose(a.log["object_xy"], b.log["object_xy"], atol=WORLD_TOL["cuda"])
    assert b.summary["captured"] and not a.summary["captured"]


def test_tasks_command_writes_summaries_csv_and_plots(tmp_path, capsys):
    """``mgwarp tasks`` with 2 worlds for a few steps: summary JSON with every world, per-world CSV, the worlds
    plot, summary.md, the planner option recorded; a bad option is one error line."""
    import json

    from mgwarp.cli import main

    out = tmp_path / "tasks"
    argv = ["tasks", "--task", "simultaneous", "--worlds", "2", "--max-steps", "3", "--out", str(out)]
    assert main([*argv, "--xy-std", "0.005", "--obs-noise-mm", "2", "--planner-option", "steer=2.5"]) == 0
    summary = json.loads((out / "simultaneous_dls_summary.json").read_text())
    assert summary["n_worlds"] == 2 and len(summary["worlds"]) == 2 and summary["planner"]["steer"] == 2.5
    assert summary["perturbation"]["observation_noise_m"] == 0.002
    assert (out / "simultaneous_dls_worlds.csv").read_text().count("\n") == 3
    assert (out / "plots" / "simultaneous_dls_worlds.png").is_file() and (out / "summary.md").is_file()
    assert "| simultaneous | dls | 2 |" in capsys.readouterr().out
    assert summary["avoidance"] and summary["planner"]["avoidance"] and "reached_rate" in summary
    assert "success,reached,collision_free" in (out / "simultaneous_dls_worlds.csv").read_text()
    assert main([*argv, "--no-avoidance"]) == 0
    summary = json.loads((out / "simultaneous_dls_summary.json").read_text())
    assert not summary["avoidance"] and not summary["planner"]["avoidance"]
    capsys.readouterr()
    assert main([*argv, "--planner-option", "stear=2"]) == 2
    assert "expected KEY=VALUE with KEY one of" in capsys.readouterr().err


def test_planner_options_are_parsed_as_their_fields_types():
    """``--planner-option`` values take their PlannerConfig field's type; a value of the wrong type names it."""
    from mgwarp.cli.tasks import planner_config_from_options

    c = planner_config_from_options(
        ["stall_steps=100", "max_repushes=2", "avoidance=false", "relax_wait=none", "steer=2"]
    )
    assert (c.stall_steps, c.max_repushes, c.avoidance, c.relax_wait, c.steer) == (100, 2, False, None, 2.0)
    assert isinstance(c.stall_steps, int) and isinstance(c.steer, float)
    c = planner_config_from_options(["travel_rest_weight=2e-4", "relax_wait=30", "table_clearance=none"])
    assert (c.travel_rest_weight, c.relax_wait, c.table_clearance) == (2e-4, 30, None)
    for bad, match in (
        ("stall_steps=1.5", "not a valid int"),
        ("avoidance=maybe", "not a valid bool"),
        ("steer=none", "not a valid float"),
        ("steer=fast", "not a valid float"),
    ):
        with pytest.raises(ValueError, match=match):
            planner_config_from_options([bad])
