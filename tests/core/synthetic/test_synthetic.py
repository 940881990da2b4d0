"""Synthetic scenes: look-at cameras, the walking person and the simulated detector."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.cameras.camera import Camera
from epipose_core.skeleton import H36M_BONES, HUMAN_PROPORTIONS, bone_lengths
from epipose_core.synthetic import (
    SyntheticScene,
    cameras_at,
    look_at,
    make_scene,
    observe,
    ring_of_cameras,
    walking_person,
)

# --- look_at and rigs ----------------------------------------------------------------------


def test_look_at_gives_a_rotation_whose_optical_axis_points_at_the_target():
    position, target = np.array([4.0, -2.0, 1.8]), np.array([0.0, 0.5, 1.0])
    rotation, translation = look_at(position, target)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(-rotation.T @ translation, position, atol=1e-12)
    in_camera = rotation @ target + translation
    np.testing.assert_allclose(in_camera[:2], 0.0, atol=1e-12)
    assert in_camera[2] == pytest.approx(np.linalg.norm(target - position))


def test_look_at_keeps_world_up_pointing_up_in_the_image():
    rotation, translation = look_at([3.0, 0.0, 1.0], [0.0, 0.0, 1.0])
    above = rotation @ np.array([0.0, 0.0, 2.0]) + translation
    below = rotation @ np.array([0.0, 0.0, 0.0]) + translation
    assert above[1] < 0 < below[1]  # image y points down


def test_look_at_parallel_to_up_raises():
    with pytest.raises(ValueError, match="parallel to 'up'"):
        look_at([0.0, 0.0, 5.0], [0.0, 0.0, 0.0])
    rotation, _ = look_at([0.0, 0.0, 5.0], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    assert np.linalg.det(rotation) == pytest.approx(1.0)


def test_cameras_at_builds_named_cameras_with_the_given_intrinsics():
    cameras = cameras_at(
        [[3.0, 0.0, 1.5], [0.0, 3.0, 1.5]], image_size=(800, 600), focal_px=700.0,
        names=["a", "b"],
    )  # fmt: skip
    assert [camera.name for camera in cameras] == ["a", "b"]
    for camera in cameras:
        assert isinstance(camera, Camera)
        assert (camera.width, camera.height) == (800, 600)
        np.testing.assert_allclose(camera.K, [[700, 0, 399.5], [0, 700, 299.5], [0, 0, 1]])
        # The default target (0, 0, 1) projects onto the principal point.
        np.testing.assert_allclose(camera.project([0.0, 0.0, 1.0]), [399.5, 299.5], atol=1e-9)


def test_ring_of_cameras_spaces_cameras_on_a_circle():
    cameras = ring_of_cameras(5, radius=3.0, height=2.0)
    centres = np.stack([camera.center for camera in cameras])
    np.testing.assert_allclose(np.linalg.norm(centres[:, :2], axis=1), 3.0)
    np.testing.assert_allclose(centres[:, 2], 2.0)
    angles = np.sort(np.mod(np.arctan2(centres[:, 1], centres[:, 0]), 2 * np.pi))
    np.testing.assert_allclose(np.diff(angles), 2 * np.pi / 5, atol=1e-9)


def test_ring_jitter_moves_the_cameras_reproducibly():
    plain = ring_of_cameras(3)
    jittered = ring_of_cameras(3, jitter=0.3, seed=4)
    again = ring_of_cameras(3, jitter=0.3, seed=4)
    assert not np.allclose(plain[0].center, jittered[0].center)
    np.testing.assert_array_equal(jittered[0].center, again[0].center)


# --- walking_person ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def person() -> np.ndarray:
    return walking_person(200, stature=1.8, area_radius=1.5, seed=2)


def test_walking_person_shape_and_finiteness(person):
    assert person.shape == (200, 17, 3)
    assert person.dtype == np.float64
    assert np.isfinite(person).all()


def test_walking_person_bones_have_the_anthropometric_lengths(person):
    expected = np.array([HUMAN_PROPORTIONS[bone] * 1.8 for bone in H36M_BONES])
    lengths = bone_lengths(person)
    # Neck, head and shoulders are placed by non-unit offsets (the shoulders sit 2 cm below
    # the thorax line); every other bone is built at exactly its proportion of the stature.
    approximate = {(8, 9), (9, 10), (8, 11), (8, 14)}
    exact = [index for index, bone in enumerate(H36M_BONES) if bone not in approximate]
    np.testing.assert_allclose(lengths[:, exact], np.broadcast_to(expected[exact], (200, 12)))
    np.testing.assert_allclose(lengths, np.broadcast_to(expected, lengths.shape), rtol=0.25)
    shoulders = [H36M_BONES.index((8, 11)), H36M_BONES.index((8, 14))]
    np.testing.assert_allclose(lengths[:, shoulders], expected[shoulders[0]], rtol=0.03)


def test_walking_person_stands_on_the_floor_inside_the_area(person):
    lowest_foot = person[:, [3, 6], 2].min(axis=1)
    np.testing.assert_allclose(lowest_foot, 0.039 * 1.8, atol=1e-12)
    assert (person[..., 2] >= 0).all()
    assert np.linalg.norm(person[:, 0, :2], axis=1).max() < 1.5 + 0.5
    head_height = person[:, 10, 2]
    assert 1.2 < np.median(head_height) < 1.9


def test_walking_person_moves_and_varies_its_pose(person):
    path_length = np.linalg.norm(np.diff(person[:, 0, :2], axis=0), axis=1).sum()
    assert path_length > 0.5
    relative = person - person[:, :1]
    assert relative.std(axis=0).max() > 0.1  # limbs move relative to the hip


def test_walking_person_is_reproducible_and_seeded():
    np.testing.assert_array_equal(walking_person(30, seed=5), walking_person(30, seed=5))
    assert not np.allclose(walking_person(30, seed=5), walking_person(30, seed=6))


def test_walking_person_of_one_frame():
    assert walking_person(1).shape == (1, 17, 3)


# --- observe -------------------------------------------------------------------------------


def test_observe_without_noise_is_the_projection():
    cameras = ring_of_cameras(3)
    points = walking_person(20, seed=1)
    points2d, confidence, outliers = observe(cameras, points)
    assert points2d.shape == (3, 20, 17, 2)
    assert confidence.shape == outliers.shape == (3, 20, 17)
    for index, camera in enumerate(cameras):
        np.testing.assert_allclose(points2d[index], camera.project(points))
    assert not outliers.any()
    assert ((confidence >= 0.6) & (confidence <= 1.0)).all()


def test_observe_adds_noise_of_the_requested_size():
    cameras = ring_of_cameras(2)
    points = walking_person(200, seed=1)
    noisy, _, _ = observe(cameras, points, noise_px=2.0, seed=3)
    clean, _, _ = observe(cameras, points)
    difference = (noisy - clean).reshape(-1)
    assert np.nanstd(difference) == pytest.approx(2.0, rel=0.05)


def test_observe_outliers_and_occlusion_follow_their_ratios():
    cameras = ring_of_cameras(3)
    points = walking_person(300, seed=1)
    points2d, confidence, outliers = observe(
        cameras, points, outlier_ratio=0.1, occlusion_ratio=0.2, seed=0
    )
    missing = np.isnan(points2d).any(-1)
    assert missing.mean() == pytest.approx(0.2, abs=0.03)
    assert outliers.mean() == pytest.approx(0.1 * 0.8, abs=0.02)
    assert not (outliers & missing).any()
    assert (confidence[missing] == 0.0).all()
    assert (confidence[~missing] > 0.0).all()
    clean, _, _ = observe(cameras, points)
    error = np.linalg.norm(points2d - clean, axis=-1)
    assert np.nanmedian(error[outliers]) > 20.0
    np.testing.assert_allclose(error[~outliers & ~missing], 0.0, atol=1e-9)


def test_observe_drops_points_outside_the_image():
    camera = cameras_at([[3.0, 0.0, 1.0]], image_size=(100, 100))[0]
    points = np.array([[0.0, 0.0, 1.0], [0.0, 3.0, 1.0]])  # centre, far to the side
    points2d, confidence, _ = observe([camera], points)
    assert np.isfinite(points2d[0, 0]).all()
    assert np.isnan(points2d[0, 1]).all()
    assert confidence[0, 1] == 0.0


# --- make_scene ----------------------------------------------------------------------------


def test_make_scene_shapes_and_intrinsics():
    scene = make_scene(n_cameras=3, n_frames=40, seed=1)
    assert isinstance(scene, SyntheticScene)
    assert len(scene.cameras) == 3
    assert scene.points3d.shape == (40, 17, 3)
    assert scene.points2d.shape == (3, 40, 17, 2)
    assert scene.confidence.shape == scene.outliers.shape == (3, 40, 17)
    for (K, dist), camera in zip(scene.intrinsics, scene.cameras):
        np.testing.assert_array_equal(K, camera.K)
        np.testing.assert_array_equal(dist, camera.dist)


def test_make_scene_person_is_visible_in_every_camera():
    scene = make_scene(n_cameras=4, n_frames=60, noise_px=0.0)
    visible = np.isfinite(scene.points2d).all(-1).mean(axis=(1, 2))
    assert (visible > 0.9).all()


def test_make_scene_uses_given_cameras_and_stature():
    cameras = cameras_at([[3.0, 0.0, 1.5], [0.0, 3.0, 1.5]])
    scene = make_scene(n_frames=20, cameras=cameras, stature=1.6, noise_px=0.0)
    assert scene.cameras is cameras
    thigh = bone_lengths(scene.points3d)[:, H36M_BONES.index((1, 2))]
    np.testing.assert_allclose(thigh, HUMAN_PROPORTIONS[(1, 2)] * 1.6)


def test_make_scene_is_reproducible():
    first = make_scene(n_cameras=2, n_frames=30, outlier_ratio=0.1, seed=7)
    second = make_scene(n_cameras=2, n_frames=30, outlier_ratio=0.1, seed=7)
    np.testing.assert_array_equal(first.points2d, second.points2d)
    np.testing.assert_array_equal(first.outliers, second.outliers)
