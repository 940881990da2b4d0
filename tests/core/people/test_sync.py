"""ApproximateTimeSync: complete and partial sets, rejections, bounded buffers and invariants."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from epipose_core.people.sync import ApproximateTimeSync, SyncedSet, synchronise_recording

MS = 1_000_000  # nanoseconds per millisecond
PERIOD_30HZ = 33_333_333
START = 10**12  # stamps far from zero, as real ones are
CAMERAS = ("cam0", "cam1", "cam2", "cam3")


def _frames(
    sources, n_frames: int, jitter_ns: int, seed: int, period_ns: int = PERIOD_30HZ
) -> list[list[tuple[str, int, tuple[str, int]]]]:
    """Per frame, (source, stamp, item = (source, frame)) for each source, in a random order."""
    generator = random.Random(seed)
    frames = []
    for frame in range(n_frames):
        base = START + frame * period_ns
        batch = [
            (name, base + generator.randint(-jitter_ns, jitter_ns), (name, frame))
            for name in sources
        ]
        generator.shuffle(batch)
        frames.append(batch)
    return frames


def _feed(sync: ApproximateTimeSync, messages) -> list[tuple[int, SyncedSet]]:
    """Add messages in order; (index of the add that returned it, set) for every emitted set."""
    emitted = []
    for position, (source, stamp, item) in enumerate(messages):
        emitted.extend((position, synced) for synced in sync.add(source, stamp, item))
    return emitted


def _frame_of(synced: SyncedSet) -> int:
    frames = {item[1] for _, item in synced.members.values()}
    assert len(frames) == 1, f"a set mixes frames {frames}"
    return frames.pop()


def _accounted(sync: ApproximateTimeSync, sets: list[SyncedSet]) -> int:
    statistics = sync.statistics
    return (
        sum(len(synced.members) for synced in sets)
        + statistics.dropped_overflow
        + statistics.dropped_unmatched
        + statistics.rejected_out_of_order
        + statistics.rejected_late
        + statistics.rejected_implausible
        + sum(sync.pending().values())
    )


# --- exceptions ----------------------------------------------------------------------------


def test_unknown_source_names_it_and_the_known_ones():
    sync = ApproximateTimeSync(CAMERAS, slop_ns=5 * MS)
    with pytest.raises(ValueError, match=r"'cam9'.*'cam0', 'cam1', 'cam2', 'cam3'"):
        sync.add("cam9", START, None)


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        ({"sources": (), "slop_ns": 5}, "at least one source"),
        ({"sources": ("a", "b", "a"), "slop_ns": 5}, r"unique, repeated: \['a'\]"),
        ({"sources": CAMERAS, "slop_ns": 0}, "slop_ns must be > 0"),
        ({"sources": CAMERAS, "slop_ns": -3}, "slop_ns must be > 0"),
        ({"sources": CAMERAS, "slop_ns": 5, "min_sources": 0}, "between 1 and the 4 sources"),
        ({"sources": CAMERAS, "slop_ns": 5, "min_sources": 5}, "between 1 and the 4 sources"),
        ({"sources": CAMERAS, "slop_ns": 5, "max_buffer": 0}, "max_buffer must be >= 1"),
        ({"sources": CAMERAS, "slop_ns": 5, "timeout_ns": 4}, r"timeout_ns must be >= slop_ns"),
        ({"sources": CAMERAS, "slop_ns": 5, "stopped_after_ns": 0}, "stopped_after_ns"),
        ({"sources": CAMERAS, "slop_ns": 5, "max_lead_ns": 14}, r"max_lead_ns must be >= timeout"),
    ],
)
def test_invalid_arguments_raise_with_the_reason(arguments, message):
    with pytest.raises(ValueError, match=message):
        ApproximateTimeSync(**arguments)


def test_stamps_must_be_integers():
    sync = ApproximateTimeSync(CAMERAS, slop_ns=5 * MS)
    with pytest.raises(TypeError):
        sync.add("cam0", 1.5e12, None)
    with pytest.raises(TypeError):
        ApproximateTimeSync(CAMERAS, slop_ns=5e6)


# --- complete frames -----------------------------------------------------------------------


def test_complete_frames_with_jitter_give_one_set_per_frame_at_the_last_message():
    sync = ApproximateTimeSync(CAMERAS, slop_ns=5 * MS)
    frames = _frames(CAMERAS, 60, jitter_ns=2 * MS, seed=1)
    emitted = _feed(sync, [message for frame in frames for message in frame])

    assert len(emitted) == len(frames)
    for frame_index, (position, synced) in enumerate(emitted):
        # Low latency: the add that delivers a frame's last message returns its set.
        assert position == len(CAMERAS) * frame_index + len(CAMERAS) - 1
        assert synced.complete
        expected = {name: (stamp, item) for name, stamp, item in frames[frame_index]}
        assert synced.members == expected
        assert list(synced.members) == list(CAMERAS)
        assert synced.stamp_ns == min(stamp for stamp, _ in expected.values())
    assert sync.statistics.emitted_complete == 60
    assert sync.statistics.emitted_partial == 0
    assert sum(sync.pending().values()) == 0


def test_one_source_with_min_sources_one_emits_every_message_at_once():
    sync = ApproximateTimeSync(["only"], slop_ns=MS, min_sources=1)
    for frame in range(5):
        [synced] = sync.add("only", START + frame * PERIOD_30HZ, frame)
        assert synced.complete and synced.members == {"only": (START + frame * PERIOD_30HZ, frame)}


# --- partial sets --------------------------------------------------------------------------


def test_a_camera_that_stops_leaves_partial_sets_after_the_timeout():
    sync = ApproximateTimeSync(CAMERAS, slop_ns=5 * MS, min_sources=2)
    frames = _frames(CAMERAS, 40, jitter_ns=2 * MS, seed=2)
    messages = [m for i, frame in enumerate(frames) for m in frame if m[0] != "cam3" or i < 10]
    emitted = _feed(sync, messages)
    emitted += [(len(messages), synced) for synced in sync.flush()]

    assert [_frame_of(synced) for _, synced in emitted] == list(range(40))
    assert all(synced.complete for _, synced in emitted[:10])
    for position, synced in emitted[10:]:
        assert not synced.complete
        assert list(synced.members) == ["cam0", "cam1", "cam2"]
        if position < len(messages):
            # Returned by the first add whose stamp is more than the timeout past the set.
            assert messages[position][1] > synced.stamp_ns + sync.timeout_ns
            assert all(
                stamp <= synced.stamp_ns + sync.timeout_ns for _, stamp, _ in messages[:position]
            )
    assert sync.statistics.emitted_partial == 30
    assert sync.statistics.missing_by_source == {"cam0": 0, "cam1": 0, "cam2": 0, "cam3": 30}


def test_stopped_after_lets_sets_stop_waiting_for_a_quiet_camera():
    stopped_after = 3 * PERIOD_30HZ
    sync = ApproximateTimeSync(CAMERAS, slop_ns=5 * MS, stopped_after_ns=stopped_after)
    frames = _frames(CAMERAS, 30, jitter_ns=2 * MS, seed=3)
    messages = [m for i, frame in enumerate(frames) for m in frame if m[0] != "cam3" or i < 10]
    emitted = _feed(sync, messages)

    assert [_frame_of(synced) for _, synced in emitted] == list(range(30))
    last_cam3 = max(stamp for name, stamp, _ in messages if name == "cam3")
    released_at_once = 0
    for position, synced in emitted[10:]:
        assert not synced.complete
        if synced.stamp_ns - stopped_after > last_cam3:
            # cam3 is presumed stopped: the last live camera's message releases the set.
            frame = _frame_of(synced)
            assert position == 10 * 4 + (frame - 10) * 3 + 2
            released_at_once += 1
    assert released_at_once >= 15
    assert sum(sync.pending().values()) == 0

    # cam3 comes back. Its first frame may miss its set (if its message is the frame's last,
    # the set left without it); from then on the sets wait for it again.
    resumed = [m for frame in _frames(CAMERAS, 40, jitter_ns=2 * MS, seed=3)[30:] for m in frame]
    resumed_sets = [synced for _, synced in _feed(sync, resumed)]
    assert [_frame_of(synced) for synced in resumed_sets] == list(range(30, 40))
    assert all(synced.complete for synced in resumed_sets[1:])


def test_a_partial_set_leaves_only_once_a_stamp_is_more_than_the_timeout_past_it():
    sync = ApproximateTimeSync(("a", "b", "c"), slop_ns=5 * MS, timeout_ns=12 * MS)
    sync.add("a", START, "a0")
    sync.add("b", START + MS, "b0")
    assert sync.add("a", START + 12 * MS, "a1") == []  # exactly the timeout: c may still come
    [synced] = sync.add("b", START + 12 * MS + 1, "b1")
    assert synced.members == {"a": (START, "a0"), "b": (START + MS, "b0")}
    assert not synced.complete


def test_a_dropped_frame_of_one_camera_gives_that_frames_partial_set():
    sync = ApproximateTimeSync(CAMERAS, slop_ns=5 * MS)
    frames = _frames(CAMERAS, 20, jitter_ns=2 * MS, seed=4)
    messages = [m for i, frame in enumerate(frames) for m in frame if (m[0], i) != ("cam1", 7)]
    emitted = [synced for _, synced in _feed(sync, messages)]

    assert [_frame_of(synced) for synced in emitted] == list(range(20))
    assert [synced.complete for synced in emitted] == [i != 7 for i in range(20)]
    assert "cam1" not in emitted[7].members and len(emitted[7].members) == 3
    assert sync.statistics.missing_by_source["cam1"] == 1


def test_different_rates_give_sets_at_common_frames_only_when_all_are_required():
    sync = ApproximateTimeSync(["fast", "slow"], slop_ns=5 * MS, min_sources=2)
    messages = []
    for frame in range(30):
        stamp = START + frame * PERIOD_30HZ
        messages.append(("fast", stamp + 1 * MS, ("fast", frame)))
        if frame % 2 == 0:
            messages.append(("slow", stamp - 1 * MS, ("slow", frame)))
    emitted = [synced for _, synced in _feed(sync, messages)] + sync.flush()

    assert [_frame_of(synced) for synced in emitted] == list(range(0, 30, 2))
    assert all(synced.complete for synced in emitted)
    assert sync.statistics.dropped_unmatched == 15  # the fast camera's odd frames


def test_different_rates_give_partial_sets_between_common_frames():
    sources = ("fast_a", "fast_b", "slow")
    sync = ApproximateTimeSync(sources, slop_ns=5 * MS, min_sources=2)
    messages = []
    for frame in range(30):
        stamp = START + frame * PERIOD_30HZ
        messages += [("fast_a", stamp, ("a", frame)), ("fast_b", stamp + MS, ("b", frame))]
        if frame % 2 == 0:
            messages.append(("slow", stamp + 2 * MS, ("slow", frame)))
    emitted = [synced for _, synced in _feed(sync, messages)] + sync.flush()

    assert [_frame_of(synced) for synced in emitted] == list(range(30))
    assert [synced.complete for synced in emitted] == [frame % 2 == 0 for frame in range(30)]
    assert sync.statistics.dropped_unmatched == 0


# --- rejections and bounds -----------------------------------------------------------------


def test_out_of_order_and_late_stamps_are_rejected_and_counted():
    sync = ApproximateTimeSync(("a", "b", "c", "d"), slop_ns=5 * MS, min_sources=2)
    assert sync.add("a", START, "a0") == []
    assert sync.add("a", START, "again") == []  # not newer than a's previous stamp
    assert sync.add("a", START - MS, "older") == []
    assert sync.statistics.rejected_out_of_order == 2

    sync.add("b", START + MS, "b0")
    # c and d are silent: the set times out on a stamp more than 15 ms after it.
    [first] = sync.add("a", START + 20 * MS, "a1")
    assert first.members == {"a": (START, "a0"), "b": (START + MS, "b0")}
    assert sync.add("c", START + 2 * MS, "c0") == []  # in the decided window, c was missing
    assert sync.add("d", START - 10 * MS, "d-1") == []  # older than the decided set
    assert sync.statistics.rejected_late == 2
    assert sync.statistics.rejected_out_of_order == 2

    assert sync.add("c", START + 21 * MS, "c1") == []
    assert sync.add("d", START + 19 * MS, "d0") == []
    [second] = sync.add("b", START + 22 * MS, "b1")
    assert second.complete
    assert second.members["c"] == (START + 21 * MS, "c1")
    assert second.stamp_ns == START + 19 * MS
    assert sync.statistics.received == 10
    assert _accounted(sync, [first, second]) == 10


DAY = 86_400 * 10**9


@pytest.mark.parametrize("bad_stamp", [START + DAY, START + 10**18])
def test_a_stamp_far_ahead_of_the_other_cameras_is_rejected_and_moves_no_clock(bad_stamp):
    sync = ApproximateTimeSync(("a", "b", "c"), slop_ns=5 * MS, max_lead_ns=5_000 * MS)
    frames = _frames(("a", "b", "c"), 20, MS, seed=3)
    sets = [synced for _, synced in _feed(sync, [m for frame in frames[:10] for m in frame])]
    assert sync.add("b", bad_stamp, ("b", "future")) == []
    assert sync.last_rejection == "implausible"
    assert sync.statistics.rejected_implausible == 1
    sets += [synced for _, synced in _feed(sync, [m for frame in frames[10:] for m in frame])]
    assert [_frame_of(synced) for synced in sets] == list(range(20))
    assert all(synced.complete for synced in sets) and sync.last_rejection is None
    assert _accounted(sync, sets) == sync.statistics.received


def test_a_jump_of_the_whole_rigs_clock_is_accepted_once_two_cameras_agree():
    sync = ApproximateTimeSync(("a", "b", "c"), slop_ns=5 * MS, max_lead_ns=5_000 * MS)
    before = _frames(("a", "b", "c"), 5, MS, seed=4)
    after = _frames(("a", "b", "c"), 10, MS, seed=5)
    jumped = [[(name, stamp + DAY, item) for name, stamp, item in frame] for frame in after]
    sets = [synced for _, synced in _feed(sync, [m for frame in before for m in frame])]
    sets += [synced for _, synced in _feed(sync, [m for frame in jumped for m in frame])]
    # only the first message after the jump is lost: the second camera confirms the new time
    assert sync.statistics.rejected_implausible == 1
    assert [_frame_of(synced) for synced in sets] == list(range(5)) + list(range(10))
    assert sum(synced.complete for synced in sets) == 14


class _Clock:
    """The arrivals' clock, moved by hand: nanoseconds."""

    def __init__(self):
        self.now = 0

    def __call__(self) -> int:
        return self.now


