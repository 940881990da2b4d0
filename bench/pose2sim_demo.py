"""Pose2Sim's Demo_SinglePerson (4 synchronised cameras, Qualisys calibration), fetched once.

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

__all__ = ["CACHE", "DEMO_NAMES", "POSE2SIM_VERSION", "pose2sim_demo"]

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
