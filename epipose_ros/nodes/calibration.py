"""Calibration-triangulation node: synchronised 2D poses in, extrinsics and 3D pseudo-labels out.

1. Synchronises the cameras' ``<cam>/pose2d`` by stamp (:mod:`epipose_core.people.sync`); a
   camera that
   stops only shrinks the sets.
2. Until it is calibrated, keeps every camera's tracks (the pose2d rows' ``id``); once two
   cameras have seen people in ``min_frames`` frames it self-calibrates in a worker thread
   (``epipose_core.people``: which track is which person across the cameras, each camera's
   clock offset against camera 0 unless ``time_offsets_ms`` gives them, then every person's
   frames at common instants), publishes
   ``epipose/extrinsics`` (PoseArray, transient local, ``poses[i]`` = camera i of ``cameras``
   in camera 0's optical frame, whose name is ``header.frame_id``), the same poses by name on
   ``/tf_static`` (tf2_msgs/TFMessage, latched: ``rig_frame`` -> each camera's optical frame,
   camera_info's ``frame_id`` or ``<cam>_optical_frame``) and writes ``calibration_file``.
   ``epipose/recalibrate`` (std_srvs/Trigger) calibrates again from what it has;
   ``epipose/flush`` (Trigger) says the input has ended and emits the sets the synchroniser
   still holds; ``extrinsics_file`` skips self-calibration (and its ``time_offset_s``, when
   it has them, the offset estimate).
3. Synchronises by stamps corrected for the clock offsets, finds the people of every set
   (epipolar association), triangulates each, gates it by reprojection error and publishes
   ``<cam>/pose3d_label`` in each camera's optical frame: one row per person, the row's ``id``
   the person's rig-wide id, stable over time, rows in id order. Sets that arrived before the
   calibration are labelled from a bounded backlog once it is done (synchronised again when
   the offsets found differ from those they were synchronised with).
"""

from __future__ import annotations

import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, PointCloud2
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from epipose_core.cameras.calibration_files import (
    calibration_time_offsets,
    calibration_units,
    load_calibration,
    save_calibration,
)
from epipose_core.cameras.camera import Camera
from epipose_core.people import TrackHistory
from epipose_core.people.everyone import PeopleLabeler
from epipose_core.people.one_person import LabelingOptions
from epipose_core.people.session import STAMP_REJECTIONS, RigSession, calibration_quality
from epipose_core.people.settings import RigSettings

from .. import conversions
from ..parameters import declare_config, declare_diagnostics_period
from ..rejections import RejectionLog
from ..spin import spin_node
from ..topic_qos import LATCHED_QOS, RESULT_QOS, SENSOR_QOS

__all__ = ["CalibrationNode", "main"]

