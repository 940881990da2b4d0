"""Inference node: one camera's images (or only its 2D poses) in, the monocular 3D skeleton out.

Serves both monocular model kinds, by what ``checkpoint`` holds. The image network
(``IntegralPoseNet``) subscribes to ``<camera>/image_raw`` (or ``/compressed``),
``<camera>/camera_info`` and ``<camera>/pose2d``, and crops every person around the pose2d of
the image's own stamp; the keypoint lifter (``KeypointLifter``) needs only the pose2d and
camera_info. Either runs in a worker thread behind a drop-oldest queue and publishes
``<camera>/pose3d`` (PointCloud2 ``x, y, z, confidence, id`` in metres in the camera's optical
frame, the scale from ``person_height``) and ``<camera>/skeleton`` (MarkerArray) for every
person of the frame's pose2d: one row per person in the order of its pose2d track id, which is
the row's id, all of a frame's people lifted (or cropped and run) in one batched forward.
Its worker checks ``checkpoint`` every ``reload_period_s`` and loads a newer one (a trainer
writes them atomically); a checkpoint that fails to load is reported and the current model
kept. With ``left_right_continuity`` (on by default) the lifter's 2D poses first go through
``epipose_core.people.left_right_continuity``: a sudden left/right swap of a person from one
frame to the next (BlazePose reading them as turned away) is undone. With ``refinement`` set to
a file from ``epipose refine``, the paper's refinement unit
corrects each pose before it is published.

``backend`` picks what runs the model: ``torch`` (the default; ``checkpoint`` is a torch
checkpoint) or ``onnxruntime`` (``checkpoint`` is an ``epipose export`` .onnx file, on ONNX
Runtime's CPU provider, or CUDA for ``device`` cuda[:N]). Both reload a newer file the same
way (``epipose export`` writes atomically), and both hand the refinement unit, which stays in
torch, the same poses.

A frame gives no skeleton, rather than an old or a broken one, when its pose2d does not come
(image network) or holds nobody; a person gives none when it has too few keypoints for a crop
or the model's output for it is not finite, and the frame's other people are published without
it (a frame left with nobody is not published). Each is counted in /diagnostics (``skipped_*``,
per frame or per person) and warned about once. Malformed input (a cloud or image that does
not convert, an invalid stamp, a camera_info without valid intrinsics) is refused where it
arrives, counted as ``rejected_<cause>`` and warned about once per cause and then at most
every 10 s; a refused camera_info leaves the last good one in use.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, PointCloud2
from visualization_msgs.msg import MarkerArray

from epipose_core.cameras.camera import Camera
from epipose_core.models import (
    CheckpointError,
    ModelConfig,
    MonocularModel,
    lifter_inputs,
    load_checkpoint,
    normalise_image,
)
from epipose_core.models.export import OnnxPredictor, load_onnx
from epipose_core.models.frozen import FrozenModel, freeze_for_inference
from epipose_core.models.refinement import RefinementNet, load_refinement, refine
from epipose_core.models.settings import InferenceSettings
from epipose_core.people.left_right_continuity import LeftRightContinuity
from epipose_core.people.one_person import N_H36M
from epipose_core.people.smoothing import OneEuroSettings, PoseSmoother
from epipose_core.training.targets import (
    Crop,
    crop_around,
    crop_image,
    joints_from_targets,
    metric_root_depth,
)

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
from ..work_queue import DropOldestQueue

__all__ = ["InferenceNode", "main"]

_POSES_KEPT = 120
_SKIP_CAUSES = {
    "no_pose2d": "no pose2d came with the image's stamp",
    "nobody": "its pose2d holds nobody",
    "no_crop": "a person has too few keypoints for a crop",
    "non_finite": "the model gave a non-finite pose for a person",
}


# What the node serves: an ``epipose export`` file, or a torch checkpoint frozen or eager.
_Model = OnnxPredictor | FrozenModel | MonocularModel


class _Person(NamedTuple):
    """One person of a frame's pose2d, on the way to the model: keypoints (17, 2) in image
    pixels, their (17,) confidences and the crop around them."""

    track_id: int
    keypoints: np.ndarray
    confidence: np.ndarray
    crop: Crop


class _SkippedFrameError(Exception):
    """A frame that gives no skeleton; ``cause`` is a key of _SKIP_CAUSES."""

    def __init__(self, cause: str):
        super().__init__(_SKIP_CAUSES[cause])
        self.cause = cause


class InferenceNode(Node):
    """Runs the monocular model on one camera and publishes its people's 3D skeletons."""

    def __init__(self, **node_options):
        super().__init__("inference", **node_options)
        self.settings = declare_config(self, InferenceSettings)
        self.camera, self.backend = self.settings.camera, self.settings.backend
        self.checkpoint = Path(self.settings.checkpoint)
        self.person_height = self.settings.person_height
        # onnxruntime has providers of its own: it checks the device when it opens the file
        self.device = declare_device(
            self, "where the model runs: 'cpu' or 'cuda[:N]'", check_now=self.backend == "torch"
        )
        images = declare_image_input(self)
        self._max_pixels = images.max_pixels
        refinement = self.settings.refinement
        period = self.settings.reload_period_s
        smoothing = declare_config(self, OneEuroSettings)
        self._smoother = PoseSmoother(smoothing) if self.settings.smoothing else None
        self._continuity = LeftRightContinuity() if self.settings.left_right_continuity else None
        diagnostics_period = declare_diagnostics_period(self)
        self._rejections = RejectionLog(self.get_logger())
        self._model_lock = threading.Lock()
        self._model: _Model | None = None
        self._loaded_mtime: int | None = None
        self._load_error = f"{self.checkpoint}: not loaded yet"
        self.reloads, self.published, self.errors = 0, 0, 0
        self.people_published = 0  # pose3d rows, over the ``published`` frames
        self.skipped = dict.fromkeys(_SKIP_CAUSES, 0)
        self._forward_s = 0.0  # model time over the published frames, for diagnostics
        self._reload_period_s = period
        self._queue: DropOldestQueue = DropOldestQueue(2)
        self._refinement: RefinementNet | None = None
        model = self._start_worker(refinement)
        if model is None:
            raise ValueError(f"cannot start: {self._load_error}")
        # The last good camera_info and its Camera, replaced as one (the worker reads both).
        self._intrinsics: tuple[CameraInfo, Camera] | None = None
        # stamp -> (points (P, K, 2), confidence (P, K), track ids (P,)) of the pose2d
        self._poses: OrderedDict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
        self._poses_ready = threading.Condition()
        self.kind = model.kind  # a reload of the other kind is refused
        if self.kind == "image":
            self.create_subscription(
                images.message_type,
                f"{self.camera}/{images.topic_suffix}",
                self._on_image,
                images.qos,
            )
        self.create_subscription(
            CameraInfo, f"{self.camera}/camera_info", self._on_camera_info, SENSOR_QOS
        )
        self.create_subscription(PointCloud2, f"{self.camera}/pose2d", self._on_pose2d, RESULT_QOS)
        self._pose3d = self.create_publisher(PointCloud2, f"{self.camera}/pose3d", RESULT_QOS)
        self._skeleton = self.create_publisher(MarkerArray, f"{self.camera}/skeleton", 10)
        self._diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(diagnostics_period, self._publish_diagnostics)

    # ------------------------------------------------------------ model

    def _start_worker(self, refinement: str) -> _Model | None:
        """Start the worker and wait for its first load: the model, or None if it failed."""
        self._ready = threading.Event()
        self._worker = threading.Thread(
            target=self._work, args=(refinement,), name="inference", daemon=True
        )
        self._worker.start()
        self._ready.wait()
        return self._model

    def _load_if_newer(self) -> None:
        try:
            mtime = self.checkpoint.stat().st_mtime_ns
        except OSError as error:
            self._load_error = f"{self.checkpoint}: {error.strerror}"
            return
        if mtime == self._loaded_mtime:
            return
        model: _Model
        try:
            if self.backend == "onnxruntime":
                model = load_onnx(self.checkpoint, device=self.device)
            else:
                # served as one frozen graph: its forward does not wait for the GIL while
                # the executor thread handles messages (see epipose_core.models.frozen)
                model = freeze_for_inference(
                    load_checkpoint(self.checkpoint, map_location=self.device)
                )
        except CheckpointError as error:
            self._load_error = str(error)
            self._loaded_mtime = mtime  # report a bad file once, not every period
            self.get_logger().error(f"keeping the current model: {error}")
            return
        current = self._model.kind if self._model is not None else model.kind
        if model.kind != current:
            self._load_error = (
                f"{self.checkpoint}: a {model.kind} model, but this node serves a {current} "
                "model; start it again to change kinds"
            )
            self._loaded_mtime = mtime
            self.get_logger().error(self._load_error)
            return
        if model.config.n_joints != N_H36M or getattr(model.config, "depth_bins", 2) < 2:
            self._load_error = f"{self.checkpoint}: not a 17-joint 3D model ({model.config})"
            self._loaded_mtime = mtime
            self.get_logger().error(self._load_error)
            return
        with self._model_lock:
            self._model, self._loaded_mtime = model, mtime
        self.reloads += 1
        runs = (
            "onnxruntime"
            if self.backend == "onnxruntime"
            else ("torch, frozen graph" if isinstance(model, FrozenModel) else "torch, eager")
        )
        self.get_logger().info(
            f"loaded {self.checkpoint} ({model.kind} on {runs}: {model.config})"
        )

    # ------------------------------------------------------------ input

    def _on_pose2d(self, message: PointCloud2) -> None:
        read = self._rejections.read_pose(
            f"{self.camera}/pose2d",
            message,
            check=lambda pose: conversions.check_keypoint_count(pose.points),
        )
        if read is None:
            return
        stamp_ns, reading = read
        if self.kind == "lifter":  # the lifter needs nothing else: straight to the model
            self._queue.put((message.header, reading.points, reading.confidence, reading.ids))
            return
        with self._poses_ready:
            self._poses[stamp_ns] = (reading.points, reading.confidence, reading.ids)
            while len(self._poses) > _POSES_KEPT:
                self._poses.popitem(last=False)
            self._poses_ready.notify_all()

    def _on_image(self, message) -> None:
        """Checks what it can without decoding (layout, or a compressed header's format and
        size), so that a broken image is refused here rather than after a wait for its pose."""
        try:
            conversions.message_stamp_ns(message.header)
            conversions.check_image_message(message, self._info, self._max_pixels)
        except conversions.MessageError as error:
            self._rejections.reject(error.cause, f"{self.camera} image ignored: {error}")
            return
        self._queue.put(message)

    def _on_camera_info(self, message: CameraInfo) -> None:
        camera = self._rejections.camera_info(self.camera, message)
        if camera is None:
            return
        with self._poses_ready:
            self._intrinsics = (message, camera)
            self._poses_ready.notify_all()

    @property
    def _info(self) -> CameraInfo | None:
        return None if self._intrinsics is None else self._intrinsics[0]

    def _pose_for(self, stamp_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pose2d with exactly this stamp (waiting briefly for it), or _SkippedFrameError."""
        with self._poses_ready:
            self._poses_ready.wait_for(lambda: stamp_ns in self._poses, self.settings.input_wait_s)
            pose = self._poses.pop(stamp_ns, None)
        if pose is None:
            raise _SkippedFrameError("no_pose2d")
        return pose

    # ------------------------------------------------------------ worker

    def _work(self, refinement: str) -> None:
        # Every torch (and onnxruntime) call of this node is made in this thread: once another
        # thread had run
        # a torch op, torch ran this thread's forward on one core instead of two (28 vs 49
        # frames/s for ResNet-18 at 128 px on 2 cores, measured).
        try:
            self._refinement = load_refinement(refinement, N_H36M) if refinement else None
            self._load_if_newer()
        except ValueError as error:
            self._load_error = str(error)
            self._model = None
        finally:
            self._ready.set()
        if self._model is None:
            return
        next_check = time.monotonic() + self._reload_period_s
        while not self._queue.closed:
            if time.monotonic() >= next_check:
                self._load_if_newer()
                next_check = time.monotonic() + self._reload_period_s
            message = self._queue.get(timeout=min(0.2, self._reload_period_s))
            if message is None:
                continue
            try:
                self._infer(message)
            except _SkippedFrameError as skip:
                self._skip(skip)
            except conversions.MessageError as error:  # found only once decoded
                self._rejections.reject(error.cause, f"{self.camera} image ignored: {error}")
            except Exception as error:  # a bad frame must not stop the node
                self.errors += 1
                self.get_logger().warning(
                    f"frame skipped: {type(error).__name__}: {error}", throttle_duration_sec=2
                )

    def _skip(self, skip: _SkippedFrameError) -> None:
        self.skipped[skip.cause] += 1
        if self.skipped[skip.cause] == 1:  # once per cause; the count is in diagnostics
            self.get_logger().warning(f"a frame or a person gave no skeleton: {skip}")

    def _infer(self, message) -> None:
        """One image (image network) or a pose2d's (header, points, confidences, track ids)
        (lifter) to one published pose3d of every person in it, rows in track-id order."""
        with self._poses_ready:  # topics arrive in any order: give camera_info a moment
            self._poses_ready.wait_for(
                lambda: self._intrinsics is not None, self.settings.input_wait_s
            )
        if self._intrinsics is None:
            raise ValueError(f"no camera_info on {self.camera}/camera_info yet")
        info, camera = self._intrinsics
        with self._model_lock:
            model = self._model
        assert model is not None  # the worker runs only once a model loaded; none unloads it
        if model.kind == "image":
            message_header = message.header
            points, confidence, ids = self._pose_for(conversions.stamp_to_ns(message_header.stamp))
        else:
            message_header, points, confidence, ids = message
        if points.shape[0] == 0:
            raise _SkippedFrameError("nobody")
        if self._continuity is not None and model.kind == "lifter":  # the image needs none
            points, confidence, _ = self._continuity.repair(
                conversions.stamp_to_ns(message_header.stamp),
                ids,
                points[:, :N_H36M],
                confidence[:, :N_H36M],
            )
        # The lifter reads its keypoints in crop units: a crop of one unit's side.
        size = model.config.input_size if isinstance(model.config, ModelConfig) else 1
        people: list[_Person] = []  # in track-id order
        for row in np.argsort(ids, kind="stable"):
            keypoints, keypoint_confidence = points[row, :N_H36M], confidence[row, :N_H36M]
            crop = crop_around(keypoints, keypoint_confidence, size)
            if crop is None:
                self._skip(_SkippedFrameError("no_crop"))
                continue
            people.append(_Person(int(ids[row]), keypoints, keypoint_confidence, crop))
        if not people:
            return
        started = time.perf_counter()
        targets = self._forward(model, message, info, people)
        self._forward_s += time.perf_counter() - started
        published, poses = [], []
        for person, person_targets in zip(people, targets):
            if not np.isfinite(person_targets).all():
                self._skip(_SkippedFrameError("non_finite"))
                continue
            depth = metric_root_depth(person_targets, camera, person.crop, self.person_height)
            poses.append(
                joints_from_targets(person_targets, camera, person.crop, root_depth=depth)
            )
            published.append(person.track_id)
        if not poses:
            return
        joints = np.stack(poses)
        if self._refinement is not None:
            joints = refine(self._refinement, joints)
        finite = np.isfinite(joints).all(axis=(1, 2))
        for _ in range(int((~finite).sum())):
            self._skip(_SkippedFrameError("non_finite"))
        if not finite.any():
            return
        joints, published = joints[finite], np.array(published)[finite]
        if self._smoother is not None:  # by track id: each person's own filter
            stamp_ns = conversions.stamp_to_ns(message_header.stamp)
            joints = self._smoother.smooth(stamp_ns, published, joints)
        self._pose3d.publish(conversions.pose3d_to_cloud(joints, None, message_header, published))
        if self._skeleton.get_subscription_count() > 0:  # RViz's view: 0.3-0.7 ms a frame
            self._skeleton.publish(
                conversions.skeleton_markers(joints, message_header, f"epipose/{self.camera}")
            )
        self.published += 1
        self.people_published += len(joints)

    def _forward(
        self, model: _Model, message, info: CameraInfo, people: list[_Person]
    ) -> np.ndarray:
        """(P, 17, 3) the model's targets for the frame's P people in one batched forward."""
        batch: tuple[np.ndarray, ...]
        if model.kind == "image":
            pixels = conversions.image_message_to_array(message, info, self._max_pixels)
            crops = [normalise_image(crop_image(pixels, person.crop)) for person in people]
            batch = (torch.stack(crops).numpy(),)  # (P, 3, S, S)
        else:
            inputs = [
                lifter_inputs(
                    person.crop.to_crop(person.keypoints), person.confidence, person.crop.size
                )
                for person in people
            ]
            batch = tuple(np.stack(arrays) for arrays in zip(*inputs))  # (P, 17, 2), (P, 17)
        if isinstance(model, OnnxPredictor):
            return model(*batch).astype(float)
        with torch.no_grad():
            tensors = tuple(torch.from_numpy(array).to(self.device) for array in batch)
            return model(*tensors).cpu().numpy().astype(float)

    def _publish_diagnostics(self) -> None:
        values = {
            "published": self.published,
            "published_people": self.people_published,
            "dropped_oldest": self._queue.dropped,
            "errors": self.errors,
            **{f"skipped_{cause}": count for cause, count in self.skipped.items()},
            **self._rejections.diagnostic_values(),
            "reloads": self.reloads,
            "left_right_undone": sum(self._continuity.undone.values()) if self._continuity else 0,
            "model_kind": self.kind,
            "backend": self.backend,
            "checkpoint": str(self.checkpoint),
            "forward_ms": round(1000 * self._forward_s / max(1, self.published), 2),
        }
        publish_status(
            self,
            self._diagnostics,
            f"epipose/inference/{self.camera}",
            f"{self.published} skeletons",
            values,
            warn=self.errors > 0,
        )

    def destroy_node(self) -> None:
        """Stop the worker (5 s at most), then destroy the node."""
        self._queue.close()
        self._worker.join(timeout=5)
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    """``ros2 run epipose_ros inference_node``."""
    spin_node(InferenceNode, args)


if __name__ == "__main__":
    main()
