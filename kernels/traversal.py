"""Traversal planning on the device: random waypoints and the 2 mm target sequences between them.

One thread plans one traversal (``plan_traversal_targets``, dim ``n``): from its start configuration (waypoint 0)
it walks joint-space segments to waypoints 1, 2, ... . Each segment's tracked-MP paths are measured on
``DENSE + 1`` samples (the cumulative largest tracked-MP move, in float64), and the segment gets
``k = max(1, ceil(reach / spacing))`` targets spaced evenly in that reach, interpolated linearly between the dense
samples (``numpy.interp``'s rule), each the FK of the interpolated configuration. The walk stops at ``steps``
targets.

Waypoint coordinates come from a counter-based hash (SplitMix64 of the traversal's 64-bit key plus a counter):
coordinate ``d`` of waypoint ``j`` is a pure function of ``(key, j, d)``, so a traversal's plan does not depend
on the batch it is planned in, on the device, or on how many waypoints it ends up using. A ``waypoint_index``
``(n, n_waypoints)`` row picks which of those drawn waypoints the walk visits, in order (e.g. only those whose
segments are collision-free; the last one repeats once the row runs out); an empty ``(n, 0)`` array: all of
them, ``0, 1, 2, ...``.
"""

from __future__ import annotations

import warp as wp

from .fk import chain_body_transforms

wp.set_module_options({"enable_backward": False})

DENSE = 128  # samples per waypoint segment used to measure the tracked MPs' paths (a power of 2: s = d / DENSE exact)

SPLITMIX_GOLDEN, SPLITMIX_MIX_1, SPLITMIX_MIX_2 = 0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0x94D049BB133111EB
GOLDEN = wp.constant(wp.uint64(SPLITMIX_GOLDEN))
MIX_1 = wp.constant(wp.uint64(SPLITMIX_MIX_1))
MIX_2 = wp.constant(wp.uint64(SPLITMIX_MIX_2))


@wp.func
def splitmix64(x: wp.uint64) -> wp.uint64:
    """SplitMix64's output function of state ``x`` (the state advances by ``GOLDEN`` per draw)."""
    z = x + GOLDEN
    z = (z ^ (z >> wp.uint64(30))) * MIX_1
    z = (z ^ (z >> wp.uint64(27))) * MIX_2
    return z ^ (z >> wp.uint64(31))


@wp.func
def waypoint_coordinate(key: wp.uint64, waypoint: int, dof: int, n_dof: int, lo: float, hi: float) -> float:
    """Coordinate ``dof`` of waypoint ``waypoint`` of the traversal with ``key``: uniform in ``[lo, hi)`` from the
    top 24 bits of ``splitmix64(key + (waypoint * n_dof + dof + 1) * GOLDEN)``."""
    counter = wp.uint64(waypoint * n_dof + dof + 1)
    bits = splitmix64(key + counter * GOLDEN) >> wp.uint64(40)
    u = float(wp.uint32(bits)) * (1.0 / 16777216.0)
    return lo + (hi - lo) * u


@wp.kernel
def draw_traversal_waypoints(
    traversal_key: wp.array[wp.uint64],  # (n,)
    sample_lo: wp.array[float],  # (n_dof,) [rad or m]
    sample_hi: wp.array[float],  # (n_dof,)
    # output
    waypoints: wp.array3d[float],  # (n, n_waypoints, n_dof)
):
    """The first ``n_waypoints`` waypoints of each traversal (waypoint 0 is its start), as the planner draws them."""
    i, j, d = wp.tid()
    n_dof = sample_lo.shape[0]
    waypoints[i, j, d] = waypoint_coordinate(traversal_key[i], j, d, n_dof, sample_lo[d], sample_hi[d])


@wp.func
def visited_waypoint(waypoint_index: wp.array2d[int], i: int, j: int) -> int:
    """The drawn waypoint that traversal ``i`` visits ``j``-th (``j`` itself when ``waypoint_index`` is empty)."""
    if waypoint_index.shape[1] == 0:
        return j
    return waypoint_index[i, wp.min(j, waypoint_index.shape[1] - 1)]


