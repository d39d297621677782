"""Skin-MP ↔ object contact: every MP is a sphere; objects are Newton box and cylinder shapes.

Broad phase: a ``wp.HashGrid`` over the MP positions, queried once per contact shape with the shape's bounding
sphere (grouped by world, so several environments can share one grid). Narrow phase: the exact signed distance
of the primitive in its own frame (box: half extents; cylinder: radius and half height, axis z, as Newton's
``shape_scale``).

Contact law per (MP, shape) pair with penetration ``depth = r - sdf > 0`` and outward shape normal ``n``:

- normal: ``fn = max(ke * depth - kd * (v_rel . n), 0)``, ``v_rel`` the MP velocity relative to the shape's
  surface point; ``fn`` is the MP's tactile reading [N];
- friction: a stick-slip spring. On first contact an anchor is placed at the contact point (stored in the shape
  frame); the tangential force is ``friction_ke * (x_c - anchor)_t + kd * v_rel_t``, limited to ``mu * fn``
  (Coulomb); when the spring force exceeds ``mu * fn`` the anchor slides to the cone boundary. An anchor lasts while
  contact is continuous (``anchor_step == step - 1``), so no clearing pass is needed.

The force on the object acts at the contact point ``x_c = p - n * sdf`` (the closest surface point) and is added to
Newton's ``body_f`` as a world-frame wrench ``(force, torque about the body COM)``.

``eval_point_shape_contacts_all_pairs`` applies the same law without the hash grid (one thread per MP, looping over
its world's few contact shapes) and reads the step counter from the device, so it can be replayed from a CUDA graph.
"""

from __future__ import annotations

import newton
import warp as wp

wp.set_module_options({"enable_backward": False})

GEO_BOX = wp.constant(int(newton.GeoType.BOX))
GEO_CYLINDER = wp.constant(int(newton.GeoType.CYLINDER))


@wp.func
def _sign(x: float) -> float:
    if x < 0.0:
        return -1.0
    return 1.0


@wp.func
def sdf_box(p: wp.vec3, half: wp.vec3):
    """Signed distance [m] of ``p`` (box frame) to a box of half extents ``half``, and the outward unit normal."""
    q = wp.vec3(wp.abs(p[0]) - half[0], wp.abs(p[1]) - half[1], wp.abs(p[2]) - half[2])
    if q[0] > 0.0 or q[1] > 0.0 or q[2] > 0.0:
        e = wp.vec3(wp.max(q[0], 0.0) * _sign(p[0]), wp.max(q[1], 0.0) * _sign(p[1]), wp.max(q[2], 0.0) * _sign(p[2]))
        d = wp.length(e)
        return d, e / d
    axis = int(0)
    if q[1] > q[axis]:
        axis = 1
    if q[2] > q[axis]:
        axis = 2
    n = wp.vec3(0.0)
    n[axis] = _sign(p[axis])
    return q[axis], n


@wp.func
def sdf_cylinder(p: wp.vec3, radius: float, half_height: float):
    """Signed distance [m] of ``p`` (cylinder frame, axis z) to a cylinder, and the outward unit normal."""
    rho = wp.sqrt(p[0] * p[0] + p[1] * p[1])
    u = wp.vec3(1.0, 0.0, 0.0)  # radial direction (any, on the axis)
    if rho > 1.0e-9:
        u = wp.vec3(p[0] / rho, p[1] / rho, 0.0)
    axial = wp.vec3(0.0, 0.0, _sign(p[2]))
    dr = rho - radius
    dz = wp.abs(p[2]) - half_height
    if dr > 0.0 or dz > 0.0:
        er = wp.max(dr, 0.0)
        ez = wp.max(dz, 0.0)
        d = wp.sqrt(er * er + ez * ez)
        return d, (u * er + axial * ez) / d
    if dr >= dz:
        return dr, u
    return dz, axial


@wp.func
def sdf_shape(geo_type: int, scale: wp.vec3, p: wp.vec3):
    """Signed distance and outward normal of ``p`` (shape frame) for a box or cylinder; +inf for other types."""
    if geo_type == GEO_BOX:
        return sdf_box(p, scale)
    if geo_type == GEO_CYLINDER:
        return sdf_cylinder(p, scale[0], scale[1])
    return wp.inf, wp.vec3(0.0, 0.0, 1.0)


