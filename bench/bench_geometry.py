"""Benchmarks of the geometry core: accuracy on real footage and real 3D, and speed.

    .venv/bin/python bench/bench_geometry.py                 # every section, print tables
    .venv/bin/python bench/bench_geometry.py --write-readme  # and into docs/benchmarks.md
    .venv/bin/python bench/bench_geometry.py --section speed

Sections:
  pose2sim   real footage: Pose2Sim's Demo_SinglePerson (4 cameras, 1088x1920), BlazePose 2D
             from mediapipe==0.10.14, self-calibration against the Qualisys extrinsics.
  panoptic   real 3D: CMU Panoptic joints19 from ../shared/data projected through the real
             31 HD cameras with 2 px noise and 5 % gross outliers.
  synthetic  generated scenes at several noise and outlier levels.
  speed      triangulation of 4 cameras x 17 joints x 5000 frames from distorted pixels against
             aniposelib's CameraGroup.triangulate (warm, interleaved runs) at equal error, with
             the parts of epipose's time (undistortion, the DLT solve alone on pre-undistorted
             points, confidence weights), on the synthetic rig's lens and on real Qualisys
             lenses; and self-calibration of 4 cameras x 1000 frames.
Each accuracy section also runs the naive pipeline (bench/naive_calibration.py) on the same
input. Real data missing on this machine makes its section print a skip line, not fail.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from naive_calibration import naive_calibrate, naive_extrinsics  # noqa: E402
from pose2sim_demo import CACHE, POSE2SIM_VERSION, pose2sim_demo  # noqa: E402

from epipose_core.cameras.calibration_files import load_calibration  # noqa: E402
from epipose_core.cameras.camera import Camera  # noqa: E402
from epipose_core.geometry import (  # noqa: E402
    calibrate,
    relative_rotation_errors_deg,
    similarity_transform,
    triangulate,
)
from epipose_core.geometry.rotations import apply_similarity  # noqa: E402
from epipose_core.skeleton import FROM_BLAZEPOSE  # noqa: E402
from epipose_core.synthetic import make_scene, observe  # noqa: E402

SHARED_DATA = ROOT.parent / "shared" / "data"
# BlazePose landmarks 11-32: shoulders to feet, hands included. The face landmarks (0-10) are
# left out: BlazePose places them even when the face is turned away from the camera.
BLAZEPOSE_BODY = list(range(11, 33))


def _error_after_similarity_mm(points: np.ndarray, truth: np.ndarray) -> float:
    """Mean per-joint error in mm of (*, J, 3) points in metres after one similarity onto the
    truth (the reconstruction's frame and scale are arbitrary)."""
    transform = similarity_transform(points.reshape(-1, 3), truth.reshape(-1, 3))
    aligned = apply_similarity(points, *transform)
    return float(np.nanmean(np.linalg.norm(aligned - truth, axis=-1)) * 1000)


def _rotation_row(name: str, estimated, reference) -> tuple[str, dict]:
    errors = relative_rotation_errors_deg(estimated, reference)
    values = np.array(list(errors.values()))
    summary = {"median": float(np.nanmedian(values)), "max": float(np.nanmax(values))}
    return f"| {name} | {summary['median']:.2f} | {summary['max']:.2f} |", summary


# ---------------------------------------------------------------- pose2sim (real footage)


def _blazepose_2d(video: Path) -> tuple[np.ndarray, np.ndarray, float]:
    """(F, 33, 2) pixels, (F, 33) visibility and frames/s for one video, cached."""
    cached = CACHE / f"{video.stem}_blazepose.npz"
    if cached.exists():
        data = np.load(cached)
        return data["points"], data["visibility"], float(data["fps"])
    import cv2
    import mediapipe

    capture = cv2.VideoCapture(str(video))
    # model_complexity=1 is pose_landmark_full, the model the wheel ships (2 would download).
    estimator = mediapipe.solutions.pose.Pose(static_image_mode=False, model_complexity=1)
    points, visibility, started = [], [], time.perf_counter()
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        height, width = frame.shape[:2]
        found = estimator.process(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)).pose_landmarks
        if found is None:
            points.append(np.full((33, 2), np.nan))
            visibility.append(np.zeros(33))
            continue
        points.append([[mark.x * width, mark.y * height] for mark in found.landmark])
        visibility.append([mark.visibility for mark in found.landmark])
    fps = len(points) / (time.perf_counter() - started)
    np.savez(cached, points=np.array(points), visibility=np.array(visibility), fps=fps)
    return np.array(points), np.array(visibility), fps


