"""Camera: projection, undistortion, poses and the as_cameras adapter."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from helpers import random_rotation
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from epipose_core.cameras.camera import Camera, as_cameras
from epipose_core.geometry import CalibrationResult

K = np.array([[500.0, 0.0, 320.0], [0.0, 520.0, 240.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.12, 0.03, 0.001, -0.002, 0.004])


def _posed_camera() -> Camera:
    rotation = Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix()
    return Camera(K, DIST, rotation, np.array([0.2, -0.1, 3.0]), 640, 480, "posed")


def _points_in_front(rng: np.random.Generator, camera: Camera, n_points: int) -> np.ndarray:
    """World points whose camera-frame coordinates lie in the field of view, 1..8 m deep."""
    depth = rng.uniform(1.0, 8.0, size=(n_points, 1))
    normalized = rng.uniform(-0.5, 0.5, size=(n_points, 2))
    in_camera = np.hstack([normalized * depth, depth])
    return (in_camera - camera.t) @ camera.R


# --- smoke ---------------------------------------------------------------------------------


def test_camera_defaults_are_identity_pose_without_distortion():
    camera = Camera(K)
    np.testing.assert_array_equal(camera.R, np.eye(3))
    np.testing.assert_array_equal(camera.t, np.zeros(3))
    assert camera.dist.shape == (0,)
    assert camera.K.dtype == np.float64


def test_camera_properties_center_focal_and_matrices():
    camera = _posed_camera()
    np.testing.assert_allclose(camera.R @ camera.center + camera.t, 0.0, atol=1e-12)
    assert camera.focal_length == pytest.approx(510.0)
    np.testing.assert_allclose(camera.extrinsic_matrix, np.hstack([camera.R, camera.t[:, None]]))
    np.testing.assert_allclose(camera.projection_matrix, K @ camera.extrinsic_matrix)


def test_with_pose_replaces_only_the_pose():
    camera = _posed_camera()
    moved = camera.with_pose(np.eye(3), [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(moved.t, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(moved.K, camera.K)
    np.testing.assert_array_equal(moved.dist, camera.dist)
    assert moved.name == camera.name


# --- shapes --------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [(), (7,), (3, 5), (2, 3, 4)])
def test_project_and_undistort_keep_batch_shape(batch, rng):
    camera = _posed_camera()
    points = _points_in_front(rng, camera, int(np.prod(batch, dtype=int))).reshape(batch + (3,))
    pixels = camera.project(points)
    assert pixels.shape == batch + (2,)
    assert camera.undistort(pixels).shape == batch + (2,)
    assert camera.to_camera_frame(points).shape == batch + (3,)


def test_normalized_to_pixels_is_k_applied_to_normalized_coordinates():
    camera = Camera(K)
    normalized = np.array([[0.1, -0.2], [0.0, 0.0]])
    np.testing.assert_allclose(
        camera.normalized_to_pixels(normalized), [[370.0, 136.0], [320.0, 240.0]]
    )


# --- exceptions ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        ({"K": np.eye(2)}, r"K must be \(3, 3\)"),
        ({"K": np.full((3, 3), np.nan)}, "K holds NaN"),
        ({"K": K, "dist": np.zeros(3)}, "dist must hold"),
        ({"K": K, "dist": [np.nan, 0, 0, 0]}, "dist holds NaN"),
        ({"K": K, "R": 2 * np.eye(3)}, "not a rotation"),
        ({"K": K, "t": np.zeros(2)}, r"t must be \(3,\)"),
    ],
)
def test_camera_rejects_bad_parameters(arguments, message):
    with pytest.raises(ValueError, match=message):
        Camera(**arguments)


def test_project_rejects_points_without_three_coordinates():
    with pytest.raises(ValueError, match=r"points3d must be \(\*, 3\)"):
        Camera(K).project(np.zeros((4, 2)))


def test_undistort_rejects_pixels_without_two_coordinates():
    with pytest.raises(ValueError, match=r"pixels must be \(\*, 2\)"):
        Camera(K).undistort(np.zeros((4, 3)))


def test_as_cameras_rejects_wrong_tuple_length_and_non_iterables():
    with pytest.raises(ValueError, match="camera 0 must be a"):
        as_cameras([(K, DIST, np.eye(3))])
    with pytest.raises(TypeError, match="camera 1 must be a Camera"):
        as_cameras([Camera(K), 3.0])


# --- accuracy: projection ------------------------------------------------------------------


def test_project_known_value_without_distortion():
    camera = Camera(K, t=[0.0, 0.0, 2.0])
    # (0.4, -0.2, 2) in the world is (0.4, -0.2, 4) in the camera: x/z = 0.1, y/z = -0.05.
    np.testing.assert_allclose(camera.project([0.4, -0.2, 2.0]), [370.0, 214.0], atol=1e-12)


def test_project_known_value_with_radial_distortion():
    camera = Camera(K, [0.1, 0.0, 0.0, 0.0])
    # normalized (0.2, 0.1): r^2 = 0.05, radial factor 1 + 0.1 * 0.05 = 1.005.
    expected = [320.0 + 500.0 * 0.2 * 1.005, 240.0 + 520.0 * 0.1 * 1.005]
    np.testing.assert_allclose(camera.project([0.2, 0.1, 1.0]), expected, atol=1e-10)


def test_project_matches_cv2_project_points(rng):
    camera = _posed_camera()
    points = _points_in_front(rng, camera, 200)
    rvec, _ = cv2.Rodrigues(camera.R)
    expected, _ = cv2.projectPoints(points, rvec, camera.t, camera.K, camera.dist)
    np.testing.assert_allclose(camera.project(points), expected.reshape(-1, 2), atol=1e-9)


def test_project_without_distortion_matches_projection_matrix(rng):
    camera = Camera(K, np.zeros(5), _posed_camera().R, _posed_camera().t)
    points = _points_in_front(rng, camera, 50)
    homogeneous = np.hstack([points, np.ones((50, 1))]) @ camera.projection_matrix.T
    np.testing.assert_allclose(
        camera.project(points), homogeneous[:, :2] / homogeneous[:, 2:], atol=1e-9
    )


def test_points_at_or_behind_the_camera_project_to_nan():
    camera = Camera(K, DIST)
    points = np.array([[0.0, 0.0, 2.0], [0.1, 0.1, -1.0], [0.3, 0.0, 0.0], [np.nan, 0, 1.0]])
    pixels = camera.project(points)
    assert np.isfinite(pixels[0]).all()
    assert np.isnan(pixels[1:]).all()


def test_project_all_behind_gives_all_nan():
    pixels = Camera(K).project(np.array([[0.0, 0.0, -1.0], [1.0, 1.0, -5.0]]))
    assert np.isnan(pixels).all()


# --- accuracy: undistortion ----------------------------------------------------------------


def test_undistort_inverts_project_to_normalized_coordinates(rng):
    camera = _posed_camera()
    points = _points_in_front(rng, camera, 300)
    in_camera = camera.to_camera_frame(points)
    np.testing.assert_allclose(
        camera.undistort(camera.project(points)), in_camera[:, :2] / in_camera[:, 2:], atol=1e-9
    )


def test_undistort_without_distortion_is_inverse_of_k():
    camera = Camera(K, np.zeros(4))
    np.testing.assert_allclose(camera.undistort([[370.0, 136.0]]), [[0.1, -0.2]], atol=1e-12)


def test_undistort_keeps_nan_rows_and_converts_the_others():
    pixels = np.array([[320.0, 240.0], [np.nan, 10.0], [100.0, np.nan], [420.0, 300.0]])
    normalized = Camera(K, DIST).undistort(pixels)
    assert np.isnan(normalized[1:3]).all()
    np.testing.assert_allclose(normalized[0], [0.0, 0.0], atol=1e-12)
    assert np.isfinite(normalized[3]).all()


_focal = st.floats(300.0, 1200.0)
_principal = st.floats(-40.0, 40.0)
_small = st.floats(-1.0, 1.0)


@settings(deadline=None, max_examples=30)
@given(
    fx=_focal,
    aspect=st.floats(0.9, 1.1),
    cx=_principal,
    cy=_principal,
    radial=st.tuples(_small, _small, _small),
    tangential=st.tuples(_small, _small),
    rotvec=st.tuples(*[st.floats(-np.pi / 2, np.pi / 2)] * 3),
    translation=st.tuples(*[st.floats(-3.0, 3.0)] * 3),
    seed=st.integers(0, 2**31),
)
def test_property_undistort_inverts_project_for_mild_distortion(
    fx, aspect, cx, cy, radial, tangential, rotvec, translation, seed
):
    intrinsics = np.array([[fx, 0.0, 320.0 + cx], [0.0, fx * aspect, 240.0 + cy], [0, 0, 1.0]])
    k1, k2, k3 = 0.15 * radial[0], 0.03 * radial[1], 0.005 * radial[2]
    p1, p2 = 1e-3 * tangential[0], 1e-3 * tangential[1]
    rotation = Rotation.from_rotvec(rotvec).as_matrix()
    camera = Camera(intrinsics, [k1, k2, p1, p2, k3], rotation, translation)
    points = _points_in_front(np.random.default_rng(seed), camera, 40)
    in_camera = camera.to_camera_frame(points)
    recovered = camera.undistort(camera.project(points))
    np.testing.assert_allclose(recovered, in_camera[:, :2] / in_camera[:, 2:], atol=1e-8)


def test_project_honours_a_tiny_rotation():
    rotation = Rotation.from_rotvec([0.0, 8e-6, 0.0]).as_matrix()
    camera = Camera(np.diag([1000.0, 1000.0, 1.0]), R=rotation)
    point = np.array([0.5, 0.2, 2.0])
    in_camera = rotation @ point
    expected = 1000.0 * in_camera[:2] / in_camera[2]
    np.testing.assert_allclose(camera.project(point), expected, atol=1e-6)


# --- accuracy: poses -----------------------------------------------------------------------


def test_transformed_keeps_projections_identical(rng):
    camera = _posed_camera()
    points = _points_in_front(rng, camera, 100)
    scale, rotation, translation = 2.5, random_rotation(rng), np.array([1.0, -4.0, 0.5])
    moved = camera.transformed(scale, rotation, translation)
    moved_points = scale * points @ rotation.T + translation
    np.testing.assert_allclose(moved.project(moved_points), camera.project(points), atol=1e-8)
    np.testing.assert_allclose(
        moved.center, scale * rotation @ camera.center + translation, atol=1e-9
    )


def test_transformed_by_identity_is_the_same_camera():
    camera = _posed_camera()
    same = camera.transformed(1.0, np.eye(3), np.zeros(3))
    np.testing.assert_allclose(same.R, camera.R, atol=1e-15)
    np.testing.assert_allclose(same.t, camera.t, atol=1e-15)


# --- as_cameras ----------------------------------------------------------------------------


def test_as_cameras_accepts_intrinsics_tuples():
    cameras = as_cameras([(K, DIST), (2 * K - np.diag([0, 0, 1.0]), np.zeros(0))])
    assert all(isinstance(camera, Camera) for camera in cameras)
    np.testing.assert_array_equal(cameras[0].K, K)
    np.testing.assert_array_equal(cameras[0].dist, DIST)
    np.testing.assert_array_equal(cameras[1].R, np.eye(3))


def test_as_cameras_accepts_pose_tuples():
    rotation = Rotation.from_rotvec([0.0, 0.3, 0.0]).as_matrix()
    (camera,) = as_cameras([(K, DIST, rotation, [1.0, 2.0, 3.0])])
    np.testing.assert_allclose(camera.R, rotation)
    np.testing.assert_allclose(camera.t, [1.0, 2.0, 3.0])


def test_as_cameras_passes_camera_objects_through():
    camera = _posed_camera()
    (same,) = as_cameras([camera])
    assert same is camera


def test_as_cameras_accepts_a_calibration_result():
    cameras = [_posed_camera(), Camera(K, name="other")]
    result = CalibrationResult(
        cameras, np.zeros((1, 17, 3)), np.zeros(2), np.ones(2), "unit_baseline"
    )
    converted = as_cameras(result)
    assert len(converted) == 2
    assert all(a is b for a, b in zip(converted, cameras))


def test_check_distortion_accepts_real_lenses_and_refuses_absurd_coefficients():
    from epipose_core.cameras.camera import check_distortion

    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    for real in ([-0.4, 0.2, 0, 0, 0], [-0.05, 0.14, 0.001, 0.001, 0.0], [0.1, 0.01, 0, 0] * 2):
        check_distortion(Camera(K, real, width=640, height=480))
    for absurd, found in (([1e6, 0, 0, 0, 0], "a factor"), ([0, 0, 1e6, 0, 0], "a factor")):
        with pytest.raises(ValueError, match=found):
            check_distortion(Camera(K, absurd, width=640, height=480))
