"""Real footage end to end: the monocular models learned from a real rig, scored on a camera that
training never saw, against a reference made without the self-calibration.

    .venv/bin/python bench/bench_real.py                       # lifter, image network, labels
    .venv/bin/python bench/bench_real.py --kinds lifter        # only the lifter
    .venv/bin/python bench/bench_real.py --init-checkpoint bench_out/.../last.pt  # sim-to-real

Pose2Sim's Demo_SinglePerson (4 real cameras, 100 frames at 1088x1920, fetched once through
pip, see pose2sim_demo.py) becomes a bag with ``epipose bag from-videos`` (Qualisys intrinsics in
camera_info). Each model kind runs through ``epipose pipeline --detector mediapipe``: the rig
self-calibrates, cam01-03 label and train, cam04 (held out) gets the monocular skeletons.

Reference: the same mediapipe detections of all four cameras triangulated (robust) through the
Qualisys calibration, in cam04's frame (``epipose_ros.evaluation.truth_from_calibration``).
Scores: PMPJPE on the 12 limb joints BlazePose and H36M share, for the model and for the oracle
mean pose (the mean of the reference poses themselves, centred, aligned to each frame by the same
Procrustes). Labels of both triangulation methods are scored against the same reference.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from pose2sim_demo import CACHE, DEMO_NAMES, pose2sim_demo  # noqa: E402

from epipose_core import strict_json  # noqa: E402
from epipose_core.evaluation import oracle_mean_pose  # noqa: E402
from epipose_core.metrics import H36M_LIMB_JOINTS, pmpjpe  # noqa: E402
from epipose_ros.evaluation import read_recorded_run, truth_from_calibration  # noqa: E402

EPIPOSE = Path(sys.executable).parent / "epipose"
HELD_OUT = "cam04"
# The image network as bench_learning trains it (so its synthetic model can be the start).
IMAGE_PARAMS = """
trainer:
  ros__parameters:
    model_kind: image
    input_size: 128
    backbone: 18
    depth_bins: 32
    batch_size: 32
"""
DLT_PARAMS = """
calibration:
  ros__parameters:
    triangulation: dlt
"""


def _epipose(*arguments: str) -> float:
    started = time.perf_counter()
    run = subprocess.run([str(EPIPOSE), *arguments], capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"epipose {' '.join(arguments)} failed:\n{run.stderr[-3000:]}")
    return time.perf_counter() - started


def _real_bag(demo: Path) -> Path:
    bag = CACHE / "Demo_SinglePerson_full.mcap"
    if not bag.exists():
        videos = [str(demo / "videos" / f"{name}.mp4") for name in DEMO_NAMES]
        calibration = str(demo / "calibration" / "Calib.qca.txt")
        _epipose("bag", "from-videos", *videos, "--calibration", calibration, "--out", str(bag))
    return bag


def _pairs(run, truth, kind: str, camera: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 17, 3) predictions and references in ``camera``'s frame (mm) and (N, 17) valid."""
    poses = getattr(run, kind)[camera]
    reference_camera = truth.cameras[camera]
    predicted, reference = [], []
    for stamp, (joints, _) in sorted(poses.items()):
        world = truth.joints_at(camera, stamp)
        if world is not None:
            predicted.append(joints)
            reference.append(reference_camera.to_camera_frame(world))
    predicted, reference = 1000 * np.array(predicted), 1000 * np.array(reference)
    valid = np.isfinite(predicted).all(-1) & np.isfinite(reference).all(-1)
    return np.nan_to_num(predicted), np.nan_to_num(reference), valid


def score(out: Path, calibration: Path) -> dict:
    """Monocular (held-out camera) and label PMPJPE on the 12 limb joints vs the reference."""
    run = read_recorded_run(out, with_detections=True)
    truth = truth_from_calibration(run, calibration)
    result: dict = {"reference": truth.details}
    if run.skeletons.get(HELD_OUT):
        skeletons = list(run.skeletons[HELD_OUT].values())
        finite = sum(bool(np.isfinite(joints).all()) for joints, _ in skeletons)
        predicted, reference, valid = _pairs(run, truth, "skeletons", HELD_OUT)
        mean = np.repeat(oracle_mean_pose(reference, valid)[None], len(reference), axis=0)
        model = pmpjpe(predicted, reference, valid=valid, joints="limbs12")
        oracle = pmpjpe(mean, reference, valid=valid, joints="limbs12")
        result["monocular"] = {
            "camera": HELD_OUT,
            "skeletons": len(skeletons),
            "finite": finite,
            "scored": len(reference),
            "pmpjpe_mm": model,
            "mean_pose_pmpjpe_mm": oracle,
            "ratio": model / oracle,
        }
    labels = [_pairs(run, truth, "labels", camera) for camera in run.cameras]
    predicted, reference, valid = (np.concatenate(parts) for parts in zip(*labels))
    result["labels"] = {
        "poses": len(predicted),
        "joints_missing_pct": 100 * float(1 - valid[:, list(H36M_LIMB_JOINTS)].mean()),
        "pmpjpe_mm": pmpjpe(predicted, reference, valid=valid, joints="limbs12"),
    }
    return result


