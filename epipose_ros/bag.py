"""MCAP bags that ``ros2 bag play`` (rosbag2 Jazzy), Foxglove, mcap and rosbags all open.

There is no rosbag2 in a pip-installed ROS 2, so epipose writes and reads the files itself.
What makes a bare ``.mcap`` file a rosbag2 bag, and what this module writes accordingly:

- the MCAP profile ``ros2``; one Schema per message type, encoding ``ros2msg``, name
  ``pkg/msg/Type``, data the type's ``.msg`` text followed by every nested type's ``.msg``, each
  preceded by a line of 80 ``=`` and ``MSG: pkg/Type`` (the layout of rosbag2's
  ``LocalMessageDefinitionSource``, which mcap's ROS 2 decoder and rosbags both parse);
- one Channel per topic, message encoding ``cdr``, metadata ``offered_qos_profiles`` (the YAML
  rosbag2 Jazzy writes, metadata version 9: enum names as strings, durations as sec/nsec) so that
  a replay offers what the recorded publishers did, transient local included;
- at close, a Metadata record ``rosbag2`` with ``serialized_metadata`` (the bag's
  metadata.yaml content), from which rosbag2 learns which QoS serialization the file uses.

Recording must survive a kill: messages go into zstd chunks of about ``chunk_size`` bytes that
are written straight to the operating system when complete (no user-space buffer), and
:meth:`BagWriter.flush` closes the chunk in progress. A file cut off anywhere keeps every complete
chunk readable; :class:`BagReader` yields those messages and then reports where the file ends.

Reading never needs the summary section: messages come from one sequential pass in file order
(the order they were recorded in), so a truncated file reads exactly like a complete one up to
the damage. A topic whose type has no Python message package here is an error naming the type
(:class:`BagError`, kind ``"unknown_type"``) before anything is read; ``raw=True`` or a ``topics``
selection without that topic reads the rest.
"""

from __future__ import annotations

import importlib
import io
import os
import re
import struct
import sys
import threading
import zlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, NamedTuple

import yaml
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Header, Message, Schema, Statistics
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.serialization import deserialize_message, serialize_message

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "BagError",
    "BagMessage",
    "BagReader",
    "BagWriter",
    "OfferedQoS",
    "TopicInfo",
    "describe_bag",
    "message_class",
    "message_definition",
    "message_type_name",
    "normalize_type_name",
    "qos_profiles_from_yaml",
    "qos_profiles_to_yaml",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
# Big enough for zstd to compress well, small enough that a kill loses little: the mcap C++
# library (and so rosbag2) uses 768 KiB.
DEFAULT_CHUNK_SIZE = 1024 * 1024
ROSBAG2_METADATA_VERSION = 9
_INFINITE_NS = Duration(nanoseconds=2**63 - 1).nanoseconds
_NS_PER_S = 1_000_000_000
_PRIMITIVE_TYPES = frozenset(
    (
        "bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 "
        "string wstring"
    ).split()
)
_SEPARATOR = "=" * 80


# ---------------------------------------------------------------- errors and records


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


@dataclass(frozen=True)
class OfferedQoS:
    """One publisher's QoS offer as rosbag2 stores it (policy names are rmw's short strings)."""

    history: str = "keep_last"
    depth: int = 10
    reliability: str = "reliable"
    durability: str = "volatile"
    deadline_ns: int = _INFINITE_NS
    lifespan_ns: int = _INFINITE_NS
    liveliness: str = "automatic"
    liveliness_lease_duration_ns: int = _INFINITE_NS
    avoid_ros_namespace_conventions: bool = False

    @classmethod
    def from_qos_profile(cls, profile: QoSProfile) -> OfferedQoS:
        return cls(
            history=HistoryPolicy(profile.history).short_key,
            depth=int(profile.depth),
            reliability=ReliabilityPolicy(profile.reliability).short_key,
            durability=DurabilityPolicy(profile.durability).short_key,
            deadline_ns=_duration_ns(profile.deadline),
            lifespan_ns=_duration_ns(profile.lifespan),
            liveliness=LivelinessPolicy(profile.liveliness).short_key,
            liveliness_lease_duration_ns=_duration_ns(profile.liveliness_lease_duration),
            avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
        )

    def to_qos_profile(self) -> QoSProfile:
        """The profile to create an endpoint with; unknown policies become system defaults."""
        history = _policy(HistoryPolicy, self.history)
        if history not in (HistoryPolicy.KEEP_LAST, HistoryPolicy.KEEP_ALL):
            # Discovery reports the history of remote endpoints as unknown (depth 0).
            history = HistoryPolicy.KEEP_LAST
        return QoSProfile(
            history=history,
            depth=self.depth if self.depth > 0 else 10,
            reliability=_policy(ReliabilityPolicy, self.reliability),
            durability=_policy(DurabilityPolicy, self.durability),
            deadline=Duration(nanoseconds=self.deadline_ns),
            lifespan=Duration(nanoseconds=self.lifespan_ns),
            liveliness=_policy(LivelinessPolicy, self.liveliness),
            liveliness_lease_duration=Duration(nanoseconds=self.liveliness_lease_duration_ns),
            avoid_ros_namespace_conventions=self.avoid_ros_namespace_conventions,
        )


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


