"""Calibration frames of every person, each camera read at the same instant.

Camera 0's stamps are the instants. At each, every associated person becomes one frame: each
camera's track of that person interpolated at the instant in that camera's clock (camera 0's
stamp plus the camera's offset), so a camera whose clock is off, or whose shutter fires
between camera 0's, still contributes the person where it was at that instant.
"""

from __future__ import annotations

import numpy as np

from .association import People
from .tracks import Track, TrackHistory

__all__ = ["person_frames"]


def _person_at(tracks: list[Track], times_ns: np.ndarray, gap_ns: int, n_keypoints: int):
    points = np.full((len(times_ns), n_keypoints, 2), np.nan)
    confidence = np.zeros((len(times_ns), n_keypoints))
    for track in tracks:  # one camera's pieces of a person never overlap in time
        piece, piece_confidence = track.at(times_ns, gap_ns)
        found = piece_confidence > confidence
        points[found] = piece[found]
        confidence[found] = piece_confidence[found]
    return points, confidence


def person_frames(
    history: TrackHistory,
    raw_tracks: list[list[Track]],
    people: People,
    offsets_s: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every person at every camera-0 instant, in pixels.

    Args:
        history: the frames kept.
        raw_tracks: per camera, its tracks in pixels (``history.tracks``), in the same order
            as the normalized ones ``people`` holds.
        people: the association.
        offsets_s: (C,) clock offsets (``estimate_time_offsets``).

    Returns:
        (C, F, K, 2) pixels, (C, F, K) confidences, (F,) camera-0 stamps and (F,) person
        indices of the F frames in which at least one camera saw someone, time-ordered.
    """
    n_cameras = history.n_cameras
    n_keypoints = history.n_keypoints or 0
    times = history.stamps(0)
    by_key = {(t.camera, t.track_id): t for tracks in raw_tracks for t in tracks}
    points, confidence, stamps, persons = [], [], [], []
    for person, tracks in enumerate(people.tracks):
        views = np.full((n_cameras, len(times), n_keypoints, 2), np.nan)
        view_confidence = np.zeros((n_cameras, len(times), n_keypoints))
        for camera in range(n_cameras):
            pieces = [by_key[camera, t.track_id] for t in tracks if t.camera == camera]
            if not pieces:
                continue
            shifted = times + np.int64(round(offsets_s[camera] * 1e9))
            gap = int(1.5 * max(history.frame_period_ns(camera), 1))
            views[camera], view_confidence[camera] = _person_at(pieces, shifted, gap, n_keypoints)
        seen = (view_confidence > 0).any(-1).any(0)
        points.append(views[:, seen])
        confidence.append(view_confidence[:, seen])
        stamps.append(times[seen])
        persons.append(np.full(int(seen.sum()), person))
    if not points:
        return (
            np.zeros((n_cameras, 0, n_keypoints, 2)),
            np.zeros((n_cameras, 0, n_keypoints)),
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
        )
    stamps_all = np.concatenate(stamps)
    order = np.argsort(stamps_all, kind="stable")
    return (
        np.concatenate(points, axis=1)[:, order],
        np.concatenate(confidence, axis=1)[:, order],
        stamps_all[order],
        np.concatenate(persons)[order],
    )
