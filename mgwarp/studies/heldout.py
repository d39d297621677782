"""Held-out check of local-pair models: the loss on the training states against the loss on fresh states.

    mgwarp study heldout runs/I_workspace_rel_5k runs/I_noiseoff_5k ... --out results/learned/heldout.md

The traversal models memorised (validation loss 0.007 on new pairs of seen traversals, 0.5-0.8 on held-out
traversals). A local-pair model (``mgwarp train-local``) draws its start states from a pool (``--states``): the
analogue of "by pair" is new local moves from the pool's own states, of "by traversal" new moves from a fresh pool
of the same kind (another seed; for ``uniform`` every state is fresh anyway). Both get the training's relative
joint loss (``rel``, structural zero as trained, no noise) over the same number of pairs (other move draws for the
fresh arm), and the ratio fresh / training is the memorisation measure (the learned-controller issue asks for
<= 3).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch


def heldout_local(
    runs: Sequence[str | Path],
    pairs: int = 2048,
    seed: int = 777,
    out: str | Path | None = None,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """The training-state and fresh-state loss of each ``mgwarp train-local`` run folder; with ``out``, a markdown
    table there and its JSON beside it."""
    from ..data.local import LocalPairs
    from ..model.checkpoint import load_model
    from ..robot import Robot
    from ..skin import Skin
    from ..train.local import LocalTrainConfig, load_robot, motion_losses, pair_clearance, predict, training_states

    torch.set_num_threads(1)
    robots: dict[tuple, Robot] = {}  # each run's own robot (train-local --robot), loaded once
    pools: dict[tuple, np.ndarray | None] = {}

    def pool(cfg: LocalTrainConfig, pool_seed: int, robot: Robot, skin: Skin, clearance) -> np.ndarray | None:
        key = (
            cfg.robot,
            cfg.package_dir,
            cfg.start_pose,
            cfg.states,
            pool_seed,
            cfg.uniform_share,
            cfg.margin,
            cfg.clearance,
        )
        if key not in pools:
            pools[key] = training_states(cfg, robot, skin, pool_seed, clearance)
        return pools[key]

    @torch.no_grad()
    def loss(model, cfg: LocalTrainConfig, robot: Robot, skin: Skin, states, stream_seed: int, clearance) -> float:
        source = LocalPairs(
            robot,
            skin,
            256,
            states=states,
            state_noise=cfg.state_noise if cfg.states == "around" else 0.0,
            seed=stream_seed,
            scale_min=cfg.scale_min,
            scale_max=cfg.scale_max,
            p_move=cfg.p_move,
            margin=cfg.margin,
            batches=max(1, pairs // 256),
            clearance=clearance,
        )
        total, n = 0.0, 0
        for b in source:
            dq, _ = predict(model, b.m0, b.dm, cfg.train_zero)
            parts = motion_losses(dq, b.q0, b.dq, b.m0, b.dm, model.normalizer.dq_std, None)
            total, n = total + float(parts["rel"]) * len(b.q0), n + len(b.q0)
        return total / n

    rows = []
    for run in map(Path, runs):
        record_file = run / "train_local.json"
        if not record_file.is_file():
            raise FileNotFoundError(f"{run}: no train_local.json (not an `mgwarp train-local` run folder)")
        record = json.loads(record_file.read_text())
        cfg = LocalTrainConfig.from_record(record["config"])
        if cfg.data != "local":
            log(f"{run.name}: data {cfg.data!r} (not local pairs): skipped")
            continue
        key = (cfg.robot, cfg.package_dir, cfg.start_pose)
        if key not in robots:
            robots[key] = load_robot(cfg)
        robot = robots[key]
        skin = Skin.load(run / "skin.npz")
        model = load_model(run / "model.safetensors").eval()
        clearance = pair_clearance(cfg, robot, skin)  # the run's own data: collision-free if it was trained so
        train_states = pool(cfg, cfg.seed, robot, skin, clearance)
        fresh_states = pool(cfg, cfg.seed + 101, robot, skin, clearance)
        a = loss(model, cfg, robot, skin, train_states, seed, clearance)
        b = loss(model, cfg, robot, skin, fresh_states, seed + 1, clearance)
        n_pool = "endless" if train_states is None else str(len(train_states))
        states = cfg.states + (", collision-free" if cfg.clearance else "")
        row = {"run": run.name, "states": states, "pool": n_pool, "train_states": a, "fresh_states": b}
        row["ratio"] = b / a
        rows.append(row)
        log(
            f"{run.name}: states {states} (pool {n_pool}) rel loss {a:.4f} training states, {b:.4f} fresh: "
            f"ratio {b / a:.2f}"
        )
    if out is not None:
        out_path = Path(out)
        out_path.parent.mkdir(parents=True, exist_ok=True)
        lines = [
            "| run | start states (pool) | rel loss, training states | rel loss, fresh states | fresh / training |",
            "|---|---|---:|---:|---:|",
        ]
        lines += [
            f"| {r['run']} | {r['states']} ({r['pool']}) | {r['train_states']:.4f} | {r['fresh_states']:.4f} | "
            f"{r['ratio']:.2f} |"
            for r in rows
        ]
        out_path.write_text("\n".join(lines) + "\n")
        out_path.with_suffix(".json").write_text(json.dumps(rows, indent=1))
        log(f"wrote {out_path}")
    return rows
