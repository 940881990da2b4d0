"""Undistortion of many points at once: Newton's method on OpenCV's lens model, in numpy.

OpenCV's ``undistortPoints`` runs a fixed-point iteration per point (about 12 ns per point and
iteration here, 10 iterations to 1e-10). Here Newton's method runs over thousands of points of
every camera at once in numpy: on the undistorted radius alone for radial lenses (one unknown,
not two), then on both coordinates where tangential terms move points off their ray, mostly in
float32 and finished in float64 (or not, where float32's 1e-7 is precise enough). The model is
OpenCV's radial (k1, k2, k3), rational (k4, k5, k6) and tangential (p1, p2) terms; thin-prism
and tilted-sensor models (12 and 14 coefficients) stay with OpenCV.
"""

from __future__ import annotations

import numpy as np

__all__ = ["NEWTON_COEFFICIENTS", "undistort_newton"]

# Distortion vector lengths this module solves; the others go to OpenCV.
NEWTON_COEFFICIENTS = (0, 4, 5, 8)
# Points per camera and block: a block's temporaries stay in the cores' L2 caches, where each
# numpy operation is about twice as fast per point as on arrays of 100 000 points.
_BLOCK = 8192


def _coefficients(dist: list[np.ndarray]) -> np.ndarray:
    """(8, C, 1) k1, k2, p1, p2, k3, k4, k5, k6 of C vectors of 0, 4, 5 or 8 coefficients."""
    padded = np.zeros((len(dist), 8))
    for camera, coefficients in enumerate(dist):
        padded[camera, : coefficients.size] = coefficients
    return padded.T[:, :, None]


# The functions below work in place where they can (``a *= b`` rather than ``a = a * b``): each
# new numpy temporary of a block's size costs page faults when the allocator hands its memory
# back to the system, and writing them in place made a Newton step 2.3 times faster.


def _cubic(r2: np.ndarray, a1, a2, a3) -> np.ndarray:
    """1 + a1 r^2 + a2 r^4 + a3 r^6, the numerator or denominator of the radial factor."""
    value = a3 * r2
    value += a2
    value *= r2
    value += a1
    value *= r2
    value += 1.0
    return value


def _cubic_slope(r2: np.ndarray, a1, a2, a3) -> np.ndarray:
    """a1 + 2 a2 r^2 + 3 a3 r^4, the derivative of :func:`_cubic` in r^2."""
    value = (3.0 * a3) * r2
    value += 2.0 * a2
    value *= r2
    value += a1
    return value


def _radial(r2: np.ndarray, k: np.ndarray, rational: bool) -> np.ndarray:
    """The radial factor g(r^2) = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + ...)."""
    k1, k2, _, _, k3, k4, k5, k6 = k
    factor = _cubic(r2, k1, k2, k3)
    if rational:
        factor /= _cubic(r2, k4, k5, k6)
    return factor


def _radial_and_slope(r2: np.ndarray, k: np.ndarray, rational: bool):
    """The radial factor g(r^2) and its derivative g'(r^2)."""
    k1, k2, _, _, k3, k4, k5, k6 = k
    g = _cubic(r2, k1, k2, k3)
    slope = _cubic_slope(r2, k1, k2, k3)
    if rational:  # (n / d)' = (n' - g d') / d
        denominator = _cubic(r2, k4, k5, k6)
        g /= denominator
        denominator_slope = _cubic_slope(r2, k4, k5, k6)
        denominator_slope *= g
        slope -= denominator_slope
        slope /= denominator
    return g, slope


