"""Speed of the learning side, each against its bare baseline in the same run.

    .venv/bin/python bench/bench_learning_speed.py                  # both parts, on the CPU
    .venv/bin/python bench/bench_learning_speed.py --part training  # the training part alone
    .venv/bin/python bench/bench_learning_speed.py --device cuda --samples 9600 --batch 64

- training: images/s of `epipose train`'s loop (data loading from the label cache, augmentation,
  forward, backward, Adam) against bare forward + backward + Adam on the same model with the
  same batches already in memory (target: at least 90 %);
- inference: frames/s of the inference node (its own process, as `ros2 run` starts it) fed one
  camera's images and pose2d over DDS from this process (at most two images unanswered, so the
  worker is never idle and its queue of two never drops)
  against bare model forward on the same crops (target: at least 90 %), and its latency from
  image stamp to received pose3d, p50 / p99.
ResNet-18 at 128 px (the CPU settings), batch 16, the demo bag's crops. Training runs bare and
loop in turn ``--runs`` times (3) and reports the medians, each run printed as it ends: one run
each is at the mercy of whatever else the machine does meanwhile. ``--samples`` sets the length
of the epoch (the cache's crops repeated: a GPU finishes the demo's 600 in a fraction of a
second); bench/gpu.sh passes these options.
"""

from __future__ import annotations

import argparse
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
from epipose_core.models.frozen import freeze_for_inference  # noqa: E402
from epipose_core.training.dataset import CropDataset, LabelCache  # noqa: E402
from epipose_core.training.trainer import TrainingOptions, train, weighted_smooth_l1  # noqa: E402
from epipose_ros.commands.label import build_label_cache  # noqa: E402

QUIET = not os.environ.get("BENCH_VERBOSE")


def _synchronise(device: str) -> None:
    """Wait for the device's queued work, so a host clock read after it times that work."""
    if device.startswith("cuda"):
        torch.cuda.synchronize(device)


def bare_training(dataset: CropDataset, batches: int, batch: int, device: str) -> float:
    """Images/s of forward + backward + Adam on one batch of ``dataset`` kept on ``device``:
    what the loop would make if its data cost nothing."""
    config = ModelConfig(backbone=18, n_joints=17, depth_bins=32, input_size=dataset.cache.size)
    model = IntegralPoseNet(config).to(device).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    samples = [dataset[i % len(dataset)] for i in range(batch)]
    images, targets, weights = (torch.stack([s[k] for s in samples]).to(device) for k in range(3))
    _synchronise(device)
    started = time.perf_counter()
    for _ in range(batches):
        loss = weighted_smooth_l1(model(images), targets, weights)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    _synchronise(device)
    return batches * batch / (time.perf_counter() - started)


def loop_training(
    cache: Path, run: Path, indices: np.ndarray, batch: int, device: str, workers: int
) -> float:
    """Images/s of `epipose train`'s loop over one epoch of ``indices`` (N,) of ``cache``, as
    its loss.csv reports it: data loading and augmentation included."""
    options = TrainingOptions(
        epochs=1, batch_size=batch, backbone=18, depth_bins=32, device=device, workers=workers
    )
    train(cache, run, options, indices=indices)
    row = (run / "loss.csv").read_text().splitlines()[1].split(",")
    return float(row[2])


def bare_inference(model, dataset: CropDataset, frames: int, device: str = "cpu") -> float:
    """Frames/s of ``model`` (an eager module, or a FrozenModel already on ``device``) called
    on one crop at a time, the crops already on the device."""
    if isinstance(model, torch.nn.Module):
        model.to(device).eval()
    crops = [dataset[i % len(dataset)][0][None].to(device) for i in range(frames)]
    with torch.no_grad():
        model(crops[0])
        _synchronise(device)
        started = time.perf_counter()
        for crop in crops:
            model(crop)
        _synchronise(device)
    return frames / (time.perf_counter() - started)


