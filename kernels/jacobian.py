"""Position Jacobians of skin material points (MPs) with respect to the joint coordinates.

For a point p on body k, column d of J = dp/dq is ``axis_w x (p - anchor_w)`` for a revolute degree of freedom
and ``axis_w`` for a prismatic one, for every joint on the chain from body k to the root; other columns are 0.
The joint anchor and axis in world follow from the parent's transform, ``X_wp * X_pj``.
"""

from __future__ import annotations

import warp as wp

from .fk import JOINT_PRISMATIC, JOINT_REVOLUTE

wp.set_module_options({"enable_backward": False})

MAX_CHAIN_DOF = 32  # movable joints on one chain from a body to the root
vec_chain = wp.types.vector(length=MAX_CHAIN_DOF, dtype=wp.float32)
vec_chain_i = wp.types.vector(length=MAX_CHAIN_DOF, dtype=wp.int32)


@wp.func
def joint_world_frame(
    joint: int,
    b: int,
    joint_parent: wp.array[int],
    joint_X_p: wp.array[wp.transform],
    root_transform: wp.transform,
    body_q: wp.array2d[wp.transform],
) -> wp.transform:
    """World frame of ``joint`` in batch item ``b`` (anchor and axes before its motion): ``X_wp * X_pj``."""
    parent = joint_parent[joint]
    X_wp = root_transform
    if parent >= 0:
        X_wp = body_q[b, parent]
    return X_wp * joint_X_p[joint]


@wp.struct
class ChainAxes:
    """Movable joints on the chain from a body to the root: world axis ``a`` (ax, ay, az), ``g`` (gx, gy, gz) and
    ``revolute`` (1 or 0) such that a point p on the body has Jacobian column ``revolute * a × (p - c) + g`` for
    ``dof[k]``, c the body origin (revolute: ``g = a × (c - anchor)``; prismatic: ``g = a``)."""

    ax: vec_chain
    ay: vec_chain
    az: vec_chain
    gx: vec_chain
    gy: vec_chain
    gz: vec_chain
    revolute: vec_chain
    dof: vec_chain_i
    n: int


@wp.func
def body_chain_axes(
    body: int,
    c: wp.vec3,
    b: int,
    body_joint: wp.array[int],
    joint_type: wp.array[int],
    joint_parent: wp.array[int],
    joint_qd_start: wp.array[int],
    joint_X_p: wp.array[wp.transform],
    joint_axis: wp.array[wp.vec3],
    root_transform: wp.transform,
    body_q: wp.array2d[wp.transform],
) -> ChainAxes:
    """The :class:`ChainAxes` of ``body`` (origin ``c`` [m]) in batch item ``b``."""
    out = ChainAxes()
    out.n = 0
    joint = body_joint[body]
    while joint >= 0:
        jt = joint_type[joint]
        if (jt == JOINT_REVOLUTE or jt == JOINT_PRISMATIC) and out.n < MAX_CHAIN_DOF:
            X_wj = joint_world_frame(joint, b, joint_parent, joint_X_p, root_transform, body_q)
            a = wp.transform_vector(X_wj, joint_axis[joint_qd_start[joint]])
            g = a
            rev = float(0.0)
            if jt == JOINT_REVOLUTE:
                g = wp.cross(a, c - wp.transform_get_translation(X_wj))
                rev = 1.0
            out.ax[out.n] = a[0]
            out.ay[out.n] = a[1]
            out.az[out.n] = a[2]
            out.gx[out.n] = g[0]
            out.gy[out.n] = g[1]
            out.gz[out.n] = g[2]
            out.revolute[out.n] = rev
            out.dof[out.n] = joint_qd_start[joint]
            out.n = out.n + 1
        parent = joint_parent[joint]
        joint = -1
        if parent >= 0:
            joint = body_joint[parent]
    return out


@wp.kernel
def eval_point_jacobians(
    body_joint: wp.array[int],  # (body_count,) joint whose child is the body, -1 for none
    joint_type: wp.array[int],
    joint_parent: wp.array[int],
    joint_qd_start: wp.array[int],
    joint_X_p: wp.array[wp.transform],
    joint_axis: wp.array[wp.vec3],
    root_transform: wp.transform,
    point_body: wp.array[int],  # (n_sel,) body of each selected MP
    point_local: wp.array[wp.vec3],  # (n_sel,) offset in the body frame [m]
    body_q: wp.array2d[wp.transform],  # (batch, body_count)
    # outputs
    point_world: wp.array2d[wp.vec3],  # (batch, n_sel) [m]
    jacobian: wp.array4d[float],  # (batch, n_sel, 3, joint_dof_count) [m/rad or m/m]
):
    b, i = wp.tid()
    body = point_body[i]
    p = wp.transform_point(body_q[b, body], point_local[i])
    point_world[b, i] = p
    for d in range(jacobian.shape[3]):
        for r in range(3):
            jacobian[b, i, r, d] = 0.0
    chain = body_chain_axes(  # about the point itself (c = p), g is its Jacobian column
        body, p, b, body_joint, joint_type, joint_parent, joint_qd_start, joint_X_p, joint_axis, root_transform, body_q
    )
    for k in range(chain.n):
        d = chain.dof[k]
        jacobian[b, i, 0, d] = chain.gx[k]
        jacobian[b, i, 1, d] = chain.gy[k]
        jacobian[b, i, 2, d] = chain.gz[k]


def launch_point_jacobians(
    body_joint: wp.array,
    joint_type: wp.array,
    joint_parent: wp.array,
    joint_qd_start: wp.array,
    joint_X_p: wp.array,
    joint_axis: wp.array,
    root_transform: wp.transform,
    point_body: wp.array,
    point_local: wp.array,
    body_q: wp.array,
    point_world: wp.array,
    jacobian: wp.array,
) -> None:
    """Positions ``(B, n_sel)`` and position Jacobians ``(B, n_sel, 3, n_dof)`` of the selected MPs."""
    wp.launch(
        eval_point_jacobians,
        dim=(body_q.shape[0], point_body.shape[0]),
        inputs=[
            body_joint,
            joint_type,
            joint_parent,
            joint_qd_start,
            joint_X_p,
            joint_axis,
            root_transform,
            point_body,
            point_local,
            body_q,
        ],
        outputs=[point_world, jacobian],
        device=body_q.device,
    )
