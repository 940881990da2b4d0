"""Which 2D pose of a camera's frame is which labelled person, by geometry alone.

A camera's pseudo-labels and its detections list the people of a frame each in its own order
and with its own ids (rig-wide ids, track ids), and either may miss someone the other has. A
trainer pairs them by projecting every label into the camera and solving the assignment of
least mean pixel distance; a pair further apart than ``gate`` times the labelled person's
size in the image is no pair.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..cameras.camera import Camera
from ..shapes import check_shape
from ..skeleton import MIN_KEYPOINT_CONFIDENCE

__all__ = ["MATCH_GATE", "match_labels_to_poses", "pose_distances"]

MATCH_GATE = 0.25  # of the person's 2D size: people side by side are about 0.3 apart
_MIN_SHARED_JOINTS = 2


def pose_distances(
    projected: np.ndarray, keypoints: np.ndarray, keypoint_confidence: np.ndarray
) -> np.ndarray:
    """(L, P) mean pixel distance of each projected label to each 2D pose over the joints both
    have, inf where they share fewer than two.

    Args:
        projected: (L, J, 2) labelled joints in pixels, NaN where missing.
        keypoints: (P, J, 2) detected keypoints in pixels, NaN where missing.
        keypoint_confidence: (P, J) their confidences.
    """
    check_shape(projected, "(L, J, 2)", "projected labels")
    if (
        keypoints.shape[1:] != projected.shape[1:]
        or keypoint_confidence.shape != keypoints.shape[:2]
    ):
        raise ValueError(
            f"poses must be (P, {projected.shape[1]}, 2) with (P, {projected.shape[1]}) "
            f"confidences, got {keypoints.shape} and {keypoint_confidence.shape}"
        )
    seen = np.isfinite(keypoints).all(-1) & (
        np.nan_to_num(keypoint_confidence) >= MIN_KEYPOINT_CONFIDENCE
    )
    labelled = np.isfinite(projected).all(-1)
    shared = labelled[:, None] & seen[None]  # (L, P, J)
    with np.errstate(invalid="ignore"):
        gaps = np.linalg.norm(projected[:, None] - keypoints[None], axis=-1)
    counts = shared.sum(-1)
    totals = np.where(shared, gaps, 0.0).sum(-1)
    return np.where(counts >= _MIN_SHARED_JOINTS, totals / np.maximum(counts, 1), np.inf)


def _size(pixels: np.ndarray) -> float:
    """The longer side of the bounding box of (J, 2) pixels' finite rows, 0 without two."""
    finite = pixels[np.isfinite(pixels).all(-1)]
    if len(finite) < _MIN_SHARED_JOINTS:
        return 0.0
    return float((finite.max(0) - finite.min(0)).max())


def match_labels_to_poses(
    labels_camera: np.ndarray,
    label_confidence: np.ndarray,
    camera: Camera,
    keypoints: np.ndarray,
    keypoint_confidence: np.ndarray,
    gate: float = MATCH_GATE,
) -> np.ndarray:
    """(L,) the row of ``keypoints`` that is each labelled person, -1 where none is.

    Args:
        labels_camera: (L, J, 3) labels in the camera's optical frame, any scale.
        label_confidence: (L, J) their per-joint confidence (0: no joint).
        camera: the camera's intrinsics and distortion (its pose is not used).
        keypoints: (P, J, 2) the frame's 2D poses in pixels, the label's joints.
        keypoint_confidence: (P, J).
        gate: the largest mean distance of a pair, over the labelled person's 2D size (the
            longer side of its projected joints' bounding box).
    """
    check_shape(labels_camera, "(L, J, 3)", "labels")
    if label_confidence.shape != labels_camera.shape[:2]:
        raise ValueError(
            f"label confidences must be {labels_camera.shape[:2]}, got {label_confidence.shape}"
        )
    matched = np.full(len(labels_camera), -1, dtype=np.int64)
    if len(labels_camera) == 0 or len(keypoints) == 0:
        return matched
    in_camera = camera.with_pose(np.eye(3), np.zeros(3))
    projected = in_camera.project(labels_camera)
    projected[~(np.nan_to_num(label_confidence) > 0)] = np.nan
    distances = pose_distances(projected, keypoints, keypoint_confidence)
    size = np.array([_size(person) for person in projected])
    allowed = distances <= gate * size[:, None]
    # Pairs past the gate cost more than any allowed one: the assignment never trades an
    # allowed pair for them, and they are dropped afterwards.
    finite = distances[allowed]
    refused = 1.0 + (finite.max() * (len(distances) + 1) if finite.size else 0.0)
    rows, columns = linear_sum_assignment(np.where(allowed, distances, refused))
    keep = allowed[rows, columns]
    matched[rows[keep]] = columns[keep]
    return matched
