"""Benchmark q -> MP positions against the libraries users would pick instead: pytorch-kinematics and Pinocchio.

Every row takes the same configurations ``q`` (batch, dof) and gives the world positions of the skin's MPs
(batch, n_points, 3), timed beside mgwarp's Warp path on the same device (``Kinematics.points``: articulated FK
kernel + skin FK kernel):

- pytorch-kinematics (``pytorch_kinematics``, optional: ``pip install -e ".[bench]"``): the chain built from the
  robot's URDF, ``Chain.forward_kinematics_tensor`` (its batched FK: every link frame, (n_frames, batch, 4, 4)),
  then the MPs placed from their link frames in torch. float32 (as ours), on the CPU and, where torch has CUDA,
  on CUDA.
- Pinocchio (``pin``, CPU): ``pinocchio.forwardKinematics`` + ``updateFramePlacements`` per configuration (its
  Python API has no batch), the links' BODY frames (``data.oMf``) collected into (batch, n_links, 4, 4), then the
  MPs placed in numpy. float64.

Placing the MPs is most of the work (about 1,000 MPs on 16 links), so both get the layout that measured fastest on
the CPU: one GEMM per link, ``(batch * 3, 3) @ (3, n_link_MPs)`` plus the link's translation, concatenated in MP
order (3-8x faster than a gather of every MP's frame + batched 3x3 matmul or einsum, on the 2-core CPU).

Mimic joints: both libraries read a URDF ``<mimic>`` follower as an ordinary joint (pytorch-kinematics 0.10 ignores
the tag; Pinocchio's parser too unless ``mimic=True``), so each is given every movable joint's coordinate, a
follower's being ``multiplier * q[leader] + offset`` as in mgwarp (:func:`joint_columns`). Joints and links are
matched by name; a name the robot does not know is an error, not a silent zero.

Agreement first: before timing, every library's MPs are compared with Warp's on the whole batch; the largest
``|difference|`` [m] is in the row (``max_abs_diff_m``). A library that is not installed gives one row saying so.

    python tools/bench.py --quick --device cpu --only libraries
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from mgwarp.bench import util

#: The libraries, their import names and the distribution whose version the rows report.
LIBRARIES = {"pytorch-kinematics": ("pytorch_kinematics", "pytorch-kinematics"), "pinocchio": ("pinocchio", "pin")}


def installed(library: str) -> str | None:
    """The installed version of ``library`` (a key of :data:`LIBRARIES`), or None when it cannot be imported."""
    module, dist = LIBRARIES[library]
    if importlib.util.find_spec(module) is None:
        return None
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def joint_columns(robot, names: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For joint ``names`` (a library's movable joints, in its order): the column of ``q`` driving each, and the
    scale and offset: ``coordinate = scale * q[column] + offset`` (1 and 0 unless the joint is a mimic follower).

    Raises:
        ValueError: a name that is neither one of the robot's joints in ``q`` nor one of its mimic joints.
    """
    cols, scale, offset = [], [], []
    for name in names:
        if name in robot.joint_names:
            cols.append(robot.joint_names.index(name))
            scale.append(1.0)
            offset.append(0.0)
        elif name in robot.mimic:
            leader, multiplier, off = robot.mimic[name]
            cols.append(robot.joint_names.index(leader))
            scale.append(multiplier)
            offset.append(off)
        else:
            raise ValueError(
                f"joint {name!r} of the library's model is not a joint of robot {robot.name} "
                f"(joints in q: {', '.join(robot.joint_names)}; mimic: {', '.join(robot.mimic) or 'none'})"
            )
    return np.asarray(cols, np.int64), np.asarray(scale, np.float64), np.asarray(offset, np.float64)


def link_groups(skin) -> tuple[list[tuple[int, np.ndarray]], np.ndarray | None]:
    """The MPs grouped by link: ``[(link, local positions (3, n_link_MPs) float64)]`` in link order, and the
    permutation from that grouping back to the skin's MP order (None when the skin is already sorted by link)."""
    link = skin.link.astype(np.int64)
    grouped = np.argsort(link, kind="stable")
    groups = [(int(l), skin.local_position[grouped[link[grouped] == l]].T.astype(np.float64)) for l in np.unique(link)]
    order = np.argsort(grouped)
    return groups, None if np.array_equal(order, np.arange(len(link))) else order


