"""Training the learned controller's model on the query it answers at run time: short local moves.

``mgwarp train-local --out runs/local --steps 4000`` trains a MorphoGuard ``f(M0, dM) -> dq`` on
:class:`~mgwarp.data.local.LocalPairs` (i.i.d. moves of 1 mm to a few cm of the MPs, around configurations drawn
within the joint limits), or, for comparison, on the traversal pairs of ``mgwarp train --on-the-fly``
(``--data traversal``: states 10-150 steps apart). Options the run-time law of
:class:`~mgwarp.control.learned.LearnedPolicy` asks for:

- ``--train-zero``: the model is trained as it is used with the structural zero, ``f(M0, dM) - f(M0, 0)``.
- ``--loss``: ``joint`` (the paper's MSE of the normalised dq), ``rel`` (the same, divided per pair by the
  move's own size, so that a 1 mm move counts as much as a 3 cm one), ``morph`` (the MP error the command leaves,
  ``FK(q0 + dq_pred) - (M0 + dM)`` through the differentiable torch FK, relative to the move's size: a joint
  counts by the MPs it moves), or ``rel+morph``. The paper's noise-estimation loss stays beside it
  (``--noise-std``; 0 turns it off).

The run folder gets ``model.safetensors`` (loadable by ``mgwarp.model.load_trained_model``), ``skin.npz`` (so the
controllers find the skin beside it), ``train_local.json`` (these settings and the metrics) and ``metrics.csv``.
Validation is on fresh configurations no training pair started from (another seed): the one-shot and iterated
MP residual of local moves, and a fixed-goal probe of the policy (no physics).

The data are collision-free with ``--clearance`` (:func:`pair_clearance`): the start-state pool holds only states
with no self-contact and no MP in the table (a ``workspace`` pool as large as without the check), and a pair whose
start or target collides is drawn again (``LocalPairs(clearance=...)``), so the network sees only moves between
collision-free states; the run's record says how many states and pairs were dropped. It is off by default: with
the shipped model's recipe it costs 15-30% more time per step on the CPU, and the model it gives is worse
(held-out loss 0.23 against 0.09, the sequential task failed; RESULTS.md, "Collision-free training data"), so the
default stays the recipe of the shipped model. The held-out metrics below stay on unchecked uniform states,
comparable across runs.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ..control.learned import LearnedPolicy, PolicyConfig
from ..data.local import LocalPairs
from ..data.stream import endless
from ..kinematics import Kinematics
from ..model import ModelConfig, build_model
from ..model.checkpoint import save_model
from ..model.morphoguard import MorphoGuard
from ..robot import Robot, parse_start_pose
from ..skin import Skin
from .config import LocalTrainConfig


def predict(
    model: MorphoGuard,
    m0: torch.Tensor,
    dm: torch.Tensor,
    zero: bool,
    noise_std: float = 0.0,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``dq`` [rad] ``(B, n_dof)`` of the model (minus ``f(M0, 0)`` with ``zero``) and the noise loss (None
    without noise). The same noise draw enters both evaluations, so that the structural zero cancels its bias."""
    norm = model.normalizer
    m0n, dmn = norm.normalize_m0(m0), norm.normalize_dm(dm)
    z = model.features(m0n, dmn)
    eps = None
    if noise_std > 0:
        eps = noise_std * torch.randn(z.shape, generator=generator, dtype=z.dtype, device=z.device)
        z = z + eps
    g, t = model.backbone(z)
    h = model.head(g)
    loss_g = None if eps is None else F.mse_loss(model.backbone.expand(model.noise_head(t)), eps)
    if zero:
        z0 = model.features(m0n, norm.normalize_dm(torch.zeros_like(dm)))
        if eps is not None:
            z0 = z0 + eps
        g0, _ = model.backbone(z0)
        return (h - model.head(g0)) * norm.dq_std, loss_g
    return norm.denormalize_dq(h), loss_g


