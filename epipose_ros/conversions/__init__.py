"""Every conversion between ROS messages and numpy: the one place where the two meet, by
message family (stamps, poses, cameras, images, display, tf; MessageError in errors).

Topic and frame conventions (docs/ros.md, "Topics, frames and nodes"):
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

from .cameras import (
    camera_info_fields,
    camera_info_to_camera,
    camera_to_camera_info,
    extrinsics_to_pose_array,
    has_no_intrinsics,
    pose_array_to_extrinsics,
    same_camera_info,
)
from .display import diagnostic_array, diagnostic_values, skeleton_markers
from .errors import MessageError
from .images import (
    IMAGE_TRANSPORTS,
    array_to_compressed,
    array_to_image,
    check_image_message,
    compressed_image_size,
    compressed_to_array,
    image_message_to_array,
    image_to_array,
    image_topic,
)
from .poses import (
    PERSON_ID_FIELD,
    POSE2D_FIELDS,
    POSE3D_FIELDS,
    PoseReading,
    check_keypoint_count,
    cloud_to_pose2d,
    cloud_to_pose3d,
    pose2d_to_cloud,
    pose3d_to_cloud,
    read_pose2d,
    read_pose3d,
)
from .stamps import camera_frame, header, message_stamp_ns, ns_to_stamp, optical_frame, stamp_to_ns
from .tf import extrinsics_to_tf, tf_message_class, tf_to_extrinsics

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
    "has_no_intrinsics",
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
    "same_camera_info",
    "tf_message_class",
    "tf_to_extrinsics",
    "read_pose2d",
    "read_pose3d",
    "skeleton_markers",
    "stamp_to_ns",
]
