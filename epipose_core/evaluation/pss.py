"""Pose Structure Score (Kocabas et al., CVPR 2019): does a prediction keep its pose's structure?

Reference ground-truth poses are root-centred and scaled to unit Frobenius norm, then clustered
by k-means; a prediction scores 1 when its nearest cluster centre (after the same normalisation)
is the one nearest to its ground truth, else 0. mPSS@k is the percentage of poses that score 1.
The score works on any fixed skeleton; a :class:`PoseStructureScore` remembers the joint names
it was fitted on and refuses poses or files of another skeleton.

:func:`cluster_stability` repeats the paper's check that the clusters do not depend on the
k-means seed: clusters of two runs are matched one to one (Hungarian) by the intersection over
union of their member sets, and the matched IoU is averaged (0.78 on Human3.6M in the paper).
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..skeleton import H36M_JOINTS
from .pose_arrays import as_poses

__all__ = [
    "DEFAULT_CLUSTER_COUNTS",
    "NORMALISATION",
    "PoseStructureScore",
    "cluster_stability",
    "fit_default_scores",
    "matched_cluster_iou",
    "normalise_poses",
]

# mPSS@50 and mPSS@100, the two scores the paper reports.
DEFAULT_CLUSTER_COUNTS: tuple[int, ...] = (50, 100)
NORMALISATION = "root-centred, then divided by the Frobenius norm of the (J, 3) pose"
_FILE_FORMAT = "epipose-pose-structure-score"
_FILE_VERSION = 1


def _as_poses(poses: np.ndarray, name: str) -> np.ndarray:
    """:func:`as_poses`, and complete: k-means and the nearest centre need every joint."""
    poses = as_poses(poses, name)
    if not np.isfinite(poses).all():
        pose = int(np.argwhere(~np.isfinite(poses))[0, 0])
        raise ValueError(
            f"{name} holds NaN or inf (first in pose {pose}); the Pose Structure Score needs "
            "complete poses, so drop incomplete ones first"
        )
    return poses


def normalise_poses(poses: np.ndarray, root_joint: int | None = 0) -> np.ndarray:
    """Root-centre each pose and scale it to unit Frobenius norm.

    Args:
        poses: (N, J, 3) finite poses in any unit.
        root_joint: the joint moved to the origin (0, the H36M pelvis), or None for poses that
            are root-relative already.

    Returns:
        (N, J * 3) unit vectors, the space the clusters live in.
    """
    poses = _as_poses(poses, "poses")
    if root_joint is not None:
        if not 0 <= root_joint < poses.shape[1]:
            raise ValueError(f"root_joint {root_joint} is not within 0..{poses.shape[1] - 1}")
        poses = poses - poses[:, root_joint : root_joint + 1]
    flat = poses.reshape(len(poses), -1)
    norms = np.linalg.norm(flat, axis=1)
    if (norms <= 0).any():
        raise ValueError(
            f"pose {int(np.argmin(norms))} has every joint at its root: it has no structure "
            "to normalise"
        )
    return flat / norms[:, None]


@dataclass(frozen=True, eq=False)
class PoseStructureScore:
    """k cluster centres of normalised reference poses and every setting that made them.

    Build with :meth:`fit` or :meth:`load`; ``centres`` is (k, J * 3) in the normalised space.
    """

    centres: np.ndarray
    joint_names: tuple[str, ...]
    root_joint: int | None
    seed: int
    n_init: int
    n_reference_poses: int
    sklearn_version: str
    normalisation: str = NORMALISATION

    @property
    def k(self) -> int:
        """The number of cluster centres."""
        return len(self.centres)

    @property
    def n_joints(self) -> int:
        """J, the joints of each pose."""
        return len(self.joint_names)

    @classmethod
    def fit(
        cls,
        poses: np.ndarray,
        k: int,
        seed: int = 0,
        *,
        n_init: int = 10,
        root_joint: int | None = 0,
        joint_names: Sequence[str] = H36M_JOINTS,
    ) -> PoseStructureScore:
        """Cluster reference ground-truth poses with scikit-learn's k-means.

        Args:
            poses: (N, J, 3) complete ground-truth poses, N >= k.
            k: number of clusters (50 and 100 in the paper).
            seed: k-means ``random_state``.
            n_init: k-means restarts; the run with the lowest inertia is kept.
            root_joint: as in :func:`normalise_poses`.
            joint_names: the J joint names of the skeleton (H36M-17 by default).

        Returns:
            the fitted score.
        """
        # Only fitting needs scikit-learn; loading a centre file and scoring need numpy alone.
        import sklearn
        from sklearn.cluster import KMeans

        joint_names = tuple(joint_names)
        normalised = normalise_poses(poses, root_joint)
        n_poses, n_joints = len(normalised), normalised.shape[1] // 3
        if n_joints != len(joint_names):
            raise ValueError(
                f"poses have {n_joints} joints but joint_names lists {len(joint_names)}; "
                "pass joint_names for this skeleton"
            )
        if not 1 <= k <= n_poses:
            raise ValueError(f"k={k} clusters need 1 <= k <= the {n_poses} reference poses")
        if n_init < 1:
            raise ValueError(f"n_init must be at least 1, got {n_init}")
        kmeans = KMeans(n_clusters=k, random_state=seed, n_init=n_init).fit(normalised)
        return cls(
            centres=np.asarray(kmeans.cluster_centers_, dtype=float),
            joint_names=joint_names,
            root_joint=root_joint,
            seed=int(seed),
            n_init=int(n_init),
            n_reference_poses=n_poses,
            sklearn_version=sklearn.__version__,
        )

    def _check_skeleton(self, poses: np.ndarray, joint_names: Sequence[str] | None) -> None:
        if joint_names is not None and tuple(joint_names) != self.joint_names:
            raise ValueError(
                f"these cluster centres were fitted on the skeleton {list(self.joint_names)}, "
                f"not {list(joint_names)}"
            )
        if poses.shape[1] != self.n_joints:
            raise ValueError(
                f"poses have {poses.shape[1]} joints but these cluster centres were fitted on "
                f"{self.n_joints} ({', '.join(self.joint_names)})"
            )

    def assign(self, poses: np.ndarray, joint_names: Sequence[str] | None = None) -> np.ndarray:
        """Index of the nearest centre of each pose after normalisation.

        Args:
            poses: (N, J, 3) complete poses of this skeleton.
            joint_names: the poses' joint names, checked against the fitted ones when given.

        Returns:
            (N,) cluster indices in 0..k-1.
        """
        poses = _as_poses(poses, "poses")
        self._check_skeleton(poses, joint_names)
        normalised = normalise_poses(poses, self.root_joint)
        # ||x - c||^2 = ||x||^2 - 2 x.c + ||c||^2, and ||x|| = 1 for every pose.
        distances = (self.centres**2).sum(axis=1)[None, :] - 2.0 * normalised @ self.centres.T
        return np.argmin(distances, axis=1)

    def score(
        self,
        pred: np.ndarray,
        gt: np.ndarray,
        *,
        joint_names: Sequence[str] | None = None,
        reduce: Literal["mean", "per_pose"] = "mean",
    ):
        """mPSS: percentage of predictions in the same cluster as their ground truth.

        Args:
            pred: (N, J, 3) complete predicted poses of this skeleton, any unit (the
                normalisation removes scale).
            gt: (N, J, 3) their true poses.
            joint_names: as in :meth:`assign`.
            reduce: ``"mean"`` for mPSS in percent, ``"per_pose"`` for (N,) PSS of 100 or 0.

        Returns:
            a float, or (N,) per pose.
        """
        pred, gt = _as_poses(pred, "pred"), _as_poses(gt, "gt")
        if pred.shape != gt.shape:
            raise ValueError(f"pred {pred.shape} and gt {gt.shape} must have the same shape")
        if reduce not in ("mean", "per_pose"):
            raise ValueError(f"reduce must be 'mean' or 'per_pose', got {reduce!r}")
        same = self.assign(pred, joint_names) == self.assign(gt, joint_names)
        per_pose = 100.0 * same
        return float(per_pose.mean()) if reduce == "mean" else per_pose

    def settings(self) -> dict:
        """Everything but the centres, as JSON-ready values."""
        return {
            "format": _FILE_FORMAT,
            "version": _FILE_VERSION,
            "k": self.k,
            "seed": self.seed,
            "n_init": self.n_init,
            "n_joints": self.n_joints,
            "joint_names": list(self.joint_names),
            "root_joint": self.root_joint,
            "normalisation": self.normalisation,
            "n_reference_poses": self.n_reference_poses,
            "sklearn_version": self.sklearn_version,
        }

    def save(self, path: str | Path) -> None:
        """Write the centres and :meth:`settings` to an .npz file (no pickles)."""
        with open(path, "wb") as file:
            np.savez(file, centres=self.centres, settings=np.array(json.dumps(self.settings())))

    @classmethod
    def load(
        cls, path: str | Path, *, joint_names: Sequence[str] | None = None
    ) -> PoseStructureScore:
        """Read a file written by :meth:`save`.

        Args:
            path: the .npz file.
            joint_names: the skeleton the caller will score; a file fitted on another one is
                refused here rather than at the first score.
        """
        with np.load(path, allow_pickle=False) as archive:
            if set(archive.files) != {"centres", "settings"}:
                raise ValueError(f"{path} is not a Pose Structure Score file: {archive.files}")
            centres = archive["centres"]
            settings = json.loads(str(archive["settings"]))
        if settings.get("format") != _FILE_FORMAT or settings.get("version") != _FILE_VERSION:
            raise ValueError(
                f"{path} is not a version {_FILE_VERSION} Pose Structure Score file "
                f"({settings.get('format')!r} version {settings.get('version')!r})"
            )
        stored_names = tuple(settings["joint_names"])
        if centres.shape != (settings["k"], 3 * len(stored_names)):
            raise ValueError(
                f"{path} holds centres of shape {centres.shape}, which does not match its "
                f"k={settings['k']} and {len(stored_names)} joints"
            )
        loaded = cls(
            centres=centres.astype(float),
            joint_names=stored_names,
            root_joint=settings["root_joint"],
            seed=settings["seed"],
            n_init=settings["n_init"],
            n_reference_poses=settings["n_reference_poses"],
            sklearn_version=settings["sklearn_version"],
            normalisation=settings["normalisation"],
        )
        if joint_names is not None and tuple(joint_names) != stored_names:
            raise ValueError(
                f"{path} was fitted on the skeleton {list(stored_names)}, not {list(joint_names)}"
            )
        return loaded


def fit_default_scores(
    poses: np.ndarray, seed: int = 0, ks: Sequence[int] = DEFAULT_CLUSTER_COUNTS, **options
) -> dict[int, PoseStructureScore]:
    """{k: PoseStructureScore.fit(poses, k, seed, **options)} for mPSS@50 and mPSS@100."""
    return {k: PoseStructureScore.fit(poses, k, seed, **options) for k in ks}


def matched_cluster_iou(labels_a: np.ndarray, labels_b: np.ndarray, k: int) -> float:
    """Mean IoU of the clusters of two labellings of the same poses, matched one to one.

    Args:
        labels_a: (N,) cluster indices in 0..k-1.
        labels_b: (N,) another labelling of the same poses.
        k: number of clusters in each labelling.

    Returns:
        the mean over the k Hungarian-matched pairs (maximum total IoU) of
        |A_i & B_j| / |A_i | B_j|; 1 when the labellings are the same up to renaming.
    """
    labels_a, labels_b = np.asarray(labels_a), np.asarray(labels_b)
    if labels_a.shape != labels_b.shape or labels_a.ndim != 1:
        raise ValueError(f"labellings of shapes {labels_a.shape} and {labels_b.shape} differ")
    both = np.concatenate([labels_a, labels_b])
    if both.size and (both.min() < 0 or both.max() >= k):
        raise ValueError(f"cluster labels must lie in 0..{k - 1}")
    intersection = np.bincount(labels_a * k + labels_b, minlength=k * k).reshape(k, k)
    sizes_a, sizes_b = intersection.sum(axis=1), intersection.sum(axis=0)
    union = sizes_a[:, None] + sizes_b[None, :] - intersection
    iou = np.divide(intersection, union, out=np.zeros((k, k)), where=union > 0)
    rows, columns = linear_sum_assignment(iou, maximize=True)
    return float(iou[rows, columns].mean())


def cluster_stability(
    poses: np.ndarray,
    k: int,
    seeds: Sequence[int],
    *,
    pred: np.ndarray | None = None,
    gt: np.ndarray | None = None,
    **options,
) -> dict:
    """The paper's stability check: k-means with several seeds, clusters matched by IoU.

    Args:
        poses: (N, J, 3) reference ground-truth poses.
        k: number of clusters.
        seeds: at least two k-means seeds; every pair of runs is compared.
        pred: (M, J, 3) predictions, or None; when given, each run also scores them.
        gt: (M, J, 3) their ground truth; None means ``poses`` (then M = N).
        options: keywords for :meth:`PoseStructureScore.fit` (``n_init``, ``joint_names``...).

    Returns:
        {"k", "seeds", "n_poses", "mean_iou" (over all pairs of runs), "min_pair_iou",
        "max_pair_iou", "runs" (the fitted scores, one per seed, to score more predictions
        without refitting)} and, with ``pred``, "mpss" (one per seed), "mpss_mean",
        "mpss_std", "mpss_spread" (max - min), all mPSS in percent.
    """
    seeds = [int(seed) for seed in seeds]
    if len(seeds) < 2:
        raise ValueError(f"a stability check needs at least two seeds, got {seeds}")
    if gt is not None and pred is None:
        raise ValueError("gt was given without pred")
    runs = [PoseStructureScore.fit(poses, k, seed, **options) for seed in seeds]
    labels = [run.assign(poses) for run in runs]
    pair_ious = [matched_cluster_iou(a, b, k) for a, b in itertools.combinations(labels, 2)]
    report = {
        "k": k,
        "seeds": seeds,
        "n_poses": len(labels[0]),
        "mean_iou": float(np.mean(pair_ious)),
        "min_pair_iou": float(np.min(pair_ious)),
        "max_pair_iou": float(np.max(pair_ious)),
        "runs": runs,
    }
    if pred is not None:
        scores = np.array([run.score(pred, poses if gt is None else gt) for run in runs])
        report.update(
            mpss=scores.tolist(),
            mpss_mean=float(scores.mean()),
            mpss_std=float(scores.std()),
            mpss_spread=float(scores.max() - scores.min()),
        )
    return report
