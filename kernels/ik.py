"""Batched damped-least-squares (DLS) inverse kinematics on skin material points.

One iteration for a batch of independent problems, each with position targets for a shared list of MPs:

1. ``accumulate_target_moments`` (dim ``(batch, n_targets)``): each target's weighted moments (of its MP's
   offset from the body origin and of its residual) added onto its body, 18 numbers per (problem, body).
2. ``accumulate_normal_equations`` (dim ``(batch, n_targeted_bodies)``): each body's Jacobian columns along its chain,
   once, and from the moments the exact sums of its MPs' terms added into ``JᵀWJ`` ``(batch, n_dof, n_dof)`` and
   ``JᵀWr`` ``(batch, n_dof)`` (no dense Jacobian is stored), plus the weighted squared error and the largest
   target distance of each problem. Many MPs of one problem thus share a few atomics per body instead of all
   adding into the same n_dof² entries (which serialised on a GPU: 0.21 ms per call for one env, BENCHMARKS.md).
3. ``solve_damped_step`` (dim ``batch``): keeps the best configuration seen, solves
   ``(JᵀWJ + (λ² + μ)I) Δq = JᵀWr + μ(q_rest − q)`` by Cholesky (μ ≥ 0 pulls towards a rest posture, away from
   joint limits and singular poses; μ = 0 is plain DLS), limits the step, and projects ``q + Δq`` onto the limits.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .jacobian import body_chain_axes

wp.set_module_options({"enable_backward": False})


# per-(problem, targeted body) moments, d = p - c (p: the MP in world, c: its body's origin), r = target - p:
# [Σw, Σw d (3), Σw d dᵀ (xx, xy, xz, yy, yz, zz), Σw r (3), Σw d × r (3), Σw |r|², max |r|]
MOMENT_COUNT = 18


@wp.kernel
def accumulate_target_moments(
    target_body: wp.array[int],  # (n_targets,) body of each targeted MP
    target_slot: wp.array[int],  # (n_targets,) index of that body in the targeted bodies
    target_local: wp.array[wp.vec3],  # (n_targets,) its offset in the body frame [m]
    target_position: wp.array2d[wp.vec3],  # (batch, n_targets) wanted world positions [m]
    target_weight: wp.array2d[float],  # (batch, n_targets) weights (0 disables a target)
    body_q: wp.array2d[wp.transform],  # (batch, body_count) at the current q
    # output (accumulated: zero it first)
    moments: wp.array3d[float],  # (batch, n_targeted_bodies, MOMENT_COUNT)
):
    b, k = wp.tid()
    w = target_weight[b, k]
    if w <= 0.0:
        return
    body, slot = target_body[k], target_slot[k]
    X = body_q[b, body]
    d = wp.transform_vector(X, target_local[k])  # p - c [m]
    r = target_position[b, k] - (wp.transform_get_translation(X) + d)
    dr = wp.cross(d, r)
    wp.atomic_add(moments, b, slot, 0, w)
    for i in range(3):
        wp.atomic_add(moments, b, slot, 1 + i, w * d[i])
        wp.atomic_add(moments, b, slot, 10 + i, w * r[i])
        wp.atomic_add(moments, b, slot, 13 + i, w * dr[i])
    wp.atomic_add(moments, b, slot, 4, w * d[0] * d[0])
    wp.atomic_add(moments, b, slot, 5, w * d[0] * d[1])
    wp.atomic_add(moments, b, slot, 6, w * d[0] * d[2])
    wp.atomic_add(moments, b, slot, 7, w * d[1] * d[1])
    wp.atomic_add(moments, b, slot, 8, w * d[1] * d[2])
    wp.atomic_add(moments, b, slot, 9, w * d[2] * d[2])
    wp.atomic_add(moments, b, slot, 16, w * wp.dot(r, r))
    wp.atomic_max(moments, b, slot, 17, wp.length(r))


@wp.kernel
def accumulate_normal_equations(
    body_joint: wp.array[int],
    joint_type: wp.array[int],
    joint_parent: wp.array[int],
    joint_qd_start: wp.array[int],
    joint_X_p: wp.array[wp.transform],
    joint_axis: wp.array[wp.vec3],
    root_transform: wp.transform,
    body_q: wp.array2d[wp.transform],  # (batch, body_count)
    targeted_body: wp.array[int],  # (n_targeted_bodies,) the bodies with targets
    moments: wp.array3d[float],  # (batch, n_targeted_bodies, MOMENT_COUNT) from accumulate_target_moments
    # outputs (accumulated: zero them first)
    jtj: wp.array3d[float],  # (batch, n_dof, n_dof)
    jtr: wp.array2d[float],  # (batch, n_dof)
    error_sq: wp.array[float],  # (batch,) sum of w * |target - p|^2 [m^2]
    error_max: wp.array[float],  # (batch,) max |target - p| over targets with w > 0 [m]
):
    """One body's targets at once. A column of an MP's Jacobian is ``s a × d + g`` (revolute: s = 1,
    ``g = a × (c - o)``; prismatic: s = 0, ``g = a``; a the world axis, o the anchor), so the sums over the
    body's MPs of ``w colᵢ·colⱼ`` and ``w colᵢ·r`` follow from the moments exactly:
    ``sᵢsⱼ((aᵢ·aⱼ) tr S₂ - aᵢ·S₂aⱼ) + sᵢ gⱼ·(aᵢ × S₁) + sⱼ gᵢ·(aⱼ × S₁) + S₀ gᵢ·gⱼ`` and ``sᵢ aᵢ·R₁ + gᵢ·R₀``."""
    b, slot = wp.tid()
    body = targeted_body[slot]
    s0 = moments[b, slot, 0]
    if s0 <= 0.0:
        return
    s1 = wp.vec3(moments[b, slot, 1], moments[b, slot, 2], moments[b, slot, 3])
    xy, xz, yz = moments[b, slot, 5], moments[b, slot, 6], moments[b, slot, 8]
    s2 = wp.mat33(moments[b, slot, 4], xy, xz, xy, moments[b, slot, 7], yz, xz, yz, moments[b, slot, 9])
    r0 = wp.vec3(moments[b, slot, 10], moments[b, slot, 11], moments[b, slot, 12])
    r1 = wp.vec3(moments[b, slot, 13], moments[b, slot, 14], moments[b, slot, 15])
    wp.atomic_add(error_sq, b, moments[b, slot, 16])
    wp.atomic_max(error_max, b, moments[b, slot, 17])
    trace = s2[0, 0] + s2[1, 1] + s2[2, 2]
    c = wp.transform_get_translation(body_q[b, body])
    chain = body_chain_axes(
        body, c, b, body_joint, joint_type, joint_parent, joint_qd_start, joint_X_p, joint_axis, root_transform, body_q
    )
    for i in range(chain.n):
        ai = wp.vec3(chain.ax[i], chain.ay[i], chain.az[i])
        gi = wp.vec3(chain.gx[i], chain.gy[i], chain.gz[i])
        si = chain.revolute[i]
        di = chain.dof[i]
        wp.atomic_add(jtr, b, di, si * wp.dot(ai, r1) + wp.dot(gi, r0))
        # entry (i, j) = sⱼ aⱼ·pᵢ + gⱼ·hᵢ (S₂ symmetric, triple products rearranged), for j >= i
        pi = si * (trace * ai - s2 * ai) + wp.cross(s1, gi)
        hi = si * wp.cross(ai, s1) + s0 * gi
        for j in range(i, chain.n):
            aj = wp.vec3(chain.ax[j], chain.ay[j], chain.az[j])
            gj = wp.vec3(chain.gx[j], chain.gy[j], chain.gz[j])
            value = chain.revolute[j] * wp.dot(aj, pi) + wp.dot(gj, hi)
            wp.atomic_add(jtj, b, di, chain.dof[j], value)
            if j != i:
                wp.atomic_add(jtj, b, chain.dof[j], di, value)


@wp.kernel
def solve_damped_step(
    joint_lower: wp.array[float],  # (n_dof,) [rad or m]
    joint_upper: wp.array[float],
    damping: float,  # λ [m]: adds λ² to the diagonal
    rest_weight: float,  # μ [m²/rad²]: pull towards rest_q (0: none)
    max_step: float,  # largest |Δq_i| per iteration [rad or m]
    tolerance: float,  # converged when every target is closer than this [m]
    jtj: wp.array3d[float],
    jtr: wp.array2d[float],
    error_sq: wp.array[float],
    error_max: wp.array[float],
    active: wp.array[int],  # (batch,) 0 freezes a problem (e.g. converged), 1 iterates
    rest_q: wp.array2d[float],  # (batch, n_dof) rest posture
    # in/out
    q: wp.array2d[float],  # (batch, n_dof)
    best_q: wp.array2d[float],  # (batch, n_dof) configuration with the lowest error_sq so far
    best_error_sq: wp.array[float],  # (batch,)
    best_error_max: wp.array[float],  # (batch,)
    chol: wp.array3d[float],  # (batch, n_dof, n_dof) scratch
    step: wp.array2d[float],  # (batch, n_dof) scratch
    converged: wp.array[int],  # (batch,)
):
    b = wp.tid()
    n = q.shape[1]
    if error_sq[b] < best_error_sq[b]:
        best_error_sq[b] = error_sq[b]
        best_error_max[b] = error_max[b]
        for i in range(n):
            best_q[b, i] = q[b, i]
    if error_max[b] < tolerance:
        converged[b] = 1
    if active[b] == 0 or converged[b] == 1:
        return

    # Cholesky of A = JᵀWJ + λ²I (lower triangle into chol)
    lam2 = damping * damping + rest_weight
    for j in range(n):
        s = jtj[b, j, j] + lam2
        for k in range(j):
            s -= chol[b, j, k] * chol[b, j, k]
        d = wp.sqrt(wp.max(s, 1.0e-12))
        chol[b, j, j] = d
        for i in range(j + 1, n):
            t = jtj[b, i, j]
            for k in range(j):
                t -= chol[b, i, k] * chol[b, j, k]
            chol[b, i, j] = t / d
    # forward then backward substitution: L y = JᵀWr, Lᵀ x = y
    for i in range(n):
        t = jtr[b, i] + rest_weight * (rest_q[b, i] - q[b, i])
        for k in range(i):
            t -= chol[b, i, k] * step[b, k]
        step[b, i] = t / chol[b, i, i]
    for ii in range(n):
        i = n - 1 - ii
        t = step[b, i]
        for k in range(i + 1, n):
            t -= chol[b, k, i] * step[b, k]
        step[b, i] = t / chol[b, i, i]
    # limit the step, then project onto the joint limits
    largest = float(0.0)
    for i in range(n):
        largest = wp.max(largest, wp.abs(step[b, i]))
    scale = float(1.0)
    if largest > max_step:
        scale = max_step / largest
    for i in range(n):
        q[b, i] = wp.clamp(q[b, i] + scale * step[b, i], joint_lower[i], joint_upper[i])


def launch_accumulate(
    arrays,
    target_body: wp.array,
    target_slot: wp.array,
    targeted_body: wp.array,
    target_local: wp.array,
    target_position: wp.array,
    target_weight: wp.array,
    body_q: wp.array,
    moments: wp.array,
    jtj: wp.array,
    jtr: wp.array,
    error_sq: wp.array,
    error_max: wp.array,
) -> None:
    """Zero the accumulators, gather every target's moments on its body, then add each targeted body's block into
    the normal equations. ``targeted_body`` ``(n_b,)``: the distinct bodies of the targets, ``target_slot``
    ``(n_targets,)``: each target's index into it (:func:`targeted_bodies`), ``moments``: ``(batch, n_b,
    MOMENT_COUNT)`` scratch; ``arrays``: ``RobotArrays``-like."""
    for a in (moments, jtj, jtr, error_sq, error_max):
        a.zero_()
    device = body_q.device
    wp.launch(
        accumulate_target_moments,
        dim=target_position.shape,
        inputs=[target_body, target_slot, target_local, target_position, target_weight, body_q],
        outputs=[moments],
        device=device,
    )
    wp.launch(
        accumulate_normal_equations,
        dim=(body_q.shape[0], targeted_body.shape[0]),
        inputs=[
            arrays.body_joint,
            arrays.joint_type,
            arrays.joint_parent,
            arrays.joint_qd_start,
            arrays.joint_X_p,
            arrays.joint_axis,
            arrays.root_transform,
            body_q,
            targeted_body,
            moments,
        ],
        outputs=[jtj, jtr, error_sq, error_max],
        device=device,
    )


def targeted_bodies(target_body) -> tuple[np.ndarray, np.ndarray]:
    """The distinct bodies of ``target_body`` ``(n_targets,)`` in first-seen order, and each target's index into
    them: the ``targeted_body`` and ``target_slot`` of :func:`launch_accumulate`."""
    target_body = np.asarray(target_body, dtype=np.int64).reshape(-1)
    bodies, first, slot = np.unique(target_body, return_index=True, return_inverse=True)
    order = np.argsort(first)  # first-seen order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return bodies[order].astype(np.int32), rank[slot].astype(np.int32)


def launch_solve(
    joint_lower: wp.array,
    joint_upper: wp.array,
    damping: float,
    rest_weight: float,
    max_step: float,
    tolerance: float,
    jtj: wp.array,
    jtr: wp.array,
    error_sq: wp.array,
    error_max: wp.array,
    active: wp.array,
    rest_q: wp.array,
    q: wp.array,
    best_q: wp.array,
    best_error_sq: wp.array,
    best_error_max: wp.array,
    chol: wp.array,
    step: wp.array,
    converged: wp.array,
) -> None:
    """One damped step per problem (in place on ``q``), tracking the best configuration."""
    wp.launch(
        solve_damped_step,
        dim=q.shape[0],
        inputs=[
            joint_lower,
            joint_upper,
            damping,
            rest_weight,
            max_step,
            tolerance,
            jtj,
            jtr,
            error_sq,
            error_max,
            active,
            rest_q,
        ],
        outputs=[q, best_q, best_error_sq, best_error_max, chol, step, converged],
        device=q.device,
    )
