"""Left and right kept continuous in one camera, from frame to frame.

BlazePose now and then swaps a person's left and right for a stretch of frames in one camera:
it reads the person as turned away when they face it (seen in Pose2Sim's Demo_SinglePerson,
cam02, frames 33-71: every left joint 150-500 px from its own position a frame before, 5 px
from the right one's). The calibration node repairs such a view from the other views
(:mod:`.left_right`); a monocular model has only this camera, and lifts the swapped pose into
a person facing the other way.

A real turn is gradual: between two frames the joints move a little, so the detection stays
closest to the last frame's as detected. The detector changing its mind is sudden: the new
detection, with its left and right (of the whole body, the legs or the arms: the swaps of
:data:`.left_right.SWAPS`) exchanged, matches the last pose kept closely, and as detected it
does not. Then the swap is undone, and the pose kept is the repaired one, so the frames of a
stretch the detector reads swapped, each like the one before, are all undone. Only a clear jump
counts: as detected, the joints the swap moves lie 15 % of the person's size or more from the
last pose kept, and swapped at most half as far. Measured on Demo_SinglePerson and
Demo_MultiPerson's detections (1,164 poses, against the labels' projections), it brings 55
poses more than 20 px closer and 11 as far the other way. Causal: it needs only the frame
before; a person unseen for ``max_gap_s`` starts afresh."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..shapes import check_shape
from ..skeleton import MIN_KEYPOINT_CONFIDENCE
from .left_right import SWAPS
from .pose_tracker import box_diagonal

__all__ = ["LeftRightContinuity"]

# A jump: the detection as detected this far from the last pose kept, in the person's box
# diagonals, and swapped at most half as far.
_MIN_JUMP = 0.15
_CLEARLY_CLOSER = 0.5
_MIN_JOINTS = 4
# The joints each swap moves, on which it is judged.
_MOVED = {name: columns != np.arange(len(columns)) for name, columns in SWAPS.items()}


@dataclass
class _Last:
    points: np.ndarray  # (J, 2) the pose kept: the detection, repaired
    seen: np.ndarray  # (J,) bool
    stamp_ns: int


class LeftRightContinuity:
    """Undoes sudden left/right swaps of each person's 2D pose (see the module's text)."""

    def __init__(self, max_gap_s: float = 0.2, min_confidence: float = MIN_KEYPOINT_CONFIDENCE):
        """``max_gap_s``: a person unseen for longer starts afresh (the last pose says
        nothing about a frame that far on)."""
        self.max_gap_ns = int(max_gap_s * 1e9)
        self.min_confidence = min_confidence
        self._last: dict[int, _Last] = {}
        self.undone: dict[str, int] = {name: 0 for name in SWAPS}

    def repair(
        self, stamp_ns: int, track_ids: np.ndarray, points: np.ndarray, confidence: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """(P, J, 2) points and (P, J) confidences of one frame's people, with any sudden swap
        undone; and the swap undone for each person ('all', 'legs', 'arms' or '').

        Args:
            stamp_ns: the frame's stamp (one back in time or after a gap starts afresh).
            track_ids: (P,) each person's id in this camera.
            points: (P, J, 2) pixels in H36M order, NaN where missing.
            confidence: (P, J).
        """
        check_shape(points, "(P, J, 2)", "points")
        check_shape(confidence, "(P, J)", "confidence")
        repaired, weights, swaps = points.copy(), confidence.copy(), []
        for row, track in enumerate(np.asarray(track_ids).tolist()):
            seen = np.isfinite(points[row]).all(-1) & (confidence[row] >= self.min_confidence)
            last = self._last.get(track)
            swap = ""
            if last is not None and 0 <= stamp_ns - last.stamp_ns <= self.max_gap_ns:
                swap = self._jump(points[row], seen, last)
            if swap:
                columns = SWAPS[swap]
                repaired[row], weights[row], seen = (
                    points[row, columns],
                    confidence[row, columns],
                    seen[columns],
                )
                self.undone[swap] += 1
            swaps.append(swap)
            self._last[track] = _Last(repaired[row], seen, stamp_ns)
        return repaired, weights, swaps

    def _jump(self, points: np.ndarray, seen: np.ndarray, last: _Last) -> str:
        """The swap that maps this detection clearly closer to the last pose kept (the whole
        body first, then the legs or the arms alone, the closer of the two), or ''."""
        size = box_diagonal(np.where(seen[:, None], points, np.nan))
        best, best_match = "", np.inf
        for name, columns in SWAPS.items():
            moved = _MOVED[name] & seen & seen[columns] & last.seen
            if moved.sum() < _MIN_JOINTS:
                continue
            as_detected = np.median(np.linalg.norm(points[moved] - last.points[moved], axis=-1))
            swapped = np.median(
                np.linalg.norm(points[columns][moved] - last.points[moved], axis=-1)
            )
            if as_detected >= _MIN_JUMP * size and swapped < _CLEARLY_CLOSER * as_detected:
                if name == "all":  # the whole body: the partial swaps would only repeat it
                    return name
                if swapped < best_match:
                    best, best_match = name, swapped
        return best
