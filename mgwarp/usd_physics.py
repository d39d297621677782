"""UsdPhysics description of a robot on a USD stage, so that the stage loads back as the same robot.

``author_robot_physics`` turns the link prims that ``mgwarp.usd.UsdRecorder`` writes into what a physics importer
(Newton's ``ModelBuilder.add_usd``, Isaac Sim) reads:

- every link prim: ``UsdPhysics.RigidBodyAPI`` and ``MassAPI`` (mass [kg], centre of mass in the link frame [m],
  principal moments [kg m^2] and axes from the Newton model's ``body_mass`` / ``body_com`` / ``body_inertia``),
  with its world transform at ``q`` as the default (untimed) value that importers read;
- every collision shape prim: ``CollisionAPI`` (meshes also ``MeshCollisionAPI`` with ``approximation = none``,
  the triangle mesh as loaded);
- ``<root>/joints/j<NNN>/<joint>``: ``FixedJoint``, ``RevoluteJoint`` (limits in degrees) or ``PrismaticJoint``
  (limits in metres) between parent and child link, in the Newton model's joint order (the joint from the
  world to the root link has no ``body0``; the ``j<NNN>`` scopes keep that order, as importers visit joints in
  path order and Newton's depth-first joint sort breaks ties by it). USD joints turn about their frame's X, Y or
  Z axis only: a joint whose axis is another direction (or a negative one) gets joint frames rotated by ``R``
  with ``R @ e_token = axis`` on both sides (``X_p R`` and ``X_c R``), which leaves the motion
  ``X_p Rot(axis, q) X_c^-1`` unchanged (and the robot's fingerprint changes: the frames are other numbers);
- mimic joints: Newton's ``NewtonMimicAPI`` (``newton:mimicJoint``, ``newton:mimicCoef0`` offset in the
  follower's USD units, ``newton:mimicCoef1`` multiplier), which Newton's importer reads into
  ``joint_mimic_joint`` / ``joint_mimic_coeffs``; other importers ignore it (the follower is then a free joint);
- ``<root>``: ``ArticulationRootAPI``.

Not written: joint drives, effort and velocity limits, armature, friction, materials, visual meshes.
"""

from __future__ import annotations

import newton
import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics

from .robot import UNBOUNDED_LIMIT, Robot
from .usd import _unique_identifiers

#: An axis closer than this to a coordinate axis is written as that axis (no frame rotation) [unit vector norm].
AXIS_ATOL = 1e-6
_AXES = {"X": np.array([1.0, 0.0, 0.0]), "Y": np.array([0.0, 1.0, 0.0]), "Z": np.array([0.0, 0.0, 1.0])}


