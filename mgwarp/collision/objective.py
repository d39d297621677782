"""Clearance as one-sided objectives of the DLS IK (``IKSolver(clearance=...)``): self and table terms active only
inside a margin."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from ..kernels.clearance import launch_push_out_targets, launch_slot_bounds
from ..skin import Skin
from .clearance import Clearance
from .pairs import ContactPairs, Table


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

    @classmethod
    def for_control(cls, pairs: ContactPairs, table: Table | None = Table(), **changes) -> ClearanceObjective:
        """The closed-loop controllers' safety net (``dls``, and ``hybrid``'s DLS iterations): self targets inside
        21 mm MP-centre distance (the planner keeps 22 mm, contact is 20 mm) and table targets for spheres below the
        top, weight 500 each (a tracker's ~700 targets pull the other way: weight 50 lets the arm into the torso);
        ``changes`` replace fields. Inside the plan's clearances it is inactive, and the solve is the plain one."""
        values = {"self_margin": 0.021, "table_clearance": 0.0, "self_weight": 500.0, "table_weight": 500.0}
        return cls(pairs, table=table, **{**values, **changes})


class ClearanceTerm:
    """The device side of a :class:`ClearanceObjective` for ``batch`` IK problems: every iteration,
    :meth:`launch` computes all MPs' world positions from ``body_q``, their bounding spheres per link and their
    push-out targets and weights (``kernels/clearance.py``), as extra targets for ``launch_accumulate``."""

    def __init__(
        self,
        objective: ClearanceObjective,
        skin: Skin,
        batch: int,
        device,
        body_slot: np.ndarray,
        moved: np.ndarray | None = None,
    ):
        """``moved``: ``(body_count,)`` bool, the bodies some joint moves; where given, MPs of the others (the
        torso) get no targets: no step can move them, and their targets' errors would only add to ``error_sq``
        terms whose change no step sees (the IK's adaptive damping compares ``error_sq``, ``IKSolver``)."""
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
        if moved is not None:
            fixed = ~np.asarray(moved, dtype=bool)[skin.link]
            self_mask[fixed] = 0
            table_mask[fixed] = 0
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
        from ..kernels.fk import launch_skin_points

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
