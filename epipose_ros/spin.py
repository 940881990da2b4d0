"""Running one node as a process, with the Jazzy demos' shutdown pattern."""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

__all__ = ["spin_node"]

# After Ctrl-C or SIGTERM, rclpy's teardown of a node waits in the middleware. Once (one of six
# inference node runs of a bench) Fast DDS spun there at full CPU for good and the process never
# ended. The nodes' own cleanup comes first (a trainer waits up to 30 s for its last
# checkpoint); past this limit the process exits anyway.
SHUTDOWN_LIMIT_S = 60.0


def spin_node(
    make_node: Callable[[], Node],
    args: list[str] | None = None,
    shutdown_limit_s: float = SHUTDOWN_LIMIT_S,
) -> None:
    """Init rclpy with ``args``, spin the node until Ctrl-C or SIGTERM, then clean up, exiting
    the process if the clean-up takes more than ``shutdown_limit_s``."""
    rclpy.init(args=args)
    node = None
    try:
        node = make_node()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        _exit_if_still_here_after(shutdown_limit_s)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


def _exit_if_still_here_after(seconds: float) -> None:
    def stuck() -> None:
        print(
            f"shutdown took more than {seconds:g} s, stuck in the middleware's teardown: "
            "exiting without it",
            file=sys.stderr,
            flush=True,
        )
        sys.stdout.flush()
        os._exit(1)

    timer = threading.Timer(seconds, stuck)
    timer.daemon = True  # a clean shutdown ends the process with it still waiting
    timer.start()
