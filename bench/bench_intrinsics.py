"""Focal lengths from the people, for cameras nobody calibrated (issue 23, part 1).

- ``synthetic``: 4 cameras on one 1280 x 720 image size with focal lengths 600, 850, 1100 and
  1400 px, no distortion, a person walking 300 frames, 1 px noise. Every camera starts from
  the same guess (the long side, 1280 px) and ``calibrate(..., estimate_focal=...)`` finds
  them with the poses. Scored against the truth: each focal length, and the rotation between
  every camera pair.
- ``real``: Pose2Sim's Demo_SinglePerson through the nodes, ``epipose pipeline --detector
  mediapipe --no-learn`` with the calibration node's ``estimate_intrinsics: true`` (every
  camera's K replaced by the guess: principal point at the image centre, no distortion, f the
  long side, 1920 px). Scored against Qualisys's calibration: the focal lengths the node
  published on ``/epipose/<cam>/camera_info``, and the pipeline's own extrinsics figures.

    .venv/bin/python bench/bench_intrinsics.py [--sections synthetic real]

Targets: synthetic within 1 % and 0.2 deg; real within 5 %, extrinsics median <= 2 and max
<= 4 deg. Prints what it measured.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from pose2sim_demo import full_bag, pose2sim_demo  # noqa: E402

from epipose_core import strict_json  # noqa: E402
from epipose_core.cameras.calibration_files import load_calibration  # noqa: E402
from epipose_core.geometry import calibrate, relative_rotation_errors_deg  # noqa: E402
from epipose_core.geometry.focal_adjustment import guessed_camera  # noqa: E402
from epipose_core.synthetic import make_scene, ring_of_cameras  # noqa: E402
from epipose_ros.bag import BagReader  # noqa: E402
from epipose_ros.commands.offline import read_rig  # noqa: E402

EPIPOSE = Path(sys.executable).parent / "epipose"
SYNTHETIC_FOCAL = np.array([600.0, 850.0, 1100.0, 1400.0])
ESTIMATE_PARAMS = """
calibration:
  ros__parameters:
    estimate_intrinsics: true
