"""BagPlayer and BagRecorder over real DDS: what is played into a recorder comes back out of its
bag byte for byte, latched topics included; the recorder process closes its file on SIGTERM and
SIGINT. Every wait has a deadline, so a discovery problem fails a test instead of hanging it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import rclpy
from geometry_msgs.msg import Pose, PoseArray
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from repo_paths import ROOT
from sensor_msgs.msg import Image
from std_msgs.msg import String

from epipose_ros.bag import BagReader, BagWriter
from epipose_ros.nodes.bag_player import BagPlayer, playback_qos
from epipose_ros.nodes.bag_recorder import BagRecorder, subscription_qos

LATCHED = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
START_NS = 1_700_000_000_000_000_000
POSES = 21  # one second of 20 Hz
IMAGES = 5


def wait_for(condition: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


def write_test_bag(path: Path) -> None:
    """A latched extrinsics message, then 1 s of 20 Hz poses interleaved with a few images."""
    with BagWriter(path) as writer:
        extrinsics = PoseArray(poses=[Pose(), Pose()])
        extrinsics.header.frame_id = "cam0"
        writer.write("/epipose/extrinsics", extrinsics, START_NS, qos=LATCHED)
        for index in range(POSES):
            stamp = START_NS + 10_000_000 + index * 50_000_000
            poses = PoseArray(poses=[Pose()])
            poses.poses[0].position.x = float(index)
            writer.write("/cam0/poses", poses, stamp)
            if index % 5 == 0:
                image = Image(height=2, width=3, encoding="mono8", step=3, data=bytes(range(6)))
                image.header.frame_id = f"image {index}"
                writer.write("/cam0/image_raw", image, stamp + 1_000_000)


def raw_by_topic(path: Path) -> dict[str, list[bytes]]:
    found: dict[str, list[bytes]] = {}
    for message in BagReader(path).messages(raw=True):
        found.setdefault(message.topic, []).append(message.message)
    return found


@pytest.fixture
def ros() -> Iterator[tuple[Context, MultiThreadedExecutor]]:
    """An rclpy context of this test's own, with an executor spinning in a thread."""
    context = Context()
    rclpy.init(args=None, context=context)
    executor = MultiThreadedExecutor(num_threads=2, context=context)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        yield context, executor
    finally:
        executor.shutdown(timeout_sec=2.0)
        rclpy.try_shutdown(context=context)
        spinner.join(timeout=2.0)


# ---------------------------------------------------------------- without DDS traffic


def test_qos_choices_match_every_offer():
    best_effort = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    reliable = QoSProfile(depth=5)
    latched = subscription_qos([LATCHED, LATCHED])
    assert latched.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert latched.reliability == ReliabilityPolicy.RELIABLE
    mixed = subscription_qos([LATCHED, best_effort])
    assert mixed.durability == DurabilityPolicy.VOLATILE
    assert mixed.reliability == ReliabilityPolicy.BEST_EFFORT
    assert subscription_qos([reliable]).reliability == ReliabilityPolicy.RELIABLE
    assert playback_qos(()).reliability == ReliabilityPolicy.RELIABLE
    assert playback_qos(()).depth == 10


def test_pace_hook_replaces_sleeping(tmp_path: Path, ros: tuple[Context, MultiThreadedExecutor]):
    context, _ = ros
    bag = tmp_path / "in.mcap"
    write_test_bag(bag)
    calls: list[tuple[int, str]] = []
    # At rate 1e-3 sleeping would take 17 minutes; the hook is the only pacing.
    player = BagPlayer(
        bag, rate=1e-3, pace=lambda t, topic: calls.append((t, topic)), context=context
    )
    try:
        started = time.monotonic()
        assert player.play() == 1 + POSES + IMAGES
        assert time.monotonic() - started < 5.0
    finally:
        player.destroy_node()
    expected = [(m.log_time_ns, m.topic) for m in BagReader(bag).messages(raw=True)]
    assert calls == expected


def test_loop_and_stop(tmp_path: Path, ros: tuple[Context, MultiThreadedExecutor]):
    context, _ = ros
    bag = tmp_path / "in.mcap"
    write_test_bag(bag)
    total = 1 + POSES + IMAGES
    player: BagPlayer | None = None

    def stop_after_two_passes(log_time_ns: int, topic: str) -> None:
        assert player is not None
        if player.published == 2 * total:  # asked before the first message of pass 3
            player.stop()

    player = BagPlayer(bag, loop=True, pace=stop_after_two_passes, context=context)
    try:
        assert player.play() == 2 * total
    finally:
        player.destroy_node()

    slow = BagPlayer(bag, rate=0.01, context=context)
    try:
        slow.start()
        wait_for(lambda: slow.published >= 1, 15.0, "the slow player's first message")
        slow.stop()
        assert slow.wait(timeout=2.0)
        assert slow.finished.done() and slow.finished.result() < total
    finally:
        slow.destroy_node()


