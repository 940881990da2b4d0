"""Body parts no other view confirms (epipose_core.people.parts), on a synthetic rig where the
truth is known: another person's head joined to a detection is dropped from that view alone,
and the labeller's triangulation no longer follows it."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.people.left_right import repair_left_right
from epipose_core.people.one_person import LabelingOptions, label_frames
from epipose_core.people.parts import BODY_PARTS, reject_unconfirmed_parts
from epipose_core.synthetic import ring_of_cameras, walking_person


@pytest.fixture(scope="module")
def views():
    """4 cameras (640 x 480), 2 people side by side over 3 frames: (C, P, J, 2) pixels with
    1 px noise and confidences."""
    cameras = ring_of_cameras(4, seed=1, image_size=(640, 480), focal_px=500)
    first = walking_person(3, seed=2)
    people = np.concatenate([first, first + np.array([0.8, 0.0, 0.0])])  # (P, J, 3)
    rng = np.random.default_rng(0)
    points = np.stack([camera.project(people) for camera in cameras])
    points += rng.normal(scale=1.0, size=points.shape)
    return cameras, people, points, np.ones(points.shape[:3])


def test_another_persons_head_in_one_view_is_dropped_there_only(views):
    cameras, _, points, confidence = views
    mixed = points.copy()
    head = list(BODY_PARTS["head"])
    mixed[2, 0, head] = points[2, 3, head]  # camera 2: person 3's head on person 0's body
    rejection = reject_unconfirmed_parts(cameras, mixed, confidence)
    assert rejection.drops_per_camera().tolist() == [0, 0, 1, 0]
    assert (rejection.confidence[2, 0, head] == 0).all()
    kept = np.ones(confidence.shape, bool)
    kept[2, 0, head] = False
    assert (rejection.confidence[kept] == 1).all()


def test_the_label_no_longer_follows_a_foreign_part_close_by(views):
    """The head of somebody 0.3 m behind, about 18 px off in that view: the all-view
    triangulation splits the error between the views, so that none passes the robust
    triangulation's 15 px gate and the head lands 75 mm off; seen from the other views alone
    the foreign head is off, and dropped."""
    cameras, people, points, confidence = views
    behind = cameras[2].project(people[0] + np.array([0.3, 0.0, 0.0]))
    mixed = points.copy()
    head = list(BODY_PARTS["head"])
    mixed[2, 0, head] = behind[head]
    options = LabelingOptions()
    rejection = reject_unconfirmed_parts(cameras, mixed, confidence)
    before = label_frames(cameras, mixed, confidence, options)[0].points3d
    after = label_frames(cameras, mixed, rejection.confidence, options)[0].points3d
    error_before = np.linalg.norm(before[head] - people[0, head], axis=-1).max()
    error_after = np.linalg.norm(after[head] - people[0, head], axis=-1).max()
    assert rejection.drops_per_camera().tolist() == [0, 0, 1, 0]
    assert error_before > 0.05 and error_after < 0.02, (error_before, error_after)


def test_agreeing_views_lose_nothing_and_the_repairs_triangulation_is_reused(views):
    cameras, _, points, confidence = views
    repair = repair_left_right(cameras, points, confidence)
    alone = reject_unconfirmed_parts(cameras, points, confidence)
    reused = reject_unconfirmed_parts(cameras, points, confidence,
                                      triangulated=repair.triangulated)  # fmt: skip
    assert alone.dropped.sum() == 0 and reused.dropped.sum() == 0
    np.testing.assert_array_equal(alone.confidence, confidence)


def test_two_views_cannot_say_which_one_is_wrong(views):
    cameras, _, points, confidence = views
    mixed = points[:2].copy()
    mixed[1, 0, 9:11] = points[1, 3, 9:11]
    assert reject_unconfirmed_parts(cameras[:2], mixed, confidence[:2]).dropped.sum() == 0
