"""Benchmark skin-MP forward kinematics and MP point Jacobians: Warp kernels vs torch and numpy, side by side.

FK (:func:`run`): all take the same body transforms (batch, n_bodies) and write MP world positions
(batch, n_points, 3): the Warp skin kernel (``launch_skin_points``), torch gather + matmul on rotation matrices
(given to torch precomputed, its favourable layout) and vectorised numpy. The Warp row also reports the full
q -> MP path (``Kinematics.points``: articulated FK + skin FK). Achieved bandwidth counts the fewest bytes the skin
kernel must move (MP positions written, 12 B each; body transforms, MP links and offsets read once), beside a
measured torch device copy of the same output size (bytes read + written: the achievable bandwidth) and, on a
GPU in :data:`mgwarp.bench.util.PEAK_BANDWIDTH_TBPS`, the datasheet peak.

Jacobians (:func:`run_jacobian`): positions and position Jacobians (batch, K, 3, dof) of K MPs from q: Warp
(articulated FK kernel + ``launch_point_jacobians``) vs an analytic torch chain (``axis x (p - anchor)`` on the
ancestor joints, batched) and ``torch.func.vmap(jacfwd)`` through the same torch FK chain.

Correctness first: every output is poisoned with NaN before a checked run and must be fully written; results
are compared with float64 references computed independently of Warp (numpy from the same body transforms for the
skin kernel; the torch chain in float64 from q for q -> MP; central differences of that float64 chain for the
Jacobians), and the maximum absolute differences are recorded in the rows. Inputs are fresh random
configurations per row; on CUDA several input/output sets rotate so that repeated calls do not run from L2.

    python tools/bench_fk.py [--device cuda:0] [--batches 1 64 4096] [--jacobian] [--json out.json]
"""

from __future__ import annotations

import itertools
import math

import newton
import numpy as np
import torch
import warp as wp

from mgwarp import Robot, Skin
from mgwarp.bench import util
from mgwarp.kernels.fk import eval_skin_points, eval_skin_points_flat, launch_skin_points
from mgwarp.kernels.jacobian import launch_point_jacobians
from mgwarp.kinematics import Kinematics

CHECK_BATCH = 256  # batch items compared with the float64 references (all items are checked for being written)


# Skin-FK layouts timed beside the launcher (same inputs, same output, checked the same way): the launcher uses
# the 1-D launch on CUDA and the 2-D launch on the CPU, as measured (BENCHMARKS.md). Measured slower on an H100
# and removed: four MPs per thread with 16-byte stores, one 16-byte store per thread (commit eeedd1e), one thread
# per (batch chunk, MP) looping over items (commit e6d08e5).
CANDIDATES = ("2-D launch", "1-D launch")


def launch_candidate(name: str, point_body: wp.array, point_local: wp.array, body_q: wp.array, out: wp.array) -> None:
    """Launch layout ``name`` (:data:`CANDIDATES`) writing ``out`` (batch, n_points) vec3."""
    batch, n = body_q.shape[0], point_body.shape[0]
    if name == "2-D launch":
        wp.launch(
            eval_skin_points, dim=(batch, n), inputs=[point_body, point_local, body_q], outputs=[out], device=out.device
        )
    elif name == "1-D launch":
        inputs = [point_body, point_local, body_q, 1.0 / n]
        wp.launch(eval_skin_points_flat, dim=batch * n, inputs=inputs, outputs=[out], device=out.device)
    else:
        raise ValueError(f"unknown candidate layout {name!r}")


def _rotations(body_q: np.ndarray) -> np.ndarray:
    """(..., 7) transforms -> (..., 3, 3) rotation matrices."""
    x, y, z, w = (body_q[..., i] for i in range(3, 7))
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    ).astype(body_q.dtype)


def _numpy_points(body_q: np.ndarray, link: np.ndarray, local: np.ndarray) -> np.ndarray:
    """MP world positions (batch, n, 3) from body transforms (batch, n_bodies, 7), in body_q's precision."""
    R = _rotations(body_q)
    return np.einsum("bnij,nj->bni", R[:, link], local.astype(body_q.dtype)) + body_q[:, link, :3]


