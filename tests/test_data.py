"""Traversal, pairs, splits, shard store (resume, corruption) and the torch batch sources."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
import torch
import warp as wp
from scipy import stats

from mgwarp import Skin
from mgwarp.cli import main
from mgwarp.data.pairs import IntervalMixture, assign_splits, build_pairs, build_pairs_many, round_pairs
from mgwarp.data.report import split_report
from mgwarp.data.store import Dataset, DatasetError, generate_dataset
from mgwarp.data.stream import DatasetPairs, InGraphBatch, OnTheFlyPairs
from mgwarp.data.traversal import (
    TraversalConfig,
    TraversalRunner,
    plan_traversal,
    plan_traversals,
    run_traversals,
    tracked_points,
    traversal_waypoints,
)
from mgwarp.kinematics import Kinematics

SMALL = TraversalConfig(steps=200)


@pytest.fixture(scope="module")
def small_skin(robot):
    return Skin.sample(robot, spacing=0.05)


def _generate(path, robot, skin, **kw):
    kw.setdefault("n_pairs", 1500)
    return generate_dataset(
        path, robot=robot, skin=skin, seed=7, traversal=SMALL, traversals_per_shard=4, progress=False, **kw
    )


def test_targets_are_2mm_apart(robot, skin):
    points = tracked_points(skin, SMALL.tracked_regions)
    assert len(points) == 4
    _, targets = plan_traversal(robot, skin, points, SMALL, seed=0, traversal_id=3)
    step = np.linalg.norm(np.diff(targets, axis=0), axis=-1).max(axis=1)  # largest tracked-MP move per step
    assert targets.shape == (SMALL.steps, 4, 3)
    assert step.max() <= 0.002 * 1.01  # 2 mm, measured on a 128-sample path per segment
    assert abs(np.median(step) - 0.002) < 2e-5


def test_waypoints_are_the_published_splitmix64_stream(robot, device):
    from tests.reference import traversal_waypoint

    lo, hi = robot.sampling_limits.T
    lo, hi = (lo + SMALL.margin).astype(np.float32), (hi - SMALL.margin).astype(np.float32)
    ids = [0, 7, 2**40 + 3]  # ids past 32 bits (on-the-fly rounds number them so)
    got = traversal_waypoints(robot, SMALL, 5, ids, 4, device=device)
    assert got.shape == (3, 4, robot.dof_count)
    for row, t in enumerate(ids):
        for j in range(4):
            np.testing.assert_allclose(got[row, j], traversal_waypoint(5, t, j, lo, hi), rtol=0, atol=1e-6)
    assert np.all(got >= lo) and np.all(got < hi)
    other_seed = traversal_waypoints(robot, SMALL, 6, ids, 4, device=device)
    assert np.abs(other_seed - got).min() > 0  # no coordinate repeats across seeds


def test_planning_kernel_equals_numpy_planning_segment_by_segment(robot, skin, device):
    from tests.reference import plan_traversal_sequential

    points = tracked_points(skin, SMALL.tracked_regions)
    kin = Kinematics(robot, skin)
    config = TraversalConfig(steps=300, spacing=0.05)  # 11-14 segments per traversal
    ids = [5, 0, 11, 3]
    q_start, targets = plan_traversals(robot, skin, points, config, seed=2, traversal_ids=ids, device=device)
    q_start, targets = q_start.numpy(), targets.numpy()
    assert q_start.shape == (4, robot.dof_count) and targets.shape == (300, 4, len(points), 3)
    waypoints = traversal_waypoints(robot, config, 2, ids, 24)
    tol = 0 if device == "cpu" else 2e-6  # CUDA contracts float ops into FMAs: the last bits may differ
    for col in range(len(ids)):
        q_ref, targets_ref = plan_traversal_sequential(robot, kin, points, config, waypoints[col])
        np.testing.assert_allclose(q_start[col], q_ref, rtol=0, atol=tol)
        np.testing.assert_allclose(targets[:, col], targets_ref, rtol=0, atol=tol)
    held: list = []
    q_alone, alone = plan_traversals(robot, skin, points, config, 2, [11], device, temporaries=held)
    np.testing.assert_array_equal(alone.numpy()[:, 0], targets[:, 2])  # independent of the batch it is planned in
    np.testing.assert_array_equal(q_alone.numpy()[0], q_start[2])
    # every array the planning kernel reads besides the robot's: 6 scratch arrays, the MP subset, range and keys
    assert len(held) == 11 and all(isinstance(a, wp.array) and a.device == wp.get_device(device) for a in held)


def test_traversal_tracks_targets_and_records_states(robot, small_skin, device):
    batch = run_traversals(robot, small_skin, np.arange(4), TraversalConfig(steps=60), seed=1, device=device)
    q, err = batch.q.numpy(), batch.tracking_error.numpy()
    assert q.shape == (60, 4, robot.dof_count) and np.isfinite(q).all()
    lo, hi = robot.joint_limits.T
    assert np.all(q >= lo - 1e-6) and np.all(q <= hi + 1e-6)
    assert np.median(err) < 1e-5 and np.percentile(err, 90) < 1e-3  # the arms follow targets moving 2 mm per step
    assert np.abs(np.diff(q, axis=0)).max() > 0  # and they do move
    again = run_traversals(robot, small_skin, np.array([2]), TraversalConfig(steps=60), seed=1, device=device)
    np.testing.assert_allclose(again.q.numpy()[:, 0], q[:, 2], atol=1e-5)  # a traversal depends on its id only


def test_holding_pinned_dofs_keeps_traversals_on_their_targets_near_the_limits(robot, small_skin, device):
    """Near the joint limits the projected IK step loses the 2 mm targets by tens of mm; holding the pinned dofs
    keeps the worst states within a few mm (measured on 32 traversals: max 55 -> 6.6 mm, p99 35 -> 3.9 mm) and
    the typical state where it was. Datasets keep the projected step unless asked (manifests as before)."""
    ids = np.arange(32)
    err = {
        hold: run_traversals(
            robot, small_skin, ids, TraversalConfig(hold_pinned=hold), seed=0, device=device
        ).tracking_error.numpy()
        for hold in (False, True)
    }
    assert err[False].max() > 0.02  # the stall exists in these traversals
    assert err[True].max() < 0.25 * err[False].max()
    assert np.percentile(err[True], 99) < 0.25 * np.percentile(err[False], 99)
    assert np.median(err[True]) < 1.1 * np.median(err[False])
    assert "hold_pinned" not in TraversalConfig().to_dict()
    assert TraversalConfig(hold_pinned=True).to_dict()["hold_pinned"] is True


def test_a_reused_runner_cut_into_steps_equals_fresh_traversals(robot, small_skin, device):
    """A TraversalRunner round equals run_traversals on its ids bit for bit, however it is cut into advance()
    calls and after an abandoned round; its slots take turns; misuse is refused."""
    config = TraversalConfig(steps=40)
    runner = TraversalRunner(robot, small_skin, 3, config, seed=5, device=device, slots=2)
    with pytest.raises(RuntimeError, match="no round started"):
        runner.advance()
    runner.start([7, 8, 9])
    assert runner.advance(15) == 25 and runner.steps_left == 25
    with pytest.raises(RuntimeError, match="not finished"):
        runner.result()
    runner.start([3, 4, 5])  # abandons the round above half way
    for chunk in (1, 0, 6, 13):
        runner.advance(chunk)
    assert runner.advance() == 0
    first = runner.result()
    first_q = first.q.numpy().copy()
    want = run_traversals(robot, small_skin, np.array([3, 4, 5]), config, seed=5, device=device)
    np.testing.assert_array_equal(first_q, want.q.numpy())
    np.testing.assert_array_equal(first.tracking_error.numpy(), want.tracking_error.numpy())
    runner.start([0, 1, 2])
    runner.advance()
    second = runner.result()
    assert second.q.ptr != first.q.ptr  # the other slot: the first round's states are still there
    np.testing.assert_array_equal(first.q.numpy(), first_q)
    want = run_traversals(robot, small_skin, np.array([0, 1, 2]), config, seed=5, device=device)
    np.testing.assert_array_equal(second.q.numpy(), want.q.numpy())
    runner.start([6, 7, 8])  # the third round reuses the first slot
    runner.advance()
    assert runner.result().q.ptr == first.q.ptr
    with pytest.raises(ValueError, match="has 3 traversals"):
        runner.start([1, 2])


def test_interval_histogram_follows_the_mixture():
    mixture = IntervalMixture()
    k, p = mixture.pmf()
    assert k[0] == 10 and k[-1] == 150 and np.isclose(p.sum(), 1.0)
    sample = mixture.sample(np.random.default_rng(0), 200_000)
    counts = np.bincount(sample - 10, minlength=len(k))
    assert stats.chisquare(counts, p * len(sample)).pvalue > 1e-3
    pairs = build_pairs(400, mixture, np.random.default_rng(1))
    interval = pairs[:, 1] - pairs[:, 0]
    assert interval.min() >= 10 and interval.max() <= 150 and pairs[:, 1].max() < 400


@pytest.mark.parametrize("per_state", [1, 3])
def test_round_pairs_follow_the_pairs_rule_on_the_device(device, per_state):
    """``round_pairs`` (torch, one round on the device) gives ``build_pairs_many``'s pairs for the same uniforms."""
    steps, n, mixture = 160, 5, IntervalMixture()
    rngs = [np.random.default_rng([9, t, 1]) for t in range(n)]
    want, owner = build_pairs_many(steps, mixture, rngs, per_state)
    rngs = [np.random.default_rng([9, t, 1]) for t in range(n)]  # the same draws again, as build_pairs_many takes them
    uniform = np.stack([rng.random(steps * per_state) for rng in rngs]).reshape(n, steps, per_state)
    torch_device = wp.device_to_torch(device)
    got = round_pairs(torch.as_tensor(uniform, device=torch_device), steps, mixture)
    assert got.device == torch.device(torch_device) and got.dtype == torch.int64
    expected = np.stack([want[:, 0] * n + owner, want[:, 1] * n + owner], axis=1)
    np.testing.assert_array_equal(got.cpu().numpy(), expected)


