"""Scoring sets of predicted 3D poses against their ground truth, as ``epipose eval`` reports it.

A :class:`PoseSet` is one source of predictions (the monocular model, the triangulated
pseudo-labels, a user's file) with its ground truth in the same camera frame, in millimetres.
:func:`evaluate_pose_set` applies :mod:`.metrics` under the H36M 17- and 14-joint
protocols and the Pose Structure Score of a :class:`PssReference`; :func:`format_table` prints
the results; :func:`pose_set_from_file` reads a user's own predictions. Nothing here draws.

Which poses are scored: a pose needs its pelvis (every measure but PMPJPE is pelvis-centred)
and at least 3 joints of each protocol scored (PMPJPE's alignment); other poses are counted as
dropped. A joint counts where the prediction has it and, for a reference that may miss joints
(a triangulation, ``PoseSet.gt_valid``), the reference too. mPSS needs complete poses, so it
scores the complete ones among those.

The numbers are plain Python values with NaN where nothing could be scored (a joint never
predicted); :mod:`epipose_core.strict_json` writes them as null and counts them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..skeleton import H36M_BONES, H36M_JOINTS
from . import metrics
from .pose_arrays import check_scored_finite
from .pss import DEFAULT_CLUSTER_COUNTS, PoseStructureScore

__all__ = [
    "DEFAULT_PROTOCOLS",
    "MIN_POSES_PER_CLUSTER",
    "PROTOCOL_NAMES",
    "PoseSet",
    "PssReference",
    "SetEvaluation",
    "check_protocols",
    "evaluate_pose_set",
    "fit_pss_reference",
    "format_table",
    "load_pss_reference",
    "mean_pose_set",
    "oracle_mean_pose",
    "pose_set_from_file",
    "pss_cluster_counts",
    "scorable_poses",
]

ROOT_JOINT = 0  # the H36M pelvis
# Fewer reference poses per cluster than this and k-means clusters say little about structure
# (the rule of bench/bench_pss.py).
MIN_POSES_PER_CLUSTER = 5
PSS_SEED = 0
PROTOCOL_NAMES = {
    "h36m17": "17 joints",
    "h36m14": "14 joints (no pelvis, spine, nose)",
    "limbs12": "12 limb joints (hips, knees, ankles, shoulders, elbows, wrists)",
}
DEFAULT_PROTOCOLS = ("h36m17", "h36m14")
MILLIMETRES_PER_UNIT = {"mm": 1.0, "m": 1000.0}
# A human bone is 0.05-0.5 m; a median bone outside this range (in mm) means the unit is wrong.
_PLAUSIBLE_BONE_MM = (10.0, 2000.0)


@dataclass(frozen=True)
class PoseSet:
    """Predictions and their ground truth, one camera frame per pose, millimetres.

    Attributes:
        name: what the predictions are ("monocular", "labels", a file's name).
        pred: (N, 17, 3) predicted H36M joints; NaN allowed where ``valid`` is False.
        gt: (N, 17, 3) true joints in the same frame as each prediction.
        valid: (N, 17) bool, False for joints the prediction does not have.
        sequence: (N,) a label per pose (the camera, a file's sequence id).
        time_s: (N,) seconds since the recording's first ground truth, or frame indices.
        gt_valid: (N, 17) bool, False for joints the reference lacks (a triangulation that
            did not see them; NaN allowed there); None: the ground truth is complete.
    """

    name: str
    pred: np.ndarray
    gt: np.ndarray
    valid: np.ndarray
    sequence: np.ndarray
    time_s: np.ndarray
    gt_valid: np.ndarray | None = None

    def __post_init__(self):
        pred = np.asarray(self.pred, dtype=float)
        gt = np.asarray(self.gt, dtype=float)
        shape = (len(H36M_JOINTS), 3)
        for name, poses in (("pred", pred), ("gt", gt)):
            if poses.ndim != 3 or poses.shape[1:] != shape:
                raise ValueError(
                    f"{self.name}: {name} must be (N, 17, 3) H36M poses, got {poses.shape}"
                )
        if pred.shape[0] != gt.shape[0]:
            raise ValueError(
                f"{self.name}: pred holds {pred.shape[0]} poses but gt holds {gt.shape[0]}; "
                "they must be the same frames in the same order"
            )
        if len(pred) == 0:
            raise ValueError(f"{self.name}: no poses to score")
        valid = np.asarray(self.valid)
        gt_valid = np.ones(pred.shape[:2], bool) if self.gt_valid is None else self.gt_valid
        gt_valid = np.asarray(gt_valid)
        for name, mask in (("valid", valid), ("gt_valid", gt_valid)):
            if mask.dtype != bool or mask.shape != pred.shape[:2]:
                raise ValueError(
                    f"{self.name}: {name} must be a {pred.shape[:2]} bool mask, got "
                    f"{mask.dtype} {mask.shape}"
                )
        for name, poses, where in (("pred", pred, valid), ("gt", gt, gt_valid)):
            check_scored_finite(
                poses,
                where,
                f"{self.name}: {name}",
                "ground truth must be complete, and missing predicted joints need valid=False "
                "(a 'valid' key in a file)",
                H36M_JOINTS,
            )
        for name in ("sequence", "time_s"):
            values = np.asarray(getattr(self, name))
            if values.shape != (len(pred),):
                raise ValueError(
                    f"{self.name}: {name} must hold one value per pose ({len(pred)}), "
                    f"got shape {values.shape}"
                )
            object.__setattr__(self, name, values)
        object.__setattr__(self, "pred", pred)
        object.__setattr__(self, "gt", gt)
        object.__setattr__(self, "valid", valid)
        object.__setattr__(self, "gt_valid", gt_valid)

    def __len__(self) -> int:
        return len(self.pred)

    @property
    def scored(self) -> np.ndarray:
        """(N, 17) bool: the joints both the prediction and the reference have."""
        return self.valid & self.gt_valid


def oracle_mean_pose(gt: np.ndarray, gt_valid: np.ndarray | None = None) -> np.ndarray:
    """(17, 3) the mean of (N, 17, 3) reference poses, each centred on its limb joints: the
    baseline that knows the test set's average pose but nothing of each frame. Only poses
    whose limb joints are all present are averaged; a joint is averaged where present."""
    gt = np.asarray(gt, dtype=float)
    present = np.isfinite(gt).all(-1) if gt_valid is None else gt_valid & np.isfinite(gt).all(-1)
    limbs = list(metrics.H36M_LIMB_JOINTS)
    complete = present[:, limbs].all(-1)
    if not complete.any():
        raise ValueError("no reference pose has all 12 limb joints: no mean pose to compare")
    centred = gt[complete] - gt[complete][:, limbs].mean(axis=1, keepdims=True)
    centred = np.where(present[complete][..., None], centred, np.nan)
    with np.errstate(invalid="ignore"):
        return np.nan_to_num(np.nanmean(centred, axis=0))


def mean_pose_set(poses: PoseSet, name: str = "mean pose") -> PoseSet:
    """The oracle mean pose of ``poses``' references, predicted for every one of them."""
    mean = oracle_mean_pose(poses.gt, poses.gt_valid)
    return PoseSet(
        name,
        np.repeat(mean[None], len(poses.gt), axis=0),
        poses.gt,
        np.ones(poses.gt.shape[:2], dtype=bool),
        poses.sequence,
        poses.time_s,
        poses.gt_valid,
    )


@dataclass(frozen=True)
class PssReference:
    """The cluster centres mPSS is measured with, and a sentence saying where they came from."""

    scores: dict[int, PoseStructureScore]
    description: str
    settings: dict = field(default_factory=dict)

    @property
    def ks(self) -> list[int]:
        """The cluster counts k of ``scores``, ascending."""
        return sorted(self.scores)


@dataclass(frozen=True)
class SetEvaluation:
    """What :func:`evaluate_pose_set` found for one pose set.

    Attributes:
        name: the set's name.
        numbers: the results (see :func:`evaluate_pose_set`), NaN where nothing was scored.
        kept: (N,) bool, the poses that were scored.
        per_pose_mpjpe_mm: (M,) pelvis-centred MPJPE of each scored pose on the first
            protocol's joints.
        per_joint_mpjpe_mm: (17,) pelvis-centred MPJPE per H36M joint (NaN: never valid).
        per_joint_pmpjpe_mm: (17,) PMPJPE per joint.
    """

    name: str
    numbers: dict
    kept: np.ndarray
    per_pose_mpjpe_mm: np.ndarray
    per_joint_mpjpe_mm: np.ndarray
    per_joint_pmpjpe_mm: np.ndarray


def _text_of(archive, key: str) -> str:
    value = archive[key]
    if value.ndim != 0 or value.dtype.kind not in "US":
        raise ValueError(f"'{key}' must be a single string, got {value.dtype} {value.shape}")
    return str(value)


def pose_set_from_file(path: str | Path, units: str | None = None) -> PoseSet:
    """Cached predictions: an .npz with ``pred`` and ``gt`` (N, 17, 3) H36M poses.

    Optional keys: ``units`` ("mm" or "m", else the ``units`` argument says), ``sequence``
    (N,) ids, ``valid`` (N, 17) bool for predicted joints that are missing, ``time_s`` (N,).

    Args:
        path: the .npz file (no pickles).
        units: "mm" or "m" when the file has no ``units`` key; must agree with it otherwise.

    Returns:
        the set named after the file, in millimetres.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise ValueError(f"{path} is not a NumPy .npz file ({error})") from None
    with archive:
        if not hasattr(archive, "files"):
            raise ValueError(f"{path} holds a single array, not an .npz with pred and gt")
        missing = [key for key in ("pred", "gt") if key not in archive.files]
        if missing:
            raise ValueError(
                f"{path} lacks {missing}: it needs pred and gt; it has {archive.files}"
            )
        stored_units = _text_of(archive, "units") if "units" in archive.files else None
        if stored_units and units and stored_units != units:
            raise ValueError(
                f"{path} says its units are {stored_units!r} but --units says {units!r}"
            )
        units = stored_units or units
        if units not in MILLIMETRES_PER_UNIT:
            raise ValueError(
                f"{path}: say which units pred and gt are in, 'mm' or 'm' (a 'units' key in the "
                f"file or --units), got {units!r}"
            )
        arrays = {key: archive[key] for key in archive.files if key != "units"}
    pred, gt = arrays["pred"], arrays["gt"]
    if pred.shape != gt.shape:
        raise ValueError(f"{path}: pred {pred.shape} and gt {gt.shape} differ in shape")
    count = len(gt) if gt.ndim else 0
    scale = MILLIMETRES_PER_UNIT[units]
    pose_set = PoseSet(
        path.stem,
        pred.astype(float) * scale,
        gt.astype(float) * scale,
        # Without a mask every joint counts, so a NaN in pred is an error, never skipped.
        arrays.get("valid", np.ones(pred.shape[:2] if pred.ndim >= 2 else (0, 0), dtype=bool)),
        arrays.get("sequence", np.zeros(count, dtype=int)),
        arrays.get("time_s", np.arange(count, dtype=float)),
    )
    bones = np.linalg.norm(
        pose_set.gt[:, [child for _, child in H36M_BONES]]
        - pose_set.gt[:, [parent for parent, _ in H36M_BONES]],
        axis=-1,
    )
    median_bone = float(np.median(bones))
    if not _PLAUSIBLE_BONE_MM[0] <= median_bone <= _PLAUSIBLE_BONE_MM[1]:
        raise ValueError(
            f"{path}: with units {units!r} the true bones are {median_bone:.4g} mm long (median); "
            "the poses are in another unit: say it with --units or the file's 'units' key"
        )
    return pose_set


def pss_cluster_counts(n_poses: int) -> tuple[list[int], str]:
    """The paper's k (50, 100) that ``n_poses`` reference poses support, or one smaller k.

    Returns:
        (ks, note): ks with at least :data:`MIN_POSES_PER_CLUSTER` poses per cluster, and an
        empty note; else [max(2, n // 10)] and a note saying so; [] when n < 2.
    """
    usable = [k for k in DEFAULT_CLUSTER_COUNTS if n_poses >= MIN_POSES_PER_CLUSTER * k]
    if usable:
        return usable, ""
    if n_poses < 2:
        return [], f"{n_poses} reference pose(s) are too few for any clustering"
    k = max(2, n_poses // (2 * MIN_POSES_PER_CLUSTER))
    return [k], (
        f"smaller: {n_poses} poses are under {MIN_POSES_PER_CLUSTER} per cluster for "
        f"k={DEFAULT_CLUSTER_COUNTS[0]}"
    )


def fit_pss_reference(
    gt_poses: np.ndarray, seed: int = PSS_SEED, kind: str = "ground-truth"
) -> PssReference:
    """k-means on the evaluated ground truth itself, with the k it supports.

    Args:
        gt_poses: (N, 17, 3) complete true poses (any unit, any frame).
        seed: k-means ``random_state``.
        kind: what the poses are, for the description ("ground-truth", "reference").
    """
    ks, note = pss_cluster_counts(len(gt_poses))
    scores = {k: PoseStructureScore.fit(gt_poses, k, seed) for k in ks}
    description = (
        f"k-means (seed {seed}) on the {len(gt_poses)} evaluated {kind} poses, "
        f"k = {', '.join(map(str, ks)) or 'none'}" + (f" ({note})" if note else "")
    )
    return PssReference(
        scores,
        description,
        {"source": f"fitted on the evaluated {kind} poses", "seed": seed, "note": note,
         "n_reference_poses": len(gt_poses), "ks": ks},
    )  # fmt: skip


def load_pss_reference(paths: Sequence[str]) -> PssReference:
    """Cluster centre files written by ``epipose pss fit`` (H36M-17 only), one per k."""
    scores: dict[int, PoseStructureScore] = {}
    for path in paths:
        if not Path(path).is_file():
            raise ValueError(f"{path}: no such file")
        score = PoseStructureScore.load(path)
        if score.joint_names != H36M_JOINTS:
            names = ", ".join(score.joint_names[:4])
            raise ValueError(
                f"{path} holds PSS centres of another skeleton ({score.n_joints} joints: "
                f"{names}, ...); these poses are H36M-17 (hip, right_hip, ...)"
            )
        if score.k in scores:
            raise ValueError(f"two PSS files have k={score.k}: give one file per k")
        scores[score.k] = score
    description = f"cluster centres from {', '.join(map(str, paths))}, k = " + ", ".join(
        str(k) for k in sorted(scores)
    )
    settings = {
        "source": [str(path) for path in paths],
        "files": {str(k): scores[k].settings() for k in sorted(scores)},
    }
    return PssReference(scores, description, settings)


def check_protocols(protocols: Sequence[str]) -> tuple[str, ...]:
    """``protocols`` as a tuple without repeats, or ValueError naming the known ones."""
    protocols = tuple(protocols)
    unknown = [name for name in protocols if name not in metrics.PROTOCOLS]
    if unknown or not protocols:
        raise ValueError(
            f"joint protocols must be some of {sorted(metrics.PROTOCOLS)}, got {list(protocols)}"
        )
    return tuple(dict.fromkeys(protocols))


def scorable_poses(valid: np.ndarray, protocols: Sequence[str] = DEFAULT_PROTOCOLS) -> np.ndarray:
    """(N,) bool: poses with their pelvis and at least 3 joints of every protocol given."""
    valid = np.asarray(valid, dtype=bool)
    enough = [
        valid[:, list(metrics.PROTOCOLS[name])].sum(axis=1) >= 3
        for name in check_protocols(protocols)
    ]
    return valid[:, ROOT_JOINT] & np.logical_and.reduce(enough)


def _per_joint(values: np.ndarray, joints: Sequence[int]) -> dict[str, float]:
    return {H36M_JOINTS[joint]: float(value) for joint, value in zip(joints, values)}


def _protocol_numbers(pred, gt, valid, protocol: str) -> dict:
    options: dict[str, Any] = {"valid": valid, "joints": protocol}
    centred = {**options, "root_joint": ROOT_JOINT}
    joints = metrics.PROTOCOLS[protocol]
    per_joint: dict[str, Any] = {"reduce": "per_joint"}
    return {
        "mpjpe_mm": metrics.mpjpe(pred, gt, **centred),
        "nmpjpe_mm": metrics.nmpjpe(pred, gt, **centred),
        "pmpjpe_mm": metrics.pmpjpe(pred, gt, **options),
        "pck150_percent": metrics.pck(pred, gt, **centred),
        "auc_percent": metrics.auc(pred, gt, **centred),
        "per_joint": {
            "mpjpe_mm": _per_joint(metrics.mpjpe(pred, gt, **centred, **per_joint), joints),
            "pmpjpe_mm": _per_joint(metrics.pmpjpe(pred, gt, **options, **per_joint), joints),
            "pck150_percent": _per_joint(metrics.pck(pred, gt, **centred, **per_joint), joints),
        },
    }


def evaluate_pose_set(
    pose_set: PoseSet,
    reference: PssReference | None,
    protocols: Sequence[str] = DEFAULT_PROTOCOLS,
) -> SetEvaluation:
    """Every metric of the table for one set of poses.

    MPJPE, PCK@150 mm and AUC (0..150 mm) are pelvis-centred, NMPJPE scales each centred
    prediction to its truth, PMPJPE aligns each by a similarity; all under each protocol of
    ``protocols`` (names of :data:`.metrics.PROTOCOLS`). mPSS@k uses the 17-joint
    skeleton (the Pose Structure Score compares whole poses); None for ``reference`` skips it.

    Returns:
        numbers: {"poses", "scored_poses", "dropped_poses", "protocols": {"h36m17": {...},
        "h36m14": {...}}, "mpss_percent": {k: value}, "mpss_poses", "per_sequence": {
        "mpjpe_mm": {label: value}, "pmpjpe_mm": {...}}}, each protocol with the five means and
        "per_joint" {metric: {joint name: value}}; and the arrays the plots use.
    """
    protocols = check_protocols(protocols)
    kept = scorable_poses(pose_set.scored, protocols)
    if not kept.any():
        raise ValueError(
            f"{pose_set.name}: none of its {len(pose_set)} poses has a pelvis and 3 joints of "
            f"{', '.join(protocols)} to score"
        )
    pred, gt, valid = pose_set.pred[kept], pose_set.gt[kept], pose_set.scored[kept]
    by_protocol = {name: _protocol_numbers(pred, gt, valid, name) for name in protocols}
    complete = valid.all(axis=1)
    mpss = {}
    if reference is not None and complete.any():
        for k in reference.ks:
            mpss[str(k)] = reference.scores[k].score(
                pred[complete], gt[complete], joint_names=H36M_JOINTS
            )
    # Per sequence and per pose on the first protocol's joints (the figures' time series).
    primary = protocols[0]
    sequences = pose_set.sequence[kept]
    per_sequence = {
        name: {
            str(label): value
            for label, value in metrics.per_sequence(
                metric, pred, gt, sequences, valid=valid, joints=primary, **options
            ).items()
        }
        for name, metric, options in (
            ("mpjpe_mm", metrics.mpjpe, {"root_joint": ROOT_JOINT}),
            ("pmpjpe_mm", metrics.pmpjpe, {}),
        )
    }
    numbers = {
        "poses": len(pose_set),
        "scored_poses": int(kept.sum()),
        "dropped_poses": int((~kept).sum()),
        "protocols": by_protocol,
        "mpss_percent": mpss,
        "mpss_poses": int(complete.sum()) if mpss else 0,
        "per_sequence_protocol": primary,
        "per_sequence": per_sequence,
    }
    centred = {"valid": valid, "root_joint": ROOT_JOINT}
    return SetEvaluation(
        pose_set.name,
        numbers,
        kept,
        metrics.mpjpe(pred, gt, **centred, joints=primary, reduce="per_pose"),
        metrics.mpjpe(pred, gt, **centred, reduce="per_joint"),
        metrics.pmpjpe(pred, gt, valid=valid, reduce="per_joint"),
    )


def _cell(value: float | None, width: int) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:>{width}.1f}"


def format_table(evaluations: Sequence[SetEvaluation], reference: PssReference | None) -> str:
    """The terminal table: one row per set and protocol, and the PSS reference used."""
    ks = reference.ks if reference is not None else []
    header = (
        f"  {'set':<12}{'joints':>6}{'poses':>7} | {'MPJPE':>6}{'NMPJPE':>8}{'PMPJPE':>8}"
        f"{'PCK150':>8}{'AUC':>6}" + "".join(f"{f'mPSS@{k}':>9}" for k in ks)
    )
    units = f"  {'':<12}{'':>6}{'':>7} | {'mm':>6}{'mm':>8}{'mm':>8}{'%':>8}{'%':>6}"
    lines = [header, units + "".join(f"{'%':>9}" for _ in ks), "  " + "-" * (len(header) - 2)]
    for evaluation in evaluations:
        numbers = evaluation.numbers
        for protocol, values in numbers["protocols"].items():
            joints = len(metrics.PROTOCOLS[protocol])
            row = (
                f"  {evaluation.name:<12}{joints:>6}{numbers['scored_poses']:>7} | "
                f"{values['mpjpe_mm']:>6.1f}{values['nmpjpe_mm']:>8.1f}"
                f"{values['pmpjpe_mm']:>8.1f}{values['pck150_percent']:>8.1f}"
                f"{values['auc_percent']:>6.1f}"
            )
            for k in ks:
                value = numbers["mpss_percent"].get(str(k)) if protocol == "h36m17" else None
                row += _cell(value, 9)
            lines.append(row)
    lines.append(
        "  MPJPE, PCK@150 mm and AUC (0-150 mm) pelvis-centred; NMPJPE: scaled to the truth;\n"
        "  PMPJPE: Procrustes-aligned"
        + ("; mPSS: same nearest cluster centre, on 17 joints" if reference else "")
    )
    shown = {protocol for e in evaluations for protocol in e.numbers["protocols"]}
    if "limbs12" in shown:
        lines.append(f"  12 joints: {PROTOCOL_NAMES['limbs12']}")
    if reference is not None:
        lines.append(f"  PSS reference: {reference.description}")
    for evaluation in evaluations:
        numbers = evaluation.numbers
        notes = []
        if numbers["dropped_poses"]:
            notes.append(f"{numbers['dropped_poses']} pose(s) dropped (no pelvis or < 3 joints)")
        if ks and numbers["mpss_poses"] < numbers["scored_poses"]:
            notes.append(f"mPSS on the {numbers['mpss_poses']} complete poses")
        if notes:
            lines.append(f"  {evaluation.name}: " + "; ".join(notes))
    return "\n".join(lines)
