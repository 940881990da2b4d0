"""Calibration-triangulation node: synchronised 2D poses in, extrinsics and 3D pseudo-labels out.

1. Synchronises the cameras' ``<cam>/pose2d`` by stamp (``epipose_core.sync``); a camera that
   stops only shrinks the sets.
2. Until it is calibrated, keeps varied single-person frames; with ``min_frames`` of them it
   self-calibrates in a worker thread (``epipose_core.labeling``), publishes
   ``epipose/extrinsics`` (PoseArray, transient local, ``poses[i]`` = camera i of ``cameras``
   in camera 0's optical frame, whose name is ``header.frame_id``), the same poses by name on
   ``/tf_static`` (tf2_msgs/TFMessage, latched: ``rig_frame`` -> each camera's optical frame,
   camera_info's ``frame_id`` or ``<cam>_optical_frame``) and writes ``calibration_file``.
   ``epipose/recalibrate`` (std_srvs/Trigger) calibrates again from what it has;
   ``epipose/flush`` (Trigger) says the input has ended and emits the sets the synchroniser
   still holds; ``extrinsics_file`` skips self-calibration.
3. Triangulates every synchronised set, gates it by reprojection error and publishes
   ``<cam>/pose3d_label`` in each camera's optical frame; sets that arrived before the
   calibration are labelled from a bounded backlog once it is done.
"""

from __future__ import annotations

import threading
import time
from collections import deque

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, PointCloud2
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from epipose_core.calibration_io import calibration_units, load_calibration, save_calibration
from epipose_core.camera import Camera
from epipose_core.labeling import (
    CALIBRATION_COLUMNS,
    N_H36M,
    TRIANGULATION_METHODS,
    CorrespondenceBuffer,
    LabelingOptions,
    calibrate_from_buffer,
    label_frame,
    single_person_frame,
)
from epipose_core.sync import ApproximateTimeSync

from . import conversions
from .parameters import declare, declare_choice, declare_diagnostics_period
from .qos import LATCHED_QOS, RESULT_QOS, SENSOR_QOS
from .rejections import RejectionLog
from .spin import spin_node

__all__ = ["CalibrationNode", "main"]

# Spreads a backlog's labels out a little, so that subscribers' queues are not overrun.
_BACKLOG_PAUSE_S = 0.002


_STAMP_REJECTIONS = {
    "implausible": "is far ahead of the other cameras' newest stamps (max_stamp_lead_ms): "
    "refused, not taken as the rig's time",
    "out_of_order": "is not newer than this camera's previous pose2d",
}


def _same_intrinsics(first: CameraInfo, second: CameraInfo) -> bool:
    """Whether ``second`` says what the accepted ``first`` said (a camera repeats its
    camera_info with every frame: checked again only when it changes)."""
    return (
        first.width == second.width
        and first.height == second.height
        and first.distortion_model == second.distortion_model
        and list(first.k) == list(second.k)
        and list(first.d) == list(second.d)
        and second.header.stamp.nanosec < 1_000_000_000
    )


