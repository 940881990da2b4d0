"""Crops and the scale-free training targets."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from epipose_core.synthetic import ring_of_cameras, walking_person
from epipose_core.training.targets import (
    crop_around,
    crop_image,
    joints_from_targets,
    targets_from_joints,
)


@pytest.fixture
def view():
    camera = ring_of_cameras(2, distortion=(0.0,) * 5)[0]
    joints = camera.to_camera_frame(walking_person(3)[1])
    points2d = camera.with_pose(np.eye(3), np.zeros(3)).project(joints)
    crop = crop_around(points2d, np.ones(17), size=64)
    return camera, joints, points2d, crop


def test_targets_are_in_the_unit_box_and_invariant_to_scale(view):
    camera, joints, _, crop = view
    targets = targets_from_joints(joints, camera, crop)
    assert targets.shape == (17, 3) and np.abs(targets).max() < 0.5
    assert np.allclose(targets_from_joints(3.7 * joints, camera, crop), targets)
    assert targets[0, 2] == 0  # depth is relative to the root


def test_targets_invert_up_to_scale(view):
    camera, joints, _, crop = view
    targets = targets_from_joints(joints, camera, crop)
    recovered = joints_from_targets(targets, camera, crop, root_depth=joints[0, 2])
    assert np.allclose(recovered, joints, atol=1e-9)
    half = joints_from_targets(targets, camera, crop, root_depth=joints[0, 2] / 2)
    assert np.allclose(half, joints / 2, atol=1e-9)


def test_crop_image_puts_a_keypoint_where_the_crop_says(view):
    camera, _, points2d, crop = view
    image = np.zeros((camera.height, camera.width, 3), np.uint8)
    centre = points2d[13]
    cv2.circle(image, tuple(int(v) for v in np.round(centre)), 12, (255, 255, 255), -1)
    cropped = crop_image(image, crop).astype(float)[..., 0]
    assert cropped.shape == (64, 64)
    rows, columns = np.indices(cropped.shape)
    bright = np.array([(columns * cropped).sum(), (rows * cropped).sum()]) / cropped.sum()
    assert np.allclose(bright, crop.to_crop(np.round(centre)), atol=0.6)


def test_crop_needs_two_keypoints_and_targets_need_a_root_in_front(view):
    camera, joints, points2d, crop = view
    confidence = np.zeros(17)
    confidence[3] = 1
    assert crop_around(points2d, confidence, 64) is None
    with pytest.raises(ValueError, match="root joint must be in front"):
        targets_from_joints(joints * np.array([1, 1, -1]), camera, crop)


def test_metric_root_depth_recovers_the_true_depth(view):
    from epipose_core.training.targets import metric_root_depth

    camera, joints, _, crop = view
    targets = targets_from_joints(joints, camera, crop)
    depth = metric_root_depth(targets, camera, crop, person_height=1.75)  # walking_person's
    assert depth == pytest.approx(joints[0, 2], rel=0.08)
    # an untrained model puts every joint near the crop's centre: the crop's size bounds it
    from_crop = 1.3 * 1.75 * camera.focal_length / crop.side
    assert from_crop == pytest.approx(joints[0, 2], rel=0.5)
    collapsed = targets.mean(0) + 0.001 * (targets - targets.mean(0))
    assert metric_root_depth(collapsed, camera, crop, 1.75) == pytest.approx(3 * from_crop)
    nowhere = np.zeros_like(targets)  # every joint at one point: no limb at all
    assert metric_root_depth(nowhere, camera, crop, 1.75) == pytest.approx(from_crop)
