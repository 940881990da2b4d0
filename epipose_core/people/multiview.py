"""Which detection in each camera is which person, in one synchronised set of a calibrated rig.

Two detections of one person in two cameras lie on each other's epipolar lines. Every pair of
detections from two cameras is scored by the median Sampson distance (pixels) of the keypoints
both saw; detections then join into people cheapest pair first, by average linkage (a merge
must keep the mean score over all its cross-camera pairs under the threshold, so one chance
alignment on an epipolar line cannot chain two people together) and never with two detections
of one camera.
"""

from __future__ import annotations

from itertools import combinations

import numpy as np

from ..cameras.camera import Camera
from ..evaluation.metrics import masked_median
from ..geometry.triangulation import essential_between

__all__ = ["DEFAULT_ASSOCIATION_PX", "associate_views", "essential_table"]

# One person's detections in two cameras lie this close (median Sampson distance, pixels) to
# each other's epipolar lines: the calibration node's default, which labelled both people of
# Pose2Sim's Demo_MultiPerson (1080 x 1920) in all 100 frames.
DEFAULT_ASSOCIATION_PX = 20.0

Detection = tuple[int, int]  # (camera index, row in that camera's detections)


def essential_table(cameras: list[Camera]) -> np.ndarray:
    """(C, C, 3, 3): [a, b] is E with x_b^T E x_a = 0 (the transpose of [b, a])."""
    table = np.zeros((len(cameras), len(cameras), 3, 3))
    for a, b in combinations(range(len(cameras)), 2):
        essential = essential_between(cameras[a].extrinsic_matrix, cameras[b].extrinsic_matrix)
        table[a, b], table[b, a] = essential, essential.T
    return table


def _pair_scores(cameras, essentials, normalized, seen, min_keypoints) -> np.ndarray:
    """(D, D) median Sampson distance (pixels) of every two detections of different cameras,
    NaN for two of one camera or fewer than ``min_keypoints`` keypoints seen by both.

    Args:
        cameras: the C cameras, for their focal lengths.
        essentials: (C, C, 3, 3) ``essential_table``.
        normalized: (camera, row) -> (K, 2) every detection's keypoints, normalized.
        seen: (camera, row) -> (K,) which keypoints each detection saw.
        min_keypoints: the fewest keypoints two detections must share to be scored.
    """
    camera_of = np.array([camera for camera, _ in normalized])
    points = np.stack(list(normalized.values()))
    mask = np.stack(list(seen.values()))
    columns = np.concatenate([np.nan_to_num(points), np.ones(points.shape[:2] + (1,))], -1)
    columns = columns.transpose(0, 2, 1)  # (D, 3, K)
    table = essentials[camera_of[:, None], camera_of[None, :]]  # (D, D, 3, 3): x_e^T E x_d
    lines = table @ columns[:, None]  # (D, D, 3, K): E x_d, in e's image
    back = table.transpose(0, 1, 3, 2) @ columns[None, :]  # E^T x_e, in d's image
    algebraic = (columns[None, :] * lines).sum(axis=2)  # (D, D, K)
    norm = (lines[:, :, :2] ** 2).sum(axis=2) + (back[:, :, :2] ** 2).sum(axis=2)
    focal = np.array([camera.focal_length for camera in cameras])[camera_of]
    scale = np.sqrt(focal[:, None] * focal[None, :])[..., None]
    distances = scale * np.abs(algebraic) / np.sqrt(np.maximum(norm, 1e-300))
    both = mask[:, None] & mask[None, :]
    scores = masked_median(distances, both)
    scores[(both.sum(-1) < min_keypoints) | (camera_of[:, None] == camera_of[None, :])] = np.nan
    return scores


def associate_views(
    cameras: list[Camera],
    views: dict[int, tuple[np.ndarray, np.ndarray]],
    max_px: float,
    min_confidence: float,
    min_keypoints: int = 3,
    essentials: np.ndarray | None = None,
) -> list[dict[int, int]]:
    """Group one set's detections into people.

    Args:
        cameras: the C calibrated cameras.
        views: camera index -> ((P, K, 2) pixels, (P, K) confidences) of its detections.
        max_px: the largest mean Sampson distance a person's detections may have.
        min_confidence: keypoints below it are ignored.
        min_keypoints: keypoints two detections must share to be compared.
        essentials: ``essential_table(cameras)``, when the caller keeps it.

    Returns:
        One {camera index: row} per person, those seen by two or more cameras first (most
        cameras first), then every detection no other camera matched, alone.
    """
    normalized, seen = {}, {}
    for camera, (points, confidence) in views.items():
        undistorted = cameras[camera].undistort(points)
        for row in range(len(points)):
            normalized[camera, row] = undistorted[row]
            seen[camera, row] = (confidence[row] >= min_confidence) & np.isfinite(
                undistorted[row]
            ).all(-1)
    detections = list(normalized)
    if not detections:
        return []
    if essentials is None:
        essentials = essential_table(cameras)
    scores = _pair_scores(cameras, essentials, normalized, seen, min_keypoints)
    group_of = list(range(len(detections)))
    groups = {index: [index] for index in range(len(detections))}
    cameras_in = {index: {detections[index][0]} for index in range(len(detections))}
    known = np.isfinite(scores)
    totals = np.where(known, scores, 0.0)  # group-to-group sums and counts, kept up to date
    counts = known.astype(float)
    first, second = np.nonzero(np.triu(scores <= max_px, 1))  # pairs that may ever merge
    for index in np.argsort(scores[first, second], kind="stable"):
        left, right = group_of[first[index]], group_of[second[index]]
        if left == right or cameras_in[left] & cameras_in[right]:
            continue
        if not counts[left, right] or totals[left, right] / counts[left, right] > max_px:
            continue  # average linkage
        for detection in groups[right]:
            group_of[detection] = left
        groups[left] += groups.pop(right)
        cameras_in[left] |= cameras_in.pop(right)
        for table in (totals, counts):
            table[left] += table[right]
            table[:, left] += table[:, right]
    people = [sorted(detections[d] for d in group) for group in groups.values()]
    people.sort(key=lambda group: (-len(group), group[0]))
    return [dict(group) for group in people]
