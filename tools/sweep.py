"""Model-recommendation sweeps: the paper's backbone, scale and fusion studies, one command each.

    python tools/sweep.py backbone --tiny                 # CPU, minutes: tiny data, widths / 16
    python tools/sweep.py scale --data data/pairs --device cuda:0 --max-minutes 20

Every (variant, seed) run trains with :func:`mgwarp.train.train` in ``OUT/<study>/<variant>/seed<k>/`` and
checkpoints every ``--checkpoint-every`` epochs; an interrupted run resumes from its newest checkpoint, and a
finished run (one with ``result.json``, which is all a finished run needs) is skipped, so the same command, run
again, continues the sweep. ``--max-minutes`` stops after the run in progress once the time is spent. Runs go
seed by seed (every variant with seed 0 first), and the tables are rewritten after every run, so a partial
sweep, even one killed mid-run, already gives a table. ``--variants`` trains only the variants named (e.g. the
cheap ones on a CPU, the rest later on a GPU) and ``--only-seeds`` only the seeds named (one study shared
between machines: copy the run folders into one ``OUT``); the tables always hold every finished run of every
variant. ``--devices cuda:0 cuda:1 ...`` (or ``all``) trains on several devices at once: one worker process per
device, each run taken by one worker through its lock (:func:`run_lock`; sweeps started by hand on one machine
with the same ``OUT`` share the runs the same way).
Each study writes, in ``OUT/<study>/``:

    table.md     our tables in the shape of the paper's (held-out traversals, + extra columns; by pair), and
                 the paper's numbers below them
    table.csv    the first table's numbers, one row per variant; table_pairs.csv the second's
    runs.csv     one row per finished (variant, seed): final losses, wall time of its last call, training time
    curves.png   train and validation loss per epoch, mean over seeds, every variant

Statistics (:func:`summarize`): ``Val Loss`` is the validation loss (the motion loss L_m on normalised dq) of the
last epoch, averaged over seeds; ``Val Std`` its sample standard deviation across seeds; ``Val Std (epochs)``
the sample standard deviation of each seed's validation loss over the final phase of training (the last
quarter of the epochs, at least 3), averaged over seeds -- the paper's text reads its "Val Std" as a spread
across epochs; ``Rel Improvement (%)`` = 100 (L_baseline - L) / L_baseline, positive = lower loss than the
baseline (the paper's sign); ``p-value``: Welch's t-test (unequal variances) of the per-seed final validation
losses against the baseline's; ``Sig``: ** p < 0.01, * p < 0.05, ns otherwise. ``Train Loss`` is the last
epoch's L_m on training batches (with noise injection; the total L_m + L_g is in each run's metrics.csv).
``Params`` and ``FLOPs`` (2 x multiply-accumulates of one inference sample) are those of the model as trained.
The by-pair table has the same statistics of each run's by-pair loss: its final model's L_m on new pairs between
states of the training traversals (as many as the validation pairs; ``mgwarp.data.pairs.fresh_pairs``), what a
validation split by pair would measure, where ``Val Loss`` holds out whole traversals (the dataset's split,
98/1/1 by traversal).

``--tiny`` shrinks sizes, never the variant list: every width (``width``, ``encoder_hidden``, ``hidden_dims``)
divided by ``--shrink`` 16 (at least 4; a multiple of the heads for the transformer); depths, heads, kernel
size, patch size and cross rank kept; the GNN's k-NN graph 4 instead of 16 neighbours (its cost on CPU; on the
coarse tiny skin 4 neighbours span a larger body patch than 16 do on the full one); data generated into
``OUT/data-tiny`` with an 80 mm skin (~90 MPs) unless ``--data`` is given; 8 epochs of 40 steps of 64 pairs;
one torch thread. Without ``--tiny`` the paper's presets run at full size on ``--data`` (or on a 1.3M-pair
dataset of the default skin generated into ``OUT/data``).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import fcntl
import hashlib
import io
import json
import math
import os
import sys
import time
import warnings
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from mgwarp.fileio import atomic_write, write_text_atomic
from mgwarp.model import DEFAULT_PRESET, SCALE_PRESETS, ModelConfig, count_parameters, flops_per_sample, get_preset
from mgwarp.model.profiling import meta_model
from mgwarp.train import RESUMABLE_FIELDS, TrainConfig

RESULT_FILE = "result.json"
MIN_WIDTH = 4


# studies ------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Variant:
    """One row of a study: a preset plus ModelConfig overrides.

    Attributes:
        name: Folder name under ``OUT/<study>/``.
        label: Row label of the table.
        preset: Base preset (:data:`mgwarp.model.PRESETS`).
        overrides: ModelConfig fields set on top of the preset.
    """

    name: str
    label: str
    preset: str
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)

    def model_config(self, n_points: int, n_dof: int, shrink: int = 1, knn: int | None = None) -> ModelConfig:
        """The variant's config for ``n_points`` MPs and ``n_dof`` joints, widths divided by ``shrink``, and
        ``knn`` neighbours for a gnn backbone (None: the preset's)."""
        config = dataclasses.replace(get_preset(self.preset, n_points, n_dof), **self.overrides)
        if knn is not None and config.backbone == "gnn":
            config = dataclasses.replace(config, knn=knn)
        return shrink_config(config, shrink)


@dataclasses.dataclass(frozen=True)
class Study:
    """A model-recommendation study: its variants (the baseline first) and the paper's table.

    Attributes:
        name: ``backbone``, ``scale`` or ``fusion``.
        title: Caption of the table.
        variants: Rows in table order; ``variants[0]`` is the baseline.
        paper: The paper's rows: label -> (Val Loss, Val Std, Rel Improvement (%), p-value, Sig), as printed.
        paper_note: Where the paper's numbers come from.
    """

    name: str
    title: str
    variants: tuple[Variant, ...]
    paper: dict[str, tuple[str, ...]]
    paper_note: str

    @property
    def baseline(self) -> Variant:
        return self.variants[0]


def _scale_label(preset: str) -> str:
    size, params = preset.split("_")
    return f"Scale {size.capitalize()} {params.upper()}"


STUDIES: dict[str, Study] = {
    "backbone": Study(
        "backbone",
        "Backbone comparison (baseline: MLP)",
        (
            Variant("mlp", "MLP", "mlp_1_5m"),
            Variant("cnn", "CNN", "cnn_resnet18"),
            Variant("transformer", "Transformer", "transformer_6x512"),
            Variant("gnn", "GNN", "gnn_gat4x128"),
        ),
        {
            "MLP": ("0.0396", "0.0169", "0.00", "—", "—"),
            "CNN": ("> 0.046", "n/r", "−16.98 … −18.37", "0.0864", "ns"),
            "Transformer": ("> 0.046", "n/r", "−16.98 … −18.37", "n/r", "ns"),
            "GNN": ("> 0.046", "n/r", "−16.98 … −18.37", "n/r", "ns"),
        },
        "The paper gives no results table for the backbones, only its text (Sec. 'Comparative Study of "
        "Backbones'): MLP 0.0396 (std 0.0169 'across training epochs'), the others above 0.046 with relative "
        "improvements of −16.98 % to −18.37 % (not given per backbone), only CNN with p = 0.0864. n/r = not "
        "reported.",
    ),
    "scale": Study(
        "scale",
        "Model scale comparison (baseline: small_5m)",
        tuple(Variant(p, _scale_label(p), p) for p in SCALE_PRESETS),
        {
            "Scale Small 5M": ("0.0292", "0.0229", "0.00", "nan", "ns"),
            "Scale Medium 10M": ("0.0178", "0.0208", "39.02", "0.0204", "*"),
            "Scale Medium 25M": ("**0.0116**", "0.0151", "60.27", "0.0204", "*"),
            "Scale Large 50M": ("0.0096", "0.0127", "67.18", "0.0257", "*"),
            "Scale Large 100M": ("0.0095", "0.0120", "67.50", "0.0291", "*"),
            "Scale Xlarge 200M": ("0.0104", "0.0133", "64.36", "0.0234", "*"),
        },
        "Table 'Model Scale Comparison Results'; the paper marks 25M as its choice (bold), although 50M and "
        "100M have lower losses.",
    ),
    "fusion": Study(
        "fusion",
        f"Fusion comparison (baseline: additive; backbone {DEFAULT_PRESET})",
        (
            Variant("additive", "Additive", DEFAULT_PRESET, {"fusion": "additive"}),
            Variant("concat", "Concat", DEFAULT_PRESET, {"fusion": "concat"}),
            Variant("input_concat", "Input Concat", DEFAULT_PRESET, {"fusion": "input_concat"}),
            Variant("film", "Parallel Branch (FiLM)", DEFAULT_PRESET, {"fusion": "film"}),
            Variant("adaptive_norm", "Adaptive Norm", DEFAULT_PRESET, {"fusion": "adaptive_norm"}),
            Variant("cross", "Cross (outer product)", DEFAULT_PRESET, {"fusion": "cross"}),
        ),
        {
            "Additive": ("**0.0159**", "0.0211", "0.00", "—", "—"),
            "Concat": ("0.0232", "0.0248", "−45.81", "0.1112", ""),
            "Input Concat": ("0.0171", "0.0230", "−7.86", "0.2473", ""),
            "Parallel Branch (FiLM)": ("0.0321", "0.0218", "−102.05", "0.0407", "*"),
            "Adaptive Norm": ("0.0178", "0.0229", "−11.90", "0.1015", ""),
            "Cross (outer product)": ("—", "—", "—", "—", "—"),
        },
        "Table 'Fusion Method Comparison Results' (five methods; the cross/outer-product fusion of the text is "
        "not in it).",
    ),
}


def shrink_config(config: ModelConfig, factor: int) -> ModelConfig:
    """``config`` with every width divided by ``factor`` (at least :data:`MIN_WIDTH`).

    ``width``, ``encoder_hidden`` and ``hidden_dims`` shrink; depths, heads, kernel size, k-NN, patch size and
    the cross rank stay. A transformer width is rounded up to a multiple of its heads.
    """
    if factor == 1:
        return config

    def div(value: int) -> int:
        return max(MIN_WIDTH, round(value / factor))

    width = div(config.width)
    if config.backbone == "transformer":
        width = config.heads * math.ceil(width / config.heads)
    hidden = div(config.encoder_hidden) if config.encoder_hidden else 0
    return dataclasses.replace(
        config, width=width, encoder_hidden=hidden, hidden_dims=tuple(div(d) for d in config.hidden_dims)
    )


# statistics ---------------------------------------------------------------------------------------------------------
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


# tables and curves --------------------------------------------------------------------------------------------------
TABLE_COLUMNS = (
    "Variant",
    "Val Loss",
    "Val Std",
    "Rel Improvement (%)",
    "p-value",
    "Sig",
    "Val Std (epochs)",
    "Train Loss",
    "Params",
    "FLOPs",
    "Seeds",
)
#: The by-pair table: the paper's columns (what a split by pair would give), and the seeds measured.
PAIR_COLUMNS = ("Variant", "Val Loss", "Val Std", "Rel Improvement (%)", "p-value", "Sig", "Seeds")


def _fmt(value: float, spec: str = ".4g") -> str:
    return "—" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def _si(value: float) -> str:
    """1234567 -> '1.23M' (k, M, G)."""
    for scale, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if value >= scale:
            return f"{value / scale:.3g}{suffix}"
    return f"{value:.3g}"


def _fmt_p(p: float) -> str:
    return _fmt(p, ".2e" if p < 1e-4 else ".4f")


#: How each column is printed in Markdown.
CELL_FORMATS = {
    "Variant": str,
    "Val Loss": _fmt,
    "Val Std": _fmt,
    "Rel Improvement (%)": lambda v: _fmt(v, ".2f"),
    "p-value": _fmt_p,
    "Sig": lambda sig: sig.replace("*", "\\*"),
    "Val Std (epochs)": _fmt,
    "Train Loss": _fmt,
    "Params": _si,
    "FLOPs": _si,
    "Seeds": str,
}


def table_rows(
    study: Study,
    summary: dict[str, dict[str, Any]],
    sizes: dict[str, tuple[int, int]],
    columns: Sequence[str] = TABLE_COLUMNS,
) -> list[list]:
    """Rows of ``columns`` (numbers, not strings), in study order."""
    rows = []
    for v in study.variants:
        s, (params, flops) = summary[v.name], sizes[v.name]
        values = {
            "Variant": v.label,
            "Val Loss": s["val_loss"],
            "Val Std": s["val_std"],
            "Rel Improvement (%)": s["rel_improvement"],
            "p-value": s["p_value"],
            "Sig": s["sig"],
            "Val Std (epochs)": s["val_std_epochs"],
            "Train Loss": s["train_loss"],
            "Params": params,
            "FLOPs": flops,
            "Seeds": s["seeds"],
        }
        rows.append([values[c] for c in columns])
    return rows


def format_markdown(rows: list[list], columns: Sequence[str] = TABLE_COLUMNS) -> str:
    """A table of :func:`table_rows` as Markdown, the lowest validation loss in bold (as the paper marks its
    choice)."""
    at = columns.index("Val Loss")
    losses = [r[at] for r in rows if not math.isnan(r[at])]
    best = min(losses) if losses else None
    lines = ["| " + " | ".join(columns) + " |", "|---|" + "---:|" * (len(columns) - 1)]
    for row in rows:
        cells = [CELL_FORMATS[c](value) for c, value in zip(columns, row, strict=True)]
        if row[at] == best:
            cells = [f"**{c}**" if c else c for c in cells]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_paper_table(study: Study) -> str:
    """The paper's numbers for the study, as printed there."""
    head = ("Variant", "Val Loss", "Val Std", "Rel Improvement (%)", "p-value", "Sig")
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    lines += [f"| {label} | " + " | ".join(row) + " |" for label, row in study.paper.items()]
    return "\n".join(lines) + f"\n\n{study.paper_note}"


def write_csv(path: Path, header: Sequence[str], rows: list[list]) -> None:
    """CSV with NaN as ``nan`` and floats at full precision."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    write_text_atomic(path, buf.getvalue())


def plot_curves(path: Path, study: Study, runs: dict[str, list[dict[str, Any]]], reference: float) -> None:
    """Train and validation L_m per epoch, mean over seeds (band: +- 1 std across seeds), one line per variant;
    dashed: the validation loss of predicting the training mean dq."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2, sharey=True)
    for i, v in enumerate(study.variants):
        rs = runs[v.name]
        if not rs:
            continue
        for ax, key in zip(axes, ("train", "val"), strict=True):
            curves = np.array([r[key] for r in rs])
            epochs = np.arange(1, curves.shape[1] + 1)
            mean, std = curves.mean(0), curves.std(0)
            ax.plot(epochs, mean, marker=".", color=f"C{i}", label=f"{v.label} (n={len(rs)})")
            ax.fill_between(epochs, mean - std, mean + std, color=f"C{i}", alpha=0.15, linewidth=0)
    axes[0].set(title="train loss L_m (with noise injection)", xlabel="epoch", ylabel="loss (normalised dq MSE)")
    axes[1].axhline(reference, color="0.5", linestyle="--", linewidth=1, label="predict the mean dq")
    axes[1].set(title="validation loss L_m", xlabel="epoch")
    for ax in axes:
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.suptitle(f"{study.title}: mean over seeds")
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100))