def bench_pose2sim() -> list[str]:
    try:
        import mediapipe  # noqa: F401
    except ImportError:
        return ["pose2sim: skipped (mediapipe is not installed: pip install -e '.[mediapipe]')"]
    demo = pose2sim_demo()
    if demo is None:
        return [f"pose2sim: skipped (could not get pose2sim=={POSE2SIM_VERSION} from PyPI)"]
    reference = load_calibration(demo / "calibration" / "Calib.qca.txt")
    names = [camera.name for camera in reference]
    detections = [_blazepose_2d(demo / "videos" / f"{name}.mp4") for name in names]
    points = np.stack([d[0] for d in detections])
    visibility = np.stack([d[1] for d in detections])
    fps = np.mean([d[2] for d in detections])
    reference_rotations = np.stack([camera.R for camera in reference])
    intrinsics = [(camera.K, camera.dist) for camera in reference]

    lines = [
        f"Real footage: Pose2Sim Demo_SinglePerson, {points.shape[1]} frames x 4 cameras "
        f"(1088x1920), BlazePose (mediapipe 0.10.14, {fps:.0f} frames/s per stream here), "
        "Qualisys intrinsics. Relative rotation error against the Qualisys extrinsics over "
        "the 6 camera pairs, degrees:",
        "",
        "| pipeline | median | max |",
        "| --- | --- | --- |",
    ]
    results = {}
    started = time.perf_counter()
    result = calibrate(points[:, :, BLAZEPOSE_BODY], intrinsics, visibility[:, :, BLAZEPOSE_BODY])
    seconds = time.perf_counter() - started
    row, results["epipose"] = _rotation_row(
        f"epipose, 22 BlazePose body landmarks ({seconds:.1f} s)", result.rotations,
        reference_rotations,
    )  # fmt: skip
    lines.append(row)
    mapped, mapped_confidence = FROM_BLAZEPOSE.apply(points, visibility)
    result = calibrate(mapped, intrinsics, mapped_confidence)
    row, results["epipose_h36m17"] = _rotation_row(
        "epipose, BlazePose mapped to H36M-17", result.rotations, reference_rotations
    )
    lines.append(row)
    naive = naive_calibrate(points[:, :, BLAZEPOSE_BODY], reference)
    row, results["naive"] = _rotation_row(
        "naive (E + RANSAC 3 px + recoverPose + PnP), same 22 landmarks", naive,
        reference_rotations,
    )  # fmt: skip
    lines.append(row)
    print(json.dumps({"pose2sim": results}))
    return lines


# ---------------------------------------------------------------- panoptic (real 3D)


def _panoptic(sequence: Path) -> tuple[list[Camera], np.ndarray]:
    calibration = json.loads(next(sequence.glob("calibration_*.json")).read_text())
    cameras = []
    for entry in calibration["cameras"]:
        if entry["type"] != "hd":
            continue
        cameras.append(
            Camera(
                K=entry["K"],
                dist=np.asarray(entry["distCoef"]),
                R=entry["R"],
                t=np.asarray(entry["t"]).reshape(3) / 100.0,  # cm -> m
                width=entry["resolution"][0],
                height=entry["resolution"][1],
                name=entry["name"],
            )  # fmt: skip
        )
    poses = []
    for frame in sorted((sequence / "hdPose3d_stage1_coco19").glob("*.json")):
        for body in json.loads(frame.read_text())["bodies"]:
            joints = np.asarray(body["joints19"], dtype=float).reshape(-1, 4)
            joints[joints[:, 3] <= 0.1, :3] = np.nan
            poses.append(joints[:, :3] / 100.0)
    return cameras, np.stack(poses)


