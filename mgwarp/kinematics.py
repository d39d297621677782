"""User-facing batched kinematics of a robot and its skin, on numpy arrays or torch tensors.

numpy in gives numpy out; torch in gives torch out on the same device, with the Warp kernels reading and writing
the tensors' memory directly (``wp.from_torch``: no copies for contiguous float32 tensors).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

from .devices import warp_device
from .kernels.fk import launch_skin_points
from .kernels.jacobian import launch_point_jacobians
from .robot import Robot
from .skin import Skin

Array = Any  # numpy.ndarray or torch.Tensor (lists and tuples are read as numpy)


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def transform_matrices(t: Array) -> Array:
    """Homogeneous matrices ``(..., 4, 4)`` of transforms ``(..., 7)`` = (px, py, pz, qx, qy, qz, qw), unit
    quaternions; numpy in gives numpy out, torch in gives torch out on the same device."""
    if _is_torch(t):
        import torch

        stack = torch.stack
    else:
        t, stack = np.asarray(t), np.stack
    x, y, z, w = t[..., 3], t[..., 4], t[..., 5], t[..., 6]
    zero = x * 0
    rows = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), t[..., 0]),
        (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), t[..., 1]),
        (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), t[..., 2]),
        (zero, zero, zero, zero + 1),
    )
    return stack([stack(row, -1) for row in rows], -2)


class Kinematics:
    """Batched FK of bodies and skin MPs, and MP position Jacobians.

    Args:
        robot: The robot.
        skin: Its skin (required for point queries); checked against the robot.
        device: Warp device for numpy inputs (torch inputs run on their own device).
        check_finite: Reject non-finite ``q`` with a ``ValueError`` (one reduction per call).

    Raises:
        RobotError: The robot has no movable joints (its links never move: nothing to compute).
    """

    def __init__(
        self,
        robot: Robot,
        skin: Skin | None = None,
        device: wp.context.Devicelike = "cpu",
        check_finite: bool = True,
    ):
        robot.require_dof("Kinematics (FK, skin points, Jacobians)")
        if skin is not None:
            skin.check_robot(robot)
        self.robot = robot
        self.skin = skin
        self.device = warp_device(device)
        self.check_finite = check_finite
        self._body_q: dict[tuple[str, int], wp.array] = {}

    # input / output plumbing ------------------------------------------------------------------------------------
    def _q_to_warp(self, q: Array) -> tuple[wp.array, bool, bool]:
        """Validate ``q`` and view it as a Warp ``(B, dof)`` float32 array. Returns (array, was_torch, was_1d)."""
        n = self.robot.dof_count
        torch_in = _is_torch(q)
        if not torch_in and not hasattr(q, "shape"):  # lists, tuples: through numpy
            try:
                q = np.asarray(q, dtype=np.float32)
            except (TypeError, ValueError) as exc:
                raise TypeError(
                    f"q must be a numpy array, a torch tensor or a (nested) sequence of numbers, got {type(q).__name__}"
                    f" ({exc})"
                ) from None
        shape = tuple(q.shape)
        if len(shape) not in (1, 2) or shape[-1] != n:
            raise ValueError(f"q must have shape ({n},) or (batch, {n}) for robot {self.robot.name}, got {shape}")
        if torch_in:
            import torch

            t = q.detach().reshape(-1, n).to(torch.float32).contiguous()
            if self.check_finite and not bool(torch.isfinite(t).all()):
                raise ValueError("q contains NaN or inf")
            return wp.from_torch(t, dtype=wp.float32), True, len(shape) == 1
        a = np.ascontiguousarray(np.asarray(q, dtype=np.float32).reshape(-1, n))
        if self.check_finite and not np.isfinite(a).all():
            raise ValueError("q contains NaN or inf")
        return wp.array(a, dtype=float, device=self.device), False, len(shape) == 1

    def _empty(self, like: wp.array, shape: tuple[int, ...], torch_out: bool, dtype=wp.vec3) -> tuple[Array, wp.array]:
        """An output buffer: a torch tensor viewed by Warp (zero-copy) or a Warp array."""
        if torch_out:
            import torch

            inner = {wp.vec3: (3,), wp.float32: ()}[dtype]
            t = torch.empty(shape + inner, dtype=torch.float32, device=wp.device_to_torch(like.device))
            return t, wp.from_torch(t, dtype=dtype)
        a = wp.empty(shape, dtype=dtype, device=like.device)
        return a, a

    @staticmethod
    def _out(x: Array, squeeze: bool) -> Array:
        if isinstance(x, wp.array):
            x = x.numpy()
        return x[0] if squeeze else x

    def _bodies(self, q_wp: wp.array) -> wp.array:
        key = (str(q_wp.device), q_wp.shape[0])
        body_q = self._body_q.get(key)
        if body_q is None:
            body_q = self._body_q[key] = wp.empty(
                (q_wp.shape[0], self.robot.body_count), dtype=wp.transform, device=q_wp.device
            )
        self.robot.arrays(q_wp.device).body_transforms(q_wp, body_q)
        return body_q

    def _require_skin(self) -> Skin:
        if self.skin is None:
            raise ValueError("this Kinematics has no skin; pass skin=Skin.sample(robot) or Skin.load(path)")
        return self.skin

    # public queries ---------------------------------------------------------------------------------------------
    def body_transforms(self, q: Array) -> Array:
        """World transforms of all bodies, ``(B, body_count, 7)`` as (px, py, pz, qx, qy, qz, qw)."""
        q_wp, torch_in, squeeze = self._q_to_warp(q)
        body_q = self._bodies(q_wp)
        if torch_in:
            return self._out(wp.to_torch(body_q).clone(), squeeze)
        return self._out(body_q.numpy().copy(), squeeze)

    def link_transforms(self, q: Array) -> Array:
        """World transforms of every link as homogeneous matrices ``(B, body_count, 4, 4)`` in
        ``robot.link_names`` order (``(body_count, 4, 4)`` for ``q`` of shape ``(dof,)``): ``T[..., :3, :3]`` is
        the link's orientation, ``T[..., :3, 3]`` its origin [m], and ``T @ (p, 1)`` takes a point ``p`` [m] of the
        link frame to world. numpy or torch, as ``q``."""
        return transform_matrices(self.body_transforms(q))

    def frame(self, q: Array, name: str) -> Array:
        """World transform ``(B, 4, 4)`` (``(4, 4)`` for ``q`` of shape ``(dof,)``) of the link ``name``, as in
        :meth:`link_transforms`.

        Raises:
            KeyError: No link of that name (the message lists the links).
        """
        index = self.robot.link_index(name)
        return transform_matrices(self.body_transforms(q)[..., index, :])

    def points(self, q: Array, normals: bool = False, out: Array | None = None) -> Array | tuple[Array, Array]:
        """World positions ``(B, n_points, 3)`` [m] of every MP (and world normals if ``normals``).

        Args:
            q: Joint coordinates ``(B, dof)`` or ``(dof,)``.
            normals: Also return world-frame unit normals.
            out: Optional contiguous float32 torch tensor ``(B, n_points, 3)`` to write the positions into
                (zero-copy, e.g. a training batch buffer); returned as the positions.
        """
        skin = self._require_skin()
        q_wp, torch_in, squeeze = self._q_to_warp(q)
        body_q = self._bodies(q_wp)
        link, local, local_n = skin.arrays(q_wp.device)
        shape = (q_wp.shape[0], skin.n_points)
        if out is not None:
            if not _is_torch(out) or tuple(out.shape) != (*shape, 3) or not out.is_contiguous():
                raise ValueError(f"out must be a contiguous torch tensor of shape {(*shape, 3)}")
            pos, pos_wp = out, wp.from_torch(out, dtype=wp.vec3)
            if pos_wp.device != q_wp.device:
                raise ValueError(f"out is on {pos_wp.device} but q is on {q_wp.device}")
            squeeze = False
        else:
            pos, pos_wp = self._empty(q_wp, shape, torch_in)
        if not normals:
            launch_skin_points(link, local, body_q, pos_wp)
            return self._out(pos, squeeze)
        nrm, nrm_wp = self._empty(q_wp, shape, torch_in)
        launch_skin_points(link, local, body_q, pos_wp, local_n, nrm_wp)
        return self._out(pos, squeeze), self._out(nrm, squeeze)

    def torch_fk(self, device: Any = "cpu", dtype: Any = None):
        """The skin's FK as a differentiable torch module (``mgwarp.model.fk.TorchSkinFK``) on ``device``:
        ``q (B, dof) -> M (B, n_points, 3)`` [m], the chain of the Warp kernel repeated in torch (for losses
        through the FK; the Warp kernel stays the FK of the project). ``dtype``: torch float type (float32)."""
        import torch

        from .model.fk import TorchSkinFK

        skin = self._require_skin()
        m = self.robot.model("cpu")
        root = self.robot.arrays("cpu").root_transform
        q_index, q_scale, q_offset = self.robot.joint_coordinate_map()
        fk = TorchSkinFK(
            joint_order=self.robot.joint_order,
            joint_type=m.joint_type.numpy(),
            joint_parent=m.joint_parent.numpy(),
            joint_child=m.joint_child.numpy(),
            joint_q_start=q_index,
            joint_qd_start=m.joint_qd_start.numpy()[: m.joint_count],
            joint_X_p=m.joint_X_p.numpy(),
            joint_X_c=m.joint_X_c.numpy(),
            joint_axis=m.joint_axis.numpy(),
            point_link=skin.link,
            point_local=skin.local_position,
            root_transform=np.array(list(root), dtype=np.float64),
            dtype=dtype or torch.float32,
            joint_q_scale=q_scale,
            joint_q_offset=q_offset,
        )
        return fk.to(device)

    def jacobians(self, q: Array, points: Array | None = None) -> tuple[Array, Array]:
        """Positions ``(B, K, 3)`` and position Jacobians ``(B, K, 3, dof)`` of the selected MPs.

        Args:
            q: Joint coordinates ``(B, dof)`` or ``(dof,)``.
            points: Indices of the MPs to differentiate (default: all).
        """
        skin = self._require_skin()
        q_wp, torch_in, squeeze = self._q_to_warp(q)
        body_q = self._bodies(q_wp)
        idx = np.arange(skin.n_points) if points is None else np.asarray(points, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= skin.n_points):
            raise ValueError(f"point indices must lie in [0, {skin.n_points}), got {idx.min()}..{idx.max()}")
        dev = q_wp.device
        sel_link = wp.array(skin.link[idx], dtype=int, device=dev)
        sel_local = wp.array(skin.local_position[idx], dtype=wp.vec3, device=dev)
        B, K, n = q_wp.shape[0], len(idx), self.robot.dof_count
        pos, pos_wp = self._empty(q_wp, (B, K), torch_in)
        jac, jac_wp = self._empty(q_wp, (B, K, 3, n), torch_in, dtype=wp.float32)
        a = self.robot.arrays(dev)
        launch_point_jacobians(
            a,
            sel_link,
            sel_local,
            body_q,
            pos_wp,
            jac_wp,
        )
        return self._out(pos, squeeze), self._out(jac, squeeze)
