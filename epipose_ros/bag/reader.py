"""Reading a bag, complete or cut off, in one sequential pass that needs no summary."""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Header, Message, Schema, Statistics
from mcap.stream_reader import breakup_chunk
from rclpy.serialization import deserialize_message

from .offered_qos import qos_profiles_from_yaml
from .records import MCAP_MAGIC, BagError, BagMessage, TopicInfo
from .schemas import message_class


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
        """The MCAP header's profile ('ros2' for a rosbag2 bag)."""
        return self.header.profile

    @property
    def library(self) -> str:
        """The MCAP header's library: what wrote the file."""
        return self.header.library

    def topics(self) -> list[TopicInfo]:
        """The topics in channel order, with their message counts and recorded QoS."""
        return topic_infos(*self._overview())

    @property
    def message_count(self) -> int:
        """Messages in the bag, over all topics."""
        return sum(self._overview()[2].values())

    @property
    def start_ns(self) -> int:
        """Log time of the earliest message (0 for a bag without messages)."""
        return self._message_time(latest=False)

    @property
    def end_ns(self) -> int:
        """Log time of the latest message (0 for a bag without messages)."""
        return self._message_time(latest=True)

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

    def _message_time(self, *, latest: bool) -> int:
        """The earliest or ``latest`` message's log time (0 without messages): the summary's
        statistics where the file has them, else a scan of the file."""
        statistics = self._statistics()
        if statistics is not None:
            if not statistics.message_count:
                return 0
            return statistics.message_end_time if latest else statistics.message_start_time
        scan = self._scanned()
        if latest:
            return max(scan.last_ns.values(), default=0)
        return min(scan.first_ns.values(), default=0)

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


def topic_infos(
    channels: dict[int, Channel], schemas: dict[int, Schema], counts: dict[int, int]
) -> list[TopicInfo]:
    """One TopicInfo per channel, in channel id order, from the records by id and the message
    counts per channel id."""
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
