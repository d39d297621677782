"""Controllers on a scripted morphology target, the push planner, and a few closed-loop task steps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from mgwarp import Skin
from mgwarp.control.controllers import make_controller
from mgwarp.control.planner import PushPlanner
from mgwarp.control.pushes import LimbAxis, PlannerConfig, Push
from mgwarp.control.runner import table_depth
from mgwarp.control.tasks import make_task, plot_result, run_task, summary_table
from mgwarp.data.store import generate_dataset
from mgwarp.data.stream import DatasetPairs
from mgwarp.data.traversal import TraversalConfig
from mgwarp.defaults import TASKS
from mgwarp.kinematics import Kinematics
from mgwarp.sim import SceneConfig
from mgwarp.train import TrainConfig, train


@pytest.fixture(scope="module")
def small_skin(robot):
    return Skin.sample(robot, spacing=0.05)


@pytest.fixture(scope="module")
def checkpoint(robot, small_skin, tmp_path_factory):
    """A small MorphoGuard trained for a few epochs on short traversals (enough to point the right way)."""
    root = tmp_path_factory.mktemp("control")
    generate_dataset(
        root / "data",
        20000,
        robot,
        small_skin,
        traversal=TraversalConfig(steps=200),
        traversals_per_shard=32,
        progress=False,
    )
    config = TrainConfig(
        preset=None,
        model={"width": 256, "depth": 3, "encoder_hidden": 0},
        epochs=6,
        batch_size=256,
        lr=2e-3,
        warmup_steps=10,
        out_dir=str(root / "run"),
        progress=False,
    )
    source = DatasetPairs(root / "data", "train", batch_size=256)
    return train(config, source, None, robot, small_skin)["run_dir"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["dls", "learned", "hybrid"])
def test_controllers_reduce_the_morphology_error(robot, small_skin, checkpoint, name):
    kin = Kinematics(robot, small_skin)
    rng = np.random.default_rng(0)
    q0 = robot.sample_q(6, seed=3, margin=0.4)
    goal = np.clip(q0 + rng.normal(0, 0.15, q0.shape), *robot.joint_limits.T).astype(np.float32)
    controller = make_controller(name, robot, small_skin, checkpoint=checkpoint)
    before, after = [], []
    for q, qg in zip(q0, goal, strict=True):
        mg = kin.points(qg)
        before.append(np.linalg.norm(kin.points(q) - mg, axis=1).mean())
        for _ in range(20):
            q = controller.command_numpy(q, kin.points(q), mg)
        after.append(np.linalg.norm(kin.points(q) - mg, axis=1).mean())
    # the small CPU-trained model only points the right way; DLS-based controllers converge
    bound = 0.9 if name == "learned" else 0.1
    assert np.mean(after) < bound * np.mean(before), (name, np.mean(before), np.mean(after))


@pytest.mark.slow
def test_unknown_controller_missing_checkpoint_and_gain(robot, small_skin, checkpoint):
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("pid", robot, small_skin)
    with pytest.raises(ValueError, match="expects 1038 MPs, the skin has"):
        make_controller("learned", robot, small_skin)  # the shipped model, made for the default skin
    with pytest.raises(ValueError, match="gain"):
        make_controller("learned", robot, small_skin, checkpoint=checkpoint, gain=float("nan"))
    assert make_controller("hybrid", robot, small_skin, checkpoint=checkpoint, gain=0.7).learned.gain == 0.7


@pytest.mark.slow
def test_another_skin_with_the_same_count_and_a_truncated_model_are_refused(robot, small_skin, checkpoint, tmp_path):
    """The run's skin.npz, not only the MP count, must match; an unreadable model file is a CheckpointError."""
    import dataclasses
    import shutil

    from mgwarp.model import CheckpointError, resolve_model_file
    from mgwarp.skin import SkinError

    moved = dataclasses.replace(small_skin, local_position=small_skin.local_position + np.float32(0.01))
    moved.save(tmp_path / "moved.npz")
    moved = Skin.load(tmp_path / "moved.npz", robot=robot)
    for name in ("learned", "hybrid"):
        with pytest.raises(SkinError, match=r"moved\.npz is not the skin .*/skin\.npz\): \d+ of the \d+ MPs differ"):
            make_controller(name, robot, moved, checkpoint=checkpoint)
    make_controller("learned", robot, Skin.load(Path(checkpoint) / "skin.npz"), checkpoint=checkpoint)  # its own

    model = tmp_path / "run" / "model.safetensors"
    model.parent.mkdir()
    shutil.copy(resolve_model_file(checkpoint), model)
    model.write_bytes(model.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="not a readable MorphoGuard model"):
        make_controller("learned", robot, small_skin, checkpoint=model)


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_tasks_run_closed_loop_for_a_few_hundred_steps(robot, small_skin, task, tmp_path):
    spec = make_task(task, robot)
    result = run_task(spec, robot, small_skin, make_controller("dls", robot, small_skin), max_steps=250)
    s = result.summary
    assert s["steps"] == 250 and not s["finished"]
    assert s["contact_error_median_mm"] is None or np.isfinite(s["contact_error_median_mm"])
    xy = np.array(result.log["object_xy"])
    assert np.isfinite(xy).all()
    assert task in summary_table([result])
    assert all(p.is_file() for p in plot_result(result, spec, tmp_path))


