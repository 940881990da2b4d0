"""``epipose bag info``: what a bag holds, after one full pass that checks every chunk."""

from __future__ import annotations

import os
from collections.abc import Sequence
from datetime import UTC, datetime

from .offered_qos import OfferedQoS
from .reader import BagReader, topic_infos
from .records import NS_PER_S


def _size_text(size: int) -> str:
    value = float(size)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if value < 1024 or unit == "GiB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    raise AssertionError("unreachable")


def _time_text(nanoseconds: int) -> str:
    moment = datetime.fromtimestamp(nanoseconds / NS_PER_S, tz=UTC)
    return f"{moment:%Y-%m-%d %H:%M:%S}.{nanoseconds % NS_PER_S // 1_000_000:03d} UTC " + (
        f"({nanoseconds // NS_PER_S}.{nanoseconds % NS_PER_S:09d})"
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
    duration_s = (end - start) / NS_PER_S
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
    topics = topic_infos(scan.channels, scan.schemas, scan.counts)
    width_name = max((len(topic.name) for topic in topics), default=0)
    width_type = max((len(topic.type_name) for topic in topics), default=0)
    for channel_id, topic in zip(sorted(scan.channels), topics):
        n = topic.message_count
        span = (scan.last_ns.get(channel_id, 0) - scan.first_ns.get(channel_id, 0)) / NS_PER_S
        rate = f"{(n - 1) / span:8.2f} Hz" if n > 1 and span > 0 else "       - Hz"
        lines.append(
            f"  {topic.name:<{width_name}}  {topic.type_name:<{width_type}}  "
            f"{n:>7} msgs  {rate}  {_qos_text(topic.qos_profiles)}"
        )
    return "\n".join(lines)
