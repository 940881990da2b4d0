"""Relative pose of two views from normalized correspondences."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from helpers import (
    angle_between_deg,
    normalized_observations,
    points_near_target,
    rig,
    rotation_error_deg,
)

from epipose_core.cameras.camera import Camera
from epipose_core.geometry import (
    DegenerateGeometryError,
    InsufficientDataError,
    RelativePose,
    estimate_relative_pose,
)
from epipose_core.geometry.relative_pose import choose_by_cheirality
from epipose_core.shapes import ShapeError


def _truth(first: Camera, second: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(R, unit t) with x2 = R x1 + t between the cameras' frames."""
    rotation = second.R @ first.R.T
    translation = second.t - rotation @ first.t
    return rotation, translation / np.linalg.norm(translation)


def _correspondences(
    rng: np.random.Generator, n_points: int = 300, noise: float = 0.0, step_deg: float = 60.0
) -> tuple[list[Camera], np.ndarray, np.ndarray]:
    cameras = rig(2, step_deg=step_deg)
    points = points_near_target(rng, n_points)
    observed = normalized_observations(cameras, points)
    observed = observed + rng.normal(scale=noise, size=observed.shape)
    return cameras, observed[0], observed[1]


def _skew(vector: np.ndarray) -> np.ndarray:
    x, y, z = vector
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# --- smoke ---------------------------------------------------------------------------------


def test_relative_pose_extrinsics_and_inlier_count():
    pose = RelativePose(np.eye(3), np.array([1.0, 0, 0]), np.array([True, False, True]), 1.0, 5)
    assert pose.n_inliers == 2
    extrinsics = pose.extrinsics
    assert extrinsics.shape == (2, 3, 4)
    np.testing.assert_array_equal(extrinsics[0], np.eye(3, 4))
    np.testing.assert_array_equal(extrinsics[1, :, 3], [1.0, 0.0, 0.0])


def test_estimate_relative_pose_returns_a_unit_translation_and_proper_rotation(rng):
    _, first, second = _correspondences(rng)
    pose = estimate_relative_pose(first, second)
    assert np.linalg.norm(pose.translation) == pytest.approx(1.0)
    assert np.linalg.det(pose.rotation) == pytest.approx(1.0)
    assert pose.inliers.shape == (300,)
    assert pose.front_fraction == pytest.approx(1.0)
    assert pose.median_parallax_deg > 10.0


# --- exceptions ----------------------------------------------------------------------------


def test_too_few_points_raise_insufficient_data_naming_the_count(rng):
    _, first, second = _correspondences(rng, n_points=10)
    with pytest.raises(InsufficientDataError, match="only 10 joint correspondences"):
        estimate_relative_pose(first, second)


def test_missing_and_zero_weight_points_do_not_count(rng):
    _, first, second = _correspondences(rng, n_points=20)
    first[:5] = np.nan
    weights = np.ones(20)
    weights[5:9] = 0.0
    with pytest.raises(InsufficientDataError, match="only 11 joint correspondences.*at least 12"):
        estimate_relative_pose(first, second, weights)


def test_mismatched_point_shapes_raise_value_error(rng):
    with pytest.raises(ShapeError, match=r"points2 must be \(N, 2\) with N = 20"):
        estimate_relative_pose(np.zeros((20, 2)), np.zeros((21, 2)))
    with pytest.raises(ShapeError, match=r"points1 must be \(N, 2\), got shape \(20, 3\)"):
        estimate_relative_pose(np.zeros((20, 3)), np.zeros((20, 3)))


def test_unknown_method_and_estimator_raise_value_error(rng):
    _, first, second = _correspondences(rng, n_points=30)
    with pytest.raises(ValueError, match="method must be 'essential' or 'fundamental'"):
        estimate_relative_pose(first, second, method="homography")
    with pytest.raises(ValueError, match="robust_method must be one of"):
        estimate_relative_pose(first, second, robust_method="guess")


