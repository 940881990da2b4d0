"""The trainer node's settings (its ROS parameters, one field each)."""

from __future__ import annotations

from dataclasses import dataclass

from ..models import KINDS, ModelConfig
from ..settings import setting
from ..skeleton import H36M_JOINTS

__all__ = ["RUNTIME_SETTINGS", "TrainerSettings"]

# The fields a running trainer takes new values of (the rest are read-only parameters).
RUNTIME_SETTINGS = ("training_enabled", "max_steps", "min_samples")


@dataclass(frozen=True)
class TrainerSettings:
    """What the trainer node is told (``config/epipose.yaml``, trainer)."""

    cameras: list = setting([], "camera names (topic namespaces)")
    dataset_dir: str = setting("epipose_dataset", "the on-disk sample store")
    run_dir: str = setting("epipose_run", "checkpoints go here (last.pt)")
    input_size: int = setting(128, "crop side in pixels", minimum=32)
    backbone: int = setting(18, "ResNet depth", choices=(18, 34, 50))
    depth_bins: int = setting(64, "depth resolution", minimum=2)
    min_samples: int = setting(64, "samples before training starts", minimum=1, writable=True)
    checkpoint_period_s: float = setting(60.0, "seconds between checkpoints", minimum=0.1)
    batch_size: int = setting(32, "images per step (image model)", minimum=1)
    model_kind: str = setting(
        "lifter", "'lifter' (2D keypoints to 3D) or 'image' (crops)", choices=tuple(KINDS)
    )
    max_steps: int = setting(
        0, "stop training after this many steps (0: never)", minimum=0, writable=True
    )
    # Labels come after calibration, so a bag's early images wait for theirs this long.
    pairing_window: int = setting(90, "stamps kept per camera while waiting", minimum=1)
    init_checkpoint: str = setting(
        "",
        "image model: weights to start from when run_dir has none (e.g. trained on synthetic "
        "bags); empty: random",
    )
    training_enabled: bool = setting(
        True, "false collects samples without training", writable=True
    )

    def __post_init__(self):
        if not self.cameras:
            raise ValueError("parameter 'cameras' is empty: name the cameras to learn from")

    def model_config(self) -> ModelConfig:
        """The image network these settings describe (17 H36M joints)."""
        return ModelConfig(
            backbone=self.backbone,
            n_joints=len(H36M_JOINTS),
            depth_bins=self.depth_bins,
            input_size=self.input_size,
        )
