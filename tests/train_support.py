"""What the training tests share: a tiny model, a fixed set of pairs in batches, a tiny run's config and the
module-scoped fixtures of a small skin (tests/test_train.py, tests/test_train_graph.py, tests/test_resume.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from mgwarp import Skin
from mgwarp.data.stream import PairBatch
from mgwarp.kinematics import Kinematics
from mgwarp.train import TrainConfig

TINY_MODEL = {"backbone": "mlp", "width": 64, "depth": 2, "encoder_hidden": 32}


class TinyPairs:
    """A fixed set of pairs in batches, shuffled per (seed, epoch) like DatasetPairs; optionally fails mid-run."""

    def __init__(self, kin: Kinematics, n: int, batch_size: int, seed: int, fail_at_epoch: int | None = None):
        robot = kin.robot
        rng = np.random.default_rng(seed)
        q0 = robot.sample_q(n, seed=seed)
        lo, hi = robot.joint_limits.T
        qg = np.clip(q0 + rng.normal(0.0, 0.15, q0.shape), lo, hi).astype(np.float32)
        self.q0, self.qg = torch.as_tensor(q0), torch.as_tensor(qg)
        self.m0 = kin.points(self.q0)
        self.dm = kin.points(self.qg) - self.m0
        self.robot, self.skin = robot, kin.skin
        self.batch_size, self.seed, self.epoch, self.fail_at_epoch = batch_size, seed, 0, fail_at_epoch

    def __len__(self) -> int:
        return len(self.q0) // self.batch_size

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self):
        order = torch.randperm(len(self.q0), generator=torch.Generator().manual_seed(self.seed * 1000 + self.epoch))
        for k in range(len(self)):
            if self.epoch == self.fail_at_epoch and k == 1:
                raise KeyboardInterrupt("simulated interruption")
            i = order[k * self.batch_size : (k + 1) * self.batch_size]
            yield PairBatch(self.q0[i], self.qg[i] - self.q0[i], self.m0[i], self.dm[i])


@pytest.fixture(scope="module")
def small_skin(robot):
    return Skin.sample(robot, spacing=0.06)


@pytest.fixture(scope="module")
def kin(robot, small_skin):
    return Kinematics(robot, small_skin)


@pytest.fixture(scope="module")
def pairs(kin):
    return TinyPairs(kin, n=64, batch_size=16, seed=1), TinyPairs(kin, n=32, batch_size=16, seed=2)


def tiny_config(out: Path, **overrides) -> TrainConfig:
    fields = dict(
        preset=None,
        model=TINY_MODEL,
        epochs=3,
        lr=3e-3,
        warmup_steps=2,
        norm_batches=2,
        val_batches=2,
        seed=3,
        out_dir=str(out),
        progress=False,
    )
    return TrainConfig(**(fields | overrides))