# runs ---------------------------------------------------------------------------------------------------------------
#: Defaults of the two modes; any option given on the command line wins.
MODES: dict[str, dict[str, Any]] = {
    "tiny": {
        "seeds": 3,
        "epochs": 8,
        "steps_per_epoch": 40,
        "batch_size": 64,
        "lr": 3e-3,
        "warmup_steps": 20,
        "shrink": 16,
        "knn": 4,
        "checkpoint_every": 4,
        "threads": 1,
        "pairs": 100_000,
        "skin_spacing": 0.08,
    },
    "full": {
        "seeds": 3,
        "epochs": 20,
        "steps_per_epoch": 1000,
        "batch_size": 256,
        "lr": 1e-3,
        "warmup_steps": 100,
        "shrink": 1,
        "knn": None,
        "checkpoint_every": 5,
        "threads": None,
        "pairs": 1_300_000,
        "skin_spacing": None,
    },
}


class SweepError(ValueError):
    """A run directory that does not belong to this sweep's settings."""


def prepare_data(args: argparse.Namespace) -> Path:
    """The dataset folder: ``--data``, or one generated (resumably) into ``OUT/data[-tiny]`` on ``--data-device``.

    Generation on the CPU is deterministic, so a later session on a fresh machine regenerates the same pairs and
    its runs continue the sweep (see :func:`data_id`).
    """
    if args.data:
        return Path(args.data)
    from mgwarp import Robot, Skin
    from mgwarp.data.store import generate_dataset

    out = Path(args.out) / ("data-tiny" if args.tiny else "data")
    robot = Robot.default()
    skin = Skin.sample(robot, spacing=args.skin_spacing) if args.skin_spacing else Skin.sample(robot)
    print(f"data: {out} ({args.pairs} pairs, {skin.n_points} MPs, generated on {args.data_device})", flush=True)
    generate_dataset(
        out,
        args.pairs,
        robot,
        skin,
        seed=0,
        traversals_per_shard=128,
        device=args.data_device,
        resume=True,
        progress=args.progress,
        workers=args.data_workers if args.data_device == "cpu" else 1,
    )
    return out