# Spreads a backlog's labels out a little, so that subscribers' queues are not overrun.
_BACKLOG_PAUSE_S = 0.002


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
    def __init__(self, **node_options):
        super().__init__("calibration", **node_options)
        self.options = declare_config(self, LabelingOptions)
        rig = declare_config(self, RigSettings)
        self.cameras, self.rig_frame = list(rig.cameras), rig.rig_frame
        self.calibration_file, self.publish_markers = rig.calibration_file, rig.publish_markers
        self.association_px = rig.association_px
        slop_ms, timeout_ms, lead_ms = rig.slop_ms, rig.partial_timeout_ms, rig.max_stamp_lead_ms
        stopped_ms, backlog = rig.camera_stopped_ms, rig.backlog
        extrinsics_file = rig.extrinsics_file
        diagnostics_period = declare_diagnostics_period(self)
        offsets_ms = rig.time_offsets_ms
        self._known_offsets = np.asarray(offsets_ms, dtype=float) * 1e-3 if offsets_ms else None
        self._sync_settings = dict(
            slop_ns=int(slop_ms * 1e6),
            min_sources=self.options.min_cameras,
            max_buffer=32,
            timeout_ns=int(max(timeout_ms, slop_ms) * 1e6),
            stopped_after_ns=int(stopped_ms * 1e6),
            max_lead_ns=int(max(lead_ms, timeout_ms, slop_ms) * 1e6) if lead_ms > 0 else None,
        )
        self.session = RigSession(self.cameras, self.options, self._sync_settings, backlog,
                                  self._known_offsets, 1e-3 * rig.max_time_offset_ms)  # fmt: skip
        self._labeler: PeopleLabeler | None = None
        self._lock = threading.RLock()
        self._camera_info: dict[str, CameraInfo] = {}
        self._rejections = RejectionLog(self.get_logger())
        self._keypoints: tuple[int, str] | None = None  # (per person, first camera) of the rig
        self._calibrated: list[Camera] | None = None
        self._calibrating = False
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
        item = (stamp_ns, reading.points, reading.confidence, reading.ids, message.header.frame_id)
        try:
            with self._lock:  # the calibration worker swaps the synchroniser when it is done
                sets, rejection = self.session.add_pose(camera, item)
                if rejection is not None:
                    self._rejections.reject(
                        f"{rejection}_stamp",
                        f"{camera}/pose2d stamped {stamp_ns} ns {STAMP_REJECTIONS[rejection]}",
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
        if any(len(item[1]) > 1 for _, item in synced.members.values()):
            self.counts["multi_person"] += 1
        with self._lock:
            if self._calibrated is None and self.session.auto_calibrate and not self._calibrating:
                if self._ready():
                    self._start_calibration()
            if self._calibrated is None or (self._calibrating and self.session.backlog):
                if self.session.hold(synced):
                    self.counts["backlog_dropped"] += 1
                    self.get_logger().warning(
                        f"the backlog is full ({self.session.backlog.maxlen} sets): its oldest "
                        f"set is dropped unlabelled ({self.counts['backlog_dropped']} so far); "
                        "raise 'backlog' to keep more until the calibration is done",
                        throttle_duration_sec=10,
                    )
                return
            labeler = self._labeler
        self._publish_labels(labeler, synced)

    def _ready(self) -> bool:
        return self.session.ready()

    def _frames_collected(self) -> int:
        return self.session.frames_collected()

    # ------------------------------------------------------------ calibration

    def _on_flush(self, request, response):
        """The input has ended (a bag played to its end): emit the sets still held back."""
        flushed = self.session.flush()
        for synced in flushed:
            self._on_set(synced)
        response.success = True
        response.message = f"{len(flushed)} sets flushed"
        return response

    def _on_recalibrate(self, request, response):
        with self._lock:
            if self._calibrating:
                response.success, response.message = False, "a calibration is already running"
            elif self._frames_collected() < 2:
                response.success = False
                response.message = f"only {self._frames_collected()} frames collected so far"
            else:
                self._start_calibration()
                response.success = True
                response.message = f"calibrating from {self._frames_collected()} frames"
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
        history = self.session.history.snapshot()
        self._worker = threading.Thread(
            target=self._calibrate, args=(intrinsics, history), name="calibration", daemon=True
        )
        self._worker.start()

    def _calibrate(self, intrinsics: list[Camera], history: TrackHistory) -> None:
        started = time.perf_counter()
        frames = self._frames_collected()
        self.get_logger().info(f"self-calibrating {len(intrinsics)} cameras from {frames} frames")
        try:
            found = self.session.calibrate(intrinsics, history)
        except Exception as error:  # the node keeps collecting and may try again
            self.counts["failed_calibrations"] += 1
            self.get_logger().error(f"self-calibration failed: {error}")
            with self._lock:
                self._calibrating = False
                # past max_frames only epipose/recalibrate retries
                if not self.session.failed(frames):
                    self.get_logger().error(
                        "no more automatic retries: call epipose/recalibrate to try again"
                    )
            return
        self.counts["calibrations"] += 1
        offsets = found.offsets.offsets_s
        known = self._known_offsets is not None
        self.quality = calibration_quality(found, time.perf_counter() - started, known)
        if found.ignored_offsets_s is not None:
            self.get_logger().info(f"clock offsets: {self.quality['time_offsets']}")
        if found.rejected_offsets_s is not None:
            self.get_logger().warning(
                f"the estimated clock offsets {self.quality['time_offsets_rejected_ms']} ms left "
                "the rig uncalibrated; calibrated with none (set time_offsets_ms if the clocks "
                "are known to differ)"
            )
        self.get_logger().info(f"calibrated: {self.quality}")
        self._install(found.result.cameras, offsets)

    def _use_known(self, path: str) -> None:
        by_name = {camera.name: camera for camera in load_calibration(path)}
        missing = [camera for camera in self.cameras if camera not in by_name]
        if missing:
            raise ValueError(f"{path} has no camera(s) {missing}; it has {sorted(by_name)}")
        units = calibration_units(path)
        offsets = self._known_offsets
        if offsets is None and calibration_time_offsets(path) is not None:
            # the file's offsets are in its camera order; ours follow 'cameras'
            names = [camera.name for camera in load_calibration(path)]
            by_camera = dict(zip(names, calibration_time_offsets(path), strict=True))
            offsets = np.array([by_camera[camera] for camera in self.cameras])
            offsets -= offsets[0]
        self.quality = {"source": path, "scale": "known_extrinsics", "units": units}
        if offsets is not None:
            self.quality["time_offsets_ms"] = [round(1e3 * float(v), 2) for v in offsets]
        self._install([by_name[camera] for camera in self.cameras], offsets)

    def _tf_static_publisher(self):
        """/tf_static, latched as tf2_ros' static broadcaster offers it; None without tf2_msgs."""
        try:
            message_class = conversions.tf_message_class()
        except ImportError as error:
            self.get_logger().warning(f"no camera frames on /tf_static: {error}")
            return None
        return self.create_publisher(message_class, "/tf_static", LATCHED_QOS)

    def _install(self, cameras: list[Camera], offsets_s: np.ndarray | None) -> None:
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
                save_calibration(
                    self.calibration_file,
                    cameras,
                    units=units,
                    scale=scale,
                    time_offsets_s=None if offsets_s is None else list(offsets_s),
                    time_offsets_note=self.quality.get("time_offsets"),
                )
                self.get_logger().info(f"wrote {self.calibration_file}")
            except (OSError, ValueError) as error:
                self.get_logger().error(f"could not write {self.calibration_file}: {error}")
        labeler = PeopleLabeler(cameras, self.options, self.association_px)
        with self._lock:
            self._labeler = labeler
            if offsets_s is not None:
                offsets_ns = np.round(np.asarray(offsets_s) * 1e9).astype(np.int64)
                # An offset within the slop leaves every frame in its set; applied, two small
                # ones of opposite signs could spread a frame over more than the slop.
                small = np.abs(offsets_ns) < self._sync_settings["slop_ns"]
                offsets_ns[small & (self._known_offsets is None)] = 0
                self.quality["sync_offsets_ms"] = [round(v / 1e6, 2) for v in offsets_ns]
                self.session.resynchronise(offsets_ns)
        while True:
            with self._lock:
                synced = self.session.next_held()
                if synced is None:
                    self._calibrated, self._calibrating = cameras, False
                    return
                self._calibrated = cameras
            self._publish_labels(labeler, synced)
            time.sleep(_BACKLOG_PAUSE_S)

    # ------------------------------------------------------------ labels

    def _frame_id(self, index: int, frame_id: str | None) -> str:
        camera = self.cameras[index]
        return frame_id or conversions.camera_frame(camera, self._camera_info.get(camera))

    def _publish_labels(self, labeler: PeopleLabeler, synced) -> None:
        """Label every person of a set and publish them to each of its cameras."""
        views, stamps, frames = {}, {}, {}
        for camera, (_, (stamp_ns, points, confidence, ids, frame_id)) in synced.members.items():
            index = self.cameras.index(camera)
            views[index], stamps[index] = (points, confidence, ids), stamp_ns
            frames[index] = frame_id
        people, rejected = labeler.label(synced.stamp_ns, views)
        self.counts["rejected"] += rejected
        if not people:
            return
        self.counts["labels"] += len(people)
        ids = np.array([person.person_id for person in people])
        confidence = np.stack([person.label.confidence for person in people])
        cameras = labeler.cameras
        for index, stamp_ns in stamps.items():
            message_header = conversions.header(stamp_ns, self._frame_id(index, frames[index]))
            in_camera = np.stack([person.label.in_camera(cameras[index]) for person in people])
            self._label_publishers[self.cameras[index]].publish(
                conversions.pose3d_to_cloud(in_camera, confidence, message_header, ids=ids)
            )
            self.counts["label_messages"] += 1
        # Building markers costs ~3 % of the node's time; skip it while nobody looks.
        if self.publish_markers and self._markers.get_subscription_count() > 0:
            first_camera = min(stamps)  # the markers take its stamp
            self._markers.publish(
                conversions.skeleton_markers(
                    np.stack([person.label.in_camera(cameras[0]) for person in people]),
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
        return f"collecting {self._frames_collected()}/{self.session.min_frames} frames"

    def _publish_diagnostics(self) -> None:
        statistics = self.session.sync.statistics
        level = DiagnosticStatus.OK if self._calibrated is not None else DiagnosticStatus.WARN
        values = {
            "state": self._state(),
            "busy": self.busy,
            **self.counts,
            **self._rejections.diagnostic_values(),
            **self.quality,
            **{f"sync/{k}": v for k, v in vars(statistics).items()},
            **self._view_repairs(),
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

    def _view_repairs(self) -> dict[str, int]:
        """Per camera, the labelled people whose left and right the other views swapped, and
        the body parts no other view confirmed (dropped before triangulating)."""
        labeler = self._labeler
        if labeler is None:
            return {}
        counts = {"left_right_repairs": labeler.left_right_repairs,
                  "unconfirmed_parts": labeler.unconfirmed_parts}  # fmt: skip
        return {
            f"{name}/{camera}": int(count)
            for name, per_camera in counts.items()
            for camera, count in zip(self.cameras, per_camera, strict=True)
        }

    def finish(self, timeout_s: float = 120.0) -> None:
        """Emit what the synchroniser still holds and wait for a running calibration."""
        for synced in self.session.flush():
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
            return self._calibrating or bool(self.session.backlog) and self._calibrated is not None


def main(args: list[str] | None = None) -> None:
    spin_node(CalibrationNode, args)


if __name__ == "__main__":
    main()
