"""3D pose accuracy: MPJPE, NMPJPE, PMPJPE, PCK, NPCK and AUC on batches of poses.

Every metric takes ``pred`` and ``gt`` as (N, J, 3) arrays in millimetres and shares the same
keywords:

- ``valid``: (N, J) bool, False for joints to leave out (occluded ground truth, joints a
  triangulation could not see). Left-out joints may hold NaN; a NaN or inf at a joint that is
  not left out raises ValueError, so a missing joint is never averaged in silently.
- ``joints``: None (every joint of any skeleton), a protocol name from :data:`PROTOCOLS`
  (``"h36m17"``, ``"h36m14"``, ``"limbs12"``; all need H36M-17 input) or a sequence of joint
  indices.
- ``reduce``: ``"mean"`` (a float, over all scored joints of all poses), ``"per_pose"`` (N,),
  ``"per_joint"`` (J',) or ``"none"`` (N, J'), where J' is the number of selected joints.
  Poses or joints with nothing to score come out NaN. :func:`per_sequence` gives the mean per
  sequence label for any metric, the Pose Structure Score included.

Root centring happens on the full skeleton before joints are selected, so the 14-joint protocol,
which has no pelvis, still measures pelvis-relative poses. :func:`pmpjpe` needs no root: its
alignment removes any translation. The Pose Structure Score lives in :mod:`.pss` and is
 re-exported here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np

from ..skeleton import H36M_JOINTS
from .pose_arrays import as_poses, check_scored_finite
from .pss import DEFAULT_CLUSTER_COUNTS, PoseStructureScore, cluster_stability, fit_default_scores

__all__ = [
    "masked_median",
    "AUC_THRESHOLDS_MM",
    "DEFAULT_CLUSTER_COUNTS",
    "H36M_14_JOINTS",
    "H36M_17_JOINTS",
    "H36M_LIMB_JOINTS",
    "PCK_THRESHOLD_MM",
    "PROTOCOLS",
    "PoseStructureScore",
    "auc",
    "cluster_stability",
    "fit_default_scores",
    "mpjpe",
    "nmpjpe",
    "npck",
    "optimal_scale",
    "per_sequence",
    "pck",
    "pmpjpe",
    "procrustes_align",
]

Reduce = Literal["mean", "per_pose", "per_joint", "none"]
Joints = str | Sequence[int] | None

H36M_17_JOINTS: tuple[int, ...] = tuple(range(len(H36M_JOINTS)))
# The 14 LSP-style joints (ankles, knees, hips, wrists, elbows, shoulders, neck, head top) as
# HMR (Kanazawa et al., CVPR 2018) and SPIN (Kolotouros et al., ICCV 2019) select them from
# H36M-17: everything but the pelvis, the spine and the nose, with the thorax as the neck and
# the head joint as the head top. Kept in H36M order, so per-joint results follow H36M_JOINTS.
H36M_14_JOINTS: tuple[int, ...] = tuple(
    H36M_JOINTS.index(name) for name in H36M_JOINTS if name not in ("hip", "spine", "neck_nose")
)
# The 12 limb joints that BlazePose (and COCO) detect as themselves: hips, knees, ankles (H36M's
# feet), shoulders, elbows, wrists. A 2D detector's H36M pelvis, spine, thorax, nose and head
# are made from other keypoints (skeleton.FROM_BLAZEPOSE), so on real footage scoring them
# measures that mapping more than the pose. In H36M order: 1-6, 11-16.
H36M_LIMB_JOINTS: tuple[int, ...] = tuple(
    H36M_JOINTS.index(name)
    for name in (
        "right_hip", "right_knee", "right_foot", "left_hip", "left_knee", "left_foot",
        "left_shoulder", "left_elbow", "left_wrist", "right_shoulder", "right_elbow",
        "right_wrist",
    )
)  # fmt: skip
PROTOCOLS: dict[str, tuple[int, ...]] = {
    "h36m17": H36M_17_JOINTS,
    "h36m14": H36M_14_JOINTS,
    "limbs12": H36M_LIMB_JOINTS,
}

PCK_THRESHOLD_MM = 150.0
# MPI-INF-3DHP's protocol (Mehta et al., 3DV 2017): the AUC is the mean PCK over the thresholds
# 0, 5, ..., 150 mm (31 of them), not a trapezoidal integral.
AUC_THRESHOLDS_MM: tuple[float, ...] = tuple(np.arange(0.0, 151.0, 5.0).tolist())


def _joint_indices(joints: Joints, n_joints: int) -> np.ndarray:
    if joints is None:
        return np.arange(n_joints)
    if isinstance(joints, str):
        if joints not in PROTOCOLS:
            raise ValueError(f"unknown joint protocol {joints!r}; known: {sorted(PROTOCOLS)}")
        if n_joints != len(H36M_JOINTS):
            raise ValueError(
                f"protocol {joints!r} selects from the {len(H36M_JOINTS)} H36M joints, "
                f"but the poses have {n_joints} joints"
            )
        return np.asarray(PROTOCOLS[joints])
    indices = np.asarray(joints, dtype=int).reshape(-1)
    if indices.size == 0 or indices.min() < 0 or indices.max() >= n_joints:
        raise ValueError(f"joint indices {indices.tolist()} are not within 0..{n_joints - 1}")
    if len(set(indices.tolist())) != indices.size:
        raise ValueError(f"joint indices {indices.tolist()} repeat a joint")
    return indices


def _prepare(
    pred: np.ndarray,
    gt: np.ndarray,
    valid: np.ndarray | None,
    joints: Joints,
    root_joint: int | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check, root-centre and select: (N, J', 3) pred and gt with zeros where left out, and
    (N, J') weights, 1 where a joint is scored."""
    pred, gt = as_poses(pred, "pred"), as_poses(gt, "gt")
    if pred.shape[1] != gt.shape[1]:
        raise ValueError(
            f"pred has {pred.shape[1]} joints but gt has {gt.shape[1]}: "
            "both must use the same skeleton"
        )
    if pred.shape[0] != gt.shape[0]:
        raise ValueError(f"pred holds {pred.shape[0]} poses but gt holds {gt.shape[0]}")
    n_poses, n_joints = gt.shape[:2]
    if valid is None:
        valid = np.ones((n_poses, n_joints), dtype=bool)
    else:
        valid = np.asarray(valid)
        if valid.shape != (n_poses, n_joints) or valid.dtype != bool:
            raise ValueError(
                f"valid must be a ({n_poses}, {n_joints}) bool mask, "
                f"got {valid.dtype} {valid.shape}"
            )
    for name, poses in (("pred", pred), ("gt", gt)):
        check_scored_finite(poses, valid, name, "mark missing joints with valid=False")
    pred = np.where(valid[..., None], pred, 0.0)
    gt = np.where(valid[..., None], gt, 0.0)
    if root_joint is not None:
        if not 0 <= root_joint < n_joints:
            raise ValueError(f"root_joint {root_joint} is not within 0..{n_joints - 1}")
        scored_poses = valid.any(axis=1)
        if (scored_poses & ~valid[:, root_joint]).any():
            pose = int(np.argmax(scored_poses & ~valid[:, root_joint]))
            raise ValueError(
                f"root joint {root_joint} is left out in pose {pose}, so it cannot be root-centred"
            )
        pred = pred - pred[:, root_joint : root_joint + 1]
        gt = gt - gt[:, root_joint : root_joint + 1]
    selected = _joint_indices(joints, n_joints)
    weights = valid[:, selected].astype(float)
    if not weights.any():
        raise ValueError("every joint is left out (valid is all False): nothing to score")
    return pred[:, selected], gt[:, selected], weights