def motion_losses(
    dq_pred: torch.Tensor,
    q0: torch.Tensor,
    dq: torch.Tensor,
    m0: torch.Tensor,
    dm: torch.Tensor,
    dq_std: torch.Tensor,
    fk: torch.nn.Module | None,
) -> dict[str, torch.Tensor]:
    """``joint`` (MSE of normalised dq), ``rel`` (per-pair squared error over the move's squared size, normalised
    joints) and, with ``fk``, ``morph`` (per-pair mean squared MP error of ``FK(q0 + dq_pred)`` against
    ``M0 + dM`` over the mean squared ``dM``)."""
    e = (dq_pred - dq) / dq_std
    out = {"joint": (e**2).mean()}
    out["rel"] = ((e**2).sum(1) / ((dq / dq_std) ** 2).sum(1).clamp_min(1e-8)).mean()
    if fk is not None:
        m_pred = fk(q0 + dq_pred)
        err = ((m_pred - (m0 + dm)) ** 2).sum(-1).mean(-1)
        size = (dm**2).sum(-1).mean(-1).clamp_min(1e-10)
        out["morph"] = (err / size).mean()
    return out


def moving_points(robot: Robot, skin: Skin) -> np.ndarray:
    return np.flatnonzero(robot.body_dof_mask.any(axis=1)[skin.link])


@torch.no_grad()
def evaluate(model: MorphoGuard, robot: Robot, skin: Skin, kin: Kinematics, seed: int = 987654) -> dict[str, Any]:
    """Held-out metrics on fresh configurations (``seed``): per move scale, the one-shot MP residual ratio
    ``rms(FK(q0 + dq_pred) - Mg) / rms(dM)`` and the ratio after 3 policy iterations; and a fixed-goal probe
    (32 goals a random 0.15 rad move away, 60 policy steps of at most 0.02 rad): final max-MP error."""
    model.eval()
    dev = next(model.parameters()).device
    pts = torch.as_tensor(moving_points(robot, skin), device=dev)
    out: dict[str, Any] = {}
    lo, hi = robot.joint_limits.T
    for name, (smin, smax) in {"1mm": (5e-4, 2e-3), "5mm": (3e-3, 1e-2), "3cm": (2e-2, 6e-2)}.items():
        src = LocalPairs(
            robot, skin, 256, device=str(dev), seed=seed, scale_min=smin, scale_max=smax, margin=0.05, batches=1
        )
        b = next(iter(src))
        mg = b.m0 + b.dm
        size = b.dm[:, pts].norm(dim=-1).pow(2).mean(-1).sqrt()
        dq_pred, _ = predict(model, b.m0, b.dm, zero=True)
        r1 = (kin.points(b.q0 + dq_pred) - mg)[:, pts].norm(dim=-1).pow(2).mean(-1).sqrt() / size
        policy = LearnedPolicy(model, kin.points, lo, hi, PolicyConfig(iterations=3, max_step=10.0))
        q3 = policy.step(b.q0, b.m0, mg)
        r3 = (kin.points(q3) - mg)[:, pts].norm(dim=-1).pow(2).mean(-1).sqrt() / size
        rel = (dq_pred - b.dq).norm(dim=1) / b.dq.norm(dim=1)
        out[name] = {
            "move_rms_mm": float(1e3 * size.median()),
            "oneshot_ratio_median": float(r1.median()),
            "oneshot_ratio_p90": float(r1.quantile(0.9)),
            "iter3_ratio_median": float(r3.median()),
            "iter3_ratio_p90": float(r3.quantile(0.9)),
            "joint_rel_err_median": float(rel.median()),
        }
    g = torch.Generator().manual_seed(seed + 1)
    q0 = torch.as_tensor(robot.sample_q(32, seed=seed + 2, margin=0.15))
    qg = torch.clamp(q0 + 0.15 * torch.randn(q0.shape, generator=g), torch.as_tensor(lo), torch.as_tensor(hi))
    q0, qg = q0.to(dev), qg.to(dev)
    mg = kin.points(qg)
    policy = LearnedPolicy(model, kin.points, lo, hi, PolicyConfig(iterations=2, max_step=0.02))
    q = q0.clone()
    for _ in range(60):
        q = policy.step(q, kin.points(q), mg)
    err = (kin.points(q) - mg)[:, pts].norm(dim=-1).amax(-1)
    start = (kin.points(q0) - mg)[:, pts].norm(dim=-1).amax(-1)
    out["probe"] = {
        "start_max_mp_mm_median": float(1e3 * start.median()),
        "final_max_mp_mm_median": float(1e3 * err.median()),
        "final_max_mp_mm_p90": float(1e3 * err.quantile(0.9)),
        "final_max_mp_mm_max": float(1e3 * err.max()),
    }
    return out


