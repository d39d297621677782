"""The learned controller's run-time law: a MorphoGuard model iterated with FK feedback, batch first.

One control step from the configuration ``q`` with morphology ``M0`` towards the target morphology ``Mg``::

    q_0 = q, M_0 = M0
    for k in 0 .. iterations - 1:
        dq_k    = f(M_k, s (Mg - M_k)) / s  [- f(M_k, 0) / s]     s = query_scale; the bracket: structural zero
        q_{k+1} = clip(q_k + gain * dq_k, joint limits)
        M_{k+1} = FK(q_{k+1})                                     FK of the skin: the only kinematics used
    q_next = clip(q + clip(q_K - q, +-max_step), joint limits)

With the structural zero, the fixed point of the iteration is ``M = Mg`` itself, not ``Mg`` plus the network's
bias at ``dM = 0``; ``query_scale`` > 1 asks the model for a move ``s`` times longer in the same direction (a
model trained on long moves then sees a query inside its training distribution) and applies ``1/s`` of it. No
Jacobian and no IK: the network makes every joint move, and the FK of the skin (``M = T(q) P_e``) feeds back the
morphology it reached.

:class:`LearnedPolicy` works on torch tensors, ``q (B, n_dof)``, morphologies ``(B, N, 3)``;
``mgwarp.control.controllers.LearnedController`` runs it in the closed loop (the Warp FK kernel as ``FK``).
``PolicyConfig(iterations=1, gain=0.2, structural_zero=False)`` is the law of the first learned controller
(one forward, a fifth of the predicted move per step).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch

Model = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (M0 (B, N, 3), dM (B, N, 3)) [m] -> dq (B, n_dof)
FK = Callable[[torch.Tensor], torch.Tensor]  # q (B, n_dof) -> M (B, N, 3) [m]


@dataclass(frozen=True)
class PolicyConfig:
    """Settings of :class:`LearnedPolicy`.

    Attributes:
        iterations: Model evaluations per control step, each followed by an FK of the configuration it reached.
        gain: Fraction of each evaluation's ``dq`` applied (1: the whole predicted move).
        structural_zero: Subtract ``f(M, 0)`` from every prediction, so that ``dM = 0`` commands no motion.
        query_scale: ``s``: the model is asked for ``s * dM`` and its answer divided by ``s`` (1: as is).
        max_step: Largest change of each joint per control step [rad or m] (0.02 rad per 10 ms: 2 rad/s).
    """

    iterations: int = 4
    gain: float = 1.0
    structural_zero: bool = True
    query_scale: float = 1.0
    max_step: float = 0.02

    def __post_init__(self) -> None:
        if not (isinstance(self.iterations, int) and not isinstance(self.iterations, bool) and self.iterations >= 1):
            raise ValueError(f"PolicyConfig.iterations must be an int >= 1, got {self.iterations!r}")
        if not (isinstance(self.gain, (int, float)) and math.isfinite(self.gain) and self.gain >= 0):
            raise ValueError(f"PolicyConfig.gain must be a finite number >= 0 (0: no motion), got {self.gain!r}")
        for name in ("query_scale", "max_step"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"PolicyConfig.{name} must be a finite number > 0, got {value!r}")
        if not isinstance(self.structural_zero, bool):
            raise ValueError(f"PolicyConfig.structural_zero must be a bool, got {self.structural_zero!r}")

    def to_dict(self) -> dict:
        return asdict(self)


class LearnedPolicy:
    """The learned fixed-point iteration of the module docstring.

    Args:
        model: ``f(M0, dM) -> dq``: morphologies ``(B, N, 3)`` [m] to joint moves ``(B, n_dof)`` (a MorphoGuard in
            eval mode, or any callable).
        fk: ``q (B, n_dof) -> M (B, N, 3)`` [m], the skin's FK (e.g. ``Kinematics.points`` on torch tensors).
        lower: ``(n_dof,)`` lower joint limits [rad or m].
        upper: ``(n_dof,)`` upper joint limits [rad or m].
        config: Iterations, gain, structural zero, query scale, step limit.
    """

    def __init__(self, model: Model, fk: FK, lower, upper, config: PolicyConfig | None = None):
        self.model, self.fk = model, fk
        self.config = config or PolicyConfig()
        lower, upper = torch.as_tensor(lower, dtype=torch.float32), torch.as_tensor(upper, dtype=torch.float32)
        if lower.ndim != 1 or lower.shape != upper.shape or not bool(torch.all(lower <= upper)):
            raise ValueError(f"lower and upper must be (n_dof,) with lower <= upper, got {lower.shape}, {upper.shape}")
        self.lower, self.upper = lower, upper

    def _check(self, q: torch.Tensor, m0: torch.Tensor, mg: torch.Tensor) -> None:
        n = self.lower.shape[0]
        if q.ndim != 2 or q.shape[1] != n:
            raise ValueError(f"q must be (B, {n}), got {tuple(q.shape)}")
        for name, m in (("m0", m0), ("mg", mg)):
            if m.ndim != 3 or m.shape[0] != q.shape[0] or m.shape[2] != 3:
                raise ValueError(f"{name} must be (B={q.shape[0]}, N, 3), got {tuple(m.shape)}")
        if m0.shape != mg.shape:
            raise ValueError(f"m0 and mg must have the same shape, got {tuple(m0.shape)} and {tuple(mg.shape)}")
        for name, x in (("q", q), ("m0", m0), ("mg", mg)):
            if not bool(torch.isfinite(x).all()):
                raise ValueError(f"{name} contains NaN or inf: the learned policy refuses non-finite input")

    def predict(self, m: torch.Tensor, mg: torch.Tensor) -> torch.Tensor:
        """One evaluation: the joint move ``(B, n_dof)`` from morphology ``m`` towards ``mg`` (query scale and
        structural zero applied; no gain)."""
        cfg = self.config
        dm = cfg.query_scale * (mg - m)
        if cfg.structural_zero:  # f(M, s dM) - f(M, 0), one batch of 2B
            both = self.model(torch.cat([m, m]), torch.cat([dm, torch.zeros_like(dm)]))
            dq = both[: m.shape[0]] - both[m.shape[0] :]
        else:
            dq = self.model(m, dm)
        return dq / cfg.query_scale

    @torch.no_grad()
    def step(self, q: torch.Tensor, m0: torch.Tensor, mg: torch.Tensor, check: bool = True) -> torch.Tensor:
        """The next joint command ``(B, n_dof)`` from ``q (B, n_dof)``, its morphology ``m0`` and the target ``mg``
        ``(B, N, 3)`` [m]. ``check=False`` skips the shape and NaN checks (host syncs): the closed loop's fast path,
        whose NaN guard is the scene's ``check``.

        Raises:
            ValueError: Wrong shapes, or NaN/inf in any input or in a model output (with ``check``).
        """
        if check:
            self._check(q, m0, mg)
        cfg = self.config
        if self.lower.device != q.device:
            self.lower, self.upper = self.lower.to(q.device), self.upper.to(q.device)
        lower, upper = self.lower, self.upper
        q_k, m_k = q.float(), m0.float()
        mg = mg.float()
        for k in range(cfg.iterations):
            dq = self.predict(m_k, mg)
            if check and not bool(torch.isfinite(dq).all()):
                raise ValueError("the model returned NaN or inf")
            q_k = torch.minimum(torch.maximum(q_k + cfg.gain * dq, lower), upper)
            if k + 1 < cfg.iterations:
                m_k = self.fk(q_k.contiguous()).to(mg.dtype)
        step = torch.clamp(q_k - q, -cfg.max_step, cfg.max_step)
        return torch.minimum(torch.maximum(q + step, lower), upper)
