"""Calibration files: the project's JSON, and import/export of the formats users bring.

Read: epipose JSON, ROS camera_info YAML (camera_calibration_parsers), OpenCV FileStorage YAML,
Pose2Sim TOML and Qualisys .qca.txt. Write: epipose JSON, Pose2Sim TOML, camera_info YAML.
Every reader returns a list of :class:`Camera` with world-to-camera poses (identity where a
format holds intrinsics only).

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

import json
import os
import re
import secrets
import stat
import tomllib
import xml.etree.ElementTree as ElementTree
from pathlib import Path
from typing import NoReturn

import cv2
import numpy as np
import yaml

from .. import strict_json
from .camera import Camera

__all__ = [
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

FORMAT_NAME = "epipose.calibration"
FORMAT_VERSION = 1
UNKNOWN_UNITS = "unknown"
# What one unit of translation is, by how self-calibration set the scale (CalibrationResult.scale).
SCALE_UNITS = {"height": "m", "bone_lengths": "m", "baseline": "m", "unit_baseline": "baseline"}
_SCALE_DESCRIPTIONS = {
    "height": "metric: the triangulated person was scaled to the given height (average body "
    "proportions)",
    "bone_lengths": "metric: the triangulated bones were scaled to the given bone lengths",
    "baseline": "metric: the distance between cameras 0 and 1 was set to the measured baseline",
    "unit_baseline": "no metric reference: one unit is the distance between cameras 0 and 1",
    "known_extrinsics": "the extrinsics were given, in their own units",
}
# Written before files said how their scale was set, whether or not they were metric.
_LEGACY_UNITS = "unit_baseline"


class CalibrationFileError(ValueError):
    """A calibration file that cannot be read, with the file and the reason."""


def _fail(path, reason: str) -> NoReturn:
    raise CalibrationFileError(f"{path}: {reason}")


def _one_line(error: BaseException) -> str:
    """An error's message on one line (OpenCV's span several)."""
    return " ".join(str(error).split())


_JSON_KINDS = {dict: "object", list: "array", str: "string", int: "number", float: "number",
               bool: "boolean", type(None): "null"}  # fmt: skip


def _json_kind(value) -> str:
    return _JSON_KINDS.get(type(value), type(value).__name__)


def _create_temporary(path: Path) -> tuple[int, Path]:
    """Open a new, uniquely named file beside ``path`` with mode 0666, which the kernel limits
    by the umask (and any default ACL) just as for ``open(path, "w")``; tempfile.mkstemp
    would give 0600."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOINHERIT", 0)
    for _ in range(100):
        temporary = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
        try:
            return os.open(temporary, flags, 0o666), temporary
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary file name beside {path}")