def load_robot(cfg: LocalTrainConfig) -> Robot:
    """The run's robot: ``cfg.robot`` (with ``cfg.package_dir``), or the shipped one, with ``cfg.start_pose``."""
    start_pose = parse_start_pose(cfg.start_pose)
    if not cfg.robot:
        if cfg.package_dir:
            raise ValueError("package_dir (--package-dir) applies to a robot file (--robot)")
        return Robot.default(start_pose=start_pose)
    dirs = {"package_dirs": [cfg.package_dir]} if cfg.package_dir else {}
    return Robot.from_file(cfg.robot, start_pose=start_pose, **dirs)


def run_skin(cfg: LocalTrainConfig, robot: Robot) -> Skin:
    """The run's skin: sampled with ``cfg.skin_seed``, without skin on the links ``cfg.skin_exclude`` names."""
    exclude = [p.strip() for p in cfg.skin_exclude.split(",") if p.strip()]
    return Skin.sample(robot, seed=cfg.skin_seed, exclude_links=exclude or None)


#: Configurations drawn per round of the ``workspace`` pool, rounds drawn (without ``clearance``) and states kept.
WORKSPACE_ROUND, WORKSPACE_ROUNDS, WORKSPACE_MAX = 20000, 40, 20000
#: Rounds drawn at most for a collision-free ``workspace`` pool as large as the one of ``WORKSPACE_ROUNDS``.
WORKSPACE_CLEAR_ROUNDS = 400


def pair_clearance(cfg: LocalTrainConfig, robot: Robot, skin: Skin):
    """The collision check of ``cfg.clearance`` (None when off): a ``mgwarp.collision.Clearance`` of the dataset
    report's definitions (``mgwarp.data.report.collision_shares``): 10 mm MP spheres, the link pairs of
    ``mgwarp.data.traversal.clearance_pairs`` in contact below 20 mm, and, for the shipped robot, the scene's
    default table (an MP sphere below its top over its footprint); a robot file (``cfg.robot``) is checked for
    self-contact only (its table is its task's, not known here)."""
    if not cfg.clearance:
        return None
    from ..collision import Clearance, Table
    from ..data.traversal import clearance_pairs

    return Clearance(skin, clearance_pairs(robot, skin), None if cfg.robot else Table(), device=cfg.device)


def state_pool(
    kind: str, robot: Robot, skin: Skin, seed: int = 0, clearance=None
) -> tuple[np.ndarray | None, float | None]:
    """Start states of the local pairs: ``uniform`` (None: drawn within the joint limits), ``around`` (the
    tasks' start pose, to be jittered) or ``workspace`` (uniform configurations whose hands both lie over the table
    in front of the robot: x 0.15-0.65 m, |y| < 0.45 m, 0-0.30 m above the table top; those of
    ``WORKSPACE_ROUNDS`` rounds of ``WORKSPACE_ROUND`` draws, at most ``WORKSPACE_MAX``).

    With ``clearance`` (a ``mgwarp.collision.Clearance``) the ``workspace`` pool holds only collision-free states
    and as many as without it: rounds go on (at most ``WORKSPACE_CLEAR_ROUNDS``) until that many are found (fewer
    if the rounds run out). ``uniform`` and ``around`` are not pools of drawn states: ``LocalPairs(clearance=...)``
    checks their draws."""
    if kind == "uniform":
        return None, None
    from ..control.tasks import default_q0

    if kind == "around":
        return default_q0(robot)[None], None
    if kind != "workspace":
        raise ValueError(f"states must be uniform, around or workspace, got {kind!r}")
    from ..sim.config import SceneConfig

    table = SceneConfig().table_height
    missing = [r for r in ("left_hand", "right_hand") if r not in skin.region_names]
    if missing:
        raise ValueError(
            f"states=workspace keeps the shipped robot's two hands over its table; {robot.name} has no "
            f"{' or '.join(missing)}: use states=around (the tasks' start pose, jittered) or uniform"
        )
    hands = [skin.region_indices(r) for r in ("left_hand", "right_hand")]
    hand_kin = Kinematics(robot, skin.subset(np.concatenate(hands)))  # the hands' MPs only: the same centres
    split = len(hands[0])

    def over_table(k: int) -> np.ndarray:
        q = robot.sample_q(WORKSPACE_ROUND, seed=seed * 1000 + k, margin=0.05)
        m = hand_kin.points(q)
        ok = np.ones(len(q), bool)
        for c in (m[:, :split].mean(1), m[:, split:].mean(1)):
            ok &= (c[:, 0] > 0.15) & (c[:, 0] < 0.65) & (np.abs(c[:, 1]) < 0.45)
            ok &= (c[:, 2] > table) & (c[:, 2] < table + 0.30)
        return q[ok]

    keep = []
    for k in range(WORKSPACE_ROUNDS):
        keep.append(over_table(k))
        if sum(len(x) for x in keep) >= WORKSPACE_MAX:
            break
    states = np.concatenate(keep)[:WORKSPACE_MAX]
    if clearance is None:
        return states, table
    kin = Kinematics(robot, skin, device=clearance.device)

    def clear(q: np.ndarray) -> np.ndarray:
        if len(q) == 0:
            return q
        r = clearance.evaluate(kin.points(q))
        return q[(r.self_contacts == 0) & (r.table_depth <= 0)]

    target, found = len(states), [clear(x) for x in keep]
    k = len(keep)
    while sum(len(x) for x in found) < target and k < WORKSPACE_CLEAR_ROUNDS:
        found.append(clear(over_table(k)))
        k += 1
    return np.concatenate(found)[:target], table


