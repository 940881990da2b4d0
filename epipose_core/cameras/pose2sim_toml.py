"""Pose2Sim's Calib.toml: one table per camera, a rotation vector and a translation in metres."""

from __future__ import annotations

import re
import tomllib
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from .atomic_write import write_text_atomically
from .calibration_errors import one_line_message, refuse_calibration_file
from .camera import Camera

__all__ = ["read_pose2sim_toml", "write_pose2sim_toml"]


def read_pose2sim_toml(path: str | Path) -> list[Camera]:
    """Pose2Sim's Calib.toml: one table per camera, rvec and translation in metres."""
    try:
        document = tomllib.loads(Path(path).read_text())
    except tomllib.TOMLDecodeError as error:
        refuse_calibration_file(path, f"not valid TOML ({error})")
    cameras = []
    for key, table in document.items():
        if key == "metadata" or not isinstance(table, dict):
            continue
        if table.get("fisheye", False):
            refuse_calibration_file(
                path, f"camera {key} is a fisheye model, which epipose does not support"
            )
        try:
            rotation_vector = np.asarray(table["rotation"], dtype=float)
            if rotation_vector.shape != (3,):
                raise ValueError(f"rotation must be 3 values, got shape {rotation_vector.shape}")
            rotation, _ = cv2.Rodrigues(rotation_vector)
            width, height = (int(round(v)) for v in table.get("size", (0, 0)))
            cameras.append(
                Camera(
                    K=table["matrix"],
                    dist=table.get("distortions", []),
                    R=rotation,
                    t=table["translation"],
                    width=width,
                    height=height,
                    name=str(table.get("name", key)),
                )  # fmt: skip
            )
        except KeyError as error:
            refuse_calibration_file(path, f"camera {key} lacks {error}")
        except (TypeError, ValueError, cv2.error) as error:
            refuse_calibration_file(path, f"camera {key}: {one_line_message(error)}")
    if not cameras:
        refuse_calibration_file(path, "holds no camera tables")
    return cameras


_TOML_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_TOML_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n",
                 "\f": "\\f", "\r": "\\r"}  # fmt: skip


def _toml_string(text: str) -> str:
    """``text`` as a TOML basic string (quotes, backslashes and control characters escaped)."""
    escaped = "".join(
        _TOML_ESCAPES.get(char)
        or (f"\\u{ord(char):04x}" if ord(char) < 0x20 or ord(char) == 0x7F else char)
        for char in text
    )
    return f'"{escaped}"'


def _toml_key(text: str) -> str:
    """``text`` as a TOML key: bare where TOML allows it, quoted otherwise."""
    return text if _TOML_BARE_KEY.fullmatch(text) else _toml_string(text)


def _toml_list(values: Iterable[float]) -> str:
    return "[ " + ", ".join(repr(float(v)) for v in values) + "]"


def write_pose2sim_toml(path: str | Path, cameras: list[Camera]) -> None:
    """Export for Pose2Sim; its translations are in metres, so give metric cameras."""
    blocks = []
    for camera in cameras:
        rotation_vector, _ = cv2.Rodrigues(camera.R)
        dist = np.zeros(4) if camera.dist.size == 0 else camera.dist[:4]
        matrix = "[ " + ", ".join(_toml_list(row) for row in camera.K) + "]"
        blocks.append(
            f"[{_toml_key(camera.name)}]\nname = {_toml_string(camera.name)}\n"
            f"size = {_toml_list([camera.width, camera.height])}\nmatrix = {matrix}\n"
            f"distortions = {_toml_list(dist)}\n"
            f"rotation = {_toml_list(rotation_vector.reshape(3))}\n"
            f"translation = {_toml_list(camera.t)}\nfisheye = false\n"
        )
    blocks.append("[metadata]\nadjusted = false\nerror = 0.0\n")
    write_text_atomically(path, "\n".join(blocks))
