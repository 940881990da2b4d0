"""Where an offline run's nodes talk: a DDS domain of their own, discovered on this host only.

``epipose pipeline`` starts a player, the nodes and a recorder that talk over real DDS. On the
default domain, with discovery beyond the host, a run beside a live rig would publish the
recording's ``/cam01/image_raw`` into that rig's network, and two runs on one machine would
mix each other's topics. So each run gets its own context on a private domain with localhost
discovery, unless it is told to join one.
"""

from __future__ import annotations

import itertools
import os
import threading
from collections.abc import Sequence

from rclpy.context import Context

__all__ = ["PRIVATE_DOMAINS", "open_context", "private_domain"]

# Domain ids whose ports stay below Linux's ephemeral range (ROS 2's "Choosing a domain ID");
# EPIPOSE_PRIVATE_DOMAINS=FIRST-LAST (or A,B,...) narrows them (how a test run keeps its
# workers' runs apart).
PRIVATE_DOMAINS = range(1, 102)
_DOMAINS_VARIABLE = "EPIPOSE_PRIVATE_DOMAINS"
_DISCOVERY_RANGE = "ROS_AUTOMATIC_DISCOVERY_RANGE"
_RUNS = itertools.count()  # two runs in one process get two domains
_ENVIRONMENT = threading.Lock()


def private_domain(avoid: int | None = None, seed: int | None = None) -> int:
    """A domain id for this run (from the pid and the runs before it in this process, or
    ``seed``), never ``avoid``: the environment's ROS_DOMAIN_ID, where a live rig may be."""
    domains = _private_domains()
    if seed is None:
        seed = os.getpid() * 7919 + next(_RUNS)  # spread nearby pids, then count up
    start = seed % len(domains)
    for offset in range(len(domains)):
        domain = domains[(start + offset) % len(domains)]
        if domain != avoid:
            return domain
    raise ValueError(f"{_DOMAINS_VARIABLE} leaves no domain but {avoid}, the environment's")


def _private_domains() -> Sequence[int]:
    text = os.environ.get(_DOMAINS_VARIABLE, "").strip()
    if not text:
        return PRIVATE_DOMAINS
    try:
        if "-" in text:
            first, _, last = text.partition("-")
            domains: Sequence[int] = range(int(first), int(last) + 1)
        else:
            domains = [int(part) for part in text.split(",")]
    except ValueError:
        domains = []
    if not domains or min(domains) < 0 or max(domains) > 232:
        raise ValueError(f"{_DOMAINS_VARIABLE}={text!r}: give FIRST-LAST or A,B,... within 0-232")
    return domains


def _environment_domain() -> int:
    value = os.environ.get("ROS_DOMAIN_ID", "").strip()
    return int(value) if value.isdigit() else 0


def open_context(args: list[str], domain_id: int | None = None) -> tuple[Context, int]:
    """A new initialised context and its domain: ``domain_id`` with the environment's
    discovery settings, or (None) a private domain discovered on this host only."""
    context = Context()
    if domain_id is not None:
        context.init(args, domain_id=domain_id)
        return context, domain_id
    domain = private_domain(avoid=_environment_domain())
    with _ENVIRONMENT:  # two runs starting at once must not restore each other's setting
        previous = os.environ.get(_DISCOVERY_RANGE)
        os.environ[_DISCOVERY_RANGE] = "LOCALHOST"  # rcl reads it when the context starts
        try:
            context.init(args, domain_id=domain)
        finally:
            if previous is None:
                del os.environ[_DISCOVERY_RANGE]
            else:
                os.environ[_DISCOVERY_RANGE] = previous
    return context, domain
