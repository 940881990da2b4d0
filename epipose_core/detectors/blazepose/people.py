"""Every person one camera sees, with BlazePose's two models and MediaPipe's way of tracking.

MediaPipe's own pose graph finds one person (or, through the Tasks API, several from one look
at the letterboxed frame) and so misses people who are small in a portrait frame. Here:
- the person detector looks through the letterboxed whole frame and through ``tiles`` squares
  along its long side, and the windows' detections merge by weighted non-maximum suppression;
- each new detection's region goes through the landmark model, and a second pass re-crops from
  the model's own auxiliary points (33: hip centre, 34: towards the head), as MediaPipe's
  tracking does;
- a person once found is followed: the next frame's region comes from their last landmarks,
  so a tracked frame costs one landmark pass per person; the detector runs again every
  ``detect_every`` frames and whenever somebody was lost. A lost person's region is tried
  again for ``tracking_horizon`` frames, and a detection there takes the lost person's id;
- a detection whose landmarks land on a person already followed, or whose face is far from the
  detector's face box (the landmarks latched onto somebody else), is dropped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ...people.pose_tracker import box_diagonal, match_cost
from ...skeleton import FROM_BLAZEPOSE, H36M_JOINTS
from .geometry import (
    DETECTOR_INPUT,
    Region,
    decode_detections,
    detector_windows,
    region_from_keypoints,
    ssd_anchors,
    weighted_nms,
)
from .models import LandmarkOutput, landmark_model, person_detector

__all__ = ["BlazePoseSettings", "FrameCost", "MultiPersonBlazePose"]

BODY_LANDMARKS = tuple(range(11, 33))  # shoulders to toes: the extra keypoints published
_HIP_CENTRE, _TOWARDS_HEAD = 33, 34  # the landmark model's auxiliary points
_LANDMARK_INPUT = 256
_NOSE = 0


@dataclass(frozen=True)
class BlazePoseSettings:
    """How the multi-person BlazePose detector looks and follows.

    Attributes:
        max_people: the most people followed at once.
        tiles: square windows along the frame's long side, besides the whole frame (0: none).
        detect_every: frames between two runs of the person detector while everybody is
            followed (1: every frame).
        passes: landmark passes for a new detection (2: re-cropped from its first answer).
        tracking_horizon: frames a lost person's region is tried again before they are
            forgotten.
        min_detection_score: the person detector's score threshold.
        min_presence: the landmark model's person-presence threshold.
        nms_iou: overlap above which two detections merge.
        same_person_below: two people closer than this (mean landmark distance over their
            size) are one.
        threads: LiteRT threads per model.
    """

    max_people: int = 4
    tiles: int = 3
    detect_every: int = 10
    passes: int = 2
    tracking_horizon: int = 30
    min_detection_score: float = 0.5
    min_presence: float = 0.5
    nms_iou: float = 0.3
    same_person_below: float = 0.1
    threads: int = 1

    def __post_init__(self):
        if self.max_people < 1:
            raise ValueError(f"max_people must be 1 or more, got {self.max_people}")
        if self.tiles < 0 or self.detect_every < 1:
            raise ValueError(f"tiles >= 0 and detect_every >= 1 expected, got {self}")
        if self.passes not in (1, 2) or self.tracking_horizon < 0 or self.threads < 1:
            raise ValueError(f"passes 1 or 2, tracking_horizon >= 0, threads >= 1, got {self}")
        for name in ("min_detection_score", "min_presence", "nms_iou"):
            if not 0 < getattr(self, name) < 1:
                raise ValueError(f"{name} must lie in (0, 1), got {getattr(self, name)}")


@dataclass
class _Track:
    id: int
    region: Region
    points: np.ndarray  # (39, 2) image pixels, last seen
    visibility: np.ndarray  # (39,)
    missed: int = 0


@dataclass
class FrameCost:
    """What the last frame cost: its seconds, whether the person detector ran, and the
    landmark passes."""

    seconds: float = 0.0
    detected: bool = False
    landmark_passes: int = 0


@dataclass
class _Counts:
    frames: int = 0
    detector_runs: int = 0
    faces_rejected: int = 0
    duplicates_dropped: int = 0
    found_again: int = 0


class MultiPersonBlazePose:
    """BlazePose for several people in one camera's frames, each with a track id that lasts
    while they are followed (see the module's text). ``detect`` returns
    :class:`~..backends.Detections` with K = 17 H36M joints + 22 body landmarks."""

    n_keypoints = len(H36M_JOINTS) + len(BODY_LANDMARKS)

    def __init__(self, settings: BlazePoseSettings | None = None):
        self.settings = settings or BlazePoseSettings()
        self._detector = person_detector(self.settings.threads)
        self._landmarks = landmark_model(self.settings.threads)
        self._anchors = ssd_anchors()
        self._tracks: list[_Track] = []
        self._next_id = 0
        self._since_detection = self.settings.detect_every
        self.last_cost = FrameCost()
        self.counts = _Counts()

    def detect(self, image_bgr, stamp_ns, truth3d=None, truth_ids=None):
        """The people followed in one (H, W, 3) uint8 BGR image, by track id; the person
        detector looks again every ``detect_every`` frames, or sooner when a track is lost or
        nobody is followed. ``truth3d`` and ``truth_ids`` are not used."""
        from ..backends import Detections  # detectors imports this module

        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
            raise ValueError(f"a (H, W, 3) uint8 BGR image expected, got {image_bgr.shape}")
        started = time.perf_counter()
        self.last_cost = FrameCost()
        rgb = np.ascontiguousarray(image_bgr[..., ::-1])
        for track in self._tracks:
            self._follow(track, rgb)
        self._drop_duplicates()
        lost = any(track.missed for track in self._tracks)
        self._since_detection += 1
        if not self._tracks or lost or self._since_detection >= self.settings.detect_every:
            self._look_for_people(rgb)
            self._since_detection = 0
        self._tracks = [t for t in self._tracks if t.missed <= self.settings.tracking_horizon]
        self.counts.frames += 1
        self.last_cost.seconds = time.perf_counter() - started
        seen = sorted((t for t in self._tracks if t.missed == 0), key=lambda t: t.id)
        if not seen:
            return Detections.nobody(self.n_keypoints)
        points, confidence = zip(*(_published(track) for track in seen), strict=True)
        ids = np.array([track.id for track in seen], dtype=np.int64)
        return Detections(np.stack(points), np.stack(confidence), ids)

    def close(self) -> None:
        """Forgets the people followed (the models are freed with the detector)."""
        self._tracks = []

    def _landmarks_in(self, rgb: np.ndarray, region: Region) -> tuple[LandmarkOutput, Region]:
        """The landmark model's answer in ``region``, its points in image pixels, and the
        region its auxiliary points give for the next look."""
        crop = region.crop(rgb, _LANDMARK_INPUT).astype(np.float32) / 255.0
        output = LandmarkOutput(self._landmarks.run(crop))
        self.last_cost.landmark_passes += 1
        output.points = region.to_image(output.points, _LANDMARK_INPUT)
        return output, region_from_keypoints(
            output.points[_HIP_CENTRE], output.points[_TOWARDS_HEAD]
        )

    def _follow(self, track: _Track, rgb: np.ndarray) -> None:
        output, next_region = self._landmarks_in(rgb, track.region)
        if output.person < self.settings.min_presence:
            track.missed += 1  # its region stays: tried again next frame
            return
        track.points, track.visibility = output.points, output.visibility
        track.region, track.missed = next_region, 0

    def _look_for_people(self, rgb: np.ndarray) -> None:
        self.last_cost.detected = True
        self.counts.detector_runs += 1
        height, width = rgb.shape[:2]
        boxes, keypoints, scores = [], [], []
        for window in detector_windows(width, height, self.settings.tiles):
            tensor = window.crop(rgb).astype(np.float32) / 127.5 - 1.0
            outputs = self._detector.run(tensor)
            found = decode_detections(
                outputs["Identity"], outputs["Identity_1"], self._anchors,
                self.settings.min_detection_score, DETECTOR_INPUT,
            )  # fmt: skip
            boxes.append(window.to_image(found[0].reshape(-1, 2, 2)).reshape(-1, 4))
            keypoints.append(window.to_image(found[1]))
            scores.append(found[2])
        merged = weighted_nms(
            np.concatenate(boxes), np.concatenate(keypoints), np.concatenate(scores),
            self.settings.nms_iou,
        )  # fmt: skip
        for box, detected_keypoints, _ in zip(*merged, strict=True):
            self._consider(rgb, box, detected_keypoints)

    def _consider(self, rgb: np.ndarray, face_box: np.ndarray, keypoints: np.ndarray) -> None:
        """One detection: its landmarks, then a new track, a lost track found again, or
        nothing (somebody already followed, a face the landmarks missed)."""
        seen = [t for t in self._tracks if t.missed == 0]
        if len(seen) >= self.settings.max_people:
            return
        for track in seen:  # somebody followed already: no landmark pass for them
            if np.linalg.norm(track.points[_HIP_CENTRE] - keypoints[0]) < 0.15 * track.region.side:
                return
        region = region_from_keypoints(keypoints[0], keypoints[1])
        for _ in range(self.settings.passes):
            output, next_region = self._landmarks_in(rgb, region)
            region = next_region
        if output.person < self.settings.min_presence:
            return
        face_centre = (face_box[:2] + face_box[2:]) / 2
        face_size = float(np.linalg.norm(face_box[2:] - face_box[:2]))
        if np.linalg.norm(output.points[_NOSE] - face_centre) > face_size:
            self.counts.faces_rejected += 1
            return
        if seen and self._closest(seen, output.points)[1] < self.settings.same_person_below:
            self.counts.duplicates_dropped += 1
            return
        lost = [t for t in self._tracks if t.missed > 0]
        if lost:
            track, cost = self._closest(lost, output.points)
            if cost < 0.5:
                track.points, track.visibility = output.points, output.visibility
                track.region, track.missed = region, 0
                self.counts.found_again += 1
                return
        self._tracks.append(_Track(self._next_id, region, output.points, output.visibility))
        self._next_id += 1

    @staticmethod
    def _closest(tracks: list[_Track], points: np.ndarray) -> tuple[_Track, float]:
        """The track whose last landmarks lie closest to ``points`` (39, 2), and the cost."""
        body = slice(0, 33)
        known = np.stack([t.points[body] for t in tracks])
        sizes = np.array([box_diagonal(t.points[body]) for t in tracks])
        costs = match_cost(known, sizes, points[None, body])[:, 0]
        best = int(np.argmin(costs))
        return tracks[best], float(costs[best])

    def _drop_duplicates(self) -> None:
        """Two followed people whose landmarks coincide became one: the younger track goes."""
        kept: list[_Track] = []
        same = self.settings.same_person_below
        for track in sorted(self._tracks, key=lambda t: t.id):
            others = [t for t in kept if t.missed == 0]
            if track.missed == 0 and others and self._closest(others, track.points)[1] < same:
                self.counts.duplicates_dropped += 1
                continue
            kept.append(track)
        self._tracks = kept


def _published(track: _Track) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) points and (K,) confidences: the H36M joints from the landmarks, then the body
    landmarks themselves."""
    landmarks, visibility = track.points[:33], track.visibility[:33]
    h36m, h36m_confidence = FROM_BLAZEPOSE.apply(landmarks, visibility)
    body = list(BODY_LANDMARKS)
    return (
        np.concatenate([h36m, landmarks[body]]),
        np.concatenate([h36m_confidence, visibility[body]]),
    )