@wp.func
def shape_bounding_radius(geo_type: int, scale: wp.vec3) -> float:
    """Radius [m] of a sphere about the shape origin that holds the shape."""
    if geo_type == GEO_BOX:
        return wp.length(scale)
    if geo_type == GEO_CYLINDER:
        return wp.sqrt(scale[0] * scale[0] + scale[1] * scale[1])
    return 0.0


@wp.func
def point_contact_law(
    p: wp.vec3,  # MP centre [m], world
    v: wp.vec3,  # MP velocity [m/s]
    d: float,  # signed distance of p to the shape [m]
    n_local: wp.vec3,  # outward shape normal at the closest point, shape frame
    depth: float,  # point_radius - d > 0 [m]
    X_ws: wp.transform,  # world-from-shape
    X_sw: wp.transform,  # its inverse
    com: wp.vec3,  # body COM, world [m]
    v_com: wp.vec3,  # body COM velocity [m/s]
    omega: wp.vec3,  # body angular velocity [rad/s]
    mu: float,
    contact_ke: float,
    contact_kd: float,
    friction_ke: float,
    anchored: bool,  # the pair was in contact at the previous step
    anchor_prev: wp.vec3,  # its anchor, shape frame [m]
):
    """Penalty normal force and stick-slip friction spring of one (MP, shape) contact.

    Returns the force on the object [N], the contact point x_c [m], the normal force fn [N] and the new anchor
    (shape frame) [m].
    """
    n = wp.transform_vector(X_ws, n_local)
    x_c = p - n * d  # closest point on the shape surface
    v_rel = v - (v_com + wp.cross(omega, x_c - com))
    vn = wp.dot(v_rel, n)
    fn = wp.max(contact_ke * depth - contact_kd * vn, 0.0)
    # stick-slip friction spring, anchored on the shape
    anchor = x_c
    if anchored:
        anchor = wp.transform_point(X_ws, anchor_prev)
    delta = x_c - anchor
    delta_t = delta - n * wp.dot(delta, n)
    limit = mu * fn
    spring = friction_ke * wp.length(delta_t)
    if spring > limit:
        delta_t = delta_t * (limit / spring)
    f_t = friction_ke * delta_t + contact_kd * (v_rel - n * vn)
    f_t_len = wp.length(f_t)
    if f_t_len > limit:
        f_t = f_t * (limit / f_t_len)
    return f_t - n * fn, x_c, fn, wp.transform_point(X_sw, x_c - delta_t)


@wp.kernel
def eval_point_shape_contacts(
    grid: wp.uint64,  # hash grid over point_q, grouped by world
    point_q: wp.array[wp.vec3],  # (n_worlds * n_points,) MP positions [m], world-major
    point_qd: wp.array[wp.vec3],  # (n_worlds * n_points,) MP velocities [m/s]
    points_per_world: int,
    point_radius: float,  # MP sphere radius [m]
    contact_shape: wp.array2d[int],  # (n_worlds, n_contact_shapes) Newton shape index, -1 = unused slot
    shape_type: wp.array[int],  # (shape_count,) Newton GeoType
    shape_scale: wp.array[wp.vec3],  # (shape_count,)
    shape_transform: wp.array[wp.transform],  # (shape_count,) body-from-shape (world-from-shape if static)
    shape_body: wp.array[int],  # (shape_count,) -1 = static
    shape_mu: wp.array[float],  # (shape_count,) friction coefficient
    body_q: wp.array[wp.transform],  # (body_count,)
    body_qd: wp.array[wp.spatial_vector],  # (body_count,) (v_com, omega), world frame
    body_com: wp.array[wp.vec3],  # (body_count,) COM in the body frame [m]
    contact_ke: float,  # normal stiffness per MP [N/m]
    contact_kd: float,  # normal and tangential damping per MP [N s/m]
    friction_ke: float,  # tangential (stick) stiffness per MP [N/m]
    step: int,  # contact step counter; anchors written at step - 1 are continued
    weight: float,  # scale of what is added into point_tactile and shape_wrench
    # outputs
    anchor_step: wp.array3d[int],  # (n_worlds, n_contact_shapes, n_points) last contact step, read and updated
    anchor_local: wp.array3d[wp.vec3],  # (n_worlds, n_contact_shapes, n_points) anchor, shape frame [m], updated
    point_tactile: wp.array2d[float],  # (n_worlds, n_points) += weight * fn [N]
    point_depth: wp.array2d[float],  # (n_worlds, n_points) max(., depth) [m]
    shape_wrench: wp.array2d[wp.spatial_vector],  # (n_worlds, n_contact_shapes) += weight * wrench on the body
    body_f: wp.array[wp.spatial_vector],  # (body_count,) += (force [N], torque about COM [N m]), world frame
):
    w, k = wp.tid()
    s = contact_shape[w, k]
    if s < 0:
        return
    geo = shape_type[s]
    scale = shape_scale[s]
    body = shape_body[s]
    X_ws = shape_transform[s]
    com = wp.vec3(0.0)
    v_com = wp.vec3(0.0)
    omega = wp.vec3(0.0)
    if body >= 0:
        X_wb = body_q[body]
        X_ws = X_wb * X_ws
        com = wp.transform_point(X_wb, body_com[body])
        v_com = wp.spatial_top(body_qd[body])
        omega = wp.spatial_bottom(body_qd[body])
    X_sw = wp.transform_inverse(X_ws)
    mu = shape_mu[s]
    center = wp.transform_get_translation(X_ws)
    query = wp.hash_grid_query(grid, center, shape_bounding_radius(geo, scale) + point_radius, w)
    force = wp.vec3(0.0)
    torque = wp.vec3(0.0)
    i = int(0)
    while wp.hash_grid_query_next(query, i):
        j = i - w * points_per_world
        p = point_q[i]
        d, n_local = sdf_shape(geo, scale, wp.transform_point(X_sw, p))
        depth = point_radius - d
        if depth <= 0.0:
            continue
        f, x_c, fn, anchor = point_contact_law(
            p, point_qd[i], d, n_local, depth, X_ws, X_sw, com, v_com, omega, mu, contact_ke, contact_kd,
            friction_ke, anchor_step[w, k, j] == step - 1, anchor_local[w, k, j],
        )  # fmt: skip
        anchor_step[w, k, j] = step
        anchor_local[w, k, j] = anchor
        force += f
        torque += wp.cross(x_c - com, f)
        wp.atomic_add(point_tactile, w, j, weight * fn)
        wp.atomic_max(point_depth, w, j, depth)
    shape_wrench[w, k] = shape_wrench[w, k] + weight * wp.spatial_vector(force, torque)
    if body >= 0:
        wp.atomic_add(body_f, body, wp.spatial_vector(force, torque))


