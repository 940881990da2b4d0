"""Self-calibration of N >= 2 static cameras from the joints of a moving person.

The route: undistort every detection once; estimate each camera pair's relative pose from the
joints pooled over all frames; start from the best-conditioned pair, triangulate, and register
the other cameras one at a time by PnP against the growing set of 3D joints (each followed by a
short bundle adjustment); then refine everything together with a robust loss, drop the
observations the refined model disowns and refine again. Camera 0 becomes the world frame and
the scale is the unit distance between cameras 0 and 1 unless a metric reference is given.

Cameras whose focal length nobody measured (``estimate_focal``) start from a guess (see
:func:`.focal_adjustment.guessed_camera`); the route runs once with it, a bundle adjustment that
also frees those focal lengths corrects them, and the route runs again from the corrected ones
followed by the same adjustment. On a synthetic rig with focal lengths 600-1400 px all guessed
at 1280 px, the first pass leaves them within 3.4 % and the second within 0.13 %.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields, replace

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from ..cameras.camera import Camera, as_cameras, undistort_views
from ..skeleton import H36M_BONES, MIN_KEYPOINT_CONFIDENCE, height_scale
from ..skeleton import bone_lengths as measure_bone_lengths
from .bundle_adjustment import bundle_adjust
from .errors import (
    CalibrationError,
    DisconnectedCamerasError,
    InputShapeError,
    InsufficientDataError,
)
from .focal_adjustment import adjust_focal_lengths
from .relative_pose import RelativePose, estimate_relative_pose
from .triangulation import reprojection_errors, triangulate_robust
from .validation import check_calibration_input, check_motion, connected_components

__all__ = ["CalibrationOptions", "CalibrationResult", "calibrate"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class CalibrationOptions:
    """Settings of :func:`calibrate`; every field can be passed to it as a keyword.

    Attributes:
        threshold_px: inlier threshold for RANSAC, PnP and robust triangulation, in pixels.
        method: 'essential' (five-point E) or 'fundamental' (the paper's F, then E = K2^T F K1).
        robust_method: OpenCV estimator: 'usac_accurate', 'usac_magsac', 'ransac', ...
        min_confidence: detections below this confidence are ignored.
        min_shared: joints two cameras must both see (over all frames) to be paired.
        min_motion: the least spread of the joints over time, relative to the person's size.
        loss, loss_scale_px: the bundle adjustment's robust loss and its scale in pixels.
        max_bundle_points: joints (frame x joint) the final bundle adjustment keeps, chosen at
            random; the rest are triangulated afterwards with the refined cameras.
        outlier_factor: observations beyond this many robust sigmas of the refined residuals
            (and beyond ``threshold_px``) are dropped before the last refinement.
        max_seed_pairs: camera pairs (those sharing the most joints) whose relative pose is
            estimated to choose the seed pair.
        min_pnp_points: triangulated joints a camera must see to be registered by PnP.
        max_pair_points: correspondences a camera pair's RANSAC sees at most, sampled at
            random; the bundle adjustment uses the rest.
        bundle_adjustment: False stops after the pairwise and PnP initialisation.
        estimate_k1: with ``estimate_focal``, those cameras' radial k1 is found too (on
            Pose2Sim's Demo_SinglePerson it made the focal lengths worse: off by default).
        seed: random seed for sampling and RANSAC.
    """

    threshold_px: float = 4.0
    method: str = "essential"
    robust_method: str = "usac_accurate"
    min_confidence: float = MIN_KEYPOINT_CONFIDENCE
    min_shared: int = 50
    min_motion: float = 0.02
    loss: str = "soft_l1"
    loss_scale_px: float = 2.0
    max_bundle_points: int = 4000
    outlier_factor: float = 4.0
    max_pair_points: int = 3000
    max_seed_pairs: int = 12
    min_pnp_points: int = 12
    bundle_adjustment: bool = True
    estimate_k1: bool = False
    seed: int = 0


@dataclass(frozen=True)
class CalibrationResult:
    """Calibrated cameras (camera 0 = world frame) and the triangulated joints.

    Attributes:
        cameras: C :class:`Camera` with intrinsics as given and the recovered poses.
        points3d: (F, J, 3) robustly triangulated joints in the world frame, NaN where missing.
        reprojection_error_px: (C,) median reprojection error of each camera's inliers.
        inlier_fraction: (C,) fraction of each camera's detections the model agrees with.
        scale: what fixes the scale: 'unit_baseline', 'baseline', 'bone_lengths', 'height'
            or 'known_extrinsics'.
        pair_poses: {(i, j): RelativePose} of the pairs that were estimated.
        focal_std: (C,) one standard deviation of each estimated focal length in pixels (0
            for a focal length given), or None when every focal length was given.
    """

    cameras: list[Camera]
    points3d: np.ndarray
    reprojection_error_px: np.ndarray
    inlier_fraction: np.ndarray
    scale: str
    pair_poses: dict[tuple[int, int], RelativePose] = field(default_factory=dict)
    focal_std: np.ndarray | None = None

    @property
    def rotations(self) -> np.ndarray:
        """(C, 3, 3) world-to-camera rotations."""
        return np.stack([camera.R for camera in self.cameras])

    @property
    def translations(self) -> np.ndarray:
        """(C, 3) world-to-camera translations."""
        return np.stack([camera.t for camera in self.cameras])

    def summary(self) -> str:
        """A table of each camera's position, median reprojection error (px) and inlier fraction,
        then the scale."""
        lines = [f"{'camera':>10} {'position':>28} {'median reproj px':>17} {'inliers':>8}"]
        for camera, error, fraction in zip(
            self.cameras, self.reprojection_error_px, self.inlier_fraction
        ):
            position = " ".join(f"{value:8.3f}" for value in camera.center)
            lines.append(f"{camera.name:>10} {position:>28} {error:17.2f} {fraction:8.1%}")
        lines.append(f"scale: {self.scale}")
        return "\n".join(lines)


def _options(overrides: dict) -> CalibrationOptions:
    known = {item.name for item in fields(CalibrationOptions)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise TypeError(f"unknown calibration options {unknown}; known: {sorted(known)}")
    return CalibrationOptions(**overrides)


def _pairwise_poses(normalized, weights, shared, focal_lengths, cameras, options):
    """Relative poses of the camera pairs that share the most joints (the seed candidates)."""
    poses: dict[tuple[int, int], RelativePose] = {}
    n_cameras = len(cameras)
    candidates = [
        (shared[i, j], i, j)
        for i in range(n_cameras)
        for j in range(i + 1, n_cameras)
        if shared[i, j] >= options.min_shared
    ]
    # Only the seed comes from a pair; the rest register by PnP, so a few good pairs suffice.
    for _, i, j in sorted(candidates, reverse=True)[: options.max_seed_pairs]:
        pair_weights = np.minimum(weights[i], weights[j])
        both = np.flatnonzero(pair_weights > 0)
        if len(both) > options.max_pair_points:
            keep = np.random.default_rng(options.seed).choice(
                both, options.max_pair_points, replace=False
            )
            pair_weights = np.zeros_like(pair_weights)
            pair_weights[keep] = np.minimum(weights[i, keep], weights[j, keep])
        threshold = options.threshold_px / np.sqrt(focal_lengths[i] * focal_lengths[j])
        try:
            poses[(i, j)] = estimate_relative_pose(
                normalized[i], normalized[j], pair_weights,
                threshold=threshold, method=options.method,
                robust_method=options.robust_method,
                intrinsics1=cameras[i].K, intrinsics2=cameras[j].K,
            )  # fmt: skip
        except (InsufficientDataError, ValueError) as error:
            logger.info("pair %s-%s skipped: %s", cameras[i].name, cameras[j].name, error)
    return poses


def _register_by_pnp(points3d, observations, weights, threshold, seed):
    """World-to-camera [R | t] of one camera from 3D joints and its normalized observations."""
    usable = np.isfinite(points3d).all(1) & np.isfinite(observations).all(1) & (weights > 0)
    if usable.sum() < 6:
        return None, usable.sum()
    object_points = points3d[usable].astype(np.float64)
    image_points = observations[usable].astype(np.float64)
    cv2.setRNGSeed(seed)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        object_points, image_points, np.eye(3), None,
        reprojectionError=threshold, confidence=0.9999, iterationsCount=2000,
        flags=cv2.SOLVEPNP_EPNP,
    )  # fmt: skip
    if not ok or inliers is None or len(inliers) < 6:
        return None, usable.sum()
    inliers = inliers.reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(
        object_points[inliers], image_points[inliers], np.eye(3), None, rvec, tvec
    )
    rotation, _ = cv2.Rodrigues(rvec)
    return np.hstack([rotation, tvec.reshape(3, 1)]), len(inliers)


def _initialise(normalized, weights, focal_lengths, poses, cameras, options):
    """Seed from the best pair, then add cameras by PnP. Returns (C, 3, 4) extrinsics in the
    seed camera's frame and the seed pair."""
    n_cameras = len(cameras)
    # A pair is worth its inliers times its parallax: many joints seen from wide-apart views.
    seed_pair = max(
        poses, key=lambda pair: poses[pair].n_inliers * min(poses[pair].median_parallax_deg, 30.0)
    )
    extrinsics = np.full((n_cameras, 3, 4), np.nan)
    first, second = seed_pair
    extrinsics[first] = np.eye(3, 4)
    extrinsics[second] = np.hstack(
        [poses[seed_pair].rotation, poses[seed_pair].translation[:, None]]
    )
    registered = [first, second]
    threshold = options.threshold_px / np.median(focal_lengths)
    while len(registered) < n_cameras:
        points3d, _ = triangulate_robust(
            extrinsics[registered], normalized[registered], weights[registered],
            focal_lengths[registered], options.threshold_px,
        )  # fmt: skip
        # Register, in one round, every camera that sees enough of the triangulated joints;
        # then one bundle adjustment before the next round.
        added, best_support = [], 0
        for camera in [c for c in range(n_cameras) if c not in registered]:
            pose, support = _register_by_pnp(
                points3d, normalized[camera], weights[camera], threshold, options.seed
            )
            best_support = max(best_support, support)
            if pose is not None and support >= options.min_pnp_points:
                extrinsics[camera] = pose
                added.append(camera)
        if not added:
            names = [cameras[c].name for c in range(n_cameras) if c not in registered]
            raise DisconnectedCamerasError(
                f"cameras {names} share too few triangulated joints with the others "
                f"(best {best_support}); they need to see the person at the same time as the rest"
            )
        registered += added
        if options.bundle_adjustment and len(registered) < n_cameras:
            points3d, _ = triangulate_robust(
                extrinsics[registered], normalized[registered], weights[registered],
                focal_lengths[registered], options.threshold_px,
            )  # fmt: skip
            subset = _sample_points(points3d, options.max_bundle_points // 2, options.seed)
            adjusted = bundle_adjust(
                extrinsics[registered], points3d[subset], normalized[registered][:, subset],
                weights[registered][:, subset], focal_lengths[registered],
                fixed_camera=0, scale_camera=1, loss=options.loss,
                loss_scale_px=options.loss_scale_px, max_iterations=30,
            )  # fmt: skip
            extrinsics[registered] = adjusted.extrinsics
    return extrinsics, seed_pair


def _sample_points(points3d: np.ndarray, budget: int, seed: int) -> np.ndarray:
    """Indices of at most ``budget`` triangulated points, chosen at random."""
    valid = np.flatnonzero(np.isfinite(points3d).all(axis=1))
    if len(valid) <= budget:
        return valid
    return np.sort(np.random.default_rng(seed).choice(valid, budget, replace=False))


def _disown_outliers(weights: np.ndarray, residuals_px: np.ndarray, options) -> float:
    """Zero the (C, P) ``weights`` of observations whose (C, P) residuals lie beyond
    ``outlier_factor`` robust sigmas (and ``threshold_px``), in place; returns that limit."""
    residuals = residuals_px[np.isfinite(residuals_px)]
    limit = max(options.threshold_px, options.outlier_factor * 1.4826 * np.median(residuals))
    weights[~(residuals_px <= limit)] = 0.0
    return limit


def _refine(extrinsics, normalized, weights, focal_lengths, seed_pair, options):
    """Global robust bundle adjustment, outlier removal, and a second adjustment."""
    points3d, _ = triangulate_robust(
        extrinsics, normalized, weights, focal_lengths, options.threshold_px
    )
    subset = _sample_points(points3d, options.max_bundle_points, options.seed)
    kept_weights = weights[:, subset].copy()
    common = dict(
        fixed_camera=seed_pair[0], scale_camera=seed_pair[1], loss=options.loss,
        loss_scale_px=options.loss_scale_px,
    )  # fmt: skip
    adjusted = bundle_adjust(
        extrinsics, points3d[subset], normalized[:, subset], kept_weights, focal_lengths, **common
    )
    limit = _disown_outliers(kept_weights, adjusted.residuals_px, options)
    adjusted = bundle_adjust(
        adjusted.extrinsics, adjusted.points3d, normalized[:, subset], kept_weights,
        focal_lengths, **common,
    )  # fmt: skip
    logger.info(
        "bundle adjustment: %d points, outlier limit %.2f px, %d evaluations",
        len(subset), limit, adjusted.n_iterations,
    )  # fmt: skip
    return adjusted.extrinsics


def _to_camera0_frame(extrinsics: np.ndarray) -> np.ndarray:
    """Re-express all extrinsics so that camera 0 is the identity."""
    rotation0, translation0 = extrinsics[0, :, :3], extrinsics[0, :, 3]
    result = np.empty_like(extrinsics)
    for camera, extrinsic in enumerate(extrinsics):
        rotation = extrinsic[:, :3] @ rotation0.T
        result[camera] = np.hstack(
            [rotation, (extrinsic[:, 3] - rotation @ translation0)[:, None]]
        )
    return result


def _metric_scale(points3d, extrinsics, baseline, bone_length_reference, height):
    """Factor that turns the unit-baseline reconstruction metric, and its name."""
    if baseline is not None:
        centres = [-e[:, :3].T @ e[:, 3] for e in extrinsics[:2]]
        return float(baseline) / np.linalg.norm(centres[1] - centres[0]), "baseline"
    if bone_length_reference is None and height is None:
        return 1.0, "unit_baseline"
    if points3d.shape[-2] != 17:
        raise ValueError("bone_lengths and person_height need H36M-17 joints")
    if bone_length_reference is not None:
        measured = np.nanmedian(
            measure_bone_lengths(points3d).reshape(-1, len(H36M_BONES)), axis=0
        )
        reference = np.asarray(bone_length_reference, dtype=float)
        if reference.shape != (len(H36M_BONES),):
            raise ValueError(f"bone_lengths must have {len(H36M_BONES)} values (H36M_BONES order)")
        usable = np.isfinite(measured) & np.isfinite(reference) & (reference > 0)
        return float(np.median(reference[usable] / measured[usable])), "bone_lengths"
    factor = height_scale(points3d, height)
    if not np.isfinite(factor):
        raise InsufficientDataError(
            "no limb was triangulated, so person_height cannot set a scale"
        )
    return factor, "height"


def _estimate_extrinsics(normalized, weights, shared, focal_lengths, cameras, settings):
    """Pairs, seed, PnP and bundle adjustment: (C, 3, 4) extrinsics with camera 0 the identity
    and a unit distance between cameras 0 and 1, plus the pair poses."""
    pair_poses = _pairwise_poses(normalized, weights, shared, focal_lengths, cameras, settings)
    if not pair_poses:
        raise InsufficientDataError(
            "no camera pair gave a relative pose; record longer, with the person moving "
            "through the space all cameras see"
        )
    extrinsics, seed_pair = _initialise(
        normalized, weights, focal_lengths, pair_poses, cameras, settings
    )
    if settings.bundle_adjustment:
        extrinsics = _refine(extrinsics, normalized, weights, focal_lengths, seed_pair, settings)
    extrinsics = _to_camera0_frame(extrinsics)
    centre1 = -extrinsics[1, :, :3].T @ extrinsics[1, :, 3]
    extrinsics[:, :, 3] /= np.linalg.norm(centre1)
    return extrinsics, pair_poses


def _estimate_with_retries(normalized, weights, shared, focal_lengths, cameras, settings):
    """Extrinsics, pair poses, and the robustly triangulated points (P, 3) with the inlier
    mask (C, P) that checked them.

    Estimate, and check that every camera agrees with most of its detections. A camera the
    model disowns means the inlier threshold was too tight for the detector's noise (the seed
    or a PnP registration then locks onto a wrong solution), so the threshold doubles, twice at
    most, before the calibration is refused rather than returned wrong."""
    seen = np.maximum((weights > 0).sum(axis=1), 1)
    for attempt in range(3):
        extrinsics, pair_poses = _estimate_extrinsics(
            normalized, weights, shared, focal_lengths, cameras, settings
        )
        points3d, inliers = triangulate_robust(
            extrinsics, normalized, weights, focal_lengths, settings.threshold_px
        )
        fractions = inliers.sum(axis=1) / seen
        weak = fractions < max(0.25, 0.5 * float(np.median(fractions)))
        if not weak.any():
            return extrinsics, pair_poses, points3d, inliers
        described = ", ".join(
            f"{cameras[c].name} {fractions[c]:.0%}" for c in np.flatnonzero(weak)
        )
        if attempt == 2:
            raise CalibrationError(
                f"cameras disagree with the calibration even at a {settings.threshold_px:g} px "
                f"threshold (share of their detections explained: {described}); check their "
                "intrinsics, synchronisation and detector output"
            )
        logger.warning(
            "cameras %s agree with few detections at %.1f px; retrying at %.1f px",
            described, settings.threshold_px, 2 * settings.threshold_px,
        )  # fmt: skip
        settings = replace(settings, threshold_px=2 * settings.threshold_px)
    raise AssertionError("unreachable")


def _with_intrinsics(
    cameras: list[Camera], focal_lengths: np.ndarray, added_k1: np.ndarray | None
) -> list[Camera]:
    """``cameras`` with fx = fy = each focal length (the principal point kept) and, where
    ``added_k1`` (C,) is given, that much more radial k1 (their distortion was k1 alone)."""
    changed = []
    for index, (camera, focal) in enumerate(zip(cameras, focal_lengths, strict=True)):
        intrinsics = camera.K.copy()
        intrinsics[0, 0] = intrinsics[1, 1] = focal
        distortion = camera.dist
        if added_k1 is not None and added_k1[index] != 0:
            # applied after the last undistortion: for small k1 the two add up
            k1 = (camera.dist[0] if camera.dist.size else 0.0) + added_k1[index]
            distortion = np.array([k1, 0.0, 0.0, 0.0, 0.0])
        changed.append(replace(camera, K=intrinsics, dist=distortion))
    return changed


def _fit_focal_lengths(extrinsics, points3d, centred, weights, focal_lengths, free, settings):
    """:func:`adjust_focal_lengths` on ``settings.max_bundle_points`` of the points, then
    again without the observations it disowns (as :func:`_refine` does for the poses)."""
    subset = _sample_points(points3d, settings.max_bundle_points, settings.seed)
    centred, weights = centred[:, subset], weights[:, subset].copy()
    options = dict(free_focal=free, free_k1=free if settings.estimate_k1 else None,
                   loss_scale_px=settings.loss_scale_px, max_iterations=300)  # fmt: skip
    fit = adjust_focal_lengths(
        extrinsics, points3d[subset], centred, weights, focal_lengths=focal_lengths, **options
    )
    _disown_outliers(weights, fit.residuals_px, settings)
    return adjust_focal_lengths(
        fit.extrinsics, fit.points3d, centred, weights, focal_lengths=fit.focal_lengths, **options
    )


def _estimate_focal_lengths(points2d, weights, shared, cameras, estimate_focal, settings):
    """The route twice, each followed by a bundle adjustment that frees the ``estimate_focal``
    (C,) cameras' focal lengths (and k1 with ``estimate_k1``). Returns the cameras with what
    was found, their (C, P, 2) normalized observations, then what
    :func:`_estimate_with_retries` does, and the focal lengths' standard deviations (C,)."""
    n_cameras = len(cameras)
    n_points = points2d.shape[1] * points2d.shape[2]
    for _ in range(2):
        focal_lengths = np.array([camera.focal_length for camera in cameras])
        normalized = undistort_views(cameras, points2d).reshape(n_cameras, n_points, 2)
        extrinsics, pair_poses, points3d, _ = _estimate_with_retries(
            normalized, weights, shared, focal_lengths, cameras, settings
        )
        centred = normalized * focal_lengths[:, None, None]  # pixels from the principal point
        fit = _fit_focal_lengths(
            extrinsics, points3d, centred, weights, focal_lengths, estimate_focal, settings
        )
        cameras = _with_intrinsics(
            cameras, fit.focal_lengths, fit.k1 if settings.estimate_k1 else None
        )
        logger.info("focal lengths from the people: %s px", np.round(fit.focal_lengths, 1))
    focal_lengths = np.array([camera.focal_length for camera in cameras])
    normalized = undistort_views(cameras, points2d).reshape(n_cameras, n_points, 2)
    points3d, inliers = triangulate_robust(
        fit.extrinsics, normalized, weights, focal_lengths, settings.threshold_px
    )
    return cameras, normalized, fit.extrinsics, pair_poses, points3d, inliers, fit.focal_std


def calibrate(
    points2d: np.ndarray,
    intrinsics,
    confidence: np.ndarray | None = None,
    *,
    names: list[str] | None = None,
    known_extrinsics: list[tuple[np.ndarray, np.ndarray]] | None = None,
    baseline: float | None = None,
    bone_lengths: np.ndarray | None = None,
    person_height: float | None = None,
    estimate_focal: np.ndarray | None = None,
    **options,
) -> CalibrationResult:
    """Find every camera's pose from the 2D joints of a person seen by a static rig.

    Args:
        points2d: (C, F, J, 2) distorted pixel coordinates, NaN where a joint is not detected.
            Frames must be synchronised across cameras; several people may be stacked as frames.
        intrinsics: C (K, dist) pairs or :class:`Camera` objects.
        confidence: (C, F, J) detection confidences, or None for all ones.
        names: camera names; defaults to the Camera names or cam0, cam1, ...
        known_extrinsics: C (R, t) world-to-camera poses: skips the estimate and only
            triangulates.
        baseline: the known distance between cameras 0 and 1 in the unit wanted.
        bone_lengths: (16,) known bone lengths in H36M_BONES order (H36M-17 joints only).
        person_height: the person's stature (H36M-17 joints only), through average proportions.
        estimate_focal: (C,) bool: the cameras whose focal length is to be found (their K a
            guess, fx = fy, the principal point held); None: every focal length is known.
        **options: any field of :class:`CalibrationOptions`.

    Returns:
        A :class:`CalibrationResult`; ``rotations`` (C, 3, 3) and ``translations`` (C, 3) are
        world to camera with camera 0 the identity.

    Raises:
        InputShapeError, InsufficientDataError, DegenerateGeometryError,
        DisconnectedCamerasError: each naming what is wrong with the input.
    """
    # One BLAS thread: the solvers' vector operations are small, and on a busy machine
    # OpenBLAS's waiting threads made a calibration with focal lengths 6x slower (262 s
    # against 43 s beside two other processes on two cores).
    with threadpool_limits(limits=1, user_api="blas"):
        return _calibrate(
            points2d, intrinsics, confidence, names, known_extrinsics, baseline, bone_lengths,
            person_height, estimate_focal, _options(options),
        )  # fmt: skip


def _calibrate(
    points2d, intrinsics, confidence, names, known_extrinsics, baseline, bone_lengths,
    person_height, estimate_focal, settings: CalibrationOptions,
) -> CalibrationResult:  # fmt: skip
    """:func:`calibrate`'s work, with its arguments checked by it."""
    cameras = as_cameras(intrinsics)
    points2d, weights = check_calibration_input(
        points2d, cameras, confidence, settings.min_confidence, names
    )
    n_cameras, n_frames, n_joints = points2d.shape[:3]
    if names is None:
        names = [camera.name or f"cam{index}" for index, camera in enumerate(cameras)]
    cameras = [
        Camera(c.K, c.dist, width=c.width, height=c.height, name=n) for c, n in zip(cameras, names)
    ]
    focal_lengths = np.array([camera.focal_length for camera in cameras])
    normalized = undistort_views(cameras, points2d)
    normalized = normalized.reshape(n_cameras, n_frames * n_joints, 2)
    weights = weights.reshape(n_cameras, n_frames * n_joints)

    pair_poses: dict[tuple[int, int], RelativePose] = {}
    focal_std = None
    if known_extrinsics is not None:
        if len(known_extrinsics) != n_cameras:
            raise InputShapeError(
                f"known_extrinsics has {len(known_extrinsics)} poses for {n_cameras} cameras"
            )
        extrinsics = np.stack([
            np.hstack([np.asarray(R, float), np.asarray(t, float).reshape(3, 1)])
            for R, t in known_extrinsics
        ])  # fmt: skip
        scale_name = "known_extrinsics"
        points3d, inliers = triangulate_robust(
            extrinsics, normalized, weights, focal_lengths, settings.threshold_px
        )
    else:
        check_motion(points2d, names, settings.min_motion)
        seen = weights > 0
        shared = (seen[:, None] & seen[None, :]).sum(axis=-1)
        most_shared = int(shared[~np.eye(n_cameras, dtype=bool)].max())
        if most_shared < settings.min_shared:
            raise InsufficientDataError(
                f"only {most_shared} joints are seen by two views at once (best camera pair); "
                f"at least {settings.min_shared} are needed: record more frames with the person "
                "in view of several cameras"
            )
        components = connected_components(shared >= settings.min_shared)
        if len(components) > 1:
            described = "; ".join(str([names[c] for c in group]) for group in components)
            raise DisconnectedCamerasError(
                f"the cameras fall into groups that share fewer than {settings.min_shared} "
                f"joints with each other: {described}. Each camera must see the person at the "
                "same time as at least one camera of the other group"
            )
        if estimate_focal is not None and np.any(estimate_focal):
            cameras, normalized, extrinsics, pair_poses, points3d, inliers, focal_std = (
                _estimate_focal_lengths(
                    points2d.reshape(n_cameras, n_frames, n_joints, 2), weights, shared,
                    cameras, np.asarray(estimate_focal, dtype=bool), settings,
                )
            )  # fmt: skip
            focal_lengths = np.array([camera.focal_length for camera in cameras])
        else:
            extrinsics, pair_poses, points3d, inliers = _estimate_with_retries(
                normalized, weights, shared, focal_lengths, cameras, settings
            )

    if known_extrinsics is None:
        factor, scale_name = _metric_scale(
            points3d.reshape(n_frames, n_joints, 3), extrinsics, baseline, bone_lengths,
            person_height,
        )  # fmt: skip
        extrinsics[:, :, 3] *= factor
        points3d *= factor
    calibrated = [
        Camera(c.K, c.dist, e[:, :3], e[:, 3], c.width, c.height, c.name)
        for c, e in zip(cameras, extrinsics)
    ]
    errors_px = reprojection_errors(extrinsics, normalized, points3d) * focal_lengths[:, None]
    median_error = np.array([
        np.median(errors_px[c][inliers[c]]) if inliers[c].any() else np.nan
        for c in range(n_cameras)
    ])  # fmt: skip
    inlier_fraction = inliers.sum(axis=1) / np.maximum((weights > 0).sum(axis=1), 1)
    return CalibrationResult(
        calibrated,
        points3d.reshape(n_frames, n_joints, 3),
        median_error,
        inlier_fraction,
        scale_name,
        pair_poses,
        focal_std,
    )
