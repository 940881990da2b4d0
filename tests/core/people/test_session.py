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


def test_blazepose_feet_in_the_pose2d_put_the_floor_under_the_heels_and_toes():
    """With mediapipe's layout (17 + 22 keypoints) the session triangulates each labelled
    person's heels and toes and the floor's height comes from them, not from the ankles."""
    from epipose_core.geometry.floor import FOOT_KEYPOINT_HEIGHT_M
    from epipose_core.people.session import FLOOR_POSES
    from epipose_core.skeleton import foot_columns
    from epipose_core.synthetic import make_scene

    scene = make_scene(n_cameras=3, n_frames=FLOOR_POSES + 2, noise_px=0.0)
    view = scene.cameras[0]
    in_camera0 = [  # the rig as self-calibration finds it: in camera 0's frame
        camera.with_pose(camera.R @ view.R.T, camera.t - camera.R @ view.R.T @ view.t)
        for camera in scene.cameras
    ]
    ankles = scene.points3d[:, [3, 6]]
    heels = ankles + [0.0, 0.0, FOOT_KEYPOINT_HEIGHT_M - ankles[..., 2].min()]
    feet = np.concatenate([heels, heels + [0.15, 0.0, 0.0]], axis=1)  # (F, 4, 3) world
    names = ["cam0", "cam1", "cam2"]
    session = RigSession(names, LabelingOptions(min_frames=3, max_frames=10), SYNC, 10)
    labeler = session.install(in_camera0, None)
    for frame in range(FLOOR_POSES + 2):
        for index, camera in enumerate(scene.cameras):
            points = np.full((1, 39, 2), np.nan)
            points[0, :17] = camera.project(scene.points3d[frame])
            points[0, foot_columns(39)] = camera.project(feet[frame])
            confidence = np.isfinite(points).all(-1).astype(float)
            item = (frame * PERIOD, points, confidence, np.array([0]), names[index])
            for synced in session.add_pose(names[index], item)[0]:
                session.label(labeler, synced)
    assert session.floor is not None and session.quality["floor"]["height_from"] == "feet"
    under = scene.points3d[:FLOOR_POSES, 0] * [1.0, 1.0, 0.0]  # the world floor under the hips
    heights = session.floor.apply(view.to_camera_frame(under))[:, 2]
    # under the people on average: the ankles would have put it a shoe (3 cm) lower; the legs'
    # direction over 3 s of walking tilts it by a degree or so across the room
    assert abs(np.median(heights)) < 0.01 and np.abs(heights).max() < 0.03, heights