def launch_point_shape_contacts(
    grid: wp.HashGrid,
    point_q: wp.array,
    point_qd: wp.array,
    points_per_world: int,
    point_radius: float,
    contact_shape: wp.array,
    shape_type: wp.array,
    shape_scale: wp.array,
    shape_transform: wp.array,
    shape_body: wp.array,
    shape_mu: wp.array,
    body_q: wp.array,
    body_qd: wp.array,
    body_com: wp.array,
    contact_ke: float,
    contact_kd: float,
    friction_ke: float,
    step: int,
    weight: float,
    anchor_step: wp.array,
    anchor_local: wp.array,
    point_tactile: wp.array,
    point_depth: wp.array,
    shape_wrench: wp.array,
    body_f: wp.array,
) -> None:
    """MP ↔ shape contact forces for every (world, contact shape); anchors are updated in place.

    ``grid`` must have been built over ``point_q`` (flat, world-major) with a cell size near the query radius and
    groups = world index of each point. Outputs are accumulated (see the kernel's ``# outputs``): zero
    ``point_tactile``, ``point_depth``, ``shape_wrench`` and ``body_f`` when a new accumulation starts.
    """
    wp.launch(
        eval_point_shape_contacts,
        dim=contact_shape.shape,
        inputs=[
            grid.id,
            point_q,
            point_qd,
            points_per_world,
            point_radius,
            contact_shape,
            shape_type,
            shape_scale,
            shape_transform,
            shape_body,
            shape_mu,
            body_q,
            body_qd,
            body_com,
            contact_ke,
            contact_kd,
            friction_ke,
            step,
            weight,
        ],
        outputs=[anchor_step, anchor_local, point_tactile, point_depth, shape_wrench, body_f],
        device=point_q.device,
    )


