"""What the calibration node publishes: extrinsics, camera frames, labels, markers, status.

Kept apart from the node so that the node reads as subscriptions, a worker and a session: each
method here turns one of the session's results into its messages and publishes them.
"""

from __future__ import annotations

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from rclpy.node import Node
from rclpy.publisher import Publisher
from sensor_msgs.msg import CameraInfo, PointCloud2
from visualization_msgs.msg import MarkerArray

from epipose_core.cameras.camera import Camera
from epipose_core.geometry.floor import Floor
from epipose_core.people.session import RigSession, SetLabels
from epipose_core.people.settings import RigSettings

from .. import conversions
from ..diagnostics import publish_status
from ..topic_qos import LATCHED_QOS, RESULT_QOS

__all__ = ["RigOutputs"]


class RigOutputs:
    """The calibration node's publishers.

    Args:
        node: the node that owns them.
        cameras: the rig's camera names, camera 0 first.
        camera_info: the node's latest CameraInfo per camera (read for frame ids).
        rig: the node's rig settings (``rig_frame``, ``publish_markers``).
    """

    def __init__(
        self, node: Node, cameras: list[str], camera_info: dict[str, CameraInfo], rig: RigSettings
    ):
        self._node, self._cameras, self._camera_info, self._rig = node, cameras, camera_info, rig
        self._labels: dict[str, Publisher] = {}
        self._intrinsics: dict[str, Publisher] = {}  # the rig's own view of each camera
        self.add_cameras(cameras)
        self._extrinsics = node.create_publisher(PoseArray, "epipose/extrinsics", LATCHED_QOS)
        self._tf_static = self._tf_static_publisher()
        self._markers = node.create_publisher(MarkerArray, "epipose/skeleton", 10)
        self._diagnostics = node.create_publisher(DiagnosticArray, "/diagnostics", 10)

    def add_cameras(self, cameras: list[str]) -> None:
        """Each camera's ``pose3d_label`` and ``epipose/<cam>/camera_info`` publishers (a camera
        that joined the rig at run time; one that left keeps its own)."""
        node = self._node
        for camera in cameras:
            if camera not in self._labels:
                self._labels[camera] = node.create_publisher(
                    PointCloud2, f"{camera}/pose3d_label", RESULT_QOS
                )
                self._intrinsics[camera] = node.create_publisher(
                    CameraInfo, f"epipose/{camera}/camera_info", LATCHED_QOS
                )

    def _tf_static_publisher(self):
        """/tf_static, latched as tf2_ros' static broadcaster offers it; None without tf2_msgs."""
        try:
            message_class = conversions.tf_message_class()
        except ImportError as error:
            self._node.get_logger().warning(f"no camera frames on /tf_static: {error}")
            return None
        return self._node.create_publisher(message_class, "/tf_static", LATCHED_QOS)

    def frame_id(self, index: int, frame_id: str | None = None) -> str:
        """Camera ``index``'s optical frame: ``frame_id`` when given, else its camera_info's
        or ``<cam>_optical_frame``."""
        camera = self._cameras[index]
        return frame_id or conversions.camera_frame(camera, self._camera_info.get(camera))

    def extrinsics(self, cameras: list[Camera], floor: Floor | None = None) -> None:
        """The installed rig on ``epipose/extrinsics`` (camera 0's frame) and ``/tf_static``
        (on ``floor`` once it is found, else the rig frame is camera 0's optical frame)."""
        now_ns = self._node.get_clock().now().nanoseconds
        header = conversions.header(now_ns, self.frame_id(0))
        self._extrinsics.publish(conversions.extrinsics_to_pose_array(cameras, header))
        self.camera_frames(cameras, floor)

    def intrinsics(self, cameras: list[Camera]) -> None:
        """Each installed camera's intrinsics on ``epipose/<cam>/camera_info`` (latched), in its
        optical frame: a camera_info of zeros answered with the focal length found."""
        now_ns = self._node.get_clock().now().nanoseconds
        for index, camera in enumerate(cameras):  # the placed cameras: a joining one is not
            header = conversions.header(now_ns, self.frame_id(index))
            message = conversions.camera_to_camera_info(camera, header)
            self._intrinsics[self._cameras[index]].publish(message)

    def camera_frames(self, cameras: list[Camera], floor: Floor | None) -> None:
        """``/tf_static``: ``rig_frame`` -> each camera's optical frame; with ``floor``, the
        rig frame is that z-up frame on the floor (REP 103), else camera 0's optical frame."""
        if self._tf_static is None:
            return
        now_ns = self._node.get_clock().now().nanoseconds
        frames = [self.frame_id(index) for index in range(len(cameras))]
        posed = cameras if floor is None else floor.posed(cameras)
        message = conversions.extrinsics_to_tf(
            posed, frames, self._rig.rig_frame, now_ns, relative_to_first=floor is None
        )
        self._tf_static.publish(message)

    def labels(self, found: SetLabels, cameras: list[Camera]) -> int:
        """One set's people on each of its cameras' ``pose3d_label`` (and the markers while
        someone watches them); returns how many label messages went out."""
        people = found.people
        if not people:
            return 0
        ids = np.array([person.person_id for person in people])
        confidence = np.stack([person.label.confidence for person in people])
        for index, stamp_ns in found.stamps.items():
            header = conversions.header(stamp_ns, self.frame_id(index, found.frame_ids[index]))
            in_camera = np.stack([person.label.in_camera(cameras[index]) for person in people])
            self._labels[self._cameras[index]].publish(
                conversions.pose3d_to_cloud(in_camera, confidence, header, ids=ids)
            )
        # Building markers costs ~3 % of the node's time; skip it while nobody looks.
        if self._rig.publish_markers and self._markers.get_subscription_count() > 0:
            stamp_ns = found.stamps[min(found.stamps)]  # the markers take the first camera's
            self._markers.publish(
                conversions.skeleton_markers(
                    np.stack([person.label.in_camera(cameras[0]) for person in people]),
                    conversions.header(stamp_ns, self.frame_id(0)),
                    "epipose/pseudo_label",
                )
            )
        return len(found.stamps)

    def diagnostics(self, session: RigSession, node_values: dict) -> None:
        """The node's status on /diagnostics: the session's state, calibration quality,
        synchroniser statistics, view repairs and the watch for a bumped camera beside the
        node's own ``node_values``."""
        calibrated = session.calibrated is not None
        values = {
            "state": session.state(),
            **node_values,
            **session.quality,
            **{f"sync/{k}": v for k, v in vars(session.sync.statistics).items()},
            **session.view_repairs(),
            **session.bump_values(),
            **session.camera_values(),
        }
        publish_status(self._node, self._diagnostics, "epipose/calibration", session.state(),
                       values, warn=not calibrated)  # fmt: skip
