"""The 2D backend registry: one list that the detector node, the CLI and the offline path read."""

from __future__ import annotations

from pathlib import Path

import pytest
from rclpy.parameter import Parameter
from ros_fixtures import RosHarness, wait_for

from epipose_core.detectors import BACKENDS, DetectorSettings, backend_named, make_detector
from epipose_ros.cli import build_parser
from epipose_ros.detector_node import DetectorNode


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
    from epipose_ros.offline import read_rig
    from epipose_ros.player import BagPlayer
    from epipose_ros.qos import RESULT_QOS

    tiny = Path(__file__).resolve().parents[1] / "bags" / "tiny.mcap"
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
        heard: dict[str, dict[int, np.ndarray]] = {name: {} for name in rig.names}
        listener = ros.node("pose_listener")
        for name in rig.names:
            listener.create_subscription(
                PointCloud2,
                f"/{name}/pose2d",
                lambda message, name=name: heard[name].__setitem__(
                    conversions.stamp_to_ns(message.header.stamp),
                    conversions.cloud_to_pose2d(message)[0],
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
        for stamp, points in heard[name].items():
            expected = rig.reference[index].project(rig.ground_truth[stamp][0])
            assert np.allclose(points[0], expected, atol=1e-3, equal_nan=True), (name, stamp)
