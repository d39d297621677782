"""USD export: a robot with its skin, objects, targets and contacts over time, plus a PNG preview.

Stage layout (Z up, metres, ``timeCodesPerSecond = fps``, one time code per recorded frame)::

    /World                              Xform, the default prim
      Robot/<link>                      Xform, time-sampled ``xformOp:transform`` = the link's world transform
        <link>/shape_<iii>              the link's collision shapes in the link frame (Cube, Sphere, Capsule,
                                        Cylinder, or Mesh for other types)
      Skin                              Points: time-sampled MP positions, per-point displayColor and widths
      Objects/<name>                    Xform with time-sampled pose; child ``geom`` (Cube, Cylinder or Sphere)
      Targets                           Points (time-sampled, any count per frame), once targets are given
      Contacts/Planned, Contacts/Achieved   the same, for planned and achieved contact points
      Trajectories/<name>               BasisCurves (linear): the positions of an object with two or more poses

The stage is written with ``pxr`` directly, not through ``newton.viewer.ViewerUSD``. ``ViewerUSD.log_state``
writes every shape of a finalized model as ``/root/model/shapes/shape_<n>/instance_<i>``, grouped by geometry
prototype and posed with the shape's own world transform, so the stage holds neither per-link prims nor link
names: a link's world transform cannot be read back, and the link frame is not kept. By default it shows the visual
shapes and writes collision-only shapes hidden; it needs the viewer's Warp kernels (a cold compile of about 16 s on
CPU), fixes the start time code at 0, and has no curves (``log_lines`` writes capsule instancers). Its
``UsdGeom.Points`` path would give per-point colours, but one export path is simpler than a mix, so everything here
goes through ``pxr``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import newton
import numpy as np
import trimesh
from pxr import Gf, Sdf, Tf, Usd, UsdGeom, Vt

from .defaults import COLOR_BY
from .kinematics import Kinematics
from .robot import Robot
from .skin import Skin, collision_shapes

USD_SUFFIXES = (".usd", ".usda", ".usdc")
OBJECT_KINDS = ("box", "cylinder", "sphere")
MP_RADIUS = 0.005  # [m]; Skin widths are 2 * radius
ROBOT_COLOR = (0.62, 0.64, 0.68)
TARGET_COLOR, PLANNED_COLOR, ACHIEVED_COLOR = (0.1, 0.75, 0.2), (0.15, 0.4, 1.0), (1.0, 0.2, 0.1)
MARKER_RADIUS = 0.008  # [m], targets and contact points
CURVE_WIDTH = 0.004  # [m]
VALUE_CMAP = "viridis"
MP_FORCE_LABEL = "MP normal force on objects and table [N]"  # what the closed loop records as mp_values
OBJECT_PALETTE = "Dark2"
TARGETS, PLANNED, ACHIEVED = "/World/Targets", "/World/Contacts/Planned", "/World/Contacts/Achieved"
_EMPTY = np.zeros((0, 3))


def _as_array(x: Any, what: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """``x`` as a finite float64 array of ``shape`` (``None``: any length), or a ``ValueError`` naming ``what``."""
    if hasattr(x, "detach"):  # torch tensor, on any device
        x = x.detach().cpu().numpy()
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != len(shape) or any(n is not None and n != m for n, m in zip(shape, a.shape, strict=True)):
        want = "(" + ", ".join("N" if n is None else str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"
        raise ValueError(f"{what} must have shape {want}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{what} contains NaN or inf")
    return a


def _matrices(X: np.ndarray) -> np.ndarray:
    """4x4 matrices ``(n, 4, 4)`` (column-vector convention) of transforms ``(n, 7)`` px,py,pz,qx,qy,qz,qw."""
    X = np.asarray(X, dtype=np.float64).reshape(-1, 7)
    q = X[:, 3:7] / np.linalg.norm(X[:, 3:7], axis=1, keepdims=True)
    x, y, z, w = q.T
    T = np.zeros((len(X), 4, 4))
    T[:, 0] = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), X[:, 0]], axis=1)
    T[:, 1] = np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), X[:, 1]], axis=1)
    T[:, 2] = np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), X[:, 2]], axis=1)
    T[:, 3, 3] = 1.0
    return T


def _gf(T: np.ndarray) -> Gf.Matrix4d:
    """USD matrix (row-vector convention) of a column-vector 4x4 matrix."""
    return Gf.Matrix4d(np.asarray(T, dtype=np.float64).T.tolist())


def _unique_identifiers(names: list[str]) -> list[str]:
    """Valid, distinct USD prim names for ``names`` (invalid characters become ``_``; clashes get ``_<n>``)."""
    out: list[str] = []
    for name in names:
        base = candidate = Tf.MakeValidIdentifier(name)
        n = 1
        while candidate in out:
            candidate, n = f"{base}_{n}", n + 1
        out.append(candidate)
    return out


def _palette(n: int, name: str = "tab20") -> np.ndarray:
    """``n`` RGB colours ``(n, 3)`` in [0, 1] from the qualitative matplotlib colour map ``name``, cycled."""
    from matplotlib import colormaps

    cmap = colormaps[name]
    return np.asarray(cmap(np.arange(n) % cmap.N))[:, :3].astype(np.float32)


def _value_colors(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Colour-mapped ``values`` ``(n,)`` → RGB ``(n, 3)``, ``lo``..``hi`` spanning the colour map."""
    from matplotlib import colormaps

    t = np.clip((values - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    return np.asarray(colormaps[VALUE_CMAP](t))[:, :3].astype(np.float32)


def _extent(points: np.ndarray, radius: float) -> Vt.Vec3fArray:
    """Axis-aligned bounds of ``points`` ``(n, 3)`` grown by ``radius`` [m] (a zero box at the origin if empty)."""
    if len(points) == 0:
        return Vt.Vec3fArray([Gf.Vec3f(0.0), Gf.Vec3f(0.0)])
    lo, hi = points.min(axis=0) - radius, points.max(axis=0) + radius
    return Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))])


