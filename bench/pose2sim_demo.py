"""Pose2Sim's Demo_SinglePerson (4 synchronised cameras, Qualisys calibration), fetched once;
its Demo_MultiPerson (the same rig, two other people) from the same wheel.

The footage and its calibration are David Pagnon's, shipped in the ``pose2sim`` wheel on PyPI
(BSD-3-Clause). The wheel is downloaded with ``pip download --no-deps`` (never installed) into
``bench/.cache`` and only ``Pose2Sim/Demo_SinglePerson/`` is unzipped beside it. The benchmarks
and ``bags/make_real_bag.py`` share this one copy.
"""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

__all__ = [
    "CACHE",
    "DEMO_NAMES",
    "POSE2SIM_VERSION",
    "demo_folder",
    "from_videos_arguments",
    "full_bag",
    "pose2sim_demo",
]

CACHE = Path(__file__).resolve().parent / ".cache"
POSE2SIM_VERSION = "0.10.49"
DEMO_NAMES = ("cam01", "cam02", "cam03", "cam04")
_DEMO_FOLDER = "Pose2Sim/Demo_SinglePerson/"


def pose2sim_demo(cache: Path = CACHE) -> Path | None:
    """The Demo_SinglePerson folder (``videos/camNN.mp4``, ``calibration/Calib.qca.txt``),
    downloaded and unzipped into ``cache`` on the first call; None when PyPI cannot be reached.
    """
    demo = cache / _DEMO_FOLDER
    if demo.is_dir():
        return demo
    cache.mkdir(parents=True, exist_ok=True)
    wheel = cache / f"pose2sim-{POSE2SIM_VERSION}-py3-none-any.whl"
    if not wheel.exists():
        command = [sys.executable, "-m", "pip", "download", "--no-deps", "--quiet",
                   f"pose2sim=={POSE2SIM_VERSION}", "-d", str(cache)]  # fmt: skip
        if subprocess.run(command, capture_output=True).returncode != 0 or not wheel.exists():
            return None
    with zipfile.ZipFile(wheel) as archive:
        members = [name for name in archive.namelist() if name.startswith(_DEMO_FOLDER)]
        archive.extractall(cache, members)
    return demo if demo.is_dir() else None


def demo_folder(name: str) -> Path | None:
    """Pose2Sim's Demo_<name> folder (SinglePerson, MultiPerson), unzipped from the cached
    wheel beside Demo_SinglePerson; None when PyPI cannot be reached."""
    if pose2sim_demo() is None:
        return None
    folder = CACHE / "Pose2Sim" / f"Demo_{name}"
    if not folder.is_dir():
        wheel = CACHE / f"pose2sim-{POSE2SIM_VERSION}-py3-none-any.whl"
        with zipfile.ZipFile(wheel) as archive:
            prefix = f"Pose2Sim/Demo_{name}/"
            archive.extractall(CACHE, [m for m in archive.namelist() if m.startswith(prefix)])
    return folder


def from_videos_arguments(demo: Path, bag: Path) -> list[str]:
    """The ``epipose`` arguments that make ``bag`` of a demo folder's four videos, with its
    Qualisys calibration in camera_info."""
    videos = [str(demo / "videos" / f"{name}.mp4") for name in DEMO_NAMES]
    calibration = str(demo / "calibration" / "Calib.qca.txt")
    return ["bag", "from-videos", *videos, "--calibration", calibration, "--out", str(bag)]


def full_bag(demo: Path, name: str) -> Path:
    """``bench/.cache/Demo_<name>_full.mcap``: the demo's four videos at full resolution with
    Qualisys's camera_info, made with ``epipose bag from-videos`` on the first call."""
    bag = CACHE / f"Demo_{name}_full.mcap"
    if not bag.exists():
        epipose = Path(sys.executable).parent / "epipose"
        run = subprocess.run(
            [str(epipose), *from_videos_arguments(demo, bag)], capture_output=True, text=True
        )
        if run.returncode != 0:
            raise RuntimeError(f"epipose bag from-videos failed:\n{run.stderr[-3000:]}")
    return bag
