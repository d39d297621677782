"""Whole-body clearance: which link pairs of a robot may collide, and the MP-sphere clearance of a batch of worlds.

Every MP is a sphere of radius ``r`` (the scene's ``mp_radius``, 10 mm by default). Two MPs of links that can move
relative to each other are in self-contact when their centres are closer than ``2 r``; an MP is in the table when
its sphere reaches below the table top over the table's footprint.

- :func:`self_contact_pairs` lists the link pairs to check, from the kinematic tree (links at least ``min_joints``
  movable joints apart) and a start pose (pairs already touching there touch by design and are left out).
- :class:`Clearance` evaluates, on the device and batched over worlds (``kernels/clearance.py``), self-contact
  counts, depths and per-pair distances, and table penetration.
- :class:`ClearanceMonitor` is the per-control-step measurement of a batched runner: ``step(points)`` launches the
  clearance of every world and accumulates it on the device (no host synchronisation); ``read()`` / ``summary()``
  at the end.
- :func:`run_clearance` measures a whole recorded run ``(T, N, 3)`` at once, for reports.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import warp as wp

from .kernels.clearance import (
    accumulate_clearance,
    advance_step,
    launch_clearance,
    launch_push_out_targets,
    launch_slot_bounds,
)
from .kinematics import Kinematics
from .robot import Robot
from .skin import Skin

#: MP sphere radius [m], as the scene's default ``mp_radius``.
MP_RADIUS = 0.01
#: Movable joints between two links for their MPs to be checked against each other (the issue's measure).
MIN_JOINTS = 3


@dataclass(frozen=True)
class ExcludedPair:
    """A link pair that is not checked, and why.

    Attributes:
        links: ``(link_a, link_b)`` link indices, ``link_a < link_b``.
        names: Their names.
        joints_apart: Movable joints on the tree path between them.
        start_distance: Smallest MP-centre distance at the start pose [m] (``inf``: not measured).
        reason: Why the pair is left out.
    """

    links: tuple[int, int]
    names: tuple[str, str]
    joints_apart: int
    start_distance: float
    reason: str


@dataclass
class ContactPairs:
    """The link pairs whose MPs are checked for self-contact.

    Attributes:
        pairs: ``(n_pairs, 2)`` int32 link indices ``(a, b)``, ``a < b``, in increasing order.
        names: ``(name_a, name_b)`` of each pair.
        joints_apart: ``(n_pairs,)`` int32, movable joints on the tree path between the two links.
        start_distance: ``(n_pairs,)`` float64, smallest MP-centre distance at the start pose [m].
        excluded: The other pairs of links with MPs, each with its reason.
        links_without_points: Names of the links that carry no MP (they take part in no pair).
        min_joints: The ``min_joints`` the list was made with.
        radius: MP sphere radius [m].
        touch_distance: Pairs whose MP centres were closer than this at the start pose were excluded [m].
        q_start: ``(n_dof,)`` the start pose.
    """

    pairs: np.ndarray
    names: list[tuple[str, str]]
    joints_apart: np.ndarray
    start_distance: np.ndarray
    excluded: list[ExcludedPair]
    links_without_points: list[str]
    min_joints: int
    radius: float
    touch_distance: float
    q_start: np.ndarray = field(repr=False)

    @property
    def n_pairs(self) -> int:
        return len(self.pairs)

    def index(self, link_a: str, link_b: str) -> int:
        """Index of the pair of two links given by name (either order); raises ``KeyError`` saying why not."""
        for i, names in enumerate(self.names):
            if {link_a, link_b} == set(names):
                return i
        for ex in self.excluded:
            if {link_a, link_b} == set(ex.names):
                raise KeyError(f"pair {link_a}-{link_b} is not checked: {ex.reason}")
        raise KeyError(f"no checked pair {link_a}-{link_b} (links without MPs: {self.links_without_points})")

    def label(self, i: int) -> str:
        """``"link_a-link_b"`` of pair ``i``."""
        return "-".join(self.names[i])

    def to_dict(self) -> dict:
        """The settings and the pair list, as a manifest or a summary JSON records them."""
        return {
            "min_joints": self.min_joints,
            "radius": self.radius,
            "touch_distance": self.touch_distance,
            "q_start": [float(x) for x in self.q_start],
            "pairs": [list(n) for n in self.names],
        }

    def describe(self) -> str:
        """Human-readable list of the checked pairs and of the excluded ones that were excluded at the start
        pose (those fewer than ``min_joints`` apart are counted only)."""
        lines = [
            f"{self.n_pairs} link pairs checked (links >= {self.min_joints} movable joints apart, MP spheres of "
            f"{1e3 * self.radius:.1f} mm):"
        ]
        for i in range(self.n_pairs):
            lines.append(
                f"  {self.label(i):<44s} {self.joints_apart[i]} joints, {1e3 * self.start_distance[i]:6.1f} mm "
                "at the start pose"
            )
        near = [ex for ex in self.excluded if ex.joints_apart >= self.min_joints]
        if near:
            lines.append("excluded at the start pose:")
            lines += [f"  {'-'.join(ex.names):<44s} {ex.reason}" for ex in near]
        lines.append(f"{len(self.excluded) - len(near)} pairs fewer than {self.min_joints} movable joints apart")
        if self.links_without_points:
            lines.append("links without MPs: " + ", ".join(self.links_without_points))
        return "\n".join(lines)


def joints_apart(robot: Robot) -> np.ndarray:
    """``(body_count, body_count)`` int32: movable joints on the kinematic-tree path between each two links.

    The path from a link to the root carries the dofs of ``robot.body_dof_mask``; the path between two links is the
    symmetric difference of their root paths (each movable joint has one dof). Fixed joints do not count: links
    joined by them move as one.
    """
    mask = robot.body_dof_mask.astype(bool)
    return np.count_nonzero(mask[:, None, :] ^ mask[None, :, :], axis=2).astype(np.int32)


def link_distances(skin: Skin, points: np.ndarray) -> np.ndarray:
    """``(n_links, n_links)`` smallest MP-centre distance [m] between every two links of ``skin`` for one
    morphology ``points (N, 3)`` (``inf`` where a link has no MP; the diagonal is ``inf``)."""
    n_links = len(skin.link_names)
    out = np.full((n_links, n_links), np.inf)
    members = [np.flatnonzero(skin.link == b) for b in range(n_links)]
    p = np.asarray(points, dtype=np.float64)
    for a in range(n_links):
        for b in range(a + 1, n_links):
            if len(members[a]) and len(members[b]):
                d = np.linalg.norm(p[members[a]][:, None, :] - p[members[b]][None, :, :], axis=-1).min()
                out[a, b] = out[b, a] = d
    return out


def self_contact_pairs(
    robot: Robot,
    skin: Skin,
    min_joints: int = MIN_JOINTS,
    radius: float = MP_RADIUS,
    touch_distance: float | None = None,
    q_start: np.ndarray | None = None,
) -> ContactPairs:
    """The link pairs to check for self-contact, from the kinematic tree and a start pose.

    A pair of links is checked when both carry MPs, they are at least ``min_joints`` movable joints apart in the
    kinematic tree (:func:`joints_apart`), and no two of their MP centres are closer than ``touch_distance`` at
    ``q_start`` (links that touch there touch by design, e.g. a shoulder cap resting on the torso).

    Args:
        robot, skin: The robot and its skin.
        min_joints: Movable joints between two links for them to be checked (>= 1).
        radius: MP sphere radius [m].
        touch_distance: Start-pose exclusion distance between MP centres [m]; default ``2 * radius`` (the spheres
            touch).
        q_start: ``(n_dof,)`` start pose [rad or m]; default ``robot.neutral_q()``.

    Returns:
        The checked pairs, and the excluded ones with their reasons.

    Raises:
        ValueError: A bad ``min_joints``, ``radius``, ``touch_distance`` or ``q_start``.
    """
    skin.check_robot(robot)
    if int(min_joints) != min_joints or min_joints < 1:
        raise ValueError(f"min_joints must be an integer >= 1, got {min_joints}")
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a positive length [m], got {radius}")
    touch = 2.0 * float(radius) if touch_distance is None else float(touch_distance)
    if not (np.isfinite(touch) and touch >= 0):
        raise ValueError(f"touch_distance must be a length >= 0 [m], got {touch_distance}")
    q = robot.neutral_q() if q_start is None else np.asarray(q_start, dtype=np.float32).reshape(-1)
    if q.shape != (robot.dof_count,) or not np.isfinite(q).all():
        raise ValueError(f"q_start must be {robot.dof_count} finite joint coordinates, got shape {q.shape}")
    apart = joints_apart(robot)
    distance = link_distances(skin, Kinematics(robot, skin).points(q))
    has_points = np.bincount(skin.link, minlength=robot.body_count) > 0
    names = robot.link_names
    pairs, excluded = [], []
    for a in range(robot.body_count):
        for b in range(a + 1, robot.body_count):
            if not (has_points[a] and has_points[b]):
                continue
            k, d = int(apart[a, b]), float(distance[a, b])
            reason = None
            if k < min_joints:
                reason = f"{k} movable joints apart (< {min_joints})"
            elif d < touch:
                reason = (
                    f"MP centres {1e3 * d:.1f} mm apart at the start pose (< {1e3 * touch:.1f} mm): touching by design"
                )
            if reason is None:
                pairs.append((a, b, k, d))
            else:
                excluded.append(ExcludedPair((a, b), (names[a], names[b]), k, d, reason))
    return ContactPairs(
        pairs=np.array([(a, b) for a, b, _, _ in pairs], dtype=np.int32).reshape(-1, 2),
        names=[(names[a], names[b]) for a, b, _, _ in pairs],
        joints_apart=np.array([k for _, _, k, _ in pairs], dtype=np.int32),
        start_distance=np.array([d for _, _, _, d in pairs], dtype=np.float64),
        excluded=excluded,
        links_without_points=[names[b] for b in range(robot.body_count) if not has_points[b]],
        min_joints=int(min_joints),
        radius=float(radius),
        touch_distance=touch,
        q_start=q.copy(),
    )


# environment ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Table:
    """The table as the clearance sees it: a top face at ``top`` over the rectangle ``size`` centred at ``center``.

    The defaults are the scene's default table (``mgwarp.sim.SceneConfig``: ``table_height``, ``table_center`` and the
    first two of ``table_size``; a test keeps them equal).

    Attributes:
        top: Height of the table top [m].
        center: ``(x, y)`` of the top's centre [m].
        size: ``(x, y)`` extent of the top [m].
    """

    top: float = 0.75
    center: tuple[float, float] = (0.45, 0.0)
    size: tuple[float, float] = (0.5, 1.0)

    def __post_init__(self) -> None:
        values = [self.top, *self.center, *self.size]
        if len(self.center) != 2 or len(self.size) != 2 or not np.isfinite(values).all() or min(self.size) <= 0:
            raise ValueError(f"a table needs a finite top, (x, y) centre and positive (x, y) size, got {self}")

    @classmethod
    def of_scene(cls, scene) -> Table:
        """The table of a scene (anything with ``table_height``, ``table_center`` and ``table_size``)."""
        return cls(
            float(scene.table_height), tuple(map(float, scene.table_center)), tuple(map(float, scene.table_size[:2]))
        )

    def to_dict(self) -> dict:
        return {"top": self.top, "center": list(self.center), "size": list(self.size)}

    @classmethod
    def from_dict(cls, data: dict) -> Table:
        return cls(float(data["top"]), tuple(data["center"]), tuple(data["size"]))

    def depth(self, points: np.ndarray, radius: float = MP_RADIUS) -> np.ndarray:
        """Deepest reach [m] of an MP sphere below the top over the footprint, per morphology (0: none), in numpy:
        ``points (..., N, 3)`` -> ``(...)``."""
        p = np.asarray(points, dtype=np.float64)
        over = (np.abs(p[..., 0] - self.center[0]) <= self.size[0] / 2) & (
            np.abs(p[..., 1] - self.center[1]) <= self.size[1] / 2
        )
        return np.where(over, self.top - (p[..., 2] - radius), 0.0).max(axis=-1, initial=0.0).clip(min=0.0)


# the clearance kernel's host side ---------------------------------------------------------------------------------
@dataclass
class ClearanceArrays:
    """The clearance of ``n_worlds`` morphologies as Warp arrays on the device (``Clearance.launch`` fills them).

    Attributes:
        pair_distance: ``(n_worlds, n_pairs)`` float32 smallest MP-centre distance of each checked link pair [m];
            ``inf`` where none is closer than ``max_distance``.
        pair_contacts: ``(n_worlds, n_pairs)`` int32 MP pairs of each link pair closer than ``contact_distance``.
        self_contacts: ``(n_worlds,)`` int32 MP pairs in self-contact over all link pairs; -1: non-finite MPs.
        self_overlap: ``(n_worlds,)`` float32 ``contact_distance`` minus the closest distance, 0 when clear [m]
            (with the default ``contact_distance = 2 r``: how deep two MP spheres overlap); NaN: non-finite MPs.
        closest_pair: ``(n_worlds,)`` int32 index of the link pair with the closest MPs; -1: none below
            ``max_distance``.
        closest_distance: ``(n_worlds,)`` float32 its distance [m] (``inf``: none below ``max_distance``).
        table_depth: ``(n_worlds,)`` float32 deepest reach of an MP sphere into the table [m] (0: none; NaN:
            non-finite MPs).
        table_points: ``(n_worlds,)`` int32 MPs reaching into the table.
    """

    pair_distance: wp.array
    pair_contacts: wp.array
    self_contacts: wp.array
    self_overlap: wp.array
    closest_pair: wp.array
    closest_distance: wp.array
    table_depth: wp.array
    table_points: wp.array
    slot_center: wp.array = field(repr=False)
    slot_radius: wp.array = field(repr=False)
    nonfinite: wp.array = field(repr=False)

    RESULTS = (
        "pair_distance",
        "pair_contacts",
        "self_contacts",
        "self_overlap",
        "closest_pair",
        "closest_distance",
        "table_depth",
        "table_points",
    )


@dataclass
class ClearanceResult:
    """``ClearanceArrays``' results as numpy arrays (numpy in) or torch tensors (torch in); same names, shapes
    and units. ``in_self_contact`` ``(n_worlds,)`` bool: any MP pair in self-contact."""

    pair_distance: Any
    pair_contacts: Any
    self_contacts: Any
    self_overlap: Any
    closest_pair: Any
    closest_distance: Any
    table_depth: Any
    table_points: Any

    @property
    def in_self_contact(self):
        return self.self_contacts > 0


class Clearance:
    """MP-sphere clearance of a skin's morphologies, batched over worlds (``kernels/clearance.py``).

    Args:
        skin: The skin (MP links and count).
        pairs: The link pairs to check (:func:`self_contact_pairs`).
        table: The table (None: no environment check).
        radius: MP sphere radius [m]; default ``pairs.radius``.
        contact_distance: MP centres closer than this are in self-contact [m]; default ``2 * radius``.
        max_distance: Per-pair distances are resolved below this [m] (culling; ``>= contact_distance``).
        device: Warp device.

    ``launch(points, out)`` is the device path (Warp arrays in and out, no synchronisation, capturable);
    ``evaluate(points)`` takes numpy arrays or torch tensors and returns a :class:`ClearanceResult`;
    ``push_out_targets(points, ...)`` gives one-sided IK objectives.
    """

    def __init__(
        self,
        skin: Skin,
        pairs: ContactPairs,
        table: Table | None = Table(),
        radius: float | None = None,
        contact_distance: float | None = None,
        max_distance: float = 0.1,
        device: wp.context.Devicelike = "cpu",
    ):
        self.radius = float(pairs.radius if radius is None else radius)
        self.contact_distance = float(2.0 * self.radius if contact_distance is None else contact_distance)
        self.max_distance = float(max_distance)
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"radius must be a positive length [m], got {radius}")
        if not (np.isfinite(self.contact_distance) and 0 <= self.contact_distance <= self.max_distance):
            raise ValueError(
                f"need 0 <= contact_distance <= max_distance [m], got {self.contact_distance} and {self.max_distance}"
            )
        if len(pairs.pairs) and pairs.pairs.max() >= len(skin.link_names):
            raise ValueError("the pair list refers to links the skin does not have")
        self.skin, self.pairs, self.table = skin, pairs, table
        self.device = wp.get_device(device)
        counts = np.bincount(skin.link, minlength=len(skin.link_names))
        links = np.flatnonzero(counts)  # slots: the links that carry MPs
        slot_of_link = np.full(len(skin.link_names), -1, dtype=np.int32)
        slot_of_link[links] = np.arange(len(links), dtype=np.int32)
        order = np.argsort(slot_of_link[skin.link], kind="stable").astype(np.int32)
        start = np.concatenate([[0], np.cumsum(counts[links])]).astype(np.int32)
        pair_slots = slot_of_link[pairs.pairs].reshape(-1, 2)
        if (pair_slots < 0).any():
            raise ValueError("every link of the pair list must carry MPs of this skin")
        bigger_first = counts[links[pair_slots[:, 0]]] < counts[links[pair_slots[:, 1]]]
        pair_slots[bigger_first] = pair_slots[bigger_first, ::-1]  # entries on the larger link: shorter inner loops
        entry_pair = np.repeat(np.arange(len(pair_slots), dtype=np.int32), counts[links[pair_slots[:, 0]]])
        entry_point = (
            np.concatenate([order[start[s] : start[s + 1]] for s in pair_slots[:, 0]]).astype(np.int32)
            if len(pair_slots)
            else np.zeros(0, dtype=np.int32)
        )
        partners = [
            sorted({int(b) for a, b in pair_slots if a == s} | {int(a) for a, b in pair_slots if b == s})
            for s in range(len(links))
        ]
        partner_start = np.concatenate([[0], np.cumsum([len(p) for p in partners])]).astype(np.int32)
        partner_slot = np.array([o for p in partners for o in p], dtype=np.int32)
        dev = self.device

        def arr(x, dtype=int):
            return wp.array(np.ascontiguousarray(x), dtype=dtype, device=dev)

        self.n_slots = len(links)
        self._slot_start, self._slot_points, self._point_slot = arr(start), arr(order), arr(slot_of_link[skin.link])
        self._pair_slots = wp.array(pair_slots.astype(np.int32).reshape(-1, 2), dtype=int, device=dev)
        self._entry_pair, self._entry_point = arr(entry_pair), arr(entry_point)
        self._partner_start, self._partner_slot = arr(partner_start), arr(partner_slot)
        self._arrays: dict[int, ClearanceArrays] = {}

    @property
    def n_entries(self) -> int:
        """Threads per world of the pair scan (the MPs of each pair's larger link)."""
        return self._entry_pair.shape[0]

    def allocate(self, n_worlds: int) -> ClearanceArrays:
        """Output (and scratch) arrays for ``n_worlds`` worlds on the device."""
        dev, n_pairs = self.device, self.pairs.n_pairs

        def a(shape, dtype):
            return wp.zeros(shape, dtype=dtype, device=dev)

        return ClearanceArrays(
            pair_distance=a((n_worlds, n_pairs), float),
            pair_contacts=a((n_worlds, n_pairs), int),
            self_contacts=a(n_worlds, int),
            self_overlap=a(n_worlds, float),
            closest_pair=a(n_worlds, int),
            closest_distance=a(n_worlds, float),
            table_depth=a(n_worlds, float),
            table_points=a(n_worlds, int),
            slot_center=a((n_worlds, self.n_slots), wp.vec3),
            slot_radius=a((n_worlds, self.n_slots), float),
            nonfinite=a(n_worlds, int),
        )

    def launch(self, points: wp.array, out: ClearanceArrays) -> None:
        """Fill ``out`` (from :meth:`allocate`) with the clearance of ``points`` ``(n_worlds, n_points)`` vec3 [m]
        on the device: four launches, no host work."""
        if points.ndim != 2 or points.shape[1] != self.skin.n_points or points.dtype != wp.vec3:
            raise ValueError(f"points must be a (n_worlds, {self.skin.n_points}) vec3 array, got {points.shape}")
        t = self.table
        launch_clearance(
            points,
            self._slot_start,
            self._slot_points,
            self._pair_slots,
            self._entry_pair,
            self._entry_point,
            self.radius,
            self.contact_distance,
            self.max_distance,
            t is not None,
            0.0 if t is None else t.top,
            (0.0, 0.0) if t is None else t.center,
            (0.0, 0.0) if t is None else (t.size[0] / 2, t.size[1] / 2),
            out.slot_center,
            out.slot_radius,
            out.nonfinite,
            out.pair_distance,
            out.pair_contacts,
            out.self_contacts,
            out.self_overlap,
            out.closest_pair,
            out.closest_distance,
            out.table_depth,
            out.table_points,
        )

    def _points(self, points) -> tuple[wp.array, bool, bool]:
        """``points`` ``(n_worlds, N, 3)`` or ``(N, 3)`` as a Warp vec3 array; (array, was torch, was 2-D)."""
        n = self.skin.n_points
        shape = tuple(points.shape)
        if len(shape) not in (2, 3) or shape[-2:] != (n, 3):
            raise ValueError(f"points must have shape ({n}, 3) or (n_worlds, {n}, 3), got {shape}")
        if _is_torch(points):
            import torch

            t = points.detach().reshape(-1, n, 3).to(device=wp.device_to_torch(self.device), dtype=torch.float32)
            return wp.from_torch(t.contiguous(), dtype=wp.vec3), True, len(shape) == 2
        a = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, n, 3))
        return wp.array(a, dtype=wp.vec3, device=self.device), False, len(shape) == 2

    def _cached(self, n_worlds: int) -> ClearanceArrays:
        if n_worlds not in self._arrays:
            self._arrays[n_worlds] = self.allocate(n_worlds)
        return self._arrays[n_worlds]

    def evaluate(self, points) -> ClearanceResult:
        """The clearance of morphologies ``points`` ``(n_worlds, N, 3)`` (or one, ``(N, 3)``) [m], numpy or torch.

        Raises:
            ValueError: A shape that is not the skin's, or non-finite MPs (naming the worlds).
        """
        q, torch_in, single = self._points(points)
        out = self._cached(q.shape[0])
        self.launch(q, out)
        bad = np.flatnonzero(out.nonfinite.numpy())
        if bad.size:
            raise ValueError(f"points of worlds {bad[:10].tolist()} contain NaN or inf")
        values = {}
        for name in ClearanceArrays.RESULTS:
            a = getattr(out, name)
            v = wp.to_torch(a).clone() if torch_in else a.numpy().copy()
            values[name] = v[0] if single else v
        return ClearanceResult(**values)

    def push_out_targets(
        self,
        points,
        self_margin: float = 0.03,
        table_clearance: float = 0.0,
        self_mask=None,
        table_mask=None,
        self_weight: float = 1.0,
        table_weight: float = 1.0,
    ):
        """One-sided clearance objectives for an IK: push-out targets and weights of every MP.

        An MP closer than ``self_margin`` (centre to centre) to an MP of a link it is paired with gets a target
        ``self_margin`` from the nearest such MP, straight away from it, with weight ``self_weight``; an MP over the
        table's footprint whose centre is lower than ``table.top + radius + table_clearance`` gets its target
        raised to that height (weight at least ``table_weight``). Other MPs get their own position and weight 0,
        so feeding every MP is harmless; the push planner feeds such targets to its DLS IK with its other
        objectives (as ``mgwarp.control.planner``'s object clearance).

        Args:
            points: MP centres ``(n_worlds, N, 3)`` or ``(N, 3)`` [m], numpy or torch.
            self_margin: MP-centre distance kept between paired links [m] (``2 * radius``: the spheres touch).
            table_clearance: Gap kept between MP spheres and the table top [m].
            self_mask, table_mask: ``(N,)`` or ``(n_worlds, N)`` bool, the MPs that may get each kind of target
                (default all; e.g. leave out the MPs meant to touch the table).
            self_weight, table_weight: Weights of active targets (>= 0).

        Returns:
            ``(targets, weights)``: ``(n_worlds, N, 3)`` [m] and ``(n_worlds, N)`` (without the world axis for
            ``(N, 3)`` input), numpy or torch as ``points``.
        """
        for name, v in (("self_margin", self_margin), ("self_weight", self_weight), ("table_weight", table_weight)):
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v}")
        if not np.isfinite(table_clearance):
            raise ValueError(f"table_clearance must be finite [m], got {table_clearance}")
        q, torch_in, single = self._points(points)
        n_worlds, n = q.shape
        out = self._cached(n_worlds)
        launch_slot_bounds(
            q, self._slot_start, self._slot_points, out.slot_center, out.slot_radius, out.nonfinite,
            out.table_depth, out.table_points,
        )  # fmt: skip
        bad = np.flatnonzero(out.nonfinite.numpy())
        if bad.size:
            raise ValueError(f"points of worlds {bad[:10].tolist()} contain NaN or inf")
        masks = [self._mask(m, n_worlds, name) for m, name in ((self_mask, "self_mask"), (table_mask, "table_mask"))]
        targets = wp.empty((n_worlds, n), dtype=wp.vec3, device=self.device)
        weights = wp.empty((n_worlds, n), dtype=float, device=self.device)
        t = self.table
        launch_push_out_targets(
            q,
            self._point_slot,
            self._slot_start,
            self._slot_points,
            self._partner_start,
            self._partner_slot,
            out.slot_center,
            out.slot_radius,
            masks[0],
            masks[1],
            float(self_margin),
            t is not None,
            0.0 if t is None else t.top + self.radius + float(table_clearance),
            (0.0, 0.0) if t is None else t.center,
            (0.0, 0.0) if t is None else (t.size[0] / 2, t.size[1] / 2),
            float(self_weight),
            float(table_weight),
            targets,
            weights,
        )
        if torch_in:
            tg, wt = wp.to_torch(targets), wp.to_torch(weights)
        else:
            tg, wt = targets.numpy(), weights.numpy()
        return (tg[0], wt[0]) if single else (tg, wt)

    def _mask(self, mask, n_worlds: int, name: str) -> wp.array:
        n = self.skin.n_points
        if mask is None:
            return wp.ones((n_worlds, n), dtype=int, device=self.device)
        m = mask.detach().cpu().numpy() if _is_torch(mask) else np.asarray(mask)
        if m.shape not in ((n,), (n_worlds, n)):
            raise ValueError(f"{name} must have shape ({n},) or ({n_worlds}, {n}), got {m.shape}")
        m = np.broadcast_to(m.astype(bool), (n_worlds, n)).astype(np.int32)
        return wp.array(np.ascontiguousarray(m), dtype=int, device=self.device)


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


