"""The nodes' executables: Ctrl-C while a node is still importing ends it quietly.

A node's module imports torch, OpenCV or mediapipe before ``spin_node`` takes the signals
over; a SIGINT in those seconds raised KeyboardInterrupt out of an import, a traceback, and
``ros2 launch`` reported the process as died with exit code -2 (seen under launch with the
inference node respawning while the trainer had not written its model). Here the signals end
the process with status 0 until the node's own handling starts: nothing has been made yet that
could be lost.

    python -m epipose_ros.nodes.start inference --ros-args -p camera:=cam3
"""

from __future__ import annotations

import importlib
import os
import signal
import sys
from types import FrameType

__all__ = ["NODE_MODULES", "calibration", "detector", "inference", "trainer"]

# Each node and the module it runs from (its executable is ``<name>_node``).
NODE_MODULES = {
    "detector": "epipose_ros.nodes.detector",
    "calibration": "epipose_ros.nodes.calibration",
    "trainer": "epipose_ros.nodes.trainer",
    "inference": "epipose_ros.nodes.inference",
}


def _ended_while_starting(signal_number: int, frame: FrameType | None) -> None:
    os._exit(0)


def _start(name: str) -> None:
    """Import node ``name``'s module with the signals ending the process, then run its main,
    whose ``spin_node`` replaces these handlers with the node's own before it makes the node."""
    for number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(number, _ended_while_starting)
    importlib.import_module(NODE_MODULES[name]).main()


def detector() -> None:
    """``ros2 run epipose_ros detector_node``."""
    _start("detector")


def calibration() -> None:
    """``ros2 run epipose_ros calibration_node``."""
    _start("calibration")


def trainer() -> None:
    """``ros2 run epipose_ros trainer_node``."""
    _start("trainer")


def inference() -> None:
    """``ros2 run epipose_ros inference_node``."""
    _start("inference")


if __name__ == "__main__":
    if len(sys.argv) < 2 or sys.argv[1] not in NODE_MODULES:
        raise SystemExit(
            f"usage: python -m epipose_ros.nodes.start {{{','.join(NODE_MODULES)}}} ..."
        )
    name = sys.argv.pop(1)
    _start(name)