@wp.kernel
def plan_traversal_targets(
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
    point_body: wp.array[int],  # (n_tracked,) body of each tracked MP
    point_local: wp.array[wp.vec3],  # (n_tracked,) its offset in the body frame [m]
    sample_lo: wp.array[float],  # (n_dof,) waypoint range [rad or m]
    sample_hi: wp.array[float],  # (n_dof,)
    traversal_key: wp.array[wp.uint64],  # (n,)
    spacing: wp.float64,  # largest tracked-MP move between consecutive targets [m]
    waypoint_index: wp.array2d[int],  # (n, n_visited) drawn waypoints visited in order; (n, 0): all
    # scratch, one row per traversal
    q_a: wp.array2d[float],  # (n, n_dof) the segment's start waypoint
    q_b: wp.array2d[float],  # (n, n_dof) its end waypoint
    q_work: wp.array2d[float],  # (n, n_dof)
    body_work: wp.array2d[wp.transform],  # (n, body_count)
    previous: wp.array2d[wp.vec3],  # (n, n_tracked) the tracked MPs at the previous dense sample [m]
    reach: wp.array2d[wp.float64],  # (n, DENSE + 1) cumulative largest tracked-MP move [m]
    # outputs
    q_start: wp.array2d[float],  # (n, n_dof)
    targets: wp.array3d[wp.vec3],  # (steps, n, n_tracked) [m]
):
    i = wp.tid()
    n_dof, n_tracked, steps = sample_lo.shape[0], point_body.shape[0], targets.shape[0]
    dense = reach.shape[1] - 1
    key = traversal_key[i]
    for d in range(n_dof):
        q = waypoint_coordinate(key, visited_waypoint(waypoint_index, i, 0), d, n_dof, sample_lo[d], sample_hi[d])
        q_a[i, d] = q
        q_start[i, d] = q
        q_work[i, d] = q
    chain_body_transforms(
        joint_order, joint_type, joint_parent, joint_child, joint_q_index, joint_q_scale, joint_q_offset,
        joint_qd_start, joint_X_p, joint_X_c, joint_axis, root_transform, q_work, i, body_work, i,
    )  # fmt: skip
    for k in range(n_tracked):
        targets[0, i, k] = wp.transform_point(body_work[i, point_body[k]], point_local[k])
    count = int(1)
    segment = int(0)
    while count < steps:
        j = visited_waypoint(waypoint_index, i, segment + 1)
        for d in range(n_dof):
            q_b[i, d] = waypoint_coordinate(key, j, d, n_dof, sample_lo[d], sample_hi[d])
        # pass 1: the cumulative largest tracked-MP move over the dense samples s = 0, 1/DENSE, ..., 1
        total = wp.float64(0.0)
        reach[i, 0] = total
        for sample in range(dense + 1):
            s = wp.float64(sample) / wp.float64(dense)
            for d in range(n_dof):
                a = q_a[i, d]
                q_work[i, d] = float(wp.float64(a) + s * wp.float64(q_b[i, d] - a))
            chain_body_transforms(
                joint_order, joint_type, joint_parent, joint_child, joint_q_index, joint_q_scale, joint_q_offset,
                joint_qd_start, joint_X_p, joint_X_c, joint_axis, root_transform, q_work, i, body_work, i,
            )  # fmt: skip
            largest = wp.float64(0.0)
            for k in range(n_tracked):
                p = wp.transform_point(body_work[i, point_body[k]], point_local[k])
                if sample > 0:
                    o = previous[i, k]
                    dx = wp.float64(p[0]) - wp.float64(o[0])
                    dy = wp.float64(p[1]) - wp.float64(o[1])
                    dz = wp.float64(p[2]) - wp.float64(o[2])
                    largest = wp.max(largest, wp.sqrt(dx * dx + dy * dy + dz * dz))
                previous[i, k] = p
            if sample > 0:
                total = total + largest
                reach[i, sample] = total
        k_targets = int(1)
        if total > wp.float64(0.0):  # also false for NaN: one target then
            k_targets = wp.max(1, int(wp.ceil(total / spacing)))
        take = wp.min(k_targets, steps - count)
        # pass 2: targets evenly spaced in reach, s interpolated between the dense samples
        step = total / wp.float64(k_targets)
        lower = int(0)
        for t in range(1, take + 1):
            r = wp.float64(t) * step
            if t == k_targets:
                r = total
            while lower < dense:  # Warp's `and` does not short-circuit: no reach[i, dense + 1] read
                if reach[i, lower + 1] > r:
                    break
                lower += 1
            s = wp.float64(1.0)
            if lower < dense:
                x0 = reach[i, lower]
                s0 = wp.float64(lower) / wp.float64(dense)
                s = s0
                if r != x0:
                    slope = (wp.float64(lower + 1) / wp.float64(dense) - s0) / (reach[i, lower + 1] - x0)
                    s = slope * (r - x0) + s0
            for d in range(n_dof):
                a = q_a[i, d]
                q_work[i, d] = float(wp.float64(a) + s * wp.float64(q_b[i, d] - a))
            chain_body_transforms(
                joint_order, joint_type, joint_parent, joint_child, joint_q_index, joint_q_scale, joint_q_offset,
                joint_qd_start, joint_X_p, joint_X_c, joint_axis, root_transform, q_work, i, body_work, i,
            )  # fmt: skip
            for k in range(n_tracked):
                targets[count + t - 1, i, k] = wp.transform_point(body_work[i, point_body[k]], point_local[k])
        count += take
        segment += 1
        for d in range(n_dof):
            q_a[i, d] = q_b[i, d]


