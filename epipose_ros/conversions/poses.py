"""Poses as organized PointCloud2s: ``<cam>/pose2d``, ``<cam>/pose3d_label``, ``<cam>/pose3d``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from epipose_core.shapes import ShapeError, check_shape
from epipose_core.skeleton import H36M_JOINTS

from .errors import MessageError

N_H36M = len(H36M_JOINTS)
POSE2D_FIELDS = ("u", "v", "confidence")
POSE3D_FIELDS = ("x", "y", "z", "confidence")
# Every point of a pose cloud's row p also carries the row's person id as a float32 field
# ``id``: a track id in one camera's pose2d, the rig-wide person id in pose3d. Float32 holds
# integers exactly up to 2**24; a cloud without the field reads as ids 0..P-1.
PERSON_ID_FIELD = "id"
_NUMPY_OF_DATATYPE = {
    PointField.INT8: "i1",
    PointField.UINT8: "u1",
    PointField.INT16: "i2",
    PointField.UINT16: "u2",
    PointField.INT32: "i4",
    PointField.UINT32: "u4",
    PointField.FLOAT32: "f4",
    PointField.FLOAT64: "f8",
}


def _cloud(values: np.ndarray, names: Sequence[str], message_header: Header) -> PointCloud2:
    """An organized float32 cloud from (H, W, len(names)) values."""
    values = np.ascontiguousarray(values, dtype="<f4")
    fields = [
        PointField(name=name, offset=4 * index, datatype=PointField.FLOAT32, count=1)
        for index, name in enumerate(names)
    ]
    height, width = values.shape[:2]
    return PointCloud2(
        header=message_header,
        height=height,
        width=width,
        fields=fields,
        is_bigendian=False,
        point_step=4 * len(names),
        row_step=4 * len(names) * width,
        data=values.tobytes(),
        is_dense=bool(np.isfinite(values).all()),
    )


def _cloud_values(message: PointCloud2, names: Sequence[str]) -> np.ndarray:
    """(H, W, len(names)) float64 values of the named fields, whatever their type and offset."""
    offsets = {field.name: field for field in message.fields}
    missing = [name for name in names if name not in offsets]
    if missing:
        present = [field.name for field in message.fields]
        raise MessageError(
            f"PointCloud2 lacks field(s) {missing}; it has {present}", "cloud_fields"
        )
    byte_order = ">" if message.is_bigendian else "<"
    dtype_fields = {}
    for name in names:
        field = offsets[name]
        if field.datatype not in _NUMPY_OF_DATATYPE:
            raise MessageError(
                f"PointCloud2 field '{name}' has unknown datatype {field.datatype}",
                "cloud_fields",
            )
        if field.count < 1:
            raise MessageError(
                f"PointCloud2 field '{name}' has count {field.count}: it holds no value",
                "cloud_fields",
            )
        dtype = np.dtype(byte_order + _NUMPY_OF_DATATYPE[field.datatype])
        if field.offset + dtype.itemsize > message.point_step:
            raise MessageError(
                f"PointCloud2 field '{name}' ({dtype.itemsize} bytes at offset {field.offset}) "
                f"does not fit in point_step {message.point_step}",
                "cloud_layout",
            )
        dtype_fields[name] = (dtype.str, field.offset)
    if message.point_step <= 0 or message.row_step < message.point_step * message.width:
        raise MessageError(
            f"PointCloud2 point_step {message.point_step} / row_step {message.row_step} do not "
            f"fit width {message.width}",
            "cloud_layout",
        )
    expected = message.row_step * message.height
    if len(message.data) != expected:
        raise MessageError(
            f"PointCloud2 holds {len(message.data)} bytes, but height x row_step = {expected}",
            "cloud_layout",
        )
    data = bytes(message.data)
    dtype = np.dtype(
        {
            "names": list(dtype_fields),
            "formats": [fmt for fmt, _ in dtype_fields.values()],
            "offsets": [offset for _, offset in dtype_fields.values()],
            "itemsize": message.point_step,
        }
    )
    rows = np.frombuffer(data, np.uint8).reshape(message.height, message.row_step)
    points = rows[:, : message.point_step * message.width].copy().view(dtype)
    return np.stack([points[name].astype(float) for name in names], axis=-1)


def pose2d_to_cloud(
    points2d: np.ndarray,
    confidence: np.ndarray,
    message_header: Header,
    ids: np.ndarray | None = None,
) -> PointCloud2:
    """``<cam>/pose2d`` from (P, J, 2) pixels, (P, J) confidences (NaN pixels: confidence 0)
    and the (P,) track ids of the people in this camera (default 0..P-1)."""
    points2d = np.asarray(points2d, dtype=float)
    confidence = np.asarray(confidence, dtype=float)
    _check_pose2d_shapes(points2d, confidence)
    confidence = np.where(np.isfinite(points2d).all(-1), np.nan_to_num(confidence), 0.0)
    values = np.concatenate([points2d, confidence[..., None], _id_column(ids, points2d)], -1)
    return _cloud(values, (*POSE2D_FIELDS, PERSON_ID_FIELD), message_header)


def _check_pose2d_shapes(points2d: np.ndarray, confidence: np.ndarray) -> None:
    """MessageError unless ``points2d`` is (P, J, 2) and ``confidence`` (P, J)."""
    try:
        sizes = check_shape(points2d, "(P, J, 2)", "points2d")
        check_shape(confidence, "(P, J)", "confidence", sizes)
    except ShapeError as error:  # conversions raise MessageError for what a node rejects
        raise MessageError(f"2D poses: {error}") from error


def _id_column(ids: np.ndarray | None, points: np.ndarray) -> np.ndarray:
    """(P, J, 1) person ids for (P, J, D) points; MessageError unless ids are (P,) integers
    that float32 holds exactly."""
    people, joints = points.shape[:2]
    ids = np.arange(people) if ids is None else np.asarray(ids)
    if ids.shape != (people,) or not np.isfinite(ids).all() or (ids != np.round(ids)).any():
        raise MessageError(f"person ids must be {people} integers, got {ids.tolist()}")
    if people and np.abs(ids).max() > 2**24:
        raise MessageError(f"person ids must lie within +-2**24 (float32), got {ids.tolist()}")
    if len(set(ids.tolist())) != people:
        raise MessageError(f"person ids repeat within one cloud: {ids.tolist()}")
    return np.broadcast_to(ids.astype(float)[:, None, None], (people, joints, 1))


def _fields_and_ids(message: PointCloud2, names: Sequence[str]):
    """(H, W, len(names)) values of the named fields and the (H,) person ids, read in one
    pass (0..H-1 when the cloud has no id field)."""
    if PERSON_ID_FIELD not in [field.name for field in message.fields]:
        values = _cloud_values(message, names)
        return values, np.arange(values.shape[0])
    values = _cloud_values(message, (*names, PERSON_ID_FIELD))
    return values[..., :-1], _checked_ids(values[..., -1])


def _checked_ids(values: np.ndarray) -> np.ndarray:
    """(P,) int64 person ids from the (P, J) id field; MessageError when a row's points
    disagree, an id is not an integer or ids repeat."""
    people = values.shape[0]
    if values.size and (
        not np.isfinite(values).all()
        or (values != np.round(values)).any()
        or (values != values[:, :1]).any()
    ):
        raise MessageError(
            "person ids must be one integer per row (every point of a row the same)",
            "person_ids",
        )
    ids = values[:, 0].astype(np.int64) if values.shape[1] else np.arange(people)
    if len(set(ids.tolist())) != people:
        raise MessageError(f"person ids repeat within one cloud: {ids.tolist()}", "person_ids")
    return ids


class PoseReading(NamedTuple):
    """A pose cloud read: (P, J, D) points, (P, J) confidences, how many keypoints had a
    non-finite value where a finite one was due (a coordinate of a confident keypoint, or the
    confidence itself; those come out missing: NaN, confidence 0) and the (P,) person ids."""

    points: np.ndarray
    confidence: np.ndarray
    non_finite: int
    ids: np.ndarray


def read_pose2d(message: PointCloud2) -> PoseReading:
    """(P, J, 2) pixels and (P, J) confidences of a pose2d cloud. Non-finite keypoints come out
    as NaN with confidence 0, so that a detector's NaN never reaches the geometry; a NaN with
    confidence 0 is how a detector says 'missing', any other non-finite value is counted."""
    values, ids = _fields_and_ids(message, POSE2D_FIELDS)
    points2d, confidence = values[..., :2], values[..., 2]
    finite = np.isfinite(points2d).all(-1) & np.isfinite(confidence)
    valid = finite & (confidence > 0)
    non_finite = int((~finite & ~(confidence == 0)).sum())
    points2d = np.where(valid[..., None], points2d, np.nan)
    confidence = np.where(valid, np.clip(confidence, 0.0, 1.0), 0.0)
    return PoseReading(points2d, confidence, non_finite, ids)


def cloud_to_pose2d(message: PointCloud2) -> tuple[np.ndarray, np.ndarray]:
    """(P, J, 2) pixels and (P, J) confidences of a pose2d cloud (see :func:`read_pose2d`)."""
    reading = read_pose2d(message)
    return reading.points, reading.confidence


def check_keypoint_count(points: np.ndarray, joints: int = N_H36M, exactly: bool = False) -> None:
    """MessageError ('keypoint_count') when a pose cloud's people have fewer keypoints than
    the ``joints`` H36M joints it starts with (or, ``exactly``, another count); a cloud of
    nobody has none to check."""
    people, keypoints = points.shape[:2]
    if people and (keypoints < joints or (exactly and keypoints != joints)):
        expected = f"the {joints} H36M joints" + ("" if exactly else " first")
        raise MessageError(
            f"{keypoints} keypoints per person, expected {expected}", "keypoint_count"
        )


def pose3d_to_cloud(
    points3d: np.ndarray,
    confidence: np.ndarray | None,
    message_header: Header,
    ids: np.ndarray | None = None,
) -> PointCloud2:
    """A pose3d cloud (labels, ground truth, predictions) from (P, J, 3) metres, (P, J)
    confidences and the (P,) rig-wide person ids (default 0..P-1)."""
    points3d = np.asarray(points3d, dtype=float)
    if points3d.ndim != 3 or points3d.shape[-1] != 3:
        raise MessageError(f"3D poses must be (P, J, 3), got {points3d.shape}")
    if confidence is None:
        confidence = np.isfinite(points3d).all(-1).astype(float)
    confidence = np.asarray(confidence, dtype=float)
    if confidence.shape != points3d.shape[:2]:
        raise MessageError(f"confidence must be {points3d.shape[:2]}, got {confidence.shape}")
    values = np.concatenate([points3d, confidence[..., None], _id_column(ids, points3d)], -1)
    return _cloud(values, (*POSE3D_FIELDS, PERSON_ID_FIELD), message_header)


def read_pose3d(message: PointCloud2) -> PoseReading:
    """(P, J, 3) metres and (P, J) confidences of a pose3d cloud (confidence 1 if absent). A
    joint with a non-finite coordinate or confidence comes out as NaN with confidence 0 (a
    label's gated joint); one that claimed a confidence above 0 is counted."""
    names = [field.name for field in message.fields]
    if "confidence" in names:
        values, ids = _fields_and_ids(message, POSE3D_FIELDS)
        points3d, confidence = values[..., :3], values[..., 3]
    else:
        points3d, ids = _fields_and_ids(message, POSE3D_FIELDS[:3])
        confidence = np.isfinite(points3d).all(-1).astype(float)
    finite = np.isfinite(points3d).all(-1) & np.isfinite(confidence)
    non_finite = int((~finite & ~(confidence == 0)).sum())
    points3d = np.where(finite[..., None], points3d, np.nan)
    confidence = np.where(finite, confidence, 0.0)
    return PoseReading(points3d, confidence, non_finite, ids)


def cloud_to_pose3d(message: PointCloud2) -> tuple[np.ndarray, np.ndarray]:
    """(P, J, 3) metres and (P, J) confidences of a pose3d cloud (see :func:`read_pose3d`)."""
    reading = read_pose3d(message)
    return reading.points, reading.confidence
