"""Real footage end to end: the monocular models learned from a real rig, scored on a camera that
training never saw, against a reference made without the self-calibration.

    .venv/bin/python bench/bench_real.py                       # lifter, image network, labels
    .venv/bin/python bench/bench_real.py --kinds lifter        # only the lifter
    .venv/bin/python bench/bench_real.py --init-checkpoint bench_out/.../last.pt  # sim-to-real

Pose2Sim's Demo_SinglePerson (4 real cameras, 100 frames at 1088x1920, fetched once through
pip, see pose2sim_demo.py) becomes a bag with ``epipose bag from-videos`` (Qualisys intrinsics in
camera_info). Each model kind runs through ``epipose pipeline --detector mediapipe``: the rig
self-calibrates, cam01-03 label and train, cam04 (held out) gets the monocular skeletons.

Each run is scored by the pipeline itself with ``epipose eval``'s code
(``--reference-calibration Calib.qca.txt --joints limbs12``): the reference is the same
mediapipe detections of all four cameras triangulated (robust) through the Qualisys calibration,
in each scored camera's frame (``epipose_ros.commands.evaluate.truth_from_calibration``). Scores:
PMPJPE on the 12 limb joints BlazePose and H36M share, for the model and for the oracle mean
pose (the mean of the reference poses themselves, centred, aligned to each frame by the same
Procrustes). Labels of both triangulation methods are scored against the same reference.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from pose2sim_demo import CACHE, DEMO_NAMES, pose2sim_demo  # noqa: E402

from epipose_core import strict_json  # noqa: E402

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


def _limbs(summary: dict, pose_set: str) -> dict | None:
    """``epipose eval``'s numbers of one set on the 12 limb joints, from the run's summary."""
    numbers = summary["evaluation"]["sets"].get(pose_set)
    if numbers is None:
        return None
    return {"poses": numbers["poses"], "scored": numbers["scored_poses"],
            **numbers["protocols"]["limbs12"]}  # fmt: skip


def _pipeline(bag: Path, out: Path, calibration: Path, *options: str) -> dict:
    """One pipeline run, scored by the pipeline itself (``epipose eval``'s code, limbs12)."""
    scoring = ("--reference-calibration", str(calibration), "--joints", "limbs12")
    arguments = ("pipeline", str(bag), "--out", str(out), "--detector", "mediapipe", *scoring)
    seconds = _epipose(*arguments, *options)
    summary = strict_json.loads(out.with_suffix(".summary.json").read_text())
    if "error" in summary["evaluation"]:
        raise RuntimeError(f"no evaluation of {out}: {summary['evaluation']['error']}")
    row = {"seconds": seconds, "training": summary.get("training"),
           "extrinsics": summary["evaluation"].get("extrinsics"),
           "labels": _limbs(summary, "labels")}  # fmt: skip
    model, oracle = _limbs(summary, "monocular"), _limbs(summary, "mean pose")
    if model is not None:
        row["monocular"] = {**model, "mean_pose_pmpjpe_mm": oracle["pmpjpe_mm"],
                            "ratio": model["pmpjpe_mm"] / oracle["pmpjpe_mm"]}  # fmt: skip
    return row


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
        rows[kind] = _pipeline(bag, out, calibration, *options)
        print(
            strict_json.dumps(
                {kind: rows[kind].get("monocular"), "training": rows[kind]["training"]}
            )
        )
    if not arguments.no_labels:
        params = work / "dlt_params.yaml"
        params.write_text(DLT_PARAMS)
        out = work / "labels_dlt.mcap"
        rows["labels_dlt"] = _pipeline(
            bag, out, calibration, "--no-learn", "--params", str(params)
        )
    _print(rows, arguments)
    (work / "bench_real.json").write_text(strict_json.dumps(rows))
    print(f"(outputs in {work})")


def _print(rows: dict, arguments) -> None:
    print(
        "\nReal footage (Pose2Sim Demo_SinglePerson, 4 cameras x 100 frames, mediapipe 2D): "
        f"trained on cam01-03, scored on {HELD_OUT} (held out), PMPJPE on the 12 limb joints "
        "against the detections of all 4 cameras triangulated through the Qualisys calibration"
    )
    print("\n| model | training | scored skeletons | PMPJPE mm | mean pose mm | ratio |")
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
            f"{row['scored']} of {row['poses']} | {row['pmpjpe_mm']:.1f} | "
            f"{row['mean_pose_pmpjpe_mm']:.1f} | {row['ratio']:.2f} |"
        )
    print("\n| labels | triangulation | poses | scored | PMPJPE mm |")
    print("| --- | --- | --- | --- | --- |")
    for name, method in (("lifter", "robust"), ("image", "robust"), ("labels_dlt", "dlt")):
        if name in rows:
            labels = rows[name]["labels"]
            print(
                f"| {name} run | {method} | {labels['poses']} | "
                f"{labels['scored']} | {labels['pmpjpe_mm']:.1f} |"
            )
    for name, row in rows.items():
        against = row["extrinsics"] or {}
        if against:
            print(
                f"extrinsics vs Qualisys ({name} run): median {against['median_deg']:.2f}, "
                f"max {against['max_deg']:.2f} deg"
            )


if __name__ == "__main__":
    main()
