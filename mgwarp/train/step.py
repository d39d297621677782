"""One optimiser step: AdamW with warm-up + cosine decay, the eager step (:func:`train_step`), and the step
replayed from one CUDA graph (:class:`GraphedTrainStep`)."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any

import torch

from .config import TrainConfig
from .sources import model_device


def build_optimizer(model: torch.nn.Module, config: TrainConfig) -> torch.optim.AdamW:
    """AdamW with weight decay on weight matrices (ndim >= 2) only; fused on CUDA."""
    params = [p for p in model.parameters() if p.requires_grad]
    groups = [
        {"params": [p for p in params if p.ndim >= 2], "weight_decay": config.weight_decay},
        {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0},
    ]
    fused = model_device(model).type == "cuda"
    return torch.optim.AdamW(groups, lr=config.lr, fused=fused or None)


def lr_factor(step: int, warmup_steps: int, total_steps: int, min_lr_ratio: float) -> float:
    """Learning-rate multiplier at optimiser step ``step`` (0-based): linear warm-up, then cosine decay."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps - 1))
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def build_scheduler(
    optimizer: torch.optim.Optimizer, config: TrainConfig, total_steps: int
) -> torch.optim.lr_scheduler.LambdaLR:
    """Warm-up + cosine schedule over ``total_steps`` optimiser steps (stepped once per step)."""
    warmup = min(config.warmup_steps, max(0, total_steps - 1))
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(step, warmup, total_steps, config.min_lr_ratio)
    )


def train_step(
    loss_fn: Callable[..., dict[str, torch.Tensor]],
    optimizer: torch.optim.Optimizer,
    m0: torch.Tensor,
    dm: torch.Tensor,
    dq: torch.Tensor,
    generator: torch.Generator | None = None,
    amp: bool = False,
    grad_clip: float = 0.0,
    params: list[torch.nn.Parameter] | None = None,
    autocast_cache: bool = True,
) -> dict[str, torch.Tensor]:
    """One optimiser step on a batch; returns the detached losses (no host synchronisation beyond the loss's input
    checks, which a CUDA-graph capture skips).

    Args:
        loss_fn: ``MorphoGuard.loss`` or a compiled wrapper of it.
        optimizer: The optimiser.
        m0: (B, N, 3) [m]. dm: (B, N, 3) [m]. dq: (B, n_dof) [rad].
        generator: RNG of the noise injection.
        amp: bf16 autocast of the forward pass (CUDA).
        grad_clip: Maximum global gradient norm (0: none).
        params: Parameters to clip (default: all of the optimiser's).
        autocast_cache: Autocast's weight-cast cache (must be off inside a CUDA-graph capture).
    """
    optimizer.zero_grad(set_to_none=True)
    with torch.autocast(m0.device.type, dtype=torch.bfloat16, enabled=amp, cache_enabled=autocast_cache):
        losses = loss_fn(m0, dm, dq, generator=generator)
    losses["loss"].backward()
    if grad_clip > 0:
        params = params if params is not None else [p for g in optimizer.param_groups for p in g["params"]]
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
    optimizer.step()
    return {k: v.detach() for k, v in losses.items()}


