"""The checks every pose metric starts with: an (N, J, 3) float array with poses in it, finite
where it is scored."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..shapes import check_shape

__all__ = ["as_poses", "check_scored_finite"]


def as_poses(poses: np.ndarray, name: str) -> np.ndarray:
    """``poses`` as an (N, J, 3) float array; ValueError naming ``name`` for another shape or
    an empty one."""
    poses = np.asarray(poses, dtype=float)
    check_shape(poses, "(N, J, 3)", name)
    if poses.shape[0] == 0 or poses.shape[1] == 0:
        raise ValueError(f"{name} is empty (shape {poses.shape}): there is nothing to score")
    return poses


def check_scored_finite(
    poses: np.ndarray,
    scored: np.ndarray,
    name: str,
    advice: str,
    joint_names: Sequence[str] | None = None,
) -> None:
    """ValueError naming ``name`` where any of the (N, J) ``scored`` joints of the (N, J, D)
    ``poses`` holds NaN or inf: how many do, the first (by ``joint_names`` where given, else
    by index), and ``advice``."""
    bad = scored & ~np.isfinite(poses).all(axis=-1)
    if bad.any():
        pose, joint = np.argwhere(bad)[0]
        where = f"joint {joint}" if joint_names is None else joint_names[joint]
        raise ValueError(
            f"{name} holds NaN or inf at {int(bad.sum())} scored joints (first: pose {pose}, "
            f"{where}); {advice}"
        )