# per control step, accumulated on the device ----------------------------------------------------------------------
class ClearanceMonitor:
    """The clearance of ``n_worlds`` worlds at every control step, accumulated on the device.

    Per step, :meth:`step` launches :meth:`Clearance.launch` on the worlds' MP centres and folds the result into
    running totals (and, with ``history_steps``, into per-step rows): no host synchronisation, no allocation, so
    a runner can call it inside a captured CUDA graph (the step index lives on the device). :meth:`read` copies
    everything to the host once, at the end.

    Args:
        clearance: The clearance evaluator (skin, pair list, table, radius, thresholds, device).
        n_worlds: Worlds per step.
        history_steps: Steps whose per-step values are kept (0: totals only). Steps past it still count in the
            totals.
        press_depth: A step whose deepest table reach exceeds this is a table press [m] (``run_task``'s 1 mm).

    Totals (device arrays, ``(n_worlds, ...)``): ``self_contact_steps``, ``self_overlap_max`` [m],
    ``pair_min_distance`` ``(n_worlds, n_pairs)`` [m] (``inf``: never closer than ``max_distance``),
    ``pair_contact_steps`` ``(n_worlds, n_pairs)``, ``table_depth_max`` [m], ``table_press_steps``; history
    (``(history_steps, n_worlds, ...)``): ``history_pair_distance``, ``history_self_contacts``,
    ``history_self_overlap``, ``history_closest_pair``, ``history_table_depth``. ``current`` holds the last
    step's :class:`ClearanceArrays`.
    """

    TOTALS = (
        "self_contact_steps",
        "self_overlap_max",
        "pair_min_distance",
        "pair_contact_steps",
        "table_depth_max",
        "table_press_steps",
    )
    HISTORY = (
        "history_pair_distance",
        "history_self_contacts",
        "history_self_overlap",
        "history_closest_pair",
        "history_table_depth",
    )

    def __init__(self, clearance: Clearance, n_worlds: int, history_steps: int = 0, press_depth: float = 1e-3):
        if n_worlds < 1 or history_steps < 0:
            raise ValueError(f"need n_worlds >= 1 and history_steps >= 0, got {n_worlds}, {history_steps}")
        if not (np.isfinite(press_depth) and press_depth >= 0):
            raise ValueError(f"press_depth must be a length >= 0 [m], got {press_depth}")
        self.clearance, self.n_worlds = clearance, int(n_worlds)
        self.history_steps, self.press_depth = int(history_steps), float(press_depth)
        dev, n_pairs, h = clearance.device, clearance.pairs.n_pairs, max(int(history_steps), 1)
        self.current = clearance.allocate(self.n_worlds)
        self.steps = wp.zeros(1, dtype=int, device=dev)
        self.pair_min_distance = wp.zeros((n_worlds, n_pairs), dtype=float, device=dev)
        self.pair_contact_steps = wp.zeros((n_worlds, n_pairs), dtype=int, device=dev)
        self.self_contact_steps = wp.zeros(n_worlds, dtype=int, device=dev)
        self.self_overlap_max = wp.zeros(n_worlds, dtype=float, device=dev)
        self.table_depth_max = wp.zeros(n_worlds, dtype=float, device=dev)
        self.table_press_steps = wp.zeros(n_worlds, dtype=int, device=dev)
        self.history_pair_distance = wp.zeros((h, n_worlds, n_pairs), dtype=float, device=dev)
        self.history_self_contacts = wp.zeros((h, n_worlds), dtype=int, device=dev)
        self.history_self_overlap = wp.zeros((h, n_worlds), dtype=float, device=dev)
        self.history_closest_pair = wp.zeros((h, n_worlds), dtype=int, device=dev)
        self.history_table_depth = wp.zeros((h, n_worlds), dtype=float, device=dev)
        self.reset()

    def reset(self) -> None:
        """Forget every step (totals, history and the step count)."""
        self.steps.zero_()
        self.pair_min_distance.fill_(np.inf)
        for a in (self.pair_contact_steps, self.self_contact_steps, self.self_overlap_max):
            a.zero_()
        for a in (self.table_depth_max, self.table_press_steps):
            a.zero_()
        for name in self.HISTORY:
            getattr(self, name).zero_()

    def step(self, points) -> ClearanceArrays:
        """Measure one step: ``points`` ``(n_worlds, N)`` vec3 Warp array, or a ``(n_worlds, N, 3)`` float32
        torch tensor on the clearance's device (viewed zero-copy) [m]. Returns this step's arrays (``current``,
        overwritten by the next step)."""
        q = points
        if _is_torch(points):
            q = wp.from_torch(points, dtype=wp.vec3)  # a (E, N, 3) tensor viewed as (E, N) vec3, zero-copy
        if q.shape[0] != self.n_worlds:
            raise ValueError(f"the monitor has {self.n_worlds} worlds, got points of {q.shape[0]}")
        c, out = self.clearance, self.current
        c.launch(q, out)
        wp.launch(
            accumulate_clearance,
            dim=(self.n_worlds, max(c.pairs.n_pairs, 1)),
            inputs=[
                self.steps,
                out.pair_distance,
                out.pair_contacts,
                out.self_contacts,
                out.self_overlap,
                out.closest_pair,
                out.table_depth,
                self.press_depth,
                int(self.history_steps > 0),
            ],
            outputs=[
                self.pair_min_distance,
                self.pair_contact_steps,
                self.self_contact_steps,
                self.self_overlap_max,
                self.table_depth_max,
                self.table_press_steps,
                *(getattr(self, name) for name in self.HISTORY),
            ],
            device=c.device,
        )
        wp.launch(advance_step, dim=1, outputs=[self.steps], device=c.device)
        return out

    def read(self) -> dict[str, np.ndarray]:
        """Everything on the host (one synchronisation): ``steps`` (int), the totals and, with a history, its rows
        for the steps measured (at most ``history_steps``)."""
        steps = int(self.steps.numpy()[0])
        out: dict = {"steps": steps}
        out.update({name: getattr(self, name).numpy() for name in self.TOTALS})
        if self.history_steps:
            n = min(steps, self.history_steps)
            out.update({name[len("history_") :]: getattr(self, name).numpy()[:n] for name in self.HISTORY})
        return out

    def summary(self, world: int = 0, top: int = 5) -> dict:
        """One world's numbers as a summary JSON records them (see :func:`clearance_summary`)."""
        r = self.read()
        return clearance_summary(
            self.clearance.pairs,
            steps=r["steps"],
            self_contact_steps=int(r["self_contact_steps"][world]),
            self_overlap_max=float(r["self_overlap_max"][world]),
            pair_min_distance=r["pair_min_distance"][world],
            pair_contact_steps=r["pair_contact_steps"][world],
            table_depth_max=float(r["table_depth_max"][world]),
            table_press_steps=int(r["table_press_steps"][world]),
            contact_distance=self.clearance.contact_distance,
            top=top,
        )