@wp.kernel
def begin_contact_substep(
    point_start: wp.array[wp.vec3],  # (n,) MP positions at the start of the control step [m]
    point_end: wp.array[wp.vec3],  # (n,) at its end [m]
    alpha: float,  # fraction of the control step reached, (0, 1]
    inv_control_dt: float,  # [1/s]
    first: int,  # 1 on the control step's first substep: also zero the step's contact outputs
    # outputs
    point_q: wp.array[wp.vec3],  # (n,) [m]
    point_qd: wp.array[wp.vec3],  # (n,) [m/s]
    body_f: wp.array[wp.spatial_vector],  # (body_count,) zeroed; None without bodies
    counter: wp.array[int],  # (1,) incremented; (0,): no counter
    point_tactile: wp.array[float],  # (n,) zeroed when first
    point_depth: wp.array[float],  # (n,) zeroed when first
    shape_wrench: wp.array[wp.spatial_vector],  # (n_wrench,) zeroed when first
):
    i = wp.tid()
    if i < point_start.shape[0]:
        a = point_start[i]
        b = point_end[i]
        point_q[i] = a + (b - a) * alpha
        point_qd[i] = (b - a) * inv_control_dt
        if first != 0:
            point_tactile[i] = 0.0
            point_depth[i] = 0.0
    if i < body_f.shape[0]:
        body_f[i] = wp.spatial_vector()
    if first != 0 and i < shape_wrench.shape[0]:
        shape_wrench[i] = wp.spatial_vector()
    if i == 0 and counter.shape[0] > 0:
        counter[0] = counter[0] + 1


def launch_begin_contact_substep(
    point_start: wp.array,
    point_end: wp.array,
    alpha: float,
    inv_control_dt: float,
    first: bool,
    point_q: wp.array,
    point_qd: wp.array,
    body_f: wp.array | None,
    counter: wp.array,
    point_tactile: wp.array,
    point_depth: wp.array,
    shape_wrench: wp.array,
) -> None:
    """One launch that readies a substep's MP contacts: the MPs moved linearly from ``point_start`` to ``point_end``
    (positions at ``alpha``, finite-difference velocity), ``body_f`` zeroed, the contact step ``counter`` advanced
    (an empty array: none) and, on the ``first`` substep of a control step, the step's tactile, depth and wrench sums
    zeroed. The arrays are flat (``wp.array.flatten()`` of the ``(n_worlds, ...)`` ones)."""
    n_bodies = 0 if body_f is None else body_f.shape[0]  # None: a model without bodies
    n = max(point_start.shape[0], n_bodies, shape_wrench.shape[0], 1)
    wp.launch(
        begin_contact_substep,
        dim=n,
        inputs=[point_start, point_end, alpha, inv_control_dt, int(first)],
        outputs=[point_q, point_qd, body_f, counter, point_tactile, point_depth, shape_wrench],
        device=point_start.device,
    )


