"""USD export: stage layout and metadata, exported poses and MPs equal to the kinematics, errors, the CLI."""

from __future__ import annotations

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom

from mgwarp.cli import build_parser
from mgwarp.kinematics import Kinematics
from mgwarp.skin import collision_shapes
from mgwarp.usd import UsdRecorder, export_robot

FPS = 20.0
FIRST = 2  # first time code of the recording: times are (FIRST + k) / FPS
N_FRAMES = 4
TOL = 1e-5  # [m]; float32 positions and quaternions


def gf_transform(X) -> Gf.Matrix4d:
    """Reference USD matrix of a (px, py, pz, qx, qy, qz, qw) transform, built by Gf."""
    p, q = [float(v) for v in X[:3]], [float(v) for v in X[3:7]]
    rotation = Gf.Rotation(Gf.Quatd(q[3], Gf.Vec3d(*q[:3])).GetNormalized())
    return Gf.Matrix4d().SetTransform(rotation, Gf.Vec3d(*p))


def assert_matrix_close(a: Gf.Matrix4d, b: Gf.Matrix4d, tol: float = TOL) -> None:
    np.testing.assert_allclose(np.array(a), np.array(b), atol=tol)


def world(stage: Usd.Stage, path: str, frame: float) -> Gf.Matrix4d:
    return UsdGeom.Xformable(stage.GetPrimAtPath(path)).ComputeLocalToWorldTransform(Usd.TimeCode(frame))


@pytest.fixture(scope="module")
def recording(tmp_path_factory, robot, skin):
    """A 4-frame recording with three objects, MP values in frames 1 and 3, and point sets given now and then."""
    path = tmp_path_factory.mktemp("usd") / "run.usda"
    rng = np.random.default_rng(3)
    qs = robot.sample_q(N_FRAMES, seed=5)
    box = [np.array([0.5, 0.05 * k, 0.8, 0.0, 0.0, np.sin(0.2 * k), np.cos(0.2 * k)]) for k in range(N_FRAMES)]
    values = {1: rng.uniform(0.0, 4.0, skin.n_points), 3: rng.uniform(0.0, 2.0, skin.n_points)}
    targets = {k: rng.uniform(-1, 1, (5, 3)) for k in (1, 2, 3)}
    achieved = {k: rng.uniform(-1, 1, (k + 1, 3)) for k in range(N_FRAMES)}
    planned = rng.uniform(-1, 1, (3, 3))
    rec = UsdRecorder(path, robot, skin, fps=FPS, value_label="pressure [kPa]")
    rec.add_object("box", "box", (0.2, 0.3, 0.1), color=(0.9, 0.5, 0.1))
    rec.add_object("can", "cylinder", (0.04, 0.12))
    rec.add_object("ball", "sphere", 0.05)
    for k in range(N_FRAMES):
        poses = {"box": box[k]}
        if k in (0, 3):
            poses["can"] = box[k] + [0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0]
        if k == 3:
            poses["ball"] = np.array([0.4, -0.3, 0.9, 0.0, 0.0, 0.0, 1.0])
        rec.record(
            (FIRST + k) / FPS,
            qs[k],
            mp_values=values.get(k),
            object_poses=poses,
            targets=targets.get(k),
            planned_contacts=planned if k == 0 else None,
            achieved_contacts=achieved[k],
        )
    assert rec.close() == path
    data = dict(path=path, qs=qs, box=box, values=values, targets=targets, achieved=achieved, planned=planned)
    return data, rec, Usd.Stage.Open(str(path))


def test_stage_metadata_and_layout(recording, robot):
    data, rec, stage = recording
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == FPS and stage.GetFramesPerSecond() == FPS
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (FIRST, FIRST + N_FRAMES - 1)
    assert stage.GetDefaultPrim().GetPath() == "/World"
    types = {str(p.GetPath()): p.GetTypeName() for p in stage.Traverse()}
    for link in robot.link_names:
        assert types[f"/World/Robot/{link}"] == "Xform"
    expected = {"Points": ["/World/Skin", "/World/Targets", "/World/Contacts/Planned", "/World/Contacts/Achieved"]}
    expected["Xform"] = ["/World/Objects/box", "/World/Objects/can", "/World/Objects/ball"]
    expected["Cube"], expected["Cylinder"] = ["/World/Objects/box/geom"], ["/World/Objects/can/geom"]
    expected["Sphere"] = ["/World/Objects/ball/geom"]
    expected["BasisCurves"] = ["/World/Trajectories/box", "/World/Trajectories/can"]
    for type_name, paths in expected.items():
        assert all(types[p] == type_name for p in paths), (type_name, paths)
    assert "/World/Trajectories/ball" not in types  # one pose only: no curve
    assert data["path"].with_name("run_preview.png").is_file()