def max_abs_diff(a: np.ndarray, b: np.ndarray, chunk: int = 4096) -> float:
    """``max |a - b|`` over two (batch, ...) arrays, ``chunk`` batch items at a time (no full-size temporary)."""
    return max(float(np.abs(a[i : i + chunk] - b[i : i + chunk]).max()) for i in range(0, len(a), chunk))


def _urdf(robot) -> Path:
    path = Path(robot.source) if robot.source is not None else None
    if path is None or path.suffix.lower() != ".urdf":
        raise ValueError(f"robot {robot.name}: the library baselines read a URDF file, got {path}")
    return path


class TorchKinematicsPoints:
    """pytorch-kinematics: ``q`` (batch, dof) torch tensor -> MP positions (batch, n_points, 3) on its device."""

    def __init__(self, robot, skin, device: str = "cpu", dtype=None):
        import pytorch_kinematics as pk

        dtype = dtype or torch.float32
        self.device = torch.device(device)
        self.chain = pk.build_chain_from_urdf(_urdf(robot).read_bytes()).to(dtype=dtype, device=self.device)
        cols, scale, offset = joint_columns(robot, self.chain.get_joint_parameter_names())
        self.cols = torch.as_tensor(cols, device=self.device)
        self.scale = torch.as_tensor(scale, dtype=dtype, device=self.device)
        self.offset = torch.as_tensor(offset, dtype=dtype, device=self.device)
        missing = [n for n in robot.link_names if n not in self.chain.frame_to_idx]
        if missing:
            raise ValueError(f"links {', '.join(missing)} of robot {robot.name} are not frames of the chain")
        frames = [self.chain.frame_to_idx[n] for n in robot.link_names]
        groups, order = link_groups(skin)
        self.groups = [
            (frames[link], torch.as_tensor(local, dtype=dtype, device=self.device)) for link, local in groups
        ]
        self.order = None if order is None else torch.as_tensor(order, device=self.device)

    def __call__(self, q):
        th = q[:, self.cols] * self.scale + self.offset
        T = self.chain.forward_kinematics_tensor(th)  # (n_frames, batch, 4, 4)
        b = T.shape[1]
        parts = [
            (T[f, :, :3, :3].reshape(b * 3, 3) @ local).view(b, 3, -1) + T[f, :, :3, 3:] for f, local in self.groups
        ]
        p = torch.cat(parts, -1).transpose(1, 2)  # (batch, n_points, 3), MPs grouped by link
        return p.contiguous() if self.order is None else p[:, self.order]


class PinocchioPoints:
    """Pinocchio: ``q`` (batch, dof) numpy -> MP positions (batch, n_points, 3) float64, on the CPU."""

    def __init__(self, robot, skin):
        import pinocchio as pin

        self.pin = pin
        self.model = pin.buildModelFromUrdf(str(_urdf(robot)))
        self.data = self.model.createData()
        names = [self.model.names[j] for j in range(1, self.model.njoints)]
        bad = [n for j, n in enumerate(names, 1) if self.model.joints[j].nq != 1]
        if bad:
            raise ValueError(
                f"joints {', '.join(bad)}: only one-coordinate joints are mapped (continuous joints are not)"
            )
        self.cols, self.scale, self.offset = joint_columns(robot, names)
        self.idx_q = np.asarray([self.model.idx_qs[j] for j in range(1, self.model.njoints)], np.int64)
        missing = [n for n in robot.link_names if not self.model.existFrame(n)]
        if missing:
            raise ValueError(f"links {', '.join(missing)} of robot {robot.name} are not frames of the Pinocchio model")
        self.frames = [self.model.getFrameId(n) for n in robot.link_names]
        self.groups, self.order = link_groups(skin)

    def __call__(self, q: np.ndarray) -> np.ndarray:
        pin, model, data, frames = self.pin, self.model, self.data, self.frames
        coords = np.zeros((len(q), model.nq))
        coords[:, self.idx_q] = q[:, self.cols] * self.scale + self.offset
        T = np.empty((len(q), len(frames), 4, 4))
        for b in range(len(q)):
            pin.forwardKinematics(model, data, coords[b])
            pin.updateFramePlacements(model, data)
            for i, f in enumerate(frames):
                T[b, i] = data.oMf[f].homogeneous
        b = len(q)
        parts = [
            (T[:, i, :3, :3].reshape(b * 3, 3) @ local).reshape(b, 3, -1) + T[:, i, :3, 3:] for i, local in self.groups
        ]
        p = np.concatenate(parts, -1).transpose(0, 2, 1)  # (batch, n_points, 3), MPs grouped by link
        return np.ascontiguousarray(p) if self.order is None else p[:, self.order]


