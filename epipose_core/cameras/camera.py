"""A pinhole camera with OpenCV distortion: projection and undistortion, batched.

Conventions: ``R``, ``t`` map world points into the camera's optical frame (x right, y down,
z forward), ``x_cam = R @ x_world + t``. Pixel coordinates follow OpenCV (origin at the centre of
the top-left pixel). Missing points are NaN in and NaN out.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ..shapes import check_shape
from .distortion import NEWTON_COEFFICIENTS, undistort_newton

__all__ = ["Camera", "as_cameras", "check_distortion", "undistort_views"]

# OpenCV 4 has undistortPointsIter; OpenCV 5 folded its criteria into undistortPoints.
_UNDISTORT_ITERATIVE = getattr(cv2, "undistortPointsIter", cv2.undistortPoints)
_ZERO3 = np.zeros(3)
# Below this many points in a call, OpenCV's per-point loop beats Newton's hundred-odd numpy
# calls (17 points: 6 us against 130 us; 1000: even; 10 000: 2.1 ms against 1.1 ms).
_NEWTON_MIN_POINTS = 2048


def _as_matrix(value, shape: tuple[int, ...], name: str) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    check_shape(array, str(shape), name)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} holds NaN or infinite values: {array.tolist()}")
    return array


@dataclass(frozen=True)
class Camera:
    """Intrinsics, OpenCV distortion and the world-to-camera pose of one camera.

    Attributes:
        K: (3, 3) intrinsic matrix in pixels.
        dist: (n,) OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]), n may be 0.
        R: (3, 3) world-to-camera rotation.
        t: (3,) world-to-camera translation.
        width, height: image size in pixels, 0 when unknown.
        name: the camera's name (its topic namespace in ROS).
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    width: int = 0
    height: int = 0
    name: str = ""

    def __post_init__(self):
        object.__setattr__(self, "K", _as_matrix(self.K, (3, 3), "K"))
        dist = np.asarray(self.dist, dtype=float).reshape(-1)
        if dist.size not in (0, 4, 5, 8, 12, 14):
            raise ValueError(f"dist must hold 0, 4, 5, 8, 12 or 14 coefficients, got {dist.size}")
        if not np.all(np.isfinite(dist)):
            raise ValueError(f"dist holds NaN or infinite values: {dist.tolist()}")
        object.__setattr__(self, "dist", dist)
        rotation = _as_matrix(self.R, (3, 3), "R")
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6):
            raise ValueError("R is not a rotation matrix (R @ R.T != I)")
        object.__setattr__(self, "R", rotation)
        object.__setattr__(self, "t", _as_matrix(np.reshape(self.t, -1), (3,), "t"))

    @property
    def focal_length(self) -> float:
        """Mean focal length in pixels, the scale between normalized and pixel errors."""
        return float(0.5 * (self.K[0, 0] + self.K[1, 1]))

    @property
    def center(self) -> np.ndarray:
        """(3,) the camera's position in world coordinates."""
        return -self.R.T @ self.t

    @property
    def extrinsic_matrix(self) -> np.ndarray:
        """(3, 4) [R | t], the projection in normalized coordinates."""
        return np.hstack([self.R, self.t[:, None]])

    @property
    def projection_matrix(self) -> np.ndarray:
        """(3, 4) K [R | t] for undistorted pixels."""
        return self.K @ self.extrinsic_matrix

    def with_pose(self, R: np.ndarray, t: np.ndarray) -> Camera:
        """The same camera (intrinsics, distortion, size, name) at another world-to-camera
        pose: R (3, 3), t (3,)."""
        return replace(self, R=R, t=t)

    def transformed(self, scale: float, rotation: np.ndarray, translation) -> Camera:
        """The same camera after the world moves by X' = scale * rotation @ X + translation."""
        new_rotation = self.R @ np.asarray(rotation, dtype=float).T
        return replace(self, R=new_rotation, t=scale * self.t - new_rotation @ translation)

    def to_camera_frame(self, points3d: np.ndarray) -> np.ndarray:
        """(*, 3) world points -> (*, 3) points in this camera's optical frame."""
        return np.asarray(points3d, dtype=float) @ self.R.T + self.t

    def project(self, points3d: np.ndarray) -> np.ndarray:
        """Project world points to distorted pixels.

        Args:
            points3d: (*, 3) world points, NaN for missing.

        Returns:
            (*, 2) pixels; NaN for missing points and for points at or behind the camera.
        """
        points3d = np.asarray(points3d, dtype=float)
        check_shape(points3d, "(*, 3)", "points3d")
        flat = points3d.reshape(-1, 3)
        pixels = np.full((flat.shape[0], 2), np.nan)
        in_camera = self.to_camera_frame(flat)
        depth = in_camera[:, 2]
        visible = np.isfinite(depth) & (depth > 1e-9)
        if visible.any():
            # The pose is applied here rather than passed to projectPoints as a rotation
            # vector: cv2.Rodrigues returns a zero vector for rotations of 1e-5 rad or less.
            projected, _ = cv2.projectPoints(
                np.ascontiguousarray(in_camera[visible]), _ZERO3, _ZERO3, self.K, self.dist
            )
            pixels[visible] = projected.reshape(-1, 2)
        return pixels.reshape(points3d.shape[:-1] + (2,))

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted pixels -> normalized image coordinates (x/z, y/z).

        Args:
            pixels: (*, 2), NaN for missing.

        Returns:
            (*, 2) normalized coordinates, NaN where the input was missing.
        """
        pixels = np.asarray(pixels, dtype=float)
        check_shape(pixels, "(*, 2)", "pixels")
        return undistort_views([self], pixels[None])[0]

    def _undistort_opencv(self, pixels: np.ndarray) -> np.ndarray:
        """(N, 2) finite distorted pixels -> (N, 2) normalized, by OpenCV's iteration."""
        if len(pixels) == 0:
            return np.empty((0, 2))
        # The iterative solver converges where plain undistortPoints stops early for strong
        # distortion near the image border.
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10)
        return _UNDISTORT_ITERATIVE(
            np.ascontiguousarray(pixels).reshape(-1, 1, 2),
            self.K,
            self.dist,
            R=None,
            P=None,
            criteria=criteria,
        ).reshape(-1, 2)

    def normalized_to_pixels(self, normalized: np.ndarray) -> np.ndarray:
        """(*, 2) normalized coordinates -> (*, 2) undistorted pixels."""
        normalized = np.asarray(normalized, dtype=float)
        return normalized @ self.K[:2, :2].T + self.K[:2, 2]


