"""Robot: one kinematic description, loaded through Newton's importers (URDF, MJCF, USD).

The robot's kinematics come from the Newton model alone; mgwarp only reads its flat joint arrays, orders the
joints parents-first, and keeps one finalized model per Warp device.
"""

from __future__ import annotations

import hashlib
import math
import re
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import newton
import numpy as np
import warp as wp

from .devices import warp_device
from .kernels.fk import launch_body_transforms
from .urdf import UrdfError, enclosing_package_dirs, mesh_links, urdf_source

SUPPORTED_JOINTS = (newton.JointType.REVOLUTE, newton.JointType.PRISMATIC, newton.JointType.FIXED)
URDF_SUFFIXES = (".urdf",)
MJCF_SUFFIXES = (".xml", ".mjcf")
USD_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")
#: A joint whose lower and upper limits are both at least this far from 0 [rad or m] is unbounded: URDF
#: ``continuous`` joints come from Newton's importer with limits of +/-1e10.
UNBOUNDED_LIMIT = 1e6
#: Range that configurations of unbounded joints are sampled from [rad] (one full turn).
CONTINUOUS_RANGE = (-np.pi, np.pi)


class RobotError(ValueError):
    """A robot file that cannot be loaded or a robot mgwarp cannot handle."""


def default_robot_path() -> Path:
    """Path of the shipped dual-arm robot (two 7-DoF arms on a fixed torso)."""
    return Path(str(resources.files("mgwarp") / "assets" / "dual_arm.urdf"))


@dataclass(frozen=True)
class RobotArrays:
    """The robot's joint data on one Warp device, as the kinematics kernels take it."""

    joint_order: wp.array  # (joint_count,) int, parents before children
    joint_type: wp.array
    joint_parent: wp.array
    joint_child: wp.array
    joint_q_index: wp.array  # (joint_count,) int, the column of q that drives the joint (a mimic joint: its leader's)
    joint_q_scale: wp.array  # (joint_count,) float, joint coordinate = scale * q[joint_q_index] + offset
    joint_q_offset: wp.array  # (joint_count,) float [rad or m]
    joint_qd_start: wp.array
    joint_X_p: wp.array
    joint_X_c: wp.array
    joint_axis: wp.array
    motion_joint: wp.array  # (motion_count,) int, the movable joints in Newton's dof order (mimic joints included)
    motion_dof: wp.array  # (motion_count,) int, the column of q that drives each (itself, or its leader's)
    motion_scale: wp.array  # (motion_count,) float, d(joint coordinate) / d(q[motion_dof]): 1, or the multiplier
    dof_motion_start: wp.array  # (dof_count + 1,) int, the motions of dof d are dof_motion[start[d]:start[d + 1]]
    dof_motion: wp.array  # (motion_count,) int, motions grouped by dof, the dof's own joint first
    body_motion_mask: wp.array  # (body_count, motion_count) int, 1 where the motion's joint carries the body
    dof_pair_row: wp.array  # (dof_count (dof_count + 1) / 2,) int, row i of each upper-triangle entry (i <= j)
    dof_pair_col: wp.array  # same shape, column j; entry 0 is (0, 0)
    root_transform: wp.transform

    def body_transforms(self, joint_q: wp.array, body_q: wp.array) -> None:
        """Launch the batched FK kernel: ``joint_q (B, dof_count) -> body_q (B, n_body)``."""
        launch_body_transforms(
            self.joint_order,
            self.joint_type,
            self.joint_parent,
            self.joint_child,
            self.joint_q_index,
            self.joint_q_scale,
            self.joint_q_offset,
            self.joint_qd_start,
            self.joint_X_p,
            self.joint_X_c,
            self.joint_axis,
            self.root_transform,
            joint_q,
            body_q,
        )