def _lagging_delivery(frames, lagging: str, lag_frames: int):
    """Per instant, the (source, stamp, item) the node gets when ``lagging``'s messages fall
    behind the others' (one every other frame, until ``lag_frames`` frames behind: a backlog
    handed over late), keep that lag, and the rest come at the end."""
    on_time = [[m for m in frame if m[0] != lagging] for frame in frames]
    late = [m for frame in frames for m in frame if m[0] == lagging]
    deliveries, sent = [], 0
    for number, messages in enumerate(on_time):
        if number >= 2 * lag_frames or number % 2 == 0:
            messages = messages + late[sent : sent + 1]
            sent += 1
        deliveries.append(messages)
    deliveries.append(late[sent:])
    return deliveries


def _feed_in_time(sync, deliveries, clock: _Clock, period_ns: int = PERIOD_30HZ):
    """Each delivery's messages at one instant, ``period_ns`` of the clock apart."""
    sets = []
    for messages in deliveries:
        clock.now += period_ns
        for source, stamp, item in messages:
            sets += sync.add(source, stamp, item)
    return sets


@pytest.mark.parametrize("grace_ms", [None, 500])
def test_a_camera_delivered_a_second_late_joins_its_sets_within_the_arrival_grace(grace_ms):
    """cam3's pose2d fall 30 frames (1 s of stamps) behind the others' and stay so: by the
    stamps alone its sets time out and its messages are refused as late; with the grace every
    set is complete."""
    clock = _Clock()
    sync = ApproximateTimeSync(
        CAMERAS,
        slop_ns=15 * MS,
        timeout_ns=100 * MS,
        stopped_after_ns=100 * MS,
        max_buffer=64,
        arrival_grace_ns=None if grace_ms is None else grace_ms * MS,
        clock=clock,
    )
    frames = _frames(CAMERAS, 90, jitter_ns=2 * MS, seed=7)
    sets = _feed_in_time(sync, frames[:10], clock)  # all in step at first
    sets += _feed_in_time(sync, _lagging_delivery(frames[10:], "cam3", 30), clock)
    assert [_frame_of(synced) for synced in sets] == list(range(90))
    if grace_ms is None:
        assert sync.statistics.rejected_late > 40
    else:
        assert all(synced.complete for synced in sets)
        assert sync.statistics.rejected_late == 0
    assert _accounted(sync, sets) == sync.statistics.received


