"""Intrinsics and poses in YAML: ROS camera_info files and OpenCV FileStorage YAML/XML."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from .atomic_write import write_text_atomically
from .calibration_errors import one_line_message, refuse_calibration_file
from .camera import Camera

__all__ = ["read_camera_info_yaml", "read_opencv_yaml", "write_camera_info_yaml"]


def _matrix_entry(node: Any, rows: int, cols: int, path: str | Path, key: str) -> np.ndarray:
    """A camera_info ``{rows, cols, data}`` mapping as a (rows, cols) array."""
    if not isinstance(node, dict) or "data" not in node:
        refuse_calibration_file(path, f"'{key}' must be a mapping with rows, cols and data")
    data = np.asarray(node["data"], dtype=float)
    if data.size != rows * cols and rows * cols > 0:
        refuse_calibration_file(path, f"'{key}' holds {data.size} values, expected {rows * cols}")
    return data.reshape(rows, cols) if rows * cols > 0 else data


def read_camera_info_yaml(path: str | Path) -> list[Camera]:
    """A ROS camera_info YAML (the camera_calibration_parsers layout): intrinsics only."""
    try:
        document = yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as error:
        refuse_calibration_file(path, f"not valid YAML ({error})")
    if not isinstance(document, dict) or "camera_matrix" not in document:
        refuse_calibration_file(path, "no 'camera_matrix': not a ROS camera_info YAML")
    matrix = _matrix_entry(document["camera_matrix"], 3, 3, path, "camera_matrix")
    distortion = document.get("distortion_coefficients", {"data": []})
    dist = np.asarray(distortion.get("data", []), dtype=float)
    model = document.get("distortion_model", "plumb_bob")
    if model not in ("plumb_bob", "rational_polynomial", "") and dist.any():
        refuse_calibration_file(path, f"distortion_model {model!r} is not an OpenCV pinhole model")
    return [
        Camera(
            K=matrix,
            dist=dist,
            width=int(document.get("image_width", 0)),
            height=int(document.get("image_height", 0)),
            name=str(document.get("camera_name", Path(path).stem)),
        )  # fmt: skip
    ]


def write_camera_info_yaml(path: str | Path, camera: Camera) -> None:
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
    write_text_atomically(path, yaml.safe_dump(document, sort_keys=False))


# The names the OpenCV samples and other tools store each quantity under, most usual first.
_OPENCV_KEYS = {
    "K": ("camera_matrix", "cameraMatrix", "K", "intrinsic_matrix", "M"),
    "dist": ("distortion_coefficients", "dist_coeffs", "distCoeffs", "D", "dist"),
    "R": ("R", "rotation_matrix", "rotation"),
    "rvec": ("rvec", "rvecs"),
    "t": ("T", "t", "tvec", "translation"),
    "width": ("image_width", "width"),
    "height": ("image_height", "height"),
}


def _node_value(node: cv2.FileNode) -> Any:
    """A FileStorage node as a number, a nested list of numbers (a plain YAML sequence, which
    ``node.mat()`` rejects) or an array (an ``!!opencv-matrix``)."""
    if node.isReal() or node.isInt():
        return node.real()
    if node.isSeq():
        return [_node_value(node.at(index)) for index in range(node.size())]
    return node.mat()


def read_opencv_yaml(path: str | Path) -> list[Camera]:
    """An OpenCV FileStorage YAML/XML (as written by the calibration samples)."""
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as error:
        # OpenCV's parse errors surface as cv2.error or, from the constructor, as a
        # SystemError ("returned a result with an exception set") wrapping it.
        reason = one_line_message(error.__cause__ or error)
        refuse_calibration_file(
            path, f"OpenCV cannot parse it as a FileStorage YAML/XML file ({reason})"
        )
    if not storage.isOpened():
        refuse_calibration_file(path, "OpenCV cannot open it as a FileStorage YAML/XML file")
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
                    refuse_calibration_file(
                        path,
                        f"'{key}' is not a number, sequence or matrix ({one_line_message(error)})",
                    )
                break
        if found.get("K") is None:
            refuse_calibration_file(path, f"no camera matrix under any of {_OPENCV_KEYS['K']}")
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
            refuse_calibration_file(path, one_line_message(error))
    finally:
        storage.release()
