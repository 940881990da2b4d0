"""Stability of the Pose Structure Score on real motion capture: does mPSS depend on the seed?

    .venv/bin/python bench/bench_pss.py
    .venv/bin/python bench/bench_pss.py --seeds 5 --n-init 1 10

For each data set, k = 50 and 100 and each n_init, k-means is fitted with 10 seeds on the
real ground-truth poses. Every pair of runs has its clusters matched one to one (Hungarian on
the IoU of their member sets); the bench prints the mean matched IoU over all pairs (the paper
reports 0.78 on Human3.6M) and, for the same poses with 20 and 50 mm Gaussian noise on every
coordinate, the mPSS of each run: its mean, standard deviation and spread (max - min) over the
seeds. The noisy poses are scored against the poses the clusters were fitted on.

Data (../shared/data; a missing file prints a skip line):
  deepmimic  15 DeepMimic mocap clips, 1620 frames, in their own skeleton: the 15 distinct
             joints (the file's 'base' duplicates 'root' and is dropped), root-centred on
             'root'. It has no head top or nose, so it is not mapped to H36M-17 (that would
             invent two joints); PSS needs only a fixed skeleton.
  panoptic   CMU Panoptic joints19 (2 sequences x 20 frames x 3 people) mapped to H36M-17
             with skeleton.FROM_PANOPTIC, cm -> mm; poses missing a joint are dropped. A k is
             run only where there are at least 5 poses per cluster; otherwise a smaller k is
             used and labelled as such.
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

from epipose_core.evaluation.metrics import DEFAULT_CLUSTER_COUNTS, cluster_stability  # noqa: E402
from epipose_core.skeleton import FROM_PANOPTIC, H36M_JOINTS  # noqa: E402

SHARED_DATA = ROOT.parent / "shared" / "data"
NOISE_MM = (20.0, 50.0)
# Fewer reference poses per cluster than this and k-means clusters say little about structure.
MIN_POSES_PER_CLUSTER = 5
# Panoptic marks unreconstructed joints with confidence -1; low positive values are unreliable.
PANOPTIC_MIN_CONFIDENCE = 0.1


def load_deepmimic(path: Path) -> tuple[np.ndarray, tuple[str, ...], int] | None:
    """(N, 15, 3) poses in mm, their joint names and the root index, or None if absent."""
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as archive:
        names = tuple(str(name) for name in archive["names"])
        clips = [archive[key] for key in sorted(archive.files) if key != "names"]
    poses = 1000.0 * np.concatenate(clips)
    base, root = names.index("base"), names.index("root")
    # The two are one point up to the forward kinematics' rounding (under a millimetre).
    duplicate = np.abs(poses[:, base] - poses[:, root]).max()
    if duplicate > 2.0:
        raise ValueError(f"'base' differs from 'root' by {duplicate:.3f} mm; keep both joints")
    keep = [index for index in range(len(names)) if index != base]
    kept_names = tuple(names[index] for index in keep)
    return poses[:, keep], kept_names, kept_names.index("root")


def load_panoptic(folder: Path) -> np.ndarray | None:
    """(N, 17, 3) complete H36M poses in mm from every sequence under ``folder``, or None."""
    frames = sorted(folder.glob("*/hdPose3d_stage1_coco19/*.json"))
    if not frames:
        return None
    poses = []
    for frame in frames:
        for body in json.loads(frame.read_text())["bodies"]:
            joints = np.asarray(body["joints19"], dtype=float).reshape(-1, 4)
            joints[joints[:, 3] <= PANOPTIC_MIN_CONFIDENCE, :3] = np.nan
            poses.append(FROM_PANOPTIC.apply(10.0 * joints[:, :3]))  # cm -> mm
    poses = np.stack(poses)
    return poses[np.isfinite(poses).all(axis=(1, 2))]


def cluster_counts(n_poses: int) -> list[tuple[int, str]]:
    """The paper's k where the data allow it, else one smaller k, each with a label."""
    usable = [(k, "") for k in DEFAULT_CLUSTER_COUNTS if n_poses >= MIN_POSES_PER_CLUSTER * k]
    if usable:
        return usable
    return [(max(2, n_poses // (2 * MIN_POSES_PER_CLUSTER)), " (small-set k)")]


def bench_dataset(
    name: str,
    poses: np.ndarray,
    joint_names: tuple[str, ...],
    root_joint: int,
    seeds: list[int],
    n_inits: list[int],
) -> None:
    print(f"\n{name}: {len(poses)} poses x {poses.shape[1]} joints ({', '.join(joint_names)})")
    for k in DEFAULT_CLUSTER_COUNTS:
        if len(poses) < MIN_POSES_PER_CLUSTER * k:
            print(
                f"  k={k}: skipped, {len(poses)} poses are fewer than {MIN_POSES_PER_CLUSTER} "
                f"per cluster (it needs {MIN_POSES_PER_CLUSTER * k})"
            )
    rng = np.random.default_rng(0)
    noisy = {sigma: poses + rng.normal(0.0, sigma, poses.shape) for sigma in NOISE_MM}
    header = f"  {'k':<16}{'n_init':>6} | {'IoU mean':>8}{'min':>7}{'max':>7}"
    for sigma in NOISE_MM:
        header += f" | {f'mPSS {sigma:.0f} mm':>12}{'std':>6}{'spread':>7}"
    print(header + " | seconds")
    for k, label in cluster_counts(len(poses)):
        for n_init in n_inits:
            start = time.perf_counter()
            report = cluster_stability(
                poses, k, seeds, n_init=n_init, joint_names=joint_names, root_joint=root_joint
            )
            row = f"  {f'{k}{label}':<16}{n_init:>6} | {report['mean_iou']:>8.3f}"
            row += f"{report['min_pair_iou']:>7.3f}{report['max_pair_iou']:>7.3f}"
            for sigma in NOISE_MM:
                scores = np.array([run.score(noisy[sigma], poses) for run in report["runs"]])
                spread = scores.max() - scores.min()
                row += f" | {scores.mean():>12.2f}{scores.std():>6.2f}{spread:>7.2f}"
            print(row + f" | {time.perf_counter() - start:>7.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=10, help="k-means seeds 0..n-1")
    parser.add_argument("--n-init", type=int, nargs="+", default=[1, 10], help="restarts")
    arguments = parser.parse_args()
    seeds = list(range(arguments.seeds))
    print(
        f"Pose Structure Score stability: {len(seeds)} k-means seeds, every pair of runs "
        "matched by Hungarian IoU; paper (Human3.6M): mean IoU 0.78, mPSS within +-0.1 %."
    )
    deepmimic = load_deepmimic(SHARED_DATA / "deepmimic_motions.npz")
    if deepmimic is None:
        print(f"\ndeepmimic: skipped ({SHARED_DATA / 'deepmimic_motions.npz'} is absent)")
    else:
        poses, names, root = deepmimic
        bench_dataset("deepmimic", poses, names, root, seeds, arguments.n_init)
    panoptic = load_panoptic(SHARED_DATA / "panoptic")
    if panoptic is None:
        print(f"\npanoptic: skipped (no joints19 files under {SHARED_DATA / 'panoptic'})")
    else:
        bench_dataset("panoptic", panoptic, H36M_JOINTS, 0, seeds, arguments.n_init)


if __name__ == "__main__":
    main()
