"""A 2D pose model (ours or the authors' MPII one) as a frozen detector backend.

The model sees the whole image, letterboxed into its square input (padding keeps the aspect
ratio, so the pixel mapping back is exact) and normalised with the ImageNet mean and standard
deviation, as torchvision backbones are trained. A joint's confidence is the share of its 2D
probability mass within one heatmap cell of its expected position: a sharp peak gives ~1, a
model unsure where the joint is gives a small value. The model reports one person in every
image and cannot tell two apart, so its one row always has track id 0.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from ..detectors.backends import Detections
from ..skeleton import FROM_MPII, H36M_JOINTS
from .checkpoints import load_checkpoint
from .integral import IntegralPoseNet, expected_coordinates, joint_probability, normalise_image

__all__ = ["TorchDetector", "letterbox", "unletterbox"]


def letterbox(image_bgr: np.ndarray, size: int) -> tuple[np.ndarray, float, np.ndarray]:
    """(size, size, 3) uint8 BGR image (black padding), the scale and the (2,) offset that map
    original pixels p to input pixels p * scale + offset."""
    height, width = image_bgr.shape[:2]
    scale = size / max(height, width)
    resized = cv2.resize(
        image_bgr, (round(width * scale), round(height * scale)), interpolation=cv2.INTER_AREA
    )
    offset = np.array([(size - resized.shape[1]) / 2, (size - resized.shape[0]) / 2])
    canvas = np.zeros((size, size, 3), np.uint8)
    top, left = int(offset[1]), int(offset[0])
    canvas[top : top + resized.shape[0], left : left + resized.shape[1]] = resized
    return canvas, scale, np.array([left, top], dtype=float)


def unletterbox(points: np.ndarray, scale: float, offset: np.ndarray) -> np.ndarray:
    """Input pixels (*, 2) back to the original image's pixels."""
    return (points - offset) / scale


class TorchDetector:
    """A checkpoint's 2D output as one person's keypoints: 17 H36M joints, then (for an MPII
    model) its 16 MPII joints as the backend's own keypoints."""

    def __init__(self, checkpoint: str | Path, device: str = "cpu"):
        self.device = torch.device(device)
        model = load_checkpoint(checkpoint, map_location=self.device)
        if not isinstance(model, IntegralPoseNet):
            raise ValueError(
                f"{checkpoint}: a {model.kind} model; the torch backend needs an image model"
            )
        self.model = model
        config = model.config
        self.mpii = config.joint_order == "mpii"
        if not self.mpii and config.n_joints != len(H36M_JOINTS):
            raise ValueError(
                f"{checkpoint}: {config.n_joints} joints in '{config.joint_order}' order; the "
                "torch backend needs 17 H36M joints or 16 MPII joints"
            )
        self.n_keypoints = len(H36M_JOINTS) + (config.n_joints if self.mpii else 0)

    @torch.no_grad()
    def detect(self, image_bgr, stamp_ns, truth3d=None, truth_ids=None) -> Detections:
        """The one person of a (H, W, 3) uint8 BGR image: 17 H36M joints in its pixels (an MPII
        model's converted, then its 16 MPII joints), each joint's confidence the heatmap's mass
        within one cell of it; ``stamp_ns``, ``truth3d`` and ``truth_ids`` are not used."""
        size = self.model.config.input_size
        pixels, scale, offset = letterbox(image_bgr, size)
        volume = self.model.volume(normalise_image(pixels)[None].to(self.device))
        config = self.model.config
        probability = joint_probability(volume, config.n_joints, config.depth_bins)
        height, width = volume.shape[-2:]
        normalised = expected_coordinates(probability)[0, :, :2].cpu().numpy().astype(float)
        x, y = ((normalised + 0.5) * [width, height]).T  # in heatmap cells
        heatmap = probability.sum(2)[0].cpu().numpy()
        ys, xs = np.arange(height), np.arange(width)
        near = (np.abs(xs[None, None, :] - x[:, None, None]) <= 1) & (
            np.abs(ys[None, :, None] - y[:, None, None]) <= 1
        )
        confidence = (heatmap * near).sum((1, 2))
        # heatmap cell centres -> input pixels -> original pixels
        cells = np.stack([(x + 0.5) * size / width, (y + 0.5) * size / height], -1)
        points = unletterbox(cells, scale, offset)
        only_person = np.zeros(1, np.int64)
        if not self.mpii:
            return Detections(points[None], confidence[None], only_person)
        h36m, h36m_confidence = FROM_MPII.apply(points, confidence)
        return Detections(
            np.concatenate([h36m, points])[None],
            np.concatenate([h36m_confidence, confidence])[None],
            only_person,
        )

    def close(self) -> None:
        """Nothing to free: the model goes with the detector."""
