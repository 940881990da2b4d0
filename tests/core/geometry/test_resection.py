"""Resection (epipose_core.geometry.resection): one bumped camera re-registered to the others."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import rotation_error_deg

from epipose_core.cameras.camera import Camera
from epipose_core.geometry import InputShapeError, InsufficientDataError, triangulate
from epipose_core.geometry.resection import Resection, resect_camera
from epipose_core.synthetic import make_scene, observe, rolled

BUMPED = 2
OTHERS = [0, 1, 3]
ROLL_DEG = 8.0


@pytest.fixture(scope="module")
def scene():
    return make_scene(n_cameras=4, n_frames=120, noise_px=1.0)


@pytest.fixture(scope="module")
def by_the_others(scene) -> np.ndarray:
    """(F, J, 3) the person as the cameras that were not bumped triangulate it."""
    cameras = [scene.cameras[c] for c in OTHERS]
    return triangulate(scene.points2d[OTHERS], cameras, scene.confidence[OTHERS])


@pytest.fixture(scope="module")
def bumped(scene) -> tuple[Camera, np.ndarray, np.ndarray]:
    """The bumped camera's true pose and its (F, J, 2) detections, (F, J) confidences."""
    camera = rolled(scene.cameras[BUMPED], ROLL_DEG)
    points2d, confidence, _ = observe([camera], scene.points3d, noise_px=1.0, seed=7)
    return camera, points2d[0], confidence[0]


def test_a_rolled_camera_is_found_where_it_turned(scene, by_the_others, bumped):
    truth, points2d, confidence = bumped
    result = resect_camera(scene.cameras[BUMPED], by_the_others, points2d, confidence)
    assert isinstance(result, Resection)
    # measured: 0.014 deg from the bumped pose, 7.991 deg from the installed one, 0.6 mm
    assert rotation_error_deg(result.camera.R, truth.R) < 0.2
    assert result.rotation_change_deg == pytest.approx(ROLL_DEG, abs=0.2)
    # a roll keeps the centre, and the pose turned in place explains it as well as a free one
    assert result.kept_centre and result.translation_change_m < 1e-9
    assert np.linalg.norm(result.camera.center - truth.center) < 1e-9
    assert result.n_inliers >= 0.98 * result.n_points
    assert result.median_error_px < 2.5  # 1 px of noise in each of four views
    assert result.inliers.shape == points2d.shape[:-1]
    # the intrinsics, size and name stay those of the installed camera
    installed = scene.cameras[BUMPED]
    assert np.array_equal(result.camera.K, installed.K)
    assert np.array_equal(result.camera.dist, installed.dist)
    assert (result.camera.name, result.camera.width) == (installed.name, installed.width)


def test_an_unmoved_camera_reports_no_change(scene, by_the_others):
    result = resect_camera(
        scene.cameras[BUMPED], by_the_others, scene.points2d[BUMPED], scene.confidence[BUMPED]
    )
    assert result.rotation_change_deg < 0.1
    assert result.translation_change_m < 0.01


def test_gross_outliers_and_a_far_starting_pose_do_not_mislead_it(scene, by_the_others, bumped):
    truth, points2d, confidence = bumped
    rng = np.random.default_rng(3)
    wrong = rng.random(points2d.shape[:-1]) < 0.25
    points2d = points2d.copy()
    points2d[wrong] = rng.random((int(wrong.sum()), 2)) * [640, 480]
    # the installed pose only measures the change: a camera knocked 40 degrees and half a
    # metre away is found from scratch all the same
    knocked = rolled(scene.cameras[BUMPED], -40.0)
    knocked = knocked.with_pose(knocked.R, knocked.t + [0.5, 0.0, 0.0])
    result = resect_camera(knocked, by_the_others, points2d, confidence)
    assert rotation_error_deg(result.camera.R, truth.R) < 0.2
    assert np.linalg.norm(result.camera.center - truth.center) < 0.02
    assert result.rotation_change_deg == pytest.approx(48.0, abs=0.3)
    assert result.translation_change_m == pytest.approx(0.5, abs=0.02)
    assert not result.kept_centre  # turned in place it would miss them by far more
    assert not result.inliers[wrong & (confidence > 0)].mean() > 0.05
    assert result.n_inliers < 0.8 * result.n_points


def test_too_few_points_name_the_camera_and_the_counts(scene, by_the_others, bumped):
    _, points2d, confidence = bumped
    with pytest.raises(InsufficientDataError, match=r"cam2: 17 of its .* 30 needed"):
        resect_camera(scene.cameras[BUMPED], by_the_others[:1], points2d[:1], confidence[:1])
    # unseen detections and zero confidences do not count
    hidden = confidence.copy()
    hidden[1:] = 0.0
    with pytest.raises(InsufficientDataError, match="17 of its"):
        resect_camera(scene.cameras[BUMPED], by_the_others, points2d, hidden)


def test_detections_of_something_else_leave_ransac_without_a_pose(scene, by_the_others):
    noise = np.random.default_rng(5).random(by_the_others.shape[:-1] + (2,)) * [640, 480]
    with pytest.raises(InsufficientDataError, match=r"cam2: RANSAC found \d+ of 2040"):
        resect_camera(scene.cameras[BUMPED], by_the_others, noise)


def test_shapes_that_disagree_are_refused(scene, by_the_others, bumped):
    _, points2d, confidence = bumped
    camera = scene.cameras[BUMPED]
    with pytest.raises(InputShapeError, match="one detection per world point"):
        resect_camera(camera, by_the_others, points2d[:-1])
    with pytest.raises(InputShapeError, match="confidence"):
        resect_camera(camera, by_the_others, points2d, confidence[:, :-1])
    with pytest.raises(InputShapeError, match="points3d"):
        resect_camera(camera, by_the_others[..., :2], points2d)