def data_id(*sources) -> str:
    """A path- and machine-independent name of the data the runs see (their ``TrainConfig.data``): a hash of the
    states, pairs and stored morphology of the given ``DatasetPairs``, so a run trained on other data is never
    continued or skipped as finished."""
    digest = hashlib.sha256()
    for source in sources:
        for array in (source.q, source.pairs, source.morphology):
            if array is not None:
                digest.update(array.cpu().numpy().tobytes())
    return f"pairs-sha256:{digest.hexdigest()[:16]}"


def mean_predictor_loss(train, val) -> float:
    """Validation L_m of always predicting the training split's mean dq, in units of its std per joint: the
    zero-skill reference for the table (1 on the training split itself)."""

    def dq(source):
        return (source.q[source.pairs[:, 1]] - source.q[source.pairs[:, 0]]).double().cpu()

    train_dq, val_dq = dq(train), dq(val)
    return float((((val_dq - train_dq.mean(0)) / train_dq.std(0)) ** 2).mean())


def by_pair_set(train, val):
    """Batches of new pairs between states of the training split (``train``, a ``DatasetPairs``) that no run
    trains on: as many as ``val`` has pairs, drawn with the dataset's interval mixture (``fresh_pairs``, seed
    ``FRESH_PAIRS_SEED``), so the same on every machine."""
    from mgwarp.data.pairs import FRESH_PAIRS_SEED, fresh_pairs

    pairs = fresh_pairs(train.split_data, train.dataset.mixture, FRESH_PAIRS_SEED)
    n = min(len(pairs), len(val.pairs))
    chosen = np.sort(np.random.default_rng(FRESH_PAIRS_SEED).choice(len(pairs), n, replace=False))
    return train.batches_of(pairs[chosen])


