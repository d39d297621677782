"""Batched forward kinematics: body transforms of an articulation, and skin material-point (MP) positions.

Joints are read from a Newton model's flat joint arrays. Supported joint types: revolute, prismatic, fixed.
Every launch is batched first: ``joint_q`` is ``(batch, dof_count)`` and outputs are ``(batch, ...)``. A joint's
coordinate is ``joint_q_scale[j] * joint_q[b, joint_q_index[j]] + joint_q_offset[j]``: scale 1 and offset 0 for an
independent joint, the mimic rule (multiplier, offset, the leader's column) for a mimic joint.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

JOINT_PRISMATIC = wp.constant(0)
JOINT_REVOLUTE = wp.constant(1)
JOINT_FIXED = wp.constant(3)


@wp.func
def joint_motion_transform(joint_type: int, axis: wp.vec3, q: float) -> wp.transform:
    """Transform across one joint for coordinate ``q`` [rad or m] about/along ``axis`` (joint frame)."""
    if joint_type == JOINT_REVOLUTE:
        return wp.transform(wp.vec3(0.0), wp.quat_from_axis_angle(axis, q))
    if joint_type == JOINT_PRISMATIC:
        return wp.transform(axis * q, wp.quat_identity())
    return wp.transform_identity()


@wp.func
def chain_body_transforms(
    joint_order: wp.array[int],
    joint_type: wp.array[int],
    joint_parent: wp.array[int],
    joint_child: wp.array[int],
    joint_q_index: wp.array[int],
    joint_q_scale: wp.array[float],
    joint_q_offset: wp.array[float],
    joint_qd_start: wp.array[int],
    joint_X_p: wp.array[wp.transform],
    joint_X_c: wp.array[wp.transform],
    joint_axis: wp.array[wp.vec3],
    root_transform: wp.transform,
    joint_q: wp.array2d[float],
    q_row: int,  # row of joint_q to read
    body_q: wp.array2d[wp.transform],
    body_row: int,  # row of body_q to write
):
    """Body world transforms of one configuration, joint after joint (parents first)."""
    for k in range(joint_order.shape[0]):
        j = joint_order[k]
        jt = joint_type[j]
        q = 0.0
        axis = wp.vec3(0.0)
        if jt == JOINT_REVOLUTE or jt == JOINT_PRISMATIC:
            q = joint_q_scale[j] * joint_q[q_row, joint_q_index[j]] + joint_q_offset[j]
            axis = joint_axis[joint_qd_start[j]]
        parent = joint_parent[j]
        X_wp = root_transform
        if parent >= 0:
            X_wp = body_q[body_row, parent]
        X_wj = X_wp * joint_X_p[j] * joint_motion_transform(jt, axis, q)
        body_q[body_row, joint_child[j]] = X_wj * wp.transform_inverse(joint_X_c[j])


@wp.kernel
def eval_batched_body_transforms(
    joint_order: wp.array[int],  # (joint_count,) parents before children
    joint_type: wp.array[int],
    joint_parent: wp.array[int],  # parent body, -1 = world
    joint_child: wp.array[int],
    joint_q_index: wp.array[int],  # (joint_count,) the column of joint_q driving each joint
    joint_q_scale: wp.array[float],  # (joint_count,) 1, or a mimic joint's multiplier
    joint_q_offset: wp.array[float],  # (joint_count,) 0, or a mimic joint's offset [rad or m]
    joint_qd_start: wp.array[int],
    joint_X_p: wp.array[wp.transform],
    joint_X_c: wp.array[wp.transform],
    joint_axis: wp.array[wp.vec3],  # (joint_dof_count,)
    root_transform: wp.transform,  # world pose of the articulation root frame
    joint_q: wp.array2d[float],  # (batch, dof_count)
    # outputs
    body_q: wp.array2d[wp.transform],  # (batch, body_count)
):
    b = wp.tid()
    chain_body_transforms(
        joint_order,
        joint_type,
        joint_parent,
        joint_child,
        joint_q_index,
        joint_q_scale,
        joint_q_offset,
        joint_qd_start,
        joint_X_p,
        joint_X_c,
        joint_axis,
        root_transform,
        joint_q,
        b,
        body_q,
        b,
    )


def launch_body_transforms(
    joint_order: wp.array,
    joint_type: wp.array,
    joint_parent: wp.array,
    joint_child: wp.array,
    joint_q_index: wp.array,
    joint_q_scale: wp.array,
    joint_q_offset: wp.array,
    joint_qd_start: wp.array,
    joint_X_p: wp.array,
    joint_X_c: wp.array,
    joint_axis: wp.array,
    root_transform: wp.transform,
    joint_q: wp.array,
    body_q: wp.array,
) -> None:
    """Body world transforms for a batch of joint configurations: ``joint_q (B, n_dof) -> body_q (B, n_body)``."""
    wp.launch(
        eval_batched_body_transforms,
        dim=joint_q.shape[0],
        inputs=[
            joint_order,
            joint_type,
            joint_parent,
            joint_child,
            joint_q_index,
            joint_q_scale,
            joint_q_offset,
            joint_qd_start,
            joint_X_p,
            joint_X_c,
            joint_axis,
            root_transform,
            joint_q,
        ],
        outputs=[body_q],
        device=joint_q.device,
    )


@wp.func
def item_and_point(t: int, n: int, inv_n: float):
    """Batch item ``b`` and MP ``i`` of the flat index ``t = b * n + i``: a float-reciprocal guess, corrected
    exactly, in 32-bit arithmetic (no 64-bit division and remainder, which a two-dimensional launch spends on
    unravelling its index)."""
    b = int(float(t) * inv_n)
    i = t - b * n
    while i < 0:
        b -= 1
        i += n
    while i >= n:
        b += 1
        i -= n
    return b, i


@wp.kernel
def eval_skin_points(
    point_body: wp.array[int],  # (n_points,)
    point_local: wp.array[wp.vec3],  # (n_points,) offset in the body frame [m]
    body_q: wp.array2d[wp.transform],  # (batch, body_count)
    # outputs
    point_world: wp.array2d[wp.vec3],  # (batch, n_points) [m]
):
    """Two-dimensional launch ``(batch, n_points)`` (the CPU layout)."""
    b, i = wp.tid()
    point_world[b, i] = wp.transform_point(body_q[b, point_body[i]], point_local[i])


@wp.kernel
def eval_skin_points_flat(
    point_body: wp.array[int],  # (n_points,)
    point_local: wp.array[wp.vec3],  # (n_points,) offset in the body frame [m]
    body_q: wp.array2d[wp.transform],  # (batch, body_count)
    inv_points: float,  # 1 / n_points
    # outputs
    point_world: wp.array2d[wp.vec3],  # (batch, n_points) [m]
):
    """One-dimensional launch ``batch * n_points`` (the CUDA layout)."""
    b, i = item_and_point(wp.tid(), point_body.shape[0], inv_points)
    point_world[b, i] = wp.transform_point(body_q[b, point_body[i]], point_local[i])


@wp.kernel
def eval_skin_points_normals(
    point_body: wp.array[int],
    point_local: wp.array[wp.vec3],
    point_local_normal: wp.array[wp.vec3],  # (n_points,) unit outward normal in the body frame
    body_q: wp.array2d[wp.transform],
    inv_points: float,
    # outputs
    point_world: wp.array2d[wp.vec3],  # (batch, n_points) [m]
    normal_world: wp.array2d[wp.vec3],  # (batch, n_points)
):
    b, i = item_and_point(wp.tid(), point_body.shape[0], inv_points)
    X = body_q[b, point_body[i]]
    point_world[b, i] = wp.transform_point(X, point_local[i])
    normal_world[b, i] = wp.transform_vector(X, point_local_normal[i])


def launch_skin_points(
    point_body: wp.array,
    point_local: wp.array,
    body_q: wp.array,
    point_world: wp.array,
    point_local_normal: wp.array | None = None,
    normal_world: wp.array | None = None,
) -> None:
    """World positions (and normals, when both normal arrays are given) of every MP for every batch item.

    One thread per MP and batch item: on CUDA a one-dimensional launch of ``batch * n_points`` threads (fewer than
    2³¹) over flat array views (:func:`item_and_point`), on the CPU the two-dimensional launch ``(batch, n_points)``
    for positions alone. BENCHMARKS.md compares the layouts."""
    batch, n = body_q.shape[0], point_body.shape[0]
    if batch * n == 0:
        return
    if batch * n >= 2**31:
        raise ValueError(f"batch * n_points = {batch} * {n} exceeds the 2^31 threads of one launch; split the batch")
    device = body_q.device
    if normal_world is None and not device.is_cuda:
        wp.launch(
            eval_skin_points,
            dim=(batch, n),
            inputs=[point_body, point_local, body_q],
            outputs=[point_world],
            device=device,
        )
    elif normal_world is None:
        wp.launch(
            eval_skin_points_flat,
            dim=batch * n,
            inputs=[point_body, point_local, body_q, 1.0 / n],
            outputs=[point_world],
            device=device,
        )
    else:
        wp.launch(
            eval_skin_points_normals,
            dim=batch * n,
            inputs=[point_body, point_local, point_local_normal, body_q, 1.0 / n],
            outputs=[point_world, normal_world],
            device=device,
        )


# training pairs ---------------------------------------------------------------------------------------------------
@wp.kernel
def eval_pair_body_transforms(
    joint_order: wp.array[int],
    joint_type: wp.array[int],
    joint_parent: wp.array[int],
    joint_child: wp.array[int],
    joint_q_index: wp.array[int],  # (joint_count,) the column of joint_q driving each joint
    joint_q_scale: wp.array[float],  # (joint_count,) 1, or a mimic joint's multiplier
    joint_q_offset: wp.array[float],  # (joint_count,) 0, or a mimic joint's offset [rad or m]
    joint_qd_start: wp.array[int],
    joint_X_p: wp.array[wp.transform],
    joint_X_c: wp.array[wp.transform],
    joint_axis: wp.array[wp.vec3],
    root_transform: wp.transform,
    states: wp.array2d[float],  # (n_states, dof_count)
    pairs: wp.array2d[wp.int64],  # (B, 2) state indices (start, goal)
    # outputs
    q0: wp.array2d[float],  # (B, dof_count) start configuration
    dq: wp.array2d[float],  # (B, dof_count) goal - start
    body_q: wp.array2d[wp.transform],  # (2 B, body_count): starts, then goals
):
    """One thread per configuration: thread t < B the start of pair t (also writing q0 and dq), B + t its goal."""
    t = wp.tid()
    n_pairs = pairs.shape[0]
    b = t
    side = 0
    if t >= n_pairs:
        b = t - n_pairs
        side = 1
    row = int(pairs[b, side])
    chain_body_transforms(
        joint_order,
        joint_type,
        joint_parent,
        joint_child,
        joint_q_index,
        joint_q_scale,
        joint_q_offset,
        joint_qd_start,
        joint_X_p,
        joint_X_c,
        joint_axis,
        root_transform,
        states,
        row,
        body_q,
        t,
    )
    if side == 0:
        goal = int(pairs[b, 1])
        for k in range(states.shape[1]):
            q0[b, k] = states[row, k]
            dq[b, k] = states[goal, k] - states[row, k]


@wp.kernel
def eval_pair_points(
    point_body: wp.array[int],  # (n_points,)
    point_local: wp.array[wp.vec3],  # (n_points,) [m]
    body_q: wp.array2d[wp.transform],  # (2 B, body_count): starts, then goals
    inv_points: float,  # 1 / n_points
    # outputs
    m0: wp.array2d[wp.vec3],  # (B, n_points) start morphology [m]
    dm: wp.array2d[wp.vec3],  # (B, n_points) goal - start morphology [m]
):
    b, i = item_and_point(wp.tid(), point_body.shape[0], inv_points)
    p0 = wp.transform_point(body_q[b, point_body[i]], point_local[i])
    pg = wp.transform_point(body_q[m0.shape[0] + b, point_body[i]], point_local[i])
    m0[b, i] = p0
    dm[b, i] = pg - p0


def launch_pair_batch(
    robot,
    point_body: wp.array,
    point_local: wp.array,
    states: wp.array,
    pairs: wp.array,
    body_q: wp.array,
    q0: wp.array,
    dq: wp.array,
    m0: wp.array,
    dm: wp.array,
) -> None:
    """A training batch from recorded states in two launches: ``q0``, ``dq = q_goal - q0`` ``(B, n_coord)`` and the
    morphologies ``m0``, ``dm = M_goal - M0`` ``(B, n_points)`` [m] of ``pairs (B, 2)`` (int64 state indices, start
    then goal) of ``states (n_states, n_coord)``. ``robot``: the ``RobotArrays`` of the device; ``body_q`` a
    ``(2 B, body_count)`` scratch array. The same numbers as FK and skin points of both configurations, then
    ``Mg - M0``."""
    n_pairs, n = pairs.shape[0], point_body.shape[0]
    if n_pairs == 0:
        return
    if n_pairs * n >= 2**31:
        raise ValueError(f"batch * n_points = {n_pairs} * {n} exceeds the 2^31 threads of one launch")
    device = states.device
    wp.launch(
        eval_pair_body_transforms,
        dim=2 * n_pairs,
        inputs=[
            robot.joint_order,
            robot.joint_type,
            robot.joint_parent,
            robot.joint_child,
            robot.joint_q_index,
            robot.joint_q_scale,
            robot.joint_q_offset,
            robot.joint_qd_start,
            robot.joint_X_p,
            robot.joint_X_c,
            robot.joint_axis,
            robot.root_transform,
            states,
            pairs,
        ],
        outputs=[q0, dq, body_q],
        device=device,
    )
    wp.launch(
        eval_pair_points,
        dim=n_pairs * n,
        inputs=[point_body, point_local, body_q, 1.0 / n],
        outputs=[m0, dm],
        device=device,
    )
