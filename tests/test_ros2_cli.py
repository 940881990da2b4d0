"""The nodes under ROS 2's own tools: ``ros2 launch``, ``ros2 run``, ``ros2 node/topic/service``.

They come from ``.venv-ros2``, which ``tools/build_ros2_cli.py`` builds from mirrors of ros2cli,
launch and launch_ros (PyPI has no wheel of them); without it these tests are skipped. Each test
talks on a ROS domain of its own: the worker's node domain and the two private ones that
tests/conftest.py gives it, discovery on localhost. The nodes run the ground-truth detector on
``bags/tiny.mcap``, which ``ros2 run epipose_ros bag_player`` plays.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from repo_paths import ROOT, TINY
from ros_fixtures import RosHarness, tiny_bag_params, wait_for
from sensor_msgs.msg import PointCloud2

from epipose_ros.topic_qos import RESULT_QOS

ROS2 = ROOT / ".venv-ros2" / "bin" / "ros2"
LAUNCH_FILE = ROOT / "launch" / "epipose.launch.py"
pytestmark = pytest.mark.skipif(
    not ROS2.is_file(),
    reason=f"no {ROS2.relative_to(ROOT)}: build it with .venv/bin/python tools/build_ros2_cli.py",
)

CAMERAS = "[cam0, cam1, cam2]"
FRAMES = 60  # bags/tiny.mcap: 60 synchronised frames of 3 cameras
# The player waits this long before its first message, so that the nodes have discovered its
# publishers (a new process on a loaded machine takes a few seconds): as tests/ros/commands/
# test_live.py plays.
PLAYER_DELAY_S = "4"


def _domain(index: int) -> int:
    """This worker's index-th ROS domain (0: its node domain, 1 and 2: its private ones)."""
    domains = [os.environ["ROS_DOMAIN_ID"], *os.environ["EPIPOSE_PRIVATE_DOMAINS"].split(",")]
    return int(domains[index])


class Rig:
    """A domain, the environment of the ros2 commands on it, and a label counter in it."""

    def __init__(self, domain: int, folder: Path, monkeypatch: pytest.MonkeyPatch):
        self.folder = folder
        self.environment = dict(
            os.environ,
            ROS_DOMAIN_ID=str(domain),
            ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
            ROS_LOG_DIR=str(folder / "log"),
            PYTHONUNBUFFERED="1",
        )
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))  # read by rclpy.init of the harness
        self.ros = RosHarness()
        self.labels = 0
        self._lock = threading.Lock()
        node = self.ros.node("ros2_cli_listener")
        node.create_subscription(PointCloud2, "/cam0/pose3d_label", self._on_label, RESULT_QOS)
        self.params = tiny_bag_params(folder)

    def _on_label(self, message: PointCloud2) -> None:
        with self._lock:
            self.labels += 1

    def label_count(self) -> int:
        with self._lock:
            return self.labels

    def settled_label_count(self) -> int:
        """The labels so far, once none has come for 3 s (the pass's last have come then)."""
        count = -1
        while count != self.label_count():
            count = self.label_count()
            wait_for(lambda: self.label_count() != count, 3)  # noqa: B023 - read at once
        return count

    def ros2(self, *arguments: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
        """``ros2 <arguments>`` to its end; its output is in the result."""
        return subprocess.run(
            [str(ROS2), *arguments],
            capture_output=True,
            text=True,
            timeout=timeout,
            env=self.environment,
            cwd=ROOT,
        )

    def ros2_until(
        self, *arguments: str, holds: Callable[[str], bool]
    ) -> subprocess.CompletedProcess[str]:
        """``ros2 <arguments>`` again until ``holds`` its output (each call discovers anew)."""
        result = self.ros2(*arguments)
        for _ in range(60):
            if result.returncode == 0 and holds(result.stdout):
                break
            time.sleep(0.5)
            result = self.ros2(*arguments)
        return result

    def launch(self, *arguments: str) -> subprocess.Popen[str]:
        """``ros2 launch epipose_ros epipose.launch.py`` on the rig, its output to launch.log."""
        command = [str(ROS2), "launch", "epipose_ros", "epipose.launch.py", f"cameras:={CAMERAS}"]
        command += [f"params_file:={self.params}", *arguments]
        log = open(self.folder / "launch.log", "w")  # noqa: SIM115 - closed by stop_launch
        return subprocess.Popen(
            command,
            stdout=log,
            stderr=subprocess.STDOUT,
            text=True,
            env=self.environment,
            cwd=ROOT,
            # A shell that starts the suite in the background ignores SIGINT for it, and that
            # would pass to launch and to its nodes: they get the default back.
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
            start_new_session=True,  # its nodes in its process group, for _stopped
        )

    def launch_output(self) -> str:
        return (self.folder / "launch.log").read_text()

    def stop_launch(self, launch: subprocess.Popen[str], signal_number: int) -> int:
        """Send ``signal_number`` to launch; its exit status (killed after 60 s)."""
        launch.send_signal(signal_number)
        try:
            return launch.wait(timeout=60)
        except subprocess.TimeoutExpired:
            launch.kill()
            launch.wait()
            raise

    def play(self) -> subprocess.CompletedProcess[str]:
        """``ros2 run epipose_ros bag_player bags/tiny.mcap`` to its end."""
        played = self.ros2(
            "run", "epipose_ros", "bag_player", str(TINY), "--delay", PLAYER_DELAY_S, timeout=120
        )
        assert played.returncode == 0, played.stdout[-2000:] + played.stderr[-2000:]
        return played

    def wait_for_nodes(self, launch: subprocess.Popen[str], *names: str) -> None:
        """Until ``ros2 node list`` lists every one of ``names`` (an error if launch ends)."""

        def listed() -> bool:
            assert launch.poll() is None, f"launch ended:\n{self.launch_output()}"
            found = self.ros2("node", "list", "--no-daemon").stdout.split()
            return all(name in found for name in names)

        assert wait_for(listed, 90), f"ros2 node list never had {names}:\n{self.launch_output()}"

    def close(self) -> None:
        self.ros.close()
        self.ros2("daemon", "stop")  # in case a command started one despite --no-daemon


def _ros2(*arguments: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(ROS2), *arguments], capture_output=True, text=True, timeout=60, cwd=ROOT
    )


