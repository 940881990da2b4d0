"""The 2D backend registry: one list that the detector node, the CLI and the offline path read."""

from __future__ import annotations

import pytest
from rclpy.parameter import Parameter
from repo_paths import TINY
from ros_fixtures import RosHarness, wait_for

from epipose_core.detectors.backends import (
    BACKENDS,
    DetectorSettings,
    backend_named,
    make_detector,
)
from epipose_ros.cli import build_parser
from epipose_ros.nodes.detector import DetectorNode


def _detector_choices(command: str) -> list[str]:
    parser = build_parser()
    commands = next(action for action in parser._actions if action.dest == "command")
    options = commands.choices[command]._option_string_actions
    return list(options["--detector"].choices)


def test_every_cli_detector_choice_is_a_registered_backend():
    assert _detector_choices("pipeline") == ["auto", *BACKENDS]
    assert _detector_choices("label") == list(BACKENDS)
    # calibrate has no --checkpoint, so it offers only the backends that need none.
    assert _detector_choices("calibrate") == [
        name for name, backend in BACKENDS.items() if not backend.needs_checkpoint
    ]


def test_an_unknown_backend_is_refused_with_the_choices():
    with pytest.raises(ValueError, match=r"unknown detector backend 'yolo'.*'mediapipe'"):
        backend_named("yolo")
    with pytest.raises(ValueError, match="needs a checkpoint"):
        make_detector("torch", DetectorSettings())
    with pytest.raises(ValueError, match="needs the camera's true pose"):
        make_detector("ground_truth", DetectorSettings())


def test_the_detector_node_reads_the_registry():
    ros = RosHarness()
    try:
        with pytest.raises(ValueError, match=r"unknown detector backend 'yolo'.*'ground_truth'"):
            DetectorNode(
                context=ros.context,
                parameter_overrides=[
                    Parameter("cameras", value=["cam0"]),
                    Parameter("backend", value="yolo"),
                ],
            )
    finally:
        ros.close()


def test_the_ground_truth_detector_finds_each_camera_of_the_reference_rig_by_name(tmp_path):
    """cameras listed in another order than the bag's: every camera is still projected through
    its own true pose (epipose/reference_tf names them), not through the one at its index."""
    import numpy as np
    from sensor_msgs.msg import PointCloud2

    from epipose_ros import conversions
    from epipose_ros.commands.offline import read_rig
    from epipose_ros.nodes.bag_player import BagPlayer
    from epipose_ros.topic_qos import RESULT_QOS

    tiny = TINY
    rig = read_rig(tiny)
    reordered = [rig.names[2], rig.names[0], rig.names[1]]
    ros = RosHarness(single_threaded=True)
    try:
        ros.add(
            DetectorNode(
                context=ros.context,
                parameter_overrides=[
                    Parameter("cameras", value=reordered),
                    Parameter("backend", value="ground_truth"),
                    Parameter("image_transport", value="compressed"),
                    Parameter("reliable_images", value=True),
                    Parameter("image_queue_depth", value=200),
                    Parameter("queue_size", value=200),
                ],
            )
        )
        heard: dict[str, dict[int, conversions.PoseReading]] = {name: {} for name in rig.names}
        listener = ros.node("pose_listener")
        for name in rig.names:
            listener.create_subscription(
                PointCloud2,
                f"/{name}/pose2d",
                lambda message, name=name: heard[name].__setitem__(
                    conversions.stamp_to_ns(message.header.stamp),
                    conversions.read_pose2d(message),
                ),
                RESULT_QOS,
            )
        player = ros.add(BagPlayer(tiny, context=ros.context))
        # DDS drops what is sent before a subscription is matched: start once all are
        assert wait_for(lambda: all(player.count_subscribers(t) > 0 for t in player.topics))
        player.play()
        # (a frame whose ground truth is late is skipped and counted: not what is tested here)
        enough = lambda: all(len(poses) >= rig.frames - 5 for poses in heard.values())  # noqa: E731
        assert wait_for(enough, 30), {name: len(poses) for name, poses in heard.items()}
    finally:
        ros.close()
    for index, name in enumerate(rig.names):
        for stamp, pose in heard[name].items():
            expected = rig.reference[index].project(rig.ground_truth[stamp][0])
            assert np.allclose(pose.points[0], expected, atol=1e-3, equal_nan=True), (name, stamp)
            assert pose.ids.tolist() == [0], (name, stamp)  # the bag's one person, id 0


def test_the_ground_truth_detector_publishes_every_person_with_the_truth_ids():
    """Two people in the ground truth with ids 3 and 8: pose2d has both rows, in the truth's
    order, and its id field carries 3 and 8."""
    import numpy as np
    from geometry_msgs.msg import PoseArray
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2

    from epipose_core.synthetic import ring_of_cameras, walking_person
    from epipose_ros import conversions
    from epipose_ros.topic_qos import LATCHED_QOS, RESULT_QOS

    camera = ring_of_cameras(2, image_size=(320, 240), focal_px=300.0)[0]
    ros = RosHarness(single_threaded=True)
    try:
        ros.add(
            DetectorNode(
                context=ros.context,
                parameter_overrides=[
                    Parameter("cameras", value=["cam0"]),
                    Parameter("backend", value="ground_truth"),
                    Parameter("reliable_images", value=True),
                ],
            )
        )
        source = ros.node("truth_source")
        images = source.create_publisher(Image, "cam0/image_raw", RESULT_QOS)
        infos = source.create_publisher(CameraInfo, "cam0/camera_info", 10)
        truth = source.create_publisher(PointCloud2, "epipose/ground_truth", RESULT_QOS)
        reference = source.create_publisher(PoseArray, "epipose/reference_extrinsics", LATCHED_QOS)
        poses: list[PointCloud2] = []
        source.create_subscription(PointCloud2, "cam0/pose2d", poses.append, RESULT_QOS)
        assert wait_for(lambda: images.get_subscription_count() > 0)
        assert wait_for(lambda: truth.get_subscription_count() > 0)
        header = conversions.header(1_000_000_000, "cam0_optical_frame")
        reference.publish(
            conversions.extrinsics_to_pose_array(
                [camera], conversions.header(0, "world"), relative_to_first=False
            )
        )
        infos.publish(conversions.camera_to_camera_info(camera, header))
        walker = walking_person(1)[0]
        people = np.stack([walker, walker + [0.3, 0.0, 0.0]])  # side by side
        truth.publish(conversions.pose3d_to_cloud(people, None, header, ids=np.array([3, 8])))
        pixels = np.zeros((camera.height, camera.width, 3), np.uint8)
        images.publish(conversions.array_to_image(pixels, header))
        assert wait_for(lambda: len(poses) == 1, 30)
    finally:
        ros.close()
    reading = conversions.read_pose2d(poses[0])
    assert reading.ids.tolist() == [3, 8]
    expected = camera.project(people)
    assert np.allclose(reading.points, expected, atol=1e-3, equal_nan=True)
