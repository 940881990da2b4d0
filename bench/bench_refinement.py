"""Does the refinement unit lower the self-supervised model's error on held-out data?

    .venv/bin/python bench/bench_learning.py --epochs 14 --frames 400 --out bench_out/learning
    .venv/bin/python bench/bench_refinement.py bench_out/learning

Takes the self-supervised model that bench_learning.py trained and fits the refinement unit
without any 3D ground truth, two ways: on the model's own poses against the pseudo-labels of
the training bag's crops (all five cameras: four it trained on, one it never saw), and on the
pseudo-labels seen from random views with noise fitted to the model's residuals (on all
training crops, or only on the training bag's fifth camera, which the model never trained on,
so its residuals look like the errors it makes in use; still no ground truth). Then it scores
the test bag's held-out camera (other motion, other rig, never seen by model or unit): PMPJPE
in mm against the ground truth, before and after.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from epipose_core.evaluation.metrics import pmpjpe  # noqa: E402
from epipose_core.models import load_checkpoint  # noqa: E402
from epipose_core.models.refinement import refine  # noqa: E402
from epipose_core.training.dataset import LabelCache  # noqa: E402
from epipose_core.training.predict import poses_from_targets, predict_targets  # noqa: E402
from epipose_core.training.refine_cache import fit_refinement, predict_cache  # noqa: E402
from epipose_core.training.targets import ROOT_JOINT  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("learning", help="the --out folder of bench_learning.py")
    parser.add_argument("--epochs", type=int, default=60)
    parser.add_argument("--views", type=int, default=4)
    arguments = parser.parse_args()
    folder = Path(arguments.learning)
    model_path = folder / "run_pseudo" / "last.pt"
    if not model_path.exists():
        sys.exit(f"{model_path} is missing: run bench/bench_learning.py --out {folder} first")
    train_cache, test_cache = LabelCache(folder / "train"), LabelCache(folder / "test")
    testing = np.flatnonzero(test_cache.arrays["camera"] == 4)
    truth = test_cache.arrays["truth_camera"][testing]
    targets = predict_targets(load_checkpoint(model_path), test_cache, testing)
    test_poses = poses_from_targets(targets, test_cache, testing, truth[:, ROOT_JOINT, 2])
    before = pmpjpe(test_poses * 1000, truth * 1000)
    predictions = predict_cache(model_path, train_cache)
    results = {"before_mm": before, "test_crops": len(testing)}
    unseen = predictions.cameras == 4  # the training bag's camera no model trained on
    variants = (
        ("pairs", None, None),
        ("simulated", predictions.labels, None),
        ("simulated_unseen_noise", predictions.labels, unseen),
    )
    for name, mocap, noise_from in variants:
        started = time.perf_counter()
        unit, report = fit_refinement(
            predictions,
            mocap,
            views=arguments.views,
            epochs=arguments.epochs,
            noise_from=noise_from,
        )
        after = pmpjpe(refine(unit, test_poses) * 1000, truth * 1000)
        results[name] = {
            "after_mm": after,
            "change_percent": 100 * (after - before) / before,
            "pairs": report.pairs,
            "validation_vs_labels_mm": [report.before_mm, report.after_mm],
            "seconds": round(time.perf_counter() - started, 1),
        }
    print(json.dumps(results))
    print("| self-supervised model on the held-out camera | PMPJPE mm | change |")
    print("| --- | --- | --- |")
    print(f"| without refinement | {before:.1f} | |")
    for name, text in (
        ("pairs", "refined, unit trained on its own poses vs pseudo-labels"),
        ("simulated", "refined, unit trained on pseudo-labels from random views + fitted noise"),
        (
            "simulated_unseen_noise",
            "the same, noise fitted on the training bag's camera the model never saw",
        ),
    ):
        row = results[name]
        print(f"| {text} | {row['after_mm']:.1f} | {row['change_percent']:+.1f} % |")
    print("paper: self-supervised + refinement lowers the error by about 20 %")


if __name__ == "__main__":
    main()
