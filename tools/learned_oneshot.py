"""One-shot MP residual of learned-controller models on fresh workspace states, plain and collision-free.

    python tools/learned_oneshot.py old=mgwarp/assets/learned_small.safetensors new=runs/RUN/model.safetensors

For each model: the median (and p90) over 1,024 local moves (the training's scales, 1 mm-5 cm) from a fresh
``workspace`` pool (seed 101, as ``mgwarp study heldout``'s fresh arm) of ``rms(FK(q0 + dq_pred) - Mg) / rms(dM)``
over the moving MPs, the structural zero as trained; once from the plain pool and once from the collision-free one
(``train-local --clearance``'s pool and pairs). RESULTS.md, "Collision-free training data".
"""

from __future__ import annotations

import sys

import torch

from mgwarp.data.local import LocalPairs
from mgwarp.kinematics import Kinematics
from mgwarp.model.checkpoint import load_model
from mgwarp.robot import Robot
from mgwarp.skin import Skin
from mgwarp.train.config import LocalTrainConfig
from mgwarp.train.local import moving_points, pair_clearance, predict, training_states


def main(argv: list[str]) -> None:
    torch.set_num_threads(1)
    robot = Robot.default()
    skin = Skin.sample(robot)
    kin = Kinematics(robot, skin)
    pts = torch.as_tensor(moving_points(robot, skin))
    models = {name: load_model(path).eval() for name, path in (a.split("=", 1) for a in argv)}
    for clear in (False, True):
        cfg = LocalTrainConfig(states="workspace", clearance=clear)
        check = pair_clearance(cfg, robot, skin)
        states = training_states(cfg, robot, skin, 101, check)
        b = next(iter(LocalPairs(robot, skin, 1024, states=states, seed=7, margin=0.05, batches=1, clearance=check)))
        mg = b.m0 + b.dm
        size = b.dm[:, pts].norm(dim=-1).pow(2).mean(-1).sqrt()
        for name, model in models.items():
            with torch.no_grad():
                dq, _ = predict(model, b.m0, b.dm, zero=True)
            r = (kin.points(b.q0 + dq) - mg)[:, pts].norm(dim=-1).pow(2).mean(-1).sqrt() / size
            pool = "collision-free" if clear else "plain"
            print(f"fresh {pool} workspace pool: {name} one-shot median {r.median():.3f}, p90 {r.quantile(0.9):.3f}")


if __name__ == "__main__":
    main(sys.argv[1:])