@pytest.mark.slow
def test_forearm_line_push_drives_the_box_along_its_push_line(robot, skin):
    """The simultaneous task's left-forearm push alone, to its end: the box goes to its target along the push
    line, pushed by the forearm (the scored MPs are forearm MPs, tracked by the plan), touching nothing else. On the
    plans from before collision-free pushing (``avoidance=False``): with the avoidance this push alone stalls 7 mm
    short of its target (the forearm at the torso margin; the plan lags 19 mm, under the 30 mm that give a push up),
    while in the whole task it ends within 11 mm (RESULTS.md, "Collision-free by default")."""
    spec = make_task("simultaneous", robot)
    push = next(p for p in spec.stages[0] if p.obj == "box_a")
    assert (push.region, push.mode) == ("left_forearm", "line")
    spec.stages = [[push]]
    start = np.asarray(next(o.position for o in spec.objects if o.name == "box_a"), dtype=float)
    result = run_task(spec, robot, skin, make_controller("dls", robot, skin), max_steps=400, avoidance=False)
    s = result.summary
    assert s["finished"] and not s["failed_pushes"], s
    assert s["object_final_error_mm"]["box_a"] < 15.0, s
    xy = np.array(result.log["object_xy"])[:, [o.name for o in spec.objects].index("box_a")]
    d = (np.asarray(push.target) - start) / np.linalg.norm(np.asarray(push.target) - start)
    sideways = (xy - start) @ np.array([-d[1], d[0]])
    assert (xy[-1] - start) @ d > 0.085 and np.abs(sideways).max() < 0.012, (xy[-1], np.abs(sideways).max())
    scored = sorted({mp for row in result.log["contact_error"] for mp in row})
    assert scored and set(skin.region[scored]) == {skin.region_names.index("left_forearm")}
    errors = [e for row in result.log["contact_error"] for e in row.values()]
    assert len(result.log["contact_error"]) > 100 and max(errors) < 0.01
    assert s["stray_contact_steps"] == 0


@pytest.mark.slow
def test_hand_pushes_of_the_cylinder_reach_its_target_and_the_flat_hand_dips_less(robot, skin):
    """The sequential task's cylinder push alone, as a point push and as a face push, with the plans from before
    collision-free pushing (``avoidance=False``: the planner's own table floor alone): both bring the cylinder to
    its target; the face-pushing hand is held with its MP centres above the table top (face_table_clearance), so
    its spheres dip far less below the top than the free hand of the point push (measured: 15 vs 32 mm)."""
    dips = {}
    for mode in ("point", "face"):
        spec = make_task("sequential", robot)
        push = spec.stages[1][0]
        assert (push.obj, push.region, push.mode) == ("cylinder_b", "right_hand", "face")
        push.mode = mode
        spec.stages = [[push]]
        s = run_task(spec, robot, skin, make_controller("dls", robot, skin), max_steps=600, avoidance=False).summary
        assert s["finished"] and not s["failed_pushes"], (mode, s)
        assert s["object_final_error_mm"]["cylinder_b"] < 20.0, (mode, s)
        assert s["stray_contact_steps"] == 0
        dips[mode] = s["table_depth_max_mm"]
    assert dips["face"] < 20.0 and dips["face"] < 0.6 * dips["point"], dips