def test_ros2_pkg_finds_epipose_ros_in_the_venv():
    prefix = _ros2("pkg", "prefix", "epipose_ros")
    assert prefix.stdout.strip() == sys.prefix, prefix.stdout + prefix.stderr
    executables = _ros2("pkg", "executables", "epipose_ros").stdout.split()
    for name in ("detector_node", "calibration_node", "trainer_node", "inference_node"):
        assert name in executables
    assert "bag_player" in executables


def test_ros2_launch_takes_the_launch_file_by_path_too():
    shown = _ros2("launch", str(LAUNCH_FILE), "--show-args")
    assert shown.returncode == 0, shown.stdout + shown.stderr
    assert "'cameras':" in shown.stdout, shown.stdout
    assert str(ROOT / "config" / "epipose.yaml") in shown.stdout  # its default params file


@pytest.fixture
def rig(request: pytest.FixtureRequest, tmp_path, monkeypatch) -> Iterator[Rig]:
    rig = Rig(_domain(request.param), tmp_path, monkeypatch)
    yield rig
    rig.close()


def _stopped(launch: subprocess.Popen[str]) -> None:
    """After a test, whatever happened in it: launch and every node it started have ended."""
    if launch.poll() is None:
        launch.send_signal(signal.SIGINT)
        try:
            launch.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pass
    with contextlib.suppress(ProcessLookupError):  # a node left behind by a failed launch
        os.killpg(launch.pid, signal.SIGKILL)
    launch.wait()


