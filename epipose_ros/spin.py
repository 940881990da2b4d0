"""Running one node as a process, with the Jazzy demos' shutdown pattern."""

from __future__ import annotations

from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

__all__ = ["spin_node"]


def spin_node(make_node: Callable[[], Node], args: list[str] | None = None) -> None:
    """Init rclpy with ``args``, spin the node until Ctrl-C or SIGTERM, then clean up."""
    rclpy.init(args=args)
    node = None
    try:
        node = make_node()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
