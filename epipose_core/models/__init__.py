"""The monocular 3D pose network and its checkpoints (needs the ``learn`` extra: torch)."""

from .checkpoints import (
    KINDS,
    CheckpointError,
    MonocularModel,
    config_from_state_dict,
    load_checkpoint,
    non_finite_tensors,
    read_checkpoint,
    save_checkpoint,
)
from .integral import (
    BACKBONES,
    IntegralPoseNet,
    ModelConfig,
    joint_probability,
    normalise_image,
    soft_argmax,
)
from .lifter import KeypointLifter, LifterConfig, lifter_inputs

__all__ = [
    "BACKBONES",
    "KINDS",
    "CheckpointError",
    "KeypointLifter",
    "LifterConfig",
    "MonocularModel",
    "IntegralPoseNet",
    "ModelConfig",
    "config_from_state_dict",
    "joint_probability",
    "lifter_inputs",
    "load_checkpoint",
    "non_finite_tensors",
    "normalise_image",
    "read_checkpoint",
    "save_checkpoint",
    "soft_argmax",
]
