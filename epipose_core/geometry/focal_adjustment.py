"""Bundle adjustment that also refines focal lengths (and optionally k1), with their uncertainty.

For cameras whose intrinsics nobody measured (a ROS CameraInfo whose K is all zeros) the rig's
geometry fixes the focal lengths too, once three or more views share the people: every joint
seen by several cameras ties their scales together. Residuals are in pixels relative to the
principal point (held at its start, the image centre for an unknown camera); each camera has
a rotation vector, a translation, log f and, where asked, k1 (radial distortion
``x (1 + k1 r^2)`` on normalized coordinates). Camera 0 defines the world frame and the
distance from camera 0 to camera 1 is held, as in :func:`.bundle_adjust`.

The uncertainty is the Gauss-Newton covariance at the solution, with the points eliminated by
their Schur complement and the residuals' robust spread (1.4826 MAD) as the noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.spatial.transform import Rotation

from ..cameras.camera import Camera
from .rotations import right_jacobians, skew_matrix

__all__ = ["FocalAdjustment", "adjust_focal_lengths", "guessed_camera"]

_SCALE_WEIGHT = 1e4  # the gauge residual on the camera 0-1 distance, in pixels per unit


def guessed_camera(width: int, height: int, name: str = "") -> Camera:
    """A camera of unknown intrinsics: the principal point at the image centre, no
    distortion, and a focal length equal to the image's long side (a 53 deg view along it).

    A webcam sees 60-78 deg, a phone's main camera about 65 (Pose2Sim's demo: f = 0.87 of the
    long side); :func:`calibrate` converged from 2.1x too long and 0.9x too short."""
    if width <= 0 or height <= 0:
        raise ValueError(
            f"camera '{name}': an unknown K needs the image size to guess from, got "
            f"{width} x {height} (set width and height in its camera_info)"
        )
    focal = float(max(width, height))
    intrinsics = np.array(
        [[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]]
    )
    return Camera(intrinsics, np.zeros(0), width=width, height=height, name=name)


@dataclass(frozen=True)
class FocalAdjustment:
    """Refined poses, focal lengths and points.

    Attributes:
        extrinsics: (C, 3, 4) world-to-camera [R | t].
        focal_lengths: (C,) pixels.
        focal_std: (C,) one standard deviation of each focal length, pixels (0 where held).
        k1: (C,) radial distortion on normalized coordinates (0 where not estimated).
        points3d: (P, 3), NaN where a point had fewer than two observations.
        residuals_px: (C, P) reprojection errors, NaN where not observed.
    """

    extrinsics: np.ndarray
    focal_lengths: np.ndarray
    focal_std: np.ndarray
    k1: np.ndarray
    points3d: np.ndarray
    residuals_px: np.ndarray


def _camera_block(extrinsics: np.ndarray, focal_lengths: np.ndarray) -> np.ndarray:
    """(C, 8): rotation vector, translation, log f, k1 = 0."""
    rotations = Rotation.from_matrix(extrinsics[:, :, :3]).as_rotvec()
    n_cameras = len(extrinsics)
    return np.hstack(
        [rotations, extrinsics[:, :, 3], np.log(focal_lengths)[:, None], np.zeros((n_cameras, 1))]
    )


def adjust_focal_lengths(
    extrinsics: np.ndarray,
    points3d: np.ndarray,
    centred_px: np.ndarray,
    weights: np.ndarray,
    focal_lengths: np.ndarray,
    free_focal: np.ndarray,
    *,
    free_k1: np.ndarray | None = None,
    loss_scale_px: float = 2.0,
    max_iterations: int = 100,
) -> FocalAdjustment:
    """Refine poses, points and the free cameras' focal lengths (and k1) together.

    Args:
        extrinsics: (C, 3, 4) starting [R | t], camera 0 the world frame.
        points3d: (P, 3) starting points (NaN rows are left out).
        centred_px: (C, P, 2) observed pixels minus each camera's principal point (undistorted
            for a camera whose distortion is known), NaN where missing.
        weights: (C, P) confidences; 0 drops an observation.
        focal_lengths: (C,) starting focal lengths, pixels.
        free_focal: (C,) bool: whose focal length is estimated.
        free_k1: (C,) bool: whose k1 is estimated (None: nobody's).
        loss_scale_px: soft_l1's scale.
        max_iterations: the solver's most evaluations of the residuals.
    """
    extrinsics = np.asarray(extrinsics, dtype=float)
    n_cameras = len(extrinsics)
    free_focal = np.asarray(free_focal, dtype=bool)
    free_k1 = np.zeros(n_cameras, bool) if free_k1 is None else np.asarray(free_k1, dtype=bool)
    weights = np.where(np.isfinite(centred_px).all(-1), weights, 0.0)
    points_used = np.isfinite(points3d).all(1) & ((weights > 0).sum(0) >= 2)
    point_index = np.flatnonzero(points_used)
    camera_of, point_of = np.nonzero(weights[:, point_index] > 0)
    observed = centred_px[camera_of, point_index[point_of]]
    root_weight = np.sqrt(weights[camera_of, point_index[point_of]])[:, None]

    start_cameras = _camera_block(extrinsics, np.asarray(focal_lengths, dtype=float))
    # which of the 8 per-camera parameters are free: camera 0's pose is the world frame
    free = np.ones((n_cameras, 8), bool)
    free[0, :6] = False
    free[:, 6] = free_focal
    free[:, 7] = free_k1
    free_slots = np.flatnonzero(free.reshape(-1))
    n_free = len(free_slots)
    centre0 = -extrinsics[0, :, :3].T @ extrinsics[0, :, 3]
    distance01 = np.linalg.norm(-extrinsics[1, :, :3].T @ extrinsics[1, :, 3] - centre0)

    def unpack(params):
        cameras = start_cameras.reshape(-1).copy()
        cameras[free_slots] = params[:n_free]
        return cameras.reshape(n_cameras, 8), params[n_free:].reshape(-1, 3)

    def residuals(params):
        cameras, points = unpack(params)
        rotations = Rotation.from_rotvec(cameras[:, :3]).as_matrix()
        in_camera = np.einsum("nij,nj->ni", rotations[camera_of], points[point_of])
        in_camera += cameras[camera_of, 3:6]
        normalized = in_camera[:, :2] / np.maximum(in_camera[:, 2:3], 1e-6)
        radial = 1.0 + cameras[camera_of, 7:8] * (normalized**2).sum(1, keepdims=True)
        projected = np.exp(cameras[camera_of, 6:7]) * normalized * radial
        reprojection = ((projected - observed) * root_weight).reshape(-1)
        centre1 = -rotations[1].T @ cameras[1, 3:6]
        gauge = _SCALE_WEIGHT * (np.linalg.norm(centre1 - centre0) - distance01)
        return np.append(reprojection, gauge)

    columns = np.full(free.shape, -1)  # each camera parameter's column, -1 where held
    columns[free] = np.arange(n_free)
    n_rows, n_columns = 2 * len(camera_of) + 1, n_free + 3 * len(point_index)
    point_columns = n_free + 3 * point_of[:, None] + np.arange(3)  # (N, 3)

    def jacobian(params):
        cameras, points = unpack(params)
        rotations = Rotation.from_rotvec(cameras[:, :3]).as_matrix()
        rotation = rotations[camera_of]
        in_camera = np.einsum("nij,nj->ni", rotation, points[point_of]) + cameras[camera_of, 3:6]
        depth = np.maximum(in_camera[:, 2], 1e-6)
        normalized = in_camera[:, :2] / depth[:, None]
        squared = (normalized**2).sum(1)
        k1, focal = cameras[camera_of, 7], np.exp(cameras[camera_of, 6])
        scale = root_weight[:, 0] * focal
        # d(normalized)/d(in_camera) (N, 2, 3) and d(distorted)/d(normalized) (N, 2, 2)
        d_normalized = np.zeros((len(depth), 2, 3))
        d_normalized[:, 0, 0] = d_normalized[:, 1, 1] = 1.0 / depth
        d_normalized[:, :, 2] = -normalized / depth[:, None]
        d_distorted = (1 + k1 * squared)[:, None, None] * np.eye(2) + 2 * k1[:, None, None] * (
            normalized[:, :, None] * normalized[:, None, :]
        )
        d_camera = scale[:, None, None] * d_distorted @ d_normalized  # d r / d in_camera
        blocks = {  # (N, 2, k) derivatives by the camera's parameter slots
            0: d_camera @ (-rotation @ skew_matrix(points[point_of])
                           @ right_jacobians(cameras[:, :3])[camera_of]),
            3: d_camera,
            6: (scale * (1 + k1 * squared))[:, None, None] * normalized[:, :, None],
            7: (scale * squared)[:, None, None] * normalized[:, :, None],
        }  # fmt: skip
        rows, cols, values = [], [], []
        row_pair = 2 * np.arange(len(camera_of))[:, None] + np.arange(2)  # (N, 2)
        for first, block in blocks.items():
            for offset in range(block.shape[2]):
                column = columns[camera_of, first + offset]
                held = column < 0
                rows.append(row_pair[~held].ravel())
                cols.append(np.repeat(column[~held], 2))
                values.append(block[~held, :, offset].ravel())
        point_block = d_camera @ rotation  # (N, 2, 3)
        rows.append(np.repeat(row_pair, 3, axis=1).ravel())
        cols.append(np.tile(point_columns, (1, 2)).ravel())
        values.append(point_block.reshape(-1))
        gauge_columns = columns[1, :6]
        rows.append(np.full(6, n_rows - 1))
        cols.append(gauge_columns)
        values.append(_gauge_row(params, gauge_columns, lambda x: residuals(x)[-1]))
        matrix = coo_matrix(
            (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))),
            shape=(n_rows, n_columns),
        )
        return matrix.tocsr()

    start = np.concatenate([start_cameras.reshape(-1)[free_slots], points3d[point_index].ravel()])
    solution = least_squares(
        residuals, start, jac=jacobian, method="trf", loss="soft_l1", f_scale=loss_scale_px,
        x_scale="jac", tr_solver="lsmr", max_nfev=max_iterations, xtol=1e-10, ftol=1e-10,
    )  # fmt: skip
    cameras, points = unpack(solution.x)
    rotations = Rotation.from_rotvec(cameras[:, :3]).as_matrix()
    refined = np.concatenate([rotations, cameras[:, 3:6, None]], axis=2)
    residuals_px = np.full(weights.shape, np.nan)
    final = solution.fun[:-1].reshape(-1, 2) / root_weight
    residuals_px[camera_of, point_index[point_of]] = np.linalg.norm(final, axis=1)
    refined_points = np.full_like(np.asarray(points3d, dtype=float), np.nan)
    refined_points[point_index] = points
    focal = np.exp(cameras[:, 6])
    std = _focal_std(solution.jac, n_free, free_slots, focal, residuals_px)
    return FocalAdjustment(refined, focal, std, cameras[:, 7], refined_points, residuals_px)


def _gauge_row(params: np.ndarray, columns: np.ndarray, gauge, step: float = 1e-7):
    """Forward differences of the one gauge residual over camera 1's pose ``columns``."""
    base = gauge(params)
    row = np.empty(len(columns))
    for index, column in enumerate(columns):
        moved = params.copy()
        moved[column] += step
        row[index] = (gauge(moved) - base) / step
    return row


def _focal_std(jacobian, n_free: int, free_slots: np.ndarray, focal: np.ndarray, residuals_px):
    """(C,) focal lengths' standard deviations from the Jacobian (points eliminated)."""
    jacobian = jacobian.tocsc()
    cameras, points = jacobian[:, :n_free], jacobian[:, n_free:]
    h_cc = (cameras.T @ cameras).toarray()
    h_cp = (cameras.T @ points).toarray()
    h_pp = (points.T @ points).tocsr()
    n_points = points.shape[1] // 3
    first = 3 * np.arange(n_points)
    blocks = np.stack([  # the points' (P, 3, 3) diagonal blocks of J^T J
        np.stack([np.asarray(h_pp[first + a, first + b]).ravel() for b in range(3)], -1)
        for a in range(3)
    ], axis=1)  # fmt: skip
    inverse = np.linalg.pinv(blocks)
    h_cp_blocks = h_cp.reshape(n_free, n_points, 3)
    reduced = h_cc - np.einsum("apk,pkl,bpl->ab", h_cp_blocks, inverse, h_cp_blocks)
    observed = residuals_px[np.isfinite(residuals_px)]
    sigma = 1.4826 * np.median(observed) / np.sqrt(2) if len(observed) else np.nan
    covariance = np.linalg.pinv(reduced) * sigma**2
    std = np.zeros(len(focal))
    for column, slot in enumerate(free_slots):
        if slot % 8 == 6:  # log f: sigma_f = f sigma_log f
            camera = slot // 8
            std[camera] = focal[camera] * np.sqrt(max(covariance[column, column], 0.0))
    return std
