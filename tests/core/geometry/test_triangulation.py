"""Triangulation: DLT, Hartley-Sturm two-view, vector median, robust, and the pixel wrapper."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import (
    TARGET,
    extrinsics_of,
    normalized_observations,
    pixel_reprojection_sq,
    points_near_target,
    rig,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from epipose_core.cameras.camera import Camera
from epipose_core.geometry import InputShapeError, triangulate
from epipose_core.geometry.triangulation import (
    project_normalized,
    reprojection_errors,
    triangulate_dlt,
    triangulate_median,
    triangulate_polynomial,
    triangulate_robust,
)
from epipose_core.synthetic import cameras_at, look_at


def _observe(
    cameras: list[Camera], points: np.ndarray, noise_px: float, rng: np.random.Generator
) -> np.ndarray:
    pixels = np.stack([camera.project(points) for camera in cameras])
    return pixels + rng.normal(scale=noise_px, size=pixels.shape)


# --- smoke ---------------------------------------------------------------------------------


def test_project_normalized_is_nan_behind_a_camera():
    extrinsics = np.stack([np.eye(3, 4)])
    projected = project_normalized(extrinsics, np.array([[0.2, 0.4, 2.0], [0.0, 0.0, -1.0]]))
    np.testing.assert_allclose(projected[0, 0], [0.1, 0.2])
    assert np.isnan(projected[0, 1]).all()


def test_reprojection_errors_are_zero_for_exact_observations(rng):
    cameras = rig(3)
    points = points_near_target(rng, 20)
    errors = reprojection_errors(
        extrinsics_of(cameras), normalized_observations(cameras, points), points
    )
    assert errors.shape == (3, 20)
    np.testing.assert_allclose(errors, 0.0, atol=1e-12)


# --- shapes --------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["dlt", "median", "robust"])
def test_triangulate_maps_cfj2_to_fj3(method, rng):
    cameras = rig(3)
    points = points_near_target(rng, 5 * 17).reshape(5, 17, 3)
    pixels = np.stack([camera.project(points) for camera in cameras])
    assert pixels.shape == (3, 5, 17, 2)
    confidence = np.ones(pixels.shape[:-1])
    result = triangulate(pixels, cameras, confidence=confidence, method=method)
    assert result.shape == (5, 17, 3)
    np.testing.assert_allclose(result, points, atol=1e-7)


def test_triangulate_polynomial_maps_two_views_to_points(rng):
    cameras = rig(2)
    points = points_near_target(rng, 4 * 3).reshape(4, 3, 3)
    pixels = np.stack([camera.project(points) for camera in cameras])
    assert triangulate(pixels, cameras, method="polynomial").shape == (4, 3, 3)


def test_triangulate_accepts_pose_tuples(rng):
    cameras = rig(2)
    points = points_near_target(rng, 6)
    pixels = np.stack([camera.project(points) for camera in cameras])
    tuples = [(c.K, c.dist, c.R, c.t) for c in cameras]
    np.testing.assert_allclose(triangulate(pixels, tuples), points, atol=1e-7)


def test_low_level_functions_return_n_by_3(rng):
    cameras = rig(4)
    points = points_near_target(rng, 9)
    extrinsics, observed = extrinsics_of(cameras), normalized_observations(cameras, points)
    assert triangulate_dlt(extrinsics, observed).shape == (9, 3)
    assert triangulate_median(extrinsics, observed).shape == (9, 3)
    robust_points, inliers = triangulate_robust(extrinsics, observed)
    assert robust_points.shape == (9, 3)
    assert inliers.shape == (4, 9) and inliers.dtype == bool
    assert triangulate_polynomial(extrinsics[:2], observed[:2]).shape == (9, 3)


# --- exceptions ----------------------------------------------------------------------------


def test_triangulate_rejects_points_that_are_not_c_by_star_by_2():
    cameras = rig(2)
    with pytest.raises(InputShapeError, match=r"points2d must be \(C, \*, 2\)"):
        triangulate(np.zeros((2, 2)), cameras)
    with pytest.raises(InputShapeError, match=r"points2d must be \(C, \*, 2\)"):
        triangulate(np.zeros((2, 5, 3)), cameras)


def test_triangulate_rejects_camera_count_mismatch():
    with pytest.raises(InputShapeError, match="holds 3 cameras but 2 were given"):
        triangulate(np.zeros((3, 5, 2)), rig(2))


def test_triangulate_rejects_confidence_of_wrong_shape():
    with pytest.raises(InputShapeError, match="confidence must be"):
        triangulate(np.zeros((2, 5, 2)), rig(2), confidence=np.ones((2, 4)))


def test_triangulate_rejects_unknown_method():
    with pytest.raises(ValueError, match="method must be one of"):
        triangulate(np.zeros((2, 5, 2)), rig(2), method="magic")


def test_polynomial_refuses_more_than_two_cameras():
    with pytest.raises(ValueError, match="exactly 2 cameras, got 3"):
        triangulate(np.zeros((3, 5, 2)), rig(3), method="polynomial")
    with pytest.raises(ValueError, match="exactly 2 views"):
        triangulate_polynomial(np.zeros((3, 3, 4)), np.zeros((3, 5, 2)))


def test_low_level_checks_reject_bad_shapes():
    with pytest.raises(ValueError, match=r"extrinsics must be \(C, 3, 4\)"):
        triangulate_dlt(np.zeros((2, 3, 3)), np.zeros((2, 4, 2)))
    with pytest.raises(ValueError, match=r"points must be \(C, N, 2\) with C = 2"):
        triangulate_dlt(np.zeros((2, 3, 4)), np.zeros((3, 4, 2)))
    with pytest.raises(ValueError, match="weights must be"):
        triangulate_dlt(np.zeros((2, 3, 4)), np.zeros((2, 4, 2)), np.ones((2, 3)))


# --- accuracy: DLT -------------------------------------------------------------------------


def test_dlt_ignores_a_view_with_zero_weight(rng):
    cameras = rig(3)
    points = points_near_target(rng, 30)
    extrinsics, observed = extrinsics_of(cameras), normalized_observations(cameras, points)
    observed[2] += 0.3  # a badly wrong third view
    weights = np.ones((3, 30))
    dragged = triangulate_dlt(extrinsics, observed, weights)
    assert np.linalg.norm(dragged - points, axis=1).min() > 1e-2
    weights[2] = 0.0
    np.testing.assert_allclose(triangulate_dlt(extrinsics, observed, weights), points, atol=1e-8)


def test_dlt_weights_pull_towards_the_confident_views(rng):
    cameras = rig(3)
    points = points_near_target(rng, 30)
    extrinsics, observed = extrinsics_of(cameras), normalized_observations(cameras, points)
    observed[2] += 0.01
    equal = triangulate_dlt(extrinsics, observed, np.ones((3, 30)))
    weights = np.ones((3, 30))
    weights[2] = 0.1
    weighted = triangulate_dlt(extrinsics, observed, weights)
    assert (
        np.linalg.norm(weighted - points, axis=1).mean()
        < 0.5 * np.linalg.norm(equal - points, axis=1).mean()
    )


def test_dlt_gives_nan_where_fewer_than_two_views_see_a_point(rng):
    cameras = rig(3)
    points = points_near_target(rng, 4)
    extrinsics, observed = extrinsics_of(cameras), normalized_observations(cameras, points)
    observed[1:, 0] = np.nan  # point 0: one view
    observed[:, 1] = np.nan  # point 1: no view
    weights = np.ones((3, 4))
    weights[1:, 2] = 0.0  # point 2: one positively weighted view
    result = triangulate_dlt(extrinsics, observed, weights)
    assert np.isnan(result[:3]).all()
    np.testing.assert_allclose(result[3], points[3], atol=1e-8)


@pytest.mark.parametrize("method", ["dlt", "median", "robust"])
def test_pixel_wrapper_gives_nan_for_joints_seen_once(method, rng):
    cameras = rig(3)
    points = points_near_target(rng, 6)
    pixels = np.stack([camera.project(points) for camera in cameras])
    pixels[1:, :2] = np.nan
    result = triangulate(pixels, cameras, method=method)
    assert np.isnan(result[:2]).all()
    np.testing.assert_allclose(result[2:], points[2:], atol=1e-7)


def test_polynomial_gives_nan_where_either_view_is_missing(rng):
    cameras = rig(2)
    points = points_near_target(rng, 3)
    pixels = np.stack([camera.project(points) for camera in cameras])
    pixels[0, 0] = np.nan
    pixels[1, 1] = np.nan
    result = triangulate(pixels, cameras, method="polynomial")
    assert np.isnan(result[:2]).all()
    np.testing.assert_allclose(result[2], points[2], atol=1e-7)


# --- accuracy: Hartley-Sturm ---------------------------------------------------------------


def test_polynomial_is_exact_without_noise(rng):
    cameras = rig(2, distortion=(-0.05, 0.01, 0.0, 0.0, 0.0))
    points = points_near_target(rng, 200)
    pixels = _observe(cameras, points, 0.0, rng)
    np.testing.assert_allclose(
        triangulate(pixels, cameras, method="polynomial"), points, atol=1e-7
    )


def test_polynomial_has_lower_pixel_error_than_two_view_dlt_under_noise(rng):
    # Without distortion the reprojection error below is exactly what Hartley-Sturm minimises.
    cameras = rig(2, step_deg=70.0)
    points = points_near_target(rng, 500)
    pixels = _observe(cameras, points, 2.0, rng)
    optimal = pixel_reprojection_sq(
        cameras, triangulate(pixels, cameras, method="polynomial"), pixels
    )
    linear = pixel_reprojection_sq(cameras, triangulate(pixels, cameras, method="dlt"), pixels)
    assert optimal.mean() <= linear.mean()
    # It is the optimum per point, not just on average (up to round-off).
    assert (optimal <= linear + 1e-6).mean() > 0.99


def test_polynomial_reprojection_error_stays_at_noise_level(rng):
    cameras = rig(2)
    points = points_near_target(rng, 100)
    pixels = _observe(cameras, points, 1.5, rng)
    triangulated = triangulate(pixels, cameras, method="polynomial")
    # A triangulated point reprojects onto a pair of epipolar-consistent points, so its
    # reprojection error is never above the noise by much (the residual is the correction).
    distance = np.sqrt(pixel_reprojection_sq(cameras, triangulated, pixels))
    assert np.median(distance) < 3.0


# --- accuracy: median and robust -----------------------------------------------------------


def test_median_with_three_and_more_views_is_close_to_dlt_under_noise(rng):
    cameras = rig(4)
    points = points_near_target(rng, 300)
    pixels = _observe(cameras, points, 1.0, rng)
    median = triangulate(pixels, cameras, method="median")
    linear = triangulate(pixels, cameras, method="dlt")
    median_error = np.linalg.norm(median - points, axis=-1).mean()
    assert median_error < 0.02  # metres, for 1 px at ~4 m and f = 550 px
    assert median_error < 2.0 * np.linalg.norm(linear - points, axis=-1).mean()


def test_robust_ignores_one_wildly_wrong_view_among_four(rng):
    cameras = rig(4)
    points = points_near_target(rng, 200)
    pixels = _observe(cameras, points, 0.5, rng)
    pixels[3] += np.array([60.0, -45.0])
    robust = triangulate(pixels, cameras, method="robust")
    linear = triangulate(pixels, cameras, method="dlt")
    robust_error = np.linalg.norm(robust - points, axis=-1)
    linear_error = np.linalg.norm(linear - points, axis=-1)
    assert robust_error.max() < 0.02
    assert linear_error.mean() > 0.05
    assert linear_error.mean() > 10 * robust_error.mean()


def test_robust_reports_the_wrong_view_as_outlier(rng):
    cameras = rig(4)
    points = points_near_target(rng, 50)
    extrinsics, observed = extrinsics_of(cameras), normalized_observations(cameras, points)
    observed[1, :25] += 0.2
    focal = np.array([camera.focal_length for camera in cameras])
    result, inliers = triangulate_robust(extrinsics, observed, None, focal, 8.0)
    np.testing.assert_allclose(result, points, atol=1e-8)
    assert not inliers[1, :25].any()
    assert inliers[1, 25:].all()
    assert inliers[[0, 2, 3]].all()


def test_robust_with_two_disagreeing_views_gives_nan(rng):
    cameras = rig(2)
    points = points_near_target(rng, 10)
    pixels = _observe(cameras, points, 0.0, rng)
    pixels[1, :5] += 50.0
    result = triangulate(pixels, cameras, method="robust")
    assert np.isnan(result[:5]).all()
    np.testing.assert_allclose(result[5:], points[5:], atol=1e-7)


def test_robust_processes_points_in_chunks_identically(rng):
    cameras = rig(3)
    points = points_near_target(rng, 50)
    extrinsics, observed = extrinsics_of(cameras), normalized_observations(cameras, points)
    observed += rng.normal(scale=1e-3, size=observed.shape)
    whole, whole_inliers = triangulate_robust(extrinsics, observed, chunk_size=4096)
    chunked, chunked_inliers = triangulate_robust(extrinsics, observed, chunk_size=7)
    np.testing.assert_allclose(chunked, whole)
    np.testing.assert_array_equal(chunked_inliers, whole_inliers)


# --- property: round trip through random look-at rigs --------------------------------------


@st.composite
def look_at_rigs(draw) -> tuple[list[Camera], np.ndarray]:
    """2..6 look-at cameras 25..60 degrees apart around a target, and points near it."""
    n_cameras = draw(st.integers(2, 6))
    start = draw(st.floats(0.0, 360.0))
    steps = draw(st.lists(st.floats(25.0, 60.0), min_size=n_cameras, max_size=n_cameras))
    azimuths = np.radians(start + np.cumsum(steps))
    elevations = np.radians(
        draw(st.lists(st.floats(-20.0, 50.0), min_size=n_cameras, max_size=n_cameras))
    )
    radii = np.array(draw(st.lists(st.floats(2.5, 7.0), min_size=n_cameras, max_size=n_cameras)))
    positions = TARGET + radii[:, None] * np.column_stack(
        [
            np.cos(elevations) * np.cos(azimuths),
            np.cos(elevations) * np.sin(azimuths),
            np.sin(elevations),
        ]
    )
    focal = draw(st.floats(400.0, 1200.0))
    cameras = cameras_at(positions, target=TARGET, focal_px=focal)
    seed = draw(st.integers(0, 2**31))
    n_points = draw(st.integers(1, 25))
    points = points_near_target(np.random.default_rng(seed), n_points, spread=0.7)
    return cameras, points


def _relative_error(estimated: np.ndarray, truth: np.ndarray, cameras: list[Camera]) -> float:
    scale = max(np.linalg.norm(camera.center - TARGET) for camera in cameras)
    return float(np.linalg.norm(estimated - truth, axis=-1).max() / scale)


@settings(deadline=None, max_examples=30)
@given(scene=look_at_rigs())
def test_property_triangulation_round_trip_without_noise(scene):
    cameras, points = scene
    pixels = np.stack([camera.project(points) for camera in cameras])
    assert np.isfinite(pixels).all()
    for method in ("dlt", "median", "robust"):
        estimated = triangulate(pixels, cameras, method=method)
        assert _relative_error(estimated, points, cameras) < 1e-6, method
    two = triangulate(pixels[:2], cameras[:2], method="polynomial")
    assert _relative_error(two, points, cameras[:2]) < 1e-6


def test_look_at_cameras_used_above_see_the_target():
    rotation, translation = look_at([3.0, 0.0, 1.0], TARGET)
    np.testing.assert_allclose(rotation @ TARGET + translation, [0.0, 0.0, 3.0], atol=1e-12)