# ---------------------------------------------------------------- player into recorder


def test_play_into_recorder_round_trip(tmp_path: Path, ros: tuple[Context, MultiThreadedExecutor]):
    context, executor = ros
    bag, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    write_test_bag(bag)
    recorded = raw_by_topic(bag)

    # The latched topic is played before any recorder exists: only transient local brings it.
    latcher = BagPlayer(bag, topics=["/epipose/extrinsics"], node_name="latcher", context=context)
    player = BagPlayer(
        bag, topics=["/cam0/poses", "/cam0/image_raw"], rate=2.0, clock=True, context=context
    )
    recorder: BagRecorder | None = None
    try:
        assert latcher.play() == 1
        recorder = BagRecorder(out, discovery_period_s=0.1, context=context)
        executor.add_node(recorder)
        wanted = {"/epipose/extrinsics", "/cam0/poses", "/cam0/image_raw", "/clock"}
        wait_for(
            lambda: wanted <= set(recorder.recorded_topics), 10.0, "the recorder to subscribe"
        )
        wait_for(
            lambda: all(player.count_subscribers(topic) > 0 for topic in player.topics),
            10.0,
            "the player's publishers to match",
        )
        wait_for(
            lambda: recorder.message_counts.get("/epipose/extrinsics") == 1,
            5.0,
            "the latched message",
        )

        started = time.monotonic()
        published = player.play()
        elapsed = time.monotonic() - started
        assert published == POSES + IMAGES
        # 1.0 s of bag at rate 2: about 0.5 s. Loose bounds, the machine is shared.
        assert 0.4 < elapsed < 3.0, elapsed
        wait_for(
            lambda: (
                recorder.message_counts.get("/cam0/poses") == POSES
                and recorder.message_counts.get("/cam0/image_raw") == IMAGES
            ),
            5.0,
            "every message to arrive",
        )
        recorder.close()
    finally:
        if recorder is not None:
            executor.remove_node(recorder)
            recorder.destroy_node()
        player.destroy_node()
        latcher.destroy_node()

    reader = BagReader(out)
    assert reader.complete
    back = raw_by_topic(out)
    for topic in ("/epipose/extrinsics", "/cam0/poses", "/cam0/image_raw"):
        assert back[topic] == recorded[topic], topic
    topics = {topic.name: topic for topic in reader.topics()}
    assert topics["/epipose/extrinsics"].type_name == "geometry_msgs/msg/PoseArray"
    (offer,) = topics["/epipose/extrinsics"].qos_profiles
    assert offer.durability == "transient_local"
    assert topics["/cam0/poses"].qos_profiles[0].durability == "volatile"
    # The recorder's log times are receive times: in order, and spread like the playback.
    times = [m.log_time_ns for m in reader.messages(topics=["/cam0/poses"], raw=True)]
    assert times == sorted(times)
    assert 0.3e9 < times[-1] - times[0] < 3e9

    clock = [m.message for m in reader.messages(topics=["/clock"])]
    # /clock keeps only its newest tick (depth 1, as rosbag2's player does): on a loaded machine
    # a tick can be replaced before the recorder takes it, so not every one arrives. A tick goes
    # out before each of the 26 messages and 40 a second between them: half of 26 at least.
    assert len(clock) >= (POSES + IMAGES) // 2, len(clock)
    clock_ns = [c.clock.sec * 1_000_000_000 + c.clock.nanosec for c in clock]
    assert clock_ns == sorted(clock_ns)
    # /clock comes from its own writer, so its last tick may still be in flight when the last
    # image has arrived; it is the last message's time or at most one tick before.
    last_played = max(m.log_time_ns for m in BagReader(bag).messages(raw=True))
    assert START_NS < clock_ns[0] and last_played - 100_000_000 <= clock_ns[-1] <= last_played


# ---------------------------------------------------------------- the recorder process


def _recorder_process(out: Path, *arguments: str, **options) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "epipose_ros.nodes.bag_recorder", "-o", str(out), *arguments]
        + ["--flush-period", "0.2"],
        cwd=ROOT,
        env=os.environ.copy(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **options,
    )