def test_half_the_points_behind_both_cameras_is_degenerate(rng):
    # Points behind both cameras satisfy the same epipolar constraint, but the reversed
    # baseline puts them in front; with half and half no decomposition wins a majority.
    cameras = rig(2, step_deg=60.0)
    candidates = rng.uniform(-12.0, 12.0, size=(20000, 3))
    depths = np.stack([camera.to_camera_frame(candidates)[:, 2] for camera in cameras])
    in_front = candidates[(depths > 0.5).all(axis=0)][:150]
    behind = candidates[(depths < -0.5).all(axis=0)][:150]
    assert len(in_front) == len(behind) == 150
    observed = normalized_observations(cameras, np.vstack([in_front, behind]))
    with pytest.raises(DegenerateGeometryError, match=r"in front of both cameras \(best 5\d%\)"):
        estimate_relative_pose(observed[0], observed[1], refine=False)


def test_fundamental_without_intrinsics_raises(rng):
    _, first, second = _correspondences(rng, n_points=30)
    with pytest.raises(ValueError, match="needs intrinsics1 and intrinsics2"):
        estimate_relative_pose(first, second, method="fundamental")


# --- accuracy ------------------------------------------------------------------------------


@pytest.mark.parametrize("robust_method", ["usac_accurate", "usac_magsac", "ransac", "lmeds"])
def test_essential_recovers_pose_without_noise(robust_method, rng):
    cameras, first, second = _correspondences(rng)
    pose = estimate_relative_pose(first, second, robust_method=robust_method)
    rotation, translation = _truth(*cameras)
    assert rotation_error_deg(pose.rotation, rotation) < 0.1
    assert angle_between_deg(pose.translation, translation) < 0.1
    assert pose.inliers.all()


def _with_outliers(rng: np.random.Generator) -> tuple[list[Camera], np.ndarray, np.ndarray]:
    """1000 correspondences with 0.5 px noise, the first 100 replaced by gross outliers."""
    cameras, first, second = _correspondences(rng, n_points=1000, noise=0.5 / 550.0)
    second[:100] = rng.uniform(-0.5, 0.5, size=(100, 2))
    return cameras, first, second


def test_robust_estimate_rejects_gross_outliers(rng):
    cameras, first, second = _with_outliers(rng)
    pose = estimate_relative_pose(first, second, threshold=2.0 / 550.0, refine=False)
    rotation, translation = _truth(*cameras)
    assert rotation_error_deg(pose.rotation, rotation) < 0.3
    assert angle_between_deg(pose.translation, translation) < 1.0
    assert pose.inliers[:100].mean() < 0.2
    assert pose.inliers[100:].mean() > 0.95


def test_refinement_with_outliers_does_not_make_the_estimate_worse(rng):
    cameras, first, second = _with_outliers(rng)
    rotation, _ = _truth(*cameras)
    raw = estimate_relative_pose(first, second, threshold=2.0 / 550.0, refine=False)
    refined = estimate_relative_pose(first, second, threshold=2.0 / 550.0)
    assert rotation_error_deg(refined.rotation, rotation) < 0.3
    assert rotation_error_deg(refined.rotation, rotation) <= (
        2.0 * rotation_error_deg(raw.rotation, rotation)
    )


def _fraction_in_front(pose: RelativePose, first: np.ndarray, second: np.ndarray) -> float:
    from epipose_core.geometry.triangulation import triangulate_dlt

    points = triangulate_dlt(pose.extrinsics, np.stack([first, second]))
    depth2 = points @ pose.rotation[2] + pose.translation[2]
    return float(((points[:, 2] > 0) & (depth2 > 0)).mean())


def test_fundamental_route_recovers_pose_without_noise(rng):
    cameras, first, second = _correspondences(rng)
    pose = estimate_relative_pose(
        first, second, method="fundamental", intrinsics1=cameras[0].K, intrinsics2=cameras[1].K
    )
    rotation, translation = _truth(*cameras)
    assert rotation_error_deg(pose.rotation, rotation) < 0.1
    assert angle_between_deg(pose.translation, translation) < 0.1


