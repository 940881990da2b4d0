"""The detector and calibration nodes as real rclpy nodes over DDS (this run's own domain)."""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from rclpy.parameter import Parameter
from repo_paths import ROOT
from ros_fixtures import RosHarness, wait_for
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_srvs.srv import Trigger

from epipose_core.cameras.calibration_files import save_calibration
from epipose_core.geometry import relative_rotation_errors_deg
from epipose_core.synthetic import make_scene, ring_of_cameras, walking_person
from epipose_ros import conversions
from epipose_ros.nodes.calibration import CalibrationNode
from epipose_ros.nodes.detector import DetectorNode
from epipose_ros.topic_qos import LATCHED_QOS, RESULT_QOS

NAMES = ["cam0", "cam1", "cam2"]
STAMP0 = 1_800_000_000_000_000_000
PERIOD = 33_333_333


@pytest.fixture(scope="module")
def scene():
    return make_scene(n_cameras=3, n_frames=120, noise_px=1.0)


class _Source:
    """Publishes camera_info and pose2d like a detector would, and collects the results."""

    def __init__(self, ros: RosHarness, names=NAMES):
        self.node = ros.node("test_source")
        self.poses = {
            n: self.node.create_publisher(PointCloud2, f"{n}/pose2d", RESULT_QOS) for n in names
        }
        self.infos = {
            n: self.node.create_publisher(CameraInfo, f"{n}/camera_info", 10) for n in names
        }
        self.labels: dict[str, list[PointCloud2]] = {n: [] for n in names}
        self.extrinsics: list[PoseArray] = []
        for name in names:
            self.node.create_subscription(
                PointCloud2, f"{name}/pose3d_label", self.labels[name].append, RESULT_QOS
            )

    def listen_to_extrinsics(self):
        self.node.create_subscription(
            PoseArray, "epipose/extrinsics", self.extrinsics.append, LATCHED_QOS
        )

    def publish(self, scene, frame: int, cameras=None, points=None, zero_k=False):
        stamp = STAMP0 + frame * PERIOD
        for index, name in enumerate(NAMES):
            if cameras is not None and index not in cameras:
                continue
            message_header = conversions.header(stamp, f"{name}_optical_frame")
            info = conversions.camera_to_camera_info(scene.cameras[index], message_header)
            if zero_k:  # ROS's uncalibrated camera
                info.k, info.p, info.d = [0.0] * 9, [0.0] * 12, []
            self.infos[name].publish(info)
            frame_points = scene.points2d[index, frame] if points is None else points
            self.poses[name].publish(
                conversions.pose2d_to_cloud(
                    frame_points[None], scene.confidence[index, frame][None], message_header
                )
            )


def _calibration_node(ros, **parameters) -> CalibrationNode:
    overrides = [Parameter("cameras", value=NAMES)] + [
        Parameter(name, value=value) for name, value in parameters.items()
    ]
    return ros.add(CalibrationNode(context=ros.context, parameter_overrides=overrides))


def _matched(source: _Source, node) -> bool:
    return all(p.get_subscription_count() > 0 for p in source.poses.values())


