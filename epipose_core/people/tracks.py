"""Every camera's 2D tracks over time, kept for calibration, association and clock offsets.

Each camera's detector gives every person it sees a track id that it keeps from frame to frame
(:mod:`.pose_tracker`). :class:`TrackHistory` keeps the last frames of every camera as
they came, stamped by that camera's own clock, so that the rig's geometry and the cameras'
clock offsets can be estimated from the people's motion before anything is synchronised.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["Track", "TrackHistory", "varied_frames"]


@dataclass(frozen=True)
class Track:
    """One camera's view of one person over time.

    Attributes:
        camera: the camera's index in the rig.
        track_id: the detector's id of this person in that camera.
        stamps_ns: (T,) increasing stamps of the frames that saw it (the camera's clock).
        points: (T, K, 2) pixels, NaN where a keypoint was missing.
        confidence: (T, K).
    """

    camera: int
    track_id: int
    stamps_ns: np.ndarray
    points: np.ndarray
    confidence: np.ndarray

    def _locate(self, times_ns: np.ndarray, max_gap_ns: int):
        """Per time: the frames before and after, the weight of the one after, and whether
        both exist no more than ``max_gap_ns`` apart."""
        count = len(self.stamps_ns)
        after = np.searchsorted(self.stamps_ns, times_ns, side="left")
        exact = (after < count) & (self.stamps_ns[np.minimum(after, count - 1)] == times_ns)
        before = np.where(exact, after, after - 1)
        usable = (before >= 0) & (after < count)
        before, after = np.clip(before, 0, None), np.minimum(after, count - 1)
        gap = self.stamps_ns[after] - self.stamps_ns[before]
        usable &= gap <= max_gap_ns
        weight = np.where(gap > 0, (times_ns - self.stamps_ns[before]) / np.maximum(gap, 1), 0.0)
        return before, after, weight, usable

    def at(self, times_ns: np.ndarray, max_gap_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """The track linearly interpolated at ``times_ns`` (N,): (N, K, 2) pixels and (N, K)
        confidences, NaN / 0 where the two frames around a time are more than ``max_gap_ns``
        apart, where the time is outside the track, or where a keypoint is missing in either."""
        times_ns = np.asarray(times_ns, dtype=np.int64)
        n_keypoints = self.points.shape[1]
        points = np.full((len(times_ns), n_keypoints, 2), np.nan)
        confidence = np.zeros((len(times_ns), n_keypoints))
        if len(self.stamps_ns) == 0:
            return points, confidence
        before, after, weight, usable = self._locate(times_ns, max_gap_ns)
        mixed = (1 - weight)[:, None, None] * self.points[before] + weight[:, None, None] * (
            self.points[after]
        )
        mixed_confidence = np.minimum(self.confidence[before], self.confidence[after])
        points[usable] = mixed[usable]
        confidence[usable] = mixed_confidence[usable]
        confidence = np.where(np.isfinite(points).all(-1), confidence, 0.0)
        return points, confidence

    def noise_scale(self, times_ns: np.ndarray, max_gap_ns: int) -> np.ndarray:
        """(N,) standard deviation of an interpolated point relative to a measured one,
        sqrt((1 - w)^2 + w^2): a point halfway between two frames averages their noise, so
        a score that ignored it would favour offsets that fall between frames."""
        if len(self.stamps_ns) == 0:
            return np.ones(len(times_ns))
        _, _, weight, _ = self._locate(np.asarray(times_ns, dtype=np.int64), max_gap_ns)
        return np.sqrt((1 - weight) ** 2 + weight**2)


def varied_frames(track: Track, min_motion: float) -> Track:
    """The frames of ``track`` in which the person moved at least ``min_motion`` (median
    keypoint displacement, as a fraction of the person's bounding-box diagonal) since the last
    frame kept: a person standing still repeats one set of correspondences, which an essential
    matrix of the wrong pairing fits as well as the right one."""
    points = track.points
    with np.errstate(all="ignore"):
        extent = np.nanmax(points, axis=1) - np.nanmin(points, axis=1)
        size = float(np.nanmedian(np.linalg.norm(extent, axis=-1)))
    if not np.isfinite(size) or size <= 0:
        return track
    kept, last = [], None
    for frame in range(len(points)):
        if last is not None:
            with np.errstate(all="ignore"):
                moved = np.nanmedian(np.linalg.norm(points[frame] - points[last], axis=-1))
            if not moved >= min_motion * size:
                continue
        kept.append(frame)
        last = frame
    return Track(track.camera, track.track_id, track.stamps_ns[kept], points[kept],
                 track.confidence[kept])  # fmt: skip


class TrackHistory:
    """The last ``max_frames`` frames of every camera, with each person's track id.

    Cameras are indices ``0 .. n_cameras - 1``; camera 0's clock is the rig's reference.
    """

    def __init__(self, n_cameras: int, max_frames: int):
        if n_cameras < 2 or max_frames < 2:
            raise ValueError(
                f"need >= 2 cameras and max_frames >= 2, got {n_cameras}, {max_frames}"
            )
        self.n_cameras = n_cameras
        self.max_frames = max_frames
        self._frames: list[deque] = [deque(maxlen=max_frames) for _ in range(n_cameras)]
        self._with_people = [0] * n_cameras  # kept up to date: the node asks at every set
        self.n_keypoints: int | None = None

    def add(
        self,
        camera: int,
        stamp_ns: int,
        points: np.ndarray,
        confidence: np.ndarray,
        ids: np.ndarray,
    ) -> None:
        """One camera's frame: (P, K, 2) pixels, (P, K) confidences, (P,) track ids. Frames of
        one camera must come in increasing stamp order (the synchroniser's rule)."""
        points, confidence = np.asarray(points, dtype=float), np.asarray(confidence, dtype=float)
        ids = np.asarray(ids, dtype=np.int64)
        if (
            points.ndim != 3
            or confidence.shape != points.shape[:2]
            or ids.shape != points.shape[:1]
        ):
            raise ValueError(
                f"a frame is (P, K, 2) pixels, (P, K) confidences and (P,) ids, got "
                f"{points.shape}, {confidence.shape}, {ids.shape}"
            )
        frames = self._frames[camera]
        if frames and stamp_ns <= frames[-1][0]:
            raise ValueError(f"camera {camera}: stamp {stamp_ns} is not after {frames[-1][0]}")
        if len(points):
            if self.n_keypoints is None:
                self.n_keypoints = points.shape[1]
            elif points.shape[1] != self.n_keypoints:
                raise ValueError(f"{points.shape[1]} keypoints, the rig has {self.n_keypoints}")
        if len(frames) == frames.maxlen:
            self._with_people[camera] -= bool(len(frames[0][1]))
        frames.append((int(stamp_ns), points, confidence, ids))
        self._with_people[camera] += bool(len(points))

    def snapshot(self) -> TrackHistory:
        """A copy that later ``add`` calls leave alone (frames are never modified)."""
        copy = TrackHistory.__new__(TrackHistory)
        copy.n_cameras, copy.n_keypoints = self.n_cameras, self.n_keypoints
        copy._with_people = list(self._with_people)
        copy._frames = [deque(frames, maxlen=frames.maxlen) for frames in self._frames]
        return copy

    def select(self, columns: list[int | None]) -> TrackHistory:
        """A history of ``len(columns)`` cameras: camera i is this history's camera
        ``columns[i]`` (its frames shared, never modified), or starts empty where None (a
        camera that joined)."""
        if len(columns) < 2:
            raise ValueError(f"need >= 2 cameras, got {len(columns)}")
        chosen = TrackHistory.__new__(TrackHistory)
        chosen.n_cameras, chosen.n_keypoints = len(columns), self.n_keypoints
        chosen.max_frames = self.max_frames
        chosen._frames = [
            deque(maxlen=self.max_frames) if c is None else deque(self._frames[c], self.max_frames)
            for c in columns
        ]
        chosen._with_people = [0 if c is None else self._with_people[c] for c in columns]
        return chosen

    def stamps(self, camera: int) -> np.ndarray:
        """(T,) int64 stamps of every frame kept from ``camera``, people or not."""
        return np.array([frame[0] for frame in self._frames[camera]], dtype=np.int64)

    def frames_with_people(self, camera: int) -> int:
        """How many of the frames kept from ``camera`` saw somebody."""
        return self._with_people[camera]

    def last_stamp(self, camera: int) -> int | None:
        """The stamp of the newest frame kept from ``camera``; None before its first."""
        frames = self._frames[camera]
        return frames[-1][0] if frames else None

    def frame_period_ns(self, camera: int) -> int:
        """The median interval between the camera's frames (0 with fewer than two)."""
        stamps = self.stamps(camera)
        return int(np.median(np.diff(stamps))) if len(stamps) > 1 else 0

    def tracks(self, camera: int) -> list[Track]:
        """Every track seen by ``camera`` in the kept frames, by track id."""
        by_id: dict[int, list] = {}
        for stamp, points, confidence, ids in self._frames[camera]:
            for row, track_id in enumerate(ids.tolist()):
                by_id.setdefault(track_id, []).append((stamp, points[row], confidence[row]))
        return [
            Track(
                camera,
                track_id,
                np.array([stamp for stamp, _, _ in rows], dtype=np.int64),
                np.stack([points for _, points, _ in rows]),
                np.stack([confidence for _, _, confidence in rows]),
            )
            for track_id, rows in sorted(by_id.items())
        ]
