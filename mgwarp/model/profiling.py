"""Parameter and FLOP counts, and the Markdown model table."""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from mgwarp.model.config import ModelConfig
from mgwarp.model.loss import morphoguard_loss
from mgwarp.model.morphoguard import MorphoGuard
from mgwarp.model.presets import PAPER_N_DOF, PAPER_N_POINTS, PRESETS, get_preset


def count_parameters(model: nn.Module) -> int:
    """Number of parameters (buffers such as normaliser statistics excluded); works on the meta device."""
    return sum(p.numel() for p in model.parameters())


def meta_model(config: ModelConfig) -> MorphoGuard:
    """Builds a model on the meta device (shapes only, no memory), with a dummy graph for the gnn backbone."""
    with torch.device("meta"):
        reference = torch.zeros(config.n_points, 3) if config.backbone == "gnn" else None
        return MorphoGuard(config, reference).eval()


def _embedding_bag_flops(weight_shape, indices_shape, *args, **kwargs) -> int:
    """2 FLOPs per (index, feature) of an ``embedding_bag`` weighted sum (the GNN's
    :func:`~mgwarp.model.neighbours.neighbour_sum`): the multiply-accumulates of the product it replaces. An
    unweighted sum (the reverse-table backward of :func:`~mgwarp.model.neighbours.gather_neighbours`, in place
    of an index-add) counts none, as ``FlopCounterMode`` counts no index-add."""
    weighted = kwargs.get("per_sample_weights", args[4] if len(args) > 4 else None) is not None
    return 2 * math.prod(indices_shape) * weight_shape[-1] if weighted else 0


#: FLOP formulas ``FlopCounterMode`` lacks, for the ops the models run (``_embedding_bag_forward_only`` where no
#: gradient is recorded, as inside an autograd Function's forward).
FLOP_FORMULAS = {
    op: _embedding_bag_flops for op in (torch.ops.aten._embedding_bag, torch.ops.aten._embedding_bag_forward_only)
}


def flops_per_sample(config: ModelConfig) -> int:
    """FLOPs of one inference forward pass (batch of 1), counted by ``FlopCounterMode`` on the meta device.

    Counts matrix products, convolutions, attention and the GNN's neighbour sums (:data:`FLOP_FORMULAS`) at
    2 FLOPs per multiply-accumulate; element-wise ops, normalisation and the training-only noise head are not
    included.
    """
    model = meta_model(config)
    x = torch.zeros(1, config.n_points, 3, device="meta")
    with FlopCounterMode(display=False, custom_mapping=FLOP_FORMULAS) as counter:
        model.predict_normalized(x, x)
    return counter.get_total_flops()


def training_step_flops(config: ModelConfig, batch_size: int) -> int:
    """FLOPs of one training step's loss and backward pass at ``batch_size`` (noise head included; the
    optimiser's element-wise update not), counted as :func:`flops_per_sample` counts them, on the meta device."""
    model = meta_model(config).train()
    x = torch.zeros(batch_size, config.n_points, 3, device="meta")
    dq = torch.zeros(batch_size, config.n_dof, device="meta")
    with FlopCounterMode(display=False, custom_mapping=FLOP_FORMULAS) as counter:
        # MorphoGuard.loss without its input checks (a value check cannot run on the meta device)
        z = model.features(x, x)
        noise = config.noise_std * torch.randn(z.shape, device="meta")
        g, t = model.backbone(z + noise)
        loss_g = model.noise_loss(t, noise)
        losses = morphoguard_loss(model.head(g), dq, loss_g, config.lambda_m, config.lambda_g)
        losses["loss"].backward()
    return counter.get_total_flops()


def format_model_table(n_points: int = PAPER_N_POINTS, n_dof: int = PAPER_N_DOF) -> str:
    """Markdown table of every preset: our parameters and FLOPs next to the paper's.

    Args:
        n_points: Material points N of the robot.
        n_dof: Joints of the robot.

    Returns:
        The table, one row per preset, followed by a line stating N and n_dof.
    """
    lines = [
        "| preset | backbone | depth x width | params [M] | paper params [M] | params vs paper | GFLOPs/sample | "
        "paper GFLOPs |",
        "|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for name, preset in PRESETS.items():
        config = get_preset(name, n_points, n_dof)
        params = count_parameters(meta_model(config)) / 1e6
        paper_gflops = "-" if preset.paper_gflops is None else f"{preset.paper_gflops:.2f}"
        lines.append(
            f"| {name} | {config.backbone} | {config.depth} x {config.width} | {params:.2f} | "
            f"{preset.paper_params_m:.1f} | {100 * (params / preset.paper_params_m - 1):+.1f}% | "
            f"{flops_per_sample(config) / 1e9:.4f} | {paper_gflops} |"
        )
    lines.append(
        f"\nN = {n_points} material points, {n_dof} DoF. Our FLOPs: 2 x multiply-accumulates of one sample. Paper "
        "values as reported (its FLOPs are 127-191 x its parameter counts; see mgwarp.model.presets)."
    )
    return "\n".join(lines)