def test_link_transforms_equal_fk(recording, robot, skin):
    data, rec, stage = recording
    body = Kinematics(robot, skin).body_transforms(data["qs"])  # (N_FRAMES, body_count, 7)
    frames = [float(FIRST + k) for k in range(N_FRAMES)]
    for b, link in enumerate(robot.link_names):
        path = f"/World/Robot/{link}"
        (op,) = UsdGeom.Xformable(stage.GetPrimAtPath(path)).GetOrderedXformOps()
        assert op.GetTimeSamples() == frames
        for k, frame in enumerate(frames):
            assert_matrix_close(world(stage, path, frame), gf_transform(body[k, b]))


def test_collision_shapes_sit_in_the_link_frame(recording, robot, skin):
    data, rec, stage = recording
    k = N_FRAMES - 1
    body = Kinematics(robot, skin).body_transforms(data["qs"][k])
    shapes = collision_shapes(robot)
    assert len(rec.shape_paths) == len(shapes)
    for shape, path in zip(shapes, rec.shape_paths, strict=True):
        assert path.startswith(f"/World/Robot/{robot.link_names[shape.body]}/shape_")
        prim = stage.GetPrimAtPath(path)
        link_from_shape = shape.body_from_shape.copy()
        if prim.GetTypeName() == "Cube":  # unit half extents, scaled
            assert prim.GetAttribute("size").Get() == 2.0
            link_from_shape = link_from_shape @ np.diag([*shape.scale, 1.0])
        else:
            assert prim.GetAttribute("radius").Get() == pytest.approx(shape.scale[0])
        if prim.GetTypeName() in ("Capsule", "Cylinder"):
            assert prim.GetAttribute("height").Get() == pytest.approx(2 * shape.scale[1])
            assert prim.GetAttribute("axis").Get() == "Z"
        expected = gf_transform(body[shape.body])
        expected = Gf.Matrix4d(link_from_shape.T.tolist()) * expected  # row vectors: shape, then link
        assert_matrix_close(world(stage, str(prim.GetPath()), FIRST + k), expected)


def test_skin_points_and_colours(recording, robot, skin):
    data, rec, stage = recording
    points = UsdGeom.Points(stage.GetPrimAtPath("/World/Skin"))
    expected = Kinematics(robot, skin).points(data["qs"])  # (N_FRAMES, n_points, 3)
    assert points.GetPointsAttr().GetTimeSamples() == [float(FIRST + k) for k in range(N_FRAMES)]
    for k in range(N_FRAMES):
        np.testing.assert_allclose(np.array(points.GetPointsAttr().Get(FIRST + k)), expected[k], atol=1e-6)
    widths = np.array(points.GetWidthsAttr().Get())
    assert widths.shape == (skin.n_points,) and np.allclose(widths, 2 * rec.mp_radius)
    color = points.GetDisplayColorPrimvar()
    assert color.GetInterpolation() == UsdGeom.Tokens.vertex
    by_region = np.array(color.Get(FIRST))  # frame 0: no values, region colours
    assert by_region.shape == (skin.n_points, 3)
    for r in range(len(skin.region_names)):
        assert len(np.unique(by_region[skin.region == r], axis=0)) == 1
    assert len(np.unique(by_region, axis=0)) == len(skin.region_names)
    np.testing.assert_allclose(np.array(color.Get(FIRST + 2)), by_region)
    lo, hi = 0.0, max(v.max() for v in data["values"].values())  # one colour range over the recording
    for k, values in data["values"].items():
        colours = np.array(color.Get(FIRST + k))
        assert not np.allclose(colours, by_region)
        assert np.linalg.norm(colours[np.argmax(values)] - colours[np.argmin(values)]) > 0.3
    top = np.argmax(data["values"][1])
    from matplotlib import colormaps

    np.testing.assert_allclose(np.array(color.Get(FIRST + 1))[top], colormaps["viridis"](1.0)[:3], atol=1e-6)
    assert tuple(stage.GetPrimAtPath("/World/Skin").GetAttribute("mgwarp:valueRange").Get()) == pytest.approx((lo, hi))
    assert stage.GetPrimAtPath("/World/Skin").GetAttribute("mgwarp:valueLabel").Get() == "pressure [kPa]"


