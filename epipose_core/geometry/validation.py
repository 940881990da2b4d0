"""Input checks of the geometry core, each raising an error that names the cause."""

from __future__ import annotations

import numpy as np

from ..cameras.camera import Camera
from ..shapes import check_shape
from .errors import DegenerateGeometryError, InputShapeError, InsufficientDataError

__all__ = ["check_calibration_input", "check_motion", "connected_components"]


def check_calibration_input(
    points2d,
    cameras: list[Camera],
    confidence,
    min_confidence: float,
    names: list[str] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Validate shapes and counts and turn confidences into weights.

    Args:
        points2d: (C, F, J, 2) pixels with NaN for missing.
        cameras: C cameras.
        confidence: (C, F, J) or None.
        min_confidence: detections below it get weight 0.
        names: C camera names for the messages, or None (the cameras' own names).

    Returns:
        points2d as float (C, F, J, 2) and weights (C, F, J), 0 where a detection is unusable.
    """
    points2d = np.asarray(points2d, dtype=float)
    check_shape(points2d, "(C, F, J, 2)", "points2d", error=InputShapeError)
    n_cameras = points2d.shape[0]
    if len(cameras) != n_cameras:
        raise InputShapeError(
            f"points2d holds {n_cameras} cameras but {len(cameras)} intrinsics were given"
        )
    if n_cameras < 2:
        raise InputShapeError(f"self-calibration needs at least 2 cameras, got {n_cameras}")
    if names is not None and len(names) != n_cameras:
        raise InputShapeError(f"{len(names)} names were given for {n_cameras} cameras")
    valid = np.isfinite(points2d).all(axis=-1)
    if confidence is None:
        weights = valid.astype(float)
    else:
        confidence = np.asarray(confidence, dtype=float)
        if confidence.shape != points2d.shape[:3]:
            raise InputShapeError(
                f"confidence must be (cameras, frames, joints) = {points2d.shape[:3]}, "
                f"got {confidence.shape}"
            )
        usable = valid & np.isfinite(confidence) & (confidence >= min_confidence)
        weights = np.where(usable, confidence, 0.0)
    for index in range(n_cameras):
        if not (weights[index] > 0).any():
            label = names[index] if names else (cameras[index].name or f"camera {index}")
            raise InsufficientDataError(
                f"{label} has no usable 2D joints (all NaN or below the confidence threshold "
                f"{min_confidence}); check its detector output or leave it out"
            )
    return points2d, weights


def check_motion(points2d: np.ndarray, names: list[str], min_motion: float) -> None:
    """Raise DegenerateGeometryError when the person barely moves in every camera.

    A standing-still person gives the same few joints in every frame, which cannot fix the
    epipolar geometry however many frames are recorded.

    Args:
        points2d: (C, F, J, 2) pixels.
        names: C camera names for the message.
        min_motion: least ratio of the joints' spread over time to the person's image size.
    """
    ratios = []
    for camera_points in points2d:
        finite = np.isfinite(camera_points).all(-1)  # (F, J)
        # only joints and frames that were seen: an empty slice is no motion, and no warning
        joints, frames = finite.any(0), finite.any(1)
        if not joints.any():
            ratios.append(0.0)
            continue
        spread = np.nanstd(camera_points[:, joints], axis=0)  # (J', 2)
        spread = np.median(np.linalg.norm(spread, axis=-1))
        seen = camera_points[frames]
        extent = np.nanmax(seen, axis=1) - np.nanmin(seen, axis=1)  # (F', 2)
        size = np.median(np.linalg.norm(extent, axis=-1))
        ratios.append(spread / size if size > 0 else 0.0)
    ratios = np.nan_to_num(np.asarray(ratios))
    if (ratios < min_motion).all():
        described = ", ".join(f"{name}: {ratio:.3f}" for name, ratio in zip(names, ratios))
        raise DegenerateGeometryError(
            "the person barely moves (joint spread over time relative to body size "
            f"{described}; need at least {min_motion}); joints of one static pose cannot fix "
            "the cameras: record the person walking through the shared field of view"
        )


def connected_components(adjacency: np.ndarray) -> list[list[int]]:
    """Groups of nodes linked by the (C, C) boolean adjacency, largest first."""
    n_nodes = adjacency.shape[0]
    unvisited = set(range(n_nodes))
    components = []
    while unvisited:
        stack = [min(unvisited)]
        group = []
        unvisited.discard(stack[0])
        while stack:
            node = stack.pop()
            group.append(node)
            for neighbour in np.flatnonzero(adjacency[node]).tolist():
                if neighbour in unvisited and neighbour != node:
                    unvisited.discard(neighbour)
                    stack.append(neighbour)
        components.append(sorted(group))
    return sorted(components, key=len, reverse=True)
