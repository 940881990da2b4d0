"""Pictures of rigs, skeletons and evaluation results, written as PNG files (matplotlib Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..cameras.camera import Camera  # noqa: E402
from ..skeleton import H36M_BONES, H36M_JOINTS, H36M_LEFT_RIGHT_PAIRS  # noqa: E402

__all__ = [
    "SKELETON_VIEWS",
    "plot_errors_over_time",
    "plot_joint_errors",
    "plot_pss_centres",
    "plot_rig",
    "plot_skeleton_views",
]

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
        reference_cameras: the true cameras in the same frame, drawn grey.
        reference_skeletons: (S', 17, 3) true skeletons in the same frame, drawn grey.
        title: the figure's title; empty: a default one.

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


# ---------------------------------------------------------------- evaluation figures

# Views of poses in a camera's optical frame (x right, y down, z forward): which coordinates go
# right and up on the page, with their signs.
SKELETON_VIEWS: dict[str, tuple[tuple[int, float], tuple[int, float]]] = {
    "front": ((0, 1.0), (1, -1.0)),
    "side": ((2, 1.0), (1, -1.0)),
    "top": ((0, 1.0), (2, 1.0)),
}


def _save(figure, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(figure)
    return path


def _draw_skeleton_2d(axes, pose: np.ndarray, view: str, coloured: bool, **style) -> None:
    """Bones of one (17, 3) pose projected on the page as ``view`` says; NaN bones skipped."""
    (right, right_sign), (up, up_sign) = SKELETON_VIEWS[view]
    for parent, child in H36M_BONES:
        segment = pose[[parent, child]]
        if np.isfinite(segment).all():
            colour = _bone_colour(child) if coloured else "0.6"
            axes.plot(right_sign * segment[:, right], up_sign * segment[:, up], color=colour,
                      **style)  # fmt: skip


def plot_joint_errors(
    path, panels: dict[str, dict[str, np.ndarray]], joint_names: tuple[str, ...], title: str = ""
) -> Path:
    """Grouped bar charts of an error per joint, one panel per measure, one colour per set.

    Args:
        path: the PNG to write.
        panels: {measure label: {set name: (J,) values}}; NaN bars are left empty.
        joint_names: the J joint names under the bars.
        title: the figure's title; empty: a default one.
    """
    figure, axes_list = plt.subplots(len(panels), 1, figsize=(11, 3.2 * len(panels)),
                                     squeeze=False, sharex=True, layout="constrained")  # fmt: skip
    positions = np.arange(len(joint_names))
    for axes, (measure, sets) in zip(axes_list[:, 0], panels.items()):
        width = 0.8 / max(1, len(sets))
        for index, (name, values) in enumerate(sets.items()):
            values = np.asarray(values, dtype=float)
            if values.shape != (len(joint_names),):
                raise ValueError(f"{name}: {values.shape} values for {len(joint_names)} joints")
            axes.bar(positions + (index - (len(sets) - 1) / 2) * width, np.nan_to_num(values),
                     width, label=name)  # fmt: skip
        axes.set_ylabel(measure)
        axes.grid(axis="y", alpha=0.3)
        axes.legend(fontsize=8)
    axes_list[-1, 0].set_xticks(positions, joint_names, rotation=45, ha="right", fontsize=8)
    axes_list[0, 0].set_title(title or "error per joint")
    return _save(figure, path)


def plot_errors_over_time(
    path, series: dict[str, tuple[np.ndarray, np.ndarray]], ylabel: str, title: str = ""
) -> Path:
    """One line per series of (times (N,), errors (N,)), sorted by time.

    Args:
        path: the PNG to write.
        series: {label: (times in s or frame indices, per-frame errors)}.
        ylabel: the errors' measure and unit.
        title: the figure's title; empty: a default one.
    """
    figure, axes = plt.subplots(figsize=(10, 3.8))
    for label, (times, errors) in series.items():
        times, errors = np.asarray(times, dtype=float), np.asarray(errors, dtype=float)
        if times.shape != errors.shape or times.ndim != 1:
            raise ValueError(f"{label}: times {times.shape} and errors {errors.shape} differ")
        order = np.argsort(times, kind="stable")
        axes.plot(times[order], errors[order], linewidth=1, label=label)
    axes.set_xlabel("time (s)")
    axes.set_ylabel(ylabel)
    axes.grid(alpha=0.3)
    axes.legend(fontsize=8, ncol=2)
    axes.set_title(title or "error over time")
    return _save(figure, path)


def plot_skeleton_views(
    path, pred: np.ndarray, gt: np.ndarray, frame_titles: list[str], title: str = ""
) -> Path:
    """Predicted (coloured) over true (grey) skeletons: one row per frame, one column per view.

    Args:
        path: the PNG to write.
        pred: (F, 17, 3) predicted H36M poses in a camera's optical frame, each centred as
            the caller wants (the pelvis at the origin, say).
        gt: (F, 17, 3) the true poses, centred the same way.
        frame_titles: F row labels.
        title: the figure's title; empty: a default one.
    """
    pred, gt = np.asarray(pred, dtype=float), np.asarray(gt, dtype=float)
    if pred.shape != gt.shape or pred.ndim != 3 or len(frame_titles) != len(pred):
        raise ValueError(
            f"pred {pred.shape}, gt {gt.shape} and {len(frame_titles)} titles do not match"
        )
    figure, axes_grid = plt.subplots(len(pred), len(SKELETON_VIEWS),
                                     figsize=(3.2 * len(SKELETON_VIEWS), 3.2 * len(pred)),
                                     squeeze=False)  # fmt: skip
    both = np.concatenate([pred, gt]).reshape(-1, 3)
    radius = 0.55 * np.nanmax(np.ptp(both[np.isfinite(both).all(axis=1)], axis=0))
    for row, (predicted, true, frame_title) in enumerate(zip(pred, gt, frame_titles)):
        for column, view in enumerate(SKELETON_VIEWS):
            axes = axes_grid[row, column]
            _draw_skeleton_2d(axes, true, view, coloured=False, linewidth=3, alpha=0.7)
            _draw_skeleton_2d(axes, predicted, view, coloured=True, linewidth=1.5)
            axes.set_xlim(-radius, radius)
            axes.set_ylim(-radius, radius)
            axes.set_aspect("equal")
            axes.set_xticks([])
            axes.set_yticks([])
            if row == 0:
                axes.set_title(view)
            if column == 0:
                axes.set_ylabel(frame_title, fontsize=8)
    figure.suptitle(title or "predicted (colour) vs true (grey)")
    return _save(figure, path)


def plot_pss_centres(path, centres: np.ndarray, title: str = "", view: str = "front") -> Path:
    """The Pose Structure Score's cluster centres drawn as skeletons, in a grid.

    Args:
        path: the PNG to write.
        centres: (k, 51) centres of root-centred, unit-norm H36M poses (``PoseStructureScore``).
        title: the figure's title; empty: a default one.
        view: a key of :data:`SKELETON_VIEWS`; centres of camera-frame poses read best "front".
    """
    centres = np.asarray(centres, dtype=float)
    if centres.ndim != 2 or centres.shape[1] != 3 * len(H36M_JOINTS):
        raise ValueError(f"centres must be (k, {3 * len(H36M_JOINTS)}), got {centres.shape}")
    poses = centres.reshape(len(centres), -1, 3)
    columns = min(10, len(poses))
    rows = int(np.ceil(len(poses) / columns))
    figure, axes_grid = plt.subplots(rows, columns, figsize=(1.4 * columns, 1.7 * rows),
                                     squeeze=False)  # fmt: skip
    radius = 0.55 * np.ptp(poses.reshape(-1, 3), axis=0).max()
    for index, axes in enumerate(axes_grid.reshape(-1)):
        axes.set_axis_off()
        if index >= len(poses):
            continue
        _draw_skeleton_2d(axes, poses[index], view, coloured=True, linewidth=1.2)
        axes.set_xlim(-radius, radius)
        axes.set_ylim(-radius, radius)
        axes.set_aspect("equal")
        axes.set_title(str(index), fontsize=7)
    figure.suptitle(title or f"{len(poses)} PSS cluster centres ({view} view)")
    return _save(figure, path)