def test_fundamental_route_recovers_rotation_with_noise(rng):
    cameras, first, second = _correspondences(rng, noise=0.3 / 550.0)
    pose = estimate_relative_pose(
        first, second, method="fundamental", intrinsics1=cameras[0].K, intrinsics2=cameras[1].K
    )
    rotation, _ = _truth(*cameras)
    assert rotation_error_deg(pose.rotation, rotation) < 0.2


@pytest.mark.parametrize(
    ("method", "seed"), [("essential", 0), ("essential", 12345), ("fundamental", 0)]
)
def test_refined_pose_keeps_the_points_in_front_of_both_cameras(method, seed):
    cameras, first, second = _correspondences(np.random.default_rng(seed), noise=0.3 / 550.0)
    pose = estimate_relative_pose(
        first, second, method=method, intrinsics1=cameras[0].K, intrinsics2=cameras[1].K
    )
    _, translation = _truth(*cameras)
    assert _fraction_in_front(pose, first, second) > 0.95
    assert angle_between_deg(pose.translation, translation) < 1.0


def test_fundamental_refinement_does_not_reverse_the_baseline():
    cameras, first, second = _correspondences(np.random.default_rng(12345), noise=0.3 / 550.0)
    pose = estimate_relative_pose(
        first, second, method="fundamental", intrinsics1=cameras[0].K, intrinsics2=cameras[1].K
    )
    _, translation = _truth(*cameras)
    assert _fraction_in_front(pose, first, second) > 0.95
    assert angle_between_deg(pose.translation, translation) < 1.0


def test_refinement_does_not_make_the_estimate_worse(rng):
    cameras, first, second = _correspondences(rng, n_points=400, noise=1.0 / 550.0)
    rotation, _ = _truth(*cameras)
    refined = estimate_relative_pose(first, second)
    raw = estimate_relative_pose(first, second, refine=False)
    assert rotation_error_deg(refined.rotation, rotation) <= (
        rotation_error_deg(raw.rotation, rotation) + 0.02
    )


def test_choose_by_cheirality_picks_the_decomposition_with_points_in_front(rng):
    cameras, first, second = _correspondences(rng, n_points=50)
    rotation, translation = _truth(*cameras)
    essential = _skew(translation) @ rotation
    chosen_rotation, chosen_translation, fraction = choose_by_cheirality(
        essential, first, second, np.ones(50)
    )
    assert fraction == pytest.approx(1.0)
    assert rotation_error_deg(chosen_rotation, rotation) < 1e-6
    np.testing.assert_allclose(chosen_translation, translation, atol=1e-8)
    # The other three decompositions put fewer points in front of both cameras.
    rotation_a, rotation_b, base = cv2.decomposeEssentialMat(essential)
    for candidate_rotation in (rotation_a, rotation_b):
        for sign in (1.0, -1.0):
            candidate_translation = sign * base.reshape(3)
            if rotation_error_deg(candidate_rotation, rotation) < 1e-6 and np.allclose(
                candidate_translation, translation
            ):
                continue
            fraction = _front(candidate_rotation, candidate_translation, first, second)
            assert fraction < 0.5


def _front(
    rotation: np.ndarray, translation: np.ndarray, first: np.ndarray, second: np.ndarray
) -> float:
    """Fraction of the points in front of both cameras for one decomposition."""
    from epipose_core.geometry.triangulation import triangulate_dlt

    extrinsics = np.stack([np.eye(3, 4), np.hstack([rotation, translation[:, None]])])
    points = triangulate_dlt(extrinsics, np.stack([first, second]))
    depth2 = points @ rotation[2] + translation[2]
    return float(((points[:, 2] > 0) & (depth2 > 0)).mean())


def test_choose_by_cheirality_weights_the_vote(rng):
    cameras, first, second = _correspondences(rng, n_points=40)
    rotation, translation = _truth(*cameras)
    essential = _skew(translation) @ rotation
    weights = np.ones(40)
    weights[:10] = 0.0
    _, _, fraction = choose_by_cheirality(essential, first, second, weights)
    assert fraction == pytest.approx(1.0)
    _, _, nothing = choose_by_cheirality(essential, first, second, np.zeros(40))
    assert nothing == 0.0