def clearance_summary(
    pairs: ContactPairs,
    steps: int,
    self_contact_steps: int,
    self_overlap_max: float,
    pair_min_distance: np.ndarray,
    pair_contact_steps: np.ndarray,
    table_depth_max: float,
    table_press_steps: int,
    contact_distance: float,
    top: int = 5,
) -> dict:
    """The clearance of one run as a summary JSON records it (lengths in mm): ``self_contact_steps``,
    ``self_overlap_max_mm``, ``table_depth_max_mm``, ``table_press_steps``, ``self_contact_distance_mm``, and
    ``closest_pairs``: the ``top`` link pairs that came closest, each with its smallest MP-centre distance and its
    steps in contact (pairs never closer than the culling distance are left out)."""
    order = np.argsort(pair_min_distance, kind="stable")
    closest = [
        {
            "pair": pairs.label(int(i)),
            "min_distance_mm": float(1e3 * pair_min_distance[i]),
            "contact_steps": int(pair_contact_steps[i]),
        }
        for i in order[:top]
        if np.isfinite(pair_min_distance[i])
    ]
    return {
        "clearance_steps": int(steps),
        "self_contact_steps": int(self_contact_steps),
        "self_overlap_max_mm": float(1e3 * self_overlap_max),
        "self_contact_distance_mm": float(1e3 * contact_distance),
        "closest_pairs": closest,
        "table_depth_max_mm": float(1e3 * table_depth_max),
        "table_press_steps": int(table_press_steps),
    }


