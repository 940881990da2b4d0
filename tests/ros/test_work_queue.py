"""The worker queues: drop-oldest per camera, served in turn."""

from __future__ import annotations

import threading

import pytest

from epipose_ros.work_queue import FairQueues


def test_each_key_drops_only_its_own_oldest_item():
    queues = FairQueues(["fast", "slow"], capacity=2)
    assert queues.put("slow", "s0")
    for index in range(5):
        queues.put("fast", f"f{index}")
    assert queues.dropped == {"fast": 3, "slow": 0}
    assert queues.accepted == {"fast": 5, "slow": 1} and len(queues) == 3
    taken = [queues.get(timeout=0) for _ in range(3)]
    assert sorted(taken) == [("fast", "f3"), ("fast", "f4"), ("slow", "s0")]


def test_keys_are_served_round_robin_however_fast_one_of_them_fills():
    queues = FairQueues(["a", "b", "c"], capacity=8)
    for index in range(8):
        queues.put("a", index)
    queues.put("b", 0)
    queues.put("c", 0)
    queues.put("b", 1)
    order = [queues.get(timeout=0)[0] for _ in range(len(queues))]
    assert order[:5] == ["a", "b", "c", "a", "b"] and order[5:] == ["a"] * 6


def test_get_waits_for_an_item_and_close_wakes_it():
    queues = FairQueues(["a"], capacity=1)
    assert queues.get(timeout=0.01) is None
    result = []
    waiter = threading.Thread(target=lambda: result.append(queues.get(timeout=5)))
    waiter.start()
    queues.close()
    waiter.join(5)
    assert result == [None] and queues.closed


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="capacity must be at least 1"):
        FairQueues(["a"], 0)
    with pytest.raises(ValueError, match="unique"):
        FairQueues(["a", "a"], 1)
    with pytest.raises(KeyError):
        FairQueues(["a"], 1).put("b", 0)
