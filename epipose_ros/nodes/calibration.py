"""Calibration-triangulation node: synchronised 2D poses in, extrinsics and 3D pseudo-labels out.

Each ``<cam>/pose2d`` goes to an :class:`epipose_core.people.session.RigSession` (sync, tracks,
clock offsets, self-calibration in a worker thread, backlog, labels, the floor, the watch for a
bumped camera), and :class:`.rig_outputs.RigOutputs` publishes what comes out:
``epipose/extrinsics``, the camera frames on ``/tf_static`` (under ``rig_frame``: z up on the
floor once found), ``calibration_file`` and ``<cam>/pose3d_label``. Topics, services and
parameters: docs/ros.md.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from functools import partial

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import InvalidTopicNameException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.validate_topic_name import validate_topic_name
from sensor_msgs.msg import CameraInfo, PointCloud2
from std_srvs.srv import Trigger

from epipose_core.cameras.camera import Camera
from epipose_core.cameras.epipose_json import describe_scale
from epipose_core.geometry.focal_adjustment import guessed_camera
from epipose_core.people import TrackHistory
from epipose_core.people.bump import BumpEvent
from epipose_core.people.everyone import PeopleLabeler
from epipose_core.people.one_person import LabelingOptions
from epipose_core.people.session import (
    STAMP_REJECTIONS,
    CameraChange,
    RigSession,
    SetLabels,
    known_calibration,
)
from epipose_core.people.settings import RigSettings
from epipose_core.people.sync import SyncedSet

from .. import conversions
from ..parameters import declare_config, declare_diagnostics_period
from ..rejections import RejectionLog
from ..spin import spin_node
from ..topic_qos import RESULT_QOS, SENSOR_QOS
from .rig_outputs import RigOutputs

__all__ = ["CalibrationNode", "main"]

# Spreads a backlog's labels out a little, so that subscribers' queues are not overrun.
_BACKLOG_PAUSE_S = 0.002
# Labels held back (label_hold_sets) go out once no set has come for this long (wall time), or
# for _HELD_IDLE_PERIODS of the recent time between sets if longer (a slow detector in an
# offline pass delivers a set every half second), 2 s at most, checked every _HELD_CHECK_S.
_HELD_IDLE_S = 0.3
_HELD_IDLE_PERIODS = 4
_HELD_IDLE_MAX_S = 2.0
_HELD_CHECK_S = 0.1
_COUNTS = (
    "poses", "bad_messages", "sets", "partial_sets", "multi_person", "labelled_sets", "labels",
    "rejected", "label_messages", "calibrations", "failed_calibrations", "backlog_dropped",
    "errors",
)  # fmt: skip


def _people_in(item: object) -> int:
    """How many people one synchronised pose2d item (as ``_on_pose2d`` made it) holds."""
    assert isinstance(item, tuple)  # the sets carry add_pose's items as they are
    return len(item[1])


class CalibrationNode(Node):
    """The rig's session over DDS: subscriptions, the calibration worker, publishing."""

    def __init__(self, **node_options):
        super().__init__("calibration", **node_options)
        self.options = declare_config(self, LabelingOptions)
        self.rig = declare_config(self, RigSettings)
        self.session = RigSession.from_settings(self.rig, self.options)
        self._lock = threading.RLock()  # the calibration worker swaps the synchroniser
        self._camera_info: dict[str, CameraInfo] = {}
        self._rejections = RejectionLog(self.get_logger())
        self._worker: threading.Thread | None = None
        self._stopping = threading.Event()  # destroy_node: the worker publishes no more
        self.counts = dict.fromkeys(_COUNTS, 0)
        self.poses_by_camera: Counter[str] = Counter()  # valid pose2d read, per camera
        self._last_label_s = time.monotonic()  # held labels go out when none came for a while
        self._set_period_s = 0.0  # the recent time between labelled sets (smoothed)
        self._input_ended = False  # epipose/flush said so, and no set came since
        self._camera_subscriptions: dict[str, tuple] = {}  # per camera: pose2d, camera_info
        for camera in self.cameras:
            self._subscribe(camera)
        self.outputs = RigOutputs(self, self.cameras, self._camera_info, self.rig)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.create_service(Trigger, "epipose/recalibrate", self._on_recalibrate)
        self.create_service(Trigger, "epipose/flush", self._on_flush)
        self.create_timer(declare_diagnostics_period(self), self._publish_diagnostics)
        self.create_timer(_HELD_CHECK_S, self._on_held_check)
        if self.rig.extrinsics_file:
            found, offsets, quality = known_calibration(
                self.rig.extrinsics_file, self.cameras, self.session.known_offsets_s
            )
            self.session.quality = quality
            self._install(found, offsets)

    @property
    def cameras(self) -> list[str]:
        """Every camera of the rig, by index (a removed one stays: see ``session.inactive``)."""
        return self.session.cameras

    @property
    def quality(self) -> dict[str, object]:
        """The installed calibration's figures (``calibration_quality``), or {}."""
        return self.session.quality

    @property
    def calibrated_cameras(self) -> list[Camera] | None:
        """The installed cameras, or None before the first calibration."""
        return self.session.calibrated

    @property
    def busy(self) -> bool:
        """Calibrating, or labels of the backlog still to publish."""
        with self._lock:
            session = self.session
            return session.calibrating or bool(session.backlog) and session.calibrated is not None

    # ------------------------------------------------------------ cameras

    def _subscribe(self, camera: str) -> None:
        self._camera_subscriptions[camera] = (
            self.create_subscription(PointCloud2, f"{camera}/pose2d",
                                     partial(self._on_pose2d, camera), RESULT_QOS),
            self.create_subscription(CameraInfo, f"{camera}/camera_info",
                                     partial(self._on_camera_info, camera), SENSOR_QOS),
        )  # fmt: skip

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """A new ``cameras`` list is applied here, so that a refusal reaches the caller."""
        for parameter in parameters:
            if parameter.name != "cameras":
                continue
            names = list(parameter.value or [])
            try:
                for name in names:
                    validate_topic_name(f"{name}/pose2d")
                self._change_cameras(names)
            except (ValueError, InvalidTopicNameException) as error:
                return SetParametersResult(successful=False, reason=f"cameras: {error}")
        return SetParametersResult(successful=True)

    def _change_cameras(self, names: list[str]) -> None:
        """Listen to ``names`` from now on (:meth:`RigSession.set_cameras`): the sets the
        synchroniser holds go out first, subscriptions follow the list.

        Raises:
            ValueError: the session refused the list (why is in the message).
        """
        if names == self.session.active_cameras:
            return
        with self._lock:
            for synced in self.session.flush():
                self._on_set(synced)
            change = self.session.set_cameras(names)
            for camera in change.removed:
                for subscription in self._camera_subscriptions.pop(camera):
                    self.destroy_subscription(subscription)
            for camera in change.added + change.returned:
                self._subscribe(camera)
                info = self._camera_info.get(camera)
                if info is not None:
                    self._give_intrinsics(camera, info)
            self.outputs.add_cameras(change.added)
        self._log_change(change)

    def _log_change(self, change: CameraChange) -> None:
        placed = self.session.calibrated is not None
        parts = []
        if change.added:
            then = "collected for the calibration"
            if placed:
                sets = self.rig.resection_sets
                then = f"each is placed against the others from {sets} sets, then labels"
            parts.append(f"{change.added} joined ({then})")
        if change.removed:
            kept = "; their poses are kept for when they return" if placed else ""
            parts.append(f"{change.removed} left (no longer waited for{kept})")
        if change.returned:
            parts.append(f"{change.returned} returned with their poses (the watch checks them)")
        self.get_logger().info(f"cameras now {self.session.active_cameras}: " + "; ".join(parts))

    def _give_intrinsics(self, camera: str, message: CameraInfo) -> None:
        """A joining camera's intrinsics for its placement: a K of zeros (or
        ``estimate_intrinsics``) gives the guess from the image size, whose focal length the
        placement finds."""
        try:
            intrinsics, guessed = self._camera_from_info(camera, message)
        except (conversions.MessageError, ValueError):
            return  # refused and counted by _on_camera_info
        self.session.set_intrinsics(camera, intrinsics, guessed=guessed)

    def _camera_from_info(self, camera: str, message: CameraInfo) -> tuple[Camera, bool]:
        """``camera``'s intrinsics from its camera_info, and whether they are a guess from
        the image size whose focal length is to be found (a K of zeros, or
        ``estimate_intrinsics``); raises what ``camera_info_to_camera`` raises."""
        if self.rig.estimate_intrinsics or conversions.has_no_intrinsics(message):
            return guessed_camera(message.width, message.height, camera), True
        return conversions.camera_info_to_camera(message, camera), False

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
        self.poses_by_camera[camera] += 1
        item = (stamp_ns, reading.points, reading.confidence, reading.ids, message.header.frame_id)
        try:
            with self._lock:
                jumps = self.session.time_jumps
                sets, rejection = self.session.add_pose(camera, item)
                if self.session.time_jumps > jumps:
                    self.get_logger().info(
                        f"time went back ({camera}/pose2d at {stamp_ns} ns; a looped bag?): the "
                        "synchroniser and tracks start over, the calibration stays"
                    )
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
        conversions.check_keypoint_count(pose.points)
        people, keypoints = pose.points.shape[:2]
        problem = self.session.check_keypoints(camera, keypoints) if people else None
        if problem is not None:
            raise conversions.MessageError(problem, "keypoint_count")

    def _on_camera_info(self, camera: str, message: CameraInfo) -> None:
        previous = self._camera_info.get(camera)
        if previous is not None and conversions.same_camera_info(previous, message):
            self._camera_info[camera] = message
            return
        if conversions.has_no_intrinsics(message) and message.width and message.height:
            self._camera_info[camera] = message  # uncalibrated: its focal length is found
        elif self._rejections.camera_info(camera, message) is not None:
            self._camera_info[camera] = message
        else:
            return
        if camera in self.session.cameras and self.session.cameras.index(camera) in (
            self.session.joining
        ):
            with self._lock:
                self._give_intrinsics(camera, message)

    def _on_set(self, synced: SyncedSet) -> None:
        self._input_ended = False
        self.counts["sets"] += 1
        self.counts["partial_sets"] += 0 if synced.complete else 1
        if any(_people_in(item) > 1 for _, item in synced.members.values()):
            self.counts["multi_person"] += 1
        with self._lock:
            if self.session.should_calibrate():
                self._start_calibration()
            elif self.session.should_refine():
                joined = [self.cameras[index] for index in self.session.joined]
                self.get_logger().info(
                    f"{joined} joined and saw people in {self.session.min_frames} frames: "
                    "calibrating the whole rig again (refine_after_join)"
                )
                self._start_calibration()
            if self.session.must_hold():
                if self.session.hold(synced):
                    self.counts["backlog_dropped"] += 1
                    self.get_logger().warning(
                        f"the backlog is full ({self.session.backlog.maxlen} sets): its oldest "
                        f"set is dropped unlabelled ({self.counts['backlog_dropped']} so far); "
                        "raise 'backlog' to keep more until the calibration is done",
                        throttle_duration_sec=10,
                    )
                return
            labeler = self.session.labeler
        assert labeler is not None  # installed before anything stops being held
        self._publish_labels(labeler, synced)

    # ------------------------------------------------------------ calibration

    def _on_flush(self, request, response):
        """The input has ended (a bag played to its end): emit the sets still held back."""
        response.success, response.message = True, f"{self._flush()} sets flushed"
        return response

    def _flush(self) -> int:
        # Under the lock, as a pose2d is: a flush from another thread (a service callback
        # of a multi-threaded executor, finish()) raced one and lost the sets it held.
        with self._lock:
            flushed = self.session.flush()
            for synced in flushed:
                self._on_set(synced)
            self._release_held()
            self._input_ended = True  # a calibration under way releases its own at the end
        return len(flushed)

    def _on_recalibrate(self, request, response):
        changed = self.session.inactive or self.session.joining
        if changed and not self.session.calibrating:
            self._forget_changed_rig()
        with self._lock:
            frames = self.session.frames_collected()
            if self.session.calibrating:
                response.success, response.message = False, "a calibration is already running"
            elif frames < 2:
                response.success, response.message = False, f"only {frames} frames collected"
            else:
                self._start_calibration()
                response.success, response.message = True, f"calibrating from {frames} frames"
        return response

    def _forget_changed_rig(self) -> None:
        """Before recalibrating a rig whose cameras changed: what is held goes out with the
        old rig, then the rig starts over with the cameras it has now (labels wait in the
        backlog until the new calibration is installed)."""
        with self._lock:
            for synced in self.session.flush():
                self._on_set(synced)
            self._release_held()
            removed = sorted(self.session.inactive)
            self.session.forget_calibration()
        left = f" ({removed} left for good)" if removed else ""
        self.get_logger().info(
            f"recalibrating the changed rig {self.session.active_cameras} from its tracks{left}"
        )

    def _intrinsics(self) -> tuple[list[Camera], np.ndarray] | None:
        """Every camera's intrinsics and (C,) whether its focal length is to be found (a K of
        zeros, or ``estimate_intrinsics``: a guess from the image size); None until every
        camera's camera_info is in."""
        missing = [camera for camera in self.cameras if camera not in self._camera_info]
        if missing:
            self.get_logger().warning(
                f"cannot calibrate yet: no camera_info from {missing}", throttle_duration_sec=5
            )
            return None
        try:
            infos = self._camera_info
            found = [self._camera_from_info(name, infos[name]) for name in self.cameras]
        except (conversions.MessageError, ValueError) as error:
            self.get_logger().error(f"cannot calibrate: {error}", throttle_duration_sec=5)
            return None
        return [camera for camera, _ in found], np.array([guessed for _, guessed in found])

    def _start_calibration(self) -> None:
        intrinsics = self._intrinsics()
        if intrinsics is None:
            return
        self.session.calibrating = True
        history = self.session.history.snapshot()
        self._worker = threading.Thread(
            target=self._calibrate, args=(*intrinsics, history), name="calibration", daemon=True
        )
        self._worker.start()

    def _calibrate(
        self, intrinsics: list[Camera], estimate_focal: np.ndarray, history: TrackHistory
    ) -> None:
        frames = self.session.frames_collected()
        found_focal = [name for name, guess in zip(self.cameras, estimate_focal) if guess]
        focal_note = f", finding the focal lengths of {found_focal}" if found_focal else ""
        self.get_logger().info(
            f"self-calibrating {len(intrinsics)} cameras from {frames} frames{focal_note}"
        )
        try:
            found = self.session.calibrate(
                intrinsics, history, estimate_focal if estimate_focal.any() else None
            )
        except Exception as error:  # the node keeps collecting and may try again
            self.counts["failed_calibrations"] += 1
            self.get_logger().error(f"self-calibration failed: {error}")
            with self._lock:
                self.session.calibrating = False
                if not self.session.failed(frames):  # past max_frames only a service call
                    self.get_logger().error(
                        "no more automatic retries: call epipose/recalibrate to try again"
                    )
            return
        self.counts["calibrations"] += 1
        if found.ignored_offsets_s is not None:
            self.get_logger().info(f"clock offsets: {self.quality['time_offsets']}")
        if found.rejected_offsets_s is not None:
            self.get_logger().warning(
                f"the estimated clock offsets {self.quality['time_offsets_rejected_ms']} ms left "
                "the rig uncalibrated; calibrated with none (set time_offsets_ms if the clocks "
                "are known to differ)"
            )
        if self._stopping.is_set():
            return
        self.get_logger().info(f"calibrated: {self.quality}")
        try:
            self._install(found.result.cameras, found.offsets.offsets_s)
        except Exception:
            if not self._stopping.is_set():  # else: a publisher destroyed under it, at exit
                raise

    def _install(self, cameras: list[Camera], offsets_s: np.ndarray | None) -> None:
        """Publish and save the calibration, then label the backlog with it."""
        self.outputs.extrinsics(cameras)
        self.outputs.intrinsics(cameras)
        self._save(cameras, offsets_s)
        with self._lock:
            labeler = self.session.install(cameras, offsets_s)
        while not self._stopping.is_set():
            with self._lock:
                synced = self.session.next_held()
                self.session.calibrated = cameras
                if synced is None:
                    if self._input_ended:  # the flush came while calibrating
                        self._release_held()
                    self.session.calibrating = False
                    return
            self._publish_labels(labeler, synced)
            time.sleep(_BACKLOG_PAUSE_S)

    def _publish_labels(self, labeler: PeopleLabeler, synced: SyncedSet) -> None:
        floor = self.session.floor
        found, released = self.session.label_and_hold(labeler, synced)
        now = time.monotonic()
        since = min(now - self._last_label_s, 10.0)  # a pause is no set period
        self._set_period_s += 0.1 * (since - self._set_period_s)
        self._last_label_s = now
        if floor is None and self.session.floor is not None:  # up is known now: RViz's z
            self.outputs.camera_frames(labeler.cameras, self.session.floor)
            self.get_logger().info(f"{self.rig.rig_frame} on the floor: {self.quality['floor']}")
        if found.bump is not None:
            self._on_bump(found.bump, labeler.cameras)
        if found.joined is not None:
            self._on_joined(found.joined, labeler.cameras)
        self._publish_released(released, labeler.cameras)

    def _publish_released(self, released: list[SetLabels], cameras: list[Camera]) -> None:
        for labels in released:
            self.counts["rejected"] += labels.rejected
            self.counts["labelled_sets"] += bool(labels.people)
            self.counts["labels"] += len(labels.people)  # one per person
            self.counts["label_messages"] += self.outputs.labels(labels, cameras)

    def _release_held(self) -> None:
        """The labels held back (label_hold_sets) go out: the input ended or paused."""
        labeler = self.session.labeler
        if labeler is not None:
            self._publish_released(self.session.release_held(), labeler.cameras)

    def _on_bump(self, event: BumpEvent, cameras: list[Camera]) -> None:
        """Say what the watch found of a bumped camera; publish and save its new pose."""
        name, logger = self.cameras[event.camera], self.get_logger()
        if event.kind == "named":
            errors = np.round(self.session.bump_errors(), 1).tolist()
            logger.warning(
                f"{name} departs from the other cameras (leave-one-out errors {errors} px over "
                f"the last sets): it labels no more until it is re-estimated from the next "
                f"{self.rig.resection_sets} sets"
            )
            return
        found = event.resection
        fit = "" if found is None else (
            f" ({found.n_inliers} of {found.n_points} detections within "
            f"{self.rig.resection_threshold_px:g} px, median {found.median_error_px:.1f} px)"
        )  # fmt: skip
        if event.kind == "refused":
            logger.warning(f"{name}'s re-estimate refused: {event.reason}{fit}; collecting more",
                           throttle_duration_sec=5)  # fmt: skip
            return
        if event.kind == "kept":
            logger.info(f"{name} kept as installed: {event.reason}; it labels again")
            return
        assert found is not None
        logger.info(
            f"{name} re-estimated: turned {found.rotation_change_deg:.1f} deg, moved "
            f"{100 * found.translation_change_m:.1f} cm{fit}"
        )
        self.outputs.extrinsics(cameras, self.session.floor)
        self._save(cameras, self.session.offsets_ns / 1e9)

    def _on_joined(self, event: BumpEvent, cameras: list[Camera]) -> None:
        """Say where a joining camera was placed; publish and save the rig with it."""
        name, found = self.cameras[event.camera], event.resection
        fit = "" if found is None else (
            f"{found.n_inliers} of {found.n_points} detections within "
            f"{self.rig.resection_threshold_px:g} px, median {found.median_error_px:.1f} px"
        )  # fmt: skip
        if event.kind == "refused":
            self.get_logger().warning(
                f"{name} not placed yet: {event.reason}{f' ({fit})' if fit else ''}; collecting "
                "more", throttle_duration_sec=5,
            )  # fmt: skip
            return
        assert found is not None
        distance = np.linalg.norm(found.camera.center - cameras[0].center)
        scale, units = self.quality.get("scale"), self.quality.get("units")
        units, _ = describe_scale(None if scale is None else str(scale),
                                  None if units is None else str(units))  # fmt: skip
        info = self._camera_info.get(name)
        guessed = self.rig.estimate_intrinsics or (
            info is not None and conversions.has_no_intrinsics(info)
        )
        focal = f", focal length {found.camera.focal_length:.0f} px found" if guessed else ""
        self.get_logger().info(
            f"{name} joined the rig: placed {distance:.2f} {units} from {self.cameras[0]} "
            f"({fit}{focal}); it labels from now on"
        )
        self.outputs.extrinsics(cameras, self.session.floor)
        self.outputs.intrinsics(cameras)
        self._save(cameras, self.session.offsets_ns / 1e9)

    def _save(self, cameras: list[Camera], offsets_s: np.ndarray | None) -> None:
        """The rig into ``calibration_file``, when one is set; a failed write is logged."""
        if not self.rig.calibration_file:
            return
        try:
            self.session.save(self.rig.calibration_file, cameras, offsets_s)
            self.get_logger().info(f"wrote {self.rig.calibration_file}")
        except (OSError, ValueError) as error:
            self.get_logger().error(f"could not write {self.rig.calibration_file}: {error}")

    # ------------------------------------------------------------ status

    def _on_held_check(self) -> None:
        # one timer for both: each wake-up of a composed executor (epipose pipeline) costs the
        # trainer's thread the GIL while the executor rebuilds its wait set
        self._decide_held_sets()
        self._release_if_idle()

    def _decide_held_sets(self) -> None:
        # A set held for a camera whose poses were late leaves once that camera has been
        # silent for arrival_grace_ms; with no pose2d coming, nothing else would decide it.
        with self._lock:
            for synced in self.session.poll():
                self._on_set(synced)

    def _release_if_idle(self) -> None:
        idle = min(max(_HELD_IDLE_S, _HELD_IDLE_PERIODS * self._set_period_s), _HELD_IDLE_MAX_S)
        if time.monotonic() - self._last_label_s > idle:  # the input paused
            with self._lock:
                self._release_held()

    def _publish_diagnostics(self) -> None:
        values = {"busy": self.busy, **self.counts, **self._rejections.diagnostic_values()}
        self.outputs.diagnostics(self.session, values)

    def destroy_node(self) -> None:
        """Stop the worker's labelling (a calibration under way is left to end with the
        process), then destroy the node."""
        self._stopping.set()
        if self._worker is not None:
            self._worker.join(timeout=1.0)
        super().destroy_node()

    def finish(self, timeout_s: float = 120.0) -> None:
        """Emit what the synchroniser still holds and wait for a running calibration."""
        self._flush()
        if self._worker is not None:
            self._worker.join(timeout=timeout_s)


def main(args: list[str] | None = None) -> None:
    """``ros2 run epipose_ros calibration_node``."""
    spin_node(CalibrationNode, args)


if __name__ == "__main__":
    main()
