"""Pictures of rigs and skeletons, written as PNG files (matplotlib, no screen needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .camera import Camera  # noqa: E402
from .skeleton import H36M_BONES, H36M_LEFT_RIGHT_PAIRS  # noqa: E402

__all__ = ["plot_rig"]

_LEFT = {left for left, _ in H36M_LEFT_RIGHT_PAIRS}
_RIGHT = {right for _, right in H36M_LEFT_RIGHT_PAIRS}


def _bone_colour(child: int) -> str:
    if child in _LEFT:
        return "tab:blue"
    if child in _RIGHT:
        return "tab:red"
    return "0.3"


def _draw_camera(axes, camera: Camera, colour: str, size: float, label: str | None):
    centre = camera.center
    corners = np.array([[-1, -0.75, 1.5], [1, -0.75, 1.5], [1, 0.75, 1.5], [-1, 0.75, 1.5]])
    world = (corners * size) @ camera.R + centre  # camera-frame points to world
    for corner in world:
        axes.plot(*np.stack([centre, corner]).T, color=colour, linewidth=1)
    axes.plot(*np.vstack([world, world[:1]]).T, color=colour, linewidth=1)
    if label:
        axes.text(*centre, label, color=colour, fontsize=8)


def plot_rig(
    path,
    cameras: list[Camera],
    skeletons: np.ndarray,
    reference_cameras: list[Camera] | None = None,
    reference_skeletons: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """Draw cameras as frustums and a few skeletons in 3D, optionally over a reference.

    Args:
        path: the PNG to write.
        cameras: recovered cameras (drawn in colour, labelled).
        skeletons: (S, 17, 3) H36M skeletons in the cameras' world frame.
        reference_cameras, reference_skeletons: ground truth in the same frame, drawn grey.

    Returns:
        The path written.
    """
    figure = plt.figure(figsize=(8, 7))
    axes = figure.add_subplot(projection="3d")
    centres = np.stack([camera.center for camera in cameras])
    size = 0.08 * np.ptp(centres, axis=0).max() if len(cameras) > 1 else 0.2
    for camera in reference_cameras or []:
        _draw_camera(axes, camera, "0.65", size, None)
    for camera in cameras:
        _draw_camera(axes, camera, "tab:green", size, camera.name)
    for group, style in ((reference_skeletons, dict(alpha=0.35, linewidth=1)),
                         (skeletons, dict(alpha=1.0, linewidth=2))):  # fmt: skip
        if group is None:
            continue
        for skeleton in group:
            for parent, child in H36M_BONES:
                segment = skeleton[[parent, child]]
                if np.isfinite(segment).all():
                    axes.plot(*segment.T, color=_bone_colour(child), **style)
    everything = [centres] + [g.reshape(-1, 3) for g in (skeletons, reference_skeletons)
                              if g is not None]  # fmt: skip
    points = np.concatenate(everything)
    points = points[np.isfinite(points).all(axis=1)]
    middle, radius = points.mean(axis=0), 0.55 * np.ptp(points, axis=0).max()
    axes.set_xlim(middle[0] - radius, middle[0] + radius)
    axes.set_ylim(middle[1] - radius, middle[1] + radius)
    axes.set_zlim(middle[2] - radius, middle[2] + radius)
    axes.set_box_aspect((1, 1, 1))
    axes.set_xlabel("x")
    axes.set_ylabel("y")
    axes.set_zlabel("z")
    axes.set_title(title or "cameras (green: recovered, grey: reference) and skeletons")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(figure)
    return path
