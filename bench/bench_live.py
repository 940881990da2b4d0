"""``epipose live`` keeping up with a played bag (issue 22, part 0): the four nodes on a 4-camera
synthetic bag (400 frames) played at rate 0.25 with the mediapipe detector; how many labels of
the 1,600 possible (400 frames x 4 cameras) reach a subscriber, and how many cores the nodes kept
busy (their CPU time over the wall time, from the kernel's accounting of the finished processes),
and how far the last published extrinsics are from the bag's true ones (relative rotations of
every camera pair), and what the bump watch did meanwhile.

    .venv/bin/python bench/bench_live.py                       # the issue's case
    .venv/bin/python bench/bench_live.py --rate 0.5 --frames 200

Prints what it measured; target: >= 800 labels of 1,600 with both cores busy.
"""

from __future__ import annotations

import argparse
import os
import resource
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import rclpy  # noqa: E402
from cpu_load import busy_cores  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseArray  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from epipose_core.geometry import relative_rotation_errors_deg  # noqa: E402
from epipose_ros import conversions  # noqa: E402
from epipose_ros.bag import BagReader  # noqa: E402
from epipose_ros.topic_qos import LATCHED_QOS, RESULT_QOS  # noqa: E402

EPIPOSE = Path(sys.executable).parent / "epipose"
CACHE = ROOT / "bench" / ".cache"
# No new label for this long once the bag has played: the calibration has labelled its backlog.
QUIET_S = 30.0


def _params(folder: Path, cameras: list[str]) -> Path:
    path = folder / "params.yaml"
    path.write_text(
        f"""
detector:
  ros__parameters:
    backend: mediapipe
    image_transport: compressed
trainer:
  ros__parameters:
    cameras: {cameras[:-1]}
    dataset_dir: {folder / "dataset"}
    run_dir: {folder / "run"}
inference:
  ros__parameters:
    image_transport: compressed
    checkpoint: {folder / "run" / "last.pt"}
"""
    )
    return path


class LabelCounter:
    """Counts every camera's pose3d_label messages, and the nodes' /diagnostics."""

    def __init__(self, cameras: list[str]):
        self.node = rclpy.create_node("bench_live_counter")
        self.labels = {camera: 0 for camera in cameras}
        self.last_label = time.monotonic()
        self.statuses: dict[str, dict[str, str]] = {}
        self.extrinsics: list[PoseArray] = []
        self._lock = threading.Lock()
        for camera in cameras:
            self.node.create_subscription(
                PointCloud2, f"/{camera}/pose3d_label", self._label(camera), RESULT_QOS
            )
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._diagnostics, 50)
        self.node.create_subscription(
            PoseArray, "/epipose/extrinsics", self.extrinsics.append, LATCHED_QOS
        )

    def _label(self, camera: str):
        def count(message: PointCloud2) -> None:
            with self._lock:
                self.labels[camera] += 1
                self.last_label = time.monotonic()

        return count

    def _diagnostics(self, message: DiagnosticArray) -> None:
        with self._lock:
            self.statuses.update(conversions.diagnostic_values(message))


def _rotation_errors(published: PoseArray, bag: Path) -> str:
    """The published extrinsics' relative rotations against the bag's true ones."""
    truth = next(BagReader(bag).messages(topics=["/epipose/reference_extrinsics"])).message
    rotations = [
        np.stack([rotation for rotation, _ in conversions.pose_array_to_extrinsics(message)])
        for message in (published, truth)
    ]
    errors = list(relative_rotation_errors_deg(*rotations).values())
    return f"median {np.median(errors):.2f} deg, max {np.max(errors):.2f} deg"


def _bump_values(status: dict[str, str]) -> str:
    """The calibration node's bump counters from its last /diagnostics status."""
    counters = ("bumps/", "resections_refused/")
    shown = {key: value for key, value in status.items() if key.startswith(counters)}
    return str(shown) if shown else "nothing on /diagnostics"


def _spin_until(counter: LabelCounter, condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rclpy.spin_once(counter.node, timeout_sec=0.1)
        if condition():
            return True
    return False


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=400)
    parser.add_argument("--cameras", type=int, default=4)
    parser.add_argument("--rate", type=float, default=0.25)
    parser.add_argument("--load", type=int, default=0, help="CPU-bound processes beside it")
    arguments = parser.parse_args()
    os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 50))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    cameras = [f"cam{c}" for c in range(arguments.cameras)]
    bag = CACHE / f"live_{arguments.cameras}cam_{arguments.frames}.mcap"
    if not bag.exists():
        CACHE.mkdir(parents=True, exist_ok=True)
        subprocess.run(
            [str(EPIPOSE), "bag", "synth", "--out", str(bag), "--cameras",
             str(arguments.cameras), "--frames", str(arguments.frames)],
            check=True,
        )  # fmt: skip
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    rclpy.init()
    counter = LabelCounter(cameras)
    with busy_cores(arguments.load), tempfile.TemporaryDirectory(prefix="bench_live_") as folder:
        params = _params(Path(folder), cameras)
        started = time.monotonic()
        live = subprocess.Popen(
            [str(EPIPOSE), "live", "--cameras", *cameras, "--params-file", str(params)]
        )
        ready = ["epipose/detector", "epipose/calibration", "epipose/trainer"]
        if not _spin_until(counter, lambda: all(n in counter.statuses for n in ready), 120):
            raise SystemExit(f"the nodes did not come up: {sorted(counter.statuses)}")
        player = subprocess.Popen(
            [str(EPIPOSE), "bag", "play", str(bag), "--rate", str(arguments.rate), "--delay", "3"]
        )
        _spin_until(counter, lambda: player.poll() is not None, 3600)
        played = time.monotonic()
        _spin_until(counter, lambda: time.monotonic() - counter.last_label > QUIET_S, 3600)
        live.send_signal(signal.SIGINT)
        live.wait(timeout=60)
        wall_s = time.monotonic() - started
        load = os.getloadavg()[0]
        # before the CPU-bound processes are reaped: the nodes (reaped by live) and the player
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    counter.node.destroy_node()
    rclpy.shutdown()
    possible = arguments.frames * arguments.cameras
    total = sum(counter.labels.values())
    detector = counter.statuses.get("epipose/detector", {})
    calibration = counter.statuses.get("epipose/calibration", {})
    print(f"bag: {bag.name}, {arguments.cameras} cameras x {arguments.frames} frames, "
          f"played at rate {arguments.rate} in {played - started:.0f} s")  # fmt: skip
    print(f"labels: {total} of {possible} ({total / possible:.0%}); per camera {counter.labels}")
    print(f"detector: {detector.get('handled', '?')} images handled; calibration: "
          f"{calibration.get('state', '?')}, {calibration.get('sets', '?')} sets")  # fmt: skip
    cpu_s = usage.ru_utime + usage.ru_stime - before.ru_utime - before.ru_stime
    print(f"CPU: {cpu_s:.0f} s over {wall_s:.0f} s wall = {cpu_s / wall_s:.2f} cores busy on "
          f"average (the nodes and the player), of {os.cpu_count()} cores; {arguments.load} "
          f"CPU-bound processes beside them, load average {load:.1f} at the end")  # fmt: skip
    if counter.extrinsics:
        print(f"extrinsics: {len(counter.extrinsics)} published; the last against the bag's "
              f"truth, per camera pair: {_rotation_errors(counter.extrinsics[-1], bag)}; "
              f"bump watch: {_bump_values(calibration)}")  # fmt: skip
    print(f"live exited with {live.returncode}")


if __name__ == "__main__":
    main()
