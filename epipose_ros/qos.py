"""The QoS profiles of epipose's topics (the Jazzy demos' conventions).

Images and camera_info come in with ``qos_profile_sensor_data`` (best effort, which also matches
reliable publishers such as a bag player); results go out reliably; the extrinsics are latched
(transient local), so a node that starts later still gets the last calibration.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

__all__ = ["LATCHED_QOS", "RESULT_QOS", "SENSOR_QOS"]

# Deep enough for a burst: the labels of a backlog come out as fast as they are triangulated.
RESULT_QOS = QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE)
LATCHED_QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
SENSOR_QOS = qos_profile_sensor_data