def _define_shape(
    stage: Usd.Stage,
    path: str,
    geo_type: int,
    scale: np.ndarray,
    mesh: trimesh.Trimesh,
    parent_from_shape: np.ndarray,
    color: tuple[float, float, float],
) -> Usd.Prim:
    """A gprim for one Newton shape (``scale`` as in ``newton.GeoType``: half extents, radius, half height).

    Boxes and ellipsoids are a unit Cube/Sphere with a scale op; spheres, capsules and cylinders (axis Z) carry their
    own sizes; any other type is written as the triangle ``mesh`` (in the shape frame).
    """
    gt = newton.GeoType
    if geo_type == gt.BOX:
        gprim = UsdGeom.Cube.Define(stage, path)
        gprim.GetSizeAttr().Set(2.0)
    elif geo_type in (gt.SPHERE, gt.ELLIPSOID):
        gprim = UsdGeom.Sphere.Define(stage, path)
        gprim.GetRadiusAttr().Set(1.0 if geo_type == gt.ELLIPSOID else float(scale[0]))
    elif geo_type in (gt.CAPSULE, gt.CYLINDER):
        gprim = (UsdGeom.Capsule if geo_type == gt.CAPSULE else UsdGeom.Cylinder).Define(stage, path)
        gprim.GetRadiusAttr().Set(float(scale[0]))
        gprim.GetHeightAttr().Set(2.0 * float(scale[1]))
        gprim.GetAxisAttr().Set(UsdGeom.Tokens.z)
    else:
        gprim = UsdGeom.Mesh.Define(stage, path)
        gprim.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.asarray(mesh.vertices, dtype=np.float32)))
        gprim.GetFaceVertexCountsAttr().Set(Vt.IntArray([3] * len(mesh.faces)))
        gprim.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(np.asarray(mesh.faces, dtype=np.int32).ravel()))
        gprim.GetSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
    gprim.AddTransformOp().Set(_gf(parent_from_shape))
    if geo_type in (gt.BOX, gt.ELLIPSOID):
        gprim.AddScaleOp().Set(Gf.Vec3f(*map(float, scale[:3])))
    gprim.GetExtentAttr().Set(UsdGeom.Boundable.ComputeExtentFromPlugins(gprim, Usd.TimeCode.Default()))
    gprim.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*color)]))
    return gprim.GetPrim()


