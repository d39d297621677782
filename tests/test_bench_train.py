"""The training benchmarks (`mgwarp.bench.train`, `mgwarp.bench.batches`, `tools/bench_train.py`) on the CPU."""

from __future__ import annotations

import pytest
import torch


@pytest.mark.slow
def test_bench_train_rows():
    bench = _bench_train()
    rows = bench.run(["small_5m"], "cpu", "fk", train_batch=2, steps=1, repeats=1, spacing=0.06, data_batches=1)
    assert rows[0]["train_samples_per_s"] > 0 and 0 < rows[0]["batch_share"] < 1
    table = bench.format_table(rows)
    assert "| small_5m |" in table and "0.8-1.2" in table and "eager fp32 [ms]" in table and "batch share" in table


def _bench_train():
    """The training benchmark's library (``tools/bench_train.py`` is its command line)."""
    import mgwarp.bench.train

    return mgwarp.bench.train


def test_bench_train_times_a_whole_round_after_the_first(monkeypatch):
    """On a fake clock, rounds of 1000 batches, a pull 1 s: a round made at its first pull costs 100 s there;
    one made ahead costs 0.05 s more per pull of the round before, and only a fresh stream's first round is made
    at its first pull. Timing the second round whole gives 1.1 s and 1.05 s per batch."""
    from mgwarp.bench import batches

    clock = [0.0]

    def source(prefetch: bool):
        state = {"in_round": 0, "served": 0, "fresh": False}

        def next_batch():
            boundary = state["fresh"] or state["in_round"] == 1000
            if boundary:
                clock[0] += 100.0 if (state["fresh"] or not prefetch) else 0.0
                state.update(in_round=0, served=state["served"] + 1, fresh=False)
            clock[0] += 1.05 if prefetch else 1.0
            state["in_round"] += 1

        next_batch.new_round = lambda: state.update(fresh=True)
        next_batch.batches_per_round = lambda: 1000
        next_batch.rounds_served = lambda: state["served"]
        return next_batch

    monkeypatch.setattr(batches.time, "perf_counter", lambda: clock[0])
    assert batches.timed_pulls(source(False), lambda b: None, torch.device("cpu"), 5) == (pytest.approx(1.1), 1000)
    assert batches.timed_pulls(source(True), lambda b: None, torch.device("cpu"), 5) == (pytest.approx(1.05), 1000)
    short = source(False)
    short.batches_per_round = lambda: 1001  # claims more batches than a round feeds
    with pytest.raises(RuntimeError, match="did not start a new round"):
        batches.timed_pulls(short, lambda b: None, torch.device("cpu"), 5)
    plain = lambda: clock.__setitem__(0, clock[0] + 2.0)  # noqa: E731
    assert batches.timed_pulls(plain, lambda b: None, torch.device("cpu"), 3) == (pytest.approx(2.0), 3)


@pytest.mark.slow
def test_bench_train_on_the_fly_rows():
    bench = _bench_train()
    rows = bench.run_train(
        ["mlp_1_5m"], "cpu", "onthefly", train_batch=4, steps=2, spacing=0.06, data_batches=3, traversals=2
    )
    r = rows[0]
    assert 0 < r["batch_share"] < 1 and r["pipeline_samples_per_s"] > 0
    from mgwarp.data.pairs import IntervalMixture, expected_pairs_per_traversal

    per_round = 2 * expected_pairs_per_traversal(200, IntervalMixture()) / 4  # 2 traversals, 1 pair a state
    assert abs(r["pipeline_steps"] - per_round) < 0.3 * per_round  # a whole round timed, not the steps asked
    assert "| mlp_1_5m | onthefly |" in bench.format_train_table(rows)


@pytest.mark.slow
def test_bench_train_dataset_rows_and_in_graph_steps():
    """The dataset source of the training benchmark (a generated dataset read by DatasetPairs), and its in-graph
    steps (the CUDA path; on the CPU the same calls run eagerly), which cross an epoch's partial last batch."""
    from mgwarp.bench import batches

    bench = _bench_train()
    rows = bench.run_train(["mlp_1_5m"], "cpu", "dataset", 8, 2, spacing=0.06, data_batches=3, dataset_pairs=600)
    r = rows[0]
    assert r["source"] == "dataset" and 0 < r["batch_share"] < 1 and r["pipeline_samples_per_s"] > 0
    assert r["in_graph_samples_per_s"] is None  # CUDA only
    table = bench.format_train_table(rows)
    assert "| mlp_1_5m | dataset |" in table and "in-graph share" in table
    next_batch, n_points, n_dof = batches.make_source("dataset", 64, torch.device("cpu"), 0.06, dataset_pairs=600)
    source = next_batch.pairs
    assert len(source.pairs) % 64 and len(source) < 12  # the timed steps run into the next epoch
    model = bench._build("mlp_1_5m", n_points, n_dof, torch.device("cpu"))
    rate, steps = bench.bench_in_graph(model, source, warmup=1, steps=12)
    assert rate > 0 and steps == 12 and source.epoch >= 1


@pytest.mark.slow
def test_bench_train_in_graph_on_the_fly_runs_epochs_as_mgwarp_train():
    """On the fly, the in-graph rows emulate mgwarp train's epochs: two epochs of epoch_steps, the second timed
    whole, with the next epoch's first round made ahead when prefetching."""
    from mgwarp.bench import batches

    bench = _bench_train()
    next_batch, n_points, n_dof = batches.make_source("onthefly", 16, torch.device("cpu"), 0.06, traversals=2)
    source = next_batch.pairs
    source.prefetch = True  # the CUDA default, exercised on the CPU (nothing runs beside the steps here)
    model = bench._build("mlp_1_5m", n_points, n_dof, torch.device("cpu"))
    rate, steps = bench.bench_in_graph(model, source, warmup=1, steps=3, epoch_steps=20)
    assert rate > 0 and steps == 20 and source.epoch == 1 and source.batches_per_epoch == 20
    assert source.round == 2 and source._held == (2, 1)  # 2 rounds of ~16 batches an epoch; the next epoch ahead
