"""Speed of the learning side, each against its bare baseline in the same run.

    .venv/bin/python bench/bench_learning_speed.py

- training: images/s of `epipose train`'s loop (data loading from the label cache, augmentation,
  forward, backward, Adam) against bare forward + backward + Adam on the same model with the
  same batches already in memory (target: at least 90 %);
- inference: frames/s of the inference node (its own process, as `ros2 run` starts it) fed one
  camera's images and pose2d over DDS from this process (at most two images unanswered, so the
  worker is never idle and its queue of two never drops)
  against bare model forward on the same crops (target: at least 90 %), and its latency from
  image stamp to received pose3d, p50 / p99.
ResNet-18 at 128 px (the CPU settings), batch 16, the demo bag's crops.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 100 + 1))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import torch  # noqa: E402

from epipose_core.models import IntegralPoseNet, ModelConfig, load_checkpoint  # noqa: E402
from epipose_core.training.dataset import CropDataset, LabelCache  # noqa: E402
from epipose_core.training.trainer import TrainingOptions, train, weighted_smooth_l1  # noqa: E402
from epipose_ros.label_cache import build_label_cache  # noqa: E402

BATCH, SIZE = 16, 128
QUIET = not os.environ.get("BENCH_VERBOSE")
CONFIG = ModelConfig(backbone=18, n_joints=17, depth_bins=32, input_size=SIZE)


def bare_training(dataset: CropDataset, batches: int) -> float:
    model = IntegralPoseNet(CONFIG).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    samples = [dataset[i] for i in range(BATCH)]
    images, targets, weights = (torch.stack([s[k] for s in samples]) for k in range(3))
    started = time.perf_counter()
    for _ in range(batches):
        loss = weighted_smooth_l1(model(images), targets, weights)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return batches * BATCH / (time.perf_counter() - started)


def loop_training(cache: Path, work: Path) -> float:
    options = TrainingOptions(epochs=1, batch_size=BATCH, backbone=18, depth_bins=32, workers=1)
    train(cache, work / "run", options)
    row = (work / "run" / "loss.csv").read_text().splitlines()[1].split(",")
    return float(row[2])


def bare_inference(model: torch.nn.Module, dataset: CropDataset, frames: int) -> float:
    model.eval()
    crops = [dataset[i][0][None] for i in range(frames)]
    with torch.no_grad():
        model(crops[0])
        started = time.perf_counter()
        for crop in crops:
            model(crop)
    return frames / (time.perf_counter() - started)


def node_inference(bag: Path, checkpoint: Path, frames: int) -> tuple[float, list[float]]:
    """The inference node as users run it, a process of its own (``python -m
    epipose_ros.inference_node``), fed by this process over DDS."""
    import subprocess

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import CameraInfo, CompressedImage, PointCloud2

    from epipose_ros import conversions
    from epipose_ros.bag import BagReader
    from epipose_ros.offline import read_rig
    from epipose_ros.qos import RESULT_QOS

    rig = read_rig(bag)
    camera = rig.cameras[0]
    truth = rig.ground_truth
    images = [m.message for m in BagReader(bag).messages(topics=[rig.image_topics[0]])][:frames]
    node = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "epipose_ros.inference_node",
            "--ros-args",
            *("-p", f"camera:={camera.name}", "-p", f"checkpoint:={checkpoint}"),
            *("-p", "image_transport:=compressed", "-p", "reliable_images:=true"),
        ],
        stdout=subprocess.DEVNULL if QUIET else None,
        stderr=subprocess.DEVNULL if QUIET else None,
    )
    context = Context()
    rclpy.init(context=context)
    source = rclpy.create_node("bench_source", context=context)
    image_publisher = source.create_publisher(
        CompressedImage, f"{camera.name}/image_raw/compressed", RESULT_QOS
    )
    info_publisher = source.create_publisher(CameraInfo, f"{camera.name}/camera_info", 10)
    pose_publisher = source.create_publisher(PointCloud2, f"{camera.name}/pose2d", RESULT_QOS)
    latencies: list[float] = []
    answered = threading.Condition()

    def on_pose3d(message: PointCloud2) -> None:
        with answered:
            latencies.append(
                (time.time_ns() - conversions.stamp_to_ns(message.header.stamp)) / 1e6
            )
            answered.notify_all()

    source.create_subscription(PointCloud2, f"{camera.name}/pose3d", on_pose3d, RESULT_QOS)
    diagnostics: dict[str, str] = {}

    def on_diagnostics(message: DiagnosticArray) -> None:
        for status in message.status:
            if status.name.startswith("epipose/inference"):
                diagnostics.update({value.key: value.value for value in status.values})

    source.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(source)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    deadline = time.monotonic() + 60
    while (
        image_publisher.get_subscription_count() == 0
        or source.count_publishers(f"{camera.name}/pose3d") == 0
    ):
        if time.monotonic() > deadline or node.poll() is not None:
            raise RuntimeError("the inference node did not come up")
        time.sleep(0.05)
    reference = rig.reference[0]
    started, warmed = None, 0
    for index, image in enumerate(images):
        stamp = conversions.stamp_to_ns(image.header.stamp)
        message_header = conversions.header(time.time_ns(), image.header.frame_id)
        image.header = message_header
        points = reference.project(truth[stamp][0])[None]
        info_publisher.publish(conversions.camera_to_camera_info(camera, message_header))
        pose_publisher.publish(
            conversions.pose2d_to_cloud(points, np.ones((1, 17)), message_header)
        )
        with answered:  # at most two unanswered
            answered.wait_for(lambda w=warmed, i=index: len(latencies) + w >= i - 1, 10)
        image_publisher.publish(image)
        if index == 4:  # the first frames warm up (and camera_info is in)
            with answered:
                answered.wait_for(lambda: len(latencies) >= 5, 30)
                started, warmed, latencies[:] = time.perf_counter(), len(latencies), []
    with answered:
        answered.wait_for(lambda: len(latencies) + warmed >= len(images), 10)
    rate = len(latencies) / (time.perf_counter() - started)
    time.sleep(1.5)  # one more diagnostics message, with every frame in it
    print(f"inference node diagnostics: {diagnostics}", file=sys.stderr)
    executor.shutdown(timeout_sec=5)
    source.destroy_node()
    rclpy.try_shutdown(context=context)
    node.terminate()
    node.wait(30)
    return rate, latencies


def main() -> None:
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as folder:
        work = Path(folder)
        bag = ROOT / "bags" / "demo.mcap"
        build_label_cache(bag, work / "cache", "ground_truth", SIZE)
        dataset = CropDataset(LabelCache(work / "cache"))
        batches = len(dataset) // BATCH
        bare = bare_training(dataset, batches)
        loop = loop_training(work / "cache", work)
        # the model the loop trained: a fresh head puts every joint at the crop's centre,
        # which the node refuses to publish
        checkpoint = work / "run" / "last.pt"
        model = load_checkpoint(checkpoint)
        forward_before = bare_inference(model, dataset, 100)
        node_rate, latencies = node_inference(bag, checkpoint, 105)
        forward = (forward_before + bare_inference(model, dataset, 100)) / 2  # brackets it
    result = {
        "training_images_per_s": {"bare": bare, "loop": loop, "ratio": loop / bare},
        "inference_frames_per_s": {
            "bare": forward,
            "node": node_rate,
            "ratio": node_rate / forward,
        },
        "latency_ms": {
            "p50": float(np.percentile(latencies, 50)),
            "p99": float(np.percentile(latencies, 99)),
        },
        "loadavg": os.getloadavg(),
    }
    print(json.dumps(result))
    print("| measured side by side | bare | ours | ratio |")
    print("| --- | --- | --- | --- |")
    print(f"| training, images/s (batch {BATCH}) | {bare:.1f} | {loop:.1f} | {loop / bare:.2f} |")
    print(
        f"| inference, frames/s (one camera) | {forward:.1f} | {node_rate:.1f} | "
        f"{node_rate / forward:.2f} |"
    )
    print(
        f"inference node latency, image stamp to pose3d received: p50 "
        f"{result['latency_ms']['p50']:.1f} ms, p99 {result['latency_ms']['p99']:.1f} ms"
    )


if __name__ == "__main__":
    main()
