"""Relative pose of two views from pooled joint correspondences.

The essential matrix comes from OpenCV's robust estimators; the four decompositions of E are
resolved here by the cheirality test (the points must lie in front of both cameras), and the
inliers then refine R, t by minimising confidence-weighted Sampson distances.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..shapes import check_shape
from .errors import DegenerateGeometryError, InsufficientDataError
from .rotations import skew_matrix
from .triangulation import triangulate_dlt

__all__ = ["RelativePose", "estimate_relative_pose", "choose_by_cheirality"]

ROBUST_METHODS = {
    "usac_accurate": cv2.USAC_ACCURATE,
    "usac_magsac": cv2.USAC_MAGSAC,
    "usac_default": cv2.USAC_DEFAULT,
    "ransac": cv2.RANSAC,
    "lmeds": cv2.LMEDS,
}


@dataclass(frozen=True)
class RelativePose:
    """Pose of view 2 relative to view 1: x2 = R x1 + t, with |t| = 1.

    Attributes:
        rotation: (3, 3).
        translation: (3,) unit vector.
        inliers: (N,) bool mask over the correspondences given.
        front_fraction: weighted fraction of inliers in front of both cameras for the chosen
            decomposition (close to 1 for a sound estimate).
        median_parallax_deg: median angle between the two rays of an inlier, a measure of how
            well the baseline constrains depth.
    """

    rotation: np.ndarray
    translation: np.ndarray
    inliers: np.ndarray
    front_fraction: float
    median_parallax_deg: float

    @property
    def n_inliers(self) -> int:
        """The number of correspondences in ``inliers``."""
        return int(self.inliers.sum())

    @property
    def extrinsics(self) -> np.ndarray:
        """(2, 3, 4): view 1 at the origin, view 2 at [R | t]."""
        return np.stack([np.eye(3, 4), np.hstack([self.rotation, self.translation[:, None]])])


def choose_by_cheirality(
    essential: np.ndarray, points1: np.ndarray, points2: np.ndarray, weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Pick, of the four (R, t) that an essential matrix decomposes into, the one that puts the
    most (confidence-weighted) triangulated points in front of both cameras.

    Args:
        essential: (3, 3).
        points1: (N, 2) normalized coordinates in view 1.
        points2: (N, 2) the same points in view 2.
        weights: (N,) each point's vote.

    Returns:
        (R (3, 3), t (3,), weighted fraction of points in front of both cameras).
    """
    rotation_a, rotation_b, translation = cv2.decomposeEssentialMat(essential)
    translation = translation.reshape(3)
    best: tuple[np.ndarray, np.ndarray, float] | None = None
    for rotation in (rotation_a, rotation_b):
        for sign in (1.0, -1.0):
            fraction = _front_fraction(rotation, sign * translation, points1, points2, weights)
            if best is None or fraction > best[2]:
                best = (rotation, sign * translation, fraction)
    assert best is not None  # the loops above try all four
    return best


def _front_fraction(rotation, translation, points1, points2, weights) -> float:
    """Weighted fraction of the triangulated points in front of both cameras."""
    extrinsics = np.stack([np.eye(3, 4), np.hstack([rotation, translation[:, None]])])
    points = triangulate_dlt(extrinsics, np.stack([points1, points2]))
    depth1 = points[:, 2]
    depth2 = points @ rotation[2] + translation[2]
    in_front = np.isfinite(depth1) & (depth1 > 0) & (depth2 > 0)
    total = weights.sum()
    return float((weights * in_front).sum() / total) if total > 0 else 0.0


def _sampson_residuals(params, points1, points2, sqrt_weights):
    rotation = Rotation.from_rotvec(params[:3]).as_matrix()
    translation = params[3:] / np.linalg.norm(params[3:])
    essential = skew_matrix(translation) @ rotation
    homogeneous1 = np.column_stack([points1, np.ones(len(points1))])
    homogeneous2 = np.column_stack([points2, np.ones(len(points2))])
    line2 = homogeneous1 @ essential.T  # E x1
    line1 = homogeneous2 @ essential  # E^T x2
    numerator = np.einsum("ni,ni->n", homogeneous2, line2)
    denominator = np.sqrt(
        line2[:, 0] ** 2 + line2[:, 1] ** 2 + line1[:, 0] ** 2 + line1[:, 1] ** 2
    )
    return sqrt_weights * numerator / np.maximum(denominator, 1e-15)


