"""Writing a bag that survives a kill: zstd chunks handed straight to the operating system."""

from __future__ import annotations

import os
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import TracebackType
from typing import Any

import yaml
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from rclpy.qos import QoSProfile
from rclpy.serialization import serialize_message

from .offered_qos import OfferedQoS, offered_profiles, qos_profiles_to_yaml
from .records import DEFAULT_CHUNK_SIZE, ROSBAG2_METADATA_VERSION
from .schemas import message_definition, message_type_name, normalize_type_name


class _DirectSink:
    """A file that hands every write to the operating system at once.

    mcap's writer wraps raw files in a BufferedWriter; this is not a RawIOBase, so it is used as
    is, and a completed chunk reaches the page cache (and survives a kill of the process) as soon
    as it is written.
    """

    def __init__(self, path: Path):
        self._file = open(path, "wb", buffering=0)  # noqa: SIM115 - closed by BagWriter.close
        self._position = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:
            written = self._file.write(view)
            view = view[written:]
            self._position += written
        return len(data)

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        # Nothing is buffered here; fsync would make every chunk wait for the disk.
        pass

    def close(self) -> None:
        try:
            os.fsync(self._file.fileno())
        except OSError:
            pass
        self._file.close()


def _library() -> str:
    try:
        ours = version("epipose_ros")
    except PackageNotFoundError:
        ours = "dev"
    try:
        theirs = version("mcap")
    except PackageNotFoundError:
        theirs = "unknown"
    return f"epipose_ros {ours} (mcap-python {theirs})"


@dataclass
class _TopicState:
    channel_id: int
    type_name: str
    profiles: tuple[OfferedQoS, ...]
    count: int = 0


