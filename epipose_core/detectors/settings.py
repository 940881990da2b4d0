"""The detector node's settings (its ROS parameters, one field each)."""

from __future__ import annotations

from dataclasses import dataclass

from ..cameras.camera import Camera
from ..settings import setting
from .backends import BACKENDS, DetectorSettings, backend_named
from .blazepose.people import BlazePoseSettings

__all__ = ["DetectorNodeSettings"]


@dataclass(frozen=True)
class DetectorNodeSettings:
    """What the detector node is told (``config/epipose.yaml``, detector)."""

    cameras: list = setting([], "camera names: topic namespaces <cam>/...")
    backend: str = setting("mediapipe", f"2D pose backend: {list(BACKENDS)}")
    queue_size: int = setting(2, "images waiting per camera", minimum=1)
    noise_px: float = setting(0.0, "ground_truth: pixel noise", minimum=0.0)
    seed: int = setting(0, "ground_truth: noise seed")
    checkpoint: str = setting("", "torch: the 2D model's checkpoint")
    max_people: int = setting(
        BlazePoseSettings.max_people,
        "mediapipe: the most people looked for in an image",
        minimum=1,
    )
    tiles: int = setting(
        BlazePoseSettings.tiles, "mediapipe: detector tiles along the long side", minimum=0
    )
    detect_every: int = setting(
        BlazePoseSettings.detect_every,
        "mediapipe: frames between detector runs while everybody is followed",
        minimum=1,
    )
    landmark_passes: int = setting(
        BlazePoseSettings.passes,
        "mediapipe: landmark passes for a new person",
        minimum=1,
        maximum=2,
    )
    tracking_horizon: int = setting(
        BlazePoseSettings.tracking_horizon,
        "mediapipe: frames a lost person is looked for",
        minimum=0,
    )

    def __post_init__(self):
        if not self.cameras:
            raise ValueError("parameter 'cameras' is empty: name the cameras, e.g. [cam0, cam1]")
        if backend_named(self.backend).needs_checkpoint and not self.checkpoint:
            raise ValueError(
                f"backend '{self.backend}' needs parameter 'checkpoint' (a 2D model file)"
            )

    def for_camera(self, index: int, camera: Camera | None, device: str) -> DetectorSettings:
        """What the backend serving camera ``index`` of ``cameras`` needs (``camera``: its
        true pose, for ``ground_truth``, whose noise seed differs per camera)."""
        return DetectorSettings(
            camera=camera,
            noise_px=self.noise_px,
            seed=self.seed + index,
            checkpoint=self.checkpoint,
            device=device,
            max_people=self.max_people,
            tiles=self.tiles,
            detect_every=self.detect_every,
            landmark_passes=self.landmark_passes,
            tracking_horizon=self.tracking_horizon,
        )
