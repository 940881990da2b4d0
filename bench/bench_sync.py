"""Cost of ApproximateTimeSync.add: 16 sources x 30 Hz x 60 s, 2 ms jitter, shuffled frames."""

import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from epipose_core.people.sync import ApproximateTimeSync  # noqa: E402


def messages(n_sources, rate_hz, seconds, jitter_ns, seed=0):
    rng = random.Random(seed)
    period = round(1e9 / rate_hz)
    names = [f"cam{i:02d}" for i in range(n_sources)]
    out = []
    for frame in range(int(rate_hz * seconds)):
        base = 10**12 + frame * period
        batch = [(name, base + round(rng.uniform(-jitter_ns, jitter_ns)), frame) for name in names]
        rng.shuffle(batch)
        out.extend(batch)
    return names, out


def run(n_sources, stopped=False):
    names, msgs = messages(n_sources, 30, 60, 2_000_000)
    if stopped:
        msgs = [m for m in msgs if m[0] != names[-1] or m[2] < 100]
    sync = ApproximateTimeSync(
        names,
        slop_ns=8_000_000,
        min_sources=2,
        stopped_after_ns=100_000_000 if stopped == "fast" else None,
    )
    per_add = []
    clock = time.perf_counter_ns
    start = clock()
    for name, stamp, item in msgs:
        t = clock()
        sync.add(name, stamp, item)
        per_add.append(clock() - t)
    total = clock() - start
    sync.flush()
    per_add.sort()
    return (
        len(msgs),
        total / len(msgs) / 1e3,
        per_add[len(per_add) // 2] / 1e3,
        per_add[int(0.99 * len(per_add))] / 1e3,
        per_add[-1] / 1e3,
        sync.statistics,
    )


def plain(n_sources):
    names, msgs = messages(n_sources, 30, 60, 2_000_000)
    best = float("inf")
    for _ in range(3):
        sync = ApproximateTimeSync(names, slop_ns=8_000_000, min_sources=2)
        add = sync.add
        start = time.perf_counter_ns()
        for name, stamp, item in msgs:
            add(name, stamp, item)
        best = min(best, (time.perf_counter_ns() - start) / len(msgs) / 1e3)
    print(f"sources={n_sources:2d} plain loop, best of 3: {best:.2f} us/add over {len(msgs)} adds")


plain(16)
plain(4)
for case in [(16, False), (16, True), (16, "fast"), (4, False)]:
    n, mean, median, p99, worst, stats = run(*case)
    print(
        f"sources={case[0]:2d} camera_stopped={case[1]!s:5} adds={n} mean={mean:.2f}us "
        f"median={median:.2f}us p99={p99:.2f}us max={worst:.1f}us "
        f"complete={stats.emitted_complete} partial={stats.emitted_partial} "
        f"dropped={stats.dropped_unmatched} late={stats.rejected_late}"
    )
