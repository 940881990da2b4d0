"""Package layout: a ROS-free core, a clean style, and the ament_python packaging files."""

from __future__ import annotations

import configparser
import json
import re
import subprocess
import sys
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import pytest
from repo_paths import ROOT

CORE = ROOT / "epipose_core"
RUFF = Path(sys.executable).parent / "ruff"
MYPY = Path(sys.executable).parent / "mypy"

_IMPORT_LINE = re.compile(r"^\s*(?:from\s+([\w.]+)\s+import\b|import\s+(.+))", re.MULTILINE)
_ROS_PACKAGE = re.compile(r"^(?:rclpy|std_srvs|\w+_msgs)$")


def ros_imports(source: str) -> list[str]:
    """Top-level packages of the import lines in ``source`` that belong to ROS."""
    found = []
    for match in _IMPORT_LINE.finditer(source):
        if match[1]:
            modules = [match[1]]
        else:
            modules = [part.split(" as ")[0] for part in match[2].split("#")[0].split(",")]
        for module in modules:
            top = module.strip().split(".")[0]
            if _ROS_PACKAGE.match(top):
                found.append(top)
    return found


def _core_modules() -> list[str]:
    modules = []
    for path in sorted(CORE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        modules.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return modules


# --- a ROS-free core -----------------------------------------------------------------------


def test_import_scanner_finds_ros_imports_in_a_sample():
    sample = (
        "import os, rclpy\nfrom sensor_msgs.msg import Image\nimport std_srvs.srv as srv\n"
        "    from geometry_msgs import msg\nimport numpy as np\nfrom .camera import Camera\n"
        "# import rclpy in a comment does not count\n"
    )
    assert ros_imports(sample) == ["rclpy", "sensor_msgs", "std_srvs", "geometry_msgs"]


def test_core_modules_are_found():
    modules = _core_modules()
    assert "epipose_core.geometry" in modules
    assert "epipose_core.geometry.self_calibration" in modules
    assert len(modules) >= 14


@pytest.mark.parametrize("path", sorted(CORE.rglob("*.py")), ids=lambda p: p.name)
def test_core_source_has_no_ros_imports(path):
    assert ros_imports(path.read_text()) == [], f"{path} imports ROS"


def test_importing_every_core_module_loads_no_ros_package():
    script = (
        "import importlib, json, re, sys\n"
        f"for name in {_core_modules()!r}:\n"
        "    importlib.import_module(name)\n"
        "ros = re.compile(r'^(rclpy|std_srvs|\\w+_msgs)(\\.|$)')\n"
        "print(json.dumps(sorted(m for m in sys.modules if ros.match(m))))\n"
    )
    completed = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert completed.returncode == 0, completed.stderr
    assert json.loads(completed.stdout.strip().splitlines()[-1]) == []


def test_cli_module_imports_the_core_only_when_a_command_runs():
    script = (
        "import json, sys\nimport epipose_ros.cli\n"
        "print(json.dumps([m for m in ('rclpy', 'numpy', 'epipose_core') if m in sys.modules]))\n"
    )
    completed = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert completed.returncode == 0, completed.stderr
    assert json.loads(completed.stdout.strip()) == []


# --- style ---------------------------------------------------------------------------------


@pytest.mark.parametrize("command", [["check", "."], ["format", "--check", "."]])
def test_ruff_passes(command):
    assert RUFF.is_file(), f"ruff is not installed next to {sys.executable}"
    completed = subprocess.run(
        [str(RUFF), *command], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert completed.returncode == 0, completed.stdout + completed.stderr


def test_mypy_passes():
    # pyproject.toml's [tool.mypy] names the packages and the settings; a cold cache takes
    # about a minute on two cores.
    assert MYPY.is_file(), f"mypy is not installed next to {sys.executable}"
    completed = subprocess.run(
        [str(MYPY), "--config-file", str(ROOT / "pyproject.toml")],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert completed.returncode == 0, completed.stdout + completed.stderr


# --- packaging -----------------------------------------------------------------------------


def test_package_xml_is_format_3_ament_python_with_rclpy():
    root = ElementTree.parse(ROOT / "package.xml").getroot()
    assert root.tag == "package"
    assert root.get("format") == "3"
    assert root.findtext("name") == "epipose_ros"
    assert root.findtext("export/build_type") == "ament_python"
    assert "rclpy" in [element.text for element in root.findall("exec_depend")]


def test_setup_cfg_puts_scripts_where_ros2_run_finds_them():
    config = configparser.ConfigParser(interpolation=None)
    config.read(ROOT / "setup.cfg")
    assert config.get("develop", "script_dir") == "$base/lib/epipose_ros"
    assert config.get("install", "install_scripts") == "$base/lib/epipose_ros"


def test_ament_resource_marker_exists():
    assert (ROOT / "resource" / "epipose_ros").is_file()


def test_setup_py_declares_the_console_script_and_the_marker():
    setup_text = (ROOT / "setup.py").read_text()
    assert '"epipose = epipose_ros.cli:main"' in setup_text
    assert "resource/{PACKAGE}" in setup_text
