"""MP ↔ shape contact kernel (hash-grid broad phase) against an all-pairs float64 numpy reference."""

from __future__ import annotations

import newton
import numpy as np
import pytest
import warp as wp

from mgwarp.kernels.contact import (
    GEO_BOX,
    GEO_CYLINDER,
    launch_begin_contact_substep,
    launch_point_shape_contacts,
)

RADIUS = 0.01  # [m] MP sphere radius
KE, KD, KF = 1000.0, 3.0, 800.0  # [N/m], [N s/m], [N/m]
STEP = 7  # contact step counter; anchors stamped STEP - 1 are continued
WEIGHT = 0.5
DEPTH_TOL = 2e-6  # [m] float32 kernel vs float64 reference, coordinates ~0.5 m
FORCE_TOL = 1e-3  # [N] per MP (up to ~25 N)
SUM_TOL = 5e-3  # [N] per shape or body (sums up to ~80 N)
TORQUE_TOL = 5e-4  # [N m]
AMBIGUITY = 1e-5  # [m] random points this close to the contact threshold or to a normal switch are dropped


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _random_quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _frame(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return _quat_matrix(X[3:7].astype(np.float64)), X[:3].astype(np.float64)


def _sdf(geo: int, scale: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray, float]:
    """Signed distance, outward normal and a 'margin' to the nearest normal switch (small = ambiguous)."""
    if geo == GEO_BOX:
        s = np.where(p < 0, -1.0, 1.0)
        q = np.abs(p) - scale
        if np.any(q > 0):
            e = np.maximum(q, 0) * s
            return float(np.linalg.norm(e)), e / np.linalg.norm(e), np.inf  # continuous outside
        axis = int(np.argmax(q))
        n = np.zeros(3)
        n[axis] = s[axis]
        top2 = np.sort(q)[-2:]
        return float(q[axis]), n, float(min(top2[1] - top2[0], abs(p[axis])))
    radius, half = scale[0], scale[1]
    rho = np.hypot(p[0], p[1])
    u = np.array([p[0] / rho, p[1] / rho, 0.0])
    axial = np.array([0.0, 0.0, 1.0 if p[2] >= 0 else -1.0])
    dr, dz = rho - radius, abs(p[2]) - half
    margin = min(rho, abs(p[2]), abs(dr - dz))
    if dr > 0 or dz > 0:
        er, ez = max(dr, 0.0), max(dz, 0.0)
        d = np.hypot(er, ez)
        return float(d), (u * er + axial * ez) / d, margin
    return (float(dr), u, margin) if dr >= dz else (float(dz), axial, margin)


def _reference(points, velocities, n_per_world, contact_shape, model, body_q, body_qd, anchor_step, anchor_local):
    """All (MP, shape) pairs of the same world in float64: what the kernel adds, and the anchors it writes."""
    n_worlds, n_slots = contact_shape.shape
    shape_type = model.shape_type.numpy()
    shape_scale = model.shape_scale.numpy().astype(np.float64)
    shape_X = model.shape_transform.numpy()
    shape_body = model.shape_body.numpy()
    mu = model.shape_material_mu.numpy().astype(np.float64)
    body_com = model.body_com.numpy().astype(np.float64)
    tactile = np.zeros((n_worlds, n_per_world))
    depth_out = np.zeros((n_worlds, n_per_world))
    wrench = np.zeros((n_worlds, n_slots, 6))
    body_f = np.zeros((model.body_count, 6))
    anchors = {}
    for w in range(n_worlds):
        for k in range(n_slots):
            s = contact_shape[w, k]
            if s < 0:
                continue
            R, t = _frame(shape_X[s])
            com, v_com, omega = np.zeros(3), np.zeros(3), np.zeros(3)
            b = shape_body[s]
            if b >= 0:
                Rb, tb = _frame(body_q[b])
                R, t = Rb @ R, Rb @ t + tb
                com = Rb @ body_com[b] + tb
                v_com, omega = body_qd[b, :3].astype(np.float64), body_qd[b, 3:].astype(np.float64)
            for j in range(n_per_world):
                i = w * n_per_world + j
                p = points[i].astype(np.float64)
                d, n_local, _ = _sdf(shape_type[s], shape_scale[s], R.T @ (p - t))
                depth = RADIUS - d
                if depth <= 0:
                    continue
                n = R @ n_local
                x_c = p - n * d
                v_rel = velocities[i] - (v_com + np.cross(omega, x_c - com))
                vn = v_rel @ n
                fn = max(KE * depth - KD * vn, 0.0)
                anchor = R @ anchor_local[w, k, j] + t if anchor_step[w, k, j] == STEP - 1 else x_c
                delta = x_c - anchor
                delta_t = delta - n * (delta @ n)
                limit = mu[s] * fn
                if KF * np.linalg.norm(delta_t) > limit:
                    delta_t *= limit / (KF * np.linalg.norm(delta_t))
                anchors[(w, k, j)] = R.T @ (x_c - delta_t - t)
                f_t = KF * delta_t + KD * (v_rel - n * vn)
                if np.linalg.norm(f_t) > limit:
                    f_t *= limit / np.linalg.norm(f_t)
                f = f_t - n * fn
                tau = np.cross(x_c - com, f)
                tactile[w, j] += WEIGHT * fn
                depth_out[w, j] = max(depth_out[w, j], depth)
                wrench[w, k] += WEIGHT * np.concatenate([f, tau])
                if b >= 0:
                    body_f[b] += np.concatenate([f, tau])
    return tactile, depth_out, wrench, body_f, anchors


def _shape_frames(model: newton.Model, body_q: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """World rotation and translation of every shape."""
    shape_X, shape_body = model.shape_transform.numpy(), model.shape_body.numpy()
    frames = []
    for s in range(model.shape_count):
        R, t = _frame(shape_X[s])
        if shape_body[s] >= 0:
            Rb, tb = _frame(body_q[shape_body[s]])
            R, t = Rb @ R, Rb @ t + tb
        frames.append((R, t))
    return frames


def _unambiguous(points: np.ndarray, model: newton.Model, body_q: np.ndarray) -> np.ndarray:
    """Mask of points farther than AMBIGUITY from the contact threshold and from a normal switch of any shape."""
    shape_type, shape_scale = model.shape_type.numpy(), model.shape_scale.numpy().astype(np.float64)
    keep = np.ones(len(points), dtype=bool)
    for s, (R, t) in enumerate(_shape_frames(model, body_q)):
        for i, p in enumerate(points.astype(np.float64)):
            d, _, margin = _sdf(shape_type[s], shape_scale[s], R.T @ (p - t))
            if abs(RADIUS - d) < AMBIGUITY or (d < RADIUS and margin < AMBIGUITY):
                keep[i] = False
    return keep


def _model(device: str, rng: np.random.Generator) -> newton.Model:
    """Boxes and cylinders on free bodies (shapes offset and rotated in their bodies), one compound, one static."""
    b = newton.ModelBuilder()
    specs = [("box", (0.05, 0.03, 0.04)), ("cylinder", (0.035, 0.06)), ("box", (0.02, 0.06, 0.025))]
    specs += [("cylinder", (0.05, 0.02)), ("box", (0.04, 0.04, 0.07))]
    for kind, scale in specs:
        body = b.add_body(xform=wp.transform_identity())
        cfg = newton.ModelBuilder.ShapeConfig(mu=float(rng.uniform(0.2, 1.0)))
        X = wp.transform(wp.vec3(*rng.uniform(-0.03, 0.03, 3)), wp.quat(*_random_quat(rng)))
        if kind == "box":
            b.add_shape_box(body, xform=X, hx=scale[0], hy=scale[1], hz=scale[2], cfg=cfg)
        else:
            b.add_shape_cylinder(body, xform=X, radius=scale[0], half_height=scale[1], cfg=cfg)
    # a second shape on the first body, overlapping its box: MPs touch both, wrenches add up in body_f
    b.add_shape_cylinder(0, xform=wp.transform((0.0, 0.0, 0.04), wp.quat_identity()), radius=0.03, half_height=0.03)
    X_static = wp.transform(wp.vec3(0.5, 0.1, 0.3), wp.quat(*_random_quat(rng)))
    b.add_shape_box(-1, xform=X_static, hx=0.08, hy=0.05, hz=0.02, cfg=newton.ModelBuilder.ShapeConfig(mu=0.6))
    return b.finalize(device=device)


def _surface_points(geo: int, scale: np.ndarray, rng: np.random.Generator, offsets: np.ndarray) -> np.ndarray:
    """Points at signed distance ``offsets`` from the surface (shape frame), on faces / side and caps."""
    out = []
    for off in offsets:
        if geo == GEO_BOX:
            axis, sign = rng.integers(3), rng.choice([-1.0, 1.0])
            p = rng.uniform(-0.6, 0.6, 3) * scale
            p[axis] = sign * (scale[axis] + off)
        elif rng.random() < 0.5:  # cylinder side
            a = rng.uniform(0, 2 * np.pi)
            p = np.array(
                [(scale[0] + off) * np.cos(a), (scale[0] + off) * np.sin(a), rng.uniform(-0.6, 0.6) * scale[1]]
            )
        else:  # cylinder cap
            a, r = rng.uniform(0, 2 * np.pi), rng.uniform(0.1, 0.6) * scale[0]
            p = np.array([r * np.cos(a), r * np.sin(a), rng.choice([-1.0, 1.0]) * (scale[1] + off)])
        out.append(p)
    return np.asarray(out)


def _point_cloud(model: newton.Model, body_q: np.ndarray, rng: np.random.Generator, n_per_shape: int) -> np.ndarray:
    """World points around every shape: random in its inflated box, plus exactly placed inside/outside points."""
    shape_type, shape_scale = model.shape_type.numpy(), model.shape_scale.numpy().astype(np.float64)
    frames = _shape_frames(model, body_q)
    pts = []
    for s in range(model.shape_count):
        geo = shape_type[s]
        if geo not in (GEO_BOX, GEO_CYLINDER):
            continue
        scale = shape_scale[s]
        extent = scale.copy() if geo == GEO_BOX else np.array([scale[0], scale[0], scale[1]])
        local = rng.uniform(-1, 1, (n_per_shape, 3)) * (extent + 2 * RADIUS)
        exact = [RADIUS + 1e-4, RADIUS - 1e-4, 0.0, -0.004, 0.5 * RADIUS]  # just outside / just inside / on ...
        local = np.concatenate([local, _surface_points(geo, scale, rng, np.repeat(exact, 3))])
        deep = np.zeros((1, 3))  # deep inside, off the centre towards the nearest face
        deep[0, int(np.argmin(extent))] = 0.3 * extent.min()
        R, t = frames[s]
        pts.append(np.concatenate([local, deep]) @ R.T + t)
    return np.concatenate(pts)


def _launch(device, model, points, velocities, n_per_world, contact_shape, body_q, body_qd, anchor_step, anchor_local):
    n_worlds = contact_shape.shape[0]
    groups = wp.array(np.repeat(np.arange(n_worlds, dtype=np.int32), n_per_world), dtype=wp.int32, device=device)
    point_q = wp.array(points, dtype=wp.vec3, device=device)
    grid = wp.HashGrid(16, 16, 16, device=device)
    grid.build(point_q, 0.03, groups=groups)  # cells smaller than most query radii
    tactile = wp.full((n_worlds, n_per_world), 0.25, dtype=float, device=device)  # outputs accumulate
    depth = wp.zeros((n_worlds, n_per_world), dtype=float, device=device)
    wrench = wp.zeros((n_worlds, contact_shape.shape[1]), dtype=wp.spatial_vector, device=device)
    body_f = wp.full(model.body_count, wp.spatial_vector(1.0, 2.0, 3.0, 4.0, 5.0, 6.0), device=device)
    a_step = wp.array(anchor_step, dtype=int, device=device)
    a_local = wp.array(anchor_local, dtype=wp.vec3, device=device)
    launch_point_shape_contacts(
        grid,
        point_q,
        wp.array(velocities, dtype=wp.vec3, device=device),
        n_per_world,
        RADIUS,
        wp.array(contact_shape, dtype=int, device=device),
        model.shape_type,
        model.shape_scale,
        model.shape_transform,
        model.shape_body,
        model.shape_material_mu,
        wp.array(body_q, dtype=wp.transform, device=device),
        wp.array(body_qd, dtype=wp.spatial_vector, device=device),
        model.body_com,
        KE,
        KD,
        KF,
        STEP,
        WEIGHT,
        a_step,
        a_local,
        tactile,
        depth,
        wrench,
        body_f,
    )
    base_f = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    return (
        tactile.numpy() - 0.25,
        depth.numpy(),
        wrench.numpy(),
        body_f.numpy() - base_f,
        a_step.numpy(),
        a_local.numpy(),
    )


def _case(device: str, seed: int):
    rng = np.random.default_rng(seed)
    model = _model(device, rng)
    body_q = np.zeros((model.body_count, 7), dtype=np.float32)
    for b in range(model.body_count):
        body_q[b, :3] = rng.uniform(-0.4, 0.4, 3)
        body_q[b, 3:] = _random_quat(rng)
    body_qd = rng.normal(scale=0.2, size=(model.body_count, 6)).astype(np.float32)
    cloud = _point_cloud(model, body_q, rng, 60)
    cloud = cloud[_unambiguous(cloud, model, body_q)]
    n = len(cloud)
    # two worlds share the grid; each sees all points near every shape, but only its own shapes
    points = np.concatenate([cloud, cloud[rng.permutation(n)]]).astype(np.float32)
    velocities = rng.normal(scale=0.1, size=(2 * n, 3)).astype(np.float32)
    contact_shape = np.array([[0, 5, 2, 6], [1, 3, 4, -1]], dtype=np.int32)
    k = contact_shape.shape[1]
    # continued contact (STEP - 1), contact broken one step ago (STEP - 2), never touched (after a reset)
    anchor_step = rng.choice(
        np.array([STEP - 1, STEP - 2, -(2**30)], dtype=np.int32), size=(2, k, n), p=[0.5, 0.3, 0.2]
    )
    anchor_local = np.zeros((2, k, n, 3), dtype=np.float32)
    frames = _shape_frames(model, body_q)
    for w in range(2):
        for slot in range(k):
            s = contact_shape[w, slot]
            if s < 0:
                continue
            R, t = frames[s]
            near = points[w * n : (w + 1) * n] + rng.normal(scale=0.004, size=(n, 3))  # a few mm from each MP
            anchor_local[w, slot] = (near - t) @ R
    return model, points, velocities, n, contact_shape, body_q, body_qd, anchor_step, anchor_local


@pytest.mark.parametrize("seed", [0, 1])
def test_contacts_match_brute_force(device, seed):
    """Per-MP tactile/depth, per-shape wrench, body_f and anchors vs all pairs in float64 (rotated shapes, COM
    offsets, a compound body, a static shape, two worlds sharing one grid, points exactly on/inside/outside)."""
    args = _case(device, seed)
    model, points, velocities, n, contact_shape, body_q, body_qd, anchor_step, anchor_local = args
    tactile, depth, wrench, body_f, a_step, a_local = _launch(
        device, model, points, velocities, n, contact_shape, body_q, body_qd, anchor_step, anchor_local
    )
    ref_t, ref_d, ref_w, ref_f, ref_anchor = _reference(
        points, velocities.astype(np.float64), n, contact_shape, model, body_q, body_qd, anchor_step, anchor_local
    )
    touching = np.zeros(ref_d.shape, dtype=int)
    for w, _, j in ref_anchor:
        touching[w, j] += 1
    assert (touching > 0).sum() > 100 and (touching > 1).sum() > 5, "too few contacts for the test to test much"
    np.testing.assert_allclose(depth, ref_d, atol=DEPTH_TOL)
    np.testing.assert_allclose(tactile, ref_t, atol=FORCE_TOL)
    np.testing.assert_allclose(wrench[..., :3], ref_w[..., :3], atol=SUM_TOL)
    np.testing.assert_allclose(wrench[..., 3:], ref_w[..., 3:], atol=TORQUE_TOL)
    np.testing.assert_allclose(body_f[:, :3], ref_f[:, :3], atol=SUM_TOL)
    np.testing.assert_allclose(body_f[:, 3:], ref_f[:, 3:], atol=TORQUE_TOL)
    written = np.argwhere(a_step == STEP)
    assert {tuple(x) for x in written} == set(ref_anchor), "anchors written for exactly the touching pairs"
    for w, k, j in written:
        np.testing.assert_allclose(a_local[w, k, j], ref_anchor[(w, k, j)], atol=DEPTH_TOL)


@pytest.mark.parametrize("first", [True, False])
@pytest.mark.parametrize("sizes", [(50, 7, 12), (5, 9, 30)], ids=["points_widest", "wrench_widest"])
def test_begin_contact_substep(device, first, sizes):
    """The fused substep start: linear MP motion and finite-difference velocity, body forces zeroed, counter + 1
    (none without one), and the step sums zeroed only on the first substep, whichever array is the longest."""
    n, n_bodies, n_wrench = sizes
    rng = np.random.default_rng(1)
    a = rng.normal(size=(n, 3)).astype(np.float32)
    b = (a + rng.normal(0.0, 0.01, size=(n, 3))).astype(np.float32)
    tactile0 = rng.uniform(0.1, 1.0, n).astype(np.float32)
    depth0 = rng.uniform(0.1, 1.0, n).astype(np.float32)
    wrench0 = rng.uniform(0.1, 1.0, (n_wrench, 6)).astype(np.float32)

    def vec3(x):
        return wp.array(x, dtype=wp.vec3, device=device)

    start, end = vec3(a), vec3(b)
    q, qd = vec3(np.full((n, 3), np.nan, np.float32)), vec3(np.full((n, 3), np.nan, np.float32))
    body_f = wp.array(rng.normal(size=(n_bodies, 6)).astype(np.float32), dtype=wp.spatial_vector, device=device)
    counter = wp.array([41], dtype=int, device=device)
    tactile, depth = wp.array(tactile0, device=device), wp.array(depth0, device=device)
    wrench = wp.array(wrench0, dtype=wp.spatial_vector, device=device)
    launch_begin_contact_substep(start, end, 0.4, 100.0, first, q, qd, body_f, counter, tactile, depth, wrench)
    no_counter = wp.empty(0, dtype=int, device=device)
    q2 = vec3(np.zeros((n, 3), np.float32))
    launch_begin_contact_substep(start, end, 0.4, 100.0, first, q2, qd, None, no_counter, tactile, depth, wrench)
    np.testing.assert_array_equal(q2.numpy(), q.numpy())  # without a counter or bodies (a scene with no objects)

    np.testing.assert_allclose(q.numpy(), a + 0.4 * (b - a), atol=1e-6)
    np.testing.assert_allclose(qd.numpy(), (b - a) * 100.0, atol=1e-4)
    assert not body_f.numpy().any(), "body forces zeroed"
    assert counter.numpy()[0] == 42
    if first:
        assert not tactile.numpy().any() and not depth.numpy().any() and not wrench.numpy().any()
    else:
        np.testing.assert_array_equal(tactile.numpy(), tactile0)
        np.testing.assert_array_equal(depth.numpy(), depth0)
        np.testing.assert_array_equal(wrench.numpy(), wrench0)
