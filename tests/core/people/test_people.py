"""Several people and disagreeing clocks (epipose_core.people), on exact synthetic geometry."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.geometry import CalibrationError
from epipose_core.people import (
    TrackHistory,
    associate_tracks,
    estimate_time_offsets,
    normalized_track,
    person_frames,
)
from epipose_core.people.everyone import PeopleLabeler, calibrate_people
from epipose_core.people.identities import PersonIdentities
from epipose_core.people.multiview import associate_views
from epipose_core.people.one_person import LabelingOptions
from epipose_core.synthetic import ring_of_cameras
from epipose_core.synthetic.motion import walking_person
from epipose_core.synthetic.scene import observe

FPS = 30.0
START_NS = 1_000_000_000_000_000_000


def _people(n_frames: int) -> list[np.ndarray]:
    """Two walkers 1.2 m apart: (F, 17, 3) each."""
    return [walking_person(n_frames, fps=FPS, seed=seed) + [shift, 0, 0]
            for seed, shift in ((0, 0.0), (1, 1.2))]  # fmt: skip


def _history(cameras, people, offsets_s, n_frames, broken_track=False, seed=0):
    """Each camera's detections of ``people``, rows shuffled, its own track ids, stamps off by
    ``offsets_s``; with ``broken_track`` camera 1 loses person 0 for 5 frames and gives it a
    new id after."""
    rng = np.random.default_rng(seed)
    history = TrackHistory(len(cameras), 2000)
    for c, camera in enumerate(cameras):
        views = [observe([camera], p, noise_px=1.0, seed=10 * c + k)[:2]
                 for k, p in enumerate(people)]  # fmt: skip
        for frame in range(n_frames):
            ids = np.array([100 * c + 7, 100 * c + 3])
            rows = [0, 1]
            if broken_track and c == 1:
                if 40 <= frame < 45:
                    rows = [1]
                elif frame >= 45:
                    ids[0] = 199
            order = rng.permutation(rows)
            points = np.stack([views[k][0][0, frame] for k in order])
            confidence = np.stack([views[k][1][0, frame] for k in order])
            stamp = START_NS + round(frame * 1e9 / FPS + offsets_s[c] * 1e9)
            history.add(c, stamp, points, confidence, ids[order])
    return history


def _associate(history, cameras):
    raw = [history.tracks(c) for c in range(len(cameras))]
    normalized = [[normalized_track(t, cameras[t.camera]) for t in tracks] for tracks in raw]
    periods = [history.frame_period_ns(c) for c in range(len(cameras))]
    focal = [camera.focal_length for camera in cameras]
    return raw, associate_tracks(normalized, focal, periods, slice(None)), periods, focal


def test_tracks_interpolate_between_frames_and_not_across_gaps():
    history = TrackHistory(2, 10)
    for frame, stamp in enumerate((0, 10, 20, 60)):
        history.add(0, stamp, np.full((1, 1, 2), float(frame)), np.ones((1, 1)), np.array([4]))
    (track,) = history.tracks(0)
    points, confidence = track.at(np.array([5, 10, 15, 40, 70]), max_gap_ns=15)
    assert points[:3, 0, 0].tolist() == [0.5, 1.0, 1.5]
    assert np.isnan(points[3:]).all() and confidence[3:].sum() == 0  # a 40 ns gap; outside
    assert track.noise_scale(np.array([10, 15]), 15).tolist() == [1.0, pytest.approx(0.5**0.5)]
    with pytest.raises(ValueError, match="not after"):
        history.add(0, 60, np.zeros((0, 1, 2)), np.zeros((0, 1)), np.zeros(0))


def test_tracks_are_associated_into_people_across_cameras_even_when_one_breaks():
    cameras = ring_of_cameras(4, seed=0)
    history = _history(cameras, _people(120), np.zeros(4), 120, broken_track=True)
    _, people, _, _ = _associate(history, cameras)
    assert len(people.tracks) == 2
    first = {people.person_of[c, 100 * c + 7] for c in range(4)}
    second = {people.person_of[c, 100 * c + 3] for c in range(4)}
    assert len(first) == 1 and len(second) == 1 and first != second
    assert people.person_of[1, 199] == first.pop()  # both pieces of the broken track


@pytest.mark.parametrize("offsets_ms", [(0, 17, -33, 50), (0, 0, 0, 0)])
def test_clock_offsets_are_recovered_to_a_millisecond(offsets_ms):
    cameras = ring_of_cameras(4, seed=0)
    offsets = np.array(offsets_ms) / 1e3
    history = _history(cameras, _people(150), offsets, 150)
    _, people, periods, focal = _associate(history, cameras)
    found = estimate_time_offsets(people, 4, periods, focal)
    assert np.abs(found.offsets_s - offsets).max() < 1e-3, found.offsets_s
    assert (found.timed_against[1:] >= 0).all() and np.isfinite(found.residual_px[1:]).all()


def test_person_frames_read_every_camera_at_camera_0s_instants():
    cameras = ring_of_cameras(3, seed=1)
    people3d = _people(60)
    offsets = np.array([0.0, 0.02, -0.01])
    history = _history(cameras, people3d, offsets, 60)
    raw, people, _, _ = _associate(history, cameras)
    points, confidence, stamps, persons = person_frames(history, raw, people, offsets)
    assert points.shape[:2] == (3, 120) and np.bincount(persons).tolist() == [60, 60]
    frame = int(np.flatnonzero(persons == people.person_of[0, 7])[20])  # walker 0's 21st
    truth = people3d[0][round((stamps[frame] - START_NS) * FPS / 1e9)]
    for c in range(3):  # exact within the 1 px noise: camera 1 and 2 were interpolated
        error = np.linalg.norm(points[c, frame] - cameras[c].project(truth), axis=-1)
        assert np.nanmedian(error) < 3.0


def test_calibrate_people_uses_everyone_and_reports_the_offsets():
    cameras = ring_of_cameras(4, seed=0)
    offsets = np.array([0, 17, -33, 50]) / 1e3
    history = _history(cameras, _people(150), offsets, 150)
    intrinsics = [camera.with_pose(np.eye(3), np.zeros(3)) for camera in cameras]
    options = LabelingOptions(min_frames=50, person_height=0.0)
    found = calibrate_people(history, intrinsics, options)
    assert len(found.people.tracks) == 2 and found.frames > 150
    assert np.abs(found.offsets.offsets_s - offsets).max() < 1e-3
    for true, estimated in zip(cameras[1:], found.result.cameras[1:], strict=True):
        relative = true.R @ cameras[0].R.T
        angle = np.degrees(np.arccos(np.clip((np.trace(relative.T @ estimated.R) - 1) / 2, -1, 1)))
        assert angle < 0.3
    empty = TrackHistory(4, 10)
    with pytest.raises(CalibrationError, match="no person was matched"):
        calibrate_people(empty, intrinsics, options)


def test_offsets_the_rig_does_not_calibrate_with_are_dropped(monkeypatch):
    """On real footage whose detector swaps people between frames, the offset search found a
    wrong offset significant and the calibration then failed. Here the wrong estimate is put in
    the estimator's place (a real one is wrong only on such footage): 100 s moves camera 2's
    tracks off every other camera's, so that it shares no joint with them."""
    from epipose_core.people import everyone as labels

    cameras = ring_of_cameras(4, seed=0)
    history = _history(cameras, _people(150), np.zeros(4), 150)
    intrinsics = [camera.with_pose(np.eye(3), np.zeros(3)) for camera in cameras]
    options = LabelingOptions(min_frames=50, person_height=0.0)
    wrong = labels.TimeOffsets(np.array([0.0, 0.0, 100.0, 0.0]), np.zeros(4), np.zeros(4))
    monkeypatch.setattr(labels, "estimate_time_offsets", lambda *arguments: wrong)
    found = calibrate_people(history, intrinsics, options)
    assert found.rejected_offsets_s.tolist() == [0.0, 0.0, 100.0, 0.0]
    assert not found.offsets.offsets_s.any()
    for true, estimated in zip(cameras[1:], found.result.cameras[1:], strict=True):
        relative = true.R @ cameras[0].R.T
        angle = np.degrees(np.arccos(np.clip((np.trace(relative.T @ estimated.R) - 1) / 2, -1, 1)))
        assert angle < 0.3
    # offsets that were known are not second-guessed: the error is the caller's to see
    with pytest.raises(CalibrationError):
        calibrate_people(history, intrinsics, options, known_offsets_s=wrong.offsets_s)


