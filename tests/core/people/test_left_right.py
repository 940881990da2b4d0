"""Left and right that the views agree on (epipose_core.people.left_right), on a synthetic rig
where the truth is known: a swap in one view is found and undone, nothing else is touched."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.people.left_right import SWAPS, repair_left_right
from epipose_core.synthetic import ring_of_cameras, walking_person


@pytest.fixture(scope="module")
def views():
    """4 cameras, 2 people, 5 frames as people: (C, P, J, 2) exact pixels and confidences."""
    cameras = ring_of_cameras(4, seed=1)
    joints = np.concatenate([walking_person(5, seed=2), walking_person(5, seed=3)])  # (P, J, 3)
    points = np.stack([camera.project(joints) for camera in cameras])
    return cameras, points, np.ones(points.shape[:3])


def test_a_view_with_its_legs_swapped_is_swapped_back(views):
    cameras, truth, confidence = views
    detected = truth.copy()
    detected[2, 3] = truth[2, 3, SWAPS["legs"]]  # camera 2, person 3: legs swapped
    detected[0, 7] = truth[0, 7, SWAPS["all"]]  # camera 0, person 7: the whole body mirrored
    repair = repair_left_right(cameras, detected, confidence)
    np.testing.assert_allclose(repair.points2d, truth, atol=1e-6)
    assert repair.swaps[2, 3] == "legs" and repair.swaps[0, 7] == "all"
    assert (repair.swaps != "").sum() == 2
    assert repair.repairs_per_camera().tolist() == [1, 0, 1, 0]


def test_agreeing_views_and_noise_are_left_alone(views):
    cameras, truth, confidence = views
    noisy = truth + np.random.default_rng(0).normal(scale=2.0, size=truth.shape)
    repair = repair_left_right(cameras, noisy, confidence)
    assert (repair.swaps == "").all()
    np.testing.assert_array_equal(repair.points2d, noisy)


def test_two_views_cannot_say_which_one_is_swapped(views):
    cameras, truth, confidence = views
    detected = truth[:2].copy()
    detected[1, 0] = truth[1, 0, SWAPS["all"]]
    repair = repair_left_right(cameras[:2], detected, confidence[:2])
    assert (repair.swaps == "").all()


def test_joints_that_were_not_seen_stay_unseen_where_they_move(views):
    cameras, truth, confidence = views
    detected, seen = truth.copy(), confidence.copy()
    detected[1, 2] = truth[1, 2, SWAPS["arms"]]
    detected[1, 2, 13], seen[1, 2, 13] = np.nan, 0.0  # a wrist the detector missed
    repair = repair_left_right(cameras, detected, seen)
    assert repair.swaps[1, 2] == "arms"
    assert repair.confidence[1, 2, 16] == 0.0 and np.isnan(repair.points2d[1, 2, 16]).all()


def test_shapes_that_are_not_h36m_are_refused(views):
    cameras, truth, confidence = views
    with pytest.raises(ValueError, match="expected"):
        repair_left_right(cameras, truth[..., :10, :], confidence[..., :10])
