"""The naive self-calibration that the benchmarks measure epipose against.

Pairwise essential matrix between cameras 0 and 1 (RANSAC, 3 px), cv2.recoverPose, linear
triangulation of the inliers, and cv2.solvePnPRansac for every other camera; no bundle
adjustment, no robust triangulation. This is what a first attempt with OpenCV looks like.
"""

from __future__ import annotations

import cv2
import numpy as np

from epipose_core.cameras.camera import Camera


def naive_calibrate(
    points2d: np.ndarray, cameras: list[Camera], threshold_px: float = 3.0
) -> np.ndarray:
    """(C, 3, 3) world-to-camera rotations of :func:`naive_extrinsics`."""
    return naive_extrinsics(points2d, cameras, threshold_px)[:, :, :3]


def naive_extrinsics(
    points2d: np.ndarray, cameras: list[Camera], threshold_px: float = 3.0
) -> np.ndarray:
    """Args: points2d (C, F, J, 2) pixels with NaN; cameras with intrinsics.

    Returns:
        (C, 3, 4) world-to-camera [R | t], camera 0 the identity, NaN where PnP failed.
    """
    n_cameras = len(cameras)
    normalized = np.stack(
        [camera.undistort(points2d[c]).reshape(-1, 2) for c, camera in enumerate(cameras)]
    )
    focal = np.mean([camera.focal_length for camera in cameras])
    both = np.isfinite(normalized[0]).all(1) & np.isfinite(normalized[1]).all(1)
    first, second = normalized[0, both], normalized[1, both]
    essential, mask = cv2.findEssentialMat(
        first, second, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=threshold_px / focal
    )
    _, rotation, translation, mask = cv2.recoverPose(
        essential[:3], first, second, np.eye(3), mask=mask
    )
    inliers = mask.reshape(-1) > 0
    projection0 = np.eye(3, 4)
    projection1 = np.hstack([rotation, translation])
    homogeneous = cv2.triangulatePoints(
        projection0, projection1, first[inliers].T, second[inliers].T
    )
    points3d = np.full((len(normalized[0]), 3), np.nan)
    points3d[np.flatnonzero(both)[inliers]] = (homogeneous[:3] / homogeneous[3]).T
    extrinsics = [projection0, projection1]
    for camera in range(2, n_cameras):
        usable = np.isfinite(points3d).all(1) & np.isfinite(normalized[camera]).all(1)
        ok, rvec, tvec, _ = cv2.solvePnPRansac(
            points3d[usable], normalized[camera, usable], np.eye(3), None,
            reprojectionError=threshold_px / focal,
        )  # fmt: skip
        pose = np.hstack([cv2.Rodrigues(rvec)[0], tvec.reshape(3, 1)]) if ok else None
        extrinsics.append(pose if pose is not None else np.full((3, 4), np.nan))
    return np.stack(extrinsics)
