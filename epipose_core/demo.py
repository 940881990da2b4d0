"""The geometry demo: a generated 4-camera scene, self-calibrated, its errors and a picture."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .cameras.calibration_files import write_epipose_json
from .evaluation.plots import plot_rig
from .geometry import calibrate, relative_rotation_errors_deg, rotation_angle_deg
from .geometry.rotations import apply_similarity, similarity_transform
from .synthetic import make_scene

__all__ = ["run_geometry_demo"]


def _vector(values: np.ndarray) -> str:
    return " ".join(f"{value:7.3f}" for value in values)


def run_geometry_demo(
    out_dir,
    n_cameras: int = 4,
    n_frames: int = 300,
    noise_px: float = 1.5,
    outlier_ratio: float = 0.03,
    occlusion_ratio: float = 0.05,
    seed: int = 0,
) -> dict:
    """Generate, self-calibrate, compare with the truth, print a report and write files.

    Returns:
        The measured errors, also printed: rotation errors in degrees, MPJPE in mm.
    """
    out_dir = Path(out_dir)
    scene = make_scene(
        n_cameras, n_frames, noise_px, outlier_ratio, occlusion_ratio, seed=seed, jitter=0.3
    )
    print(
        f"scene: {n_cameras} cameras, {n_frames} frames, {noise_px} px noise, "
        f"{outlier_ratio:.0%} gross outliers, {occlusion_ratio:.0%} occluded"
    )
    started = time.perf_counter()
    result = calibrate(scene.points2d, scene.intrinsics, scene.confidence, person_height=1.75)
    elapsed = time.perf_counter() - started

    # Bring the truth into the recovered world frame (camera 0) with one similarity.
    scale, rotation, translation = similarity_transform(
        scene.points3d.reshape(-1, 3), result.points3d.reshape(-1, 3)
    )
    true_cameras = [camera.transformed(scale, rotation, translation) for camera in scene.cameras]
    true_points = apply_similarity(scene.points3d, scale, rotation, translation)
    print(f"self-calibration took {elapsed:.2f} s; scale from the person's height: x{scale:.3f} "
          "off the truth (1 = metric)")  # fmt: skip
    print(f"{'camera':>7} {'recovered centre (m)':>26} {'true centre (m)':>26} "
          f"{'rot err deg':>11} {'reproj px':>9}")  # fmt: skip
    for camera, truth, error in zip(result.cameras, true_cameras, result.reprojection_error_px):
        rotation_error = rotation_angle_deg(camera.R @ truth.R.T)
        print(f"{camera.name:>7} {_vector(camera.center):>26} "
              f"{_vector(truth.center):>26} {rotation_error:11.3f} "
              f"{error:9.2f}")  # fmt: skip
    pair_errors = relative_rotation_errors_deg(
        result.rotations, np.stack([c.R for c in scene.cameras])
    )
    per_joint = np.linalg.norm(result.points3d - true_points, axis=-1) / scale
    report = {
        "relative_rotation_error_deg_median": float(np.median(list(pair_errors.values()))),
        "relative_rotation_error_deg_max": float(max(pair_errors.values())),
        "mpjpe_mm_after_similarity": float(np.nanmean(per_joint) * 1000),
        "seconds": elapsed,
    }
    print("relative rotation error over all pairs: median "
          f"{report['relative_rotation_error_deg_median']:.3f} deg, max "
          f"{report['relative_rotation_error_deg_max']:.3f} deg")  # fmt: skip
    print(f"triangulated joints vs truth after one similarity: "
          f"{report['mpjpe_mm_after_similarity']:.1f} mm mean per-joint error")  # fmt: skip
    calibration_path = out_dir / "calibration.json"
    write_epipose_json(calibration_path, result.cameras, scale=result.scale)
    # The picture is drawn in the scene's own frame (z up), the recovered rig mapped onto it.
    to_world = similarity_transform(result.points3d.reshape(-1, 3), scene.points3d.reshape(-1, 3))
    shown = slice(0, n_frames, max(1, n_frames // 3))
    picture = plot_rig(
        out_dir / "rig.png",
        [camera.transformed(*to_world) for camera in result.cameras],
        apply_similarity(result.points3d[shown], *to_world),
        scene.cameras,
        scene.points3d[shown],
        title="self-calibrated cameras and joints (colour) over the truth (grey)",
    )
    print(f"wrote {calibration_path} and {picture}")
    return report
