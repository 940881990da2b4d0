"""Where an offline run's nodes talk (epipose_ros.dds): a private domain, never the rig's."""

from __future__ import annotations

import os

import pytest

from epipose_ros.dds import PRIVATE_DOMAINS, open_context, private_domain


def test_a_private_domain_is_never_the_environments(monkeypatch):
    monkeypatch.delenv("EPIPOSE_PRIVATE_DOMAINS", raising=False)
    for seed in range(300):
        domain = private_domain(avoid=5, seed=seed)
        assert domain in PRIVATE_DOMAINS and domain != 5
    # runs after each other in one process get domains of their own
    assert private_domain(avoid=5) != private_domain(avoid=5)


def test_the_domains_can_be_narrowed_and_a_bad_range_is_named(monkeypatch):
    monkeypatch.setenv("EPIPOSE_PRIVATE_DOMAINS", "220-221")
    assert {private_domain(avoid=221, seed=seed) for seed in range(10)} == {220}
    monkeypatch.setenv("EPIPOSE_PRIVATE_DOMAINS", "230-240")
    with pytest.raises(ValueError, match="FIRST-LAST or A,B,... within 0-232"):
        private_domain()
    monkeypatch.setenv("EPIPOSE_PRIVATE_DOMAINS", "9,3")
    assert {private_domain(avoid=9, seed=seed) for seed in range(10)} == {3}
    monkeypatch.setenv("EPIPOSE_PRIVATE_DOMAINS", "7")
    with pytest.raises(ValueError, match="leaves no domain but 7"):
        private_domain(avoid=7)


def test_a_private_context_keeps_the_environments_discovery_setting(monkeypatch):
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET")
    monkeypatch.setenv("ROS_DOMAIN_ID", "3")
    context, domain = open_context([])
    try:
        assert context.get_domain_id() == domain != 3
    finally:
        context.try_shutdown()
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"  # restored after the start
    joined, domain = open_context([], domain_id=4)
    try:
        assert domain == 4 and joined.get_domain_id() == 4
    finally:
        joined.try_shutdown()
