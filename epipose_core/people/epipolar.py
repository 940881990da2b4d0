"""Epipolar scores of two views' keypoints, the measure that tells people and clocks apart.

Before calibration nothing but the epipolar geometry links two cameras: a right pairing of
people (or a right clock offset) is one that a single essential matrix explains for every
frame. These helpers work in normalized (undistorted) image coordinates.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..cameras.camera import Camera
from .tracks import Track

__all__ = [
    "fit_essential",
    "keypoint_grid",
    "normalized_track",
    "paired_keypoints",
    "sampson_px",
]


def normalized_track(track: Track, camera: Camera) -> Track:
    """The track in normalized coordinates of ``camera`` (undistorted once, reused)."""
    return Track(
        track.camera,
        track.track_id,
        track.stamps_ns,
        camera.undistort(track.points),
        track.confidence,
    )


def paired_keypoints(
    reference: Track,
    other: Track,
    shift_ns: int,
    max_gap_ns: int,
    min_confidence: float,
    columns: slice,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keypoint pairs of two tracks: ``reference`` at its own stamps t, ``other`` interpolated
    at t + ``shift_ns``; (N, 2), (N, 2) and (N,) noise scales of the pairs (1 for two
    measured points, less where ``other``'s was interpolated; see ``Track.noise_scale``), the
    keypoints of ``columns`` that both saw with at least ``min_confidence``."""
    first, second, noise, seen = keypoint_grid(
        reference, other, shift_ns, max_gap_ns, min_confidence, columns
    )
    return first[seen], second[seen], noise[seen]


def keypoint_grid(
    reference: Track,
    other: Track,
    shift_ns: int,
    max_gap_ns: int,
    min_confidence: float,
    columns: slice,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`paired_keypoints` before the selection: (T, K, 2), (T, K, 2), (T, K) noise
    scales and the (T, K) mask of the pairs both saw, T the reference's frames, so that two
    shifts can be compared on the same keypoints."""
    first = reference.points[:, columns]
    first_confidence = reference.confidence[:, columns]
    second, second_confidence = other.at(reference.stamps_ns + shift_ns, max_gap_ns)
    second, second_confidence = second[:, columns], second_confidence[:, columns]
    weight = np.minimum(first_confidence, second_confidence)
    seen = (weight >= min_confidence) & np.isfinite(first).all(-1) & np.isfinite(second).all(-1)
    # Sampson distances add both views' noise: sqrt(1 + s^2) over sqrt(2) for two measured.
    scale = other.noise_scale(reference.stamps_ns + shift_ns, max_gap_ns)
    noise = np.sqrt((1 + scale**2) / 2)[:, None] * np.ones(seen.shape[1])
    return first, second, noise, seen


def sampson_px(
    essential: np.ndarray, first: np.ndarray, second: np.ndarray, focal_px: float
) -> np.ndarray:
    """(N,) Sampson distances in pixels (of a camera with focal length ``focal_px``) of
    normalized pairs (N, 2), (N, 2) to the epipolar geometry of ``essential`` (3, 3)."""
    first_h = np.column_stack([first, np.ones(len(first))])
    second_h = np.column_stack([second, np.ones(len(second))])
    lines_in_second = first_h @ essential.T  # E x1
    lines_in_first = second_h @ essential  # E^T x2
    algebraic = np.einsum("ni,ni->n", second_h, lines_in_second)
    norm = (lines_in_second[:, :2] ** 2).sum(1) + (lines_in_first[:, :2] ** 2).sum(1)
    return focal_px * np.abs(algebraic) / np.sqrt(np.maximum(norm, 1e-300))


def fit_essential(
    first: np.ndarray, second: np.ndarray, threshold: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """A robust essential matrix (3, 3) of normalized pairs (N, 2) and its (N,) inlier mask,
    or None when OpenCV finds none (too few or degenerate pairs)."""
    if len(first) < 8:
        return None
    essential, inliers = cv2.findEssentialMat(
        first.reshape(-1, 1, 2),
        second.reshape(-1, 1, 2),
        np.eye(3),
        method=cv2.USAC_MAGSAC,
        prob=0.999,
        threshold=threshold,
    )
    if essential is None or essential.shape != (3, 3) or inliers is None:
        return None
    return essential, inliers.ravel().astype(bool)
