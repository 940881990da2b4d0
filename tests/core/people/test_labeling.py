"""Pseudo-labels without ROS: the correspondence buffer, calibration from it, label gating."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from epipose_core.detectors.backends import DetectorSettings, GroundTruthDetector, make_detector
from epipose_core.geometry import relative_rotation_errors_deg
from epipose_core.people.one_person import (
    CorrespondenceBuffer,
    LabelingOptions,
    calibrate_from_buffer,
    calibration_columns,
    label_frame,
)
from epipose_core.synthetic import make_scene
from epipose_ros.work_queue import DropOldestQueue


def _frames(scene):
    return np.moveaxis(scene.points2d, 1, 0), np.moveaxis(scene.confidence, 1, 0)


def test_buffer_keeps_varied_frames_only():
    scene = make_scene(n_cameras=3, n_frames=40, noise_px=0.5)
    buffer = CorrespondenceBuffer(3, LabelingOptions(min_frames=10, min_motion_px=1.0))
    points, confidence = _frames(scene)
    for frame in range(20):
        buffer.add(points[frame], confidence[frame])
    kept = len(buffer)
    for _ in range(5):  # the person stands still: nothing new
        assert not buffer.add(points[19], confidence[19])
    assert len(buffer) == kept and buffer.ready
    assert buffer.arrays()[0].shape == (3, kept, 17, 2)


def test_buffer_needs_two_views_and_stays_bounded():
    options = LabelingOptions(min_frames=4, max_frames=8, min_motion_px=0.0)
    buffer = CorrespondenceBuffer(2, options)
    points = np.random.default_rng(0).uniform(0, 600, (2, 17, 2))
    one_view = np.vstack([np.ones((1, 17)), np.zeros((1, 17))])
    assert not buffer.add(points, one_view)
    for _ in range(30):
        buffer.add(points, np.ones((2, 17)))
        assert len(buffer) <= 8
    with pytest.raises(ValueError, match="a frame must be"):
        buffer.add(points[:1], np.ones((1, 17)))


def test_calibration_columns():
    assert calibration_columns(17, "auto") == slice(0, 17)
    assert calibration_columns(39, "auto") == slice(17, 39)
    assert calibration_columns(39, "h36m") == slice(0, 17)
    assert calibration_columns(39, "all") == slice(0, 39)
    with pytest.raises(ValueError, match="columns must be"):
        LabelingOptions(columns="feet")


def test_calibrate_from_buffer_recovers_rig_with_metric_scale():
    scene = make_scene(n_cameras=4, n_frames=200, noise_px=1.0, stature=1.7)
    options = LabelingOptions(min_frames=100, person_height=1.7)
    buffer = CorrespondenceBuffer(4, options)
    for points, confidence in zip(*_frames(scene), strict=True):
        buffer.add(points, confidence)
    result = calibrate_from_buffer(buffer, scene.cameras, options)
    errors = relative_rotation_errors_deg(result.rotations, np.stack([c.R for c in scene.cameras]))
    assert max(errors.values()) < 0.5
    true_baseline = np.linalg.norm(scene.cameras[1].center - scene.cameras[0].center)
    baseline = np.linalg.norm(result.cameras[1].center - result.cameras[0].center)
    assert baseline == pytest.approx(true_baseline, rel=0.1)
    assert [c.name for c in result.cameras] == [c.name for c in scene.cameras]


def test_label_frame_triangulates_and_gates(rng):
    scene = make_scene(n_cameras=3, n_frames=5, noise_px=0.5)
    options = LabelingOptions(max_reprojection_px=5.0)
    points, confidence = _frames(scene)
    label = label_frame(scene.cameras, points[0], confidence[0], options)
    assert label.accepted and label.cameras == (0, 1, 2)
    assert np.nanmax(np.linalg.norm(label.points3d - scene.points3d[0], axis=-1)) < 0.05
    in_camera = label.in_camera(scene.cameras[1])
    assert np.allclose(in_camera, scene.cameras[1].to_camera_frame(label.points3d))
    # one view alone cannot be triangulated
    lonely = confidence[0].copy()
    lonely[1:] = 0
    assert not label_frame(scene.cameras, points[0], lonely, options).accepted
    # garbage in two of three views fails the reprojection gate
    garbage = points[0].copy()
    garbage[1:] = rng.uniform(0, 600, garbage[1:].shape)
    assert not label_frame(scene.cameras, garbage, confidence[0], options).accepted


def test_ground_truth_detector_projects_and_drops_outside():
    scene = make_scene(n_cameras=2, n_frames=3, noise_px=0.0)
    camera = scene.cameras[0]
    image = np.zeros((camera.height, camera.width, 3), np.uint8)
    detector = make_detector("ground_truth", DetectorSettings(camera))
    points, confidence, ids = detector.detect(image, 0, scene.points3d[0], np.array([7]))
    assert points.shape == (1, 17, 2) and (confidence == 1).all()
    assert ids.tolist() == [7]  # the truth's person id
    assert np.allclose(points[0], camera.project(scene.points3d[0]))
    far_away = scene.points3d[0] + np.array([100.0, 0, 0])
    assert (GroundTruthDetector(camera).detect(image, 0, far_away)[1] == 0).all()
    with pytest.raises(ValueError, match="needs the bag's ground-truth"):
        detector.detect(image, 0, None)
    with pytest.raises(ValueError, match="unknown detector backend 'yolo'"):
        make_detector("yolo")


def test_drop_oldest_queue():
    queue = DropOldestQueue(2)
    assert queue.put(1) and queue.put(2)
    assert not queue.put(3)  # 1 is dropped
    assert queue.dropped == 1 and len(queue) == 2
    assert queue.get() == 2 and queue.get() == 3
    assert queue.get(timeout=0.01) is None
    results = []
    worker = threading.Thread(target=lambda: results.append(queue.get(timeout=5)))
    worker.start()
    queue.close()
    worker.join(2)
    assert results == [None] and not worker.is_alive()
    with pytest.raises(ValueError, match="capacity"):
        DropOldestQueue(0)


def test_the_labels_triangulation_is_an_option_and_robust_by_default():
    scene = make_scene(n_cameras=4, n_frames=1, noise_px=0.5)
    points, confidence = _frames(scene)
    points = points[0].copy()
    points[2, 5] += 80  # one wrong detection of the left knee
    errors = {}
    for method in ("robust", "dlt", "median"):
        label = label_frame(
            scene.cameras, points, confidence[0], LabelingOptions(triangulation=method)
        )
        errors[method] = np.linalg.norm(label.points3d[5] - scene.points3d[0, 5])
    assert LabelingOptions().triangulation == "robust"
    assert errors["robust"] < 0.02 and (errors["dlt"] > 0.05 or np.isnan(errors["dlt"]))
    with pytest.raises(ValueError, match="triangulation must be one of"):
        LabelingOptions(triangulation="guess")


def test_a_calibration_whose_reprojection_error_is_not_finite_is_an_error():
    """camera_info with k1 = 1e6 used to calibrate 'fine' with a NaN reprojection error."""
    from epipose_core.cameras.camera import Camera
    from epipose_core.geometry import CalibrationError

    scene = make_scene(n_cameras=3, n_frames=120, noise_px=1.0)
    options = LabelingOptions(min_frames=80)
    buffer = CorrespondenceBuffer(3, options)
    for points, confidence in zip(*_frames(scene), strict=True):
        buffer.add(points, confidence)
    broken = [
        Camera(c.K, [1e6, 0, 0, 0, 0], width=c.width, height=c.height, name=c.name)
        if index == 1
        else c
        for index, c in enumerate(scene.cameras)
    ]
    with pytest.raises(CalibrationError, match=r"of \['cam2'\] is not finite"):
        calibrate_from_buffer(buffer, broken, options)
