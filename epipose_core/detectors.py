"""Frozen 2D pose backends behind one interface, without ROS.

Every backend turns one camera's image into (P, K, 2) pixels and (P, K) confidences, P people
and K keypoints: the 17 H36M joints first, then the backend's own extra keypoints. A backend
instance serves one camera, because video backends track the person from frame to frame.

- ``mediapipe``: BlazePose (pose_landmark_full, bundled in mediapipe==0.10.14), one person;
  K = 17 + 22 (BlazePose landmarks 11-32, shoulders to toes, hands included; the face landmarks
  are left out because BlazePose places them even on a person seen from behind).
- ``ground_truth``: projects known 3D joints through the true camera, with optional noise
  (synthetic bags carry both); K = 17.
- ``torch``: a 2D pose checkpoint, ours or the authors' MPII model (``epipose_core.models.
  teacher``; needs the ``learn`` extra); K = 17, + 16 MPII joints for an MPII model.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .camera import Camera
from .skeleton import FROM_BLAZEPOSE, H36M_JOINTS

__all__ = [
    "BACKENDS",
    "BLAZEPOSE_BODY",
    "Backend",
    "DetectorSettings",
    "GroundTruthDetector",
    "MediapipeDetector",
    "PoseDetector",
    "backend_named",
    "make_detector",
]

BLAZEPOSE_BODY = tuple(range(11, 33))


class PoseDetector(Protocol):
    n_keypoints: int

    def detect(
        self, image_bgr: np.ndarray, stamp_ns: int, truth3d: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(P, K, 2) pixels and (P, K) confidences for one (H, W, 3) uint8 BGR image."""


class MediapipeDetector:
    """BlazePose through mediapipe's legacy ``solutions.pose`` API, in video mode."""

    n_keypoints = len(H36M_JOINTS) + len(BLAZEPOSE_BODY)

    def __init__(self, min_detection_confidence: float = 0.5):
        try:
            import mediapipe
        except ImportError as error:
            raise RuntimeError(
                "the mediapipe backend needs mediapipe==0.10.14: pip install -e '.[mediapipe]'"
            ) from error
        # model_complexity=1 is pose_landmark_full, the model the wheel ships (2 would download).
        self._estimator = mediapipe.solutions.pose.Pose(
            static_image_mode=False,
            model_complexity=1,
            min_detection_confidence=min_detection_confidence,
        )

    def detect(self, image_bgr, stamp_ns, truth3d=None):
        height, width = image_bgr.shape[:2]
        found = self._estimator.process(np.ascontiguousarray(image_bgr[..., ::-1])).pose_landmarks
        if found is None:
            return np.zeros((0, self.n_keypoints, 2)), np.zeros((0, self.n_keypoints))
        landmarks = np.array([[mark.x * width, mark.y * height] for mark in found.landmark])
        visibility = np.array([mark.visibility for mark in found.landmark])
        h36m, h36m_confidence = FROM_BLAZEPOSE.apply(landmarks, visibility)
        body = list(BLAZEPOSE_BODY)
        points = np.concatenate([h36m, landmarks[body]])[None]
        confidence = np.concatenate([h36m_confidence, visibility[body]])[None]
        return points, confidence

    def close(self) -> None:
        self._estimator.close()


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

    def detect(self, image_bgr, stamp_ns, truth3d=None):
        if truth3d is None:
            raise ValueError("the ground_truth backend needs the bag's ground-truth 3D joints")
        truth3d = np.asarray(truth3d, dtype=float).reshape(-1, len(H36M_JOINTS), 3)
        points = self.camera.project(truth3d)
        points = points + self._rng.normal(scale=self.noise_px, size=points.shape)
        height, width = image_bgr.shape[:2]
        inside = np.isfinite(points).all(-1)
        inside &= (points >= 0).all(-1) & (points[..., 0] < width) & (points[..., 1] < height)
        inside &= (self.camera.to_camera_frame(truth3d)[..., 2] > 0) & np.isfinite(truth3d).all(-1)
        return np.where(inside[..., None], points, np.nan), inside.astype(float)

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class DetectorSettings:
    """What a backend may need to serve one camera; each backend reads its own fields.

    Attributes:
        camera: the camera with its true pose (``ground_truth`` only).
        noise_px: Gaussian pixel noise of ``ground_truth``.
        seed: its noise seed.
        checkpoint: the 2D model file of ``torch``.
        device: where ``torch`` runs, 'cpu' or 'cuda[:N]'.
    """

    camera: Camera | None = None
    noise_px: float = 0.0
    seed: int = 0
    checkpoint: str = ""
    device: str = "cpu"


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
    return MediapipeDetector()


def _ground_truth(settings: DetectorSettings) -> PoseDetector:
    if settings.camera is None:
        raise ValueError("the ground_truth backend needs the camera's true pose")
    return GroundTruthDetector(settings.camera, settings.noise_px, settings.seed)


def _torch(settings: DetectorSettings) -> PoseDetector:
    from .models.teacher import TorchDetector  # torch is an optional extra

    return TorchDetector(settings.checkpoint, device=settings.device)


BACKENDS: dict[str, Backend] = {
    backend.name: backend
    for backend in (
        Backend("mediapipe", "BlazePose from the mediapipe wheel, one person", _mediapipe),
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
