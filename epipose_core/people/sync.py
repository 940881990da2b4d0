"""Approximate-time synchronisation of per-source messages into sets, for multi-camera nodes.

Each camera publishes one message per frame, stamped by its driver in integer nanoseconds. The
stamps of one frame differ by a few milliseconds of jitter, cameras may run at different rates,
drop frames, arrive out of order relative to each other, or stop. :class:`ApproximateTimeSync`
groups the messages into :class:`SyncedSet` objects, one per frame.

Semantics (``slop`` is ``slop_ns``, ``timeout`` is ``timeout_ns``):

- The candidate set is anchored at the oldest buffered message, stamp ``t0``; it takes, from
  each source, that source's oldest buffered message stamped in ``[t0, t0 + slop]``. So every set
  spans at most ``slop``: all members lie in ``[set.stamp_ns, set.stamp_ns + slop]`` and
  ``set.stamp_ns`` is the earliest member's stamp.
- A source missing from the candidate is *settled* once it can no longer contribute: it has sent a
  message stamped after ``t0 + slop`` (stamps per source only increase), or it is presumed
  stopped (silent for more than ``stopped_after_ns`` before ``t0``, when that is set).
- The candidate is decided as soon as every source is present or settled, which is in the very
  ``add`` that delivers a frame's last message; otherwise once the newest stamp accepted from
  any source is more than ``timeout`` past ``t0``. Time here is the stamps' time, not the wall
  clock, so a bag replayed at any speed (in the same order) gives the same sets.
- A decided candidate with at least ``min_sources`` members is emitted (``complete`` when every
  source is in it); with fewer, its messages are dropped and counted. Either way its messages
  are used up: a message is in at most one set, and sets come out in strictly increasing stamp
  order.
- A message is rejected and counted, never raised, when its stamp is not newer than the last one
  received from its source (out of order), or when it could only join a decided candidate: it is
  not newer than the last decided ``t0``, or it lies within that candidate's window but its
  source was missing from it (late: it arrived after the candidate timed out).
- Each source buffers at most ``max_buffer`` messages; beyond that its oldest is dropped and
  counted, so memory stays bounded when one source floods or its clock runs ahead.
- With ``max_lead_ns`` set, a message stamped more than that ahead of the newest stamp accepted
  from any *other* source is rejected as implausible and counted, without moving any clock: one
  message stamped a day ahead would otherwise make every later set of the real time late. A
  real jump of the rig's clock is accepted as soon as messages from ``min(2, len(sources))``
  sources agree on it (each within ``max_lead_ns`` of the other's rejected stamp); before
  another source has been heard there is nothing to compare with, and every stamp is taken.
- With ``jump_back_ns`` set, a message stamped more than that before its source's newest is
  refused as out of order, and remembered: once a second message confirms the jump (another
  source's, or the same source's next, within ``jump_back_ns`` of it), time went back (a looped
  or replayed bag, a restarted simulation). The synchroniser then flushes, forgets every stamp
  (:meth:`ApproximateTimeSync.reset`), counts it in ``time_jumps`` and takes the confirming
  message, instead of refusing the rest of the recording. One stray stamp in the past moves
  nothing.
- With ``arrival_grace_ns`` set, a missing source that is still arriving holds the candidate
  past ``timeout``: its latest message came less than ``arrival_grace_ns`` ago by ``clock``
  (the host's monotonic clock, not the stamps), so it is behind, not gone. A camera whose
  messages are delivered late (a busy node, a slow link, DDS handing over one camera's backlog
  seconds of stamps after another's) then joins its sets instead of being refused as late. The
  hold ends when that source moves past the window, falls silent for the grace, or any source's
  buffer is full (from then on ``timeout`` decides, as without the grace): so memory stays
  bounded, and a camera that stops delays its next sets by the grace at most (none once it is
  presumed stopped). Delivered in stamp order, a recording gives the same sets with the grace
  as without, some of them later. When the input pauses, :meth:`ApproximateTimeSync.poll`
  decides the sets whose grace has run out.

Choosing the parameters: ``slop`` must cover the spread of one frame's stamps (about twice the
jitter's amplitude) and stay below half the shortest frame period, so that neighbouring frames
are never mixed. ``timeout`` bounds how late a message may arrive, measured in the stamps of the
other sources' messages; a partial set waits for it, so when a camera stops every later set
waits roughly one frame period for the next frame's stamps, unless ``stopped_after_ns`` (longer
than the slowest source's period plus the dropped frames to tolerate) lets sets stop waiting for
a source that has gone quiet. All sources must stamp with one clock. After a jump back in time
(a looped bag, a restarted simulation) call :meth:`ApproximateTimeSync.reset`.

Cost: ``add`` is O(number of sources) plus O(number of sources) per set it decides.
"""

