"""Frozen 2D pose backends behind one interface, without ROS.

Every backend turns one camera's image into :class:`Detections`: (P, K, 2) pixels, (P, K)
confidences and (P,) track ids, P people and K keypoints: the 17 H36M joints first, then the
backend's own extra keypoints. A backend instance serves one camera, because video backends
follow the people from frame to frame; a person keeps their id in that camera while seen.

- ``mediapipe``: BlazePose (pose_detection and pose_landmark_full, bundled in mediapipe==0.10.14)
  run with LiteRT for every person in the frame: the detector on the whole frame and on tiles,
  each person then followed by the landmark model (:mod:`.blazepose`); ids are the tracks'.
  K = 17 + 22 (``BLAZEPOSE_BODY``: landmarks 11-32, shoulders to toes, hands included; the
  face landmarks are left out because BlazePose places them even on a person seen from behind).
- ``mediapipe_tasks``: the same models through mediapipe's Tasks PoseLandmarker (one look at the
  letterboxed frame; :mod:`.blazepose.task` adds the metadata that API needs), ids from
  :class:`~epipose_core.people.pose_tracker.PoseTracker`. It misses people who are small in the
  frame.
- ``ground_truth``: projects known 3D joints of every person through the true camera, with
  optional noise (synthetic bags carry both); K = 17; ids are the ground truth's person ids.
- ``torch``: a 2D pose checkpoint, ours or the authors' MPII model (``epipose_core.models.
  teacher``; needs the ``learn`` extra); one person, id 0; K = 17, + 16 MPII joints for an MPII
  model.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from ..cameras.camera import Camera
from ..people.pose_tracker import PoseTracker, distinct_people
from ..skeleton import BLAZEPOSE_BODY, FROM_BLAZEPOSE, H36M_JOINTS
from .blazepose.people import BlazePoseSettings

__all__ = [
    "BACKENDS",
    "BLAZEPOSE_BODY",
    "Backend",
    "Detections",
    "DetectorSettings",
    "GroundTruthDetector",
    "MediapipeDetector",
    "PoseDetector",
    "backend_named",
    "make_detector",
]


class Detections(NamedTuple):
    """One image's people: (P, K, 2) pixels (NaN where missing), (P, K) confidences and (P,)
    int64 track ids, distinct within the image."""

    points: np.ndarray
    confidence: np.ndarray
    ids: np.ndarray

    @classmethod
    def nobody(cls, n_keypoints: int) -> Detections:
        """No person seen, with ``n_keypoints`` columns."""
        return cls(
            np.zeros((0, n_keypoints, 2)), np.zeros((0, n_keypoints)), np.zeros(0, np.int64)
        )


class PoseDetector(Protocol):
    """What every backend is: ``n_keypoints`` K per person, ``detect`` for one image, ``close``."""

    n_keypoints: int

    def detect(
        self,
        image_bgr: np.ndarray,
        stamp_ns: int,
        truth3d: np.ndarray | None = None,
        truth_ids: np.ndarray | None = None,
    ) -> Detections:
        """The people in one (H, W, 3) uint8 BGR image taken at ``stamp_ns``; ``truth3d``
        (P, 17, 3) world joints and their (P,) person ids for ``ground_truth``."""

    def close(self) -> None:
        """Frees the model."""


class MediapipeDetector:
    """BlazePose through mediapipe's Tasks PoseLandmarker in video mode, up to ``max_people``
    people, each given a track id by a :class:`PoseTracker`."""

    n_keypoints = len(H36M_JOINTS) + len(BLAZEPOSE_BODY)

    def __init__(self, max_people: int = 4, min_detection_confidence: float = 0.5):
        if max_people < 1:
            raise ValueError(f"max_people must be 1 or more, got {max_people}")
        from .blazepose.task import pose_landmarker_bundle  # RuntimeError without mediapipe

        bundle = pose_landmarker_bundle()
        import mediapipe
        from mediapipe.tasks.python import BaseOptions, vision

        self._mediapipe = mediapipe
        options = vision.PoseLandmarkerOptions(
            base_options=BaseOptions(model_asset_buffer=bundle),
            running_mode=vision.RunningMode.VIDEO,
            num_poses=max_people,
            min_pose_detection_confidence=min_detection_confidence,
        )
        self._landmarker = vision.PoseLandmarker.create_from_options(options)
        self._tracker = PoseTracker()
        self._last_ms: int | None = None

    def detect(self, image_bgr, stamp_ns, truth3d=None, truth_ids=None) -> Detections:
        """The people in one (H, W, 3) uint8 BGR image: K = 17 H36M joints (from the landmarks)
        + 22 body landmarks, with track ids; ``truth3d`` and ``truth_ids`` are not used."""
        height, width = image_bgr.shape[:2]
        # Video mode refuses a timestamp that does not increase: a repeated or earlier stamp
        # (a bag played again) is taken as one millisecond after the last.
        stamp_ms = int(stamp_ns) // 1_000_000
        if self._last_ms is not None:
            stamp_ms = max(stamp_ms, self._last_ms + 1)
        self._last_ms = stamp_ms
        image = self._mediapipe.Image(
            image_format=self._mediapipe.ImageFormat.SRGB,
            data=np.ascontiguousarray(image_bgr[..., ::-1]),
        )
        found = self._landmarker.detect_for_video(image, stamp_ms).pose_landmarks
        if not found:
            nobody = Detections.nobody(self.n_keypoints)
            self._tracker.update(nobody.points, nobody.confidence)  # every track misses a frame
            return nobody
        body = list(BLAZEPOSE_BODY)
        points, confidence = [], []
        for person in found:
            landmarks = np.array([[mark.x * width, mark.y * height] for mark in person])
            visibility = np.array([mark.visibility for mark in person])
            h36m, h36m_confidence = FROM_BLAZEPOSE.apply(landmarks, visibility)
            points.append(np.concatenate([h36m, landmarks[body]]))
            confidence.append(np.concatenate([h36m_confidence, visibility[body]]))
        keep = distinct_people(np.stack(points), np.stack(confidence))
        points, confidence = np.stack(points)[keep], np.stack(confidence)[keep]
        return Detections(points, confidence, self._tracker.update(points, confidence))

    def close(self) -> None:
        """Frees the landmarker."""
        self._landmarker.close()


@dataclass
class GroundTruthDetector:
    """Projects the true 3D joints (world frame) through the true camera, as a detector would
    report them: Gaussian pixel noise, joints outside the image dropped."""

    camera: Camera
    noise_px: float = 0.0
    seed: int = 0
    n_keypoints: int = len(H36M_JOINTS)

    def __post_init__(self):
        self._rng = np.random.default_rng(self.seed)

    def detect(self, image_bgr, stamp_ns, truth3d=None, truth_ids=None) -> Detections:
        """``truth3d`` (P, 17, 3) world joints projected through the camera, with the noise; ids
        ``truth_ids`` (P,) (0..P-1 when None). Joints outside the image are NaN, confidence 0,
        the others confidence 1."""
        if truth3d is None:
            raise ValueError("the ground_truth backend needs the bag's ground-truth 3D joints")
        truth3d = np.asarray(truth3d, dtype=float).reshape(-1, len(H36M_JOINTS), 3)
        people = len(truth3d)
        ids = np.arange(people) if truth_ids is None else np.asarray(truth_ids)
        if ids.shape != (people,):
            raise ValueError(f"{people} people in the ground truth but ids {ids.tolist()}")
        points = self.camera.project(truth3d)
        points = points + self._rng.normal(scale=self.noise_px, size=points.shape)
        height, width = image_bgr.shape[:2]
        inside = np.isfinite(points).all(-1)
        inside &= (points >= 0).all(-1) & (points[..., 0] < width) & (points[..., 1] < height)
        inside &= (self.camera.to_camera_frame(truth3d)[..., 2] > 0) & np.isfinite(truth3d).all(-1)
        return Detections(
            np.where(inside[..., None], points, np.nan), inside.astype(float), ids.astype(np.int64)
        )

    def close(self) -> None:
        """Nothing to free."""


@dataclass(frozen=True)
class DetectorSettings:
    """What a backend may need to serve one camera; each backend reads its own fields.

    Attributes:
        camera: the camera with its true pose (``ground_truth`` only).
        noise_px: Gaussian pixel noise of ``ground_truth``.
        seed: its noise seed.
        checkpoint: the 2D model file of ``torch``.
        device: where ``torch`` runs, 'cpu' or 'cuda[:N]'.
        max_people: the most people ``mediapipe`` looks for in an image (1: one person).
        tiles: ``mediapipe``: square windows along the long side the person detector also
            looks through (0: the whole frame only).
        detect_every: ``mediapipe``: frames between person detector runs while everybody is
            followed.
        landmark_passes: ``mediapipe``: landmark passes for a new detection (1 or 2).
        tracking_horizon: ``mediapipe``: frames a lost person is looked for where they were.
    """

    camera: Camera | None = None
    noise_px: float = 0.0
    seed: int = 0
    checkpoint: str = ""
    device: str = "cpu"
    max_people: int = BlazePoseSettings.max_people
    tiles: int = BlazePoseSettings.tiles
    detect_every: int = BlazePoseSettings.detect_every
    landmark_passes: int = BlazePoseSettings.passes
    tracking_horizon: int = BlazePoseSettings.tracking_horizon


@dataclass(frozen=True)
class Backend:
    """A 2D backend as the node, the CLI and the offline path see it.

    Attributes:
        name: the ``backend`` parameter's / ``--detector`` value.
        summary: one line for help texts.
        needs_truth: it projects the bag's ground truth through the true camera.
        needs_checkpoint: it needs ``DetectorSettings.checkpoint``.
    """

    name: str
    summary: str
    build: Callable[[DetectorSettings], PoseDetector]
    needs_truth: bool = False
    needs_checkpoint: bool = False


def _mediapipe(settings: DetectorSettings) -> PoseDetector:
    from .blazepose import MultiPersonBlazePose

    return MultiPersonBlazePose(
        BlazePoseSettings(
            max_people=settings.max_people,
            tiles=settings.tiles,
            detect_every=settings.detect_every,
            passes=settings.landmark_passes,
            tracking_horizon=settings.tracking_horizon,
        )
    )


def _mediapipe_tasks(settings: DetectorSettings) -> PoseDetector:
    return MediapipeDetector(settings.max_people)


def _ground_truth(settings: DetectorSettings) -> PoseDetector:
    if settings.camera is None:
        raise ValueError("the ground_truth backend needs the camera's true pose")
    return GroundTruthDetector(settings.camera, settings.noise_px, settings.seed)


def _torch(settings: DetectorSettings) -> PoseDetector:
    from ..models.teacher import TorchDetector  # torch is an optional extra

    return TorchDetector(settings.checkpoint, device=settings.device)


BACKENDS: dict[str, Backend] = {
    backend.name: backend
    for backend in (
        Backend("mediapipe", "BlazePose from the mediapipe wheel on LiteRT, every person "
                "(up to max_people), tiled detection and tracking", _mediapipe),
        Backend("mediapipe_tasks", "BlazePose through mediapipe's Tasks API (legacy: misses "
                "small people)", _mediapipe_tasks),
        Backend(
            "ground_truth",
            "the bag's true joints projected through the true camera (synthetic bags)",
            _ground_truth,
            needs_truth=True,
        ),
        Backend("torch", "a 2D pose checkpoint (ours or the MPII model)", _torch,
                needs_checkpoint=True),
    )
}  # fmt: skip


def backend_named(name: str) -> Backend:
    """The registered backend ``name``; ValueError listing the choices otherwise."""
    if name not in BACKENDS:
        raise ValueError(f"unknown detector backend '{name}'; choose one of {list(BACKENDS)}")
    return BACKENDS[name]


def make_detector(name: str, settings: DetectorSettings | None = None) -> PoseDetector:
    """One camera's detector of backend ``name``; ValueError naming what is missing."""
    backend = backend_named(name)
    settings = settings or DetectorSettings()
    if backend.needs_checkpoint and not settings.checkpoint:
        raise ValueError(
            f"the {name} backend needs a checkpoint file (parameter 'checkpoint', --checkpoint)"
        )
    return backend.build(settings)