def test_a_camera_that_stops_holds_its_sets_for_the_arrival_grace_only():
    clock = _Clock()
    grace = 200 * MS
    sync = ApproximateTimeSync(CAMERAS, slop_ns=5 * MS, arrival_grace_ns=grace, clock=clock)
    frames = _frames(CAMERAS, 40, jitter_ns=2 * MS, seed=8)
    stopped = [[m for m in frame if m[0] != "cam3" or number < 10] for number, frame in
               enumerate(frames)]  # fmt: skip
    released_at = {}
    for messages in stopped:
        clock.now += PERIOD_30HZ
        for source, stamp, item in messages:
            for synced in sync.add(source, stamp, item):
                released_at[_frame_of(synced)] = clock.now
    last_cam3 = 10 * PERIOD_30HZ  # the clock at cam3's last message
    assert sorted(released_at)[:30] == list(range(30))
    # by the stamps alone frame 10 would have left at frame 14 (100 ms of stamps later); the
    # grace holds it until cam3 has been silent for 200 ms, then the stamps decide again
    assert released_at[10] == last_cam3 + 7 * PERIOD_30HZ  # the first instant past the grace
    assert {released_at[frame] for frame in range(10, 16)} == {released_at[10]}
    # then each frame leaves with the next frame's first message, as by the stamps alone
    assert all(released_at[frame] == (frame + 2) * PERIOD_30HZ for frame in range(16, 39))
    assert sync.statistics.missing_by_source["cam3"] >= 25