class _Object:
    """One scene object: its prim, surface samples for the preview, and its recorded poses."""

    def __init__(self, prim_name: str, kind: str, size: Any, color: tuple[float, float, float]):
        if kind == "box":
            extents = _as_array(size, "box size (full extents x, y, z [m])", (3,))
            self.geo_type, self.scale = newton.GeoType.BOX, extents / 2.0
            mesh = trimesh.creation.box(extents=extents)
        elif kind == "cylinder":
            radius, height = _as_array(size, "cylinder size (radius, height [m])", (2,))
            self.geo_type, self.scale = newton.GeoType.CYLINDER, np.array([radius, height / 2.0, 0.0])
            mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=32)
        elif kind == "sphere":
            (radius,) = _as_array(np.reshape(size, -1), "sphere size (radius [m])", (1,))
            self.geo_type, self.scale = newton.GeoType.SPHERE, np.array([radius, 0.0, 0.0])
            mesh = trimesh.creation.icosphere(subdivisions=2, radius=radius)
        else:
            raise ValueError(f"unknown object kind {kind!r}; expected one of {', '.join(OBJECT_KINDS)}")
        if np.any(self.scale[: {"box": 3, "cylinder": 2, "sphere": 1}[kind]] <= 0):
            raise ValueError(f"{kind} size must be positive, got {size}")
        self.prim_name, self.kind, self.color, self.mesh = prim_name, kind, color, mesh
        self.surface = np.asarray(trimesh.sample.sample_surface(mesh, 300, seed=0)[0])  # (300, 3), object frame
        self.op: UsdGeom.XformOp | None = None  # the time-sampled pose, set once the prim exists
        self.frames: list[int] = []
        self.poses: list[np.ndarray] = []  # (7,) each