class LibraryBench:
    """Shared setup of the library rows of one run; :meth:`rows` measures one batch size.

    Args:
        device: The run's device: pytorch-kinematics runs on the CPU and, when this is a CUDA device, there too.
        cpu_max_batch: Larger batches skip the CPU rows (Pinocchio's per-configuration loop, pytorch-kinematics on
            the CPU) on a CUDA run.
    """

    def __init__(
        self,
        device: str,
        robot,
        skin,
        repeats: int = 10,
        warmup: int = 2,
        cpu_max_batch: int | None = None,
        libraries: tuple[str, ...] = tuple(LIBRARIES),
        seed: int = 0,
    ):
        self.device, self.robot, self.skin = device, robot, skin
        self.repeats, self.warmup, self.cpu_max_batch, self.seed = repeats, warmup, cpu_max_batch, seed
        self.versions = {lib: installed(lib) for lib in libraries}
        self._kin: dict[str, object] = {}
        self._warp_ms: dict[tuple[str, int], float] = {}
        self._impl: dict[tuple[str, str], Callable] = {}
        self.errors: dict[tuple[str, str], str] = {}

    def missing_rows(self) -> list[dict]:
        """One row per library that is not installed."""
        return [
            {"library": lib, "status": "not installed", "device": "—", "note": f"pip install -e '.[bench]' ({lib})"}
            for lib, v in self.versions.items()
            if v is None
        ]

    def _targets(self) -> list[tuple[str, str]]:
        out = []
        for lib, version in self.versions.items():
            if version is None:
                continue
            devices = ["cpu"]
            if lib == "pytorch-kinematics" and util.is_cuda(self.device):
                devices.append(self.device)
            out += [(lib, d) for d in devices]
        return out

    def _implementation(self, lib: str, device: str) -> Callable:
        key = (lib, device)
        if key not in self._impl:
            if lib == "pytorch-kinematics":
                self._impl[key] = TorchKinematicsPoints(self.robot, self.skin, device)
            else:
                self._impl[key] = PinocchioPoints(self.robot, self.skin)
        return self._impl[key]

    def _kinematics(self, device: str):
        if device not in self._kin:
            from mgwarp.kinematics import Kinematics

            self._kin[device] = Kinematics(self.robot, self.skin, device=device, check_finite=False)
        return self._kin[device]

    def _warp(self, device: str, q: np.ndarray) -> tuple[np.ndarray, float]:
        """Warp's MPs for ``q`` (numpy, float32) and its per-call time [ms] on ``device``, q and out as torch tensors
        on the device (as :class:`~mgwarp.bench.fk.FkBench` times ``Kinematics.points``)."""
        kin = self._kinematics(device)
        q_t = torch.as_tensor(q, device=torch.device(device))
        out = torch.empty((len(q), self.skin.n_points, 3), device=q_t.device)
        with util.same_stream(device):
            out.fill_(float("nan"))
            kin.points(q_t, out=out)
            got = out.cpu().numpy()
            if not np.isfinite(got).all():
                raise RuntimeError("Kinematics.points left entries unwritten")
            key = (device, len(q))
            if key not in self._warp_ms:
                t = util.measure(
                    lambda: kin.points(q_t, out=out), device, clock="warp", warmup=self.warmup, repeats=self.repeats
                )
                self._warp_ms[key] = t.ms
        return got, self._warp_ms[key]

    def rows(self, batch: int) -> list[dict]:
        """One row per (installed library, device) at ``batch``: time per batch, ratio to Warp, max |difference|."""
        robot = self.robot
        q = robot.sample_q(batch, seed=self.seed + 31 * batch)
        out = []
        for lib, device in self._targets():
            row = {
                "library": lib,
                "version": self.versions[lib],
                "device": device,
                "batch": batch,
                "n_points": self.skin.n_points,
                "status": "ok",
            }
            if device == "cpu" and util.is_cuda(self.device) and self.cpu_max_batch and batch > self.cpu_max_batch:
                out.append({**row, "status": "skipped", "note": f"CPU rows only up to batch {self.cpu_max_batch}"})
                continue
            if (lib, device) in self.errors:
                out.append({**row, "status": "error", "note": self.errors[(lib, device)]})
                continue
            try:
                fn = self._implementation(lib, device)
            except Exception as exc:  # a robot the library cannot read: reported in the row, the others go on
                self.errors[(lib, device)] = f"{type(exc).__name__}: {exc}"
                out.append({**row, "status": "error", "note": self.errors[(lib, device)]})
                continue
            warp_points, warp_ms = self._warp(device, q)
            if lib == "pytorch-kinematics":
                q_in = torch.as_tensor(q, device=torch.device(device))
                got = fn(q_in).cpu().numpy()
                clock, dtype = "torch", "float32"
            else:
                q_in = q.astype(np.float64)
                got, clock, dtype = fn(q_in), "wall", "float64"
            diff = max_abs_diff(got, warp_points)
            reps = max(3, self.repeats)
            t = util.measure(
                lambda fn=fn, q_in=q_in: fn(q_in),
                device,
                clock=clock,
                warmup=self.warmup,
                repeats=reps,
                max_total_s=3.0,
            )
            row |= {
                **t.fields("library"),
                "dtype": dtype,
                "warp_ms": warp_ms,
                "library_over_warp": t.ms / warp_ms,
                "max_abs_diff_m": diff,
                "checked_batch_items": batch,
            }
            if device == "cpu":
                row["torch_threads"] = torch.get_num_threads()  # OMP_NUM_THREADS sets it (and numpy's BLAS)
            if device != self.device:  # a CPU row of a CUDA run: also against Warp on the run's device
                run_ms = self._warp(self.device, q)[1]
                row |= {
                    "run_device": self.device,
                    "run_device_warp_ms": run_ms,
                    "library_over_run_device_warp": t.ms / run_ms,
                }
            out.append(row)
        return out


