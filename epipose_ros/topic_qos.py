"""The QoS profiles of epipose's topics (the Jazzy demos' conventions).

Images and camera_info come in with ``qos_profile_sensor_data`` (best effort, keep last, which
also matches reliable publishers such as a bag player); images with a small depth of their own
(:func:`image_qos`), so that a node that falls behind holds a few frames per camera in its
reader, not hundreds. Results go out reliably; the extrinsics are latched (transient local), so
a node that starts later still gets the last calibration.
"""

from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

__all__ = ["DEFAULT_IMAGE_QUEUE_DEPTH", "LATCHED_QOS", "RESULT_QOS", "SENSOR_QOS", "image_qos"]

# Deep enough for a burst: the labels of a backlog come out as fast as they are triangulated.
RESULT_QOS = QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE)
LATCHED_QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
SENSOR_QOS = qos_profile_sensor_data
DEFAULT_IMAGE_QUEUE_DEPTH = 5


def image_qos(depth: int, reliable: bool = False) -> QoSProfile:
    """Sensor-data QoS (best effort, keep last ``depth``) for images; reliable with the same
    small depth for a bag replayed in lockstep, where the player waits for the node and a
    reader never holds more than a few frames."""
    if depth < 1:
        raise ValueError(f"an image queue depth must be at least 1, got {depth}")
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )
