"""Camera rigs for synthetic scenes: cameras looking at a point, a ring of them."""

from __future__ import annotations

import numpy as np

from ..cameras.camera import Camera

__all__ = ["cameras_at", "look_at", "ring_of_cameras", "rolled"]


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R (3, 3), t (3,)) of a camera at ``position`` looking at ``target``,
    with the image's y axis pointing away from ``up``."""
    position, target, up = (np.asarray(v, dtype=float) for v in (position, target, up))
    forward = target - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("the viewing direction is parallel to 'up'; choose another up vector")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    return rotation, -rotation @ position


def cameras_at(
    positions,
    target=(0.0, 0.0, 1.0),
    image_size: tuple[int, int] = (640, 480),
    focal_px: float = 550.0,
    distortion=(-0.05, 0.01, 0.0, 0.0, 0.0),
    names: list[str] | None = None,
) -> list[Camera]:
    """Cameras at arbitrary positions, all looking at ``target``.

    Args:
        positions: (C, 3) camera centres in the world frame.
        target: (3,) the world point every camera looks at.
        image_size: (width, height) in pixels.
        focal_px: every camera's focal length in pixels (the principal point is the centre).
        distortion: every camera's OpenCV distortion coefficients.
        names: C names; None: cam0, cam1, ...
    """
    width, height = image_size
    intrinsics = np.array(
        [[focal_px, 0.0, (width - 1) / 2], [0.0, focal_px, (height - 1) / 2], [0.0, 0.0, 1.0]]
    )
    cameras = []
    for index, position in enumerate(np.asarray(positions, dtype=float)):
        rotation, translation = look_at(position, target)
        name = names[index] if names else f"cam{index}"
        cameras.append(Camera(intrinsics, distortion, rotation, translation, width, height, name))
    return cameras


def ring_of_cameras(
    n_cameras: int,
    radius: float = 4.0,
    height: float = 1.8,
    target=(0.0, 0.0, 1.0),
    jitter: float = 0.0,
    seed: int = 0,
    **camera_options,
) -> list[Camera]:
    """``n_cameras`` evenly spaced on a circle around ``target``, optionally jittered (metres)."""
    rng = np.random.default_rng(seed)
    angles = np.linspace(0.0, 2 * np.pi, n_cameras, endpoint=False) + 0.3
    positions = np.column_stack(
        [radius * np.cos(angles), radius * np.sin(angles), np.full(n_cameras, height)]
    )
    positions += rng.normal(scale=jitter, size=positions.shape)
    return cameras_at(positions, target=target, **camera_options)


def rolled(camera: Camera, degrees: float) -> Camera:
    """``camera`` turned by ``degrees`` about its optical axis, its centre kept (a bumped
    camera): R' = Rz R, t' = Rz t."""
    angle = np.radians(degrees)
    about_z = np.array(
        [[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0, 0, 1]]
    )
    return camera.with_pose(about_z @ camera.R, about_z @ camera.t)