# ---------------------------------------------------------------- QoS YAML


def _duration_ns(duration: Duration | int) -> int:
    if isinstance(duration, int):
        return duration
    return int(duration.nanoseconds)


def _policy(enum: Any, name: str) -> Any:
    try:
        return enum.get_from_short_key(name)
    except (KeyError, AttributeError):
        return enum.SYSTEM_DEFAULT


def _yaml_time(nanoseconds: int) -> str:
    return f"sec: {nanoseconds // _NS_PER_S}\n    nsec: {nanoseconds % _NS_PER_S}"


def qos_profiles_to_yaml(profiles: Sequence[OfferedQoS]) -> str:
    """The ``offered_qos_profiles`` text, laid out as rosbag2 Jazzy (yaml-cpp) writes it."""
    entries = []
    for profile in profiles:
        entries.append(
            f"- history: {profile.history}\n"
            f"  depth: {profile.depth}\n"
            f"  reliability: {profile.reliability}\n"
            f"  durability: {profile.durability}\n"
            f"  deadline:\n    {_yaml_time(profile.deadline_ns)}\n"
            f"  lifespan:\n    {_yaml_time(profile.lifespan_ns)}\n"
            f"  liveliness: {profile.liveliness}\n"
            "  liveliness_lease_duration:\n"
            f"    {_yaml_time(profile.liveliness_lease_duration_ns)}\n"
            f"  avoid_ros_namespace_conventions: "
            f"{'true' if profile.avoid_ros_namespace_conventions else 'false'}"
        )
    # yaml-cpp writes an empty sequence as "[]"; both readers accept it.
    return "\n".join(entries) if entries else "[]"


def _yaml_policy(value: Any, enum: Any) -> str:
    # Bags before metadata version 9 (Humble, Iron) store the rmw enum values as integers.
    if isinstance(value, bool):
        return "unknown"
    if isinstance(value, int):
        try:
            return enum(value).short_key
        except ValueError:
            return "unknown"
    return str(value).lower()


def _yaml_duration(value: Any) -> int:
    if not isinstance(value, dict):
        return _INFINITE_NS
    nanoseconds = int(value.get("sec", 0)) * _NS_PER_S + int(value.get("nsec", 0))
    # Foxy-era bags wrote each DDS vendor's own "infinite"; anything this large means infinite.
    return min(nanoseconds, _INFINITE_NS)


def qos_profiles_from_yaml(text: str) -> tuple[OfferedQoS, ...]:
    """Parse ``offered_qos_profiles`` of any rosbag2 version; malformed text gives ``()``."""
    if not text or not text.strip():
        return ()
    try:
        entries = yaml.safe_load(text)
    except yaml.YAMLError:
        return ()
    if not isinstance(entries, list):
        return ()
    profiles = []
    for entry in entries:
        if not isinstance(entry, dict):
            continue
        profiles.append(
            OfferedQoS(
                history=_yaml_policy(entry.get("history", "unknown"), HistoryPolicy),
                depth=int(entry.get("depth", 0) or 0),
                reliability=_yaml_policy(entry.get("reliability", "unknown"), ReliabilityPolicy),
                durability=_yaml_policy(entry.get("durability", "unknown"), DurabilityPolicy),
                deadline_ns=_yaml_duration(entry.get("deadline")),
                lifespan_ns=_yaml_duration(entry.get("lifespan")),
                liveliness=_yaml_policy(entry.get("liveliness", "unknown"), LivelinessPolicy),
                liveliness_lease_duration_ns=_yaml_duration(
                    entry.get("liveliness_lease_duration")
                ),
                avoid_ros_namespace_conventions=bool(
                    entry.get("avoid_ros_namespace_conventions", False)
                ),
            )
        )
    return tuple(profiles)