def test_objects_point_sets_and_trajectories(recording):
    data, rec, stage = recording
    for k in range(N_FRAMES):
        assert_matrix_close(world(stage, "/World/Objects/box", FIRST + k), gf_transform(data["box"][k]))
    can = [data["box"][k] + [0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0] for k in (0, 3)]
    assert_matrix_close(world(stage, "/World/Objects/can", FIRST), gf_transform(can[0]))  # held before frame 3
    assert_matrix_close(world(stage, "/World/Objects/can", FIRST + 3), gf_transform(can[1]))
    box_geom = stage.GetPrimAtPath("/World/Objects/box/geom")
    assert np.array(UsdGeom.Gprim(box_geom).GetDisplayColorAttr().Get()) == pytest.approx(np.array([[0.9, 0.5, 0.1]]))
    ball = UsdGeom.Imageable(stage.GetPrimAtPath("/World/Objects/ball"))
    assert ball.ComputeVisibility(FIRST) == UsdGeom.Tokens.invisible
    assert ball.ComputeVisibility(FIRST + 3) == UsdGeom.Tokens.inherited

    curve = UsdGeom.BasisCurves(stage.GetPrimAtPath("/World/Trajectories/box"))
    assert curve.GetTypeAttr().Get() == UsdGeom.Tokens.linear
    assert list(curve.GetCurveVertexCountsAttr().Get()) == [N_FRAMES]
    np.testing.assert_allclose(np.array(curve.GetPointsAttr().Get()), [p[:3] for p in data["box"]], atol=1e-6)
    can_curve = UsdGeom.BasisCurves(stage.GetPrimAtPath("/World/Trajectories/can"))
    np.testing.assert_allclose(np.array(can_curve.GetPointsAttr().Get()), [p[:3] for p in can], atol=1e-6)

    def at(path: str, k: int) -> np.ndarray:
        return np.array(UsdGeom.Points(stage.GetPrimAtPath(path)).GetPointsAttr().Get(FIRST + k)).reshape(-1, 3)

    for k in range(N_FRAMES):
        np.testing.assert_allclose(at("/World/Targets", k), data["targets"].get(k, np.zeros((0, 3))), atol=1e-6)
        np.testing.assert_allclose(at("/World/Contacts/Achieved", k), data["achieved"][k], atol=1e-6)
        np.testing.assert_allclose(
            at("/World/Contacts/Planned", k), data["planned"] if k == 0 else np.zeros((0, 3)), atol=1e-6
        )


def test_preview_png(recording):
    from matplotlib.image import imread

    data, rec, stage = recording
    preview = data["path"].with_name("run_preview.png")
    assert preview.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = imread(preview)
    assert image.shape[1] > image.shape[0] > 200  # two panels side by side
    assert image[..., :3].std() > 0.05  # not blank


def test_export_robot_is_static(tmp_path, robot, skin):
    q = robot.sample_q(1, seed=9)[0]
    path = export_robot(robot, skin, tmp_path / "robot.usd", q=q)
    assert path.read_bytes()[:8] == b"PXR-USDC"  # .usd: binary crate
    assert path.with_name("robot_preview.png").is_file()
    stage = Usd.Stage.Open(str(path))
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 0.0)
    kin = Kinematics(robot, skin)
    points = UsdGeom.Points(stage.GetPrimAtPath("/World/Skin")).GetPointsAttr()
    assert points.GetTimeSamples() == [0.0]
    np.testing.assert_allclose(np.array(points.Get(0)), kin.points(q), atol=1e-6)
    hand = robot.link_index("left_hand")
    assert_matrix_close(world(stage, "/World/Robot/left_hand", 0), gf_transform(kin.body_transforms(q)[hand]))
    assert not stage.GetPrimAtPath("/World/Targets") and not stage.GetPrimAtPath("/World/Trajectories")


