"""Watching for one camera that stops agreeing with the rest of the rig (a bumped camera).

Each labelled set gives every camera a reprojection error; :class:`DriftMonitor` keeps a
window of them and names a camera whose errors have grown well beyond the other cameras' for
long enough. Comparing against the others, rather than against a fixed limit, keeps a noisy
set (a person far away, a blurred frame) from flagging anyone: it raises every camera's error.

The error to feed it is :func:`leave_one_out_errors`. Against a pose triangulated with every
camera, a bumped camera's own error looks small, because that pose is pulled toward it, while
the cameras that did not move take part of its error; against a pose triangulated by the
other cameras only, the bumped camera carries its whole error. (A 'robust' triangulation with
every camera drops the bumped view where it disagrees by more than its threshold, but takes
it in, and is pulled, wherever the bump moves a joint less: small bumps, joints near the
image centre under a roll.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..cameras.camera import as_cameras, undistort_views
from ..evaluation.metrics import masked_median
from ..geometry import InputShapeError, triangulate
from ..geometry.triangulation import reprojection_errors
from ..shapes import check_shape

__all__ = ["DriftMonitor", "DriftState", "camera_errors_px", "leave_one_out_errors"]

# Cameras besides the one judged that must have a windowed error: against a single other
# camera, a gap between the two does not say which of them moved.
MIN_OTHER_CAMERAS = 2


def camera_errors_px(
    cameras, points2d: np.ndarray, confidence: np.ndarray, points3d: np.ndarray
) -> np.ndarray:
    """Each camera's median reprojection error over the joints it sees, in one set.

    Args:
        cameras: C :class:`~epipose_core.cameras.camera.Camera` (or what ``as_cameras`` takes).
        points2d: (C, J, 2) distorted pixel detections, NaN where missing.
        confidence: (C, J); joints of zero confidence do not count.
        points3d: (J, 3) the pose every camera is compared with, or (C, J, 3) one pose per
            camera (as :func:`leave_one_out_errors` compares); NaN where not triangulated.

    Returns:
        (C,) errors in undistorted pixels (normalized error times the focal length, the rig's
        bundle adjustment's unit), NaN where a camera sees no triangulated joint.
    """
    camera_list = as_cameras(cameras)
    points2d = np.asarray(points2d, dtype=float)
    confidence = np.asarray(confidence, dtype=float)
    points3d = np.asarray(points3d, dtype=float)
    sizes = check_shape(
        points2d, "(C, J, 2)", "points2d", {"C": len(camera_list)}, InputShapeError
    )
    check_shape(confidence, "(C, J)", "confidence", sizes, InputShapeError)
    if points3d.ndim == 2:
        check_shape(points3d, "(J, 3)", "points3d", sizes, InputShapeError)
        points3d = np.broadcast_to(points3d, (len(camera_list),) + points3d.shape)
    check_shape(points3d, "(C, J, 3)", "points3d", sizes, InputShapeError)
    normalized = undistort_views(camera_list, points2d)
    errors = np.stack(
        [
            camera.focal_length
            * reprojection_errors(camera.extrinsic_matrix[None], normalized[[c]], points3d[c])[0]
            for c, camera in enumerate(camera_list)
        ]
    )
    return masked_median(errors, (confidence > 0) & np.isfinite(errors))


def leave_one_out_errors(
    cameras,
    points2d: np.ndarray,
    confidence: np.ndarray,
    method: str = "robust",
    threshold_px: float = 8.0,
) -> np.ndarray:
    """Each camera's median reprojection error against the pose the OTHER cameras triangulate.

    A camera that moved pulls any triangulation it takes part in toward itself, which hides
    its error and spreads part of it over the cameras that did not move; leaving it out shows
    its whole error. The other cameras' triangulations still include it, so their errors rise
    too, though less: the default 'robust' method drops its view where it disagrees by more
    than ``threshold_px``. On the synthetic four-camera rig with 1 px of noise, 8 degrees of
    roll give the rolled camera 15.5 px and the others 2.4-3.3 px (1.4-1.7 px before). With
    three cameras the other two triangulate alone and disagree with each other too; four or
    more single a camera out more clearly.

    Args:
        cameras: C >= 3 cameras of the installed rig.
        points2d: (C, J, 2) one labelled set's distorted pixel detections, NaN where missing.
        confidence: (C, J).
        method: how the others triangulate (``epipose_core.geometry.triangulate``).
        threshold_px: the 'robust' method's disagreement threshold.

    Returns:
        (C,) errors in undistorted pixels, NaN where a camera sees no joint that two others see.
    """
    camera_list = as_cameras(cameras)
    n_cameras = len(camera_list)
    if n_cameras < 3:
        raise ValueError(
            f"leave-one-out errors need 3 cameras or more (the others triangulate), got "
            f"{n_cameras}"
        )
    points2d = np.asarray(points2d, dtype=float)
    confidence = np.asarray(confidence, dtype=float)
    sizes = check_shape(points2d, "(C, J, 2)", "points2d", {"C": n_cameras}, InputShapeError)
    check_shape(confidence, "(C, J)", "confidence", sizes, InputShapeError)
    # every left-out camera at once, as a batch axis: (C cameras, C left out, J, 2)
    views = np.repeat(points2d[:, None], n_cameras, axis=1)
    weights = np.repeat(confidence[:, None], n_cameras, axis=1)
    left_out = np.arange(n_cameras)
    views[left_out, left_out] = np.nan
    weights[left_out, left_out] = 0.0
    by_the_others = triangulate(views, camera_list, weights, method, threshold_px)
    return camera_errors_px(camera_list, points2d, confidence, by_the_others)


@dataclass(frozen=True)
class DriftState:
    """What a :class:`DriftMonitor` holds, for diagnostics.

    Attributes:
        window_median_px: (C,) each camera's median error over its window, NaN until the
            window holds ``min_frames`` errors of it.
        others_median_px: (C,) median of the other cameras' window medians, NaN while fewer
            than two others have one.
        departed: (C,) True where a camera's window median exceeds
            max(min_error_px, ratio x others_median_px).
        streak: (C,) consecutive sets in which each camera has been the only one departed.
        n_errors: (C,) finite errors in each camera's window.
        n_sets: sets given to :meth:`DriftMonitor.update` since the monitor was made.
    """

    window_median_px: np.ndarray
    others_median_px: np.ndarray
    departed: np.ndarray
    streak: np.ndarray
    n_errors: np.ndarray
    n_sets: int


class DriftMonitor:
    """Names the one camera whose reprojection errors leave the others' for long enough.

    Each :meth:`update` takes one labelled set's per-camera errors (best
    :func:`leave_one_out_errors`). A camera has departed when its median over the last
    ``window`` sets exceeds both ``min_error_px`` and ``ratio`` times the median of the other
    cameras' window medians; it is named once it alone has departed for ``patience``
    consecutive sets in which it saw the set. Two or more cameras departed at once name none
    and restart the count: the rig as a whole disagrees, not one camera.

    Args:
        n_cameras: C >= 3 (with two, a gap between them does not say which one moved).
        window: sets over which each camera's median is taken.
        min_frames: errors a camera's window must hold before it is judged or judges others.
        ratio: how many times the others' median a departed camera's median exceeds.
        min_error_px: a window median at or below this is never departed: a camera whose
            errors are low is fine, however much lower the others' are.
        patience: consecutive departed sets before the camera is named.
    """

    def __init__(
        self,
        n_cameras: int,
        window: int = 30,
        min_frames: int = 10,
        ratio: float = 3.0,
        min_error_px: float = 5.0,
        patience: int = 3,
    ):
        if n_cameras < MIN_OTHER_CAMERAS + 1:
            raise ValueError(f"a drift monitor needs 3 cameras or more, got {n_cameras}")
        if not 1 <= min_frames <= window:
            raise ValueError(f"min_frames must be in [1, window={window}], got {min_frames}")
        if not ratio >= 1.0 or not min_error_px >= 0.0 or patience < 1:
            raise ValueError(
                f"ratio must be >= 1, min_error_px >= 0 and patience >= 1; got {ratio}, "
                f"{min_error_px}, {patience}"
            )
        self.n_cameras = n_cameras
        self.window = window
        self.min_frames = min_frames
        self.ratio = ratio
        self.min_error_px = min_error_px
        self.patience = patience
        self._errors = np.full((window, n_cameras), np.nan)  # a ring over sets
        self._cursor = 0
        self._streak = np.zeros(n_cameras, dtype=int)
        self._n_sets = 0

    def update(self, errors_px: np.ndarray) -> int | None:
        """Add one set's (C,) per-camera errors (pixels, NaN where a camera did not see it).

        Returns:
            The index of the camera that has departed from the others, on every set while it
            stays departed (call :meth:`reset` once it is re-estimated), or None.
        """
        errors_px = np.asarray(errors_px, dtype=float)
        check_shape(errors_px, "(C,)", "errors_px", {"C": self.n_cameras})
        self._errors[self._cursor] = errors_px
        self._cursor = (self._cursor + 1) % self.window
        self._n_sets += 1
        _, _, departed = self._assess()
        if departed.sum() != 1:
            self._streak[:] = 0
            return None
        camera = int(np.flatnonzero(departed)[0])
        others = np.arange(self.n_cameras) != camera
        self._streak[others] = 0
        if np.isfinite(errors_px[camera]):  # a set it did not see neither counts nor breaks
            self._streak[camera] += 1
        return camera if self._streak[camera] >= self.patience else None

    def reset(self, camera: int) -> None:
        """Forget ``camera``'s errors, after its pose was re-estimated: it is judged again once
        its window holds ``min_frames`` new errors."""
        if not 0 <= camera < self.n_cameras:
            raise IndexError(f"camera {camera} is not one of the {self.n_cameras} watched")
        self._errors[:, camera] = np.nan
        self._streak[camera] = 0

    def add_camera(self) -> int:
        """Watch one more camera (one that joined the rig), judged once its window holds
        ``min_frames`` errors; returns its index."""
        self._errors = np.hstack([self._errors, np.full((self.window, 1), np.nan)])
        self._streak = np.append(self._streak, 0)
        self.n_cameras += 1
        return self.n_cameras - 1

    @property
    def state(self) -> DriftState:
        """A copy of the monitor's current judgement (see :class:`DriftState`)."""
        medians, others, departed = self._assess()
        return DriftState(
            window_median_px=medians,
            others_median_px=others,
            departed=departed,
            streak=self._streak.copy(),
            n_errors=np.isfinite(self._errors).sum(axis=0),
            n_sets=self._n_sets,
        )

    def _assess(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(C,) window medians, (C,) the others' median of them and (C,) departed."""
        finite = np.isfinite(self._errors)
        medians = masked_median(self._errors.T, finite.T)
        medians[finite.sum(axis=0) < self.min_frames] = np.nan
        others = np.full(self.n_cameras, np.nan)
        for camera in range(self.n_cameras):
            rest = np.delete(medians, camera)
            rest = rest[np.isfinite(rest)]
            if len(rest) >= MIN_OTHER_CAMERAS:
                others[camera] = np.median(rest)
        with np.errstate(invalid="ignore"):
            limit = np.maximum(self.min_error_px, self.ratio * others)
            departed = np.isfinite(medians) & np.isfinite(others) & (medians > limit)
        return medians, others, departed
