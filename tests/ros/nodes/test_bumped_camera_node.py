"""A rig that changes under the calibration node, over DDS: a known 4-camera rig, then camera
2 rolled 8 degrees about its optical axis (the node names it, labels with the other three
meanwhile, re-estimates it and publishes the new extrinsics); a camera that falls silent and
comes back; and cameras that join or leave through the ``cameras`` parameter, set as ``ros2
param set`` does."""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import replace

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from ros_fixtures import RosHarness, wait_for
from sensor_msgs.msg import CameraInfo, PointCloud2
from std_srvs.srv import Trigger

from epipose_core.cameras.calibration_files import save_calibration
from epipose_core.cameras.camera import Camera
from epipose_core.geometry import rotation_angle_deg
from epipose_core.synthetic import make_scene, observe, rolled
from epipose_ros import conversions
from epipose_ros.nodes.calibration import CalibrationNode
from epipose_ros.topic_qos import LATCHED_QOS, RESULT_QOS

NAMES = ["cam0", "cam1", "cam2", "cam3"]
BUMPED = 2
BUMP_AT = 40  # frames before camera 2 is rolled
N_FRAMES = 130
STAMP0 = 1_800_000_000_000_000_000
PERIOD = 33_333_333


class _Rig:
    """Publishes the four cameras' camera_info and pose2d, and collects what the node says."""

    def __init__(self, ros: RosHarness):
        self.node = ros.node("test_rig")
        self.poses = {
            n: self.node.create_publisher(PointCloud2, f"{n}/pose2d", RESULT_QOS) for n in NAMES
        }
        self.infos = {
            n: self.node.create_publisher(CameraInfo, f"{n}/camera_info", 10) for n in NAMES
        }
        self.sent: Counter[str] = Counter()  # pose2d published to a matched subscriber
        self.reader: CalibrationNode | None = None  # the node under test, once it is up
        self.labels: dict[str, list[int]] = {n: [] for n in NAMES}  # frames labelled
        self.extrinsics: list[PoseArray] = []
        self.diagnostics: list[dict] = []
        for name in NAMES:
            self.node.create_subscription(
                PointCloud2, f"{name}/pose3d_label",
                lambda m, name=name: self.labels[name].append(self._frame(m)), RESULT_QOS,
            )  # fmt: skip
        self.node.create_subscription(
            PoseArray, "epipose/extrinsics", self.extrinsics.append, LATCHED_QOS
        )
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_status, 10)

    @staticmethod
    def _frame(message: PointCloud2) -> int:
        return (conversions.stamp_to_ns(message.header.stamp) - STAMP0) // PERIOD

    def _on_status(self, message: DiagnosticArray) -> None:
        for name, values in conversions.diagnostic_values(message).items():
            if name.endswith("epipose/calibration"):
                self.diagnostics.append(values)

    def publish(self, cameras: list[Camera], points2d, confidence, frame: int, silent=()) -> None:
        """Every camera's frame ``frame`` but the ``silent``, then wait until the node read it."""
        for index in range(len(NAMES)):
            if index not in silent:
                self.publish_one(cameras, points2d, confidence, index, frame)
        self.wait_until_read()

    def publish_one(self, cameras: list[Camera], points2d, confidence, index: int, frame: int):
        """Camera ``index``'s camera_info and pose2d of ``frame``."""
        name = NAMES[index]
        header = conversions.header(STAMP0 + frame * PERIOD, f"{name}_optical_frame")
        self.infos[name].publish(conversions.camera_to_camera_info(cameras[index], header))
        self.sent[name] += self.poses[name].get_subscription_count() > 0
        self.poses[name].publish(
            conversions.pose2d_to_cloud(
                points2d[index, frame][None], confidence[index, frame][None], header
            )
        )

    def wait_until_read(self) -> None:
        """Until the node has read every pose2d sent to the cameras it listens to: these tests
        judge what the node does with a changed rig, and a camera that stops is told from one
        whose poses are late by the wall clock (``arrival_grace_ms``), which a busy machine
        can stretch; late poses have a test of their own."""
        node = self.reader
        if node is None:
            return

        def all_read() -> bool:
            listening = node.session.active_cameras
            return all(node.poses_by_camera[name] >= self.sent[name] for name in listening)

        assert wait_for(all_read, 60), (dict(node.poses_by_camera), dict(self.sent))