@dataclass
class RunClearance:
    """The clearance of every step of a recorded run (:func:`run_clearance`); the fields of
    :class:`ClearanceResult`, each with a leading ``(T,)`` step axis, as numpy arrays."""

    pair_distance: np.ndarray
    pair_contacts: np.ndarray
    self_contacts: np.ndarray
    self_overlap: np.ndarray
    closest_pair: np.ndarray
    closest_distance: np.ndarray
    table_depth: np.ndarray
    table_points: np.ndarray
    contact_distance: float

    @property
    def in_self_contact(self) -> np.ndarray:
        return self.self_contacts > 0

    def arrays(self) -> dict[str, np.ndarray]:
        """The per-step arrays by name (for ``np.savez``)."""
        return {name: getattr(self, name) for name in ClearanceArrays.RESULTS}

    def summary(self, pairs: ContactPairs, press_depth: float = 1e-3, top: int = 5) -> dict:
        """As :func:`clearance_summary` (the same numbers a :class:`ClearanceMonitor` gives)."""
        finite = np.isfinite(self.pair_distance)
        return clearance_summary(
            pairs,
            steps=len(self.self_contacts),
            self_contact_steps=int(np.count_nonzero(self.self_contacts != 0)),
            self_overlap_max=float(self.self_overlap.max(initial=0.0)),
            pair_min_distance=np.where(finite, self.pair_distance, np.inf).min(axis=0, initial=np.inf),
            pair_contact_steps=(self.pair_contacts > 0).sum(axis=0),
            table_depth_max=float(self.table_depth.max(initial=0.0)),
            table_press_steps=int(np.count_nonzero(~(self.table_depth <= press_depth))),
            contact_distance=self.contact_distance,
            top=top,
        )