def _offered_profiles(
    qos: QoSProfile | OfferedQoS | Iterable[QoSProfile | OfferedQoS] | None,
) -> tuple[OfferedQoS, ...]:
    if qos is None:
        # What a plain rclpy publisher with depth 10 offers, stated rather than left empty.
        return (OfferedQoS(),)
    if isinstance(qos, OfferedQoS | QoSProfile):
        qos = [qos]
    return tuple(
        item if isinstance(item, OfferedQoS) else OfferedQoS.from_qos_profile(item) for item in qos
    )


# ---------------------------------------------------------------- message types


def normalize_type_name(type_name: str) -> str:
    """``pkg/msg/Type`` from ``pkg/msg/Type`` or ``pkg/Type``; ValueError for anything else."""
    parts = type_name.strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"not a ROS message type name (pkg/msg/Type): {type_name!r}")
    return "/".join(parts)


def message_type_name(message: Any) -> str:
    """``pkg/msg/Type`` of an rclpy message object."""
    cls = type(message)
    if not hasattr(cls, "_TYPE_SUPPORT") and not hasattr(cls, "__import_type_support__"):
        raise TypeError(f"not a ROS message: {cls.__module__}.{cls.__qualname__}")
    package, interface = cls.__module__.split(".")[:2]
    return f"{package}/{interface}/{cls.__name__}"


_CLASSES: dict[str, type] = {}


def message_class(type_name: str) -> type:
    """The rclpy message class of ``pkg/msg/Type``; LookupError naming the type if absent."""
    name = normalize_type_name(type_name)
    if name not in _CLASSES:
        package, interface, type_ = name.split("/")
        try:
            module = importlib.import_module(f"{package}.{interface}")
            _CLASSES[name] = getattr(module, type_)
        except (ImportError, AttributeError) as error:
            raise LookupError(
                f"message type {name} has no Python package here (import {package}.{interface} "
                f"failed: {error}); install the package that defines it"
            ) from None
    return _CLASSES[name]


def _msg_file(package: str, interface: str, type_: str) -> Path | None:
    """Where ``pkg/<interface>/Type.msg`` lies: the ament index first, then this prefix."""
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory(package)))
    except (LookupError, OSError, ValueError):
        # Not in the ament index (or no AMENT_PREFIX_PATH, as in a pip-installed ROS).
        pass
    candidates.append(Path(sys.prefix) / "share" / package)
    for share in candidates:
        path = share / interface / f"{type_}.msg"
        if path.is_file():
            return path
    return None


def _msg_dependencies(text: str, package: str) -> list[str]:
    """The non-primitive field types of a .msg text, as written (``pkg/Type``), sorted."""
    found = set()
    for raw_line in text.splitlines():
        line = raw_line.split("#", 1)[0].strip()
        if not line:
            continue
        field_type = line.split()[0]
        field_type = re.sub(r"\[[^\]]*\]$", "", field_type)  # arrays: T[], T[3], T[<=3]
        field_type = field_type.split("<=", 1)[0]  # bounded strings: string<=10
        if field_type in _PRIMITIVE_TYPES:
            continue
        found.add(field_type if "/" in field_type else f"{package}/{field_type}")
    return sorted(found)


_DEFINITIONS: dict[str, str | None] = {}