def by_pair_loss(run: str | Path, by_pair, robot, skin, device: str) -> float:
    """L_m of the run's final model (its newest checkpoint) on :func:`by_pair_set`'s pairs; NaN if the run
    directory has no model (result files carried without checkpoints)."""
    from mgwarp.model import resolve_model_file
    from mgwarp.train import evaluate

    try:
        resolve_model_file(run)
    except FileNotFoundError:
        return math.nan
    return float(evaluate(run, by_pair, robot, skin, device=device)["loss"])


def run_config(args: argparse.Namespace, variant: Variant, model: ModelConfig, seed: int, data: str) -> TrainConfig:
    """The TrainConfig of one (variant, seed) run."""
    fields = {k: v for k, v in model.to_dict().items() if k not in ("n_points", "n_dof")}
    return TrainConfig(
        preset=variant.preset,
        model=fields,
        epochs=args.epochs,
        steps_per_epoch=args.steps_per_epoch,
        batch_size=args.batch_size,
        lr=args.lr,
        warmup_steps=args.warmup_steps,
        seed=seed,
        device=args.device,
        out_dir=str(run_dir(args.out, args.study, variant.name, seed)),
        val_batches=0,
        checkpoint_every=min(args.checkpoint_every, args.epochs),
        keep_checkpoints=1,
        data=data,
        progress=args.progress,
        cuda_graph=bool(getattr(args, "cuda_graph", True)),
        cudnn_benchmark=bool(getattr(args, "cudnn_benchmark", False)),
    )


def run_dir(out: str | Path, study: str, variant: str, seed: int) -> Path:
    """``OUT/<study>/<variant>/seed<k>``."""
    return Path(out) / study / variant / f"seed{seed}"


@contextlib.contextmanager
def run_lock(run: str | Path):
    """Yields whether this process holds the lock of run ``OUT/<study>/<variant>/seed<k>``, the file
    ``OUT/<study>/.locks/<variant>-seed<k>.lock`` (``fcntl.flock``, held until the block ends; the system drops
    it when the process ends, so a killed sweep leaves no stale lock). Sweeps that share an ``OUT``
    (``--devices``, or several commands on one machine) train each run once."""
    run = Path(run)
    path = run.parent.parent / ".locks" / f"{run.parent.name}-{run.name}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def finished_result(config: TrainConfig) -> dict[str, Any] | None:
    """The saved result of a finished run with these settings; None when the run has not finished.

    Raises:
        SweepError: The run finished with other settings (device and paths may differ).
    """
    path = Path(config.out_dir) / RESULT_FILE
    if not path.is_file():
        return None
    result = json.loads(path.read_text())
    saved, now = result["train"], config.to_dict()
    diffs = [f"{k}: saved {saved.get(k)!r}, now {v!r}" for k, v in now.items() if saved.get(k) != v]
    diffs = [d for d in diffs if d.split(":")[0] not in RESUMABLE_FIELDS]
    if diffs:
        raise SweepError(f"{path}: finished with other settings ({'; '.join(diffs)}); use another --out")
    return result


def train_run(
    config: TrainConfig, train_source, val_source, robot, skin, by_pair=None, stop_by: float | None = None
) -> dict[str, Any] | None:
    """Trains (or resumes) one run and writes its ``result.json`` (settings, history, wall time of this call and,
    with ``by_pair`` (:func:`by_pair_set`), the final model's ``val_loss_by_pair``). ``stop_by``: see
    ``TrainConfig.stop_by``; a run stopped by it is checkpointed, writes no result and returns None."""
    from mgwarp.train import train

    t0 = time.perf_counter()
    timed = config if stop_by is None else dataclasses.replace(config, stop_by=stop_by)
    summary = train(timed, train_source, val_source, robot, skin, resume=True)
    if summary.get("stopped"):
        return None
    result = {
        "train": config.to_dict(),
        "history": summary["history"],
        "best_val_loss": summary["best_val_loss"],
        "wall_s": time.perf_counter() - t0,
    }
    if by_pair is not None:
        result["val_loss_by_pair"] = by_pair_loss(config.out_dir, by_pair, robot, skin, config.device)
    write_result(config, result)
    return result


def train_seconds(history: list[dict[str, Any]]) -> float:
    """Seconds spent in the run's training steps, summed over its epochs (``epoch_time_s`` of each history row;
    validation and checkpoints not included). Unlike ``wall_s`` (the last call's time), it survives resumes."""
    return float(sum(row.get("epoch_time_s") or 0.0 for row in history))


def write_result(config: TrainConfig, result: dict[str, Any]) -> None:
    """``result.json`` of a run, written atomically (its presence marks the run finished)."""
    write_text_atomic(Path(config.out_dir) / RESULT_FILE, json.dumps(result, indent=1))


