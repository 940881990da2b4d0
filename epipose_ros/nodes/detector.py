"""Detector node: each camera's images in, its 2D human pose out as ``<cam>/pose2d``.

Subscribes to ``<cam>/image_raw`` (or ``<cam>/image_raw/compressed``) and ``<cam>/camera_info``
for every camera in the ``cameras`` parameter, images with sensor-data QoS and a small depth
(``image_queue_depth``). Each camera's images go into a bounded drop-oldest queue of its own
(``queue_size``) that one worker thread serves round robin through the chosen backend
(:mod:`epipose_core.detectors`), so a slow model drops stale frames instead of backing up DDS and
a fast camera cannot evict the others' frames; drops are counted per camera on /diagnostics.
Every processed image gives one pose2d message with the image's header, also when nobody is
seen (then with height 0), so that downstream nodes can tell "no person" from "no data"; each
row's ``id`` field is that person's track id in this camera (``ground_truth``: the truth's
person id).
A camera whose stamps jump back in time by more than a quarter of a second (a looped or
replayed bag, ``epipose pipeline``'s inference pass) gets a fresh detector: a video backend's
tracks and regions of interest belong to the frames before, and BlazePose followed from the end
of a recording reads its start otherwise than it did the first time. Logged once per camera,
counted as ``restarts`` on /diagnostics.
Malformed input is refused where it arrives (a compressed image by its header, before it is
decoded) and counted as ``rejected_<cause>``, with one warning per cause (then at most every
10 s).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from functools import partial

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, PointCloud2

from epipose_core.cameras.camera import Camera
from epipose_core.detectors.backends import (
    PoseDetector,
    backend_named,
    make_detector,
)
from epipose_core.detectors.settings import DetectorNodeSettings

from .. import conversions
from ..diagnostics import publish_status
from ..parameters import (
    declare_config,
    declare_device,
    declare_diagnostics_period,
    declare_image_input,
)
from ..rejections import RejectionLog
from ..spin import spin_node
from ..topic_qos import LATCHED_QOS, RESULT_QOS, SENSOR_QOS
from ..work_queue import FairQueues

__all__ = ["DetectorNode", "main"]

_TRUTH_WAIT_S = 0.5
_TRUTH_KEPT = 600
_JUMP_BACK_NS = 250_000_000  # a few frames out of order are not a restart
# A camera's first images may come before its camera_info (two topics, no order between them):
# only this many without one are worth a warning.
_IMAGES_BEFORE_INFO_WARNING = 30


class DetectorNode(Node):
    """Detects every camera's people in its images and publishes their 2D poses."""

    def __init__(self, **node_options):
        super().__init__("detector", **node_options)
        self.settings = declare_config(self, DetectorNodeSettings)
        self.cameras, self.backend = list(self.settings.cameras), self.settings.backend
        self._backend = backend_named(self.backend)
        images = declare_image_input(self)
        self._max_pixels = images.max_pixels
        self.device = declare_device(
            self, "torch: 'cpu' or 'cuda[:N]'", check_now=self._backend.needs_checkpoint
        )
        diagnostics_period = declare_diagnostics_period(self)

        self._queue: FairQueues = FairQueues(self.cameras, self.settings.queue_size)
        self._rejections = RejectionLog(self.get_logger())
        self._rejected_images = dict.fromkeys(self.cameras, 0)
        self._camera_info: dict[str, CameraInfo] = {}
        self._detectors: dict[str, PoseDetector] = {}
        self._last_stamp_ns: dict[str, int] = {}
        self._restarts = dict.fromkeys(self.cameras, 0)
        self._truth: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._arrivals = threading.Condition()
        self._reference_poses: list[tuple[np.ndarray, np.ndarray]] | None = None
        self._reference_by_frame: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
        self._published = dict.fromkeys(self.cameras, 0)
        self._images_without_info = dict.fromkeys(self.cameras, 0)
        self._errors = 0
        self._processing_s = 0.0
        self._pose_publishers = {}
        for camera in self.cameras:
            self.create_subscription(
                images.message_type,
                f"{camera}/{images.topic_suffix}",
                partial(self._on_image, camera),
                images.qos,
            )
            self.create_subscription(
                CameraInfo,
                f"{camera}/camera_info",
                partial(self._on_camera_info, camera),
                SENSOR_QOS,
            )
            self._pose_publishers[camera] = self.create_publisher(
                PointCloud2, f"{camera}/pose2d", RESULT_QOS
            )
        if self._backend.needs_truth:
            self.create_subscription(
                PointCloud2, "epipose/ground_truth", self._on_truth, RESULT_QOS
            )
            self.create_subscription(
                PoseArray, "epipose/reference_extrinsics", self._on_reference, LATCHED_QOS
            )
            self.create_subscription(
                conversions.tf_message_class(),
                "epipose/reference_tf",
                self._on_reference_tf,
                LATCHED_QOS,
            )
        self._diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(diagnostics_period, self._publish_diagnostics)
        self._worker = threading.Thread(target=self._work, name="detector", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"detecting with '{self.backend}' on {len(self.cameras)} cameras "
            f"({images.topic_suffix})"
        )

    # ------------------------------------------------------------ callbacks

    def _on_image(self, camera: str, message) -> None:
        """Checks what it can without decoding, then queues the image for the worker."""
        try:
            conversions.message_stamp_ns(message.header)
            conversions.check_image_message(
                message, self._camera_info.get(camera), self._max_pixels
            )
        except conversions.MessageError as error:
            self._reject_image(camera, error)
            return
        self._queue.put(camera, message)

    def _reject_image(self, camera: str, error: conversions.MessageError) -> None:
        self._rejected_images[camera] += 1
        self._rejections.reject(error.cause, f"{camera} image ignored: {error}")

    def _on_truth(self, message: PointCloud2) -> None:
        read = self._rejections.read_pose(
            "epipose/ground_truth",
            message,
            conversions.read_pose3d,
            lambda truth: conversions.check_keypoint_count(truth.points, exactly=True),
        )
        if read is None:
            return
        stamp_ns, truth = read
        with self._arrivals:
            self._truth[stamp_ns] = truth.points, truth.ids  # every person, with their id
            while len(self._truth) > _TRUTH_KEPT:
                self._truth.popitem(last=False)
            self._arrivals.notify_all()

    def _on_camera_info(self, camera: str, message: CameraInfo) -> None:
        if self._rejections.camera_info(camera, message) is None:
            return
        with self._arrivals:
            self._camera_info[camera] = message
            self._arrivals.notify_all()

    def _on_reference(self, message: PoseArray) -> None:
        try:
            poses = conversions.pose_array_to_extrinsics(message)
        except conversions.MessageError as error:
            self._rejections.reject(
                error.cause,
                f"epipose/reference_extrinsics ignored (the last good ones are kept): {error}",
            )
            return
        with self._arrivals:
            self._reference_poses = poses
            self._arrivals.notify_all()

    def _on_reference_tf(self, message) -> None:
        try:
            poses = conversions.tf_to_extrinsics(message)
        except conversions.MessageError as error:
            self._rejections.reject(
                error.cause, f"epipose/reference_tf ignored (the last good one is kept): {error}"
            )
            return
        with self._arrivals:
            self._reference_by_frame = poses
            self._arrivals.notify_all()

    # ------------------------------------------------------------ worker

    def _work(self) -> None:
        while not self._queue.closed:
            item = self._queue.get(timeout=0.2)
            if item is None:
                continue
            camera, message = item
            started = time.perf_counter()
            try:
                self._detect(camera, message)
            except conversions.MessageError as error:  # found only once decoded
                self._reject_image(camera, error)
            except Exception as error:  # a bad frame must not stop the node
                self._errors += 1
                self.get_logger().warning(
                    f"{camera}: frame skipped: {type(error).__name__}: {error}",
                    throttle_duration_sec=2,
                )
            self._processing_s += time.perf_counter() - started

    def _detect(self, camera: str, message) -> None:
        info = self._camera_info.get(camera)
        if info is None:
            self._images_without_info[camera] += 1
            if self._images_without_info[camera] == _IMAGES_BEFORE_INFO_WARNING:
                self.get_logger().warning(
                    f"{camera}: {_IMAGES_BEFORE_INFO_WARNING} images and no {camera}/camera_info "
                    "yet: their size is not checked against it (is the camera driver "
                    "publishing camera_info?)"
                )
        pixels = conversions.image_message_to_array(message, info, self._max_pixels)
        stamp_ns = conversions.stamp_to_ns(message.header.stamp)
        self._restart_after_a_jump_back(camera, stamp_ns)
        detector = self._detector(camera, info)
        truth, truth_ids = self._truth_at(stamp_ns) if self._backend.needs_truth else (None, None)
        found = detector.detect(pixels, stamp_ns, truth, truth_ids)
        self._pose_publishers[camera].publish(
            conversions.pose2d_to_cloud(
                found.points, found.confidence, message.header, ids=found.ids
            )
        )
        self._published[camera] += 1

    def _restart_after_a_jump_back(self, camera: str, stamp_ns: int) -> None:
        """Drop the camera's detector (its tracks) when its stamps jumped back in time."""
        last = self._last_stamp_ns.get(camera)
        self._last_stamp_ns[camera] = stamp_ns
        if last is None or last - stamp_ns <= _JUMP_BACK_NS or camera not in self._detectors:
            return
        self._detectors.pop(camera).close()
        self._restarts[camera] += 1
        if self._restarts[camera] == 1:  # once per camera; the count is in diagnostics
            self.get_logger().info(
                f"{camera}: time jumped back {(last - stamp_ns) / 1e9:.2f} s (a replayed bag?): "
                "its detector starts afresh"
            )

    def _detector(self, camera: str, info: CameraInfo | None) -> PoseDetector:
        if camera not in self._detectors:
            true_camera = self._true_camera(camera) if self._backend.needs_truth else None
            index = self.cameras.index(camera)
            settings = self.settings.for_camera(index, true_camera, self.device)
            self._detectors[camera] = make_detector(self.backend, settings)
        return self._detectors[camera]

    def _true_camera(self, camera: str) -> Camera:
        """The camera with its true pose: camera_info and the reference rig, by the camera's
        frame in epipose/reference_tf, else by its index in epipose/reference_extrinsics."""
        with self._arrivals:  # topics arrive in any order: give the others a moment
            # The named rig is waited for even when the PoseArray came first: a bag has both,
            # and the PoseArray taken by index would project through another camera's pose.
            self._arrivals.wait_for(
                lambda: camera in self._camera_info and self._reference_by_frame is not None,
                _TRUTH_WAIT_S,
            )
            info = self._camera_info.get(camera)
            # Read under the lock: the callbacks replace them from another thread.
            by_frame, poses = self._reference_by_frame, self._reference_poses
        if info is None or (by_frame is None and poses is None):
            raise ValueError(
                f"the {self.backend} backend needs camera_info and the reference rig "
                "(epipose/reference_tf or epipose/reference_extrinsics)"
            )
        frame = conversions.camera_frame(camera, info)
        if by_frame is not None:
            if frame not in by_frame:
                raise ValueError(
                    f"epipose/reference_tf has no frame {frame!r} for {camera}; it has "
                    f"{sorted(by_frame)}"
                )
            R, t = by_frame[frame]
        else:
            assert poses is not None  # checked with by_frame above
            index = self.cameras.index(camera)
            if index >= len(poses):
                raise ValueError(
                    f"epipose/reference_extrinsics has {len(poses)} poses, "
                    f"none for camera {index} ({camera})"
                )
            self.get_logger().warning(
                "the reference rig came without names (no epipose/reference_tf): its poses are "
                "taken in the order of parameter 'cameras'",
                once=True,
            )
            R, t = poses[index]
        intrinsics = conversions.camera_info_to_camera(info, camera)
        return Camera(intrinsics.K, intrinsics.dist, R, t, info.width, info.height)

    def _truth_at(self, stamp_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """The ground truth with this stamp, (P, 17, 3) joints and (P,) person ids, waiting
        briefly: topics arrive in any order."""
        with self._arrivals:
            self._arrivals.wait_for(lambda: stamp_ns in self._truth, _TRUTH_WAIT_S)
            if stamp_ns not in self._truth:
                raise ValueError(f"no ground truth with stamp {stamp_ns} ns")
            return self._truth[stamp_ns]

    # ------------------------------------------------------------ status

    def _publish_diagnostics(self) -> None:
        published = sum(self._published.values())
        dropped = self._queue.total_dropped
        per_camera = {
            f"{what}/{camera}": counts[camera]
            for camera in self.cameras
            for what, counts in (
                ("received", self._queue.accepted),
                ("published", self._published),
                ("dropped_oldest", self._queue.dropped),
                ("rejected", self._rejected_images),
                ("restarts", self._restarts),
            )
        }
        values = {
            "backend": self.backend,
            "handled": self.stats()["handled"],
            "published": published,
            "dropped_oldest": dropped,
            "errors": self._errors,
            "rejected_images": sum(self._rejected_images.values()),
            "mean_ms_per_frame": round(1000 * self._processing_s / max(published, 1), 2),
            **self._rejections.diagnostic_values(),
            **per_camera,
        }
        message = f"{published} poses, {dropped} frames dropped"
        name = "epipose/detector"
        publish_status(self, self._diagnostics, name, message, values, warn=dropped > 0)

    def stats(self) -> dict[str, int]:
        """Images published, dropped, failed, refused, and all images received ("handled"
        once the worker is idle)."""
        published = sum(self._published.values())
        dropped = self._queue.total_dropped
        rejected = sum(self._rejected_images.values())
        return {
            "published": published,
            "dropped": dropped,
            "errors": self._errors,
            "rejected": rejected,
            "handled": published + dropped + self._errors + rejected - len(self._queue),
        }

    def destroy_node(self) -> None:
        """Stop the worker (5 s at most), free the detectors, then destroy the node."""
        self._queue.close()
        self._worker.join(timeout=5)
        for detector in self._detectors.values():
            detector.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    """``ros2 run epipose_ros detector_node``."""
    spin_node(DetectorNode, args)


if __name__ == "__main__":
    main()