def _atomic_write(path: Path, text: str) -> None:
    """Write through a temporary file and rename, so a crash never leaves half a file.

    The file gets the mode a plain ``open(path, "w")`` would give it: that of the file it
    replaces, or 0666 less the umask for a new one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        replaced_mode = stat.S_IMODE(path.stat().st_mode)
    except FileNotFoundError:
        replaced_mode = None
    handle, temporary = _create_temporary(path)
    try:
        with os.fdopen(handle, "w") as stream:
            stream.write(text)
        if replaced_mode is not None:
            os.chmod(temporary, replaced_mode)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def read_epipose_json(path) -> list[Camera]:
    """The cameras of an epipose JSON file (the format above, version FORMAT_VERSION or older)."""
    try:
        document = json.loads(Path(path).read_text())
    except json.JSONDecodeError as error:
        _fail(path, f"not valid JSON ({error})")
    if not isinstance(document, dict):
        _fail(path, f"holds a JSON {_json_kind(document)}, expected an object")
    if document.get("format") != FORMAT_NAME:
        _fail(path, f"'format' is {document.get('format')!r}, expected {FORMAT_NAME!r}")
    if document.get("version", 0) > FORMAT_VERSION:
        _fail(path, f"version {document['version']} is newer than this epipose reads")
    entries = document.get("cameras", [])
    if not isinstance(entries, list):
        _fail(path, f"'cameras' is a JSON {_json_kind(entries)}, expected an array")
    cameras = []
    for index, entry in enumerate(entries):
        if not isinstance(entry, dict):
            _fail(path, f"camera {index} is a JSON {_json_kind(entry)}, expected an object")
        try:
            cameras.append(
                Camera(
                    K=entry["K"],
                    dist=entry.get("dist", []),
                    R=entry.get("R", np.eye(3)),
                    t=entry.get("t", np.zeros(3)),
                    width=int(entry.get("width", 0)),
                    height=int(entry.get("height", 0)),
                    name=entry.get("name", f"cam{index}"),
                )  # fmt: skip
            )
        except (KeyError, TypeError, ValueError) as error:
            _fail(path, f"camera {index}: {error}")
    if not cameras:
        _fail(path, "holds no cameras")
    return cameras


def describe_scale(scale: str | None, units: str | None = None) -> tuple[str, str]:
    """The ``units`` a calibration file states and the sentence saying how its scale was set.

    Args:
        scale: a :attr:`CalibrationResult.scale` ('height', 'bone_lengths', 'baseline',
            'unit_baseline', 'known_extrinsics'), the writer's own words, or None (not known).
        units: what one unit of t is, when the writer knows it; None: what ``scale`` implies
            (:data:`SCALE_UNITS`), else ``"unknown"``.

    Raises:
        ValueError: ``units`` that contradict ``scale`` ('m' for 'unit_baseline', ...).
    """
    implied = SCALE_UNITS.get(scale) if scale is not None else None
    if units is not None and implied is not None and units != implied:
        raise ValueError(
            f"a calibration scaled by {scale!r} is in {implied!r}, not in units {units!r}"
        )
    units = units or implied or UNKNOWN_UNITS
    if scale is None:
        return units, f"not stated by the writer; units: {units}"
    return units, _SCALE_DESCRIPTIONS.get(scale, scale)


def calibration_units(path) -> str:
    """What one unit of a calibration file's translations is: ``"m"``, ``"baseline"``,
    ``"unknown"``, or what an epipose JSON says.

    Pose2Sim TOML and Qualisys files are in metres; an epipose JSON says (``"unknown"`` for one
    written before epipose said how the scale was set); OpenCV and camera_info YAML do not say.
    """
    reader = _reader_for(Path(path))
    if reader in (read_pose2sim_toml, read_qualisys):
        return "m"
    if reader is not read_epipose_json:
        return UNKNOWN_UNITS
    read_epipose_json(path)  # refuses what is not an epipose calibration
    document = json.loads(Path(path).read_text())
    units = document.get("units")
    if not isinstance(units, str) or (units == _LEGACY_UNITS and "scale" not in document):
        return UNKNOWN_UNITS
    return units


def write_epipose_json(
    path,
    cameras: list[Camera],
    units: str | None = None,
    scale: str | None = None,
    time_offsets_s: list[float] | None = None,
    time_offsets_note: str | None = None,
) -> None:
    """The epipose JSON (see the module's docstring); ``units`` and ``scale`` as in
    :func:`describe_scale`; ``time_offsets_s``: each camera's clock offset against camera 0
    (its stamp minus camera 0's for one instant), written as the cameras' ``time_offset_s``;
    ``time_offsets_note``: how they were found, or why an estimate was not used."""
    if time_offsets_s is not None and len(time_offsets_s) != len(cameras):
        raise ValueError(f"{len(time_offsets_s)} time offsets for {len(cameras)} cameras")
    units, description = describe_scale(scale, units)
    document = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "units": units,
        "scale": scale,
        "scale_description": description,
        "world_frame": cameras[0].name,
        **({} if time_offsets_note is None else {"time_offsets_note": time_offsets_note}),
        "cameras": [
            {
                "name": camera.name,
                "width": camera.width,
                "height": camera.height,
                "K": camera.K.tolist(),
                "dist": camera.dist.tolist(),
                "R": camera.R.tolist(),
                "t": camera.t.tolist(),
                **({} if time_offsets_s is None else {"time_offset_s": float(time_offsets_s[i])}),
            }  # fmt: skip
            for i, camera in enumerate(cameras)
        ],
    }
    _atomic_write(path, strict_json.dumps(document, indent=2) + "\n")


def _matrix_entry(node, rows: int, cols: int, path, key: str) -> np.ndarray:
    if not isinstance(node, dict) or "data" not in node:
        _fail(path, f"'{key}' must be a mapping with rows, cols and data")
    data = np.asarray(node["data"], dtype=float)
    if data.size != rows * cols and rows * cols > 0:
        _fail(path, f"'{key}' holds {data.size} values, expected {rows * cols}")
    return data.reshape(rows, cols) if rows * cols > 0 else data


def read_camera_info_yaml(path) -> list[Camera]:
    """A ROS camera_info YAML (the camera_calibration_parsers layout): intrinsics only."""
    try:
        document = yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as error:
        _fail(path, f"not valid YAML ({error})")
    if not isinstance(document, dict) or "camera_matrix" not in document:
        _fail(path, "no 'camera_matrix': not a ROS camera_info YAML")
    matrix = _matrix_entry(document["camera_matrix"], 3, 3, path, "camera_matrix")
    distortion = document.get("distortion_coefficients", {"data": []})
    dist = np.asarray(distortion.get("data", []), dtype=float)
    model = document.get("distortion_model", "plumb_bob")
    if model not in ("plumb_bob", "rational_polynomial", "") and dist.any():
        _fail(path, f"distortion_model {model!r} is not an OpenCV pinhole model")
    return [
        Camera(
            K=matrix,
            dist=dist,
            width=int(document.get("image_width", 0)),
            height=int(document.get("image_height", 0)),
            name=str(document.get("camera_name", Path(path).stem)),
        )  # fmt: skip
    ]


def write_camera_info_yaml(path, camera: Camera) -> None:
    """Intrinsics as the camera_info YAML that ROS camera drivers load."""
    dist = camera.dist if camera.dist.size else np.zeros(5)
    model = "rational_polynomial" if dist.size == 8 else "plumb_bob"
    projection = np.hstack([camera.K, np.zeros((3, 1))])
    document = {
        "image_width": int(camera.width),
        "image_height": int(camera.height),
        "camera_name": camera.name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": camera.K.reshape(-1).tolist()},
        "distortion_model": model,
        "distortion_coefficients": {"rows": 1, "cols": int(dist.size), "data": dist.tolist()},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": np.eye(3).reshape(-1).tolist()},
        "projection_matrix": {"rows": 3, "cols": 4, "data": projection.reshape(-1).tolist()},
    }
    _atomic_write(path, yaml.safe_dump(document, sort_keys=False))


_OPENCV_KEYS = {
    "K": ("camera_matrix", "cameraMatrix", "K", "intrinsic_matrix", "M"),
    "dist": ("distortion_coefficients", "dist_coeffs", "distCoeffs", "D", "dist"),
    "R": ("R", "rotation_matrix", "rotation"),
    "rvec": ("rvec", "rvecs"),
    "t": ("T", "t", "tvec", "translation"),
    "width": ("image_width", "width"),
    "height": ("image_height", "height"),
}


def _node_value(node):
    """A FileStorage node as a number, a nested list of numbers (a plain YAML sequence, which
    ``node.mat()`` rejects) or an array (an ``!!opencv-matrix``)."""
    if node.isReal() or node.isInt():
        return node.real()
    if node.isSeq():
        return [_node_value(node.at(index)) for index in range(node.size())]
    return node.mat()


def read_opencv_yaml(path) -> list[Camera]:
    """An OpenCV FileStorage YAML/XML (as written by the calibration samples)."""
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as error:
        # OpenCV's parse errors surface as cv2.error or, from the constructor, as a
        # SystemError ("returned a result with an exception set") wrapping it.
        reason = _one_line(error.__cause__ or error)
        _fail(path, f"OpenCV cannot parse it as a FileStorage YAML/XML file ({reason})")
    if not storage.isOpened():
        _fail(path, "OpenCV cannot open it as a FileStorage YAML/XML file")
    try:
        found = {}
        for role, keys in _OPENCV_KEYS.items():
            for key in keys:
                node = storage.getNode(key)
                if node.empty():
                    continue
                try:
                    found[role] = _node_value(node)
                except cv2.error as error:
                    _fail(
                        path, f"'{key}' is not a number, sequence or matrix ({_one_line(error)})"
                    )
                break
        if found.get("K") is None:
            _fail(path, f"no camera matrix under any of {_OPENCV_KEYS['K']}")
        try:
            rotation = found.get("R")
            if rotation is not None and np.asarray(rotation).size == 3:
                found["rvec"], rotation = rotation, None
            if rotation is None and found.get("rvec") is not None:
                rotation, _ = cv2.Rodrigues(np.asarray(found["rvec"], dtype=float).reshape(3))
            return [
                Camera(
                    K=found["K"],
                    dist=np.zeros(0) if found.get("dist") is None else found["dist"],
                    R=np.eye(3) if rotation is None else rotation,
                    t=np.zeros(3) if found.get("t") is None else np.reshape(found["t"], 3),
                    width=int(found.get("width") or 0),
                    height=int(found.get("height") or 0),
                    name=Path(path).stem,
                )  # fmt: skip
            ]
        except (TypeError, ValueError, cv2.error) as error:
            _fail(path, _one_line(error))
    finally:
        storage.release()


def read_pose2sim_toml(path) -> list[Camera]:
    """Pose2Sim's Calib.toml: one table per camera, rvec and translation in metres."""
    try:
        document = tomllib.loads(Path(path).read_text())
    except tomllib.TOMLDecodeError as error:
        _fail(path, f"not valid TOML ({error})")
    cameras = []
    for key, table in document.items():
        if key == "metadata" or not isinstance(table, dict):
            continue
        if table.get("fisheye", False):
            _fail(path, f"camera {key} is a fisheye model, which epipose does not support")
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
            _fail(path, f"camera {key} lacks {error}")
        except (TypeError, ValueError, cv2.error) as error:
            _fail(path, f"camera {key}: {_one_line(error)}")
    if not cameras:
        _fail(path, "holds no camera tables")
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


def _toml_list(values) -> str:
    return "[ " + ", ".join(repr(float(v)) for v in values) + "]"


def write_pose2sim_toml(path, cameras: list[Camera]) -> None:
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
    _atomic_write(path, "\n".join(blocks))


def _number_attribute(
    element: ElementTree.Element, key: str, default: float | None = None
) -> float:
    """The number in an XML element's attribute ``key``; ``default`` where it has none.

    Raises:
        ValueError: the attribute is missing (and there is no default) or not a number.
    """
    text = element.get(key)
    if text is None:
        if default is None:
            raise ValueError(f"<{element.tag}> has no {key!r}")
        return default
    return float(text)


def read_qualisys(path) -> list[Camera]:
    """Qualisys .qca.txt: intrinsics in 1/64 pixel, camera position in mm and a rotation
    matrix M read row-wise; OpenCV's pose is R = diag(1, -1, -1) M, t = diag(1, -1, -1)(-M p)
    with p in metres (the conversion documented with the Pose2Sim demo data)."""
    try:
        root = ElementTree.parse(path).getroot()
    except ElementTree.ParseError as error:
        _fail(path, f"not valid XML ({error})")
    flip = np.diag([1.0, -1.0, -1.0])
    cameras: list[Camera] = []
    for element in root.iter("camera"):
        if element.get("active", "1") != "1":
            continue
        transform, intrinsic = element.find("transform"), element.find("intrinsic")
        video = element.find("fov_video")
        if transform is None or intrinsic is None:
            _fail(path, f"camera {element.get('serial')} lacks transform or intrinsic")
        try:
            matrix = np.array(
                [
                    [_number_attribute(transform, f"r{row}{col}") for col in (1, 2, 3)]
                    for row in (1, 2, 3)
                ]
            )
            position = np.array([_number_attribute(transform, axis) for axis in "xyz"]) / 1000.0
            value = {key: _number_attribute(intrinsic, key) for key in (
                "focalLengthU", "focalLengthV", "centerPointU", "centerPointV",
                "radialDistortion1", "radialDistortion2", "radialDistortion3",
                "tangentalDistortion1", "tangentalDistortion2",
            )}  # fmt: skip
            left = _number_attribute(video, "left", 0.0) if video is not None else 0.0
            top = _number_attribute(video, "top", 0.0) if video is not None else 0.0
            # a fov_video without right/bottom is as bad as a missing number above
            width = int(_number_attribute(video, "right") - left + 1) if video is not None else 0
            height = int(_number_attribute(video, "bottom") - top + 1) if video is not None else 0
        except ValueError as error:
            _fail(path, f"camera {element.get('serial')}: missing or bad number ({error})")
        intrinsics = np.array([
            [value["focalLengthU"] / 64, 0.0, value["centerPointU"] / 64 - left],
            [0.0, value["focalLengthV"] / 64, value["centerPointV"] / 64 - top],
            [0.0, 0.0, 1.0],
        ])  # fmt: skip
        dist = np.array([value["radialDistortion1"], value["radialDistortion2"],
                         value["tangentalDistortion1"], value["tangentalDistortion2"],
                         value["radialDistortion3"]])  # fmt: skip
        rotation = flip @ matrix
        # Qualisys rotations are orthonormal only to the digits printed; re-orthonormalise.
        u, _, vt = np.linalg.svd(rotation)
        rotation = u @ vt
        cameras.append(
            Camera(
                intrinsics,
                dist,
                rotation,
                flip @ (-matrix @ position),
                width,
                height,
                element.get("serial", f"cam{len(cameras)}"),
            )
        )
    if not cameras:
        _fail(path, "holds no active cameras")
    return cameras


def _reader_for(path: Path):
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


def calibration_time_offsets(path) -> list[float] | None:
    """Each camera's clock offset (seconds) an epipose JSON records, or None when it
    records none (other formats never do)."""
    if _reader_for(Path(path)) is not read_epipose_json:
        return None
    read_epipose_json(path)  # refuses what is not an epipose calibration
    entries = json.loads(Path(path).read_text())["cameras"]
    offsets = [entry.get("time_offset_s") for entry in entries]
    if all(offset is None for offset in offsets):
        return None
    if not all(isinstance(offset, int | float) and np.isfinite(offset) for offset in offsets):
        _fail(path, f"'time_offset_s' must be a finite number for every camera, got {offsets}")
    return [float(offset) for offset in offsets]


def load_calibration(path) -> list[Camera]:
    """Read any supported calibration file, choosing the reader by name and content."""
    path = Path(path)
    return _reader_for(path)(path)


def save_calibration(
    path,
    cameras: list[Camera],
    units: str | None = None,
    scale: str | None = None,
    time_offsets_s: list[float] | None = None,
    time_offsets_note: str | None = None,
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
    """
    name = str(path).lower()
    if name.endswith(".json"):
        write_epipose_json(path, cameras, units, scale, time_offsets_s, time_offsets_note)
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