def test_bad_input_is_reported(tmp_path, robot, skin):
    with pytest.raises(ValueError, match="must end in"):
        UsdRecorder(tmp_path / "x.obj", robot, skin)
    with pytest.raises(ValueError, match="fps"):
        UsdRecorder(tmp_path / "x.usda", robot, skin, fps=0)
    with pytest.raises(ValueError, match="color_by"):
        UsdRecorder(tmp_path / "x.usda", robot, skin, color_by="rainbow")
    rec = UsdRecorder(tmp_path / "x.usda", robot, skin)
    with pytest.raises(ValueError, match="kind"):
        rec.add_object("cone", "cone", 0.1)
    with pytest.raises(ValueError, match="shape"):
        rec.add_object("flat", "box", (0.1, 0.1))
    with pytest.raises(ValueError, match="positive"):
        rec.add_object("flat", "box", (0.1, 0.1, 0.0))
    rec.add_object("box", "box", (0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="already"):
        rec.add_object("box", "sphere", 0.1)
    with pytest.raises(RuntimeError, match="nothing recorded"):
        rec.close()
    q = robot.neutral_q()
    with pytest.raises(ValueError, match=r"q must have shape \(14,\)"):
        rec.record(0.0, q[:-1])
    with pytest.raises(ValueError, match="NaN"):
        rec.record(0.0, np.full_like(q, np.nan))
    with pytest.raises(ValueError, match="mp_values"):
        rec.record(0.0, q, mp_values=np.zeros(3))
    with pytest.raises(KeyError, match="unknown object 'mug'.*box"):
        rec.record(0.0, q, object_poses={"mug": np.array([0, 0, 0, 0, 0, 0, 1.0])})
    with pytest.raises(ValueError, match="zero quaternion"):
        rec.record(0.0, q, object_poses={"box": np.zeros(7)})
    with pytest.raises(ValueError, match="targets"):
        rec.record(0.0, q, targets=np.zeros((4, 2)))
    rec.record(0.0, q)
    with pytest.raises(ValueError, match="time order"):
        rec.record(0.001, q)  # the same time code at 60 fps
    rec.record(1 / 60 - 1e-9, q)  # snapped to the nearest time code, 1
    with pytest.raises(ValueError, match="time order"):
        rec.record(1 / 60 + 1e-9, q)
    assert rec.close() == tmp_path / "x.usda" and rec.frames == [0, 1]
    with pytest.raises(RuntimeError, match="closed"):
        rec.record(1.0, q)
    assert rec.close() == tmp_path / "x.usda"


def test_export_cli(tmp_path, robot, skin, capsys):
    parser = build_parser()
    skin_path = skin.save(tmp_path / "skin.npz")
    q = robot.sample_q(1, seed=4)[0]
    out = tmp_path / "cli.usda"
    args = parser.parse_args(["export", "robot", "--skin", str(skin_path), "--out", str(out), "--q", *map(str, q)])
    assert args.func(args) == 0
    assert "cli_preview.png" in capsys.readouterr().out
    stage = Usd.Stage.Open(str(out))
    body = Kinematics(robot, skin).body_transforms(q)
    for b, link in enumerate(robot.link_names):
        assert_matrix_close(world(stage, f"/World/Robot/{link}", 0), gf_transform(body[b]))

    far = robot.neutral_q().astype(np.float64)
    far[3] = robot.joint_limits[3, 1] + 2.0
    fresh = ["export", "robot", "--out", str(tmp_path / "fresh.usda"), "--spacing", "0.08", "--q", *map(str, far)]
    args = parser.parse_args(fresh)
    assert args.func(args) == 0  # default robot, freshly sampled skin; q outside the limits: exported, with a warning
    err = capsys.readouterr().err
    assert f"outside the joint limits: {robot.joint_names[3]} = " in err and ";" not in err
    assert (tmp_path / "fresh_preview.png").is_file()
    args = parser.parse_args(["export", "robot", "--out", str(tmp_path / "bad.usda"), "--q", "0.1", "0.2"])
    with pytest.raises(ValueError, match="--q needs 14 values"):
        args.func(args)
