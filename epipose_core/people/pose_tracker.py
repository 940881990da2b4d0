"""Track ids for the people one camera sees, from frame to frame, from their keypoints alone.

Each frame's people are matched to the live tracks by the Hungarian method
(``scipy.optimize.linear_sum_assignment``). The cost of a pair is the mean distance between the
track's predicted keypoints and the person's, over the keypoints seen in both, divided by the
track's size (the diagonal of its keypoints' bounding box), so one gate serves near and far
people. The prediction moves the track's last keypoints by its velocity (constant velocity, per
frame, smoothed): two people who cross keep going their own way instead of swapping ids where
they overlap. A pair costlier than the gate is no match; a person left unmatched starts a new
track with a new id (ids count up and are never reused); a track unseen for more than
``max_missed_frames`` frames is forgotten. :func:`distinct_people` drops a person a detector
reported twice (BlazePose does, now and then) before they can start a second track.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..shapes import check_shape

__all__ = [
    "PoseTracker",
    "TrackerSettings",
    "box_diagonal",
    "box_diagonals",
    "distinct_people",
    "match_cost",
]


@dataclass(frozen=True)
class TrackerSettings:
    """How :class:`PoseTracker` matches people to tracks.

    Attributes:
        gate: the costliest match, in track sizes (mean keypoint distance / bounding-box
            diagonal).
        max_missed_frames: frames a track may go unseen before it is forgotten.
        min_confidence: a keypoint counts as seen above this confidence (and when finite).
        min_shared_keypoints: fewer keypoints seen in both a track and a person: no match.
        velocity_smoothing: weight of the newest step in the track's velocity (1: last step).
    """

    gate: float = 0.5
    max_missed_frames: int = 15
    min_confidence: float = 0.2
    min_shared_keypoints: int = 3
    velocity_smoothing: float = 0.5

    def __post_init__(self):
        if self.gate <= 0 or self.max_missed_frames < 0 or self.min_shared_keypoints < 1:
            raise ValueError(f"invalid tracker settings: {self}")
        if not 0 < self.velocity_smoothing <= 1:
            raise ValueError(f"velocity_smoothing must lie in (0, 1], got {self}")


@dataclass
class _Track:
    id: int
    points: np.ndarray  # (K, 2) where last seen, NaN where never seen
    velocity: np.ndarray  # (2,) pixels per frame, the whole person's
    missed: int = 0

    def predicted(self) -> np.ndarray:
        """(K, 2) keypoints where the track should be in the next frame."""
        return self.points + self.velocity * (self.missed + 1)

    def size(self) -> float:
        """Diagonal of the bounding box of its keypoints, at least one pixel."""
        return box_diagonal(self.points)


def match_cost(
    predicted: np.ndarray, sizes: np.ndarray, points: np.ndarray, min_shared: int = 1
) -> np.ndarray:
    """(T, P) costs: mean keypoint distance of each track and person, over the keypoints
    finite in both, divided by the track's size; inf with fewer than ``min_shared`` of them.

    Args:
        predicted: (T, K, 2) tracks' keypoints, NaN where not known.
        sizes: (T,) the tracks' sizes in pixels.
        points: (P, K, 2) people's keypoints, NaN where not seen.
        min_shared: the fewest keypoints finite in both for a finite cost.
    """
    if predicted.ndim != 3 or points.ndim != 3 or predicted.shape[1:] != points.shape[1:]:
        raise ValueError(
            f"keypoints (T, K, 2) and (P, K, 2) expected, got {predicted.shape} and {points.shape}"
        )
    distance = np.linalg.norm(predicted[:, None] - points[None], axis=-1)  # (T, P, K)
    shared = np.isfinite(distance)
    count = shared.sum(-1)
    total = np.where(shared, distance, 0.0).sum(-1)
    cost = total / np.maximum(count, 1) / np.asarray(sizes, dtype=float)[:, None]
    return np.where(count >= min_shared, cost, np.inf)


def distinct_people(
    points: np.ndarray, confidence: np.ndarray, same_below: float = 0.05
) -> np.ndarray:
    """Indices (ascending) of the people to keep when some were reported twice: of two people
    closer than ``same_below`` (mean keypoint distance in the bounding-box diagonal of either),
    the one with the higher mean confidence stays.

    Args:
        points: (P, K, 2) pixels, NaN where missing.
        confidence: (P, K) their confidences.
        same_below: the distance, in box diagonals, below which two people are one.
    """
    points = np.asarray(points, dtype=float)
    confidence = np.nan_to_num(np.asarray(confidence, dtype=float))
    if len(points) < 2:
        return np.arange(len(points))
    sizes = np.array([box_diagonal(person) for person in points])
    cost = match_cost(points, sizes, points)
    same = np.minimum(cost, cost.T) < same_below
    kept: list[int] = []
    for person in np.argsort(-confidence.mean(1), kind="stable"):
        if not any(same[person, other] for other in kept):
            kept.append(int(person))
    return np.array(sorted(kept), dtype=np.int64)


def box_diagonals(points: np.ndarray) -> np.ndarray:
    """(...,) diagonal of the bounding box of the finite ones of (..., K, 2) keypoints; 0 where
    none is finite."""
    finite = np.isfinite(points).all(-1)
    high = np.where(finite[..., None], points, -np.inf).max(axis=-2, initial=-np.inf)
    low = np.where(finite[..., None], points, np.inf).min(axis=-2, initial=np.inf)
    return np.where(finite.any(-1), np.linalg.norm(high - low, axis=-1), 0.0)


def box_diagonal(points: np.ndarray) -> float:
    """Diagonal of the bounding box of (K, 2) keypoints' finite ones, at least one pixel."""
    return max(float(box_diagonals(points)), 1.0)


