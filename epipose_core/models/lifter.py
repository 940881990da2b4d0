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

from ..skeleton import MIN_KEYPOINT_CONFIDENCE
from ..training.targets import CROP_MARGIN

__all__ = ["KeypointLifter", "LifterConfig", "lifter_inputs"]

MIN_CONFIDENCE = MIN_KEYPOINT_CONFIDENCE  # as crop_around: below it a keypoint is missing


@dataclass(frozen=True)
class LifterConfig:
    """What builds a lifter; stored in its checkpoints.

    Attributes:
        n_joints: J, in and out (H36M's 17).
        hidden: width of the linear layers.
        blocks: residual blocks.
        dropout: dropout probability in training. 0 by default (none): the virtual views already
            vary every pair, and without it the lifter held out from Pose2Sim's cam03 was at
            37.8 mm instead of 42.5 (28000 steps, consistent reference); Martinez et al. used 0.5.
        upright: turn each input in the image so that the person stands upright (hips below
            shoulders) before the network sees it, and the output back: a camera's roll about
            its optical axis then changes nothing.
    """

    n_joints: int = 17
    hidden: int = 512
    blocks: int = 2
    dropout: float = 0.0
    upright: bool = True

    def __post_init__(self):
        if self.n_joints < 1 or self.hidden < 1 or self.blocks < 0:
            raise ValueError(
                f"need n_joints, hidden >= 1 and blocks >= 0, got {self.n_joints}, "
                f"{self.hidden}, {self.blocks}"
            )
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    def to_dict(self) -> dict:
        """The fields by name, as checkpoints and exported files store them."""
        return asdict(self)


def _dropout(probability: float) -> nn.Module:
    # none at all when 0: nn.Dropout(0) still draws its mask in training
    return nn.Dropout(probability) if probability > 0 else nn.Identity()


def _layer(width: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(width, width), nn.BatchNorm1d(width), nn.ReLU(inplace=True), _dropout(dropout)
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
            _dropout(config.dropout),
        )
        self.blocks = nn.Sequential(
            *[_ResidualBlock(width, config.dropout) for _ in range(config.blocks)]
        )
        self.head = nn.Linear(width, joints * 3)
        # The trainer sets it on a CPU that multiplies bfloat16 natively
        # (models.devices.multiplies_bfloat16): in training the hidden layers then run in
        # bfloat16, a step 10-25 % faster on a Zen 4 core. The geometry, the head and
        # inference stay in float32.
        self.bfloat16_hidden = False

    def forward(self, keypoints: torch.Tensor, confidence: torch.Tensor) -> torch.Tensor:
        """(N, J, 2) keypoints and (N, J) confidences as :func:`lifter_inputs` makes them ->
        (N, J, 3) targets (see the module's text); with ``upright`` each pose is turned upright
        first and its x, y turned back after."""
        if not self.config.upright:
            return self._lift(keypoints, confidence)
        seen = confidence > 0
        turn = _upright_turn(keypoints, seen)
        turned = torch.einsum("nij,nkj->nki", turn, keypoints)
        centre, side = _crop_of(turned, seen)
        inputs = torch.where(seen[..., None], (turned - centre[:, None]) / side[:, None, None], 0)
        lifted = self._lift(inputs, confidence)
        xy = lifted[..., :2] * side[:, None, None] + centre[:, None]
        xy = torch.einsum("nji,nkj->nki", turn, xy)  # turned back: the transpose
        return torch.cat([xy, lifted[..., 2:] * side[:, None, None]], dim=-1)

    def _lift(self, keypoints: torch.Tensor, confidence: torch.Tensor) -> torch.Tensor:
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
        low_precision = self.training and self.bfloat16_hidden
        with torch.autocast(inputs.device.type, torch.bfloat16, enabled=low_precision):
            features = self.blocks(self.stem(inputs))
        offsets = self.head(features.float()).view(-1, self.config.n_joints, 3)
        # x, y start from the keypoint itself: the network learns the depth and corrections
        seen = (confidence > 0).to(keypoints.dtype)[..., None]
        base = torch.cat([keypoints * seen, torch.zeros_like(keypoints[..., :1])], dim=-1)
        return base + offsets


# H36M joints whose 2D direction says which way is up in the image
_HIPS, _SHOULDERS, _PELVIS, _THORAX = (1, 4), (11, 14), 0, 8


def _upright_turn(keypoints: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
    """(N, 2, 2) rotations that turn the hips-to-shoulders direction of (N, J, 2) keypoints
    (else pelvis-to-thorax) to image up (0, -1); the identity where neither is seen."""

    def middle(indices) -> tuple[torch.Tensor, torch.Tensor]:
        indices = list(indices)
        return keypoints[:, indices].mean(1), seen[:, indices].all(1)

    hips, hips_seen = middle(_HIPS)
    shoulders, shoulders_seen = middle(_SHOULDERS)
    pelvis, pelvis_seen = middle([_PELVIS])
    thorax, thorax_seen = middle([_THORAX])
    both = hips_seen & shoulders_seen
    up = torch.where(both[:, None], shoulders - hips, thorax - pelvis)
    usable = both | (pelvis_seen & thorax_seen)
    length = up.norm(dim=-1)
    usable &= length > 1e-6
    cos = torch.where(usable, -up[:, 1] / length.clamp_min(1e-6), torch.ones_like(length))
    sin = torch.where(usable, -up[:, 0] / length.clamp_min(1e-6), torch.zeros_like(length))
    return torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], dim=1)


def _crop_of(points: torch.Tensor, seen: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 2) centres and (N,) sides of the crops ``crop_around`` makes of (N, J, 2) points
    (in any unit): the seen points' extent x CROP_MARGIN, at least a tiny side."""
    inf = torch.tensor(float("inf"), dtype=points.dtype, device=points.device)
    low = torch.where(seen[..., None], points, inf).amin(1)
    high = torch.where(seen[..., None], points, -inf).amax(1)
    some = seen.any(1)
    low = torch.where(some[:, None], low, torch.zeros_like(low))
    high = torch.where(some[:, None], high, torch.zeros_like(high))
    side = ((high - low).amax(-1) * CROP_MARGIN).clamp_min(1e-6)
    return (low + high) / 2, torch.where(some, side, torch.ones_like(side))


def lifter_inputs(
    keypoints: np.ndarray, confidence: np.ndarray, crop_size: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(*, J, 2) keypoints in crop pixels and (*, J) confidences -> the lifter's float32
    inputs: crop pixel / size - 0.5 and the confidence, both 0 where a keypoint is missing
    (NaN or below ``MIN_CONFIDENCE``). ``crop_size``: one size or one per pose, (*, 1, 1)."""
    keypoints = np.asarray(keypoints, dtype=float)
    confidence = np.nan_to_num(np.asarray(confidence, dtype=float))
    seen = np.isfinite(keypoints).all(-1) & (confidence >= MIN_CONFIDENCE)
    normalised = np.where(seen[..., None], keypoints / crop_size - 0.5, 0.0)
    return normalised.astype(np.float32), np.where(seen, confidence, 0.0).astype(np.float32)
