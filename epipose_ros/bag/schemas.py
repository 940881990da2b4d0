"""Message types: ``pkg/msg/Type`` names, their Python classes, their ``.msg`` definitions."""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path
from typing import Any

_PRIMITIVE_TYPES = frozenset(
    (
        "bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 "
        "string wstring"
    ).split()
)
_SEPARATOR = "=" * 80


def normalize_type_name(type_name: str) -> str:
    """``pkg/msg/Type`` from ``pkg/msg/Type`` or ``pkg/Type``; ValueError for anything else."""
    parts = type_name.strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"not a ROS message type name (pkg/msg/Type): {type_name!r}")
    return "/".join(parts)


def message_type_name(message: Any) -> str:
    """``pkg/msg/Type`` of an rclpy message object."""
    cls = type(message)
    if not hasattr(cls, "_TYPE_SUPPORT") and not hasattr(cls, "__import_type_support__"):
        raise TypeError(f"not a ROS message: {cls.__module__}.{cls.__qualname__}")
    package, interface = cls.__module__.split(".")[:2]
    return f"{package}/{interface}/{cls.__name__}"


_CLASSES: dict[str, type] = {}


def message_class(type_name: str) -> type:
    """The rclpy message class of ``pkg/msg/Type``; LookupError naming the type if absent."""
    name = normalize_type_name(type_name)
    if name not in _CLASSES:
        package, interface, type_ = name.split("/")
        try:
            module = importlib.import_module(f"{package}.{interface}")
            _CLASSES[name] = getattr(module, type_)
        except (ImportError, AttributeError) as error:
            raise LookupError(
                f"message type {name} has no Python package here (import {package}.{interface} "
                f"failed: {error}); install the package that defines it"
            ) from None
    return _CLASSES[name]


def _msg_file(package: str, interface: str, type_: str) -> Path | None:
    """Where ``pkg/<interface>/Type.msg`` lies: the ament index first, then this prefix."""
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory(package)))
    except (LookupError, OSError, ValueError):
        # Not in the ament index (or no AMENT_PREFIX_PATH, as in a pip-installed ROS).
        pass
    candidates.append(Path(sys.prefix) / "share" / package)
    for share in candidates:
        path = share / interface / f"{type_}.msg"
        if path.is_file():
            return path
    return None


def _msg_dependencies(text: str, package: str) -> list[str]:
    """The non-primitive field types of a .msg text, as written (``pkg/Type``), sorted."""
    found = set()
    for raw_line in text.splitlines():
        line = raw_line.split("#", 1)[0].strip()
        if not line:
            continue
        field_type = line.split()[0]
        field_type = re.sub(r"\[[^\]]*\]$", "", field_type)  # arrays: T[], T[3], T[<=3]
        field_type = field_type.split("<=", 1)[0]  # bounded strings: string<=10
        if field_type in _PRIMITIVE_TYPES:
            continue
        found.add(field_type if "/" in field_type else f"{package}/{field_type}")
    return sorted(found)


_DEFINITIONS: dict[str, str | None] = {}


def message_definition(type_name: str) -> str | None:
    """The full ``ros2msg`` definition of a type as rosbag2 stores it, or None if unavailable.

    The type's .msg text, then for every nested type not yet included (depth first, each level
    sorted by name, as rosbag2 does) a newline, a line of 80 ``=``, ``MSG: pkg/Type`` and that
    type's .msg text.
    """
    name = normalize_type_name(type_name)
    if name in _DEFINITIONS:
        return _DEFINITIONS[name]
    seen: set[str] = set()

    def text_of(dependency: str) -> str:
        package, interface, type_ = normalize_type_name(dependency).split("/")
        path = _msg_file(package, interface, type_)
        if path is None:
            raise LookupError(dependency)
        text = path.read_text()
        for nested in _msg_dependencies(text, package):
            if nested not in seen:
                seen.add(nested)
                text += f"\n{_SEPARATOR}\nMSG: {nested}\n" + text_of(nested)
        return text

    try:
        definition: str | None = text_of(name)
    except LookupError:
        definition = None
    _DEFINITIONS[name] = definition
    return definition