def run_clearance(
    points,
    skin: Skin,
    pairs: ContactPairs,
    table: Table | None = Table(),
    chunk: int = 4096,
    device: wp.context.Devicelike = "cpu",
    **clearance_kwargs,
) -> RunClearance:
    """The clearance of every step of a recorded run: ``points`` ``(T, N, 3)`` MP centres [m] (numpy or torch),
    measured ``chunk`` steps at a time as worlds of one :class:`Clearance` (``clearance_kwargs``: its
    ``radius``, ``contact_distance``, ``max_distance``). Raises ``ValueError`` on non-finite MPs."""
    clearance = Clearance(skin, pairs, table=table, device=device, **clearance_kwargs)
    p = points.detach().cpu().numpy() if _is_torch(points) else np.asarray(points, dtype=np.float32)
    if p.ndim != 3:
        raise ValueError(f"points must be (T, N, 3), got shape {p.shape}")
    parts = [clearance.evaluate(p[i : i + chunk]) for i in range(0, len(p), max(int(chunk), 1))]
    values = {
        name: np.concatenate([getattr(r, name) for r in parts])
        if parts
        else np.zeros((0, pairs.n_pairs) if name.startswith("pair_") else 0)
        for name in ClearanceArrays.RESULTS
    }
    return RunClearance(**values, contact_distance=clearance.contact_distance)