def bench_panoptic() -> list[str]:
    root = SHARED_DATA / "panoptic"
    if not root.is_dir():
        return [f"panoptic: skipped ({root} is absent)"]
    lines = [
        "Real 3D: CMU Panoptic joints19 (20 frames x 3 people per sequence) projected through "
        "the real 31 HD cameras (1920x1080, real distortion) with 2 px noise and 5 % gross "
        "outliers. Maximum relative rotation error over all 465 camera pairs, and the "
        "triangulation from the self-calibrated cameras after one similarity alignment:",
        "",
        "| sequence | pipeline | max rotation error deg | median deg | mean per-joint error mm |",
        "| --- | --- | --- | --- | --- |",
    ]
    results = {}
    for sequence in sorted(root.iterdir()):
        cameras, poses = _panoptic(sequence)
        points2d, confidence, _ = observe(cameras, poses, noise_px=2.0, outlier_ratio=0.05, seed=0)
        reference = np.stack([camera.R for camera in cameras])
        started = time.perf_counter()
        result = calibrate(points2d, [(c.K, c.dist) for c in cameras], confidence)
        seconds = time.perf_counter() - started
        errors = np.array(list(relative_rotation_errors_deg(result.rotations, reference).values()))
        mpjpe = _error_after_similarity_mm(result.points3d, poses)
        lines.append(
            f"| {sequence.name} | epipose ({seconds:.1f} s) | {errors.max():.3f} | "
            f"{np.median(errors):.3f} | {mpjpe:.1f} |"
        )
        naive = naive_calibrate(points2d, cameras)
        naive_errors = np.array(list(relative_rotation_errors_deg(naive, reference).values()))
        naive_mpjpe = _naive_triangulation_error(points2d, cameras, poses)
        lines.append(
            f"| {sequence.name} | naive | {np.nanmax(naive_errors):.3f} | "
            f"{np.nanmedian(naive_errors):.3f} | {naive_mpjpe} |"
        )
        results[sequence.name] = {"max_deg": float(errors.max()), "mpjpe_mm": mpjpe,
                                  "naive_max_deg": float(np.nanmax(naive_errors))}  # fmt: skip
    print(json.dumps({"panoptic": results}))
    return lines


def _naive_triangulation_error(points2d, cameras, poses) -> str:
    """Mean per-joint error (mm, after one similarity) of DLT from the naive cameras."""
    extrinsics = naive_extrinsics(points2d, cameras)
    if not np.isfinite(extrinsics).all():
        return "n/a (PnP failed)"
    posed = [camera.with_pose(e[:, :3], e[:, 3]) for camera, e in zip(cameras, extrinsics)]
    points = triangulate(points2d, posed, method="dlt")
    return f"{_error_after_similarity_mm(points, poses):.1f}"


# ---------------------------------------------------------------- synthetic


def bench_synthetic() -> list[str]:
    lines = [
        "Synthetic: 4 cameras in a jittered ring, 300 frames of a walking, gesturing person "
        "(640x480, f = 550 px), 5 % of joints occluded:",
        "",
        "| 2D noise px | gross outliers | epipose max rotation error deg | epipose mean per-joint "
        "error mm | naive max rotation error deg |",
        "| --- | --- | --- | --- | --- |",
    ]
    for noise, outliers in ((0.5, 0.0), (1.0, 0.05), (2.0, 0.05), (4.0, 0.10)):
        scene = make_scene(4, 300, noise, outliers, 0.05, seed=3, jitter=0.3)
        reference = np.stack([camera.R for camera in scene.cameras])
        result = calibrate(scene.points2d, scene.intrinsics, scene.confidence)
        errors = relative_rotation_errors_deg(result.rotations, reference).values()
        mpjpe = _error_after_similarity_mm(result.points3d, scene.points3d)
        naive = naive_calibrate(scene.points2d, scene.cameras)
        naive_errors = relative_rotation_errors_deg(naive, reference).values()
        lines.append(
            f"| {noise} | {outliers:.0%} | {max(errors):.3f} | {mpjpe:.1f} | "
            f"{np.nanmax(list(naive_errors)):.3f} |"
        )
    return lines


# ---------------------------------------------------------------- speed


