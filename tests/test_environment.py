"""The venv `make venv` builds: the tested versions of constraints.txt, one OpenCV, pip check
clean. A fresh clone once resolved OpenCV 5.1 and installed two OpenCV packages, each writing
its own files into the same cv2/."""

from __future__ import annotations

import re
import subprocess
import sys
from importlib import metadata

from repo_paths import ROOT

LOCK = ROOT / "constraints.txt"


def _locked() -> dict[str, str]:
    """constraints.txt as {normalised name: version}."""
    pins = {}
    for line in LOCK.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, _, version = line.partition("==")
            assert version, f"constraints.txt: '{line}' is not pinned with =="
            pins[_normalised(name)] = version.strip()
    return pins


def _normalised(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _installed() -> dict[str, str]:
    return {_normalised(d.metadata["Name"]): d.version for d in metadata.distributions()}


def test_one_opencv_package_provides_cv2():
    opencv = sorted(name for name in _installed() if name.startswith("opencv"))
    assert len(opencv) == 1, f"several packages write cv2/: {opencv}"


def test_the_venv_holds_the_locked_versions():
    installed = _installed()
    differ = {
        name: (installed[name], version)
        for name, version in _locked().items()
        if name in installed and installed[name] != version
    }
    assert not differ, (
        f"installed vs constraints.txt: {differ}; run make venv (or make lock on purpose)"
    )


def test_the_lock_pins_every_requirement_it_installs():
    # make venv installs with -c constraints.txt: a dependency left out of it is unpinned.
    requirements = metadata.requires("epipose-ros") or []
    names = {_normalised(re.split(r"[ ;<>=!~\[]", line, maxsplit=1)[0]) for line in requirements}
    missing = sorted(names - set(_locked()) - {"torch", "torchvision"})
    assert not missing, f"not pinned in constraints.txt: {missing}"


def test_pip_check_is_clean():
    completed = subprocess.run(
        [sys.executable, "-m", "pip", "check"], capture_output=True, text=True, timeout=120
    )
    assert completed.returncode == 0, completed.stdout + completed.stderr
