"""``epipose live``: the epipose nodes on a live rig's topics, each in a process of its own.

What the launch file starts, without launch: the detector, calibration, trainer and inference
nodes (or any subset), each as ``python -m epipose_ros.nodes.start <name>`` (what ``ros2 run
epipose_ros <name>_node`` runs) with the parameters of a ROS params file. ``--cameras`` and
``--inference-camera`` only fill in the ``cameras`` and ``camera`` parameters the rig decides,
in a second params file that follows the user's; everything else is the user's file's. One
process a node, so that the detector, the calibration and the trainer each have a core: in one
process they shared one (issue 22: 272 labels of 1,600 where separate processes gave 1,349).

Ctrl-C and SIGTERM go to every node; each writes what it holds (the trainer its checkpoint) and
exits; the command exits 0 once all have. An inference node whose checkpoint the trainer beside it
has not written yet starts once the file exists (it needs a model to know what to subscribe to).
A node that exits on its own is reported with its status; the others go on.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from ..nodes.start import NODE_MODULES
from ..stop_signals import stop_on_signals

__all__ = ["NODES", "NodeProcesses", "add_live_command", "run_live"]

# How long the nodes have to end after Ctrl-C: the trainer finishes its step and writes its
# checkpoint; launch gives 5 s before SIGTERM, this kills only what is stuck.
STOP_TIMEOUT_S = 30.0

# The nodes, each started as its ``<name>_node`` executable starts it (nodes/start.py).
NODES = tuple(NODE_MODULES)


# The settings class each node declares its parameters from (the rig's part of them).
SETTINGS = {
    "detector": "epipose_core.detectors.settings:DetectorNodeSettings",
    "calibration": "epipose_core.people.settings:RigSettings",
    "trainer": "epipose_core.training.settings:TrainerSettings",
    "inference": "epipose_core.models.settings:InferenceSettings",
}


def _load(where: str) -> Any:
    """``module:attribute``, imported when first needed (torch, for some)."""
    module, _, attribute = where.partition(":")
    return getattr(__import__(module, fromlist=[attribute]), attribute)


def _rig_parameters(
    name: str, cameras: Sequence[str], inference_camera: str, params_file: str | None
) -> dict[str, Any]:
    """The parameters the rig sets; the params file (or each node's default) sets the rest.
    Each is checked against the node's settings class. A live rig's skeletons are smoothed
    over time unless the params file says otherwise."""
    from ..parameters import overrides, params_file_value

    settings = _load(SETTINGS[name])
    if name == "inference":
        # smoothed unless the params file decides (its value, not a copy of it, then stands)
        said = params_file_value(params_file, "inference", "smoothing") is not None
        values: dict[str, Any] = {"camera": inference_camera}
        values.update({} if said else {"smoothing": True})
    else:
        values = {"cameras": list(cameras)}
    overrides(settings, **values)  # a misspelt name fails here, not silently in the node
    return values


def _awaited_checkpoint(nodes: Sequence[str], params_file: str | None) -> Path | None:
    """The inference node's checkpoint when the trainer runs beside it and has not written it
    yet (the inference node needs a model to start), else None."""
    if "inference" not in nodes or "trainer" not in nodes:
        return None
    from ..parameters import params_file_value

    checkpoint = params_file_value(params_file, "inference", "checkpoint")
    if not checkpoint or Path(checkpoint).exists():
        return None
    return Path(checkpoint)


def _end_with_parent() -> None:
    """In the child, before it runs: SIGTERM when the ``epipose live`` process dies, so that a
    killed supervisor (SIGKILL, a crash) leaves no node behind (Linux's PR_SET_PDEATHSIG)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1


class NodeProcesses:
    """The nodes' processes: started, watched, and stopped with one signal each.

    Args:
        params_files: the ROS params files every node gets, in order (later ones win).
        ros_arguments: more ROS arguments for every node, as after ``--ros-args``.
    """

    def __init__(self, params_files: Sequence[Path | str], ros_arguments: Sequence[str]):
        self._arguments = [
            *(part for path in params_files for part in ("--params-file", str(path))),
            *ros_arguments,
        ]
        self.running: dict[str, subprocess.Popen] = {}
        self.statuses: dict[str, int] = {}

    def start(self, name: str) -> None:
        """Start node ``name`` (one of :data:`NODES`) in a process of its own."""
        self.running[name] = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "epipose_ros.nodes.start",
                name,
                "--ros-args",
                *self._arguments,
            ],
            # the terminal's Ctrl-C reaches this process only, which passes it on once
            start_new_session=True,
            preexec_fn=_end_with_parent,
        )

    def reap(self) -> list[tuple[str, int]]:
        """The nodes that exited since the last call, with their exit status."""
        ended = [(name, p.returncode) for name, p in self.running.items() if p.poll() is not None]
        for name, status in ended:
            del self.running[name]
            self.statuses[name] = status
        return ended

    def stop(self, signal_number: int, timeout_s: float) -> list[str]:
        """Send ``signal_number`` to every node, wait ``timeout_s`` for all of them to exit and
        kill those still running; the names of the killed ones."""
        for process in self.running.values():
            with contextlib.suppress(ProcessLookupError):
                process.send_signal(signal_number)
        deadline = time.monotonic() + timeout_s
        while self.running and time.monotonic() < deadline:
            self.reap()
            time.sleep(0.05)
        killed = list(self.running)
        for process in self.running.values():
            process.kill()
            process.wait()
        self.running.clear()
        return killed


