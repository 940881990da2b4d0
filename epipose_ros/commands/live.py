"""``epipose live``: the epipose nodes composed in one process on a live rig's topics.

What a launch file would start, without one: the detector, calibration, trainer and inference
nodes (or any subset) on one executor, with their parameters from a ROS params
file exactly as ``ros2 run ... --ros-args --params-file`` gives them. ``--cameras`` and
``--inference-camera`` only fill in the ``cameras`` and ``camera`` parameters the rig decides;
everything else is the file's. Ctrl-C and SIGTERM end it cleanly: rclpy's signal handler stops
the executor, every node is destroyed (the trainer writes its checkpoint, workers join) and the
process exits 0. An inference node whose checkpoint the trainer beside it has not written yet
starts once the file exists (it needs a model to know what to subscribe to).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["NODES", "add_live_command", "run_live"]

# Each node's module is imported only when it runs: the trainer and inference nodes need torch.
NODES: dict[str, str] = {
    "detector": "epipose_ros.nodes.detector:DetectorNode",
    "calibration": "epipose_ros.nodes.calibration:CalibrationNode",
    "trainer": "epipose_ros.nodes.trainer:TrainerNode",
    "inference": "epipose_ros.nodes.inference:InferenceNode",
}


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


def _node_class(name: str) -> Callable[..., Any]:
    return _load(NODES[name])


def _overrides(
    name: str, cameras: Sequence[str], inference_camera: str, params_file: str | None
) -> list:
    """The parameters the rig sets; the params file (or each node's default) sets the rest.
    Each is checked against the node's settings class. A live rig's skeletons are smoothed
    over time unless the params file says otherwise."""
    from ..parameters import overrides, params_file_value

    settings = _load(SETTINGS[name])
    if name == "inference":
        # smoothed unless the params file decides (its value, not a copy of it, then stands)
        said = params_file_value(params_file, "inference", "smoothing") is not None
        smoothing = {} if said else {"smoothing": True}
        return overrides(settings, camera=inference_camera, **smoothing)
    return overrides(settings, cameras=list(cameras))


def _awaited_checkpoint(nodes: Sequence[str], params_file: str | None) -> Path | None:
    """The inference node's checkpoint when the trainer runs beside it and has not written it
    yet (the inference node needs a model to start), else None."""
    if "inference" not in nodes or "trainer" not in nodes:
        return None
    from ..parameters import params_file_value  # rclpy: only once the nodes run

    checkpoint = params_file_value(params_file, "inference", "checkpoint")
    if not checkpoint or Path(checkpoint).exists():
        return None
    return Path(checkpoint)


def run_live(
    nodes: Sequence[str],
    cameras: Sequence[str],
    inference_camera: str | None = None,
    params_file: str | None = None,
    ros_arguments: Sequence[str] = (),
) -> int:
    """Spin ``nodes`` until Ctrl-C or SIGTERM; the exit status (0 after a clean shutdown).

    Args:
        nodes: names of :data:`NODES`, each started once.
        cameras: the rig's camera names (topic namespaces), camera 0 first.
        inference_camera: the camera the inference node serves (default: the last).
        params_file: a ROS params YAML, given to rclpy as ``--ros-args --params-file``.
        ros_arguments: more ROS arguments, as after ``--ros-args`` (remaps, ``-p n:=v``).
    """
    unknown = [name for name in nodes if name not in NODES]
    if unknown or not nodes:
        raise ValueError(f"unknown node(s) {unknown}; choose from {list(NODES)}")
    if not cameras:
        raise ValueError("--cameras is empty: name the rig's cameras, e.g. cam0 cam1 cam2")
    inference_camera = inference_camera or cameras[-1]
    if inference_camera not in cameras:
        raise ValueError(f"--inference-camera {inference_camera} is not one of {list(cameras)}")
    import rclpy  # the CLI imports this module; rclpy only when the nodes run
    from rclpy.executors import SingleThreadedExecutor

    from ..spin import ended_by_shutdown

    arguments = [*(["--params-file", params_file] if params_file else []), *ros_arguments]
    rclpy.init(args=["epipose_live", *(["--ros-args", *arguments] if arguments else [])])
    started: list = []
    # One thread: the nodes' callbacks only check and queue, their models run in worker
    # threads of their own. rclpy's MultiThreadedExecutor could not keep up with a 3-camera
    # bag played at 45 images/s beside the calibration node here (the detector waited 0.46 s
    # a frame for ground truth that sat unread); this one took every image at 1.7 ms a frame.
    executor = SingleThreadedExecutor()

    def start(name: str) -> None:
        parameters = _overrides(name, cameras, inference_camera, params_file)
        node = _node_class(name)(parameter_overrides=parameters)
        started.append(node)
        executor.add_node(node)

    try:
        with ended_by_shutdown():
            names = list(dict.fromkeys(nodes))
            checkpoint = _awaited_checkpoint(names, params_file)
            for name in names:
                if name != "inference" or checkpoint is None:
                    start(name)
            logger = rclpy.logging.get_logger("epipose_live")
            logger.info(f"{', '.join(names)} on {', '.join(cameras)}")
            if checkpoint is not None:
                # The trainer beside it writes the model: the inference node starts once it exists.
                logger.info(f"inference: starts once {checkpoint} exists (the trainer writes it)")
                watcher = rclpy.create_node("epipose_live")
                executor.add_node(watcher)
                started.insert(0, watcher)

                def start_inference() -> None:
                    if checkpoint.exists():
                        timer.cancel()
                        start("inference")

                timer = watcher.create_timer(1.0, start_inference)
            executor.spin()
    finally:
        executor.shutdown(timeout_sec=5)
        for node in reversed(started):
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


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
        help="run the nodes in one process on live camera topics (Ctrl-C or SIGTERM ends it)",
        description="The detector, calibration, trainer and inference nodes (or --nodes) on one "
        "executor, with the parameters of a ROS params file as under ros2 run.",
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