def estimate(args: argparse.Namespace) -> str:
    """What is left of a study in ``OUT`` and how long it would take, from the folders alone (no data needed).

    Per variant: runs finished, in progress (epochs done, from each run's metrics.csv) and not started, the mean
    training-step time of an epoch measured in its runs (``epoch_time_s``: validation and checkpoints not
    included) and the seconds its remaining epochs would take at that rate. Only runs on the kind of device
    of ``--device`` (CUDA or CPU, from each run's saved settings) set the rate, so a study merged from a GPU and
    the CPU is estimated for the device it will train on. A variant with no such epoch takes its step time from
    ``args.bench`` (a ``tools/bench_backbones.py --json`` file: the row of its preset as the sweep trains it:
    matrix upsampling and Conv1d layout for the CNN, the gather in the compute dtype for the GNN, and the
    ``--cudnn-benchmark`` setting) times the steps per epoch, marked "bench". Returns a Markdown table and a
    total.
    """
    import torch

    def kind_of(device: str) -> str:  # cuda or cpu
        return torch.device(device).type

    study = STUDIES[args.study]
    bench = {}
    kind = kind_of(args.device)
    if args.bench:
        timed = json.loads(Path(args.bench).read_text())
        if not isinstance(timed, dict) or not isinstance(timed.get("rows"), list):
            raise SweepError(f"--bench {args.bench}: not a tools/bench_backbones.py --json file (no 'rows' list)")
        timed_on = timed.get("meta", {}).get("device")
        if timed_on and kind_of(timed_on) != kind:
            raise SweepError(
                f"--bench {args.bench}: timed on {timed_on}, but the estimate is for --device {args.device}; "
                f"pass a benchmark of a {kind} device or --device {timed_on}"
            )
        for row in timed["rows"]:
            if (
                row.get("step_ms")
                and row.get("upsample") in (None, "matmul")
                and row.get("layout") in (None, "ncl")
                and row.get("gather") in (None, "compute dtype")
                and (bool(row.get("cudnn_benchmark")) == bool(args.cudnn_benchmark))
            ):
                bench[row["preset"]] = row["step_ms"] / 1000.0
    chosen = [v for v in study.variants if not args.variants or v.name in args.variants]
    seeds = sorted(range(args.seeds) if args.only_seeds is None else args.only_seeds)
    rows, total, unknown = [], 0.0, []
    for v in chosen:
        finished, partial, fresh, times, left_epochs = 0, [], 0, [], 0
        for seed in seeds:
            folder = run_dir(args.out, study.name, v.name, seed)
            device = None  # where the run trained, from its saved settings
            if (folder / RESULT_FILE).is_file():
                finished += 1
                result = json.loads((folder / RESULT_FILE).read_text())
                history, device = result["history"], result.get("train", {}).get("device")
            elif (folder / "metrics.csv").is_file():
                if (folder / "config.json").is_file():
                    device = json.loads((folder / "config.json").read_text()).get("device")
                with open(folder / "metrics.csv", newline="") as f:
                    history = [{k: float(x) for k, x in r.items() if x} for r in csv.DictReader(f)]
                partial.append(len(history))
                left_epochs += max(0, args.epochs - len(history))
            else:
                history = []
                fresh += 1
                left_epochs += args.epochs
            if device is None or kind_of(device) == kind:
                times += [r["epoch_time_s"] for r in history if r.get("epoch_time_s")]
        per_epoch = float(np.mean(times)) if times else None
        source = "" if per_epoch is None else f" ({kind} runs)"
        if per_epoch is None and v.preset in bench and args.steps_per_epoch:
            per_epoch, source = bench[v.preset] * args.steps_per_epoch, " (bench)"
        left = None if per_epoch is None else per_epoch * left_epochs
        if left is None and left_epochs:
            unknown.append(v.name)
        total += left or 0.0
        rows.append(
            [
                v.label,
                f"{finished}/{len(seeds)}",
                ", ".join(f"{e}/{args.epochs}" for e in partial) or "—",
                fresh,
                "—" if per_epoch is None else f"{per_epoch:.3g}{source}",
                "—" if left is None else f"{left:,.0f}",
            ]
        )
    header = ["Variant", "Finished", "In progress (epochs)", "Not started", "s / epoch", "Left (s)"]
    text = _markdown(header, rows)
    summary = f"{study.name} in {args.out}: {total:,.0f} s ({total / 3600:.2f} h) of training steps left"
    if unknown:
        summary += f", plus {', '.join(unknown)} (no epoch measured yet)"
    return f"{text}\n\n{summary}."


