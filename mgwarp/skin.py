"""Skin: e-skin units as material points (MPs) bound to robot links, with a fixed topology.

Each MP has a link, a local position and outward normal in that link's frame, a region label and a stable id.
MPs are sampled evenly (Poisson-disk, minimum spacing) over each link's collision surface with trimesh.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import newton
import numpy as np
import trimesh
import warp as wp
from scipy.spatial import cKDTree

from .defaults import DEFAULT_SPACING
from .devices import warp_device
from .fileio import write_stream_atomic
from .robot import Robot

OVERSAMPLE = 12.0  # uniform candidates per spacing^2 of area before Poisson thinning
SKIN_FORMAT = "mgwarp-skin/1"


class SkinError(ValueError):
    """A skin that cannot be built, loaded or used with a robot."""


@dataclass
class Skin:
    """Material points on a robot.

    Attributes:
        link: ``(n_points,)`` int32 link (body) index of each MP.
        local_position: ``(n_points, 3)`` float32 position in the link frame [m].
        local_normal: ``(n_points, 3)`` float32 unit outward normal in the link frame.
        region: ``(n_points,)`` int32 index into ``region_names``.
        region_names: Region label per region index (default: the link name).
        ids: ``(n_points,)`` int64 stable ids, kept through save/load and selection.
        link_names: The robot's link names, for checking that a skin matches its robot.
        robot_fingerprint: ``Robot.fingerprint()`` of the robot it was made for.
        spacing: Minimum distance between MPs on one link [m].
        seed: Sampling seed.
        source: The file it was loaded from (None: sampled or derived), for messages.
    """

    link: np.ndarray
    local_position: np.ndarray
    local_normal: np.ndarray
    region: np.ndarray
    region_names: list[str]
    ids: np.ndarray
    link_names: list[str]
    robot_fingerprint: str
    spacing: float
    seed: int
    _device_arrays: dict = field(default_factory=dict, repr=False, compare=False)
    source: str | None = field(default=None, repr=False, compare=False)

    # construction -----------------------------------------------------------------------------------------------
    @classmethod
    def sample(
        cls,
        robot: Robot,
        spacing: float = DEFAULT_SPACING,
        seed: int = 0,
        regions: dict[str, list[str]] | None = None,
        exclude_links: list[str] | tuple[str, ...] | None = None,
    ) -> Skin:
        """Cover every link's collision geometry with MPs at least ``spacing`` apart.

        Args:
            robot: The robot.
            spacing: Minimum distance between MPs of one link [m] (also their approximate spacing).
            seed: Random seed; the same seed gives the same MPs in the same order.
            regions: Optional ``{region: [link names]}``; links not named get a region of their own name.
            exclude_links: Link names or ``fnmatch`` patterns (``"pedestal"``, ``"*_collision_*"``) that get no
                skin (e.g. a fixed pedestal, collision-only helper links). The other links' MPs are the same as
                without it (sampled, then those links' MPs dropped); their geometry still buries MPs of others.

        Raises:
            SkinError: A bad spacing, a pattern that matches no link (the message lists the links), or no skin left.
        """
        if not np.isfinite(spacing) or spacing <= 0:
            raise SkinError(f"spacing must be a positive number of metres, got {spacing}")
        excluded = _excluded_links(robot, exclude_links)
        link_of_region = _region_map(robot, regions)
        region_names = sorted(set(link_of_region.values()), key=list(link_of_region.values()).index)
        rng = np.random.default_rng(seed)
        shapes = collision_shapes(robot)
        if not shapes:
            raise SkinError(f"robot {robot.name} has no collision geometry to put skin on")
        body, local, normal = _sample_surfaces(shapes, _neutral_body_frames(robot), spacing, rng)
        links, positions, normals = [], [], []
        for b in np.unique(body):
            on = np.flatnonzero(body == b)
            keep = on[_poisson_thin(local[on], spacing)]
            links.append(body[keep])
            positions.append(local[keep])
            normals.append(normal[keep])
        link = np.concatenate(links)
        positions, normals = np.concatenate(positions), np.concatenate(normals)
        if excluded:
            keep = ~np.isin(link, sorted(excluded))
            if not keep.any():
                raise SkinError(f"exclude_links {list(exclude_links)} leave robot {robot.name} without skin")
            link, positions, normals = link[keep], positions[keep], normals[keep]
        region = np.array([region_names.index(link_of_region[robot.link_names[b]]) for b in link], dtype=np.int32)
        return cls(
            link=link,
            local_position=positions.astype(np.float32),
            local_normal=normals.astype(np.float32),
            region=region,
            region_names=region_names,
            ids=np.arange(len(link), dtype=np.int64),
            link_names=list(robot.link_names),
            robot_fingerprint=robot.fingerprint(),
            spacing=float(spacing),
            seed=int(seed),
        )

    # queries ----------------------------------------------------------------------------------------------------
    @property
    def n_points(self) -> int:
        return len(self.link)

    def region_indices(self, name: str) -> np.ndarray:
        """Indices of the MPs in region ``name``; raises ``KeyError`` naming the valid regions."""
        if name not in self.region_names:
            raise KeyError(f"unknown region {name!r}; regions are: {', '.join(self.region_names)}")
        return np.flatnonzero(self.region == self.region_names.index(name))

    def counts_by_region(self) -> dict[str, int]:
        """Number of MPs per region."""
        counts = np.bincount(self.region, minlength=len(self.region_names))
        return {name: int(c) for name, c in zip(self.region_names, counts, strict=True)}

    def subset(self, indices) -> Skin:
        """A skin of the MPs ``indices`` only (same robot, ids kept), e.g. to evaluate a few MPs cheaply."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        return Skin(
            link=self.link[idx],
            local_position=self.local_position[idx],
            local_normal=self.local_normal[idx],
            region=self.region[idx],
            region_names=list(self.region_names),
            ids=self.ids[idx],
            link_names=list(self.link_names),
            robot_fingerprint=self.robot_fingerprint,
            spacing=self.spacing,
            seed=self.seed,
        )

    def point_link_names(self) -> list[str]:
        """Link name of each MP."""
        return [self.link_names[b] for b in self.link]

    def point_difference(self, other: Skin) -> str | None:
        """How ``other``'s MPs differ from these (count, ids, links or local positions, in order); None if the same.

        A model trained on one skin reads its i-th input as the i-th MP of that skin, so a skin with the same count
        but other MPs is not interchangeable.
        """
        if self.n_points != other.n_points:
            return f"{other.n_points} MPs instead of {self.n_points}"
        differ = (
            (self.ids != other.ids)
            | (self.link != other.link)
            | ~np.isclose(self.local_position, other.local_position, rtol=0.0, atol=1e-6).all(axis=1)
        )
        if differ.any():
            return f"{int(differ.sum())} of the {self.n_points} MPs differ (id, link or local position)"
        return None

    def points_fingerprint(self) -> str:
        """A short hash of the MPs in order (count, ids, links, local positions) and of the robot's fingerprint: a
        model file carries its skin's, so that a skin with other MPs, or the same MPs in another order, is refused
        wherever the model is loaded (``point_difference`` is the same test when both skins are at hand)."""
        h = hashlib.sha256()
        h.update(f"{self.n_points}|{self.robot_fingerprint}|".encode())
        h.update("|".join(self.link_names).encode())
        for a in (self.ids.astype(np.int64), self.link.astype(np.int32)):
            h.update(np.ascontiguousarray(a).tobytes())
        h.update(np.round(self.local_position.astype(np.float64), 6).tobytes())
        return h.hexdigest()[:16]

    def check_robot(self, robot: Robot) -> None:
        """Raise ``SkinError`` if this skin was made for another robot."""
        if self.robot_fingerprint != robot.fingerprint():
            raise SkinError(
                f"skin was made for a robot with fingerprint {self.robot_fingerprint}, "
                f"not {robot.name} ({robot.fingerprint()}); rebuild the skin for this robot"
            )

    def arrays(self, device: wp.context.Devicelike = "cpu") -> tuple[wp.array, wp.array, wp.array]:
        """``(link, local_position, local_normal)`` as Warp arrays on ``device`` (cached)."""
        key = warp_device(device)
        if key not in self._device_arrays:
            self._device_arrays[key] = (
                wp.array(self.link, dtype=int, device=key),
                wp.array(self.local_position, dtype=wp.vec3, device=key),
                wp.array(self.local_normal, dtype=wp.vec3, device=key),
            )
        return self._device_arrays[key]

    # files ------------------------------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the skin to an ``.npz`` file atomically (temporary file, then rename)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {
            "format": SKIN_FORMAT,
            "region_names": self.region_names,
            "link_names": self.link_names,
            "robot_fingerprint": self.robot_fingerprint,
            "spacing": self.spacing,
            "seed": self.seed,
        }
        write_stream_atomic(
            path,
            lambda f: np.savez(
                f,
                meta=np.array(json.dumps(meta)),
                link=self.link,
                local_position=self.local_position,
                local_normal=self.local_normal,
                region=self.region,
                ids=self.ids,
            ),
        )
        return path

    @classmethod
    def load(cls, path: str | Path, robot: Robot | None = None) -> Skin:
        """Read a skin written by ``save``; with ``robot``, also check that it belongs to that robot."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"skin file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                arrays = {k: data[k] for k in ("link", "local_position", "local_normal", "region", "ids")}
        except Exception as exc:
            raise SkinError(f"{path}: not a readable skin file ({type(exc).__name__}: {exc})") from exc
        if meta.get("format") != SKIN_FORMAT:
            raise SkinError(f"{path}: unknown skin format {meta.get('format')!r}, expected {SKIN_FORMAT}")
        n = len(arrays["link"])
        shapes_ok = arrays["local_position"].shape == (n, 3) and arrays["local_normal"].shape == (n, 3)
        if not shapes_ok or arrays["region"].shape != (n,) or arrays["ids"].shape != (n,):
            raise SkinError(f"{path}: inconsistent array shapes in skin file")
        if n and (
            arrays["link"].max() >= len(meta["link_names"]) or arrays["region"].max() >= len(meta["region_names"])
        ):
            raise SkinError(f"{path}: link or region index out of range")
        skin = cls(
            link=arrays["link"].astype(np.int32),
            local_position=arrays["local_position"].astype(np.float32),
            local_normal=arrays["local_normal"].astype(np.float32),
            region=arrays["region"].astype(np.int32),
            region_names=list(meta["region_names"]),
            ids=arrays["ids"].astype(np.int64),
            link_names=list(meta["link_names"]),
            robot_fingerprint=meta["robot_fingerprint"],
            spacing=float(meta["spacing"]),
            seed=int(meta["seed"]),
            source=str(path),
        )
        if robot is not None:
            skin.check_robot(robot)
        return skin


def missing_mesh_losses(robot: Robot, skin: Skin) -> list[dict]:
    """What the meshes missing from ``robot`` (``Robot.missing_meshes``: loaded with ``allow_missing_meshes``) cost
    ``skin``, one row per link that lost a mesh, in link order.

    Skin lies on collision geometry only: a link that lost collision meshes has lost the MPs they would have
    carried (their count cannot be known without the meshes); one with no collision shape left carries none.
    Missing visual meshes cost no MPs.

    Returns:
        ``[{"link", "collision_missing", "visual_missing", "collision_left", "mps"}]``: the link's name, how many
        of its collision and visual meshes are missing (a mesh of unknown kind counts as collision), how many
        collision shapes it still has, and its MPs in ``skin``.
    """
    b = robot.builder
    left = np.zeros(robot.body_count, dtype=int)
    for s in range(len(b.shape_type)):
        if b.shape_body[s] >= 0 and b.shape_flags[s] & newton.ShapeFlags.COLLIDE_SHAPES:
            left[b.shape_body[s]] += 1
    mps = np.bincount(skin.link, minlength=robot.body_count)
    rows = []
    for link in sorted(robot.missing_meshes, key=lambda n: robot.link_names.index(n) if n in robot.link_names else -1):
        kinds = [kind for kind, _ in robot.missing_meshes[link]]
        index = robot.link_names.index(link) if link in robot.link_names else None
        rows.append(
            {
                "link": link,
                "collision_missing": sum(kind != "visual" for kind in kinds),
                "visual_missing": kinds.count("visual"),
                "collision_left": int(left[index]) if index is not None else 0,
                "mps": int(mps[index]) if index is not None else 0,
            }
        )
    return rows


# sampling helpers -------------------------------------------------------------------------------------------------
def _excluded_links(robot: Robot, patterns) -> set[int]:
    """Indices of the links matching any of ``patterns`` (names or ``fnmatch`` patterns); each must match one."""
    import fnmatch

    found: set[int] = set()
    for pattern in patterns or ():
        hits = [i for i, name in enumerate(robot.link_names) if fnmatch.fnmatchcase(name, pattern)]
        if not hits:
            raise SkinError(
                f"exclude_links: {pattern!r} matches no link of robot {robot.name}; links are: "
                + ", ".join(robot.link_names)
            )
        found.update(hits)
    return found


def _region_map(robot: Robot, regions: dict[str, list[str]] | None) -> dict[str, str]:
    link_of_region = {name: name for name in robot.link_names}
    for region, names in (regions or {}).items():
        for name in names:
            robot.link_index(name)  # raises on unknown links
            link_of_region[name] = region
    return link_of_region


@dataclass
class CollisionShape:
    """One collision shape: its surface (in its own frame) and its pose in the body frame."""

    body: int
    geo_type: int
    scale: np.ndarray
    body_from_shape: np.ndarray  # (4, 4)
    mesh: trimesh.Trimesh

    def contains(self, points: np.ndarray, world_from_body: np.ndarray, tol: float = 1e-4) -> np.ndarray:
        """Mask of world ``points`` (n, 3) strictly inside this shape (deeper than ``tol`` [m])."""
        T = np.linalg.inv(world_from_body @ self.body_from_shape)
        x = points @ T[:3, :3].T + T[:3, 3]
        gt, s = newton.GeoType, self.scale
        if self.geo_type == gt.BOX:
            return np.all(np.abs(x) < s - tol, axis=1)
        if self.geo_type == gt.SPHERE:
            return np.linalg.norm(x, axis=1) < s[0] - tol
        if self.geo_type == gt.CAPSULE:
            z = np.clip(x[:, 2], -s[1], s[1])
            return np.linalg.norm(x - np.stack([0 * z, 0 * z, z], axis=1), axis=1) < s[0] - tol
        if self.geo_type == gt.CYLINDER:
            return (np.linalg.norm(x[:, :2], axis=1) < s[0] - tol) & (np.abs(x[:, 2]) < s[1] - tol)
        if self.geo_type == gt.ELLIPSOID:
            return np.sum((x / s) ** 2, axis=1) < (1.0 - tol / s.max()) ** 2
        if self.mesh.is_watertight:
            return self.mesh.contains(x) & (np.abs(self.mesh.nearest.signed_distance(x)) > tol)
        return np.zeros(len(points), dtype=bool)


def _shape_mesh(geo_type: int, scale: np.ndarray, source) -> trimesh.Trimesh | None:
    """A shape's surface in its own frame, or ``None`` for types without a surface to cover."""
    gt = newton.GeoType
    if geo_type == gt.BOX:
        return trimesh.creation.box(extents=2.0 * scale)
    if geo_type == gt.SPHERE:
        return trimesh.creation.icosphere(subdivisions=3, radius=scale[0])
    if geo_type == gt.CAPSULE:
        return trimesh.creation.capsule(height=2.0 * scale[1], radius=scale[0], count=[24, 24])
    if geo_type == gt.CYLINDER:
        return trimesh.creation.cylinder(radius=scale[0], height=2.0 * scale[1], sections=32)
    if geo_type == gt.ELLIPSOID:
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
        mesh.apply_scale(scale)
        return mesh
    if geo_type in (gt.MESH, gt.CONVEX_MESH) and source is not None:
        vertices = np.asarray(source.vertices, dtype=np.float64) * scale
        return trimesh.Trimesh(vertices, np.asarray(source.indices, dtype=np.int64).reshape(-1, 3), process=True)
    return None


