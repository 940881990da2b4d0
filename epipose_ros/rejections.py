"""Counting a node's rejected input by cause, with one throttled warning per cause.

A camera that sends a broken message at 30 Hz must not fill the log with 30 lines a second,
and a second cause must not be hidden behind the first: each cause is warned about the first
time it occurs and then at most once per ``period_s`` (with the count since), and every
rejected message is counted, for ``rejected_<cause>`` in the node's /diagnostics.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from sensor_msgs.msg import CameraInfo, PointCloud2

from epipose_core.cameras.camera import Camera

from . import conversions

__all__ = ["RejectionLog"]


class RejectionLog:
    """Counts rejections by cause and warns through ``logger`` (an rclpy logger).

    Thread-safe: subscription callbacks and worker threads may reject at the same time.
    """

    def __init__(self, logger, period_s: float = 10.0):
        self._logger = logger
        self._period_s = period_s
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._last_warning: dict[str, tuple[float, int]] = {}  # cause -> (time, count then)
        # camera -> (the intrinsics fields of its last good camera_info, their Camera): drivers
        # send the same camera_info with every image, and checking its distortion each time
        # cost the inference node's executor thread 8 % of its time
        self._cameras: dict[str, tuple[tuple, Camera]] = {}

    def reject(self, cause: str, text: str) -> None:
        """Count one rejected message of ``cause``; ``text`` says which and why."""
        now = time.monotonic()
        with self._lock:
            count = self._counts.get(cause, 0) + 1
            self._counts[cause] = count
            last = self._last_warning.get(cause)
            if last is not None and now - last[0] < self._period_s:
                return
            self._last_warning[cause] = (now, count)
        since = "" if last is None else f" ({count - last[1]} since the last warning)"
        self._logger.warning(f"rejected ({cause}, {count} so far{since}): {text}")

    def camera_info(self, camera: str, message: CameraInfo) -> Camera | None:
        """The Camera of a camera_info, or None when it is refused (counted and warned; the
        caller keeps its last good one)."""
        try:
            conversions.message_stamp_ns(message.header)
            fields = conversions.camera_info_fields(message)
            known = self._cameras.get(camera)
            if known is not None and known[0] == fields:
                return known[1]
            result = conversions.camera_info_to_camera(message, camera)
            self._cameras[camera] = (fields, result)
            return result
        except conversions.MessageError as error:
            self.reject(
                error.cause, f"{camera}/camera_info ignored (the last good one is kept): {error}"
            )
            return None

    def read_pose(
        self,
        topic: str,
        message: PointCloud2,
        read: Callable[[PointCloud2], conversions.PoseReading] = conversions.read_pose2d,
        check: Callable[[conversions.PoseReading], None] | None = None,
    ) -> tuple[int, conversions.PoseReading] | None:
        """(stamp in ns, the cloud read by ``read``) of a pose cloud that passes ``check``
        (which raises MessageError), or None when it is refused; non-finite keypoints are
        counted and warned about, and the message is kept with them missing."""
        try:
            stamp_ns = conversions.message_stamp_ns(message.header)
            reading = read(message)
            if check is not None:
                check(reading)
        except conversions.MessageError as error:
            self.reject(error.cause, f"{topic} ignored: {error}")
            return None
        if reading.non_finite:
            self.reject(
                "non_finite_keypoints",
                f"{topic}: {reading.non_finite} keypoint(s) with a non-finite value and a "
                "confidence above 0; taken as missing",
            )
        return stamp_ns, reading

    @property
    def counts(self) -> dict[str, int]:
        """Cause -> messages rejected for it."""
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        """Messages rejected, all causes."""
        with self._lock:
            return sum(self._counts.values())

    def diagnostic_values(self) -> dict[str, int]:
        """``rejected_<cause>`` for each cause seen."""
        return {f"rejected_{cause}": count for cause, count in sorted(self.counts.items())}
