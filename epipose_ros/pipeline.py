"""``epipose pipeline BAG --out OUT.mcap``: the nodes over real DDS, fed by a bag, recorded.

The detector and calibration nodes, a bag player and a bag recorder run composed in one process
on a multi-threaded executor; they talk over DDS like separate processes would (rclpy has no
intra-process shortcut). By default the player moves in lockstep with the detector (it sends
the next images once the detector has answered all but the last two frames), so an offline run
loses no frame however slow the model; ``rate`` > 0 replays with the recorded timing instead,
the way a live rig would deliver it.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import asdict, dataclass, field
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

from epipose_core.geometry import similarity_transform
from epipose_core.geometry.rotations import apply_similarity

from . import conversions
from .calibration_node import CalibrationNode
from .detector_node import DetectorNode
from .offline import BagRig, read_rig, rotation_report
from .player import BagPlayer
from .qos import LATCHED_QOS, RESULT_QOS
from .recorder import BagRecorder
from .recordings import GROUND_TRUTH_TOPIC, REFERENCE_TOPIC

__all__ = ["PipelineOptions", "PipelineSummary", "run_pipeline"]

_WAIT_S = 30.0
_SCALE_TEXT = {
    "height": "metric scale from the person's height",
    "unit_baseline": "unit baseline (no metric scale)",
    "bone_lengths": "metric scale from bone lengths",
    "baseline": "metric scale from the baseline",
}


@dataclass(frozen=True)
class PipelineOptions:
    """Settings of one pipeline run.

    Attributes:
        detector: 'auto' (ground_truth when the bag has ground truth, else mediapipe),
            'mediapipe' or 'ground_truth'.
        rate: 0 for lockstep with the detector, else the replay speed factor.
        params_file: a ROS params YAML (config/epipose.yaml) for the nodes.
        calibration_file: where the calibration node writes its result.
        extrinsics_file: a known calibration: no self-calibration.
        noise_px: pixel noise of the ground_truth detector.
        record_images: also copy the images into OUT (large).
        checkpoint: the 2D checkpoint of the 'torch' detector.
    """

    detector: str = "auto"
    rate: float = 0.0
    params_file: str | None = None
    calibration_file: str | None = None
    extrinsics_file: str | None = None
    noise_px: float = 1.0
    record_images: bool = False
    checkpoint: str | None = None


@dataclass
class PipelineSummary:
    bag: str
    out: str
    detector: str
    cameras: list[str]
    frames: int
    seconds: float
    detector_stats: dict = field(default_factory=dict)
    calibration: dict = field(default_factory=dict)
    labels: dict = field(default_factory=dict)
    against_reference: dict | None = None
    against_ground_truth: dict | None = None

    def text(self) -> str:
        lines = [
            f"epipose pipeline: {self.bag} -> {self.out} in {self.seconds:.1f} s",
            f"  cameras: {', '.join(self.cameras)} ({self.frames} frames each), detector: "
            f"{self.detector}, {self.detector_stats.get('published', 0)} 2D poses, "
            f"{self.detector_stats.get('dropped', 0)} frames dropped",
            f"  calibration: {self._calibration_text()}",
            f"  labels: {self.labels.get('labels', 0)} of {self.labels.get('sets', 0)} "
            f"synchronised sets ({self.labels.get('label_messages', 0)} messages), "
            f"{self.labels.get('rejected', 0)} rejected by the reprojection gate, "
            f"{self.labels.get('partial_sets', 0)} sets without every camera, "
            f"{self.labels.get('bad_messages', 0)} bad messages",
        ]
        if self.against_reference:
            report = self.against_reference
            lines.append(
                f"  extrinsics vs the bag's reference: median {report['median_deg']:.2f} deg, "
                f"max {report['max_deg']:.2f} deg over {len(report['pairs'])} camera pairs"
            )
        if self.against_ground_truth:
            report = self.against_ground_truth
            lines.append(
                f"  labels vs ground truth ({report['frames']} frames): MPJPE "
                f"{report['mpjpe_mm']:.1f} mm (scale from person height), "
                f"{report['aligned_mm']:.1f} mm after one similarity"
            )
        return "\n".join(lines)

    def _calibration_text(self) -> str:
        quality = self.calibration
        if not quality:
            return "none (see the calibration node's log)"
        if "source" in quality:
            return f"known, from {quality['source']}"
        reprojection = quality["reprojection_px"]
        inliers = quality["inlier_fraction"]
        return (
            f"{quality['frames']} frames in {quality['seconds']:.1f} s, reprojection "
            f"{min(reprojection):.2f}-{max(reprojection):.2f} px, inliers "
            f"{100 * min(inliers):.0f}-{100 * max(inliers):.0f} % per camera, "
            f"{_SCALE_TEXT.get(quality['scale'], quality['scale'])}"
        )


class _Monitor(Node):
    """Counts what the nodes publish, for lockstep and for the summary."""

    def __init__(self, cameras: list[str], **node_options):
        super().__init__("epipose_pipeline_monitor", **node_options)
        self.poses = 0
        self.labels: dict[int, np.ndarray] = {}
        self.extrinsics: PoseArray | None = None
        self._lock = threading.Lock()
        for camera in cameras:
            self.create_subscription(PointCloud2, f"/{camera}/pose2d", self._on_pose, RESULT_QOS)
        self.create_subscription(
            PointCloud2, f"/{cameras[0]}/pose3d_label", self._on_label, RESULT_QOS
        )
        self.create_subscription(
            PoseArray, "/epipose/extrinsics", self._on_extrinsics, LATCHED_QOS
        )

    def _on_pose(self, message: PointCloud2) -> None:
        with self._lock:
            self.poses += 1

    def _on_label(self, message: PointCloud2) -> None:
        points, confidence = conversions.cloud_to_pose3d(message)
        points = np.where(confidence[..., None] > 0, points, np.nan)
        self.labels[conversions.stamp_to_ns(message.header.stamp)] = points[0]

    def _on_extrinsics(self, message: PoseArray) -> None:
        self.extrinsics = message


def _wait(condition, timeout_s: float = _WAIT_S, period_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(period_s)
    return True


def _configured(params_file: str | None, node: str, name: str) -> bool:
    """Whether a params YAML sets ``name`` for ``node`` (or for every node, '/**')."""
    if not params_file:
        return False
    content = yaml.safe_load(Path(params_file).read_text()) or {}
    return any(
        name in (content.get(key) or {}).get("ros__parameters", {}) for key in (node, "/**")
    )


def _recorded_topics(rig: BagRig, record_images: bool) -> list[str]:
    topics = [
        "/epipose/extrinsics",
        "/epipose/skeleton",
        "/diagnostics",
        GROUND_TRUTH_TOPIC,
        REFERENCE_TOPIC,
    ]
    for camera in rig.names:
        topics += [f"/{camera}/pose2d", f"/{camera}/pose3d_label", f"/{camera}/camera_info"]
    return topics + (rig.image_topics if record_images else [])


def _label_errors(labels: dict[int, np.ndarray], rig: BagRig) -> dict | None:
    """Camera-0 labels against the ground truth seen from the reference camera 0."""
    if not rig.ground_truth or rig.reference is None:
        return None
    stamps = [stamp for stamp in labels if stamp in rig.ground_truth]
    if not stamps:
        return None
    predicted = np.stack([labels[stamp] for stamp in stamps])
    truth = np.stack(
        [rig.reference[0].to_camera_frame(rig.ground_truth[stamp][0]) for stamp in stamps]
    )
    valid = np.isfinite(predicted).all(-1)
    error = np.linalg.norm(predicted - truth, axis=-1)[valid]
    transform = similarity_transform(predicted[valid], truth[valid])
    aligned = apply_similarity(predicted[valid], *transform)
    return {
        "frames": len(stamps),
        "mpjpe_mm": float(np.mean(error) * 1000),
        "aligned_mm": float(np.mean(np.linalg.norm(aligned - truth[valid], axis=-1)) * 1000),
    }


def run_pipeline(bag: str | Path, out: str | Path, options: PipelineOptions) -> PipelineSummary:
    """Play ``bag`` through the nodes, record their output into ``out``; returns the summary."""
    started = time.perf_counter()
    rig = read_rig(bag)
    backend = options.detector
    if backend == "auto":
        backend = "ground_truth" if rig.ground_truth and rig.reference else "mediapipe"
    if backend == "ground_truth" and not (rig.ground_truth and rig.reference):
        raise ValueError(f"{bag} has no ground truth for the ground_truth detector")
    if backend == "torch" and not options.checkpoint:
        raise ValueError("--detector torch needs --checkpoint (a 2D model file)")
    cameras = rig.names
    ros_arguments = (
        ["--ros-args", "--params-file", options.params_file] if (options.params_file) else []
    )
    context = Context()
    rclpy.init(args=ros_arguments, context=context)
    detector_overrides = [
        Parameter("cameras", value=cameras),
        Parameter("backend", value=backend),
        Parameter("image_transport", value="compressed" if rig.compressed else "raw"),
        Parameter("reliable_images", value=True),
        Parameter("noise_px", value=float(options.noise_px)),
        Parameter("checkpoint", value=str(options.checkpoint or "")),
    ]
    calibration_overrides = [Parameter("cameras", value=cameras)]
    if not _configured(options.params_file, "calibration", "min_frames"):
        # Calibrate once most of a short bag is in, not after a fixed count it never reaches.
        calibration_overrides.append(
            Parameter("min_frames", value=max(2, min(300, int(0.9 * rig.frames))))
        )
    for name, value in (
        ("calibration_file", options.calibration_file),
        ("extrinsics_file", options.extrinsics_file),
    ):
        if value:
            calibration_overrides.append(Parameter(name, value=str(value)))
    nodes = []
    executor = SingleThreadedExecutor(context=context)
    try:
        detector = DetectorNode(context=context, parameter_overrides=detector_overrides)
        calibration = CalibrationNode(context=context, parameter_overrides=calibration_overrides)
        monitor = _Monitor(cameras, context=context)
        recorder = BagRecorder(
            out, _recorded_topics(rig, options.record_images), queue_depth=1000, context=context
        )
        images = set(rig.image_topics)
        progress = tqdm(total=rig.frames * len(cameras), desc="pipeline", unit="image")
        sent = [0]

        def pace(log_time_ns: int, topic: str) -> None:
            if topic not in images:
                return
            window = 2 * len(cameras) - 1  # the detector's queue holds 2 frames per camera
            if not _wait(lambda: monitor.poses >= sent[0] - window, timeout_s=10):
                monitor.get_logger().warning("the detector did not answer for 10 s; going on")
            sent[0] += 1
            progress.update(1)

        player = BagPlayer(
            bag, rate=options.rate or 1.0, pace=None if options.rate else pace, context=context
        )
        nodes = [detector, calibration, monitor, recorder, player]
        for node in nodes:
            executor.add_node(node)
        spinner = threading.Thread(target=executor.spin, name="executor", daemon=True)
        spinner.start()
        # Start only once every subscriber is matched: DDS would drop what comes before.
        recorded = set(_recorded_topics(rig, options.record_images))
        wanted = {topic for topic in recorded if topic in set(player.topics) or "/pose" in topic}
        _wait(lambda: wanted <= set(recorder.recorded_topics), timeout_s=10)
        _wait(lambda: all(player.count_subscribers(topic) > 0 for topic in player.topics), 10)
        player.play()
        sent_total = sent[0] if not options.rate else rig.frames * len(cameras)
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
            {k: v for k, v in calibration.counts.items()},
        )
        if monitor.extrinsics is not None and rig.reference is not None:
            extrinsics = conversions.pose_array_to_extrinsics(monitor.extrinsics)
            estimated = [
                camera.with_pose(R, t)
                for camera, (R, t) in zip(rig.cameras, extrinsics, strict=True)
            ]
            summary.against_reference = rotation_report(estimated, rig.reference)
        summary.against_ground_truth = _label_errors(dict(monitor.labels), rig)
    finally:
        executor.shutdown(timeout_sec=5)
        for node in reversed(nodes):
            node.destroy_node()  # the recorder's closes OUT: nothing received is lost
        rclpy.try_shutdown(context=context)
    summary.seconds = time.perf_counter() - started
    Path(out).with_suffix(".summary.json").write_text(json.dumps(asdict(summary), indent=2))
    return summary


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