def _finish(node: CalibrationNode, rig: _Rig) -> None:
    """The node's flush, once it has read every pose2d sent (sets that arrive after the
    flush stay held back)."""
    rig.wait_until_read()
    node.finish()


def _known_rig(ros, scene, tmp_path, **parameters) -> tuple[CalibrationNode, _Rig]:
    """A calibration node given the scene's true rig (extrinsics_file), and the rig that feeds
    it, matched and with the known extrinsics latched."""
    known = tmp_path / "known.json"
    save_calibration(known, list(scene.cameras))
    values = {"cameras": NAMES, "extrinsics_file": str(known), "publish_markers": False,
              "diagnostics_period_s": 0.2, **parameters}  # fmt: skip
    overrides = [Parameter(name, value=value) for name, value in values.items()]
    node = ros.add(CalibrationNode(context=ros.context, parameter_overrides=overrides))
    rig = _Rig(ros)
    rig.reader = node
    assert wait_for(lambda: all(rig.poses[n].get_subscription_count() for n in node.cameras))
    assert wait_for(lambda: len(rig.extrinsics) == 1)  # the known rig, latched
    return node, rig


def _longest_gap(labelled: set[int], first: int, end: int) -> tuple[int, int]:
    """[start, stop) of the longest run of frames in [first, end) with no label."""
    best, start = (first, first), None
    for frame in range(first, end + 1):
        if frame < end and frame not in labelled:
            start = frame if start is None else start
        elif start is not None:
            best, start = max(best, (start, frame), key=lambda run: run[1] - run[0]), None
    return best


def test_a_rolled_camera_is_named_re_estimated_and_published_while_the_others_label(ros, tmp_path):
    scene = make_scene(n_cameras=4, n_frames=N_FRAMES, noise_px=1.0)
    bumped = rolled(scene.cameras[BUMPED], 8.0)
    points2d, confidence = scene.points2d.copy(), scene.confidence.copy()
    later, weights, _ = observe([bumped], scene.points3d[BUMP_AT:], 1.0, seed=7)
    points2d[BUMPED, BUMP_AT:], confidence[BUMPED, BUMP_AT:] = later[0], weights[0]
    written = tmp_path / "rig.json"
    node, rig = _known_rig(ros, scene, tmp_path, calibration_file=str(written))
    for frame in range(N_FRAMES):
        # the camera_info stays the known one: only the detections say it moved
        rig.publish(scene.cameras, points2d, confidence, frame)
        time.sleep(0.01)
    _finish(node, rig)
    assert wait_for(lambda: len(rig.extrinsics) == 2, 30), "no new extrinsics"
    assert wait_for(lambda: len(rig.labels["cam0"]) >= N_FRAMES - 2)
    # cam2's labels stop within 30 sets of the bump (its longest gap: left out while it is
    # re-estimated from 30 sets), and start again once it is
    cam2 = set(rig.labels["cam2"])
    named_at, back_at = _longest_gap(cam2, BUMP_AT, N_FRAMES)
    assert BUMP_AT <= named_at < BUMP_AT + 30 and back_at - named_at >= 30
    assert {back_at, back_at + 1} <= cam2 and len(cam2 & set(range(back_at, N_FRAMES))) >= 25
    # no label with the stale cam2 between the bump and its naming: the labels wait
    # label_hold_sets (30) sets, and the held ones were labelled again without it
    stale = len(cam2 & set(range(BUMP_AT, named_at)))
    assert stale == 0, stale
    # the others labelled every frame meanwhile
    for name in ("cam0", "cam1", "cam3"):
        assert set(range(named_at, back_at)) <= set(rig.labels[name]), name
    # the new extrinsics (in camera 0's frame) hold cam2 within 0.2 deg of the rolled truth,
    # the others as they were
    published = [R for R, _ in conversions.pose_array_to_extrinsics(rig.extrinsics[-1])]
    before = [R for R, _ in conversions.pose_array_to_extrinsics(rig.extrinsics[0])]
    truth = bumped.R @ scene.cameras[0].R.T
    assert rotation_angle_deg(published[BUMPED] @ truth.T) < 0.2
    assert rotation_angle_deg(before[BUMPED] @ truth.T) == pytest.approx(8.0, abs=0.01)
    for index in (0, 1, 3):
        assert rotation_angle_deg(published[index] @ before[index].T) < 1e-6
    # and the calibration file, and /diagnostics, say so
    from epipose_core.cameras.calibration_files import load_calibration

    saved = load_calibration(written)[BUMPED]
    assert rotation_angle_deg(saved.R @ bumped.R.T) < 0.2
    assert wait_for(lambda: rig.diagnostics and rig.diagnostics[-1].get("bumps/cam2") == "1")
    assert rig.diagnostics[-1]["drift/state"] == "watching"
    assert rig.diagnostics[-1]["bumps/cam0"] == "0"