class UsdRecorder:
    """Record a robot, its skin and scene objects frame by frame into one USD stage.

    Example::

        rec = UsdRecorder("run.usda", robot, skin, fps=30)
        rec.add_object("box", "box", (0.2, 0.3, 0.1))
        for k, q in enumerate(qs):
            rec.record(k / 30, q, mp_values=forces[k], object_poses={"box": box_pose[k]})
        rec.close()  # run.usda and run_preview.png

    Args:
        path: Output file; ``.usda`` (text), ``.usd`` or ``.usdc`` (binary crate).
        robot: The robot.
        skin: Its skin (checked against the robot).
        fps: Time codes per second [1/s]; ``record(time, ...)`` goes to time code ``round(time * fps)``.
        color_by: MP colour when a frame has no ``mp_values``: ``"region"`` or ``"link"``.
        mp_radius: Drawn radius of an MP [m] (widths are ``2 * mp_radius``).
        value_range: ``(low, high)`` of ``mp_values`` mapped onto the colour map; default
            ``(min(0, smallest value), largest value)`` over the whole recording.
        preview: Write ``<stem>_preview.png`` beside the stage at ``close()``.
        value_label: What ``mp_values`` are, with their unit: the preview's colour-bar label and the stage's
            ``mgwarp:valueLabel`` (e.g. ``"MP normal force [N]"``, what the closed loop records).

    Raises:
        ValueError: Unknown suffix or ``color_by``, ``fps`` not positive, or a skin of another robot.
    """

    def __init__(
        self,
        path: str | Path,
        robot: Robot,
        skin: Skin,
        fps: float = 60.0,
        color_by: str = "region",
        *,
        mp_radius: float = MP_RADIUS,
        value_range: tuple[float, float] | None = None,
        preview: bool = True,
        value_label: str = "MP value",
    ):
        self.path = Path(path).expanduser().resolve()
        if self.path.suffix.lower() not in USD_SUFFIXES:
            raise ValueError(f"{self.path}: USD file must end in one of {', '.join(USD_SUFFIXES)}")
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a positive number, got {fps}")
        if color_by not in COLOR_BY:
            raise ValueError(f"unknown color_by {color_by!r}; expected one of {', '.join(COLOR_BY)}")
        if not (np.isfinite(mp_radius) and mp_radius > 0):
            raise ValueError(f"mp_radius must be a positive number of metres, got {mp_radius}")
        if value_range is not None and not (np.all(np.isfinite(value_range)) and value_range[1] > value_range[0]):
            raise ValueError(f"value_range must be (low, high) with low < high, got {value_range}")
        self.robot, self.skin, self.fps, self.color_by = robot, skin, float(fps), color_by
        self.mp_radius, self.value_range, self.preview = float(mp_radius), value_range, preview
        self.value_label = str(value_label)
        self.preview_path = self.path.with_name(f"{self.path.stem}_preview.png")
        self.kinematics = Kinematics(robot, skin)  # checks the skin against the robot
        self.frames: list[int] = []
        self._values: list[np.ndarray | None] = []  # mp_values per frame
        self._markers: dict[str, list[np.ndarray]] = {}  # Points prim path -> (n, 3) per frame
        self._objects: dict[str, _Object] = {}
        self._first: dict[str, Any] | None = None  # what the preview draws, at the first and last frames
        self._last: dict[str, Any] | None = None
        self._closed = False

        self.stage = stage = Usd.Stage.CreateInMemory()
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        stage.SetTimeCodesPerSecond(self.fps)
        stage.SetFramesPerSecond(self.fps)
        stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
        UsdGeom.Xform.Define(stage, "/World/Robot")  # an Xform: the articulation root of a physics export
        UsdGeom.Scope.Define(stage, "/World/Objects")

        self.link_paths = [f"/World/Robot/{n}" for n in _unique_identifiers(robot.link_names)]
        self._link_ops = [UsdGeom.Xform.Define(stage, p).AddTransformOp() for p in self.link_paths]
        counts = np.zeros(robot.body_count, dtype=int)
        self.shape_paths: list[str] = []  # one per shape of collision_shapes(robot), in that order
        for shape in collision_shapes(robot):
            path_ = f"{self.link_paths[shape.body]}/shape_{counts[shape.body]:03d}"  # path order = shape order
            _define_shape(stage, path_, shape.geo_type, shape.scale, shape.mesh, shape.body_from_shape, ROBOT_COLOR)
            self.shape_paths.append(path_)
            counts[shape.body] += 1

        self._skin = UsdGeom.Points.Define(stage, "/World/Skin")
        self._skin.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        self._skin.GetWidthsAttr().Set(Vt.FloatArray.FromNumpy(np.full(skin.n_points, 2 * self.mp_radius, np.float32)))
        primvars = UsdGeom.PrimvarsAPI(self._skin)
        for name, data in (("id", skin.ids), ("link", skin.link), ("region", skin.region)):
            pv = primvars.CreatePrimvar(f"mgwarp:{name}", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.vertex)
            pv.Set(Vt.IntArray.FromNumpy(np.asarray(data, dtype=np.int32)))
        prim = self._skin.GetPrim()
        prim.CreateAttribute("mgwarp:regionNames", Sdf.ValueTypeNames.StringArray, custom=True).Set(skin.region_names)
        prim.CreateAttribute("mgwarp:linkNames", Sdf.ValueTypeNames.StringArray, custom=True).Set(skin.link_names)
        by = skin.region if color_by == "region" else skin.link
        n_colors = len(skin.region_names) if color_by == "region" else len(skin.link_names)
        self.base_colors = _palette(n_colors)[by]  # (n_points, 3)

    # recording --------------------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{self.path}: the recorder is closed")

    def add_object(self, name: str, kind: str, size: Any, color: tuple[float, float, float] | None = None) -> None:
        """Declare a scene object; its pose is then given per frame in ``record(object_poses={name: pose})``.

        Args:
            name: Object name (its prim is ``/World/Objects/<name>``, made a valid USD identifier).
            kind: ``"box"`` (``size`` = full extents x, y, z [m]), ``"cylinder"`` (``size`` = (radius, height) [m],
                axis z) or ``"sphere"`` (``size`` = radius [m]).
            size: As for ``kind``.
            color: RGB in [0, 1] (default: a palette colour).

        Raises:
            ValueError: Duplicate name, unknown kind, or a bad size or colour.
            RuntimeError: The recorder is closed.
        """
        self._check_open()
        if not isinstance(name, str) or not name:
            raise ValueError(f"object name must be a non-empty string, got {name!r}")
        if name in self._objects:
            raise ValueError(f"object {name!r} was already added")
        if color is None:
            color = tuple(float(c) for c in _palette(len(self._objects) + 1, OBJECT_PALETTE)[-1])
        rgb = _as_array(color, f"colour of object {name!r}", (3,))
        if np.any((rgb < 0) | (rgb > 1)):
            raise ValueError(f"colour of object {name!r} must be RGB in [0, 1], got {color}")
        taken = [o.prim_name for o in self._objects.values()]
        prim_name = _unique_identifiers([*taken, name])[-1]
        obj = _Object(prim_name, kind, size, tuple(float(c) for c in rgb))
        root = UsdGeom.Xform.Define(self.stage, f"/World/Objects/{prim_name}")
        obj.op = root.AddTransformOp()
        _define_shape(self.stage, f"{root.GetPath()}/geom", obj.geo_type, obj.scale, obj.mesh, np.eye(4), obj.color)
        self._objects[name] = obj

    def record(
        self,
        time: float,
        q: Any,
        mp_values: Any | None = None,
        object_poses: dict[str, Any] | None = None,
        targets: Any | None = None,
        planned_contacts: Any | None = None,
        achieved_contacts: Any | None = None,
    ) -> None:
        """Record one frame at time code ``round(time * fps)``.

        A point set (targets, planned or achieved contacts) gets its prim once it is first given; in frames where it
        is ``None`` it is empty.

        Args:
            time: Simulation time [s], ``>= 0``; each frame must land on a later time code than the previous one.
            q: Joint coordinates ``(dof_count,)`` [rad or m], in ``robot.joint_names`` order (numpy or torch).
            mp_values: Optional per-MP reading ``(n_points,)``, e.g. tactile normal force [N], shown through the
                colour map; without it the MPs take their ``color_by`` colours.
            object_poses: ``{name: (7,) px, py, pz, qx, qy, qz, qw}`` world poses [m] of objects from ``add_object``;
                an object left out keeps its previous pose.
            targets: Optional target points ``(M, 3)`` [m] (e.g. goal MP positions); ``[]`` for none.
            planned_contacts: Optional planned contact points ``(K, 3)`` [m].
            achieved_contacts: Optional achieved contact points ``(K', 3)`` [m].

        Raises:
            ValueError: A wrong shape, NaN/inf, a negative or non-increasing time.
            KeyError: An object name that was not added.
            RuntimeError: The recorder is closed.
        """
        self._check_open()
        if not np.isfinite(time) or time < 0:
            raise ValueError(f"time must be a finite number of seconds >= 0, got {time}")
        frame = round(time * self.fps)
        if self.frames and frame <= self.frames[-1]:
            raise ValueError(
                f"time {time} s is time code {frame} at {self.fps:g} fps, not after the previous frame's "
                f"{self.frames[-1]}; record frames in time order, at most one per 1/fps"
            )
        q = _as_array(q, "q", (self.robot.dof_count,))
        values = None if mp_values is None else _as_array(mp_values, "mp_values", (self.skin.n_points,))
        poses = {}
        for name, pose in (object_poses or {}).items():
            if name not in self._objects:
                known = ", ".join(self._objects) or "none (call add_object first)"
                raise KeyError(f"unknown object {name!r} in object_poses; objects are: {known}")
            pose = _as_array(pose, f"pose of object {name!r} (px, py, pz, qx, qy, qz, qw)", (7,))
            if np.linalg.norm(pose[3:]) < 1e-9:
                raise ValueError(f"pose of object {name!r} has a zero quaternion")
            poses[name] = pose
        markers = {
            path: _EMPTY if np.size(pts) == 0 else _as_array(pts, what, (None, 3))
            for path, pts, what in (
                (TARGETS, targets, "targets"),
                (PLANNED, planned_contacts, "planned_contacts"),
                (ACHIEVED, achieved_contacts, "achieved_contacts"),
            )
            if pts is not None
        }

        body = self.kinematics.body_transforms(q.astype(np.float32))  # (body_count, 7)
        points = self.kinematics.points(q.astype(np.float32))  # (n_points, 3)
        for op, T in zip(self._link_ops, _matrices(body), strict=True):
            op.Set(_gf(T), frame)
        self._skin.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points, np.float32)), frame)
        self._skin.GetExtentAttr().Set(_extent(points, self.mp_radius), frame)
        for name, pose in poses.items():
            obj = self._objects[name]
            obj.op.Set(_gf(_matrices(pose)[0]), frame)
            obj.frames.append(frame)
            obj.poses.append(pose)
        for path, pts in markers.items():  # a point set first given now is empty in the earlier frames
            self._markers.setdefault(path, [_EMPTY] * len(self.frames)).append(pts)
        for history in self._markers.values():
            if len(history) == len(self.frames):  # a set not given in this frame
                history.append(_EMPTY)
        self.frames.append(frame)
        self._values.append(values)
        snapshot = {"frame": frame, "time": time, "points": points, "values": values}
        snapshot.update({path: markers.get(path, _EMPTY) for path in (TARGETS, PLANNED, ACHIEVED)})
        snapshot["objects"] = {n: o.poses[-1] for n, o in self._objects.items() if o.poses}
        if self._first is None:
            self._first = snapshot
        self._last = snapshot

    # writing ----------------------------------------------------------------------------------------------------
    def _value_limits(self) -> tuple[float, float]:
        if self.value_range is not None:
            return float(self.value_range[0]), float(self.value_range[1])
        given = [v for v in self._values if v is not None]
        lo, hi = min(0.0, min(v.min() for v in given)), max(v.max() for v in given)
        return lo, hi if hi > lo else lo + 1.0

    def _colors(self, values: np.ndarray | None, limits: tuple[float, float] | None) -> np.ndarray:
        return self.base_colors if values is None else _value_colors(values, *limits)

    def _write_points(self, path: str, history: list[np.ndarray], color: tuple[float, float, float]) -> None:
        if path.count("/") > 2:
            UsdGeom.Scope.Define(self.stage, path.rsplit("/", 1)[0])
        prim = UsdGeom.Points.Define(self.stage, path)
        prim.GetWidthsAttr().Set(Vt.FloatArray([2 * MARKER_RADIUS]))
        prim.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        prim.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*color)]))
        for frame, pts in zip(self.frames, history, strict=True):
            prim.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(pts, np.float32)), frame)
            prim.GetExtentAttr().Set(_extent(pts, MARKER_RADIUS), frame)

    def close(self) -> Path:
        """Write the stage (and the preview PNG); returns the stage path. Closing again returns it again.

        Writes the MP colours, the target and contact point sets, the object trajectories and the time range (the
        first and last recorded time codes), then saves the file atomically (a temporary file, then a rename).

        Raises:
            RuntimeError: Nothing was recorded.
        """
        if self._closed:
            return self.path
        if not self.frames:
            raise RuntimeError(f"{self.path}: nothing recorded; call record() at least once before close()")
        stage = self.stage
        stage.SetStartTimeCode(self.frames[0])
        stage.SetEndTimeCode(self.frames[-1])

        color_pv = self._skin.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
        limits = self._value_limits() if any(v is not None for v in self._values) else None
        if limits is None:
            color_pv.Set(Vt.Vec3fArray.FromNumpy(self.base_colors))
        else:
            for frame, values in zip(self.frames, self._values, strict=True):
                color_pv.Set(Vt.Vec3fArray.FromNumpy(self._colors(values, limits)), frame)
            prim = self._skin.GetPrim()
            prim.CreateAttribute("mgwarp:valueRange", Sdf.ValueTypeNames.Float2, custom=True).Set(Gf.Vec2f(*limits))
            prim.CreateAttribute("mgwarp:valueLabel", Sdf.ValueTypeNames.String, custom=True).Set(self.value_label)

        colors = {TARGETS: TARGET_COLOR, PLANNED: PLANNED_COLOR, ACHIEVED: ACHIEVED_COLOR}
        for path, history in self._markers.items():
            self._write_points(path, history, colors[path])

        for obj in self._objects.values():
            imageable = UsdGeom.Imageable(stage.GetPrimAtPath(f"/World/Objects/{obj.prim_name}"))
            if not obj.frames:
                imageable.GetVisibilityAttr().Set(UsdGeom.Tokens.invisible)
                continue
            if obj.frames[0] > self.frames[0]:  # hidden until its first pose
                imageable.GetVisibilityAttr().Set(UsdGeom.Tokens.invisible, self.frames[0])
                imageable.GetVisibilityAttr().Set(UsdGeom.Tokens.inherited, obj.frames[0])
            if len(obj.poses) < 2:
                continue
            UsdGeom.Scope.Define(stage, "/World/Trajectories")
            curve = UsdGeom.BasisCurves.Define(stage, f"/World/Trajectories/{obj.prim_name}")
            positions = np.stack([p[:3] for p in obj.poses]).astype(np.float32)
            curve.GetTypeAttr().Set(UsdGeom.Tokens.linear)
            curve.GetCurveVertexCountsAttr().Set(Vt.IntArray([len(positions)]))
            curve.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(positions))
            curve.GetWidthsAttr().Set(Vt.FloatArray([CURVE_WIDTH]))
            curve.SetWidthsInterpolation(UsdGeom.Tokens.constant)
            curve.GetExtentAttr().Set(_extent(positions, CURVE_WIDTH))
            curve.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*obj.color)]))

        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.stem}.partial{self.path.suffix}")
        try:
            if not stage.GetRootLayer().Export(str(tmp)):
                raise OSError(f"cannot write {self.path}")
            os.replace(tmp, self.path)
        finally:
            tmp.unlink(missing_ok=True)
        if self.preview:
            self._write_preview(limits)
        self._closed = True
        return self.path

    def _write_preview(self, limits: tuple[float, float] | None) -> None:
        """3-D scatter of MPs, objects, targets and contacts at the first and last frames, as a PNG."""
        from matplotlib.figure import Figure

        snaps = [self._first] if self._first["frame"] == self._last["frame"] else [self._first, self._last]
        fig = Figure(figsize=(6.5 * len(snaps), 6.5), dpi=100)
        drawn = []  # everything plotted, for one shared cube of axis limits
        for i, snap in enumerate(snaps):
            ax = fig.add_subplot(1, len(snaps), i + 1, projection="3d")
            pts = snap["points"]
            ax.scatter(*pts.T, c=self._colors(snap["values"], limits), s=4, depthshade=False)
            drawn.append(pts)
            for name, pose in snap["objects"].items():
                obj = self._objects[name]
                T = _matrices(pose)[0]
                surface = obj.surface @ T[:3, :3].T + T[:3, 3]
                ax.scatter(*surface.T, color=obj.color, s=2, alpha=0.6, depthshade=False)
                track = np.stack([p[:3] for f, p in zip(obj.frames, obj.poses, strict=True) if f <= snap["frame"]])
                ax.plot(*track.T, color=obj.color, lw=1)
                drawn.append(surface)
            for key, marker, color, label in (
                (TARGETS, "x", TARGET_COLOR, "targets"),
                (PLANNED, "o", PLANNED_COLOR, "planned contacts"),
                (ACHIEVED, "^", ACHIEVED_COLOR, "achieved contacts"),
            ):
                if len(snap[key]):
                    ax.scatter(*snap[key].T, marker=marker, color=color, s=30, label=label, depthshade=False)
                    drawn.append(snap[key])
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="upper right", fontsize=8)
            ax.set_title(f"{self.robot.name}: time code {snap['frame']} (t = {snap['time']:.3f} s)")
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
            ax.set_zlabel("z [m]")
        everything = np.concatenate(drawn)
        center = (everything.min(axis=0) + everything.max(axis=0)) / 2
        half = max(float(np.ptp(everything, axis=0).max()) / 2, 0.05)
        for ax in fig.axes:
            ax.set_xlim(center[0] - half, center[0] + half)
            ax.set_ylim(center[1] - half, center[1] + half)
            ax.set_zlim(center[2] - half, center[2] + half)
            ax.set_box_aspect((1, 1, 1))
        if limits is not None:
            from matplotlib import colormaps
            from matplotlib.cm import ScalarMappable
            from matplotlib.colors import Normalize

            mappable = ScalarMappable(Normalize(*limits), colormaps[VALUE_CMAP])
            fig.colorbar(mappable, ax=fig.axes, shrink=0.6, label=self.value_label)
        fig.savefig(self.preview_path, bbox_inches="tight")

    def __enter__(self) -> UsdRecorder:
        return self

    def __exit__(self, *exc_info) -> None:
        if not self._closed and self.frames:
            self.close()


