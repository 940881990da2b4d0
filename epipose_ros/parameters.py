"""Declaring node parameters with descriptors, and reading them once into plain values.

The same YAML file serves ``ros2 run ... --ros-args --params-file`` and ``epipose pipeline
--params``: see ``config/epipose.yaml``.

A value outside a parameter's range or choices stops the node at start with a message that
names the parameter and what it may be (as rclpy does for ranges); at run time rclpy refuses a
read-only parameter, and a writable one with choices is refused with a
``SetParametersResult`` reason that lists them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import yaml
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile

from epipose_core.models.devices import DEVICE_CHOICES, check_device
from epipose_core.settings import parameter_spec, setting

from .conversions import IMAGE_TRANSPORTS, image_topic
from .topic_qos import DEFAULT_IMAGE_QUEUE_DEPTH, image_qos

__all__ = [
    "DEFAULT_MAX_IMAGE_PIXELS",
    "ImageInput",
    "ImageInputSettings",
    "declare",
    "declare_choice",
    "declare_config",
    "declare_device",
    "declare_diagnostics_period",
    "declare_image_input",
    "overrides",
    "params_file_value",
]

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

_Settings = TypeVar("_Settings", bound="DataclassInstance")

# 8K UHD is 33 MP; a compressed image that declares more is refused before it is decoded.
DEFAULT_MAX_IMAGE_PIXELS = 40_000_000


def declare(
    node: Node,
    name: str,
    default,
    description: str,
    minimum: float | None = None,
    maximum: float | None = None,
    read_only: bool = True,
    empty_type: Parameter.Type = Parameter.Type.STRING_ARRAY,
):
    """Declare one parameter (ranges enforced by rclpy) and return its value; an empty list
    default declares an ``empty_type`` array (string arrays unless told)."""
    descriptor = ParameterDescriptor(description=description, read_only=read_only)
    if minimum is not None or maximum is not None:
        low = minimum if minimum is not None else -1e300
        high = maximum if maximum is not None else 1e300
        if isinstance(default, bool) or not isinstance(default, int | float):
            raise TypeError(f"parameter '{name}': a range needs a number default")
        if isinstance(default, int):
            descriptor.integer_range = [
                IntegerRange(from_value=int(max(low, -(2**62))), to_value=int(min(high, 2**62)))
            ]
        else:
            descriptor.floating_point_range = [FloatingPointRange(from_value=low, to_value=high)]
    if isinstance(default, list) and not default:
        # An empty list says nothing about its element type.
        value = node.declare_parameter(name, empty_type, descriptor).value
        return list(value or [])
    return node.declare_parameter(name, default, descriptor).value


def declare_choice(
    node: Node,
    name: str,
    default,
    choices: Sequence,
    description: str,
    read_only: bool = True,
):
    """Declare a parameter that takes one of ``choices`` and return its value.

    The choices go into the descriptor's ``additional_constraints`` (``ros2 param describe``
    shows them).

    Raises:
        ValueError: at start, for a value that is not one of the choices, listing them.
    """
    choices = tuple(choices)
    listed = ", ".join(str(choice) for choice in choices)
    descriptor = ParameterDescriptor(
        description=description, read_only=read_only, additional_constraints=f"one of: {listed}"
    )
    value = node.declare_parameter(name, default, descriptor).value
    if value not in choices:
        raise ValueError(f"parameter '{name}' is {value!r}; choose one of: {listed}")
    if not read_only:

        def refuse_others(parameters: list[Parameter]) -> SetParametersResult:
            for parameter in parameters:
                if parameter.name == name and parameter.value not in choices:
                    return SetParametersResult(
                        successful=False,
                        reason=f"parameter '{name}' cannot be {parameter.value!r}; "
                        f"choose one of: {listed}",
                    )
            return SetParametersResult(successful=True)

        node.add_on_set_parameters_callback(refuse_others)
    return value


_ARRAY_TYPES = {"string": Parameter.Type.STRING_ARRAY, "double": Parameter.Type.DOUBLE_ARRAY}


def declare_config(node: Node, config_class: type[_Settings]) -> _Settings:
    """Declare every field of a settings dataclass (``epipose_core.settings.setting``) as a
    parameter, with its description, range or choices, and build the dataclass from the
    values; the dataclass's own checks then run on them."""
    values: dict[str, Any] = {}
    for field in dataclasses.fields(config_class):
        spec = parameter_spec(field)
        if spec is None:
            continue
        if field.default is not dataclasses.MISSING:
            default = field.default
        else:
            # setting() gives every field a default or, for a list, a default factory.
            assert field.default_factory is not dataclasses.MISSING, field.name
            default = field.default_factory()
        if spec.choices is not None:
            value = declare_choice(node, spec.name, default, spec.choices, spec.description,
                                   read_only=not spec.writable)  # fmt: skip
        else:
            value = declare(node, spec.name, default, spec.description, spec.minimum,
                            spec.maximum, read_only=not spec.writable,
                            empty_type=_ARRAY_TYPES[spec.array_of])  # fmt: skip
        values[field.name] = value
    return config_class(**values)


