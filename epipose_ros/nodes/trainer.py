"""Trainer node: pairs each camera's images with its pseudo-labels, stores them, trains.

For every camera in ``cameras`` it keeps recent images, pose2d and ``<cam>/pose3d_label`` by
stamp; when all three of one stamp are in, it crops every person of the pose2d, finds which
pose2d row is each labelled person (the label projected into the camera, nearest by mean pixel
distance within a quarter of the person's size: ``epipose_core.training.matching``, for the
ids of the two clouds are not the same), turns each matched label (camera frame) into
the scale-free targets of ``epipose_core.training.targets`` and appends one sample per labelled
person to the on-disk store in ``dataset_dir`` (memory stays bounded). A labelled person
without a crop, a pelvis or a pose2d row of its own gives no sample and is counted
(``labels_without_*``). Once the store holds ``min_samples`` a background thread trains the
``model_kind``: 'lifter' (the keypoint lifter on the stored 2D poses and labels with virtual
cameras, ``epipose_core.training.lifting``) or 'image' (the paper's image network on the crops,
``epipose_core.training.online``), publishes progress on /diagnostics (step, loss, images/s,
checkpoint), writes ``run_dir/last.pt`` every ``checkpoint_period_s``, on the
``epipose/save_checkpoint`` Trigger and once ``max_steps`` (when set) are done. Killed and
started again it resumes from the last checkpoint with the store intact. ``pairing_window``
bounds how many stamps wait for their partners: labels come only after the rig is calibrated,
so replaying a bag wants it as long as the calibration backlog. Malformed input (a cloud or
image that does not convert, an invalid stamp, a camera_info without valid intrinsics) is
refused where it arrives, before it waits for a partner, and counted as ``rejected_<cause>`` in
/diagnostics with one warning per cause (then at most every 10 s).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from functools import partial
from typing import Any, NamedTuple

import numpy as np
import torch
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, PointCloud2
from std_srvs.srv import Trigger

from epipose_core.cameras.camera import Camera
from epipose_core.models import CheckpointError
from epipose_core.people.one_person import N_H36M
from epipose_core.training.lifting import LifterTrainer, StoreSamples
from epipose_core.training.matching import match_labels_to_poses
from epipose_core.training.online import OnlineTrainer, SampleStore
from epipose_core.training.samples import SKIP_REASONS, SampleSkippedError, build_sample
from epipose_core.training.settings import RUNTIME_SETTINGS, TrainerSettings
from epipose_core.training.targets import crop_around, crop_image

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
from ..topic_qos import RESULT_QOS, SENSOR_QOS

__all__ = ["TrainerNode", "main"]

_TOPICS = {"image": "image", "pose": "pose2d", "label": "pose3d_label"}
_NO_MATCH = "no_pose2d_match"  # a labelled person that no pose2d row of its stamp is


class _Uncropped(NamedTuple):
    """An image and its pose2d that came before camera_info: cropped once the label is in."""

    image: object
    pose: PointCloud2


class _Cropped(NamedTuple):
    """Every person of one pose2d cropped out of its image, waiting for the label.

    Attributes:
        crops: per pose2d row its crop's pixels, None where too few keypoints for a crop.
        keypoints: (P, 17, 2) the rows' keypoints in image pixels (the sample's crop is made
            again from them).
        confidence: (P, 17).
        camera: the intrinsics of the image.
    """

    crops: list[np.ndarray | None]
    keypoints: np.ndarray
    confidence: np.ndarray
    camera: Camera


class TrainerNode(Node):
    """Pairs images, 2D poses and pseudo-labels into samples and trains the monocular model."""

    def __init__(self, **node_options):
        super().__init__("trainer", **node_options)
        self.settings = declare_config(self, TrainerSettings)
        self.cameras = list(self.settings.cameras)
        # the writable settings, as they stand now
        self.min_samples = self.settings.min_samples
        self.max_steps = self.settings.max_steps
        self.training_enabled = self.settings.training_enabled
        self.model_kind = self.settings.model_kind
        self.pairing_window = self.settings.pairing_window
        images = declare_image_input(self)
        self._max_pixels = images.max_pixels
        device = declare_device(self, "where the model trains: 'cpu' or 'cuda[:N]'")
        diagnostics_period = declare_diagnostics_period(self)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.store = SampleStore(self.settings.dataset_dir)
        self._config = self.settings.model_config()
        self.trainer: OnlineTrainer | LifterTrainer | None = None  # made in _train's thread
        self._ready = threading.Event()
        self._start_error: Exception | None = None
        self._pending: dict[str, dict[str, OrderedDict[int, Any]]] = {
            # "uncropped": image, pose2d and label in, camera_info not yet
            camera: {
                kind: OrderedDict() for kind in ("image", "pose", "label", "crop", "uncropped")
            }
            for camera in self.cameras
        }
        self._info: dict[str, CameraInfo] = {}
        self._lock = threading.Lock()
        self._save_requested = threading.Event()
        self._stop = threading.Event()
        self._done = threading.Event()
        self.errors = 0
        # labelled people that gave no sample, by cause
        self.skipped = dict.fromkeys((*SKIP_REASONS, _NO_MATCH), 0)
        self.checkpoints = 0
        self._saved_step = 0  # the step of the newest checkpoint written
        self.received = {"image": 0, "pose": 0, "label": 0, "camera_info": 0}
        # times the worker looked and did not train (paused, or too few samples)
        self.idle_passes = 0
        self._rejections = RejectionLog(self.get_logger())
        for camera in self.cameras:
            self.create_subscription(
                images.message_type,
                f"{camera}/{images.topic_suffix}",
                partial(self._arrive, camera, "image"),
                images.qos,
            )
            self.create_subscription(
                PointCloud2,
                f"{camera}/pose2d",
                partial(self._arrive, camera, "pose"),
                RESULT_QOS,
            )
            self.create_subscription(
                PointCloud2,
                f"{camera}/pose3d_label",
                partial(self._arrive, camera, "label"),
                RESULT_QOS,
            )
            self.create_subscription(
                CameraInfo,
                f"{camera}/camera_info",
                partial(self._on_camera_info, camera),
                SENSOR_QOS,
            )
        self._diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_service(Trigger, "epipose/save_checkpoint", self._on_save)
        self.create_timer(diagnostics_period, self._publish_diagnostics)
        error = self._start_worker(device)
        if error is not None:
            super().destroy_node()
            raise error
        self.get_logger().info(
            f"{len(self.store)} samples in {self.settings.dataset_dir}; "
            f"training from step {self._made_trainer.step_count}"
        )

    def _start_worker(self, device: str) -> Exception | None:
        """Start the training thread and wait until it has made its trainer: None, or why it
        could not."""
        self._worker = threading.Thread(
            target=self._train,
            args=(self.settings.run_dir, self.settings.batch_size, device),
            name="trainer",
            daemon=True,
        )
        self._worker.start()
        self._ready.wait()
        return self._start_error

    # ------------------------------------------------------------ pairing

    def _arrive(self, camera: str, kind: str, message) -> None:
        try:
            if self._accepted(camera, kind, message):
                self._pair(camera, kind, message)
        finally:
            with self._lock:
                self.received[kind] += 1  # counted once handled: a waiter sees it stored

    def _accepted(self, camera: str, kind: str, message) -> bool:
        """Whether a message passes what can be checked of it on its own (else it is counted
        and warned about), so that a broken one never waits for a partner; an image is not
        decoded here."""
        topic = f"{camera}/{_TOPICS[kind]}"
        if kind != "image":
            exactly = kind == "label"  # labels are the 17 joints; a pose2d may have more
            read = self._rejections.read_pose(
                topic,
                message,
                conversions.read_pose2d if kind == "pose" else conversions.read_pose3d,
                lambda pose: conversions.check_keypoint_count(pose.points, exactly=exactly),
            )
            return read is not None
        try:
            conversions.message_stamp_ns(message.header)
            conversions.check_image_message(message, self._info.get(camera), self._max_pixels)
        except conversions.MessageError as error:
            self._rejections.reject(error.cause, f"{topic} ignored: {error}")
            return False
        return True

    def _on_camera_info(self, camera: str, message: CameraInfo) -> None:
        try:
            self._take_camera_info(camera, message)
        finally:
            with self._lock:
                self.received["camera_info"] += 1

    def _take_camera_info(self, camera: str, message: CameraInfo) -> None:
        if self._rejections.camera_info(camera, message) is None:
            return
        self._info[camera] = message
        with self._lock:
            waiting = list(self._pending[camera]["uncropped"].items())
            self._pending[camera]["uncropped"].clear()
        for stamp, (cropped, label) in waiting:
            try:
                self._store(camera, stamp, cropped, label)
            except Exception as error:
                self._sample_failed(camera, stamp, error)

    def _pair(self, camera: str, kind: str, message) -> None:
        """Image + pose2d of a stamp become a crop at once (so only small crops wait for the
        label, however large the images); crop + label become a sample."""
        stamp = conversions.stamp_to_ns(message.header.stamp)
        try:
            with self._lock:
                pending = self._pending[camera]
                pending[kind][stamp] = message
                for waiting in pending.values():
                    while len(waiting) > self.pairing_window:
                        waiting.popitem(last=False)
                if kind in ("image", "pose"):
                    if stamp not in pending["image"] or stamp not in pending["pose"]:
                        return
                    image, pose = pending["image"].pop(stamp), pending["pose"].pop(stamp)
                    cropped = None
                else:
                    cropped = pending["crop"].pop(stamp, None)
                    if cropped is None:
                        return
                    label = pending["label"].pop(stamp)
            if cropped is None:
                # Without camera_info yet the pair waits whole, and is cropped with its label.
                cropped = (
                    self._crop(camera, image, pose)
                    if camera in self._info
                    else _Uncropped(image, pose)
                )
                with self._lock:
                    label = self._pending[camera]["label"].pop(stamp, None)
                    if label is None:
                        self._pending[camera]["crop"][stamp] = cropped
                        return
            self._store(camera, stamp, cropped, label)
        except Exception as error:  # a bad sample must not stop the node
            self._sample_failed(camera, stamp, error)

    def _sample_failed(self, camera: str, stamp: int, error: Exception) -> None:
        if isinstance(error, conversions.MessageError):  # e.g. an image that fails to decode
            self._rejections.reject(
                error.cause, f"{camera}: sample of stamp {stamp} ns skipped: {error}"
            )
            return
        self.errors += 1
        self.get_logger().warning(
            f"{camera}: sample skipped: {type(error).__name__}: {error}",
            throttle_duration_sec=5,
        )

    def _crop(self, camera: str, image, pose: PointCloud2) -> _Cropped:
        """Every person of the pose2d cropped out of the image (only crops wait for a label)."""
        info = self._info.get(camera)
        if info is None:
            raise ValueError(f"no camera_info on {camera}/camera_info yet")
        points2d, confidence2d = conversions.cloud_to_pose2d(pose)
        keypoints, confidence = points2d[:, :N_H36M], confidence2d[:, :N_H36M]
        size = self._config.input_size
        crops = [crop_around(*person, size) for person in zip(keypoints, confidence)]
        crop_pixels: list[np.ndarray | None] = [None] * len(crops)
        if any(crop is not None for crop in crops):  # nobody to crop: the image is not decoded
            pixels = conversions.image_message_to_array(image, info, self._max_pixels)
            crop_pixels = [None if crop is None else crop_image(pixels, crop) for crop in crops]
        return _Cropped(
            crop_pixels,
            keypoints,
            confidence,
            conversions.camera_info_to_camera(info, camera),
        )

    def _store(self, camera: str, stamp: int, cropped: _Cropped | _Uncropped, label) -> None:
        """One sample per labelled person of ``label`` (in id order) that a pose2d row is."""
        if isinstance(cropped, _Uncropped):
            if camera not in self._info:  # all in but camera_info: the sample waits for it
                with self._lock:
                    waiting = self._pending[camera]["uncropped"]
                    waiting[stamp] = (cropped, label)
                    while len(waiting) > self.pairing_window:
                        waiting.popitem(last=False)
                return
            cropped = self._crop(camera, cropped.image, cropped.pose)
        reading = conversions.read_pose3d(label)
        order = np.argsort(reading.ids, kind="stable")
        joints, confidence = reading.points[order], reading.confidence[order]
        rows = match_labels_to_poses(
            joints, confidence, cropped.camera, cropped.keypoints, cropped.confidence
        )
        for person, row in enumerate(rows):
            if row < 0:
                self.skipped[_NO_MATCH] += 1
                continue
            try:
                sample = build_sample(
                    cropped.keypoints[row],
                    cropped.confidence[row],
                    joints[person],
                    confidence[person],
                    cropped.camera,
                    self._config.input_size,
                )
            except SampleSkippedError as skip:
                self.skipped[skip.reason] += 1
                continue
            # build_sample crops the same keypoints as _crop did: crops[row] is its crop
            self.store.append(
                cropped.crops[row],
                sample,
                self.cameras.index(camera),
                stamp,
                cropped.camera.K,
            )

    # ------------------------------------------------------------ training

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """training_enabled, max_steps and min_samples change at run time (the rest is
        declared read-only, so rclpy refuses it before this is called)."""
        changes = {}
        for parameter in parameters:
            if parameter.name not in RUNTIME_SETTINGS:
                continue
            value = parameter.value
            if not isinstance(value, type(getattr(self, parameter.name))) or (
                isinstance(value, int) and not isinstance(value, bool) and value < 0
            ):
                return SetParametersResult(
                    successful=False, reason=f"{parameter.name} = {value!r} is not valid"
                )
            changes[parameter.name] = value
        for name, value in changes.items():
            setattr(self, name, value)
        if "max_steps" in changes:
            self._done.clear()  # a new budget: trained and saved again when it is reached
            if isinstance(self.trainer, LifterTrainer):
                self.trainer.total_steps = self.max_steps or None
        return SetParametersResult(successful=True)

    @property
    def _made_trainer(self) -> OnlineTrainer | LifterTrainer:
        """The worker's trainer: __init__ returns only once the worker has made it."""
        assert self.trainer is not None
        return self.trainer

    @property
    def done(self) -> bool:
        """Whether ``max_steps`` are trained and their checkpoint written."""
        return self._done.is_set()

    def _train(self, run: str, batch_size: int, device: str) -> None:
        # The model is made (and resumed) in this thread: once another thread had run a torch
        # op, torch ran this thread's work on one core of two (measured for the inference node).
        trainer: OnlineTrainer | LifterTrainer
        lifting: StoreSamples | None
        try:
            if self.model_kind == "lifter":
                # The lifter's matrices are small: one thread does a step as fast as two on a
                # quiet machine (29 ms), and two threads of a busy one wait on each other (0.45
                # s a step measured beside another training job).
                torch.set_num_threads(1)
                # with a step budget the rate decays over it (cosine), else it stays constant
                budget = self.max_steps or None
                trainer = LifterTrainer(run, device=device, total_steps=budget)
                lifting = StoreSamples(self.store, self._config.input_size)
            else:
                trainer = OnlineTrainer(
                    self.store,
                    run,
                    self._config,
                    batch_size=batch_size,
                    device=device,
                    init_checkpoint=self.settings.init_checkpoint or None,
                )
                lifting = None
            self.trainer = trainer
        except Exception as error:  # reported by __init__: the node does not start
            self._start_error = error
            return
        finally:
            self._ready.set()
        last_save = time.monotonic()
        self._saved_step = trainer.step_count  # a resumed run starts where its file was
        while not self._stop.is_set():
            if self.max_steps and trainer.step_count >= self.max_steps:
                if not self._done.is_set() or self._save_requested.is_set():
                    self._save()
                if not self._done.is_set():
                    self.get_logger().info(f"trained {self.max_steps} steps (max_steps)")
                    self._done.set()
                self._stop.wait(0.5)
                continue
            if not self.training_enabled or len(self.store) < max(
                self.min_samples, trainer.min_samples
            ):
                self.idle_passes += 1
                self._stop.wait(0.5)
                continue
            try:
                grown = lifting.refresh() if lifting is not None else None
                if grown is not None:
                    assert isinstance(trainer, LifterTrainer)  # made with the lifting samples
                    trainer.set_samples(grown)
                trainer.step()
            except Exception as error:
                self.errors += 1
                self.get_logger().error(f"training step failed: {error}", throttle_duration_sec=5)
                self._stop.wait(1.0)
                continue
            if (
                self._save_requested.is_set()
                or time.monotonic() - last_save > self.settings.checkpoint_period_s
            ):
                self._save()
                last_save = time.monotonic()
        if trainer.step_count != self._saved_step:  # Ctrl-C or SIGTERM: keep every step
            self._save()

    def _save(self) -> None:
        self._save_requested.clear()
        trainer = self._made_trainer
        try:
            trainer.save()
        except (CheckpointError, OSError) as error:  # the last good checkpoint stays
            self.errors += 1
            self.get_logger().error(f"checkpoint not written: {error}")
            return
        self._saved_step = trainer.step_count
        self.checkpoints += 1
        self.get_logger().info(f"checkpoint at step {trainer.step_count}")

    def _on_save(self, request, response):
        self._save_requested.set()
        response.success = True
        step = self._made_trainer.step_count
        response.message = f"a checkpoint will be written after step {step}"
        return response

    def _training_state(self) -> str:
        if self.done:
            return "done"
        return "training" if self.training_enabled else "collecting"

    def _publish_diagnostics(self) -> None:
        trainer = self._made_trainer
        values = {
            "state": self._training_state(),
            "step": trainer.step_count,
            "max_steps": self.max_steps,
            "batch_size": trainer.batch_size,
            "model_kind": self.model_kind,
            "samples_needed": max(self.min_samples, trainer.min_samples),
            **{f"received_{kind}": count for kind, count in self.received.items()},
            "loss": round(trainer.last_loss, 6),
            "skipped_steps": trainer.skipped_steps,
            "labels_without_pelvis": self.skipped["no_pelvis"],
            "labels_without_crop": self.skipped["no_crop"],
            "labels_without_pose2d": self.skipped[_NO_MATCH],
            "images_per_s": round(trainer.images_per_s, 2),
            "samples": len(self.store),
            "checkpoint": str(trainer.checkpoint),
            "checkpoints": self.checkpoints,
            "errors": self.errors,
            **self._rejections.diagnostic_values(),
        }
        publish_status(
            self,
            self._diagnostics,
            "epipose/trainer",
            f"step {trainer.step_count}, {len(self.store)} samples",
            values,
            warn=self.errors > 0,
        )

    def destroy_node(self) -> None:
        """Stop training (waiting 30 s at most for the step under way and the checkpoint of
        the step reached), then destroy the node."""
        self._stop.set()
        self._worker.join(timeout=30)
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    """``ros2 run epipose_ros trainer_node``."""
    spin_node(TrainerNode, args)


if __name__ == "__main__":
    main()
