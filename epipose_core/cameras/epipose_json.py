"""The epipose JSON calibration file: reading, writing, and the units and scale it records.

The format itself (``"format": "epipose.calibration"``, version 1) is described in
:mod:`epipose_core.cameras.calibration_files`, the module every caller imports.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from .. import strict_json
from .atomic_write import write_text_atomically
from .calibration_errors import refuse_calibration_file
from .camera import Camera

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "SCALE_UNITS",
    "UNKNOWN_UNITS",
    "describe_scale",
    "read_epipose_json",
    "read_epipose_time_offsets",
    "read_epipose_units",
    "write_epipose_json",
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

_JSON_KINDS = {dict: "object", list: "array", str: "string", int: "number", float: "number",
               bool: "boolean", type(None): "null"}  # fmt: skip


def _json_kind(value: object) -> str:
    return _JSON_KINDS.get(type(value), type(value).__name__)


def _read_checked(path: str | Path) -> tuple[dict[str, Any], list[Camera]]:
    """An epipose JSON file's document and its cameras, both checked.

    Raises:
        CalibrationFileError: not JSON, not an epipose calibration, too new, or a bad camera.
    """
    try:
        document = json.loads(Path(path).read_text())
    except json.JSONDecodeError as error:
        refuse_calibration_file(path, f"not valid JSON ({error})")
    if not isinstance(document, dict):
        refuse_calibration_file(path, f"holds a JSON {_json_kind(document)}, expected an object")
    if document.get("format") != FORMAT_NAME:
        refuse_calibration_file(
            path, f"'format' is {document.get('format')!r}, expected {FORMAT_NAME!r}"
        )
    if document.get("version", 0) > FORMAT_VERSION:
        refuse_calibration_file(
            path, f"version {document['version']} is newer than this epipose reads"
        )
    entries = document.get("cameras", [])
    if not isinstance(entries, list):
        refuse_calibration_file(
            path, f"'cameras' is a JSON {_json_kind(entries)}, expected an array"
        )
    cameras = []
    for index, entry in enumerate(entries):
        if not isinstance(entry, dict):
            refuse_calibration_file(
                path, f"camera {index} is a JSON {_json_kind(entry)}, expected an object"
            )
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
            refuse_calibration_file(path, f"camera {index}: {error}")
    if not cameras:
        refuse_calibration_file(path, "holds no cameras")
    return document, cameras


def read_epipose_json(path: str | Path) -> list[Camera]:
    """The cameras of an epipose JSON file (version FORMAT_VERSION or older)."""
    _, cameras = _read_checked(path)
    return cameras


def read_epipose_units(path: str | Path) -> str:
    """What one unit of an epipose JSON's translations is, as its ``"units"`` says;
    ``"unknown"`` where it says nothing, or was written before epipose said how the scale
    was set."""
    document, _ = _read_checked(path)
    units = document.get("units")
    if not isinstance(units, str) or (units == _LEGACY_UNITS and "scale" not in document):
        return UNKNOWN_UNITS
    return units


def read_epipose_time_offsets(path: str | Path) -> list[float] | None:
    """Each camera's clock offset (seconds) an epipose JSON records, or None when it
    records none.

    Raises:
        CalibrationFileError: some cameras have an offset and others not, or one that is not
            a finite number.
    """
    document, _ = _read_checked(path)
    offsets = [entry.get("time_offset_s") for entry in document["cameras"]]
    if all(offset is None for offset in offsets):
        return None
    if not all(isinstance(offset, int | float) and np.isfinite(offset) for offset in offsets):
        refuse_calibration_file(
            path, f"'time_offset_s' must be a finite number for every camera, got {offsets}"
        )
    return [float(offset) for offset in offsets]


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


def write_epipose_json(
    path: str | Path,
    cameras: list[Camera],
    units: str | None = None,
    scale: str | None = None,
    time_offsets_s: list[float] | None = None,
    time_offsets_note: str | None = None,
    focal_std_px: list[float] | None = None,
) -> None:
    """The epipose JSON (see :mod:`epipose_core.cameras.calibration_files`); ``units`` and
    ``scale`` as in :func:`describe_scale`; ``time_offsets_s``: each camera's clock offset
    against camera 0 (its stamp minus camera 0's for one instant), written as the cameras'
    ``time_offset_s``; ``time_offsets_note``: how they were found, or why an estimate was not
    used; ``focal_std_px``: each camera's focal length uncertainty where it was found from
    the people (0: given), written as ``focal_std_px`` of those cameras."""
    if time_offsets_s is not None and len(time_offsets_s) != len(cameras):
        raise ValueError(f"{len(time_offsets_s)} time offsets for {len(cameras)} cameras")
    if focal_std_px is not None and len(focal_std_px) != len(cameras):
        raise ValueError(f"{len(focal_std_px)} focal uncertainties for {len(cameras)} cameras")
    found = [0.0] * len(cameras) if focal_std_px is None else focal_std_px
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
                **({"focal_std_px": float(found[i])} if found[i] > 0 else {}),
            }  # fmt: skip
            for i, camera in enumerate(cameras)
        ],
    }
    write_text_atomically(path, strict_json.dumps(document, indent=2) + "\n")