def message_definition(type_name: str) -> str | None:
    """The full ``ros2msg`` definition of a type as rosbag2 stores it, or None if unavailable.

    The type's .msg text, then for every nested type not yet included (depth first, each level
    sorted by name, as rosbag2 does) a newline, a line of 80 ``=``, ``MSG: pkg/Type`` and that
    type's .msg text.
    """
    name = normalize_type_name(type_name)
    if name in _DEFINITIONS:
        return _DEFINITIONS[name]
    seen: set[str] = set()

    def text_of(dependency: str) -> str:
        package, interface, type_ = normalize_type_name(dependency).split("/")
        path = _msg_file(package, interface, type_)
        if path is None:
            raise LookupError(dependency)
        text = path.read_text()
        for nested in _msg_dependencies(text, package):
            if nested not in seen:
                seen.add(nested)
                text += f"\n{_SEPARATOR}\nMSG: {nested}\n" + text_of(nested)
        return text

    try:
        definition: str | None = text_of(name)
    except LookupError:
        definition = None
    _DEFINITIONS[name] = definition
    return definition


# ---------------------------------------------------------------- writing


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
            self._sink, chunk_size=chunk_size, compression=compressions[compression]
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
        profiles = _offered_profiles(qos)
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


# ---------------------------------------------------------------- reading


@dataclass
class _Scan:
    """What one pass over the file found (channels, counts, times) and where it stopped."""

    channels: dict[int, Channel]
    schemas: dict[int, Schema]
    counts: dict[int, int]
    first_ns: dict[int, int]
    last_ns: dict[int, int]
    damage: BagError | None


