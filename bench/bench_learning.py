"""A learning benchmark on synthetic recordings: self-supervised vs fully supervised.

    .venv/bin/python bench/bench_learning.py --epochs 14 --frames 400

Two bags from `epipose bag synth` with different seeds (so other motion and another rig):
the training bag's cameras 0-3 label and train, the test bag's camera 4 (a camera no model has
seen, on frames no model has seen) evaluates. ``--detector`` makes the 2D of both bags:
``mediapipe`` (the default) runs BlazePose on the rendered images, as on real footage, so the
crops follow its detections and the pseudo-labels are triangulated from them;
``ground_truth`` projects the true joints with 1 px of noise (near-perfect labels). A frame
the detector misses, or whose label is rejected, gives no crop; the counts are printed. Both
models train on the same crops for the same epochs, steps, batch size and architecture and
differ only in their 3D targets: the triangulated pseudo-labels or the bag's ground truth of
the same crops. Error: PMPJPE in mm (each pose aligned to the truth by a similarity) over the
test crops, and the same for the mean training pose and for the pseudo-labels themselves.
Epochs, not minutes, fix the budget, so a busy machine changes the time and not the figures.
``--out`` keeps the caches, both runs (``run_pseudo/last.pt`` is the self-supervised model)
and ``predictions.npz`` (the models' poses on the test crops and the self-supervised model's
on its training crops, with labels and truth, all in metres in each camera's frame) for
bench/bench_refinement.py.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


from epipose_core.geometry import similarity_transform  # noqa: E402
from epipose_core.geometry.rotations import apply_similarity  # noqa: E402
from epipose_core.skeleton import H36M_JOINTS  # noqa: E402
from epipose_core.training.dataset import LabelCache  # noqa: E402
from epipose_core.training.predict import poses_from_targets, predict_targets  # noqa: E402
from epipose_core.training.trainer import TrainingOptions, train  # noqa: E402
from epipose_ros.commands.label import build_label_cache  # noqa: E402
from epipose_ros.commands.make_bags import SynthOptions, synthesize_bag  # noqa: E402

CAMERAS = 5
TEST_CAMERA = 4
BATCH_SIZE = 32
DEPTH_BINS = 32


def _joint_errors_mm(predicted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N, J) joint errors in mm after aligning each (J, 3) pose to the truth by a similarity
    fitted on its finite joints; NaN where the pose has no joint."""
    errors = []
    for pose, true in zip(predicted, truth, strict=True):
        aligned = apply_similarity(pose, *similarity_transform(pose, true))
        errors.append(np.linalg.norm(aligned - true, axis=-1) * 1000)
    return np.array(errors)


def _pmpjpe_mm(predicted: np.ndarray, truth: np.ndarray) -> float:
    """Mean over the poses of each pose's mean joint error (finite joints), mm."""
    return float(np.nanmean(np.nanmean(_joint_errors_mm(predicted, truth), axis=1)))


def _predict(model, cache: LabelCache, indices: np.ndarray) -> np.ndarray:
    """(N, 17, 3) the model's poses on the crops, metres in the camera frame, each root at the
    truth's depth (PMPJPE does not see it)."""
    depths = cache.arrays["truth_camera"][indices][:, 0, 2]
    return poses_from_targets(predict_targets(model, cache, indices), cache, indices, depths)


def _cache_counts(meta: dict, cache: LabelCache, frames: int) -> dict:
    """What the detector and the labelling left of a bag's frames: crops per camera, frames
    without a label (missed by the detector in all but one camera, or rejected)."""
    per_camera = np.bincount(cache.arrays["camera"], minlength=CAMERAS)
    labelled = meta["frames"] - meta["frames_rejected"]
    return {
        "crops": len(cache),
        "crops_per_camera": per_camera.tolist(),
        "frames": frames,
        "frames_synchronised": meta["frames"],
        "frames_rejected": meta["frames_rejected"],
        "frames_without_label": frames - labelled,
        "samples_skipped": meta["samples_skipped"],
        "calibration_reprojection_px": meta["reprojection_px"],
        "rotation_vs_truth_deg": {
            key: round(meta["against_reference"][key], 3) for key in ("median_deg", "max_deg")
        },
    }


def _label_quality(cache: LabelCache, indices: np.ndarray) -> dict:
    """The pseudo-labels against the truth of the same crops (mm after a similarity), and how
    many of their joints carry no label (weight 0 in training)."""
    labels = cache.arrays["label_camera"][indices]
    errors = _joint_errors_mm(labels, cache.arrays["truth_camera"][indices])
    missing = ~np.isfinite(labels).all(-1)
    return {
        "pmpjpe_mm": float(np.nanmean(np.nanmean(errors, axis=1))),
        "median_pose_mm": float(np.nanmedian(np.nanmean(errors, axis=1))),
        "per_joint_mm": {
            name: round(float(value), 1)
            for name, value in zip(H36M_JOINTS, np.nanmean(errors, axis=0), strict=True)
        },
        "joints_without_label": int(missing.sum()),
        "joints": int(missing.size),
    }