def collision_shapes(robot: Robot) -> list[CollisionShape]:
    """The robot's collision shapes attached to bodies, with their surfaces, grouped by body in body order (each
    body's shapes in the model's order: what URDF and MJCF importers give; Newton's USD importer adds shapes by
    type, so without the grouping a stage's skin would depend on which types its links mix)."""
    b = robot.builder
    shapes = []
    for s in sorted(range(len(b.shape_type)), key=lambda s: b.shape_body[s]):
        body = b.shape_body[s]
        if body < 0 or not (b.shape_flags[s] & newton.ShapeFlags.COLLIDE_SHAPES):
            continue
        scale = np.asarray(b.shape_scale[s], dtype=np.float64)
        mesh = _shape_mesh(int(b.shape_type[s]), scale, b.shape_source[s])
        if mesh is None or mesh.area <= 0:
            continue
        shapes.append(CollisionShape(body, int(b.shape_type[s]), scale, _matrix(b.shape_transform[s]), mesh))
    return shapes


def _matrix(X) -> np.ndarray:
    """4x4 matrix of a Warp transform (px, py, pz, qx, qy, qz, qw)."""
    T = np.eye(4)
    T[:3, :3] = np.array(wp.quat_to_matrix(wp.quat(*X[3:7])), dtype=np.float64).reshape(3, 3)
    T[:3, 3] = X[0:3]
    return T


