"""A synthetic recording: a rig, a person, what a 2D detector would report, and the truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..cameras.camera import Camera
from .motion import walking_person
from .rig import ring_of_cameras

__all__ = ["SyntheticScene", "make_scene", "observe"]


def observe(
    cameras: list[Camera],
    points3d: np.ndarray,
    noise_px: float = 0.0,
    outlier_ratio: float = 0.0,
    occlusion_ratio: float = 0.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project 3D points into the cameras the way a 2D detector would report them.

    Args:
        cameras: C cameras.
        points3d: (*, J, 3) world points.
        noise_px: standard deviation of Gaussian pixel noise.
        outlier_ratio: fraction of detections replaced by a random point in the image.
        occlusion_ratio: fraction of detections dropped (NaN).
        seed: seeds the noise, outliers, occlusions and confidences.

    Returns:
        points2d (C, *, J, 2) pixels with NaN outside the image or occluded, confidence
        (C, *, J), and the outlier mask (C, *, J).
    """
    rng = np.random.default_rng(seed)
    points2d = np.stack([camera.project(points3d) for camera in cameras])
    points2d = points2d + rng.normal(scale=noise_px, size=points2d.shape)
    shape = points2d.shape[:-1]
    sizes = np.array([[camera.width, camera.height] for camera in cameras], dtype=float)
    sizes = sizes.reshape((len(cameras),) + (1,) * (points2d.ndim - 2) + (2,))
    outliers = rng.random(shape) < outlier_ratio
    random_points = rng.random(points2d.shape) * sizes
    points2d = np.where(outliers[..., None], random_points, points2d)
    inside = np.isfinite(points2d).all(-1) & (points2d >= 0).all(-1) & (points2d < sizes).all(-1)
    occluded = rng.random(shape) < occlusion_ratio
    points2d[~inside | occluded] = np.nan
    confidence = np.where(outliers, rng.uniform(0.3, 0.9, shape), rng.uniform(0.6, 1.0, shape))
    confidence[~inside | occluded] = 0.0
    return points2d, confidence, outliers & inside & ~occluded


@dataclass(frozen=True)
class SyntheticScene:
    """A generated recording with its ground truth.

    Attributes:
        cameras: C cameras with their true poses in the scene's world frame (z up, metres).
        points3d: (F, 17, 3) true joints.
        points2d: (C, F, 17, 2) detections in pixels, NaN where missing.
        confidence: (C, F, 17).
        outliers: (C, F, 17) True where a detection was replaced by a gross outlier.
    """

    cameras: list[Camera]
    points3d: np.ndarray
    points2d: np.ndarray
    confidence: np.ndarray
    outliers: np.ndarray

    @property
    def intrinsics(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(K (3, 3), dist) of each camera."""
        return [(camera.K, camera.dist) for camera in self.cameras]


def make_scene(
    n_cameras: int = 4,
    n_frames: int = 300,
    noise_px: float = 1.0,
    outlier_ratio: float = 0.0,
    occlusion_ratio: float = 0.0,
    cameras: list[Camera] | None = None,
    stature: float = 1.75,
    seed: int = 0,
    **ring_options,
) -> SyntheticScene:
    """A person walking inside a ring of cameras (or the ``cameras`` given), observed with noise,
    gross outliers and occlusion."""
    if cameras is None:
        cameras = ring_of_cameras(n_cameras, seed=seed, **ring_options)
    points3d = walking_person(n_frames, stature=stature, seed=seed)
    points2d, confidence, outliers = observe(
        cameras, points3d, noise_px, outlier_ratio, occlusion_ratio, seed=seed + 1
    )
    return SyntheticScene(cameras, points3d, points2d, confidence, outliers)
