"""The CUDA-graph training step (``GraphedTrainStep``, ``mgwarp train --cuda-graph``): the same losses and weights
as eager steps, fresh noise per replay, portable checkpoints, batches made inside the graph; on the CPU the same
code runs eagerly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from mgwarp import train
from mgwarp.model import list_checkpoints
from mgwarp.train import TrainConfig
from tests.train_support import TINY_MODEL, TinyPairs, kin, pairs, small_skin, tiny_config  # noqa: F401 (fixtures by name)


def _twin_models(device: str, noise_std: float, n_points: int = 40):
    """Two identical tiny models on ``device``, each with the optimiser and schedule ``mgwarp train`` builds."""
    import copy

    from mgwarp.model import ModelConfig, build_model

    dev = torch.device(device)
    torch.manual_seed(0)
    model = build_model(ModelConfig(n_points=n_points, n_dof=14, noise_std=noise_std, **TINY_MODEL)).to(dev)
    twins = []
    for m in (model, copy.deepcopy(model)):
        config = TrainConfig(preset=None, model=TINY_MODEL, lr=3e-3, warmup_steps=3, device=str(dev))
        opt = train.build_optimizer(m, config)
        twins.append((m, opt, train.build_scheduler(opt, config, total_steps=20)))
    return dev, twins


def _batches(dev: torch.device, sizes: list[int], n_points: int = 40):
    g = torch.Generator().manual_seed(5)
    out = []
    for b in sizes:
        m0 = torch.randn(b, n_points, 3, generator=g) * 0.3
        out.append((m0.to(dev), (0.01 * torch.randn(b, n_points, 3, generator=g)).to(dev), torch.randn(b, 14).to(dev)))
    return out


@pytest.mark.slow
def test_graphed_train_step_matches_eager_steps(device):
    """Same losses and weights as train_step, step for step, through warm-up, capture, replays, a scheduled lr and
    a batch of another size (eager); on CUDA the steps after the warm-up are graph replays."""
    dev, ((a, opt_a, sched_a), (b, opt_b, sched_b)) = _twin_models(device, noise_std=0.0)
    batches = _batches(dev, [16, 16, 16, 16, 16, 8, 16, 16])
    graphed = train.GraphedTrainStep(b.loss, opt_b, grad_clip=1.0, warmup=2)
    a.train(), b.train()
    for k, (m0, dm, dq) in enumerate(batches):
        want = train.train_step(a.loss, opt_a, m0, dm, dq, grad_clip=1.0)
        got = graphed(m0, dm, dq)
        torch.testing.assert_close(got["loss"], want["loss"], rtol=1e-5, atol=1e-7, msg=f"step {k}")
        sched_a.step(), sched_b.step()
    for (name, pa), pb in zip(a.named_parameters(), b.parameters(), strict=True):
        torch.testing.assert_close(pb, pa, rtol=1e-5, atol=1e-6, msg=name)
    assert train.scheduled_lr(sched_b) == pytest.approx(sched_a.get_last_lr()[0])
    if dev.type == "cuda":
        assert graphed.failure is None and graphed.graph is not None
        assert graphed.replays == 5  # 8 steps: 2 warm-up, the capture (replayed), the size-8 batch eager
    else:
        assert graphed.graph is None and graphed.replays == 0


@pytest.mark.slow
def test_graphed_train_step_draws_new_noise_every_replay(device):
    """With noise injection, bf16 autocast (CUDA) and a seeded generator, the captured step still draws fresh noise
    per step (the generator is registered with the graph) and the losses stay finite."""
    dev, ((model, opt, _), _) = _twin_models(device, noise_std=0.1)
    generator = torch.Generator(device=dev).manual_seed(0)
    graphed = train.GraphedTrainStep(model.loss, opt, generator, amp=dev.type == "cuda", grad_clip=1.0, warmup=2)
    model.train()
    m0, dm, dq = _batches(dev, [16])[0]
    noise_losses = [float(graphed(m0, dm, dq)["loss_g"]) for _ in range(6)]
    assert all(np.isfinite(noise_losses)) and min(noise_losses) > 0
    assert len(set(noise_losses)) == len(noise_losses), noise_losses  # a frozen noise sample would repeat
    if dev.type == "cuda":
        assert graphed.failure is None and graphed.replays == 4


@pytest.mark.slow
def test_graphed_run_writes_portable_checkpoints(tmp_path, kin, pairs, robot, small_skin, device):
    """``mgwarp train --cuda-graph`` on ``device`` (graphed on CUDA) records float learning rates and writes
    checkpoints whose optimiser state has a float lr and capturable off: a run cut off there resumes on the CPU."""
    _, val = pairs
    config = tiny_config(tmp_path / "run", epochs=3, device=device, cuda_graph=True)
    with pytest.raises(KeyboardInterrupt):
        train.train(config, TinyPairs(kin, 64, 16, seed=1, fail_at_epoch=2), val, robot, small_skin)
    newest = list_checkpoints(tmp_path / "run")[-1]
    state = torch.load(newest / "state.pt", map_location="cpu", weights_only=False)
    for group in state["optimizer"]["param_groups"]:
        assert isinstance(group["lr"], float) and not group.get("capturable", False)
    assert all(isinstance(v, float) for v in state["scheduler"]["_last_lr"])
    on_cpu = dataclasses.replace(config, device="cpu")
    resumed = train.train(on_cpu, TinyPairs(kin, 64, 16, seed=1), val, robot, small_skin, resume=True)
    assert [r["epoch"] for r in resumed["history"]] == [1, 2, 3]
    assert all(isinstance(r["lr"], float) and np.isfinite(r["train_loss"]) for r in resumed["history"])


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory, robot, small_skin):
    from mgwarp.data.store import generate_dataset
    from mgwarp.data.traversal import TraversalConfig

    out = tmp_path_factory.mktemp("in_graph") / "ds"
    generate_dataset(
        out,
        900,
        robot,
        small_skin,
        seed=2,
        traversal=TraversalConfig(steps=200),
        traversals_per_shard=4,
        progress=False,
    )
    return out


def test_in_graph_batches_train_like_host_batches(dataset_dir, small_skin, device):
    """GraphedTrainStep.step_in_graph on a dataset's InGraphBatches (its partial last batch passed in eagerly)
    gives the losses and weights of train_step on the dataset's batches, step for step; on CUDA the steps after
    the warm-up replay one graph that makes the batch too."""
    from mgwarp.data.stream import DatasetPairs, InGraphBatch

    dev, ((a, opt_a, _), (b, opt_b, _)) = _twin_models(device, noise_std=0.0, n_points=small_skin.n_points)
    host, made = (DatasetPairs(dataset_dir, "train", batch_size=64, device=device, seed=1) for _ in "ab")
    graph_batches = made.in_graph_batches()
    graphed = train.GraphedTrainStep(b.loss, opt_b, grad_clip=1.0, warmup=2)
    a.train(), b.train()
    steps = 0
    for k, (want_batch, item) in enumerate(zip(host, made.iter_in_graph(graph_batches), strict=True)):
        want = train.train_step(a.loss, opt_a, want_batch.m0, want_batch.dm, want_batch.dq, grad_clip=1.0)
        if isinstance(item, InGraphBatch):
            got = graphed.step_in_graph(graph_batches)
            steps += 1
        else:
            assert k == len(host) - 1 and len(item.q0) < 64
            got = graphed(item.m0, item.dm, item.dq)
        torch.testing.assert_close(got["loss"], want["loss"], rtol=1e-5, atol=1e-7, msg=f"step {k}")
    assert steps == len(host) - 1 >= 4
    for (name, pa), pb in zip(a.named_parameters(), b.parameters(), strict=True):
        torch.testing.assert_close(pb, pa, rtol=1e-5, atol=1e-6, msg=name)
    if dev.type == "cuda":
        assert graphed.failure is None and graphed.graph is None  # the partial batch ran eagerly
        assert graphed.replays == steps - 2
    else:
        assert graphed.replays == 0


def test_graphed_training_on_a_dataset_matches_eager_training(tmp_path, dataset_dir, device):
    """train() on a dataset with cuda_graph on (on CUDA: steps and their batches replayed from one graph) and off
    gives the same losses, epoch for epoch."""
    from mgwarp.data.stream import DatasetPairs

    runs = []
    for graph in (True, False):
        config = tiny_config(tmp_path / f"run{graph}", epochs=2, device=device, cuda_graph=graph, amp=False)
        source = DatasetPairs(dataset_dir, "train", batch_size=64, device=device, seed=1)
        val = DatasetPairs(dataset_dir, "val", batch_size=64, device=device, shuffle=False)
        runs.append(train.train(config, source, val, source.robot, source.skin)["history"])
    for got, want in zip(*runs, strict=True):
        for key in ("train_loss", "train_loss_m", "val_loss"):
            assert got[key] == pytest.approx(want[key], rel=1e-4), (key, got["epoch"])
