"""The clearance kernel's host side: self-contact counts, depths and per-pair distances, and table penetration of
a batch of worlds (``kernels/clearance.py``), and the push-out targets of the IK objectives."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import warp as wp

from ..devices import warp_device
from ..kernels.clearance import launch_clearance, launch_push_out_targets, launch_slot_bounds
from ..skin import Skin
from .pairs import ContactPairs, Table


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
        self.device = wp.get_device(warp_device(device))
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