class BagReader:
    """Reads an MCAP bag, complete or cut off; BagError when it is not one.

    A complete file's topics and times come from its summary; a file without one (a recording
    that was killed) is scanned once for them, and :attr:`damage` then says where it ends.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        self._name = str(path)
        try:
            self.size = self.path.stat().st_size
        except FileNotFoundError:
            raise BagError(
                f"{self._name}: no such file", path=self._name, kind="missing"
            ) from None
        if self.path.is_dir():
            raise BagError(
                f"{self._name}: is a directory; give the .mcap file inside it",
                path=self._name,
                kind="not_mcap",
            )
        with open(self.path, "rb") as stream:
            head = stream.read(len(MCAP_MAGIC))
            if head != MCAP_MAGIC:
                what = "an empty file" if not head else f"starts with {head!r}"
                raise BagError(
                    f"{self._name}: not an MCAP file ({what}; an MCAP bag starts with "
                    f"{MCAP_MAGIC!r})",
                    path=self._name,
                    kind="not_mcap",
                )
            self.header = self._read_header(stream)
            self._summary = self._read_summary(stream)
        self._scan: _Scan | None = None
        self.damage: BagError | None = None

    # -- the overview ------------------------------------------------------------------------

    @property
    def complete(self) -> bool:
        """Whether the file ends in a valid summary and footer (it was closed properly)."""
        return self._summary is not None

    @property
    def profile(self) -> str:
        return self.header.profile

    @property
    def library(self) -> str:
        return self.header.library

    def topics(self) -> list[TopicInfo]:
        """The topics in channel order, with their message counts and recorded QoS."""
        return _topic_infos(*self._overview())

    @property
    def message_count(self) -> int:
        return sum(self._overview()[2].values())

    @property
    def start_ns(self) -> int:
        """Log time of the earliest message (0 for a bag without messages)."""
        statistics = self._statistics()
        if statistics is not None:
            return statistics.message_start_time if statistics.message_count else 0
        scan = self._scanned()
        return min(scan.first_ns.values(), default=0)

    @property
    def end_ns(self) -> int:
        """Log time of the latest message (0 for a bag without messages)."""
        statistics = self._statistics()
        if statistics is not None:
            return statistics.message_end_time if statistics.message_count else 0
        scan = self._scanned()
        return max(scan.last_ns.values(), default=0)

    # -- the messages ------------------------------------------------------------------------

    def messages(
        self,
        topics: Iterable[str] | None = None,
        *,
        raw: bool = False,
        strict: bool = True,
    ) -> Iterator[BagMessage]:
        """The messages in file (= recording) order, deserialized with rclpy unless ``raw``.

        A damaged file yields every message of its complete chunks; then ``strict`` raises the
        BagError, otherwise iteration just ends and :attr:`damage` holds it. An unknown type on a
        selected topic raises BagError (kind ``"unknown_type"``) before the first message.
        """
        if isinstance(topics, str):
            topics = [topics]
        wanted = None if topics is None else set(topics)
        classes: dict[str, type] = {}
        if not raw:
            for topic in self.topics():
                if wanted is None or topic.name in wanted:
                    classes[topic.name] = self._class_for(topic.name, topic.type_name)
        for channel, schemas, message in self._records():
            if wanted is not None and channel.topic not in wanted:
                continue
            type_name = _schema_name(schemas, channel)
            if raw:
                payload: Any = message.data
            else:
                cls = classes.get(channel.topic) or self._class_for(channel.topic, type_name)
                classes[channel.topic] = cls
                if channel.message_encoding != "cdr":
                    raise BagError(
                        f"{self._name}: topic {channel.topic} is encoded as "
                        f"{channel.message_encoding!r}, not cdr; read it with raw=True",
                        path=self._name,
                        kind="unsupported",
                    )
                payload = deserialize_message(message.data, cls)
            yield BagMessage(channel.topic, type_name, message.log_time, payload)
        if self.damage is not None and strict:
            raise self.damage

    def _class_for(self, topic: str, type_name: str) -> type:
        try:
            return message_class(type_name)
        except (LookupError, ValueError) as error:
            raise BagError(
                f"{self._name}: topic {topic} has type {type_name or '(none)'}, which cannot be "
                f"deserialized here ({error}); read it with raw=True or leave the topic out",
                path=self._name,
                kind="unknown_type",
            ) from None

    # -- the file ----------------------------------------------------------------------------

    def _read_header(self, stream: BinaryIO) -> Header:
        record = stream.read(9)
        if len(record) == 9 and record[0] == Opcode.HEADER:
            (length,) = struct.unpack_from("<Q", record, 1)
            if len(MCAP_MAGIC) + 9 + length > self.size:
                raise BagError(
                    f"{self._name}: truncated at byte 8 of {self.size} (inside the MCAP header) "
                    "after 0 complete messages; re-record it",
                    path=self._name,
                    kind="truncated",
                    offset=8,
                    messages_read=0,
                )
            body = stream.read(length)
            try:
                return Header.read(ReadDataStream(io.BytesIO(body)))
            except Exception:  # noqa: BLE001 - any parse failure means a bad header
                pass
        raise BagError(
            f"{self._name}: corrupt at byte 8 (no valid MCAP header record); re-record the bag",
            path=self._name,
            kind="corrupt",
            offset=8,
            messages_read=0,
        )

    def _read_summary(self, stream: BinaryIO) -> dict[str, Any] | None:
        """Schemas, channels and statistics from the summary, or None if there is none."""
        footer_size = 1 + 8 + 20
        if self.size < 2 * len(MCAP_MAGIC) + footer_size:
            return None
        stream.seek(self.size - len(MCAP_MAGIC) - footer_size)
        tail = stream.read(footer_size + len(MCAP_MAGIC))
        if tail[-len(MCAP_MAGIC) :] != MCAP_MAGIC or tail[0] != Opcode.FOOTER:
            return None
        try:
            footer = Footer.read(ReadDataStream(io.BytesIO(tail[9:footer_size])))
        except Exception:  # noqa: BLE001 - a garbled footer is the same as none
            return None
        footer_start = self.size - len(MCAP_MAGIC) - footer_size
        if not 8 < footer.summary_start <= footer_start:
            return None
        stream.seek(footer.summary_start)
        data = stream.read(footer_start - footer.summary_start)
        summary: dict[str, Any] = {"schemas": {}, "channels": {}, "statistics": None}
        position = 0
        try:
            while position < len(data):
                opcode, length = struct.unpack_from("<BQ", data, position)
                body = data[position + 9 : position + 9 + length]
                if len(body) != length:
                    return None
                records = ReadDataStream(io.BytesIO(body))
                if opcode == Opcode.SCHEMA:
                    schema = Schema.read(records)
                    summary["schemas"][schema.id] = schema
                elif opcode == Opcode.CHANNEL:
                    channel = Channel.read(records)
                    summary["channels"][channel.id] = channel
                elif opcode == Opcode.STATISTICS:
                    summary["statistics"] = Statistics.read(records)
                position += 9 + length
        except Exception:  # noqa: BLE001 - an unreadable summary is the same as none
            return None
        return summary

    def _statistics(self) -> Statistics | None:
        if self._summary is None:
            return None
        return self._summary["statistics"]

    def _overview(self) -> tuple[dict[int, Channel], dict[int, Schema], dict[int, int]]:
        statistics = self._statistics()
        # Some writers leave the channels out of the summary; then only a scan knows them.
        if statistics is not None and self._summary is not None and self._summary["channels"]:
            return (
                self._summary["channels"],
                self._summary["schemas"],
                dict(statistics.channel_message_counts),
            )
        scan = self._scanned()
        return scan.channels, scan.schemas, scan.counts

    def _scanned(self) -> _Scan:
        if self._scan is None:
            channels: dict[int, Channel] = {}
            schemas: dict[int, Schema] = {}
            counts: dict[int, int] = {}
            first: dict[int, int] = {}
            last: dict[int, int] = {}
            records = self._records(channels, schemas)
            for channel, _, message in records:
                counts[channel.id] = counts.get(channel.id, 0) + 1
                first[channel.id] = min(first.get(channel.id, message.log_time), message.log_time)
                last[channel.id] = max(last.get(channel.id, message.log_time), message.log_time)
            for channel_id in channels:
                counts.setdefault(channel_id, 0)
            self._scan = _Scan(channels, schemas, counts, first, last, self.damage)
        return self._scan

    def _records(
        self,
        channels: dict[int, Channel] | None = None,
        schemas: dict[int, Schema] | None = None,
    ) -> Iterator[tuple[Channel, dict[int, Schema], Message]]:
        """One pass over the data section; sets :attr:`damage` where the file stops making sense.

        Messages of a chunk come out only once the whole chunk has been read and checked.
        """
        channels = {} if channels is None else channels
        schemas = {} if schemas is None else schemas
        complete_messages = 0
        self.damage = None

        def damaged(kind: str, offset: int, reason: str) -> BagError:
            if complete_messages:
                advice = f"re-record or use the {complete_messages} messages"
            else:
                advice = "re-record it; no message before that point is complete"
            return BagError(
                f"{self._name}: {reason} after {complete_messages} complete messages; {advice}",
                path=self._name,
                kind=kind,
                offset=offset,
                messages_read=complete_messages,
            )

        with open(self.path, "rb") as stream:
            offset = len(MCAP_MAGIC)
            stream.seek(offset)
            while True:
                head = stream.read(9)
                if len(head) < 9:
                    self.damage = damaged(
                        "truncated", offset, f"truncated at byte {offset} of {self.size}"
                    )
                    return
                opcode, length = struct.unpack("<BQ", head)
                if offset + 9 + length > self.size:
                    self.damage = damaged(
                        "truncated",
                        offset,
                        f"truncated at byte {offset} of {self.size} (a record of {length} bytes "
                        "starts there)",
                    )
                    return
                body = stream.read(length)
                try:
                    found = _parse_record(opcode, body, channels, schemas)
                except Exception as error:  # noqa: BLE001 - any failure is damage at offset
                    self.damage = damaged(
                        "corrupt", offset, f"corrupt at byte {offset} ({_reason(opcode, error)})"
                    )
                    return
                if found is None:
                    return
                for message in found:
                    channel = channels.get(message.channel_id)
                    if channel is None:
                        self.damage = damaged(
                            "corrupt",
                            offset,
                            f"corrupt at byte {offset} (message on undeclared channel "
                            f"{message.channel_id})",
                        )
                        return
                    complete_messages += 1
                    yield channel, schemas, message
                offset += 9 + length


def _parse_record(
    opcode: int, body: bytes, channels: dict[int, Channel], schemas: dict[int, Schema]
) -> list[Message] | None:
    """The messages of one top-level record (registering schemas and channels on the way).

    None at the end of the data section: the summary after it only repeats what came before.
    """
    if opcode in (Opcode.DATA_END, Opcode.FOOTER):
        return None
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.SCHEMA:
        schema = Schema.read(stream)
        schemas[schema.id] = schema
        return []
    if opcode == Opcode.CHANNEL:
        channel = Channel.read(stream)
        channels[channel.id] = channel
        return []
    if opcode == Opcode.MESSAGE:
        return [Message.read(stream, len(body))]
    if opcode == Opcode.CHUNK:
        chunk = Chunk.read(stream)
        if chunk.compression not in ("", "zstd", "lz4"):
            raise ValueError(f"unsupported chunk compression {chunk.compression!r}")
        messages = []
        for record in breakup_chunk(chunk, validate_crc=True):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                messages.append(record)
        return messages
    # Message indexes, attachments, metadata and unknown records carry no messages.
    return []


def _reason(opcode: int, error: Exception) -> str:
    try:
        record = Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        record = f"record with opcode {opcode:#x}"
    detail = str(error) or type(error).__name__
    if isinstance(error, zlib.error | struct.error):
        detail = f"{type(error).__name__}: {detail}"
    return f"bad {record}: {detail}"


def _topic_infos(
    channels: dict[int, Channel], schemas: dict[int, Schema], counts: dict[int, int]
) -> list[TopicInfo]:
    return [
        TopicInfo(
            name=channel.topic,
            type_name=_schema_name(schemas, channel),
            message_count=counts.get(channel_id, 0),
            qos_profiles=qos_profiles_from_yaml(channel.metadata.get("offered_qos_profiles", "")),
        )
        for channel_id, channel in sorted(channels.items())
    ]


def _schema_name(schemas: dict[int, Schema], channel: Channel) -> str:
    schema = schemas.get(channel.schema_id)
    return schema.name if schema is not None else ""


# ---------------------------------------------------------------- bag info


def _size_text(size: int) -> str:
    value = float(size)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if value < 1024 or unit == "GiB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    raise AssertionError("unreachable")


def _time_text(nanoseconds: int) -> str:
    moment = datetime.fromtimestamp(nanoseconds / _NS_PER_S, tz=UTC)
    return f"{moment:%Y-%m-%d %H:%M:%S}.{nanoseconds % _NS_PER_S // 1_000_000:03d} UTC " + (
        f"({nanoseconds // _NS_PER_S}.{nanoseconds % _NS_PER_S:09d})"
    )


def _qos_text(profiles: Sequence[OfferedQoS]) -> str:
    if not profiles:
        return "qos -"
    kinds = sorted({f"{profile.reliability}/{profile.durability}" for profile in profiles})
    return "qos " + ",".join(kinds)


def describe_bag(path: str | os.PathLike[str]) -> str:
    """What ``epipose bag info`` prints; BagError for a file that is damaged anywhere.

    Reads the whole file once (every chunk is decompressed and its CRC checked), so that a bag
    that looks complete but is corrupt inside is reported, and per-topic rates are exact.
    """
    reader = BagReader(path)
    scan = reader._scanned()
    if scan.damage is not None:
        raise scan.damage
    start = min(scan.first_ns.values(), default=0)
    end = max(scan.last_ns.values(), default=0)
    count = sum(scan.counts.values())
    duration_s = (end - start) / _NS_PER_S
    lines = [
        f"path:      {path}",
        f"size:      {_size_text(reader.size)}",
        f"storage:   mcap, profile {reader.profile or '-'}, written by {reader.library or '-'}"
        + ("" if reader.complete else " (no summary section)"),
        f"duration:  {duration_s:.3f} s",
        f"start:     {_time_text(start) if count else '-'}",
        f"end:       {_time_text(end) if count else '-'}",
        f"messages:  {count}",
        f"topics:    {len(scan.channels)}",
    ]
    topics = _topic_infos(scan.channels, scan.schemas, scan.counts)
    width_name = max((len(topic.name) for topic in topics), default=0)
    width_type = max((len(topic.type_name) for topic in topics), default=0)
    for channel_id, topic in zip(sorted(scan.channels), topics):
        n = topic.message_count
        span = (scan.last_ns.get(channel_id, 0) - scan.first_ns.get(channel_id, 0)) / _NS_PER_S
        rate = f"{(n - 1) / span:8.2f} Hz" if n > 1 and span > 0 else "       - Hz"
        lines.append(
            f"  {topic.name:<{width_name}}  {topic.type_name:<{width_type}}  "
            f"{n:>7} msgs  {rate}  {_qos_text(topic.qos_profiles)}"
        )
    return "\n".join(lines)