def _newton_step(x, y, u, v, k, rational: bool, tangential: bool):
    """(dx, dy) that Newton's method subtracts from (x, y) to solve distort(x, y) = (u, v)."""
    _, _, p1, p2 = k[:4]
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    g, twice_dg = _radial_and_slope(r2, k, rational)
    twice_dg *= 2.0
    # the model's residual, x g + 2 p1 x y + p2 (r^2 + 2 x^2) - u and its y twin, and Jacobian
    error_x = x * g
    error_x -= u
    error_y = y * g
    error_y -= v
    j_xx = twice_dg * xx
    j_xx += g
    j_yy = twice_dg * yy
    j_yy += g
    j_xy = twice_dg
    j_xy *= xy
    if tangential:
        error_x += _tangential(xy, xx, r2, p1, p2)
        error_y += _tangential(xy, yy, r2, p2, p1)
        j_xx += _sum_of_products(2.0 * p1, y, 6.0 * p2, x)
        j_yy += _sum_of_products(6.0 * p1, y, 2.0 * p2, x)
        j_xy += _sum_of_products(2.0 * p1, x, 2.0 * p2, y)
    inverse_determinant = j_xx * j_yy
    inverse_determinant -= j_xy * j_xy
    np.divide(1.0, inverse_determinant, out=inverse_determinant)
    dx = _sum_of_products(j_yy, error_x, -j_xy, error_y)
    dx *= inverse_determinant
    j_xx *= error_y
    j_xy *= error_x
    j_xx -= j_xy
    j_xx *= inverse_determinant
    return dx, j_xx


def _tangential(xy, squared, r2, along, across):
    """2 along x y + across (r^2 + 2 x^2), the x term of the tangential model (y's swaps p1
    and p2 and x^2 for y^2)."""
    term = 2.0 * squared
    term += r2
    term *= across
    term += (2.0 * along) * xy
    return term


def _sum_of_products(a, b, c, d):
    """The sum of products a b + c d."""
    total = a * b
    total += c * d
    return total


