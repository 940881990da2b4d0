"""Triangulation of many points at once: linear (DLT), optimal two-view, vector median, robust.

The functions below work in normalized image coordinates (undistorted, divided by K) with
(C, 3, 4) extrinsic matrices [R | t]; :func:`triangulate` in ``__init__`` wraps them for pixels.
Everything is batched over points with numpy: there is no Python loop per point.
"""

from __future__ import annotations

from itertools import combinations

import numpy as np

from .rotations import skew_matrix

__all__ = [
    "essential_between",
    "project_normalized",
    "reprojection_errors",
    "triangulate_dlt",
    "triangulate_polynomial",
    "triangulate_median",
    "triangulate_robust",
]


# Points per block of the DLT: its temporaries stay in the core's L2 cache.
_BLOCK = 16384


def _check(extrinsics: np.ndarray, normalized: np.ndarray, weights: np.ndarray | None):
    extrinsics = np.asarray(extrinsics, dtype=float)
    normalized = np.asarray(normalized, dtype=float)
    if extrinsics.ndim != 3 or extrinsics.shape[1:] != (3, 4):
        raise ValueError(f"extrinsics must be (C, 3, 4), got {extrinsics.shape}")
    if (
        normalized.ndim != 3
        or normalized.shape[0] != extrinsics.shape[0]
        or (normalized.shape[-1] != 2)
    ):
        raise ValueError(
            f"points must be (C, N, 2) with C = {extrinsics.shape[0]} cameras, "
            f"got {normalized.shape}"
        )
    # One sum tells both coordinates finite (an overflow to inf counts as missing too).
    valid = np.isfinite(normalized[..., 0] + normalized[..., 1])
    if weights is None:
        weights = valid.astype(float)
    else:
        weights = np.asarray(weights, dtype=float)
        if weights.shape != normalized.shape[:2]:
            raise ValueError(f"weights must be {normalized.shape[:2]}, got {weights.shape}")
        weights = np.where(valid & np.isfinite(weights), np.clip(weights, 0.0, None), 0.0)
    return extrinsics, normalized, weights


