"""A first learning benchmark on synthetic recordings: self-supervised vs fully supervised.

    .venv/bin/python bench/bench_learning.py --epochs 6

Two bags from `epipose bag synth` with different seeds (so other motion and another rig):
the training bag's cameras 0-3 label and train, the test bag's camera 4 (a camera no model has
seen, on frames no model has seen) evaluates. Both models get the same epochs on the same crops
(the ground_truth detector makes the 2D, so the two differ only in their 3D targets:
triangulated pseudo-labels vs the bag's ground truth). Error: PMPJPE in mm (each pose aligned
to the truth by a similarity) over the test crops, and the same for the mean training pose.
Epochs, not minutes, fix the budget, so a busy machine changes the time and not the figures.
``--out`` keeps the caches, both runs and ``predictions.npz`` (the models' poses on the test
crops and the self-supervised model's on its training crops, with labels and truth, all in
metres in each camera's frame) for bench/bench_refinement.py.
"""

from __future__ import annotations

import argparse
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
from epipose_core.training.dataset import LabelCache  # noqa: E402
from epipose_core.training.predict import poses_from_targets, predict_targets  # noqa: E402
from epipose_core.training.trainer import TrainingOptions, train  # noqa: E402
from epipose_ros.label_cache import build_label_cache  # noqa: E402
from epipose_ros.recordings import SynthOptions, synthesize_bag  # noqa: E402


def _pmpjpe_mm(predicted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N,) mean joint error in mm after aligning each (17, 3) pose by a similarity."""
    errors = []
    for pose, true in zip(predicted, truth, strict=True):
        aligned = apply_similarity(pose, *similarity_transform(pose, true))
        errors.append(np.linalg.norm(aligned - true, axis=-1).mean() * 1000)
    return np.array(errors)


def _predict(model, cache: LabelCache, indices: np.ndarray) -> np.ndarray:
    """(N, 17, 3) the model's poses on the crops, metres in the camera frame, each root at the
    truth's depth (PMPJPE does not see it)."""
    depths = cache.arrays["truth_camera"][indices][:, 0, 2]
    return poses_from_targets(predict_targets(model, cache, indices), cache, indices, depths)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--frames", type=int, default=400)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--backbone", type=int, default=18)
    parser.add_argument("--out", help="keep caches, runs and predictions here")
    arguments = parser.parse_args()
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder:
        work = Path(arguments.out or folder)
        work.mkdir(parents=True, exist_ok=True)
        synth = {"cameras": 5, "frames": arguments.frames}
        synthesize_bag(work / "train.mcap", SynthOptions(**synth, seed=1))
        synthesize_bag(work / "test.mcap", SynthOptions(**synth, seed=2))
        build_label_cache(work / "train.mcap", work / "train", "ground_truth", arguments.size)
        build_label_cache(work / "test.mcap", work / "test", "ground_truth", arguments.size)
        train_cache, test_cache = LabelCache(work / "train"), LabelCache(work / "test")
        training = np.flatnonzero(train_cache.arrays["camera"] < 4)
        testing = np.flatnonzero(test_cache.arrays["camera"] == 4)
        truth = test_cache.arrays["truth_camera"][testing]
        results, saved = {}, {"test_truth_poses": truth}
        for targets in ("pseudo", "truth"):
            options = TrainingOptions(
                epochs=arguments.epochs,
                backbone=arguments.backbone,
                depth_bins=32,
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
                "pmpjpe_mm": float(_pmpjpe_mm(predicted, truth).mean()),
                "train_seconds": round(seconds, 1),
            }
        mean_targets = np.nanmean(train_cache.arrays["truth_targets"][training], axis=0)
        mean_pose = poses_from_targets(
            np.repeat(mean_targets[None], len(testing), 0), test_cache, testing, truth[:, 0, 2]
        )
        results["mean_pose"] = {"pmpjpe_mm": float(_pmpjpe_mm(mean_pose, truth).mean())}
        if arguments.out:
            np.savez(
                work / "predictions.npz",
                train_labels=train_cache.arrays["label_camera"][training],
                train_truth=train_cache.arrays["truth_camera"][training],
                **saved,
            )
    ratio = results["pseudo"]["pmpjpe_mm"] / results["truth"]["pmpjpe_mm"]
    print(
        json.dumps(
            {
                "learning": results,
                "ratio": ratio,
                "epochs": arguments.epochs,
                "train_crops": len(training),
                "test_crops": len(testing),
                "seconds": round(time.perf_counter() - started, 1),
            }
        )
    )
    print("| model | PMPJPE mm (held-out camera and frames) | training time |")
    print("| --- | --- | --- |")
    for name, label in (
        ("pseudo", "self-supervised (pseudo-labels)"),
        ("truth", "fully supervised (ground truth)"),
    ):
        row = results[name]
        print(f"| {label} | {row['pmpjpe_mm']:.1f} | {row['train_seconds']:.0f} s |")
    print(f"| mean training pose | {results['mean_pose']['pmpjpe_mm']:.1f} | |")
    print(f"self-supervised / supervised: {ratio:.2f} (target <= 1.3; paper 1.50 on H36M)")


if __name__ == "__main__":
    main()
