"""The learned controller's pieces: torch FK of the skin, local pairs, the iterated policy (with an oracle model)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mgwarp.control.learned import LearnedPolicy, PolicyConfig
from mgwarp.data.local import LocalPairs
from mgwarp.kinematics import Kinematics


def _random_q(robot, n: int, seed: int) -> torch.Tensor:
    return torch.as_tensor(robot.sample_q(n, seed=seed, margin=0.05))


def test_torch_fk_matches_warp_fk(robot, skin):
    kin = Kinematics(robot, skin)
    q = _random_q(robot, 16, seed=3)
    for dtype, tol in ((torch.float64, 1e-5), (torch.float32, 1e-5)):
        m_torch = kin.torch_fk(dtype=dtype)(q.to(dtype))
        assert m_torch.shape == (16, skin.n_points, 3) and m_torch.dtype == dtype
        np.testing.assert_allclose(m_torch.double().numpy(), kin.points(q).double().numpy(), atol=tol, rtol=0)


def test_torch_fk_gradient_matches_finite_differences(robot, skin):
    kin = Kinematics(robot, skin)
    fk = kin.torch_fk(dtype=torch.float64)
    q = _random_q(robot, 2, seed=5).double().requires_grad_(True)
    weights = torch.randn((2, skin.n_points, 3), dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    (fk(q) * weights).sum().backward()
    h = 1e-6
    fd = torch.zeros_like(q)
    with torch.no_grad():
        for j in range(q.shape[1]):
            e = torch.zeros_like(q)
            e[:, j] = h
            fd[:, j] = ((fk(q + e) - fk(q - e)) * weights).sum((1, 2)) / (2 * h)
    np.testing.assert_allclose(q.grad.numpy(), fd.numpy(), rtol=1e-6, atol=1e-6)


def test_torch_fk_rejects_bad_q(robot, skin):
    fk = Kinematics(robot, skin).torch_fk()
    with pytest.raises(ValueError, match="q must be"):
        fk(torch.zeros(3, robot.dof_count + 1))


def test_local_pairs_shapes_ranges_and_exact_dm(robot, skin):
    states = robot.sample_q(5, seed=1, margin=0.1)
    src = LocalPairs(robot, skin, 64, states=states, scale_min=1e-3, scale_max=0.02, p_move=0.5, batches=2)
    batches = list(src)
    assert len(batches) == len(src) == 2
    again = list(src)  # a finite stream gives the same batches on every pass
    lo, hi = (torch.as_tensor(x) for x in robot.sampling_limits.T)
    kin = Kinematics(robot, skin)
    for b, b2 in zip(batches, again, strict=True):
        assert b.q0.shape == b.dq.shape == (64, robot.dof_count)
        assert b.m0.shape == b.dm.shape == (64, skin.n_points, 3)
        torch.testing.assert_close(b.dq, b2.dq)
        # q0 is one of the pool's states (no jitter), q0 + dq within the limits
        d = (b.q0[:, None] - torch.as_tensor(states)[None]).abs().amax(-1).min(dim=1).values
        assert float(d.max()) < 1e-6
        q1 = b.q0 + b.dq
        assert bool(((q1 >= lo - 1e-6) & (q1 <= hi + 1e-6)).all())
        assert float(b.dq.abs().max()) < 0.02 * 6  # scale_max times a normal draw
        assert bool((b.dq != 0).any(dim=1).all())  # every pair moves some joint
        torch.testing.assert_close(b.m0, kin.points(b.q0))
        torch.testing.assert_close(b.m0 + b.dm, kin.points(q1), atol=1e-6, rtol=0)
    # endless and uniform: q0 inside the margin, epochs differ
    src = LocalPairs(robot, skin, 32, margin=0.05)
    src.set_epoch(0)
    b0 = next(iter(src))
    src.set_epoch(1)
    b1 = next(iter(src))
    assert bool(((b0.q0 >= lo + 0.05 - 1e-6) & (b0.q0 <= hi - 0.05 + 1e-6)).all())
    assert not torch.equal(b0.q0, b1.q0)


def test_local_pairs_reject_bad_arguments(robot, skin):
    with pytest.raises(ValueError, match="scale_min"):
        LocalPairs(robot, skin, 8, scale_min=0.1, scale_max=0.01)
    with pytest.raises(ValueError, match="outside"):
        LocalPairs(robot, skin, 8, states=np.full((2, robot.dof_count), 50.0, np.float32))
    with pytest.raises(ValueError, match="p_move"):
        LocalPairs(robot, skin, 8, p_move=0.0)


class _Oracle:
    """dq = J(q*)^+ dM (+ bias): the pseudo-inverse of a central-difference Jacobian at one configuration."""

    def __init__(self, kin: Kinematics, q_ref: torch.Tensor, bias: float = 0.0):
        h, n = 1e-3, q_ref.shape[0]
        cols = []
        for j in range(n):
            e = torch.zeros(n)
            e[j] = h
            cols.append(((kin.points(q_ref + e) - kin.points(q_ref - e)) / (2 * h)).reshape(-1))
        self.pinv = torch.linalg.pinv(torch.stack(cols, 1).double()).float()  # (n, 3N)
        self.bias = bias

    def __call__(self, m0: torch.Tensor, dm: torch.Tensor) -> torch.Tensor:
        return dm.reshape(dm.shape[0], -1) @ self.pinv.T + self.bias


def test_policy_with_oracle_converges_to_reachable_target(robot, skin):
    kin = Kinematics(robot, skin)
    q0 = _random_q(robot, 1, seed=11)
    q_goal = q0 + 0.05 * torch.randn(q0.shape, generator=torch.Generator().manual_seed(2))
    mg = kin.points(q_goal)
    lo, hi = robot.joint_limits.T
    policy = LearnedPolicy(_Oracle(kin, q0[0]), kin.points, lo, hi, PolicyConfig(iterations=3, max_step=0.02))
    q = q0.clone()
    errors = []
    for _ in range(30):
        q = policy.step(q, kin.points(q), mg)
        errors.append(float((kin.points(q) - mg).norm(dim=-1).max()))
    assert errors[-1] < 1e-4, errors  # the FK feedback removes the error of the constant Jacobian
    assert float((kin.points(q0) - mg).norm(dim=-1).max()) > 0.02
    # the step limit holds
    q1 = policy.step(q0, kin.points(q0), mg)
    assert float((q1 - q0).abs().max()) <= 0.02 + 1e-6


def test_policy_structural_zero_gives_no_motion_at_zero_dm(robot, skin):
    kin = Kinematics(robot, skin)
    q0 = _random_q(robot, 4, seed=12)
    m0 = kin.points(q0)
    lo, hi = robot.joint_limits.T
    oracle = _Oracle(kin, q0[0], bias=0.01)
    with_zero = LearnedPolicy(oracle, kin.points, lo, hi, PolicyConfig(iterations=2, structural_zero=True))
    torch.testing.assert_close(with_zero.step(q0, m0, m0), q0, atol=1e-6, rtol=0)
    without = LearnedPolicy(oracle, kin.points, lo, hi, PolicyConfig(iterations=1, structural_zero=False))
    assert float((without.step(q0, m0, m0) - q0).abs().max()) > 0.005
    # query_scale leaves a linear model's answer unchanged
    scaled = LearnedPolicy(oracle, kin.points, lo, hi, PolicyConfig(iterations=1, query_scale=4.0))
    mg = kin.points(q0 + 0.003)
    plain = LearnedPolicy(oracle, kin.points, lo, hi, PolicyConfig(iterations=1))
    torch.testing.assert_close(scaled.step(q0, m0, mg), plain.step(q0, m0, mg), atol=1e-5, rtol=0)


def test_policy_rejects_bad_inputs(robot, skin):
    kin = Kinematics(robot, skin)
    lo, hi = robot.joint_limits.T
    policy = LearnedPolicy(lambda m, d: torch.zeros(m.shape[0], robot.dof_count), kin.points, lo, hi)
    q = _random_q(robot, 2, seed=0)
    m = kin.points(q)
    with pytest.raises(ValueError, match="q must be"):
        policy.step(q[:, :3], m, m)
    with pytest.raises(ValueError, match="NaN"):
        policy.step(q, m, m * float("nan"))
    with pytest.raises(ValueError, match="iterations"):
        PolicyConfig(iterations=0)


@pytest.mark.slow
def test_train_local_smoke(tmp_path):
    from mgwarp.model.checkpoint import load_model
    from mgwarp.train.config import LocalTrainConfig
    from mgwarp.train.local import train_local

    for loss, states in (("rel+morph", "around"), ("joint", "uniform")):
        out = tmp_path / loss.replace("+", "_")
        cfg = LocalTrainConfig(
            out=str(out), steps=3, batch_size=8, width=16, depth=1, encoder_hidden=8, loss=loss, states=states
        )
        record = train_local(cfg)
        assert (out / "skin.npz").is_file() and (out / "train_local.json").is_file()
        assert np.isfinite(record["final"]["5mm_oneshot_ratio_median"])
        assert load_model(out / "model.safetensors").config.width == 16


@pytest.mark.slow
def test_workspace_states_put_both_hands_over_the_table(robot, skin):
    """The shipped model's training states (``--states workspace``): the configurations (of 40 x 20,000 drawn; at
    most 20,000 kept) within the limits whose hand MPs' centres lie over the table in front, checked on a sample by
    a fresh FK."""
    from mgwarp.kinematics import Kinematics
    from mgwarp.sim import SceneConfig
    from mgwarp.train.local import state_pool

    states, table = state_pool("workspace", robot, skin, seed=0)
    assert table == SceneConfig().table_height and 5000 < len(states) <= 20000 and states.shape[1] == robot.dof_count
    lo, hi = robot.joint_limits.T
    assert np.all(states >= lo) and np.all(states <= hi)
    m = Kinematics(robot, skin).points(states[::100])
    for region in ("left_hand", "right_hand"):
        c = m[:, skin.region_indices(region)].mean(1)
        assert np.all((c[:, 0] > 0.15) & (c[:, 0] < 0.65) & (np.abs(c[:, 1]) < 0.45))
        assert np.all((c[:, 2] > table) & (c[:, 2] < table + 0.30))


@pytest.mark.slow
def test_train_local_command_writes_a_run_the_controllers_load(tmp_path, capsys):
    """``mgwarp train-local`` (the command of the shipped model, mgwarp/assets/learned_small.json) on states around
    the tasks' start pose (one given by --start-pose), without skin on the links --skin-exclude names: its options
    reach LocalTrainConfig and the run folder holds the model, its skin and its record."""
    from mgwarp import Skin
    from mgwarp.cli import main
    from mgwarp.model.checkpoint import load_model
    from mgwarp.train.config import LocalTrainConfig
    from mgwarp.train.local import load_robot, state_pool

    out = tmp_path / "local"
    argv = ["train-local", "--out", str(out), "--steps", "2", "--batch-size", "8", "--width", "16", "--depth", "1"]
    argv += ["--encoder-hidden", "8", "--states", "around", "--no-train-zero", "--eval-every", "2"]
    argv += ["--skin-exclude", "left_hand, right_fore*", "--start-pose", "left_elbow=-0.5,right_wrist_pitch=0.2"]
    assert main(argv) == 0
    record = json.loads((out / "train_local.json").read_text())
    assert record["config"]["states"] == "around" and record["config"]["train_zero"] is False
    assert record["config"]["steps"] == 2 and "step 2 " in capsys.readouterr().out
    skin = Skin.load(out / "skin.npz")
    counts = skin.counts_by_region()
    assert counts.get("left_hand", 0) == counts.get("right_forearm", 0) == 0 and counts["right_hand"] > 0
    robot = load_robot(LocalTrainConfig(**record["config"]))
    assert robot.start_pose == {"left_elbow": -0.5, "right_wrist_pitch": 0.2}
    (q,), _ = state_pool("around", robot, skin)
    assert q[robot.joint_names.index("left_elbow")] == pytest.approx(-0.5)
    assert q[robot.joint_names.index("right_elbow")] == pytest.approx(-0.9)  # START_POSES where none is given
    assert load_model(out / "model.safetensors").config.width == 16
    with pytest.raises(SystemExit):
        main(["train-local", "--out", str(out), "--loss", "huber"])
    assert "invalid choice: 'huber'" in capsys.readouterr().err


@pytest.mark.slow
def test_shipped_small_model_tracks_the_plan_alone(robot):
    """The shipped CPU model, the network alone with FK feedback, on the first 120 steps of the sequential task:
    a broken model (or the old one-shot law) leaves contact points centimetres from the plan."""
    from mgwarp import Skin
    from mgwarp.control.controllers import make_controller
    from mgwarp.control.tasks import make_task, run_task

    skin = Skin.sample(robot)
    controller = make_controller("learned", robot, skin)  # the shipped model, PolicyConfig() (4 evaluations)
    result = run_task(make_task("sequential", robot), robot, skin, controller, max_steps=120)
    errors = [e for row in result.log["contact_error"] for e in row.values()]
    assert errors, "no push started within 120 steps"
    assert max(errors) < 2e-3, max(errors)


def test_shipped_model_names_its_skin_and_refuses_another(robot, skin):
    """The shipped model carries its skin (``learned_small.skin.npz``): the default skin passes, the skin of
    another seed is refused by name, and ``checkpoint_skin`` finds it."""
    from mgwarp import Skin
    from mgwarp.control.controllers import SHIPPED_MODEL, checkpoint_skin, make_controller
    from mgwarp.skin import SkinError

    assert checkpoint_skin(SHIPPED_MODEL, robot).point_difference(skin) is None
    make_controller("learned", robot, skin)
    other = Skin.sample(robot, seed=1)
    with pytest.raises((SkinError, ValueError), match="skin|MPs"):
        make_controller("learned", robot, other)
