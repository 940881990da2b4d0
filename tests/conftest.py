"""Shared pytest configuration for the epipose_core suite.

OpenBLAS's default thread pool fights OpenCV's on small machines: on a 2-core runner a 3-camera
self-calibration takes ~30 s instead of ~2 s. The suite pins BLAS to one thread before numpy is
imported (conftest.py is loaded before any test module), and the subprocesses it starts inherit
the setting.

Tests that start rclpy nodes talk over real DDS. Each pytest run takes a ROS domain of its own
(from its process id, so that parallel runs on one machine do not hear each other), each
pytest-xdist worker of a run one of its own, and keeps discovery on localhost; subprocesses
inherit both. The pipelines a test starts take their private domains from 215-232.
"""

from __future__ import annotations

import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")
_WORKER = os.environ.get("PYTEST_XDIST_WORKER", "")  # gw0, gw1...: a pytest-xdist worker
if _WORKER.startswith("gw"):
    # the workers of one run are the children of one process: consecutive domains from its id
    os.environ["ROS_DOMAIN_ID"] = str((os.getppid() + int(_WORKER[2:])) % 100 + 1)
else:
    os.environ["ROS_DOMAIN_ID"] = str(os.getpid() % 100 + 1)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# epipose pipeline's private domains (epipose_ros.dds): 215-232, apart from the 1-100 above, and
# split between the workers so that two workers' pipelines never share one
_RUN_DOMAINS = (215, 232)
if _WORKER.startswith("gw"):
    _first = _RUN_DOMAINS[0] + 6 * (int(_WORKER[2:]) % 3)
    os.environ["EPIPOSE_PRIVATE_DOMAINS"] = f"{_first}-{_first + 5}"
else:
    os.environ["EPIPOSE_PRIVATE_DOMAINS"] = "-".join(map(str, _RUN_DOMAINS))

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def rng() -> np.random.Generator:
    """A fresh, seeded generator per test, so that tests do not depend on their order."""
    return np.random.default_rng(12345)


# The files that take longest (a minute or more each here), in that order. Under make test's
# two workers (--dist loadfile) a free worker takes the next file in collection order: these
# first, so that no worker is left alone with a long one at the end (test_gpu_script.py,
# collected last, ended the run 60-90 s after the other worker was idle).
_LONGEST_FIRST = (
    "test_gpu_script.py",
    "test_real_bag.py",
    "test_cli.py",
    "test_eval.py",
    "test_live.py",
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: index for index, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest as is
