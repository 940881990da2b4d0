"""Recovered camera poses against a reference: rotation errors per camera pair, and camera
positions after the one similarity that maps the recovered frame onto the reference's."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..cameras.camera import Camera
from ..geometry import relative_rotation_errors_deg, similarity_transform

__all__ = ["position_report", "rotation_report"]


def rotation_report(estimated: Sequence[Camera], reference: Sequence[Camera]) -> dict[str, object]:
    """Relative rotation errors (degrees) over all camera pairs against a reference: {'pairs':
    {'<name>-<name>': error}, 'median_deg', 'max_deg'}; the gauge (world frame) cancels."""
    errors = relative_rotation_errors_deg(
        np.stack([camera.R for camera in estimated]), np.stack([camera.R for camera in reference])
    )
    values = np.array(list(errors.values()))
    return {
        "pairs": {
            f"{estimated[i].name}-{estimated[j].name}": round(float(e), 3)
            for (i, j), e in errors.items()
        },
        "median_deg": float(np.median(values)),
        "max_deg": float(np.max(values)),
    }


def position_report(
    estimated: Sequence[Camera],
    reference: Sequence[Camera],
    source: np.ndarray,
    target: np.ndarray,
) -> tuple[dict[str, object], list[Camera], tuple[float, np.ndarray, np.ndarray]]:
    """Camera positions after one similarity fitted on matched points.

    Args:
        estimated: the recovered cameras.
        reference: the reference cameras, in the same order.
        source: (N, J, 3) points in the recovered frame (e.g. labels).
        target: (N, J, 3) the same points in the reference frame (NaN where missing).

    Returns:
        ({'position_error_m': {name: m}, 'position_error_mean_m', 'position_error_max_m',
        'similarity_scale', 'similarity_poses'}, the recovered cameras in the reference frame,
        (scale, rotation, translation) of the similarity).
    """
    scale, rotation, translation = similarity_transform(source, target)
    aligned = [camera.transformed(scale, rotation, translation) for camera in estimated]
    errors = {
        camera.name: float(np.linalg.norm(camera.center - true.center))
        for camera, true in zip(aligned, reference, strict=True)
    }
    report = {
        "position_error_m": errors,
        "position_error_mean_m": float(np.mean(list(errors.values()))),
        "position_error_max_m": float(np.max(list(errors.values()))),
        "similarity_scale": scale,
        "similarity_poses": len(source),
    }
    return report, aligned, (scale, rotation, translation)