@pytest.mark.parametrize("turned_deg", [0.0, 8.0])
def test_a_camera_that_falls_silent_comes_back_and_is_re_estimated_if_it_moved(
    ros, tmp_path, turned_deg
):
    """cam2 stops for 40 frames (the others label on), then comes back as it was, or rolled
    8 deg (moved while it was off): labelled again at once, or named and re-estimated."""
    silent, back = range(30, 70), 70
    scene = make_scene(n_cameras=4, n_frames=N_FRAMES, noise_px=1.0, seed=3)
    moved = rolled(scene.cameras[BUMPED], turned_deg)
    points2d, confidence = scene.points2d.copy(), scene.confidence.copy()
    later, weights, _ = observe([moved], scene.points3d[back:], 1.0, seed=7)
    points2d[BUMPED, back:], confidence[BUMPED, back:] = later[0], weights[0]
    node, rig = _known_rig(ros, scene, tmp_path)
    for frame in range(N_FRAMES):
        off = (BUMPED,) if frame in silent else ()
        rig.publish(scene.cameras, points2d, confidence, frame, silent=off)
        time.sleep(0.01)
    _finish(node, rig)
    assert wait_for(lambda: len(rig.labels["cam0"]) >= N_FRAMES - 2), (
        {n: sorted(set(range(N_FRAMES)) - set(f)) for n, f in rig.labels.items()},
        node.counts,
    )
    assert set(silent) <= set(rig.labels["cam1"])  # the others labelled on without it
    cam2 = set(rig.labels["cam2"])
    assert not cam2 & set(silent)
    assert wait_for(lambda: rig.diagnostics and "bumps/cam2" in rig.diagnostics[-1])
    if turned_deg == 0:  # as it was: labelled again from its first frame back, nobody named
        assert len(cam2 & set(range(back, N_FRAMES))) >= N_FRAMES - back - 2, sorted(
            set(range(back, N_FRAMES)) - cam2
        )
        assert rig.diagnostics[-1]["bumps/cam2"] == "0" and len(rig.extrinsics) == 1
        return
    assert wait_for(lambda: len(rig.extrinsics) == 2, 30), "the moved camera was not re-estimated"
    published = [R for R, _ in conversions.pose_array_to_extrinsics(rig.extrinsics[-1])]
    truth = moved.R @ scene.cameras[0].R.T
    assert rotation_angle_deg(published[BUMPED] @ truth.T) < 0.2
    assert rig.diagnostics[-1]["bumps/cam2"] == "1"


@pytest.mark.parametrize("grace_ms", [0.0, 3000.0])
def test_a_camera_whose_poses_come_a_second_late_keeps_its_labels(ros, tmp_path, grace_ms):
    """cam3's pose2d fall 30 frames (1 s of stamps) behind the other cameras' and catch up at
    the end, as a busy node or a slow link delivers them: with the arrival grace every frame
    is labelled in all four cameras; by the stamps alone (grace 0) cam3 loses its labels."""
    frames, lag, late = 100, 30, 3
    scene = make_scene(n_cameras=4, n_frames=frames, noise_px=1.0, seed=5)
    node, rig = _known_rig(ros, scene, tmp_path, arrival_grace_ms=grace_ms)
    points2d, confidence = scene.points2d, scene.confidence
    sent = 0
    for frame in range(frames):
        for index in range(late):
            rig.publish_one(scene.cameras, points2d, confidence, index, frame)
        if frame < 10 or frame >= 10 + 2 * lag or frame % 2 == 0:  # falls behind, then keeps up
            rig.publish_one(scene.cameras, points2d, confidence, late, sent)
            sent += 1
        time.sleep(0.01)
    for frame in range(sent, frames):  # the backlog's rest
        rig.publish_one(scene.cameras, points2d, confidence, late, frame)
    _finish(node, rig)
    assert wait_for(lambda: len(rig.labels["cam0"]) >= frames), node.counts
    cam3 = set(rig.labels["cam3"])
    statistics = node.session.sync.statistics
    if grace_ms:
        assert cam3 == set(range(frames)), sorted(set(range(frames)) - cam3)
        assert statistics.rejected_late == 0
    else:  # the test can fail: without the grace the late camera's poses are refused
        assert len(cam3) < frames - lag, len(cam3)
        assert statistics.rejected_late >= lag