def _quat_of_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` of a rotation matrix."""
    q = Gf.Matrix3d(*np.asarray(R, dtype=np.float64).T.ravel().tolist()).ExtractRotation().GetQuat()  # row-vector
    xyzw = np.array([*q.GetImaginary(), q.GetReal()], dtype=np.float64)
    return xyzw if xyzw[3] >= 0 else -xyzw


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of quaternions ``(x, y, z, w)`` (the rotation ``b`` first, then ``a``)."""
    (ax, ay, az, aw), (bx, by, bz, bw) = a, b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def _gf_quat(xyzw: np.ndarray) -> Gf.Quatf:
    return Gf.Quatf(float(xyzw[3]), float(xyzw[0]), float(xyzw[1]), float(xyzw[2]))


def joint_axis_frame(axis: np.ndarray) -> tuple[str, np.ndarray]:
    """The USD axis token and the rotation ``R`` (3x3) with ``R @ e_token = axis`` for a joint axis ``(3,)``.

    A coordinate axis gives ``R = I``; its negative a half turn about another coordinate axis; any other
    direction ``"X"`` and the shortest rotation taking ``e_x`` to it.
    """
    a = np.asarray(axis, dtype=np.float64)
    norm = np.linalg.norm(a)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"joint axis {axis} is not a direction")
    a = a / norm
    for token, e in _AXES.items():
        if np.linalg.norm(a - e) <= AXIS_ATOL:
            return token, np.eye(3)
        if np.linalg.norm(a + e) <= AXIS_ATOL:
            other = _AXES["Y" if token != "Y" else "Z"]  # half turn about an axis perpendicular to e
            return token, 2.0 * np.outer(other, other) - np.eye(3)
    e = _AXES["X"]
    v, c = np.cross(e, a), float(e @ a)
    if np.linalg.norm(v) < 1e-12:  # a = -e_x handled above; a = e_x too
        return "X", np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return "X", np.eye(3) + vx + vx @ vx / (1.0 + c)


def author_robot_physics(
    stage: Usd.Stage,
    robot: Robot,
    root: str,
    link_paths: list[str],
    shape_paths: list[str],
    world_from_link: np.ndarray,
) -> None:
    """Make the robot's link and shape prims on ``stage`` a UsdPhysics articulation (see the module docstring).

    Args:
        stage: The stage holding the robot's prims.
        robot: The robot.
        root: Path of the prim above every link prim (gets ``ArticulationRootAPI``; joints go under it).
        link_paths: Prim path of each link, ``(body_count,)`` in ``robot.link_names`` order (Xformable prims).
        shape_paths: Prim path of each collision shape, in ``mgwarp.skin.collision_shapes(robot)`` order.
        world_from_link: ``(body_count, 4, 4)`` world transforms of the links (column-vector convention), written
            as the link prims' default transforms.

    Raises:
        ValueError: Wrong counts, or a joint type other than fixed, revolute or prismatic.
    """
    model = robot.model("cpu")
    if len(link_paths) != model.body_count or len(world_from_link) != model.body_count:
        raise ValueError(f"need one link path and transform per link ({model.body_count})")
    root_prim = stage.GetPrimAtPath(root)
    UsdPhysics.ArticulationRootAPI.Apply(root_prim)

    mass, com, inertia = model.body_mass.numpy(), model.body_com.numpy(), model.body_inertia.numpy()
    for b, path in enumerate(link_paths):
        prim = stage.GetPrimAtPath(path)
        xformable = UsdGeom.Xformable(prim)
        ops = xformable.GetOrderedXformOps()
        if len(ops) != 1 or ops[0].GetOpType() != UsdGeom.XformOp.TypeTransform:
            raise ValueError(f"{path}: expected one transform op on a link prim")
        ops[0].Set(Gf.Matrix4d(np.asarray(world_from_link[b], dtype=np.float64).T.tolist()))  # default value
        UsdPhysics.RigidBodyAPI.Apply(prim)
        if mass[b] <= 0:  # a massless link (e.g. a frame): no MassAPI, importers give it no mass
            continue
        mass_api = UsdPhysics.MassAPI.Apply(prim)
        mass_api.CreateMassAttr(float(mass[b]))
        mass_api.CreateCenterOfMassAttr(Gf.Vec3f(*(float(v) for v in com[b])))
        moments, axes = np.linalg.eigh(np.asarray(inertia[b], dtype=np.float64))
        if np.linalg.det(axes) < 0:
            axes[:, 0] = -axes[:, 0]
        mass_api.CreateDiagonalInertiaAttr(Gf.Vec3f(*(float(max(m, 0.0)) for m in moments)))
        mass_api.CreatePrincipalAxesAttr(_gf_quat(_quat_of_matrix(axes)))

    for path in shape_paths:
        prim = stage.GetPrimAtPath(path)
        UsdPhysics.CollisionAPI.Apply(prim)
        if prim.IsA(UsdGeom.Mesh):
            UsdPhysics.MeshCollisionAPI.Apply(prim).CreateApproximationAttr(UsdPhysics.Tokens.none)

    joints_root = f"{root}/joints"
    UsdGeom.Scope.Define(stage, joints_root)
    labels = [label.rsplit("/", 1)[-1] for label in model.joint_label]
    names = _unique_identifiers(labels)
    joint_type, parent, child = model.joint_type.numpy(), model.joint_parent.numpy(), model.joint_child.numpy()
    X_p, X_c, axis = model.joint_X_p.numpy(), model.joint_X_c.numpy(), model.joint_axis.numpy()
    qd_start = model.joint_qd_start.numpy()
    lower, upper = model.joint_limit_lower.numpy(), model.joint_limit_upper.numpy()
    jt = newton.JointType
    joint_paths = []
    for j in range(model.joint_count):
        scope = UsdGeom.Scope.Define(stage, f"{joints_root}/j{j:03d}").GetPath()
        path = f"{scope}/{names[j]}"
        joint_paths.append(path)
        kind = int(joint_type[j])
        if kind == jt.FIXED:
            joint = UsdPhysics.FixedJoint.Define(stage, path)
            token, R = None, np.eye(3)
        elif kind in (jt.REVOLUTE, jt.PRISMATIC):
            revolute = kind == jt.REVOLUTE
            joint = (UsdPhysics.RevoluteJoint if revolute else UsdPhysics.PrismaticJoint).Define(stage, path)
            token, R = joint_axis_frame(axis[qd_start[j]])
            joint.CreateAxisAttr(token)
            lo, hi = float(lower[qd_start[j]]), float(upper[qd_start[j]])
            if not (abs(lo) >= UNBOUNDED_LIMIT and abs(hi) >= UNBOUNDED_LIMIT):  # continuous: no limit authored
                scale = 180.0 / np.pi if revolute else 1.0
                joint.CreateLowerLimitAttr(lo * scale)
                joint.CreateUpperLimitAttr(hi * scale)
        else:
            raise ValueError(f"joint {labels[j]}: type {jt(kind).name} cannot be written (fixed, revolute, prismatic)")
        if parent[j] >= 0:
            joint.CreateBody0Rel().SetTargets([Sdf.Path(link_paths[parent[j]])])
        joint.CreateBody1Rel().SetTargets([Sdf.Path(link_paths[child[j]])])
        q_R = _quat_of_matrix(R)  # (0, 0, 0, 1) for a coordinate axis: the frames are written as loaded
        for side, X in ((0, X_p[j]), (1, X_c[j])):
            position = Gf.Vec3f(*(float(v) for v in X[:3]))
            rotation = _gf_quat(_quat_mul(np.asarray(X[3:7], dtype=np.float64), q_R))
            (joint.CreateLocalPos0Attr if side == 0 else joint.CreateLocalPos1Attr)(position)
            (joint.CreateLocalRot0Attr if side == 0 else joint.CreateLocalRot1Attr)(rotation)

    label_index = {labels[j]: j for j in range(model.joint_count)}
    for follower, (leader, multiplier, offset) in robot.mimic.items():
        j = label_index[follower]
        prim = stage.GetPrimAtPath(joint_paths[j])
        prim.AddAppliedSchema("NewtonMimicAPI")
        prim.CreateRelationship("newton:mimicJoint").SetTargets([Sdf.Path(joint_paths[label_index[leader]])])
        unit = 180.0 / np.pi if int(joint_type[j]) == jt.REVOLUTE else 1.0
        prim.CreateAttribute("newton:mimicCoef0", Sdf.ValueTypeNames.Float).Set(float(offset) * unit)
        prim.CreateAttribute("newton:mimicCoef1", Sdf.ValueTypeNames.Float).Set(float(multiplier))
