"""Which track in each camera is which person, before the cameras are calibrated.

For every pair of cameras, each pairing of their tracks is tried on its own: an essential
matrix fitted robustly to one pairing's keypoints over time. The pairing that explains the most
keypoints fixes the pair's geometry (a wrong pairing of two people moving differently is
explained by no rigid rig), and every pairing is then scored by its median Sampson distance to
that geometry. The accepted pairings, cheapest first, join tracks into people across the rig,
never putting two tracks of one camera that overlap in time into one person. A person whose
track broke (occlusion) keeps both pieces.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from itertools import combinations

import numpy as np
from scipy.optimize import linear_sum_assignment

from .epipolar import fit_essential, paired_keypoints, sampson_px
from .tracks import Track, varied_frames

__all__ = ["AssociationOptions", "People", "associate_tracks"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class AssociationOptions:
    """Settings of :func:`associate_tracks`.

    Attributes:
        max_sampson_px: a pairing of two tracks is accepted when its median Sampson distance
            to the camera pair's geometry is at most this, or at most ``relative`` times that
            of the pairing that fixed the geometry, whichever is larger.
        relative: see ``max_sampson_px``.
        min_pairs: keypoint pairs (over all frames) a pairing needs to be scored.
        ransac_px: the inlier threshold of the essential matrix fit, in pixels.
        min_confidence: keypoints below it are ignored.
        min_motion: a camera-0-side frame scores a pairing only if the person moved this
            much (a fraction of their size) since the last one that did (``varied_frames``).
    """

    max_sampson_px: float = 6.0
    relative: float = 3.0
    min_pairs: int = 40
    ransac_px: float = 3.0
    min_confidence: float = 0.3
    min_motion: float = 0.02


@dataclass(frozen=True)
class People:
    """Tracks grouped into people across the rig.

    Attributes:
        person_of: (camera, track id) -> person index, for every track that was associated.
        tracks: per person, its tracks (normalized coordinates), largest person first.
        pair_costs: (camera a, camera b) -> median Sampson distances (px) of the accepted
            pairings, for reports.
    """

    person_of: dict[tuple[int, int], int]
    tracks: list[list[Track]]
    pair_costs: dict[tuple[int, int], list[float]]

    def in_camera(self, person: int, camera: int) -> list[Track]:
        """The tracks of ``person`` that ``camera`` saw."""
        return [track for track in self.tracks[person] if track.camera == camera]


def _overlap(first: Track, second: Track) -> bool:
    return bool(
        first.stamps_ns[0] <= second.stamps_ns[-1] and second.stamps_ns[0] <= first.stamps_ns[-1]
    )


def _pair_candidates(first, second, focal_px, periods, columns, options):
    """(i, j, cost px, support) of every scored pairing of two cameras' tracks."""
    pairs, fits = {}, {}
    for i, track_a in enumerate(first):
        track_a = varied_frames(track_a, options.min_motion)
        for j, track_b in enumerate(second):
            gap = int(1.5 * periods[track_b.camera])
            x1, x2, _ = paired_keypoints(track_a, track_b, 0, gap, options.min_confidence, columns)
            if len(x1) < options.min_pairs:
                continue
            pairs[i, j] = (x1, x2)
            fit = fit_essential(x1, x2, options.ransac_px / focal_px)
            if fit is not None:
                fits[i, j] = (fit[0], int(fit[1].sum()))
    if not fits:
        return []
    essential = max(fits.values(), key=lambda fit: fit[1])[0]
    costs = {
        key: float(np.median(sampson_px(essential, *xs, focal_px))) for key, xs in pairs.items()
    }
    best = min(costs.values())
    limit = max(options.max_sampson_px, options.relative * best)
    cost_matrix = np.full((len(first), len(second)), 1e9)
    for (i, j), cost in costs.items():
        cost_matrix[i, j] = cost
    rows, cols = linear_sum_assignment(cost_matrix)
    return [
        (i, j, cost_matrix[i, j], len(pairs[i, j][0]))
        for i, j in zip(rows, cols, strict=True)
        if cost_matrix[i, j] <= limit
    ]


def associate_tracks(
    tracks: list[list[Track]],
    focal_px: list[float],
    periods_ns: list[int],
    columns: slice,
    options: AssociationOptions = AssociationOptions(),
) -> People:
    """Group the cameras' tracks into people.

    Args:
        tracks: per camera, its tracks in normalized coordinates (``normalized_track``).
        focal_px: per camera, its focal length, to express distances in pixels.
        periods_ns: per camera, its frame period (interpolation may bridge 1.5 of them).
        columns: the keypoint columns that score (e.g. the detector's measured keypoints).
        options: the thresholds (:class:`AssociationOptions`).

    Returns:
        The :class:`People`; tracks no other camera's track matched stay out of it.
    """
    edges, pair_costs = [], {}
    for a, b in combinations(range(len(tracks)), 2):
        focal = float(np.sqrt(focal_px[a] * focal_px[b]))
        found = _pair_candidates(tracks[a], tracks[b], focal, periods_ns, columns, options)
        pair_costs[a, b] = [round(cost, 2) for _, _, cost, _ in found]
        edges += [(cost, -support, (a, i), (b, j)) for i, j, cost, support in found]
    group_of: dict[tuple[int, int], tuple[int, int]] = {}  # (camera, index) -> group key
    members: dict[tuple[int, int], set] = {}
    for _, _, first, second in sorted(edges):
        groups = {group_of.get(first, first), group_of.get(second, second)}
        if len(groups) == 1:
            continue
        merged = set().union(*(members.get(group, {group}) for group in groups))
        if any(
            a[0] == b[0] and _overlap(tracks[a[0]][a[1]], tracks[b[0]][b[1]])
            for a, b in combinations(merged, 2)
        ):
            continue  # one camera cannot see one person twice at once
        key = min(merged)
        for member in merged:
            group_of[member] = key
        for group in groups:
            members.pop(group, None)
        members[key] = merged
    people = sorted(
        members.values(),
        key=lambda group: -sum(len(tracks[c][i].stamps_ns) for c, i in group),
    )
    person_tracks = [[tracks[c][i] for c, i in sorted(group)] for group in people]
    person_of = {
        (track.camera, track.track_id): person
        for person, group in enumerate(person_tracks)
        for track in group
    }
    logger.info("associated %d people across the rig: %s", len(people), pair_costs)
    return People(person_of, person_tracks, pair_costs)
