"""Qualisys calibrations (.qca.txt XML): intrinsics in 1/64 pixel, positions in millimetres."""

from __future__ import annotations

import xml.etree.ElementTree as ElementTree
from pathlib import Path

import numpy as np

from .calibration_errors import refuse_calibration_file
from .camera import Camera

__all__ = ["read_qualisys"]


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


def read_qualisys(path: str | Path) -> list[Camera]:
    """Qualisys .qca.txt: intrinsics in 1/64 pixel, camera position in mm and a rotation
    matrix M read row-wise; OpenCV's pose is R = diag(1, -1, -1) M, t = diag(1, -1, -1)(-M p)
    with p in metres (the conversion documented with the Pose2Sim demo data)."""
    try:
        root = ElementTree.parse(path).getroot()
    except ElementTree.ParseError as error:
        refuse_calibration_file(path, f"not valid XML ({error})")
    flip = np.diag([1.0, -1.0, -1.0])
    cameras: list[Camera] = []
    for element in root.iter("camera"):
        if element.get("active", "1") != "1":
            continue
        transform, intrinsic = element.find("transform"), element.find("intrinsic")
        video = element.find("fov_video")
        if transform is None or intrinsic is None:
            refuse_calibration_file(
                path, f"camera {element.get('serial')} lacks transform or intrinsic"
            )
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
            refuse_calibration_file(
                path, f"camera {element.get('serial')}: missing or bad number ({error})"
            )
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
        refuse_calibration_file(path, "holds no active cameras")
    return cameras
