"""A node's one status on /diagnostics, published from a dict of values."""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.node import Node
from rclpy.publisher import Publisher

from . import conversions

__all__ = ["publish_status"]


def publish_status(
    node: Node,
    publisher: Publisher,
    name: str,
    message: str,
    values: dict[str, object],
    *,
    warn: bool,
) -> None:
    """Publish the status ``name`` with ``message`` and ``values`` (sent as strings) on
    ``publisher``, stamped by ``node``'s clock: level WARN when ``warn``, else OK."""
    level = DiagnosticStatus.WARN if warn else DiagnosticStatus.OK
    stamp_ns = node.get_clock().now().nanoseconds
    publisher.publish(conversions.diagnostic_array(stamp_ns, name, level, message, values))
