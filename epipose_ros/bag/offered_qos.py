"""Offered QoS profiles as rosbag2 Jazzy stores them in a channel's metadata (YAML, version 9)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import yaml
from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

from .records import NS_PER_S

_INFINITE_NS = Duration(nanoseconds=2**63 - 1).nanoseconds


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
        """The offer a publisher with ``profile`` makes."""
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
    return f"sec: {nanoseconds // NS_PER_S}\n    nsec: {nanoseconds % NS_PER_S}"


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
    nanoseconds = int(value.get("sec", 0)) * NS_PER_S + int(value.get("nsec", 0))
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


def offered_profiles(
    qos: QoSProfile | OfferedQoS | Iterable[QoSProfile | OfferedQoS] | None,
) -> tuple[OfferedQoS, ...]:
    """The offers to record for a topic: one per profile given, or a plain depth-10 publisher's
    for None."""
    if qos is None:
        # What a plain rclpy publisher with depth 10 offers, stated rather than left empty.
        return (OfferedQoS(),)
    if isinstance(qos, OfferedQoS | QoSProfile):
        qos = [qos]
    return tuple(
        item if isinstance(item, OfferedQoS) else OfferedQoS.from_qos_profile(item) for item in qos
    )