def _messages_on_disk(out: Path) -> int:
    """Complete messages a reader finds in the recorder's file while it is being written."""
    try:
        return sum(1 for _ in BagReader(out).messages(strict=False, raw=True))
    except Exception:  # not created yet, or its header not yet flushed
        return 0


def _record_in_a_process(out: Path, signal_number: int) -> tuple[int, str]:
    """Run the recorder process, publish 1 latched + 20 messages, send it ``signal_number``."""
    process = _recorder_process(out, "/chatter", "/latched")
    context = Context()
    rclpy.init(args=None, context=context)
    node = Node("chatter_source", context=context)
    try:
        latched = node.create_publisher(String, "/latched", LATCHED)
        latched.publish(String(data="calibration"))
        chatter = node.create_publisher(String, "/chatter", QoSProfile(depth=50))
        wait_for(
            lambda: chatter.get_subscription_count() > 0 and latched.get_subscription_count() > 0,
            15.0,
            "the recorder process to subscribe",
        )
        for index in range(20):
            chatter.publish(String(data=f"message {index}"))
            time.sleep(0.005)
        wait_for(lambda: _messages_on_disk(out) >= 21, 30.0, "21 messages flushed to the file")
        process.send_signal(signal_number)
        output, _ = process.communicate(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    return process.returncode, output


@pytest.mark.parametrize(
    "signal_number", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"]
)
def test_recorder_process_closes_the_file_on_a_signal(tmp_path: Path, signal_number: int):
    out = tmp_path / "recorded.mcap"
    returncode, output = _record_in_a_process(out, signal_number)
    assert returncode == 0, output
    assert "wrote 21 messages" in output, output
    reader = BagReader(out)
    assert reader.complete
    assert [m.message.data for m in reader.messages(topics=["/chatter"])] == [
        f"message {index}" for index in range(20)
    ]
    assert [m.message.data for m in reader.messages(topics=["/latched"])] == ["calibration"]
    (offer,) = next(t for t in reader.topics() if t.name == "/latched").qos_profiles
    assert offer.durability == "transient_local"


def test_a_killed_recorder_leaves_what_it_flushed(tmp_path: Path):
    out = tmp_path / "killed.mcap"
    returncode, output = _record_in_a_process(out, signal.SIGKILL)
    assert returncode == -signal.SIGKILL, output
    reader = BagReader(out)
    assert not reader.complete
    chatter = [m.message.data for m in reader.messages(topics=["/chatter"], strict=False)]
    assert chatter == [f"message {index}" for index in range(20)]
    assert reader.damage is not None and reader.damage.kind == "truncated"
    assert "after 21 complete messages" in str(reader.damage)


def _limit_file_size() -> None:
    """In the recorder process: files may not grow past 3 MB (writes then fail with EFBIG, as
    on a full disk) and SIGXFSZ, which would kill it instead, is ignored."""
    import resource

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (3_000_000, 3_000_000))


def test_a_recorder_whose_writes_fail_reports_them_and_keeps_what_it_wrote(tmp_path: Path):
    out = tmp_path / "full.mcap"
    process = _recorder_process(
        out, "/frames", "--compression", "none", preexec_fn=_limit_file_size
    )
    context = Context()
    rclpy.init(args=None, context=context)
    node = Node("frame_source", context=context)
    payload = os.urandom(200_000)

    def publish(count: int, first: int) -> None:
        for index in range(first, first + count):
            frame = Image(height=1, width=len(payload), encoding="mono8", step=len(payload))
            frame.data = payload
            frame.header.frame_id = f"frame {index}"
            frames.publish(frame)
            time.sleep(0.02)

    try:
        frames = node.create_publisher(Image, "/frames", QoSProfile(depth=50))
        wait_for(lambda: frames.get_subscription_count() > 0, 15.0, "the recorder to subscribe")
        publish(3, 0)
        wait_for(lambda: _messages_on_disk(out) >= 3, 30.0, "the first 3 frames on disk")
        publish(20, 3)  # 4 MB more: past the limit
        wait_for(lambda: out.stat().st_size >= 3_000_000, 30.0, "a write to fail at the limit")
        publish(3, 23)  # after the failure: never written (counted if they arrive in time)
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=20)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    assert process.returncode == 1, output
    assert "could not write" in output and "File too large" in output, output
    assert "write(s) failed or not tried" in output, output
    reader = BagReader(out)
    recorded = [m.message.header.frame_id for m in reader.messages(strict=False)]
    assert recorded[:3] == ["frame 0", "frame 1", "frame 2"], recorded
    assert recorded == [f"frame {index}" for index in range(len(recorded))]  # a prefix, intact
    assert len(recorded) < 23
