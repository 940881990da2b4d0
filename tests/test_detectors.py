"""The 2D backend registry: one list that the detector node, the CLI and the offline path read."""

from __future__ import annotations

import pytest
from rclpy.parameter import Parameter
from ros_fixtures import RosHarness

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