def _neutral_body_frames(robot: Robot) -> np.ndarray:
    """World-from-body 4x4 matrices at the neutral configuration, ``(body_count, 4, 4)``."""
    model = robot.model("cpu")
    state = model.state()
    q = wp.array(robot.coordinates(robot.neutral_q()), dtype=float, device="cpu")  # mimic joints included
    newton.eval_fk(model, q, model.joint_qd, state)
    return np.stack([_matrix(X) for X in state.body_q.numpy()])


def _sample_surfaces(
    shapes: list[CollisionShape], frames: np.ndarray, spacing: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense uniform samples on every shape that are not buried in any other shape at the neutral pose.

    Returns ``(body, local_position, local_normal)`` with positions/normals in the body frame.
    """
    bodies, pts, nrm = [], [], []
    for i, shape in enumerate(shapes):
        count = max(64, int(np.ceil(OVERSAMPLE * shape.mesh.area / spacing**2)))
        p, face = trimesh.sample.sample_surface(shape.mesh, count, seed=rng)
        n = shape.mesh.face_normals[face]
        R, t = shape.body_from_shape[:3, :3], shape.body_from_shape[:3, 3]
        p, n = np.asarray(p) @ R.T + t, n @ R.T
        W = frames[shape.body]
        world = p @ W[:3, :3].T + W[:3, 3]
        buried = np.zeros(len(p), dtype=bool)
        for j, other in enumerate(shapes):
            if j != i:
                buried |= other.contains(world, frames[other.body])
        bodies.append(np.full(int((~buried).sum()), shape.body, dtype=np.int32))
        pts.append(p[~buried])
        nrm.append(n[~buried])
    return np.concatenate(bodies), np.concatenate(pts), np.concatenate(nrm)


def _poisson_thin(points: np.ndarray, spacing: float) -> np.ndarray:
    """Greedy mask keeping points at least ``spacing`` apart, in input order."""
    tree = cKDTree(points)
    keep = np.ones(len(points), dtype=bool)
    for i in range(len(points)):
        if keep[i]:
            for j in tree.query_ball_point(points[i], spacing * (1 - 1e-9)):
                if j > i:
                    keep[j] = False
    return keep
