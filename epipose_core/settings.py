"""Node settings declared once: a frozen dataclass whose fields carry what a ROS parameter
needs (description, range, choices, whether it may change at run time).

A node's settings are one dataclass in the core; ``epipose_ros.parameters.declare_config``
declares each field as a parameter of the same name (or ``parameter=``) and builds the
dataclass from the values, so a new parameter is one field in one place.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

__all__ = ["ParameterSpec", "parameter_spec", "setting"]


@dataclasses.dataclass(frozen=True)
class ParameterSpec:
    """How a settings field is declared as a ROS parameter."""

    name: str
    description: str
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple | None = None
    writable: bool = False
    array_of: str = "string"  # an empty list default's element type: 'string' or 'double'


def setting(
    default: Any,
    description: str,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    choices: Sequence | None = None,
    writable: bool = False,
    parameter: str | None = None,
    array_of: str = "string",
) -> Any:
    """A dataclass field with its default and what its parameter needs (``parameter``: the
    parameter's name where it is not the field's; ``array_of``: the element type of an empty
    list default)."""
    metadata = {
        "parameter": {
            "name": parameter,
            "description": description,
            "minimum": minimum,
            "maximum": maximum,
            "choices": None if choices is None else tuple(choices),
            "writable": writable,
            "array_of": array_of,
        }
    }
    if isinstance(default, list):  # a mutable default: each instance gets its own copy
        return dataclasses.field(default_factory=lambda: list(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def parameter_spec(field: dataclasses.Field) -> ParameterSpec | None:
    """The parameter a settings field declares, or None for a field that is not one."""
    spec = field.metadata.get("parameter")
    if spec is None:
        return None
    return ParameterSpec(**{**spec, "name": spec["name"] or field.name})
