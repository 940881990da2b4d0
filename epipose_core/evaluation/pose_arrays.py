"""The one check every pose metric starts with: an (N, J, 3) float array with poses in it."""

from __future__ import annotations

import numpy as np

__all__ = ["as_poses"]


def as_poses(poses: np.ndarray, name: str) -> np.ndarray:
    """``poses`` as an (N, J, 3) float array; ValueError naming ``name`` for another shape or
    an empty one."""
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 3 or poses.shape[-1] != 3:
        raise ValueError(f"{name} must be (N, J, 3) poses, got shape {poses.shape}")
    if poses.shape[0] == 0 or poses.shape[1] == 0:
        raise ValueError(f"{name} is empty (shape {poses.shape}): there is nothing to score")
    return poses