def test_poll_decides_the_sets_held_for_a_camera_once_the_input_paused_past_the_grace():
    clock = _Clock()
    sync = ApproximateTimeSync(
        ("a", "b"), slop_ns=5 * MS, min_sources=1, arrival_grace_ns=200 * MS, clock=clock
    )
    sync.add("a", START, "a0")
    sync.add("b", START + MS, "b0")
    assert sync.add("a", START + PERIOD_30HZ, "a1") == []  # b's frame 1 may still come
    assert sync.add("a", START + 2 * PERIOD_30HZ, "a2") == []
    clock.now += 200 * MS
    assert sync.poll() == []  # within the grace
    clock.now += 1
    [first] = sync.poll()
    assert first.members == {"a": (START + PERIOD_30HZ, "a1")} and not first.complete
    assert sync.pending() == {"a": 1, "b": 0}  # a2 waits for the stamps' timeout, as ever


def test_a_full_buffer_ends_the_arrival_grace():
    """A replay faster than the grace (the clock stands still): a stopped camera is waited for
    until a buffer fills, then the sets leave by the stamps, and no message overflows."""
    clock = _Clock()
    sync = ApproximateTimeSync(
        CAMERAS, slop_ns=5 * MS, max_buffer=16, arrival_grace_ns=10**12, clock=clock
    )
    frames = _frames(CAMERAS, 60, jitter_ns=2 * MS, seed=9)
    messages = [m for i, frame in enumerate(frames) for m in frame if m[0] != "cam3" or i < 10]
    sets = [synced for _, synced in _feed(sync, messages)] + sync.flush()
    assert [_frame_of(synced) for synced in sets] == list(range(60))
    assert sync.statistics.dropped_overflow == 0
    assert _accounted(sync, sets) == sync.statistics.received


