"""The nodes' tests share one fixture: a ROS harness of this test's own (context, executor and
nodes, closed after it)."""

from __future__ import annotations

import pytest
from ros_fixtures import RosHarness


@pytest.fixture
def ros():
    harness = RosHarness()
    yield harness
    harness.close()
