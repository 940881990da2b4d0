"""Left and right that the views agree on, before a person is triangulated.

A 2D detector now and then swaps a person's left and right in one view (BlazePose does, most
often on the legs of a person seen from behind or side-on), and the triangulation then mixes
the left leg of three views with the right leg of the fourth. With a calibrated rig the other
views settle it: each view's detection is compared, as detected and with its left and right
swapped (the whole body, the legs alone, the arms alone), with the person triangulated from
the other views and projected into it, and the swap is kept where it agrees clearly better.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ..cameras.camera import Camera
from ..evaluation.metrics import masked_median
from ..geometry import triangulate
from ..skeleton import H36M_FLIP_PERMUTATION, H36M_JOINTS, H36M_LEFT_RIGHT_PAIRS, flip_permutation

__all__ = [
    "SWAPS",
    "LeftRightRepair",
    "median_distance_per_group",
    "observed",
    "people_views",
    "repair_left_right",
]

_LEGS = tuple(pair for pair in H36M_LEFT_RIGHT_PAIRS if pair[0] < 7)  # hips, knees, ankles
_ARMS = tuple(pair for pair in H36M_LEFT_RIGHT_PAIRS if pair[0] >= 7)  # shoulders to wrists

# Hypotheses, by name: the column each H36M joint takes its detection from.
SWAPS: dict[str, np.ndarray] = {
    "all": np.array(H36M_FLIP_PERMUTATION),
    "legs": np.array(flip_permutation(len(H36M_JOINTS), _LEGS)),
    "arms": np.array(flip_permutation(len(H36M_JOINTS), _ARMS)),
}
# The joints the partial swaps move, on which each is judged: at least _MIN_SWAP_JOINTS of
# them seen and triangulated.
_MOVED_JOINTS = {
    name: np.flatnonzero(SWAPS[name] != np.arange(len(SWAPS[name]))) for name in ("legs", "arms")
}
_MIN_SWAP_JOINTS = 3


@dataclass(frozen=True)
class LeftRightRepair:
    """What :func:`repair_left_right` did.

    Attributes:
        points2d: (C, P, J, 2) the detections, repaired.
        confidence: (C, P, J) their confidences, moved with them.
        swaps: (C, P) the swap applied to each view of each person ('' where none).
        triangulated: (P, J, 3) the people triangulated robustly from every view as repaired,
            for the next step to reuse; None with fewer than 3 cameras or nobody.
    """

    points2d: np.ndarray
    confidence: np.ndarray
    swaps: np.ndarray
    triangulated: np.ndarray | None = None

    def repairs_per_camera(self) -> np.ndarray:
        """(C,) how many people each camera's detections were repaired for."""
        return (self.swaps != "").sum(axis=1)


def repair_left_right(
    cameras: list[Camera],
    points2d: np.ndarray,
    confidence: np.ndarray,
    *,
    min_confidence: float = 0.3,
    min_error_px: float = 15.0,
    better_by: float = 0.5,
    rounds: int = 2,
) -> LeftRightRepair:
    """Swap left and right in the views where the other views say so.

    For each view of each person seen by two more views: the person triangulated from the
    others (robustly) is projected into the view; the median distance over the joints a swap
    moves (the legs', the arms') decides. A swap is kept when the detection as it is lies more
    than ``min_error_px`` off there and the swapped one less than ``better_by`` times that.
    Two rounds: a view repaired in the first helps judge the others.

    Args:
        cameras: the C calibrated cameras.
        points2d: (C, P, J, 2) pixels of the H36M joints, NaN where missing.
        confidence: (C, P, J) confidences; below ``min_confidence`` a joint is unseen.
        min_confidence: the least confidence of a seen joint.
        min_error_px: a swap is tried only where the detection lies more than this many
            pixels from where the other views put it.
        better_by: the swapped detection must lie less than this share of that distance off.
        rounds: passes over the views.
    """
    points2d, confidence = people_views(points2d, confidence)
    n_cameras, n_people = points2d.shape[:2]
    swaps = np.full((n_cameras, n_people), "", dtype=object)
    if n_cameras < 3 or n_people == 0:
        return LeftRightRepair(points2d, confidence, swaps)
    changed = True
    for _ in range(rounds):
        masked, seen, weights = observed(points2d, confidence, min_confidence)
        # Only a view whose legs or arms lie off the all-view triangulation can gain from a
        # swap; the one-view-out triangulations are made for those alone (for every view,
        # they cost 24 ms a set of 16 cameras and 3 people, against the load bench's 25 ms).
        from_all = triangulate(masked, cameras, weights, method="robust")  # (P, J, 3)
        projected = np.stack([camera.project(from_all) for camera in cameras])  # (C, P, J, 2)
        off = _limb_errors(masked, seen, projected)  # each (C, P)
        suspect = np.zeros(n_cameras, bool)
        for errors in off.values():
            suspect |= (np.isfinite(errors) & (errors > min_error_px)).any(axis=1)
        decided = []
        for camera in range(n_cameras):
            if not suspect[camera]:
                decided.append([""] * n_people)
                continue
            others = weights.copy()
            others[camera] = 0.0
            from_others = triangulate(masked, cameras, others, method="robust")  # (P, J, 3)
            expected = cameras[camera].project(from_others)  # (P, J, 2)
            decided.append(_best_swap(masked[camera], seen[camera], expected, min_error_px,
                                      better_by))  # fmt: skip
        changed = False
        for camera, chosen in enumerate(decided):
            for person, name in enumerate(chosen):
                if not name:
                    continue
                order = SWAPS[name]
                points2d[camera, person] = points2d[camera, person, order]
                confidence[camera, person] = confidence[camera, person, order]
                previous = swaps[camera, person]
                if previous == name:  # swapped back: as detected after all
                    swaps[camera, person] = ""
                else:
                    swaps[camera, person] = f"{previous}+{name}" if previous else name
                changed = True
        if not changed:
            break
    if changed:  # the last round moved joints: triangulate what it left
        masked, _, weights = observed(points2d, confidence, min_confidence)
        from_all = triangulate(masked, cameras, weights, method="robust")
    return LeftRightRepair(points2d, confidence, swaps, from_all)


