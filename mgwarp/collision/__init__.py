"""Whole-body clearance: which link pairs of a robot may collide, and the MP-sphere clearance of a batch of worlds.

Every MP is a sphere of radius ``r`` (the scene's ``mp_radius``, 10 mm by default). Two MPs of links that can move
relative to each other are in self-contact when their centres are closer than ``2 r``; an MP is in the table when
its sphere reaches below the table top over the table's footprint.

- ``pairs``: :func:`self_contact_pairs` lists the link pairs to check, from the kinematic tree (links at least
  ``min_joints`` movable joints apart) and a start pose (pairs already touching there touch by design and are left
  out); :class:`Table` is the environment.
- ``clearance``: :class:`Clearance` evaluates, on the device and batched over worlds (``kernels/clearance.py``),
  self-contact counts, depths and per-pair distances, and table penetration.
- ``monitor``: :class:`ClearanceMonitor` is the per-control-step measurement of a batched runner: ``step(points)``
  launches the clearance of every world and accumulates it on the device (no host synchronisation); ``read()`` /
  ``summary()`` at the end. :func:`run_clearance` measures a whole recorded run ``(T, N, 3)`` at once, for reports.
- ``objective``: :class:`ClearanceObjective`, clearance as one-sided objectives of the DLS IK (the push planner's
  and the ``dls`` / ``hybrid`` controllers').
"""

from .clearance import Clearance, ClearanceArrays, ClearanceResult
from .monitor import ClearanceMonitor, RunClearance, clearance_summary, plot_clearance, run_clearance
from .objective import ClearanceObjective, ClearanceTerm
from .pairs import (
    MIN_JOINTS,
    MP_RADIUS,
    ContactPairs,
    ExcludedPair,
    Table,
    joints_apart,
    link_distances,
    self_contact_pairs,
)

__all__ = [
    "MIN_JOINTS",
    "MP_RADIUS",
    "Clearance",
    "ClearanceArrays",
    "ClearanceMonitor",
    "ClearanceObjective",
    "ClearanceResult",
    "ClearanceTerm",
    "ContactPairs",
    "ExcludedPair",
    "RunClearance",
    "Table",
    "clearance_summary",
    "joints_apart",
    "link_distances",
    "plot_clearance",
    "run_clearance",
    "self_contact_pairs",
]