def test_a_flooding_source_keeps_its_buffer_bounded():
    sync = ApproximateTimeSync(("flood", "quiet"), slop_ns=MS, max_buffer=8, timeout_ns=10**9)
    for step in range(100):
        assert sync.add("flood", START + step * 1000, step) == []
        assert sync.pending()["flood"] <= 8
    assert sync.pending() == {"flood": 8, "quiet": 0}
    assert sync.statistics.dropped_overflow == 92

    [synced] = sync.add("quiet", START + 92 * 1000 + 10, "q")
    assert synced.members == {"flood": (START + 92 * 1000, 92), "quiet": (START + 92_010, "q")}
    assert sync.flush() == []  # the rest of the flood has no partner
    assert sync.statistics.dropped_unmatched == 7
    assert _accounted(sync, [synced]) == sync.statistics.received == 101


def test_flush_emits_the_remainder_and_empties_the_buffers():
    sync = ApproximateTimeSync(CAMERAS, slop_ns=5 * MS, min_sources=3)
    frames = _frames(CAMERAS, 3, jitter_ns=2 * MS, seed=5)
    emitted = _feed(sync, frames[0] + frames[1] + [m for m in frames[2] if m[0] != "cam2"])
    assert [_frame_of(synced) for _, synced in emitted] == [0, 1]

    [last] = sync.flush()
    assert _frame_of(last) == 2 and not last.complete
    assert set(last.members) == {"cam0", "cam1", "cam3"}
    assert sum(sync.pending().values()) == 0
    assert sync.flush() == []

    sync.add("cam0", START + 10 * PERIOD_30HZ, "alone")
    assert sync.flush() == []  # one member is below min_sources
    assert sync.statistics.dropped_unmatched == 1


