"""Launch the epipose nodes on a live rig (a colcon workspace with an apt ROS 2 Jazzy).

    ros2 launch epipose_ros epipose.launch.py cameras:="[cam0, cam1, cam2, cam3]"
    ros2 launch epipose_ros epipose.launch.py cameras:="[left, right]" \\
        params_file:=my_rig.yaml nodes:="[detector, calibration]"

Each node is its own process (``ros2 run epipose_ros <name>_node``) with the parameters of
``params_file`` (default: the package's config/epipose.yaml); ``cameras`` and
``inference_camera`` set only what the rig decides, as ``epipose live`` does in one process.
The inference node needs the trainer's checkpoint to start: until the trainer has written it,
it exits with that message and is started again every ``inference_retry_s``.
"""

from __future__ import annotations

import os

import yaml
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "epipose_ros"
# share/epipose_ros/launch/../config when installed, launch/../config in a checkout: the file
# works by path (ros2 launch launch/epipose.launch.py) and needs no ament index to find it
DEFAULT_PARAMS = os.path.normpath(
    os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "config", "epipose.yaml")
)
NODES = ("detector", "calibration", "trainer", "inference")


def _names(text: str, argument: str) -> list[str]:
    """A launch argument written as a YAML list ("[cam0, cam1]") or one bare name."""
    value = yaml.safe_load(text)
    names = [value] if isinstance(value, str) else value
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise ValueError(f"launch argument {argument}:={text!r}: give names, e.g. [cam0, cam1]")
    return names


def _nodes(context, *args, **kwargs) -> list[Node]:
    cameras = _names(LaunchConfiguration("cameras").perform(context), "cameras")
    chosen = _names(LaunchConfiguration("nodes").perform(context), "nodes")
    unknown = sorted(set(chosen) - set(NODES))
    if unknown:
        raise ValueError(f"launch argument nodes: unknown {unknown}; choose from {list(NODES)}")
    inference_camera = LaunchConfiguration("inference_camera").perform(context) or cameras[-1]
    if inference_camera not in cameras:
        raise ValueError(f"inference_camera:={inference_camera} is not one of {cameras}")
    params_file = LaunchConfiguration("params_file").perform(context)
    retry_s = float(LaunchConfiguration("inference_retry_s").perform(context))
    actions = []
    for name in NODES:
        if name not in chosen:
            continue
        rig = {"camera": inference_camera} if name == "inference" else {"cameras": cameras}
        actions.append(
            Node(
                package=PACKAGE,
                executable=f"{name}_node",
                name=name,
                parameters=[params_file, rig],
                output="screen",
                respawn=name == "inference",
                respawn_delay=retry_s,
            )
        )
    return actions


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription(
        [
            DeclareLaunchArgument("cameras", description="camera names, camera 0 first"),
            DeclareLaunchArgument(
                "params_file",
                default_value=DEFAULT_PARAMS,
                description="ROS params YAML",
            ),
            DeclareLaunchArgument(
                "nodes", default_value=f"[{', '.join(NODES)}]", description="the nodes to start"
            ),
            DeclareLaunchArgument(
                "inference_camera", default_value="", description="default: the last camera"
            ),
            DeclareLaunchArgument(
                "inference_retry_s",
                default_value="5.0",
                description="seconds between starts of the inference node until its model exists",
            ),
            OpaqueFunction(function=_nodes),
        ]
    )
