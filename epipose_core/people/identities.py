"""Rig-wide person ids that stay with each person over time.

Each labelled person of a set is matched to the people of the previous sets by where they
should be now (last position plus velocity times the time since), with the cameras' track ids
as a second witness: a label made of detections whose tracks belonged to person n last time is
most likely person n again. The matching is one Hungarian assignment per set; a person unseen
for ``forget_s`` is dropped, and ids are never reused.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = ["PersonIdentities"]


@dataclass
class _Person:
    position: np.ndarray
    velocity: np.ndarray
    stamp_ns: int
    tracks: set[tuple[int, int]] = field(default_factory=set)


class PersonIdentities:
    """Gives each set's labelled people their ids.

    Args:
        max_jump_m: how far a person may be from where they were predicted to be.
        forget_s: a person unseen this long is forgotten.
        track_bonus_m: how much closer a candidate counts for every track it shares.
    """

    def __init__(self, max_jump_m: float = 0.5, forget_s: float = 1.0, track_bonus_m: float = 0.2):
        self.max_jump_m = max_jump_m
        self.forget_s = forget_s
        self.track_bonus_m = track_bonus_m
        self._people: dict[int, _Person] = {}
        self._next_id = 0

    def assign(
        self,
        stamp_ns: int,
        centres: np.ndarray,
        tracks: list[set[tuple[int, int]]],
    ) -> list[int]:
        """Ids of the N people of one set.

        Args:
            stamp_ns: the set's stamp (camera 0's clock).
            centres: (N, 3) each person's centre (e.g. the mean of its joints), world frame.
            tracks: per person, the (camera, track id) of its detections.
        """
        centres = np.asarray(centres, dtype=float).reshape(-1, 3)
        self._people = {
            pid: person
            for pid, person in self._people.items()
            if 0 <= (stamp_ns - person.stamp_ns) / 1e9 <= self.forget_s
        }
        known = list(self._people)
        cost = np.full((len(centres), len(known)), 1e6)
        for column, pid in enumerate(known):
            person = self._people[pid]
            elapsed = (stamp_ns - person.stamp_ns) / 1e9
            predicted = person.position + person.velocity * elapsed
            distance = np.linalg.norm(centres - predicted, axis=1)
            shared = np.array([len(person.tracks & own) for own in tracks], dtype=float)
            allowed = distance <= self.max_jump_m + 2.0 * elapsed
            cost[:, column] = np.where(allowed, distance - self.track_bonus_m * shared, 1e6)
        ids = [-1] * len(centres)
        if known and len(centres):
            for row, column in zip(*linear_sum_assignment(cost), strict=True):
                if cost[row, column] < 1e6:
                    ids[row] = known[column]
        for row, centre in enumerate(centres):
            pid = ids[row]
            if pid < 0:
                pid = ids[row] = self._next_id
                self._next_id += 1
                self._people[pid] = _Person(centre, np.zeros(3), stamp_ns, set(tracks[row]))
                continue
            person = self._people[pid]
            elapsed = (stamp_ns - person.stamp_ns) / 1e9
            if elapsed > 0:
                velocity = (centre - person.position) / elapsed
                person.velocity = 0.5 * person.velocity + 0.5 * velocity
            person.position, person.stamp_ns, person.tracks = centre, stamp_ns, set(tracks[row])
        return ids