def test_several_pairs_per_state_reuse_states_without_repeats():
    mixture = IntervalMixture()
    one = build_pairs(300, mixture, np.random.default_rng(3))
    np.testing.assert_array_equal(one, build_pairs(300, mixture, np.random.default_rng(3), per_state=1))
    four = build_pairs(300, mixture, np.random.default_rng(3), per_state=4)
    k = four[:, 1] - four[:, 0]
    assert k.min() >= mixture.low and k.max() <= mixture.high and four[:, 1].max() < 300
    assert len(np.unique(four, axis=0)) == len(four)  # no pair twice
    assert 3.0 * len(one) < len(four) <= 4 * len(one) + 100
    assert np.bincount(four[:, 0]).max() <= 4
    with pytest.raises(ValueError, match="per_state"):
        build_pairs(300, mixture, np.random.default_rng(3), per_state=0)


@pytest.mark.parametrize("per_state", [1, 4])
def test_pairs_of_many_traversals_equal_one_call_per_traversal(per_state):
    """``build_pairs_many`` against the rule written out with ``Generator.choice``, one traversal at a time."""
    mixture, steps = IntervalMixture(), 200
    k, p = mixture.pmf()
    want, owners = [], []
    for t in range(7):
        start = np.repeat(np.arange(steps), per_state)
        goal = start + np.random.default_rng([5, t, 1]).choice(k, size=len(start), p=p)
        start, goal = start[goal < steps], goal[goal < steps]
        if per_state > 1:
            code = np.unique(start * steps + goal)
            start, goal = code // steps, code % steps
        want.append(np.stack([start, goal], axis=1))
        owners.append(np.full(len(start), t))
    pairs, owner = build_pairs_many(steps, mixture, [np.random.default_rng([5, t, 1]) for t in range(7)], per_state)
    np.testing.assert_array_equal(pairs, np.concatenate(want))
    np.testing.assert_array_equal(owner, np.concatenate(owners))
    assert pairs.dtype == np.int32 and owner.dtype == np.int64