def export_robot(robot: Robot, skin: Skin, path: str | Path, q: Any | None = None, color_by: str = "region") -> Path:
    """Write a static stage of ``robot`` at ``q`` with its ``skin`` (time code 0 only), plus its preview PNG.

    The stage is also a physics USD (``mgwarp.usd_physics.author_robot_physics``: rigid bodies with mass and
    inertia, colliders, joints with axes, limits and frames, mimic joints, an articulation root at
    ``/World/Robot``), so ``Robot.from_file`` (``mgwarp robot info``) loads it back as the same robot: the same
    links, joints, limits and FK.

    Args:
        robot: The robot.
        skin: Its skin.
        path: Output ``.usda`` / ``.usd`` / ``.usdc`` file.
        q: Joint coordinates ``(dof_count,)`` [rad or m] (default ``robot.neutral_q()``).
        color_by: ``"region"`` or ``"link"``.

    Returns:
        The stage path; the preview is ``<stem>_preview.png`` beside it.
    """
    from .usd_physics import author_robot_physics

    recorder = UsdRecorder(path, robot, skin, color_by=color_by)
    q = robot.neutral_q() if q is None else q
    recorder.record(0.0, q)
    world_from_link = _matrices(recorder.kinematics.body_transforms(np.asarray(q, dtype=np.float32)))
    author_robot_physics(
        recorder.stage, robot, "/World/Robot", recorder.link_paths, recorder.shape_paths, world_from_link
    )
    return recorder.close()