class GraphedTrainStep:
    """:func:`train_step` replayed from one CUDA graph: one graph launch per optimiser step instead of hundreds of
    kernel launches (a training step of these models is bound by the host's launches on a GPU, BENCHMARKS.md).

    The first ``warmup`` calls are eager steps on a side stream (they create the optimiser state and the autocast
    and cuBLAS workspaces). The next call captures forward, backward, clipping and the AdamW update into a graph:
    the optimiser becomes ``capturable`` with its learning rate in a device tensor, which the scheduler fills in
    place, and the noise generator is registered with the graph. From then on every call copies its batch into the
    graph's input tensors and replays it. Each call is one optimiser step on its batch, as :func:`train_step`.
    Batches of another shape than the captured one run eagerly, and so does every step after a capture that
    failed (with a warning naming the reason). Inside the graph the loss does not check its inputs for NaN/Inf;
    a non-finite loss still stops training at the end of the epoch.

    :meth:`step_in_graph` takes the batch from an ``InGraphBatches`` instead: its graph makes the batch too (the
    Warp pair-batch launches), so that a replay is the whole step and the host makes no batch at all. The two
    kinds of call keep separate graphs; with ``in_graph`` steps, calls with a batch (an epoch's last, partial
    batch) always run eagerly.

    Args:
        loss_fn, optimizer, generator, amp, grad_clip, params: As :func:`train_step`.
        warmup: Eager steps before the capture.
    """

    def __init__(
        self,
        loss_fn: Callable[..., dict[str, torch.Tensor]],
        optimizer: torch.optim.Optimizer,
        generator: torch.Generator | None = None,
        amp: bool = False,
        grad_clip: float = 0.0,
        params: list[torch.nn.Parameter] | None = None,
        warmup: int = 3,
    ) -> None:
        self.loss_fn, self.optimizer, self.generator = loss_fn, optimizer, generator
        self.amp, self.grad_clip, self.warmup = amp, grad_clip, int(warmup)
        self.params = params if params is not None else [p for g in optimizer.param_groups for p in g["params"]]
        self.calls, self.replays = 0, 0
        self.graph: torch.cuda.CUDAGraph | None = None
        self.failure: str | None = None
        self._inputs: tuple[torch.Tensor, ...] = ()
        self._losses: dict[str, torch.Tensor] = {}
        self._side: torch.cuda.Stream | None = None
        self.in_graph = None  # the InGraphBatches of step_in_graph, once called
        self._in_graph_graph: torch.cuda.CUDAGraph | None = None
        self._in_graph_losses: dict[str, torch.Tensor] = {}

    def _eager(self, m0: torch.Tensor, dm: torch.Tensor, dq: torch.Tensor) -> dict[str, torch.Tensor]:
        return train_step(
            self.loss_fn,
            self.optimizer,
            m0,
            dm,
            dq,
            self.generator,
            self.amp,
            self.grad_clip,
            self.params,
            autocast_cache=False,
        )

    def __call__(self, m0: torch.Tensor, dm: torch.Tensor, dq: torch.Tensor) -> dict[str, torch.Tensor]:
        """One optimiser step on (m0, dm, dq); the returned losses are the graph's outputs, valid until the next
        call (read them, or copy them, before then)."""
        self.calls += 1
        batch = (m0, dm, dq)
        if self.failure is not None or m0.device.type != "cuda" or self.in_graph is not None:
            return self._eager(*batch)
        if self.graph is not None:
            if any(x.shape != s.shape for x, s in zip(batch, self._inputs, strict=True)):
                return self._eager(*batch)
            return self._replay(batch)
        if self.calls <= self.warmup:
            return self._warm_up(batch)
        try:
            self._capture(batch)
        except Exception as exc:  # capture is an optimisation: report it and go on eagerly
            self._capture_failed(exc, m0.device)
            return self._eager(*batch)
        return self._replay(batch)

    def step_in_graph(self, graph_batches) -> dict[str, torch.Tensor]:
        """One optimiser step on the next batch of ``graph_batches`` (an ``mgwarp.data.stream.InGraphBatches``,
        loaded): warm-up and capture as for ``__call__``, with ``graph_batches.produce()`` run and captured
        before the step. Returns the losses, valid until the next call."""
        self.calls += 1
        if self.in_graph is None:
            self.in_graph = graph_batches
        elif graph_batches is not self.in_graph:
            raise ValueError("step_in_graph: a GraphedTrainStep serves one InGraphBatches")

        def produced() -> dict[str, torch.Tensor]:
            b = graph_batches.produce()
            return self._eager(b.m0, b.dm, b.dq)

        device = graph_batches.batch.m0.device
        if self.failure is not None or device.type != "cuda":
            return produced()
        if self._in_graph_graph is not None:
            self._in_graph_graph.replay()
            self.replays += 1
            return self._in_graph_losses
        if self.calls <= self.warmup:
            return self._on_side_stream(device, produced)
        try:
            graph = self._new_graph(device)
            with torch.cuda.graph(graph, stream=self._side):
                self._in_graph_losses = produced()
            self._in_graph_graph = graph
        except Exception as exc:  # as in __call__: report it and go on eagerly
            self._capture_failed(exc, device)
            return produced()
        self._in_graph_graph.replay()
        self.replays += 1
        return self._in_graph_losses

    def _capture_failed(self, exc: Exception, device: torch.device) -> None:
        self.failure = f"{type(exc).__name__}: {exc}".splitlines()[0]
        self.graph = self._in_graph_graph = None
        warnings.warn(
            f"CUDA-graph capture of the training step failed ({self.failure}); training goes on eagerly",
            stacklevel=3,
        )
        torch.cuda.synchronize(device)

    def _on_side_stream(self, device: torch.device, fn: Callable[[], dict[str, torch.Tensor]]):
        """``fn()`` on the side stream the capture runs on, ordered after the current stream's work and before
        its next work (a warm-up step)."""
        if self._side is None:
            self._side = torch.cuda.Stream(device=device)
        current = torch.cuda.current_stream(device)
        self._side.wait_stream(current)
        with torch.cuda.stream(self._side):
            losses = fn()
        current.wait_stream(self._side)
        return losses

    def _new_graph(self, device: torch.device) -> torch.cuda.CUDAGraph:
        """An empty graph, with the optimiser made capturable, the noise generator registered and the gradients
        cleared (the graph allocates them)."""
        for group in self.optimizer.param_groups:
            group["capturable"] = True
            if not torch.is_tensor(group["lr"]):
                group["lr"] = torch.tensor(float(group["lr"]), device=device)
        graph = torch.cuda.CUDAGraph()
        if self.generator is not None:
            graph.register_generator_state(self.generator)
        self.optimizer.zero_grad(set_to_none=True)
        torch.cuda.synchronize(device)
        return graph

    def _replay(self, batch: tuple[torch.Tensor, ...]) -> dict[str, torch.Tensor]:
        for static, x in zip(self._inputs, batch, strict=True):
            static.copy_(x)
        self.graph.replay()
        self.replays += 1
        return self._losses

    def _warm_up(self, batch: tuple[torch.Tensor, ...]) -> dict[str, torch.Tensor]:
        losses = self._on_side_stream(batch[0].device, lambda: self._eager(*batch))
        for x in batch:
            x.record_stream(self._side)
        return losses

    def _capture(self, batch: tuple[torch.Tensor, ...]) -> None:
        graph = self._new_graph(batch[0].device)
        self._inputs = tuple(x.detach().clone() for x in batch)
        with torch.cuda.graph(graph):
            self._losses = self._eager(*self._inputs)
        self.graph = graph


def scheduled_lr(scheduler: torch.optim.lr_scheduler.LambdaLR, group: int = 0) -> float:
    """The learning rate ``scheduler`` sets for its current step, as a Python float (no device read, also when the
    optimiser holds its learning rate in a device tensor)."""
    return float(scheduler.base_lrs[group] * scheduler.lr_lambdas[group](scheduler.last_epoch))


def host_floats(state: dict[str, Any]) -> dict[str, Any]:
    """An optimiser or scheduler state dict with its 0-d learning-rate tensors as floats and ``capturable`` off,
    so a checkpoint written by a graphed run loads into any optimiser (CPU or GPU, eager or graphed)."""
    state = dict(state)
    if "param_groups" in state:
        groups = []
        for g in state["param_groups"]:
            g = dict(g)
            if torch.is_tensor(g.get("lr")):
                g["lr"] = float(g["lr"])
            if "capturable" in g:
                g["capturable"] = False
            groups.append(g)
        state["param_groups"] = groups
    if "_last_lr" in state:
        state["_last_lr"] = [float(v) if torch.is_tensor(v) else v for v in state["_last_lr"]]
    return state
