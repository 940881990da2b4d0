"""The rig's stream of poses without ROS (epipose_core.people.session): sets by corrected
stamps, tracks for self-calibration, stamps refused, the backlog and resynchronisation."""

from __future__ import annotations

import numpy as np

from epipose_core.people.one_person import LabelingOptions
from epipose_core.people.session import STAMP_REJECTIONS, RigSession

MS = 1_000_000
PERIOD = 33 * MS
SYNC = dict(slop_ns=15 * MS, min_sources=2, max_buffer=32, timeout_ns=100 * MS,
            stopped_after_ns=100 * MS, max_lead_ns=5000 * MS)  # fmt: skip


def _item(stamp_ns: int) -> tuple:
    points = np.arange(34, dtype=float).reshape(1, 17, 2) + stamp_ns / PERIOD  # one person
    return stamp_ns, points, np.ones((1, 17)), np.array([0]), "frame"


def _session(backlog: int = 10, offsets_s=None) -> RigSession:
    options = LabelingOptions(min_frames=3, max_frames=10)
    return RigSession(["cam0", "cam1"], options, SYNC, backlog, offsets_s)


def test_two_cameras_make_one_set_a_frame_and_count_towards_calibration():
    session = _session()
    sets = []
    for frame in range(4):
        for camera in ("cam0", "cam1"):
            found, refused = session.add_pose(camera, _item(frame * PERIOD + 2 * MS))
            assert refused is None
            sets += found
    sets += session.flush()
    assert len(sets) == 4 and all(len(s.members) == 2 for s in sets)
    assert session.frames_collected() == 4 and session.ready()


def test_a_stamp_back_in_time_is_refused_and_kept_out_of_the_tracks():
    session = _session()
    session.add_pose("cam0", _item(5 * PERIOD))
    _, refused = session.add_pose("cam0", _item(4 * PERIOD))
    assert refused == "out_of_order" and refused in STAMP_REJECTIONS
    assert session.history.frames_with_people(0) == 1


def test_a_stamp_far_in_the_future_does_not_hold_the_camera_out_for_good():
    # the first pose2d is a bogus future stamp: nothing to compare it with, so it is taken
    session = RigSession(["cam0", "cam1"], LabelingOptions(min_frames=3, max_frames=10),
                         {**SYNC, "jump_back_ns": 1000 * MS}, 10)  # fmt: skip
    session.add_pose("cam0", _item(10**15))
    refusals = [
        session.add_pose(camera, _item(frame * PERIOD))[1]
        for frame in range(4)
        for camera in ("cam0", "cam1")
    ]
    # cam0's first valid stamp is refused, its second confirms that time went back
    assert refusals == ["out_of_order"] + [None] * 7
    # the valid stamps started the synchroniser and the tracks over, and count again
    assert session.sync.statistics.time_jumps == 1
    assert session.history.last_stamp(0) == 3 * PERIOD and session.ready()


def test_the_backlog_says_when_it_drops_its_oldest_set():
    session = _session(backlog=2)
    sets = []
    for frame in range(3):
        for camera in ("cam0", "cam1"):
            sets += session.add_pose(camera, _item(frame * PERIOD))[0]
    sets += session.flush()
    assert [session.hold(s) for s in sets] == [False, False, True]
    assert session.next_held() is sets[1] and session.next_held() is sets[2]
    assert session.next_held() is None


def test_offsets_found_later_pair_each_frame_with_its_own():
    session = _session()
    made = []
    for frame in range(4):  # cam1's clock runs 20 ms ahead: its frame k pairs with cam0's k+1
        made += session.add_pose("cam0", _item(frame * PERIOD))[0]
        made += session.add_pose("cam1", _item(frame * PERIOD + 20 * MS))[0]
    for synced in made + session.flush():
        session.hold(synced)

    def frames(synced) -> set[int]:  # the frame each member's stamp was taken at
        return {round((item[0] - 20 * MS * (camera == "cam1")) / PERIOD)
                for camera, (_, item) in synced.members.items()}  # fmt: skip

    assert len(session.backlog) == 3
    assert all(len(frames(synced)) == 2 for synced in session.backlog)  # each mispaired
    session.resynchronise(np.array([0, 20 * MS]))
    paired = []
    while (synced := session.next_held()) is not None:
        paired.append(synced)
    paired += session.flush()
    # frames 1 and 2 of both cameras, each with its own (frame 0 of cam1 and 3 of cam0 were
    # held in no set: their partners came too early or too late)
    assert len(paired) == 2 and all(len(s.members) == 2 for s in paired)
    assert [frames(synced) for synced in paired] == [{1}, {2}]


def test_a_failed_calibration_asks_for_twice_the_frames_until_the_history_is_full():
    session = _session()  # min_frames 3, max_frames 10
    assert session.failed(3) and session.min_frames == 6
    assert session.failed(5) and session.min_frames == 10
    assert not session.failed(10) and not session.auto_calibrate
