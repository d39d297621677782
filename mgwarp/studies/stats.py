"""Statistics of a study's table: relative improvement over the baseline, Welch's t-test, significance stars and
the spread of the final phase of training (see :mod:`mgwarp.studies.sweep` for how the table reads them)."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import stats


def relative_improvement(baseline_mean: float, mean: float) -> float:
    """100 (baseline - mean) / baseline [%]: positive when ``mean`` is a lower (better) loss."""
    return 100.0 * (baseline_mean - mean) / baseline_mean


def welch_p_value(baseline: Sequence[float], values: Sequence[float]) -> float:
    """Two-sided p-value of Welch's t-test (``scipy.stats.ttest_ind(equal_var=False)``); NaN with < 2 per group
    or no variance in both."""
    a, b = np.asarray(baseline, dtype=float), np.asarray(values, dtype=float)
    if len(a) < 2 or len(b) < 2 or (np.ptp(a) == 0 and np.ptp(b) == 0):
        return math.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


def significance(p: float) -> str:
    """``**`` p < 0.01, ``*`` p < 0.05, ``ns`` otherwise (also for NaN)."""
    return "**" if p < 0.01 else "*" if p < 0.05 else "ns"


def final_phase_std(series: Sequence[float]) -> float:
    """Sample std of the final phase of a per-epoch series: its last quarter, at least 3 epochs (all of a shorter
    series); NaN for a single epoch."""
    tail = np.asarray(series[-max(3, math.ceil(len(series) / 4)) :], dtype=float)
    return float(np.std(tail, ddof=1)) if len(tail) >= 2 else math.nan


def summarize(runs: dict[str, list[dict[str, Any]]], baseline: str, metric: str = "val") -> dict[str, dict[str, Any]]:
    """Table statistics of every variant from its finished runs.

    Args:
        runs: Variant name -> one dict per finished seed with ``val`` and ``train`` (per-epoch L_m lists) and
            ``pairs`` (the final model's by-pair L_m, NaN if not measured).
        baseline: Name of the baseline variant.
        metric: ``"val"``: the final validation loss (held-out traversals); ``"pairs"``: the by-pair loss, over
            the seeds that have it (``val_std_epochs`` is then NaN).

    Returns:
        Variant name -> ``{"val_loss", "val_std", "val_std_epochs", "train_loss", "rel_improvement", "p_value",
        "sig", "seeds"}``; NaN where there are no runs (``sig`` "—" for the baseline and where there is no
        p-value, e.g. one seed, and "" without runs).
    """
    if metric not in ("val", "pairs"):
        raise ValueError(f"metric must be 'val' or 'pairs', got {metric!r}")
    if metric == "pairs":
        runs = {name: [r for r in rs if not math.isnan(r.get("pairs", math.nan))] for name, rs in runs.items()}
    finals = {name: [r["val"][-1] if metric == "val" else r["pairs"] for r in rs] for name, rs in runs.items()}
    base = finals.get(baseline, [])
    base_mean = float(np.mean(base)) if base else math.nan
    out = {}
    for name, rs in runs.items():
        values = finals[name]
        mean = float(np.mean(values)) if values else math.nan
        p = math.nan if name == baseline else welch_p_value(base, values)
        out[name] = {
            "val_loss": mean,
            "val_std": float(np.std(values, ddof=1)) if len(values) >= 2 else math.nan,
            "val_std_epochs": float(np.mean([final_phase_std(r["val"]) for r in rs]))
            if rs and metric == "val"
            else math.nan,
            "train_loss": float(np.mean([r["train"][-1] for r in rs])) if rs else math.nan,
            "rel_improvement": relative_improvement(base_mean, mean) if values else math.nan,
            "p_value": p,
            "sig": "—" if name == baseline else "" if not values else "—" if math.isnan(p) else significance(p),
            "seeds": len(values),
        }
    return out
