"""Position Jacobians of skin material points (MPs) with respect to the joint coordinates.

For a point p on body k, the column of a joint (a *motion*: every movable joint, mimic joints included) is
``axis_w x (p - anchor_w)`` for a revolute joint and ``axis_w`` for a prismatic one, for every joint on the chain from
body k to the root, 0 for the others. Column d of J = dp/dq is the sum of the columns of the motions q[d] drives
(its own joint, and each mimic joint following it times its multiplier: the chain rule). The joint anchor and axis
in world follow from the parent's transform, ``X_wp * X_pj``.
"""

from __future__ import annotations

import warp as wp

from .fk import JOINT_REVOLUTE

wp.set_module_options({"enable_backward": False})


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


@wp.func
def dof_world_axis(
    dof: int,
    b: int,
    dof_joint: wp.array[int],
    joint_parent: wp.array[int],
    joint_X_p: wp.array[wp.transform],
    joint_axis: wp.array[wp.vec3],
    root_transform: wp.transform,
    body_q: wp.array2d[wp.transform],
):
    """World axis ``a`` and anchor ``o`` [m] of ``dof`` (a motion: Newton's dof index, into ``joint_axis``) in batch
    item ``b``; ``dof_joint`` maps it to its joint."""
    X_wj = joint_world_frame(dof_joint[dof], b, joint_parent, joint_X_p, root_transform, body_q)
    return wp.transform_vector(X_wj, joint_axis[dof]), wp.transform_get_translation(X_wj)


@wp.func
def dof_column(a: wp.vec3, o: wp.vec3, revolute: float, p: wp.vec3) -> wp.vec3:
    """Jacobian column of point ``p`` for a dof of world axis ``a`` and anchor ``o``: ``a × (p - o)``
    (revolute = 1) or ``a`` (revolute = 0, prismatic)."""
    return revolute * wp.cross(a, p - o) + (1.0 - revolute) * a


@wp.func
def dof_is_revolute(dof: int, dof_joint: wp.array[int], joint_type: wp.array[int]) -> float:
    """1.0 for a revolute dof, 0.0 for a prismatic one."""
    revolute = float(0.0)
    if joint_type[dof_joint[dof]] == JOINT_REVOLUTE:
        revolute = 1.0
    return revolute


@wp.kernel
def eval_point_jacobians(
    motion_joint: wp.array[int],  # (n_motion,) the joint of each motion (movable joint, Newton's dof order)
    motion_dof: wp.array[int],  # (n_motion,) the column of q driving it
    motion_scale: wp.array[float],  # (n_motion,) d(joint coordinate) / d(q[motion_dof])
    body_motion_mask: wp.array2d[int],  # (body_count, n_motion) 1 where the motion's joint carries the body
    joint_type: wp.array[int],
    joint_parent: wp.array[int],
    joint_X_p: wp.array[wp.transform],
    joint_axis: wp.array[wp.vec3],
    root_transform: wp.transform,
    point_body: wp.array[int],  # (n_sel,) body of each selected MP
    point_local: wp.array[wp.vec3],  # (n_sel,) offset in the body frame [m]
    body_q: wp.array2d[wp.transform],  # (batch, body_count)
    # outputs
    point_world: wp.array2d[wp.vec3],  # (batch, n_sel) [m]
    jacobian: wp.array4d[float],  # (batch, n_sel, 3, n_dof) [m/rad or m/m]
):
    b, i = wp.tid()
    body = point_body[i]
    p = wp.transform_point(body_q[b, body], point_local[i])
    point_world[b, i] = p
    for d in range(jacobian.shape[3]):
        jacobian[b, i, 0, d] = 0.0
        jacobian[b, i, 1, d] = 0.0
        jacobian[b, i, 2, d] = 0.0
    for m in range(motion_joint.shape[0]):
        if body_motion_mask[body, m] != 0:
            a, o = dof_world_axis(m, b, motion_joint, joint_parent, joint_X_p, joint_axis, root_transform, body_q)
            column = motion_scale[m] * dof_column(a, o, dof_is_revolute(m, motion_joint, joint_type), p)
            d = motion_dof[m]
            jacobian[b, i, 0, d] += column[0]
            jacobian[b, i, 1, d] += column[1]
            jacobian[b, i, 2, d] += column[2]


def launch_point_jacobians(
    arrays,
    point_body: wp.array,
    point_local: wp.array,
    body_q: wp.array,
    point_world: wp.array,
    jacobian: wp.array,
) -> None:
    """Positions ``(B, n_sel)`` and position Jacobians ``(B, n_sel, 3, n_dof)`` of the selected MPs.

    ``arrays``: the robot's ``RobotArrays`` (``Robot.arrays``). One thread per (item, MP), looping over the motions:
    the columns of the joints that carry the MP's body (``body_motion_mask``) from their world axes, added into the
    column of the dof driving each (times a mimic joint's multiplier), the rest 0."""
    a = arrays
    wp.launch(
        eval_point_jacobians,
        dim=(body_q.shape[0], point_body.shape[0]),
        inputs=[
            a.motion_joint,
            a.motion_dof,
            a.motion_scale,
            a.body_motion_mask,
            a.joint_type,
            a.joint_parent,
            a.joint_X_p,
            a.joint_axis,
            a.root_transform,
            point_body,
            point_local,
            body_q,
        ],
        outputs=[point_world, jacobian],
        device=body_q.device,
    )
