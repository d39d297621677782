"""Independent float64 references: a numpy chain of URDF transforms, read straight from the XML."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np


def _rpy_matrix(r: float, p: float, y: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


class UrdfChain:
    """Forward kinematics of a URDF in float64 numpy, link frames in world (root link at the origin)."""

    def __init__(self, path: Path):
        root = ET.parse(path).getroot()
        self.joints = []
        self.mimic: dict[str, tuple[str, float, float]] = {}  # follower: (leader, multiplier, offset)
        children = set()
        for j in root.findall("joint"):
            origin = j.find("origin")
            xyz = np.fromstring(origin.get("xyz", "0 0 0"), sep=" ") if origin is not None else np.zeros(3)
            rpy = np.fromstring(origin.get("rpy", "0 0 0"), sep=" ") if origin is not None else np.zeros(3)
            axis_el = j.find("axis")
            axis = np.fromstring(axis_el.get("xyz"), sep=" ") if axis_el is not None else np.array([1.0, 0, 0])
            T = np.eye(4)
            T[:3, :3] = _rpy_matrix(*rpy)
            T[:3, 3] = xyz
            parent, child = j.find("parent").get("link"), j.find("child").get("link")
            self.joints.append((j.get("name"), j.get("type"), parent, child, T, axis))
            children.add(child)
            mimic = j.find("mimic")
            if mimic is not None:  # URDF: q = multiplier * q[joint] + offset
                self.mimic[j.get("name")] = (
                    mimic.get("joint"),
                    float(mimic.get("multiplier", 1)),
                    float(mimic.get("offset", 0)),
                )
        self.root = next(link.get("name") for link in root.findall("link") if link.get("name") not in children)

    def link_frames(self, q: dict[str, float]) -> dict[str, np.ndarray]:
        """World frames of every link for ``q`` ``{joint: coordinate}``; a mimic joint not in ``q`` follows its
        ``<mimic>`` rule."""
        q = dict(q)
        for name, (leader, multiplier, offset) in self.mimic.items():
            q.setdefault(name, multiplier * q[leader] + offset)
        frames = {self.root: np.eye(4)}
        pending = list(self.joints)
        while pending:
            rest = []
            for name, jtype, parent, child, T, axis in pending:
                if parent not in frames:
                    rest.append((name, jtype, parent, child, T, axis))
                    continue
                M = np.eye(4)
                if jtype in ("revolute", "continuous"):
                    M[:3, :3] = _axis_angle(axis, q[name])
                elif jtype == "prismatic":
                    M[:3, 3] = axis / np.linalg.norm(axis) * q[name]
                frames[child] = frames[parent] @ T @ M
            pending = rest
        return frames

    def points(self, q: dict[str, float], link_names: list[str], link: np.ndarray, local: np.ndarray) -> np.ndarray:
        """World positions of points given by (link index, local offset), float64 ``(n, 3)``."""
        frames = self.link_frames(q)
        T = np.stack([frames[link_names[b]] for b in link])
        return np.einsum("nij,nj->ni", T[:, :3, :3], local.astype(np.float64)) + T[:, :3, 3]


MASK64 = (1 << 64) - 1


def splitmix64(x: int) -> int:
    """SplitMix64's output function on a Python int (mod 2**64), as published (Steele, Lea, Flood 2014)."""
    z = (x + 0x9E3779B97F4A7C15) & MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


def traversal_waypoint(seed: int, traversal_id: int, waypoint: int, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Waypoint ``waypoint`` ``(n_dof,)`` float32 of a traversal, from its key and a counter, in Python ints."""
    key = splitmix64(splitmix64(seed & MASK64) ^ ((traversal_id * 0x9E3779B97F4A7C15) & MASK64))
    n_dof = len(lo)
    out = np.empty(n_dof, dtype=np.float32)
    for d in range(n_dof):
        counter = waypoint * n_dof + d + 1
        bits = splitmix64((key + counter * 0x9E3779B97F4A7C15) & MASK64) >> 40
        u = np.float32(bits) * np.float32(1.0 / 16777216.0)
        out[d] = np.float32(lo[d]) + (np.float32(hi[d]) - np.float32(lo[d])) * u
    return out


def plan_traversal_sequential(robot, kin, points: np.ndarray, config, waypoints: np.ndarray):
    """One traversal's start ``(n_dof,)`` and targets ``(steps, n_tracked, 3)`` from its waypoints
    ``(n_waypoints, n_dof)``, planned segment by segment with numpy (``kin``: a ``Kinematics`` with the skin;
    ``points``: the tracked MPs): the straightforward form of ``mgwarp.data.traversal.plan_traversals``."""
    from mgwarp.kernels.traversal import DENSE

    q_start = waypoints[0]
    out, n, j = [kin.points(q_start[None])[:, points]], 1, 0
    s = np.linspace(0.0, 1.0, DENSE + 1)
    while n < config.steps:
        assert j + 1 < len(waypoints), "pass more waypoints"
        qa, qb = waypoints[j], waypoints[j + 1]
        p = kin.points(qa + s[:, None] * (qb - qa))[:, points].astype(np.float64)
        reach = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=2).max(axis=1))])
        count = max(1, int(np.ceil(reach[-1] / config.spacing)))
        s_i = np.interp(np.linspace(0.0, reach[-1], count + 1)[1:], reach, s)
        out.append(kin.points((qa + s_i[:, None] * (qb - qa)).astype(np.float32))[:, points])
        n, j = n + count, j + 1
    return q_start, np.concatenate(out)[: config.steps].astype(np.float32)


def assert_links_match_pinocchio(model, robot, q: np.ndarray, X: np.ndarray, atol: float = 1e-5) -> None:
    """Pinocchio's frame placements of ``robot``'s links (``model``: its ``pin.Model``, mimic joints reduced as
    ours are) at each configuration of ``q`` against our link transforms ``X`` ``(B, n_links, 4, 4)``."""
    import pinocchio as pin

    data = model.createData()
    for b in range(len(q)):
        q_pin = np.zeros(model.nq)
        for d, name in enumerate(robot.joint_names):
            q_pin[model.idx_qs[model.getJointId(name)]] = q[b, d]
        pin.framesForwardKinematics(model, data, q_pin)
        for i, link in enumerate(robot.link_names):
            T = data.oMf[model.getFrameId(link)]
            np.testing.assert_allclose(X[b, i, :3, 3], T.translation, atol=atol, err_msg=link)
            np.testing.assert_allclose(X[b, i, :3, :3], T.rotation, atol=atol, err_msg=link)