def _markdown(header: Sequence[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def run_study(args: argparse.Namespace) -> int:
    """Trains every (variant, seed) of ``args.study`` not yet finished; writes the tables and curves of the
    finished runs first and again after each run."""
    from mgwarp.data.stream import DatasetPairs

    study = STUDIES[args.study]
    if args.time_limit is not None and not args.time_limit > 0:
        raise ValueError(f"--time-limit must be > 0 seconds, got {args.time_limit:g}")
    stop_by = None if args.time_limit is None else time.time() + args.time_limit  # counted from the call's start
    data = prepare_data(args)
    val = DatasetPairs(data, "val", batch_size=args.batch_size, device=args.device, shuffle=False)
    robot, skin = val.robot, val.skin
    train_sources = {0: DatasetPairs(data, "train", args.batch_size, args.device, shuffle=True, seed=0)}
    if args.steps_per_epoch is not None and args.steps_per_epoch > len(train_sources[0]):
        print(f"sweep: the training split has {len(train_sources[0])} batches; one pass per epoch", flush=True)
        args.steps_per_epoch = None
    ident = data_id(train_sources[0], val)
    if args.data_only:
        print(f"data ready: {data} ({ident}); no runs (--data-only)", flush=True)
        return 0
    models = {v.name: v.model_config(skin.n_points, robot.dof_count, args.shrink, args.knn) for v in study.variants}
    sizes = {name: (count_parameters(meta_model(c)), flops_per_sample(c)) for name, c in models.items()}
    reference = mean_predictor_loss(train_sources[0], val)
    by_pair = by_pair_set(train_sources[0], val)
    chosen = set(args.variants or [v.name for v in study.variants])
    chosen_seeds = set(range(args.seeds) if args.only_seeds is None else args.only_seeds)
    print(
        f"sweep {study.name}: {len(chosen)} variants x {len(chosen_seeds)} seeds, {args.epochs} epochs x "
        f"{args.steps_per_epoch or 'all'} steps of {args.batch_size}, widths / {args.shrink}, data {data} "
        f"({skin.n_points} MPs, {len(val.pairs)} val pairs; predicting the mean dq gives val loss {reference:.4g}), "
        f"{_where(args)}",
        flush=True,
    )
    jobs = [(seed, v) for seed in range(args.seeds) for v in study.variants]  # unchosen ones: finished runs only
    configs = {(seed, v.name): run_config(args, v, models[v.name], seed, ident) for seed, v in jobs}
    results: dict[tuple[int, str], dict] = {}
    pending = []  # (job number, seed, variant, config) of the chosen runs to train
    for i, (seed, v) in enumerate(jobs, 1):
        config = configs[seed, v.name]
        result = finished_result(config)
        if result is None:
            if v.name in chosen and seed in chosen_seeds:
                pending.append((i, seed, v, config))
            continue
        print(
            f"[{i}/{len(jobs)}] {study.name} {v.name} seed{seed}: skipped (finished, val loss "
            f"{result['history'][-1]['val_loss']:.4g})",
            flush=True,
        )
        if "val_loss_by_pair" not in result:  # finished before the by-pair loss was measured
            result["val_loss_by_pair"] = by_pair_loss(config.out_dir, by_pair, robot, skin, args.device)
            if not math.isnan(result["val_loss_by_pair"]):
                write_result(config, result)
        results[seed, v.name] = result

    def write_tables() -> None:  # with the runs other processes of a shared OUT have finished since
        for key, config in configs.items():
            if key not in results and (found := finished_result(config)) is not None:
                results[key] = found
        write_outputs(args, study, jobs, results, sizes, reference)

    write_tables()  # then after every run: current if killed
    start = time.monotonic()
    elsewhere = {}  # runs another process of this OUT held the lock of: (seed, name) -> config
    for i, seed, v, config in pending if args.train_runs else ():
        tag = f"[{i}/{len(jobs)}] {study.name} {v.name} seed{seed}"
        with run_lock(config.out_dir) as mine:
            if not mine:
                print(f"{tag}: skipped (another process of this OUT is training it)", flush=True)
                elsewhere[seed, v.name] = config
                continue
            if (found := finished_result(config)) is not None:  # finished by another process meanwhile
                results[seed, v.name] = found
                print(f"{tag}: skipped (finished by another process)", flush=True)
                continue
            print(f"{tag}: training {_si(sizes[v.name][0])} params -> {config.out_dir}", flush=True)
            if seed not in train_sources:  # one seed's source at a time
                train_sources = {seed: DatasetPairs(data, "train", args.batch_size, args.device, seed=seed)}
            result = train_run(config, train_sources[seed], val, robot, skin, by_pair, stop_by)
        if result is None:
            print(
                f"{tag}: stopped after its last epoch that fitted the --time-limit; the next call resumes it",
                flush=True,
            )
            break
        results[seed, v.name] = result
        val_loss, by_pair_val = result["history"][-1]["val_loss"], result["val_loss_by_pair"]
        print(
            f"{tag}: done in {result['wall_s']:.1f} s, val loss {val_loss:.4g} (by pair {by_pair_val:.4g})", flush=True
        )
        write_tables()
        if args.max_minutes is not None and time.monotonic() - start >= 60 * args.max_minutes:
            print(f"sweep {study.name}: --max-minutes {args.max_minutes:g} reached; no further runs", flush=True)
            break
    for key, config in elsewhere.items():  # finished by the other process since?
        if (found := finished_result(config)) is not None:
            results[key] = found
    done = sum(name in chosen and seed in chosen_seeds for seed, name in results)
    todo = len(chosen) * len(chosen_seeds)
    busy = sum(key not in results for key in elsewhere)
    if done == todo:
        state = "complete"
    elif done + busy == todo:  # e.g. a --devices worker whose last runs the other workers are finishing
        state = f"the other {busy} in training by another process of this OUT"
    else:
        state = "incomplete: run the same command again to continue"
    print(f"sweep {study.name}: {done}/{todo} runs finished ({state}); tables in {Path(args.out) / study.name}")
    return 0


def write_outputs(
    args: argparse.Namespace,
    study: Study,
    jobs: list[tuple[int, Variant]],
    results: dict[tuple[int, str], dict],
    sizes: dict[str, tuple[int, int]],
    reference: float,
) -> None:
    """table.md, table.csv, runs.csv and curves.png of a study in ``OUT/<study>/`` from the finished runs'
    ``results`` keyed by (seed, variant name), in ``jobs`` order (``reference``: see :func:`mean_predictor_loss`)."""
    runs: dict[str, list[dict[str, list[float]]]] = {v.name: [] for v in study.variants}
    run_rows: list[list] = []
    for seed, v in jobs:
        result = results.get((seed, v.name))
        if result is None:
            continue
        history = result["history"]
        pair_loss = float(result.get("val_loss_by_pair", math.nan))
        runs[v.name].append(
            {"train": [r["train_loss_m"] for r in history], "val": [r["val_loss"] for r in history], "pairs": pair_loss}
        )
        last = history[-1]
        run_rows.append([v.name, seed, last["train_loss_m"], last["val_loss"], result["best_val_loss"], pair_loss])
        run_rows[-1] += [len(history), round(result["wall_s"], 2), round(train_seconds(history), 2)]
        run_rows[-1] += [result["train"]["device"], run_precision(result["train"])]
    out = Path(args.out) / study.name
    out.mkdir(parents=True, exist_ok=True)
    tables = {}
    for metric, columns, name in (("val", TABLE_COLUMNS, "table.csv"), ("pairs", PAIR_COLUMNS, "table_pairs.csv")):
        tables[metric] = table_rows(study, summarize(runs, study.baseline.name, metric), sizes, columns)
        keyed = [[v.name, *row] for v, row in zip(study.variants, tables[metric], strict=True)]
        write_csv(out / name, ("Key", *columns), keyed)
    rows, pair_rows = tables["val"], tables["pairs"]
    run_header = (
        "Key",
        "Seed",
        "Train Loss",
        "Val Loss",
        "Best Val Loss",
        "Val Loss (pairs)",
        "Epochs",
        "Wall (s)",
        "Train (s)",
        "Device",
        "Precision",
    )
    write_csv(out / "runs.csv", run_header, run_rows)
    plot_curves(out / "curves.png", study, runs, reference)
    finished = [results[seed, v.name] for seed, v in jobs if (seed, v.name) in results]
    mode = f"tiny (widths / {args.shrink}, GNN k-NN {args.knn})" if args.tiny else "full"
    if not args.tiny and (args.shrink != 1 or args.knn is not None):
        mode = f"full, widths / {args.shrink}, GNN k-NN {args.knn or 'preset'}"
    settings = (
        f"Mode {mode}; {args.seeds} seeds, {args.epochs} epochs x {args.steps_per_epoch or 'all'} steps of "
        f"{args.batch_size} pairs, lr {args.lr:g}; trained on {runs_where(finished)}. Zero-skill reference: "
        f"predicting the training mean dq gives val loss {reference:.4g}."
    )
    legend = (
        "Val Loss: final-epoch validation L_m (normalised dq MSE), mean over seeds; Val Std: std across seeds; "
        "Val Std (epochs): std over the last quarter (>= 3) of the epochs, mean over seeds; Rel Improvement: "
        "positive = lower loss than the baseline; p-value: Welch's t-test of the per-seed final losses against the "
        "baseline's; Sig: \\*\\* p < 0.01, \\* p < 0.05, ns; Train Loss: final-epoch training L_m; Params and "
        "FLOPs (2 x MACs per inference sample) of the model as trained; best Val Loss in bold."
    )
    pair_legend = (
        "The same runs, each final model's L_m on new pairs between states of the training traversals (as many as "
        "the validation pairs, the same for every run): what a validation split by pair would measure. Statistics "
        "as above, over the seeds measured."
    )
    text = "\n\n".join(
        [
            f"# {study.title}",
            settings,
            "## Ours: held-out traversals",
            format_markdown(rows),
            legend,
            "## Ours: by pair",
            format_markdown(pair_rows, PAIR_COLUMNS),
            pair_legend,
            "## Paper",
            format_paper_table(study),
        ]
    )
    write_text_atomic(out / "table.md", text + "\n")


# command line -------------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """``sweep.py {backbone,scale,fusion} [options]``."""
    tiny, full = MODES["tiny"], MODES["full"]

    def both(key: str) -> str:
        return f"tiny {tiny[key]}, full {full[key]}"

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--tiny",
        action="store_true",
        help="CPU sweep in minutes: tiny generated data, widths / 16, GNN k-NN 4, short runs",
    )
    common.add_argument("--seeds", type=int, metavar="N", help=f"seeds 0..N-1 per variant ({both('seeds')})")
    common.add_argument(
        "--only-seeds",
        type=int,
        nargs="+",
        metavar="S",
        help="train only these of the seeds 0..N-1 (default: all), e.g. to share a study between machines and "
        "merge the run folders; the tables list every finished run",
    )
    common.add_argument("--epochs", type=int, metavar="E", help=f"epochs per run ({both('epochs')})")
    common.add_argument(
        "--steps-per-epoch",
        type=int,
        metavar="N",
        help=f"optimiser steps per epoch, 0 = one pass over the data ({both('steps_per_epoch')})",
    )
    common.add_argument("--batch-size", type=int, metavar="N", help=f"samples per batch ({both('batch_size')})")
    common.add_argument("--lr", type=float, metavar="X", help=f"peak AdamW learning rate ({both('lr')})")
    common.add_argument("--warmup-steps", type=int, metavar="N", help=f"linear warm-up steps ({both('warmup_steps')})")
    common.add_argument("--shrink", type=int, metavar="F", help=f"divide every width by F ({both('shrink')})")
    common.add_argument(
        "--knn", type=int, metavar="K", help="neighbours of the GNN's k-NN graph (tiny 4, full: the preset's 16)"
    )
    common.add_argument(
        "--checkpoint-every", type=int, metavar="N", help=f"epochs between checkpoints ({both('checkpoint_every')})"
    )
    common.add_argument("--data", metavar="DIR", help="dataset folder (default: generated into OUT/data[-tiny])")
    common.add_argument(
        "--pairs", type=int, metavar="N", help=f"pairs of the generated dataset without --data ({both('pairs')})"
    )
    common.add_argument(
        "--data-device", default="cpu", help="Warp device generating the data without --data (default %(default)s)"
    )
    common.add_argument(
        "--data-workers",
        type=int,
        default=min(16, os.cpu_count() or 1),
        metavar="N",
        help="processes generating the data on the CPU (default: the cores, at most 16: %(default)s)",
    )
    common.add_argument(
        "--skin-spacing",
        type=float,
        metavar="M",
        help="MP spacing [m] of the generated dataset's skin (tiny 0.08, full: the default skin's 0.025)",
    )
    common.add_argument(
        "--data-only",
        action="store_true",
        help="generate (or finish) the dataset, print its hash and stop: e.g. in the background before training",
    )
    common.add_argument(
        "--estimate",
        action="store_true",
        help="print what is left of the study in OUT and the training time it would take at the rates its runs "
        "measured, from the run folders alone (no data, no training)",
    )
    common.add_argument(
        "--bench",
        metavar="FILE",
        help="with --estimate: step times of variants not yet measured, from tools/bench_backbones.py --json FILE",
    )
    common.add_argument("--out", default="runs/sweep", metavar="OUT", help="output folder (default %(default)s)")
    common.add_argument("--device", default="cpu", help="torch/Warp device, e.g. cuda:0 (default %(default)s)")
    common.add_argument(
        "--devices",
        nargs="+",
        metavar="D",
        help="train on several devices at once, one worker process each, sharing the runs (e.g. cuda:0 cuda:1, "
        "or 'all': every CUDA device); the data is made first, the tables at the end",
    )
    common.add_argument(
        "--threads",
        type=int,
        metavar="N",
        help="torch CPU threads (tiny 1: robust on shared cores; full: torch's default)",
    )
    common.add_argument(
        "--max-minutes",
        type=float,
        metavar="M",
        help="stop after the run in progress once M minutes have passed (re-run to continue)",
    )
    common.add_argument(
        "--cudnn-benchmark",
        action="store_true",
        help="let cuDNN time its convolution algorithms on CUDA (the CNN's step; not compared with finished runs)",
    )
    common.add_argument(
        "--time-limit",
        type=float,
        metavar="S",
        help="end within S seconds of the start: a run stops after the last epoch that fits, checkpointed, and "
        "the next call resumes it (default: no limit)",
    )
    common.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=True, help="per-epoch lines of each run"
    )
    common.add_argument(
        "--cuda-graph",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="replay each training step from a CUDA graph on CUDA (mgwarp train --cuda-graph; default on)",
    )

    parser = argparse.ArgumentParser(
        prog="sweep.py",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Model-recommendation sweeps of the paper (backbone, scale, fusion): every variant x seed "
        "trained, resumable across sessions, tables (Markdown, CSV) and loss curves (PNG) per study.",
        epilog="examples:\n"
        "  python tools/sweep.py backbone --tiny\n"
        "  python tools/sweep.py scale --data data/pairs --device cuda:0 --max-minutes 20\n"
        "  python tools/sweep.py fusion --help",
    )
    sub = parser.add_subparsers(dest="study", required=True, metavar="{backbone,scale,fusion}")
    for study in STUDIES.values():
        names = [v.name for v in study.variants]
        study_parser = sub.add_parser(
            study.name,
            parents=[common],
            help=study.title,
            description=f"{study.title}. Variants: {', '.join(names)}. Runs in OUT/{study.name}/<variant>/seed<k>/; "
            f"table.md, table.csv, runs.csv and curves.png in OUT/{study.name}/.",
        )
        study_parser.add_argument(
            "--variants",
            nargs="+",
            choices=names,
            metavar="NAME",
            help=f"train only these variants (default: all of {', '.join(names)}); the tables list every variant "
            "and its finished runs",
        )
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parsed options with the mode's defaults filled in."""
    parser = build_parser()
    args = parser.parse_args(argv)
    for key, value in MODES["tiny" if args.tiny else "full"].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.steps_per_epoch == 0:
        args.steps_per_epoch = None
    args.train_runs = True  # False: only the tables (a --devices sweep once its workers have ended)
    outside = sorted({s for s in args.only_seeds or () if not 0 <= s < args.seeds})
    if outside:
        parser.error(f"--only-seeds {' '.join(map(str, outside))}: outside the seeds 0..{args.seeds - 1} of --seeds")
    return args


