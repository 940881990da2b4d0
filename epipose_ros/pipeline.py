"""``epipose pipeline BAG --out OUT.mcap``: the four nodes over real DDS, fed by a bag, recorded.

Two passes over the bag. The first plays every camera through the detector, calibration and
trainer nodes: the rig calibrates itself, labels the frames, and the trainer stores image crops
with their pseudo-labels and trains ``train_steps`` steps. The second plays one camera (by
default the last, which the trainer then never sees) through the detector and the inference
node, which loads the trainer's checkpoint and publishes ``<cam>/pose3d`` and ``<cam>/skeleton``.
All nodes, a bag player and a recorder run composed in one process on one executor; they talk
over DDS like separate processes would (rclpy has no intra-process shortcut). By default the
player moves in lockstep with the node it feeds, so an offline run loses no frame however slow
the model; ``rate`` > 0 replays the first pass with the recorded timing instead, the way a live
rig would deliver it.
"""

from __future__ import annotations

import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rclpy
import yaml
from geometry_msgs.msg import PoseArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger
from tqdm import tqdm

from epipose_core.detectors import backend_named

from . import conversions
from .calibration_node import CalibrationNode
from .detector_node import DetectorNode
from .inference_node import InferenceNode
from .offline import BagRig, read_rig, rotation_report
from .pipeline_report import PipelineSummary, label_errors, monocular_errors
from .player import BagPlayer
from .qos import LATCHED_QOS, RESULT_QOS
from .recorder import BagRecorder
from .recordings import GROUND_TRUTH_TOPIC, REFERENCE_TOPIC
from .trainer_node import TrainerNode

__all__ = ["PipelineOptions", "PipelineSummary", "run_pipeline"]

_WAIT_S = 30.0
_STEP_TIMEOUT_S = 120.0  # one training step on a slow CPU, with room


DEFAULT_TRAIN_STEPS = {"lifter": 4000, "image": 40}


@dataclass(frozen=True)
class PipelineOptions:
    """Settings of one pipeline run.

    Attributes:
        detector: 'auto' (ground_truth when the bag has ground truth, else mediapipe),
            'mediapipe', 'ground_truth' or 'torch'.
        rate: 0 for lockstep with the detector, else the replay speed factor.
        params_file: a ROS params YAML (config/epipose.yaml) for the nodes.
        calibration_file: where the calibration node writes its result.
        extrinsics_file: a known calibration: no self-calibration.
        noise_px: pixel noise of the ground_truth detector.
        record_images: also copy the images into OUT (large).
        checkpoint: the 2D checkpoint of the 'torch' detector.
        learn: run the trainer and inference nodes (False: detect and calibrate only).
        model_kind: 'lifter' or 'image' (None: the params file's trainer.model_kind, else the
            trainer node's default, the lifter).
        train_steps: the trainer's steps before the inference pass (None: 4000 for the lifter,
            whose steps take milliseconds, 40 for the image network).
        init_checkpoint: the image network's starting weights (the trainer's init_checkpoint).
        inference_camera: the camera the monocular model runs on (default: the last one,
            held out of training when the rig has three or more cameras).
        training_dir: the trainer's store and checkpoints (default: OUT's name + '_training'
            beside it; a run replaces what an earlier run left there).
    """

    detector: str = "auto"
    rate: float = 0.0
    params_file: str | None = None
    calibration_file: str | None = None
    extrinsics_file: str | None = None
    noise_px: float = 1.0
    record_images: bool = False
    checkpoint: str | None = None
    learn: bool = True
    model_kind: str | None = None
    train_steps: int | None = None
    init_checkpoint: str | None = None
    inference_camera: str | None = None
    training_dir: str | None = None