def training_states(cfg: LocalTrainConfig, robot: Robot, skin: Skin, seed: int, clearance=None) -> np.ndarray | None:
    """The pool of start states of a run (``state_pool(cfg.states, ...)``, plus ``cfg.uniform_share`` uniform
    states beside a ``workspace`` pool); ``seed``: the pool's seed (``cfg.seed`` in training)."""
    states, _ = state_pool(cfg.states, robot, skin, seed, clearance)
    if states is not None and cfg.states == "workspace" and cfg.uniform_share > 0:
        n = int(round(len(states) * cfg.uniform_share / (1 - cfg.uniform_share)))
        states = np.concatenate([states, robot.sample_q(n, seed=seed + 5, margin=cfg.margin)])
    return states


def make_source(cfg: LocalTrainConfig, robot: Robot, skin: Skin):
    if cfg.data == "local":
        clearance = pair_clearance(cfg, robot, skin)
        return LocalPairs(
            robot,
            skin,
            cfg.batch_size,
            states=training_states(cfg, robot, skin, cfg.seed, clearance),
            state_noise=cfg.state_noise if cfg.states == "around" else 0.0,
            device=cfg.device,
            seed=cfg.seed,
            scale_min=cfg.scale_min,
            scale_max=cfg.scale_max,
            p_move=cfg.p_move,
            margin=cfg.margin,
            clearance=clearance,
        )
    from ..data.stream import OnTheFlyPairs

    return OnTheFlyPairs(robot, skin, cfg.batch_size, device=cfg.device, seed=cfg.seed)


def data_record(source, setup_s: float) -> dict[str, Any]:
    """What a run's pairs were drawn from: the pool size, and with ``clearance`` the states and pairs dropped."""
    out: dict[str, Any] = {"setup_s": round(setup_s, 1)}
    if isinstance(source, LocalPairs):
        out["pool_states"] = None if source.states is None else len(source.states)
        if source.clearance is not None:
            out["pool_states_dropped"] = source.states_dropped
            out["pairs_drawn"], out["pairs_rejected"] = source.drawn, source.rejected
    return out