def test_views_of_three_people_are_grouped_and_labelled_with_stable_ids():
    cameras = ring_of_cameras(4, seed=2)
    walkers = [walking_person(40, fps=FPS, seed=s) + [dx, dy, 0]
               for s, dx, dy in ((0, 0, 0), (1, 1.0, 0.3), (2, -0.4, 1.0))]  # fmt: skip
    labeler = PeopleLabeler(cameras, LabelingOptions(), association_px=20.0)
    rng = np.random.default_rng(3)
    seen_ids = []
    for frame in range(40):
        views = {}
        for c, camera in enumerate(cameras):
            order = rng.permutation(3)
            points = np.stack([camera.project(walkers[k][frame]) for k in order])
            views[c] = (points + rng.normal(0, 1, points.shape), np.ones(points.shape[:2]), order)
        people, rejected = labeler.label(START_NS + round(frame * 1e9 / FPS), views)
        assert rejected == 0 and len(people) == 3
        by_truth = {}
        for person in people:
            truth = {int(views[c][2][row]) for c, row in person.detections.items()}
            assert len(truth) == 1 and len(person.detections) == 4  # one person, every camera
            walker = truth.pop()
            by_truth[walker] = person.person_id
            error = np.linalg.norm(person.label.points3d - walkers[walker][frame], axis=-1)
            assert np.median(error) < 0.03
        seen_ids.append(by_truth)
    assert all(ids == seen_ids[0] for ids in seen_ids)  # no identity switch in 40 frames
    assert sorted(seen_ids[0].values()) == [0, 1, 2]


def test_association_keeps_apart_what_no_epipolar_geometry_joins():
    cameras = ring_of_cameras(3, seed=0)
    person = walking_person(1, fps=FPS, seed=0)[0]
    views = {0: (cameras[0].project(person)[None], np.ones((1, 17))),
             1: (cameras[1].project(person + [0, 0.8, 0])[None], np.ones((1, 17)))}  # fmt: skip
    groups = associate_views(cameras, views, max_px=20.0, min_confidence=0.3)
    assert groups == [{0: 0}, {1: 0}]


def test_identities_follow_crossing_people_and_never_reuse_an_id():
    identities = PersonIdentities()
    ids = []
    for step in range(30):  # two people walking through each other's path 0.4 m apart
        x = -1.5 + 0.1 * step
        centres = np.array([[x, 0.2, 1.0], [-x, -0.2, 1.0]])
        order = [1, 0] if step % 2 else [0, 1]
        assigned = identities.assign(step * 33_000_000, centres[order], [set(), set()])
        ids.append(dict(zip(order, assigned, strict=True)))
    assert all(frame == ids[0] for frame in ids)
    later = identities.assign(30 * 33_000_000 + 2 * 10**9, np.zeros((1, 3)), [set()])
    assert later == [2]  # both forgotten after a second unseen: a new id, not 0 or 1