class _Monitor(Node):
    """Counts what the nodes publish, for lockstep and for the summary."""

    def __init__(self, cameras: list[str], inference_camera: str | None, **node_options):
        super().__init__("epipose_pipeline_monitor", **node_options)
        self.poses = 0
        self.labels: dict[int, np.ndarray] = {}
        self.skeletons: dict[int, np.ndarray] = {}
        self.extrinsics: PoseArray | None = None
        self._lock = threading.Lock()
        for camera in cameras:
            self.create_subscription(PointCloud2, f"/{camera}/pose2d", self._on_pose, RESULT_QOS)
        self.create_subscription(
            PointCloud2, f"/{cameras[0]}/pose3d_label", self._on_label, RESULT_QOS
        )
        if inference_camera:
            self.create_subscription(
                PointCloud2, f"/{inference_camera}/pose3d", self._on_skeleton, RESULT_QOS
            )
        self.create_subscription(
            PoseArray, "/epipose/extrinsics", self._on_extrinsics, LATCHED_QOS
        )

    def _on_pose(self, message: PointCloud2) -> None:
        with self._lock:
            self.poses += 1

    def _on_label(self, message: PointCloud2) -> None:
        self.labels[conversions.stamp_to_ns(message.header.stamp)] = _first_person(message)

    def _on_skeleton(self, message: PointCloud2) -> None:
        self.skeletons[conversions.stamp_to_ns(message.header.stamp)] = _first_person(message)

    def _on_extrinsics(self, message: PoseArray) -> None:
        self.extrinsics = message


def _first_person(message: PointCloud2) -> np.ndarray:
    """(17, 3) the first person's joints of a pose3d cloud, NaN where confidence is 0."""
    points, confidence = conversions.cloud_to_pose3d(message)
    return np.where(confidence[..., None] > 0, points, np.nan)[0]


class _Lockstep:
    """A player's pace: before each image, wait until the node it feeds has answered all but
    ``window`` of the images sent so far (10 s at most), so an offline replay loses no frame
    however slow the node is."""

    def __init__(self, images, answered, window: int, who: str, logger, progress):
        self.images, self.answered, self.window = set(images), answered, window
        self.who, self.logger, self.progress = who, logger, progress
        self.sent = 0

    def __call__(self, log_time_ns: int, topic: str) -> None:
        if topic not in self.images:
            return
        if not _wait(lambda: self.answered() >= self.sent - self.window, timeout_s=10):
            self.logger.warning(f"the {self.who} did not answer for 10 s; going on")
        self.sent += 1
        self.progress.update(1)


def _wait(condition, timeout_s: float = _WAIT_S, period_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(period_s)
    return True


def _configured(params_file: str | None, node: str, name: str):
    """The value a params YAML sets for ``node``'s ``name`` (or for every node, '/**'), or None."""
    if not params_file:
        return None
    content = yaml.safe_load(Path(params_file).read_text()) or {}
    for key in (node, "/**"):
        value = ((content.get(key) or {}).get("ros__parameters") or {}).get(name)
        if value is not None:
            return value
    return None


def _recorded_topics(rig: BagRig, record_images: bool) -> list[str]:
    topics = [
        "/epipose/extrinsics",
        "/epipose/skeleton",
        "/diagnostics",
        GROUND_TRUTH_TOPIC,
        REFERENCE_TOPIC,
    ]
    for camera in rig.names:
        topics += [f"/{camera}/{name}" for name in ("pose2d", "pose3d_label", "camera_info")]
        topics += [f"/{camera}/pose3d", f"/{camera}/skeleton"]
    return topics + (rig.image_topics if record_images else [])


class _Session:
    """The nodes of one run on one executor spinning in a thread; :meth:`close` ends them."""

    def __init__(self, context: Context):
        self.context = context
        self.executor = SingleThreadedExecutor(context=context)
        self.nodes: list[Node] = []
        self._spinner: threading.Thread | None = None

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        if self._spinner is None:
            self._spinner = threading.Thread(target=self.executor.spin, daemon=True)
            self._spinner.start()
        return node

    def remove(self, node: Node) -> None:
        """Take a node off the executor and destroy it (it has done its part)."""
        self.executor.remove_node(node)
        self.nodes.remove(node)
        node.destroy_node()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=5)
        for node in reversed(self.nodes):
            node.destroy_node()  # the recorder's closes OUT: nothing received is lost
        rclpy.try_shutdown(context=self.context)