"""
# The pipeline calibrates once 90 % of a short bag is in; this run waits for all of it.
EVERY_FRAME_PARAMS = ESTIMATE_PARAMS + "    min_frames: {frames}\n"


def _pair_errors(found, truth) -> np.ndarray:
    """Rotation errors (deg) between every camera pair, found against truth."""
    errors = relative_rotation_errors_deg(
        np.stack([camera.R for camera in found]), np.stack([camera.R for camera in truth])
    )
    return np.array(list(errors.values()))


def synthetic() -> bool:
    ring = ring_of_cameras(4, jitter=0.3, image_size=(1280, 720), distortion=(0.0,) * 5)
    truth = []
    for camera, focal in zip(ring, SYNTHETIC_FOCAL, strict=True):
        intrinsics = camera.K.copy()
        intrinsics[0, 0] = intrinsics[1, 1] = focal
        truth.append(replace(camera, K=intrinsics))
    scene = make_scene(cameras=truth, n_frames=300, noise_px=1.0)
    guesses = [guessed_camera(1280, 720, camera.name) for camera in truth]
    started = time.perf_counter()
    result = calibrate(
        scene.points2d, guesses, scene.confidence, person_height=1.75,
        estimate_focal=np.ones(len(truth), bool),
    )  # fmt: skip
    seconds = time.perf_counter() - started
    found = np.array([camera.focal_length for camera in result.cameras])
    errors = 100 * (found / SYNTHETIC_FOCAL - 1)
    rotations = _pair_errors(result.cameras, truth)
    print(f"synthetic, 4 cameras, 300 frames, 1 px noise, all guessed at 1280 px "
          f"({seconds:.0f} s):")  # fmt: skip
    assert result.focal_std is not None  # estimate_focal was given
    for camera, focal, error, std in zip(truth, found, errors, result.focal_std, strict=True):
        print(f"  {camera.name}: {focal:7.1f} px (true {camera.focal_length:6.1f}), "
              f"{error:+.2f} %, stated std {std:.2f} px")  # fmt: skip
    print(f"  rotation per camera pair: median {np.median(rotations):.3f} deg, "
          f"max {rotations.max():.3f} deg")  # fmt: skip
    held = np.abs(errors).max() <= 1.0 and rotations.max() <= 0.2
    print(
        f"  worst focal {np.abs(errors).max():.2f} %: {'within' if held else 'NOT within'} "
        "1 % and 0.2 deg"
    )
    return held


def _published_focal_lengths(recording: Path) -> dict[str, float]:
    """The last ``/epipose/<cam>/camera_info`` fx of each camera in a recording."""
    focal: dict[str, float] = {}
    reader = BagReader(recording)
    topics = [t.name for t in reader.topics() if t.name.startswith("/epipose/")
              and t.name.endswith("/camera_info")]  # fmt: skip
    for item in reader.messages(topics=topics):
        focal[item.topic.split("/")[2]] = float(item.message.k[0])
    return focal


def real(work: Path, every_frame: bool = False) -> bool | None:
    """The pipeline with every K guessed: the node calibrates at the pipeline's default (90 % of
    the bag's frames), or (``every_frame``) once all of them are in."""
    demo = pose2sim_demo()
    if demo is None:
        print("real: skipped (the pose2sim wheel could not be fetched from PyPI)")
        return None
    try:
        import mediapipe  # noqa: F401
    except ImportError:
        print("real: skipped (mediapipe is not installed: pip install -e '.[mediapipe]')")
        return None
    calibration = demo / "calibration" / "Calib.qca.txt"
    bag = full_bag(demo, "SinglePerson")
    tag = "every_frame" if every_frame else "default"
    params, out = work / f"estimate_{tag}.yaml", work / f"single_{tag}.mcap"
    frames = read_rig(bag).frames
    params.write_text(EVERY_FRAME_PARAMS.format(frames=frames) if every_frame else ESTIMATE_PARAMS)
    command = [str(EPIPOSE), "pipeline", str(bag), "--out", str(out),
               "--detector", "mediapipe", "--no-learn", "--params", str(params),
               "--reference-calibration", str(calibration)]  # fmt: skip
    started = time.perf_counter()
    run = subprocess.run(command, capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"epipose pipeline failed:\n{run.stderr[-3000:]}")
    seconds = time.perf_counter() - started
    summary = strict_json.loads(out.with_suffix(".summary.json").read_text())
    extrinsics = summary["evaluation"]["extrinsics"]
    quality = summary.get("calibration", {})
    focal = _published_focal_lengths(out)
    when = f"from all {frames} frames (min_frames: {frames})" if every_frame else "from 90 %"
    print(f"real, Demo_SinglePerson through the nodes, every K guessed at 1920 px, calibrated "
          f"{when} ({seconds:.0f} s; {out}):")  # fmt: skip
    errors = []
    stds = dict(zip(focal, quality.get("focal_std_px", [np.nan] * len(focal)), strict=False))
    for reference in load_calibration(calibration):
        error = 100 * (focal[reference.name] / reference.focal_length - 1)
        errors.append(error)
        print(f"  {reference.name}: {focal[reference.name]:7.1f} px (Qualisys "
              f"{reference.focal_length:6.1f}), {error:+.1f} %, stated std "
              f"{stds.get(reference.name, np.nan):.1f} px")  # fmt: skip
    median, worst = extrinsics["median_deg"], extrinsics["max_deg"]
    print(f"  extrinsics vs Qualisys per camera pair: median {median:.2f} deg, "
          f"max {worst:.2f} deg")  # fmt: skip
    held = max(abs(e) for e in errors) <= 5.0 and median <= 2.0 and worst <= 4.0
    print(f"  worst focal {max(abs(e) for e in errors):.1f} %: "
          f"{'within' if held else 'NOT within'} 5 %, 2 / 4 deg")  # fmt: skip
    return held


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sections", nargs="+", default=["synthetic", "real"],
                        choices=["synthetic", "real"])  # fmt: skip
    parser.add_argument("--work", help="keep the real run here (default: a temporary folder)")
    arguments = parser.parse_args()
    work = Path(arguments.work or tempfile.mkdtemp(prefix="bench_intrinsics_"))
    work.mkdir(parents=True, exist_ok=True)
    if "synthetic" in arguments.sections:
        synthetic()
    if "real" in arguments.sections:
        real(work)
        real(work, every_frame=True)


if __name__ == "__main__":
    main()
