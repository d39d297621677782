"""What a push is and how the push planner is set (``Push``, ``PlannerConfig``), the object and limb geometry it
uses (``object_extent``, ``LimbAxis``, the torch vector helpers) and the phases of a push; the planner is
:mod:`mgwarp.control.planner`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..skin import Skin

APPROACH, PUSH, RETREAT, DONE = 0, 1, 2, 3
PHASES = ("approach", "push", "retreat", "done")
MODES = ("point", "face", "line")


@dataclass
class Push:
    """Move object ``obj`` to ``target`` (x, y) [m] by pushing it with body region ``region``.

    Attributes:
        obj: Object name.
        target: Where the object should end, (x, y) [m].
        region: Skin region that pushes (its name's prefix before ``_`` names the arm, e.g. ``left_hand``).
        steer: This push's steering gain (None: ``PlannerConfig.steer``).
        mode: ``"point"``, ``"face"`` or ``"line"`` (see the module docstring).
        height: A face push's contact height as a fraction of the object's height above its base (None:
            ``PlannerConfig.face_height``).
    """

    obj: str
    target: tuple[float, float]
    region: str
    steer: float | None = None
    mode: str = "point"
    height: float | None = None


@dataclass
class PlannerConfig:
    """Speeds and clearances of the push planner (lengths in metres, per control step where marked).

    ``avoidance`` (default on) keeps the planned body clear of itself and of the table: the planner's IK carries a
    ``mgwarp.collision.ClearanceObjective`` over the whole skin (MP centres of checked link pairs at least
    ``self_margin`` apart, MP spheres ``table_gap`` above the table top) and face pushes aim at ``face_height`` (or
    their ``Push.height``). ``avoidance=False`` gives the plans from before (no clearance terms, face pushes at the
    object's mid-height), in which face-pushing hands dip up to 15 mm into the table and forearms touch the torso.

    Round objects (cylinders): ``round_orientation_weight`` is the IK weight of the normal point (the virtual point
    5 cm behind the contact MP that turns the contact normal to the push direction) while a push of a cylinder is
    in its push phase. A hand that pushes with a narrow face, whose face MPs lie on one line, is held against
    rolling about that line by the normal point alone: at ``orientation_weight`` (0.05) the planned hand of the
    sequential task rolls its contact normal ~60 degrees down and yaws it during the push, and the cylinder slides
    off the push line. ``round_upright``: while a cylinder is pushed, the normal point is targeted where it is
    planned in xy and at the contact target's height, so it holds the contact normal level (no roll) and leaves its
    heading to the face MPs (flattened onto the plane across the push direction). Both are off by default: a
    held hand reaches less far, and a too stiff hold stalls the push (RESULTS.md, "The cylinder pusher held").
    """

    approach_step: float = 0.004  # per control step
    push_step: float = 0.001  # per control step
    lift: float = 0.10  # clearance above the tallest object when moving over objects
    standoff: float = 0.05  # start of a push, behind the object's face
    push_depth: float = 0.004  # planned penetration of the contact MP into the face (makes the push force)
    max_lead: float = 0.004  # how far the planned contact may run ahead of the object face
    tolerance: float = 0.005  # object position tolerance [m] that ends a push
    steer: float = 5.0  # extra gain on the sideways part of the push direction (0: aim straight at the target)
    clearance: float = 0.02  # arm MPs keep this far from objects they are not pushing [m]
    orientation_weight: float = 0.05  # weight of the virtual point that turns the contact normal to the push
    round_orientation_weight: float | None = None  # the same while a cylinder is pushed (None: orientation_weight)
    round_upright: bool = False  # ... and that point only holds the contact normal level (see the class docstring)
    track_tolerance: float = 0.015  # approach waits while the planned MP is farther than this from its waypoint
    max_wait: int = 300  # control steps of waiting before a push is given up
    relax_wait: int | None = 30  # after this many steps of waiting an approach or retreat (None: never) ...
    relaxed_tolerance: float = 0.03  # ... follows its path while its lag is under this, until back in track [m]
    retreat_wait: int = 60  # control steps a retreat waits for the IK before it counts as done (the arm is away)
    stall_steps: int = 150  # a push whose object came no `stall_progress` closer to its target in this many steps
    stall_progress: float = 0.001  # ... retreats (and starts again while repushes are left) [m]
    ik_iterations: int = 4
    joint_step: float = 0.005  # largest joint change per IK iteration [rad]
    damping: float = 5e-3
    rest_weight: float = 5e-5  # pull of the planned posture towards the start posture (away from limits)
    travel_rest_weight: float | None = 2e-4  # the same for an arm that approaches or retreats (None: rest_weight)
    table_clearance: float | None = 0.005  # MP surfaces of line-pushing arms stay this far above the table [m]
    face_table_clearance: float | None = -0.01  # the same for face-pushing arms (< 0: the MP spheres may dip in)
    face_height: float = 0.5  # a face push's contact MP aims this fraction of the object's height above its base
    avoidance: bool = True  # self and table clearance in the planned configurations (see the class docstring)
    self_margin: float = 0.022  # MP-centre distance the plan keeps between checked link pairs [m] (contact: 0.02)
    self_weight: float = 50.0  # IK weight of an active self-clearance target
    table_gap: float = 0.003  # gap the plan keeps between the MP spheres and the table top [m]
    table_weight: float = 50.0  # IK weight of an active table-clearance target
    line_standoff: float = 0.03  # start of a line push, behind the object's face [m]
    flat_steer_angle: float = 0.2  # largest steering tilt of a face or line push from its push line [rad]
    line_side: float = 0.7  # a line push scores its link's MPs whose normal is within acos(0.7) of the push
    face_turn: float = 0.15  # a face push turns its flat pusher at most this far from the box face [rad]
    face_recentre: float = 0.05  # fraction of its sideways offset a face pusher slides back per step
    line_recentre: float = 0.2  # the same for a line pusher
    face_weight: float = 0.5  # IK weight of a face push's other face MPs while pushing (the contact MP: 1)
    face_normal: float = 0.95  # face push: MPs whose link-frame normal is within acos(0.95) of the contact MP's
    repush_tolerance: float = 0.02  # after its retreat, a push farther than this from its target starts again [m]
    max_repushes: int = 1  # new pushes (each from the object's pose then, towards the target) per push


def object_extent(kind: str, size: tuple, yaw, direction):
    """Half-extent [m] of a box (full extents ``size``) or cylinder (radius, height) along a unit xy direction.

    ``yaw`` ``(...)`` and ``direction`` ``(..., 2)``: numpy arrays or torch tensors (the result is of the same kind).
    """
    if kind == "cylinder":
        return float(size[0]) + 0.0 * direction[..., 0]
    lib = torch if isinstance(direction, torch.Tensor) else np
    c, s = lib.cos(yaw), lib.sin(yaw)
    along_x = direction[..., 0] * c + direction[..., 1] * s
    along_y = -direction[..., 0] * s + direction[..., 1] * c
    return lib.abs(along_x) * size[0] / 2 + lib.abs(along_y) * size[1] / 2


@dataclass
class LimbAxis:
    """Long axis of a limb link from its MPs (link frame): midpoint, unit direction, radius and half-length [m]."""

    link: int
    centre: np.ndarray
    direction: np.ndarray
    radius: float
    half_length: float

    @classmethod
    def fit(cls, skin: Skin, region: str) -> LimbAxis:
        """Cylinder fitted to the region's MPs; the region must cover one elongated link (a capsule or cylinder).

        The axis is the direction most perpendicular to the normals of the MPs on the link's side (first guess:
        the principal axis of the positions), the radius and axis point the least-squares fit of ``p = c + R n``.
        """
        members = skin.region_indices(region)
        links = np.unique(skin.link[members])
        if links.size != 1:
            raise ValueError(f"a line push needs a region on one link; {region!r} covers links {links.tolist()}")
        if members.size < 6:
            raise ValueError(f"a line push needs at least 6 MPs in {region!r}, it has {members.size}")
        local = skin.local_position[members].astype(np.float64)
        normal = skin.local_normal[members].astype(np.float64)
        _, sv, vt = np.linalg.svd(local - local.mean(axis=0), full_matrices=False)
        if sv[0] < 1.2 * sv[1]:
            raise ValueError(f"region {region!r} is not elongated (MP spread {sv.round(3).tolist()}): no limb axis")
        u = vt[0]
        for limit in (0.5, 0.2, 0.05):  # the side MPs' normals are perpendicular to the axis
            side = np.abs(normal @ u) < limit
            if side.sum() < 4:
                break
            u = np.linalg.eigh(normal[side].T @ normal[side])[1][:, 0]
        side = np.abs(normal @ u) < 0.2
        e1 = np.linalg.svd(np.eye(3) - np.outer(u, u))[0][:, 0]
        e2 = np.cross(u, e1)
        basis = np.stack([e1, e2], axis=1)  # (3, 2): the plane perpendicular to the axis
        x, m = local[side] @ basis, normal[side] @ basis
        lhs = np.concatenate([np.tile(np.eye(2), (len(x), 1)), m.reshape(-1, 1)], axis=1)
        (c1, c2, radius), *_ = np.linalg.lstsq(lhs, x.reshape(-1), rcond=None)
        along = local @ u
        centre = basis @ np.array([c1, c2]) + u * (along.max() + along.min()) / 2
        return cls(int(links[0]), centre, u, float(radius), float(np.ptp(along) / 2))


# torch geometry on (..., k) tensors, used by the planner ------------------------------------------------------------
def quat_rotate(quat: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate ``v`` ``(..., 3)`` by unit quaternions ``quat`` ``(..., 4)`` (x, y, z, w)."""
    u, w = quat[..., :3], quat[..., 3:]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def quat_yaw(quat: torch.Tensor) -> torch.Tensor:
    """Yaw angle [rad] of unit quaternions ``quat`` ``(..., 4)`` (x, y, z, w)."""
    x, y, z, w = quat.unbind(-1)
    return torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def xy0(d: torch.Tensor) -> torch.Tensor:
    """``(..., 2)`` -> ``(..., 3)`` with z = 0."""
    return torch.cat([d, torch.zeros_like(d[..., :1])], dim=-1)


def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Dot products over the last axis."""
    return (a * b).sum(-1)


def where_left(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``torch.where`` with a mask of fewer dimensions, broadcast from the left."""
    while mask.ndim < a.ndim:
        mask = mask.unsqueeze(-1)
    return torch.where(mask, a, b)
