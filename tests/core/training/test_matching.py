"""epipose_core.training.matching: which 2D pose of a frame is which labelled person."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.synthetic import ring_of_cameras, walking_person
from epipose_core.training.matching import match_labels_to_poses, pose_distances

CAMERA = ring_of_cameras(1, image_size=(320, 160), focal_px=220)[0]
OFFSETS = (-1.5, -0.75, 0.0, 0.75, 1.5)  # metres along the camera's x: about 36 px apart


def _people(count: int = len(OFFSETS)) -> np.ndarray:
    """(count, 17, 3) people side by side in the world, about 60 px tall in CAMERA."""
    joints = walking_person(2)[0]
    return np.stack([joints + CAMERA.R[0] * offset for offset in OFFSETS[:count]])


def _match(labels_world, poses_world, noise_px=0.0, seed=0, **options) -> np.ndarray:
    labels = CAMERA.to_camera_frame(labels_world) * 0.8  # a label's scale is arbitrary
    keypoints = CAMERA.project(poses_world)
    keypoints += np.random.default_rng(seed).normal(0, noise_px, keypoints.shape)
    return match_labels_to_poses(
        labels,
        np.ones(labels.shape[:2]),
        CAMERA,
        keypoints,
        np.ones(keypoints.shape[:2]),
        **options,
    )


# --- smoke and shapes ----------------------------------------------------------------------


def test_one_person_matches_itself():
    people = _people(1)
    assert _match(people, people).tolist() == [0]


def test_no_labels_or_no_poses_give_empty_or_unmatched():
    people = _people(2)
    assert _match(people[:0], people).shape == (0,)
    assert _match(people, people[:0]).tolist() == [-1, -1]


def test_distances_are_labels_by_poses():
    projected = CAMERA.project(_people(3))
    distances = pose_distances(projected, projected[:2], np.ones((2, 17)))
    assert distances.shape == (3, 2)
    assert np.allclose(np.diag(distances), 0) and (distances[0, 1] > 10)


# --- exceptions ----------------------------------------------------------------------------


def test_shapes_are_checked_with_the_expected_ones_named():
    people = _people(2)
    with pytest.raises(ValueError, match=r"labels must be \(L, J, 3\)"):
        match_labels_to_poses(
            people[0], np.ones(17), CAMERA, CAMERA.project(people), np.ones((2, 17))
        )
    with pytest.raises(ValueError, match=r"label confidences must be \(2, 17\)"):
        match_labels_to_poses(
            people, np.ones(17), CAMERA, CAMERA.project(people), np.ones((2, 17))
        )
    with pytest.raises(ValueError, match=r"poses must be \(P, 17, 2\)"):
        match_labels_to_poses(
            people, np.ones((2, 17)), CAMERA, CAMERA.project(people)[:, :5], np.ones((2, 5))
        )


# --- accuracy ------------------------------------------------------------------------------


def test_people_in_another_order_with_detection_noise_are_paired():
    people = _people()
    order = np.array([3, 0, 4, 2, 1])
    matched = _match(people, people[order], noise_px=2.0)
    assert (order[matched] == np.arange(len(people))).all()


def test_a_labelled_person_without_a_pose_is_unmatched_and_an_extra_pose_is_left_over():
    people = _people()
    # poses of 0, 1, 3 and one nobody labelled (4); labels of 0, 1, 2 (2 was not detected)
    matched = _match(people[[0, 1, 2]], people[[4, 3, 1, 0]], noise_px=1.0)
    assert matched.tolist() == [3, 2, -1]


def test_the_gate_refuses_a_pose_of_the_neighbour():
    people = _people()
    # person 1's only candidate is its neighbour 36 px away, over half its 60 px height
    assert _match(people[[1]], people[[0]]).tolist() == [-1]
    assert _match(people[[1]], people[[0]], gate=1.0).tolist() == [0]


def test_joints_missing_on_either_side_are_left_out_and_too_few_shared_never_match():
    people = _people(2)
    labels = CAMERA.to_camera_frame(people)
    confidence = np.ones((2, 17))
    confidence[0, 5:] = 0  # person 0's label has only joints 0-4
    keypoints = CAMERA.project(people)
    keypoint_confidence = np.ones((2, 17))
    keypoints[0, :3] = np.nan  # and its detection misses 0-2: two joints in common
    matched = match_labels_to_poses(labels, confidence, CAMERA, keypoints, keypoint_confidence)
    assert matched.tolist() == [0, 1]
    keypoint_confidence[0, 3] = 0.1  # now one: no distance to go by
    matched = match_labels_to_poses(labels, confidence, CAMERA, keypoints, keypoint_confidence)
    assert matched.tolist() == [-1, 1]


def test_a_label_behind_the_camera_matches_nothing():
    people = _people(1)
    labels = -CAMERA.to_camera_frame(people)
    matched = match_labels_to_poses(
        labels, np.ones((1, 17)), CAMERA, CAMERA.project(people), np.ones((1, 17))
    )
    assert matched.tolist() == [-1]
