"""Typed helpers shared by the test modules (importable because tests/ is on sys.path)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from epipose_core.cameras.camera import Camera
from epipose_core.geometry import rotation_angle_deg
from epipose_core.synthetic import cameras_at

TARGET = np.array([0.0, 0.0, 1.0])


def ring_positions(
    n_cameras: int,
    radius: float = 4.0,
    height: float = 1.8,
    start_deg: float = 10.0,
    step_deg: float = 55.0,
) -> np.ndarray:
    """(C, 3) camera centres on an arc around the origin, ``step_deg`` apart."""
    angles = np.radians(start_deg + step_deg * np.arange(n_cameras))
    return np.column_stack(
        [radius * np.cos(angles), radius * np.sin(angles), np.full(n_cameras, height)]
    )


def rig(
    n_cameras: int, distortion: tuple[float, ...] = (0.0,) * 5, **positions: float
) -> list[Camera]:
    """``n_cameras`` look-at cameras around the target, 640 x 480, f = 550 px."""
    return cameras_at(ring_positions(n_cameras, **positions), target=TARGET, distortion=distortion)


def points_near_target(rng: np.random.Generator, n_points: int, spread: float = 0.8) -> np.ndarray:
    """(N, 3) points uniformly in a cube of half-size ``spread`` around the target."""
    return TARGET + rng.uniform(-spread, spread, size=(n_points, 3))


def extrinsics_of(cameras: list[Camera]) -> np.ndarray:
    """(C, 3, 4) [R | t] of the cameras."""
    return np.stack([camera.extrinsic_matrix for camera in cameras])


def normalized_observations(cameras: list[Camera], points3d: np.ndarray) -> np.ndarray:
    """(C, N, 2) exact normalized coordinates x/z, y/z of the points in every camera."""
    in_camera = np.stack([camera.to_camera_frame(points3d) for camera in cameras])
    return in_camera[..., :2] / in_camera[..., 2:3]


def rotation_error_deg(estimated: np.ndarray, reference: np.ndarray) -> float:
    """Angle of estimated^T reference in degrees."""
    return float(rotation_angle_deg(np.asarray(estimated).T @ np.asarray(reference)))


def angle_between_deg(first: np.ndarray, second: np.ndarray) -> float:
    """Angle between two vectors in degrees."""
    cosine = np.dot(first, second) / (np.linalg.norm(first) * np.linalg.norm(second))
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def random_rotation(rng: np.random.Generator, max_angle_deg: float = 180.0) -> np.ndarray:
    """A rotation about a random axis by a random angle up to ``max_angle_deg``."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(0.0, max_angle_deg))
    return Rotation.from_rotvec(axis * angle).as_matrix()


def pixel_reprojection_sq(
    cameras: list[Camera], points3d: np.ndarray, pixels: np.ndarray
) -> np.ndarray:
    """(N,) summed squared pixel distance between observed and reprojected points."""
    projected = np.stack([camera.project(points3d) for camera in cameras])
    return ((projected - pixels) ** 2).sum(axis=(0, 2))


# A params file with a small trainer (the image network), so a four-node pipeline run trains in
# seconds on a CPU.
SMALL_TRAINER_PARAMS = """
trainer:
  ros__parameters:
    model_kind: image
    input_size: 64
    depth_bins: 8
    batch_size: 8
    min_samples: 16
"""


def turned_about_up(joints: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(F, J, 3) world joints each turned by (F,) angles (radians) about the vertical (z)
    through its pelvis."""
    pelvis = joints[:, :1]
    turns = Rotation.from_euler("z", np.asarray(angles, dtype=float)[:, None]).as_matrix()
    return np.einsum("fij,fkj->fki", turns, joints - pelvis) + pelvis


def facing(camera: Camera, joints: np.ndarray) -> np.ndarray:
    """(F, J, 3) world joints (H36M) each turned about the vertical through its pelvis so that
    the person faces ``camera``: the hips' line across the line of sight."""
    hips = joints[:, 4] - joints[:, 1]  # right hip to left hip
    to_camera = camera.center - joints[:, 0]
    angles = np.arctan2(to_camera[:, 1], to_camera[:, 0]) - np.arctan2(hips[:, 1], hips[:, 0])
    return turned_about_up(joints, angles + np.pi / 2)
