"""``torch.compile`` of the training loss (``mgwarp train --compile``, ``mgwarp sweep --compile``): the compiled
step computes what the eager one computes, and on CUDA it is captured and replayed in the training step's CUDA
graph (:class:`mgwarp.train.GraphedTrainStep`)."""

import copy

import pytest
import torch

from mgwarp import train
from mgwarp.model import ModelConfig, build_model
from mgwarp.train import TrainConfig

#: Relative tolerance of the losses, and of each weight against its tensor's largest entry, after the steps:
#: Inductor fuses and reorders float32 reductions (measured on the CPU: weights within 2e-5 of their tensors'
#: largest entries after five steps).
RTOL = 1e-4
#: And of the weights (an absolute floor, 1 % of a step of AdamW at the test's learning rate of 1e-4): the layer
#: norms' biases start at 0 (measured, CPU: 7.7e-8 apart after five steps, at 5e-4).
WEIGHT_ATOL = 1e-6


def _models(backbone: str, device: str):
    config = ModelConfig(
        backbone=backbone,
        n_points=40,
        n_dof=5,
        width=32,
        depth=2,
        encoder_hidden=16,
        knn=6,
        patch_size=4,
        heads=2,
        noise_std=0.3,
        dropout=0.1,  # random draws, which go through the compiled code too
    )
    torch.manual_seed(0)
    reference = torch.rand(config.n_points, 3) if backbone == "gnn" else None
    model = build_model(config, reference).to(device).train()
    twins = []
    for m in (model, copy.deepcopy(model)):
        opt = train.build_optimizer(m, TrainConfig(preset=None, lr=1e-4, device=device))
        twins.append((m, opt, torch.Generator(device).manual_seed(7)))
    return config, twins


@pytest.mark.slow
@pytest.mark.parametrize("backbone", ["transformer", "gnn"])
def test_a_compiled_training_step_equals_the_eager_one(backbone, device):
    """Five optimiser steps of the eager loss and of the compiled one (Inductor drawing its random numbers from
    torch's generators, ``fallback_random``, so that the noise and dropout draws are the same): the same losses
    every step and the same weights after; on CUDA the compiled steps after the warm-up are graph replays."""
    import torch._inductor.config as inductor

    torch._dynamo.reset()
    config, ((eager, opt_e, gen_e), (compiled, opt_c, gen_c)) = _models(backbone, device)
    g = torch.Generator().manual_seed(1)
    batch = tuple(
        x.to(device)
        for x in (
            torch.rand(4, config.n_points, 3, generator=g),
            0.05 * torch.randn(4, config.n_points, 3, generator=g),
            torch.randn(4, config.n_dof, generator=g),
        )
    )
    graphed = train.GraphedTrainStep(torch.compile(compiled.loss), opt_c, gen_c, grad_clip=1.0, warmup=2)
    with inductor.patch(fallback_random=True):
        for k in range(5):
            torch.manual_seed(100 + k)  # dropout's draws: torch's default generator, the same state for both
            want = train.train_step(eager.loss, opt_e, *batch, gen_e, grad_clip=1.0)
            torch.manual_seed(100 + k)
            got = graphed(*batch)
            for key in ("loss", "loss_m", "loss_g"):
                torch.testing.assert_close(
                    got[key], want[key], rtol=RTOL, atol=0.0, msg=lambda m, k=k, key=key: f"step {k}, {key}: {m}"
                )
    for (name, pe), pc in zip(eager.named_parameters(), compiled.parameters(), strict=True):
        atol = RTOL * float(pe.abs().max()) + WEIGHT_ATOL  # the layer norms' biases start at 0
        torch.testing.assert_close(pc, pe, rtol=0.0, atol=atol, msg=lambda m, name=name: f"{name}: {m}")
    if torch.device(device).type == "cuda":
        assert graphed.failure is None and graphed.replays == 3  # 2 warm-up steps, the capture (replayed), 2 more


def test_sweep_compile_reaches_every_runs_train_config():
    """``mgwarp sweep --compile`` (off by default) is each run's ``TrainConfig.compile``."""
    import dataclasses

    from mgwarp.cli import build_parser
    from mgwarp.model import get_preset
    from mgwarp.studies import definitions
    from mgwarp.studies.config import SweepConfig
    from mgwarp.studies.sweep import run_config

    variant = definitions.STUDIES["backbone"].variants[0]
    model = get_preset(variant.preset, 40, 14)
    for argv, want in (([], False), (["--compile"], True), (["--no-compile"], False)):
        args = build_parser().parse_args(["sweep", "backbone", *argv])
        fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(SweepConfig) if hasattr(args, f.name)}
        settings = SweepConfig(**fields).resolved()
        assert settings.compile is want
        assert run_config(settings, variant, model, 0, "/d").compile is want
