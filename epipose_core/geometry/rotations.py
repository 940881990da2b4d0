"""Rotation and similarity helpers used to compare calibrations and align reconstructions."""

from __future__ import annotations

from itertools import combinations

import numpy as np

__all__ = [
    "rotation_angle_deg",
    "relative_rotation_errors_deg",
    "similarity_transform",
    "apply_similarity",
    "skew_matrix",
    "right_jacobians",
]


def rotation_angle_deg(rotation: np.ndarray) -> np.ndarray:
    """Angle of a rotation matrix.

    Args:
        rotation: (*, 3, 3).

    Returns:
        (*,) angle in degrees.
    """
    trace = np.trace(rotation, axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))


def relative_rotation_errors_deg(
    estimated: np.ndarray, reference: np.ndarray
) -> dict[tuple[int, int], float]:
    """Error of every camera pair's relative rotation, independent of the world frame.

    Args:
        estimated: (C, 3, 3) world-to-camera rotations.
        reference: (C, 3, 3) world-to-camera rotations of the same cameras.

    Returns:
        {(i, j): angle in degrees between estimated and reference R_j R_i^T}.
    """
    estimated = np.asarray(estimated, dtype=float)
    reference = np.asarray(reference, dtype=float)
    if estimated.shape != reference.shape:
        raise ValueError(f"rotation shapes differ: {estimated.shape} vs {reference.shape}")
    errors = {}
    for i, j in combinations(range(len(estimated)), 2):
        relative_estimated = estimated[j] @ estimated[i].T
        relative_reference = reference[j] @ reference[i].T
        errors[(i, j)] = float(rotation_angle_deg(relative_estimated.T @ relative_reference))
    return errors


def similarity_transform(source: np.ndarray, target: np.ndarray, with_scale: bool = True):
    """Least-squares similarity (Umeyama 1991) mapping source onto target.

    Args:
        source: (N, 3); rows with NaN in either are ignored.
        target: (N, 3) the same points where they should go.
        with_scale: False fits a rigid transform.

    Returns:
        (scale, R (3, 3), t (3,)) with target ~ scale * R @ source + t.
    """
    source = np.asarray(source, dtype=float).reshape(-1, 3)
    target = np.asarray(target, dtype=float).reshape(-1, 3)
    valid = np.isfinite(source).all(axis=1) & np.isfinite(target).all(axis=1)
    if valid.sum() < 3:
        raise ValueError(f"a similarity needs at least 3 valid point pairs, got {valid.sum()}")
    source, target = source[valid], target[valid]
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    source_centred, target_centred = source - source_mean, target - target_mean
    covariance = target_centred.T @ source_centred / len(source)
    u, singular_values, vt = np.linalg.svd(covariance)
    sign = np.eye(3)
    sign[2, 2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    rotation = u @ sign @ vt
    variance = (source_centred**2).sum() / len(source)
    scale = float(np.trace(np.diag(singular_values) @ sign) / variance) if with_scale else 1.0
    translation = target_mean - scale * rotation @ source_mean
    return scale, rotation, translation


def apply_similarity(points: np.ndarray, scale: float, rotation: np.ndarray, translation):
    """(*, 3) points -> scale * R @ p + t."""
    return scale * np.asarray(points, dtype=float) @ rotation.T + translation


def skew_matrix(vectors: np.ndarray) -> np.ndarray:
    """(*, 3) vectors -> (*, 3, 3) cross-product matrices, [v]x w = v x w."""
    vectors = np.asarray(vectors, dtype=float)
    skew = np.zeros(vectors.shape[:-1] + (3, 3))
    skew[..., 0, 1], skew[..., 0, 2] = -vectors[..., 2], vectors[..., 1]
    skew[..., 1, 0], skew[..., 1, 2] = vectors[..., 2], -vectors[..., 0]
    skew[..., 2, 0], skew[..., 2, 1] = -vectors[..., 1], vectors[..., 0]
    return skew


def right_jacobians(rotation_vectors: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors -> (N, 3, 3) right Jacobians of SO(3): with them
    d(R(w) X)/dw = -R [X]x J_r(w), exactly, for rotation-vector parameters."""
    angle = np.linalg.norm(rotation_vectors, axis=-1)[:, None, None]
    skew = skew_matrix(rotation_vectors)
    small = angle < 1e-8
    safe = np.where(small, 1.0, angle)
    first = np.where(small, 0.5, (1 - np.cos(safe)) / safe**2)
    second = np.where(small, 1.0 / 6.0, (safe - np.sin(safe)) / safe**3)
    return np.eye(3) - first * skew + second * skew @ skew
