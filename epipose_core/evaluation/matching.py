"""Which predicted pose is which true person, and when a prediction's id changes person.

Labels and monocular skeletons come in their camera's frame at the self-calibration's scale,
not the truth's: a pose scaled about the camera keeps its directions from the camera, so poses
are matched to true people by their joints' directions (normalised image coordinates), never
by metres. A triangulated reference has no ids of its own; :func:`rows_by_identity` gives its
people rows that hold over time, so that a switch counted against them is a real one.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..people.identities import PersonIdentities
from ..people.pose_tracker import box_diagonals

__all__ = [
    "MAX_MATCH_SIZES",
    "IdentitySwitches",
    "directions",
    "match_people",
    "identity_rows",
    "in_rows",
    "rows_by_identity",
]

# A pose and a true person whose joints' directions lie further apart than this share of the
# true person's size (the diagonal of its box in normalised image coordinates) are two people.
MAX_MATCH_SIZES = 0.5
_UNMATCHABLE = 1e9


def directions(points: np.ndarray) -> np.ndarray:
    """(..., J, 2) normalised image coordinates x/z, y/z of (..., J, 3) camera-frame joints,
    NaN behind the camera or where the joint is NaN."""
    depth = points[..., 2:3]
    with np.errstate(all="ignore"):
        return np.where(depth > 0, points[..., :2] / depth, np.nan)


def match_people(
    poses: np.ndarray, truth: np.ndarray, max_sizes: float = MAX_MATCH_SIZES
) -> list[tuple[int, int]]:
    """Pairs (pose row, true person) by least mean joint distance in directions
    (linear_sum_assignment), at most ``max_sizes`` of the true person's size apart; one pose
    and one true person always pair.

    Args:
        poses: (P, J, 3) predicted joints in the camera's frame, NaN where missing.
        truth: (T, J, 3) true joints in the same frame (any scale), NaN where missing.
        max_sizes: the farthest a pair may be apart, in sizes (box diagonals) of the true
            person.
    """
    if len(poses) == 1 and len(truth) == 1:
        return [(0, 0)]
    seen, true = directions(poses), directions(truth)
    with np.errstate(all="ignore"):
        distance = np.nanmean(np.linalg.norm(seen[:, None] - true[None], axis=-1), axis=-1)
        cost = distance / box_diagonals(true)[None]  # (P, T); a person without joints: inf
    cost = np.where(np.isfinite(cost), cost, _UNMATCHABLE)
    rows, columns = linear_sum_assignment(cost)
    return [
        (int(r), int(c)) for r, c in zip(rows, columns, strict=True) if cost[r, c] <= max_sizes
    ]


class IdentitySwitches:
    """CLEAR-MOT identity switches of one camera's poses: a true person matched by another
    pose id than the last time it was matched."""

    def __init__(self) -> None:
        self.count = 0
        self._last_id: dict[int, int] = {}

    def add(self, person: int, pose_id: int) -> None:
        """One match of true person ``person`` by the pose of id ``pose_id``, in time order."""
        self.count += int(self._last_id.get(person, pose_id) != pose_id)
        self._last_id[person] = int(pose_id)


def identity_rows(people: Sequence[np.ndarray], stamps_ns: Sequence[int]) -> list[np.ndarray]:
    """Each instant's people's rows: a person id that holds over time.

    Args:
        people: per instant, in time order, (P, J, 3) world joints (NaN where missing).
        stamps_ns: the instants' stamps.

    Returns:
        per instant, (P,) int: each person's row (``PersonIdentities``), -1 for a person
        without a single joint (nobody).
    """
    identities, rows = PersonIdentities(), []
    for found, stamp in zip(people, stamps_ns, strict=True):
        somebody = np.isfinite(found).all(axis=-1).any(axis=-1)
        centres = np.array([np.nanmean(person, axis=0) for person in found[somebody]])
        ids = np.full(len(found), -1, dtype=np.int64)
        ids[somebody] = identities.assign(
            int(stamp), centres.reshape(-1, 3), [set() for _ in range(int(somebody.sum()))]
        )
        rows.append(ids)
    return rows


def in_rows(found: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(I, ...) ``found``'s (P, ...) people placed in their ``rows`` (:func:`identity_rows`),
    NaN in the rows of people absent; a row of -1 is nobody's."""
    kept = rows >= 0
    by_id = np.full((int(rows.max(initial=-1)) + 1, *found.shape[1:]), np.nan)
    by_id[rows[kept]] = found[kept]
    return by_id


def rows_by_identity(people: Sequence[np.ndarray], stamps_ns: Sequence[int]) -> list[np.ndarray]:
    """Each instant's people in rows by a person id that holds over time.

    Args:
        people: per instant, in time order, (P, J, 3) world joints (NaN where missing).
        stamps_ns: the instants' stamps.

    Returns:
        per instant, (I, J, 3): row i is person i (``PersonIdentities``), NaN where absent; a
        person without a single joint is nobody.
    """
    return [
        in_rows(found, rows)
        for found, rows in zip(people, identity_rows(people, stamps_ns), strict=True)
    ]
