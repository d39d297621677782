"""Batched damped-least-squares (DLS) inverse kinematics on skin material points.

One iteration for a batch of independent problems, each with position targets for a list of points on the
robot's bodies (skin MPs or any point in a body frame), shared by every problem or one list per problem:

1. ``accumulate_target_moments`` (dim ``(batch, n_targets)``): each target's weighted moments (of its point's
   offset from the body origin and of its residual) added onto its body, 18 numbers per (problem, body).
2. ``eval_dof_world_axes`` (dim ``(batch, n_motion)``): each movable joint's world axis and anchor, once per
   iteration (mimic joints included: a dof's Jacobian column sums its joint's and its mimic joints').
3. ``assemble_normal_equations`` (dim ``(batch, n_dof (n_dof + 1) / 2)``): one entry of ``JᵀWJ``
   ``(batch, n_dof, n_dof)`` per thread (and ``JᵀWr`` ``(batch, n_dof)`` on the diagonal), summed over the targeted
   bodies from their moments (exact: no dense Jacobian is stored), plus the weighted squared error and the
   largest target distance of each problem.
4. ``solve_damped_step`` (dim ``batch``): keeps the best configuration seen, solves
   ``(JᵀWJ + (λ² + cE + μ)I) Δq = JᵀWr + μ(q_rest − q)`` by Cholesky, limits the step, and projects ``q + Δq``
   onto the limits. E = Σw|r|²: with c > 0 the damping is large far from the targets and fades near them, as in
   Sugihara's Levenberg-Marquardt IK; μ ≥ 0 pulls towards a rest posture, away from joint limits and singular
   poses (c = μ = 0 is plain DLS).
   With ``hold_pinned``, a dof already at a limit whose Δq points out of range is held there and Δq solved again
   for the other dofs (one active-set pass): otherwise its clamped-away Δq can dominate the step limit and stall
   the problem. With adaptive damping (Levenberg-Marquardt's rule), a step that does not lower ``Σw|r|²`` (the
   targets' and the clearance terms', from the next iteration's evaluation) is rejected: the next iteration
   starts again from the last accepted configuration with ``ν diag(JᵀWJ)`` added, ν x4 per rejection (/4 per
   acceptance), so q never gets worse.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .jacobian import dof_column, dof_is_revolute, dof_world_axis

wp.set_module_options({"enable_backward": False})


# per-(problem, targeted body) moments, d = p - c (p: the MP in world, c: its body's origin), r = target - p:
# [Σw, Σw d (3), Σw d dᵀ (xx, xy, xz, yy, yz, zz), Σw r (3), Σw d × r (3), Σw |r|², max |r|]
MOMENT_COUNT = 18


@wp.kernel
def accumulate_target_moments(
    target_body: wp.array2d[int],  # (1 or batch, n_targets) body of each targeted point (one row: shared)
    target_slot: wp.array2d[int],  # (1 or batch, n_targets) index of that body in the targeted bodies
    target_local: wp.array2d[wp.vec3],  # (1 or batch, n_targets) its offset in the body frame [m]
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
    row = wp.min(b, target_body.shape[0] - 1)
    body, slot = target_body[row, k], target_slot[row, k]
    X = body_q[b, body]
    d = wp.transform_vector(X, target_local[row, k])  # p - c [m]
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
def eval_dof_world_axes(
    motion_joint: wp.array[int],  # (n_motion,) every movable joint, Newton's dof order
    joint_parent: wp.array[int],
    joint_X_p: wp.array[wp.transform],
    joint_axis: wp.array[wp.vec3],
    root_transform: wp.transform,
    body_q: wp.array2d[wp.transform],  # (batch, body_count)
    # outputs
    dof_axis: wp.array2d[wp.vec3],  # (batch, n_motion) world axis a
    dof_anchor: wp.array2d[wp.vec3],  # (batch, n_motion) world anchor o [m]
):
    b, m = wp.tid()
    a, o = dof_world_axis(m, b, motion_joint, joint_parent, joint_X_p, joint_axis, root_transform, body_q)
    dof_axis[b, m] = a
    dof_anchor[b, m] = o


@wp.kernel
def assemble_normal_equations(
    motion_joint: wp.array[int],  # (n_motion,)
    motion_scale: wp.array[float],  # (n_motion,) 1, or a mimic joint's multiplier
    dof_motion_start: wp.array[int],  # (n_dof + 1,) the motions of dof d: dof_motion[start[d]:start[d + 1]]
    dof_motion: wp.array[int],  # (n_motion,)
    body_motion_mask: wp.array2d[int],  # (body_count, n_motion) 1 where the motion's joint carries the body
    dof_pair_row: wp.array[int],  # (n_pairs,) i of each upper-triangle entry (i <= j); pair 0 is (0, 0)
    dof_pair_col: wp.array[int],  # (n_pairs,) j
    joint_type: wp.array[int],
    dof_axis: wp.array2d[wp.vec3],  # (batch, n_motion) from eval_dof_world_axes
    dof_anchor: wp.array2d[wp.vec3],  # (batch, n_motion)
    body_q: wp.array2d[wp.transform],  # (batch, body_count)
    targeted_body: wp.array[int],  # (n_targeted_bodies,) the bodies with targets
    moments: wp.array3d[float],  # (batch, n_targeted_bodies, MOMENT_COUNT) from accumulate_target_moments
    # outputs (every entry written)
    jtj: wp.array3d[float],  # (batch, n_dof, n_dof)
    jtr: wp.array2d[float],  # (batch, n_dof)
    error_sq: wp.array[float],  # (batch,) sum of w * |target - p|^2 [m^2]
    error_max: wp.array[float],  # (batch,) max |target - p| over targets with w > 0 [m]
):
    """One entry pair ``(i, j)``, ``(j, i)`` of ``JᵀWJ`` per thread (and ``JᵀWr[i]`` where i = j), summed over
    the targeted bodies that both dofs carry. A column of an MP's Jacobian is ``s a × d + g`` (revolute: s = 1,
    ``g = a × (c - o)``; prismatic: s = 0, ``g = a``; a the world axis, o the anchor, c the body origin, d = p - c),
    so each body's sum of ``w colᵢ·colⱼ`` and ``w colᵢ·r`` follows from its moments exactly:
    ``sᵢsⱼ((aᵢ·aⱼ) tr S₂ - aᵢ·S₂aⱼ) + sᵢ gⱼ·(aᵢ × S₁) + sⱼ gᵢ·(aⱼ × S₁) + S₀ gᵢ·gⱼ`` and ``sᵢ aᵢ·R₁ + gᵢ·R₀``.
    A dof's column is the sum over the motions it drives (its joint, and its mimic joints times their multipliers),
    so the entry is the sum of these terms over the pairs of motions (one pair without mimic joints).
    No atomics: the outputs need no zeroing."""
    b, pair = wp.tid()
    i, j = dof_pair_row[pair], dof_pair_col[pair]
    value = float(0.0)
    rhs = float(0.0)
    err_sq = float(0.0)
    err_max = float(0.0)
    for slot in range(targeted_body.shape[0]):
        body = targeted_body[slot]
        s0 = moments[b, slot, 0]
        if s0 > 0.0:
            if pair == 0:
                err_sq += moments[b, slot, 16]
                err_max = wp.max(err_max, moments[b, slot, 17])
            c = wp.transform_get_translation(body_q[b, body])
            s1 = wp.vec3(moments[b, slot, 1], moments[b, slot, 2], moments[b, slot, 3])
            xx, xy, xz = moments[b, slot, 4], moments[b, slot, 5], moments[b, slot, 6]
            yy, yz, zz = moments[b, slot, 7], moments[b, slot, 8], moments[b, slot, 9]
            s2 = wp.mat33(xx, xy, xz, xy, yy, yz, xz, yz, zz)
            for ki in range(dof_motion_start[i], dof_motion_start[i + 1]):
                mi = dof_motion[ki]
                if body_motion_mask[body, mi] != 0:
                    ai, oi = dof_axis[b, mi], dof_anchor[b, mi]
                    si = dof_is_revolute(mi, motion_joint, joint_type)
                    gi = dof_column(ai, oi, si, c)
                    # entry = sⱼ aⱼ·pᵢ + gⱼ·hᵢ (S₂ symmetric, triple products rearranged)
                    pi = si * ((xx + yy + zz) * ai - s2 * ai) + wp.cross(s1, gi)
                    hi = si * wp.cross(ai, s1) + s0 * gi
                    for kj in range(dof_motion_start[j], dof_motion_start[j + 1]):
                        mj = dof_motion[kj]
                        if body_motion_mask[body, mj] != 0:
                            aj, oj = dof_axis[b, mj], dof_anchor[b, mj]
                            sj = dof_is_revolute(mj, motion_joint, joint_type)
                            gj = dof_column(aj, oj, sj, c)
                            w = motion_scale[mi] * motion_scale[mj]
                            value += w * (sj * wp.dot(aj, pi) + wp.dot(gj, hi))
                    if i == j:
                        r0 = wp.vec3(moments[b, slot, 10], moments[b, slot, 11], moments[b, slot, 12])
                        r1 = wp.vec3(moments[b, slot, 13], moments[b, slot, 14], moments[b, slot, 15])
                        rhs += motion_scale[mi] * (si * wp.dot(ai, r1) + wp.dot(gi, r0))
    jtj[b, i, j] = value
    jtj[b, j, i] = value
    if i == j:
        jtr[b, i] = rhs
    if pair == 0:
        error_sq[b] = err_sq
        error_max[b] = err_max


@wp.func
def damped_solve_free(
    b: int,
    lam2: float,
    rest_weight: float,
    jtj: wp.array3d[float],
    jtr: wp.array2d[float],
    rest_q: wp.array2d[float],
    q: wp.array2d[float],
    free: wp.array2d[float],
    chol: wp.array3d[float],
    step: wp.array2d[float],
    diag_scale: float,
):
    """``step[b]`` = Δq of ``(JᵀWJ + (σ - 1) diag(JᵀWJ) + (λ² + μ)I) Δq = JᵀWr + μ(q_rest − q)`` (σ =
    ``diag_scale``, 1: none) over the dofs with ``free`` 1; a dof with ``free`` 0 is held (its row and column
    replaced by the identity's, its Δq 0). Cholesky into ``chol``."""
    n = q.shape[1]
    for j in range(n):
        fj = free[b, j]
        s = (jtj[b, j, j] * diag_scale + lam2) * fj + (1.0 - fj)
        for k in range(j):
            s -= chol[b, j, k] * chol[b, j, k]
        d = wp.sqrt(wp.max(s, 1.0e-12))
        chol[b, j, j] = d
        for i in range(j + 1, n):
            t = jtj[b, i, j] * free[b, i] * fj
            for k in range(j):
                t -= chol[b, i, k] * chol[b, j, k]
            chol[b, i, j] = t / d
    # forward then backward substitution: L y = JᵀWr, Lᵀ x = y
    for i in range(n):
        t = (jtr[b, i] + rest_weight * (rest_q[b, i] - q[b, i])) * free[b, i]
        for k in range(i):
            t -= chol[b, i, k] * step[b, k]
        step[b, i] = t / chol[b, i, i]
    for ii in range(n):
        i = n - 1 - ii
        t = step[b, i]
        for k in range(i + 1, n):
            t -= chol[b, k, i] * step[b, k]
        step[b, i] = t / chol[b, i, i]


@wp.kernel
def solve_damped_step(
    joint_lower: wp.array[float],  # (n_dof,) [rad or m]
    joint_upper: wp.array[float],
    damping: float,  # λ [m]: adds λ² to the diagonal
    error_damping: float,  # c: adds c Σw|r|² to the diagonal as well (damping that fades as the error does)
    rest_weight: wp.array[float],  # (batch,) μ [m²/rad²] of each problem: pull towards rest_q (0: none)
    max_step: float,  # largest |Δq_i| per iteration [rad or m]
    tolerance: float,  # converged when every target is closer than this [m]
    hold_pinned: int,  # 1: a dof at a limit whose Δq points out of range is held and the others re-solved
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
    free: wp.array2d[float],  # (batch, n_dof) scratch: 1 free, 0 held at its limit
    converged: wp.array[int],  # (batch,)
    adaptive: int,  # 1: a step must lower error_sq, else it is tried again from base_q, more damped
    base_q: wp.array2d[float],  # (batch, n_dof) the last accepted configuration (adaptive)
    base_error_sq: wp.array[float],  # (batch,) its error_sq (inf: none yet, the next q is accepted)
    base_jtj: wp.array3d[float],  # (batch, n_dof, n_dof) its normal equations
    base_jtr: wp.array2d[float],  # (batch, n_dof)
    nu: wp.array[float],  # (batch,) Marquardt's ν: ν diag(JᵀWJ) added; x4 (at least 1e-3) on a rejection, /4 after
):
    b = wp.tid()
    n = q.shape[1]
    if error_sq[b] < best_error_sq[b]:
        best_error_sq[b] = error_sq[b]
        best_error_max[b] = error_max[b]
        for i in range(n):
            best_q[b, i] = q[b, i]
    sigma = float(1.0)
    rejected = int(0)
    if adaptive != 0:
        if error_sq[b] < base_error_sq[b]:  # accepted (the first finite q always): the next step starts here
            base_error_sq[b] = error_sq[b]
            for i in range(n):
                base_q[b, i] = q[b, i]
                base_jtr[b, i] = jtr[b, i]
                for j in range(n):
                    base_jtj[b, i, j] = jtj[b, i, j]
            nu[b] = 0.25 * nu[b]
            if nu[b] < 1.0e-3:
                nu[b] = 0.0
        else:  # rejected: back to base_q (where a frozen or converged problem ends), and a more damped step
            nu[b] = wp.max(4.0 * nu[b], 1.0e-3)
            for i in range(n):
                q[b, i] = base_q[b, i]
            if active[b] == 0 or converged[b] == 1:
                return
            rejected = 1
        sigma = 1.0 + nu[b]
    if error_max[b] < tolerance and rejected == 0:
        converged[b] = 1
    if active[b] == 0 or converged[b] == 1:
        return

    # the step from base_*: without adaptive damping they are jtj, jtr and error_sq (launch_solve passes them)
    mu = rest_weight[b]
    lam2 = damping * damping + mu
    if error_damping > 0.0:
        lam2 += error_damping * base_error_sq[b]
    for i in range(n):
        free[b, i] = 1.0
    damped_solve_free(b, lam2, mu, base_jtj, base_jtr, rest_q, q, free, chol, step, sigma)
    if hold_pinned != 0:
        # a dof pinned at a limit and pushed further out would only be clamped back, and with the step limit it
        # can shrink every other dof's step to nothing: hold it and solve for the others
        held = int(0)
        for i in range(n):
            if (q[b, i] <= joint_lower[i] and step[b, i] < 0.0) or (q[b, i] >= joint_upper[i] and step[b, i] > 0.0):
                free[b, i] = 0.0
                held += 1
        if held > 0:
            damped_solve_free(b, lam2, mu, base_jtj, base_jtr, rest_q, q, free, chol, step, sigma)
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
    dof_axis: wp.array,
    dof_anchor: wp.array,
    jtj: wp.array,
    jtr: wp.array,
    error_sq: wp.array,
    error_max: wp.array,
    extra: tuple[wp.array, wp.array, wp.array, wp.array, wp.array] | None = None,
) -> None:
    """Gather every target's moments on its body (``moments`` zeroed first) and every movable joint's world axis,
    then assemble the normal equations from them, one upper-triangle entry per thread. ``targeted_body`` ``(n_b,)``:
    the distinct bodies of the targets, ``target_body``, ``target_slot`` and ``target_local`` ``(1, n_targets)``
    (shared by every problem) or ``(batch, n_targets)`` (a point per problem): each target's body, its index
    into ``targeted_body`` (:func:`targeted_bodies`) and its offset in the body frame [m]; scratch: ``moments``
    ``(batch, n_b, MOMENT_COUNT)``, ``dof_axis`` and ``dof_anchor`` ``(batch, n_motion)`` ``wp.vec3`` (one per
    movable joint, mimic joints included); ``arrays``: ``RobotArrays``. ``extra``: a second set of targets
    ``(body, slot, local, position, weight)`` of the same layout (e.g. clearance push-out targets) accumulated
    into the same moments, so both enter one solve."""
    moments.zero_()
    device = body_q.device
    wp.launch(
        accumulate_target_moments,
        dim=target_position.shape,
        inputs=[target_body, target_slot, target_local, target_position, target_weight, body_q],
        outputs=[moments],
        device=device,
    )
    if extra is not None and extra[3].shape[0] * extra[3].shape[1] > 0:
        wp.launch(
            accumulate_target_moments,
            dim=extra[3].shape,
            inputs=[*extra, body_q],
            outputs=[moments],
            device=device,
        )
    wp.launch(
        eval_dof_world_axes,
        dim=dof_axis.shape,
        inputs=[
            arrays.motion_joint,
            arrays.joint_parent,
            arrays.joint_X_p,
            arrays.joint_axis,
            arrays.root_transform,
            body_q,
        ],
        outputs=[dof_axis, dof_anchor],
        device=device,
    )
    wp.launch(
        assemble_normal_equations,
        dim=(body_q.shape[0], arrays.dof_pair_row.shape[0]),
        inputs=[
            arrays.motion_joint,
            arrays.motion_scale,
            arrays.dof_motion_start,
            arrays.dof_motion,
            arrays.body_motion_mask,
            arrays.dof_pair_row,
            arrays.dof_pair_col,
            arrays.joint_type,
            dof_axis,
            dof_anchor,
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
    rest_weight: wp.array,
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
    free: wp.array,
    hold_pinned: bool = False,
    error_damping: float = 0.0,
    adaptive: tuple[wp.array, wp.array, wp.array, wp.array, wp.array] | None = None,
) -> None:
    """One damped step per problem (in place on ``q``), tracking the best configuration; ``hold_pinned``: a dof
    at a limit whose step points out of range is held there and the step re-solved for the others.
    ``adaptive``: ``(base_q, base_error_sq, base_jtj, base_jtr, nu)`` (see ``solve_damped_step``): a step that
    does not lower ``error_sq`` is rejected and a more damped one tried from the last accepted configuration (one
    iteration per try, Levenberg-Marquardt's rule); None: every step is taken."""
    on = int(adaptive is not None)
    if adaptive is None:  # base_error_sq, base_jtj and base_jtr are error_sq, jtj and jtr; base_q and nu unread
        adaptive = (step, error_sq, jtj, jtr, error_sq)
    wp.launch(
        solve_damped_step,
        dim=q.shape[0],
        inputs=[
            joint_lower,
            joint_upper,
            damping,
            error_damping,
            rest_weight,
            max_step,
            tolerance,
            int(hold_pinned),
            jtj,
            jtr,
            error_sq,
            error_max,
            active,
            rest_q,
        ],
        outputs=[q, best_q, best_error_sq, best_error_max, chol, step, free, converged, on, *adaptive],
        device=q.device,
    )
