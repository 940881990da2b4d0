"""Stamps, headers and frame names."""

from __future__ import annotations

from builtin_interfaces.msg import Time
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import Header

from .errors import MessageError


def stamp_to_ns(stamp: Time) -> int:
    """A builtin_interfaces/Time in nanoseconds (unchecked: see :func:`message_stamp_ns`)."""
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
    """Nanoseconds as a builtin_interfaces/Time."""
    return Time(sec=int(nanoseconds // 1_000_000_000), nanosec=int(nanoseconds % 1_000_000_000))


def header(stamp_ns: int, frame_id: str) -> Header:
    """A std_msgs/Header with this stamp and frame."""
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)


def optical_frame(camera_name: str) -> str:
    """The optical frame a camera gets by name, ``<cam>_optical_frame``."""
    return f"{camera_name}_optical_frame"


def camera_frame(camera_name: str, info: CameraInfo | None) -> str:
    """A camera's optical frame: its camera_info's ``frame_id``, else ``<cam>_optical_frame``."""
    return (info.header.frame_id if info is not None else "") or optical_frame(camera_name)
