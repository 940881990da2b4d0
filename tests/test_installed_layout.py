"""ROS's installed layout (issue 22 part 5): where ``ros2 run`` and ``ros2 launch`` look, in the
suite's own editable venv (tools/install_ros_layout.py) and in a ``pip install .`` of a wheel."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

from ament_index_python.packages import get_package_prefix, get_package_share_directory
from repo_paths import ROOT
from test_launch import _ros_executables

PACKAGE = "epipose_ros"
SHARED = ("package.xml", "config/epipose.yaml", "launch/epipose.launch.py")


def _check_installed_tree(prefix: Path) -> None:
    assert (prefix / "share/ament_index/resource_index/packages" / PACKAGE).is_file()
    for name in SHARED:
        assert (prefix / "share" / PACKAGE / name).is_file(), name
    executables = {
        path.name for path in (prefix / "lib" / PACKAGE).iterdir() if os.access(path, os.X_OK)
    }
    assert executables == _ros_executables()


def test_the_venv_is_an_ament_prefix_with_share_and_lib_of_the_package():
    prefix = Path(sys.prefix)
    assert Path(get_package_prefix(PACKAGE)) == prefix
    assert Path(get_package_share_directory(PACKAGE)) == prefix / "share" / PACKAGE
    _check_installed_tree(prefix)
    # what ros2 run executes: lib/epipose_ros/<name> itself
    done = subprocess.run(
        [str(prefix / "lib" / PACKAGE / "bag_player"), "--help"], capture_output=True, text=True
    )
    assert done.returncode == 0 and "usage" in done.stdout, done.stderr


def test_a_wheel_installs_share_and_launchers_in_lib(tmp_path):
    wheels = tmp_path / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
         "-w", str(wheels), str(ROOT)],
        check=True,
    )  # fmt: skip
    (wheel,) = wheels.glob("*.whl")
    with zipfile.ZipFile(wheel) as archive:
        assert not [n for n in archive.namelist() if n.startswith(("bags/", "tests/", "bench/"))]
    prefix = tmp_path / "prefix"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-compile",
         "--ignore-installed",  # else pip uninstalls the suite's own editable install first
         "--prefix", str(prefix), str(wheel)],
        check=True,
    )  # fmt: skip
    _check_installed_tree(prefix)
    # a launcher runs the prefix's own console script, with the prefix's package on the path
    site = sysconfig.get_path("purelib", "posix_prefix", vars={"base": str(prefix)})
    environment = {**os.environ, "PYTHONPATH": site}
    done = subprocess.run(
        [str(prefix / "lib" / PACKAGE / "bag_player"), "--help"],
        capture_output=True, text=True, env=environment,
    )  # fmt: skip
    assert done.returncode == 0 and "usage" in done.stdout, done.stderr
