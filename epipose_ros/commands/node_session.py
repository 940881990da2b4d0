"""The pipeline's plumbing over DDS: its nodes on one executor, a monitor node that listens to
them as a user's code would, the player's lockstep pace, and waiting with a deadline."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from functools import partial
from typing import TypeVar

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from .. import conversions
from ..topic_qos import LATCHED_QOS, RESULT_QOS

__all__ = ["Lockstep", "Monitor", "NodeSession", "PipelineError", "await_or_fail", "wait_until"]

_WAIT_S = 30.0
_AnyNode = TypeVar("_AnyNode", bound=Node)


class PipelineError(RuntimeError):
    """A node did not answer within its time: what was awaited, from which node."""


class Monitor(Node):
    """What the nodes say over ROS: message counts, the extrinsics and their /diagnostics."""

    def __init__(self, cameras: list[str], inference_camera: str | None, **node_options):
        super().__init__("epipose_pipeline_monitor", **node_options)
        self.counts: dict[str, int] = {}
        self.extrinsics: PoseArray | None = None
        self._statuses: dict[str, dict[str, str]] = {}
        self._lock = threading.Lock()
        topics = [f"/{camera}/{kind}" for camera in cameras for kind in ("pose2d", "pose3d_label")]
        if inference_camera:
            topics.append(f"/{inference_camera}/pose3d")
        for topic in topics:
            self.create_subscription(
                PointCloud2, topic, partial(self._on_result, topic), RESULT_QOS
            )
        self.create_subscription(
            PoseArray, "/epipose/extrinsics", self._on_extrinsics, LATCHED_QOS
        )
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 100)

    def _on_result(self, topic: str, message: PointCloud2) -> None:
        with self._lock:
            self.counts[topic] = self.counts.get(topic, 0) + 1

    def count(self, suffix: str) -> int:
        """Messages heard on every topic ending in ``suffix`` (e.g. '/pose2d')."""
        with self._lock:
            return sum(n for topic, n in self.counts.items() if topic.endswith(suffix))

    def _on_extrinsics(self, message: PoseArray) -> None:
        self.extrinsics = message

    def _on_diagnostics(self, message: DiagnosticArray) -> None:
        statuses = conversions.diagnostic_values(message)
        with self._lock:
            self._statuses.update(statuses)

    def status(self, name: str) -> dict[str, str]:
        """The last /diagnostics key-values of the status ``name`` ({} before the first)."""
        with self._lock:
            return dict(self._statuses.get(name, {}))

    def number(self, name: str, key: str) -> float:
        """A numeric value of status ``name`` (0 before the node has said it)."""
        return float(self.status(name).get(key, 0))

    def call(self, service: str, timeout_s: float = 10.0) -> Trigger.Response:
        """Call a std_srvs/Trigger service; PipelineError when it does not answer."""
        client = self.create_client(Trigger, service)
        try:
            if not client.wait_for_service(timeout_sec=timeout_s):
                raise PipelineError(f"{service} is not available after {timeout_s:.0f} s")
            future = client.call_async(Trigger.Request())
            if not wait_until(future.done, timeout_s) or future.result() is None:
                raise PipelineError(f"{service} did not answer within {timeout_s:.0f} s")
            return future.result()
        finally:
            self.destroy_client(client)

    def set_parameter(self, node: str, name: str, value) -> None:
        """Set a parameter of ``node`` through its parameter services, as `ros2 param set`."""
        client = AsyncParameterClient(self, node)
        if not client.wait_for_services(timeout_sec=10):
            raise PipelineError(f"the parameter services of {node} are not available")
        future = client.set_parameters([Parameter(name, value=value)])
        if not wait_until(future.done, 10) or future.result() is None:
            raise PipelineError(f"{node} did not answer setting {name}")
        (result,) = future.result().results
        if not result.successful:
            raise PipelineError(f"{node} refused {name} = {value!r}: {result.reason}")


class Lockstep:
    """A player's pace: before each image, wait until the node it feeds has answered all but
    ``window`` of the images sent so far (10 s at most), so an offline replay loses no frame
    however slow the node is."""

    def __init__(self, images, answered, window: int, who: str, logger, progress):
        self.images, self.answered, self.window = set(images), answered, window
        self.who, self.logger, self.progress = who, logger, progress
        self.sent = 0

    def __call__(self, log_time_ns: int, topic: str) -> None:
        """The player's pace, called before each message: an image waits for the node (see
        the class), then counts as sent."""
        if topic not in self.images:
            return
        if not wait_until(lambda: self.answered() >= self.sent - self.window, timeout_s=10):
            self.logger.warning(f"the {self.who} did not answer for 10 s; going on")
        self.sent += 1
        self.progress.update(1)


def wait_until(
    condition: Callable[[], bool], timeout_s: float = _WAIT_S, period_s: float = 0.05
) -> bool:
    """Poll ``condition`` every ``period_s`` until it holds (True) or ``timeout_s`` passed
    (False)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(period_s)
    return True


def await_or_fail(condition: Callable[[], bool], what: str, timeout_s: float = _WAIT_S) -> None:
    """Wait for ``condition``; PipelineError naming ``what`` did not happen in time."""
    if not wait_until(condition, timeout_s):
        raise PipelineError(f"timed out after {timeout_s:.0f} s waiting for {what}")


class NodeSession:
    """The nodes of one run on one executor spinning in a thread; :meth:`close` ends them."""

    def __init__(self, context: Context):
        self.context = context
        self.executor = SingleThreadedExecutor(context=context)
        self.nodes: list[Node] = []
        self._spinner: threading.Thread | None = None

    def add(self, node: _AnyNode) -> _AnyNode:
        """Spin ``node`` with the others (the executor's thread starts with the first one);
        returns it."""
        self.nodes.append(node)
        self.executor.add_node(node)
        if self._spinner is None:
            self._spinner = threading.Thread(target=self.executor.spin, daemon=True)
            self._spinner.start()
        return node

    def remove(self, node: Node) -> None:
        """Take a node off the executor and destroy it (it has done its part)."""
        self.executor.remove_node(node)
        self.nodes.remove(node)
        node.destroy_node()

    def close(self) -> None:
        """Stop the executor and destroy the nodes, the last added first."""
        self.executor.shutdown(timeout_sec=5)
        for node in reversed(self.nodes):
            node.destroy_node()  # the recorder's closes OUT: nothing received is lost
        rclpy.try_shutdown(context=self.context)