class CalibrationNode(Node):
    DEFAULT_BACKLOG = 3000

    def __init__(self, **node_options):
        super().__init__("calibration", **node_options)
        self.cameras = declare(self, "cameras", [], "camera names, camera 0 defines the frame")
        if len(self.cameras) < 2:
            raise ValueError(f"parameter 'cameras' needs at least 2 cameras, got {self.cameras}")
        self.rig_frame = declare(
            self,
            "rig_frame",
            "epipose_rig",
            "the TF frame of the rig on /tf_static: camera 0's optical frame under this name, the "
            "parent of every camera's optical frame",
        )
        if not self.rig_frame:
            raise ValueError("parameter 'rig_frame' is empty: name the rig's TF frame")
        defaults = LabelingOptions()
        self.options = LabelingOptions(
            min_frames=declare(
                self,
                "min_frames",
                defaults.min_frames,
                "varied frames before self-calibration",
                minimum=1,
            ),
            max_frames=declare(
                self, "max_frames", defaults.max_frames, "frames kept for calibration", minimum=1
            ),
            min_motion_px=declare(
                self,
                "min_motion_px",
                defaults.min_motion_px,
                "motion that makes a frame new",
                minimum=0.0,
            ),
            min_cameras=declare(
                self, "min_cameras", defaults.min_cameras, "views a label needs", minimum=2
            ),
            max_reprojection_px=declare(
                self,
                "max_reprojection_px",
                defaults.max_reprojection_px,
                "reprojection gate of a label",
                minimum=0.0,
            ),
            person_height=declare(
                self,
                "person_height",
                defaults.person_height,
                "stature (m) that sets the metric scale; 0: none",
                minimum=0.0,
            ),
            columns=declare_choice(
                self,
                "calibration_keypoints",
                defaults.columns,
                CALIBRATION_COLUMNS,
                "keypoints that calibrate: 'auto' (the detector's own after the H36M joints, when "
                "it has them), 'h36m' or 'all'",
            ),
            min_confidence=declare(
                self,
                "min_confidence",
                defaults.min_confidence,
                "keypoints below are ignored",
                minimum=0.0,
                maximum=1.0,
            ),
            triangulation=declare_choice(
                self,
                "triangulation",
                defaults.triangulation,
                TRIANGULATION_METHODS,
                "labels: 'robust' (drops disagreeing views), 'dlt', 'median' or 'polynomial'",
            ),
        )
        slop_ms = declare(self, "slop_ms", 15.0, "stamps within this are one frame", minimum=0.1)
        timeout_ms = declare(
            self, "partial_timeout_ms", 100.0, "wait before a set without all cameras", minimum=0.0
        )
        stopped_ms = declare(
            self,
            "camera_stopped_ms",
            100.0,
            "a camera silent this long (stamp time) is not waited for",
            minimum=1.0,
        )
        self.calibration_file = declare(self, "calibration_file", "", "write the result here")
        extrinsics_file = declare(self, "extrinsics_file", "", "known calibration: no self-cal")
        self.publish_markers = declare(self, "publish_markers", True, "epipose/skeleton markers")
        backlog = declare(
            self,
            "backlog",
            self.DEFAULT_BACKLOG,
            "sets kept for labelling after calibration",
            minimum=0,
        )
        lead_ms = declare(
            self,
            "max_stamp_lead_ms",
            5000.0,
            "a pose2d stamped this far ahead of the other cameras is refused as implausible; "
            "0: any stamp",
            minimum=0.0,
        )
        diagnostics_period = declare_diagnostics_period(self)

        n = len(self.cameras)
        self._sync = ApproximateTimeSync(
            self.cameras,
            int(slop_ms * 1e6),
            min_sources=self.options.min_cameras,
            max_buffer=32,
            timeout_ns=int(max(timeout_ms, slop_ms) * 1e6),
            stopped_after_ns=int(stopped_ms * 1e6),
            max_lead_ns=int(max(lead_ms, timeout_ms, slop_ms) * 1e6) if lead_ms > 0 else None,
        )
        self._buffer = CorrespondenceBuffer(n, self.options)
        self._backlog: deque = deque(maxlen=max(backlog, 1))
        self._lock = threading.RLock()
        self._camera_info: dict[str, CameraInfo] = {}
        self._rejections = RejectionLog(self.get_logger())
        self._keypoints: tuple[int, str] | None = None  # (per person, first camera) of the rig
        self._calibrated: list[Camera] | None = None
        self._calibrating = False
        self._auto_calibrate = True
        self._worker: threading.Thread | None = None
        self.counts = dict.fromkeys(
            (
                "poses",
                "bad_messages",
                "sets",
                "partial_sets",
                "multi_person",
                "labels",
                "rejected",
                "label_messages",
                "calibrations",
                "failed_calibrations",
                "backlog_dropped",
                "errors",
            ),
            0,
        )
        self.quality: dict[str, object] = {}

        for camera in self.cameras:
            self.create_subscription(
                PointCloud2,
                f"{camera}/pose2d",
                lambda message, camera=camera: self._on_pose2d(camera, message),
                RESULT_QOS,
            )
            self.create_subscription(
                CameraInfo,
                f"{camera}/camera_info",
                lambda message, camera=camera: self._on_camera_info(camera, message),
                SENSOR_QOS,
            )
        self._label_publishers = {
            camera: self.create_publisher(PointCloud2, f"{camera}/pose3d_label", RESULT_QOS)
            for camera in self.cameras
        }
        self._extrinsics = self.create_publisher(PoseArray, "epipose/extrinsics", LATCHED_QOS)
        self._tf_static = self._tf_static_publisher()
        self._markers = self.create_publisher(MarkerArray, "epipose/skeleton", 10)
        self._diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_service(Trigger, "epipose/recalibrate", self._on_recalibrate)
        self.create_service(Trigger, "epipose/flush", self._on_flush)
        self.create_timer(diagnostics_period, self._publish_diagnostics)
        if extrinsics_file:
            self._use_known(extrinsics_file)

    # ------------------------------------------------------------ input

    def _on_pose2d(self, camera: str, message: PointCloud2) -> None:
        read = self._rejections.read_pose(
            f"{camera}/pose2d", message, check=lambda pose: self._check_keypoints(camera, pose)
        )
        if read is None:
            self.counts["bad_messages"] += 1
            return
        stamp_ns, reading = read
        self.counts["poses"] += 1
        item = (reading.points, reading.confidence, message.header.frame_id)
        try:
            sets = self._sync.add(camera, stamp_ns, item)
            rejection = self._sync.last_rejection
            if rejection in _STAMP_REJECTIONS:
                self._rejections.reject(
                    f"{rejection}_stamp",
                    f"{camera}/pose2d stamped {stamp_ns} ns {_STAMP_REJECTIONS[rejection]}",
                )
            for synced in sets:
                self._on_set(synced)
        except Exception as error:  # a bug must not stop the node: counted and named
            self.counts["errors"] += 1
            self.get_logger().error(
                f"{camera}/pose2d at {stamp_ns} ns: {type(error).__name__}: {error}",
                throttle_duration_sec=5,
            )

    def _check_keypoints(self, camera: str, pose: conversions.PoseReading) -> None:
        """Every camera's detections must have the rig's keypoint count (that of the first
        detection), so that a frame's views stack; an empty detection has none to check."""
        conversions.check_keypoint_count(pose.points)
        people, keypoints = pose.points.shape[:2]
        if people == 0:
            return
        if self._keypoints is None:
            self._keypoints = (keypoints, camera)
        elif keypoints != self._keypoints[0]:
            raise conversions.MessageError(
                f"{keypoints} keypoints per person, but this rig's detections have "
                f"{self._keypoints[0]} (first from {self._keypoints[1]}): run one detector "
                "backend for every camera, and restart this node to change it",
                "keypoint_count",
            )

    def _on_camera_info(self, camera: str, message: CameraInfo) -> None:
        previous = self._camera_info.get(camera)
        if previous is not None and _same_intrinsics(previous, message):
            self._camera_info[camera] = message
            return
        if self._rejections.camera_info(camera, message) is not None:
            self._camera_info[camera] = message

    def _on_set(self, synced) -> None:
        self.counts["sets"] += 1
        self.counts["partial_sets"] += 0 if synced.complete else 1
        frame = self._frame(synced)
        if frame is None:
            return
        with self._lock:
            if not self._calibrating:  # the worker reads the buffer while it calibrates
                self._buffer.add(frame[0], frame[1])
                if self._calibrated is None and self._auto_calibrate and self._buffer.ready:
                    self._start_calibration()
            if self._calibrated is None or (self._calibrating and self._backlog):
                if len(self._backlog) == self._backlog.maxlen:
                    self.counts["backlog_dropped"] += 1
                    self.get_logger().warning(
                        f"the backlog is full ({self._backlog.maxlen} sets): its oldest set is "
                        f"dropped unlabelled ({self.counts['backlog_dropped']} so far); raise "
                        "'backlog' to keep more until the calibration is done",
                        throttle_duration_sec=10,
                    )
                self._backlog.append(frame)
                return
            cameras = self._calibrated
        self._publish_label(cameras, *frame)

    def _frame(self, synced):
        """(C, K, 2), (C, K), stamps and frame ids of a single-person set, or None."""
        views, stamps, frames = {}, {}, {}
        for camera, (stamp_ns, (points2d, confidence, frame_id)) in synced.members.items():
            index = self.cameras.index(camera)
            views[index], stamps[index], frames[index] = (points2d, confidence), stamp_ns, frame_id
        if any(points.shape[0] > 1 for points, _ in views.values()):
            self.counts["multi_person"] += 1
        frame = single_person_frame(len(self.cameras), views)
        return None if frame is None else (*frame, stamps, frames)

    # ------------------------------------------------------------ calibration

    def _on_flush(self, request, response):
        """The input has ended (a bag played to its end): emit the sets still held back."""
        flushed = list(self._sync.flush())
        for synced in flushed:
            self._on_set(synced)
        response.success = True
        response.message = f"{len(flushed)} sets flushed"
        return response

    def _on_recalibrate(self, request, response):
        with self._lock:
            if self._calibrating:
                response.success, response.message = False, "a calibration is already running"
            elif len(self._buffer) < 2:
                response.success = False
                response.message = f"only {len(self._buffer)} frames collected so far"
            else:
                self._start_calibration()
                response.success = True
                response.message = f"calibrating from {len(self._buffer)} frames"
        return response

    def _intrinsics(self) -> list[Camera] | None:
        missing = [camera for camera in self.cameras if camera not in self._camera_info]
        if missing:
            self.get_logger().warning(
                f"cannot calibrate yet: no camera_info from {missing}", throttle_duration_sec=5
            )
            return None
        try:
            return [
                conversions.camera_info_to_camera(self._camera_info[c], c) for c in self.cameras
            ]
        except conversions.MessageError as error:
            self.get_logger().error(f"cannot calibrate: {error}", throttle_duration_sec=5)
            return None

    def _start_calibration(self) -> None:
        intrinsics = self._intrinsics()
        if intrinsics is None:
            return
        self._calibrating = True
        self._worker = threading.Thread(
            target=self._calibrate, args=(intrinsics,), name="calibration", daemon=True
        )
        self._worker.start()

    def _calibrate(self, intrinsics: list[Camera]) -> None:
        started = time.perf_counter()
        frames = len(self._buffer)
        self.get_logger().info(f"self-calibrating {len(intrinsics)} cameras from {frames} frames")
        try:
            result = calibrate_from_buffer(self._buffer, intrinsics, self.options)
        except Exception as error:  # the node keeps collecting and may try again
            self.counts["failed_calibrations"] += 1
            self.get_logger().error(f"self-calibration failed: {error}")
            with self._lock:
                self._calibrating = False
                # Try again with twice the data. The buffer holds at most max_frames, so past
                # that only epipose/recalibrate retries (LabelingOptions refuses min > max).
                retry_at = 2 * max(frames, 1)
                if retry_at <= self.options.max_frames:
                    self._buffer.options = LabelingOptions(
                        **{**self.options.__dict__, "min_frames": retry_at}
                    )
                else:
                    self._auto_calibrate = False
                    self.get_logger().error(
                        "no more automatic retries: call epipose/recalibrate to try again"
                    )
            return
        self.counts["calibrations"] += 1
        self.quality = {
            "frames": frames,
            "seconds": round(time.perf_counter() - started, 2),
            "reprojection_px": [round(float(v), 2) for v in result.reprojection_error_px],
            "inlier_fraction": [round(float(v), 3) for v in result.inlier_fraction],
            "scale": result.scale,
        }
        self.get_logger().info(f"calibrated: {self.quality}")
        self._install(result.cameras)

    def _use_known(self, path: str) -> None:
        by_name = {camera.name: camera for camera in load_calibration(path)}
        missing = [camera for camera in self.cameras if camera not in by_name]
        if missing:
            raise ValueError(f"{path} has no camera(s) {missing}; it has {sorted(by_name)}")
        units = calibration_units(path)
        self.quality = {"source": path, "scale": "known_extrinsics", "units": units}
        self._install([by_name[camera] for camera in self.cameras])

    def _tf_static_publisher(self):
        """/tf_static, latched as tf2_ros' static broadcaster offers it; None without tf2_msgs."""
        try:
            message_class = conversions.tf_message_class()
        except ImportError as error:
            self.get_logger().warning(f"no camera frames on /tf_static: {error}")
            return None
        return self.create_publisher(message_class, "/tf_static", LATCHED_QOS)

    def _install(self, cameras: list[Camera]) -> None:
        """Publish and save the calibration, then label the backlog with it."""
        now_ns = self.get_clock().now().nanoseconds
        frames = [self._frame_id(index, None) for index in range(len(self.cameras))]
        self._extrinsics.publish(
            conversions.extrinsics_to_pose_array(cameras, conversions.header(now_ns, frames[0]))
        )
        if self._tf_static is not None:
            self._tf_static.publish(
                conversions.extrinsics_to_tf(cameras, frames, self.rig_frame, now_ns)
            )
        if self.calibration_file:
            try:
                units, scale = self.quality.get("units"), self.quality.get("scale")
                save_calibration(self.calibration_file, cameras, units=units, scale=scale)
                self.get_logger().info(f"wrote {self.calibration_file}")
            except (OSError, ValueError) as error:
                self.get_logger().error(f"could not write {self.calibration_file}: {error}")
        while True:
            with self._lock:
                if not self._backlog:
                    self._calibrated, self._calibrating = cameras, False
                    return
                frame = self._backlog.popleft()
                self._calibrated = cameras
            self._publish_label(cameras, *frame)
            time.sleep(_BACKLOG_PAUSE_S)

    # ------------------------------------------------------------ labels

    def _frame_id(self, index: int, frame_id: str | None) -> str:
        camera = self.cameras[index]
        return frame_id or conversions.camera_frame(camera, self._camera_info.get(camera))

    def _publish_label(self, cameras, points, confidence, stamps, frames) -> None:
        label = label_frame(cameras, points[:, :N_H36M], confidence[:, :N_H36M], self.options)
        if not label.accepted:
            self.counts["rejected"] += 1
            return
        self.counts["labels"] += 1
        for index, stamp_ns in stamps.items():
            message_header = conversions.header(stamp_ns, self._frame_id(index, frames[index]))
            in_camera = label.in_camera(cameras[index])[None]
            self._label_publishers[self.cameras[index]].publish(
                conversions.pose3d_to_cloud(in_camera, label.confidence[None], message_header)
            )
            self.counts["label_messages"] += 1
        # Building markers costs ~3 % of the node's time; skip it while nobody looks.
        if self.publish_markers and self._markers.get_subscription_count() > 0:
            first_camera = min(stamps)  # the markers take its stamp
            self._markers.publish(
                conversions.skeleton_markers(
                    label.in_camera(cameras[0])[None],
                    conversions.header(stamps[first_camera], self._frame_id(0, None)),
                    "epipose/pseudo_label",
                )
            )

    # ------------------------------------------------------------ status

    def _state(self) -> str:
        if self._calibrating:
            return "calibrating"
        if self._calibrated is not None:
            return "calibrated"
        return f"collecting {len(self._buffer)}/{self._buffer.options.min_frames} frames"

    def _publish_diagnostics(self) -> None:
        statistics = self._sync.statistics
        level = DiagnosticStatus.OK if self._calibrated is not None else DiagnosticStatus.WARN
        values = {
            "state": self._state(),
            "busy": self.busy,
            **self.counts,
            **self._rejections.diagnostic_values(),
            **self.quality,
            **{f"sync/{k}": v for k, v in vars(statistics).items()},
        }
        self._diagnostics.publish(
            conversions.diagnostic_array(
                self.get_clock().now().nanoseconds,
                "epipose/calibration",
                level,
                self._state(),
                values,
            )
        )

    def finish(self, timeout_s: float = 120.0) -> None:
        """Emit what the synchroniser still holds and wait for a running calibration."""
        for synced in self._sync.flush():
            self._on_set(synced)
        if self._worker is not None:
            self._worker.join(timeout=timeout_s)

    @property
    def calibrated_cameras(self) -> list[Camera] | None:
        return self._calibrated

    @property
    def busy(self) -> bool:
        """Calibrating, or labels of the backlog still to publish."""
        with self._lock:
            return self._calibrating or bool(self._backlog) and self._calibrated is not None


def main(args: list[str] | None = None) -> None:
    spin_node(CalibrationNode, args)


if __name__ == "__main__":
    main()
