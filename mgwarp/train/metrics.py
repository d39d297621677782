"""Metrics of a model on pairs (loss, joint error [deg], morphology error [mm] through the Warp FK kernel), the
evaluation of a trained model (:func:`evaluate`), and a run's curves: metrics.csv, loss.png, TensorBoard, the
epoch lines."""

from __future__ import annotations

import csv
import io
import math
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from mgwarp.fileio import atomic_write, write_text_atomic
from mgwarp.kinematics import Kinematics
from mgwarp.model import MorphoGuard, check_run_skin, load_trained_model, morphoguard_loss, resolve_model_file
from mgwarp.robot import Robot
from mgwarp.skin import Skin

from .sources import batch_tensors, fresh_iter, has_len, model_device

#: Columns of metrics.csv, in order.
METRIC_COLUMNS = tuple(
    "epoch step lr train_loss train_loss_m train_loss_g val_loss val_joint_err_deg val_morph_err_mm "
    "epoch_time_s samples_per_s data_frac".split()
)


def joint_error(dq_pred: torch.Tensor, dq: torch.Tensor) -> torch.Tensor:
    """Mean absolute joint error per sample.

    Args:
        dq_pred: Predicted joint motion, (B, n_dof) [rad].
        dq: True joint motion, (B, n_dof) [rad].

    Returns:
        (B,) [rad] (metres for prismatic joints).
    """
    return (dq_pred.float() - dq.float()).abs().mean(-1)


def morphology_error(kin: Kinematics, q0: torch.Tensor, dq_pred: torch.Tensor, m_goal: torch.Tensor) -> torch.Tensor:
    """Mean material-point distance between the morphology reached by the prediction and the goal.

    Runs the Warp FK kernel on ``q0 + dq_pred`` (no clipping to the joint limits).

    Args:
        kin: Kinematics of the robot and skin the data belongs to.
        q0: Start configurations, (B, n_dof) [rad].
        dq_pred: Predicted joint motion, (B, n_dof) [rad].
        m_goal: Goal morphology Mg = M0 + dM, (B, N, 3) [m].

    Returns:
        (B,) mean over the N MPs of the Euclidean distance [m].
    """
    q = (q0.float() + dq_pred.float()).detach().contiguous()
    if q.is_cuda:
        import warp as wp

        with wp.ScopedStream(wp.stream_from_torch(q.device)):
            reached = kin.points(q)
    else:
        reached = kin.points(q)
    return (reached - m_goal.float()).norm(dim=-1).mean(-1)


@torch.no_grad()
def evaluate_batches(model: MorphoGuard, kin: Kinematics, batches: Iterable, progress: bool = False) -> dict[str, Any]:
    """Loss and errors of ``model`` (eval mode, no noise) over ``batches``, weighted by sample.

    Returns:
        ``{"loss", "joint_err_deg", "morph_err_mm", "samples", "batches"}``; ``loss`` is lambda_m L_m on normalised
        dq, as :meth:`MorphoGuard.loss` reports it in eval mode.

    Raises:
        ValueError: No batch, or batches that do not match the model.
    """
    return eval_metrics(eval_sums(model, kin, batches, progress))


@torch.no_grad()
def eval_sums(model: MorphoGuard, kin: Kinematics, batches: Iterable, progress: bool = False) -> torch.Tensor:
    """(5,) float64 sums over ``batches`` on the model's device: loss x samples, joint error [rad], morphology error
    [m], samples, batches (zeros for no batch, so that ranks' sums can be all-reduced)."""
    model.eval()
    device = model_device(model)
    norm, cfg = model.normalizer, model.config
    sums = torch.zeros(3, dtype=torch.float64, device=device)  # loss x samples, joint error, morphology error
    samples = count = 0
    for batch in tqdm(batches, desc="eval", disable=not progress, leave=False):
        q0, dq, m0, dm = batch_tensors(batch, device)
        pred = model(m0, dm)
        loss = morphoguard_loss(norm.normalize_dq(pred), norm.normalize_dq(dq), None, cfg.lambda_m, 0.0)["loss"]
        joint, morph = joint_error(pred, dq).sum(), morphology_error(kin, q0, pred, m0 + dm).sum()
        sums += torch.stack([loss * q0.shape[0], joint, morph]).double()
        samples, count = samples + q0.shape[0], count + 1
    return torch.cat([sums, sums.new_tensor([samples, count])])


def eval_metrics(sums: torch.Tensor) -> dict[str, Any]:
    """The metrics dict of :func:`evaluate_batches` from :func:`eval_sums` sums."""
    samples, count = int(sums[3]), int(sums[4])
    if not samples:
        raise ValueError("the evaluation source yielded no batches")
    loss, joint, morph = (sums[:3] / samples).tolist()
    return {
        "loss": loss,
        "joint_err_deg": math.degrees(joint),
        "morph_err_mm": 1000.0 * morph,
        "samples": samples,
        "batches": count,
    }


def format_metrics_table(metrics: dict[str, Any], title: str = "metric") -> str:
    """Markdown table of :func:`evaluate` metrics, one row per metric."""
    labels = {
        "loss": "loss (normalised dq MSE)",
        "joint_err_deg": "joint error [deg]",
        "morph_err_mm": "morphology error [mm]",
        "samples": "samples",
        "batches": "batches",
    }
    lines = [f"| {title} | value |", "|---|---:|"]
    for key, value in metrics.items():
        text = f"{value:.4g}" if isinstance(value, float) else str(value)
        lines.append(f"| {labels.get(key, key)} | {text} |")
    return "\n".join(lines)


