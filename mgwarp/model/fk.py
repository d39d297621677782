"""Differentiable forward kinematics of a skin in pure torch, built from the robot's joint arrays.

The Warp FK kernel (``kernels/fk.py``) is the one FK of the project; this module repeats its chain of transforms
in torch so that a loss can be differentiated through it (``q -> M``, autograd). It knows nothing of Warp or
Newton: the caller passes the flat joint arrays (``mgwarp.kinematics.Kinematics.torch_fk`` reads them from the
robot's Newton model) and the skin's link indices and local positions. Joints: revolute, prismatic and fixed,
as in the kernel.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

#: Joint type codes of the Warp kernel (``kernels/fk.py``: Newton's ``JointType``).
JOINT_PRISMATIC, JOINT_REVOLUTE, JOINT_FIXED = 0, 1, 3


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)`` stored (x, y, z, w), in float64."""
    x, y, z, w = np.moveaxis(np.asarray(quat, dtype=np.float64), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _axis_angle(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues: rotation matrices ``(B, 3, 3)`` about the unit ``axis`` ``(3,)`` by ``angle`` ``(B,)`` [rad]."""
    x, y, z = axis
    zero = torch.zeros((), dtype=axis.dtype, device=axis.device)
    k = torch.stack([torch.stack([zero, -z, y]), torch.stack([z, zero, -x]), torch.stack([-y, x, zero])])
    s, c = torch.sin(angle)[:, None, None], torch.cos(angle)[:, None, None]
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    return eye + s * k + (1 - c) * (k @ k)


class TorchSkinFK(nn.Module):
    """``q (B, n_dof) -> M (B, n_points, 3)`` [m]: the skin's MP world positions, differentiable in ``q``.

    Args:
        joint_order: ``(joint_count,)`` joints parents first.
        joint_type: ``(joint_count,)`` type codes (0 prismatic, 1 revolute, 3 fixed).
        joint_parent: ``(joint_count,)`` parent body, -1 for the world.
        joint_child: ``(joint_count,)`` child body.
        joint_q_start: ``(joint_count,)`` the column of ``q`` driving each joint (a mimic joint: its leader's).
        joint_qd_start: ``(joint_count,)`` first dof of each joint (index into ``joint_axis``).
        joint_X_p: ``(joint_count, 7)`` joint frame in the parent body, (px, py, pz, qx, qy, qz, qw).
        joint_X_c: ``(joint_count, 7)`` joint frame in the child body.
        joint_axis: ``(dof_count, 3)`` unit axis of each dof in the joint frame.
        point_link: ``(n_points,)`` body of each MP.
        point_local: ``(n_points, 3)`` MP position in its body's frame [m].
        root_transform: ``(7,)`` world pose of the root frame (default identity).
        joint_q_scale: ``(joint_count,)`` joint coordinate = scale * q[joint_q_start] + offset (default 1).
        joint_q_offset: ``(joint_count,)`` (default 0) [rad or m]: the mimic rule of mimic joints.
        dtype: Floating type of the buffers and the computation (float32 as the kernel; float64 for tests).

    Raises:
        ValueError: Inconsistent array sizes or an unsupported joint type.
    """

    def __init__(
        self,
        joint_order: np.ndarray,
        joint_type: np.ndarray,
        joint_parent: np.ndarray,
        joint_child: np.ndarray,
        joint_q_start: np.ndarray,
        joint_qd_start: np.ndarray,
        joint_X_p: np.ndarray,
        joint_X_c: np.ndarray,
        joint_axis: np.ndarray,
        point_link: np.ndarray,
        point_local: np.ndarray,
        root_transform: np.ndarray | None = None,
        dtype: torch.dtype = torch.float32,
        joint_q_scale: np.ndarray | None = None,
        joint_q_offset: np.ndarray | None = None,
    ) -> None:
        super().__init__()
        joint_type = np.asarray(joint_type, dtype=np.int64).reshape(-1)
        n_joints = len(joint_type)
        for name, arr in (
            ("joint_parent", joint_parent),
            ("joint_child", joint_child),
            ("joint_q_start", joint_q_start),
        ):
            if np.asarray(arr).reshape(-1).shape != (n_joints,):
                raise ValueError(f"{name} must have one entry per joint ({n_joints}), got {np.shape(arr)}")
        bad = sorted(set(joint_type.tolist()) - {JOINT_PRISMATIC, JOINT_REVOLUTE, JOINT_FIXED})
        if bad:
            raise ValueError(f"unsupported joint type code(s) {bad}: only revolute, prismatic and fixed joints")
        x_p, x_c = np.asarray(joint_X_p, dtype=np.float64), np.asarray(joint_X_c, dtype=np.float64)
        if x_p.shape != (n_joints, 7) or x_c.shape != (n_joints, 7):
            raise ValueError(f"joint_X_p and joint_X_c must be ({n_joints}, 7), got {x_p.shape} and {x_c.shape}")
        point_link = np.asarray(point_link, dtype=np.int64).reshape(-1)
        point_local = np.asarray(point_local, dtype=np.float64)
        if point_local.shape != (len(point_link), 3):
            raise ValueError(f"point_local must be ({len(point_link)}, 3), got {point_local.shape}")
        self.body_count = int(max(np.max(joint_child) + 1, np.max(point_link, initial=-1) + 1))
        self._order = [int(j) for j in np.asarray(joint_order).reshape(-1)]
        self._type = joint_type.tolist()
        self._parent = [int(p) for p in np.asarray(joint_parent).reshape(-1)]
        self._child = [int(c) for c in np.asarray(joint_child).reshape(-1)]
        self._q_index = [int(s) for s in np.asarray(joint_q_start).reshape(-1)]
        self._q_scale = [1.0] * n_joints if joint_q_scale is None else [float(v) for v in np.ravel(joint_q_scale)]
        self._q_offset = [0.0] * n_joints if joint_q_offset is None else [float(v) for v in np.ravel(joint_q_offset)]
        if len(self._q_scale) != n_joints or len(self._q_offset) != n_joints:
            raise ValueError(f"joint_q_scale and joint_q_offset must have one entry per joint ({n_joints})")
        qd_start = np.asarray(joint_qd_start, dtype=np.int64).reshape(-1)
        axis = np.asarray(joint_axis, dtype=np.float64).reshape(-1, 3)
        moving = [j for j in range(n_joints) if joint_type[j] != JOINT_FIXED]
        self.n_dof = 1 + max((self._q_index[j] for j in moving), default=-1)
        # child frame inverse: X_c^-1 = (-R^T p, R^T)
        rc = quat_to_matrix(x_c[:, 3:])
        rc_inv = np.swapaxes(rc, -1, -2)
        pc_inv = -np.einsum("jab,jb->ja", rc_inv, x_c[:, :3])
        root = np.array([0, 0, 0, 0, 0, 0, 1.0]) if root_transform is None else np.asarray(root_transform, np.float64)
        kw = {"dtype": dtype}
        self.register_buffer("rp", torch.as_tensor(quat_to_matrix(x_p[:, 3:]), **kw))
        self.register_buffer("pp", torch.as_tensor(x_p[:, :3], **kw))
        self.register_buffer("rc_inv", torch.as_tensor(rc_inv, **kw))
        self.register_buffer("pc_inv", torch.as_tensor(pc_inv, **kw))
        self.register_buffer("axis", torch.as_tensor(axis[np.clip(qd_start, 0, max(len(axis) - 1, 0))], **kw))
        self.register_buffer("root_r", torch.as_tensor(quat_to_matrix(root[3:]), **kw))
        self.register_buffer("root_p", torch.as_tensor(root[:3], **kw))
        order = np.argsort(point_link, kind="stable")
        sorted_link = point_link[order]
        cuts = np.flatnonzero(np.diff(sorted_link)) + 1
        starts, stops = np.r_[0, cuts], np.r_[cuts, len(order)]
        self._groups = [(int(sorted_link[a]), int(a), int(b)) for a, b in zip(starts, stops, strict=True) if b > a]
        inverse = None if np.array_equal(order, np.arange(len(order))) else torch.as_tensor(np.argsort(order))
        self.register_buffer("_inverse", inverse)  # None: the MPs are stored body after body already
        self.register_buffer("point_link", torch.as_tensor(point_link))
        self.register_buffer("point_local", torch.as_tensor(point_local[order], **kw))

    @property
    def n_points(self) -> int:
        return int(self.point_link.shape[0])

    def body_frames(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World rotations ``(B, body_count, 3, 3)`` and positions ``(B, body_count, 3)`` [m] of every body."""
        if q.ndim != 2 or q.shape[1] != self.n_dof:
            raise ValueError(f"q must be (B, {self.n_dof}), got {tuple(q.shape)}")
        q = q.to(self.rp.dtype)
        batch = q.shape[0]
        rot: list[torch.Tensor | None] = [None] * self.body_count
        pos: list[torch.Tensor | None] = [None] * self.body_count
        root_r, root_p = self.root_r.expand(batch, 3, 3), self.root_p.expand(batch, 3)
        for j in self._order:
            parent = self._parent[j]
            r_w, p_w = (root_r, root_p) if parent < 0 else (rot[parent], pos[parent])
            r = r_w @ self.rp[j]  # X_wp * X_p
            p = p_w + (r_w @ self.pp[j][:, None])[..., 0]
            jt = self._type[j]
            if jt in (JOINT_REVOLUTE, JOINT_PRISMATIC):
                qj = q[:, self._q_index[j]]
                if self._q_scale[j] != 1.0 or self._q_offset[j] != 0.0:  # a mimic joint
                    qj = self._q_scale[j] * qj + self._q_offset[j]
                if jt == JOINT_REVOLUTE:
                    r = r @ _axis_angle(self.axis[j], qj)
                else:
                    p = p + (r @ self.axis[j][:, None])[..., 0] * qj[:, None]
            # * X_c^-1
            child = self._child[j]
            rot[child] = r @ self.rc_inv[j]
            pos[child] = p + (r @ self.pc_inv[j][:, None])[..., 0]
        eye = torch.eye(3, dtype=q.dtype, device=q.device).expand(batch, 3, 3)
        zero = q.new_zeros(batch, 3)
        rot = [eye if r is None else r for r in rot]
        pos = [zero if p is None else p for p in pos]
        return torch.stack(rot, 1), torch.stack(pos, 1)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        """MP world positions ``(B, n_points, 3)`` [m] of configurations ``q`` ``(B, n_dof)``."""
        rot, pos = self.body_frames(q)
        # body after body (one small matmul each, cheaper to differentiate than a per-MP gather of rotations)
        parts = [
            pos[:, b, None, :] + self.point_local[start:stop] @ rot[:, b].transpose(-1, -2)
            for b, start, stop in self._groups
        ]
        out = torch.cat(parts, 1) if parts else pos.new_zeros(q.shape[0], 0, 3)
        return out if self._inverse is None else out[:, self._inverse]
