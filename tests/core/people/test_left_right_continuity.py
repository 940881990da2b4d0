"""Left and right kept continuous in one camera (epipose_core.people.left_right_continuity), on
a synthetic walker whose 2D is exact: a stretch the detector reads swapped is undone, a real
turn and plain motion are left alone."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import facing, turned_about_up

from epipose_core.people.left_right import SWAPS
from epipose_core.people.left_right_continuity import LeftRightContinuity
from epipose_core.shapes import ShapeError
from epipose_core.synthetic import ring_of_cameras, walking_person

FRAME_NS = 33_333_333  # 30 fps


@pytest.fixture(scope="module")
def walk() -> np.ndarray:
    """(F, 17, 2) exact pixels of a person walking and gesturing, seen by one camera, turned
    each frame to face it (the view in which BlazePose's swaps were seen)."""
    camera = ring_of_cameras(1, seed=1)[0]
    return camera.project(facing(camera, walking_person(60, seed=6)))


def _replay(poses: np.ndarray, track: int = 0, filter=None):
    """Each frame's pose through one filter: the repaired poses and the swaps undone."""
    filter = filter or LeftRightContinuity()
    repaired, swaps = [], []
    for frame, points in enumerate(poses):
        out, _, undone = filter.repair(
            frame * FRAME_NS, np.array([track]), points[None], np.ones((1, len(points)))
        )
        repaired.append(out[0])
        swaps.append(undone[0])
    return np.stack(repaired), swaps


@pytest.mark.parametrize("swap", ["all", "legs", "arms"])
def test_a_stretch_read_swapped_is_undone(walk, swap):
    detected = walk.copy()
    detected[20:35] = walk[20:35][:, SWAPS[swap]]
    repaired, swaps = _replay(detected)
    np.testing.assert_allclose(repaired, walk)
    assert swaps[20:35] == [swap] * 15 and set(swaps[:20] + swaps[35:]) == {""}


def test_a_real_turn_and_plain_motion_are_left_alone():
    camera = ring_of_cameras(1, seed=1)[0]
    walker = walking_person(90, seed=5)
    turning = turned_about_up(walker, np.radians(np.linspace(0.0, 180.0, len(walker))))  # 3 s
    for poses in (camera.project(turning), camera.project(walker)):
        noisy = poses + np.random.default_rng(0).normal(scale=2.0, size=poses.shape)
        repaired, swaps = _replay(noisy)
        assert set(swaps) == {""}
        np.testing.assert_array_equal(repaired, noisy)


def test_each_track_is_its_own_and_a_gap_starts_afresh(walk):
    filter = LeftRightContinuity(max_gap_s=0.2)
    swapped = walk[:, SWAPS["all"]]
    _replay(walk[:10], track=1, filter=filter)
    # another person's first frame says nothing about person 1's
    out, _, undone = filter.repair(10 * FRAME_NS, np.array([2]), swapped[10:11], np.ones((1, 17)))
    assert undone == [""]
    # person 1 back after 0.5 s: afresh, the swapped pose is taken as detected
    out, _, undone = filter.repair(25 * FRAME_NS, np.array([1]), swapped[25:26], np.ones((1, 17)))
    assert undone == [""] and np.array_equal(out[0], swapped[25])
    # a stamp back in time (a replayed bag) starts afresh too
    out, _, undone = filter.repair(0, np.array([1]), walk[:1], np.ones((1, 17)))
    assert undone == [""]


def test_missing_joints_move_with_their_swap_and_bad_shapes_are_refused(walk):
    filter = LeftRightContinuity()
    filter.repair(0, np.array([0]), walk[:1], np.ones((1, 17)))
    detected, confidence = walk[1:2, SWAPS["all"]].copy(), np.ones((1, 17))
    detected[0, 13] = np.nan  # the detection's left wrist, the person's right one (16)
    confidence[0, 13] = 0.0
    out, weights, undone = filter.repair(FRAME_NS, np.array([0]), detected, confidence)
    assert undone == ["all"]
    assert np.isnan(out[0, 16]).all() and weights[0, 16] == 0.0
    np.testing.assert_allclose(np.delete(out[0], 16, axis=0), np.delete(walk[1], 16, axis=0))
    with pytest.raises(ShapeError, match="points"):
        filter.repair(0, np.array([0]), walk[0], np.ones(17))
