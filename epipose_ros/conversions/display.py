"""Skeleton markers for RViz / Foxglove, and /diagnostics."""

from __future__ import annotations

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from epipose_core.skeleton import H36M_BONES, H36M_JOINTS

from .stamps import header, ns_to_stamp

_LEFT = ColorRGBA(r=0.2, g=0.5, b=1.0, a=1.0)
_RIGHT = ColorRGBA(r=1.0, g=0.35, b=0.2, a=1.0)
_CENTRE = ColorRGBA(r=0.9, g=0.9, b=0.9, a=1.0)


def _joint_colour(joint: int) -> ColorRGBA:
    name = H36M_JOINTS[joint]
    return _LEFT if name.startswith("left") else _RIGHT if name.startswith("right") else _CENTRE


def skeleton_markers(
    points3d: np.ndarray, message_header: Header, namespace: str, lifetime_s: float = 0.5
) -> MarkerArray:
    """RViz/Foxglove skeletons from (P, 17, 3) metres: one LINE_LIST of bones (left blue, right
    orange) and one SPHERE_LIST of joints per person; missing joints are left out."""
    markers = []
    lifetime = ns_to_stamp(int(lifetime_s * 1e9))
    for person, joints in enumerate(np.asarray(points3d, dtype=float)):
        valid = np.isfinite(joints).all(-1)
        bones = Marker(
            header=message_header,
            ns=namespace,
            id=2 * person,
            type=Marker.LINE_LIST,
            action=Marker.ADD,
        )
        bones.scale.x = 0.02
        bones.pose.orientation.w = 1.0
        bones.lifetime.sec, bones.lifetime.nanosec = lifetime.sec, lifetime.nanosec
        for parent, child in H36M_BONES:
            if valid[parent] and valid[child]:
                bones.points += [
                    Point(x=float(v[0]), y=float(v[1]), z=float(v[2]))
                    for v in (joints[parent], joints[child])
                ]
                bones.colors += [_joint_colour(child), _joint_colour(child)]
        spheres = Marker(
            header=message_header,
            ns=namespace,
            id=2 * person + 1,
            type=Marker.SPHERE_LIST,
            action=Marker.ADD,
        )
        spheres.scale.x = spheres.scale.y = spheres.scale.z = 0.05
        spheres.pose.orientation.w = 1.0
        spheres.lifetime = bones.lifetime
        for joint in np.flatnonzero(valid):
            x, y, z = (float(v) for v in joints[joint])
            spheres.points.append(Point(x=x, y=y, z=z))
            spheres.colors.append(_joint_colour(int(joint)))
        markers += [bones, spheres]
    return MarkerArray(markers=markers)


def diagnostic_array(
    stamp_ns: int, name: str, level: bytes, message: str, values: dict[str, object]
) -> DiagnosticArray:
    """A one-status DiagnosticArray; ``level`` is DiagnosticStatus.OK/WARN/ERROR/STALE."""
    status = DiagnosticStatus(
        level=level,
        name=name,
        message=message,
        hardware_id=name,
        values=[KeyValue(key=key, value=str(value)) for key, value in values.items()],
    )
    return DiagnosticArray(header=header(stamp_ns, ""), status=[status])


def diagnostic_values(message: DiagnosticArray) -> dict[str, dict[str, str]]:
    """{status name: {key: value}} of a DiagnosticArray (values as the strings sent)."""
    return {status.name: {kv.key: kv.value for kv in status.values} for status in message.status}