def declare_device(node: Node, description: str, check_now: bool = True) -> str:
    """The ``device`` parameter: 'cpu', 'cuda', 'cuda:N' or 'mps'.

    Raises:
        ValueError: at start, for another name, or (``check_now``) for a device this machine
            does not have, saying so (e.g. 'CUDA is not available').
    """
    descriptor = ParameterDescriptor(
        description=description,
        read_only=True,
        additional_constraints=f"one of: {', '.join(DEVICE_CHOICES)}",
    )
    device = node.declare_parameter("device", "cpu", descriptor).value
    try:
        check_device(device, require_available=check_now)
    except ValueError as error:
        raise ValueError(f"parameter 'device': {error}") from error
    return device


@dataclass(frozen=True)
class ImageInput:
    """How a node subscribes to its cameras' images (see :func:`declare_image_input`)."""

    message_type: type
    topic_suffix: str  # below <cam>/
    qos: QoSProfile
    max_pixels: int


@dataclass(frozen=True)
class ImageInputSettings:
    """The image parameters shared by the detector, trainer and inference nodes."""

    image_transport: str = setting(
        "raw",
        "'raw' (sensor_msgs/Image on <cam>/image_raw) or 'compressed' (CompressedImage on "
        "<cam>/image_raw/compressed)",
        choices=IMAGE_TRANSPORTS,
    )
    reliable_images: bool = setting(
        False,
        "subscribe to images reliably (a bag replayed in lockstep); false: sensor-data QoS",
    )
    image_queue_depth: int = setting(
        DEFAULT_IMAGE_QUEUE_DEPTH,
        "images kept per camera in the subscription (keep last); older ones are dropped",
        minimum=1,
    )
    max_image_pixels: int = setting(
        DEFAULT_MAX_IMAGE_PIXELS,
        "larger images are refused (a compressed one by its header, before it is decoded)",
        minimum=1,
    )


def declare_image_input(node: Node) -> ImageInput:
    """Declare :class:`ImageInputSettings` and say how to subscribe with them."""
    settings = declare_config(node, ImageInputSettings)
    message_type, suffix = image_topic(settings.image_transport)
    qos = image_qos(settings.image_queue_depth, settings.reliable_images)
    return ImageInput(message_type, suffix, qos, settings.max_image_pixels)


def overrides(*config_classes: type, **values) -> list[Parameter]:
    """Parameter overrides for a node declared from ``config_classes``: one per keyword, each
    a parameter of one of them (a misspelt name is an error here, where a node would declare
    its default and ignore the override).

    Raises:
        ValueError: a keyword that none of the classes declares, listing those they do.
    """
    names = {
        spec.name
        for config_class in config_classes
        for field in dataclasses.fields(config_class)
        if (spec := parameter_spec(field)) is not None
    }
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"no parameter(s) {unknown}; these settings have {sorted(names)}")
    return [Parameter(name, value=value) for name, value in values.items()]


def declare_diagnostics_period(node: Node) -> float:
    """``diagnostics_period_s``: how often the node publishes its /diagnostics status."""
    return declare(
        node,
        "diagnostics_period_s",
        1.0,
        "seconds between the node's /diagnostics statuses",
        minimum=0.01,
    )


def params_file_value(params_file: str | None, node: str, name: str):
    """The value a ROS params YAML sets for ``node``'s ``name`` (or for every node, '/**'), or
    None: what a node started with that file will read, for those that act before it exists."""
    if not params_file:
        return None
    content = yaml.safe_load(Path(params_file).read_text()) or {}
    for key in (node, "/**"):
        value = ((content.get(key) or {}).get("ros__parameters") or {}).get(name)
        if value is not None:
            return value
    return None