def _set_cameras(rig: _Rig, names: list[str]):
    """Set the node's ``cameras`` through its parameter service: the SetParametersResult."""
    client = AsyncParameterClient(rig.node, "calibration")
    assert client.wait_for_services(10.0)
    future = client.set_parameters([Parameter("cameras", value=names)])
    assert wait_for(future.done, 10)
    return future.result().results[0]


def test_a_camera_that_joins_at_run_time_is_placed_published_and_labels(ros, tmp_path):
    joins_at, joining = 20, 3
    scene = make_scene(n_cameras=4, n_frames=N_FRAMES, noise_px=1.0, seed=5)
    written = tmp_path / "rig.json"
    node, rig = _known_rig(ros, scene, tmp_path, cameras=NAMES[:3], refine_after_join=False,
                           calibration_file=str(written))  # fmt: skip
    refused = _set_cameras(rig, ["cam0", "cam 3"])
    assert not refused.successful and "cam 3" in refused.reason
    for frame in range(N_FRAMES):
        if frame == joins_at:
            assert _set_cameras(rig, NAMES).successful
        rig.publish(scene.cameras, scene.points2d, scene.confidence, frame)
        time.sleep(0.01)
    _finish(node, rig)
    assert wait_for(lambda: len(rig.extrinsics) == 2, 30), "the joining camera was not placed"
    assert wait_for(lambda: len(rig.labels["cam0"]) >= N_FRAMES - 2)
    # placed against the others from its first resection_sets (30) sets, then labelled
    cam3 = set(rig.labels["cam3"])
    assert cam3 and joins_at + 29 <= min(cam3) <= joins_at + 32
    assert len(cam3) >= N_FRAMES - min(cam3) - 2, (
        sorted(set(range(min(cam3), N_FRAMES)) - cam3),
        node.session.bump_values(),
    )
    placed = conversions.pose_array_to_extrinsics(rig.extrinsics[-1])
    assert len(placed) == 4 and len(conversions.pose_array_to_extrinsics(rig.extrinsics[0])) == 3
    truth = scene.cameras[joining].R @ scene.cameras[0].R.T
    assert rotation_angle_deg(placed[joining][0] @ truth.T) < 0.3
    from epipose_core.cameras.calibration_files import load_calibration

    saved = {camera.name: camera for camera in load_calibration(written)}
    assert set(saved) == set(NAMES)
    assert np.linalg.norm(saved["cam3"].center - scene.cameras[3].center) < 0.02
    assert wait_for(lambda: rig.diagnostics and "bumps/cam3" in rig.diagnostics[-1])
    assert not any(key.startswith("joining/") for key in rig.diagnostics[-1])


