"""Re-estimating one camera's pose against the rest of a calibrated rig (resection).

When one camera of a rig is bumped, the others still agree: the people they triangulate are
world points this camera's detections can be registered to, by PnP. :func:`resect_camera`
runs RANSAC over those correspondences and refines the pose with a robust loss, keeping the
camera's intrinsics and the rig's world frame and scale.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..cameras.camera import Camera
from ..shapes import check_shape
from .errors import InputShapeError, InsufficientDataError
from .rotations import rotation_angle_deg

__all__ = ["Resection", "resect_camera"]

# Detections are off by a pixel or two; beyond that a residual counts linearly (soft L1),
# as in the rig's bundle adjustment.
LOSS_SCALE_PX = 2.0
# Rounds of (select the points within the threshold, refit): the first selection comes from
# RANSAC's pose, fitted to a minimal sample's consensus; the refit pose selects better.
_REFINEMENT_ROUNDS = 2
# A bumped camera mostly turns on its mount. The pose turned about the old centre is kept when
# it reprojects the inliers within this share of the free pose's median error: from 30 sets of
# one person with a detector's 6 px the free pose moved the centre of a camera that only
# turned 26 cm (Demo_SinglePerson, bench_bump).
CENTRE_TOLERANCE = 0.1
# A camera of unknown focal length (find_focal) is first tried at these multiples of its guess,
# the one under which most detections agree with one pose kept: a webcam's 60-78 deg and a
# phone's 65 lie well inside half to twice the guess (the image's long side, 53 deg).
_FOCAL_FACTORS = 2.0 ** np.linspace(-1.0, 1.0, 17)


@dataclass(frozen=True)
class Resection:
    """One camera's pose re-estimated from world points and its detections of them.

    Attributes:
        camera: the camera with its intrinsics, distortion, size and name unchanged and the new
            world-to-camera R, t.
        n_points: correspondences usable (finite world point, finite detection, confidence > 0).
        n_inliers: of those, the ones that reproject within the threshold under the new pose.
        median_error_px: median reprojection error of the inliers, in undistorted pixels.
        rotation_change_deg: angle of the rotation between the input camera and the new one.
        translation_change_m: how far the camera centre moved, in the world's units (metres for
            a rig with a metric scale).
        inliers: (*,) True where a correspondence is an inlier, in the input's leading shape.
        kept_centre: the camera turned about its old centre (the free pose explained the
            inliers no better than ``CENTRE_TOLERANCE``).
    """

    camera: Camera
    n_points: int
    n_inliers: int
    median_error_px: float
    rotation_change_deg: float
    translation_change_m: float
    inliers: np.ndarray
    kept_centre: bool = False


def resect_camera(
    camera: Camera,
    points3d: np.ndarray,
    points2d: np.ndarray,
    confidence: np.ndarray | None = None,
    threshold_px: float = 8.0,
    min_points: int = 30,
    seed: int = 0,
    try_old_centre: bool = True,
    find_focal: bool = False,
) -> Resection:
    """Re-estimate ``camera``'s pose from world points and its detections of the same points.

    The world points should come from the OTHER cameras of the rig: a triangulation that
    includes this camera is pulled toward its old pose. The input pose only serves to report
    the change; the new one is found from scratch (EPnP in RANSAC), so a camera knocked far
    from where it was is found as well as one nudged.

    Args:
        camera: the camera as installed (its intrinsics and distortion are kept).
        points3d: (*, 3) world points, e.g. (N, 3) or (F, J, 3), NaN where not triangulated.
        points2d: (*, 2) this camera's distorted pixel detections of them, NaN where missing.
        confidence: (*,) weights of the detections, or None for equal weights; a point of zero
            confidence is not used.
        threshold_px: reprojection error (undistorted pixels) above which a correspondence is
            an outlier.
        min_points: usable correspondences, and inliers, below which there is no answer.
        seed: seeds OpenCV's RANSAC sampling.
        try_old_centre: keep ``camera``'s centre when turning about it explains the
            detections as well (a bumped camera); False for a camera with no pose yet.
        find_focal: ``camera``'s focal length is a guess (a camera_info K of zeros): it is
            found with the pose, and the resection's camera carries it.

    Returns:
        The :class:`Resection`.

    Raises:
        InputShapeError: arrays whose shapes disagree.
        InsufficientDataError: fewer than ``min_points`` usable correspondences, or RANSAC and
            the refinement leave fewer than ``min_points`` inliers; the message names the
            camera and the counts.
    """
    points3d = np.asarray(points3d, dtype=float)
    points2d = np.asarray(points2d, dtype=float)
    check_shape(points3d, "(*, 3)", "points3d", error=InputShapeError)
    check_shape(points2d, "(*, 2)", "points2d", error=InputShapeError)
    leading = points3d.shape[:-1]
    if points2d.shape[:-1] != leading:
        raise InputShapeError(
            f"points2d {points2d.shape} must hold one detection per world point {points3d.shape}"
        )
    weights = np.ones(leading) if confidence is None else np.asarray(confidence, dtype=float)
    if weights.shape != leading:
        raise InputShapeError(f"confidence must be {leading}, got {weights.shape}")
    name = camera.name or "the camera"
    world, pixels = points3d.reshape(-1, 3), points2d.reshape(-1, 2)
    weights = weights.reshape(-1)
    usable = np.isfinite(world).all(1) & np.isfinite(pixels).all(1)
    usable &= np.isfinite(weights) & (weights > 0)
    n_points = int(usable.sum())
    if n_points < min_points:
        raise InsufficientDataError(
            f"{name}: {n_points} of its detections match a triangulated point, "
            f"{min_points} needed to re-estimate its pose"
        )
    world, weights = world[usable], weights[usable]
    if find_focal:
        camera = _likeliest_focal(camera, world, pixels[usable], threshold_px, seed)
    observed = camera.undistort(pixels[usable])  # normalized, where PnP needs no K
    focal = camera.focal_length
    rotation, translation, n_ransac = _ransac_pose(world, observed, threshold_px / focal, seed)
    if n_ransac < min_points:
        raise InsufficientDataError(
            f"{name}: RANSAC found {n_ransac} of {n_points} correspondences within "
            f"{threshold_px:g} px of one pose, {min_points} needed"
        )
    for _ in range(_REFINEMENT_ROUNDS):
        errors = _errors_px(rotation, translation, world, observed, focal)
        selected = errors <= threshold_px
        if selected.sum() < min_points:
            break
        rotation, translation, _ = _refine_pose(
            rotation, translation, world[selected], observed[selected], weights[selected], focal
        )
    errors = _errors_px(rotation, translation, world, observed, focal)
    within = errors <= threshold_px
    if find_focal and within.sum() >= min_points:
        rotation, translation, focal = _refine_pose(
            rotation, translation, world[within], observed[within], weights[within], focal,
            free_focal=True,
        )  # fmt: skip
        camera = _with_focal(camera, focal)
        observed = camera.undistort(pixels[usable])
        errors = _errors_px(rotation, translation, world, observed, focal)
        within = errors <= threshold_px
    kept_centre = False
    if try_old_centre and within.sum() >= min_points:
        turned, in_place, _ = _refine_pose(
            rotation, -rotation @ camera.center, world[within], observed[within],
            weights[within], focal, keep_centre=True,
        )  # fmt: skip
        turned_errors = _errors_px(turned, in_place, world, observed, focal)
        free_median = np.median(errors[within])
        if np.median(turned_errors[within]) <= (1 + CENTRE_TOLERANCE) * free_median:
            rotation, translation, kept_centre = turned, in_place, True
            errors = turned_errors
            within = errors <= threshold_px
    if within.sum() < min_points:
        raise InsufficientDataError(
            f"{name}: {int(within.sum())} of {n_points} correspondences reproject within "
            f"{threshold_px:g} px of the refined pose, {min_points} needed"
        )
    inliers = np.zeros(usable.shape, dtype=bool)
    inliers[np.flatnonzero(usable)[within]] = True
    resected = camera.with_pose(rotation, translation)
    return Resection(
        camera=resected,
        n_points=n_points,
        n_inliers=int(within.sum()),
        median_error_px=float(np.median(errors[within])),
        rotation_change_deg=float(rotation_angle_deg(rotation @ camera.R.T)),
        translation_change_m=float(np.linalg.norm(resected.center - camera.center)),
        inliers=inliers.reshape(leading),
        kept_centre=kept_centre,
    )


def _with_focal(camera: Camera, focal: float) -> Camera:
    """``camera`` with both focal lengths ``focal`` (pixels), the rest as it was."""
    intrinsics = camera.K.copy()
    intrinsics[0, 0] = intrinsics[1, 1] = focal
    return replace(camera, K=intrinsics)


def _likeliest_focal(
    camera: Camera, world: np.ndarray, pixels: np.ndarray, threshold_px: float, seed: int
) -> Camera:
    """``camera`` at the multiple of its focal length (``_FOCAL_FACTORS``) under which RANSAC
    finds the most of the (N, 2) detections in agreement with one pose of (N, 3) points."""
    best, best_count = camera, -1
    for factor in _FOCAL_FACTORS:
        trial = _with_focal(camera, factor * camera.focal_length)
        focal = trial.focal_length
        _, _, count = _ransac_pose(world, trial.undistort(pixels), threshold_px / focal, seed)
        if count > best_count:
            best, best_count = trial, count
    return best


def _ransac_pose(
    world: np.ndarray, observed: np.ndarray, threshold: float, seed: int
) -> tuple[np.ndarray, np.ndarray, int]:
    """World-to-camera R (3, 3), t (3,) and the inlier count from world points (N, 3) and
    their normalized observations (N, 2), by EPnP in RANSAC; ``threshold`` in normalized
    units. A failed RANSAC gives zero inliers."""
    cv2.setRNGSeed(seed)
    found, rotation_vector, translation, inliers = cv2.solvePnPRansac(
        np.ascontiguousarray(world), np.ascontiguousarray(observed), np.eye(3), None,
        reprojectionError=threshold, confidence=0.9999, iterationsCount=2000,
        flags=cv2.SOLVEPNP_EPNP,
    )  # fmt: skip
    if not found or inliers is None:
        return np.eye(3), np.zeros(3), 0
    rotation, _ = cv2.Rodrigues(rotation_vector)
    return rotation, translation.reshape(3), len(inliers)


def _errors_px(
    rotation: np.ndarray,
    translation: np.ndarray,
    world: np.ndarray,
    observed: np.ndarray,
    focal: float,
) -> np.ndarray:
    """(N,) reprojection errors in undistorted pixels of world points (N, 3) against their
    normalized observations (N, 2); infinite for a point at or behind the camera."""
    in_camera = world @ rotation.T + translation
    depth = in_camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        errors = focal * np.linalg.norm(in_camera[:, :2] / depth[:, None] - observed, axis=1)
    return np.where(depth > 1e-9, errors, np.inf)


def _refine_pose(
    rotation: np.ndarray,
    translation: np.ndarray,
    world: np.ndarray,
    observed: np.ndarray,
    weights: np.ndarray,
    focal: float,
    keep_centre: bool = False,
    free_focal: bool = False,
) -> tuple[np.ndarray, np.ndarray, float]:
    """R (3, 3), t (3,) and the focal length refined by confidence-weighted soft-L1 least
    squares in pixels over world points (N, 3), observations (N, 2) normalized by ``focal``
    and weights (N,); with ``keep_centre`` the camera only turns, about the centre the start
    puts it at; with ``free_focal`` (a camera without distortion whose focal length is a
    guess) the focal length moves too, as a log update, else it stays ``focal``."""
    scale = focal * np.sqrt(weights)[:, None]
    centre = -rotation.T @ translation
    n_pose = 3 if keep_centre else 6

    def pose(params: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        # an update about the start rather than the whole rotation as a vector: it stays
        # small, far from the vector's singularity at 180 degrees
        turned = Rotation.from_rotvec(params[:3]).as_matrix() @ rotation
        moved = -turned @ centre if keep_centre else translation + params[3:6]
        return turned, moved, focal * float(np.exp(params[n_pose])) if free_focal else focal

    def residuals(params: np.ndarray) -> np.ndarray:
        turned, moved, found_focal = pose(params)
        in_camera = world @ turned.T + moved
        projected = in_camera[:, :2] / in_camera[:, 2:]
        if free_focal:  # the projection at the new focal length, in the guess's units
            projected = projected * (found_focal / focal)
        return ((projected - observed) * scale).ravel()

    # lsmr rather than an SVD of the (2N, 6) Jacobian each step, to the same pose: 40 against
    # 30 ms for 5000 points on one BLAS thread, but 40 against 300 ms where OpenBLAS splits
    # the SVD over the threads of a two-core machine
    solution = least_squares(
        residuals, np.zeros(n_pose + free_focal), loss="soft_l1", f_scale=LOSS_SCALE_PX,
        x_scale="jac", tr_solver="lsmr",
    )  # fmt: skip
    return pose(solution.x)