def undistort_newton(
    pixels: np.ndarray,
    intrinsics: list[np.ndarray],
    dist: list[np.ndarray],
    tolerance: float = 1e-6,
    max_steps: int = 8,
    exact: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Distorted pixels of C cameras -> normalized coordinates, by Newton's method.

    Args:
        pixels: (C, N, 2) distorted pixels, NaN for missing.
        intrinsics: C (3, 3) K matrices.
        dist: C vectors of 0, 4, 5 or 8 OpenCV coefficients.
        tolerance: the last step's size, in normalized units, below which a point counts as
            solved. Newton converges quadratically: after a step of size s the error left is
            about M s^2, with M of the order of the distortion coefficients, so 1e-6 leaves
            about 1e-12 (1e-9 pixels).
        max_steps: steps before the points still moving are given up.
        exact: finish in float64, to about 1e-12. False stops at float32's own precision,
            about 1e-7 (1e-4 pixels at a focal length of 1000 px, far below any detector's
            noise), for 25-40 % less time; ``tolerance`` then does not apply.

    Returns:
        (C, N, 2) normalized coordinates, NaN where the input was not finite, and the (C, N)
        mask of finite points that did not converge (strong distortion far out in the image),
        which the caller solves another way.
    """
    sizes = {coefficients.size for coefficients in dist}
    if not sizes <= set(NEWTON_COEFFICIENTS):
        raise ValueError(f"undistort_newton takes {NEWTON_COEFFICIENTS} coefficients, got {sizes}")
    k = _coefficients(dist)
    matrices = np.asarray(intrinsics, dtype=float)
    # OpenCV's projectPoints and undistortPoints ignore K's skew entry; so does this, to stay
    # the inverse of the projection the cameras use.
    fx, cx = matrices[:, 0, 0, None], matrices[:, 0, 2, None]
    fy, cy = matrices[:, 1, 1, None], matrices[:, 1, 2, None]
    n_cameras, n_points = pixels.shape[:2]
    normalized = np.empty((n_cameras, n_points, 2))
    unsolved = np.zeros((n_cameras, n_points), dtype=bool)
    for start in range(0, n_points, _BLOCK):
        block = slice(start, start + _BLOCK)
        v = (pixels[:, block, 1] - cy) / fy
        u = (pixels[:, block, 0] - cx) / fx
        missing = ~np.isfinite(u + v)
        if missing.any():  # infinite input comes out NaN, as NaN does
            u[missing] = v[missing] = np.nan
        if k.any():
            x, y, unsolved[:, block] = _solve_block(u, v, k, tolerance, max_steps, exact)
        else:
            x, y = u, v
        normalized[:, block, 0], normalized[:, block, 1] = x, y
    return normalized, unsolved


def _radial_step(r, radius, k, rational: bool):
    """The dr that Newton's method subtracts from r to solve r g(r^2) = radius, the radial
    model along one ray from the optical axis."""
    r2 = r * r
    g, slope = _radial_and_slope(r2, k, rational)
    # f(r) = r g - radius, f'(r) = g + 2 r^2 g'
    slope *= r2
    slope *= 2.0
    slope += g
    g *= r
    g -= radius
    g /= slope
    return g


# In float32, the size of the last step below which a point counts as solved: after a step of
# size s the error left is about M s^2 (M of the order of the distortion coefficients), so 1e-4
# leaves about 1e-8, below float32's own 1e-7.
_FLOAT32_TOLERANCE = 1e-4


def _solve_block(u, v, k, tolerance, max_steps, exact: bool):
    """x, y solving distort(x, y) = (u, v) and the mask of points still moving at the end."""
    rational, tangential = bool(k[5:].any()), bool(k[2:4].any())
    # Float32 first, at half the memory traffic, from the radial correction at the distorted
    # radius (within about 1e-2 of the answer for real lenses); float32 holds 1e-7, and the
    # float64 steps after it (when exact) converge quadratically to full precision.
    radius = np.sqrt(u * u + v * v)
    radius32, k32 = radius.astype(np.float32), k.astype(np.float32)
    start = _radial(radius32 * radius32, k32, rational)
    if not tangential:
        # a radial lens moves a point along its ray from the axis: Newton's method on the
        # undistorted radius alone, one unknown instead of two; two float32 steps reach 1e-7
        def radial_step(r, radius, k):
            return (_radial_step(r, radius, k, rational),)

        r32 = radius32 / start
        r32 -= _radial_step(r32, radius32, k32, rational)
        if exact:
            r32 -= _radial_step(r32, radius32, k32, rational)
            r = r32.astype(float)
            unsolved = _polish(radial_step, [r], [radius], k, tolerance, max_steps)
        else:
            r, radius = r32, radius32
            unsolved = _polish(radial_step, [r], [radius], k32, _FLOAT32_TOLERANCE, max_steps)
        scale = np.divide(r, radius, out=np.ones_like(r), where=radius > 0)
        x, y = u * scale, v * scale
    else:
        # tangential terms move points off their ray: both coordinates, one float32 step
        def newton_step(x, y, u, v, k):
            return _newton_step(x, y, u, v, k, rational, tangential)

        u32, v32 = u.astype(np.float32), v.astype(np.float32)
        x, y = u32 / start, v32 / start
        dx, dy = _newton_step(x, y, u32, v32, k32, rational, tangential)
        x -= dx
        y -= dy
        if exact:
            x, y = x.astype(float), y.astype(float)
            unsolved = _polish(newton_step, [x, y], [u, v], k, tolerance, max_steps)
        else:
            unsolved = _polish(newton_step, [x, y], [u32, v32], k32, _FLOAT32_TOLERANCE, max_steps)
            x, y = x.astype(float), y.astype(float)
    return x, y, unsolved | (~np.isfinite(x + y) & np.isfinite(u))


def _polish(step, unknowns, knowns, k, tolerance, max_steps):
    """Newton steps on ``unknowns`` (arrays of one shape, updated in place): one over the block,
    the rest on the few points still moving (the far corners of strong lenses).

    ``step(*unknowns, *knowns, k)`` returns the steps to subtract; the result is the mask of
    points still moving after ``max_steps``.
    """
    moving = _step_in_place(step, unknowns, knowns, k, tolerance)
    if moving.any():
        at = np.nonzero(moving)
        few = [values[at] for values in unknowns]
        few_knowns = [values[at] for values in knowns]
        every_coefficient: tuple[slice | np.ndarray, ...] = (slice(None), *at)
        few_k = np.broadcast_to(k, k.shape[:1] + moving.shape)[every_coefficient]
        still = np.ones(len(at[0]), dtype=bool)
        for _ in range(max_steps - 1):
            still = _step_in_place(step, few, few_knowns, few_k, tolerance)
            if not still.any():
                break
        for values, solved in zip(unknowns, few):
            values[at] = solved
        moving[at] = still
    return moving


def _step_in_place(step, unknowns, knowns, k, tolerance) -> np.ndarray:
    """One Newton step on ``unknowns`` in place; the mask of points that moved more than
    ``tolerance`` (NaN compares False: missing points never move)."""
    moving = np.zeros(unknowns[0].shape, dtype=bool)
    for values, delta in zip(unknowns, step(*unknowns, *knowns, k)):
        values -= delta
        moving |= np.abs(delta) > tolerance
    return moving
