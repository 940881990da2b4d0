"""A ROS context of its own per test, spun by one executor in a thread of its own."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import rclpy
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.node import Node


class RosHarness:
    """Nodes added here are spun until :meth:`close`; every DDS wait has a timeout."""

    def __init__(self, single_threaded: bool = True):
        self.context = Context()
        rclpy.init(context=self.context)
        # One thread by default: it keeps up with many topics where rclpy's multi-threaded
        # executor does not (epipose live measured it, and it left 7 of 70 pose2d of
        # test_nodes unread for 15 s in one run of five). It needs callbacks that never wait
        # on one another; single_threaded=False gives four threads for those.
        self.executor = (
            SingleThreadedExecutor(context=self.context)
            if single_threaded
            else MultiThreadedExecutor(num_threads=4, context=self.context)
        )
        self.nodes: list[Node] = []
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def add(self, node: Node) -> Node:
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def remove(self, node: Node) -> None:
        """Stop spinning ``node`` and destroy it, before the harness closes."""
        self.executor.remove_node(node)
        self.nodes.remove(node)
        node.destroy_node()

    def node(self, name: str) -> Node:
        return self.add(Node(name, context=self.context))

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=5)
        self._thread.join(5)
        for node in reversed(self.nodes):
            node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def wait_for(condition: Callable[[], bool], timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def tiny_bag_params(folder: Path) -> Path:
    """``folder``/params.yaml for the four nodes on bags/tiny.mcap (cam0-cam2): the
    ground-truth detector with 1 px of noise, calibration from 40 frames, a 30-step trainer on
    cam0 and cam1 storing under ``folder``, the inference node serving its checkpoint."""
    path = folder / "params.yaml"
    path.write_text(
        f"""
detector:
  ros__parameters:
    backend: ground_truth
    image_transport: compressed
    noise_px: 1.0
calibration:
  ros__parameters:
    min_frames: 40
trainer:
  ros__parameters:
    cameras: [cam0, cam1]
    image_transport: compressed
    min_samples: 16
    max_steps: 30
    dataset_dir: {folder / "dataset"}
    run_dir: {folder / "run"}
inference:
  ros__parameters:
    image_transport: compressed
    checkpoint: {folder / "run" / "last.pt"}
    reload_period_s: 0.5
"""
    )
    return path