def test_a_camera_joining_with_a_k_of_zeros_is_placed_with_its_focal_length(ros, tmp_path):
    """cam3's camera_info says K = 0 (uncalibrated, ROS's convention): placed with the focal
    length found from the labels, published on epipose/cam3/camera_info."""
    scene = make_scene(n_cameras=4, n_frames=80, noise_px=1.0, seed=9)
    intrinsics = scene.cameras[3].K.copy()
    intrinsics[0, 0] = intrinsics[1, 1] = 800.0
    truth = replace(scene.cameras[3], K=intrinsics, dist=np.zeros(0))
    later, weights, _ = observe([truth], scene.points3d, 1.0, seed=4)
    node, rig = _known_rig(ros, scene, tmp_path, cameras=NAMES[:3], refine_after_join=False)
    published: list[CameraInfo] = []
    rig.node.create_subscription(
        CameraInfo, "epipose/cam3/camera_info", published.append, LATCHED_QOS
    )
    assert _set_cameras(rig, NAMES).successful
    for frame in range(80):
        rig.publish(scene.cameras, scene.points2d, scene.confidence, frame, silent=(3,))
        header = conversions.header(STAMP0 + frame * PERIOD, "cam3_optical_frame")
        info = conversions.camera_to_camera_info(truth, header)
        info.k, info.p = [0.0] * 9, [0.0] * 12  # uncalibrated
        rig.infos["cam3"].publish(info)
        rig.sent["cam3"] += 1
        rig.poses["cam3"].publish(
            conversions.pose2d_to_cloud(later[0, frame][None], weights[0, frame][None], header)
        )
        time.sleep(0.01)
    _finish(node, rig)
    assert wait_for(lambda: published, 30), "cam3 was not placed"
    # 30 sets of one person, some 4 m away: its distance and focal length trade off (834 px
    # measured); refine_after_join (off here) then fits them with the others'
    assert published[-1].k[0] == pytest.approx(800.0, rel=0.06)
    placed = conversions.pose_array_to_extrinsics(rig.extrinsics[-1])[3][0]
    assert rotation_angle_deg(placed @ (truth.R @ scene.cameras[0].R.T).T) < 0.5  # 0.30


def test_a_rig_that_grew_is_calibrated_again_once_the_new_camera_has_seen_enough(ros, tmp_path):
    """refine_after_join: cam3 joins at frame 20 and is placed; once it has seen the person in
    min_frames (50) frames the four are self-calibrated together, the labels going on."""
    scene = make_scene(n_cameras=4, n_frames=N_FRAMES, noise_px=1.0, seed=8)
    node, rig = _known_rig(ros, scene, tmp_path, cameras=NAMES[:3], min_frames=50)
    for frame in range(N_FRAMES):
        if frame == 20:
            assert _set_cameras(rig, NAMES).successful
        rig.publish(scene.cameras, scene.points2d, scene.confidence, frame)
        time.sleep(0.01)
    assert wait_for(lambda: len(rig.extrinsics) == 3, 60), "no calibration after the join"
    _finish(node, rig)
    assert wait_for(lambda: len(rig.labels["cam0"]) >= N_FRAMES - 2)
    assert node.counts["calibrations"] == 1 and not node.session.joined
    found = conversions.pose_array_to_extrinsics(rig.extrinsics[-1])
    truth = [camera.R @ scene.cameras[0].R.T for camera in scene.cameras]
    assert len(found) == 4
    assert max(rotation_angle_deg(R @ T.T) for (R, _), T in zip(found, truth)) < 0.5


def test_a_camera_removed_at_run_time_labels_no_more_and_the_others_go_on(ros, tmp_path):
    leaves_at = 40
    scene = make_scene(n_cameras=4, n_frames=80, noise_px=1.0, seed=6)
    node, rig = _known_rig(ros, scene, tmp_path)
    for frame in range(80):
        if frame == leaves_at:
            assert _set_cameras(rig, ["cam0", "cam1", "cam3"]).successful
        rig.publish(scene.cameras, scene.points2d, scene.confidence, frame)  # cam2 still talks
        time.sleep(0.01)
    _finish(node, rig)
    assert wait_for(lambda: len(rig.labels["cam0"]) >= 78)
    assert max(rig.labels["cam2"]) < leaves_at
    assert set(range(leaves_at, 78)) <= set(rig.labels["cam1"])
    assert wait_for(lambda: rig.diagnostics and "cameras_removed" in rig.diagnostics[-1])
    assert "cam2" in rig.diagnostics[-1]["cameras_removed"]
    # recalibrating the changed rig: the three cameras it has now, from their tracks
    client = rig.node.create_client(Trigger, "epipose/recalibrate")
    assert client.wait_for_service(timeout_sec=10)
    future = client.call_async(Trigger.Request())
    assert wait_for(future.done, 10) and future.result().success, future.result()
    assert wait_for(lambda: len(rig.extrinsics) == 2, 60), "the changed rig did not calibrate"
    assert node.cameras == ["cam0", "cam1", "cam3"]
    recalibrated = [R for R, _ in conversions.pose_array_to_extrinsics(rig.extrinsics[-1])]
    truth = [scene.cameras[i].R @ scene.cameras[0].R.T for i in (0, 1, 3)]
    assert max(rotation_angle_deg(R @ T.T) for R, T in zip(recalibrated, truth)) < 0.5