# clearance as IK objectives -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ClearanceObjective:
    """One-sided clearance objectives for the DLS IK (``IKSolver(clearance=...)``), active only inside a margin.

    Every IK iteration, each MP ``i`` (of ``self_points``) whose centre is closer than ``self_margin`` to an MP of
    a link its own link is paired with (``pairs``) gets a target ``self_margin`` from the nearest such MP ``j``,
    straight away from it (weight ``self_weight``); each MP (of ``table_points``) over the table whose centre is
    lower than ``floor = table.top + radius + table_clearance`` gets its target raised to the floor (weight at
    least ``table_weight``). These targets enter the same normal equations as the IK's own, so the step solves
    ``min Σ w |t − x|² + E_c`` with ``E_c = ½ Σ_i w_s (m − d_i)₊² + ½ Σ_i w_t (floor − z_i)₊²`` (the partner
    MP held where it is for its ``i``: each MP of a close pair is pushed, so both links move apart). Outside the
    margins every weight is 0 and the solve is the plain one, bit for bit.

    Attributes:
        pairs: The link pairs kept apart (:func:`self_contact_pairs`).
        table: The table (None: no table term).
        radius: MP sphere radius [m]; default ``pairs.radius``.
        self_margin: MP-centre distance kept between paired links [m] (``2 r``: the spheres touch).
        table_clearance: Gap kept between MP spheres and the table top [m] (< 0 lets them dip in).
        self_weight, table_weight: Weights of active targets (the IK's own targets usually weigh 1 each).
        self_points, table_points: Skin indices of the MPs that get each kind of target (None: all; an empty
            list switches that term off).
        max_distance: Culling distance of the clearance kernel [m].
        skin: The MPs whose clearance is kept (None: the solver's own skin; give the robot's skin to a solver
            whose "skin" is a few target points, as the push planner's).
    """

    pairs: ContactPairs
    table: Table | None = Table()
    radius: float | None = None
    self_margin: float = 0.025
    table_clearance: float = 0.0
    self_weight: float = 50.0
    table_weight: float = 50.0
    self_points: Any = None
    table_points: Any = None
    max_distance: float = 0.1
    skin: Skin | None = None

    def __post_init__(self) -> None:
        for name in ("self_margin", "self_weight", "table_weight"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v}")
        if not np.isfinite(self.table_clearance):
            raise ValueError(f"table_clearance must be finite [m], got {self.table_clearance}")

    def to_dict(self) -> dict:
        return {
            "pairs": self.pairs.to_dict(),
            "table": None if self.table is None else self.table.to_dict(),
            "radius": self.pairs.radius if self.radius is None else self.radius,
            "self_margin": self.self_margin,
            "table_clearance": self.table_clearance,
            "self_weight": self.self_weight,
            "table_weight": self.table_weight,
        }

    def masks(self, n_points: int) -> tuple[np.ndarray, np.ndarray]:
        """``(n_points,)`` int32 masks of the MPs that get self and table targets."""
        out = []
        for idx in (self.self_points, self.table_points):
            m = np.ones(n_points, dtype=np.int32)
            if idx is not None:
                m[:] = 0
                m[np.asarray(idx, dtype=np.int64).reshape(-1)] = 1
            out.append(m)
        return out[0], out[1]