def project_normalized(extrinsics: np.ndarray, points3d: np.ndarray) -> np.ndarray:
    """Project world points into every camera.

    Args:
        extrinsics: (C, 3, 4) [R | t].
        points3d: (N, 3).

    Returns:
        (C, N, 2) normalized coordinates, NaN behind a camera or for missing points.
    """
    homogeneous = np.concatenate([points3d, np.ones(points3d.shape[:-1] + (1,))], axis=-1)
    in_camera = homogeneous @ np.swapaxes(extrinsics, 1, 2)  # (C, N, 3)
    depth = in_camera[..., 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        projected = in_camera[..., :2] / depth
    return np.where(depth > 1e-12, projected, np.nan)


def reprojection_errors(
    extrinsics: np.ndarray, normalized: np.ndarray, points3d: np.ndarray
) -> np.ndarray:
    """(C, N) distance between observed and reprojected points, in normalized units."""
    return np.linalg.norm(project_normalized(extrinsics, points3d) - normalized, axis=-1)


def triangulate_dlt(
    extrinsics: np.ndarray, normalized: np.ndarray, weights: np.ndarray | None = None
) -> np.ndarray:
    """Confidence-weighted linear triangulation from any number of views.

    Each view contributes the two rows of x P3 - P1, y P3 - P2 scaled by its weight; with the
    homogeneous coordinate fixed to 1 (Hartley & Zisserman's inhomogeneous method) the point
    solves a 3x3 normal system. The normal matrices of a block of points come from one matrix
    product and are solved in closed form, so there is no per-point LAPACK call.

    Args:
        extrinsics: (C, 3, 4).
        normalized: (C, N, 2), NaN where a camera does not see the point.
        weights: (C, N) confidences or None for equal weights.

    Returns:
        (N, 3), NaN where fewer than two views have positive weight.
    """
    extrinsics, normalized, weights = _check(extrinsics, normalized, weights)
    n_cameras, n_points = normalized.shape[:2]
    # the sum over cameras inside one matrix product: (9, 4C) @ (4C, B)
    basis = np.moveaxis(_normal_basis(extrinsics), 0, 1).reshape(len(_UPPER), 4 * n_cameras)
    points = np.empty((n_points, 3))
    for start in range(0, n_points, _BLOCK):
        block = slice(start, start + _BLOCK)
        features = _view_features(normalized[:, block], weights[:, block])
        normal = _product_on_one_core(basis, features.reshape(4 * n_cameras, -1))
        points[block] = _solve_normal(normal, (weights[:, block] > 0).sum(axis=0))
    return points


# OpenBLAS splits a product of more than 2^18 multiply-adds over threads and waits for them:
# on a 2-core machine where another process is busy, that wait cost 45 ms of a 52 ms DLT.
_SINGLE_THREAD_MULTIPLY_ADDS = 2**18


def _product_on_one_core(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(M, K) @ (K, N) -> (M, N), in column spans small enough for OpenBLAS to run on one
    thread."""
    span = max(1, _SINGLE_THREAD_MULTIPLY_ADDS // (left.shape[0] * left.shape[1]) - 1)
    product = np.empty((left.shape[0], right.shape[1]))
    for start in range(0, right.shape[1], span):
        np.matmul(left, right[:, start : start + span], out=product[:, start : start + span])
    return product


def _view_features(normalized: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(C, 4, N) per-view features of the DLT normal matrices (see :func:`_normal_basis`),
    zero for a view of zero weight; normalized (C, N, 2), weights (C, N)."""
    # in place: each new temporary of a block's size costs page faults (see distortion.py)
    x, y = normalized[..., 0], normalized[..., 1]
    features = np.empty((weights.shape[0], 4, weights.shape[1]))
    squared = features[:, 3]
    np.multiply(weights, weights, out=squared)
    np.multiply(x, squared, out=features[:, 1])
    np.multiply(y, squared, out=features[:, 2])
    np.multiply(features[:, 1], x, out=features[:, 0])
    features[:, 0] += features[:, 2] * y
    # a missing point is NaN, and NaN times a zero weight is still NaN
    np.copyto(features[:, :3], 0.0, where=~(weights > 0)[:, None, :])
    return features


# The entries of a symmetric 4x4 normal matrix its solve reads (row-major flat indices):
# the upper triangle of the 3x3 block and the first three of the last column.
_UPPER = [0, 1, 2, 3, 5, 6, 7, 10, 11]


def _normal_basis(extrinsics: np.ndarray) -> np.ndarray:
    """(C, 9, 4) basis of the DLT normal matrices: view c's term of the ``_UPPER`` entries of a
    point's 4x4 normal matrix is basis[c] @ features[c, :, n], and a set of views' matrix the
    sum of their terms.

    The normal matrix of the rows w (x P3 - P1), w (y P3 - P2) is
    w^2 [(x^2 + y^2) Q + x S + y T + U] with per-camera constant 4x4 matrices Q, S, T, U.
    """
    first, second, third = extrinsics[:, 0], extrinsics[:, 1], extrinsics[:, 2]

    def outer(u, v):
        return (u[:, :, None] * v[:, None, :]).reshape(-1, 16)

    return np.stack(
        [
            outer(third, third),
            -(outer(third, first) + outer(first, third)),
            -(outer(third, second) + outer(second, third)),
            outer(first, first) + outer(second, second),
        ],
        axis=-1,
    )[:, _UPPER]  # fmt: skip


def _solve_normal(normal: np.ndarray, n_views: np.ndarray) -> np.ndarray:
    """(N, 3) points of the (9, N) ``_UPPER`` entries of DLT normal matrices, NaN where fewer
    than two of the (N,) ``n_views`` saw the point or the system is degenerate."""
    m00, m01, m02, b0, m11, m12, b1, m22, b2 = normal
    # Adjugate of the symmetric 3x3 block, for the inhomogeneous solution with w = 1.
    c00, c01, c02 = (
        _minor(m11, m22, m12, m12),
        _minor(m02, m12, m01, m22),
        _minor(m01, m12, m02, m11),
    )
    c11, c12, c22 = (
        _minor(m00, m22, m02, m02),
        _minor(m01, m02, m00, m12),
        _minor(m00, m11, m01, m01),
    )
    determinant = m00 * c00
    determinant += m01 * c01
    determinant += m02 * c02
    points = np.empty((normal.shape[1], 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = np.divide(-1.0, determinant)
        for axis, (first, second, third) in enumerate(
            ((c00, c01, c02), (c01, c11, c12), (c02, c12, c22))
        ):
            coordinate = first * b0
            coordinate += second * b1
            coordinate += third * b2
            np.multiply(coordinate, inverse, out=points[:, axis])
        trace = m00 + m11 + m22
        solvable = (n_views >= 2) & (np.abs(determinant) > 1e-12 * trace * trace * trace)
    points[~solvable] = np.nan
    return points


def _minor(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The difference of products a b - c d, with one temporary."""
    value = a * b
    value -= c * d
    return value


def essential_between(extrinsic1: np.ndarray, extrinsic2: np.ndarray) -> np.ndarray:
    """(3, 3) E with x2^T E x1 = 0 for normalized points of two cameras."""
    rotation = extrinsic2[:, :3] @ extrinsic1[:, :3].T
    translation = extrinsic2[:, 3] - rotation @ extrinsic1[:, 3]
    return skew_matrix(translation) @ rotation


def _polymul(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Batched product of polynomials with coefficients in increasing powers: (N, a), (N, b)."""
    result = np.zeros((first.shape[0], first.shape[1] + second.shape[1] - 1))
    for power in range(second.shape[1]):
        result[:, power : power + first.shape[1]] += first * second[:, power : power + 1]
    return result


def _optimal_correction(
    fundamental: np.ndarray, points1: np.ndarray, points2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Hartley-Sturm: the closest point pairs that satisfy the epipolar constraint exactly.

    Minimises the summed squared image distances through the degree-6 polynomial of
    Hartley & Zisserman, Multiple View Geometry, algorithm 12.1, for all points at once.

    Args:
        fundamental: (3, 3) with x2^T F x1 = 0.
        points1: (N, 2) in the coordinates F is expressed in.
        points2: (N, 2) likewise, in view 2.

    Returns:
        Corrected (N, 2) points for both views.
    """
    n_points = points1.shape[0]
    translate1 = np.tile(np.eye(3), (n_points, 1, 1))
    translate1[:, :2, 2] = -points1
    translate2 = np.tile(np.eye(3), (n_points, 1, 1))
    translate2[:, :2, 2] = -points2
    inverse1, inverse2 = np.linalg.inv(translate1), np.linalg.inv(translate2)
    moved = np.transpose(inverse2, (0, 2, 1)) @ fundamental @ inverse1

    _, _, vt = np.linalg.svd(moved)
    epipole1 = vt[:, 2, :]
    _, _, vt_t = np.linalg.svd(np.transpose(moved, (0, 2, 1)))
    epipole2 = vt_t[:, 2, :]
    epipole1 = epipole1 / np.linalg.norm(epipole1[:, :2], axis=1, keepdims=True)
    epipole2 = epipole2 / np.linalg.norm(epipole2[:, :2], axis=1, keepdims=True)

    def rotation_to_axis(epipole):
        rotation = np.zeros((n_points, 3, 3))
        rotation[:, 0, 0], rotation[:, 0, 1] = epipole[:, 0], epipole[:, 1]
        rotation[:, 1, 0], rotation[:, 1, 1] = -epipole[:, 1], epipole[:, 0]
        rotation[:, 2, 2] = 1.0
        return rotation

    rotation1, rotation2 = rotation_to_axis(epipole1), rotation_to_axis(epipole2)
    rotated = rotation2 @ moved @ np.transpose(rotation1, (0, 2, 1))
    f1, f2 = epipole1[:, 2], epipole2[:, 2]
    a, b = rotated[:, 1, 1], rotated[:, 1, 2]
    c, d = rotated[:, 2, 1], rotated[:, 2, 2]

    line_a = np.stack([b, a], axis=1)  # a t + b
    line_c = np.stack([d, c], axis=1)  # c t + d
    quadratic = _polymul(line_a, line_a) + (f2**2)[:, None] * _polymul(line_c, line_c)
    term1 = _polymul(np.tile([[0.0, 1.0]], (n_points, 1)), _polymul(quadratic, quadratic))
    one_plus = np.stack([np.ones(n_points), np.zeros(n_points), f1**2], axis=1)
    term2 = (a * d - b * c)[:, None] * _polymul(
        _polymul(one_plus, one_plus), _polymul(line_a, line_c)
    )
    polynomial = np.zeros((n_points, 7))
    polynomial[:, : term1.shape[1]] += term1
    polynomial -= term2

    # Roots as eigenvalues of the batched companion matrix; a vanishing leading coefficient
    # sends a root to infinity, which the t = inf candidate below covers.
    scale = np.abs(polynomial).max(axis=1, keepdims=True) + 1e-300
    leading = polynomial[:, 6:7]
    leading = np.where(np.abs(leading) < 1e-12 * scale, 1e-12 * scale, leading)
    companion = np.zeros((n_points, 6, 6))
    companion[:, 1:, :-1] = np.eye(5)
    companion[:, :, -1] = -polynomial[:, :6] / leading
    candidates = np.real(np.linalg.eigvals(companion))  # (N, 6)

    def cost(t):
        return t**2 / (1 + (f1[:, None] * t) ** 2) + (c[:, None] * t + d[:, None]) ** 2 / (
            (a[:, None] * t + b[:, None]) ** 2 + (f2[:, None] * (c[:, None] * t + d[:, None])) ** 2
        )

    costs = cost(candidates)
    with np.errstate(divide="ignore", invalid="ignore"):
        cost_infinity = 1.0 / f1**2 + c**2 / (a**2 + f2**2 * c**2)
    best = np.argmin(np.nan_to_num(costs, nan=np.inf), axis=1)
    t_best = candidates[np.arange(n_points), best]
    use_infinity = cost_infinity < costs[np.arange(n_points), best]

    line1 = np.stack([t_best * f1, np.ones(n_points), -t_best], axis=1)
    line2 = np.stack([-f2 * (c * t_best + d), a * t_best + b, c * t_best + d], axis=1)
    line1[use_infinity] = np.stack([f1, np.zeros(n_points), -np.ones(n_points)], 1)[use_infinity]
    line2[use_infinity] = np.stack([-f2 * c, a, c], axis=1)[use_infinity]

    def closest_to_origin(line):
        lam, mu, nu = line[:, 0], line[:, 1], line[:, 2]
        return np.stack([-lam * nu, -mu * nu, lam**2 + mu**2], axis=1)

    corrected1 = (
        inverse1 @ np.transpose(rotation1, (0, 2, 1)) @ closest_to_origin(line1)[..., None]
    )
    corrected2 = (
        inverse2 @ np.transpose(rotation2, (0, 2, 1)) @ closest_to_origin(line2)[..., None]
    )
    corrected1, corrected2 = corrected1[..., 0], corrected2[..., 0]
    return corrected1[:, :2] / corrected1[:, 2:3], corrected2[:, :2] / corrected2[:, 2:3]


def triangulate_polynomial(
    extrinsics: np.ndarray,
    normalized: np.ndarray,
    intrinsics: np.ndarray | None = None,
) -> np.ndarray:
    """The paper's optimal two-view triangulation (Hartley & Sturm 1997).

    The image points are first moved to the nearest pair that satisfies the epipolar constraint,
    minimising the squared distance in pixels when ``intrinsics`` are given, then intersected.

    Args:
        extrinsics: (2, 3, 4).
        normalized: (2, N, 2), NaN where missing.
        intrinsics: (2, 3, 3) K matrices, or None to measure distance in normalized units.

    Returns:
        (N, 3), NaN where either view is missing.
    """
    extrinsics, normalized, weights = _check(extrinsics, normalized, None)
    if extrinsics.shape[0] != 2:
        raise ValueError(f"polynomial triangulation takes exactly 2 views, got {len(extrinsics)}")
    points = np.full((normalized.shape[1], 3), np.nan)
    both = (weights > 0).all(axis=0)
    if not both.any():
        return points
    if intrinsics is None:
        intrinsics = np.tile(np.eye(3), (2, 1, 1))
    intrinsics = np.asarray(intrinsics, dtype=float)
    essential = essential_between(extrinsics[0], extrinsics[1])
    fundamental = np.linalg.inv(intrinsics[1]).T @ essential @ np.linalg.inv(intrinsics[0])
    pixels = [normalized[view, both] @ intrinsics[view, :2, :2].T + intrinsics[view, :2, 2]
              for view in range(2)]  # fmt: skip
    corrected = _optimal_correction(fundamental, pixels[0], pixels[1])
    corrected_normalized = np.stack(
        [
            (corrected[view] - intrinsics[view, :2, 2]) @ np.linalg.inv(intrinsics[view, :2, :2]).T
            for view in range(2)
        ]  # fmt: skip
    )
    points[both] = triangulate_dlt(extrinsics, corrected_normalized)
    return points


def _vector_median(candidates: np.ndarray) -> np.ndarray:
    """(M, N, 3) candidates with NaN -> (N, 3): per point, the candidate with the least summed
    distance to the other candidates (the vector median of Astola et al. 1990)."""
    distances = np.linalg.norm(candidates[:, None] - candidates[None, :], axis=-1)  # (M, M, N)
    valid = np.isfinite(candidates).all(axis=-1)  # (M, N)
    summed = np.nansum(np.where(valid[None] & valid[:, None], distances, 0.0), axis=1)
    summed = np.where(valid, summed, np.inf)
    best = np.argmin(summed, axis=0)
    result = candidates[best, np.arange(candidates.shape[1])]
    result[~valid.any(axis=0)] = np.nan
    return result


def triangulate_median(
    extrinsics: np.ndarray,
    normalized: np.ndarray,
    intrinsics: np.ndarray | None = None,
) -> np.ndarray:
    """The paper's route for more than two views: the vector median of the optimal two-view
    triangulations of every camera pair.

    Args:
        extrinsics: (C, 3, 4).
        normalized: (C, N, 2), NaN where a view misses a point.
        intrinsics: (C, 3, 3) or None.

    Returns:
        (N, 3), NaN where fewer than two views see the point.
    """
    extrinsics, normalized, _ = _check(extrinsics, normalized, None)
    n_cameras = extrinsics.shape[0]
    if intrinsics is None:
        intrinsics = np.tile(np.eye(3), (n_cameras, 1, 1))
    intrinsics = np.asarray(intrinsics, dtype=float)
    pairs = list(combinations(range(n_cameras), 2))
    candidates = np.stack([
        triangulate_polynomial(extrinsics[[i, j]], normalized[[i, j]], intrinsics[[i, j]])
        for i, j in pairs
    ])  # fmt: skip
    return _vector_median(candidates)


def _best_pair_inliers(extrinsics, normalized, weights, focal_lengths, threshold_px, pairs):
    """(C, N) the views that agree with the best of every camera pair's proposal per point.

    All pairs at once: each view's DLT term is computed once and a pair's normal matrix is
    the sum of its two, so the P pair proposals of N points are one (P N, 4, 4) solve and one
    reprojection, instead of P DLTs.
    """
    n_cameras, n_points = normalized.shape[:2]
    first, second = np.array(pairs).T
    features = _view_features(normalized, weights)
    terms = np.einsum("cmk,ckn->mcn", _normal_basis(extrinsics), features)  # (9, C, N)
    proposals = _solve_normal(
        (terms[:, first] + terms[:, second]).reshape(len(_UPPER), -1),
        ((weights[first] > 0).astype(int) + (weights[second] > 0)).reshape(-1),
    )  # (P N, 3)
    observed = np.broadcast_to(normalized[:, None], (n_cameras, len(pairs), n_points, 2))
    errors = reprojection_errors(
        extrinsics, observed.reshape(n_cameras, -1, 2), proposals
    ).reshape(n_cameras, len(pairs), n_points)
    errors = errors * focal_lengths[:, :, None]
    agree = (weights[:, None] > 0) & (errors < threshold_px)  # (C, P, N)
    # Ties in summed confidence go to the proposal with the smaller residuals.
    score = (weights[:, None] * agree).sum(axis=0) - 1e-3 * np.where(
        agree, errors / threshold_px, 0.0
    ).sum(axis=0)
    pair_index, point_index = np.arange(len(pairs))[:, None], np.arange(n_points)
    own = agree[first[:, None], pair_index, point_index] & agree[second[:, None], pair_index,
                                                                 point_index]  # fmt: skip
    score = np.where(own, score, -np.inf)  # (P, N)
    best = np.argmax(score, axis=0)  # the first of equal scores, as a loop over pairs keeps
    found = np.isfinite(score[best, point_index])
    return agree[:, best, point_index] & found


def triangulate_robust(
    extrinsics: np.ndarray,
    normalized: np.ndarray,
    weights: np.ndarray | None = None,
    focal_lengths: np.ndarray | None = None,
    threshold_px: float = 8.0,
    chunk_size: int = 4096,
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulation that drops the views that disagree.

    Every camera pair proposes a point; the proposal that the most confident views agree with
    (reprojection within ``threshold_px``) wins, and the agreeing views give the final weighted
    DLT. One wrong detection therefore cannot drag the point, as long as two views agree.

    Args:
        extrinsics: (C, 3, 4).
        normalized: (C, N, 2), NaN where a view misses a point.
        weights: (C, N) or None.
        focal_lengths: (C,) pixels per normalized unit, to apply the threshold in pixels.
        threshold_px: the reprojection error above which a view counts as disagreeing.
        chunk_size: points solved at a time, which bounds the memory used.

    Returns:
        points (N, 3) (NaN where no two views agree) and the inlier mask (C, N).
    """
    extrinsics, normalized, weights = _check(extrinsics, normalized, weights)
    n_cameras, n_points = normalized.shape[:2]
    if focal_lengths is None:
        focal_lengths = np.ones(n_cameras)
    focal_lengths = np.asarray(focal_lengths, dtype=float)[:, None]
    points = np.full((n_points, 3), np.nan)
    inliers = np.zeros((n_cameras, n_points), dtype=bool)
    if n_cameras == 2:
        points = triangulate_dlt(extrinsics, normalized, weights)
        errors = reprojection_errors(extrinsics, normalized, points) * focal_lengths
        inliers = (weights > 0) & (errors < threshold_px)
        points[~inliers.all(axis=0)] = np.nan
        return points, inliers
    pairs = list(combinations(range(n_cameras), 2))
    for start in range(0, n_points, chunk_size):
        span = slice(start, min(start + chunk_size, n_points))
        chunk_points, chunk_weights = normalized[:, span], weights[:, span]
        # Where every view agrees with the all-view point, there is no view to leave out:
        # only the others go through the search over camera pairs.
        chunk_result = triangulate_dlt(extrinsics, chunk_points, chunk_weights)
        errors = reprojection_errors(extrinsics, chunk_points, chunk_result) * focal_lengths
        seen = chunk_weights > 0
        best_inliers = seen & (errors < threshold_px)
        settled = (best_inliers == seen).all(axis=0) & np.isfinite(chunk_result).all(axis=1)
        disputed = np.flatnonzero(~settled)
        if len(disputed):
            chunk_result[disputed], best_inliers[:, disputed] = _without_disagreeing_views(
                extrinsics, chunk_points[:, disputed], chunk_weights[:, disputed],
                focal_lengths, threshold_px, pairs,
            )  # fmt: skip
        chunk_result[best_inliers.sum(axis=0) < 2] = np.nan
        points[span], inliers[:, span] = chunk_result, best_inliers
    return points, inliers


def _without_disagreeing_views(extrinsics, normalized, weights, focal_lengths, threshold_px,
                               pairs):  # fmt: skip
    """(N, 3) points and (C, N) inliers: the best pair proposal's agreeing views, refined."""
    best_inliers = _best_pair_inliers(
        extrinsics, normalized, weights, focal_lengths, threshold_px, pairs
    )
    result = triangulate_dlt(extrinsics, normalized, weights * best_inliers)
    # A second pass lets the refined point admit views the pair proposal just missed.
    errors = reprojection_errors(extrinsics, normalized, result) * focal_lengths
    refined_inliers = (weights > 0) & (errors < threshold_px)
    enough = refined_inliers.sum(axis=0) >= 2
    refined = triangulate_dlt(extrinsics, normalized, weights * refined_inliers)
    result[enough] = refined[enough]
    best_inliers[:, enough] = refined_inliers[:, enough]
    return result, best_inliers
