"""The MorphoGuard training objective L_total = lambda_1 L_m + lambda_2 L_g."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def morphoguard_loss(
    dq_pred: torch.Tensor,
    dq_target: torch.Tensor,
    loss_g: torch.Tensor | None,
    lambda_m: float,
    lambda_g: float,
) -> dict[str, torch.Tensor]:
    """Combines the motion loss and the noise-estimation loss.

    Args:
        dq_pred: Predicted joint motion, (B, n_dof), normalised units.
        dq_target: True joint motion, (B, n_dof), normalised units.
        loss_g: The noise-estimation loss L_g = MSE(noise_pred, noise), a scalar
            (:meth:`~mgwarp.model.MorphoGuard.noise_loss`); None when no noise was injected (eval mode or sigma = 0).
        lambda_m: Weight of L_m = MSE(dq_pred, dq_target).
        lambda_g: Weight of L_g.

    Returns:
        ``{"loss", "loss_m", "loss_g"}`` scalars; ``loss_g`` is 0 (and adds nothing) when no noise was injected.
    """
    loss_m = F.mse_loss(dq_pred, dq_target)
    loss_g = dq_pred.new_zeros(()) if loss_g is None else loss_g
    return {"loss": lambda_m * loss_m + lambda_g * loss_g, "loss_m": loss_m, "loss_g": loss_g}
