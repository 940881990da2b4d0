"""Ctrl-C and SIGTERM as a request to stop, noticed by the program's own loop.

rclpy's handler shuts the context down inside the signal, so what a node does on its way out
would run on a dead context; a process that supervises others must pass the signal on rather
than die of it. Within :func:`stop_on_signals` both signals only record that a stop was asked
for. No rclpy here: ``epipose live``'s supervisor imports this without starting ROS.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

__all__ = ["StopRequest", "stop_on_signals"]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopRequest:
    """Whether SIGINT or SIGTERM came, and which came first (None: neither yet)."""

    def __init__(self):
        self.signal_number: int | None = None

    def is_set(self) -> bool:
        """True once a stop was asked for."""
        return self.signal_number is not None

    def _asked(self, signal_number: int, frame: FrameType | None) -> None:
        if self.signal_number is None:
            self.signal_number = signal_number


@contextmanager
def stop_on_signals() -> Iterator[StopRequest]:
    """Within the block SIGINT and SIGTERM set the request it yields; the handlers before it are
    put back after it. Python runs the handler in the main thread between bytecodes, so a loop
    that waits must wake now and then to look."""
    request = StopRequest()
    previous = {number: signal.signal(number, request._asked) for number in STOP_SIGNALS}
    try:
        yield request
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