@pytest.mark.parametrize("rig", [0], indirect=True)
def test_launch_runs_the_four_nodes_on_a_played_bag_and_stops_on_sigint(rig):
    """Ctrl-C mid-training: every node ends cleanly, and the trainer started again resumes at
    the step it had reached (its periodic checkpoint is an hour away)."""
    from diagnostic_msgs.msg import DiagnosticArray

    from epipose_core.models import read_checkpoint
    from epipose_ros import conversions

    rig.params.write_text(
        rig.params.read_text().replace(
            "max_steps: 30", "max_steps: 0\n    checkpoint_period_s: 3600.0"
        )
    )  # max_steps 0: no budget, train until stopped
    steps: list[int] = []

    def heard(message: DiagnosticArray) -> None:
        status = conversions.diagnostic_values(message).get("epipose/trainer", {})
        if "step" in status:
            steps.append(int(status["step"]))

    rig.ros.node("trainer_listener").create_subscription(
        DiagnosticArray, "/diagnostics", heard, 10
    )
    launch = rig.launch()
    try:
        rig.wait_for_nodes(launch, "/detector", "/calibration", "/trainer")
        rig.play()
        assert wait_for(lambda: rig.label_count() >= FRAMES // 2, 60), rig.launch_output()
        assert wait_for(lambda: steps and steps[-1] >= 3, 120), (steps[-3:], rig.launch_output())
        status = rig.stop_launch(launch, signal.SIGINT)
    finally:
        _stopped(launch)
    output = rig.launch_output()
    assert status == 0, output
    assert "escalating to 'SIGTERM'" not in output, output
    # every node ended cleanly: no traceback of a worker publishing on a dead context, no
    # "process has died" (the inference node respawns until its model exists: exit code 1)
    assert "Traceback" not in output and "exit code -2" not in output, output
    assert "Failed to publish" not in output, output
    reached = read_checkpoint(rig.folder / "run" / "last.pt")["training"]["step"]
    assert reached >= steps[-1], (reached, steps[-1])
    trainer = subprocess.Popen(
        [str(ROS2), "run", "epipose_ros", "trainer_node", "--ros-args", "--params-file",
         str(rig.params)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=rig.environment,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # as launch's, above
        start_new_session=True,
    )  # fmt: skip
    try:
        resumed = trainer.stdout.readline()
        while resumed and "training from step" not in resumed:
            resumed = trainer.stdout.readline()
    finally:
        # Ctrl-C in a terminal: to the process group (ros2 run passes no signal on itself)
        os.killpg(trainer.pid, signal.SIGINT)
        try:
            rest, _ = trainer.communicate(timeout=60)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(trainer.pid, signal.SIGKILL)
    assert f"training from step {reached}" in resumed, resumed + rest
    assert trainer.returncode == 0, rest


@pytest.mark.parametrize("rig", [1], indirect=True)
def test_ros2_run_player_twice_and_the_nodes_label_both_passes(rig):
    launch = rig.launch("nodes:=[detector, calibration]")
    try:
        rig.wait_for_nodes(launch, "/detector", "/calibration")
        rig.play()
        assert wait_for(lambda: rig.label_count() >= FRAMES // 2, 60), rig.launch_output()
        first = rig.settled_label_count()
        rig.play()
        second = lambda: rig.label_count() - first  # noqa: E731
        assert wait_for(lambda: second() >= FRAMES * 0.9, 60), (second(), rig.launch_output())
        assert rig.stop_launch(launch, signal.SIGINT) == 0, rig.launch_output()
    finally:
        _stopped(launch)


@pytest.mark.parametrize("rig", [2], indirect=True)
def test_ros2_node_topic_service_and_param_against_the_running_nodes(rig):
    launch = rig.launch("nodes:=[detector, calibration]")
    try:
        rig.wait_for_nodes(launch, "/detector", "/calibration")
        expected_topics = {
            "/cam0/image_raw/compressed [sensor_msgs/msg/CompressedImage]",
            "/cam2/pose2d [sensor_msgs/msg/PointCloud2]",
            "/cam1/pose3d_label [sensor_msgs/msg/PointCloud2]",
            "/epipose/extrinsics [geometry_msgs/msg/PoseArray]",
            "/diagnostics [diagnostic_msgs/msg/DiagnosticArray]",
        }
        topics = rig.ros2_until(
            "topic", "list", "-t", "--no-daemon",
            holds=lambda output: expected_topics <= set(output.splitlines()),
        )  # fmt: skip
        assert expected_topics <= set(topics.stdout.splitlines()), topics.stdout + topics.stderr
        service = "/epipose/recalibrate: std_srvs/srv/Trigger"
        info = rig.ros2_until(
            "node", "info", "/calibration", "--no-daemon", holds=lambda output: service in output
        )
        assert service in info.stdout, info.stdout + info.stderr
        minimum = rig.ros2_until(
            "param", "get", "/calibration", "min_frames", "--no-daemon", holds=bool
        )
        assert minimum.stdout.strip() == "Integer value is: 40", minimum.stdout + minimum.stderr

        rig.play()
        assert wait_for(lambda: rig.label_count() >= FRAMES // 2, 60), rig.launch_output()
        called = rig.ros2("service", "call", "/epipose/recalibrate", "std_srvs/srv/Trigger")
        assert called.returncode == 0, called.stdout + called.stderr
        calibrating = re.search(
            r"success=True, message='calibrating from (\d+) frames'", called.stdout
        )
        # the frames the node had when called: a busy machine may still be delivering the last
        assert calibrating and int(calibrating.group(1)) >= 0.9 * FRAMES, called.stdout
        # latched: without the daemon's graph, echo would subscribe volatile and get nothing
        extrinsics = rig.ros2(
            "topic", "echo", "--once", "--no-daemon", "--qos-durability", "transient_local",
            "--qos-reliability", "reliable", "/epipose/extrinsics", "geometry_msgs/msg/PoseArray",
        )  # fmt: skip
        assert extrinsics.returncode == 0, extrinsics.stderr
        assert extrinsics.stdout.count("orientation:") == 3, extrinsics.stdout
        assert rig.stop_launch(launch, signal.SIGINT) == 0, rig.launch_output()
    finally:
        _stopped(launch)