def people_views(points2d, confidence) -> tuple[np.ndarray, np.ndarray]:
    """(C, P, J, 2) float copies of the detections and (C, P, J) of their confidences.

    Raises:
        ValueError: other shapes than the H36M joints' of every person in every view.
    """
    points2d = np.array(points2d, dtype=float)
    confidence = np.array(confidence, dtype=float)
    if (
        points2d.ndim != 4
        or points2d.shape[2:] != (len(H36M_JOINTS), 2)
        or confidence.shape != points2d.shape[:3]
    ):
        raise ValueError(
            f"(C, P, {len(H36M_JOINTS)}, 2) points and (C, P, {len(H36M_JOINTS)}) confidences "
            f"expected, got {points2d.shape} and {confidence.shape}"
        )
    return points2d, confidence


def observed(points2d: np.ndarray, confidence: np.ndarray, min_confidence: float):
    """(C, P, J, 2) points NaN where unseen, (C, P, J) seen, (C, P, J) weights 0 where
    unseen, of (C, P, J, 2) detections and their confidences."""
    seen = (confidence >= min_confidence) & np.isfinite(points2d).all(-1)
    return np.where(seen[..., None], points2d, np.nan), seen, np.where(seen, confidence, 0.0)


def _best_swap(
    detected: np.ndarray,
    seen: np.ndarray,
    expected: np.ndarray,
    min_error_px: float,
    better_by: float,
) -> list[str]:
    """Per person, the swap of :data:`SWAPS` that brings the (P, J, 2) detections onto the
    (P, J, 2) projections of the others' triangulation, or ''. Each swap is judged on the
    joints it moves (a median over the whole body would not see the legs alone swapped); legs
    and arms both swapped are the whole body."""
    wins = {}
    as_detected_by_limb = _limb_errors(detected, seen, expected)
    for name, as_detected in as_detected_by_limb.items():
        order = SWAPS[name]
        swapped = median_distance_per_group(
            detected[:, order],
            seen[:, order],
            expected,
            [_MOVED_JOINTS[name]],
            min_joints=_MIN_SWAP_JOINTS,
            too_few=np.inf,
        )[:, 0]
        wins[name] = (
            np.isfinite(as_detected)
            & (as_detected > min_error_px)
            & (swapped < better_by * as_detected)
        )
    chosen = []
    for legs, arms in zip(wins["legs"], wins["arms"], strict=True):
        chosen.append("all" if legs and arms else "legs" if legs else "arms" if arms else "")
    return chosen


def _limb_errors(
    detected: np.ndarray, seen: np.ndarray, expected: np.ndarray
) -> dict[str, np.ndarray]:
    """{'legs': (*,), 'arms': (*,)}: the median distance over the joints each swap moves,
    between the (*, J, 2) detections as they are and the (*, J, 2) expected positions."""
    errors = median_distance_per_group(
        detected,
        seen,
        expected,
        list(_MOVED_JOINTS.values()),
        min_joints=_MIN_SWAP_JOINTS,
        too_few=np.inf,
    )
    return {name: errors[..., column] for column, name in enumerate(_MOVED_JOINTS)}


def median_distance_per_group(
    detected: np.ndarray,
    seen: np.ndarray,
    expected: np.ndarray,
    groups: Iterable[Sequence[int] | np.ndarray],
    *,
    min_joints: int,
    too_few: float,
) -> np.ndarray:
    """(*, G) for each of the G joint ``groups`` (joint indices), the median pixel distance
    between the (*, J, 2) detections and the (*, J, 2) expected positions over its joints both
    seen (the (*, J) ``seen``) and expected (finite); ``too_few`` where fewer than
    ``min_joints`` such joints (too few to judge)."""
    distance = np.linalg.norm(detected - expected, axis=-1)  # (*, J)
    usable = seen & np.isfinite(distance)
    medians = []
    for group in groups:
        joints = list(group)
        usable_in_group = usable[..., joints]
        median = masked_median(np.where(usable_in_group, distance[..., joints], 0.0),
                               usable_in_group)  # fmt: skip
        medians.append(np.where(usable_in_group.sum(axis=-1) >= min_joints, median, too_few))
    return np.stack(medians, axis=-1)