from __future__ import annotations

import operator
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

__all__ = ["SyncedSet", "SyncStatistics", "ApproximateTimeSync", "synchronise_recording"]


@dataclass(frozen=True)
class SyncedSet:
    """One synchronised set of messages.

    Attributes:
        stamp_ns: the set's reference stamp in nanoseconds: the earliest member's stamp. Every
            member's stamp lies in ``[stamp_ns, stamp_ns + slop_ns]``.
        members: source name -> (stamp in nanoseconds, item) for each source in the set, in the
            synchroniser's source order.
        complete: True when every source of the synchroniser is a member.
    """

    stamp_ns: int
    members: dict[str, tuple[int, object]]
    complete: bool


@dataclass
class SyncStatistics:
    """Counters of what an :class:`ApproximateTimeSync` did with the messages it was given.

    Every received message ends up in exactly one place, so ``received`` equals the members of
    all emitted sets plus ``dropped_overflow + dropped_unmatched + rejected_out_of_order +
    rejected_late + rejected_implausible`` plus the messages still buffered.

    Attributes:
        received: messages passed to ``add``.
        emitted_complete: sets emitted with every source.
        emitted_partial: sets emitted with at least ``min_sources`` but not all sources.
        dropped_overflow: messages dropped because their source's buffer was full.
        dropped_unmatched: messages dropped because their set had fewer than ``min_sources``.
        rejected_out_of_order: messages not newer than the previous one from their source.
        rejected_late: messages that could only have joined a set already decided.
        rejected_implausible: messages stamped more than ``max_lead_ns`` ahead of the other
            sources.
        time_jumps: jumps back in time the synchroniser started over after (``jump_back_ns``).
        missing_by_source: source name -> number of emitted partial sets it was missing from.
    """

    received: int = 0
    emitted_complete: int = 0
    emitted_partial: int = 0
    dropped_overflow: int = 0
    dropped_unmatched: int = 0
    rejected_out_of_order: int = 0
    rejected_late: int = 0
    rejected_implausible: int = 0
    time_jumps: int = 0
    missing_by_source: dict[str, int] = field(default_factory=dict)


