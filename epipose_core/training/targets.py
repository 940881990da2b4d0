"""Person crops and the normalised training targets, without torch.

The 3D pseudo-labels have no metric scale (self-calibration fixes it only through an assumed
stature), so the network is trained on targets that do not depend on it:

- x, y: the label projected into the crop, in crop pixels / crop side - 0.5 (what the image
  shows, so the 2D and 3D outputs share one volume, as in the paper);
- z: the depth relative to the root joint (the pelvis) in units of the crop's extent at the
  root's depth, (Z_j - Z_root) / (side_px * Z_root / f) (f: focal length in pixels).

Scaling every label by k scales Z_j, Z_root and the crop's extent by k, so the targets stay
the same. :func:`joints_from_targets` inverts them given a root depth (any value gives the pose
up to scale, which is what PMPJPE and NMPJPE compare).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..cameras.camera import Camera
from ..skeleton import MIN_KEYPOINT_CONFIDENCE, height_scale

__all__ = [
    "Crop",
    "crop_around",
    "crop_image",
    "joints_from_targets",
    "metric_root_depth",
    "targets_from_joints",
]

ROOT_JOINT = 0  # H36M pelvis
CROP_MARGIN = 1.3  # a crop's side over the extent of the person's keypoints


@dataclass(frozen=True)
class Crop:
    """A square crop: crop pixel = (image pixel - corner) * size / side.

    Attributes:
        corner: (2,) image pixel of the crop's top-left corner.
        side: the crop's side in image pixels.
        size: the crop's side in output pixels (the network's input size).
    """

    corner: np.ndarray
    side: float
    size: int

    def to_crop(self, pixels: np.ndarray) -> np.ndarray:
        """(*, 2) image pixels -> crop pixels."""
        return (np.asarray(pixels, dtype=float) - self.corner) * (self.size / self.side)

    def to_image(self, crop_pixels: np.ndarray) -> np.ndarray:
        """(*, 2) crop pixels -> image pixels."""
        return np.asarray(crop_pixels, dtype=float) * (self.side / self.size) + self.corner


def crop_around(
    points2d: np.ndarray,
    confidence: np.ndarray,
    size: int,
    margin: float = CROP_MARGIN,
    min_confidence: float = MIN_KEYPOINT_CONFIDENCE,
) -> Crop | None:
    """The square crop around one person's (K, 2) keypoints, ``margin`` times their extent;
    None when fewer than 2 keypoints are usable."""
    usable = np.isfinite(points2d).all(-1) & (confidence >= min_confidence)
    if usable.sum() < 2:
        return None
    low, high = points2d[usable].min(0), points2d[usable].max(0)
    side = float(max(high - low) * margin)
    if side <= 1:
        return None
    centre = (low + high) / 2
    return Crop(centre - side / 2, side, size)


def crop_image(image: np.ndarray, crop: Crop) -> np.ndarray:
    """(size, size, 3) crop of an (H, W, 3) image; outside the image is black."""
    scale = crop.size / crop.side
    affine = np.array([[scale, 0, -crop.corner[0] * scale], [0, scale, -crop.corner[1] * scale]])
    return cv2.warpAffine(
        image,
        affine,
        (crop.size, crop.size),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
    )


def targets_from_joints(joints_camera: np.ndarray, camera: Camera, crop: Crop) -> np.ndarray:
    """(J, 3) normalised targets from (J, 3) joints in the camera's frame (any scale)."""
    joints_camera = np.asarray(joints_camera, dtype=float)
    root_depth = joints_camera[ROOT_JOINT, 2]
    if not np.isfinite(root_depth) or root_depth <= 0:
        raise ValueError(f"the root joint must be in front of the camera, got z = {root_depth}")
    pixels = camera.with_pose(np.eye(3), np.zeros(3)).project(joints_camera)
    xy = crop.to_crop(pixels) / crop.size - 0.5
    extent = crop.side * root_depth / camera.focal_length
    z = (joints_camera[:, 2] - root_depth) / extent
    return np.column_stack([xy, z])


def joints_from_targets(
    targets: np.ndarray, camera: Camera, crop: Crop, root_depth: float = 1.0
) -> np.ndarray:
    """(J, 3) joints in the camera's frame from (J, 3) targets, with the root at
    ``root_depth`` (the scale the targets cannot know). Lens distortion is ignored here: the
    crop is small enough that it barely bends a pose."""
    targets = np.asarray(targets, dtype=float)
    pixels = crop.to_image((targets[:, :2] + 0.5) * crop.size)
    extent = crop.side * root_depth / camera.focal_length
    depth = root_depth + targets[:, 2] * extent
    rays = np.column_stack([pixels, np.ones(len(pixels))]) @ np.linalg.inv(camera.K).T
    return rays * depth[:, None]


def metric_root_depth(
    targets: np.ndarray, camera: Camera, crop: Crop, person_height: float
) -> float:
    """The root depth at which a pose from :func:`joints_from_targets` has the limb lengths of
    a person of ``person_height`` metres (average proportions, Winter 2009), kept within a
    factor of 3 of the depth the crop's size alone implies: a skeleton squeezed into a speck of
    the crop (an untrained model) would otherwise be put kilometres away."""
    unit_pose = joints_from_targets(targets, camera, crop, root_depth=1.0)
    depth = height_scale(unit_pose, person_height)
    # crops are CROP_MARGIN x the person's extent, which is about their height
    from_crop = CROP_MARGIN * person_height * camera.focal_length / crop.side
    if not np.isfinite(depth):
        return from_crop
    return float(np.clip(depth, from_crop / 3, from_crop * 3))