class TorchChain:
    """Batched FK of the robot's joint chain in torch, independent of the Warp kernels (rotation matrices).

    Reads Newton's flat joint arrays (``X_p``, ``X_c``, axes, types, parents) and composes
    ``X_child = X_parent * X_p * motion(q) * X_c^-1`` joint by joint, parents first. Works on any dtype and device,
    on ``(..., dof)`` inputs, and under ``torch.func`` transforms.
    """

    def __init__(self, robot: Robot, device="cpu", dtype=torch.float64):
        m = robot.model("cpu")
        self.robot, self.device, self.dtype = robot, torch.device(device), dtype
        self.dof = robot.dof_count
        types = m.joint_type.numpy()
        parent, child = m.joint_parent.numpy(), m.joint_child.numpy()
        q_start, qd_start = m.joint_q_start.numpy(), m.joint_qd_start.numpy()
        X_p, X_c, axes = (a.numpy().astype(np.float64) for a in (m.joint_X_p, m.joint_X_c, m.joint_axis))

        def t(x):
            return torch.as_tensor(np.asarray(x), dtype=dtype, device=self.device)

        self.body_count = m.body_count
        self.joints = []  # (kind, parent, child, coord, dof, R_p, t_p, R_ci, t_ci, axis, K, KK)
        self.prismatic = np.zeros(self.dof, dtype=bool)
        for j in robot.joint_order:
            R_p, R_c = _rotations(X_p[j]), _rotations(X_c[j])
            kind = {newton.JointType.REVOLUTE: "revolute", newton.JointType.PRISMATIC: "prismatic"}.get(
                int(types[j]), "fixed"
            )
            axis = K = KK = None
            coord = dof = -1
            if kind != "fixed":
                coord, dof = int(q_start[j]), int(qd_start[j])
                a = axes[dof] / np.linalg.norm(axes[dof])
                Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
                axis, K, KK = t(a), t(Kx), t(Kx @ Kx)
                self.prismatic[dof] = kind == "prismatic"
            self.joints.append(
                (
                    kind,
                    int(parent[j]),
                    int(child[j]),
                    coord,
                    dof,
                    t(R_p),
                    t(X_p[j][:3]),
                    t(R_c.T),
                    t(-R_c.T @ X_c[j][:3]),
                )
                + (axis, K, KK)
            )
        self.eye = t(np.eye(3))

    def bodies(self, q: torch.Tensor):
        """Body rotations ``(..., n_bodies, 3, 3)``, positions ``(..., n_bodies, 3)`` and per-dof world joint axes
        and anchors ``(..., dof, 3)`` (before the joint's own motion)."""
        shape = q.shape[:-1]
        eye = self.eye.expand(*shape, 3, 3)
        zero = q.new_zeros(*shape, 3)
        R, p = [None] * self.body_count, [None] * self.body_count
        axis_w, anchor_w = [None] * self.dof, [None] * self.dof
        for kind, parent, child, coord, dof, R_p, t_p, R_ci, t_ci, axis, K, KK in self.joints:
            Rw, pw = (eye, zero) if parent < 0 else (R[parent], p[parent])
            Rj = Rw @ R_p
            pj = pw + Rw @ t_p
            if kind != "fixed":
                axis_w[dof], anchor_w[dof] = Rj @ axis, pj
                th = q[..., coord]
                if kind == "revolute":
                    s, c = torch.sin(th)[..., None, None], torch.cos(th)[..., None, None]
                    Rj = Rj @ (self.eye + s * K + (1 - c) * KK)
                else:
                    pj = pj + axis_w[dof] * th[..., None]
            R[child], p[child] = Rj @ R_ci, pj + Rj @ t_ci
        return torch.stack(R, -3), torch.stack(p, -2), torch.stack(axis_w, -2), torch.stack(anchor_w, -2)

    def points(self, q: torch.Tensor, link: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
        """World positions ``(..., K, 3)`` of the MPs ``(link, local)``."""
        R, p, _, _ = self.bodies(q)
        return (R.index_select(-3, link) @ local[..., None]).squeeze(-1) + p.index_select(-2, link)

    def chain_mask(self, link: np.ndarray) -> torch.Tensor:
        """``(K, dof)`` 1 where the dof's joint lies on the chain from the MP's body to the root."""
        mask = self.robot.body_dof_mask[link]
        return torch.as_tensor(mask, dtype=self.dtype, device=self.device)

    def jacobians(self, q, link, local, mask, prismatic=None):
        """Analytic positions ``(B, K, 3)`` and Jacobians ``(B, K, 3, dof)``: ``axis x (p - anchor)`` per dof."""
        R, p, axis_w, anchor_w = self.bodies(q)
        pts = (R.index_select(-3, link) @ local[..., None]).squeeze(-1) + p.index_select(-2, link)
        A = axis_w.unsqueeze(-3)  # (B, 1, dof, 3)
        cols = torch.linalg.cross(A, pts.unsqueeze(-2) - anchor_w.unsqueeze(-3), dim=-1)  # (B, K, dof, 3)
        if prismatic is not None:
            cols = torch.where(prismatic[:, None], A, cols)
        return pts, (cols * mask[..., None]).transpose(-1, -2).contiguous()

    def central_differences(self, q, link, local, h: float = 1e-6) -> torch.Tensor:
        """``(B, K, 3, dof)`` Jacobians by central differences of :meth:`points` (use float64)."""
        B, n = q.shape
        steps = h * torch.eye(n, dtype=q.dtype, device=q.device)
        qp = (q[:, None] + steps).reshape(-1, n)
        qm = (q[:, None] - steps).reshape(-1, n)
        d = (self.points(qp, link, local) - self.points(qm, link, local)) / (2 * h)  # (B * n, K, 3)
        return d.reshape(B, n, *d.shape[1:]).permute(0, 2, 3, 1)


def _n_sets(device: str, set_bytes: int, max_sets: int = 8) -> int:
    """Input/output sets to rotate on CUDA so the working set is ~4x L2 (1 on CPU)."""
    if not util.is_cuda(device):
        return 1
    return int(min(max_sets, max(1, math.ceil(4 * util.l2_cache_bytes(device) / max(set_bytes, 1)))))


def _cycle(fns):
    it = itertools.cycle(fns)
    return lambda: next(it)()


class FkBench:
    """Shared setup of the FK rows on one device; :meth:`row` measures one batch size."""

    def __init__(
        self,
        device: str,
        robot: Robot,
        skin: Skin,
        repeats: int = 30,
        warmup: int = 3,
        inner: int | None = None,
        numpy_max_batch: int = 4096,
        seed: int = 0,
    ):
        self.device, self.robot, self.skin = device, robot, skin
        self.repeats, self.warmup, self.inner, self.numpy_max_batch, self.seed = (
            repeats,
            warmup,
            inner,
            numpy_max_batch,
            seed,
        )
        self.kin = Kinematics(robot, skin, device=device, check_finite=False)
        self.arrays = robot.arrays(device)
        self.link, self.local, _ = skin.arrays(device)
        self.tdev = torch.device(wp.device_to_torch(device))
        self.link_t = torch.as_tensor(skin.link.astype(np.int64), device=self.tdev)
        self.local_t = torch.as_tensor(skin.local_position, device=self.tdev)
        self.chain64 = TorchChain(robot)
        self.name = util.device_name(device)
        self.peak = util.peak_bandwidth(self.name) if util.is_cuda(device) else None

    def torch_fk(self, R: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """The torch baseline: gather the MPs' body rotations and translations, one batched matmul."""
        return torch.matmul(R[:, self.link_t], self.local_t.unsqueeze(-1)).squeeze(-1) + p[:, self.link_t]

    def check_warp(self, body: wp.array, out: wp.array, ref: np.ndarray, candidate: str | None = None) -> float:
        """Max |Warp - ref| over the first ``len(ref)`` items, after poisoning ``out``; every entry must be written.
        ``candidate``: a layout of :data:`CANDIDATES` instead of the launcher."""
        out.fill_(float("nan"))
        if candidate is None:
            launch_skin_points(self.link, self.local, body, out)
        else:
            launch_candidate(candidate, self.link, self.local, body, out)
        got = out.numpy()
        if not np.isfinite(got).all():
            raise RuntimeError(f"skin FK left {np.size(got) - np.isfinite(got).sum()} entries unwritten")
        return float(np.abs(got[: len(ref)] - ref).max())

    def row(self, batch: int) -> dict:
        robot, skin, device, tdev = self.robot, self.skin, self.device, self.tdev
        n, nb = skin.n_points, robot.body_count
        out_bytes = batch * n * 12
        nbytes = out_bytes + batch * nb * 28 + n * (4 + 12)
        sets = _n_sets(device, nbytes)
        common = {"warmup": self.warmup, "repeats": self.repeats, "inner": self.inner}
        with util.same_stream(device):
            seeds = [self.seed + 1000 * batch + s for s in range(sets)]  # fresh inputs for every row and set
            q_t = [torch.as_tensor(robot.sample_q(batch, seed=s), device=tdev) for s in seeds]
            body = [wp.empty((batch, nb), dtype=wp.transform, device=device) for _ in range(sets)]
            for q, b in zip(q_t, body, strict=True):
                self.arrays.body_transforms(wp.from_torch(q, dtype=wp.float32), b)
            out = [wp.empty((batch, n), dtype=wp.vec3, device=device) for _ in range(sets)]
            out_t = [wp.to_torch(o) for o in out]
            body_np = [b.numpy() for b in body]
            R_t = [torch.as_tensor(_rotations(b), device=tdev) for b in body_np]
            p_t = [torch.as_tensor(b[..., :3].copy(), device=tdev) for b in body_np]

            # correctness first: poisoned outputs, float64 references
            m = min(batch, CHECK_BATCH)
            ref = _numpy_points(body_np[0][:m].astype(np.float64), skin.link, skin.local_position)
            link64 = torch.as_tensor(skin.link.astype(np.int64))
            local64 = torch.as_tensor(skin.local_position, dtype=torch.float64)
            ref_q = self.chain64.points(q_t[0][:m].cpu().double(), link64, local64).numpy()
            err_warp = self.check_warp(body[0], out[0], ref)
            out_t[0].fill_(float("nan"))
            self.kin.points(q_t[0], out=out_t[0])
            got_q = out_t[0].cpu().numpy()
            if not np.isfinite(got_q).all():
                raise RuntimeError("Kinematics.points left entries unwritten")
            err_q = float(np.abs(got_q[:m] - ref_q).max())
            err_torch = float(np.abs(self.torch_fk(R_t[0][:m], p_t[0][:m]).cpu().numpy() - ref).max())
            self.check_warp(body[0], out[0], ref)
            diff_warp_torch = float((out_t[0] - self.torch_fk(R_t[0], p_t[0])).abs().max())  # every batch item

            util.log(f"fk: batch {batch} x {n} MPs ({sets} rotating input/output sets)")
            link, local = self.link, self.local
            warp_calls = [
                lambda b=b, o=o: launch_skin_points(link, local, b, o) for b, o in zip(body, out, strict=True)
            ]
            t_warp = util.measure(_cycle(warp_calls), device, clock="warp", **common)
            err_warp = max(err_warp, self.check_warp(body[0], out[0], ref))  # the timed kernel computes the same
            candidates = {}
            for name in CANDIDATES:
                err = self.check_warp(body[0], out[0], ref, name)
                calls = [
                    lambda b=b, o=o, c=name: launch_candidate(c, link, local, b, o)
                    for b, o in zip(body, out, strict=True)
                ]
                t = util.measure(_cycle(calls), device, clock="warp", **common)
                candidates[name] = {"ms": t.ms, "spread": t.spread, "max_abs_err_m": err}
            kin = self.kin
            full_calls = [lambda q=q, o=o: kin.points(q, out=o) for q, o in zip(q_t, out_t, strict=True)]
            t_full = util.measure(_cycle(full_calls), device, clock="warp", **common)
            torch_calls = [lambda R=R, p=p: self.torch_fk(R, p) for R, p in zip(R_t, p_t, strict=True)]
            t_torch = util.measure(_cycle(torch_calls), device, clock="torch", **common)
            t_numpy, err_numpy = None, None
            if batch <= self.numpy_max_batch:
                R_n, p_n, link_n = _rotations(body_np[0]), body_np[0][..., :3].copy(), skin.link

                def numpy_fk():
                    return np.einsum("bnij,nj->bni", R_n[:, link_n], skin.local_position) + p_n[:, link_n]

                err_numpy = float(np.abs(numpy_fk()[:m] - ref).max())
                numpy_repeats = max(3, self.repeats // 5)
                t_numpy = util.measure(numpy_fk, "cpu", warmup=1, repeats=numpy_repeats, max_total_s=2.0)
            copy_Bps, t_copy = util.copy_bandwidth(out_bytes, device, warmup=self.warmup, repeats=max(3, self.repeats))
        warp_Bps = nbytes / t_warp.median_s
        peak = self.peak
        return {
            "device": device,
            "device_name": self.name,
            "batch": batch,
            "n_points": n,
            "n_bodies": nb,
            "rotating_sets": sets,
            "bytes_moved": nbytes,
            **t_warp.fields("warp"),
            **t_full.fields("warp_q_to_points"),
            **t_torch.fields("torch"),
            **(t_numpy.fields("numpy") if t_numpy else {"numpy_ms": float("nan")}),
            "torch_over_warp": t_torch.median_s / t_warp.median_s,
            "numpy_over_warp": t_numpy.median_s / t_warp.median_s if t_numpy else float("nan"),
            "warp_points_per_s": batch * n / t_warp.median_s,
            "warp_q_to_points_per_s": batch * n / t_full.median_s,
            "warp_GBps": warp_Bps / 1e9,
            "copy_GBps": copy_Bps / 1e9,
            "copy_bytes": 2 * out_bytes,
            **t_copy.fields("copy"),
            "warp_frac_of_copy": warp_Bps / copy_Bps,
            "floor_ms": 1e3 * nbytes / copy_Bps,
            "peak_GBps": peak[1] / 1e9 if peak else None,
            "peak_source": f"datasheet ({peak[0]})" if peak else None,
            "warp_frac_of_peak": warp_Bps / peak[1] if peak else None,
            "candidates": candidates,
            "max_abs_err_warp_m": err_warp,
            "max_abs_err_torch_m": err_torch,
            "max_abs_diff_warp_torch_m": diff_warp_torch,
            "max_abs_err_numpy_m": err_numpy,
            "max_abs_err_q_to_points_m": err_q,
            "reference": "float64: numpy from the same body transforms (skin FK); torch chain from q (q -> MP); "
            "max_abs_diff_warp_torch_m: Warp vs the torch baseline over the whole batch",
            "checked_batch_items": m,
        }


def run(
    device: str,
    batches: list[int],
    repeats: int,
    spacing: float,
    robot: Robot | None = None,
    skin: Skin | None = None,
    warmup: int = 3,
    numpy_max_batch: int = 4096,
    inner: int | None = None,
    seed: int = 0,
) -> list[dict]:
    """One FK row per batch size: per-call times, throughput, bandwidth and the max differences to the reference.

    Args:
        inner: Calls per timed repeat (None: calibrated; 1 for profilers).
        numpy_max_batch: Larger batches skip the (slow) numpy baseline.
    """
    robot = robot or Robot.default()
    skin = skin or Skin.sample(robot, spacing=spacing)
    bench = FkBench(device, robot, skin, repeats, warmup, inner, numpy_max_batch, seed)
    return [bench.row(batch) for batch in batches]


def _ratio(x) -> str:
    cell = util.fmt(x, ".1f")
    return cell if cell == "—" else cell + "x"


def format_table(rows: list[dict]) -> str:
    """Markdown table of :func:`run` rows."""
    has_peak = any(r.get("warp_frac_of_peak") is not None for r in rows)
    head = ["device", "batch", "MPs", "Warp [ms]", "spread", "Warp q->MP [ms]", "torch [ms]", "numpy [ms]"]
    head += ["torch/Warp", "numpy/Warp", "Warp GB/s", "copy GB/s", "Warp/copy"] + ["Warp/peak"] * has_peak
    names = [c for c in CANDIDATES if any(c in r.get("candidates", {}) for r in rows)]
    head += [f"{c} [ms]" for c in names] + ["max err [m]"]
    body = []
    for r in rows:
        cells = [r["device"], r["batch"], r["n_points"], util.fmt(r["warp_ms"])]
        cells += [f"{100 * r['warp_spread']:.0f}%" if "warp_spread" in r else "—"]
        cells += [util.fmt(r["warp_q_to_points_ms"]), util.fmt(r["torch_ms"]), util.fmt(r["numpy_ms"])]
        cells += [_ratio(r["torch_over_warp"]), _ratio(r["numpy_over_warp"])]
        cells += [util.fmt(r["warp_GBps"], ".1f"), util.fmt(r.get("copy_GBps"), ".1f")]
        cells += [util.fmt(100 * r["warp_frac_of_copy"], ".0f") + "%" if "warp_frac_of_copy" in r else "—"]
        if has_peak:
            f = r.get("warp_frac_of_peak")
            cells.append("—" if f is None else f"{100 * f:.0f}%")
        found = r.get("candidates", {})
        cells += [util.fmt(found[c]["ms"]) if c in found else "—" for c in names]
        errs = [r["max_abs_err_warp_m"], r["max_abs_err_torch_m"], r.get("max_abs_err_q_to_points_m") or 0.0]
        errs += [c["max_abs_err_m"] for c in found.values()]
        cells.append(f"{max(errs):.1e}")
        body.append([str(c) for c in cells])
    return util.markdown_table(head, body, ["l"] + ["r"] * (len(head) - 1))


class JacobianBench:
    """Shared setup of the point-Jacobian rows on one device; :meth:`row` measures one (batch, K)."""

    def __init__(
        self,
        device: str,
        robot: Robot,
        skin: Skin,
        repeats: int = 30,
        warmup: int = 3,
        inner: int | None = None,
        autodiff: bool = True,
        check_batch: int = 16,
        seed: int = 0,
    ):
        self.device, self.robot, self.skin = device, robot, skin
        self.repeats, self.warmup, self.inner, self.autodiff = repeats, warmup, inner, autodiff
        self.check_batch, self.seed = check_batch, seed
        self.arrays = robot.arrays(device)
        self.tdev = torch.device(wp.device_to_torch(device))
        self.chain32, self.chain64 = TorchChain(robot, self.tdev, torch.float32), TorchChain(robot)
        prismatic = self.chain32.prismatic
        self.prismatic = torch.as_tensor(prismatic, device=self.tdev) if prismatic.any() else None
        self.name = util.device_name(device)

    def warp_jacobians(self, sel_link, sel_local, q: wp.array, body: wp.array, pos: wp.array, jac: wp.array) -> None:
        """Warp: articulated FK kernel, then the point-Jacobian kernel (the public launchers)."""
        a = self.arrays
        a.body_transforms(q, body)
        launch_point_jacobians(
            a,
            sel_link,
            sel_local,
            body,
            pos,
            jac,
        )

    def row(self, batch: int, k: int | None) -> dict:
        robot, skin, device, tdev = self.robot, self.skin, self.device, self.tdev
        nb, dof = robot.body_count, robot.dof_count
        k = skin.n_points if k is None or k >= skin.n_points else int(k)
        idx = np.linspace(0, skin.n_points - 1, k).round().astype(np.int64)
        link_np, local_np = skin.link[idx].astype(np.int64), skin.local_position[idx]
        out_bytes = batch * k * (12 + 12 * dof)
        nbytes = out_bytes + batch * dof * 4 + 2 * batch * nb * 28 + k * 16
        sets = _n_sets(device, nbytes)
        common = {"warmup": self.warmup, "repeats": self.repeats, "inner": self.inner}
        chain32 = self.chain32
        with util.same_stream(device):
            sel_link = wp.array(link_np, dtype=int, device=device)
            sel_local = wp.array(local_np, dtype=wp.vec3, device=device)
            link_t, local_t = torch.as_tensor(link_np, device=tdev), torch.as_tensor(local_np, device=tdev)
            mask_t = chain32.chain_mask(link_np)
            seeds = [self.seed + 7919 * batch + k + s for s in range(sets)]  # fresh inputs for every row and set
            q_t = [torch.as_tensor(robot.sample_q(batch, seed=s), device=tdev) for s in seeds]
            q_wp = [wp.from_torch(q, dtype=wp.float32) for q in q_t]  # zero-copy views, made once
            body = [wp.empty((batch, nb), dtype=wp.transform, device=device) for _ in range(sets)]
            pos = [torch.empty((batch, k, 3), device=tdev) for _ in range(sets)]
            jac = [torch.empty((batch, k, 3, dof), device=tdev) for _ in range(sets)]
            pos_wp = [wp.from_torch(x, dtype=wp.vec3) for x in pos]
            jac_wp = [wp.from_torch(x, dtype=wp.float32) for x in jac]

            def points_one(q1: torch.Tensor) -> torch.Tensor:
                return chain32.points(q1, link_t, local_t)

            autodiff_fn = torch.func.vmap(torch.func.jacfwd(points_one))

            # correctness first: central differences of the float64 chain, poisoned outputs
            c = min(batch, self.check_batch)
            q64 = q_t[0][:c].cpu().double()
            link64, local64 = torch.as_tensor(link_np), torch.as_tensor(local_np, dtype=torch.float64)
            ref_j = self.chain64.central_differences(q64, link64, local64).numpy()
            ref_p = self.chain64.points(q64, link64, local64).numpy()
            pos[0].fill_(float("nan"))
            jac[0].fill_(float("nan"))
            self.warp_jacobians(sel_link, sel_local, q_wp[0], body[0], pos_wp[0], jac_wp[0])
            got_p, got_j = pos[0].cpu().numpy(), jac[0].cpu().numpy()
            if not (np.isfinite(got_p).all() and np.isfinite(got_j).all()):
                raise RuntimeError("point Jacobian kernel left entries unwritten")
            err_warp = float(np.abs(got_j[:c] - ref_j).max())
            err_warp_p = float(np.abs(got_p[:c] - ref_p).max())
            tp, tj = chain32.jacobians(q_t[0], link_t, local_t, mask_t, self.prismatic)
            err_torch = float(np.abs(tj[:c].cpu().numpy() - ref_j).max())
            err_torch_p = float(np.abs(tp[:c].cpu().numpy() - ref_p).max())
            diff_warp_torch = float((jac[0] - tj).abs().max())  # every batch item
            err_auto = float(np.abs(autodiff_fn(q_t[0][:c]).cpu().numpy() - ref_j).max()) if self.autodiff else None

            util.log(f"jacobian: batch {batch} x {k} MPs ({sets} rotating input/output sets)")
            warp_calls = [
                lambda i=i: self.warp_jacobians(sel_link, sel_local, q_wp[i], body[i], pos_wp[i], jac_wp[i])
                for i in range(sets)
            ]
            t_warp = util.measure(_cycle(warp_calls), device, clock="warp", **common)
            got_j = jac[0].cpu().numpy()  # the timed kernels still compute the same
            err_warp = max(err_warp, float(np.abs(got_j[:c] - ref_j).max()))
            torch_calls = [lambda q=q: chain32.jacobians(q, link_t, local_t, mask_t, self.prismatic) for q in q_t]
            t_torch = util.measure(_cycle(torch_calls), device, clock="torch", **common)
            t_auto = None
            if self.autodiff:
                auto_calls = [lambda q=q: autodiff_fn(q) for q in q_t]
                auto_common = {**common, "repeats": max(3, self.repeats // 2)}
                t_auto = util.measure(_cycle(auto_calls), device, clock="torch", max_total_s=3.0, **auto_common)
        return {
            "device": device,
            "device_name": self.name,
            "batch": batch,
            "n_points": k,
            "dof": dof,
            "rotating_sets": sets,
            "bytes_moved": nbytes,
            **t_warp.fields("warp"),
            **t_torch.fields("torch"),
            **(t_auto.fields("autodiff") if t_auto else {"autodiff_ms": float("nan")}),
            "torch_over_warp": t_torch.median_s / t_warp.median_s,
            "autodiff_over_warp": t_auto.median_s / t_warp.median_s if t_auto else float("nan"),
            "warp_jacobians_per_s": batch * k / t_warp.median_s,
            "warp_GBps": nbytes / t_warp.median_s / 1e9,
            "max_abs_err_warp": err_warp,
            "max_abs_err_warp_points_m": err_warp_p,
            "max_abs_err_torch": err_torch,
            "max_abs_diff_warp_torch": diff_warp_torch,
            "max_abs_err_torch_points_m": err_torch_p,
            "max_abs_err_autodiff": err_auto,
            "reference": "central differences (h = 1e-6) of the float64 torch chain from q; "
            "max_abs_diff_warp_torch: Warp vs the torch analytic baseline over the whole batch",
            "checked_batch_items": c,
        }


def run_jacobian(
    device: str,
    batches: list[int],
    n_points: list[int | None],
    repeats: int,
    spacing: float = 0.025,
    robot: Robot | None = None,
    skin: Skin | None = None,
    warmup: int = 3,
    autodiff: bool = True,
    check_batch: int = 16,
    inner: int | None = None,
    seed: int = 0,
) -> list[dict]:
    """One row per (batch, K): q -> (positions, Jacobians) of K MPs spread over the skin (None: all MPs).

    Warp: articulated FK kernel + point-Jacobian kernel (two launches). Baselines: the analytic torch chain and
    ``torch.func.vmap(jacfwd)`` of the torch FK chain (``autodiff``). All are checked against central differences
    of the float64 torch chain on the first ``check_batch`` problems.
    """
    robot = robot or Robot.default()
    skin = skin or Skin.sample(robot, spacing=spacing)
    bench = JacobianBench(device, robot, skin, repeats, warmup, inner, autodiff, check_batch, seed)
    return [bench.row(batch, k) for batch in batches for k in n_points]


def format_jacobian_table(rows: list[dict]) -> str:
    """Markdown table of :func:`run_jacobian` rows."""
    head = ["device", "batch", "K", "Warp [ms]", "spread", "torch analytic [ms]", "torch.func [ms]", "torch/Warp"]
    head += ["torch.func/Warp", "Warp Jacobians/s", "Warp GB/s", "max err Warp / torch [m/rad]"]
    body = []
    for r in rows:
        cells = [r["device"], r["batch"], r["n_points"], util.fmt(r["warp_ms"]), f"{100 * r['warp_spread']:.0f}%"]
        cells += [util.fmt(r["torch_ms"]), util.fmt(r["autodiff_ms"])]
        cells += [_ratio(r["torch_over_warp"]), _ratio(r["autodiff_over_warp"])]
        cells += [f"{r['warp_jacobians_per_s']:.3g}", util.fmt(r["warp_GBps"], ".1f")]
        cells += [f"{r['max_abs_err_warp']:.1e} / {r['max_abs_err_torch']:.1e}"]
        body.append([str(c) for c in cells])
    return util.markdown_table(head, body)
