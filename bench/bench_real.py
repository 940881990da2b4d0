"""Real footage end to end: the monocular models learned from a real rig, scored on cameras
that training never saw and on people it never saw, against a reference made without the
self-calibration.

    .venv/bin/python bench/bench_real.py                  # every camera held out, new people
    .venv/bin/python bench/bench_real.py --sections holdout --cameras cam02
    .venv/bin/python bench/bench_real.py --sections image labels  # the image network on cam04
    .venv/bin/python bench/bench_real.py --sections image --init-checkpoint bench_out/.../last.pt

Pose2Sim's Demo_SinglePerson (4 real cameras, 100 frames at 1088x1920, fetched once through
pip, see pose2sim_demo.py) becomes a bag with ``epipose bag from-videos`` (Qualisys intrinsics in
camera_info). Every run goes through ``epipose pipeline --detector mediapipe``: the rig
self-calibrates from all four cameras and labels them, the other three cameras' labels train
the lifter, and the held-out camera gets the monocular skeletons.

- ``holdout``: each of the 4 cameras held out in turn (``--inference-camera``), a lifter trained
  for each.
- ``new_people``: each held-out camera's lifter run (``--model-checkpoint``, no training) on
  that camera of Demo_MultiPerson: the same rig, two other people, other motions, and a
  viewpoint the model never trained on.
- ``image``, ``labels``: the paper's image network on cam04; the dlt labels.

Each run is scored by the pipeline itself with ``epipose eval``'s code
(``--reference-calibration Calib.qca.txt --joints limbs12``): the recorded mediapipe detections
of all four cameras triangulated through the Qualisys calibration, in each scored camera's
frame (``epipose_ros.commands.recorded_run.reference_truths``), in two ways. The robust
reference keeps the views that agree, as the labels do, so it shares their choice where
BlazePose contradicts itself across the cameras; the consistent one (``*``) keeps only the
joints 3+ views agree on within the consistency gate, a reference that shares no such choice.
Scores: PMPJPE on the 12 limb joints BlazePose and H36M share, for the model and for the oracle
mean pose (the reference poses' own mean, aligned to each frame by the same Procrustes).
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

from pose2sim_demo import (  # noqa: E402
    DEMO_NAMES,
    demo_folder,
    full_bag,
    pose2sim_demo,
)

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


def _limbs(summary: dict, pose_set: str) -> dict | None:
    """``epipose eval``'s numbers of one set on the 12 limb joints, from the run's summary."""
    numbers = summary["evaluation"]["sets"].get(pose_set)
    if numbers is None:
        return None
    return {"poses": numbers["poses"], "scored": numbers["scored_poses"],
            **numbers["protocols"]["limbs12"]}  # fmt: skip


def _pipeline(bag: Path, out: Path, calibration: Path, *options: str) -> dict:
    """One pipeline run, scored by the pipeline itself (``epipose eval``'s code, limbs12)
    against both references (the consistent one's sets are marked ``*``)."""
    scoring = ("--reference-calibration", str(calibration), "--joints", "limbs12")
    arguments = ("pipeline", str(bag), "--out", str(out), "--detector", "mediapipe", *scoring)
    seconds = _epipose(*arguments, *options)
    summary = strict_json.loads(out.with_suffix(".summary.json").read_text())
    if "error" in summary["evaluation"]:
        raise RuntimeError(f"no evaluation of {out}: {summary['evaluation']['error']}")
    reference = summary["evaluation"]["settings"]["reference"] or {}
    row = {"seconds": seconds, "training": summary.get("training"),
           "extrinsics": summary["evaluation"].get("extrinsics"),
           "labels": _limbs(summary, "labels"), "labels*": _limbs(summary, "labels*"),
           "consistent_limb_frames": reference.get("consistent_limb_frames"),
           "consistent_joints_fraction": reference.get("consistent_joints_fraction"),
           "eval_dir": str(out.with_name(f"{out.stem}_eval"))}  # fmt: skip
    for mark in ("", "*"):
        model, oracle = _limbs(summary, "monocular" + mark), _limbs(summary, "mean pose" + mark)
        if model is not None:
            mean_pose = oracle["pmpjpe_mm"]
            row["monocular" + mark] = {
                **model,
                "mean_pose_pmpjpe_mm": mean_pose,
                "ratio": model["pmpjpe_mm"] / mean_pose,
            }
    return row


def _holdout(bag: Path, calibration: Path, work: Path, arguments) -> dict[str, dict]:
    """A lifter trained on the other cameras for each held-out camera."""
    rows = {}
    for camera in arguments.cameras:
        out = work / f"lifter_{camera}.mcap"
        options = ["--model", "lifter", "--train-steps", str(arguments.lifter_steps)]
        rows[camera] = _pipeline(bag, out, calibration, *options, "--inference-camera", camera)
        print(strict_json.dumps({f"held out {camera}": _brief(rows[camera])}), flush=True)
    return rows


def _new_people(models: dict[str, dict], work: Path) -> dict[str, dict]:
    """Each held-out camera's lifter on that camera of Demo_MultiPerson (no training)."""
    demo = demo_folder("MultiPerson")
    if demo is None:
        print("bench_real: new people skipped (the pose2sim wheel could not be fetched)")
        return {}
    bag, calibration = full_bag(demo, "MultiPerson"), demo / "calibration" / "Calib.qca.txt"
    rows = {}
    for camera, trained in models.items():
        checkpoint = trained["training"]["checkpoint"]
        out = work / f"new_people_{camera}.mcap"
        options = ("--model-checkpoint", checkpoint, "--inference-camera", camera)
        rows[camera] = _pipeline(bag, out, calibration, *options)
        print(strict_json.dumps({f"new people {camera}": _brief(rows[camera])}), flush=True)
    return rows


def _tile_skeletons(rows: dict[str, dict], path: Path) -> Path:
    """Each run's best, median and worst monocular skeletons against the consistent reference
    (its eval's ``skeletons_monocular*.png``), side by side in one picture."""
    import cv2
    import numpy as np

    pictures = [cv2.imread(str(Path(row["eval_dir"]) / "skeletons_monocular*.png"))
                for row in rows.values()]  # fmt: skip
    pictures = [picture for picture in pictures if picture is not None]
    height = min(picture.shape[0] for picture in pictures)
    pictures = [cv2.resize(p, (p.shape[1] * height // p.shape[0], height)) for p in pictures]
    cv2.imwrite(str(path), np.hstack(pictures))
    return path


def _brief(row: dict) -> dict:
    return {mark or "robust": {key: row[f"monocular{mark}"][key] for key in
                               ("pmpjpe_mm", "mean_pose_pmpjpe_mm", "ratio", "scored")}
            for mark in ("", "*") if f"monocular{mark}" in row}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sections", nargs="+", default=["holdout", "new_people"],
                        choices=["holdout", "new_people", "image", "labels"])  # fmt: skip
    parser.add_argument("--cameras", nargs="+", default=list(DEMO_NAMES), help="held out")
    parser.add_argument("--lifter-steps", type=int, default=28000, help="the pipeline default")
    parser.add_argument("--image-steps", type=int, default=350, help="~1.5 s each here")
    parser.add_argument("--init-checkpoint", help="the image network's start (sim-to-real)")
    parser.add_argument("--work", help="keep the outputs here (default: a temporary folder)")
    parser.add_argument("--report", help="print the tables of this bench_real.json and stop")
    arguments = parser.parse_args()
    if arguments.report:
        report = Path(arguments.report)
        _report(strict_json.loads(report.read_text()), arguments, report.parent)
        return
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
    bag = full_bag(demo, "SinglePerson")
    work = Path(arguments.work or tempfile.mkdtemp(prefix="bench_real_"))
    work.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    if "holdout" in arguments.sections or "new_people" in arguments.sections:
        results["holdout"] = _holdout(bag, calibration, work, arguments)
    if "new_people" in arguments.sections:
        results["new_people"] = _new_people(results["holdout"], work)
    if "image" in arguments.sections:
        params = work / "image_params.yaml"
        params.write_text(IMAGE_PARAMS)
        options = ["--model", "image", "--train-steps", str(arguments.image_steps),
                   "--params", str(params), "--inference-camera", HELD_OUT]  # fmt: skip
        if arguments.init_checkpoint:
            options += ["--init-checkpoint", arguments.init_checkpoint]
        results["image"] = _pipeline(bag, work / "image.mcap", calibration, *options)
    if "labels" in arguments.sections:
        params = work / "dlt_params.yaml"
        params.write_text(DLT_PARAMS)
        out = work / "labels_dlt.mcap"
        results["labels_dlt"] = _pipeline(
            bag, out, calibration, "--no-learn", "--params", str(params)
        )
    (work / "bench_real.json").write_text(strict_json.dumps(results))
    _report(results, arguments, work)
    print(f"(outputs in {work}; each run's figures in its *_eval folder)")


def _report(results: dict, arguments, work: Path) -> None:
    """The tables, and the skeletons of each section's runs in one picture each."""
    _print(results, arguments)
    for section in ("holdout", "new_people"):
        if results.get(section):
            print(f"{section}: {_tile_skeletons(results[section], work / f'{section}.png')}")


def _ratio_rows(rows: dict[str, dict], mark: str) -> list[str]:
    lines = []
    for camera, row in rows.items():
        model = row.get(f"monocular{mark}")
        if model is None:
            lines.append(f"| {camera} | no skeletons scored |")
            continue
        kept = (
            f" | {100 * row['consistent_joints_fraction']:.0f} % of the joints (all 12 limb "
            f"joints in {row['consistent_limb_frames']} frames)"
            if mark else " | every joint"
        )  # fmt: skip
        lines.append(
            f"| {camera} | {model['scored']} of {model['poses']} | {model['pmpjpe_mm']:.1f} | "
            f"{model['mean_pose_pmpjpe_mm']:.1f} | {model['ratio']:.2f}{kept} |"
        )
    ratios = [row[f"monocular{mark}"]["ratio"] for row in rows.values()
              if f"monocular{mark}" in row]  # fmt: skip
    if ratios:
        lines.append(f"| mean of {len(ratios)} | | | | {sum(ratios) / len(ratios):.2f} | |")
        lines.append(f"| worst | | | | {max(ratios):.2f} | |")
    return lines


def _monocular_tables(title: str, rows: dict[str, dict]) -> None:
    for mark, reference in (("*", "consistent reference (joints 3+ views agree on)"),
                            ("", "robust reference (epipose eval's own rows)")):  # fmt: skip
        print(f"\n{title}, {reference}:")
        print("| camera | scored skeletons | PMPJPE mm | mean pose mm | ratio | reference kept |")
        print("| --- | --- | --- | --- | --- | --- |")
        print("\n".join(_ratio_rows(rows, mark)))


def _print(results: dict, arguments) -> None:
    print(
        "\nReal footage (Pose2Sim, 4 cameras x 100 frames, mediapipe 2D), PMPJPE on the 12 limb "
        "joints against the detections of all 4 cameras triangulated through the Qualisys "
        "calibration"
    )
    if results.get("holdout"):
        steps = next(iter(results["holdout"].values()))["training"]
        _monocular_tables(
            f"Demo_SinglePerson, each camera held out (lifter, {steps['steps']} steps, "
            f"{max(r['training']['seconds'] for r in results['holdout'].values()):.0f} s at "
            "most)",
            results["holdout"],
        )
    if results.get("new_people"):
        _monocular_tables(
            "New people: Demo_MultiPerson's two people, each camera by the lifter that "
            "Demo_SinglePerson's other cameras trained", results["new_people"],
        )  # fmt: skip
    if "image" in results:
        row, training = results["image"]["monocular"], results["image"]["training"]
        start = f", from {arguments.init_checkpoint}" if arguments.init_checkpoint else ""
        print(f"\nimage network on {HELD_OUT}: {training['steps']} steps in "
              f"{training['seconds']:.0f} s{start}, {row['pmpjpe_mm']:.1f} mm vs the mean "
              f"pose's {row['mean_pose_pmpjpe_mm']:.1f} ({row['ratio']:.2f})")  # fmt: skip
    print("\n| labels of the run | poses | scored | PMPJPE mm | consistent* mm |")
    print("| --- | --- | --- | --- | --- |")
    runs = {f"holdout {camera}": row for camera, row in results.get("holdout", {}).items()}
    runs.update({name: results[name] for name in ("image", "labels_dlt") if name in results})
    for name, row in runs.items():
        labels, consistent = row["labels"], row.get("labels*") or {}
        print(f"| {name} | {labels['poses']} | {labels['scored']} | {labels['pmpjpe_mm']:.1f} | "
              f"{consistent.get('pmpjpe_mm', float('nan')):.1f} |")  # fmt: skip
    for name, row in runs.items():
        against = row["extrinsics"] or {}
        if against:
            print(f"extrinsics vs Qualisys ({name}): median {against['median_deg']:.2f}, "
                  f"max {against['max_deg']:.2f} deg")  # fmt: skip


if __name__ == "__main__":
    main()
