"""The inference node's settings (its ROS parameters, one field each)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import PurePath

from ..settings import setting

__all__ = ["INFERENCE_BACKENDS", "InferenceSettings"]

INFERENCE_BACKENDS = ("torch", "onnxruntime")


@dataclass(frozen=True)
class InferenceSettings:
    """What the inference node is told (``config/epipose.yaml``, inference)."""

    camera: str = setting("cam0", "the camera's name (topic namespace)")
    checkpoint: str = setting(
        "", "the model's file: a checkpoint (backend torch) or an .onnx (onnxruntime)"
    )
    backend: str = setting(
        "torch", "what runs the model: torch or onnxruntime", choices=INFERENCE_BACKENDS
    )
    person_height: float = setting(1.7, "metres; sets the scale", minimum=0.5, maximum=2.5)
    refinement: str = setting("", "a refinement unit file (epipose refine); empty: none")
    reload_period_s: float = setting(1.0, "how often to look for a newer model", minimum=0.05)
    input_wait_s: float = setting(
        0.2,
        "how long an image waits for its pose2d and the camera_info before it gives no skeleton "
        "(a live rig: short; a lockstep replay, where nothing else comes meanwhile: long)",
        minimum=0.0,
    )
    left_right_continuity: bool = setting(
        True,
        "undo a sudden left/right swap of a person's 2D pose from one frame to the next "
        "(the detector reading them as turned away) before the lifter sees it",
    )
    smoothing: bool = setting(
        False,
        "smooth each person's joints over time (One Euro filter, the smoothing_* parameters); "
        "epipose live turns it on",
    )

    def __post_init__(self):
        if not PurePath(self.checkpoint).name:
            raise ValueError("parameter 'checkpoint' is empty: give the model's file")
