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

from ..camera import Camera
from ..geometry.rotations import skew_matrix
from .epipolar import sampson_px

__all__ = ["associate_views", "pair_essentials"]

Detection = tuple[int, int]  # (camera index, row in that camera's detections)


def pair_essentials(cameras: list[Camera]) -> dict[tuple[int, int], np.ndarray]:
    """(a, b) -> the (3, 3) essential matrix with x_b^T E x_a = 0, for a < b."""
    essentials = {}
    for a, b in combinations(range(len(cameras)), 2):
        rotation = cameras[b].R @ cameras[a].R.T
        translation = cameras[b].t - rotation @ cameras[a].t
        essentials[a, b] = skew_matrix(translation) @ rotation
    return essentials


def _pair_scores(cameras, essentials, normalized, seen, min_keypoints):
    scores: dict[tuple[Detection, Detection], float] = {}
    detections = list(normalized)
    for first, second in combinations(detections, 2):
        (a, _), (b, _) = first, second
        if a == b:
            continue
        if a > b:
            first, second, a, b = second, first, b, a
        both = seen[first] & seen[second]
        if both.sum() < min_keypoints:
            continue
        focal = float(np.sqrt(cameras[a].focal_length * cameras[b].focal_length))
        distances = sampson_px(
            essentials[a, b], normalized[first][both], normalized[second][both], focal
        )
        scores[first, second] = scores[second, first] = float(np.median(distances))
    return scores


def associate_views(
    cameras: list[Camera],
    views: dict[int, tuple[np.ndarray, np.ndarray]],
    max_px: float,
    min_confidence: float,
    min_keypoints: int = 3,
) -> list[dict[int, int]]:
    """Group one set's detections into people.

    Args:
        cameras: the C calibrated cameras.
        views: camera index -> ((P, K, 2) pixels, (P, K) confidences) of its detections.
        max_px: the largest mean Sampson distance a person's detections may have.
        min_confidence: keypoints below it are ignored.
        min_keypoints: keypoints two detections must share to be compared.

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
    scores = _pair_scores(cameras, pair_essentials(cameras), normalized, seen, min_keypoints)
    group_of = {detection: index for index, detection in enumerate(normalized)}
    groups = {index: [detection] for index, detection in enumerate(normalized)}
    for _, first, second in sorted((score, *pair) for pair, score in scores.items()):
        left, right = group_of[first], group_of[second]
        if left == right:
            continue
        if {c for c, _ in groups[left]} & {c for c, _ in groups[right]}:
            continue
        linked = [scores.get((x, y)) for x in groups[left] for y in groups[right]]
        known = [score for score in linked if score is not None]
        if not known or np.mean(known) > max_px:
            continue
        for detection in groups[right]:
            group_of[detection] = left
        groups[left] += groups.pop(right)
    people = sorted(groups.values(), key=lambda group: (-len(group), min(group)))
    return [dict(group) for group in people]
