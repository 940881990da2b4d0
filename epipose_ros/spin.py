"""Running one node as a process, with the Jazzy demos' shutdown pattern."""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import NoReturn

import rclpy
from rclpy.context import Context
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from .stop_signals import StopRequest, stop_on_signals

__all__ = ["end_process", "ended_by_shutdown", "spin_node"]

# After Ctrl-C or SIGTERM, rclpy's teardown of a node waits in the middleware. Once (one of six
# inference node runs of a bench) Fast DDS spun there at full CPU for good and the process never
# ended. The nodes' own cleanup comes first (a trainer waits up to 30 s for its last
# checkpoint); past this limit the process exits anyway.
SHUTDOWN_LIMIT_S = 60.0
# The longest the process waits in one executor wait before it looks at the stop request and
# the context again (Python runs a signal handler only once the wait has returned).
_WAKE_S = 0.2


def spin_node(
    make_node: Callable[[], Node],
    args: list[str] | None = None,
    shutdown_limit_s: float = SHUTDOWN_LIMIT_S,
) -> None:
    """Init rclpy with ``args``, spin the node until Ctrl-C or SIGTERM, clean up and end the
    process (:func:`end_process`), exiting anyway if the clean-up takes more than
    ``shutdown_limit_s``. A node that cannot start with its parameters (a range, a choice, a
    missing file) says why in one line and the process exits with status 1, without a
    traceback (launch's respawn then retries it).

    The signals are this function's, not rclpy's: rclpy's handler shuts the context down inside
    the signal, and the node's own clean-up then ran on a dead context (under ros2 launch: the
    calibration's worker raised "publisher's context is invalid" on its next label, the
    trainer's last log line failed to reach /rosout). Here the spin stops, the node is destroyed
    with the context still up, and only then does rclpy shut down."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    status = 0
    with stop_on_signals() as stop:
        try:
            with ended_by_shutdown():
                try:
                    node = make_node()
                except (ValueError, ParameterException) as error:
                    reason = str(error)
                    if not reason.startswith("cannot start"):
                        reason = f"cannot start: {reason}"
                    print(f"{_executable()}: {reason}", file=sys.stderr, flush=True)
                    status = 1
                if node is not None:
                    _spin_until(node, stop)
        finally:
            _exit_if_still_here_after(shutdown_limit_s)
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()
    # also for a node that could not start: launch's respawn may SIGINT it while Python's
    # finalisation runs, whose default handler then kills it ("process has died", -2)
    end_process(status)


def end_process(status: int) -> NoReturn:
    """Exit now with ``status``, once the nodes are destroyed and rclpy is shut down, without
    Python's finalisation.

    Why: that finalisation is where a node's exit time went (gdb on an inference node after
    SIGINT, 2026-12-21): the garbage collection of every module (torch's) and then Fast DDS's
    ``DomainParticipantFactory`` destructor, which sleeps, took 1.4-1.7 s on an idle machine and
    2.6-3.8 s with both cores busy (bench/bench_shutdown.py); ``ros2 launch`` escalates to
    SIGTERM at 5 s.
    Everything that matters is written by then: the nodes closed their files in
    ``destroy_node`` and rclpy's shutdown flushed the ROS log; Python's streams are flushed here.
    """
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):  # a closed or broken pipe must not block the exit
            stream.flush()
    os._exit(status)


def _executable() -> str:
    return os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "epipose node"


def _spin_until(node: Node, stop: StopRequest) -> None:
    """``rclpy.spin``, but waking at least every ``_WAKE_S`` to look at ``stop`` and the context.

    tests/test_nodes.py's stuck-teardown test hung past 20 s after SIGTERM in 2 of about 40
    runs (2026-12-20) with an unbounded wait, so the wait is bounded either way."""
    executor = rclpy.get_global_executor()
    executor.add_node(node)
    try:
        while not stop.is_set() and executor.context.ok():
            executor.spin_once(timeout_sec=_WAKE_S)
    finally:
        executor.remove_node(node)


@contextmanager
def ended_by_shutdown(context: Context | None = None) -> Iterator[None]:
    """Let Ctrl-C or SIGTERM end the block quietly, however the executor learns of it.

    rclpy's executor checks the context, then builds its wait set on it: a signal that shuts
    the context down between the two makes the wait set raise RCLError ("the given context is
    not valid") instead of ExternalShutdownException (``epipose live`` once exited 2 with it on
    SIGTERM). That error is the same shutdown; with the context still up it is re-raised.
    """
    try:
        yield
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except rclpy_implementation.RCLError:
        if rclpy.ok(context=context):
            raise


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