def run_pipeline(bag: str | Path, out: str | Path, options: PipelineOptions) -> PipelineSummary:
    """Play ``bag`` through the nodes, record their output into ``out``; returns the summary."""
    started = time.perf_counter()
    rig = read_rig(bag)
    backend = _backend(bag, rig, options)
    inference_camera = _inference_camera(rig, options) if options.learn else None
    folder = _fresh_training_dir(out, options) if options.learn else None
    ros_arguments = (
        ["--ros-args", "--params-file", options.params_file] if options.params_file else []
    )
    context = Context()
    rclpy.init(args=ros_arguments, context=context)
    session = _Session(context)
    try:
        detector = session.add(
            DetectorNode(
                context=context, parameter_overrides=_detector_overrides(rig, backend, options)
            )
        )
        calibration = session.add(
            CalibrationNode(
                context=context, parameter_overrides=_calibration_overrides(rig, options)
            )
        )
        trainer = None
        if folder is not None:
            trainer = session.add(
                TrainerNode(
                    context=context,
                    parameter_overrides=_trainer_overrides(rig, inference_camera, folder, options),
                )
            )
        monitor = session.add(_Monitor(rig.names, inference_camera, context=context))
        recorder = session.add(
            BagRecorder(
                out,
                _recorded_topics(rig, options.record_images),
                queue_depth=1000,
                context=context,
            )
        )
        summary = _first_pass(
            session, bag, out, rig, backend, options, detector, calibration, monitor, recorder
        )
        if trainer is not None:
            summary.training = _train(trainer, calibration.counts["label_messages"], options)
            session.remove(calibration)
            session.remove(trainer)
            if "error" not in summary.training:
                summary.monocular = _inference_pass(
                    session,
                    bag,
                    rig,
                    backend,
                    inference_camera,
                    summary.training,
                    monitor,
                    recorder,
                )
    finally:
        session.close()
    summary.seconds = time.perf_counter() - started
    Path(out).with_suffix(".summary.json").write_text(summary.to_json())
    return summary


def _backend(bag: str | Path, rig: BagRig, options: PipelineOptions) -> str:
    backend = options.detector
    if backend == "auto":
        backend = "ground_truth" if rig.ground_truth and rig.reference else "mediapipe"
    chosen = backend_named(backend)
    if chosen.needs_truth and not (rig.ground_truth and rig.reference):
        raise ValueError(f"{bag} has no ground truth for the {backend} detector")
    if chosen.needs_checkpoint and not options.checkpoint:
        raise ValueError(f"--detector {backend} needs --checkpoint (a 2D model file)")
    return backend


def _inference_camera(rig: BagRig, options: PipelineOptions) -> str:
    camera = options.inference_camera or rig.names[-1]
    if camera not in rig.names:
        raise ValueError(f"inference camera '{camera}' is not in the bag; it has {rig.names}")
    return camera


def _training_cameras(rig: BagRig, inference_camera: str | None) -> list[str]:
    """Every camera but the inference one, when that leaves two to learn from."""
    others = [name for name in rig.names if name != inference_camera]
    return others if len(others) >= 2 else rig.names


def _fresh_training_dir(out: str | Path, options: PipelineOptions) -> Path:
    out = Path(out)
    folder = Path(options.training_dir or out.with_name(f"{out.stem}_training"))
    if folder.exists():
        if any(path.name not in ("dataset", "run") for path in folder.iterdir()):
            raise ValueError(
                f"{folder} exists and holds more than an epipose training run; "
                "give another --training-dir"
            )
        shutil.rmtree(folder)
    return folder


def _detector_overrides(rig: BagRig, backend: str, options: PipelineOptions) -> list[Parameter]:
    return [
        Parameter("cameras", value=rig.names),
        Parameter("backend", value=backend),
        Parameter("image_transport", value="compressed" if rig.compressed else "raw"),
        Parameter("reliable_images", value=True),
        Parameter("noise_px", value=float(options.noise_px)),
        Parameter("checkpoint", value=str(options.checkpoint or "")),
    ]


def _calibration_overrides(rig: BagRig, options: PipelineOptions) -> list[Parameter]:
    overrides = [Parameter("cameras", value=rig.names)]
    if _configured(options.params_file, "calibration", "min_frames") is None:
        # Calibrate once most of a short bag is in, not after a fixed count it never reaches.
        overrides.append(Parameter("min_frames", value=max(2, min(300, int(0.9 * rig.frames)))))
    for name, value in (
        ("calibration_file", options.calibration_file),
        ("extrinsics_file", options.extrinsics_file),
    ):
        if value:
            overrides.append(Parameter(name, value=str(value)))
    return overrides