def test_splits_are_98_1_1_and_deterministic():
    split = assign_splits(1000, seed=3)
    assert np.bincount(split).tolist() == [980, 10, 10]
    np.testing.assert_array_equal(split, assign_splits(1000, seed=3))
    assert np.bincount(assign_splits(5, seed=0), minlength=3).min() >= 1


def test_dataset_splits_are_disjoint_and_pairs_stay_in_their_traversal(robot, small_skin, tmp_path):
    _generate(tmp_path / "ds", robot, small_skin)
    ds = Dataset(tmp_path / "ds")
    assert ds.n_pairs == 1500
    parts = {s: ds.split(s) for s in ("train", "val", "test")}
    ids = [set(parts[s].traversal_id.tolist()) for s in parts]
    assert not (ids[0] & ids[1]) and not (ids[0] & ids[2]) and not (ids[1] & ids[2])
    assert sum(len(parts[s].pairs) for s in parts) == 1500
    for data in parts.values():
        start, goal = data.pairs[:, 0], data.pairs[:, 1]
        assert np.all(start // SMALL.steps == goal // SMALL.steps)
        np.testing.assert_array_equal(goal - start, data.interval)
    assert ds.mixture == IntervalMixture()  # the mixture the pairs were drawn with, read back from the manifest
    wide = IntervalMixture(means=(30.0, 90.0), stds=(5.0, 30.0), weights=(0.5, 0.5), low=12, high=140)
    assert IntervalMixture.from_dict(json.loads(json.dumps(wide.to_dict()))) == wide
    report = split_report(tmp_path / "ds", tmp_path / "report", max_pairs=200)
    assert (tmp_path / "report" / "split_distributions.png").stat().st_size > 0
    assert report["pairs"] == {s: len(parts[s].pairs) for s in parts}  # the split's size, not the draw's
    assert report["pairs_drawn"]["train"] == 200 < report["pairs"]["train"]
    assert report["features"]["interval"]["val"]["ks_pvalue_vs_train"] > 1e-4


def test_resume_after_interruption_gives_the_same_dataset(robot, small_skin, tmp_path):
    full = _generate(tmp_path / "full", robot, small_skin)
    part = _generate(tmp_path / "part", robot, small_skin, max_shards=2)
    assert not part["complete"] and len(part["shards"]) == 2
    (tmp_path / "part" / "shard_00002.npz12345.tmp").write_bytes(b"half-written")  # a kill mid-write
    stale = tmp_path / "part" / ".shard_00002.npz.x8k2m1qz.tmp"  # what fileio.atomic_write leaves when killed
    stale.write_bytes(b"half-written")
    with pytest.raises(DatasetError, match="resume"):
        _generate(tmp_path / "part", robot, small_skin)
    resumed = _generate(tmp_path / "part", robot, small_skin, resume=True)
    assert resumed["complete"] and not stale.exists()
    assert [s["sha256"] for s in resumed["shards"]] == [s["sha256"] for s in full["shards"]]
    with pytest.raises(DatasetError, match="different settings"):
        _generate(tmp_path / "part", robot, small_skin, resume=True, n_pairs=1600)


@pytest.mark.slow
def test_worker_processes_write_the_same_dataset(robot, small_skin, tmp_path):
    """Shards made by two spawned worker processes, also when resuming, equal those of one process."""
    full = _generate(tmp_path / "one", robot, small_skin, n_pairs=2500)
    assert len(full["shards"]) >= 5
    two = _generate(tmp_path / "two", robot, small_skin, n_pairs=2500, workers=2)
    assert two == full
    part = _generate(tmp_path / "part", robot, small_skin, n_pairs=2500, workers=2, max_shards=3)
    assert [s["sha256"] for s in part["shards"]] == [s["sha256"] for s in full["shards"][:3]]
    resumed = _generate(tmp_path / "part", robot, small_skin, n_pairs=2500, workers=2, resume=True)
    assert resumed["shards"] == full["shards"] and resumed["complete"]
    with pytest.raises(ValueError, match="workers must be an integer >= 1"):
        _generate(tmp_path / "bad", robot, small_skin, workers=0)
    assert not (tmp_path / "bad").exists()


def test_corrupt_or_missing_dataset_files_give_clear_errors(robot, small_skin, tmp_path):
    _generate(tmp_path / "ds", robot, small_skin)
    with open(tmp_path / "ds" / "shard_00001.npz", "r+b") as f:
        f.seek(100)
        f.write(b"\x00garbage\x00")
    with pytest.raises(DatasetError, match="shard_00001.npz is corrupt"):
        Dataset(tmp_path / "ds")
    with pytest.raises(DatasetError, match="not a dataset folder"):
        Dataset(tmp_path)
    (tmp_path / "ds" / "manifest.json").write_text("{broken")
    with pytest.raises(DatasetError, match="not valid JSON"):
        Dataset(tmp_path / "ds")


def test_resume_regenerates_corrupt_and_missing_shards(robot, small_skin, tmp_path, capsys):
    full = _generate(tmp_path / "full", robot, small_skin)
    part = _generate(tmp_path / "part", robot, small_skin, max_shards=2)
    assert not part["complete"] and len(part["shards"]) == 2 < len(full["shards"])
    (tmp_path / "part" / "shard_00000.npz").write_bytes((tmp_path / "part" / "shard_00000.npz").read_bytes()[:500])
    (tmp_path / "part" / "shard_00001.npz").unlink()
    with pytest.raises(DatasetError, match="shard_00000.npz is corrupt .*--resume"):
        Dataset(tmp_path / "part")  # reading (train, report) still refuses it
    capsys.readouterr()
    resumed = _generate(tmp_path / "part", robot, small_skin, resume=True)
    err = capsys.readouterr().err
    assert "shard_00000.npz is corrupt (checksum mismatch); regenerating it" in err
    assert "shard_00001.npz is missing; regenerating it" in err
    assert resumed["complete"]
    assert resumed["shards"] == full["shards"]  # same files, pairs and checksums: none lost, none duplicated
    for split in ("train", "val", "test"):
        a, b = Dataset(tmp_path / "part").split(split), Dataset(tmp_path / "full").split(split)
        np.testing.assert_array_equal(a.q, b.q)
        np.testing.assert_array_equal(a.pairs, b.pairs)


def test_generate_validates_everything_before_writing(robot, small_skin, tmp_path, capsys):
    out = tmp_path / "ds"
    for kw, name in ((dict(traversals_per_shard=0), "traversals_per_shard"), (dict(max_shards=0), "max_shards")):
        with pytest.raises(ValueError, match=name):
            generate_dataset(out, 100, robot, small_skin, progress=False, **kw)
    with pytest.raises(ValueError, match="unknown Warp device 'foo'"):
        generate_dataset(out, 100, robot, small_skin, device="foo", progress=False)
    assert not out.exists()
    args = ["data", "generate", "--out", str(out), "--pairs", "300", "--steps", "200", "--spacing", "0.05"]
    for option in ("--max-shards", "--traversals-per-shard", "--pairs", "--workers"):
        with pytest.raises(SystemExit):
            main([*args, option, "0"])
        assert f"argument {option}: must be >= 1, got 0" in capsys.readouterr().err
    assert main([*args, "--device", "foo"]) == 2
    assert "unknown Warp device 'foo'" in capsys.readouterr().err
    assert main([*args, "--steps", "1"]) == 2
    assert not out.exists()  # nothing written: the corrected run needs no --resume
    assert main([*args, "--traversals-per-shard", "4"]) == 0
    assert "300 pairs" in capsys.readouterr().out


def test_cli_resume_takes_the_saved_settings(tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["data", "generate", "--out", str(out), "--pairs", "600", "--steps", "200", "--spacing", "0.05"]
    assert main([*args, "--seed", "3", "--traversals-per-shard", "4", "--max-shards", "1"]) == 0
    assert main(["data", "report", str(out)]) == 0
    report = capsys.readouterr()
    assert "incomplete: 1 of about 2 shards" in report.err and f"--out {out} --resume" in report.err
    assert main(["data", "generate", "--out", str(out), "--resume", "--pairs", "700"]) == 2
    assert "different settings (n_pairs" in capsys.readouterr().err
    assert main(["data", "generate", "--out", str(out), "--resume"]) == 0
    assert "600 pairs in 2 shards, complete" in capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["seed"] == 3 and manifest["config"]["traversals_per_shard"] == 4
    assert main(["data", "report", str(out)]) == 0
    assert "incomplete" not in capsys.readouterr().err


def test_cli_hold_pinned_is_recorded_and_resumed(tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["data", "generate", "--out", str(out), "--pairs", "600", "--steps", "200", "--spacing", "0.05"]
    assert main([*args, "--hold-pinned", "--traversals-per-shard", "4", "--max-shards", "1"]) == 0
    assert json.loads((out / "manifest.json").read_text())["config"]["traversal"]["hold_pinned"] is True
    capsys.readouterr()
    assert main(["data", "generate", "--out", str(out), "--resume"]) == 0  # takes the saved setting
    assert "600 pairs in 2 shards, complete" in capsys.readouterr().out
    assert json.loads((out / "manifest.json").read_text())["config"]["traversal"]["hold_pinned"] is True


def test_dataset_batches_rebuild_morphology_with_the_fk_kernel(robot, small_skin, tmp_path, device):
    _generate(tmp_path / "ds", robot, small_skin, store_morphology=True)
    source = DatasetPairs(tmp_path / "ds", "train", batch_size=64, device=device, seed=0)
    batch = next(iter(source))
    kin = Kinematics(robot, source.skin)
    q0, qg = batch.q0.cpu().numpy(), (batch.q0 + batch.dq).cpu().numpy()
    np.testing.assert_allclose(batch.m0.cpu().numpy(), kin.points(q0), atol=1e-5)
    np.testing.assert_allclose(batch.dm.cpu().numpy(), kin.points(qg) - kin.points(q0), atol=1e-5)
    assert source.morphology is not None  # stored M was used; it equals the FK rebuild:
    source.morphology = None
    source.set_epoch(0)
    rebuilt = next(iter(source))
    torch.testing.assert_close(rebuilt.m0, batch.m0, atol=1e-5, rtol=0)
    assert sum(len(b.q0) for b in source) == len(source.pairs) and len(source) == -(-len(source.pairs) // 64)
    source.set_epoch(1)
    assert not torch.equal(next(iter(source)).q0, batch.q0)  # a new epoch, a new order


def test_batches_of_given_pairs_are_those_pairs_by_fk(robot, small_skin, tmp_path, device):
    """DatasetPairs.batches_of: batches of any pairs of the split's states, in order, M from the FK kernel;
    pairs of the wrong shape or outside the split's states are refused."""
    _generate(tmp_path / "ds", robot, small_skin)
    source = DatasetPairs(tmp_path / "ds", "train", batch_size=64, device=device, shuffle=False)
    n = len(source.q)
    pairs = np.stack([np.arange(0, n - 1, 7), np.arange(1, n, 7)[: len(range(0, n - 1, 7))]], axis=1)[:100]
    pairs[::2] = pairs[::2, ::-1]  # goals before starts too: any pair of states
    batches = source.batches_of(pairs)
    on_device = source.batches_of(torch.as_tensor(pairs, device=source.torch_device))  # a tensor anywhere
    torch.testing.assert_close(next(iter(on_device)).m0, next(iter(batches)).m0, atol=0, rtol=0)
    assert len(batches) == 2 and [len(b.q0) for b in batches] == [64, 36]
    q = source.split_data.q
    kin = Kinematics(robot, source.skin)
    got = {k: np.concatenate([getattr(b, k).cpu().numpy() for b in batches]) for k in ("q0", "dq", "m0", "dm")}
    np.testing.assert_array_equal(got["q0"], q[pairs[:, 0]])
    np.testing.assert_allclose(got["dq"], q[pairs[:, 1]] - q[pairs[:, 0]], atol=1e-6)
    np.testing.assert_allclose(got["m0"], kin.points(q[pairs[:, 0]]), atol=1e-5)
    np.testing.assert_allclose(got["dm"], kin.points(q[pairs[:, 1]]) - kin.points(q[pairs[:, 0]]), atol=1e-5)
    with pytest.raises(ValueError, match=r"\(n, 2\)"):
        source.batches_of(pairs[:, :1])
    with pytest.raises(ValueError, match=rf"\[0, {n}\)"):
        source.batches_of(np.array([[0, n]]))


def _made_in_graph(source, graph_batches, items, n=None):
    """The first ``n`` (all) batches of ``source.iter_in_graph`` items, each made as the training loop does, as
    its marker comes: produce() for markers (copied), the PairBatch otherwise."""
    out = []
    for item in itertools.islice(items, n):
        if isinstance(item, InGraphBatch):
            b = graph_batches.produce()
            assert item.size == len(b.q0) == source.batch_size
            out.append(tuple(t.clone() for t in (b.q0, b.dq, b.m0, b.dm)))
        else:
            out.append((item.q0, item.dq, item.m0, item.dm))
    return out


def test_in_graph_batches_equal_the_sources_batches(robot, small_skin, tmp_path, device):
    """iter_in_graph + produce() give exactly the batches of iteration, in the same order: a dataset epoch with
    its partial last batch, a second epoch, and on-the-fly rounds; on CUDA also when produce() is captured in a
    CUDA graph and replayed. Bad loads and a stored-morphology dataset are refused."""
    _generate(tmp_path / "ds", robot, small_skin)
    source = DatasetPairs(tmp_path / "ds", "train", batch_size=64, device=device, seed=0)
    assert len(source.pairs) % 64 != 0  # the last batch is partial
    graph_batches = source.in_graph_batches()
    assert graph_batches.states.data_ptr() == source.q.data_ptr()  # the dataset's states, not a copy
    for epoch in (0, 1):
        source.set_epoch(epoch)
        want = [(b.q0, b.dq, b.m0, b.dm) for b in source]
        got = _made_in_graph(source, graph_batches, source.iter_in_graph(graph_batches))
        assert len(got) == len(want) == len(source.pairs) // 64 + 1
        for k, (g, w) in enumerate(zip(got, want, strict=True)):
            for name, a, b in zip(("q0", "dq", "m0", "dm"), g, w, strict=True):
                assert torch.equal(a, b), f"epoch {epoch} batch {k} {name}"

    kw = {"seed": 4, "traversals": 3, "traversal": SMALL, "pairs_per_state": 1}
    fly = [OnTheFlyPairs(robot, small_skin, 48, device=device, **kw) for _ in "ab"]
    host = iter(fly[0])
    want = [next(host) for _ in range(12)]  # into the second round (~400 pairs, 8 batches a round)
    buffers = fly[1].in_graph_batches()
    stream = fly[1].iter_in_graph(buffers)
    got = _made_in_graph(fly[1], buffers, stream, len(want))
    assert fly[1].round == fly[0].round == 2
    for k, (g, w) in enumerate(zip(got, want, strict=True)):
        assert all(torch.equal(a, b) for a, b in zip(g, (w.q0, w.dq, w.m0, w.dm), strict=True)), f"batch {k}"

    if wp.get_device(device).is_cuda:
        source.set_epoch(0)
        want = [b.m0.clone() for b in source][:5]
        graph_batches.load(source.q, source.pairs, source._order())
        first = graph_batches.produce().m0.clone()  # eagerly (loads the modules), the others from one graph
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, stream=side):
            graph_batches.produce()
        replays = []
        for _ in range(4):
            graph.replay()
            replays.append(graph_batches.batch.m0.clone())
        assert torch.equal(first, want[0])
        assert all(torch.equal(a, b) for a, b in zip(replays, want[1:], strict=True))

    with pytest.raises(ValueError, match="exceed the in-graph buffers"):
        buffers.load(torch.zeros(10**6, robot.dof_count, device=source.torch_device), source.pairs, source._order())
    with pytest.raises(ValueError, match="states buffer"):
        type(graph_batches)(source, source.q.double(), source.pairs)
    _generate(tmp_path / "stored", robot, small_skin, store_morphology=True)
    with pytest.raises(ValueError, match="stored morphology"):
        DatasetPairs(tmp_path / "stored", "train", batch_size=64, device=device).in_graph_batches()


def test_on_the_fly_batches_are_zero_copy_views_of_warp_memory(robot, small_skin, device):
    source = OnTheFlyPairs(robot, small_skin, batch_size=32, device=device, traversals=4, traversal=SMALL)
    batch = next(iter(source))
    q_view, _ = source.next_round()
    assert q_view.data_ptr() == source.last_traversals.q.ptr
    assert batch.m0.shape == (32, small_skin.n_points, 3) and batch.dq.shape == (32, robot.dof_count)
    assert batch.m0.device == torch.device(wp.device_to_torch(device))
    kin = Kinematics(robot, small_skin)
    np.testing.assert_allclose(batch.m0.cpu().numpy(), kin.points(batch.q0.cpu().numpy()), atol=1e-5)


def test_on_the_fly_batches_are_exact_over_a_pool_of_stale_memory(robot, small_skin, device):
    """Batches are the FK of their configurations even where the allocator hands out blocks that held inf: a
    prefetched round's planning arrays are kept until its stream has run the kernel (on CUDA a freed array goes
    back to the pool in the legacy stream's order, which the round stream does not follow)."""
    size = 50_000_000 if wp.get_device(device).is_cuda else 1_000_000
    for _ in range(4):
        stale = wp.full(size, float("inf"), dtype=float, device=device)
        del stale
    wp.synchronize_device(device)
    source = OnTheFlyPairs(robot, small_skin, batch_size=32, device=device, traversals=4, traversal=SMALL)
    kin = Kinematics(robot, small_skin)
    for k, batch in enumerate(itertools.islice(iter(source), 40)):
        q0, dq = batch.q0.cpu().numpy(), batch.dq.cpu().numpy()
        m0, dm = batch.m0.cpu().numpy(), batch.dm.cpu().numpy()
        assert np.isfinite(m0).all() and np.isfinite(dm).all(), f"batch {k}: non-finite morphology"
        np.testing.assert_allclose(m0, kin.points(q0), atol=1e-5, err_msg=f"batch {k} m0")
        np.testing.assert_allclose(m0 + dm, kin.points(q0 + dq), atol=1e-5, err_msg=f"batch {k} m0 + dm")


def test_prefetched_rounds_give_the_same_batches(robot, small_skin, device):
    """With prefetch the next round is tracked a few steps per batch while the current round is served, and is
    done after about PREFETCH_SHARE of its batches; the batches (host and in-graph) are those without prefetch.
    With batches_per_epoch, the round made ahead near an epoch's end is the next epoch's first."""
    kw = {"seed": 3, "traversals": 3, "traversal": SMALL, "pairs_per_state": 2}
    plain = OnTheFlyPairs(robot, small_skin, 32, device=device, prefetch=False, **kw)
    ahead = OnTheFlyPairs(robot, small_skin, 32, device=device, prefetch=True, **kw)
    assert OnTheFlyPairs(robot, small_skin, 32, device=device).prefetch == wp.get_device(device).is_cuda
    want = list(itertools.islice(iter(plain), 60))  # three rounds of ~25 batches
    items = iter(ahead)
    got, held = [], []
    for _ in range(60):
        got.append(next(items))
        held.append((ahead._held, ahead._runner.steps_left))
    assert ahead.round == plain.round == 3 and ahead.rounds_served == 3
    for k, (g, w) in enumerate(zip(got, want, strict=True)):
        for name in ("q0", "dq", "m0", "dm"):
            assert torch.equal(getattr(g, name), getattr(w, name)), f"batch {k} {name}"
    # round 2 is started as round 1 is served, advanced batch by batch, and done before round 1 runs out
    second = [left for key, left in held if key == (0, 2)]
    first_round = len(second)
    assert SMALL.steps > second[0] > 0 and second[-1] == 0
    assert all(a > b for a, b in itertools.pairwise(second[: second.index(0) + 1]))
    assert abs(second.index(0) - OnTheFlyPairs.PREFETCH_SHARE * first_round) <= 1.5

    ahead.set_epoch(0)
    graph_batches = ahead.in_graph_batches()
    made = _made_in_graph(ahead, graph_batches, ahead.iter_in_graph(graph_batches), 60)
    for k, (g, w) in enumerate(zip(made, want, strict=True)):
        for name, a in zip(("q0", "dq", "m0", "dm"), g, strict=True):
            assert torch.equal(a, getattr(w, name)), f"in-graph batch {k} {name}"

    # epochs of 30 batches: the second round ends epoch 0 after 30 - first_round of its batches, so the next
    # epoch's first round is made ahead during those, and served as the next epoch starts
    epochs = OnTheFlyPairs(robot, small_skin, 32, device=device, prefetch=True, batches_per_epoch=30, **kw)
    items = iter(epochs)
    for k in range(30):
        next(items)
        if k == first_round:
            assert epochs._held == (1, 1)
    assert epochs._held == (1, 1) and epochs._runner.steps_left == 0
    served = epochs.rounds_served
    plain.set_epoch(1)
    epochs.set_epoch(1)
    want = list(itertools.islice(iter(plain), 5))
    got = list(itertools.islice(iter(epochs), 5))
    assert epochs.rounds_served == served + 1 and epochs._held == (1, 2)
    for k, (g, w) in enumerate(zip(got, want, strict=True)):
        for name in ("q0", "dq", "m0", "dm"):
            assert torch.equal(getattr(g, name), getattr(w, name)), f"epoch 1 batch {k} {name}"


def test_on_the_fly_round_size_defaults_by_device(robot, small_skin, device):
    source = OnTheFlyPairs(robot, small_skin, batch_size=8, device=device)
    wide = wp.get_device(device).is_cuda
    assert (source.traversals, source.pairs_per_state) == ((4096, 4) if wide else (512, 1))
    few = OnTheFlyPairs(robot, small_skin, 8, device=device, traversals=3, traversal=SMALL, pairs_per_state=1)
    more = OnTheFlyPairs(robot, small_skin, 8, device=device, traversals=3, traversal=SMALL, pairs_per_state=3)
    (q1, p1), (q3, p3) = few.next_round(), more.next_round()
    torch.testing.assert_close(q1, q3)  # the same traversals, more pairs drawn from their states
    assert len(p3) > 2 * len(p1) and len(torch.unique(p3, dim=0)) == len(p3)
    with pytest.raises(ValueError, match="traversals >= 1"):
        OnTheFlyPairs(robot, small_skin, 8, device=device, traversals=0)


def test_cli_generate_and_report(tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["data", "generate", "--pairs", "600", "--out", str(out), "--steps", "200", "--spacing", "0.05"]
    assert main([*args, "--traversals-per-shard", "4", "--max-shards", "1"]) == 0
    assert "incomplete" in capsys.readouterr().out
    assert main([*args, "--traversals-per-shard", "4", "--resume"]) == 0
    assert "600 pairs" in capsys.readouterr().out
    assert json.loads((out / "manifest.json").read_text())["complete"]
    assert main(["data", "report", str(out)]) == 0
    assert (out / "split_distributions.png").is_file()
    assert main([*args, "--traversals-per-shard", "4"]) == 2  # exists, no --resume