def test_calibration_node_self_calibrates_labels_backlog_and_recalibrates(ros, scene, tmp_path):
    written = tmp_path / "rig.json"
    node = _calibration_node(ros, min_frames=80, calibration_file=str(written))
    source = _Source(ros)
    source.listen_to_extrinsics()
    assert wait_for(lambda: _matched(source, node))
    for frame in range(100):
        source.publish(scene, frame)
    assert wait_for(lambda: len(source.extrinsics) == 1 and not node.busy, 60)
    assert wait_for(lambda: len(source.labels["cam1"]) >= 95)
    estimated = conversions.pose_array_to_extrinsics(source.extrinsics[0])
    errors = relative_rotation_errors_deg(
        np.stack([R for R, _ in estimated]), np.stack([c.R for c in scene.cameras])
    )
    assert max(errors.values()) < 1.0
    document = json.loads(written.read_text())
    assert document["cameras"][0]["name"] == "cam0"
    assert (document["units"], document["scale"]) == ("m", "height")  # the file says so
    # labels are in each camera's own frame, with the stamp of that camera's pose
    label = source.labels["cam2"][10]
    points, confidence = conversions.cloud_to_pose3d(label)
    assert label.header.frame_id == "cam2_optical_frame" and points.shape == (1, 17, 3)
    stamp = conversions.stamp_to_ns(label.header.stamp)
    truth = scene.cameras[2].to_camera_frame(scene.points3d[(stamp - STAMP0) // PERIOD])
    scale = np.linalg.norm(truth[0] - truth[10]) / np.linalg.norm(points[0, 0] - points[0, 10])
    assert scale == pytest.approx(1.0, rel=0.15)  # metric through the person's height
    # a Trigger re-calibrates from what it has, and the new extrinsics come out
    client = source.node.create_client(Trigger, "epipose/recalibrate")
    assert client.wait_for_service(timeout_sec=10)
    future = client.call_async(Trigger.Request())
    assert wait_for(future.done)
    assert future.result().success, future.result().message
    assert wait_for(lambda: len(source.extrinsics) == 2, 60)


def test_cameras_with_a_zero_k_get_their_focal_lengths_from_the_people(ros, tmp_path):
    """camera_info K of zeros (no intrinsics): the node guesses from the image size, finds the
    focal lengths with the extrinsics, and publishes them on epipose/<cam>/camera_info."""
    rig = ring_of_cameras(3, jitter=0.2, focal_px=550.0, distortion=(0.0,) * 5)
    scene = make_scene(cameras=rig, n_frames=100, noise_px=1.0)
    written = tmp_path / "rig.json"
    node = _calibration_node(ros, min_frames=80, calibration_file=str(written))
    source = _Source(ros)
    found: dict[str, CameraInfo] = {}
    for name in NAMES:
        source.node.create_subscription(
            CameraInfo, f"epipose/{name}/camera_info",
            lambda message, name=name: found.__setitem__(name, message), LATCHED_QOS,
        )  # fmt: skip
    assert wait_for(lambda: _matched(source, node))
    for frame in range(100):
        source.publish(scene, frame, zero_k=True)
    assert wait_for(lambda: len(found) == 3 and not node.busy, 120)
    focal = np.array([found[name].k[0] for name in NAMES])
    assert np.abs(focal / 550.0 - 1).max() < 0.02, focal  # the guess was 640 px
    assert found["cam1"].header.frame_id == "cam1_optical_frame"
    assert node.quality["focal_lengths_px"] == pytest.approx(focal, abs=0.1)
    assert all(0 < std < 10 for std in node.quality["focal_std_px"])
    saved = json.loads(written.read_text())["cameras"][2]
    assert saved["K"][0][0] == pytest.approx(focal[2], abs=0.1)
    assert saved["focal_std_px"] == node.quality["focal_std_px"][2]
    assert wait_for(lambda: len(source.labels["cam0"]) >= 95)


def test_a_replayed_recording_keeps_its_labels_coming(ros, scene, tmp_path):
    """The same 40 frames played twice (ros2 bag play --loop): the second pass's stamps jump back
    40 frames, and once a second camera confirms the jump the node starts its synchroniser over
    instead of refusing the rest."""
    known = tmp_path / "known.json"
    save_calibration(known, [c for c in scene.cameras])
    node = _calibration_node(ros, extrinsics_file=str(known), publish_markers=False)
    source = _Source(ros)
    assert wait_for(lambda: _matched(source, node))
    for _ in range(2):
        for frame in range(40):
            source.publish(scene, frame)
            time.sleep(0.005)
    # the flush once every pose2d is read: on a busy machine the node lags the publisher
    assert wait_for(lambda: node.counts["poses"] >= 2 * 40 * len(NAMES), 60)
    node.finish()
    # every frame of both passes is labelled in every camera (allowing for a set lost where
    # the cameras' first stamps of the second pass meet the first pass's last)
    assert wait_for(lambda: min(len(labels) for labels in source.labels.values()) >= 78), (
        {name: len(labels) for name, labels in source.labels.items()},
        node.counts,
    )
    statistics = node.session.sync.statistics
    assert node.counts["sets"] >= 78 and statistics.time_jumps == node.session.time_jumps == 1
    # the second pass's first pose2d waits for a second one to confirm the jump
    assert statistics.rejected_out_of_order == 1
    stamps = [conversions.stamp_to_ns(label.header.stamp) for label in source.labels["cam1"]]
    assert stamps.count(STAMP0 + 10 * PERIOD) == 2  # frame 10 labelled in both passes


def test_the_rig_frame_goes_onto_the_floor_once_the_labels_show_it(ros, scene, tmp_path):
    """REP 103 for RViz: after FLOOR_POSES labels /tf_static's rig frame has z up, on the floor
    (the synthetic world's z = 0), and each camera where it stands."""
    from epipose_core.people.session import FLOOR_POSES

    known = tmp_path / "known.json"
    save_calibration(known, [c for c in scene.cameras])
    node = _calibration_node(ros, extrinsics_file=str(known), publish_markers=False)
    source = _Source(ros)
    frames: list = []
    source.node.create_subscription(
        conversions.tf_message_class(), "/tf_static", frames.append, LATCHED_QOS
    )
    assert wait_for(lambda: _matched(source, node) and len(frames) == 1)
    for frame in range(FLOOR_POSES + 5):
        source.publish(scene, frame)
    assert wait_for(lambda: len(frames) == 2, 30)
    assert node.quality["floor"]["poses"] == FLOOR_POSES
    R0, t0 = conversions.tf_to_extrinsics(frames[-1])["cam0_optical_frame"]  # rig -> camera 0
    world_to_rig = R0.T @ scene.cameras[0].R, R0.T @ (scene.cameras[0].t - t0)
    # people stand along +z: the world's up is the rig's
    up = world_to_rig[0] @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(up[2])) < 2.0
    # and on z = 0 within 5 cm: the true floor under them, in the rig frame
    under = scene.points3d[:FLOOR_POSES, 0].copy()
    under[:, 2] = 0.0
    heights = (under @ world_to_rig[0].T + world_to_rig[1])[:, 2]
    assert np.abs(heights).max() < 0.05, heights


def test_known_extrinsics_label_at_once_and_a_stopped_camera_only_shrinks_sets(
    ros, scene, tmp_path
):
    known = tmp_path / "known.json"
    save_calibration(known, [c for c in scene.cameras])
    node = _calibration_node(ros, extrinsics_file=str(known), publish_markers=False)
    source = _Source(ros)
    assert wait_for(lambda: _matched(source, node))
    for frame in range(10):
        source.publish(scene, frame)
    assert wait_for(lambda: len(source.labels["cam0"]) == 10)
    for frame in range(10, 30):  # cam2 stops
        source.publish(scene, frame, cameras=(0, 1))
    assert wait_for(lambda: len(source.labels["cam0"]) >= 28)
    assert len(source.labels["cam2"]) == 10
    assert node.counts["partial_sets"] >= 18


def test_bad_pose_messages_are_counted_and_the_node_keeps_labelling(ros, scene, tmp_path):
    known = tmp_path / "known.json"
    save_calibration(known, list(scene.cameras))
    node = _calibration_node(ros, extrinsics_file=str(known))
    source = _Source(ros)
    assert wait_for(lambda: _matched(source, node))
    broken = PointCloud2(header=conversions.header(STAMP0, "cam0"), height=1, width=17)
    source.poses["cam0"].publish(broken)  # no fields, no data
    nan_points = np.full((17, 2), np.nan)
    source.publish(scene, 1, cameras=(0,), points=nan_points)  # NaN keypoints
    source.publish(scene, 1, cameras=(1, 2))
    source.publish(scene, 0)  # stamps out of order: older than what came before
    for frame in range(2, 8):
        source.publish(scene, frame)
    assert wait_for(lambda: len(source.labels["cam1"]) >= 7)
    assert node.counts["bad_messages"] == 1
    statistics = node.session.sync.statistics
    assert statistics.rejected_out_of_order + statistics.rejected_late >= 1
    first = conversions.cloud_to_pose3d(source.labels["cam1"][0])
    assert np.isfinite(first[0]).all()  # the NaN view was ignored, the other two triangulate


def _detector_with_a_feeder(ros, camera: str, feeder: str, compressed: bool = False):
    """A mediapipe detector node on ``camera`` (reliable images), the publishers of its images
    and camera_info, and the pose2d it publishes."""
    overrides = [Parameter("cameras", value=[camera]), Parameter("reliable_images", value=True)]
    if compressed:
        overrides.append(Parameter("image_transport", value="compressed"))
    node = ros.add(DetectorNode(context=ros.context, parameter_overrides=overrides))
    source = ros.node(feeder)
    image_type, suffix = (CompressedImage, "image_raw/compressed") if compressed else (
        Image, "image_raw"
    )  # fmt: skip
    images = source.create_publisher(image_type, f"{camera}/{suffix}", RESULT_QOS)
    infos = source.create_publisher(CameraInfo, f"{camera}/camera_info", 10)
    poses: list[PointCloud2] = []
    source.create_subscription(PointCloud2, f"{camera}/pose2d", poses.append, RESULT_QOS)
    assert wait_for(lambda: images.get_subscription_count() > 0)
    return node, images, infos, poses


def test_detector_node_reports_bad_images_and_keeps_running(ros):
    pytest.importorskip("mediapipe")
    node, images, infos, poses = _detector_with_a_feeder(ros, "cam0", "test_images")
    pixels = np.full((120, 160, 3), 90, np.uint8)
    message_header = conversions.header(STAMP0, "cam0_optical_frame")
    images.publish(conversions.array_to_image(pixels, message_header))  # no camera_info yet
    assert wait_for(lambda: len(poses) == 1, 30)
    info = CameraInfo(
        header=message_header, width=640, height=480, k=[500.0, 0, 320, 0, 500, 240, 0, 0, 1]
    )
    infos.publish(info)
    assert wait_for(lambda: "cam0" in node._camera_info)
    images.publish(conversions.array_to_image(pixels, message_header))  # disagrees with info
    odd = Image(header=message_header, height=2, width=2, encoding="32FC1", step=8, data=bytes(16))
    images.publish(odd)
    assert wait_for(lambda: node.stats()["rejected"] == 2)  # refused before decoding
    assert node._rejections.counts == {"image_size": 1, "image_encoding": 1}
    info.width, info.height = 160, 120
    infos.publish(info)
    assert wait_for(lambda: node._camera_info["cam0"].width == 160)
    images.publish(conversions.array_to_image(pixels, message_header))
    assert wait_for(lambda: len(poses) == 2, 30)
    assert poses[1].height == 0  # nobody in a grey image, and the message says so
    assert poses[1].header.stamp == message_header.stamp


def test_the_detector_warns_of_a_missing_camera_info_only_once_it_stays_missing(ros):
    """A camera's first image may come before its camera_info (no order between two topics):
    no warning for that; 30 images without one are worth one, and only one."""
    pytest.importorskip("mediapipe")
    from rcl_interfaces.msg import Log
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    warnings: list[str] = []

    def heard(log: Log) -> None:
        if log.name == "detector" and log.level == Log.WARN:
            warnings.append(log.msg)

    listener = ros.node("rosout_listener").create_subscription(
        Log, "/rosout", heard, QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    )
    node, images, _, poses = _detector_with_a_feeder(ros, "cam0", "test_images")
    assert wait_for(lambda: listener.get_publisher_count() >= 3)  # the listener, feeder, detector
    pixels = np.full((120, 160, 3), 90, np.uint8)

    def publish(count: int) -> None:
        for _ in range(count):
            stamp = STAMP0 + 33_000_000 * len(poses)
            images.publish(conversions.array_to_image(pixels, conversions.header(stamp, "cam0")))
            wanted = len(poses) + 1
            assert wait_for(lambda wanted=wanted: len(poses) == wanted, 30)

    publish(29)
    time.sleep(0.5)  # what /rosout had to say of them has arrived
    assert not any("camera_info" in text for text in warnings), warnings
    publish(11)
    assert wait_for(lambda: any("camera_info" in text for text in warnings))
    time.sleep(0.5)
    missing = [text for text in warnings if "camera_info" in text]
    assert len(missing) == 1 and missing[0].startswith("cam0: 30 images and no"), missing
    assert node.stats()["published"] == 40


def test_a_replayed_recording_is_detected_as_the_first_time(ros):
    """Real footage played twice into the mediapipe detector: after the jump back in time the
    camera's detector starts afresh, so the second pass gives the first pass's poses (followed
    on from the recording's end, BlazePose read its start otherwise)."""
    pytest.importorskip("mediapipe")
    from epipose_ros.bag import BagReader

    recording = BagReader(ROOT / "bags" / "real.mcap").messages(
        topics=["/cam02/image_raw/compressed", "/cam02/camera_info"]
    )
    frames = [item.message for item in recording][:60]  # 30 frames: 0.5 s at 60 fps
    node, images, infos, poses = _detector_with_a_feeder(ros, "cam02", "replay", compressed=True)
    for _ in range(2):
        for message in frames:
            if isinstance(message, CameraInfo):
                infos.publish(message)
                assert wait_for(lambda: "cam02" in node._camera_info)
                continue
            count = len(poses) + 1
            images.publish(message)
            assert wait_for(lambda: len(poses) == count, 30)  # noqa: B023 (called at once)
    half = len(poses) // 2
    first, second = poses[:half], poses[half:]
    assert half == 30 and node._restarts == {"cam02": 1}
    for before, again in zip(first, second):
        points_before, points_again = (conversions.read_pose2d(m).points for m in (before, again))
        assert len(points_before) >= 1
        np.testing.assert_allclose(points_again, points_before, atol=1e-3)


def _costly_png(width: int, height: int) -> bytes:
    """A gradient PNG: 17 kB on the wire at 2400 x 1800, about 20 ms for the detector to decode
    (a slow model, without the CPU threads of a real one that would starve DDS here)."""
    ramp_x = np.linspace(0, 255, width)[None, :].repeat(height, 0)
    ramp_y = np.linspace(0, 255, height)[:, None].repeat(width, 1)
    pixels = np.stack([ramp_x, ramp_y, np.full_like(ramp_x, 90)], -1).astype(np.uint8)
    ok, encoded = cv2.imencode(".png", pixels, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    assert ok
    return encoded.tobytes()


class _DetectorStatus:
    """The detector's latest /diagnostics values, as a user's tool sees them."""

    def __init__(self, node):
        self.values: dict[str, str] = {}
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_status, 50)

    def _on_status(self, message) -> None:
        for status in message.status:
            if status.name == "epipose/detector":
                self.values = {item.key: item.value for item in status.values}

    def number(self, key: str) -> int:
        return int(float(self.values.get(key, 0)))


@pytest.fixture
def one_thread():
    """A harness on one executor thread, which keeps up with many images where rclpy's
    multi-threaded one falls behind and loses some in DDS."""
    harness = RosHarness(single_threaded=True)
    yield harness
    harness.close()


def test_a_camera_four_times_as_fast_does_not_starve_the_others(one_thread):
    """Per-camera queues served round robin: f0 sends 4 frames for each frame of f1..f3, and
    together they send about twice what the detector can decode. Each camera gets all its
    frames or the same share as the others (the shared queue gave f0 four times the others'),
    and every frame that is not published is counted as dropped, per camera."""
    names, rounds, size = ["f0", "f1", "f2", "f3"], 60, (2400, 1800)
    cameras = ring_of_cameras(4, image_size=size, focal_px=1700.0)
    one_thread.add(
        DetectorNode(
            context=one_thread.context,
            parameter_overrides=[
                Parameter("cameras", value=names),
                Parameter("backend", value="ground_truth"),
                Parameter("image_transport", value="compressed"),
                Parameter("reliable_images", value=True),
                Parameter("image_queue_depth", value=100),  # the detector's queues drop, not DDS
                Parameter("diagnostics_period_s", value=0.1),
            ],
        )
    )
    source = one_thread.node("fair_source")
    status = _DetectorStatus(source)
    images = {
        n: source.create_publisher(CompressedImage, f"{n}/image_raw/compressed", RESULT_QOS)
        for n in names
    }
    infos = {n: source.create_publisher(CameraInfo, f"{n}/camera_info", 10) for n in names}
    truth = source.create_publisher(PointCloud2, "epipose/ground_truth", RESULT_QOS)
    reference = source.create_publisher(PoseArray, "epipose/reference_extrinsics", LATCHED_QOS)
    poses = {n: [] for n in names}
    for n in names:
        source.create_subscription(PointCloud2, f"{n}/pose2d", poses[n].append, RESULT_QOS)
    assert wait_for(lambda: all(p.get_subscription_count() > 0 for p in images.values()))
    reference.publish(
        conversions.extrinsics_to_pose_array(
            cameras, conversions.header(STAMP0, "world"), relative_to_first=False
        )
    )
    png = _costly_png(*size)
    decode_s = []
    for _ in range(5):
        begun = time.perf_counter()
        cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        decode_s.append(time.perf_counter() - begun)
    period_s = max(0.02, 7 * float(np.median(decode_s)) / 2)  # 7 frames a round: twice too many
    joints = walking_person(1)[0][None]
    sent = dict.fromkeys(names, 0)

    def send(name: str, stamp: int) -> None:
        truth.publish(conversions.pose3d_to_cloud(joints, None, conversions.header(stamp, "w")))
        header = conversions.header(stamp, f"{name}_optical_frame")
        images[name].publish(CompressedImage(header=header, format="png", data=png))
        sent[name] += 1

    for index, (name, camera) in enumerate(zip(names, cameras, strict=True)):
        infos[name].publish(conversions.camera_to_camera_info(camera, conversions.header(0, "")))
        send(name, STAMP0 - (index + 1) * 10_000_000)  # both ends matched: a pose comes back
    assert wait_for(lambda: all(len(poses[n]) == 1 for n in names), 30)
    started = time.monotonic()
    for index in range(rounds):
        stamps = [STAMP0 + (4 * index + k) * 10_000_000 for k in range(4)]
        for stamp in stamps:
            send("f0", stamp)
        for name in names[1:]:
            send(name, stamps[0])
        time.sleep(max(0.0, started + (index + 1) * period_s - time.monotonic()))

    def received() -> dict[str, int]:
        return {n: status.number(f"received/{n}") for n in names}

    # idle: every image that came in is published or dropped
    assert wait_for(
        lambda: (
            status.number("handled") == sum(received().values()) >= 0.75 * sum(sent.values())
            and sum(len(p) for p in poses.values()) == status.number("published")
        ),
        30,
    ), status.values
    published = {n: len(poses[n]) - 1 for n in names}  # without the first, matching one
    dropped = {n: status.number(f"dropped_oldest/{n}") for n in names}
    print(
        f"fairness: sent {sent}, received {received()}, published {published}, dropped {dropped}"
    )
    for n in names:
        assert published[n] + 1 + dropped[n] == received()[n], (n, published, dropped)
        assert received()[n] >= 0.75 * sent[n]  # a starved executor may lose a few in DDS
    assert status.number("errors") == 0
    assert dropped["f0"] > rounds  # the detector was saturated
    # Round robin: a camera gets all its frames or about the largest share any camera gets
    # (within 30 %; one queue for all gave 123, 60, 47 and 2: the last camera starved).
    share = max(published.values())
    for n in names:
        assert published[n] >= 0.7 * min(sent[n] - 1, share), (n, published, dropped)


@pytest.mark.parametrize("signal_name", ["SIGINT", "SIGTERM"])
def test_nodes_read_a_params_file_and_exit_cleanly_on_a_signal(tmp_path, signal_name):
    """`ros2 run epipose_ros calibration_node --ros-args --params-file ...`, as a process."""
    import os
    import signal
    import subprocess
    import sys

    params = tmp_path / "params.yaml"
    params.write_text(
        "calibration:\n  ros__parameters:\n    cameras: [a, b, c]\n    min_frames: 7\n"
        "    slop_ms: 5.0\n"
    )
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "epipose_ros.nodes.calibration",
            "--ros-args",
            "--params-file",
            str(params),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ),
    )
    harness = RosHarness()
    try:
        probe = harness.node("probe")
        assert wait_for(lambda: ("calibration", "/") in probe.get_node_names_and_namespaces(), 20)
        assert wait_for(
            lambda: any(name == "/c/pose2d" for name, _ in probe.get_topic_names_and_types()), 20
        )
        from rcl_interfaces.srv import GetParameters

        client = probe.create_client(GetParameters, "/calibration/get_parameters")
        assert client.wait_for_service(timeout_sec=10)
        future = client.call_async(GetParameters.Request(names=["min_frames", "slop_ms"]))
        assert wait_for(future.done)
        values = future.result().values
        assert (values[0].integer_value, values[1].double_value) == (7, 5.0)
    finally:
        harness.close()
        process.send_signal(getattr(signal, signal_name))
        output, _ = process.communicate(timeout=20)
    assert process.returncode == 0, output