class PoseTracker:
    """Gives each person of one camera's frames a track id that lasts while they are seen."""

    def __init__(self, settings: TrackerSettings | None = None):
        self.settings = settings or TrackerSettings()
        self._tracks: list[_Track] = []
        self._next_id = 0

    @property
    def live_ids(self) -> list[int]:
        """Ids of the tracks not forgotten yet."""
        return [track.id for track in self._tracks]

    def update(self, points: np.ndarray, confidence: np.ndarray) -> np.ndarray:
        """(P,) int64 track ids of this frame's people, one frame after the last call.

        Args:
            points: (P, K, 2) pixels of the P people, NaN where a keypoint is missing.
            confidence: (P, K) their confidences.
        """
        points = np.asarray(points, dtype=float)
        confidence = np.asarray(confidence, dtype=float)
        sizes = check_shape(points, "(P, K, 2)", "points")
        check_shape(confidence, "(P, K)", "confidence", sizes)
        seen = np.isfinite(points).all(-1) & (confidence > self.settings.min_confidence)
        points = np.where(seen[..., None], points, np.nan)
        matches = self._match(points)
        ids = np.empty(len(points), np.int64)
        matched_tracks = set()
        for person in range(len(points)):
            track = matches.get(person)
            if track is None:
                track = _Track(self._next_id, points[person].copy(), np.zeros(2))
                self._next_id += 1
                self._tracks.append(track)
            else:
                self._follow(track, points[person])
            matched_tracks.add(track.id)
            ids[person] = track.id
        for track in self._tracks:
            if track.id not in matched_tracks:
                track.missed += 1
        limit = self.settings.max_missed_frames
        self._tracks = [track for track in self._tracks if track.missed <= limit]
        return ids

    def _match(self, points: np.ndarray) -> dict[int, _Track]:
        """{person index: its track} for the pairs the Hungarian method finds within the gate."""
        if not self._tracks or len(points) == 0:
            return {}
        cost = match_cost(
            np.stack([track.predicted() for track in self._tracks]),
            np.array([track.size() for track in self._tracks]),
            points,
            self.settings.min_shared_keypoints,
        )
        allowed = cost <= self.settings.gate
        # Pairs beyond the gate get a finite stand-in dearer than all allowed pairs together,
        # so the assignment makes as many allowed matches as it can; they are dropped after.
        forbidden = 1.0 + self.settings.gate * min(cost.shape)
        rows, columns = linear_sum_assignment(np.where(allowed, cost, forbidden))
        return {
            int(person): self._tracks[track]
            for track, person in zip(rows, columns)
            if allowed[track, person]
        }

    def _follow(self, track: _Track, points: np.ndarray) -> None:
        """Moves ``track`` to this frame's ``points`` (K, 2) and updates its velocity."""
        shared = np.isfinite(points).all(-1) & np.isfinite(track.points).all(-1)
        if shared.any():
            step = (points[shared] - track.points[shared]).mean(0) / (track.missed + 1)
            weight = self.settings.velocity_smoothing
            track.velocity = weight * step + (1 - weight) * track.velocity
        # keypoints unseen now keep their last place, moved along with the person
        moved = track.points + track.velocity * (track.missed + 1)
        track.points = np.where(np.isfinite(points), points, moved)
        track.missed = 0
