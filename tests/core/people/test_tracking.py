"""Track ids of one camera's people (epipose_core.people.pose_tracker), on synthetic keypoints."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.people.pose_tracker import PoseTracker, TrackerSettings, match_cost

# A standing person's 17 keypoints, about 200 px tall, centred on the origin.
_PERSON = np.array(
    [[0, 0], [-15, 0], [-15, 50], [-15, 100], [15, 0], [15, 50], [15, 100], [0, -30],
     [0, -60], [0, -75], [0, -90], [25, -60], [35, -30], [40, 0], [-25, -60], [-35, -30],
     [-40, 0]],
    dtype=float,
)  # fmt: skip


def _person(x: float, y: float, scale: float = 1.0) -> np.ndarray:
    return _PERSON * scale + [x, y]


def _frame(people: list[np.ndarray], rng: np.random.Generator, noise_px: float = 2.0):
    """(P, 17, 2) noisy keypoints and (P, 17) confidences of ``people``."""
    points = np.stack(people) + rng.normal(scale=noise_px, size=(len(people), 17, 2))
    return points, np.ones(points.shape[:2])


# --- smoke and shapes ---------------------------------------------------------------------


def test_a_person_keeps_one_id_and_nobody_gives_no_ids():
    tracker = PoseTracker()
    rng = np.random.default_rng(0)
    ids = [tracker.update(*_frame([_person(100 + 3 * t, 300)], rng)) for t in range(20)]
    assert all(frame.tolist() == [0] for frame in ids)
    empty = tracker.update(np.zeros((0, 17, 2)), np.zeros((0, 17)))
    assert empty.shape == (0,) and empty.dtype == np.int64


def test_match_cost_is_the_mean_distance_over_shared_keypoints_in_sizes():
    track = np.zeros((1, 3, 2))
    person = np.array([[[3.0, 4.0], [6.0, 8.0], [np.nan, np.nan]]])  # 5 and 10 px away
    assert match_cost(track, np.array([10.0]), person).item() == pytest.approx(0.75)
    assert match_cost(track, np.array([10.0]), person, min_shared=3).item() == np.inf


# --- exceptions ---------------------------------------------------------------------------


def test_bad_shapes_and_settings_are_refused():
    with pytest.raises(ValueError, match=r"confidence must be \(P, K\) with K = 17"):
        PoseTracker().update(np.zeros((2, 17, 2)), np.zeros((2, 16)))
    with pytest.raises(ValueError, match="invalid tracker settings"):
        TrackerSettings(gate=0)
    with pytest.raises(ValueError, match="velocity_smoothing"):
        TrackerSettings(velocity_smoothing=0)


# --- accuracy -----------------------------------------------------------------------------


def test_two_people_crossing_with_noise_keep_their_ids():
    """They walk through each other (their keypoints coincide within 8 px mid-way), one of them
    unseen for 3 frames at the crossing: the constant-velocity prediction keeps them apart."""
    tracker = PoseTracker()
    rng = np.random.default_rng(1)
    first = None
    for t in range(60):
        left, right = _person(100 + 10 * t, 300), _person(690 - 10 * t, 308, scale=0.95)
        hidden = 28 <= t < 31  # the one behind is missed where they overlap
        points, confidence = _frame([left] if hidden else [left, right], rng)
        ids = tracker.update(points, confidence)
        if first is None:
            first = ids.tolist()
        assert ids.tolist() == (first[:1] if hidden else first), t
    assert len(set(first)) == 2


def test_someone_who_leaves_is_forgotten_and_a_newcomer_gets_a_new_id():
    settings = TrackerSettings(max_missed_frames=5)
    tracker = PoseTracker(settings)
    rng = np.random.default_rng(2)
    for t in range(10):
        assert tracker.update(*_frame([_person(100 + 5 * t, 300)], rng)).tolist() == [0]
    # someone else comes in far away while the first one is still remembered
    assert tracker.update(*_frame([_person(700, 300)], rng)).tolist() == [1]
    for _ in range(settings.max_missed_frames):
        tracker.update(*_frame([_person(700, 300)], rng))
    assert tracker.live_ids == [1]  # the first one is forgotten
    # a person where the first one was: a new id, ids are never reused
    ids = tracker.update(*_frame([_person(700, 300), _person(150, 300)], rng))
    assert ids.tolist() == [1, 2]


def test_ids_never_repeat_within_a_frame():
    """A crowd that shuffles, comes and goes, packed closer than the gate: every frame's ids
    are distinct, and an id once forgotten never comes back."""
    tracker = PoseTracker(TrackerSettings(max_missed_frames=2))
    rng = np.random.default_rng(3)
    forgotten: set[int] = set()
    for _ in range(200):
        count = int(rng.integers(0, 6))
        people = [_person(*rng.uniform(100, 160, size=2)) for _ in range(count)]
        if people:
            points, confidence = _frame(people, rng, noise_px=5.0)
        else:
            points, confidence = np.zeros((0, 17, 2)), np.zeros((0, 17))
        live_before = set(tracker.live_ids)
        ids = tracker.update(points, confidence).tolist()
        assert len(set(ids)) == len(ids)
        assert not forgotten & set(ids)
        forgotten |= live_before - set(tracker.live_ids)


def test_missing_keypoints_are_matched_on_those_seen():
    tracker = PoseTracker()
    rng = np.random.default_rng(4)
    for t in range(10):
        points, confidence = _frame([_person(100 + 4 * t, 300), _person(500, 300)], rng)
        if t % 2:  # half of the first person's keypoints unseen: NaN, or confidence 0
            points[0, :8] = np.nan
            confidence[0, 8:12] = 0.0
        assert tracker.update(points, confidence).tolist() == [0, 1], t
