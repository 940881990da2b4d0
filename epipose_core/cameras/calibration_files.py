"""Calibration files: the project's JSON, and import/export of the formats users bring.

Read: epipose JSON, ROS camera_info YAML (camera_calibration_parsers), OpenCV FileStorage YAML,
Pose2Sim TOML and Qualisys .qca.txt. Write: epipose JSON, Pose2Sim TOML, camera_info YAML.
Every reader returns a list of :class:`Camera` with world-to-camera poses (identity where a
format holds intrinsics only). This module chooses the format by the file's name and content;
each family has its module beside it: :mod:`.epipose_json`, :mod:`.yaml_calibration` (ROS
camera_info and OpenCV), :mod:`.pose2sim_toml` and :mod:`.qualisys`.

The epipose JSON format (``"format": "epipose.calibration"``, version 1)::

    {
      "format": "epipose.calibration", "version": 1,
      "units": "m" | "baseline" | "unknown" | ...,   # what one unit of t is
      "scale": "height" | "bone_lengths" | "baseline" | "unit_baseline" | ...,
      "scale_description": "metric: the triangulated person ...",   # how the scale was set
      "world_frame": "cam0",                  # the camera whose frame is the world
      "cameras": [
        {"name": "cam0", "width": 640, "height": 480,
         "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
         "dist": [k1, k2, p1, p2, k3],          # OpenCV order, any of 0/4/5/8/12/14 values
         "R": [[...], [...], [...]], "t": [tx, ty, tz]}   # world to camera
      ]
    }

``units`` is ``"m"`` when the scale has a metric reference (the person's height, bone
lengths, a measured baseline), ``"baseline"`` when it has none (one unit is the distance
between cameras 0 and 1), ``"unknown"`` when the writer was not told. ``scale`` names how it
was obtained, a :attr:`CalibrationResult.scale <epipose_core.geometry.CalibrationResult>` or
the writer's own words. Files written before ``scale`` existed say ``"units":
"unit_baseline"`` whatever their scale (height-scaled ones too); they still load, and
:func:`calibration_units` reports their units as ``"unknown"``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from .calibration_errors import CalibrationFileError
from .camera import Camera
from .epipose_json import (
    FORMAT_NAME,
    FORMAT_VERSION,
    SCALE_UNITS,
    UNKNOWN_UNITS,
    describe_scale,
    read_epipose_json,
    read_epipose_time_offsets,
    read_epipose_units,
    write_epipose_json,
)
from .pose2sim_toml import read_pose2sim_toml, write_pose2sim_toml
from .qualisys import read_qualisys
from .yaml_calibration import read_camera_info_yaml, read_opencv_yaml, write_camera_info_yaml

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "SCALE_UNITS",
    "CalibrationFileError",
    "calibration_time_offsets",
    "calibration_units",
    "describe_scale",
    "load_calibration",
    "save_calibration",
    "read_epipose_json",
    "write_epipose_json",
    "read_camera_info_yaml",
    "write_camera_info_yaml",
    "read_opencv_yaml",
    "read_pose2sim_toml",
    "write_pose2sim_toml",
    "read_qualisys",
]


def _reader_for(path: Path) -> Callable[[Path], list[Camera]]:
    """The reader of a calibration file, chosen by its name and first bytes."""
    if not path.is_file():
        raise CalibrationFileError(f"{path}: no such file")
    name = path.name.lower()
    if name.endswith(".json"):
        return read_epipose_json
    if name.endswith(".toml"):
        return read_pose2sim_toml
    if name.endswith(".qca.txt") or name.endswith(".qca") or name.endswith(".xml"):
        text_start = path.read_text(errors="replace")[:2000]
        return read_qualisys if "<calibration" in text_start else read_opencv_yaml
    if name.endswith((".yaml", ".yml")):
        head = path.read_text(errors="replace")[:200]
        return read_opencv_yaml if head.lstrip().startswith("%YAML") else read_camera_info_yaml
    raise CalibrationFileError(
        f"{path}: unknown calibration format; expected .json (epipose), .toml (Pose2Sim), "
        ".qca.txt (Qualisys), or .yaml (ROS camera_info or OpenCV)"
    )


def calibration_time_offsets(path: str | Path) -> list[float] | None:
    """Each camera's clock offset (seconds) an epipose JSON records, or None when it
    records none (other formats never do)."""
    if _reader_for(Path(path)) is not read_epipose_json:
        return None
    return read_epipose_time_offsets(path)


def calibration_units(path: str | Path) -> str:
    """What one unit of a calibration file's translations is: ``"m"``, ``"baseline"``,
    ``"unknown"``, or what an epipose JSON says.

    Pose2Sim TOML and Qualisys files are in metres; an epipose JSON says (``"unknown"`` for one
    written before epipose said how the scale was set); OpenCV and camera_info YAML do not say.
    """
    reader = _reader_for(Path(path))
    if reader in (read_pose2sim_toml, read_qualisys):
        return "m"
    return read_epipose_units(path) if reader is read_epipose_json else UNKNOWN_UNITS


def load_calibration(path: str | Path) -> list[Camera]:
    """Read any supported calibration file, choosing the reader by name and content."""
    path = Path(path)
    return _reader_for(path)(path)


def save_calibration(
    path: str | Path,
    cameras: list[Camera],
    units: str | None = None,
    scale: str | None = None,
    time_offsets_s: list[float] | None = None,
    time_offsets_note: str | None = None,
    focal_std_px: list[float] | None = None,
) -> None:
    """Write by extension: .json (epipose), .toml (Pose2Sim) or .yaml (one camera_info).

    Args:
        path: the file to write; its extension picks the format.
        cameras: the cameras, world-to-camera poses (a .yaml takes exactly one).
        units: what one unit of t is ('m', 'baseline', ...); None: what ``scale`` implies.
        scale: how the scale was set (:attr:`CalibrationResult.scale`, or words); only the
            epipose JSON records these, but a Pose2Sim TOML, which is metric by definition,
            refuses a calibration known to be in baselines.
        time_offsets_s: each camera's clock offset; only the epipose JSON records it.
        time_offsets_note: how the offsets were found or why one was not used (epipose JSON).
        focal_std_px: each focal length's uncertainty where the people gave it, 0 where it
            was given (epipose JSON).
    """
    name = str(path).lower()
    if name.endswith(".json"):
        write_epipose_json(
            path, cameras, units, scale, time_offsets_s, time_offsets_note, focal_std_px
        )
    elif name.endswith(".toml"):
        stated, _ = describe_scale(scale, units)
        if stated not in ("m", UNKNOWN_UNITS):
            raise ValueError(
                f"{path}: Pose2Sim calibrations are in metres, this one is in {stated!r}; give "
                "calibrate a person height, bone lengths or a measured baseline"
            )
        write_pose2sim_toml(path, cameras)
    elif name.endswith((".yaml", ".yml")):
        if len(cameras) != 1:
            raise ValueError("a camera_info YAML holds one camera; write one file per camera")
        write_camera_info_yaml(path, cameras[0])
    else:
        raise ValueError(f"{path}: write .json, .toml or .yaml")
