"""A calibrated rig that watches for a bumped camera and re-estimates it alone.

:class:`BumpWatch` is the session's half of issue 23's "a camera that moves": every labelled
set gives each camera a leave-one-out reprojection error (:mod:`.drift`), a
:class:`~.drift.DriftMonitor` names the one camera whose errors leave the others', and from
then on that camera is left out of the labels while its detections are paired with the
joints the other cameras triangulate; once enough are in, :func:`resect_camera` re-estimates
its pose, which is installed if it reprojects well and refused (collection goes on) if not.

Between the bump and the monitor naming the camera the labels would still use the stale
pose. Each set is therefore also judged on its own: a view whose leave-one-out error in that
very set is over the monitor's threshold against the other views' is left out of that set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..cameras.camera import Camera
from ..geometry.resection import Resection
from .drift import DriftMonitor, leave_one_out_errors
from .placement import CameraPlacement
from .settings import RigSettings

__all__ = ["BumpEvent", "BumpWatch"]


# A re-estimate is installed only when the installed pose's median error over the paired
# detections is more than this many times its own: a camera rolled 8 deg has its installed
# pose tens of pixels off (Demo_SinglePerson), one that never moved about the same.
_MOVED_RATIO = 1.5


def _median_error_px(
    camera: Camera, world: np.ndarray, pixels: np.ndarray, use: np.ndarray
) -> float:
    """Median reprojection error (pixels) of ``camera`` over the pairs selected by ``use``:
    (S, J, 3) world joints, (S, J, 2) detections and (S, J) mask."""
    errors = np.linalg.norm(camera.project(world[use]) - pixels[use], axis=-1)
    errors[~np.isfinite(errors)] = np.inf  # behind the installed camera: as bad as can be
    return float(np.median(errors)) if len(errors) else float("inf")


@dataclass(frozen=True)
class BumpEvent:
    """What happened to one camera in one set.

    Attributes:
        camera: the camera's index.
        kind: 'named' (the monitor found it departed: no more labels with it),
            're-estimated' (its new pose is installed), 'joined' (a camera new to the rig was
            placed against the others and labels from now on), 'kept' (the installed pose
            explains the detections about as well as a re-estimate: the camera had not moved,
            and labels again with it) or 'refused' (the re-estimate or placement did not pass
            the checks; collection goes on).
        resection: the pose found, for 're-estimated', 'joined' and a refused one that got
            that far.
        reason: why a re-estimate was refused, else ''.
    """

    camera: int
    kind: str
    resection: Resection | None = None
    reason: str = ""


class BumpWatch:
    """Watches a calibrated rig's cameras set by set, and re-estimates the one that moved.

    Args:
        n_cameras: C >= 3 (leave-one-out needs two others to triangulate).
        rig: the drift_* and resection_* settings.
        min_confidence: detections below this are not used (the labels' own threshold).
    """

    def __init__(self, n_cameras: int, rig: RigSettings, min_confidence: float):
        window = rig.drift_window
        self.monitor = DriftMonitor(
            n_cameras, window, max(1, window // 3), rig.drift_ratio, rig.drift_min_error_px,
            rig.drift_patience,
        )  # fmt: skip
        self.rig = rig
        self.min_confidence = min_confidence
        self.suspended: int | None = None  # the camera being re-estimated
        self._placement: CameraPlacement | None = None  # its detections paired, while suspended
        self.bumps = np.zeros(n_cameras, dtype=np.int64)
        self.refused = np.zeros(n_cameras, dtype=np.int64)
        self.dropped_views = np.zeros(n_cameras, dtype=np.int64)
        self.last_errors = np.full(n_cameras, np.nan)

    def set_errors(
        self, cameras: list[Camera], points2d: np.ndarray, confidence: np.ndarray
    ) -> np.ndarray:
        """(C,) each camera's leave-one-out error (pixels) over one set's people, from
        (C, P, J, 2) pixels and (C, P, J) confidences as the labeler stacked them; with four
        cameras or more seeing it, the others' errors are taken without the worst camera; NaN
        where a camera sees no joint two others see."""
        n_cameras = points2d.shape[0]
        weights = np.where(confidence >= self.min_confidence, confidence, 0.0)
        flat, weights = points2d.reshape(n_cameras, -1, 2), weights.reshape(n_cameras, -1)
        errors = leave_one_out_errors(cameras, flat, weights)
        if np.isfinite(errors).sum() >= 4:
            # The others' errors again without the worst camera: a bumped camera takes part
            # in every other camera's leave-one-out triangulation and raises its error too
            # (synthetic: a camera facing the rolled one went from 1.9 to 9.5 px, as high as
            # the rolled one's, and the monitor named neither for 48 sets).
            worst = int(np.nanargmax(errors))
            without, kept = flat.copy(), weights.copy()
            without[worst], kept[worst] = np.nan, 0.0
            others = leave_one_out_errors(cameras, without, kept)
            errors = np.where(np.arange(n_cameras) == worst, errors, others)
        self.last_errors = errors
        return errors

    def judge(
        self, cameras: list[Camera], points2d: np.ndarray, confidence: np.ndarray
    ) -> tuple[int | None, BumpEvent | None]:
        """One set's people, (C, P, J, 2) pixels and (C, P, J) confidences: the camera to
        leave out of its labels (named by the monitor, or departed in this set alone) and the
        'named' event, each or both None."""
        errors = self.set_errors(cameras, points2d, confidence)
        event = self.observe(errors)
        if event is not None:
            return event.camera, event
        return self.departed_in_set(errors), None

    def departed_in_set(self, errors_px: np.ndarray) -> int | None:
        """The one camera whose error in this set alone is over the monitor's threshold
        (``drift_min_error_px`` and ``drift_ratio`` times the others' median), or None."""
        if not self.rig.drop_departed_views:
            return None
        finite = np.isfinite(errors_px)
        if finite.sum() < 3:
            return None
        worst = int(np.nanargmax(errors_px))
        others = np.delete(errors_px, worst)
        limit = max(self.rig.drift_min_error_px, self.rig.drift_ratio * np.nanmedian(others))
        if errors_px[worst] <= limit:
            return None
        self.dropped_views[worst] += 1
        return worst

    def observe(self, errors_px: np.ndarray) -> BumpEvent | None:
        """Feed one set's (C,) errors to the monitor; 'named' when it names a camera, which is
        then suspended: the caller leaves its views out from now on."""
        named = self.monitor.update(errors_px)
        if named is None:
            return None
        self.suspended = named
        self._placement = CameraPlacement(named, self.rig, self.min_confidence)
        return BumpEvent(named, "named")

    def collect(self, points3d: np.ndarray, points2d: np.ndarray, confidence: np.ndarray):
        """One pairing of the suspended camera's detections (J, 2), (J,) with the world joints
        (J, 3) the other cameras triangulated (NaN where not)."""
        if self._placement is not None:
            self._placement.collect(points3d, points2d, confidence)

    def try_resection(self, camera: Camera) -> BumpEvent | None:
        """Re-estimate the suspended ``camera`` (as installed) once enough sets are paired:
        're-estimated' (it is no longer suspended; install ``event.resection.camera``),
        'refused' (collection goes on) or None (not yet)."""
        index, placement = self.suspended, self._placement
        if index is None or placement is None or not placement.due:
            return None
        pairs = placement.pairs()  # the installed pose is judged on them too
        found, reason = placement.attempt(camera, pairs)
        if reason:
            self.refused[index] += 1
            return BumpEvent(index, "refused", found, reason)
        assert found is not None
        # Both poses over every paired detection: on the new pose's own inliers the installed
        # one looked 1.6x worse after a false alarm (13.0 against 8.3 px), on all of them
        # 1.3x (16.3 against 12.4), with as many detections within 20 px under each (64 %).
        world, pixels, weights = pairs
        usable = np.isfinite(world).all(-1) & np.isfinite(pixels).all(-1) & (weights > 0)
        installed_px = _median_error_px(camera, world, pixels, usable)
        new_px = _median_error_px(found.camera, world, pixels, usable)
        if installed_px <= _MOVED_RATIO * new_px:
            # Noisy detections can make a camera look departed (a 3-camera rig's leave-one-out
            # triangulates from two): a "re-estimate" then fits the same noise no better, and
            # installing it would move a camera that never moved.
            self._watch_again()
            reason = (f"its installed pose explains the same detections about as well (median "
                      f"{installed_px:.1f} px against {new_px:.1f} px)")  # fmt: skip
            return BumpEvent(index, "kept", found, reason)
        self.bumps[index] += 1
        self._watch_again()
        return BumpEvent(index, "re-estimated", found)

    def _watch_again(self) -> None:
        """The suspended camera is settled: every camera's window starts over (the others'
        errors were made while it was judged departed)."""
        self.suspended, self._placement = None, None
        for other in range(self.monitor.n_cameras):
            self.monitor.reset(other)

    def add_camera(self) -> int:
        """Watch one more camera (one that joined the rig); returns its index."""
        index = self.monitor.add_camera()
        self.bumps, self.refused = np.append(self.bumps, 0), np.append(self.refused, 0)
        self.dropped_views = np.append(self.dropped_views, 0)
        self.last_errors = np.append(self.last_errors, np.nan)
        return index

    def values(self, names: list[str]) -> dict[str, object]:
        """Diagnostics: the watch's state, per camera its window's error, bumps re-estimated,
        re-estimates refused and single-set views left out."""
        state = self.monitor.state
        if self.suspended is None:
            status = "watching"
        else:
            placement = self._placement
            assert placement is not None  # made with suspended
            status = (f"re-estimating {names[self.suspended]} "
                      f"({placement.paired}/{placement.needed} sets)")  # fmt: skip
        values: dict[str, object] = {"drift/state": status}
        for index, name in enumerate(names):
            median = state.window_median_px[index]
            if np.isfinite(median):
                values[f"drift/error_px/{name}"] = round(float(median), 2)
            values[f"bumps/{name}"] = int(self.bumps[index])
            values[f"resections_refused/{name}"] = int(self.refused[index])
            values[f"views_left_out/{name}"] = int(self.dropped_views[index])
        return values
