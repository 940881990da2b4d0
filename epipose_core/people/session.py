"""The rig's stream of poses without ROS: synchronisation by corrected stamps, every camera's
tracks for self-calibration, the calibration with its retry policy and quality report, and the
backlog of sets that wait for it.

The calibration node feeds it each pose2d and publishes what comes out; it holds the node's
lock around every call but ``calibrate`` (which its worker thread runs on a snapshot of the
tracks). The self-calibration itself and the labels are ``people.labels``'.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from ..cameras.camera import Camera
from .everyone import PeopleCalibration, calibrate_people
from .one_person import LabelingOptions
from .sync import ApproximateTimeSync, SyncedSet
from .tracks import TrackHistory

__all__ = ["STAMP_REJECTIONS", "RigSession", "calibration_quality"]

# What the synchroniser's refusals of a stamp mean, for the node's warning.
STAMP_REJECTIONS = {
    "implausible": "is far ahead of the other cameras' newest stamps (max_stamp_lead_ms): "
    "refused, not taken as the rig's time",
    "out_of_order": "is not newer than this camera's previous pose2d",
}
# Offsets this close to those the sets were made with leave every frame in its set.
_RESYNC_NS = 1_000_000


class RigSession:
    """Synchronised sets, tracks and a backlog for one rig.

    Args:
        cameras: the camera names, camera 0 first.
        options: the labelling options (``min_frames``, ``max_frames``, ``min_cameras``).
        sync_settings: ``ApproximateTimeSync``'s keyword arguments.
        backlog: sets kept until the calibration is done.
        known_offsets_s: (C,) the cameras' clock offsets when they are known, else None.
        max_offset_s: estimated offsets are searched within +-this.
    """

    def __init__(
        self,
        cameras: list[str],
        options: LabelingOptions,
        sync_settings: dict,
        backlog: int,
        known_offsets_s: np.ndarray | None = None,
        max_offset_s: float = 0.2,
    ):
        self.cameras = list(cameras)
        self.known_offsets_s = known_offsets_s
        self.max_offset_s = max_offset_s
        self.auto_calibrate = True  # False once the retries are spent
        self.options = options
        self._sync_settings = dict(sync_settings)
        self.sync = ApproximateTimeSync(self.cameras, **self._sync_settings)
        # what the synchroniser subtracts from each camera's stamps (camera 0's clock)
        self.offsets_ns = np.zeros(len(self.cameras), dtype=np.int64)
        if known_offsets_s is not None:
            self.offsets_ns = np.round(np.asarray(known_offsets_s) * 1e9).astype(np.int64)
        self.history = TrackHistory(len(self.cameras), options.max_frames)
        self.min_frames = options.min_frames
        self.backlog: deque = deque(maxlen=max(backlog, 1))

    def add_pose(self, camera: str, item: tuple) -> tuple[list[SyncedSet], str | None]:
        """One camera's pose2d: the sets it completes, and the synchroniser's refusal of its
        stamp ('implausible' or 'out_of_order', see ``STAMP_REJECTIONS``) or None.

        Args:
            item: (stamp_ns, (P, K, 2) points, (P, K) confidences, (P,) track ids, frame_id),
                the stamp in that camera's clock; the sets carry the item as it is.
        """
        index = self.cameras.index(camera)
        stamp_ns, points, confidence, ids = item[:4]
        sets = self.sync.add(camera, stamp_ns - int(self.offsets_ns[index]), item)
        rejection = self.sync.last_rejection
        if rejection in STAMP_REJECTIONS:
            return sets, rejection
        last = self.history.last_stamp(index)
        if last is None or stamp_ns > last:
            self.history.add(index, stamp_ns, points, confidence, ids)
        return sets, None

    def frames_collected(self) -> int:
        """Frames with people of the camera ranked ``min_cameras`` by that count."""
        seen = sorted(self.history.frames_with_people(c) for c in range(len(self.cameras)))
        return seen[-self.options.min_cameras]

    def ready(self) -> bool:
        """Whether ``min_cameras`` cameras have each seen people in ``min_frames`` frames."""
        return self.frames_collected() >= self.min_frames

    def hold(self, synced: SyncedSet) -> bool:
        """Keep a set until the calibration is done; True when the oldest had to go for it."""
        full = len(self.backlog) == self.backlog.maxlen
        self.backlog.append(synced)
        return full

    def next_held(self) -> SyncedSet | None:
        """The oldest set held, taken out, or None."""
        return self.backlog.popleft() if self.backlog else None

    def flush(self) -> list[SyncedSet]:
        """The sets the synchroniser still holds (the input has ended)."""
        return list(self.sync.flush())

    def resynchronise(self, offsets_ns: np.ndarray) -> None:
        """Use new clock offsets from now on: the backlog's sets, and what the synchroniser
        still holds, are synchronised again with them."""
        if np.abs(offsets_ns - self.offsets_ns).max() < _RESYNC_NS:
            return
        held = list(self.backlog) + self.sync.flush()
        messages = sorted(
            (item[0] - int(offsets_ns[self.cameras.index(camera)]), camera, item)
            for synced in held
            for camera, (_, item) in synced.members.items()
        )
        self.offsets_ns = np.asarray(offsets_ns, dtype=np.int64)
        self.sync = ApproximateTimeSync(self.cameras, **self._sync_settings)
        self.backlog.clear()
        for corrected, camera, item in messages:
            self.backlog.extend(self.sync.add(camera, corrected, item))

    def calibrate(self, intrinsics: list[Camera], history: TrackHistory) -> PeopleCalibration:
        """Self-calibrate from a snapshot of the tracks (``calibrate_people``; raises what it
        raises)."""
        return calibrate_people(
            history, intrinsics, self.options, self.known_offsets_s, self.max_offset_s
        )

    def failed(self, frames: int) -> bool:
        """After a failed calibration from ``frames``: try again with twice the data, as long
        as the history can hold it; False when no automatic retry is left."""
        retry_at = 2 * max(frames, 1)
        if retry_at <= self.options.max_frames:
            self.min_frames = retry_at
            return True
        self.auto_calibrate = False
        return False


def calibration_quality(found: PeopleCalibration, seconds: float, known_offsets: bool) -> dict:
    """The figures a calibration is judged by, plain values: frames, people, seconds,
    reprojection and inliers per camera, scale, the clock offsets and what became of them."""
    result, offsets = found.result, found.offsets.offsets_s
    quality = {
        "frames": found.frames,
        "people": len(found.people.tracks),
        "seconds": round(seconds, 2),
        "reprojection_px": [round(float(v), 2) for v in result.reprojection_error_px],
        "inlier_fraction": [round(float(v), 3) for v in result.inlier_fraction],
        "scale": result.scale,
        "time_offsets_ms": [round(1e3 * float(v), 2) for v in offsets],
        "time_offsets": "known" if known_offsets else "estimated",
    }
    if found.ignored_offsets_s is not None:
        ignored = [round(1e3 * float(v), 2) for v in found.ignored_offsets_s]
        quality["time_offsets_ignored_ms"] = ignored
        quality["time_offsets"] = (
            f"estimated; {ignored} ms lie below half a frame "
            f"({1e3 * found.min_offset_s:.1f} ms) and were counted as none"
        )
    if found.rejected_offsets_s is not None:
        rejected = [round(1e3 * float(v), 2) for v in found.rejected_offsets_s]
        quality["time_offsets_rejected_ms"] = rejected
        quality["time_offsets"] = (
            f"estimated {rejected} ms, not used: the rig did not calibrate with them"
        )
    return quality