def _reduce(values: np.ndarray, weights: np.ndarray, reduce: Reduce):
    """Weighted mean of (N, J) values as ``reduce`` asks; NaN where nothing is scored."""
    if reduce == "none":
        return np.where(weights > 0, values, np.nan)
    if reduce == "mean":
        return float((values * weights).sum() / weights.sum())
    if reduce not in ("per_pose", "per_joint"):
        raise ValueError(
            f"reduce must be 'mean', 'per_pose', 'per_joint' or 'none', got {reduce!r}"
        )
    axis = 1 if reduce == "per_pose" else 0
    total = weights.sum(axis=axis)
    summed = (values * weights).sum(axis=axis)
    return np.divide(summed, total, out=np.full(summed.shape, np.nan), where=total > 0)


def _joint_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    return np.linalg.norm(pred - gt, axis=-1)


def optimal_scale(pred: np.ndarray, gt: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per-pose least-squares scale s minimising sum_j w_j ||s p_j - q_j||^2.

    Args:
        pred: (N, J, 3), already centred as the caller wants.
        gt: (N, J, 3), centred the same way.
        weights: (N, J) non-negative joint weights.

    Returns:
        (N,) s = sum_j w_j <p_j, q_j> / sum_j w_j <p_j, p_j>; 1 where the prediction is all
        zeros (every scale gives the same, collapsed, pose).
    """
    numerator = np.einsum("nj,njd,njd->n", weights, pred, gt)
    denominator = np.einsum("nj,njd,njd->n", weights, pred, pred)
    return np.divide(numerator, denominator, out=np.ones_like(numerator), where=denominator > 0)


def procrustes_align(
    pred: np.ndarray, gt: np.ndarray, weights: np.ndarray | None = None
) -> np.ndarray:
    """Align each predicted pose to its ground truth by a similarity (Umeyama 1991), batched.

    Rotation (proper: no reflections), translation and one scale per pose, minimising the
    weighted sum of squared joint distances.

    Args:
        pred: (N, J, 3), finite.
        gt: (N, J, 3), finite.
        weights: (N, J) non-negative, or None for all ones. A pose with any weight needs at
            least 3 weighted joints.

    Returns:
        (N, J, 3) aligned predictions. A prediction collapsed to one point aligns to the
        weighted centroid of its ground truth.
    """
    pred = np.asarray(pred, dtype=float)
    gt = np.asarray(gt, dtype=float)
    if weights is None:
        weights = np.ones(pred.shape[:2])
    counts = (weights > 0).sum(axis=1)
    if ((counts > 0) & (counts < 3)).any():
        pose = int(np.argmax((counts > 0) & (counts < 3)))
        raise ValueError(
            f"Procrustes alignment needs at least 3 scored joints per pose; pose {pose} has "
            f"{counts[pose]}"
        )
    total = np.maximum(weights.sum(axis=1), np.finfo(float).tiny)  # (N,)
    pred_mean = np.einsum("nj,njd->nd", weights, pred) / total[:, None]
    gt_mean = np.einsum("nj,njd->nd", weights, gt) / total[:, None]
    pred_centred = pred - pred_mean[:, None]
    gt_centred = gt - gt_mean[:, None]
    covariance = np.einsum("nj,nja,njb->nab", weights, gt_centred, pred_centred)
    covariance /= total[:, None, None]
    u, singular_values, vt = np.linalg.svd(covariance)
    # Flip the weakest axis where the best orthogonal map would be a reflection.
    sign = np.where(np.linalg.det(u @ vt) < 0, -1.0, 1.0)
    u[:, :, 2] *= sign[:, None]
    rotation = u @ vt
    variance = np.einsum("nj,njd,njd->n", weights, pred_centred, pred_centred) / total
    trace = singular_values[:, 0] + singular_values[:, 1] + sign * singular_values[:, 2]
    scale = np.divide(trace, variance, out=np.zeros_like(trace), where=variance > 0)
    aligned = scale[:, None, None] * np.einsum("nab,njb->nja", rotation, pred_centred)
    return aligned + gt_mean[:, None]


def mpjpe(
    pred: np.ndarray,
    gt: np.ndarray,
    *,
    valid: np.ndarray | None = None,
    joints: Joints = None,
    root_joint: int | None = None,
    reduce: Reduce = "mean",
):
    """Mean per-joint position error, in the unit of the input (mm).

    Args:
        pred: (N, J, 3) predicted joints.
        gt: (N, J, 3) true joints.
        valid: (N, J) bool, False for joints to leave out; None scores every joint.
        joints: None (all), a protocol name of :data:`PROTOCOLS` or joint indices.
        reduce: 'mean', 'per_pose', 'per_joint' or 'none' (see the module docstring).
        root_joint: None compares the poses as given (already root-relative, as the H36M
            protocol #1 poses are); an index (0, the H36M pelvis) subtracts that joint from
            each pose first, whose own error then counts as 0 in the mean.

    Returns:
        mean of ||p_j - q_j|| as ``reduce`` asks (see the module docstring).
    """
    pred, gt, weights = _prepare(pred, gt, valid, joints, root_joint)
    return _reduce(_joint_errors(pred, gt), weights, reduce)


def nmpjpe(
    pred: np.ndarray,
    gt: np.ndarray,
    *,
    valid: np.ndarray | None = None,
    joints: Joints = None,
    root_joint: int | None = 0,
    reduce: Reduce = "mean",
):
    """MPJPE after scaling each prediction to its ground truth (Rhodin et al., CVPR 2018).

    Both poses are root-centred first (``root_joint``, the H36M pelvis by default: a scale
    about the camera origin would mostly fit the person's depth), then each prediction is
    multiplied by its least-squares scale over the scored joints (:func:`optimal_scale`,
    s = <p, q> / <p, p>), then MPJPE is taken. Only the prediction is scaled, never the ground
    truth, so the error stays in millimetres. Poses that are already root-relative are
    unchanged by the centring; ``root_joint=None`` scales about the origin as given.

    Args:
        pred: (N, J, 3) predicted joints.
        gt: (N, J, 3) true joints.
        valid: (N, J) bool, False for joints to leave out; None scores every joint.
        joints: None (all), a protocol name of :data:`PROTOCOLS` or joint indices.
        reduce: 'mean', 'per_pose', 'per_joint' or 'none' (see the module docstring).
        root_joint: the joint both poses are centred on; None: none.

    Returns:
        as :func:`mpjpe`.
    """
    pred, gt, weights = _prepare(pred, gt, valid, joints, root_joint)
    scaled = optimal_scale(pred, gt, weights)[:, None, None] * pred
    return _reduce(_joint_errors(scaled, gt), weights, reduce)


def pmpjpe(
    pred: np.ndarray,
    gt: np.ndarray,
    *,
    valid: np.ndarray | None = None,
    joints: Joints = None,
    reduce: Reduce = "mean",
):
    """MPJPE after a per-pose Procrustes alignment (H36M protocol #2).

    Each prediction gets the rotation (no reflection), translation and scale that best fit its
    ground truth on the scored joints (:func:`procrustes_align`); then MPJPE is taken. There is
    no ``root_joint``: the translation removes any centring.

    Args:
        pred: (N, J, 3) predicted joints; at least 3 scored joints per pose.
        gt: (N, J, 3) true joints.
        valid: (N, J) bool, False for joints to leave out; None scores every joint.
        joints: None (all), a protocol name of :data:`PROTOCOLS` or joint indices.
        reduce: 'mean', 'per_pose', 'per_joint' or 'none' (see the module docstring).

    Returns:
        as :func:`mpjpe`.
    """
    pred, gt, weights = _prepare(pred, gt, valid, joints, None)
    aligned = procrustes_align(pred, gt, weights)
    return _reduce(_joint_errors(aligned, gt), weights, reduce)


def _pck_values(errors: np.ndarray, threshold: float) -> np.ndarray:
    if not np.isfinite(threshold) or threshold < 0:
        raise ValueError(f"a PCK threshold must be a finite distance >= 0, got {threshold}")
    return 100.0 * (errors <= threshold)


def pck(
    pred: np.ndarray,
    gt: np.ndarray,
    threshold: float = PCK_THRESHOLD_MM,
    *,
    valid: np.ndarray | None = None,
    joints: Joints = None,
    root_joint: int | None = None,
    reduce: Reduce = "mean",
):
    """3D percentage of correct keypoints: joints within ``threshold`` (<=, mm) of the truth.

    Args:
        pred: (N, J, 3) predicted joints.
        gt: (N, J, 3) true joints.
        threshold: the distance in mm, finite and >= 0.
        valid: (N, J) bool, False for joints to leave out; None scores every joint.
        joints: None (all), a protocol name of :data:`PROTOCOLS` or joint indices.
        reduce: 'mean', 'per_pose', 'per_joint' or 'none' (see the module docstring).
        root_joint: as in :func:`mpjpe`.

    Returns:
        percentage in 0..100 as ``reduce`` asks; with ``"none"``, 100 or 0 per joint.
    """
    pred, gt, weights = _prepare(pred, gt, valid, joints, root_joint)
    return _reduce(_pck_values(_joint_errors(pred, gt), threshold), weights, reduce)


def npck(
    pred: np.ndarray,
    gt: np.ndarray,
    threshold: float = PCK_THRESHOLD_MM,
    *,
    valid: np.ndarray | None = None,
    joints: Joints = None,
    root_joint: int | None = 0,
    reduce: Reduce = "mean",
):
    """PCK after the root centring and per-pose scaling of :func:`nmpjpe` (Rhodin et al.).

    Args:
        pred: (N, J, 3) predicted joints.
        gt: (N, J, 3) true joints.
        threshold: as in :func:`pck`.
        valid: (N, J) bool, False for joints to leave out; None scores every joint.
        joints: None (all), a protocol name of :data:`PROTOCOLS` or joint indices.
        reduce: 'mean', 'per_pose', 'per_joint' or 'none' (see the module docstring).
        root_joint: as in :func:`nmpjpe`.

    Returns:
        as :func:`pck`.
    """
    pred, gt, weights = _prepare(pred, gt, valid, joints, root_joint)
    scaled = optimal_scale(pred, gt, weights)[:, None, None] * pred
    return _reduce(_pck_values(_joint_errors(scaled, gt), threshold), weights, reduce)


def auc(
    pred: np.ndarray,
    gt: np.ndarray,
    thresholds: Sequence[float] = AUC_THRESHOLDS_MM,
    *,
    valid: np.ndarray | None = None,
    joints: Joints = None,
    root_joint: int | None = None,
    reduce: Reduce = "mean",
):
    """Area under the PCK curve: the mean of :func:`pck` over ``thresholds``, in percent.

    The default thresholds are 0, 5, ..., 150 mm (31 steps), as in MPI-INF-3DHP; a joint
    counts at every threshold it lies within (<=), so a perfect prediction scores 100.

    Args:
        pred: (N, J, 3) predicted joints.
        gt: (N, J, 3) true joints.
        thresholds: distances in mm, each finite and >= 0.
        valid: (N, J) bool, False for joints to leave out; None scores every joint.
        joints: None (all), a protocol name of :data:`PROTOCOLS` or joint indices.
        reduce: 'mean', 'per_pose', 'per_joint' or 'none' (see the module docstring).
        root_joint: as in :func:`mpjpe`.

    Returns:
        percentage in 0..100 as ``reduce`` asks.
    """
    distances = np.asarray(thresholds, dtype=float).reshape(-1)
    if distances.size == 0:
        raise ValueError("auc needs at least one threshold")
    pred, gt, weights = _prepare(pred, gt, valid, joints, root_joint)
    errors = _joint_errors(pred, gt)
    # The mean over thresholds commutes with the weighted reduction, so reduce once.
    values = np.mean([_pck_values(errors, threshold) for threshold in distances], axis=0)
    return _reduce(values, weights, reduce)


def per_sequence(
    metric: Callable[..., float],
    pred: np.ndarray,
    gt: np.ndarray,
    sequence_ids: Sequence,
    *,
    valid: np.ndarray | None = None,
    **options,
) -> dict:
    """A metric's mean for each sequence (subject, action, camera: any per-pose label).

    Args:
        metric: any metric of this module, or ``PoseStructureScore(...).score``.
        pred: (N, J, 3) predicted joints.
        gt: (N, J, 3) true joints.
        sequence_ids: (N,) labels; poses with the same label form a sequence.
        valid: (N, J) as in the metrics, split with the poses.
        options: keywords for ``metric`` (``joints``, ``threshold``, ...), not ``reduce``.

    Returns:
        {label: metric(pred[label], gt[label], reduce="mean")} in order of first appearance.
    """
    pred, gt = np.asarray(pred), np.asarray(gt)
    labels = np.asarray(sequence_ids)
    if labels.ndim != 1 or labels.shape != gt.shape[:1]:
        raise ValueError(
            f"sequence_ids must hold one label per pose of gt {gt.shape}, got {labels.shape}"
        )
    if "reduce" in options:
        raise ValueError("per_sequence always takes each sequence's mean; drop reduce=")
    _, first = np.unique(labels, return_index=True)
    results = {}
    for label in labels[np.sort(first)]:
        members = labels == label
        if valid is not None:
            options["valid"] = np.asarray(valid)[members]
        key = label.item() if isinstance(label, np.generic) else label
        results[key] = metric(pred[members], gt[members], **options)
    return results


def masked_median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(*,) median over the last axis of ``values`` (*, K) where ``mask``, NaN where none
    (numpy's nanmedian goes through masked arrays for short axes: ten times slower here)."""
    ordered = np.sort(np.where(mask, values, np.inf), axis=-1)
    count = mask.sum(axis=-1)
    low = np.take_along_axis(ordered, np.maximum((count - 1) // 2, 0)[..., None], -1)[..., 0]
    high = np.take_along_axis(ordered, np.maximum(count // 2, 0)[..., None], -1)[..., 0]
    with np.errstate(invalid="ignore"):
        return np.where(count > 0, (low + high) / 2, np.nan)