# The Qualisys lenses of Pose2Sim's demo rig (cam01-cam04 of bags/real_Calib.qca.txt): radial
# and tangential terms, as real calibrations have them.
QUALISYS_LENSES = [
    [-0.046183, 0.139983, 0.000608, 0.00069, 0.0],
    [-0.047847, 0.136786, 0.000972, 0.000291, 0.0],
    [-0.046705, 0.137622, -0.000542, -0.000517, 0.0],
    [-0.047633, 0.134667, 0.000277, 0.000199, 0.0],
]
SPEED_FRAMES, SPEED_ROUNDS, SPEED_RUNS = 5000, 5, 3


def _median_ms(function, runs: int = SPEED_RUNS) -> float:
    times = []
    for _ in range(runs):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return float(np.median(times)) * 1000


def _median_error_mm(points: np.ndarray, truth: np.ndarray) -> float:
    return float(np.nanmedian(np.linalg.norm(points - truth, axis=-1))) * 1000


def _triangulation_speed(group_of, lenses: str, scene) -> list[str]:
    """One rig's rows: aniposelib, epipose and the parts of epipose's time."""
    import cv2

    from epipose_core.cameras.camera import undistort_views
    from epipose_core.geometry import triangulate_dlt

    cameras, points2d, truth = scene.cameras, scene.points2d, scene.points3d
    group = group_of(cameras)
    flat = points2d.reshape(len(cameras), -1, 2)
    n_points = flat.shape[1]
    extrinsics = np.stack([camera.extrinsic_matrix for camera in cameras])
    normalized = undistort_views(cameras, flat)
    confidence = scene.confidence.reshape(len(cameras), -1)

    def opencv_undistortion():
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10)
        for c, camera in enumerate(cameras):
            cv2.undistortPoints(flat[c].reshape(-1, 1, 2), camera.K, camera.dist, None, None,
                                criteria=criteria)  # fmt: skip

    def theirs():
        return group.triangulate(flat, undistort=True, progress=False)

    def ours():  # without weights, as aniposelib: the same solve, for equal error
        return triangulate(points2d, cameras)

    theirs()  # warm: jax compiles on the first call
    times = {"theirs": [], "ours": []}
    for _ in range(SPEED_ROUNDS):  # rounds of each in turn, so that a busy moment hits both
        for key, function in (("theirs", theirs), ("ours", ours)):
            # jax's (XLA's) threads spin on for a while after a call: a pause, so that they
            # do not slow the next block; the first call of a block warms it, the rest count
            time.sleep(0.3)
            function()
            times[key] += [_median_ms(function, 1) for _ in range(SPEED_RUNS)]
    theirs_ms, ours_ms = (float(np.median(times[key])) for key in ("theirs", "ours"))
    parts = {
        "undistortion (Newton to float32's 1e-7, every camera in one batch)": _median_ms(
            lambda: undistort_views(cameras, flat, exact=False)
        ),
        "the same undistortion finished in float64 (1e-12)": _median_ms(
            lambda: undistort_views(cameras, flat)
        ),
        "solve alone: DLT on pre-undistorted points, no weights": _median_ms(
            lambda: triangulate_dlt(extrinsics, normalized)
        ),
        "the same DLT with confidence weights": _median_ms(
            lambda: triangulate_dlt(extrinsics, normalized, confidence)
        ),
        "for comparison: OpenCV undistortPoints, iterative to 1e-10": _median_ms(
            opencv_undistortion, 3
        ),
    }
    error_theirs = _median_error_mm(theirs().reshape(truth.shape), truth)
    error_ours = _median_error_mm(ours(), truth)
    rows = [
        f"| {lenses}: aniposelib CameraGroup.triangulate (warm) | {theirs_ms:.1f} | "
        f"{n_points / theirs_ms * 1000:,.0f} | {error_theirs:.3f} |",
        f"| {lenses}: epipose triangulate (undistortion + DLT) | {ours_ms:.1f} | "
        f"{n_points / ours_ms * 1000:,.0f} | {error_ours:.3f} |",
    ]
    rows += [f"| {lenses}: - {name} | {ms:.1f} | {n_points / ms * 1000:,.0f} | |"
             for name, ms in parts.items()]  # fmt: skip
    rows.append(
        f"| {lenses}: **epipose / aniposelib** | **{theirs_ms / ours_ms:.1f}x faster** | | |"
    )
    return rows


