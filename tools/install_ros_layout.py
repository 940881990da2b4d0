"""Give this Python environment the installed layout of ROS 2, where its tools look.

Why this exists: ROS's tools find a package through its ament index marker
(``share/ament_index/resource_index/packages/epipose_ros``) under a prefix on
``AMENT_PREFIX_PATH``, its files in ``share/epipose_ros/`` and its executables in
``lib/epipose_ros/``. A wheel (``pip install .``) carries all three (setup.py), and a colcon build
writes them itself, but an editable install (``make venv``) installs no data files at all and pip
puts console scripts in ``bin/``. This writes, into ``sys.prefix``:

- the marker;
- ``share/epipose_ros/{package.xml, config/*, launch/*}``: links to this checkout's files, so that
  edits show (in real folders: ``ros2 launch`` looks for a launch file with an ``os.walk`` that
  follows no link to a folder);
- ``lib/epipose_ros/<executable>``: a link to ``bin/<executable>`` for each of the package's
  console scripts but the ``epipose`` CLI;
- ``site-packages/epipose_ros_ament_prefix.pth``: puts ``sys.prefix`` on ``AMENT_PREFIX_PATH``
  when Python starts (a sourced ROS's setup.bash would, and the wheels' own bootstrapper does the
  same for ``LD_LIBRARY_PATH``), so that ROS's tools started from this environment find the prefix.

Run again, it replaces what it wrote; ``--uninstall`` removes it.

    .venv/bin/python tools/install_ros_layout.py
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import shutil
import sys
import sysconfig
from pathlib import Path

PACKAGE = "epipose_ros"
CHECKOUT = Path(__file__).resolve().parents[1]
SHARED_FILES = ("package.xml",)
SHARED_FOLDERS = ("config", "launch")
NOT_A_ROS_EXECUTABLE = {"epipose"}
AMENT_PREFIX_PTH = "epipose_ros_ament_prefix.pth"
# one line: a .pth runs a line that starts with "import"
AMENT_PREFIX_LINE = (
    "import os, sys; paths = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)"
    " if p]; os.environ['AMENT_PREFIX_PATH'] = os.pathsep.join([sys.prefix]"
    " + [p for p in paths if p != sys.prefix])\n"
)


def ros_executables(distribution: str = PACKAGE) -> list[str]:
    """The console scripts ``ros2 run`` should find, from the installed distribution's metadata."""
    entry_points = importlib.metadata.distribution(distribution).entry_points
    return sorted(
        entry.name
        for entry in entry_points
        if entry.group == "console_scripts" and entry.name not in NOT_A_ROS_EXECUTABLE
    )


def site_packages(prefix: Path) -> Path:
    """This Python's site-packages under ``prefix``."""
    return Path(sysconfig.get_path("purelib", vars={"base": str(prefix)}))


def _marker(prefix: Path) -> Path:
    """The ament index's mark that ``prefix`` holds the package."""
    return prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE


def _shared(prefix: Path) -> dict[Path, Path]:
    """{path under ``prefix``'s share/epipose_ros: the checkout's file it links to}."""
    share = prefix / "share" / PACKAGE
    files = {share / name: CHECKOUT / name for name in SHARED_FILES}
    for folder in SHARED_FOLDERS:
        for source in sorted((CHECKOUT / folder).iterdir()):
            if source.is_file() and not source.name.startswith("."):
                files[share / folder / source.name] = source
    return files


def layout_paths(prefix: Path) -> list[Path]:
    """Every path this script writes under ``prefix``, files before the folders that hold them."""
    share = prefix / "share" / PACKAGE
    lib = prefix / "lib" / PACKAGE
    return [
        site_packages(prefix) / AMENT_PREFIX_PTH,
        _marker(prefix),
        *_shared(prefix),
        *(lib / name for name in ros_executables()),
        *(share / folder for folder in SHARED_FOLDERS),
        share,
        lib,
    ]


def _replace_with_link(path: Path, target: Path) -> None:
    if path.is_symlink() or path.is_file():
        path.unlink()
    elif path.is_dir():
        shutil.rmtree(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.symlink_to(target)


def install(prefix: Path) -> None:
    """Write the marker, ``share/epipose_ros`` and ``lib/epipose_ros`` under ``prefix``."""
    _marker(prefix).parent.mkdir(parents=True, exist_ok=True)
    _marker(prefix).write_text("")
    for folder in SHARED_FOLDERS:  # an earlier version linked the folders themselves
        if (prefix / "share" / PACKAGE / folder).is_symlink():
            (prefix / "share" / PACKAGE / folder).unlink()
    for path, source in _shared(prefix).items():
        _replace_with_link(path, source)
    for name in ros_executables():
        console_script = prefix / "bin" / name
        if not os.access(console_script, os.X_OK):
            raise SystemExit(f"{console_script} is missing: install epipose_ros first (make venv)")
        # relative, so that the venv can move with its checkout
        _replace_with_link(prefix / "lib" / PACKAGE / name, Path("..", "..", "bin", name))
    (site_packages(prefix) / AMENT_PREFIX_PTH).write_text(AMENT_PREFIX_LINE)


def uninstall(prefix: Path) -> None:
    """Remove what ``install`` wrote (folders only once empty)."""
    for path in layout_paths(prefix):
        if path.is_symlink() or path.is_file():
            path.unlink()
        elif path.is_dir() and not any(path.iterdir()):
            path.rmdir()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--uninstall", action="store_true", help="remove what it installed")
    arguments = parser.parse_args()
    prefix = Path(sys.prefix)
    if arguments.uninstall:
        uninstall(prefix)
        return
    install(prefix)
    print(f"{PACKAGE}: ament index, share/{PACKAGE} and lib/{PACKAGE} installed in {prefix}")


if __name__ == "__main__":
    main()
