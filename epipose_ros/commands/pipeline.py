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

The pipeline drives the nodes the way a user's own code would drive those a launch file
started: it hears their topics and /diagnostics, calls their services (``epipose/flush``,
``epipose/recalibrate``) and sets their parameters over ROS (the trainer's
``training_enabled``); it never reads their attributes. A wait that times out is an error that
says what did not come. Its figures are :func:`epipose_ros.commands.evaluate.evaluate_recording` on
OUT, the numbers ``epipose eval OUT`` prints.
"""

from __future__ import annotations

import ast
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger
from tqdm import tqdm

from epipose_core.detectors.backends import backend_named
from epipose_core.evaluation import DEFAULT_PROTOCOLS
from epipose_core.people.settings import DEFAULT_BACKLOG

from .. import conversions
from ..nodes.bag_player import BagPlayer
from ..nodes.bag_recorder import BagRecorder
from ..nodes.calibration import CalibrationNode
from ..nodes.detector import DetectorNode
from ..nodes.inference import InferenceNode
from ..nodes.trainer import TrainerNode
from ..parameters import params_file_value
from ..topic_qos import LATCHED_QOS, RESULT_QOS
from .evaluate import evaluate_recording
from .make_bags import (
    GROUND_TRUTH_TOPIC,
    REFERENCE_TF_TOPIC,
    REFERENCE_TOPIC,
    TIME_OFFSETS_TOPIC,
)
from .offline import BagRig, read_rig
from .pipeline_report import PipelineSummary

__all__ = ["PipelineError", "PipelineOptions", "PipelineSummary", "run_pipeline"]

_WAIT_S = 30.0
_STEP_TIMEOUT_S = 120.0  # one training step on a slow CPU, with room
_CALIBRATION_TIMEOUT_S = 600.0
_DIAGNOSTICS_PERIOD_S = 1.0  # how often the nodes publish /diagnostics


DEFAULT_TRAIN_STEPS = {"lifter": 4000, "image": 40}


class PipelineError(RuntimeError):
    """A node did not answer within its time: what was awaited, from which node."""


@dataclass(frozen=True)
class PipelineOptions:
    """Settings of one pipeline run.

    Attributes:
        detector: 'auto' (ground_truth when the bag has ground truth, else mediapipe) or a
            backend of :data:`epipose_core.detectors.backends.BACKENDS`.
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
        reference_calibration: score against this calibration of the rig (a mocap system's)
            as ``epipose eval --reference-calibration`` does; without it, against the bag's
            ground truth when it has one.
        protocols: the joint protocols scored (``epipose eval --joints``).
        eval_dir: where eval.json and the figures go (default: OUT's name + '_eval').
        inference_backend: what runs the monocular model in the inference pass: 'torch' or
            'onnxruntime' (the trained checkpoint exported beside it as .onnx first).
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
    reference_calibration: str | None = None
    protocols: tuple[str, ...] = DEFAULT_PROTOCOLS
    eval_dir: str | None = None
    inference_backend: str = "torch"


class _Monitor(Node):
    """What the nodes say over ROS: message counts, the extrinsics and their /diagnostics."""

    def __init__(self, cameras: list[str], inference_camera: str | None, **node_options):
        super().__init__("epipose_pipeline_monitor", **node_options)
        self.counts: dict[str, int] = {}
        self.extrinsics: PoseArray | None = None
        self._statuses: dict[str, dict[str, str]] = {}
        self._lock = threading.Lock()
        topics = [f"/{camera}/{kind}" for camera in cameras for kind in ("pose2d", "pose3d_label")]
        if inference_camera:
            topics.append(f"/{inference_camera}/pose3d")
        for topic in topics:
            self.create_subscription(
                PointCloud2, topic, lambda message, topic=topic: self._count(topic), RESULT_QOS
            )
        self.create_subscription(
            PoseArray, "/epipose/extrinsics", self._on_extrinsics, LATCHED_QOS
        )
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 100)

    def _count(self, topic: str) -> None:
        with self._lock:
            self.counts[topic] = self.counts.get(topic, 0) + 1

    def count(self, suffix: str) -> int:
        """Messages heard on every topic ending in ``suffix`` (e.g. '/pose2d')."""
        with self._lock:
            return sum(n for topic, n in self.counts.items() if topic.endswith(suffix))

    def _on_extrinsics(self, message: PoseArray) -> None:
        self.extrinsics = message

    def _on_diagnostics(self, message: DiagnosticArray) -> None:
        statuses = conversions.diagnostic_values(message)
        with self._lock:
            self._statuses.update(statuses)

    def status(self, name: str) -> dict[str, str]:
        """The last /diagnostics key-values of the status ``name`` ({} before the first)."""
        with self._lock:
            return dict(self._statuses.get(name, {}))

    def number(self, name: str, key: str) -> float:
        """A numeric value of status ``name`` (0 before the node has said it)."""
        return float(self.status(name).get(key, 0))

    def call(self, service: str, timeout_s: float = 10.0) -> Trigger.Response:
        """Call a std_srvs/Trigger service; PipelineError when it does not answer."""
        client = self.create_client(Trigger, service)
        try:
            if not client.wait_for_service(timeout_sec=timeout_s):
                raise PipelineError(f"{service} is not available after {timeout_s:.0f} s")
            future = client.call_async(Trigger.Request())
            if not _wait(future.done, timeout_s) or future.result() is None:
                raise PipelineError(f"{service} did not answer within {timeout_s:.0f} s")
            return future.result()
        finally:
            self.destroy_client(client)

    def set_parameter(self, node: str, name: str, value) -> None:
        """Set a parameter of ``node`` through its parameter services, as `ros2 param set`."""
        client = AsyncParameterClient(self, node)
        if not client.wait_for_services(timeout_sec=10):
            raise PipelineError(f"the parameter services of {node} are not available")
        future = client.set_parameters([Parameter(name, value=value)])
        if not _wait(future.done, 10) or future.result() is None:
            raise PipelineError(f"{node} did not answer setting {name}")
        (result,) = future.result().results
        if not result.successful:
            raise PipelineError(f"{node} refused {name} = {value!r}: {result.reason}")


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


def _wait(condition: Callable[[], bool], timeout_s: float = _WAIT_S, period_s=0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(period_s)
    return True


def _await(condition: Callable[[], bool], what: str, timeout_s: float = _WAIT_S) -> None:
    """Wait for ``condition``; PipelineError naming ``what`` did not happen in time."""
    if not _wait(condition, timeout_s):
        raise PipelineError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def _recorded_topics(rig: BagRig, record_images: bool) -> list[str]:
    topics = [
        "/epipose/extrinsics",
        "/epipose/skeleton",
        "/diagnostics",
        "/tf_static",
        GROUND_TRUTH_TOPIC,
        REFERENCE_TOPIC,
        REFERENCE_TF_TOPIC,
        TIME_OFFSETS_TOPIC,  # a synthetic bag's true clock offsets, to score the estimate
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
    """Play ``bag`` through the nodes, record their output into ``out``; returns the summary.

    PipelineError when a node does not answer in time; what was recorded until then stays in
    ``out``.
    """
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
        session.add(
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
        summary = _first_pass(session, bag, out, rig, backend, options, monitor, recorder)
        if trainer is not None:
            summary.training = _train(monitor, _training_cameras(rig, inference_camera), options)
            session.remove(calibration)
            session.remove(trainer)
            if "error" not in summary.training:
                summary.monocular = _inference_pass(
                    session, bag, rig, backend, inference_camera, summary.training, monitor,
                    recorder, options.inference_backend,
                )  # fmt: skip
    finally:
        session.close()
    summary.evaluation = _evaluate(out, rig, options)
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
        *_lockstep_image_parameters(rig),
        # The lockstep lets 2 frames per camera be in flight, unevenly when a camera skips.
        Parameter("queue_size", value=2 * len(rig.names)),
        Parameter("noise_px", value=float(options.noise_px)),
        Parameter("checkpoint", value=str(options.checkpoint or "")),
    ]


def _lockstep_image_parameters(rig: BagRig) -> list[Parameter]:
    """Images reliable, with a reader as deep as the frames the lockstep lets be in flight:
    the player waits for the detector, so a reader never holds more."""
    return [
        Parameter("reliable_images", value=True),
        Parameter("image_queue_depth", value=2 * len(rig.names)),
    ]


def _calibration_overrides(rig: BagRig, options: PipelineOptions) -> list[Parameter]:
    overrides = [Parameter("cameras", value=rig.names)]
    if params_file_value(options.params_file, "calibration", "min_frames") is None:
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
        *_lockstep_image_parameters(rig),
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
        options.model_kind
        or params_file_value(options.params_file, "trainer", "model_kind")
        or "lifter"
    )


def _train_steps(options: PipelineOptions) -> int:
    if options.train_steps is not None:
        return int(options.train_steps)
    return DEFAULT_TRAIN_STEPS[_model_kind(options)]


def _backlog(options: PipelineOptions) -> int:
    """The calibration node's backlog: the frames it labels once it has calibrated."""
    value = params_file_value(options.params_file, "calibration", "backlog")
    return DEFAULT_BACKLOG if value is None else int(value)


def _fresh(monitor: _Monitor, name: str, condition: Callable[[dict], bool]) -> Callable[[], bool]:
    """A condition on the diagnostics of ``name`` that only a status newer than now can meet
    (a node publishes them once a second)."""
    begun = time.monotonic()

    def met() -> bool:
        status = monitor.status(name)
        return time.monotonic() - begun > _DIAGNOSTICS_PERIOD_S and condition(status)

    return met


def _first_pass(
    session: _Session,
    bag: str | Path,
    out: str | Path,
    rig: BagRig,
    backend: str,
    options: PipelineOptions,
    monitor: _Monitor,
    recorder: BagRecorder,
) -> PipelineSummary:
    """Every camera through detection, calibration and labelling; the summary so far."""
    cameras = rig.names
    progress = tqdm(total=rig.frames * len(cameras), desc="pipeline", unit="image")

    def detector_answered() -> int:
        # A pose2d per image; an image that fails or is refused is counted in the detector's
        # diagnostics.
        return (
            monitor.count("/pose2d")
            + int(monitor.number("epipose/detector", "errors"))
            + int(monitor.number("epipose/detector", "rejected_images"))
        )

    pace = _Lockstep(
        rig.image_topics,
        detector_answered,
        2 * len(cameras) - 1,  # the detector's queues hold 2 frames per camera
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
    _await(lambda: wanted <= set(recorder.recorded_topics), "the recorder's subscriptions", 10)
    _await(
        lambda: all(player.count_subscribers(topic) > 0 for topic in player.topics),
        "subscribers of every played topic",
        10,
    )
    player.play()  # returns at the bag's end
    sent = rig.frames * len(cameras)

    def detector_done(status: dict[str, str]) -> bool:
        handled = float(status.get("handled", 0))
        if not options.rate:
            return handled >= sent  # lockstep: every image reaches the detector
        # At the recorded timing the detector may drop frames: done once it is idle.
        arrived = sum(float(v) for key, v in status.items() if key.startswith("received/"))
        return handled >= arrived + float(status.get("rejected_images", 0))

    _await(
        _fresh(monitor, "epipose/detector", detector_done),
        f"the detector to handle the {sent} images played (epipose/detector diagnostics)",
        120,
    )
    detector = monitor.status("epipose/detector")
    published = int(detector.get("published", 0))
    _await(lambda: monitor.count("/pose2d") >= published, f"{published} pose2d messages")
    _await(
        _fresh(monitor, "epipose/calibration", lambda s: float(s.get("poses", 0)) >= published),
        f"the calibration node to take {published} poses (epipose/calibration diagnostics)",
    )
    progress.close()
    monitor.call("/epipose/flush")
    # Decide on a status from after the flush: one a second old may say "collecting" of a node
    # that has calibrated since, and a second calibration would publish the rig twice.
    _await(_fresh(monitor, "epipose/calibration", lambda status: True),
           "the calibration node's diagnostics", 10)  # fmt: skip
    state = monitor.status("epipose/calibration").get("state", "")
    if state not in ("calibrated", "calibrating"):
        response = monitor.call("/epipose/recalibrate")
        log = monitor.get_logger().info if response.success else monitor.get_logger().error
        log(f"recalibrate: {response.message}")
    _await(
        _fresh(monitor, "epipose/calibration", lambda s: s.get("busy") == "False"),
        "the calibration node to finish calibrating and labelling its backlog",
        _CALIBRATION_TIMEOUT_S,
    )
    status = monitor.status("epipose/calibration")
    calibrated = status.get("state") == "calibrated"
    if calibrated:
        _await(lambda: monitor.extrinsics is not None, "/epipose/extrinsics", 5)
    labels = int(status.get("label_messages", 0))
    _await(lambda: monitor.count("/pose3d_label") >= labels, f"{labels} label messages")
    label_topics = [f"/{camera}/pose3d_label" for camera in cameras]
    _await(
        lambda: sum(recorder.message_counts.get(topic, 0) for topic in label_topics) >= labels,
        f"the recorder to write {labels} label messages",
    )
    return PipelineSummary(
        str(bag),
        str(out),
        backend,
        cameras,
        rig.frames,
        0.0,
        {key: _value(detector.get(key)) for key in ("published", "dropped_oldest", "errors")},
        _quality(status) if calibrated else {},
        {key: int(_value(status.get(key, 0))) for key in _LABEL_COUNTS},
    )


_LABEL_COUNTS = ("sets", "labels", "rejected", "partial_sets", "bad_messages", "label_messages")
_QUALITY_KEYS = ("frames", "seconds", "reprojection_px", "inlier_fraction", "scale", "source")


def _value(text: str | None):
    """A diagnostics value back as the Python value it was written from (str() of it)."""
    if text is None:
        return None
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _quality(status: dict[str, str]) -> dict:
    return {key: _value(status[key]) for key in _QUALITY_KEYS if key in status}


def _train(monitor: _Monitor, cameras: list[str], options: PipelineOptions) -> dict:
    """Let the trainer learn ``train_steps`` from what it stored; what it did, or 'error'."""
    name = "epipose/trainer"
    # It hears the labels of its cameras that the monitor heard (one DDS graph).
    labels = sum(monitor.count(f"/{camera}/pose3d_label") for camera in cameras)
    _await(
        _fresh(monitor, name, lambda s: float(s.get("received_label", -1)) >= labels),
        f"the trainer to take {labels} labels (epipose/trainer diagnostics)",
    )
    status = monitor.status(name)
    samples, needed = int(status["samples"]), int(status["samples_needed"])
    if samples < needed:
        return {
            "error": f"{samples} samples stored (images with a pose2d and a label), training "
            f"needs {needed} (min_samples / batch_size): a longer bag, or lower min_samples"
        }
    begun = time.perf_counter()
    monitor.set_parameter("trainer", "training_enabled", True)
    progress = tqdm(total=_train_steps(options), desc="training", unit="step")
    last_step, last_change = 0, time.monotonic()
    while monitor.status(name).get("state") != "done":
        step = int(monitor.number(name, "step"))
        if step != last_step:
            progress.update(step - last_step)
            last_step, last_change = step, time.monotonic()
        elif time.monotonic() - last_change > _STEP_TIMEOUT_S:
            progress.close()
            return {"error": f"training made no step for {_STEP_TIMEOUT_S:.0f} s (see its log)"}
        time.sleep(0.2)
    status = monitor.status(name)
    progress.update(int(status["step"]) - last_step)
    progress.close()
    return {
        "steps": int(status["step"]),
        "batch_size": int(status["batch_size"]),
        "model_kind": status["model_kind"],
        "skipped_steps": int(status["skipped_steps"]),
        "samples": samples,
        "cameras": cameras,
        "seconds": time.perf_counter() - begun,
        "loss": float(status["loss"]),
        "checkpoint": status["checkpoint"],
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
    model_backend: str = "torch",
) -> dict:
    """One camera through the detector and the inference node (its model on
    ``model_backend``); what it published."""
    index = rig.names.index(camera)
    image_topic = rig.image_topics[index]
    played = [image_topic, f"/{camera}/camera_info"]
    if backend_named(backend).needs_truth:
        played.append(GROUND_TRUTH_TOPIC)
    # The first pass recorded these already; the output keeps one copy.
    recorder.stop_recording([*played, f"/{camera}/pose2d"])
    status_name = f"epipose/inference/{camera}"
    model_file = training["checkpoint"]
    if model_backend == "onnxruntime":  # the trained model as `epipose export` writes it
        from epipose_core.models import load_checkpoint
        from epipose_core.models.export import export_onnx

        model_file = str(
            export_onnx(load_checkpoint(model_file), Path(model_file).with_suffix(".onnx"))
        )
    session.add(
        InferenceNode(
            context=session.context,
            parameter_overrides=[
                Parameter("camera", value=camera),
                Parameter("checkpoint", value=model_file),
                Parameter("backend", value=model_backend),
                Parameter("image_transport", value="compressed" if rig.compressed else "raw"),
                Parameter("reliable_images", value=True),
            ],
        )
    )
    progress = tqdm(total=rig.frames, desc=f"inference on {camera}", unit="image")
    skeletons_before = monitor.count(f"/{camera}/pose3d")

    def answered() -> int:
        status = monitor.status(status_name)
        skipped = sum(int(v) for k, v in status.items() if k.startswith("skipped_"))
        return (
            monitor.count(f"/{camera}/pose3d")
            - skeletons_before
            + skipped
            + int(status.get("errors", 0))
        )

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
    _await(lambda: f"/{camera}/pose3d" in recorder.recorded_topics, "the recorder", 10)
    _await(
        lambda: all(player.count_subscribers(topic) > 0 for topic in played),
        f"subscribers of {played}",
        10,
    )
    player.play()  # returns at the bag's end
    _await(lambda: answered() >= pace.sent, f"the inference node to answer {pace.sent} images", 60)
    progress.close()
    published = monitor.count(f"/{camera}/pose3d") - skeletons_before
    _await(
        lambda: recorder.message_counts.get(f"/{camera}/pose3d", 0) >= published,
        f"the recorder to write {published} skeletons",
    )
    return {
        "camera": camera,
        "backend": model_backend,
        "held_out": camera not in training["cameras"],
        "skeletons": published,
        "skipped": pace.sent - published,
    }


def _evaluate(out: str | Path, rig: BagRig, options: PipelineOptions) -> dict | None:
    """``epipose eval OUT``'s numbers and text, where there is something to score against."""
    if options.reference_calibration is None and not (rig.ground_truth and rig.reference):
        return None
    try:
        report = evaluate_recording(
            out,
            options.eval_dir,
            reference_calibration=options.reference_calibration,
            protocols=options.protocols,
            require_skeletons=False,
        )
    except ValueError as error:
        return {"error": str(error)}
    sets = {
        name: {key: value for key, value in numbers.items() if key != "per_pose"}
        for name, numbers in report.numbers["sets"].items()
    }  # the per-pose values stay in eval.json
    return {"text": report.text, **report.numbers, "sets": sets, "json": str(report.json_path)}