def _trainer_overrides(
    rig: BagRig, inference_camera: str | None, folder: Path, options: PipelineOptions
) -> list[Parameter]:
    return [
        Parameter("cameras", value=_training_cameras(rig, inference_camera)),
        Parameter("dataset_dir", value=str(folder / "dataset")),
        Parameter("run_dir", value=str(folder / "run")),
        Parameter("image_transport", value="compressed" if rig.compressed else "raw"),
        Parameter("reliable_images", value=True),
        Parameter("model_kind", value=_model_kind(options)),
        Parameter("max_steps", value=_train_steps(options)),
        *(
            [Parameter("init_checkpoint", value=str(options.init_checkpoint))]
            if options.init_checkpoint
            else []
        ),
        # Labels come after calibration: a crop may wait for its label as long as the
        # calibration node keeps frames in its backlog (the trainer keeps crops, not images).
        Parameter("pairing_window", value=min(rig.frames, _backlog(options)) + 10),
        # Collect the whole first pass, then train on all of it.
        Parameter("training_enabled", value=False),
    ]


def _model_kind(options: PipelineOptions) -> str:
    return (
        options.model_kind or _configured(options.params_file, "trainer", "model_kind") or "lifter"
    )


def _train_steps(options: PipelineOptions) -> int:
    if options.train_steps is not None:
        return int(options.train_steps)
    return DEFAULT_TRAIN_STEPS[_model_kind(options)]


def _backlog(options: PipelineOptions) -> int:
    """The calibration node's backlog: the frames it labels once it has calibrated."""
    value = _configured(options.params_file, "calibration", "backlog")
    return CalibrationNode.DEFAULT_BACKLOG if value is None else int(value)


def _first_pass(
    session: _Session,
    bag: str | Path,
    out: str | Path,
    rig: BagRig,
    backend: str,
    options: PipelineOptions,
    detector: DetectorNode,
    calibration: CalibrationNode,
    monitor: _Monitor,
    recorder: BagRecorder,
) -> PipelineSummary:
    """Every camera through detection, calibration and labelling; the summary so far."""
    cameras = rig.names
    progress = tqdm(total=rig.frames * len(cameras), desc="pipeline", unit="image")
    pace = _Lockstep(
        rig.image_topics,
        lambda: monitor.poses,
        2 * len(cameras) - 1,  # the detector's queue holds 2 frames per camera
        "detector",
        monitor.get_logger(),
        progress,
    )

    player = session.add(
        BagPlayer(
            bag,
            rate=options.rate or 1.0,
            pace=None if options.rate else pace,
            context=session.context,
        )
    )
    # Start only once every subscriber is matched: DDS would drop what comes before.
    recorded = set(_recorded_topics(rig, options.record_images))
    wanted = {topic for topic in recorded if topic in set(player.topics) or "/pose2d" in topic}
    wanted |= {topic for topic in recorded if "/pose3d_label" in topic}
    _wait(lambda: wanted <= set(recorder.recorded_topics), timeout_s=10)
    _wait(lambda: all(player.count_subscribers(topic) > 0 for topic in player.topics), 10)
    player.play()
    sent_total = pace.sent if not options.rate else rig.frames * len(cameras)
    _wait(lambda: detector.stats()["handled"] >= sent_total, timeout_s=120)
    _wait(lambda: calibration.counts["poses"] >= detector.stats()["published"])
    progress.close()
    calibration.finish()
    if calibration.calibrated_cameras is None:
        _trigger_recalibration(monitor)
    _wait(lambda: not calibration.busy, timeout_s=600)
    if calibration.calibrated_cameras is not None:
        _wait(lambda: monitor.extrinsics is not None, 5)
    label_topics = [f"/{camera}/pose3d_label" for camera in cameras]
    _wait(
        lambda: (
            sum(recorder.message_counts.get(topic, 0) for topic in label_topics)
            >= calibration.counts["label_messages"]
        )
    )
    summary = PipelineSummary(
        str(bag),
        str(out),
        backend,
        cameras,
        rig.frames,
        0.0,
        detector.stats(),
        calibration.quality,
        dict(calibration.counts),
    )
    if monitor.extrinsics is not None and rig.reference is not None:
        extrinsics = conversions.pose_array_to_extrinsics(monitor.extrinsics)
        estimated = [
            camera.with_pose(R, t) for camera, (R, t) in zip(rig.cameras, extrinsics, strict=True)
        ]
        summary.against_reference = rotation_report(estimated, rig.reference)
    summary.against_ground_truth = label_errors(dict(monitor.labels), rig)
    return summary


