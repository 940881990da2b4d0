"""launch/epipose.launch.py: checked by launch itself where launch_ros exists (an apt ROS 2),
and everywhere for what it starts (the executables setup.py installs) and that setup.py
installs it."""

from __future__ import annotations

import ast
import importlib.util

import pytest
from repo_paths import ROOT

LAUNCH_FILE = ROOT / "launch" / "epipose.launch.py"


def _ros_executables() -> set[str]:
    """The executables setup.py installs into lib/epipose_ros (its ROS_EXECUTABLES)."""
    tree = ast.parse((ROOT / "setup.py").read_text())
    (table,) = [
        node.value
        for node in tree.body
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "ROS_EXECUTABLES"
    ]
    return set(ast.literal_eval(table))


def test_the_launch_file_starts_installed_executables_and_is_installed():
    tree = ast.parse(LAUNCH_FILE.read_text())
    nodes = next(
        node.value
        for node in tree.body
        if isinstance(node, ast.Assign) and node.targets[0].id == "NODES"
    )
    executables = {f"{element.value}_node" for element in nodes.elts}
    assert executables == {"detector_node", "calibration_node", "trainer_node", "inference_node"}
    assert executables <= _ros_executables()
    assert '"launch/epipose.launch.py"' in (ROOT / "setup.py").read_text()
    assert "<exec_depend>launch_ros</exec_depend>" in (ROOT / "package.xml").read_text()


def test_launch_builds_the_four_nodes_with_the_rig_parameters():
    pytest.importorskip(
        "launch_ros",
        reason="launch_ros comes with an apt ROS 2 (ros-jazzy-launch-ros); PyPI has none",
    )
    from launch import LaunchContext
    from launch.actions import DeclareLaunchArgument, OpaqueFunction

    spec = importlib.util.spec_from_file_location("epipose_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    context = LaunchContext()
    context.launch_configurations.update({"cameras": "[cam0, cam1, cam2]"})
    for entity in description.entities:
        if isinstance(entity, DeclareLaunchArgument) and entity.default_value is not None:
            context.launch_configurations.setdefault(
                entity.name, "".join(s.perform(context) for s in entity.default_value)
            )
    (function,) = [e for e in description.entities if isinstance(e, OpaqueFunction)]
    nodes = function.execute(context)
    assert [node.node_executable for node in nodes] == [
        "detector_node", "calibration_node", "trainer_node", "inference_node"
    ]  # fmt: skip
