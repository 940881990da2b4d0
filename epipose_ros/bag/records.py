"""The bag's records and errors as Python sees them, and the format's constants."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

if TYPE_CHECKING:
    from .offered_qos import OfferedQoS


MCAP_MAGIC = b"\x89MCAP0\r\n"
# Big enough for zstd to compress well, small enough that a kill loses little: the mcap C++
# library (and so rosbag2) uses 768 KiB.
DEFAULT_CHUNK_SIZE = 1024 * 1024
ROSBAG2_METADATA_VERSION = 9
NS_PER_S = 1_000_000_000


class BagError(ValueError):
    """A bag that cannot be read (completely); ``str()`` is one line that says what to do.

    ``kind`` is ``"missing"``, ``"not_mcap"``, ``"truncated"``, ``"corrupt"``,
    ``"unknown_type"`` or ``"unsupported"``. For truncated and corrupt files ``offset`` is the byte
    where the readable part ends and ``messages_read`` how many complete messages precede it (all
    topics, whatever a ``topics`` selection asked for).
    """

    def __init__(
        self,
        message: str,
        *,
        path: str,
        kind: str,
        offset: int | None = None,
        messages_read: int | None = None,
    ):
        super().__init__(message)
        self.path = path
        self.kind = kind
        self.offset = offset
        self.messages_read = messages_read


class TopicInfo(NamedTuple):
    """A topic of a bag: its name, ``pkg/msg/Type``, message count and recorded QoS offers."""

    name: str
    type_name: str
    message_count: int
    qos_profiles: tuple[OfferedQoS, ...]


class BagMessage(NamedTuple):
    """One message of a bag; ``message`` is the rclpy message, or its CDR bytes if raw."""

    topic: str
    type_name: str
    log_time_ns: int
    message: Any