def worker_argv(argv: Sequence[str], device: str, data: str | Path, time_limit: float | None) -> list[str]:
    """A ``--devices`` worker's command line: ``argv`` without ``--devices`` (and its values), ``--device`` and
    ``--time-limit``, plus ``--device DEVICE --data DATA`` and what is left of the time limit."""
    out, skipping = [], False
    for token in argv:
        if skipping and not token.startswith("-"):
            continue
        skipping = False
        if token in ("--devices", "--device", "--time-limit", "--data"):
            skipping = True
        elif not token.startswith(("--devices=", "--device=", "--time-limit=", "--data=")):
            out.append(token)
    out += ["--device", device, "--data", str(data)]
    return out + ([] if time_limit is None else ["--time-limit", f"{time_limit:.3f}"])


def expand_devices(devices: Sequence[str]) -> list[str]:
    """``--devices`` as a list of torch devices (``all``: every CUDA device)."""
    if list(devices) != ["all"]:
        return list(devices)
    import torch

    n = torch.cuda.device_count()
    if n == 0:
        raise ValueError("--devices all: torch sees no CUDA device")
    return [f"cuda:{i}" for i in range(n)]


def _where(args: argparse.Namespace) -> str:
    return f"devices {' '.join(args.devices)}" if args.devices and not args.train_runs else f"device {args.device}"