def bench_speed() -> list[str]:
    lines = []
    try:
        from aniposelib.cameras import Camera as AniposeCamera
        from aniposelib.cameras import CameraGroup
    except ImportError:
        lines.append("speed: aniposelib not installed (pip install -e '.[bench]'), DLT skipped")
    else:
        import cv2

        def group_of(cameras):
            return CameraGroup([
                AniposeCamera(matrix=c.K, dist=c.dist, size=(c.width, c.height),
                              rvec=cv2.Rodrigues(c.R)[0].reshape(3), tvec=c.t, name=c.name)
                for c in cameras
            ])  # fmt: skip

        rig = make_scene(4, 2, seed=5, jitter=0.3).cameras
        real_lenses = [replace(camera, dist=np.array(lens)) for camera, lens in
                       zip(rig, QUALISYS_LENSES)]  # fmt: skip
        rows = []
        for name, cameras in (("rig lens", rig), ("Qualisys lenses", real_lenses)):
            scene = make_scene(4, SPEED_FRAMES, 1.0, 0.0, 0.0, cameras=cameras, seed=5)
            rows += _triangulation_speed(group_of, name, scene)
        n_points = SPEED_FRAMES * 17
        lines += [
            f"Triangulation, 4 cameras x 17 joints x {SPEED_FRAMES} frames ({n_points} points, "
            "1 px noise), distorted pixels in, the same input to both; median of "
            f"{SPEED_ROUNDS} rounds of {SPEED_RUNS} warm back-to-back calls each, aniposelib's "
            "and epipose's rounds in turn, a 0.3 s pause before each (jax's threads spin on "
            "after a call and slowed the call after them). Rig "
            "lens: the synthetic rig's radial k1 = -0.05, k2 = 0.01; Qualisys lenses: the "
            "four of Pose2Sim's demo rig, radial and tangential. The rows marked - are parts "
            "of epipose's time; error: median distance to the true joints.",
            "",
            "| triangulator | time ms | points/s | median error mm |",
            "| --- | --- | --- | --- |",
            *rows,
            "",
        ]
    scene = make_scene(4, 1000, 2.0, 0.05, 0.05, seed=6, jitter=0.3)
    started = time.perf_counter()
    calibrate(scene.points2d, scene.intrinsics, scene.confidence)
    ours_seconds = time.perf_counter() - started
    started = time.perf_counter()
    naive_calibrate(scene.points2d, scene.cameras)
    naive_seconds = time.perf_counter() - started
    lines += [
        "Self-calibration of 4 cameras x 1000 frames x 17 joints (2 px noise, 5 % outliers) on "
        "this 2-core machine:",
        "",
        "| pipeline | seconds |",
        "| --- | --- |",
        f"| epipose calibrate (pairs, PnP, robust bundle adjustment) | {ours_seconds:.2f} |",
        f"| naive (E + recoverPose + PnP, no refinement) | {naive_seconds:.2f} |",
    ]
    return lines


SECTIONS = {
    "pose2sim": bench_pose2sim,
    "panoptic": bench_panoptic,
    "synthetic": bench_synthetic,
    "speed": bench_speed,
}


def _write_readme(text: str) -> None:
    readme = ROOT / "docs" / "benchmarks.md"
    content = readme.read_text()
    pattern = re.compile(
        r"(<!-- bench:geometry:start -->\n).*?(<!-- bench:geometry:end -->)", re.S
    )
    if not pattern.search(content):
        raise SystemExit("docs/benchmarks.md has no <!-- bench:geometry:start/end --> block")
    readme.write_text(pattern.sub(lambda m: m.group(1) + text + "\n" + m.group(2), content))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--section", choices=sorted(SECTIONS), action="append")
    parser.add_argument("--write-readme", action="store_true")
    arguments = parser.parse_args()
    chosen = arguments.section or list(SECTIONS)
    blocks = []
    for name in chosen:
        print(f"== {name}", flush=True)
        lines = SECTIONS[name]()
        print("\n".join(lines), flush=True)
        blocks.append("\n".join(lines))
    if arguments.write_readme:
        stamp = time.strftime("%Y-%m-%d")
        header = f"_Output of `bench/bench_geometry.py`, run {stamp} on this 2-core machine._\n"
        _write_readme(header + "\n" + "\n\n".join(blocks) + "\n")
        print("docs/benchmarks.md updated")


if __name__ == "__main__":
    main()