def evaluate(
    checkpoint: str | Path | MorphoGuard,
    source: Iterable,
    robot: Robot,
    skin: Skin,
    device: str = "cpu",
    max_batches: int | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Metrics of a trained model on a source.

    Args:
        checkpoint: A model, a ``.safetensors`` model file, a checkpoint folder or a run directory.
        source: PairBatch-like batches (all of them, or the first ``max_batches``).
        robot: The robot of the data. skin: Its skin.
        device: Torch device.
        max_batches: Batches to evaluate (None: the whole source; required for infinite sources).
        progress: Show a progress bar.

    Returns:
        ``{"loss", "joint_err_deg", "morph_err_mm", "samples", "batches"}`` (see :func:`evaluate_batches`).

    Raises:
        FileNotFoundError: No model at ``checkpoint``.
        ValueError: Unreadable model (CheckpointError), or a model made for another number of MPs or joints.
    """
    if isinstance(checkpoint, MorphoGuard):
        model = checkpoint.to(device)
        where = "model"
    else:
        model = load_trained_model(checkpoint, device)
        where = resolve_model_file(checkpoint)
        check_run_skin(where, skin)
    cfg = model.config
    if (cfg.n_points, cfg.n_dof) != (skin.n_points, robot.dof_count):
        raise ValueError(
            f"{where}: model is for {cfg.n_points} MPs and {cfg.n_dof} DoF, the data has {skin.n_points} MPs and "
            f"{robot.dof_count} DoF"
        )
    if max_batches is None and not has_len(source):
        raise ValueError("the evaluation source has no len() (infinite): give max_batches")
    dev = torch.device(device)
    kin = Kinematics(robot, skin, device=str(dev) if dev.type == "cuda" else "cpu")
    batches = fresh_iter(source, 0)
    if max_batches is not None:
        batches = (b for _, b in zip(range(max_batches), batches, strict=False))
    return evaluate_batches(model, kin, batches, progress=progress)


def write_metrics_csv(path: Path, history: list[dict[str, Any]]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=METRIC_COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: "" if v is None else v for k, v in row.items()} for row in history)
    write_text_atomic(path, buf.getvalue())


def plot_curves(path: Path, history: list[dict[str, Any]]) -> None:
    """Writes loss.png (:func:`curves_figure`) atomically."""
    fig = curves_figure(history)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100))


def curves_figure(history: list[dict[str, Any]]):
    """The figure of loss.png: the motion loss L_m (train and validation), the noise-estimation loss L_g (train),
    the validation joint error and the validation morphology error per epoch, in four panels with integer epoch
    ticks, on the Agg canvas (no global backend change). The total training loss (L_m and L_g weighted) is in
    metrics.csv."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    def series(key: str, positive: bool = False) -> list[list]:
        points = [
            (row["epoch"], row[key]) for row in history if row[key] is not None and (row[key] > 0 or not positive)
        ]
        return [list(axis) for axis in zip(*points, strict=True)] or [[], []]

    fig = Figure(figsize=(17, 4), layout="constrained")
    FigureCanvasAgg(fig)
    ax_m, ax_g, ax_joint, ax_morph = fig.subplots(1, 4)
    ax_m.plot(*series("train_loss_m", True), "-o", color="C0", label="train")
    ax_m.plot(*series("val_loss", True), "--s", color="C1", mfc="none", label="validation")
    ax_m.set(ylabel="L_m (normalised dq MSE)", yscale="log", title="motion loss L_m")
    ax_g.set(ylabel="L_g (noise-estimation MSE)", title="noise-estimation loss L_g")
    if series("train_loss_g", True)[0]:
        ax_g.plot(*series("train_loss_g", True), "-^", color="C2", label="train")
        ax_g.set_yscale("log")
    else:
        ax_g.text(0.5, 0.5, "no noise injection\n(L_g = 0)", ha="center", va="center", transform=ax_g.transAxes)
    # one panel each: on twin axes two short series always coincide
    ax_joint.plot(*series("val_joint_err_deg"), "-o", color="C0", label="validation")
    ax_joint.set(ylabel="joint error [deg]", title="validation joint error")
    ax_morph.plot(*series("val_morph_err_mm"), "-s", color="C3", label="validation")
    ax_morph.set(ylabel="morphology error [mm]", title="validation morphology error")
    last = max((row["epoch"] for row in history), default=1)
    for ax in (ax_m, ax_g, ax_joint, ax_morph):
        ax.set_xlabel("epoch")
        ax.set_xlim(0.5, last + 0.5)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))
        ax.grid(alpha=0.3)
        if any(line.get_xdata().size for line in ax.get_lines()):
            ax.legend(loc="best")
    return fig


def summary_writer(run_dir: Path, purge_step: int | None):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        tqdm.write(
            "mgwarp train: tensorboard is not installed; skipping TensorBoard logging (metrics.csv and "
            "loss.png are written)",
            file=sys.stderr,
        )
        return None
    return SummaryWriter(str(run_dir / "tb"), purge_step=purge_step)


def log_scalars(writer: Any, row: dict[str, Any]) -> None:
    for key in METRIC_COLUMNS[2:]:
        if row[key] is not None:
            tag = key.replace("_", "/", 1) if key.startswith(("train_", "val_")) else f"perf/{key}"
            writer.add_scalar(tag, row[key], row["step"])
    writer.flush()


def epoch_line(row: dict[str, Any], epochs: int) -> str:
    line = f"epoch {row['epoch']}/{epochs}  train {row['train_loss']:.4g}"
    if row["val_loss"] is not None:
        line += (
            f"  val {row['val_loss']:.4g}  joint {row['val_joint_err_deg']:.3f} deg  "
            f"morph {row['val_morph_err_mm']:.2f} mm"
        )
    return line + f"  {row['samples_per_s']:.0f} samples/s  data {100 * row['data_frac']:.0f}%"
