"""Bundle adjustment of camera poses and 3D points with a robust loss.

Residuals are reprojection errors in normalized coordinates scaled by each camera's focal
length, so that the robust loss's scale reads in pixels while the distortion model stays out of
the inner loop (observations are undistorted once, before). One camera is held fixed as the
world frame and the scale is held by a single residual on another camera's distance from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix
from scipy.spatial.transform import Rotation

from .rotations import right_jacobians, skew_matrix

__all__ = ["BundleAdjustmentResult", "bundle_adjust"]

CONVEX_LOSS = "soft_l1"
GRADUATED_LOSSES = ("huber", "cauchy", "arctan")


@dataclass(frozen=True)
class BundleAdjustmentResult:
    """Refined extrinsics (C, 3, 4), points (P, 3), per-observation pixel residuals (C, P)."""

    extrinsics: np.ndarray
    points3d: np.ndarray
    residuals_px: np.ndarray
    cost: float
    n_iterations: int


def _unpack(params, n_free_cameras, n_points):
    cameras = params[: 6 * n_free_cameras].reshape(n_free_cameras, 6)
    points = params[6 * n_free_cameras :].reshape(n_points, 3)
    return cameras, points


def bundle_adjust(
    extrinsics: np.ndarray,
    points3d: np.ndarray,
    normalized: np.ndarray,
    weights: np.ndarray,
    focal_lengths: np.ndarray,
    *,
    fixed_camera: int = 0,
    scale_camera: int | None = None,
    loss: str = "soft_l1",
    loss_scale_px: float = 2.0,
    max_iterations: int = 100,
    fixed_cameras: tuple[int, ...] = (),
) -> BundleAdjustmentResult:
    """Jointly refine camera poses and points.

    Args:
        extrinsics: (C, 3, 4) initial [R | t].
        points3d: (P, 3) initial points; rows with NaN are left out and returned as NaN.
        normalized: (C, P, 2) observations in normalized coordinates, NaN where missing.
        weights: (C, P) observation weights (confidence; 0 drops an observation).
        focal_lengths: (C,) pixels per normalized unit.
        fixed_camera: index of the camera that defines the world frame.
        scale_camera: index of the camera whose distance from ``fixed_camera`` is held at its
            initial value, fixing the scale gauge; None when ``fixed_cameras`` fixes it.
        loss: scipy robust loss ('linear', 'huber', 'soft_l1', 'cauchy', 'arctan'); the
            ones in ``GRADUATED_LOSSES`` are solved from soft_l1's solution.
        loss_scale_px: residual in pixels where the robust loss starts to flatten.
        max_iterations: the most residual evaluations the solver may make (scipy's
            ``max_nfev``).
        fixed_cameras: further cameras held at their initial pose (known extrinsics).

    Returns:
        A :class:`BundleAdjustmentResult`.
    """
    extrinsics = np.asarray(extrinsics, dtype=float)
    n_cameras = extrinsics.shape[0]
    weights = np.where(np.isfinite(normalized).all(axis=-1), weights, 0.0)
    point_ok = np.isfinite(points3d).all(axis=1) & ((weights > 0).sum(axis=0) >= 2)
    point_index = np.flatnonzero(point_ok)
    held = {fixed_camera, *fixed_cameras}
    free_cameras = [c for c in range(n_cameras) if c not in held]
    camera_slot = {camera: slot for slot, camera in enumerate(free_cameras)}

    observed_camera, observed_point = np.nonzero(weights[:, point_index] > 0)
    observed = normalized[observed_camera, point_index[observed_point]]
    sqrt_weight = np.sqrt(weights[observed_camera, point_index[observed_point]])
    pixel_scale = (focal_lengths[observed_camera] * sqrt_weight)[:, None]
    held_rotations = {c: extrinsics[c, :, :3] for c in held}
    held_translations = {c: extrinsics[c, :, 3] for c in held}
    if scale_camera is not None and scale_camera in held:
        scale_camera = None
    if scale_camera is not None:
        centre_fixed = -extrinsics[fixed_camera, :, :3].T @ extrinsics[fixed_camera, :, 3]
        target_distance = np.linalg.norm(
            -extrinsics[scale_camera, :, :3].T @ extrinsics[scale_camera, :, 3] - centre_fixed
        )
        scale_weight = 100.0 * float(np.median(focal_lengths))

    def rotations_and_translations(camera_params):
        rotations = np.empty((n_cameras, 3, 3))
        translations = np.empty((n_cameras, 3))
        for camera in held:
            rotations[camera], translations[camera] = (
                held_rotations[camera],
                held_translations[camera],
            )
        if free_cameras:
            rotations[free_cameras] = Rotation.from_rotvec(camera_params[:, :3]).as_matrix()
            translations[free_cameras] = camera_params[:, 3:]
        return rotations, translations

    observed_slot = np.array([camera_slot.get(c, -1) for c in observed_camera.tolist()], dtype=int)
    jacobian_rows, jacobian_columns = _jacobian_layout(
        observed_slot, observed_point, len(free_cameras), len(point_index), scale_camera,
        camera_slot,
    )  # fmt: skip
    n_rows = 2 * len(observed_camera) + (scale_camera is not None)
    n_columns = 6 * len(free_cameras) + 3 * len(point_index)

    def project(params):
        camera_params, points = _unpack(params, len(free_cameras), len(point_index))
        rotations, translations = rotations_and_translations(camera_params)
        in_camera = (rotations[observed_camera] @ points[observed_point][:, :, None])[:, :, 0]
        in_camera += translations[observed_camera]
        # Points that slip behind a camera get a large but finite residual instead of a flip.
        depth = np.maximum(in_camera[:, 2], 1e-6)
        return camera_params, points, rotations, translations, in_camera, depth

    def scale_residual(rotations, translations):
        centre = -rotations[scale_camera].T @ translations[scale_camera]
        return scale_weight * (np.linalg.norm(centre - centre_fixed) - target_distance)

    def residuals(params):
        _, _, rotations, translations, in_camera, depth = project(params)
        projected = in_camera[:, :2] / depth[:, None]
        result = ((projected - observed) * pixel_scale).reshape(-1)
        if scale_camera is None:
            return result
        return np.append(result, scale_residual(rotations, translations))

    def jacobian(params):
        camera_params, points, rotations, _, in_camera, depth = project(params)
        # d(pi)/d(p) for pi(p) = (p_x / p_z, p_y / p_z), scaled to weighted pixels: (N, 2, 3)
        d_projection = np.zeros((len(depth), 2, 3))
        d_projection[:, 0, 0] = d_projection[:, 1, 1] = 1.0 / depth
        d_projection[:, :, 2] = -in_camera[:, :2] / depth[:, None] ** 2
        d_projection *= pixel_scale[:, :, None]
        blocks = []
        free = observed_slot >= 0
        if free.any():
            jacobians_r = right_jacobians(camera_params[:, :3])  # (free cameras, 3, 3)
            rotation_free = rotations[observed_camera[free]]
            # d(R X)/d(omega) = -R [X]x J_r(omega), exact for the rotation-vector parameters.
            d_rotation = -(
                rotation_free
                @ skew_matrix(points[observed_point[free]])
                @ jacobians_r[observed_slot[free]]
            )
            camera_block = np.concatenate(
                [d_projection[free] @ d_rotation, d_projection[free]], axis=2
            )  # (n free, 2, 6)
            blocks.append(camera_block.reshape(-1))
        point_block = d_projection @ rotations[observed_camera]  # (N, 2, 3)
        blocks.append(point_block.reshape(-1))
        if scale_camera is not None:
            blocks.append(_scale_row(params, camera_slot[scale_camera], scale_residual_of))
        data = np.concatenate(blocks)
        return csr_matrix((data, (jacobian_rows, jacobian_columns)), shape=(n_rows, n_columns))

    def scale_residual_of(params):
        camera_params, _ = _unpack(params, len(free_cameras), len(point_index))
        return scale_residual(*rotations_and_translations(camera_params))

    start_cameras = np.zeros((0, 6))
    if free_cameras:
        start_rotations = Rotation.from_matrix(extrinsics[free_cameras, :, :3]).as_rotvec()
        start_cameras = np.hstack([start_rotations, extrinsics[free_cameras, :, 3]])
    start = np.concatenate([start_cameras.reshape(-1), points3d[point_index].reshape(-1)])

    def solve(initial: np.ndarray, stage_loss: str):
        return least_squares(
            residuals,
            initial,
            jac=jacobian,
            method="trf",
            loss=stage_loss,
            f_scale=loss_scale_px,
            x_scale="jac",
            tr_solver="lsmr",
            max_nfev=max_iterations,
            xtol=1e-10,
            ftol=1e-8,
        )

    # Graduated: the non-convex losses (and huber, whose linear tails converge slowly from far)
    # start from soft_l1's answer, which is convex and converged from every start tried; from a
    # 1.5 deg / 5 cm start cauchy alone stopped in a local minimum in 27 of 40 seeds.
    n_evaluations = 0
    if loss in GRADUATED_LOSSES:
        convex = solve(start, CONVEX_LOSS)
        start, n_evaluations = convex.x, int(convex.nfev)
    solution = solve(start, loss)
    n_evaluations += int(solution.nfev)
    camera_params, points = _unpack(solution.x, len(free_cameras), len(point_index))
    rotations, translations = rotations_and_translations(camera_params)
    refined = np.concatenate([rotations, translations[:, :, None]], axis=2)
    refined_points = np.full_like(points3d, np.nan)
    refined_points[point_index] = points
    residuals_px = np.full(weights.shape, np.nan)
    final = solution.fun[: 2 * len(observed_camera)].reshape(-1, 2) / sqrt_weight[:, None]
    residuals_px[observed_camera, point_index[observed_point]] = np.linalg.norm(final, axis=1)
    return BundleAdjustmentResult(
        refined, refined_points, residuals_px, float(solution.cost), n_evaluations
    )


def _jacobian_layout(
    observed_slot, observed_point, n_free_cameras, n_points, scale_camera, camera_slot
):
    """Row and column of every non-zero of the Jacobian, in the order ``jacobian`` fills them:
    the camera blocks (observation, axis, 6 parameters) of observations by free cameras, the
    point blocks (observation, axis, 3 coordinates), then the scale row."""
    n_observations = len(observed_slot)
    free = np.flatnonzero(observed_slot >= 0)
    axis = np.arange(2)
    camera_rows = np.repeat((2 * free[:, None] + axis).reshape(-1), 6)
    camera_columns = np.tile((6 * observed_slot[free][:, None] + np.arange(6)), (1, 2)).reshape(-1)
    point_rows = np.repeat((2 * np.arange(n_observations)[:, None] + axis).reshape(-1), 3)
    point_columns = np.tile(
        6 * n_free_cameras + 3 * observed_point[:, None] + np.arange(3), (1, 2)
    ).reshape(-1)
    rows, columns = [camera_rows, point_rows], [camera_columns, point_columns]
    if scale_camera is not None:
        rows.append(np.full(6, 2 * n_observations))
        columns.append(6 * camera_slot[scale_camera] + np.arange(6))
    return np.concatenate(rows), np.concatenate(columns)


def _scale_row(params, slot, scale_residual_of, step=1e-7):
    """Forward differences of the single scale residual over the 6 parameters it depends on."""
    base = scale_residual_of(params)
    row = np.empty(6)
    for parameter in range(6):
        moved = params.copy()
        moved[6 * slot + parameter] += step
        row[parameter] = (scale_residual_of(moved) - base) / step
    return row