def test_pushing_arms_are_held_above_the_table_except_their_pushing_mps(robot, skin):
    """The table floor of the planner's clearance targets: a line-pushing arm's MPs (not its forearm) are lifted to
    table_clearance, a face-pushing arm's (not its scored face MPs) to face_table_clearance, a point-pushing or idle
    arm not at all; the objects are far away, so no object clearance interferes."""
    spec = make_task("simultaneous", robot)
    shapes = {o.name: (o.kind, tuple(o.size)) for o in spec.objects}
    planner = PushPlanner(robot, skin, shapes, spec.stages, spec.q0, 1, 0.01, table_top=0.75)
    line, face = planner.pushes
    assert (line.mode, face.mode) == ("line", "face")
    poses = torch.tensor([[[5.0, 5.0, 0.8, 0.0, 0.0, 0.0, 1.0]] * len(shapes)], dtype=torch.float64)
    planner.mg[:, :, 2] = 0.70  # every MP below the table top
    active = torch.ones((1, 2), dtype=torch.bool)
    face_mps = planner._contact_mps(face)[0]
    face_mps = set(face_mps[face_mps >= 0].tolist())
    avoid = planner._avoid
    names = np.array(skin.region_names)[skin.region[avoid]]
    arm = np.array([n.split("_", 1)[0] for n in names])
    cfg = planner.cfg
    targets, weights = (t[0].numpy() for t in planner._clearance(poses, active))
    lifted_left = (arm == "left") & (names != "left_forearm")
    lifted_right = (arm == "right") & ~np.isin(avoid, list(face_mps))
    assert np.allclose(targets[lifted_left, 2], 0.75 + 0.01 + cfg.table_clearance) and weights[lifted_left].all()
    assert np.allclose(targets[lifted_right, 2], 0.75 + 0.01 + cfg.face_table_clearance) and weights[lifted_right].all()
    free = ~(lifted_left | lifted_right)
    assert free.any() and not weights[free].any()
    np.testing.assert_allclose(targets[free], planner.mg[0, avoid[free]].numpy(), atol=1e-6)
    active[0, 1] = False  # an idle arm is left free
    _, weights = (t[0].numpy() for t in planner._clearance(poses, active))
    assert not weights[arm == "right"].any() and weights[lifted_left].all()


