"""MP-sphere clearance, batched over worlds: self-contact between listed link pairs, and the table.

Every MP is a sphere of radius ``r``. The MPs are grouped by link into *slots* (the links that carry MPs):
``slot_points[slot_start[s]:slot_start[s + 1]]`` are the MP indices of slot ``s``.

Culling: each world's per-slot bounding spheres (centre: the mean of the slot's MPs; radius: the largest distance
of one of them to it) are computed first. A link pair is then scanned from the MPs of its larger link (one thread
per world and MP, an *entry*), and an MP whose distance to the other link's bounding sphere is at least
``max_distance`` skips that link's MPs entirely: the work is about one test per entry plus the MP pairs closer
than ``max_distance`` plus a bounding radius, not all ``N²`` pairs.

Per world and pair the smallest MP-centre distance below ``max_distance`` (``inf``: none that close) and the number
of MP pairs closer than ``contact_distance`` (``<= max_distance``) are reduced with atomics (min and integer add:
the results do not depend on the order threads run in). The table is the slab under the top face at
``table_top`` over the rectangle ``|x - cx| <= hx, |y - cy| <= hy``; an MP over that footprint reaches
``table_top - (z - r)`` into it (``mgwarp.control.tasks.table_depth``'s rule).

``eval_push_out_targets`` turns the same geometry into one-sided IK objectives: for each MP closer than a margin
to an MP of a link it is paired with, a target that far from that (nearest) MP, away from it; for each MP over the
table whose centre is below a floor height, a target at the floor.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def begin_clearance(
    # outputs
    pair_distance: wp.array2d[float],  # (n_worlds, n_pairs) set to inf
    pair_contacts: wp.array2d[int],  # (n_worlds, n_pairs) set to 0
    table_depth: wp.array[float],  # (n_worlds,) set to 0
    table_points: wp.array[int],  # (n_worlds,) set to 0
    nonfinite: wp.array[int],  # (n_worlds,) set to 0
):
    w, p = wp.tid()
    pair_distance[w, p] = wp.inf
    pair_contacts[w, p] = 0
    if p == 0:
        table_depth[w] = 0.0
        table_points[w] = 0
        nonfinite[w] = 0


@wp.kernel
def eval_slot_bounds(
    point_q: wp.array2d[wp.vec3],  # (n_worlds, n_points) MP centres [m]
    slot_start: wp.array[int],  # (n_slots + 1,)
    slot_points: wp.array[int],  # (n_slot_points,) MP indices, slot after slot
    point_radius: float,  # [m]
    has_table: int,  # 0: no table
    table_top: float,  # height of the table top [m]
    table_center: wp.vec2,  # (x, y) of the top's centre [m]
    table_half: wp.vec2,  # half extents of the top along x and y [m]
    # outputs
    slot_center: wp.array2d[wp.vec3],  # (n_worlds, n_slots) [m]
    slot_radius: wp.array2d[float],  # (n_worlds, n_slots) [m]
    table_depth: wp.array[float],  # (n_worlds,) max(., depth) [m]
    table_points: wp.array[int],  # (n_worlds,) += MPs reaching into the table
    nonfinite: wp.array[int],  # (n_worlds,) += non-finite MPs
):
    w, s = wp.tid()
    first, last = slot_start[s], slot_start[s + 1]
    c = wp.vec3(0.0)
    bad = int(0)
    deepest = float(0.0)
    inside = int(0)
    for k in range(first, last):
        p = point_q[w, slot_points[k]]
        if not wp.isfinite(p):
            bad += 1
            continue
        c += p
        if has_table != 0:
            if wp.abs(p[0] - table_center[0]) <= table_half[0] and wp.abs(p[1] - table_center[1]) <= table_half[1]:
                depth = table_top - (p[2] - point_radius)
                if depth > 0.0:
                    deepest = wp.max(deepest, depth)
                    inside += 1
    c = c / float(wp.max(last - first, 1))
    r = float(0.0)
    for k in range(first, last):
        r = wp.max(r, wp.length(point_q[w, slot_points[k]] - c))
    slot_center[w, s] = c
    slot_radius[w, s] = r
    if bad > 0:
        wp.atomic_add(nonfinite, w, bad)
    if inside > 0:
        wp.atomic_max(table_depth, w, deepest)
        wp.atomic_add(table_points, w, inside)


@wp.kernel
def eval_pair_clearance(
    point_q: wp.array2d[wp.vec3],  # (n_worlds, n_points) MP centres [m]
    slot_start: wp.array[int],  # (n_slots + 1,)
    slot_points: wp.array[int],  # (n_slot_points,)
    pair_slots: wp.array2d[int],  # (n_pairs, 2) (slot scanned by the entries, other slot)
    entry_pair: wp.array[int],  # (n_entries,) pair of each entry
    entry_point: wp.array[int],  # (n_entries,) its MP (on the pair's first slot)
    slot_center: wp.array2d[wp.vec3],  # (n_worlds, n_slots) [m]
    slot_radius: wp.array2d[float],  # (n_worlds, n_slots) [m]
    contact_distance: float,  # MP centres closer than this are in contact [m], <= max_distance
    max_distance: float,  # distances from this on are not resolved [m]
    # outputs
    pair_distance: wp.array2d[float],  # (n_worlds, n_pairs) min(., distance) [m]
    pair_contacts: wp.array2d[int],  # (n_worlds, n_pairs) += MP pairs in contact
):
    w, e = wp.tid()
    p = entry_pair[e]
    x = point_q[w, entry_point[e]]
    other = pair_slots[p, 1]
    if wp.length(x - slot_center[w, other]) - slot_radius[w, other] >= max_distance:
        return  # every MP of the other link is at least max_distance away
    best = max_distance
    count = int(0)
    for k in range(slot_start[other], slot_start[other + 1]):
        d = wp.length(x - point_q[w, slot_points[k]])
        best = wp.min(best, d)
        if d < contact_distance:
            count += 1
    if best < max_distance:
        wp.atomic_min(pair_distance, w, p, best)
    if count > 0:
        wp.atomic_add(pair_contacts, w, p, count)


@wp.kernel
def reduce_clearance(
    pair_distance: wp.array2d[float],  # (n_worlds, n_pairs) [m]
    pair_contacts: wp.array2d[int],  # (n_worlds, n_pairs)
    contact_distance: float,  # [m]
    nonfinite: wp.array[int],  # (n_worlds,)
    # outputs
    self_contacts: wp.array[int],  # (n_worlds,) MP pairs in contact, all pairs; -1: non-finite MPs
    self_overlap: wp.array[float],  # (n_worlds,) contact_distance - closest distance, >= 0 [m]; NaN: non-finite
    closest_pair: wp.array[int],  # (n_worlds,) pair of the closest distance; -1: none below max_distance
    closest_distance: wp.array[float],  # (n_worlds,) [m]; inf: none below max_distance; NaN: non-finite
    table_depth: wp.array[float],  # (n_worlds,) set to NaN for non-finite worlds [m]
):
    w = wp.tid()
    total = int(0)
    best = float(wp.inf)
    which = int(-1)
    for p in range(pair_distance.shape[1]):
        total += pair_contacts[w, p]
        if pair_distance[w, p] < best:
            best = pair_distance[w, p]
            which = p
    if nonfinite[w] > 0:
        self_contacts[w] = -1
        self_overlap[w] = wp.nan
        closest_pair[w] = -1
        closest_distance[w] = wp.nan
        table_depth[w] = wp.nan
        return
    self_contacts[w] = total
    self_overlap[w] = wp.max(contact_distance - best, 0.0)
    closest_pair[w] = which
    closest_distance[w] = best


def launch_clearance(
    point_q: wp.array,
    slot_start: wp.array,
    slot_points: wp.array,
    pair_slots: wp.array,
    entry_pair: wp.array,
    entry_point: wp.array,
    point_radius: float,
    contact_distance: float,
    max_distance: float,
    has_table: bool,
    table_top: float,
    table_center: tuple[float, float],
    table_half: tuple[float, float],
    slot_center: wp.array,
    slot_radius: wp.array,
    nonfinite: wp.array,
    pair_distance: wp.array,
    pair_contacts: wp.array,
    self_contacts: wp.array,
    self_overlap: wp.array,
    closest_pair: wp.array,
    closest_distance: wp.array,
    table_depth: wp.array,
    table_points: wp.array,
) -> None:
    """Self and table clearance of ``point_q (n_worlds, n_points)`` in four launches (no host synchronisation:
    capturable in a CUDA graph). Every output is overwritten; ``slot_center``, ``slot_radius`` ``(n_worlds,
    n_slots)`` and ``nonfinite`` ``(n_worlds,)`` are scratch. See the kernels for shapes and units."""
    n_worlds = point_q.shape[0]
    n_pairs, n_slots, n_entries = pair_slots.shape[0], slot_start.shape[0] - 1, entry_pair.shape[0]
    device = point_q.device
    if n_worlds == 0:
        return
    wp.launch(
        begin_clearance,
        dim=(n_worlds, max(n_pairs, 1)),
        outputs=[pair_distance, pair_contacts, table_depth, table_points, nonfinite],
        device=device,
    )
    if n_slots > 0:
        wp.launch(
            eval_slot_bounds,
            dim=(n_worlds, n_slots),
            inputs=[
                point_q,
                slot_start,
                slot_points,
                point_radius,
                int(has_table),
                table_top,
                wp.vec2(*table_center),
                wp.vec2(*table_half),
            ],
            outputs=[slot_center, slot_radius, table_depth, table_points, nonfinite],
            device=device,
        )
    if n_entries > 0:
        wp.launch(
            eval_pair_clearance,
            dim=(n_worlds, n_entries),
            inputs=[
                point_q,
                slot_start,
                slot_points,
                pair_slots,
                entry_pair,
                entry_point,
                slot_center,
                slot_radius,
                contact_distance,
                max_distance,
            ],
            outputs=[pair_distance, pair_contacts],
            device=device,
        )
    wp.launch(
        reduce_clearance,
        dim=n_worlds,
        inputs=[pair_distance, pair_contacts, contact_distance, nonfinite],
        outputs=[self_contacts, self_overlap, closest_pair, closest_distance, table_depth],
        device=device,
    )


@wp.kernel
def eval_push_out_targets(
    point_q: wp.array2d[wp.vec3],  # (n_worlds, n_points) MP centres [m]
    point_slot: wp.array[int],  # (n_points,) slot of each MP's link
    slot_start: wp.array[int],  # (n_slots + 1,)
    slot_points: wp.array[int],  # (n_slot_points,)
    partner_start: wp.array[int],  # (n_slots + 1,)
    partner_slot: wp.array[int],  # (n_partners,) slots paired with each slot, slot after slot
    slot_center: wp.array2d[wp.vec3],  # (n_worlds, n_slots) [m]
    slot_radius: wp.array2d[float],  # (n_worlds, n_slots) [m]
    self_mask: wp.array2d[int],  # (n_worlds, n_points) 1: the MP may get a self push-out target
    table_mask: wp.array2d[int],  # (n_worlds, n_points) 1: the MP may get a table target
    self_margin: float,  # MP-centre distance kept from paired links' MPs [m]
    has_table: int,
    table_floor: float,  # lowest MP-centre height over the table [m]
    table_center: wp.vec2,  # [m]
    table_half: wp.vec2,  # [m]
    self_weight: float,
    table_weight: float,
    # outputs
    target: wp.array2d[wp.vec3],  # (n_worlds, n_points) [m]; the MP's own position where inactive
    weight: wp.array2d[float],  # (n_worlds, n_points) 0 where inactive
):
    w, i = wp.tid()
    x = point_q[w, i]
    s = point_slot[i]
    delta = wp.vec3(0.0)
    wgt = float(0.0)
    if self_mask[w, i] != 0 and s >= 0:
        best = self_margin
        nearest = wp.vec3(0.0)
        centre = wp.vec3(0.0)
        found = int(0)
        for k in range(partner_start[s], partner_start[s + 1]):
            o = partner_slot[k]
            if wp.length(x - slot_center[w, o]) - slot_radius[w, o] >= best:
                continue
            for m in range(slot_start[o], slot_start[o + 1]):
                y = point_q[w, slot_points[m]]
                d = wp.length(x - y)
                if d < best:
                    best = d
                    nearest = y
                    centre = slot_center[w, o]
                    found = 1
        if found != 0:
            away = x - nearest
            if best < 1.0e-9:  # coincident centres: away from the other link's centre (up if that fails too)
                away = x - centre
                if wp.length(away) < 1.0e-9:
                    away = wp.vec3(0.0, 0.0, 1.0)
            delta = wp.normalize(away) * (self_margin - best)
            wgt = self_weight
    if has_table != 0 and table_mask[w, i] != 0:
        over = wp.abs(x[0] - table_center[0]) <= table_half[0] and wp.abs(x[1] - table_center[1]) <= table_half[1]
        if over and x[2] + delta[2] < table_floor:
            delta = wp.vec3(delta[0], delta[1], table_floor - x[2])
            wgt = wp.max(wgt, table_weight)
    target[w, i] = x + delta
    weight[w, i] = wgt


def launch_push_out_targets(
    point_q: wp.array,
    point_slot: wp.array,
    slot_start: wp.array,
    slot_points: wp.array,
    partner_start: wp.array,
    partner_slot: wp.array,
    slot_center: wp.array,
    slot_radius: wp.array,
    self_mask: wp.array,
    table_mask: wp.array,
    self_margin: float,
    has_table: bool,
    table_floor: float,
    table_center: tuple[float, float],
    table_half: tuple[float, float],
    self_weight: float,
    table_weight: float,
    target: wp.array,
    weight: wp.array,
) -> None:
    """Push-out targets ``(n_worlds, n_points)`` and weights of ``eval_push_out_targets``; ``slot_center`` and
    ``slot_radius`` must hold the bounding spheres of ``point_q`` (``eval_slot_bounds``)."""
    if point_q.shape[0] * point_q.shape[1] == 0:
        return
    wp.launch(
        eval_push_out_targets,
        dim=point_q.shape,
        inputs=[
            point_q,
            point_slot,
            slot_start,
            slot_points,
            partner_start,
            partner_slot,
            slot_center,
            slot_radius,
            self_mask,
            table_mask,
            self_margin,
            int(has_table),
            table_floor,
            wp.vec2(*table_center),
            wp.vec2(*table_half),
            self_weight,
            table_weight,
        ],
        outputs=[target, weight],
        device=point_q.device,
    )


def launch_slot_bounds(
    point_q: wp.array,
    slot_start: wp.array,
    slot_points: wp.array,
    slot_center: wp.array,
    slot_radius: wp.array,
    nonfinite: wp.array,
    table_depth: wp.array,
    table_points: wp.array,
) -> None:
    """The per-slot bounding spheres of ``point_q`` alone (``nonfinite`` zeroed, then counted; the table arrays are
    passed through untouched), for the push-out targets, which need them without the pair scan."""
    n_worlds, n_slots = point_q.shape[0], slot_start.shape[0] - 1
    if n_worlds * n_slots == 0:
        return
    nonfinite.zero_()
    wp.launch(
        eval_slot_bounds,
        dim=(n_worlds, n_slots),
        inputs=[point_q, slot_start, slot_points, 0.0, 0, 0.0, wp.vec2(0.0, 0.0), wp.vec2(0.0, 0.0)],
        outputs=[slot_center, slot_radius, table_depth, table_points, nonfinite],
        device=point_q.device,
    )


@wp.kernel
def accumulate_clearance(
    step: wp.array[int],  # (1,) index of this step (history row); advanced by advance_step
    pair_distance: wp.array2d[float],  # (n_worlds, n_pairs) this step's, from reduce_clearance's inputs [m]
    pair_contacts: wp.array2d[int],  # (n_worlds, n_pairs)
    self_contacts: wp.array[int],  # (n_worlds,) this step's; -1: non-finite
    self_overlap: wp.array[float],  # (n_worlds,) [m]
    closest_pair: wp.array[int],  # (n_worlds,)
    table_depth: wp.array[float],  # (n_worlds,) [m]
    press_depth: float,  # a step with table_depth above this is a table press [m]
    keep_history: int,  # 1: write the step's row of the history arrays (while step < their length)
    # outputs (accumulated over steps)
    pair_min_distance: wp.array2d[float],  # (n_worlds, n_pairs) min over steps [m]
    pair_contact_steps: wp.array2d[int],  # (n_worlds, n_pairs) steps with the pair in contact
    self_contact_steps: wp.array[int],  # (n_worlds,) steps with any self-contact (or non-finite MPs)
    self_overlap_max: wp.array[float],  # (n_worlds,) max over steps [m] (NaN sticks)
    table_depth_max: wp.array[float],  # (n_worlds,) [m]
    table_press_steps: wp.array[int],  # (n_worlds,)
    history_pair_distance: wp.array3d[float],  # (n_history, n_worlds, n_pairs) [m]
    history_self_contacts: wp.array2d[int],  # (n_history, n_worlds)
    history_self_overlap: wp.array2d[float],  # (n_history, n_worlds) [m]
    history_closest_pair: wp.array2d[int],  # (n_history, n_worlds)
    history_table_depth: wp.array2d[float],  # (n_history, n_worlds) [m]
):
    w, p = wp.tid()
    t = step[0]
    write = keep_history != 0 and t < history_self_contacts.shape[0]
    if p < pair_distance.shape[1]:
        pair_min_distance[w, p] = wp.min(pair_min_distance[w, p], pair_distance[w, p])
        if pair_contacts[w, p] > 0:
            pair_contact_steps[w, p] = pair_contact_steps[w, p] + 1
        if write:
            history_pair_distance[t, w, p] = pair_distance[w, p]
    if p == 0:
        if self_contacts[w] != 0:
            self_contact_steps[w] = self_contact_steps[w] + 1
        o = self_overlap[w]
        if wp.isnan(o) or wp.isnan(self_overlap_max[w]):
            self_overlap_max[w] = wp.nan
        else:
            self_overlap_max[w] = wp.max(self_overlap_max[w], o)
        d = table_depth[w]
        if wp.isnan(d) or wp.isnan(table_depth_max[w]):
            table_depth_max[w] = wp.nan
        else:
            table_depth_max[w] = wp.max(table_depth_max[w], d)
        if not (d <= press_depth):  # NaN counts as a press
            table_press_steps[w] = table_press_steps[w] + 1
        if write:
            history_self_contacts[t, w] = self_contacts[w]
            history_self_overlap[t, w] = o
            history_closest_pair[t, w] = closest_pair[w]
            history_table_depth[t, w] = d


@wp.kernel
def advance_step(
    # in/out
    step: wp.array[int],  # (1,)
):
    step[0] = step[0] + 1
