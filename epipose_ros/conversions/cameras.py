"""CameraInfo <-> Camera, and the rig's extrinsics as a PoseArray."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from geometry_msgs.msg import Pose, PoseArray
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import Header

from epipose_core.cameras.camera import Camera, check_distortion

from .errors import MessageError

# Coefficient counts per distortion model (ROS: plumb_bob k1 k2 t1 t2 k3, rational_polynomial
# adds k4 k5 k6; OpenCV's thin prism and tilt terms extend the rational model). An empty model
# name takes whatever OpenCV accepts.
_DISTORTION_MODELS = {
    "plumb_bob": (0, 4, 5),
    "rational_polynomial": (0, 8, 12, 14),
    "": (0, 4, 5, 8, 12, 14),
}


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


def same_camera_info(first: CameraInfo, second: CameraInfo) -> bool:
    """Whether ``second`` says what the accepted ``first`` said (a camera repeats its
    camera_info with every frame: a node checks it again only when it changes)."""
    return (
        first.width == second.width
        and first.height == second.height
        and first.distortion_model == second.distortion_model
        and list(first.k) == list(second.k)
        and list(first.d) == list(second.d)
        and second.header.stamp.nanosec < 1_000_000_000
    )


def has_no_intrinsics(message: CameraInfo) -> bool:
    """Whether a camera_info is ROS's uncalibrated camera: K all zeros."""
    return not np.any(np.asarray(message.k, dtype=float))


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
        uncalibrated = (
            " (all zeros: an uncalibrated camera; the calibration node estimates its focal "
            "length and publishes it on epipose/<cam>/camera_info: remap this node's "
            "camera_info there)"
            if has_no_intrinsics(message)
            else ""
        )
        raise MessageError(
            f"camera_info of '{name}' has no valid K (fx, fy > 0, finite, last row 0 0 1): "
            f"{intrinsics.tolist()}{uncalibrated}",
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
    """A camera's intrinsics as a CameraInfo: plumb_bob for up to 5 distortion coefficients,
    rational_polynomial for more; P is K with a zero fourth column (a monocular camera)."""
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


def poses_in_reference(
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
    for position, (x, y, z, w) in poses_in_reference(cameras, relative_to_first):
        pose = Pose()
        pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
        pose.orientation.x, pose.orientation.y = float(x), float(y)
        pose.orientation.z, pose.orientation.w = float(z), float(w)
        poses.append(pose)
    return PoseArray(header=message_header, poses=poses)


def world_to_camera(quaternion, position, what: str, cause: str):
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
        world_to_camera(
            [pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w],
            [pose.position.x, pose.position.y, pose.position.z],
            f"extrinsics pose {index}",
            "extrinsics",
        )
        for index, pose in enumerate(message.poses)
    ]
