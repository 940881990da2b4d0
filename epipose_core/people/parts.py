"""Body parts no other view confirms, dropped before a person is triangulated.

Where two people overlap in one view a 2D detector may join parts of both into one skeleton
(on Pose2Sim's Demo_MultiPerson cam03, the woman's head on the man's body once she walks
behind him). Association puts that detection with the person most of it belongs to, and its
foreign part then pulls his triangulation wherever fewer than two other views see that part.
With a calibrated rig the other views settle it: each part of each view is compared with the
person triangulated from the other views and projected into it, and a part that lies off
there (and off the all-view triangulation) by more than a gate is dropped from that view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..cameras.camera import Camera
from ..geometry import triangulate
from ..skeleton import MIN_KEYPOINT_CONFIDENCE
from .left_right import median_distance_per_group, observed, people_views
from .pose_tracker import box_diagonals

__all__ = ["BODY_PARTS", "GATE_SHARE", "PartRejection", "parts_off", "reject_unconfirmed_parts"]

# H36M joints by part: what a detector takes from one person or the other as a whole.
BODY_PARTS: dict[str, tuple[int, ...]] = {
    "head": (9, 10),
    "torso": (0, 7, 8),
    "right_leg": (1, 2, 3),
    "left_leg": (4, 5, 6),
    "left_arm": (11, 12, 13),
    "right_arm": (14, 15, 16),
}

# The gate grows with the person's size in the view: 3 % of its box diagonal (about 35 px for
# a person 1000 px tall). Chosen on Pose2Sim's two real demos through Qualisys: the labels'
# limb PMPJPE went 25.3 -> 22.6 mm on Demo_MultiPerson and 20.6 -> 21.6 mm on
# Demo_SinglePerson; a flat 15 px dropped 3x the parts on the 1920-row videos and cost
# Demo_SinglePerson 3 mm, 5 % left Demo_MultiPerson at 24.2 mm.
GATE_SHARE = 0.03


@dataclass(frozen=True)
class PartRejection:
    """What :func:`reject_unconfirmed_parts` did.

    Attributes:
        confidence: (C, P, J) the confidences, 0 on the dropped parts.
        dropped: (C, P) how many parts of each view of each person were dropped.
    """

    confidence: np.ndarray
    dropped: np.ndarray

    def drops_per_camera(self) -> np.ndarray:
        """(C,) how many parts each camera's detections lost."""
        return self.dropped.sum(axis=1)


def reject_unconfirmed_parts(
    cameras: list[Camera],
    points2d: np.ndarray,
    confidence: np.ndarray,
    *,
    min_confidence: float = MIN_KEYPOINT_CONFIDENCE,
    max_error_px: float = 15.0,
    max_error_share: float = GATE_SHARE,
    min_joints: int = 2,
    triangulated: np.ndarray | None = None,
) -> PartRejection:
    """Drop the parts of a view that the other views place elsewhere.

    A part of a view of a person seen by two more views is dropped when the median distance of
    its joints (``min_joints`` of them seen at least) to both the all-view triangulation and
    the other views' triangulation, projected into the view, exceeds the gate; a part that
    only the view itself pulls onto itself is still off where the others put it.

    Args:
        cameras: the C calibrated cameras.
        points2d: (C, P, J, 2) pixels of the H36M joints, NaN where missing.
        confidence: (C, P, J) confidences; below ``min_confidence`` a joint is unseen.
        min_confidence: the least confidence of a seen joint.
        max_error_px: the gate in pixels (or ``max_error_share``'s, whichever is larger).
        max_error_share: the gate as a share of the person's size in the view (the
            diagonal of its box).
        min_joints: the fewest seen joints of a part for it to be judged.
        triangulated: (P, J, 3) the robust all-view triangulation of these very detections,
            when the caller has it (``LeftRightRepair.triangulated``).
    """
    points2d, confidence = people_views(points2d, confidence)
    n_cameras, n_people = points2d.shape[:2]
    dropped = np.zeros((n_cameras, n_people), dtype=np.int64)
    if n_cameras < 3 or n_people == 0:
        return PartRejection(confidence, dropped)
    masked, seen, weights = observed(points2d, confidence, min_confidence)
    views = seen.any(axis=2)  # (C, P)
    judged = views & (views.sum(axis=0) >= 3)[None]  # two more views to confirm a part
    if triangulated is None:
        triangulated = triangulate(masked, cameras, weights, method="robust")  # (P, J, 3)
    # the gate grows with the person's size in the view (its box diagonal; 0 where unseen)
    size = box_diagonals(masked)  # (C, P)
    gate = np.maximum(max_error_px, max_error_share * size)[..., None]  # (C, P, 1)
    off = parts_off(cameras, masked, seen, triangulated, gate, min_joints)  # (C, P, parts)
    for camera in np.flatnonzero((off & judged[..., None]).any(axis=(1, 2))):
        others = weights.copy()
        others[camera] = 0.0
        from_others = triangulate(masked, cameras, others, method="robust")  # (P, J, 3)
        expected = cameras[camera].project(from_others)  # (P, J, 2)
        errors = median_distance_per_group(
            masked[camera],
            seen[camera],
            expected,
            BODY_PARTS.values(),
            min_joints=min_joints,
            too_few=np.nan,
        )
        unconfirmed = off[camera] & (errors > gate[camera])
        unconfirmed &= judged[camera][:, None]
        for index, joints in enumerate(BODY_PARTS.values()):
            rows = np.flatnonzero(unconfirmed[:, index])
            confidence[camera][np.ix_(rows, np.asarray(joints))] = 0.0
        dropped[camera] = unconfirmed.sum(axis=1)
    return PartRejection(confidence, dropped)


def parts_off(
    cameras: list[Camera],
    masked: np.ndarray,
    seen: np.ndarray,
    triangulated: np.ndarray,
    gate_px: float | np.ndarray,
    min_joints: int = 2,
) -> np.ndarray:
    """(C, P, parts) which parts of which views lie off ``triangulated`` projected into them.

    Args:
        cameras: the C calibrated cameras.
        masked: (C, P, J, 2) the detections, NaN where unseen.
        seen: (C, P, J) bool, the joints seen.
        triangulated: (P, J, 3) the people, NaN where not triangulated.
        gate_px: the largest median distance of a part's joints, or (C, P, 1) per view.
        min_joints: the fewest seen joints of a part for it to be judged.
    """
    projected = np.stack([camera.project(triangulated) for camera in cameras])  # (C, P, J, 2)
    with np.errstate(invalid="ignore"):
        distance = np.linalg.norm(masked - projected, axis=-1)  # (C, P, J)
        if not (distance > gate_px).any():  # no joint off: no part's median either
            return np.zeros((*masked.shape[:2], len(BODY_PARTS)), dtype=bool)
        errors = median_distance_per_group(
            masked, seen, projected, BODY_PARTS.values(), min_joints=min_joints, too_few=np.nan
        )
        return errors > gate_px