def launch_plan_traversals(
    robot_arrays,
    point_body: wp.array,
    point_local: wp.array,
    sample_lo: wp.array,
    sample_hi: wp.array,
    traversal_key: wp.array,
    spacing: float,
    body_count: int,
    q_start: wp.array,
    targets: wp.array,
    temporaries: list | None = None,
    waypoint_index: wp.array | None = None,
) -> None:
    """Plan ``n = traversal_key.shape[0]`` traversals: ``q_start (n, n_dof)`` and ``targets (steps, n, n_tracked)``
    (``robot_arrays``: a ``mgwarp.robot.RobotArrays``; scratch is allocated here and, with ``temporaries``, appended
    to it, for a caller that must keep it alive until its stream has run the kernel). ``waypoint_index``
    ``(n, n_visited)`` int: the drawn waypoints each traversal visits (None: all, in order)."""
    n, n_dof = q_start.shape
    device = q_start.device
    R = robot_arrays
    if waypoint_index is None:  # empty: no memory the pool could hand out under the kernel, so not kept
        waypoint_index = wp.zeros((n, 0), dtype=int, device=device)

    def scratch(shape, dtype=float):
        a = wp.empty(shape, dtype=dtype, device=device)
        if temporaries is not None:
            temporaries.append(a)
        return a

    wp.launch(
        plan_traversal_targets,
        dim=n,
        inputs=[
            R.joint_order,
            R.joint_type,
            R.joint_parent,
            R.joint_child,
            R.joint_q_index,
            R.joint_q_scale,
            R.joint_q_offset,
            R.joint_qd_start,
            R.joint_X_p,
            R.joint_X_c,
            R.joint_axis,
            R.root_transform,
            point_body,
            point_local,
            sample_lo,
            sample_hi,
            traversal_key,
            wp.float64(spacing),
            waypoint_index,
            scratch((n, n_dof)),
            scratch((n, n_dof)),
            scratch((n, n_dof)),
            scratch((n, body_count), wp.transform),
            scratch((n, point_body.shape[0]), wp.vec3),
            scratch((n, DENSE + 1), wp.float64),
        ],
        outputs=[q_start, targets],
        device=device,
    )


def launch_draw_waypoints(
    traversal_key: wp.array, sample_lo: wp.array, sample_hi: wp.array, waypoints: wp.array
) -> None:
    """The planner's waypoints ``(n, n_waypoints, n_dof)`` of each traversal (for checks and plots)."""
    wp.launch(
        draw_traversal_waypoints,
        dim=waypoints.shape,
        inputs=[traversal_key, sample_lo, sample_hi],
        outputs=[waypoints],
        device=waypoints.device,
    )