def node_inference(
    bag: Path, checkpoint: Path, frames: int, device: str = "cpu"
) -> tuple[float, list[float]]:
    """The inference node as users run it, a process of its own (``python -m
    epipose_ros.nodes.inference``), fed by this process over DDS."""
    import subprocess

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import CameraInfo, CompressedImage, PointCloud2

    from epipose_ros import conversions
    from epipose_ros.bag import BagReader
    from epipose_ros.commands.offline import read_rig
    from epipose_ros.topic_qos import RESULT_QOS

    rig = read_rig(bag)
    camera = rig.cameras[0]
    truth = rig.ground_truth
    images = [m.message for m in BagReader(bag).messages(topics=[rig.image_topics[0]])][:frames]
    node = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "epipose_ros.nodes.inference",
            "--ros-args",
            *("-p", f"camera:={camera.name}", "-p", f"checkpoint:={checkpoint}"),
            *("-p", "image_transport:=compressed", "-p", "reliable_images:=true"),
            *("-p", f"device:={device}"),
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
    publishers = (image_publisher, info_publisher, pose_publisher)
    while (
        any(publisher.get_subscription_count() == 0 for publisher in publishers)
        or source.count_publishers(f"{camera.name}/pose3d") == 0
    ):
        if time.monotonic() > deadline or node.poll() is not None:
            raise RuntimeError("the inference node did not come up")
        time.sleep(0.05)
    # Every message is built before the timed loop, which only stamps and sends them: the feeder
    # stands in for a camera driver and a detector in other processes (C++ drivers, on a robot)
    # and shares this machine's two cores with the node, so its own Python work is kept small.
    reference = rig.reference[0]
    info = conversions.camera_to_camera_info(camera, images[0].header)
    poses = [
        conversions.pose2d_to_cloud(
            reference.project(truth[conversions.stamp_to_ns(image.header.stamp)][0])[None],
            np.ones((1, 17)),
            image.header,
        )
        for image in images
    ]

    def send(index: int) -> None:
        image, pose = images[index], poses[index]
        message_header = conversions.header(time.time_ns(), image.header.frame_id)
        image.header = info.header = pose.header = message_header
        info_publisher.publish(info)
        pose_publisher.publish(pose)
        image_publisher.publish(image)

    # Warm-up until the node answers: a matched subscription does not mean its first messages
    # arrive, and a frame sent before the node has camera_info gets no answer at all (the loop
    # below once waited 10 s on each such frame and the step ran out of time).
    while not latencies:
        if time.monotonic() > deadline or node.poll() is not None:
            raise RuntimeError("the inference node answered no frame in 60 s")
        send(0)
        with answered:
            answered.wait_for(lambda: bool(latencies), 1.0)
    for index in range(1, 5):  # a few more: the first answers are the slowest
        send(index)
        with answered:
            answered.wait_for(lambda i=index: len(latencies) > i, 5.0)
    with answered:
        latencies[:] = []
    lost = 0  # frames the node dropped (its queue, or a message DDS lost): never answered
    started = time.perf_counter()
    for index in range(5, len(images)):
        # At most two unanswered: one in the model, one in the node's queue of two. With
        # three, the answer to one reached this process and the next image the node before
        # its worker had taken the queued one, and the queue dropped a frame.
        sent = index - 5
        with answered:
            if not answered.wait_for(lambda s=sent, n=lost: len(latencies) + n >= s - 1, 2.0):
                lost += 1
        send(index)
    with answered:
        answered.wait_for(lambda: len(latencies) + lost >= len(images) - 5, 5.0)
    if lost:
        print(f"inference node: {lost} frames got no answer", file=sys.stderr)
    rate = len(latencies) / (time.perf_counter() - started)
    time.sleep(1.5)  # one more diagnostics message, with every frame in it
    print(f"inference node diagnostics: {diagnostics}", file=sys.stderr)
    executor.shutdown(timeout_sec=5)
    source.destroy_node()
    rclpy.try_shutdown(context=context)
    node.terminate()
    try:
        node.wait(90)  # beyond spin_node's own limit on a stuck teardown
    except subprocess.TimeoutExpired:  # it would spin on and slow every run after it
        node.kill()
        print("inference node: did not exit on SIGTERM, killed", file=sys.stderr)
    return rate, latencies


def inference_runs(
    bag: Path, checkpoint: Path, dataset: CropDataset, arguments: argparse.Namespace
) -> dict[str, dict[str, float]]:
    """Bare forward (eager, and the frozen graph the node serves) and the node in turn
    ``arguments.inference_runs`` times: medians, the median of the paired ratios (each node
    run against the bare runs just before it) and the latencies of every run."""
    device, frames = arguments.device, arguments.frames
    model = load_checkpoint(checkpoint, map_location=device)
    frozen = freeze_for_inference(model)
    eager_rates, frozen_rates, node_rates, latencies = [], [], [], []
    for run in range(arguments.inference_runs):
        eager_rates.append(bare_inference(model, dataset, frames, device))
        frozen_rates.append(bare_inference(frozen, dataset, frames, device))
        rate, run_latencies = node_inference(bag, checkpoint, frames + 5, device)
        node_rates.append(rate)
        latencies += run_latencies
        print(
            f"inference run {run + 1}/{arguments.inference_runs}: bare eager "
            f"{eager_rates[-1]:.1f}, bare frozen {frozen_rates[-1]:.1f}, node {rate:.1f} "
            f"frames/s, ratio {rate / frozen_rates[-1]:.3f} (load average "
            f"{os.getloadavg()[0]:.2f})",
            flush=True,
        )
    return {
        "inference_frames_per_s": {
            "bare_eager": float(np.median(eager_rates)),
            "bare_frozen": float(np.median(frozen_rates)),
            "node": float(np.median(node_rates)),
            "ratio": float(np.median(np.divide(node_rates, frozen_rates))),
            "ratio_eager": float(np.median(np.divide(node_rates, eager_rates))),
            "runs_node": node_rates,
        },
        "latency_ms": {
            "p50": float(np.percentile(latencies, 50)),
            "p99": float(np.percentile(latencies, 99)),
        },
    }


