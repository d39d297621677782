"""Per-split distributions of the motion features, compared across splits (the paper's Fig. 2c), and the share of
stored states in collision (self-contact, table)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy import stats

from ..kinematics import Kinematics
from .pairs import SPLITS
from .store import Dataset

FEATURES = {
    "interval [steps]": "interval",
    "|dq| [rad]": "dq_norm",
    "mean |dM| [mm]": "dm_mean_mm",
}


def motion_features(dataset: Dataset, split: str, max_pairs: int = 20000, seed: int = 0) -> dict[str, np.ndarray]:
    """Interval, joint-motion norm and mean MP displacement of (up to ``max_pairs``) pairs of a split."""
    data = dataset.split(split)
    if len(data.pairs) == 0:
        return {key: np.zeros(0) for key in FEATURES.values()}
    rng = np.random.default_rng(seed)
    take = rng.permutation(len(data.pairs))[:max_pairs]
    p = data.pairs[take]
    q0, qg = data.q[p[:, 0]], data.q[p[:, 1]]
    kin = Kinematics(dataset.robot, dataset.skin)
    dm = np.linalg.norm(kin.points(qg) - kin.points(q0), axis=-1).mean(axis=1)
    return {"interval": data.interval[take], "dq_norm": np.linalg.norm(qg - q0, axis=1), "dm_mean_mm": 1000 * dm}


def collision_shares(dataset: Dataset, split: str, max_states: int = 20000, seed: int = 0) -> dict:
    """Share of (up to ``max_states`` of) a split's stored states in self-contact (MP spheres of checked link pairs
    overlapping: ``mgwarp.data.traversal.clearance_pairs``, 10 mm spheres) and in the scene's default table (an MP
    sphere below its top over its footprint), measured by ``mgwarp.collision.run_clearance``."""
    from ..collision import Table, run_clearance
    from .traversal import clearance_pairs

    q = dataset.split(split).q
    if len(q) == 0:
        return {"states": 0, "self_contact_share": None, "table_share": None, "either_share": None}
    take = np.sort(np.random.default_rng(seed).permutation(len(q))[:max_states])
    pairs = clearance_pairs(dataset.robot, dataset.skin)
    points = Kinematics(dataset.robot, dataset.skin).points(q[take])
    r = run_clearance(points, dataset.skin, pairs, Table())
    self_contact, table = r.self_contacts != 0, r.table_depth > 0
    return {
        "states": int(len(take)),
        "self_contact_share": float(self_contact.mean()),
        "table_share": float(table.mean()),
        "either_share": float((self_contact | table).mean()),
    }


def split_report(dataset_path: str | Path, out: str | Path | None = None, max_pairs: int = 20000) -> dict:
    """Summary statistics per split, two-sample KS tests of val/test against train, a histogram PNG (each split's
    legend gives its pairs and, where it holds more than ``max_pairs``, how many were drawn), and the share of
    states in collision per split (``collisions``: :func:`collision_shares`, up to ``max_pairs`` states each).

    Returns a dict (``pairs``: per split; ``pairs_drawn``: those the statistics use), also written as
    ``split_report.json`` beside ``split_distributions.png`` in ``out`` (default: the dataset folder).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dataset = Dataset(dataset_path)
    out = Path(out) if out is not None else dataset.path
    out.mkdir(parents=True, exist_ok=True)
    features = {s: motion_features(dataset, s, max_pairs) for s in SPLITS}
    totals = {s: int(len(dataset.split(s).pairs)) for s in SPLITS}
    report: dict = {
        "pairs": totals,
        "pairs_drawn": {s: int(len(features[s]["interval"])) for s in SPLITS},
        "features": {},
    }
    report["collisions"] = {s: collision_shares(dataset, s, max_pairs) for s in SPLITS}
    fig, axes = plt.subplots(1, len(FEATURES), figsize=(4.2 * len(FEATURES), 3.4))
    for ax, (label, key) in zip(axes, FEATURES.items(), strict=True):
        entry = {}
        bins = np.histogram_bin_edges(features["train"][key], bins=40)
        for s in SPLITS:
            x = features[s][key]
            if len(x) == 0:  # a split with no pairs yet (tiny datasets)
                entry[s] = {"mean": None, "std": None, "median": None}
                continue
            entry[s] = {"mean": float(x.mean()), "std": float(x.std()), "median": float(np.median(x))}
            if s != "train" and len(features["train"][key]):
                ks = stats.ks_2samp(x, features["train"][key])
                entry[s]["ks_statistic_vs_train"] = float(ks.statistic)
                entry[s]["ks_pvalue_vs_train"] = float(ks.pvalue)
            drawn = "" if len(x) == totals[s] else f", {len(x):,} drawn"
            label_s = f"{s} ({totals[s]:,} pairs{drawn})"
            ax.hist(x, bins=bins, density=True, histtype="step", linewidth=1.5, label=label_s)
        ax.set_xlabel(label)
        ax.set_ylabel("density")
        report["features"][key] = entry
    axes[0].legend()
    fig.suptitle(f"motion features per split: {dataset.path.name}")
    fig.tight_layout()
    fig.savefig(out / "split_distributions.png", dpi=110)
    plt.close(fig)
    (out / "split_report.json").write_text(json.dumps(report, indent=1))
    return report