def _train(trainer: TrainerNode, label_messages: int, options: PipelineOptions) -> dict:
    """Let the trainer learn ``train_steps`` from what it stored; what it did, or 'error'."""
    # The trainer hears the same labels the recorder wrote (one executor, one DDS graph).
    _wait(lambda: trainer.received["label"] >= label_messages, timeout_s=10)
    needed = max(trainer.min_samples, trainer.trainer.min_samples)
    samples = len(trainer.store)
    if samples < needed:
        return {
            "error": f"{samples} samples stored (images with a pose2d and a label), training "
            f"needs {needed} (min_samples / batch_size): a longer bag, or lower min_samples"
        }
    begun = time.perf_counter()
    (result,) = trainer.set_parameters([Parameter("training_enabled", value=True)])
    if not result.successful:
        return {"error": f"the trainer refused training_enabled: {result.reason}"}
    progress = tqdm(total=_train_steps(options), desc="training", unit="step")
    last_step, last_change = 0, time.monotonic()
    while not trainer.done:
        step = trainer.trainer.step_count
        if step != last_step:
            progress.update(step - last_step)
            last_step, last_change = step, time.monotonic()
        elif time.monotonic() - last_change > _STEP_TIMEOUT_S:
            progress.close()
            return {"error": f"training made no step for {_STEP_TIMEOUT_S:.0f} s (see its log)"}
        time.sleep(0.2)
    progress.update(trainer.trainer.step_count - last_step)
    progress.close()
    return {
        "steps": trainer.trainer.step_count,
        "batch_size": trainer.trainer.batch_size,
        "model_kind": trainer.model_kind,
        "skipped_steps": trainer.trainer.skipped_steps,
        "samples": samples,
        "cameras": list(trainer.cameras),
        "seconds": time.perf_counter() - begun,
        "loss": trainer.trainer.last_loss,
        "checkpoint": str(trainer.trainer.checkpoint),
    }


def _inference_pass(
    session: _Session,
    bag: str | Path,
    rig: BagRig,
    backend: str,
    camera: str,
    training: dict,
    monitor: _Monitor,
    recorder: BagRecorder,
) -> dict:
    """One camera through the detector and the inference node; its errors vs ground truth."""
    index = rig.names.index(camera)
    image_topic = rig.image_topics[index]
    played = [image_topic, f"/{camera}/camera_info"]
    if backend == "ground_truth":
        played.append(GROUND_TRUTH_TOPIC)
    # The first pass recorded these already; the output keeps one copy.
    recorder.stop_recording([*played, f"/{camera}/pose2d"])
    inference = session.add(
        InferenceNode(
            context=session.context,
            parameter_overrides=[
                Parameter("camera", value=camera),
                Parameter("checkpoint", value=training["checkpoint"]),
                Parameter("image_transport", value="compressed" if rig.compressed else "raw"),
                Parameter("reliable_images", value=True),
            ],
        )
    )
    progress = tqdm(total=rig.frames, desc=f"inference on {camera}", unit="image")

    def answered() -> int:
        return inference.published + inference.errors

    pace = _Lockstep([image_topic], answered, 1, "inference node", monitor.get_logger(), progress)

    player = session.add(
        BagPlayer(
            bag,
            topics=played,
            pace=pace,
            node_name="epipose_bag_player_inference",
            context=session.context,
        )
    )
    _wait(lambda: f"/{camera}/pose3d" in recorder.recorded_topics, timeout_s=10)
    _wait(lambda: all(player.count_subscribers(topic) > 0 for topic in played), 10)
    player.play()
    _wait(lambda: answered() >= pace.sent, timeout_s=60)
    progress.close()
    _wait(lambda: recorder.message_counts.get(f"/{camera}/pose3d", 0) >= inference.published)
    report = {
        "camera": camera,
        "held_out": camera not in training["cameras"],
        "skeletons": inference.published,
        "skipped": inference.errors,
    }
    report.update(monocular_errors(dict(monitor.skeletons), rig, index))
    return report


def _trigger_recalibration(node: Node) -> None:
    """Ask the calibration node to calibrate from what it has, through its Trigger service."""
    client = node.create_client(Trigger, "/epipose/recalibrate")
    if not client.wait_for_service(timeout_sec=10):
        node.get_logger().error("epipose/recalibrate is not available")
        return
    future = client.call_async(Trigger.Request())
    _wait(future.done, 10)
    if future.done() and future.result() is not None:
        response = future.result()
        log = node.get_logger().info if response.success else node.get_logger().error
        log(f"recalibrate: {response.message}")