class Robot:
    """A fixed-base articulated robot built from a robot description file.

    Attributes:
        name: Robot name (file stem).
        source: Path of the robot file.
        builder: The ``newton.ModelBuilder`` holding this robot alone (replicate it into scenes).
        link_names: Body names, ``(body_count,)``, in Newton's body order.
        joint_names: Names of the independent movable joints, in the order of ``q`` (mimic joints are not in ``q``:
            they follow their leader, see ``mimic``).
        mimic: ``{follower: (leader, multiplier, offset)}``, the mimic joints (URDF ``<mimic>``): the follower's
            coordinate is ``multiplier * q[leader] + offset`` in FK, Jacobians (chain rule into the leader's column),
            IK and the scene.
        joint_limits: ``(dof_count, 2)`` lower/upper limits [rad or m], float64 (as loaded: huge for continuous
            joints; clamping to them is harmless, sampling within them is not: see ``sampling_limits``).
        continuous: ``(dof_count,)`` bool, joints without limits (URDF ``continuous``).
        body_joint: ``(body_count,)`` joint whose child is the body (-1: none).
        dof_joint: ``(dof_count,)`` joint of each dof (every independent movable joint has one).
        motion_joint: ``(motion_count,)`` every movable joint (mimic joints included), in Newton's coordinate order.
        motion_dof: ``(motion_count,)`` the dof (column of ``q``) driving each motion; ``motion_scale`` its factor.
        body_dof_mask: ``(body_count, dof_count)`` bool, True where the dof's joint (or a mimic joint following it)
            lies on the chain from the body to the root (the nonzero columns of the body's point Jacobians).
    """

    def __init__(self, builder: newton.ModelBuilder, name: str, source: Path | None = None):
        self.builder = builder
        self.name = name
        self.source = source
        #: The ``from_file`` options that differ from their defaults (package_dirs, allow_missing_meshes,
        #: fuse_capsules): what a dataset records to load the same robot again.
        self.load_options: dict = {}
        #: ``{link: [(kind, file or URI)]}``: meshes that could not be found when the robot was loaded with
        #: ``allow_missing_meshes`` (kind ``"collision"`` or ``"visual"`` for URDF robots; link ``"?"`` and kind
        #: ``"mesh"`` where the importer did not say), those shapes missing; empty for a complete robot.
        self.missing_meshes: dict[str, list[tuple[str, str]]] = {}
        #: ``{joint: value}`` [rad or m]: the start pose given for this robot (``set_start_pose``); the tasks start
        #: from it over ``mgwarp.control.tasks.START_POSES`` (``default_q0``). Empty: none given.
        self.start_pose: dict[str, float] = {}
        self._models: dict[str, newton.Model] = {}
        self._arrays: dict[str, RobotArrays] = {}
        model = self.model("cpu")
        if model.body_count == 0:
            raise RobotError(f"{self._where()}: the robot has no links")
        joint_type = model.joint_type.numpy()
        bad = [
            f"{_short(model.joint_label[j])} ({newton.JointType(t).name})"
            for j, t in enumerate(joint_type)
            if t not in SUPPORTED_JOINTS
        ]
        if bad:
            raise RobotError(
                f"{self._where()}: unsupported joint types {', '.join(bad)}; mgwarp handles fixed-base robots with "
                "revolute, prismatic and fixed joints (load with floating=False)"
            )
        if model.joint_coord_count != model.joint_dof_count:
            raise RobotError(f"{self._where()}: joint coordinates and degrees of freedom differ")
        self.link_names = [_short(label) for label in model.body_label]
        if len(set(self.link_names)) != len(self.link_names):
            self.link_names = list(model.body_label)
        movable = [j for j, t in enumerate(joint_type) if t != newton.JointType.FIXED]
        qd_start = model.joint_qd_start.numpy()
        movable.sort(key=lambda j: qd_start[j])  # one coordinate per movable joint: motion m = qd_start
        labels = [_short(model.joint_label[j]) for j in range(model.joint_count)]
        if len({labels[j] for j in movable}) != len(movable):
            labels = list(model.joint_label)
        leader = _mimic_leaders(model, movable)
        independent = [j for j in movable if j not in leader]
        self.joint_names = [labels[j] for j in independent]
        self.mimic = {labels[j]: (labels[r], float(mult), float(off)) for j, (r, mult, off) in leader.items()}
        limits = np.stack([model.joint_limit_lower.numpy(), model.joint_limit_upper.numpy()], axis=1)
        self.joint_limits = limits[[qd_start[j] for j in independent]].astype(np.float64).reshape(-1, 2)
        self.continuous = np.all(np.abs(self.joint_limits) >= UNBOUNDED_LIMIT, axis=1)
        self.joint_order = _parents_first(model.joint_parent.numpy(), model.joint_child.numpy())
        self.body_joint = np.full(model.body_count, -1, dtype=np.int32)
        self.body_joint[model.joint_child.numpy()] = np.arange(model.joint_count, dtype=np.int32)
        self.body_parent = np.full(model.body_count, -1, dtype=np.int32)
        self.body_parent[model.joint_child.numpy()] = model.joint_parent.numpy()
        self.dof_joint = np.asarray(independent, dtype=np.int32).reshape(-1)
        dof_of = {j: d for d, j in enumerate(independent)}
        self.motion_joint = np.asarray(movable, dtype=np.int32).reshape(-1)
        self.motion_dof = np.array([dof_of[leader[j][0]] if j in leader else dof_of[j] for j in movable], np.int32)
        self.motion_scale = np.array([leader[j][1] if j in leader else 1.0 for j in movable], dtype=np.float32)
        self.motion_offset = np.array([leader[j][2] if j in leader else 0.0 for j in movable], dtype=np.float32)
        self.body_motion_mask = np.zeros((model.body_count, len(movable)), dtype=bool)
        joint_parent = model.joint_parent.numpy()
        for body in range(model.body_count):
            joint = self.body_joint[body]
            while joint >= 0:
                if joint_type[joint] != newton.JointType.FIXED:
                    self.body_motion_mask[body, qd_start[joint]] = True
                joint = self.body_joint[joint_parent[joint]] if joint_parent[joint] >= 0 else -1
        self.body_dof_mask = np.zeros((model.body_count, len(independent)), dtype=bool)
        for m, d in enumerate(self.motion_dof):
            self.body_dof_mask[:, d] |= self.body_motion_mask[:, m]

    # construction -----------------------------------------------------------------------------------------------
    @classmethod
    def from_file(
        cls,
        path: str | Path,
        floating: bool = False,
        allow_missing_meshes: bool = False,
        fuse_capsules: bool = True,
        start_pose: Mapping[str, float] | None = None,
        **importer_kwargs,
    ) -> Robot:
        """Load a URDF (``.urdf``), MJCF (``.xml``/``.mjcf``) or USD (``.usd*``) file through Newton.

        A URDF capsule written the URDF way (a ``<cylinder>`` and a ``<sphere>`` of its radius centred on each end
        cap, as separate ``<collision>`` elements of one link) loads as one capsule shape (see the module function
        ``mgwarp.urdf.fuse_urdf_capsules``), unless ``fuse_capsules=False``.

        Args:
            path: Robot description file.
            floating: Keep a free root joint; mgwarp's kinematics need ``False`` (fixed base).
            fuse_capsules: Load URDF capsules written as cylinder + two spheres as one capsule shape (True).
            allow_missing_meshes: Load a robot whose meshes cannot all be found (``package://`` URIs that do not
                resolve, missing files), warning per mesh: those links get no geometry and no skin. False
                (default): an error naming them.
            start_pose: ``{joint: value}`` [rad or m], the tasks' start pose for these joints (``set_start_pose``).
            importer_kwargs: Passed to ``ModelBuilder.add_urdf`` / ``add_mjcf`` / ``add_usd`` (e.g.
                ``package_dirs=[...]``, the folders holding the URDF's ``package://`` packages).

        Raises:
            FileNotFoundError: The file does not exist.
            RobotError: The file cannot be parsed, refers to a mesh that does not exist or a ``package://`` /
                ``model://`` URI that does not resolve (unless ``allow_missing_meshes``), or the robot has
                unsupported joints, or ``start_pose`` names a joint it does not have or a value outside its limits.
        """
        path = Path(path).expanduser().resolve()
        if not path.is_file():
            raise FileNotFoundError(f"robot file not found: {path}")
        given_dirs = list(importer_kwargs.get("package_dirs") or [])
        suffix = path.suffix.lower()
        if suffix in URDF_SUFFIXES:  # the packages the URDF sits in resolve as ROS tools resolve them
            own = enclosing_package_dirs(path)
            given = [str(d) for d in importer_kwargs.get("package_dirs") or []]
            if own or given:
                importer_kwargs = {**importer_kwargs, "package_dirs": given + [d for d in own if d not in given]}
        source = str(path)
        if suffix in URDF_SUFFIXES:
            try:
                source, importer_kwargs = urdf_source(path, importer_kwargs, fuse_capsules)
            except UrdfError as exc:
                raise RobotError(str(exc)) from None
        builder = newton.ModelBuilder()
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                if suffix in URDF_SUFFIXES:
                    builder.add_urdf(source, floating=floating, **importer_kwargs)
                elif suffix in MJCF_SUFFIXES:
                    builder.add_mjcf(str(path), floating=floating, **importer_kwargs)
                elif suffix in USD_SUFFIXES:
                    builder.add_usd(str(path), floating=floating, **importer_kwargs)
                else:
                    raise RobotError(
                        f"{path}: unknown robot file type {suffix!r}; expected one of "
                        f"{', '.join(URDF_SUFFIXES + MJCF_SUFFIXES + USD_SUFFIXES)}"
                    )
        except RobotError:
            raise
        except Exception as exc:  # importers raise many kinds (ParseError, KeyError, ValueError ...)
            what = " ".join(str(exc).split())  # one line (pxr's errors span several)
            hint = " (not a USD stage that can be opened?)" if suffix in USD_SUFFIXES else ""
            raise RobotError(f"{path}: cannot load robot description{hint}: {type(exc).__name__}: {what}") from exc
        missing = [m.group(1) for w in caught if (m := _MISSING_ASSET.match(str(w.message)))]
        unresolved = [m.group(1) for w in caught if (m := _UNRESOLVED_URI.search(str(w.message)))]
        where: dict[str, list[tuple[str, str]]] = {}  # file -> [(link, kind)]
        if missing or unresolved:  # the importer skips such a mesh: the link would have no geometry and no skin
            where = mesh_links(path, missing + unresolved) if suffix in URDF_SUFFIXES else {}

            def named(files, shown=3):
                def links(f):
                    return sorted({link for link, _ in where.get(f, [])}, key=[w[0] for w in where[f]].index)

                text = ", ".join(f + (f" (link {', '.join(links(f))})" if where.get(f) else "") for f in files[:shown])
                return text + (f" and {len(files) - shown} more" if len(files) > shown else "")

            problems = []
            if missing:
                problems.append(f"mesh file not found: {named(missing)}")
            if unresolved:
                dirs = [str(d) for d in importer_kwargs.get("package_dirs") or []]
                problems.append(
                    f"mesh URI not resolved: {named(unresolved)}; searched the URDF's own package tree"
                    + (f" and package_dirs {dirs}" if dirs else "")
                    + " (give the folder holding the package: package_dirs=[DIR], --package-dir DIR, or"
                    " ROS_PACKAGE_PATH)"
                )
            text = f"{path}: " + "; ".join(problems)
            if not allow_missing_meshes:
                raise RobotError(
                    text + "; allow_missing_meshes=True (--allow-missing-meshes) loads it without those meshes (no "
                    "skin there)"
                )
            warnings.warn(text + ": loaded without them (allow_missing_meshes), those links get no skin", stacklevel=2)
        robot = cls(builder, name=path.stem, source=path)
        for f in missing + unresolved:
            for link, kind in where.get(f, [("?", "mesh")]):
                robot.missing_meshes.setdefault(link, []).append((kind, f))
        robot.load_options = {
            k: v
            for k, v in (
                ("package_dirs", [str(Path(d).expanduser().resolve()) for d in given_dirs]),
                ("allow_missing_meshes", bool(allow_missing_meshes)),
                ("fuse_capsules", bool(fuse_capsules)),
            )
            if v != {"package_dirs": [], "allow_missing_meshes": False, "fuse_capsules": True}[k]
        }
        if start_pose:
            robot.set_start_pose(start_pose)
        return robot

    @classmethod
    def default(cls, start_pose: Mapping[str, float] | None = None) -> Robot:
        """The shipped dual-arm robot (``start_pose`` as in ``from_file``)."""
        return cls.from_file(default_robot_path(), start_pose=start_pose)

    def set_start_pose(self, pose: Mapping[str, float]) -> None:
        """Start the tasks (and ``train-local --states around``, and the self-contact pair list of datasets) with
        the joints ``pose`` names at its values [rad or m] (the others as ``START_POSES`` or neutral); replaces a
        pose given before and is recorded in ``load_options`` (a dataset reloads the robot with it).

        Raises:
            RobotError: ``pose`` names a joint the robot does not have (the message lists its joints), a mimic joint
                (it follows its leader: set the leader), or a value that is not finite or lies outside the joint's
                limits.
        """
        pose = {str(k): float(v) for k, v in dict(pose).items()}
        for name, value in pose.items():
            if name in self.mimic:
                lead = self.mimic[name][0]
                raise RobotError(f"start pose: {name} is a mimic joint (it follows {lead}); set {lead} instead")
            if name not in self.joint_names:
                raise RobotError(
                    f"start pose: {self.name} has no joint {name!r}; its joints are: {', '.join(self.joint_names)}"
                )
            lo, hi = self.joint_limits[self.joint_names.index(name)]
            if not (math.isfinite(value) and lo <= value <= hi):
                raise RobotError(f"start pose: {name} = {value:g} is outside its limits [{lo:g}, {hi:g}]")
        self.start_pose = pose
        if pose:
            self.load_options["start_pose"] = dict(pose)
        else:
            self.load_options.pop("start_pose", None)

    # device data ------------------------------------------------------------------------------------------------
    def model(self, device: wp.context.Devicelike = "cpu") -> newton.Model:
        """The finalized ``newton.Model`` of this robot on ``device`` (cached)."""
        key = warp_device(device)
        if key not in self._models:
            self._models[key] = self.builder.finalize(device=key)
        return self._models[key]

    def arrays(self, device: wp.context.Devicelike = "cpu") -> RobotArrays:
        """Joint arrays for the kinematics kernels on ``device`` (cached)."""
        key = warp_device(device)
        if key not in self._arrays:
            m = self.model(key)
            rows, cols = np.triu_indices(self.dof_count)
            index, scale, offset = self.joint_coordinate_map()
            by_dof = np.argsort(self.motion_dof, kind="stable")  # the dof's own joint (lowest index) first
            start = np.searchsorted(self.motion_dof[by_dof], np.arange(self.dof_count + 1))
            self._arrays[key] = RobotArrays(
                joint_order=wp.array(self.joint_order, dtype=int, device=key),
                joint_type=m.joint_type,
                joint_parent=m.joint_parent,
                joint_child=m.joint_child,
                joint_q_index=wp.array(index, dtype=int, device=key),
                joint_q_scale=wp.array(scale, dtype=float, device=key),
                joint_q_offset=wp.array(offset, dtype=float, device=key),
                joint_qd_start=m.joint_qd_start,
                joint_X_p=m.joint_X_p,
                joint_X_c=m.joint_X_c,
                joint_axis=m.joint_axis,
                motion_joint=wp.array(self.motion_joint, dtype=int, device=key),
                motion_dof=wp.array(self.motion_dof, dtype=int, device=key),
                motion_scale=wp.array(self.motion_scale, dtype=float, device=key),
                dof_motion_start=wp.array(start.astype(np.int32), dtype=int, device=key),
                dof_motion=wp.array(by_dof.astype(np.int32), dtype=int, device=key),
                body_motion_mask=wp.array(self.body_motion_mask.astype(np.int32), dtype=int, device=key),
                dof_pair_row=wp.array(rows.astype(np.int32), dtype=int, device=key),
                dof_pair_col=wp.array(cols.astype(np.int32), dtype=int, device=key),
                root_transform=wp.transform_identity(),
            )
        return self._arrays[key]

    def joint_coordinate_map(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per joint ``(joint_count,)``: the column of ``q`` driving it (int32; 0 for fixed joints), and the scale and
        offset (float32) with which: ``joint coordinate = scale * q[index] + offset`` (1 and 0 unless a mimic)."""
        n = self.model("cpu").joint_count
        index, scale, offset = np.zeros(n, np.int32), np.ones(n, np.float32), np.zeros(n, np.float32)
        index[self.motion_joint] = self.motion_dof
        scale[self.motion_joint] = self.motion_scale
        offset[self.motion_joint] = self.motion_offset
        return index, scale, offset

    def coordinates(self, q: np.ndarray) -> np.ndarray:
        """Newton's ``joint_q`` of this robot for ``q`` ``(..., dof_count)``: ``(..., motion_count)`` float32 with
        every mimic joint at ``multiplier * q[leader] + offset`` (e.g. for ``newton.eval_fk``)."""
        q = np.asarray(q, dtype=np.float32)
        return (q[..., self.motion_dof] * self.motion_scale + self.motion_offset).astype(np.float32)

    # description ------------------------------------------------------------------------------------------------
    @property
    def motion_count(self) -> int:
        """Number of movable joints, mimic joints included (Newton's joint coordinates)."""
        return len(self.motion_joint)

    @property
    def dof_count(self) -> int:
        """Number of joint coordinates (length of ``q``)."""
        return len(self.joint_names)

    @property
    def body_count(self) -> int:
        return len(self.link_names)

    def link_index(self, name: str) -> int:
        """Index of a link by name; raises ``KeyError`` naming the valid links."""
        try:
            return self.link_names.index(name)
        except ValueError:
            raise KeyError(f"unknown link {name!r}; links are: {', '.join(self.link_names)}") from None

    def neutral_q(self) -> np.ndarray:
        """A configuration inside the joint limits: 0 clipped to the limits, ``(dof_count,)`` float32."""
        lo, hi = self.joint_limits.T
        return np.clip(0.0, lo, hi).astype(np.float32)

    @property
    def sampling_limits(self) -> np.ndarray:
        """``(dof_count, 2)`` range to draw configurations from: the joint limits, with [-pi, pi] for continuous
        joints (their +/-1e10 limits would give angles of ~1e9 rad, meaningless in float32)."""
        limits = self.joint_limits.copy()
        limits[self.continuous] = CONTINUOUS_RANGE
        return limits

    def require_dof(self, what: str) -> None:
        """Raise ``RobotError`` if the robot has no movable joints (``what`` names the operation that needs them)."""
        if self.dof_count == 0:
            raise RobotError(f"{self._where()}: robot has no movable joints; {what} needs at least one")

    def sample_q(self, n: int, seed: int = 0, margin: float = 0.0) -> np.ndarray:
        """``n`` configurations drawn uniformly within ``sampling_limits`` shrunk by ``margin`` [rad or m] (per
        joint at most a quarter of its range, e.g. for a gripper finger), ``(n, dof)``."""
        lo, hi = self.sampling_limits.T
        m = np.minimum(margin, (hi - lo) / 4)
        lo, hi = lo + m, hi - m
        rng = np.random.default_rng(seed)
        return rng.uniform(lo, hi, size=(n, self.dof_count)).astype(np.float32)

    def fingerprint(self) -> str:
        """A short hash of link names, joint names and joint frames: skins and datasets carry it."""
        m = self.model("cpu")
        h = hashlib.sha256()
        h.update("|".join(self.link_names).encode())
        h.update("|".join(self.joint_names).encode())
        for arr in (m.joint_X_p, m.joint_X_c, m.joint_axis):
            h.update(np.round(arr.numpy().astype(np.float64), 6).tobytes())
        if self.mimic:  # robots without mimic joints keep the fingerprint they had before mimic support
            h.update(repr(sorted((k, v[0], round(v[1], 6), round(v[2], 6)) for k, v in self.mimic.items())).encode())
        return h.hexdigest()[:16]

    def summary(self) -> str:
        """Human-readable description: links, joints and limits."""
        lines = [f"robot {self.name}: {self.body_count} links, {self.dof_count} DoF"]
        if self.source is not None:
            lines.append(f"source: {self.source}")
        lines.append("joints (q order)            lower [rad|m]  upper [rad|m]")
        for name, (lo, hi), free in zip(self.joint_names, self.joint_limits, self.continuous, strict=True):
            lines.append(f"  {name:<26s} {'continuous':>27s}" if free else f"  {name:<26s} {lo:>12.3f}  {hi:>12.3f}")
        for name, (lead, mult, off) in self.mimic.items():
            lines.append(f"  {name:<26s} mimic: {mult:g} * {lead} + {off:g}")
        if self.start_pose:
            lines.append("start pose given: " + ", ".join(f"{k}={v:g}" for k, v in self.start_pose.items()))
        lines.append("links: " + ", ".join(self.link_names))
        return "\n".join(lines)

    def _where(self) -> str:
        return str(self.source) if self.source is not None else self.name


_MISSING_ASSET = re.compile(r"Asset file (.+) does not exist$")  # Newton importers' warning for a missing mesh
#: Newton's URDF importer's warnings for a ``package://`` / ``model://`` URI it could not resolve (the mesh skipped)
_UNRESOLVED_URI = re.compile(r'resolve (?:package "[^"]*" in )?(?:model:// )?URI "([^"]+)"')


def parse_start_pose(items: str | Iterable[str]) -> dict[str, float]:
    """``{joint: value}`` from ``JOINT=VALUE`` items (a string may hold several, comma-separated), as
    ``--start-pose`` takes them; ValueError naming an item that is not ``JOINT=NUMBER``."""
    pose = {}
    for item in [items] if isinstance(items, str) else list(items):
        for part in filter(None, (p.strip() for p in item.split(","))):
            name, sep, value = (t.strip() for t in part.partition("="))
            try:
                number = float(value)
            except ValueError:
                number = None
            if not (sep and name) or number is None:
                raise ValueError(f"start pose: expected JOINT=VALUE (a number, rad or m), got {part!r}")
            pose[name] = number
    return pose


def _mimic_leaders(model: newton.Model, movable: list[int]) -> dict[int, tuple[int, float, float]]:
    """``{follower joint: (leader joint, multiplier, offset)}`` from Newton's ``joint_mimic_*`` arrays (its importers
    already flatten mimic chains, so every leader is independent)."""
    reference = getattr(model, "joint_mimic_joint", None)
    if reference is None:
        return {}
    reference, coeffs = reference.numpy(), model.joint_mimic_coeffs.numpy()
    moving = set(movable)
    leaders = {}
    for j in movable:
        r = int(reference[j])
        if r >= 0:
            if r not in moving or int(reference[r]) >= 0:
                raise RobotError(
                    f"mimic joint {model.joint_label[j]} follows {model.joint_label[r]}, not an independent joint"
                )
            leaders[j] = (r, float(coeffs[j][1]), float(coeffs[j][0]))
    return leaders


def _short(label: str) -> str:
    return label.rsplit("/", 1)[-1]


def _parents_first(joint_parent: np.ndarray, joint_child: np.ndarray) -> np.ndarray:
    """Joint indices ordered so that each joint's parent body is placed before it."""
    placed = {-1}
    order: list[int] = []
    pending = list(range(len(joint_parent)))
    while pending:
        ready = [j for j in pending if joint_parent[j] in placed]
        if not ready:
            raise RobotError("the joint graph has a cycle or a joint whose parent body is never reached")
        for j in ready:
            order.append(j)
            placed.add(int(joint_child[j]))
        pending = [j for j in pending if j not in set(ready)]
    return np.asarray(order, dtype=np.int32)
