"""Declaring node parameters with descriptors, and reading them once into plain values.

The same YAML file serves ``ros2 run ... --ros-args --params-file`` and ``epipose pipeline
--params``: see ``config/epipose.yaml``.
"""

from __future__ import annotations

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter

__all__ = ["declare"]


def declare(
    node: Node,
    name: str,
    default,
    description: str,
    minimum: float | None = None,
    maximum: float | None = None,
    read_only: bool = True,
):
    """Declare one parameter (ranges enforced by rclpy) and return its value."""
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
        # An empty list says nothing about its element type; camera lists are string arrays.
        value = node.declare_parameter(name, Parameter.Type.STRING_ARRAY, descriptor).value
        return list(value or [])
    return node.declare_parameter(name, default, descriptor).value