def estimate_relative_pose(
    points1: np.ndarray,
    points2: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    threshold: float = 2e-3,
    method: str = "essential",
    robust_method: str = "usac_accurate",
    intrinsics1: np.ndarray | None = None,
    intrinsics2: np.ndarray | None = None,
    refine: bool = True,
    ransac_confidence: float = 0.9999,
    min_points: int = 12,
) -> RelativePose:
    """Relative pose from correspondences pooled over many frames of a static rig.

    Args:
        points1: (N, 2) normalized (undistorted) coordinates in view 1, NaN for missing.
        points2: (N, 2) the same points in view 2.
        weights: (N,) detection confidences (e.g. the lower of the two views), or None.
        threshold: RANSAC inlier threshold in normalized units (pixels / focal length).
        method: 'essential' estimates E directly (five-point); 'fundamental' is the paper's
            route: F by RANSAC on undistorted pixels, then E = K2^T F K1.
        robust_method: one of 'usac_accurate', 'usac_magsac', 'usac_default', 'ransac', 'lmeds'.
        intrinsics1: (3, 3) K of view 1, needed for method='fundamental'.
        intrinsics2: (3, 3) K of view 2, likewise.
        refine: refine R, t on the inliers by weighted Sampson distance.
        ransac_confidence: the probability the robust estimator asks of its result.
        min_points: the fewest usable correspondences to estimate from.

    Returns:
        The :class:`RelativePose`.

    Raises:
        InsufficientDataError: fewer than ``min_points`` usable correspondences, or no model.
        DegenerateGeometryError: no decomposition puts most points in front of both cameras.
    """
    points1 = np.asarray(points1, dtype=float)
    points2 = np.asarray(points2, dtype=float)
    check_shape(points2, "(N, 2)", "points2", check_shape(points1, "(N, 2)", "points1"))
    if weights is None:
        weights = np.ones(len(points1))
    weights = np.asarray(weights, dtype=float)
    usable = np.isfinite(points1).all(1) & np.isfinite(points2).all(1) & (weights > 0)
    if usable.sum() < min_points:
        raise InsufficientDataError(
            f"only {usable.sum()} joint correspondences are seen by both views; "
            f"at least {min_points} are needed (record more frames with the person in both views)"
        )
    if robust_method not in ROBUST_METHODS:
        raise ValueError(f"robust_method must be one of {sorted(ROBUST_METHODS)}")
    first, second, usable_weights = points1[usable], points2[usable], weights[usable]
    flag = ROBUST_METHODS[robust_method]

    essential: np.ndarray | None
    if method == "essential":
        essential, mask = cv2.findEssentialMat(
            first, second, np.eye(3), method=flag, prob=ransac_confidence, threshold=threshold
        )
    elif method == "fundamental":
        if intrinsics1 is None or intrinsics2 is None:
            raise ValueError("method='fundamental' needs intrinsics1 and intrinsics2")
        pixels1 = first @ intrinsics1[:2, :2].T + intrinsics1[:2, 2]
        pixels2 = second @ intrinsics2[:2, :2].T + intrinsics2[:2, 2]
        focal = 0.5 * (intrinsics1[0, 0] + intrinsics2[0, 0])
        fundamental, mask = cv2.findFundamentalMat(
            pixels1, pixels2, flag, threshold * focal, ransac_confidence
        )
        essential = None if fundamental is None else intrinsics2.T @ fundamental[:3] @ intrinsics1
    else:
        raise ValueError(f"method must be 'essential' or 'fundamental', got {method!r}")
    if essential is None or mask is None:
        raise InsufficientDataError("the robust estimator found no epipolar model in the data")

    inliers_usable = mask.reshape(-1).astype(bool)
    # findEssentialMat may stack several 3x3 solutions; keep the one with the most support.
    best: tuple[np.ndarray, np.ndarray, float] | None = None
    for candidate in essential.reshape(-1, 3, 3):
        rotation, translation, fraction = choose_by_cheirality(
            candidate,
            first[inliers_usable],
            second[inliers_usable],
            usable_weights[inliers_usable],
        )
        if best is None or fraction > best[2]:
            best = (rotation, translation, fraction)
    if best is None:  # an empty stack of solutions
        raise InsufficientDataError("the robust estimator found no epipolar model in the data")
    rotation, translation, fraction = best
    if fraction < 0.6:
        raise DegenerateGeometryError(
            f"no decomposition of the essential matrix puts most joints in front of both cameras "
            f"(best {fraction:.0%}); the views may share too little of the person"
        )

    if refine and inliers_usable.sum() >= 8:
        start = np.concatenate([Rotation.from_matrix(rotation).as_rotvec(), translation])
        # Refine on the points within three thresholds of the RANSAC model: RANSAC's own tight
        # inlier set would keep only the luckiest points, all points would let gross outliers in.
        start_residuals = np.abs(_sampson_residuals(start, first, second, np.ones(len(first))))
        near = start_residuals < 3 * threshold
        inlier1, inlier2, inlier_weights = first[near], second[near], usable_weights[near]
        solution = least_squares(
            _sampson_residuals,
            start,
            args=(inlier1, inlier2, np.sqrt(inlier_weights)),
            loss="huber",
            f_scale=threshold,
            method="trf",
        )
        rotation = Rotation.from_rotvec(solution.x[:3]).as_matrix()
        translation = solution.x[3:] / np.linalg.norm(solution.x[3:])
        # The Sampson cost cannot tell t from -t: settle the sign by cheirality again.
        fraction = -1.0
        for candidate in (translation, -translation):
            candidate_fraction = _front_fraction(
                rotation, candidate, inlier1, inlier2, inlier_weights
            )
            if candidate_fraction > fraction:
                fraction, translation = candidate_fraction, candidate
        residuals = np.abs(_sampson_residuals(solution.x, first, second, np.ones(len(first))))
        inliers_usable = residuals < threshold

    rays1 = np.column_stack([first, np.ones(len(first))])[inliers_usable]
    rays2 = np.column_stack([second, np.ones(len(second))])[inliers_usable] @ rotation  # in view 1
    cosine = np.einsum("ni,ni->n", rays1, rays2) / (
        np.linalg.norm(rays1, axis=1) * np.linalg.norm(rays2, axis=1)
    )
    parallax = float(np.degrees(np.median(np.arccos(np.clip(cosine, -1, 1))))) if len(rays1) else 0
    inliers = np.zeros(len(points1), dtype=bool)
    inliers[np.flatnonzero(usable)[inliers_usable]] = True
    return RelativePose(rotation, translation, inliers, fraction, parallax)
