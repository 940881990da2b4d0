"""``epipose live`` on a bag played by ``epipose bag play`` in another process, against
``epipose pipeline`` on the same bag; and a clean exit on SIGINT and SIGTERM."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from repo_paths import TINY
from ros_fixtures import RosHarness, tiny_bag_params, wait_for
from sensor_msgs.msg import PointCloud2

from epipose_core.geometry import relative_rotation_errors_deg
from epipose_ros import conversions
from epipose_ros.bag import BagReader
from epipose_ros.commands.pipeline import PipelineOptions, run_pipeline
from epipose_ros.topic_qos import LATCHED_QOS, RESULT_QOS

pytest.importorskip("torch", reason="the trainer and inference nodes need torch")

CAMERAS = ["cam0", "cam1", "cam2"]
EPIPOSE = Path(sys.executable).parent / "epipose"
FRAMES = 60


def _params(folder: Path) -> Path:
    """One params file for both runs: the same detector noise and calibration frames."""
    return tiny_bag_params(folder)


class _Listener:
    """What a user's own node hears of the live rig: diagnostics, extrinsics, labels."""

    def __init__(self, ros: RosHarness):
        node = ros.node("live_listener")
        self.statuses: dict[str, dict[str, str]] = {}
        self.extrinsics: PoseArray | None = None
        self.labels = 0
        self._lock = threading.Lock()
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 50)
        node.create_subscription(
            PoseArray, "/epipose/extrinsics", self._on_extrinsics, LATCHED_QOS
        )
        node.create_subscription(PointCloud2, "/cam0/pose3d_label", self._on_label, RESULT_QOS)
        node.create_subscription(PointCloud2, "/cam2/pose3d", self._on_skeleton, RESULT_QOS)
        self.skeletons = 0

    def _on_diagnostics(self, message: DiagnosticArray) -> None:
        with self._lock:
            self.statuses.update(conversions.diagnostic_values(message))

    def _on_extrinsics(self, message: PoseArray) -> None:
        self.extrinsics = message

    def _on_label(self, message: PointCloud2) -> None:
        self.labels += 1

    def _on_skeleton(self, message: PointCloud2) -> None:
        points, _ = conversions.cloud_to_pose3d(message)
        self.skeletons += int(np.isfinite(points).all())

    def status(self, name: str) -> dict[str, str]:
        with self._lock:
            return dict(self.statuses.get(name, {}))