def run_live(
    nodes: Sequence[str],
    cameras: Sequence[str],
    inference_camera: str | None = None,
    params_file: str | None = None,
    ros_arguments: Sequence[str] = (),
    stop_timeout_s: float = STOP_TIMEOUT_S,
) -> int:
    """Run ``nodes`` until Ctrl-C or SIGTERM; the exit status (0 after a clean shutdown).

    Args:
        nodes: names of :data:`NODES`, each started once.
        cameras: the rig's camera names (topic namespaces), camera 0 first.
        inference_camera: the camera the inference node serves (default: the last).
        params_file: a ROS params YAML, given to each node as ``--ros-args --params-file``.
        ros_arguments: more ROS arguments, as after ``--ros-args`` (remaps, ``-p n:=v``).
        stop_timeout_s: how long the nodes have to exit after the signal before they are killed.
    """
    unknown = [name for name in nodes if name not in NODES]
    if unknown or not nodes:
        raise ValueError(f"unknown node(s) {unknown}; choose from {list(NODES)}")
    if not cameras:
        raise ValueError("--cameras is empty: name the rig's cameras, e.g. cam0 cam1 cam2")
    inference_camera = inference_camera or cameras[-1]
    if inference_camera not in cameras:
        raise ValueError(f"--inference-camera {inference_camera} is not one of {list(cameras)}")
    if params_file and not Path(params_file).is_file():
        raise ValueError(f"--params-file {params_file}: no such file")
    names = list(dict.fromkeys(nodes))
    rig = {
        name: {"ros__parameters": _rig_parameters(name, cameras, inference_camera, params_file)}
        for name in names
    }
    checkpoint = _awaited_checkpoint(names, params_file)
    with stop_on_signals() as stop, tempfile.TemporaryDirectory(prefix="epipose_live_") as folder:
        rig_file = Path(folder) / "rig.yaml"
        rig_file.write_text(yaml.safe_dump(rig))
        processes = NodeProcesses(
            [*([params_file] if params_file else []), rig_file], ros_arguments
        )
        try:
            for name in names:
                if name != "inference" or checkpoint is None:
                    processes.start(name)
            _say(f"{', '.join(names)} on {', '.join(cameras)}, one process each")
            if checkpoint is not None:
                _say(f"inference: starts once {checkpoint} exists (the trainer writes it)")
            while not stop.is_set() and (processes.running or checkpoint is not None):
                for name, status in processes.reap():
                    _say(f"{name} node exited with status {status}; the others go on")
                if checkpoint is not None and checkpoint.exists():
                    processes.start("inference")
                    checkpoint = None
                time.sleep(0.1)
        finally:
            killed = processes.stop(stop.signal_number or signal.SIGINT, stop_timeout_s)
    if killed:
        _say(f"killed {', '.join(killed)}: not ended {stop_timeout_s:g} s after the signal")
    failed = [name for name, status in processes.statuses.items() if status != 0]
    return 1 if killed or failed else 0


def _say(text: str) -> None:
    print(f"epipose live: {text}", file=sys.stderr, flush=True)


def _live(arguments: argparse.Namespace) -> int:
    return run_live(
        arguments.nodes,
        arguments.cameras,
        arguments.inference_camera,
        arguments.params_file,
        arguments.ros_args or [],
    )


def add_live_command(commands) -> None:
    """Add ``live`` to the ``epipose`` subparsers ``commands``."""
    live = commands.add_parser(
        "live",
        help="run the nodes on live camera topics, one process each (Ctrl-C or SIGTERM ends it)",
        description="The detector, calibration, trainer and inference nodes (or --nodes), each "
        "in a process of its own, with the parameters of a ROS params file as under ros2 run.",
    )
    live.add_argument("--cameras", nargs="+", required=True, help="camera names, camera 0 first")
    live.add_argument(
        "--params-file", help="ROS params YAML for the nodes (e.g. config/epipose.yaml)"
    )
    live.add_argument(
        "--nodes", nargs="+", default=list(NODES), choices=list(NODES), help="default: all four"
    )
    live.add_argument("--inference-camera", help="the inference node's camera (default: the last)")
    live.add_argument(
        "--ros-args",
        nargs=argparse.REMAINDER,
        help="the rest goes to rclpy as --ros-args (remaps, -p name:=value, --log-level)",
    )
    live.set_defaults(handler=_live)