@wp.kernel
def eval_point_shape_contacts_all_pairs(
    point_q: wp.array2d[wp.vec3],  # (n_worlds, n_points) MP positions [m]
    point_qd: wp.array2d[wp.vec3],  # (n_worlds, n_points) MP velocities [m/s]
    point_radius: float,  # MP sphere radius [m]
    contact_shape: wp.array2d[int],  # (n_worlds, n_contact_shapes) Newton shape index, -1 = unused slot
    shape_type: wp.array[int],  # (shape_count,) Newton GeoType
    shape_scale: wp.array[wp.vec3],  # (shape_count,)
    shape_transform: wp.array[wp.transform],  # (shape_count,) body-from-shape (world-from-shape if static)
    shape_body: wp.array[int],  # (shape_count,) -1 = static
    shape_mu: wp.array[float],  # (shape_count,) friction coefficient
    body_q: wp.array[wp.transform],  # (body_count,)
    body_qd: wp.array[wp.spatial_vector],  # (body_count,) (v_com, omega), world frame
    body_com: wp.array[wp.vec3],  # (body_count,) COM in the body frame [m]
    contact_ke: float,  # normal stiffness per MP [N/m]
    contact_kd: float,  # normal and tangential damping per MP [N s/m]
    friction_ke: float,  # tangential (stick) stiffness per MP [N/m]
    contact_step: wp.array[int],  # (1,) contact step counter, read on the device; anchors of step - 1 continue
    weight: float,  # scale of what is added into point_tactile and shape_wrench
    # outputs
    anchor_step: wp.array3d[int],  # (n_worlds, n_contact_shapes, n_points) last contact step, read and updated
    anchor_local: wp.array3d[wp.vec3],  # (n_worlds, n_contact_shapes, n_points) anchor, shape frame [m], updated
    point_tactile: wp.array2d[float],  # (n_worlds, n_points) += weight * fn [N]
    point_depth: wp.array2d[float],  # (n_worlds, n_points) max(., depth) [m]
    shape_wrench: wp.array2d[wp.spatial_vector],  # (n_worlds, n_contact_shapes) += weight * wrench on the body
    body_f: wp.array[wp.spatial_vector],  # (body_count,) += (force [N], torque about COM [N m]), world frame
):
    w, j = wp.tid()
    p = point_q[w, j]
    if not wp.isfinite(p):
        return  # a non-finite MP (a NaN command) touches nothing; the caller's guard reports it
    v = point_qd[w, j]
    step = contact_step[0]
    for k in range(contact_shape.shape[1]):
        s = contact_shape[w, k]
        if s < 0:
            continue
        geo = shape_type[s]
        scale = shape_scale[s]
        body = shape_body[s]
        X_ws = shape_transform[s]
        com = wp.vec3(0.0)
        v_com = wp.vec3(0.0)
        omega = wp.vec3(0.0)
        if body >= 0:
            X_wb = body_q[body]
            X_ws = X_wb * X_ws
            com = wp.transform_point(X_wb, body_com[body])
            v_com = wp.spatial_top(body_qd[body])
            omega = wp.spatial_bottom(body_qd[body])
        if wp.length(p - wp.transform_get_translation(X_ws)) > shape_bounding_radius(geo, scale) + point_radius:
            continue
        X_sw = wp.transform_inverse(X_ws)
        d, n_local = sdf_shape(geo, scale, wp.transform_point(X_sw, p))
        depth = point_radius - d
        if depth <= 0.0:
            continue
        f, x_c, fn, anchor = point_contact_law(
            p, v, d, n_local, depth, X_ws, X_sw, com, v_com, omega, shape_mu[s], contact_ke, contact_kd,
            friction_ke, anchor_step[w, k, j] == step - 1, anchor_local[w, k, j],
        )  # fmt: skip
        anchor_step[w, k, j] = step
        anchor_local[w, k, j] = anchor
        wrench = wp.spatial_vector(f, wp.cross(x_c - com, f))
        point_tactile[w, j] = point_tactile[w, j] + weight * fn  # one thread per MP: no atomics
        point_depth[w, j] = wp.max(point_depth[w, j], depth)
        wp.atomic_add(shape_wrench, w, k, weight * wrench)
        if body >= 0:
            wp.atomic_add(body_f, body, wrench)


def launch_point_shape_contacts_all_pairs(
    point_q: wp.array,
    point_qd: wp.array,
    point_radius: float,
    contact_shape: wp.array,
    shape_type: wp.array,
    shape_scale: wp.array,
    shape_transform: wp.array,
    shape_body: wp.array,
    shape_mu: wp.array,
    body_q: wp.array,
    body_qd: wp.array,
    body_com: wp.array,
    contact_ke: float,
    contact_kd: float,
    friction_ke: float,
    contact_step: wp.array,
    weight: float,
    anchor_step: wp.array,
    anchor_local: wp.array,
    point_tactile: wp.array,
    point_depth: wp.array,
    shape_wrench: wp.array,
    body_f: wp.array,
) -> None:
    """The contacts of ``launch_point_shape_contacts`` without a hash grid: one thread per (world, MP), looping over
    its world's contact shapes (a bounding-sphere test, then the exact SDF).

    For a few contact shapes per world this is cheaper than building a grid, needs no broad-phase structure, and is
    capturable in a CUDA graph: the step counter is read from ``contact_step`` ``(1,)`` on the device (advance it
    with ``launch_advance_step_counter``). ``point_q``/``point_qd`` are ``(n_worlds, n_points)``; outputs accumulate
    as in ``launch_point_shape_contacts`` (the summation order differs, so sums agree to float rounding).
    """
    wp.launch(
        eval_point_shape_contacts_all_pairs,
        dim=point_q.shape,
        inputs=[
            point_q,
            point_qd,
            point_radius,
            contact_shape,
            shape_type,
            shape_scale,
            shape_transform,
            shape_body,
            shape_mu,
            body_q,
            body_qd,
            body_com,
            contact_ke,
            contact_kd,
            friction_ke,
            contact_step,
            weight,
        ],
        outputs=[anchor_step, anchor_local, point_tactile, point_depth, shape_wrench, body_f],
        device=point_q.device,
    )


@wp.kernel
def advance_step_counter(
    # outputs
    counter: wp.array[int],  # (1,) incremented
):
    counter[0] = counter[0] + 1


def launch_advance_step_counter(counter: wp.array) -> None:
    """``counter[0] += 1`` on the device: a step counter that a captured graph advances on every replay."""
    wp.launch(advance_step_counter, dim=1, outputs=[counter], device=counter.device)