class BagWriter:
    """Writes an MCAP bag for rosbag2 and Foxglove; use as a context manager or call close().

    ``compression`` is ``"zstd"``, ``"lz4"`` or ``"none"``. Thread-safe: a recorder's callbacks
    and its flush timer may call it from different threads.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
    ):
        compressions = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
        }
        if compression not in compressions:
            raise ValueError(
                f"compression must be one of {sorted(compressions)}, not {compression}"
            )
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        self.path = Path(path)
        self._sink = _DirectSink(self.path)
        self._writer = McapWriter(
            # mcap asks for IO[Any] but calls only write, tell, flush and close; the sink has them.
            self._sink,  # type: ignore[arg-type]
            chunk_size=chunk_size,
            compression=compressions[compression],
        )
        self._writer.start(profile="ros2", library=_library())
        self._lock = threading.Lock()
        self._topics: dict[str, _TopicState] = {}
        self._schemas: dict[str, int] = {}
        self._start_ns: int | None = None
        self._end_ns = 0
        self.message_count = 0
        self._closed = False

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        # Finish the file even on an exception: what was written stays indexed and readable.
        self.close()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has been called; nothing more can be written."""
        return self._closed

    @property
    def topic_counts(self) -> dict[str, int]:
        """Messages written per topic, in the order the topics were added."""
        with self._lock:
            return {topic: state.count for topic, state in self._topics.items()}

    def add_topic(
        self,
        topic: str,
        type_name: str,
        qos: QoSProfile | OfferedQoS | Iterable[QoSProfile | OfferedQoS] | None = None,
    ) -> None:
        """Register a topic (its channel) before its first message; a repeat call is a no-op.

        ``qos``: the publishers' offers recorded as ``offered_qos_profiles``; None records the
        default reliable, volatile, keep-last-10 offer.
        """
        type_name = normalize_type_name(type_name)
        with self._lock:
            self._check_open()
            self._topic_locked(topic, type_name, qos)

    def write(
        self,
        topic: str,
        message: Any,
        log_time_ns: int,
        type_name: str | None = None,
        qos: QoSProfile | OfferedQoS | Iterable[QoSProfile | OfferedQoS] | None = None,
        *,
        publish_time_ns: int | None = None,
    ) -> None:
        """Append one message: an rclpy message object, or its CDR bytes with ``type_name``.

        ``qos`` only matters for the first message of a topic (see :meth:`add_topic`).
        """
        if isinstance(message, bytes | bytearray | memoryview):
            if type_name is None:
                raise ValueError(f"{topic}: serialized bytes need a type_name")
            type_name = normalize_type_name(type_name)
            data = bytes(message)
        else:
            actual = message_type_name(message)
            if type_name is not None and normalize_type_name(type_name) != actual:
                raise ValueError(f"{topic}: type_name {type_name} but the message is a {actual}")
            type_name = actual
            data = serialize_message(message)
        log_time_ns = int(log_time_ns)
        if log_time_ns < 0:
            raise ValueError(f"{topic}: log time must be non-negative, got {log_time_ns}")
        with self._lock:
            self._check_open()
            state = self._topic_locked(topic, type_name, qos)
            self._writer.add_message(
                channel_id=state.channel_id,
                log_time=log_time_ns,
                data=data,
                publish_time=log_time_ns if publish_time_ns is None else int(publish_time_ns),
                sequence=state.count & 0xFFFFFFFF,
            )
            state.count += 1
            self.message_count += 1
            self._start_ns = (
                log_time_ns if self._start_ns is None else min(self._start_ns, log_time_ns)
            )
            self._end_ns = max(self._end_ns, log_time_ns)

    def flush(self) -> None:
        """Write the chunk in progress now, so that a kill cannot lose what came before."""
        with self._lock:
            if not self._closed:
                self._writer.flush()

    def close(self) -> None:
        """Finish the file: last chunk, rosbag2 metadata, summary and index. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.add_metadata(
                    "rosbag2", {"serialized_metadata": self._serialized_metadata()}
                )
                self._writer.finish()
            finally:
                self._sink.close()

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: the bag writer is closed")

    def _topic_locked(
        self,
        topic: str,
        type_name: str,
        qos: QoSProfile | OfferedQoS | Iterable[QoSProfile | OfferedQoS] | None,
    ) -> _TopicState:
        state = self._topics.get(topic)
        if state is not None:
            if state.type_name != type_name:
                raise ValueError(
                    f"{topic}: already recorded as {state.type_name}, cannot add a {type_name}"
                )
            return state
        if type_name not in self._schemas:
            definition = message_definition(type_name)
            # No .msg found (an IDL-only type): an empty definition, as rosbag2 stores then.
            # Playback and our reader only need the name; schema-driven decoders skip the topic.
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name,
                encoding="ros2msg" if definition is not None else "",
                data=(definition or "").encode(),
            )
        profiles = offered_profiles(qos)
        channel_id = self._writer.register_channel(
            topic=topic,
            message_encoding="cdr",
            schema_id=self._schemas[type_name],
            metadata={"offered_qos_profiles": qos_profiles_to_yaml(profiles)},
        )
        state = _TopicState(channel_id, type_name, profiles)
        self._topics[topic] = state
        return state

    def _serialized_metadata(self) -> str:
        """The bag's metadata.yaml content (BagMetadata, version 9), as rosbag2 stores it."""
        start = self._start_ns or 0
        duration = self._end_ns - start if self.message_count else 0
        name = self.path.name
        metadata = {
            "version": ROSBAG2_METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self.message_count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": topic,
                        "type": state.type_name,
                        "serialization_format": "cdr",
                        "offered_qos_profiles": qos_profiles_to_yaml(state.profiles),
                        "type_description_hash": "",
                    },
                    "message_count": state.count,
                }
                for topic, state in self._topics.items()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [name],
            "files": [
                {
                    "path": name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": self.message_count,
                }
            ],
            "custom_data": {},
            "ros_distro": os.environ.get("ROS_DISTRO", "jazzy"),
        }
        # No line folding: one plain double-quoted line per QoS string is what yaml-cpp
        # certainly parses.
        return yaml.safe_dump(metadata, sort_keys=False, width=2**31)