def as_cameras(cameras) -> list[Camera]:
    """Accept a calibration result, Camera objects or (K, dist[, R, t]) tuples.

    Returns:
        A list of :class:`Camera`.
    """
    if hasattr(cameras, "cameras"):
        cameras = cameras.cameras
    result = []
    for index, camera in enumerate(cameras):
        if isinstance(camera, Camera):
            result.append(camera)
            continue
        try:
            parts = tuple(camera)
        except TypeError as error:
            raise TypeError(
                f"camera {index} must be a Camera or a (K, dist[, R, t]) tuple, got {type(camera)}"
            ) from error
        if len(parts) == 2:
            result.append(Camera(K=parts[0], dist=parts[1]))
        elif len(parts) == 4:
            result.append(Camera(K=parts[0], dist=parts[1], R=parts[2], t=parts[3]))
        else:
            raise ValueError(
                f"camera {index} must be a (K, dist) or (K, dist, R, t) tuple, "
                f"got {len(parts)} items"
            )
    return result


def undistort_views(cameras: list[Camera], pixels: np.ndarray, exact: bool = True) -> np.ndarray:
    """Every camera's distorted pixels -> normalized coordinates, in one batch where it can.

    Args:
        cameras: C cameras.
        pixels: (C, *, 2) distorted pixels, NaN for missing.
        exact: to about 1e-12; False takes float32's 1e-7 (1e-4 px at f = 1000 px) for large
            batches, which Newton's method solves 25-40 % faster (see :func:`undistort_newton`).

    Returns:
        (C, *, 2) normalized coordinates, NaN where the input was missing.
    """
    pixels = np.asarray(pixels, dtype=float)
    flat = pixels.reshape(len(cameras), -1, 2)
    enough = flat.shape[0] * flat.shape[1] >= _NEWTON_MIN_POINTS
    newton = [c for c, camera in enumerate(cameras)
              if enough and camera.dist.size in NEWTON_COEFFICIENTS]  # fmt: skip
    normalized = np.full_like(flat, np.nan)
    if newton:
        # a slice, not a copy, where every camera goes (the large batches)
        which = slice(None) if len(newton) == len(cameras) else newton
        normalized[which], unsolved = undistort_newton(
            flat[which],
            [cameras[c].K for c in newton],
            [cameras[c].dist for c in newton],
            exact=exact,
        )
    # OpenCV: thin-prism or tilted-sensor lenses, calls of few points, and the points Newton
    # did not solve
    for c, camera in enumerate(cameras):
        if c in newton:
            todo = unsolved[newton.index(c)]
        else:
            todo = np.isfinite(flat[c]).all(axis=-1)
        if todo.any():
            normalized[c, todo] = camera._undistort_opencv(flat[c, todo])
    return normalized.reshape(pixels.shape)


def check_distortion(camera: Camera, max_factor: float = 10.0) -> None:
    """Raise ValueError when the camera's distortion moves image points implausibly far.

    The distortion is applied to a grid of normalized points over the image (its size, or twice
    the principal point when the size is unknown, through K): every point must stay finite and
    within a factor ``max_factor`` of its distance from the optical axis. Real lenses, wide ones
    included, stay far inside that; a coefficient such as k1 = 1e6 does not, and would make
    undistortion and calibration return NaN.

    Raises:
        ValueError: naming the coefficients and the factor found.
    """
    if camera.dist.size == 0 or not np.any(camera.dist):
        return
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    width = camera.width or 2 * cx
    height = camera.height or 2 * cy
    if width <= 0 or height <= 0:
        width, height = 2 * fx, 2 * fy  # no idea of the image: the central 90 degrees
    xs = np.linspace(-cx / fx, (width - cx) / fx, 9)
    ys = np.linspace(-cy / fy, (height - cy) / fy, 9)
    grid = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    radius = np.linalg.norm(grid, axis=1)
    grid, radius = grid[radius > 1e-6], radius[radius > 1e-6]
    points = np.column_stack([grid, np.ones(len(grid))])
    with np.errstate(all="ignore"):
        distorted, _ = cv2.projectPoints(points, _ZERO3, _ZERO3, np.eye(3), camera.dist)
        factor = np.linalg.norm(distorted.reshape(-1, 2), axis=1) / radius
    worst = float(np.nanmax(np.abs(np.log(factor)))) if np.isfinite(factor).all() else np.inf
    if not worst <= np.log(max_factor):
        found = "non-finite points" if not np.isfinite(worst) else f"a factor {np.exp(worst):.3g}"
        raise ValueError(
            f"distortion {camera.dist.tolist()} moves points of the image by {found} in their "
            f"distance from the optical axis (more than {max_factor:g} is not a real lens)"
        )