def run_precision(train: dict[str, Any]) -> str:
    """The number format a run trained in, from its saved ``TrainConfig``: bf16 autocast on CUDA with ``amp``
    (``mgwarp.train`` ignores ``amp`` on the CPU), float32 otherwise."""
    import torch

    return "bf16" if torch.device(train["device"]).type == "cuda" and train.get("amp", True) else "float32"


def runs_where(results: Iterable[dict[str, Any]]) -> str:
    """Where the finished runs trained, e.g. ``cuda:0 (bf16) 1 run, cpu (float32) 2 runs``: runs merged from
    several machines or sessions are told apart in the table (each run's own device is in runs.csv)."""
    counts = Counter(f"{r['train']['device']} ({run_precision(r['train'])})" for r in results)
    return ", ".join(f"{where} {n} run{'s' if n != 1 else ''}" for where, n in counts.items()) or "no finished run"


def run_pool(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``--devices``: the data made here, then one worker process per device (``CUDA_VISIBLE_DEVICES`` set to
    its GPU) running this sweep; the runs' locks share them out. Each worker's lines are printed with its device
    in front. The tables are written once every worker has ended. Returns the highest worker exit code."""
    import subprocess
    import threading

    devices = expand_devices(args.devices)
    stop_by = None if args.time_limit is None else time.time() + args.time_limit
    data = prepare_data(args)
    if args.data_only:
        return run_study(args)
    procs, readers = [], []

    def relay(tag: str, stream) -> None:
        for line in stream:
            print(f"[{tag}] {line}", end="", flush=True)

    try:
        for k, device in enumerate(devices):
            env = dict(os.environ)
            local = device
            if device.startswith("cuda"):  # one GPU per worker: its cuda:0
                env["CUDA_VISIBLE_DEVICES"] = device.partition(":")[2] or "0"
                local = "cuda:0"
            left = None if stop_by is None else max(1.0, stop_by - time.time())
            cmd = [sys.executable, str(Path(__file__).resolve()), *worker_argv(argv, local, data, left)]
            proc = subprocess.Popen(
                cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
            )
            procs.append(proc)
            reader = threading.Thread(target=relay, args=(f"{device} #{k}", proc.stdout), daemon=True)
            reader.start()
            readers.append(reader)
        codes = [proc.wait() for proc in procs]
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
        for proc in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=30)
        for reader in readers:
            reader.join(timeout=5)
    failed = [f"{d} (status {c})" for d, c in zip(devices, codes, strict=True) if c]
    if failed:
        print(f"sweep {args.study}: workers failed: {', '.join(failed)}", file=sys.stderr, flush=True)
    args.data, args.train_runs, args.devices, args.device = str(data), False, devices, devices[0]
    code = run_study(args)
    return max([code, *codes])


def main(argv: Sequence[str] | None = None) -> int:
    """Runs one study; returns the exit code (1 with a message for invalid settings or data)."""
    import torch
    import warp as wp

    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    threads = torch.get_num_threads()
    torch.set_num_threads(args.threads or threads)
    try:
        if args.estimate:
            print(estimate(args))
            return 0
        return run_pool(args, argv) if args.devices else run_study(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"sweep.py: error: {exc}", file=sys.stderr)
        return 1
    finally:
        torch.set_num_threads(threads)


if __name__ == "__main__":
    sys.exit(main())