def test_reset_accepts_stamps_from_before_a_jump_back_in_time():
    sync = ApproximateTimeSync(("a", "b"), slop_ns=5 * MS)
    assert len(sync.add("b", START + MS, 0) + sync.add("a", START, 0)) == 1
    sync.add("a", START + PERIOD_30HZ, 1)
    assert sync.add("a", START - PERIOD_30HZ, "looped") == []
    assert sync.statistics.rejected_out_of_order == 1

    assert sync.reset() == []  # frame 1 of a alone cannot make a set of two
    assert sync.add("a", START, "again") == []
    [synced] = sync.add("b", START + MS, "again")
    assert synced.members == {"a": (START, "again"), "b": (START + MS, "again")}


# --- invariants ----------------------------------------------------------------------------

_SOURCES = ("a", "b", "c", "d")


@settings(max_examples=150, deadline=None)
@given(
    steps=st.lists(
        st.tuples(st.integers(0, 3), st.integers(0, 20), st.integers(-10, 10), st.booleans()),
        max_size=120,
    ),
    slop=st.integers(1, 30),
    timeout_extra=st.integers(0, 60),
    min_sources=st.integers(1, 4),
    max_buffer=st.integers(1, 6),
    stopped_after=st.one_of(st.none(), st.integers(1, 200)),
    lead_extra=st.one_of(st.none(), st.integers(0, 100)),
    grace=st.one_of(st.none(), st.integers(1, 100)),
)
def test_invariants_hold_for_any_sequence(
    steps, slop, timeout_extra, min_sources, max_buffer, stopped_after, lead_extra, grace
):
    """Each step advances a shared clock and adds a message stamped near it (repeated or older
    stamps included), or flushes (one step in 16); the clock is the arrivals' clock too."""
    clock = 0
    sync = ApproximateTimeSync(
        _SOURCES,
        slop_ns=slop,
        min_sources=min_sources,
        max_buffer=max_buffer,
        timeout_ns=slop + timeout_extra,
        stopped_after_ns=stopped_after,
        max_lead_ns=None if lead_extra is None else slop + timeout_extra + lead_extra,
        arrival_grace_ns=grace,
        clock=lambda: clock,
    )
    received = 0
    sets: list[SyncedSet] = []
    for number, (source_index, advance, jitter, flush) in enumerate(steps):
        if flush and advance == 0:
            sets += sync.flush()
            assert sum(sync.pending().values()) == 0
            continue
        clock += advance
        source = _SOURCES[source_index]
        # The item records what was sent, so that a set's members can be checked against it.
        sets += sync.add(source, clock + jitter, (number, source, clock + jitter))
        received += 1
        assert all(count <= max_buffer for count in sync.pending().values())
    sets += sync.flush()

    assert sync.statistics.received == received
    used = [item[0] for synced in sets for _, item in synced.members.values()]
    assert len(used) == len(set(used)), "a message is in two sets"
    stamps = [synced.stamp_ns for synced in sets]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    for synced in sets:
        member_stamps = [stamp for stamp, _ in synced.members.values()]
        assert synced.stamp_ns == min(member_stamps)
        assert max(member_stamps) - min(member_stamps) <= slop
        assert len(synced.members) >= min_sources
        assert synced.complete == (len(synced.members) == len(_SOURCES))
        for source, (stamp, item) in synced.members.items():
            assert item[1:] == (source, stamp)
    assert sum(sync.pending().values()) == 0
    assert _accounted(sync, sets) == sync.statistics.received


