"""Multi-view geometry: self-calibration from body joints and triangulation.

The two entry points are :func:`calibrate` and :func:`triangulate`; both take distorted pixel
coordinates with NaN for missing joints.
"""

from __future__ import annotations

import numpy as np

from ..cameras.camera import Camera, as_cameras, undistort_views
from .errors import (
    CalibrationError,
    DegenerateGeometryError,
    DisconnectedCamerasError,
    InputShapeError,
    InsufficientDataError,
)
from .relative_pose import RelativePose, estimate_relative_pose
from .rotations import relative_rotation_errors_deg, rotation_angle_deg, similarity_transform
from .self_calibration import CalibrationOptions, CalibrationResult, calibrate
from .triangulation import (
    reprojection_errors,
    triangulate_dlt,
    triangulate_median,
    triangulate_polynomial,
    triangulate_robust,
)

__all__ = [
    "Camera",
    "CalibrationError",
    "CalibrationOptions",
    "CalibrationResult",
    "DegenerateGeometryError",
    "DisconnectedCamerasError",
    "InputShapeError",
    "InsufficientDataError",
    "RelativePose",
    "calibrate",
    "estimate_relative_pose",
    "relative_rotation_errors_deg",
    "reprojection_errors",
    "rotation_angle_deg",
    "similarity_transform",
    "triangulate",
    "triangulate_dlt",
    "triangulate_median",
    "triangulate_polynomial",
    "triangulate_robust",
]

METHODS = ("dlt", "polynomial", "median", "robust")


def triangulate(
    points2d: np.ndarray,
    cameras,
    confidence: np.ndarray | None = None,
    method: str = "dlt",
    threshold_px: float = 8.0,
) -> np.ndarray:
    """Triangulate joints seen by calibrated cameras.

    Args:
        points2d: (C, *, 2) distorted pixels, e.g. (C, F, J, 2), NaN where missing.
        cameras: a :class:`CalibrationResult`, C :class:`Camera` or C (K, dist, R, t) tuples.
        confidence: (C, *) weights for 'dlt' and 'robust', or None.
        method: 'dlt' (weighted linear, any number of views), 'polynomial' (Hartley-Sturm
            optimal, exactly two views), 'median' (vector median of the pairwise polynomial
            triangulations, the paper's choice for more views) or 'robust' (drops views whose
            reprojection error exceeds ``threshold_px``).
        threshold_px: 'robust' only: the reprojection error in pixels above which a view
            counts as disagreeing.

    Returns:
        (*, 3) points in the cameras' world frame, NaN where fewer than two views see a joint.
    """
    camera_list = as_cameras(cameras)
    points2d = np.asarray(points2d, dtype=float)
    if points2d.ndim < 3 or points2d.shape[-1] != 2:
        raise InputShapeError(f"points2d must be (C, *, 2), got {points2d.shape}")
    if points2d.shape[0] != len(camera_list):
        raise InputShapeError(
            f"points2d holds {points2d.shape[0]} cameras but {len(camera_list)} were given"
        )
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    batch_shape = points2d.shape[1:-1]
    flat = points2d.reshape(len(camera_list), -1, 2)
    # float32's 1e-7 in normalized units is 1e-4 px: detections are 1000 times noisier
    normalized = undistort_views(camera_list, flat, exact=False)
    weights = None
    if confidence is not None:
        confidence = np.asarray(confidence, dtype=float)
        if confidence.shape != points2d.shape[:-1]:
            raise InputShapeError(
                f"confidence must be {points2d.shape[:-1]}, got {confidence.shape}"
            )
        weights = confidence.reshape(len(camera_list), -1)
    extrinsics = np.stack([camera.extrinsic_matrix for camera in camera_list])
    intrinsics = np.stack([camera.K for camera in camera_list])
    if method == "dlt":
        points = triangulate_dlt(extrinsics, normalized, weights)
    elif method == "polynomial":
        if len(camera_list) != 2:
            raise ValueError(
                f"method='polynomial' takes exactly 2 cameras, got {len(camera_list)}; "
                "use 'median' for more"
            )
        points = triangulate_polynomial(extrinsics, normalized, intrinsics)
    elif method == "median":
        points = triangulate_median(extrinsics, normalized, intrinsics)
    else:
        focal_lengths = np.array([camera.focal_length for camera in camera_list])
        points, _ = triangulate_robust(
            extrinsics, normalized, weights, focal_lengths, threshold_px
        )
    return points.reshape(batch_shape + (3,))