def run(
    device: str,
    batches: list[int],
    repeats: int = 10,
    robot=None,
    skin=None,
    warmup: int = 2,
    cpu_max_batch: int | None = None,
    seed: int = 0,
) -> list[dict]:
    """The library rows for every batch size (and one "not installed" row per missing library)."""
    from mgwarp import Robot, Skin

    robot = robot or Robot.default()
    skin = skin or Skin.sample(robot)
    bench = LibraryBench(device, robot, skin, repeats, warmup, cpu_max_batch, seed=seed)
    return bench.missing_rows() + [r for b in batches for r in bench.rows(b)]


def format_table(rows: list[dict]) -> str:
    """Markdown table of :func:`run` rows."""
    cross = any("run_device_warp_ms" in r for r in rows)
    head = ["library", "device", "batch", "library [ms]", "spread", "Warp q->MP [ms]", "library/Warp"]
    if cross:
        head.append("library/Warp on " + next(r["run_device"] for r in rows if "run_device" in r))
    head += ["max abs diff vs Warp [m]", "note"]
    body = []
    for r in rows:
        if r["status"] != "ok":
            cells = [r["library"], r["device"], r.get("batch", "—"), "—", "—", "—", "—"] + ["—"] * cross
            body.append([str(c) for c in cells + ["—", f"{r['status']}: {r.get('note', '')}".rstrip(": ")]])
            continue
        cells = [f"{r['library']} {r['version']}", r["device"], r["batch"], util.fmt(r["library_ms"])]
        cells += [f"{100 * r['library_spread']:.0f}%"]
        cells += [util.fmt(r["warp_ms"]), util.fmt(r["library_over_warp"], ".1f") + "x"]
        if cross:
            x = r.get("library_over_run_device_warp")
            cells.append("—" if x is None else util.fmt(x, ".1f") + "x")
        cells += [f"{r['max_abs_diff_m']:.1e}", r["dtype"]]
        body.append([str(c) for c in cells])
    table = util.markdown_table(head, body, ["l", "l"] + ["r"] * (len(head) - 3) + ["l"])
    threads = sorted({r["torch_threads"] for r in rows if "torch_threads" in r})
    return table + (f"\n\ntorch threads on the CPU: {', '.join(map(str, threads))}." if threads else "")
