"""Bundle adjustment: its analytic Jacobian, convergence and gauge handling."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import (
    extrinsics_of,
    normalized_observations,
    points_near_target,
    rig,
    rotation_error_deg,
)
from scipy.spatial.transform import Rotation

from epipose_core.geometry.bundle_adjustment import BundleAdjustmentResult, bundle_adjust
from epipose_core.geometry.rotations import right_jacobians, skew_matrix

N_CAMERAS, N_POINTS = 4, 150


def _centre(extrinsic: np.ndarray) -> np.ndarray:
    return -extrinsic[:, :3].T @ extrinsic[:, 3]


def _problem(seed: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact observations of points near the target by 4 look-at cameras."""
    rng = np.random.default_rng(seed)
    cameras = rig(N_CAMERAS, step_deg=50.0)
    points = points_near_target(rng, N_POINTS)
    focal = np.array([camera.focal_length for camera in cameras])
    return extrinsics_of(cameras), points, normalized_observations(cameras, points), focal


def _perturbed(
    extrinsics: np.ndarray,
    points: np.ndarray,
    rng: np.random.Generator,
    keep_scale_of: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Cameras 1.. rotated by ~1.5 deg and moved ~5 cm, points moved ~3 cm; camera
    ``keep_scale_of`` keeps its distance from camera 0 so that the gauge stays the truth's."""
    moved = extrinsics.copy()
    for camera in range(1, len(extrinsics)):
        rotation = Rotation.from_rotvec(rng.normal(scale=np.radians(1.5), size=3)).as_matrix()
        new_rotation = rotation @ extrinsics[camera, :, :3]
        centre = _centre(extrinsics[camera]) + rng.normal(scale=0.05, size=3)
        if camera == keep_scale_of:
            origin = _centre(extrinsics[0])
            distance = np.linalg.norm(_centre(extrinsics[camera]) - origin)
            centre = origin + (centre - origin) * distance / np.linalg.norm(centre - origin)
        moved[camera] = np.hstack([new_rotation, (-new_rotation @ centre)[:, None]])
    return moved, points + rng.normal(scale=0.03, size=points.shape)


@pytest.fixture(scope="module")
def problem():
    return _problem()


@pytest.fixture(scope="module")
def recovered(problem):
    extrinsics, points, observed, focal = problem
    start_extrinsics, start_points = _perturbed(extrinsics, points, np.random.default_rng(7))
    weights = np.ones(observed.shape[:2])
    result = bundle_adjust(
        start_extrinsics, start_points, observed, weights, focal, fixed_camera=0, scale_camera=1
    )
    return start_extrinsics, start_points, result


# --- the Jacobian's building blocks --------------------------------------------------------


def test_skew_matrix_is_the_cross_product_matrix(rng):
    vectors, others = rng.normal(size=(10, 3)), rng.normal(size=(10, 3))
    np.testing.assert_allclose(
        np.einsum("nij,nj->ni", skew_matrix(vectors), others), np.cross(vectors, others)
    )


@pytest.mark.parametrize("angle_scale", [1e-10, 1e-3, 0.5, 2.5])
def test_rotation_derivative_of_the_jacobian_matches_finite_differences(angle_scale, rng):
    """bundle_adjust differentiates R(w) X as -R [X]x J_r(w); compare with central differences."""
    rotvecs = rng.normal(size=(6, 3))
    rotvecs *= angle_scale / np.linalg.norm(rotvecs, axis=1, keepdims=True)
    points = rng.normal(size=(6, 3))
    rotations = Rotation.from_rotvec(rotvecs).as_matrix()
    analytic = -np.einsum(
        "nij,njk,nkl->nil", rotations, skew_matrix(points), right_jacobians(rotvecs)
    )
    step = 1e-6
    numeric = np.empty_like(analytic)
    for axis in range(3):
        delta = np.zeros(3)
        delta[axis] = step
        forward = Rotation.from_rotvec(rotvecs + delta).apply(points)
        backward = Rotation.from_rotvec(rotvecs - delta).apply(points)
        numeric[:, :, axis] = (forward - backward) / (2 * step)
    np.testing.assert_allclose(analytic, numeric, atol=1e-8)


def test_right_jacobian_is_identity_at_zero():
    np.testing.assert_allclose(right_jacobians(np.zeros((1, 3)))[0], np.eye(3), atol=1e-15)


# --- smoke and shapes ----------------------------------------------------------------------


def test_result_shapes(recovered):
    _, _, result = recovered
    assert isinstance(result, BundleAdjustmentResult)
    assert result.extrinsics.shape == (N_CAMERAS, 3, 4)
    assert result.points3d.shape == (N_POINTS, 3)
    assert result.residuals_px.shape == (N_CAMERAS, N_POINTS)
    assert result.n_iterations >= 1
    assert result.cost >= 0.0


def test_already_optimal_input_stays_put(problem):
    extrinsics, points, observed, focal = problem
    result = bundle_adjust(extrinsics, points, observed, np.ones((4, N_POINTS)), focal)
    np.testing.assert_allclose(result.extrinsics, extrinsics, atol=1e-9)
    np.testing.assert_allclose(result.points3d, points, atol=1e-9)
    assert np.nanmax(result.residuals_px) < 1e-6


# --- accuracy: convergence from a perturbed start ------------------------------------------


def test_perturbed_start_has_large_residuals(problem, recovered):
    extrinsics, points, observed, focal = problem
    start_extrinsics, start_points, _ = recovered
    in_camera = np.einsum("cij,nj->cni", start_extrinsics[:, :, :3], start_points)
    in_camera += start_extrinsics[:, None, :, 3]
    start_px = np.linalg.norm(in_camera[..., :2] / in_camera[..., 2:] - observed, axis=-1)
    assert np.median(start_px * focal[:, None]) > 5.0


def test_converges_back_to_zero_residuals(recovered):
    _, _, result = recovered
    assert np.nanmax(result.residuals_px) < 1e-6
    # An exact Jacobian gives Gauss-Newton's fast convergence, far from the 100 allowed.
    assert result.n_iterations < 40


def test_converges_back_to_the_true_cameras_and_points(problem, recovered):
    extrinsics, points, _, _ = problem
    _, _, result = recovered
    np.testing.assert_array_equal(result.extrinsics[0], extrinsics[0])
    for camera in range(1, N_CAMERAS):
        assert (
            rotation_error_deg(result.extrinsics[camera, :, :3], extrinsics[camera, :, :3]) < 1e-5
        )
        np.testing.assert_allclose(
            _centre(result.extrinsics[camera]), _centre(extrinsics[camera]), atol=1e-6
        )
    np.testing.assert_allclose(result.points3d, points, atol=1e-6)


def test_scale_camera_keeps_its_distance_from_the_fixed_camera(problem):
    extrinsics, points, observed, focal = problem
    rng = np.random.default_rng(11)
    start_extrinsics, start_points = _perturbed(extrinsics, points, rng, keep_scale_of=-1)
    start_distance = np.linalg.norm(_centre(start_extrinsics[2]) - _centre(start_extrinsics[0]))
    result = bundle_adjust(
        start_extrinsics, start_points, observed, np.ones((4, N_POINTS)), focal,
        fixed_camera=0, scale_camera=2, loss="linear",
    )  # fmt: skip
    distance = np.linalg.norm(_centre(result.extrinsics[2]) - _centre(result.extrinsics[0]))
    assert distance == pytest.approx(start_distance, rel=1e-6)
    assert np.nanmax(result.residuals_px) < 1e-6


@pytest.mark.parametrize("loss", ["linear", "huber", "soft_l1", "cauchy", "arctan"])
def test_every_loss_converges_on_noise_free_data_from_every_start(problem, loss):
    # Many starts, not one: from a single start cauchy converged on one machine and stopped in
    # a local minimum (208 px) on another; ungraduated, it failed 27 of 40 of these seeds.
    extrinsics, points, observed, focal = problem
    worst = []
    for seed in range(12):
        start_extrinsics, start_points = _perturbed(
            extrinsics, points, np.random.default_rng(seed)
        )
        result = bundle_adjust(
            start_extrinsics, start_points, observed, np.ones((4, N_POINTS)), focal, loss=loss
        )
        worst.append(np.nanmax(result.residuals_px))
    assert max(worst) < 1e-6, [f"{value:.3g}" for value in worst]


def test_default_robust_loss_shrugs_off_gross_outliers_that_drag_least_squares(problem):
    extrinsics, points, observed, focal = problem
    rng = np.random.default_rng(9)
    corrupted = observed.copy()
    bad = rng.random(corrupted.shape[:2]) < 0.05
    corrupted[bad] += rng.uniform(-0.2, 0.2, size=(bad.sum(), 2))  # ~100 px off
    start_extrinsics, start_points = _perturbed(extrinsics, points, rng)
    weights = np.ones((4, N_POINTS))

    def worst_rotation_error(result: BundleAdjustmentResult) -> float:
        return max(
            rotation_error_deg(result.extrinsics[c, :, :3], extrinsics[c, :, :3])
            for c in range(N_CAMERAS)
        )

    robust = bundle_adjust(start_extrinsics, start_points, corrupted, weights, focal)
    plain = bundle_adjust(start_extrinsics, start_points, corrupted, weights, focal, loss="linear")
    assert np.median(robust.residuals_px[~bad]) < 0.2
    assert worst_rotation_error(robust) < 0.5
    assert np.median(plain.residuals_px[~bad]) > 1.0
    assert worst_rotation_error(plain) > 1.0


# --- observations, weights and held cameras ------------------------------------------------


def test_points_seen_once_or_nan_are_left_out_and_returned_as_nan(problem):
    extrinsics, points, observed, focal = problem
    start = points.copy()
    start[0] = np.nan
    weights = np.ones((4, N_POINTS))
    weights[1:, 1] = 0.0  # point 1: one view
    observed = observed.copy()
    observed[:, 2] = np.nan  # point 2: never seen
    result = bundle_adjust(extrinsics, start, observed, weights, focal)
    assert np.isnan(result.points3d[:3]).all()
    assert np.isnan(result.residuals_px[:, :3]).all()
    assert np.isnan(result.residuals_px[1:, 1]).all()
    np.testing.assert_allclose(result.points3d[3:], points[3:], atol=1e-9)


def test_all_cameras_held_refines_only_the_points(problem):
    extrinsics, points, observed, focal = problem
    start = points + np.random.default_rng(2).normal(scale=0.05, size=points.shape)
    result = bundle_adjust(
        extrinsics, start, observed, np.ones((4, N_POINTS)), focal,
        fixed_camera=0, scale_camera=None, fixed_cameras=(1, 2, 3),
    )  # fmt: skip
    np.testing.assert_array_equal(result.extrinsics, extrinsics)
    np.testing.assert_allclose(result.points3d, points, atol=1e-7)
    assert np.nanmax(result.residuals_px) < 1e-6


def test_held_cameras_stay_while_the_others_converge(problem):
    extrinsics, points, observed, focal = problem
    start_extrinsics, start_points = _perturbed(extrinsics, points, np.random.default_rng(4))
    start_extrinsics[2] = extrinsics[2]
    result = bundle_adjust(
        start_extrinsics, start_points, observed, np.ones((4, N_POINTS)), focal,
        fixed_camera=0, scale_camera=1, fixed_cameras=(2,),
    )  # fmt: skip
    np.testing.assert_array_equal(result.extrinsics[2], extrinsics[2])
    assert np.nanmax(result.residuals_px) < 1e-6
    np.testing.assert_allclose(result.points3d, points, atol=1e-6)


def test_scale_camera_that_is_held_is_ignored(problem):
    extrinsics, points, observed, focal = problem
    start = points + 0.01
    result = bundle_adjust(
        extrinsics, start, observed, np.ones((4, N_POINTS)), focal,
        scale_camera=2, fixed_cameras=(1, 2, 3),
    )  # fmt: skip
    assert np.nanmax(result.residuals_px) < 1e-6


def test_residuals_are_reported_in_pixels_without_the_weights(problem):
    extrinsics, points, observed, focal = problem
    shifted = observed.copy()
    shifted[3, 0] += np.array([3.0, 4.0]) / focal[3]  # a 5 px error on one observation
    weights = np.ones((4, N_POINTS))
    weights[3, 0] = 0.25
    result = bundle_adjust(
        extrinsics, points, shifted, weights, focal, fixed_cameras=(1, 2, 3), max_iterations=1
    )
    # One evaluation: nothing moved yet, so the residual is the 5 px put in, unweighted.
    assert result.residuals_px[3, 0] == pytest.approx(5.0, rel=1e-6)
