"""Collision-free local pairs (``mgwarp train-local --clearance``): every start and target of a batch is
clear of self-contact and of the table by brute force, the screen that skips checks keeps what a full check keeps,
and the workspace pool keeps its size."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mgwarp.collision import MP_RADIUS, Clearance, Table
from mgwarp.data.local import LocalPairs
from mgwarp.data.traversal import clearance_pairs
from mgwarp.kinematics import Kinematics
from mgwarp.train.config import LocalTrainConfig
from mgwarp.train.local import make_source, pair_clearance, state_pool

AMBIGUITY = 2e-6  # [m] float32 kernel vs the float64 reference: distances this close to 20 mm are not judged


def _brute(robot, skin, q) -> tuple[np.ndarray, np.ndarray]:
    """Float64 all-MP-pairs reference: ``(closest checked MP-pair distance [m], deepest table reach [m])`` per
    configuration, the table being the scene's default top (0.75 m) over x 0.2-0.7 m, |y| <= 0.5 m."""
    pairs = clearance_pairs(robot, skin).pairs
    x = np.asarray(Kinematics(robot, skin).points(np.asarray(q, dtype=np.float32)), dtype=np.float64)
    closest = np.full(len(x), np.inf)
    for a, b in pairs:
        d = np.linalg.norm(x[:, skin.link == a][:, :, None] - x[:, skin.link == b][:, None, :], axis=-1)
        closest = np.minimum(closest, d.min(axis=(1, 2)))
    over = (np.abs(x[..., 0] - 0.45) <= 0.25) & (np.abs(x[..., 1]) <= 0.5)
    depth = np.where(over, 0.75 - (x[..., 2] - MP_RADIUS), 0.0).max(axis=-1).clip(min=0.0)
    return closest, depth


def _starts_and_targets(source, n_batches: int) -> tuple[np.ndarray, np.ndarray]:
    it = iter(source)
    batches = [next(it) for _ in range(n_batches)]
    q0 = torch.cat([b.q0 for b in batches]).numpy()
    return q0, q0 + torch.cat([b.dq for b in batches]).numpy()


def _assert_clear(robot, skin, q) -> None:
    closest, depth = _brute(robot, skin, q)
    assert np.all(closest > 2 * MP_RADIUS - AMBIGUITY), f"{np.sum(closest <= 2 * MP_RADIUS)} in self-contact"
    assert np.all(depth <= AMBIGUITY), f"{np.sum(depth > 0)} in the table, {1e3 * depth.max():.2f} mm deep"


@pytest.mark.parametrize("kind", ["uniform", "around"])
def test_train_local_pairs_with_clearance_are_collision_free(robot, skin, kind):
    """train-local's source with --clearance (uniform draws, and the start pose jittered by 0.4 rad): no start and no
    target in self-contact (MP centres of a checked link pair closer than 20 mm) or in the table, by brute force;
    the same draws without it (the default) collide (45% / 64% of the states: the check is not vacuous)."""
    cfg = LocalTrainConfig(states=kind, batch_size=64, clearance=True)
    source = make_source(cfg, robot, skin)
    for q in _starts_and_targets(source, 2):
        _assert_clear(robot, skin, q)
    assert source.rejected > 0 and source.drawn >= 128 + source.rejected
    plain = make_source(LocalTrainConfig(states=kind, batch_size=64), robot, skin)
    assert plain.clearance is None
    for q in _starts_and_targets(plain, 1):
        closest, depth = _brute(robot, skin, q)
        assert np.mean((closest < 2 * MP_RADIUS) | (depth > 0)) > 0.2


def test_a_pool_keeps_only_its_clear_states_and_every_target_is_clear(robot, skin):
    """A small pool of uniform states: the colliding ones are dropped once (brute force agrees on every state),
    and every target drawn from the rest is clear by brute force."""
    states = robot.sample_q(64, seed=11, margin=0.05)
    clearance = Clearance(skin, clearance_pairs(robot, skin), Table())
    source = LocalPairs(robot, skin, 48, states=states, margin=0.05, seed=2, clearance=clearance)
    closest, depth = _brute(robot, skin, states)
    clear = (closest >= 2 * MP_RADIUS) & (depth <= 0)
    judged = (np.abs(closest - 2 * MP_RADIUS) > AMBIGUITY) & ((depth == 0) | (depth > AMBIGUITY))
    assert 0 < clear.sum() < len(states) and source.states_dropped == len(states) - len(source.states)
    kept = {tuple(s) for s in source.states.numpy()}
    assert all((tuple(s) in kept) == c for s, c, j in zip(states, clear, judged, strict=True) if j)
    q0, q1 = _starts_and_targets(source, 3)
    assert {tuple(s) for s in q0} <= kept
    _assert_clear(robot, skin, q1)
    assert source.screened > 0  # some targets were passed without a check, and brute force agrees with them