class ClearanceTerm:
    """The device side of a :class:`ClearanceObjective` for ``batch`` IK problems: every iteration,
    :meth:`launch` computes all MPs' world positions from ``body_q``, their bounding spheres per link and their
    push-out targets and weights (``kernels/clearance.py``), as extra targets for ``launch_accumulate``."""

    def __init__(self, objective: ClearanceObjective, skin: Skin, batch: int, device, body_slot: np.ndarray):
        self.objective = objective
        skin = objective.skin if objective.skin is not None else skin
        self.clearance = Clearance(
            skin,
            objective.pairs,
            table=objective.table,
            radius=objective.radius,
            max_distance=objective.max_distance,
            device=device,
        )
        dev, n = self.clearance.device, skin.n_points
        self.link, self.local, _ = skin.arrays(dev)
        self.body = wp.array(skin.link[None].astype(np.int32), dtype=int, device=dev)  # (1, N)
        self.slot = wp.array(body_slot[skin.link][None].astype(np.int32), dtype=int, device=dev)  # (1, N)
        self.local2 = wp.array(skin.local_position[None].astype(np.float32), dtype=wp.vec3, device=dev)
        self_mask, table_mask = objective.masks(n)
        if objective.self_weight == 0:
            self_mask[:] = 0
        if objective.table_weight == 0 or objective.table is None:
            table_mask[:] = 0
        self.self_mask = wp.array(np.tile(self_mask, (batch, 1)), dtype=int, device=dev)
        self.table_mask = wp.array(np.tile(table_mask, (batch, 1)), dtype=int, device=dev)
        self.points = wp.zeros((batch, n), dtype=wp.vec3, device=dev)
        self.target = wp.zeros((batch, n), dtype=wp.vec3, device=dev)
        self.weight = wp.zeros((batch, n), dtype=float, device=dev)
        self.scratch = self.clearance.allocate(batch)

    def launch(self, body_q: wp.array) -> tuple[wp.array, wp.array, wp.array, wp.array, wp.array]:
        """Push-out targets at ``body_q`` ``(batch, body_count)``; returns ``launch_accumulate``'s ``extra``."""
        from .kernels.fk import launch_skin_points

        c, o, s = self.clearance, self.objective, self.scratch
        launch_skin_points(self.link, self.local, body_q, self.points)
        launch_slot_bounds(
            self.points, c._slot_start, c._slot_points, s.slot_center, s.slot_radius, s.nonfinite,
            s.table_depth, s.table_points,
        )  # fmt: skip
        t = c.table
        launch_push_out_targets(
            self.points,
            c._point_slot,
            c._slot_start,
            c._slot_points,
            c._partner_start,
            c._partner_slot,
            s.slot_center,
            s.slot_radius,
            self.self_mask,
            self.table_mask,
            float(o.self_margin),
            t is not None,
            0.0 if t is None else t.top + c.radius + float(o.table_clearance),
            (0.0, 0.0) if t is None else t.center,
            (0.0, 0.0) if t is None else (t.size[0] / 2, t.size[1] / 2),
            float(o.self_weight),
            float(o.table_weight),
            self.target,
            self.weight,
        )
        return self.body, self.slot, self.local2, self.target, self.weight


