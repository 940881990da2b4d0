"""One training sample from one camera's 2D pose and its 3D pseudo-label, shared by
``epipose label`` (the offline cache) and the trainer node (the online store).

Real detections leave holes: a joint the reprojection gate rejected is NaN in the label. Such a
joint gets target 0 and weight 0, so it adds nothing to the loss and no NaN to the gradients.
A label without a pelvis in front of the camera cannot be normalised (the targets' depth unit
is the pelvis' depth), so it gives no sample; neither does a 2D pose with too few keypoints for
a crop. Both raise :class:`SampleSkippedError` with a short ``reason`` the callers count by.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..cameras.camera import Camera
from .targets import ROOT_JOINT, Crop, crop_around, targets_from_joints

__all__ = ["SKIP_REASONS", "Sample", "SampleSkippedError", "build_sample"]

SKIP_REASONS = ("no_crop", "no_pelvis")


class SampleSkippedError(ValueError):
    """No sample from this pose; ``reason`` is one of :data:`SKIP_REASONS`."""

    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason = reason


@dataclass(frozen=True)
class Sample:
    """A person crop's training sample.

    Attributes:
        crop: where the crop lies in the image.
        targets: (J, 3) normalised targets (see ``targets``), 0 where the label has no joint.
        weights: (J,) the label's confidence, 0 where it has no finite joint.
        keypoints: (J, 2) the 2D pose in crop pixels (NaN where not detected).
        keypoint_confidence: (J,) the detector's confidence, 0 where not detected.
        joints_camera: (J, 3) the label in the camera's frame (NaN where missing).
    """

    crop: Crop
    targets: np.ndarray
    weights: np.ndarray
    keypoints: np.ndarray
    keypoint_confidence: np.ndarray
    joints_camera: np.ndarray


def build_sample(
    keypoints: np.ndarray,
    keypoint_confidence: np.ndarray,
    joints_camera: np.ndarray,
    label_confidence: np.ndarray,
    camera: Camera,
    size: int,
) -> Sample:
    """The sample of one person in one camera.

    Args:
        keypoints: (J, 2) detected pixels of the label's joints (H36M order), NaN if missing.
        keypoint_confidence: (J,) detector confidences.
        joints_camera: (J, 3) the pseudo-label in this camera's optical frame, any scale.
        label_confidence: (J,) the label's per-joint confidence.
        camera: the camera (intrinsics; its pose is not used).
        size: the crop's side in output pixels.

    Raises:
        SampleSkippedError: 'no_crop' (fewer than two usable keypoints) or 'no_pelvis'.
    """
    keypoints = np.asarray(keypoints, dtype=float)
    keypoint_confidence = np.nan_to_num(np.asarray(keypoint_confidence, dtype=float))
    joints_camera = np.asarray(joints_camera, dtype=float)
    label_confidence = np.nan_to_num(np.asarray(label_confidence, dtype=float))
    if joints_camera.shape != (len(keypoints), 3) or label_confidence.shape != (len(keypoints),):
        raise ValueError(
            f"a label must be ({len(keypoints)}, 3) with ({len(keypoints)},) confidences, got "
            f"{joints_camera.shape} and {label_confidence.shape}"
        )
    root = joints_camera[ROOT_JOINT]
    if not (np.isfinite(root).all() and root[2] > 0):
        raise SampleSkippedError("no_pelvis", f"no pelvis in front of the camera: {root}")
    crop = crop_around(keypoints, keypoint_confidence, size)
    if crop is None:
        raise SampleSkippedError("no_crop", "fewer than two usable keypoints for a person crop")
    with np.errstate(invalid="ignore"):
        targets = targets_from_joints(joints_camera, camera, crop)
    finite = np.isfinite(targets).all(-1) & (label_confidence > 0)
    return Sample(
        crop=crop,
        targets=np.where(finite[:, None], targets, 0.0),
        weights=np.where(finite, label_confidence, 0.0),
        keypoints=crop.to_crop(keypoints),
        keypoint_confidence=keypoint_confidence,
        joints_camera=joints_camera,
    )
