"""A node's settings declared from one dataclass (epipose_ros.parameters.declare_config): each
field a parameter with its description, range or choices, read back into the dataclass."""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import rclpy
from rcl_interfaces.msg import ParameterType
from rclpy.context import Context
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from epipose_core.people.multiview import DEFAULT_ASSOCIATION_PX
from epipose_core.people.settings import DEFAULT_BACKLOG, RigSettings
from epipose_core.settings import setting
from epipose_ros.parameters import declare_config


@dataclass(frozen=True)
class Toy:
    count: int = setting(3, "how many", minimum=1)
    mode: str = setting("a", "which one", choices=("a", "b"), parameter="toy_mode")
    offsets: list = setting([], "one per camera", array_of="double")
    internal: int = 0  # not a parameter


@pytest.fixture
def context():
    context = Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


def _node(context, **values) -> Node:
    overrides = [Parameter(name, value=value) for name, value in values.items()]
    return Node("toy", context=context, parameter_overrides=overrides)


def test_every_field_is_a_parameter_read_back_into_the_dataclass(context):
    node = _node(context, count=5, offsets=[1.5, -2.0])
    try:
        assert declare_config(node, Toy) == Toy(count=5, mode="a", offsets=[1.5, -2.0])
        count = node.describe_parameter("count")
        assert count.description == "how many" and count.read_only
        assert count.integer_range[0].from_value == 1
        assert node.describe_parameter("toy_mode").additional_constraints == "one of: a, b"
        assert not node.has_parameter("internal") and not node.has_parameter("mode")
    finally:
        node.destroy_node()


def test_an_empty_list_default_is_an_array_of_its_type(context):
    node = _node(context)
    try:
        assert declare_config(node, Toy).offsets == []
        # declared with its type, left unset: a params file may give it doubles later
        assert node.describe_parameter("offsets").type == ParameterType.PARAMETER_DOUBLE_ARRAY
    finally:
        node.destroy_node()


@pytest.mark.parametrize(
    ("values", "error", "words"),
    [
        ({"count": 0}, InvalidParameterValueException, "count"),
        ({"toy_mode": "c"}, ValueError, "choose one of: a, b"),
    ],
)
def test_a_value_out_of_range_or_choices_stops_the_node(context, values, error, words):
    node = _node(context, **values)
    try:
        with pytest.raises(error, match=words):
            declare_config(node, Toy)
    finally:
        node.destroy_node()


@pytest.mark.parametrize(
    ("values", "words"),
    [
        ({"cameras": ["cam0"]}, "'cameras' needs at least 2 cameras"),
        ({"cameras": ["cam0", "cam1"], "rig_frame": ""}, "'rig_frame' is empty"),
        ({"cameras": ["cam0", "cam1"], "time_offsets_ms": [1.0]}, r"one value per camera \(2\)"),
    ],
)
def test_the_calibration_nodes_rig_settings_refuse_what_it_cannot_run(values, words):
    with pytest.raises(ValueError, match=words):
        RigSettings(**values)


def test_the_rig_settings_defaults_are_the_ones_written_once():
    settings = RigSettings(cameras=["cam0", "cam1"])
    assert settings.backlog == DEFAULT_BACKLOG and settings.time_offsets_ms == []
    assert settings.association_px == DEFAULT_ASSOCIATION_PX


# --- every node's parameters come from its settings classes ----------------------------------

SHARED = {"device", "diagnostics_period_s"}  # declared with their own checks (parameters.py)


def _node_settings() -> dict[str, tuple[type, ...]]:
    from epipose_core.detectors.settings import DetectorNodeSettings
    from epipose_core.models.settings import InferenceSettings
    from epipose_core.people.one_person import LabelingOptions
    from epipose_core.people.smoothing import OneEuroSettings
    from epipose_core.training.settings import TrainerSettings
    from epipose_ros.parameters import ImageInputSettings

    return {
        "detector": (DetectorNodeSettings, ImageInputSettings),
        "calibration": (RigSettings, LabelingOptions),
        "trainer": (TrainerSettings, ImageInputSettings),
        "inference": (InferenceSettings, ImageInputSettings, OneEuroSettings),
    }


def _parameter_names(*config_classes: type) -> set[str]:
    import dataclasses

    from epipose_core.settings import parameter_spec

    return {
        spec.name
        for config_class in config_classes
        for field in dataclasses.fields(config_class)
        if (spec := parameter_spec(field)) is not None
    }


def test_the_params_file_sets_only_parameters_the_nodes_declare():
    import yaml
    from repo_paths import ROOT

    content = yaml.safe_load((ROOT / "config" / "epipose.yaml").read_text())
    for node, classes in _node_settings().items():
        written = set(content[node]["ros__parameters"])
        unknown = written - _parameter_names(*classes) - SHARED
        assert not unknown, f"config/epipose.yaml sets {sorted(unknown)} that {node} ignores"


def test_the_detector_node_declares_its_settings_and_nothing_else(context):
    from epipose_ros.nodes.detector import DetectorNode

    overrides = [Parameter("cameras", value=["a"]), Parameter("backend", value="ground_truth")]
    node = DetectorNode(context=context, parameter_overrides=overrides)
    try:
        declared = set(node.get_parameters_by_prefix("")) - {
            "use_sim_time",
            "start_type_description_service",
        }
        assert declared == _parameter_names(*_node_settings()["detector"]) | SHARED
        assert node.settings.cameras == ["a"] and node.settings.queue_size == 2
    finally:
        node.destroy_node()


def test_overrides_refuse_a_name_the_node_does_not_declare():
    from epipose_core.training.settings import TrainerSettings
    from epipose_ros.parameters import ImageInputSettings, overrides

    built = overrides(TrainerSettings, ImageInputSettings, max_steps=5, reliable_images=True)
    assert [(p.name, p.value) for p in built] == [("max_steps", 5), ("reliable_images", True)]
    with pytest.raises(ValueError, match=r"\['max_step'\]"):
        overrides(TrainerSettings, max_step=5)