def train_local(cfg: LocalTrainConfig) -> dict[str, Any]:
    """Trains, evaluates and saves one run; returns its record (also written to ``train_local.json``)."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    robot = load_robot(cfg)
    skin = run_skin(cfg, robot)
    skin.save(out / "skin.npz")
    kin = Kinematics(robot, skin, device=cfg.device)
    fk = kin.torch_fk(device=cfg.device) if "morph" in cfg.loss else None
    mcfg = ModelConfig(
        skin.n_points,
        robot.dof_count,
        backbone=cfg.backbone,
        fusion=cfg.fusion,
        width=cfg.width,
        depth=cfg.depth,
        encoder_hidden=cfg.encoder_hidden,
        noise_std=cfg.noise_std,
        lambda_g=cfg.lambda_g,
    )
    model = build_model(mcfg).to(cfg.device)
    t_data = time.time()
    source = make_source(cfg, robot, skin)
    data_s = time.time() - t_data
    print(f"data {cfg.data}, states {cfg.states}, clearance {cfg.clearance}: {data_record(source, data_s)}")
    batches = endless(source)
    first = [next(batches) for _ in range(8)]
    model.normalizer.fit(
        torch.cat([b.m0 for b in first]), torch.cat([b.dm for b in first]), torch.cat([b.dq for b in first])
    )
    params = [p for p in model.parameters() if p.requires_grad]
    decay = [p for p in params if p.ndim >= 2]
    rest = [p for p in params if p.ndim < 2]
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": rest, "weight_decay": 0.0}], lr=cfg.lr
    )

    def factor(step: int) -> float:
        if step < cfg.warmup:
            return (step + 1) / cfg.warmup
        t = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
        return 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * t))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    gen = torch.Generator(device=cfg.device).manual_seed(cfg.seed + 17)
    history: list[dict[str, Any]] = []
    t0 = time.time()
    running: dict[str, float] = {}
    weights = {
        "joint": {"joint": 1.0},
        "rel": {"rel": 1.0},
        "morph": {"morph": 1.0},
        "rel+morph": {"rel": 1, "morph": 1},
    }
    for step in range(cfg.steps):
        model.train()
        b = first[step] if step < len(first) else next(batches)
        m0_obs, dm_obs = b.m0, b.dm
        if cfg.input_noise_mm > 0:  # the observed M0 is noisy, the target Mg = M0 + dM is not
            sigma = 1e-3 * cfg.input_noise_mm * torch.rand((len(b.m0), 1, 1), generator=gen, device=b.m0.device)
            n = sigma * torch.randn(b.m0.shape, generator=gen, device=b.m0.device)
            m0_obs, dm_obs = b.m0 + n, b.dm - n
        dq_pred, loss_g = predict(model, m0_obs, dm_obs, cfg.train_zero, cfg.noise_std, gen)
        parts = motion_losses(dq_pred, b.q0, b.dq, b.m0, b.dm, model.normalizer.dq_std, fk)
        loss = sum(w * parts[k] for k, w in weights[cfg.loss].items())
        if loss_g is not None:
            loss = loss + cfg.lambda_g * loss_g
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        for k, v in {**parts, "loss": loss}.items():
            v = float(v.detach())
            running[k] = 0.98 * running.get(k, v) + 0.02 * v
        if (step + 1) % cfg.eval_every == 0 or step + 1 == cfg.steps:
            metrics = evaluate(model, robot, skin, kin)
            row = {
                "step": step + 1,
                "wall_s": round(time.time() - t0, 1),
                **{f"train_{k}": v for k, v in running.items()},
            }
            for group, vals in metrics.items():
                row.update({f"{group}_{k}": v for k, v in vals.items()})
            history.append(row)
            print(
                f"step {step + 1} {row['wall_s']}s loss {running['loss']:.4f} | 5mm oneshot "
                f"{metrics['5mm']['oneshot_ratio_median']:.3f} iter3 {metrics['5mm']['iter3_ratio_median']:.3f} "
                f"| 3cm oneshot {metrics['3cm']['oneshot_ratio_median']:.3f} | probe final "
                f"{metrics['probe']['final_max_mp_mm_median']:.1f}/{metrics['probe']['final_max_mp_mm_p90']:.1f} mm",
                flush=True,
            )
    save_model(model, out / "model.safetensors", skin)  # the skin's fingerprint in its metadata
    record = {"config": dataclasses.asdict(cfg), "model": mcfg.to_dict(), "train_s": time.time() - t0}
    record["data"] = data_record(source, data_s)
    record["final"] = history[-1] if history else {}
    (out / "train_local.json").write_text(json.dumps(record, indent=1))
    with open(out / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(history[-1]))
        w.writeheader()
        w.writerows(history)
    return record