def plot_clearance(
    run: RunClearance, pairs: ContactPairs, out, dt: float = 0.01, near: float = 0.05, title: str = ""
) -> None:
    """Clearance over time as a PNG at ``out``: the smallest MP-centre distance of every link pair that came
    closer than ``near`` [m] (the contact distance dashed), and the deepest table reach below it; ``dt``: seconds
    per step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = dt * np.arange(len(run.self_contacts))
    fig, (a, b) = plt.subplots(2, 1, figsize=(7, 5), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    d = np.where(np.isfinite(run.pair_distance), run.pair_distance, np.nan)
    close = np.flatnonzero(np.nanmin(np.where(np.isnan(d), np.inf, d), axis=0, initial=np.inf) < near)
    for k in close:
        a.plot(t, 1e3 * d[:, k], label=pairs.label(int(k)), linewidth=1)
    a.axhline(1e3 * run.contact_distance, color="k", linestyle="--", linewidth=0.8, label="contact")
    a.set_ylabel("closest MP centres [mm]")
    a.set_ylim(0, 1e3 * max(near, run.contact_distance) * 1.5)
    a.legend(fontsize=7, ncol=2)
    a.set_title(title or f"self-contact: {int(np.count_nonzero(run.self_contacts))} of {len(t)} steps")
    b.plot(t, 1e3 * run.table_depth, color="tab:brown")
    b.set_ylabel("table dip [mm]")
    b.set_xlabel("time [s]")
    fig.tight_layout()
    from pathlib import Path

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
