"""Shared pytest configuration for the epipose_core suite.

OpenBLAS's default thread pool fights OpenCV's on small machines: on a 2-core runner a 3-camera
self-calibration takes ~30 s instead of ~2 s. The suite pins BLAS to one thread before numpy is
imported (conftest.py is loaded before any test module), and the subprocesses it starts inherit
the setting.

Tests that start rclpy nodes talk over real DDS. Each pytest run takes a ROS domain of its own
(from its process id, so that parallel runs on one machine do not hear each other), each
pytest-xdist worker of a run one of its own, and keeps discovery on localhost; subprocesses
inherit both. The pipelines a test starts get private domains of their worker's own.
"""

from __future__ import annotations

import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")
_WORKER = os.environ.get("PYTEST_XDIST_WORKER", "")  # gw0, gw1...: a pytest-xdist worker
_IN_XDIST = _WORKER.startswith("gw")
# One value per test run (the workers are the children of one process), so that two runs on
# one machine take other domains, and each worker its own from it.
_BASE = os.getppid() if _IN_XDIST else os.getpid()
_INDEX = int(_WORKER[2:]) if _IN_XDIST else 0
_COUNT = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) if _IN_XDIST else 1
_NODE_DOMAINS = [(_BASE + index) % 100 + 1 for index in range(_COUNT)]
os.environ["ROS_DOMAIN_ID"] = str(_NODE_DOMAINS[_INDEX])
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# epipose pipeline's private domains (epipose_ros.dds): two a worker, from the same run-wide
# value, apart from every worker's nodes and from each other's
_FREE = [domain for domain in range(1, 102) if domain not in _NODE_DOMAINS]
_START = _BASE * 7919 % len(_FREE)
_PIPELINE_DOMAINS = [_FREE[(_START + 2 * _INDEX + k) % len(_FREE)] for k in (0, 1)]
os.environ["EPIPOSE_PRIVATE_DOMAINS"] = ",".join(map(str, _PIPELINE_DOMAINS))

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
