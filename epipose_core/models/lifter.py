"""The keypoint lifter: a second monocular model kind that turns one camera's 2D pose into 3D.

A fully connected residual network in the manner of Martinez et al., "A simple yet effective
baseline for 3d human pose estimation" (ICCV 2017): a linear layer to ``hidden`` units, then
``blocks`` residual blocks of two (linear, batch norm, ReLU, dropout) layers, then a linear
layer to J x 3. It needs no image, only the detector's keypoints, so it runs in a fraction of a
millisecond on a CPU.

Input and output share the image network's normalisation (``epipose_core.training.targets``):
the keypoints are given in the person crop that ``crop_around`` makes of them, as crop pixel /
crop side - 0.5, with their confidence (0 for a missing keypoint, whose coordinates are 0);
the output is the same (J, 3) targets as the image network's: x, y in that crop, z the depth
relative to the pelvis in units of the crop's extent. So both kinds are turned into metres by
the same ``joints_from_targets`` and ``metric_root_depth``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

__all__ = ["KeypointLifter", "LifterConfig", "lifter_inputs"]

MIN_CONFIDENCE = 0.3  # as crop_around: keypoints below it are treated as missing


@dataclass(frozen=True)
class LifterConfig:
    """What builds a lifter; stored in its checkpoints.

    Attributes:
        n_joints: J, in and out (H36M's 17).
        hidden: width of the linear layers.
        blocks: residual blocks.
        dropout: dropout probability in training.
    """

    n_joints: int = 17
    hidden: int = 512
    blocks: int = 2
    dropout: float = 0.25

    def __post_init__(self):
        if self.n_joints < 1 or self.hidden < 1 or self.blocks < 0:
            raise ValueError(
                f"need n_joints, hidden >= 1 and blocks >= 0, got {self.n_joints}, "
                f"{self.hidden}, {self.blocks}"
            )
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    def to_dict(self) -> dict:
        return asdict(self)


def _layer(width: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(width, width), nn.BatchNorm1d(width), nn.ReLU(inplace=True), nn.Dropout(dropout)
    )


class _ResidualBlock(nn.Module):
    def __init__(self, width: int, dropout: float):
        super().__init__()
        self.layers = nn.Sequential(_layer(width, dropout), _layer(width, dropout))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return features + self.layers(features)


class KeypointLifter(nn.Module):
    """(N, J, 2) normalised keypoints and (N, J) confidences -> (N, J, 3) targets."""

    kind = "lifter"

    def __init__(self, config: LifterConfig):
        super().__init__()
        self.config = config
        joints, width = config.n_joints, config.hidden
        self.stem = nn.Sequential(
            nn.Linear(joints * 3, width),
            nn.BatchNorm1d(width),
            nn.ReLU(inplace=True),
            nn.Dropout(config.dropout),
        )
        self.blocks = nn.Sequential(
            *[_ResidualBlock(width, config.dropout) for _ in range(config.blocks)]
        )
        self.head = nn.Linear(width, joints * 3)

    def forward(self, keypoints: torch.Tensor, confidence: torch.Tensor) -> torch.Tensor:
        if (
            keypoints.shape[1:] != (self.config.n_joints, 2)
            or confidence.shape != (keypoints.shape[:2])
        ):
            raise ValueError(
                f"expected (N, {self.config.n_joints}, 2) keypoints and (N, "
                f"{self.config.n_joints}) confidences, got {tuple(keypoints.shape)} and "
                f"{tuple(confidence.shape)}"
            )
        inputs = torch.cat([keypoints, confidence[..., None]], dim=-1).flatten(1)
        offsets = self.head(self.blocks(self.stem(inputs))).view(-1, self.config.n_joints, 3)
        # x, y start from the keypoint itself: the network learns the depth and corrections
        seen = (confidence > 0).to(keypoints.dtype)[..., None]
        base = torch.cat([keypoints * seen, torch.zeros_like(keypoints[..., :1])], dim=-1)
        return base + offsets


def lifter_inputs(
    keypoints: np.ndarray, confidence: np.ndarray, crop_size: float
) -> tuple[np.ndarray, np.ndarray]:
    """(*, J, 2) keypoints in crop pixels and (*, J) confidences -> the lifter's float32
    inputs: crop pixel / size - 0.5 and the confidence, both 0 where a keypoint is missing
    (NaN or below ``MIN_CONFIDENCE``)."""
    keypoints = np.asarray(keypoints, dtype=float)
    confidence = np.nan_to_num(np.asarray(confidence, dtype=float))
    seen = np.isfinite(keypoints).all(-1) & (confidence >= MIN_CONFIDENCE)
    normalised = np.where(seen[..., None], keypoints / crop_size - 0.5, 0.0)
    return normalised.astype(np.float32), np.where(seen, confidence, 0.0).astype(np.float32)