def _skipped_steps(run: Path) -> int:
    with open(run / "loss.csv", newline="") as stream:
        return sum(int(row["skipped_steps"]) for row in csv.DictReader(stream))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--frames", type=int, default=400)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--backbone", type=int, default=18)
    parser.add_argument(
        "--detector",
        choices=("mediapipe", "ground_truth"),
        default="mediapipe",
        help="the 2D of both bags: BlazePose on the renders, or the projected truth + 1 px noise",
    )
    parser.add_argument("--out", help="keep caches, runs and predictions here")
    arguments = parser.parse_args()
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder:
        work = Path(arguments.out or folder)
        work.mkdir(parents=True, exist_ok=True)
        for name in ("run_pseudo", "run_truth"):
            if (work / name / "last.pt").exists():
                sys.exit(f"{work / name} holds a run already; give another --out")
        synth = {"cameras": CAMERAS, "frames": arguments.frames}
        synthesize_bag(work / "train.mcap", SynthOptions(**synth, seed=1))
        synthesize_bag(work / "test.mcap", SynthOptions(**synth, seed=2))
        begun = time.perf_counter()
        metas = {
            name: build_label_cache(
                work / f"{name}.mcap", work / name, arguments.detector, arguments.size
            )
            for name in ("train", "test")
        }
        labelling_seconds = time.perf_counter() - begun
        train_cache, test_cache = LabelCache(work / "train"), LabelCache(work / "test")
        training = np.flatnonzero(train_cache.arrays["camera"] != TEST_CAMERA)
        testing = np.flatnonzero(test_cache.arrays["camera"] == TEST_CAMERA)
        truth = test_cache.arrays["truth_camera"][testing]
        results, saved = {}, {"test_truth_poses": truth}
        for targets in ("pseudo", "truth"):
            options = TrainingOptions(
                epochs=arguments.epochs,
                batch_size=BATCH_SIZE,
                backbone=arguments.backbone,
                depth_bins=DEPTH_BINS,
                targets=targets,
                workers=2,
            )
            begun = time.perf_counter()
            model = train(work / "train", work / f"run_{targets}", options, indices=training)
            seconds = time.perf_counter() - begun
            predicted = _predict(model, test_cache, testing)
            saved[f"test_{targets}"] = predicted
            if targets == "pseudo":
                saved["train_pseudo"] = _predict(model, train_cache, training)
            results[targets] = {
                "pmpjpe_mm": _pmpjpe_mm(predicted, truth),
                "train_seconds": round(seconds, 1),
                "skipped_steps": _skipped_steps(work / f"run_{targets}"),
            }
        mean_targets = np.nanmean(train_cache.arrays["truth_targets"][training], axis=0)
        mean_pose = poses_from_targets(
            np.repeat(mean_targets[None], len(testing), 0), test_cache, testing, truth[:, 0, 2]
        )
        results["mean_pose"] = {"pmpjpe_mm": _pmpjpe_mm(mean_pose, truth)}
        counts = {
            name: _cache_counts(metas[name], cache, arguments.frames)
            for name, cache in (("train", train_cache), ("test", test_cache))
        }
        labels = {
            "train cameras 0-3": _label_quality(train_cache, training),
            f"test camera {TEST_CAMERA}": _label_quality(test_cache, testing),
        }
        if arguments.out:
            np.savez(
                work / "predictions.npz",
                train_labels=train_cache.arrays["label_camera"][training],
                train_truth=train_cache.arrays["truth_camera"][training],
                **saved,
            )
    ratio = results["pseudo"]["pmpjpe_mm"] / results["truth"]["pmpjpe_mm"]
    print(file=sys.stderr)  # the progress bars' last line ends without a newline
    steps = arguments.epochs * (len(training) // BATCH_SIZE)
    print(
        json.dumps(
            {
                "detector": arguments.detector,
                "learning": results,
                "ratio": ratio,
                "epochs": arguments.epochs,
                "steps": steps,
                "batch_size": BATCH_SIZE,
                "model": {
                    "backbone": f"resnet{arguments.backbone}",
                    "input_size": arguments.size,
                    "depth_bins": DEPTH_BINS,
                },
                "train_crops": len(training),
                "test_crops": len(testing),
                "caches": counts,
                "pseudo_labels_vs_truth": labels,
                "labelling_seconds": round(labelling_seconds, 1),
                "seconds": round(time.perf_counter() - started, 1),
            }
        )
    )
    print()
    print(
        f"2D: {arguments.detector}; {len(training)} training crops (cameras 0-3 of the training"
        f" bag), {len(testing)} test crops (camera {TEST_CAMERA} of the test bag);"
        f" {arguments.epochs} epochs = {steps} steps of {BATCH_SIZE} for each model"
    )
    for name in ("train", "test"):
        row = counts[name]
        print(
            f"{name} cache: {row['crops']} crops (per camera {row['crops_per_camera']}),"
            f" {row['frames_without_label']} of {row['frames']} frames without a label"
            f" ({row['frames_rejected']} rejected), skipped samples {row['samples_skipped']},"
            f" rig vs truth median {row['rotation_vs_truth_deg']['median_deg']:.2f}"
            f" / max {row['rotation_vs_truth_deg']['max_deg']:.2f} deg"
        )
    for name, row in labels.items():
        print(
            f"pseudo-labels vs truth, {name}: PMPJPE {row['pmpjpe_mm']:.1f} mm"
            f" (median pose {row['median_pose_mm']:.1f}), {row['joints_without_label']} of"
            f" {row['joints']} joints without a label"
        )
    print()
    print("| model | PMPJPE mm (held-out camera and frames) | training time |")
    print("| --- | --- | --- |")
    for name, label in (
        ("pseudo", "self-supervised (pseudo-labels)"),
        ("truth", "fully supervised (ground truth)"),
    ):
        row = results[name]
        print(f"| {label} | {row['pmpjpe_mm']:.1f} | {row['train_seconds']:.0f} s |")
    print(f"| mean training pose | {results['mean_pose']['pmpjpe_mm']:.1f} | |")
    print(f"self-supervised / supervised: {ratio:.2f} (target <= 1.15; paper 1.50 on H36M)")
    if arguments.out:
        print(
            f"self-supervised checkpoint: {Path(arguments.out) / 'run_pseudo' / 'last.pt'}"
            f" (resnet{arguments.backbone}, {arguments.size} px, {DEPTH_BINS} depth bins)"
        )


if __name__ == "__main__":
    main()
