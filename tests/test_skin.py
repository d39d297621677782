"""Skin sampling: coverage, spacing, determinism, normals, files."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mgwarp import Robot, Skin, SkinError
from mgwarp.kinematics import Kinematics

from .conftest import robot_data_file


def test_default_skin_covers_every_link_with_about_1000_points(robot, skin):
    assert 800 <= skin.n_points <= 1300
    counts = skin.counts_by_region()
    assert set(counts) == set(robot.link_names)
    assert all(c > 0 for c in counts.values()), counts
    np.testing.assert_array_equal(skin.ids, np.arange(skin.n_points))


def test_spacing_respected_on_every_link(skin):
    for link in np.unique(skin.link):
        p = skin.local_position[skin.link == link]
        if len(p) > 1:
            d, _ = cKDTree(p).query(p, k=2)
            assert d[:, 1].min() >= skin.spacing * (1 - 1e-4)
    # and the surface is covered: each point has a neighbour within ~2 spacings (no big holes on the arms)
    arm = skin.region_indices("left_upper_arm")
    d, _ = cKDTree(skin.local_position[arm]).query(skin.local_position[arm], k=2)
    assert np.median(d[:, 1]) < 2.0 * skin.spacing


def test_same_seed_same_skin_other_seed_other_skin(robot, skin):
    again = Skin.sample(robot, seed=skin.seed)
    np.testing.assert_array_equal(again.local_position, skin.local_position)
    np.testing.assert_array_equal(again.link, skin.link)
    other = Skin.sample(robot, seed=skin.seed + 1)
    assert other.n_points != skin.n_points or not np.array_equal(other.local_position, skin.local_position)


def test_normals_are_unit_and_point_outwards(robot, skin):
    np.testing.assert_allclose(np.linalg.norm(skin.local_normal, axis=1), 1.0, atol=1e-5)
    # on the shipped robot every shape is convex: moving along the normal leaves the link's geometry
    kin = Kinematics(robot, skin)
    q = robot.neutral_q()
    pos, nrm = kin.points(q, normals=True)
    arm = skin.region_indices("left_forearm")
    axis_point = kin.body_transforms(q)[robot.link_index("left_forearm"), :3]
    radial = pos[arm] - axis_point
    radial[:, 2] = 0.0  # the forearm hangs along -z at the neutral pose
    assert np.mean(np.sum(radial * nrm[arm], axis=1) > 0) > 0.95


def test_points_lie_on_the_collision_surface(robot, skin):
    """Forearm MPs sit on its capsule (radius 0.04 m around the link's z axis)."""
    arm = skin.region_indices("left_forearm")
    p = skin.local_position[arm].astype(np.float64)
    z = np.clip(p[:, 2], -0.14 + 0.04, -0.04)
    dist = np.linalg.norm(p - np.stack([0 * z, 0 * z, z], axis=1), axis=1)
    np.testing.assert_allclose(dist, 0.04, atol=2e-3)


def test_save_load_round_trip(robot, skin, tmp_path):
    path = skin.save(tmp_path / "skin.npz")
    loaded = Skin.load(path, robot=robot)
    for name in ("link", "local_position", "local_normal", "region", "ids"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(skin, name))
    assert loaded.region_names == skin.region_names and loaded.spacing == skin.spacing
    assert not list(tmp_path.glob("*.tmp"))


def test_skin_file_errors(robot, skin, tmp_path):
    with pytest.raises(FileNotFoundError):
        Skin.load(tmp_path / "missing.npz")
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"not a zip file")
    with pytest.raises(SkinError, match="not a readable skin"):
        Skin.load(corrupt)
    panda = Robot.from_file(robot_data_file("panda_description/urdf/panda_collision.urdf"))
    with pytest.raises(SkinError, match="fingerprint"):
        Skin.load(skin.save(tmp_path / "s.npz"), robot=panda)
    with pytest.raises(SkinError, match="fingerprint"):
        Kinematics(panda, skin)


def test_regions(robot):
    skin = Skin.sample(robot, regions={"left_arm": ["left_upper_arm", "left_forearm"]})
    assert "left_arm" in skin.region_names and "left_forearm" not in skin.region_names
    with pytest.raises(KeyError, match="unknown region"):
        skin.region_indices("left_elbow_pad")
    with pytest.raises(KeyError, match="unknown link"):
        Skin.sample(robot, regions={"x": ["no_such_link"]})
    with pytest.raises(SkinError, match="spacing"):
        Skin.sample(robot, spacing=-1.0)


def test_subset_keeps_the_chosen_points(robot, skin):
    idx = skin.region_indices("left_hand")[:5]
    part = skin.subset(idx)
    assert part.n_points == 5 and part.ids.tolist() == skin.ids[idx].tolist()
    full, sub = Kinematics(robot, skin).points(robot.neutral_q()), Kinematics(robot, part).points(robot.neutral_q())
    np.testing.assert_array_equal(sub, full[idx])


def test_point_difference_compares_the_mps_not_only_their_count(robot, tmp_path):
    import dataclasses

    skin = Skin.sample(robot, spacing=0.08)
    loaded = Skin.load(skin.save(tmp_path / "s.npz"))
    assert skin.point_difference(loaded) is None and loaded.source == str(tmp_path / "s.npz")
    moved = dataclasses.replace(skin, local_position=skin.local_position.copy())
    moved.local_position[3] += 0.001
    assert skin.point_difference(moved) == f"1 of the {skin.n_points} MPs differ (id, link or local position)"
    assert "MPs instead of" in skin.point_difference(skin.subset(np.arange(5)))