class ApproximateTimeSync:
    """Groups messages from named sources into sets of nearly simultaneous stamps.

    See the module docstring for the exact semantics.

    Args:
        sources: the source names (e.g. camera names), unique, at least one.
        slop_ns: the widest spread of stamps within one set, in nanoseconds, > 0.
        min_sources: the fewest members a set may have to be emitted, 1..len(sources).
        max_buffer: the most messages buffered per source, >= 1.
        timeout_ns: how far, in nanoseconds, the newest accepted stamp must pass a set's stamp
            before the set is emitted without its missing sources; >= slop_ns, default
            3 * slop_ns.
        stopped_after_ns: when set, a source whose newest stamp is more than this many
            nanoseconds older than a set's stamp is presumed stopped and sets no longer wait
            for it (until it sends again); > 0. None (the default) waits for ``timeout_ns``.
        max_lead_ns: when set, how far a stamp may lead the other sources' newest before it
            is rejected as implausible; >= timeout_ns. None (the default) takes any stamp.
        jump_back_ns: when set, how far a stamp may fall behind its source's newest before it
            is taken as a jump back in time and the synchroniser starts over; > 0. None (the
            default) rejects every such stamp as out of order.
        arrival_grace_ns: when set, how recently (by ``clock``) a missing source must have
            delivered a message for a set to wait for it beyond ``timeout_ns``; > 0. None (the
            default) waits by the stamps alone.
        clock: the time of arrival in integer nanoseconds, for ``arrival_grace_ns``.

    Attributes:
        last_rejection: why the latest :meth:`add` rejected its message ('out_of_order',
            'late' or 'implausible'), None when it was accepted.

    Raises:
        ValueError: for an invalid argument, with the reason.
    """

    def __init__(
        self,
        sources: Sequence[str],
        slop_ns: int,
        min_sources: int = 2,
        max_buffer: int = 32,
        timeout_ns: int | None = None,
        stopped_after_ns: int | None = None,
        max_lead_ns: int | None = None,
        jump_back_ns: int | None = None,
        arrival_grace_ns: int | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
    ):
        names = tuple(sources)
        if not names:
            raise ValueError("sources must name at least one source")
        duplicates = sorted({name for name in names if names.count(name) > 1})
        if duplicates:
            raise ValueError(f"sources must be unique, repeated: {duplicates}")
        slop_ns = operator.index(slop_ns)
        if slop_ns <= 0:
            raise ValueError(f"slop_ns must be > 0 nanoseconds, got {slop_ns}")
        min_sources = operator.index(min_sources)
        if not 1 <= min_sources <= len(names):
            raise ValueError(
                f"min_sources must be between 1 and the {len(names)} sources, got {min_sources}"
            )
        max_buffer = operator.index(max_buffer)
        if max_buffer < 1:
            raise ValueError(f"max_buffer must be >= 1 message, got {max_buffer}")
        timeout_ns = 3 * slop_ns if timeout_ns is None else operator.index(timeout_ns)
        if timeout_ns < slop_ns:
            # A set's window must be closed before the set may give up on its missing sources.
            raise ValueError(f"timeout_ns must be >= slop_ns ({slop_ns} ns), got {timeout_ns} ns")
        if stopped_after_ns is not None:
            stopped_after_ns = operator.index(stopped_after_ns)
            if stopped_after_ns <= 0:
                raise ValueError(f"stopped_after_ns must be > 0 or None, got {stopped_after_ns}")
        if max_lead_ns is not None:
            max_lead_ns = operator.index(max_lead_ns)
            if max_lead_ns < timeout_ns:
                # Any lead a set may wait for must be plausible.
                raise ValueError(
                    f"max_lead_ns must be >= timeout_ns ({timeout_ns} ns) or None, "
                    f"got {max_lead_ns}"
                )

        if jump_back_ns is not None:
            jump_back_ns = operator.index(jump_back_ns)
            if jump_back_ns <= 0:
                raise ValueError(f"jump_back_ns must be > 0 or None, got {jump_back_ns}")
        if arrival_grace_ns is not None:
            arrival_grace_ns = operator.index(arrival_grace_ns)
            if arrival_grace_ns <= 0:
                raise ValueError(f"arrival_grace_ns must be > 0 or None, got {arrival_grace_ns}")

        self.sources: tuple[str, ...] = names
        self.slop_ns: int = slop_ns
        self.min_sources: int = min_sources
        self.max_buffer: int = max_buffer
        self.timeout_ns: int = timeout_ns
        self.stopped_after_ns: int | None = stopped_after_ns
        self.max_lead_ns: int | None = max_lead_ns
        self.jump_back_ns: int | None = jump_back_ns
        self.arrival_grace_ns: int | None = arrival_grace_ns
        self._clock = clock
        self.last_rejection: str | None = None
        self.statistics = SyncStatistics(missing_by_source=dict.fromkeys(names, 0))

        self._index = {name: position for position, name in enumerate(names)}
        self._buffers: list[deque[tuple[int, object]]] = [deque() for _ in names]
        self._forget_stamps()

    def _forget_stamps(self) -> None:
        # Per source, the newest stamp received (accepted or rejected late): later stamps from
        # that source must be newer, which is what lets a missing source count as settled.
        self._newest: list[int | None] = [None] * len(self.sources)
        # Per source, the stamp of its latest message rejected as implausible: a second source
        # near it confirms a jump of the rig's clock.
        self._implausible: list[int | None] = [None] * len(self.sources)
        # Per source, the stamp of its latest message far behind its newest (jump_back_ns): a
        # second message near it confirms that time went back.
        self._jumped_back: list[int | None] = [None] * len(self.sources)
        # Per source, when (by the clock) its latest message in order arrived.
        self._arrived: list[int | None] = [None] * len(self.sources)
        self._newest_accepted: int | None = None
        # Sources never heard from count as silent since the first stamp, so that a camera that
        # never comes up can be presumed stopped too.
        self._first_accepted: int | None = None
        self._decided_stamp: int | None = None
        self._decided_members: frozenset[int] = frozenset()

    def pending(self) -> dict[str, int]:
        """Source name -> number of messages buffered, waiting for a set."""
        return {name: len(buffer) for name, buffer in zip(self.sources, self._buffers)}

    def add(self, source: str, stamp_ns: int, item: object) -> list[SyncedSet]:
        """Add one message and return the sets it lets the synchroniser decide.

        Args:
            source: the message's source, one of ``sources``.
            stamp_ns: the message's stamp in nanoseconds (an integer).
            item: the message or anything the caller wants back in the set.

        Returns:
            The emitted sets in stamp order, often empty; the set that this message completes
            is among them.

        Raises:
            ValueError: if ``source`` is not one of ``sources``.
            TypeError: if ``stamp_ns`` is not an integer.
        """
        index = self._index.get(source)
        if index is None:
            raise ValueError(f"unknown source {source!r}; the sources are {list(self.sources)}")
        stamp = operator.index(stamp_ns)
        statistics = self.statistics
        statistics.received += 1
        self.last_rejection = None

        newest = self._newest[index]
        if newest is not None and stamp <= newest:
            if self._confirms_jump_back(index, stamp, newest):
                statistics.time_jumps += 1
                statistics.received -= 1  # counted again below, as the new time's first
                return self.reset() + self.add(source, stamp, item)
            statistics.rejected_out_of_order += 1
            self.last_rejection = "out_of_order"
            return []
        if self.max_lead_ns is not None and self._implausible_lead(index, stamp, self.max_lead_ns):
            statistics.rejected_implausible += 1
            self.last_rejection = "implausible"
            return []
        self._newest[index] = stamp
        if self.arrival_grace_ns is not None:
            self._arrived[index] = self._clock()

        decided = self._decided_stamp
        if decided is not None and (
            stamp <= decided
            or (stamp <= decided + self.slop_ns and index not in self._decided_members)
        ):
            statistics.rejected_late += 1
            self.last_rejection = "late"
            return []

        buffer = self._buffers[index]
        buffer.append((stamp, item))
        if len(buffer) > self.max_buffer:
            buffer.popleft()
            statistics.dropped_overflow += 1
        if self._newest_accepted is None or stamp > self._newest_accepted:
            self._newest_accepted = stamp
        if self._first_accepted is None:
            self._first_accepted = stamp
        return self._decide(force=False)

    def _confirms_jump_back(self, index: int, stamp: int, newest: int) -> bool:
        """Whether ``stamp``, far behind its source's ``newest``, confirms an earlier far-back
        stamp (another source's, or this source's own before it); remembers it otherwise."""
        window = self.jump_back_ns
        if window is None or newest - stamp <= window:
            return False
        confirmed = any(
            jumped is not None
            and abs(stamp - jumped) <= window
            and (position != index or stamp > jumped)
            for position, jumped in enumerate(self._jumped_back)
        )
        self._jumped_back[index] = stamp
        return confirmed

    def _implausible_lead(self, index: int, stamp: int, max_lead_ns: int) -> bool:
        """Whether ``stamp`` leads every other source by more than ``max_lead_ns`` with no
        other source to confirm it; remembers it for the confirmation of a real jump."""
        others = [
            newest
            for position, newest in enumerate(self._newest)
            if position != index and newest is not None
        ]
        if not others or stamp <= max(others) + max_lead_ns:
            return False
        confirmed = any(
            rejected is not None and abs(stamp - rejected) <= max_lead_ns
            for position, rejected in enumerate(self._implausible)
            if position != index
        )
        if confirmed:
            self._implausible = [None] * len(self.sources)
            return False
        self._implausible[index] = stamp
        return True

    def poll(self) -> list[SyncedSet]:
        """The sets that may be decided now: with ``arrival_grace_ns``, a set held for a
        source that has since fallen silent leaves once the grace is over, which no later
        ``add`` may come to tell (the input paused). Call it now and then (a timer)."""
        return self._decide(force=False)

    def flush(self) -> list[SyncedSet]:
        """Decide every buffered message now, as if all missing sources had timed out.

        For the end of a bag or a shutdown: the sets that can still reach ``min_sources`` are
        returned in stamp order, the other messages are dropped and counted. Later messages
        must still be newer than the decided ones.
        """
        return self._decide(force=True)

    def reset(self) -> list[SyncedSet]:
        """Flush, then forget all stamps, so that older stamps are accepted again.

        For a jump back in time (a looped bag, a restarted simulation). The statistics are kept.

        Returns:
            The sets the flush emitted.
        """
        emitted = self.flush()
        self._forget_stamps()
        return emitted

    def _decide(self, force: bool) -> list[SyncedSet]:
        emitted: list[SyncedSet] = []
        buffers = self._buffers
        newest = self._newest
        slop = self.slop_ns
        while True:
            anchor = None
            for buffer in buffers:
                if buffer and (anchor is None or buffer[0][0] < anchor):
                    anchor = buffer[0][0]
            if anchor is None:
                return emitted
            # add() set both when it buffered the message at the anchor
            first_accepted, newest_accepted = self._first_accepted, self._newest_accepted
            assert first_accepted is not None and newest_accepted is not None
            window_end = anchor + slop
            if self.stopped_after_ns is None:
                quiet_before = None
            else:
                quiet_before = anchor - self.stopped_after_ns

            present: list[int] = []
            waiting = arriving = False
            for index, buffer in enumerate(buffers):
                if buffer and buffer[0][0] <= window_end:
                    present.append(index)
                    continue
                last = newest[index]
                if last is not None and last > window_end:
                    continue  # it has moved past this window
                if quiet_before is not None:
                    heard = first_accepted if last is None else last
                    if heard < quiet_before:
                        continue  # presumed stopped
                waiting = True
                arriving = arriving or self._still_arriving(index)

            timed_out = newest_accepted > anchor + self.timeout_ns
            if waiting and not force and (not timed_out or (arriving and not self._any_full())):
                return emitted
            emitted_set = self._take(anchor, present)
            if emitted_set is not None:
                emitted.append(emitted_set)

    def _still_arriving(self, index: int) -> bool:
        """Whether source ``index`` delivered a message within the arrival grace."""
        arrived = self._arrived[index]
        grace = self.arrival_grace_ns
        return grace is not None and arrived is not None and self._clock() - arrived <= grace

    def _any_full(self) -> bool:
        return any(len(buffer) >= self.max_buffer for buffer in self._buffers)

    def _take(self, anchor: int, present: list[int]) -> SyncedSet | None:
        """Use up the messages of one decided window; the set if it has enough members."""
        members = {}
        for index in present:
            members[self.sources[index]] = self._buffers[index].popleft()
        self._decided_stamp = anchor
        self._decided_members = frozenset(present)
        statistics = self.statistics
        if len(present) < self.min_sources:
            statistics.dropped_unmatched += len(present)
            return None
        complete = len(present) == len(self.sources)
        if complete:
            statistics.emitted_complete += 1
        else:
            statistics.emitted_partial += 1
            for name in self.sources:
                if name not in members:
                    statistics.missing_by_source[name] += 1
        return SyncedSet(anchor, members, complete)


def synchronise_recording(
    recording: dict[str, dict[int, object]], slop_ns: int, min_sources: int = 2
) -> list[SyncedSet]:
    """A finished recording's messages in the sets a live synchroniser makes of them.

    Args:
        recording: per source name (in the synchroniser's order), {stamp_ns: item}.
        slop_ns: as :class:`ApproximateTimeSync` takes it.
        min_sources: likewise.

    Returns:
        The sets, in stamp order, the last ones decided by :meth:`ApproximateTimeSync.flush`.
    """
    names = list(recording)
    sync = ApproximateTimeSync(names, slop_ns, min_sources=min_sources)
    events = sorted(
        (stamp, index, name) for index, name in enumerate(names) for stamp in recording[name]
    )
    sets = []
    for stamp, _, name in events:
        sets += sync.add(name, stamp, recording[name][stamp])
    return sets + sync.flush()
