"""The sweep's statistics (`mgwarp.studies.stats`: relative improvement, Welch's test, the summary table rows), its
shrunk model configs and the mean-predictor reference, on fixed numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats as scipy_stats

from mgwarp.studies import definitions, runs, stats


def test_relative_improvement_sign():
    assert stats.relative_improvement(0.0292, 0.0178) == pytest.approx(39.04, abs=0.01)  # the paper's 10M row
    assert stats.relative_improvement(0.0159, 0.0232) == pytest.approx(-45.91, abs=0.01)  # worse: negative
    assert stats.relative_improvement(2.0, 2.0) == 0.0


def test_welch_p_value_matches_scipy_and_the_formula():
    a, b = [0.031, 0.027, 0.029, 0.033], [0.018, 0.021, 0.016]
    expected = scipy_stats.ttest_ind(a, b, equal_var=False).pvalue
    assert stats.welch_p_value(a, b) == pytest.approx(expected, rel=1e-12)
    va, vb = np.var(a, ddof=1) / len(a), np.var(b, ddof=1) / len(b)  # Welch-Satterthwaite, by hand
    t = (np.mean(a) - np.mean(b)) / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    assert stats.welch_p_value(a, b) == pytest.approx(2 * scipy_stats.t.sf(abs(t), df), rel=1e-9)
    assert math.isnan(stats.welch_p_value([0.1], b)) and math.isnan(stats.welch_p_value([1, 1], [1, 1]))
    assert [stats.significance(p) for p in (0.001, 0.03, 0.2, math.nan)] == ["**", "*", "ns", "ns"]


def test_summarize_on_fixed_runs():
    runs = {
        "base": [{"val": [0.5, 0.3, 0.31, 0.29], "train": [0.6, 0.2]}, {"val": [0.5, 0.33], "train": [0.5, 0.3]}],
        "better": [{"val": [0.2, 0.20], "train": [0.2, 0.1]}, {"val": [0.3, 0.22], "train": [0.2, 0.1]}],
        "missing": [],
    }
    s = stats.summarize(runs, "base")
    assert s["base"]["val_loss"] == pytest.approx(0.31) and s["base"]["sig"] == "—"
    assert s["base"]["val_std"] == pytest.approx(np.std([0.29, 0.33], ddof=1))
    assert s["base"]["val_std_epochs"] == pytest.approx(np.mean([np.std([0.3, 0.31, 0.29], ddof=1), 0.17 * 2**-0.5]))
    assert s["better"]["rel_improvement"] == pytest.approx(100 * (0.31 - 0.21) / 0.31)
    welch = scipy_stats.ttest_ind([0.29, 0.33], [0.20, 0.22], equal_var=False).pvalue
    assert s["better"]["p_value"] == pytest.approx(welch)
    assert s["better"]["train_loss"] == pytest.approx(0.1) and s["better"]["seeds"] == 2
    assert s["missing"]["seeds"] == 0 and math.isnan(s["missing"]["val_loss"]) and s["missing"]["sig"] == ""
    assert stats.summarize(runs, "base", "pairs")["base"]["seeds"] == 0  # not measured
    runs["base"][0]["pairs"], runs["base"][1]["pairs"] = 0.02, math.nan
    runs["better"][0]["pairs"], runs["better"][1]["pairs"] = 0.01, 0.012
    pairs = stats.summarize(runs, "base", "pairs")
    assert pairs["base"]["val_loss"] == pytest.approx(0.02) and pairs["base"]["seeds"] == 1  # the seeds measured
    assert pairs["better"]["val_loss"] == pytest.approx(0.011) and pairs["better"]["rel_improvement"] == pytest.approx(
        45
    )
    assert math.isnan(pairs["better"]["val_std_epochs"]) and pairs["better"]["train_loss"] == pytest.approx(0.1)
    with pytest.raises(ValueError, match="metric"):
        stats.summarize(runs, "base", "test")
    one_seed = stats.summarize({"base": runs["base"][:1], "better": runs["better"][:1]}, "base")
    assert math.isnan(one_seed["better"]["p_value"]) and one_seed["better"]["sig"] == "—"  # no p-value: no "ns"


def test_shrink_keeps_depths_and_divides_widths():
    study = definitions.STUDIES["backbone"]
    full = {v.name: v.model_config(1000, 14) for v in study.variants}
    tiny = {v.name: v.model_config(100, 14, shrink=16, knn=4) for v in study.variants}
    assert tiny["mlp"].hidden_dims == (32, 32, 16, 8) and tiny["mlp"].depth == full["mlp"].depth
    assert tiny["transformer"].width == 32 and tiny["transformer"].width % tiny["transformer"].heads == 0
    assert tiny["cnn"].width == 4 and tiny["cnn"].depth == full["cnn"].depth
    assert (tiny["gnn"].knn, full["gnn"].knn, tiny["gnn"].width) == (4, 16, 8)
    assert [s.name for s in definitions.STUDIES.values()] == ["backbone", "scale", "fusion"]
    assert [v.name for v in definitions.STUDIES["fusion"].variants][0] == "additive"
    assert definitions.STUDIES["scale"].baseline.name == "small_5m"


def test_mean_predictor_reference():
    class Source:
        def __init__(self, q, pairs):
            self.q, self.pairs = torch.as_tensor(q), torch.as_tensor(pairs)

    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 3))
    pairs = rng.integers(0, 200, size=(500, 2))
    train = Source(q, pairs)
    assert runs.mean_predictor_loss(train, train) == pytest.approx(1.0, abs=1 / 400)
    shifted = Source(q, pairs[:, ::-1].copy())  # dq -> -dq: the mean flips sign, the spread stays
    dq = q[pairs[:, 1]] - q[pairs[:, 0]]
    expected = np.mean(((-dq - dq.mean(0)) / dq.std(0, ddof=1)) ** 2)
    assert runs.mean_predictor_loss(train, shifted) == pytest.approx(expected)