_STUCK_TEARDOWN = """
import threading, time
from rclpy.node import Node
from epipose_ros.spin import spin_node

class Stuck(Node):
    def __init__(self):
        super().__init__("stuck")
        print("spinning", flush=True)

    def destroy_node(self):  # as Fast DDS once did in rclpy's teardown: never returns
        threading.Event().wait()

spin_node(Stuck, shutdown_limit_s=1.0)
"""


def test_a_node_whose_teardown_hangs_still_exits_on_sigterm():
    import os
    import signal
    import subprocess
    import sys

    process = subprocess.Popen(
        [sys.executable, "-c", _STUCK_TEARDOWN],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ),
    )
    try:
        assert process.stdout.readline().strip() == "spinning"
        started = time.monotonic()
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=20)
    finally:
        process.kill()
    assert time.monotonic() - started < 15
    assert process.returncode == 1
    assert "stuck in the middleware's teardown" in output, output


def test_a_params_file_that_breaks_a_range_is_refused(tmp_path):
    import subprocess
    import sys

    params = tmp_path / "params.yaml"
    params.write_text("calibration:\n  ros__parameters:\n    cameras: [a, b]\n    min_frames: 0\n")
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "epipose_ros.nodes.calibration",
            "--ros-args",
            "--params-file",
            str(params),
        ],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert run.returncode == 1 and "min_frames" in run.stderr
    assert "Traceback" not in run.stderr  # one line that says what to fix