def _arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("all", "training", "inference"), default="all")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N, for every part")
    parser.add_argument("--runs", type=int, default=3, help="training runs of bare and loop")
    parser.add_argument("--samples", type=int, help="samples per epoch (default: the cache's)")
    parser.add_argument("--size", type=int, default=128, help="crop side in pixels")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--workers", type=int, default=1, help="the loop's loader processes")
    parser.add_argument("--frames", type=int, default=100, help="inference frames timed")
    parser.add_argument("--inference-runs", type=int, default=5, help="bare and node runs")
    return parser.parse_args()


def training_runs(
    cache: Path, work: Path, arguments: argparse.Namespace
) -> tuple[dict[str, float], Path]:
    """Bare and loop in turn ``arguments.runs`` times; their medians and the median of the
    paired ratios (each loop against the bare run just before it), and the first loop's
    checkpoint."""
    dataset = CropDataset(LabelCache(cache))
    samples = arguments.samples or len(dataset)
    indices = np.arange(samples) % len(dataset)
    batches = samples // arguments.batch
    # untimed: the process's first steps build oneDNN's (or CUDA's) kernels, which would
    # otherwise be charged to whichever run came first
    bare_training(dataset, 2, arguments.batch, arguments.device)
    bares, loops = [], []
    for run in range(arguments.runs):
        bares.append(bare_training(dataset, batches, arguments.batch, arguments.device))
        loops.append(
            loop_training(
                cache,
                work / f"run{run}",
                indices,
                arguments.batch,
                arguments.device,
                arguments.workers,
            )
        )
        print(
            f"training run {run + 1}/{arguments.runs}: bare {bares[-1]:.1f}, loop "
            f"{loops[-1]:.1f} images/s, ratio {loops[-1] / bares[-1]:.3f} "
            f"(load average {os.getloadavg()[0]:.2f})",
            flush=True,
        )
    ratios = [loop / bare for bare, loop in zip(bares, loops)]
    figures = {
        "bare": float(np.median(bares)),
        "loop": float(np.median(loops)),
        "ratio": float(np.median(ratios)),
        "runs_bare": bares,
        "runs_loop": loops,
    }
    return figures, work / "run0" / "last.pt"


def main() -> None:
    arguments = _arguments()
    torch.manual_seed(0)
    result = {"device": arguments.device}
    with tempfile.TemporaryDirectory() as folder:
        work = Path(folder)
        bag = ROOT / "bags" / "demo.mcap"
        build_label_cache(bag, work / "cache", "ground_truth", arguments.size)
        if arguments.part == "inference":  # one quick epoch: the node needs a trained head
            arguments.runs = 1
        training, checkpoint = training_runs(work / "cache", work, arguments)
        if arguments.part != "inference":
            result["training_images_per_s"] = training
        if arguments.part != "training":
            # the model the loop trained: a fresh head puts every joint at the crop's centre,
            # which the node refuses to publish
            dataset = CropDataset(LabelCache(work / "cache"))
            inference = inference_runs(bag, checkpoint, dataset, arguments)
            result.update(inference)
    result["loadavg"] = os.getloadavg()
    print(json.dumps(result))
    print("| measured side by side | bare | ours | ratio |")
    print("| --- | --- | --- | --- |")
    if "training_images_per_s" in result:
        bare, loop, ratio = (training[k] for k in ("bare", "loop", "ratio"))
        print(
            f"| training, images/s (batch {arguments.batch}, median of {arguments.runs}) | "
            f"{bare:.1f} | {loop:.1f} | {ratio:.2f} |"
        )
    if "inference_frames_per_s" in result:
        rates = result["inference_frames_per_s"]
        runs = arguments.inference_runs
        print(
            f"| inference, frames/s (one camera, median of {runs}): bare forward of the frozen "
            f"graph the node serves, and the node | {rates['bare_frozen']:.1f} | "
            f"{rates['node']:.1f} | {rates['ratio']:.2f} |"
        )
        print(
            f"| inference, frames/s: bare eager forward, and the node | {rates['bare_eager']:.1f} "
            f"| {rates['node']:.1f} | {rates['ratio_eager']:.2f} |"
        )
        print(
            f"inference node latency, image stamp to pose3d received (every run's frames): p50 "
            f"{result['latency_ms']['p50']:.1f} ms, p99 {result['latency_ms']['p99']:.1f} ms"
        )


if __name__ == "__main__":
    main()
