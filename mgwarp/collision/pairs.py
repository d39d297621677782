"""What the clearance keeps apart: the robot's link pairs that may collide (from the kinematic tree and a start pose)
and the table.

Every MP is a sphere of radius ``r`` (the scene's ``mp_radius``, 10 mm by default). Two MPs of links that can move
relative to each other are in self-contact when their centres are closer than ``2 r``; an MP is in the table when
its sphere reaches below the table top over the table's footprint.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..kinematics import Kinematics
from ..robot import Robot
from ..skin import Skin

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