def _live(params: Path, *nodes: str) -> subprocess.Popen:
    command = [str(EPIPOSE), "live", "--cameras", *CAMERAS, "--params-file", str(params)]
    return subprocess.Popen(
        [*command, "--nodes", *nodes], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _stop(process: subprocess.Popen, signal_number: int) -> tuple[int, str]:
    process.send_signal(signal_number)
    try:
        _, stderr = process.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        raise
    return process.returncode, stderr


def _rotations(message: PoseArray) -> np.ndarray:
    return np.stack([R for R, _ in conversions.pose_array_to_extrinsics(message)])


def test_live_agrees_with_the_pipeline_on_a_played_bag_and_exits_on_sigint(tmp_path):
    params = _params(tmp_path)
    out = tmp_path / "pipeline.mcap"
    run_pipeline(TINY, out, PipelineOptions(params_file=str(params), learn=False))
    (offline,) = [m.message for m in BagReader(out).messages(topics=["/epipose/extrinsics"])]

    ros = RosHarness()
    live = _live(params, "detector", "calibration", "trainer", "inference")
    try:
        listener = _Listener(ros)
        names = ["epipose/detector", "epipose/calibration", "epipose/trainer"]
        assert wait_for(lambda: all(listener.status(n) for n in names), 60), listener.statuses
        play = subprocess.run(
            [str(EPIPOSE), "bag", "play", str(TINY), "--rate", "0.5", "--delay", "5"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert play.returncode == 0, play.stderr[-2000:]
        calibrated = lambda: listener.status("epipose/calibration").get("state") == "calibrated"  # noqa: E731
        assert wait_for(calibrated, 30), str(listener.statuses)
        assert wait_for(lambda: listener.extrinsics is not None, 10)
        status = listener.status("epipose/calibration")
        sets = int(status["sets"])
        assert wait_for(lambda: listener.labels >= 0.9 * sets, 20)
        # >= 90 % of the synchronised sets labelled. The sets themselves: 51-60 of the 60
        # frames measured here; the first images a played bag sends can be lost in the
        # live process's start-up (best-effort, keep-last 5), as on a real rig.
        # (its count on /diagnostics, once a second, may lag the label messages it counts)
        labelled = lambda: int(listener.status("epipose/calibration")["labels"])  # noqa: E731
        assert wait_for(lambda: labelled() >= 0.9 * sets, 5), (labelled(), sets)
        assert sets >= 0.75 * FRAMES, status
        # the four nodes: the trainer learns from the live labels
        trained = lambda: listener.status("epipose/trainer").get("state") == "done"  # noqa: E731
        assert wait_for(trained, 60), listener.status("epipose/trainer")
        errors = relative_rotation_errors_deg(_rotations(listener.extrinsics), _rotations(offline))
        assert max(errors.values()) < 0.2, errors  # other frames: live loses some at start
        # ... and the inference node, started once the trainer's checkpoint exists, serves cam2
        assert wait_for(lambda: listener.status("epipose/inference/cam2"), 20)
        cam2 = ["/cam2/image_raw/compressed", "/cam2/camera_info", "/epipose/ground_truth",
                "/epipose/reference_extrinsics"]  # fmt: skip
        play = subprocess.run(
            [str(EPIPOSE), "bag", "play", str(TINY), "--rate", "0.5", "--delay", "5", "--topics",
             *cam2],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert play.returncode == 0, play.stderr[-2000:]
        assert wait_for(lambda: listener.skeletons >= 0.8 * FRAMES, 20), listener.skeletons
    finally:
        code, stderr = _stop(live, signal.SIGINT)
        ros.close()
    assert code == 0, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-3000:]
    assert (tmp_path / "run" / "last.pt").exists()


def test_live_exits_cleanly_on_sigterm(tmp_path):
    ros = RosHarness()
    live = _live(_params(tmp_path), "detector", "calibration")
    try:
        listener = _Listener(ros)
        assert wait_for(lambda: listener.status("epipose/calibration"), 60)
    finally:
        code, stderr = _stop(live, signal.SIGTERM)
        ros.close()
    assert code == 0, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-3000:]


def test_live_refuses_what_it_cannot_run():
    run = subprocess.run(
        [str(EPIPOSE), "live", "--cameras", "cam0", "cam1", "--inference-camera", "cam9"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert run.returncode == 2 and "--inference-camera cam9 is not one of" in run.stderr


def _children(pid: int) -> list[int]:
    """The processes ``pid`` started (Linux's /proc)."""
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(child) for child in path.read_text().split()] if path.exists() else []


def _alive(pid: int) -> bool:
    status = Path(f"/proc/{pid}/status")
    return status.exists() and "State:\tZ" not in status.read_text()


def test_live_runs_each_node_in_a_process_and_leaves_none_behind_when_killed(tmp_path):
    ros = RosHarness()
    live = _live(_params(tmp_path), "detector", "calibration")
    try:
        listener = _Listener(ros)
        names = ["epipose/detector", "epipose/calibration"]
        assert wait_for(lambda: all(listener.status(n) for n in names), 60), listener.statuses
        nodes = _children(live.pid)
        assert len(nodes) == 2, nodes  # one process a node
        live.kill()  # no chance to stop its nodes itself
        live.wait(timeout=10)
        assert wait_for(lambda: not any(_alive(pid) for pid in nodes), 30), nodes
    finally:
        if live.poll() is None:
            live.kill()
        ros.close()