def test_planner_avoidance_objective_and_face_height_and_the_opt_out(robot, skin):
    """By default the planner's IK carries the clearance objective (self pairs from the start pose, the table at
    table_top, the config's margins) and a face push aims ``Push.height`` up its object (sequential: 65% of the
    7 cm box, 10.5 mm over its centre); ``PlannerConfig(avoidance=False)`` has neither (the old plan)."""
    spec = make_task("sequential", robot)
    shapes = {o.name: (o.kind, tuple(o.size)) for o in spec.objects}
    pose = torch.tensor([[0.30, 0.22, 0.785, 0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
    on = PushPlanner(robot, skin, shapes, spec.stages, spec.q0, 1, 0.01, table_top=0.75)
    off = PushPlanner(robot, skin, shapes, spec.stages, spec.q0, 1, 0.01, PlannerConfig(avoidance=False), 0.75)
    term = on.solver.clearance
    assert term is not None and off.solver.clearance is None
    o = term.objective
    assert (o.self_margin, o.table_clearance, o.table.top) == (0.022, 0.003, 0.75) and o.pairs.n_pairs > 10
    assert o.skin is skin and term.clearance.pairs.to_dict() == o.pairs.to_dict()
    box = on.pushes[0]
    assert (box.push.mode, box.push.height) == ("face", 0.65)
    assert float(on._contact_height(box, pose)[0, 0]) == pytest.approx(0.785 + 0.15 * 0.07, abs=1e-9)
    assert float(off._contact_height(off.pushes[0], pose)[0, 0]) == pytest.approx(0.785, abs=1e-9)


def test_table_depth_counts_mp_spheres_below_the_table_top():
    config = SceneConfig()  # table top at 0.75 m over x 0.2-0.7, y -0.5-0.5; MP radius 1 cm
    points = torch.tensor([[[0.45, 0.0, 0.80], [0.30, 0.2, 0.756], [0.10, 0.0, 0.70], [0.45, 0.6, 0.70]]])
    assert float(table_depth(points, config)[0]) == pytest.approx(0.004, abs=1e-6)  # only the second dips (4 mm)
    assert float(table_depth(points[:, [0, 2, 3]], config)[0]) == 0.0  # off the footprint or above the top


def test_line_and_face_pushes_need_a_fitting_region(robot, skin):
    axis = LimbAxis.fit(skin, "left_forearm")  # the shipped forearm: a capsule of radius 4 cm, 14 cm long
    assert abs(axis.radius - 0.04) < 0.002 and abs(abs(axis.direction[2]) - 1.0) < 1e-3
    assert abs(axis.half_length - 0.07) < 0.005
    with pytest.raises(ValueError, match="not elongated"):
        LimbAxis.fit(skin, "left_hand")
    objects = {"box": ("box", (0.07, 0.07, 0.07))}
    q0 = make_task("sequential", robot).q0
    with pytest.raises(ValueError, match="unknown mode"):
        PushPlanner(robot, skin, objects, [[Push("box", (0.3, 0.0), "left_hand", mode="edge")]], q0)
    with pytest.raises(ValueError, match="not elongated"):
        PushPlanner(robot, skin, objects, [[Push("box", (0.3, 0.0), "left_hand", mode="line")]], q0, 1, 0.01)


def test_a_push_whose_object_does_not_move_retreats_pushes_again_and_ends(robot, skin):
    """The progress check: box_a held in place (the planner alone, its poses never change) is pushed until its
    distance to the target has not improved by ``stall_progress`` for ``stall_steps`` steps; then the push
    retreats, starts once more (``max_repushes``), stalls again and ends, and the next stage begins. Without the
    check the push would press on until the run's step limit (the contact never lags, so ``max_wait`` never
    fires)."""
    spec = make_task("sequential", robot)
    shapes = {o.name: (o.kind, tuple(o.size)) for o in spec.objects}
    cfg = PlannerConfig(stall_steps=40, max_repushes=1)
    planner = PushPlanner(robot, skin, shapes, spec.stages, spec.q0, 1, 0.01, cfg, table_top=0.75)
    half = {"box": lambda size: size[2] / 2, "cylinder": lambda size: size[1] / 2}
    rows = [[*o.position[:2], 0.75 + half[o.kind](o.size), 0.0, 0.0, 0.0, 1.0] for o in spec.objects]
    poses = torch.tensor([rows], dtype=torch.float64)
    phases, stages = [], []
    for _ in range(900):
        planner.plan(poses)
        phases.append(int(planner.phase[0, 0]))
        stages.append(int(planner.stage[0]))
        if stages[-1] == 1:
            break
    phases = np.array(phases)
    pushing = np.flatnonzero(phases == 1)  # PUSH
    assert len(pushing) and stages[-1] == 1, "box_a's push never ended"
    starts = pushing[np.flatnonzero(np.diff(np.r_[-2, pushing]) > 1)]
    ends = pushing[np.flatnonzero(np.diff(np.r_[pushing, 10**9]) > 1)]
    assert len(starts) == 2 and int(planner.repushes[0, 0]) == 1, (starts, ends)
    for s, e in zip(starts, ends, strict=True):  # each push: the approach, then stall_steps without progress
        assert cfg.stall_steps < e - s + 1 < cfg.stall_steps + 120, (s, e)
    assert not bool(planner.failed[0, 0])


def test_travel_rest_weight_applies_while_an_arm_travels_and_relaxed_tolerance_after_waiting(robot, skin):
    """``travel_rest_weight``: the IK problem of an arm approaching (or retreating from) its push gets that posture
    pull, one pushing gets ``rest_weight``; ``relax_wait``: an approach whose IK stays off its waypoint by more than
    ``track_tolerance`` (here: a tolerance too tight to meet) waits ``relax_wait`` steps, then follows its path
    while the lag is under ``relaxed_tolerance``."""
    spec = make_task("sequential", robot)
    shapes = {o.name: (o.kind, tuple(o.size)) for o in spec.objects}
    half = {"box": lambda size: size[2] / 2, "cylinder": lambda size: size[1] / 2}
    rows = [[*o.position[:2], 0.75 + half[o.kind](o.size), 0.0, 0.0, 0.0, 1.0] for o in spec.objects]
    poses = torch.tensor([rows], dtype=torch.float64)
    cfg = PlannerConfig(rest_weight=5e-5, travel_rest_weight=3e-4)
    planner = PushPlanner(robot, skin, shapes, spec.stages, spec.q0, 1, 0.01, cfg, table_top=0.75)
    seen = set()
    for _ in range(400):
        planner.plan(poses)
        phase = int(planner.phase[0, 0])
        weight = float(planner.solver.rest_weights.numpy()[0])
        np.testing.assert_allclose(weight, 5e-5 if phase == 1 else 3e-4, rtol=1e-6)  # 1: PUSH
        seen.add(phase)
        if phase == 1:
            break
    assert seen == {0, 1}, seen  # approached, then pushed
    off = PlannerConfig(travel_rest_weight=None)
    default = PushPlanner(robot, skin, shapes, spec.stages, spec.q0, 1, 0.01, off, table_top=0.75)
    default.plan(poses)
    np.testing.assert_allclose(default.solver.rest_weights.numpy(), off.rest_weight, rtol=1e-6)

    def waits(config, steps=80):
        planner = PushPlanner(robot, skin, shapes, spec.stages, spec.q0, 1, 0.01, config, table_top=0.75)
        out = []
        for _ in range(steps):
            planner.plan(poses)
            out.append(int(planner.waiting[0, 0]))
        return np.array(out), int(planner.path_at[0, 0])

    tight = dict(track_tolerance=1e-6, max_wait=1000)
    held, at_held = waits(PlannerConfig(**tight, relax_wait=None))
    assert held[-1] >= 79 and at_held == 0  # never moves on (after its first step): the IK cannot meet 1 um
    relaxed, at_relaxed = waits(PlannerConfig(**tight, relax_wait=10, relaxed_tolerance=0.03))
    assert relaxed.max() <= 10 and at_relaxed > 0, (relaxed.max(), at_relaxed)


@pytest.mark.slow
def test_round_orientation_weight_holds_the_cylinder_pusher_from_rolling_and_round_upright_levels_it(robot, skin):
    """The sequential task's cylinder push alone, planned against the objects at their start poses (the planner
    only): the right hand pushes with its narrow side face, whose 4 MPs lie on one line along the hand, so only
    the normal point keeps the face from rolling about that line. In the first 60 steps of the push phase the
    planned contact normal's z falls to -0.52 at the default ``orientation_weight`` (0.05), -0.32 with
    ``round_orientation_weight`` 2 (the normal point's weight in the push phase only: the approach keeps 0.05) and
    -0.23 with ``round_upright`` beside it (measured). ``round_upright``: in the push phase the normal point's target
    is where that point was planned (the contact MP minus 5 cm along its normal, from the FK before the step) in xy,
    at the contact target's height."""
    spec = make_task("sequential", robot)
    shapes = {o.name: (o.kind, tuple(o.size)) for o in spec.objects}
    half = {"box": lambda size: size[2] / 2, "cylinder": lambda size: size[1] / 2}
    rows = [[*o.position[:2], 0.75 + half[o.kind](o.size), 0.0, 0.0, 0.0, 1.0] for o in spec.objects]
    poses = torch.tensor([rows], dtype=torch.float64)
    stages = [spec.stages[1]]
    assert (stages[0][0].obj, stages[0][0].mode) == ("cylinder_b", "face")

    def plan(config, steps=60):
        planner = PushPlanner(robot, skin, shapes, stages, spec.q0, 1, 0.01, config, table_top=0.75)
        p = planner.pushes[0]
        normal_z, weights, upright = [], {0: set(), 1: set()}, []  # normal-point weight by phase (1: push)
        for _ in range(600):
            contact = int(p.members_t[planner.contact[0, 0]])
            before = (planner.mg[0, contact] - 0.05 * planner._normals_t[0, contact]).double()
            was_pushing = int(planner.phase[0, 0]) == 1
            planner.plan(poses)
            phase = int(planner.phase[0, 0])
            if phase in weights:
                weights[phase].add(round(float(planner.solver.weights.numpy().reshape(-1)[p.normal_slot]), 6))
            if phase == 1:
                target = torch.as_tensor(planner.solver.targets.numpy().reshape(-1, 3)[p.normal_slot]).double()
                if was_pushing:  # the contact MP was chosen before this step
                    expected = torch.cat([before[:2], planner.desired[0, 0, 2:]])
                    upright.append(float(torch.linalg.vector_norm(target - expected)))
                normal_z.append(float(planner._normals_t[0, int(p.members_t[planner.contact[0, 0]]), 2]))
                if len(normal_z) > steps:
                    break
        assert len(normal_z) > steps, "the push phase was not reached"
        return np.array(normal_z), weights, np.array(upright)

    rolled, w_default, off = plan(PlannerConfig())
    held, w_round, _ = plan(PlannerConfig(round_orientation_weight=2.0))
    assert w_default == {0: {0.05}, 1: {0.05}} and w_round == {0: {0.05}, 1: {2.0}}, (w_default, w_round)
    assert rolled.min() < -0.45, rolled.min()
    assert held.min() > rolled.min() + 0.15, (held.min(), rolled.min())
    upright_z, _, level = plan(PlannerConfig(round_orientation_weight=2.0, round_upright=True))
    assert upright_z.min() > -0.28, upright_z.min()
    assert level.size >= 10 and level.max() < 1e-5, level  # float32 FK
    assert off.max() > 1e-3  # without the option the target is another: the point facing the push direction
