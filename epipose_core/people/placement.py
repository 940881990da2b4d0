"""One camera's pose found against the rest of a calibrated rig: its detections paired, set by
set, with the joints the other cameras triangulated, then a resection once enough are in.

A bumped camera (:mod:`.bump`) and a camera that joins the rig at run time (:mod:`.session`)
are both placed this way; a pose that reprojects too few detections, or too badly, is refused
and tried again after a few more sets.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from ..cameras.camera import Camera
from ..geometry.errors import InsufficientDataError
from ..geometry.resection import Resection, resect_camera
from .settings import RigSettings

__all__ = ["CameraPlacement"]

# A refused pose is tried again after this many more sets, not on every set.
_RETRY_SETS = 5


class CameraPlacement:
    """Pairs one camera's detections with the rig's triangulated joints and resects it.

    Args:
        index: the camera's index in the rig (seeds RANSAC).
        rig: the resection_* settings (``resection_sets`` pairings before the first try).
        min_confidence: detections below this are not used (the labels' own threshold).
        try_old_centre: a bumped camera keeps its centre when turning explains it as well;
            False for a camera that has no pose yet.

    Attributes:
        find_focal: the camera's focal length is a guess, found with its pose (a joining
            camera whose camera_info K is zeros).
    """

    def __init__(
        self, index: int, rig: RigSettings, min_confidence: float, try_old_centre: bool = True
    ):
        self.index = index
        self.rig = rig
        self.min_confidence = min_confidence
        self.try_old_centre = try_old_centre
        self.find_focal = False
        # (J, 3) world joints of the others, (J, 2) and (J,) this camera's detections
        self._pairs: deque = deque(maxlen=3 * rig.resection_sets)
        self._next_try = rig.resection_sets

    @property
    def paired(self) -> int:
        """Sets paired so far (the newest ``3 * resection_sets`` are kept)."""
        return len(self._pairs)

    @property
    def needed(self) -> int:
        """Sets to pair before the next try."""
        return max(self._next_try, len(self._pairs))

    @property
    def due(self) -> bool:
        """Whether enough sets are paired to try."""
        return len(self._pairs) >= self._next_try

    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pairings as (S, J, 3) world joints, (S, J, 2) detections and (S, J) weights."""
        world, pixels, weights = (np.stack(column) for column in zip(*self._pairs, strict=True))
        return world, pixels, weights

    def collect(self, points3d: np.ndarray, points2d: np.ndarray, confidence: np.ndarray) -> None:
        """One pairing of this camera's detections (J, 2), (J,) with the world joints (J, 3)
        the other cameras triangulated (NaN where not)."""
        weights = np.where(confidence >= self.min_confidence, confidence, 0.0)
        self._pairs.append((points3d, points2d, weights))

    def attempt(
        self, camera: Camera, pairs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    ) -> tuple[Resection | None, str]:
        """Resect ``camera`` (its intrinsics; its pose as installed, if any) from the pairs
        (``pairs`` when the caller stacked them already): (the resection, '') when it passes
        the checks, and the pairs start over; else (the resection if one was found, None if
        not; why it was refused), tried again after a few more sets."""
        world, pixels, weights = self.pairs() if pairs is None else pairs
        rig = self.rig
        try:
            found = resect_camera(camera, world, pixels, weights, rig.resection_threshold_px,
                                  seed=self.index, try_old_centre=self.try_old_centre,
                                  find_focal=self.find_focal)  # fmt: skip
        except InsufficientDataError as error:
            return self._refuse(None, str(error))
        fraction = found.n_inliers / found.n_points
        if fraction < rig.resection_min_inliers:
            return self._refuse(
                found, f"{fraction:.0%} of {found.n_points} detections agree with it, "
                f"{rig.resection_min_inliers:.0%} needed"
            )  # fmt: skip
        if found.median_error_px > rig.resection_max_error_px:
            return self._refuse(
                found, f"its median reprojection error is {found.median_error_px:.1f} px, "
                f"over {rig.resection_max_error_px:g}"
            )  # fmt: skip
        self._pairs.clear()
        self._next_try = rig.resection_sets
        return found, ""

    def _refuse(self, found: Resection | None, reason: str) -> tuple[Resection | None, str]:
        self._next_try = len(self._pairs) + _RETRY_SETS
        return found, reason
