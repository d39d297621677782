"""A study's tables and curves: rows in the paper's columns, Markdown and CSV, and the loss curves of every variant."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mgwarp.fileio import atomic_write, write_text_atomic
from mgwarp.studies.definitions import Study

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


def format_si(value: float) -> str:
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
    "Params": format_si,
    "FLOPs": format_si,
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


def markdown_table(header: Sequence[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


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
