"""Self-calibration from body joints: accuracy, gauge, metric scale and input errors."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import rotation_error_deg

from epipose_core.cameras.camera import Camera
from epipose_core.geometry import (
    CalibrationResult,
    DegenerateGeometryError,
    DisconnectedCamerasError,
    InputShapeError,
    InsufficientDataError,
    calibrate,
    relative_rotation_errors_deg,
    similarity_transform,
)
from epipose_core.geometry.rotations import apply_similarity
from epipose_core.skeleton import H36M_BONES, HUMAN_PROPORTIONS
from epipose_core.synthetic import SyntheticScene, make_scene

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def _true_rotations(scene: SyntheticScene) -> np.ndarray:
    return np.stack([camera.R for camera in scene.cameras])


def _max_relative_rotation_error(result: CalibrationResult, scene: SyntheticScene) -> float:
    return max(relative_rotation_errors_deg(result.rotations, _true_rotations(scene)).values())


def _true_baseline(scene: SyntheticScene) -> float:
    return float(np.linalg.norm(scene.cameras[1].center - scene.cameras[0].center))


@pytest.fixture(scope="module")
def scene4() -> SyntheticScene:
    return make_scene(n_cameras=4, n_frames=150, noise_px=1.0, outlier_ratio=0.03, seed=0)


@pytest.fixture(scope="module")
def result4(scene4) -> CalibrationResult:
    return calibrate(scene4.points2d, scene4.intrinsics, scene4.confidence)


@pytest.fixture(scope="module")
def scene3() -> SyntheticScene:
    return make_scene(n_cameras=3, n_frames=100, noise_px=1.0, outlier_ratio=0.02, seed=1)


@pytest.fixture(scope="module")
def scene2() -> SyntheticScene:
    return make_scene(n_cameras=2, n_frames=150, noise_px=1.0, outlier_ratio=0.02, seed=0)


# --- smoke and shapes ----------------------------------------------------------------------


def test_result_shapes_and_fields(result4, scene4):
    assert len(result4.cameras) == 4
    assert result4.rotations.shape == (4, 3, 3)
    assert result4.translations.shape == (4, 3)
    assert result4.points3d.shape == scene4.points3d.shape
    assert result4.reprojection_error_px.shape == (4,)
    assert result4.inlier_fraction.shape == (4,)
    assert result4.scale == "unit_baseline"
    assert all(isinstance(pose_key, tuple) for pose_key in result4.pair_poses)


def test_cameras_keep_their_intrinsics_and_get_default_names(result4, scene4):
    for calibrated, truth in zip(result4.cameras, scene4.cameras):
        np.testing.assert_array_equal(calibrated.K, truth.K)
        np.testing.assert_array_equal(calibrated.dist, truth.dist)
    assert [camera.name for camera in result4.cameras] == ["cam0", "cam1", "cam2", "cam3"]


def test_summary_lists_every_camera_and_the_scale(result4):
    summary = result4.summary()
    for name in ("cam0", "cam1", "cam2", "cam3"):
        assert name in summary
    assert summary.strip().endswith("scale: unit_baseline")


# --- accuracy ------------------------------------------------------------------------------


def test_relative_rotations_within_a_third_of_a_degree(result4, scene4):
    errors = relative_rotation_errors_deg(result4.rotations, _true_rotations(scene4))
    assert len(errors) == 6
    assert max(errors.values()) < 0.3, errors


def test_camera0_is_the_world_frame_and_the_baseline_is_one(result4):
    np.testing.assert_allclose(result4.rotations[0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(result4.translations[0], np.zeros(3), atol=1e-12)
    assert np.linalg.norm(result4.cameras[1].center) == pytest.approx(1.0, abs=1e-9)


def test_camera_centres_match_the_truth_up_to_a_similarity(result4, scene4):
    true_centres = np.stack([camera.center for camera in scene4.cameras])
    centres = np.stack([camera.center for camera in result4.cameras])
    scale, rotation, translation = similarity_transform(centres, true_centres)
    aligned = apply_similarity(centres, scale, rotation, translation)
    assert np.linalg.norm(aligned - true_centres, axis=1).max() < 0.05  # metres
    assert scale == pytest.approx(_true_baseline(scene4), rel=0.01)


def test_triangulated_joints_match_the_truth_up_to_a_similarity(result4, scene4):
    truth = scene4.points3d.reshape(-1, 3)
    scale, rotation, translation = similarity_transform(result4.points3d.reshape(-1, 3), truth)
    aligned = apply_similarity(result4.points3d.reshape(-1, 3), scale, rotation, translation)
    error = np.linalg.norm(aligned - truth, axis=1)
    assert np.isfinite(error).mean() > 0.95
    assert np.nanmedian(error) < 0.02  # metres


def test_reprojection_errors_and_inliers_are_at_the_noise_level(result4):
    assert (result4.reprojection_error_px < 2.0).all()
    assert (result4.inlier_fraction > 0.9).all()


def test_person_height_gives_a_metric_scale_within_five_percent(scene4):
    result = calibrate(scene4.points2d, scene4.intrinsics, scene4.confidence, person_height=1.75)
    assert result.scale == "height"
    distance = np.linalg.norm(result.cameras[1].center)
    assert distance == pytest.approx(_true_baseline(scene4), rel=0.05)
    np.testing.assert_allclose(result.rotations[0], np.eye(3), atol=1e-12)


def test_bone_lengths_give_a_metric_scale(scene3):
    reference = np.array([HUMAN_PROPORTIONS[bone] * 1.75 for bone in H36M_BONES])
    result = calibrate(
        scene3.points2d, scene3.intrinsics, scene3.confidence, bone_lengths=reference
    )
    assert result.scale == "bone_lengths"
    assert np.linalg.norm(result.cameras[1].center) == pytest.approx(
        _true_baseline(scene3), rel=0.05
    )


def test_baseline_sets_the_distance_of_camera1(scene3):
    result = calibrate(scene3.points2d, scene3.intrinsics, scene3.confidence, baseline=2.5)
    assert result.scale == "baseline"
    assert np.linalg.norm(result.cameras[1].center) == pytest.approx(2.5, rel=1e-9)
    assert _max_relative_rotation_error(result, scene3) < 0.3


def test_known_extrinsics_are_returned_unchanged(scene3):
    poses = [(camera.R, camera.t) for camera in scene3.cameras]
    result = calibrate(
        scene3.points2d, scene3.intrinsics, scene3.confidence, known_extrinsics=poses
    )
    assert result.scale == "known_extrinsics"
    assert result.pair_poses == {}
    for camera, (rotation, translation) in zip(result.cameras, poses):
        np.testing.assert_array_equal(camera.R, rotation)
        np.testing.assert_array_equal(camera.t, translation)
    error = np.linalg.norm(result.points3d - scene3.points3d, axis=-1)
    assert np.nanmedian(error) < 0.02


def test_two_cameras_are_enough(scene2):
    result = calibrate(scene2.points2d, scene2.intrinsics, scene2.confidence)
    assert len(result.cameras) == 2
    assert _max_relative_rotation_error(result, scene2) < 0.3
    assert np.linalg.norm(result.cameras[1].center) == pytest.approx(1.0)
    assert list(result.pair_poses) == [(0, 1)]


def test_fundamental_method_works(scene3):
    result = calibrate(scene3.points2d, scene3.intrinsics, scene3.confidence, method="fundamental")
    assert _max_relative_rotation_error(result, scene3) < 0.3


def test_camera_objects_are_accepted_as_intrinsics_and_keep_their_names(scene3):
    cameras = [
        Camera(camera.K, camera.dist, width=640, height=480, name=f"view_{index}")
        for index, camera in enumerate(scene3.cameras)
    ]
    result = calibrate(scene3.points2d, cameras, scene3.confidence)
    assert [camera.name for camera in result.cameras] == ["view_0", "view_1", "view_2"]
    assert [camera.width for camera in result.cameras] == [640] * 3
    assert _max_relative_rotation_error(result, scene3) < 0.3


def test_names_override_the_camera_names(scene2):
    result = calibrate(scene2.points2d, scene2.intrinsics, names=["left", "right"])
    assert [camera.name for camera in result.cameras] == ["left", "right"]


def test_the_same_input_gives_the_same_result(scene2):
    first = calibrate(scene2.points2d, scene2.intrinsics, scene2.confidence, seed=3)
    second = calibrate(scene2.points2d, scene2.intrinsics, scene2.confidence, seed=3)
    np.testing.assert_array_equal(first.rotations, second.rotations)
    np.testing.assert_array_equal(first.translations, second.translations)


def test_without_bundle_adjustment_the_initialisation_is_already_close():
    clean = make_scene(n_cameras=2, n_frames=150, noise_px=1.0, outlier_ratio=0.0, seed=0)
    result = calibrate(clean.points2d, clean.intrinsics, clean.confidence, bundle_adjustment=False)
    assert _max_relative_rotation_error(result, clean) < 0.3


def test_without_bundle_adjustment_outliers_do_not_spoil_the_initialisation(scene2):
    result = calibrate(
        scene2.points2d, scene2.intrinsics, scene2.confidence, bundle_adjustment=False
    )
    assert _max_relative_rotation_error(result, scene2) < 0.3


def test_calibrated_cameras_triangulate_new_frames(result4, scene4):
    from epipose_core.geometry import triangulate

    # The same weights (confidence below min_confidence dropped) and threshold as calibrate.
    confidence = np.where(scene4.confidence >= 0.3, scene4.confidence, 0.0)[:, :10]
    points = triangulate(scene4.points2d[:, :10], result4, confidence, "robust", threshold_px=4.0)
    np.testing.assert_allclose(points, result4.points3d[:10], atol=1e-9, equal_nan=True)


def test_calibration_transfers_the_ground_truth_onto_the_result(result4, scene4):
    truth = scene4.points3d.reshape(-1, 3)
    scale, rotation, translation = similarity_transform(truth, result4.points3d.reshape(-1, 3))
    for camera, true_camera in zip(result4.cameras, scene4.cameras):
        moved = true_camera.transformed(scale, rotation, translation)
        assert rotation_error_deg(camera.R, moved.R) < 0.3


# --- exceptions ----------------------------------------------------------------------------


def test_points2d_that_are_not_four_dimensional_raise_input_shape_error(scene2):
    with pytest.raises(InputShapeError, match=r"points2d must be \(C, F, J, 2\)"):
        calibrate(scene2.points2d[0], scene2.intrinsics)
    with pytest.raises(InputShapeError, match="got shape"):
        calibrate(scene2.points2d[..., :1], scene2.intrinsics)


def test_confidence_of_wrong_shape_raises_input_shape_error(scene2):
    with pytest.raises(InputShapeError, match=r"confidence must be \(cameras, frames, joints\)"):
        calibrate(scene2.points2d, scene2.intrinsics, scene2.confidence[:, :10])


def test_intrinsics_count_differing_from_camera_count_raises_input_shape_error(scene3):
    with pytest.raises(InputShapeError, match="holds 3 cameras but 2 intrinsics"):
        calibrate(scene3.points2d, scene3.intrinsics[:2])


def test_a_single_camera_raises_input_shape_error(scene2):
    with pytest.raises(InputShapeError, match="at least 2 cameras, got 1"):
        calibrate(scene2.points2d[:1], scene2.intrinsics[:1])


def test_names_count_differing_from_camera_count_raises_input_shape_error(scene2):
    with pytest.raises(InputShapeError, match="1 names were given for 2 cameras"):
        calibrate(scene2.points2d, scene2.intrinsics, names=["only"])


def test_unknown_option_keyword_raises_type_error(scene2):
    with pytest.raises(TypeError, match=r"unknown calibration options \['treshold_px'\]"):
        calibrate(scene2.points2d, scene2.intrinsics, treshold_px=4.0)


def test_an_all_nan_camera_raises_insufficient_data_naming_it(scene3):
    points2d = scene3.points2d.copy()
    points2d[2] = np.nan
    with pytest.raises(InsufficientDataError, match="camera 2 has no usable 2D joints"):
        calibrate(points2d, scene3.intrinsics)
    named = [
        Camera(camera.K, camera.dist, name=f"door{i}") for i, camera in enumerate(scene3.cameras)
    ]
    with pytest.raises(InsufficientDataError, match="door2 has no usable 2D joints"):
        calibrate(points2d, named)


def test_a_camera_below_the_confidence_threshold_raises_insufficient_data(scene2):
    confidence = scene2.confidence.copy()
    confidence[1] = 0.1
    with pytest.raises(InsufficientDataError, match="right has no usable.*threshold 0.3"):
        calibrate(scene2.points2d, scene2.intrinsics, confidence, names=["left", "right"])


def test_a_person_who_never_moves_raises_degenerate_geometry(scene2):
    static = np.repeat(scene2.points2d[:, :1], 100, axis=1)
    with pytest.raises(DegenerateGeometryError, match="the person barely moves"):
        calibrate(static, scene2.intrinsics)


def test_cameras_that_never_see_the_person_together_raise_disconnected(scene4):
    points2d = scene4.points2d.copy()
    points2d[:2, 75:] = np.nan  # cams 0, 1 see the first half
    points2d[2:, :75] = np.nan  # cams 2, 3 see the second half
    with pytest.raises(DisconnectedCamerasError, match=r"\['cam0', 'cam1'\]; \['cam2', 'cam3'\]"):
        calibrate(points2d, scene4.cameras)


def test_too_few_joints_seen_by_two_views_raise_insufficient_data(scene2):
    # Two frames far apart, five joints each: 10 correspondences, fewer than the 12 needed.
    few = scene2.points2d[:, [0, 100]].copy()
    few[:, :, 5:] = np.nan
    with pytest.raises(InsufficientDataError, match="no camera pair gave a relative pose"):
        calibrate(few, scene2.intrinsics, min_shared=5)


def test_too_few_frames_raise_insufficient_data(scene2):
    # Two frames far apart (so the person did move): 34 shared joints, fewer than min_shared.
    two_frames = scene2.points2d[:, [0, 75]]
    with pytest.raises(InsufficientDataError, match="frame|joint"):
        calibrate(two_frames, scene2.intrinsics)


def test_known_extrinsics_count_mismatch_raises_input_shape_error(scene3):
    poses = [(camera.R, camera.t) for camera in scene3.cameras[:2]]
    with pytest.raises(InputShapeError, match="known_extrinsics has 2 poses for 3 cameras"):
        calibrate(scene3.points2d, scene3.intrinsics, known_extrinsics=poses)


def test_known_extrinsics_count_mismatch_raises_value_error_naming_the_counts(scene3):
    poses = [(camera.R, camera.t) for camera in scene3.cameras[:2]]
    with pytest.raises(ValueError, match="known_extrinsics has 2 poses for 3 cameras"):
        calibrate(scene3.points2d, scene3.intrinsics, known_extrinsics=poses)


def test_bone_lengths_of_wrong_size_raise_value_error(scene2):
    with pytest.raises(ValueError, match="bone_lengths must have 16 values"):
        calibrate(scene2.points2d, scene2.intrinsics, bone_lengths=np.ones(5))