@pytest.mark.parametrize("jitter", [0.0, 0.3])
def test_the_screen_keeps_exactly_what_a_check_of_every_target_keeps(robot, skin, jitter):
    """Targets that move no MP far enough to collide are passed unchecked; with that screen off (every target
    checked by the kernel) the stream is the same, pair for pair."""
    states = robot.sample_q(32, seed=5, margin=0.05)
    clearance = Clearance(skin, clearance_pairs(robot, skin), Table())

    def stream(screen: bool):
        src = LocalPairs(robot, skin, 64, states=states, state_noise=jitter, margin=0.05, seed=4, clearance=clearance)
        if not screen:
            src._sure = lambda slack, m0, m1: torch.zeros(len(m0), dtype=torch.bool)
        it = iter(src)
        return [next(it) for _ in range(3)], src

    (screened, a), (checked, b) = stream(True), stream(False)
    assert a.screened > 0 and b.screened == 0 and a.rejected == b.rejected > 0
    for x, y in zip(screened, checked, strict=True):
        assert torch.equal(x.q0, y.q0) and torch.equal(x.dq, y.dq) and torch.equal(x.dm, y.dm)


def test_clearance_errors_name_the_problem(robot, skin):
    other = skin.subset(np.arange(skin.n_points - 1))
    with pytest.raises(ValueError, match="another skin"):
        LocalPairs(robot, skin, 8, clearance=Clearance(other, clearance_pairs(robot, other), Table()))
    q = robot.sample_q(1, seed=0)
    i = robot.joint_names.index  # the right forearm swung into the torso (tests/test_collision.py)
    from mgwarp.control.tasks import default_q0

    q[0] = default_q0(robot)
    for name, value in {"right_shoulder_pitch": 0.0, "right_shoulder_roll": 0.0, "right_shoulder_yaw": 0.75}.items():
        q[0, i(name)] = value
    q[0, i("right_elbow")] = -1.5
    with pytest.raises(ValueError, match="none of the 1 states is collision-free"):
        LocalPairs(robot, skin, 8, states=q, clearance=Clearance(skin, clearance_pairs(robot, skin), Table()))


def test_recorded_runs_keep_their_data_and_the_cli_switches_it_on(robot, skin):
    """A run recorded before the option reads back as it was trained (no clearance); --clearance reaches the
    config (off by default); a robot file is checked for self-contact only (its table is its task's)."""
    import argparse

    from mgwarp.cli.train import register

    assert LocalTrainConfig.from_record({"states": "workspace", "steps": 5}).clearance is False
    assert LocalTrainConfig.from_record({"clearance": True, "unknown": 1}).clearance is True

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    assert parser.parse_args(["train-local"]).clearance is False
    assert parser.parse_args(["train-local", "--clearance"]).clearance is True
    assert pair_clearance(LocalTrainConfig(), robot, skin) is None
    assert pair_clearance(LocalTrainConfig(clearance=True), robot, skin).table == Table()
    assert pair_clearance(LocalTrainConfig(clearance=True, robot="other.urdf"), robot, skin).table is None


@pytest.mark.slow
def test_the_collision_free_workspace_pool_is_as_large_and_clear(robot, skin):
    """The shipped model's pool (--states workspace) with clearance: as many states as without it (6,986 for seed
    0), every one clear by brute force on a sample, the hands still over the table; without it 3 in 4 collide."""
    clearance = Clearance(skin, clearance_pairs(robot, skin), Table())
    plain, table = state_pool("workspace", robot, skin, seed=0)
    clear, _ = state_pool("workspace", robot, skin, seed=0, clearance=clearance)
    assert len(clear) == len(plain) > 5000
    _assert_clear(robot, skin, clear[::40])
    closest, depth = _brute(robot, skin, plain[::40])
    assert np.mean((closest < 2 * MP_RADIUS) | (depth > 0)) > 0.5
    m = Kinematics(robot, skin).points(clear[::40])
    for region in ("left_hand", "right_hand"):
        c = m[:, skin.region_indices(region)].mean(1)
        assert np.all((c[:, 0] > 0.15) & (c[:, 0] < 0.65) & (np.abs(c[:, 1]) < 0.45))
        assert np.all((c[:, 2] > table) & (c[:, 2] < table + 0.30))
