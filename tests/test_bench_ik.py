"""mgwarp.bench.ik (tools/bench_ik.py) at tiny sizes on CPU: both IK solvers reach easy targets (no timing
asserted)."""

from __future__ import annotations

import math

import pytest

SOLVE_FIELDS = {
    "device",
    "solver",
    "settings",
    "n_targets",
    "batch",
    "iterations",
    "ms_per_solve",
    "solves_per_s",
    "start_err_median_mm",
    "err_median_mm",
    "err_p95_mm",
    "within_0.1mm",
    "within_1mm",
    "limit_violation_rad",
}


@pytest.fixture(scope="module")
def bench():
    from mgwarp.bench import ik

    return ik


def test_target_points(bench, skin):
    names = skin.point_link_names()
    assert [names[i] for i in bench.target_points(skin, 4)] == list(bench.LIMB_REGIONS)
    spread = bench.target_points(skin, 64)
    assert len(set(spread)) == 64 and all(names[i].startswith(("left_", "right_")) for i in spread)


def test_rows_and_easy_targets(bench, robot, skin):
    common = {"device": "cpu", "batches": [4], "n_targets": [4], "repeats": 1, "robot": robot, "skin": skin}
    rows = bench.run(iterations=3, **common)
    assert sorted(r["solver"] for r in rows) == ["newton", "ours"]
    for r in rows:
        assert SOLVE_FIELDS <= r.keys()
        assert r["batch"] == 4 and r["n_targets"] == 4 and r["iterations"] == 3
        assert all(math.isfinite(r[f]) for f in ("ms_per_solve", "err_median_mm", "err_p95_mm"))
    assert "speed ours/newton" in bench.format_tables(rows)

    easy = bench.run(iterations=30, noise=0.02, **common)
    for r in easy:
        assert r["within_1mm"] == 1.0, r
        assert r["err_p95_mm"] < 1.0 < r["start_err_median_mm"]


def test_traverse_rows(bench, robot, skin):
    rows = bench.run_traverse("cpu", batches=[4], n_targets=[4], steps=5, iterations=3, robot=robot, skin=skin)
    assert [r["replay"] for r in rows] == ["graph", "launches"]
    for r in rows:
        assert r["steps"] == 5 and r["states_per_s"] > 0
        assert 1.5 < r["step_median_mm"] <= r["step_max_mm"] < 3.0
        assert r["within_1mm"] == 1.0
    keys = ("err_median_mm", "err_p95_mm", "within_0.1mm")
    assert [rows[0][k] for k in keys] == [rows[1][k] for k in keys]  # same iterations, same errors
    table = bench.format_tables([], rows)
    assert "states/s" in table and "| 4 | 4 |" in table.split("speed graph/launches")[1]
    assert "| yes |" in table
