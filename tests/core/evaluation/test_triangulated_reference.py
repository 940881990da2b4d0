"""epipose_core.evaluation.reference: detections triangulated through a given calibration.

Sections: accuracy (exact and corrupted detections), shapes and exceptions, cameras matched to a
recording (names, order, image sizes).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from helpers import rig

from epipose_core.evaluation.metrics import H36M_LIMB_JOINTS
from epipose_core.evaluation.reference import (
    LIMB_JOINTS,
    camera_at_image_size,
    consistency_gate_for_images,
    match_reference_cameras,
    triangulate_reference,
)
from epipose_core.geometry import InputShapeError
from epipose_core.synthetic import walking_person

DISTORTION = (-0.12, 0.03, 0.001, -0.0008, 0.0)


@pytest.fixture(scope="module")
def scene():
    cameras = rig(4, distortion=DISTORTION)
    joints = walking_person(30, seed=2)  # (30, 17, 3) metres
    points2d = np.stack([camera.project(joints) for camera in cameras])
    return cameras, joints, points2d


# --- accuracy --------------------------------------------------------------------------------


def test_exact_detections_give_the_joints_in_every_cameras_frame(scene):
    cameras, joints, points2d = scene
    reference = triangulate_reference(points2d, cameras)
    np.testing.assert_allclose(reference.world, joints, atol=1e-6)
    for camera, in_camera in zip(cameras, reference.in_cameras):
        np.testing.assert_allclose(in_camera, camera.to_camera_frame(joints), atol=1e-6)
    assert np.nanmax(reference.reprojection_px) < 1e-3
    assert (reference.views == 4).all() and reference.valid.all()
    summary = reference.summary()
    assert summary["frames"] == 30 and summary["joints_triangulated_fraction"] == 1.0
    assert summary["method"] == "robust" and summary["views_per_joint_mean"] == 4.0


def test_robust_drops_one_cameras_wrong_detection_that_dlt_averages_in(scene):
    cameras, joints, points2d = scene
    wrong = points2d.copy()
    wrong[2, :, 13] += 60.0  # camera 2 puts the left wrist 85 px away in every frame
    robust = triangulate_reference(wrong, cameras)
    dlt = triangulate_reference(wrong, cameras, method="dlt")
    robust_error = np.linalg.norm(robust.world[:, 13] - joints[:, 13], axis=-1)
    dlt_error = np.linalg.norm(dlt.world[:, 13] - joints[:, 13], axis=-1)
    assert robust_error.max() < 1e-4 < 0.02 < dlt_error.min()
    # The dropped view still reprojects badly: the reference says where it disagrees.
    assert robust.reprojection_px[2, :, 13].min() > 80.0


def test_the_consistent_reference_keeps_joints_three_views_agree_on(scene):
    cameras, joints, points2d = scene
    contradicted = points2d.copy()
    contradicted[2, :10, 13] += 60.0  # frames 0-9: camera 2's left wrist elsewhere
    contradicted[[0, 1], :5, 14] += np.array([[40.0, 0.0], [0.0, 40.0]])[:, None]  # two views
    reference = triangulate_reference(contradicted, cameras)
    agreeing = reference.agreeing_views(5.0)
    assert (agreeing[:10, 13] == 3).all() and (agreeing[10:, 13] == 4).all()
    consistent = reference.consistent(5.0)
    # one contradicting view of four leaves three that agree; two leave two
    assert consistent[:, 13].all() and not consistent[:5, 14].any() and consistent[5:, 14].all()
    assert reference.consistent(5.0, min_views=4)[:10, 13].sum() == 0
    disagreement = reference.disagreement_px()
    assert disagreement.shape == (30,) and np.nanmax(disagreement[10:]) < 1e-3
    # the gate grows with the images: 20 px on 1920-row videos, 5 px up to 480
    assert consistency_gate_for_images([(1088, 1920)]) == pytest.approx(20.0)
    assert consistency_gate_for_images([(320, 240)]) == 5.0


def test_a_joint_one_camera_sees_is_missing_and_zero_confidence_is_no_detection(scene):
    cameras, _, points2d = scene
    points2d = points2d.copy()
    points2d[1:, 4, 5] = np.nan  # frame 4's left knee: only camera 0
    confidence = np.ones(points2d.shape[:-1])
    confidence[1:, 7, 6] = 0.0  # frame 7's left foot: only camera 0 with any confidence
    for method in ("robust", "dlt"):
        reference = triangulate_reference(points2d, cameras, confidence, method=method)
        assert not reference.valid[4, 5] and not reference.valid[7, 6]
        assert reference.valid.sum() == 30 * 17 - 2
        assert reference.views[4, 5] == reference.views[7, 6] == 1
        assert np.isnan(reference.in_cameras[:, 4, 5]).all()


# --- shapes and exceptions -------------------------------------------------------------------


@pytest.mark.parametrize(
    "points_shape, n_cameras, confidence_shape, message",
    [
        ((4, 30, 17), 4, None, r"\(C, F, J, 2\)"),
        ((4, 30, 17, 2), 3, None, "4 cameras and 3 were given"),
        ((1, 30, 17, 2), 1, None, "two or more"),
        ((4, 30, 17, 2), 4, (4, 30), r"confidence must be \(C, F, J\)"),
    ],
)
def test_shapes_that_disagree_are_refused(points_shape, n_cameras, confidence_shape, message):
    confidence = None if confidence_shape is None else np.ones(confidence_shape)
    with pytest.raises(InputShapeError, match=message):
        triangulate_reference(np.zeros(points_shape), rig(n_cameras), confidence)


def test_the_limb_joints_are_the_twelve_blazepose_and_h36m_share():
    assert LIMB_JOINTS == H36M_LIMB_JOINTS == (1, 2, 3, 4, 5, 6, 11, 12, 13, 14, 15, 16)


# --- cameras matched to a recording ----------------------------------------------------------


def test_cameras_match_by_name_in_the_recordings_order(scene):
    cameras = scene[0]
    matched, names = match_reference_cameras(cameras[::-1], ["cam1", "cam3", "cam0"])
    assert [camera.name for camera in matched] == ["cam1", "cam3", "cam0"]
    assert names == {"cam1": "cam1", "cam3": "cam3", "cam0": "cam0"}
    np.testing.assert_array_equal(matched[1].R, cameras[3].R)


def test_cameras_named_otherwise_match_by_order_and_partial_names_are_refused(scene):
    serials = [replace(camera, name=f"2658{index}") for index, camera in enumerate(scene[0])]
    names = ["cam01", "cam02", "cam03", "cam04"]
    matched, by = match_reference_cameras(serials, names)
    assert [camera.name for camera in matched] == names
    assert by == {"cam01": "26580", "cam02": "26581", "cam03": "26582", "cam04": "26583"}
    with pytest.raises(ValueError, match=r"no camera\(s\) \['cam03'\]"):
        match_reference_cameras(scene[0][:3], ["cam0", "cam1", "cam03"])
    with pytest.raises(ValueError, match="exactly these 3 cameras"):
        match_reference_cameras(serials, names[:3])


def test_a_camera_calibrated_at_full_size_is_resized_to_the_recordings_images(scene):
    camera = scene[0][1]  # 640 x 480
    points = scene[1][:5].reshape(-1, 3)
    half = camera_at_image_size(camera, 320, 240)
    # A pixel's centre u at full size is at (u + 0.5) / 2 - 0.5 in the half-size image.
    np.testing.assert_allclose(half.project(points), (camera.project(points) + 0.5) / 2 - 0.5)
    np.testing.assert_array_equal(half.dist, camera.dist)
    padded = camera_at_image_size(camera, 640, 472)  # an encoder cropped 8 rows of padding
    np.testing.assert_array_equal(padded.K, camera.K)
    assert (padded.width, padded.height) == (640, 472)
    with pytest.raises(ValueError, match="not the same images resized"):
        camera_at_image_size(camera, 480, 480)
    matched, _ = match_reference_cameras([camera], [camera.name], {camera.name: (320, 240)})
    np.testing.assert_allclose(matched[0].K, half.K)


def test_the_robust_threshold_grows_with_the_images_not_below_its_default():
    from epipose_core.evaluation.reference import DEFAULT_THRESHOLD_PX, threshold_for_images

    assert threshold_for_images([(160, 120), (320, 240)]) == DEFAULT_THRESHOLD_PX
    assert threshold_for_images([(270, 480), (272, 480)]) == DEFAULT_THRESHOLD_PX
    assert threshold_for_images([(1088, 1920), (1080, 1920)]) == 4 * DEFAULT_THRESHOLD_PX
