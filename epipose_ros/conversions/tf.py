"""The rig's camera poses on /tf_static (tf2_msgs/TFMessage)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from geometry_msgs.msg import TransformStamped

from epipose_core.cameras.camera import Camera

from .cameras import poses_in_reference, world_to_camera
from .stamps import header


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
    poses = poses_in_reference(cameras, relative_to_first)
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
        extrinsics[transform.child_frame_id] = world_to_camera(
            [rotation.x, rotation.y, rotation.z, rotation.w],
            [translation.x, translation.y, translation.z],
            f"the transform to {transform.child_frame_id!r}",
            "tf",
        )
    return extrinsics