def _pipeline(bag: Path, out: Path, *options: str) -> dict:
    arguments = ("pipeline", str(bag), "--out", str(out), "--detector", "mediapipe", *options)
    seconds = _epipose(*arguments)
    summary = strict_json.loads(out.with_suffix(".summary.json").read_text())
    return {"seconds": seconds, "training": summary.get("training"), "calibration": summary}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kinds", nargs="+", default=["lifter", "image"])
    parser.add_argument("--lifter-steps", type=int, default=4000)
    parser.add_argument("--image-steps", type=int, default=350, help="~1.5 s each here")
    parser.add_argument("--init-checkpoint", help="the image network's start (sim-to-real)")
    parser.add_argument("--no-labels", action="store_true", help="skip the dlt labels run")
    parser.add_argument("--work", help="keep the outputs here (default: a temporary folder)")
    arguments = parser.parse_args()
    demo = pose2sim_demo()
    if demo is None:
        print("bench_real: skipped (the pose2sim wheel could not be fetched from PyPI)")
        return
    try:
        import mediapipe  # noqa: F401
    except ImportError:
        print("bench_real: skipped (mediapipe is not installed: pip install -e '.[mediapipe]')")
        return
    calibration = demo / "calibration" / "Calib.qca.txt"
    bag = _real_bag(demo)
    work = Path(arguments.work or tempfile.mkdtemp(prefix="bench_real_"))
    work.mkdir(parents=True, exist_ok=True)
    rows = {}
    for kind in arguments.kinds:
        options = ["--model", kind]
        if kind == "lifter":
            options += ["--train-steps", str(arguments.lifter_steps)]
        else:
            params = work / "image_params.yaml"
            params.write_text(IMAGE_PARAMS)
            options += ["--train-steps", str(arguments.image_steps), "--params", str(params)]
            if arguments.init_checkpoint:
                options += ["--init-checkpoint", arguments.init_checkpoint]
        out = work / f"{kind}.mcap"
        run = _pipeline(bag, out, *options)
        rows[kind] = {**run, **score(out, calibration)}
        print(strict_json.dumps({kind: rows[kind]["monocular"], "training": run["training"]}))
    if not arguments.no_labels:
        params = work / "dlt_params.yaml"
        params.write_text(DLT_PARAMS)
        out = work / "labels_dlt.mcap"
        run = _pipeline(bag, out, "--no-learn", "--params", str(params))
        rows["labels_dlt"] = {**run, **score(out, calibration)}
    _print(rows, arguments)
    (work / "bench_real.json").write_text(strict_json.dumps(rows))
    print(f"(outputs in {work})")


def _print(rows: dict, arguments) -> None:
    print(
        "\nReal footage (Pose2Sim Demo_SinglePerson, 4 cameras x 100 frames, mediapipe 2D): "
        f"trained on cam01-03, scored on {HELD_OUT} (held out), PMPJPE on the 12 limb joints "
        "against the detections of all 4 cameras triangulated through the Qualisys calibration"
    )
    print("\n| model | training | finite skeletons | PMPJPE mm | mean pose mm | ratio |")
    print("| --- | --- | --- | --- | --- | --- |")
    for kind in ("lifter", "image"):
        if kind not in rows:
            continue
        row, training = rows[kind]["monocular"], rows[kind]["training"]
        start = (
            f", from {arguments.init_checkpoint}"
            if kind == "image" and arguments.init_checkpoint
            else ""
        )
        print(
            f"| {kind} | {training['steps']} steps in {training['seconds']:.0f} s{start} | "
            f"{row['finite']} of {row['skeletons']} | {row['pmpjpe_mm']:.1f} | "
            f"{row['mean_pose_pmpjpe_mm']:.1f} | {row['ratio']:.2f} |"
        )
    print("\n| labels | triangulation | poses | limb joints missing | PMPJPE mm |")
    print("| --- | --- | --- | --- | --- |")
    for name, method in (("lifter", "robust"), ("image", "robust"), ("labels_dlt", "dlt")):
        if name in rows:
            labels = rows[name]["labels"]
            print(
                f"| {name} run | {method} | {labels['poses']} | "
                f"{labels['joints_missing_pct']:.1f} % | {labels['pmpjpe_mm']:.1f} |"
            )
    for name, row in rows.items():
        against = (row["calibration"] or {}).get("against_reference") or {}
        if against:
            print(
                f"extrinsics vs Qualisys ({name} run): median {against['median_deg']:.2f}, "
                f"max {against['max_deg']:.2f} deg"
            )


if __name__ == "__main__":
    main()