def test_a_failed_calibration_is_reported_and_retried_only_while_the_buffer_can_grow(ros, scene):
    node = _calibration_node(ros, min_frames=10, max_frames=15)
    source = _Source(ros)
    assert wait_for(lambda: _matched(source, node))
    noise = np.random.default_rng(7)
    for frame in range(10):  # views that share no geometry: calibration must fail
        source.publish(scene, frame, points=noise.uniform(0, 600, (17, 2)))
    assert wait_for(lambda: node.counts["failed_calibrations"] == 1 and not node.busy, 60)
    for frame in range(10, 40):  # twice the data would not fit max_frames: no automatic retry
        source.publish(scene, frame)
    assert wait_for(lambda: node.counts["sets"] == 40)
    assert wait_for(lambda: not node.busy, 60)
    assert node.counts["failed_calibrations"] == 1 and node.counts["calibrations"] == 0


def test_config_file_sets_only_parameters_the_nodes_declare_with_their_defaults():
    """config/epipose.yaml documents every node's parameters: none misspelt, none stale."""
    import tempfile
    from pathlib import Path

    import rclpy
    import yaml
    from rclpy.context import Context

    from epipose_core.models import IntegralPoseNet, ModelConfig, save_checkpoint
    from epipose_ros.nodes.calibration import CalibrationNode
    from epipose_ros.nodes.detector import DetectorNode
    from epipose_ros.nodes.inference import InferenceNode
    from epipose_ros.nodes.trainer import TrainerNode

    config = yaml.safe_load((ROOT / "config" / "epipose.yaml").read_text())
    context = Context()
    rclpy.init(context=context)
    folder = Path(tempfile.mkdtemp())
    model = ModelConfig(backbone=18, depth_bins=4, input_size=32)
    checkpoint = save_checkpoint(folder / "model.pt", IntegralPoseNet(model))
    makers = {
        "detector": lambda overrides: DetectorNode(context=context, parameter_overrides=overrides),
        "calibration": lambda o: CalibrationNode(context=context, parameter_overrides=o),
        "trainer": lambda o: TrainerNode(context=context, parameter_overrides=o),
        "inference": lambda o: InferenceNode(context=context, parameter_overrides=o),
    }
    # paths a node writes or reads at start go to a scratch folder
    local = {
        "trainer": {"dataset_dir": str(folder / "d"), "run_dir": str(folder / "r")},
        "inference": {"checkpoint": str(checkpoint)},
    }
    try:
        assert set(config) == set(makers)
        for name, make in makers.items():
            written = config[name]["ros__parameters"]
            node = make(
                [Parameter(k, value=v) for k, v in local.get(name, {}).items()]
                + [Parameter(k, value=written[k]) for k in ("cameras",) if k in written]
            )
            try:
                declared = {
                    key: value
                    for key, value in node.get_parameters_by_prefix("").items()
                    if key not in ("use_sim_time", "start_type_description_service")
                }
                assert set(written) == set(declared), name
                for key, value in written.items():
                    if key not in local.get(name, {}):
                        # an empty array parameter left unset reads back as None
                        unset = value == [] and declared[key].value is None
                        assert unset or declared[key].value == value, f"{name}.{key}"
            finally:
                node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_a_bad_choice_in_a_params_file_stops_the_node_listing_the_choices(tmp_path):
    import subprocess
    import sys

    params = tmp_path / "params.yaml"
    params.write_text(
        "calibration:\n  ros__parameters:\n    cameras: [a, b]\n    triangulation: robuts\n"
    )
    run = subprocess.run(
        [sys.executable, "-m", "epipose_ros.nodes.calibration", "--ros-args", "--params-file"]
        + [str(params)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert run.returncode != 0
    assert "parameter 'triangulation' is 'robuts'; choose one of: dlt, polynomial" in run.stderr


def test_choices_are_refused_at_run_time_with_a_reason(ros):
    from epipose_ros.parameters import declare_choice

    node = _calibration_node(ros)
    (result,) = node.set_parameters([Parameter("triangulation", value="dlt")])
    assert not result.successful and "read-only" in result.reason  # fixed once started
    # a writable choice is checked on every change
    other = ros.node("choosing")
    assert declare_choice(other, "mode", "fast", ("fast", "exact"), "how", read_only=False)
    (result,) = other.set_parameters([Parameter("mode", value="fastest")])
    assert not result.successful and "choose one of: fast, exact" in result.reason
    assert other.set_parameters([Parameter("mode", value="exact")])[0].successful


def test_a_full_backlog_counts_the_sets_it_drops(ros, scene):
    node = _calibration_node(ros, min_frames=500, backlog=3)  # never calibrated here
    source = _Source(ros)
    assert wait_for(lambda: _matched(source, node))
    for frame in range(8):
        source.publish(scene, frame)
    assert wait_for(lambda: node.counts["sets"] == 8)
    assert node.counts["backlog_dropped"] == 5 and len(node.session.backlog) == 3


def test_a_shutdown_that_lands_while_the_executor_builds_its_wait_set_ends_quietly():
    # The race `epipose live` lost on SIGTERM: spin() checked the context, a signal shut it
    # down, and the wait set built on it raised RCLError instead of ExternalShutdownException.
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.impl.implementation_singleton import rclpy_implementation

    from epipose_ros.spin import ended_by_shutdown

    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("shutdown_race", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    rclpy.shutdown(context=context)
    with pytest.raises(rclpy_implementation.RCLError, match="context is not valid"):
        executor.spin_once(timeout_sec=0.1)  # what the executor meets in the race
    with ended_by_shutdown(context):
        executor.spin_once(timeout_sec=0.1)
    node.destroy_node()

    live = Context()
    rclpy.init(context=live)
    try:  # with the context up the same error is a real one, and is raised
        with pytest.raises(rclpy_implementation.RCLError), ended_by_shutdown(live):
            raise rclpy_implementation.RCLError("failed for another reason")
    finally:
        rclpy.try_shutdown(context=live)