@settings(max_examples=60, deadline=None)
@given(
    n_frames=st.integers(1, 25),
    jitter=st.integers(0, 2 * MS),
    seed=st.integers(0, 2**32 - 1),
    n_sources=st.integers(1, 8),
)
def test_frames_within_the_slop_are_never_split_or_delayed(n_frames, jitter, seed, n_sources):
    """With a frame's spread <= slop and frames in order, every frame is one complete set,
    returned by the add of its last message."""
    sources = [f"cam{i}" for i in range(n_sources)]
    sync = ApproximateTimeSync(sources, slop_ns=4 * MS, min_sources=1)
    frames = _frames(sources, n_frames, jitter_ns=jitter, seed=seed)
    emitted = _feed(sync, [message for frame in frames for message in frame])
    assert [(position, _frame_of(synced)) for position, synced in emitted] == [
        (n_sources * frame + n_sources - 1, frame) for frame in range(n_frames)
    ]
    assert all(synced.complete for _, synced in emitted)


def test_a_recording_synchronises_as_the_live_synchroniser_would():
    # b's 110 and a's 100 are one frame; c's 205 joins a's 200; b's 500 has no partner
    recording = {"a": {200: "a2", 100: "a1"}, "b": {110: "b1", 500: "b5"}, "c": {205: "c2"}}
    sets = synchronise_recording(recording, slop_ns=20, min_sources=2)
    assert [s.stamp_ns for s in sets] == [100, 200]
    assert {name: item for name, (_, item) in sets[0].members.items()} == {"a": "a1", "b": "b1"}
    assert {name: item for name, (_, item) in sets[1].members.items()} == {"a": "a2", "c": "c2"}


def test_a_jump_back_in_time_starts_over_instead_of_refusing_the_rest():
    # two cameras, a recording of stamps 0..4 s played twice (ros2 bag play --loop)
    sync = ApproximateTimeSync(["a", "b"], slop_ns=10, min_sources=2, jump_back_ns=1_000)
    refused = ApproximateTimeSync(["a", "b"], slop_ns=10, min_sources=2)
    stamps = [0, 2_000, 4_000]
    sets, old_sets = [], []
    for _ in range(2):
        for stamp in stamps:
            for source in ("a", "b"):
                sets += sync.add(source, stamp + (source == "b"), (source, stamp))
                old_sets += refused.add(source, stamp + (source == "b"), (source, stamp))
    sets += sync.flush()
    old_sets += refused.flush()
    # a's first stamp of the second pass is refused, b's confirms the jump: one frame lost
    assert [s.stamp_ns for s in sets] == stamps + stamps[1:]
    assert sync.statistics.time_jumps == 1 and sync.statistics.rejected_out_of_order == 1
    # without it, the second pass is refused as out of order
    assert [s.stamp_ns for s in old_sets] == stamps
    assert refused.statistics.rejected_out_of_order == 6


def test_one_stray_stamp_in_the_past_moves_nothing():
    sync = ApproximateTimeSync(["a", "b"], slop_ns=10, min_sources=2, jump_back_ns=1_000)
    sets = []
    for stamp in (10_000, 12_000):
        sets += sync.add("a", stamp, "a") + sync.add("b", stamp + 1, "b")
    sets += sync.add("a", 5, "a")  # a bogus stamp from 1970
    assert sync.last_rejection == "out_of_order"
    for stamp in (14_000, 16_000):
        sets += sync.add("a", stamp, "a") + sync.add("b", stamp + 1, "b")
    sets += sync.flush()
    assert [s.stamp_ns for s in sets] == [10_000, 12_000, 14_000, 16_000]
    assert sync.statistics.time_jumps == 0


def test_one_source_confirms_its_own_jump_back_with_its_next_stamp():
    sync = ApproximateTimeSync(["a"], slop_ns=10, min_sources=1, jump_back_ns=1_000)
    sync.add("a", 50_000, "old")
    assert sync.add("a", 100, "new") == [] and sync.last_rejection == "out_of_order"
    sets = sync.add("a", 200, "new") + sync.flush()
    assert [s.stamp_ns for s in sets] == [200] and sync.statistics.time_jumps == 1


def test_a_small_step_back_is_still_out_of_order():
    sync = ApproximateTimeSync(["a", "b"], slop_ns=10, min_sources=2, jump_back_ns=1_000)
    sync.add("a", 5_000, "a")
    assert sync.add("a", 4_500, "a") == [] and sync.last_rejection == "out_of_order"
    assert sync.statistics.time_jumps == 0
    with pytest.raises(ValueError, match="jump_back_ns"):
        ApproximateTimeSync(["a", "b"], slop_ns=10, jump_back_ns=0)
