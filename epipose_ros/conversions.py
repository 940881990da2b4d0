"""Every conversion between ROS messages and numpy: the one place where the two meet.

Topic and frame conventions (README, "Topics and frames"):
- ``<cam>/image_raw`` (sensor_msgs/Image) or ``<cam>/image_raw/compressed`` (CompressedImage),
  ``<cam>/camera_info``; frame ``<cam>_optical_frame`` unless camera_info names another.
- ``<cam>/pose2d``: an organized PointCloud2, height = people, width = joints, float32 fields
  ``u, v, confidence`` in pixels; the header is the image's. Columns 0-16 are the H36M joints in
  ``epipose_core.skeleton.H36M_JOINTS`` order; a backend may append its own keypoints after them
  (mediapipe: BlazePose landmarks 11-32), which calibration uses and training ignores.
- ``<cam>/pose3d_label``: PointCloud2 ``x, y, z, confidence`` in metres in that camera's optical
  frame, same layout, the 2D pose's stamp.
- ``epipose/extrinsics``: PoseArray, ``poses[i]`` = camera i's pose in camera 0's optical frame.
- ``epipose/ground_truth``: PointCloud2 ``x, y, z`` in the world frame (synthetic bags only).
- Skeletons as visualization_msgs/MarkerArray, status as diagnostic_msgs/DiagnosticArray.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseArray, TransformStamped
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from epipose_core.camera import Camera, check_distortion
from epipose_core.skeleton import H36M_BONES, H36M_JOINTS

N_H36M = len(H36M_JOINTS)

__all__ = [
    "IMAGE_TRANSPORTS",
    "camera_info_fields",
    "POSE2D_FIELDS",
    "POSE3D_FIELDS",
    "PERSON_ID_FIELD",
    "MessageError",
    "PoseReading",
    "array_to_compressed",
    "array_to_image",
    "camera_info_to_camera",
    "camera_to_camera_info",
    "check_image_message",
    "check_keypoint_count",
    "cloud_to_pose2d",
    "cloud_to_pose3d",
    "compressed_image_size",
    "compressed_to_array",
    "diagnostic_array",
    "diagnostic_values",
    "extrinsics_to_pose_array",
    "extrinsics_to_tf",
    "header",
    "image_message_to_array",
    "image_to_array",
    "image_topic",
    "message_stamp_ns",
    "ns_to_stamp",
    "optical_frame",
    "camera_frame",
    "pose2d_to_cloud",
    "pose3d_to_cloud",
    "pose_array_to_extrinsics",
    "tf_message_class",
    "tf_to_extrinsics",
    "read_pose2d",
    "read_pose3d",
    "skeleton_markers",
    "stamp_to_ns",
]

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
# Encodings a camera driver commonly publishes, as (channels, dtype, OpenCV conversion to BGR).
_ENCODINGS = {
    "bgr8": (3, np.uint8, None),
    "rgb8": (3, np.uint8, cv2.COLOR_RGB2BGR),
    "bgra8": (4, np.uint8, cv2.COLOR_BGRA2BGR),
    "rgba8": (4, np.uint8, cv2.COLOR_RGBA2BGR),
    "mono8": (1, np.uint8, cv2.COLOR_GRAY2BGR),
    "8uc1": (1, np.uint8, cv2.COLOR_GRAY2BGR),
    "8uc3": (3, np.uint8, None),
    "uyvy": (2, np.uint8, cv2.COLOR_YUV2BGR_UYVY),
    "yuv422": (2, np.uint8, cv2.COLOR_YUV2BGR_UYVY),
    "yuyv": (2, np.uint8, cv2.COLOR_YUV2BGR_YUY2),
    "yuv422_yuy2": (2, np.uint8, cv2.COLOR_YUV2BGR_YUY2),
}
# Coefficient counts per distortion model (ROS: plumb_bob k1 k2 t1 t2 k3, rational_polynomial
# adds k4 k5 k6; OpenCV's thin prism and tilt terms extend the rational model). An empty model
# name takes whatever OpenCV accepts.
_DISTORTION_MODELS = {
    "plumb_bob": (0, 4, 5),
    "rational_polynomial": (0, 8, 12, 14),
    "": (0, 4, 5, 8, 12, 14),
}
IMAGE_TRANSPORTS = ("raw", "compressed")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic); C4, C8 and CC are
# other segments with the same high nibble.
_JPEG_FRAME_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


class MessageError(ValueError):
    """A message that cannot be converted; the text names the field and what to fix.

    ``cause`` is a short key for counting (``rejected_<cause>`` in a node's diagnostics):
    'stamp', 'cloud_fields', 'cloud_layout', 'image_encoding', 'image_layout', 'image_size',
    'image_too_large', 'compressed_format', 'compressed_decode', 'camera_info', 'extrinsics',
    'tf' or 'pose_shape'.
    """

    def __init__(self, text: str, cause: str = "malformed"):
        super().__init__(text)
        self.cause = cause


# ---------------------------------------------------------------- stamps and headers


def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def message_stamp_ns(message_header: Header) -> int:
    """An incoming message's stamp in nanoseconds, refused when it is not a valid time."""
    nanosec = int(message_header.stamp.nanosec)
    if nanosec >= 1_000_000_000:
        raise MessageError(
            f"header.stamp.nanosec is {nanosec}, but it must be below 1e9 (sec "
            f"{message_header.stamp.sec}): not a valid time",
            "stamp",
        )
    return stamp_to_ns(message_header.stamp)


def ns_to_stamp(nanoseconds: int) -> Time:
    return Time(sec=int(nanoseconds // 1_000_000_000), nanosec=int(nanoseconds % 1_000_000_000))


def header(stamp_ns: int, frame_id: str) -> Header:
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)


def optical_frame(camera_name: str) -> str:
    return f"{camera_name}_optical_frame"


def camera_frame(camera_name: str, info: CameraInfo | None) -> str:
    """A camera's optical frame: its camera_info's ``frame_id``, else ``<cam>_optical_frame``."""
    return (info.header.frame_id if info is not None else "") or optical_frame(camera_name)


def image_topic(transport: str) -> tuple[type, str]:
    """The message type and the topic below ``<cam>/`` of a camera's images: 'raw' is the
    Image, 'compressed' image_transport's JPEG/PNG topic."""
    if transport == "compressed":
        return CompressedImage, "image_raw/compressed"
    if transport == "raw":
        return Image, "image_raw"
    raise ValueError(f"image transport '{transport}' is not one of {list(IMAGE_TRANSPORTS)}")


# ---------------------------------------------------------------- point clouds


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
    if points2d.ndim != 3 or points2d.shape[-1] != 2 or confidence.shape != points2d.shape[:2]:
        raise MessageError(
            f"2D poses must be (P, J, 2) with (P, J) confidences, got {points2d.shape} and "
            f"{confidence.shape}"
        )
    confidence = np.where(np.isfinite(points2d).all(-1), np.nan_to_num(confidence), 0.0)
    values = np.concatenate([points2d, confidence[..., None], _id_column(ids, points2d)], -1)
    return _cloud(values, (*POSE2D_FIELDS, PERSON_ID_FIELD), message_header)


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


# ---------------------------------------------------------------- cameras


def camera_info_fields(message: CameraInfo) -> tuple:
    """What ``camera_info_to_camera`` reads of a camera_info, as a hashable tuple: two
    messages with equal fields give the same Camera."""
    return (
        message.distortion_model,
        tuple(float(value) for value in message.k),
        tuple(float(value) for value in message.d),
        int(message.width),
        int(message.height),
    )


def camera_info_to_camera(message: CameraInfo, name: str) -> Camera:
    """The camera of a camera_info (intrinsics only; the pose is what calibration finds)."""
    model = message.distortion_model
    if model not in _DISTORTION_MODELS:
        raise MessageError(
            f"camera_info of '{name}': distortion model '{model}' is not supported "
            f"(use plumb_bob or rational_polynomial)",
            "camera_info",
        )
    intrinsics = np.asarray(message.k, dtype=float).reshape(3, 3)
    if (
        not np.all(np.isfinite(intrinsics))
        or intrinsics[0, 0] <= 0
        or intrinsics[1, 1] <= 0
        or not np.array_equal(intrinsics[2], [0.0, 0.0, 1.0])
        or intrinsics[1, 0] != 0
    ):
        raise MessageError(
            f"camera_info of '{name}' has no valid K (fx, fy > 0, finite, last row 0 0 1): "
            f"{intrinsics.tolist()}",
            "camera_info",
        )
    distortion = np.asarray(message.d, dtype=float)
    if distortion.size not in _DISTORTION_MODELS[model]:
        raise MessageError(
            f"camera_info of '{name}': distortion model '{model or '(none)'}' takes "
            f"{' or '.join(map(str, _DISTORTION_MODELS[model][1:]))} coefficients, d has "
            f"{distortion.size}",
            "camera_info",
        )
    if distortion.size and not np.any(distortion):
        distortion = np.zeros(0)
    try:
        camera = Camera(
            intrinsics, distortion, width=message.width, height=message.height, name=name
        )
        check_distortion(camera)
    except ValueError as error:
        raise MessageError(f"camera_info of '{name}': {error}", "camera_info") from error
    return camera


def camera_to_camera_info(camera: Camera, message_header: Header) -> CameraInfo:
    distortion = list(camera.dist) + [0.0] * max(0, 5 - camera.dist.size)
    projection = np.hstack([camera.K, np.zeros((3, 1))])
    return CameraInfo(
        header=message_header,
        width=int(camera.width),
        height=int(camera.height),
        distortion_model="plumb_bob" if len(distortion) == 5 else "rational_polynomial",
        d=[float(value) for value in distortion],
        k=camera.K.reshape(-1).tolist(),
        r=np.eye(3).reshape(-1).tolist(),
        p=projection.reshape(-1).tolist(),
    )


def _poses_in_reference(
    cameras: Sequence[Camera], relative_to_first: bool
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each camera's pose as (position (3,), orientation x, y, z, w (4,)) in camera 0's frame,
    or in the cameras' world frame when not ``relative_to_first``."""
    reference_R, reference_t = (
        (cameras[0].R, cameras[0].t) if relative_to_first else (np.eye(3), np.zeros(3))
    )
    poses = []
    for camera in cameras:
        # camera-to-reference: x_ref = R_ref R_i^T (x_i - t_i) + t_ref
        rotation = reference_R @ camera.R.T
        poses.append((reference_t - rotation @ camera.t, Rotation.from_matrix(rotation).as_quat()))
    return poses


def extrinsics_to_pose_array(
    cameras: Sequence[Camera], message_header: Header, relative_to_first: bool = True
) -> PoseArray:
    """``poses[i]`` = camera i's pose (position, orientation) in camera 0's optical frame, or in
    the cameras' world frame when not ``relative_to_first``."""
    poses = []
    for position, (x, y, z, w) in _poses_in_reference(cameras, relative_to_first):
        pose = Pose()
        pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
        pose.orientation.x, pose.orientation.y = float(x), float(y)
        pose.orientation.z, pose.orientation.w = float(z), float(w)
        poses.append(pose)
    return PoseArray(header=message_header, poses=poses)


def _world_to_camera(quaternion, position, what: str, cause: str):
    """(R, t) world-to-camera of a camera's pose (orientation x, y, z, w and position in the
    world); MessageError naming ``what`` when it is not a finite rigid motion."""
    if not np.isfinite(quaternion).all() or np.linalg.norm(quaternion) < 1e-9:
        raise MessageError(f"{what} has an invalid orientation {list(quaternion)}", cause)
    position = np.asarray(position, dtype=float)
    if not np.isfinite(position).all():
        raise MessageError(f"{what} has a non-finite position {position.tolist()}", cause)
    camera_to_world = Rotation.from_quat(quaternion).as_matrix()
    return camera_to_world.T, -camera_to_world.T @ position


def pose_array_to_extrinsics(message: PoseArray) -> list[tuple[np.ndarray, np.ndarray]]:
    """World-to-camera (R (3, 3), t (3,)) per camera, the world being camera 0's frame."""
    return [
        _world_to_camera(
            [pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w],
            [pose.position.x, pose.position.y, pose.position.z],
            f"extrinsics pose {index}",
            "extrinsics",
        )
        for index, pose in enumerate(message.poses)
    ]


# ---------------------------------------------------------------- images


def image_to_array(
    message: Image, camera_info: CameraInfo | None = None, max_pixels: int | None = None
) -> np.ndarray:
    """(H, W, 3) uint8 BGR pixels of a sensor_msgs/Image, checked against its camera_info."""
    channels, row_bytes, conversion = _check_raw(message, camera_info, max_pixels)
    rows = np.frombuffer(bytes(message.data), np.uint8).reshape(message.height, message.step)
    pixels = rows[:, :row_bytes].reshape(message.height, message.width, channels)
    if conversion is None:
        return np.ascontiguousarray(pixels)
    return cv2.cvtColor(pixels if channels > 1 else pixels[..., 0], conversion)


def _check_raw(
    message: Image, camera_info: CameraInfo | None, max_pixels: int | None
) -> tuple[int, int, int | None]:
    """(channels, bytes of a row's pixels, OpenCV conversion) of a well-formed Image."""
    encoding = message.encoding.lower()
    if encoding not in _ENCODINGS:
        raise MessageError(
            f"image encoding '{message.encoding}' is not supported; use one of "
            f"{sorted(_ENCODINGS)}",
            "image_encoding",
        )
    channels, dtype, conversion = _ENCODINGS[encoding]
    row_bytes = message.width * channels * np.dtype(dtype).itemsize
    if message.width == 0 or message.height == 0 or message.step < row_bytes:
        raise MessageError(
            f"image {message.width}x{message.height} with step {message.step} is empty or its "
            f"step is shorter than a row of {row_bytes} bytes",
            "image_layout",
        )
    _check_pixels(message.width, message.height, max_pixels)
    if len(message.data) != message.step * message.height:
        raise MessageError(
            f"image holds {len(message.data)} bytes, but step x height = "
            f"{message.step * message.height}",
            "image_layout",
        )
    _check_size(message.width, message.height, camera_info)
    return channels, row_bytes, conversion


def compressed_image_size(data: bytes) -> tuple[int, int]:
    """(width, height) that a PNG or JPEG declares in its header, read without decoding.

    Raises:
        MessageError: for bytes that are neither, or whose header is cut short or declares
            an empty image.
    """
    if data.startswith(_PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise MessageError("PNG without an IHDR header chunk", "compressed_format")
        width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    elif data.startswith(b"\xff\xd8"):
        width, height = _jpeg_size(data)
    else:
        raise MessageError(
            f"compressed image is neither PNG nor JPEG (it starts with {data[:8].hex(' ')})",
            "compressed_format",
        )
    if width == 0 or height == 0:
        raise MessageError(f"compressed image declares size {width}x{height}", "compressed_format")
    return width, height


def _jpeg_size(data: bytes) -> tuple[int, int]:
    """The frame size of a JPEG: its first start-of-frame segment's (width, height)."""
    position = 2
    while position + 4 <= len(data):
        if data[position] != 0xFF:
            break
        marker = data[position + 1]
        if marker == 0xFF:  # fill byte before a marker
            position += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            position += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image, start of scan: no frame header before
            break
        length = int.from_bytes(data[position + 2 : position + 4], "big")
        if marker in _JPEG_FRAME_MARKERS:
            if length < 7 or position + 9 > len(data):
                break
            height = int.from_bytes(data[position + 5 : position + 7], "big")
            width = int.from_bytes(data[position + 7 : position + 9], "big")
            return width, height
        if length < 2:
            break
        position += 2 + length
    raise MessageError(
        f"JPEG without a readable frame header (SOF) in its {len(data)} bytes",
        "compressed_format",
    )


def compressed_to_array(
    message: CompressedImage,
    camera_info: CameraInfo | None = None,
    max_pixels: int | None = None,
) -> np.ndarray:
    """(H, W, 3) uint8 BGR pixels of a JPEG or PNG sensor_msgs/CompressedImage; its size is
    checked from its header (against ``max_pixels`` and the camera_info) before decoding."""
    width, height = _check_compressed(message, camera_info, max_pixels)
    pixels = cv2.imdecode(np.frombuffer(bytes(message.data), np.uint8), cv2.IMREAD_COLOR)
    if pixels is None:
        raise MessageError(
            f"compressed image (format '{message.format}', {len(message.data)} bytes) does not "
            "decode as JPEG or PNG",
            "compressed_decode",
        )
    if pixels.shape[:2] != (height, width):
        raise MessageError(
            f"compressed image declares {width}x{height} but decodes to "
            f"{pixels.shape[1]}x{pixels.shape[0]}",
            "compressed_decode",
        )
    return pixels


def _check_compressed(
    message: CompressedImage, camera_info: CameraInfo | None, max_pixels: int | None
) -> tuple[int, int]:
    width, height = compressed_image_size(bytes(message.data))
    _check_pixels(width, height, max_pixels)
    _check_size(width, height, camera_info)
    return width, height


def check_image_message(
    message, camera_info: CameraInfo | None = None, max_pixels: int | None = None
) -> None:
    """What can be checked of an Image or CompressedImage without decoding it: the raw layout,
    or the compressed header's format and declared size; MessageError otherwise."""
    if isinstance(message, CompressedImage):
        _check_compressed(message, camera_info, max_pixels)
    else:
        _check_raw(message, camera_info, max_pixels)


def image_message_to_array(
    message, camera_info: CameraInfo | None = None, max_pixels: int | None = None
) -> np.ndarray:
    """Image or CompressedImage to (H, W, 3) BGR."""
    if isinstance(message, CompressedImage):
        return compressed_to_array(message, camera_info, max_pixels)
    return image_to_array(message, camera_info, max_pixels)


def _check_pixels(width: int, height: int, max_pixels: int | None) -> None:
    if max_pixels is not None and width * height > max_pixels:
        raise MessageError(
            f"image of {width}x{height} = {width * height} pixels is larger than "
            f"max_image_pixels {max_pixels}",
            "image_too_large",
        )


def _check_size(width: int, height: int, camera_info: CameraInfo | None) -> None:
    if camera_info is None or (camera_info.width == 0 and camera_info.height == 0):
        return
    if (width, height) != (camera_info.width, camera_info.height):
        raise MessageError(
            f"image is {width}x{height} but its camera_info says "
            f"{camera_info.width}x{camera_info.height}; the intrinsics would not fit it",
            "image_size",
        )


def array_to_image(pixels: np.ndarray, message_header: Header) -> Image:
    """A bgr8 Image from (H, W, 3) uint8 pixels."""
    pixels = np.ascontiguousarray(pixels, dtype=np.uint8)
    if pixels.ndim != 3 or pixels.shape[2] != 3:
        raise MessageError(f"pixels must be (H, W, 3) uint8 BGR, got {pixels.shape}", "pose_shape")
    height, width = pixels.shape[:2]
    return Image(
        header=message_header,
        height=height,
        width=width,
        encoding="bgr8",
        is_bigendian=0,
        step=3 * width,
        data=pixels.tobytes(),
    )


def array_to_compressed(
    pixels: np.ndarray, message_header: Header, quality: int = 90
) -> CompressedImage:
    """A JPEG CompressedImage (as image_transport's compressed plugin names it)."""
    ok, encoded = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise MessageError(f"OpenCV could not JPEG-encode pixels of shape {pixels.shape}")
    return CompressedImage(
        header=message_header, format="bgr8; jpeg compressed bgr8", data=encoded.tobytes()
    )


# ---------------------------------------------------------------- visualisation and status

_LEFT = ColorRGBA(r=0.2, g=0.5, b=1.0, a=1.0)
_RIGHT = ColorRGBA(r=1.0, g=0.35, b=0.2, a=1.0)
_CENTRE = ColorRGBA(r=0.9, g=0.9, b=0.9, a=1.0)


def _joint_colour(joint: int) -> ColorRGBA:
    name = H36M_JOINTS[joint]
    return _LEFT if name.startswith("left") else _RIGHT if name.startswith("right") else _CENTRE


def skeleton_markers(
    points3d: np.ndarray, message_header: Header, namespace: str, lifetime_s: float = 0.5
) -> MarkerArray:
    """RViz/Foxglove skeletons from (P, 17, 3) metres: one LINE_LIST of bones (left blue, right
    orange) and one SPHERE_LIST of joints per person; missing joints are left out."""
    markers = []
    lifetime = ns_to_stamp(int(lifetime_s * 1e9))
    for person, joints in enumerate(np.asarray(points3d, dtype=float)):
        valid = np.isfinite(joints).all(-1)
        bones = Marker(
            header=message_header,
            ns=namespace,
            id=2 * person,
            type=Marker.LINE_LIST,
            action=Marker.ADD,
        )
        bones.scale.x = 0.02
        bones.pose.orientation.w = 1.0
        bones.lifetime.sec, bones.lifetime.nanosec = lifetime.sec, lifetime.nanosec
        for parent, child in H36M_BONES:
            if valid[parent] and valid[child]:
                bones.points += [
                    Point(x=float(v[0]), y=float(v[1]), z=float(v[2]))
                    for v in (joints[parent], joints[child])
                ]
                bones.colors += [_joint_colour(child), _joint_colour(child)]
        spheres = Marker(
            header=message_header,
            ns=namespace,
            id=2 * person + 1,
            type=Marker.SPHERE_LIST,
            action=Marker.ADD,
        )
        spheres.scale.x = spheres.scale.y = spheres.scale.z = 0.05
        spheres.pose.orientation.w = 1.0
        spheres.lifetime = bones.lifetime
        for joint in np.flatnonzero(valid):
            x, y, z = (float(v) for v in joints[joint])
            spheres.points.append(Point(x=x, y=y, z=z))
            spheres.colors.append(_joint_colour(int(joint)))
        markers += [bones, spheres]
    return MarkerArray(markers=markers)


def diagnostic_array(
    stamp_ns: int, name: str, level: bytes, message: str, values: dict[str, object]
) -> DiagnosticArray:
    """A one-status DiagnosticArray; ``level`` is DiagnosticStatus.OK/WARN/ERROR/STALE."""
    status = DiagnosticStatus(
        level=level,
        name=name,
        message=message,
        hardware_id=name,
        values=[KeyValue(key=key, value=str(value)) for key, value in values.items()],
    )
    return DiagnosticArray(header=header(stamp_ns, ""), status=[status])


def diagnostic_values(message: DiagnosticArray) -> dict[str, dict[str, str]]:
    """{status name: {key: value}} of a DiagnosticArray (values as the strings sent)."""
    return {status.name: {kv.key: kv.value for kv in status.values} for status in message.status}


# ---------------------------------------------------------------- TF


def tf_message_class() -> type:
    """tf2_msgs/msg/TFMessage; ImportError saying how to build it where it is missing (the
    PyPI ROS wheels have no tf2_msgs: ``make venv`` builds it from interfaces/)."""
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError as error:
        raise ImportError(
            "tf2_msgs is not installed: run `.venv/bin/python tools/build_interfaces.py` (make "
            "venv does), or install ros-jazzy-tf2-msgs with an apt ROS"
        ) from error
    return TFMessage


def extrinsics_to_tf(
    cameras: Sequence[Camera],
    frames: Sequence[str],
    rig_frame: str,
    stamp_ns: int,
    relative_to_first: bool = True,
):
    """A TFMessage with one transform per camera: ``rig_frame`` -> ``frames[i]`` (its optical
    frame), the rig frame being camera 0's optical frame under another name, or the cameras'
    world frame when not ``relative_to_first`` (tf2's convention: the transform maps child
    coordinates into the parent frame)."""
    if len(frames) != len(cameras):
        raise ValueError(f"{len(cameras)} cameras but {len(frames)} frame names")
    transforms = []
    poses = _poses_in_reference(cameras, relative_to_first)
    for (translation, (x, y, z, w)), frame in zip(poses, frames, strict=True):
        transform = TransformStamped(header=header(stamp_ns, rig_frame), child_frame_id=frame)
        value = transform.transform
        value.translation.x, value.translation.y, value.translation.z = map(float, translation)
        value.rotation.x, value.rotation.y = float(x), float(y)
        value.rotation.z, value.rotation.w = float(z), float(w)
        transforms.append(transform)
    return tf_message_class()(transforms=transforms)


def tf_to_extrinsics(message) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{child frame: rig-to-camera (R (3, 3), t (3,))} of a TFMessage; MessageError when a
    transform is not a finite rigid motion."""
    extrinsics = {}
    for transform in message.transforms:
        rotation, translation = transform.transform.rotation, transform.transform.translation
        extrinsics[transform.child_frame_id] = _world_to_camera(
            [rotation.x, rotation.y, rotation.z, rotation.w],
            [translation.x, translation.y, translation.z],
            f"the transform to {transform.child_frame_id!r}",
            "tf",
        )
    return extrinsics
