"""Cameras that join or leave the rig at run time, through the rig's session
(``RigSession.set_cameras``): before the calibration the rig is simply the new list; after it a
new camera is placed against the others (resection from the labels) before it labels, and a
removed one is neither waited for nor labelled."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from epipose_core.geometry import rotation_angle_deg
from epipose_core.geometry.focal_adjustment import guessed_camera
from epipose_core.people.one_person import LabelingOptions
from epipose_core.people.session import RigSession, SetLabels
from epipose_core.people.settings import RigSettings
from epipose_core.synthetic import make_scene, observe

NAMES = ["cam0", "cam1", "cam2", "cam3"]
PERIOD = 33_333_333


@pytest.fixture(scope="module")
def scene():
    return make_scene(n_cameras=4, n_frames=120, noise_px=1.0)


def feed(session: RigSession, labeler, scene, frames: range, names: list[str]) -> list[SetLabels]:
    """Frames of ``names``' detections through the session: each set's labels (held in the
    backlog while the rig has no ``labeler``)."""
    found = []
    for frame in frames:
        for name in names:
            index = NAMES.index(name)
            item = (frame * PERIOD, scene.points2d[index, frame][None],
                    scene.confidence[index, frame][None], np.array([0]), "")  # fmt: skip
            for synced in session.add_pose(name, item)[0]:
                if labeler is None:
                    session.hold(synced)
                else:
                    found.append(session.label(labeler, synced))
    return found


def calibrated_session(scene, names: list[str]) -> RigSession:
    session = RigSession.from_settings(RigSettings(cameras=names), LabelingOptions())
    labeler = session.install([scene.cameras[NAMES.index(n)] for n in names], None)
    session.calibrated = labeler.cameras
    return session


def test_a_camera_that_joins_is_placed_from_the_labels_and_then_labels(scene):
    session = calibrated_session(scene, NAMES[:3])
    labeler = session.labeler
    feed(session, labeler, scene, range(0, 20), NAMES[:3])
    change = session.set_cameras(NAMES)
    assert (change.added, change.removed, change.returned) == (["cam3"], [], [])
    truth = scene.cameras[3]
    session.set_intrinsics("cam3", truth.with_pose(np.eye(3), np.zeros(3)))
    found = feed(session, labeler, scene, range(20, 120), NAMES)
    joined = [(i, s.joined) for i, s in enumerate(found) if s.joined is not None]
    assert [event.kind for _, event in joined] == ["joined"]
    at, event = joined[0]
    assert at == RigSettings.resection_sets - 1  # placed from its first resection_sets sets
    placed = labeler.cameras[3]
    assert rotation_angle_deg(placed.R @ truth.R.T) < 0.3  # 0.13 measured, 30 sets of 1 px
    assert np.linalg.norm(placed.center - truth.center) < 0.01 * np.linalg.norm(truth.center)
    assert session.calibrated is labeler.cameras and len(session.calibrated) == 4
    assert all(3 not in s.stamps for s in found[: at + 1])  # no label before it was placed
    assert all(3 in s.stamps and s.people for s in found[at + 1 :])
    assert session.watch is not None and session.watch.monitor.n_cameras == 4


def test_a_joining_camera_of_unknown_focal_length_is_placed_with_it(scene):
    """A camera_info K of zeros: the guess from the image size (f = 640 px for a true 800, no
    distortion), the focal length found with the pose."""
    intrinsics = scene.cameras[3].K.copy()
    intrinsics[0, 0] = intrinsics[1, 1] = 800.0
    truth = replace(scene.cameras[3], K=intrinsics, dist=np.zeros(0))
    points2d, confidence, _ = observe([truth], scene.points3d, 1.0, seed=4)
    joining = replace(scene, points2d=scene.points2d.copy(), confidence=scene.confidence.copy())
    joining.points2d[3], joining.confidence[3] = points2d[0], confidence[0]
    session = calibrated_session(scene, NAMES[:3])
    session.set_cameras(NAMES)
    session.set_intrinsics("cam3", guessed_camera(truth.width, truth.height, "cam3"), guessed=True)
    found = feed(session, session.labeler, joining, range(0, 60), NAMES)
    assert [s.joined.kind for s in found if s.joined is not None] == ["joined"]
    placed = session.labeler.cameras[3]
    assert placed.focal_length == pytest.approx(800.0, rel=0.01), placed.focal_length
    assert rotation_angle_deg(placed.R @ truth.R.T) < 0.3


def test_a_joining_camera_without_intrinsics_waits(scene):
    session = calibrated_session(scene, NAMES[:3])
    session.set_cameras(NAMES)
    found = feed(session, session.labeler, scene, range(0, 60), NAMES)
    assert all(s.joined is None and 3 not in s.stamps for s in found)
    assert len(session.labeler.cameras) == 3 and 3 in session.joining


def test_a_removed_camera_is_not_waited_for_and_comes_back_with_its_pose(scene):
    session = calibrated_session(scene, NAMES)
    labeler = session.labeler
    feed(session, labeler, scene, range(0, 10), NAMES)
    session.flush()
    change = session.set_cameras(["cam0", "cam2", "cam3"])
    assert change.removed == ["cam1"] and session.active_cameras == ["cam0", "cam2", "cam3"]
    found = feed(session, labeler, scene, range(10, 40), ["cam0", "cam2", "cam3"])
    # every set complete without cam1: the synchroniser no longer waits for it
    assert len(found) >= 29 and all(sorted(s.stamps) == [0, 2, 3] for s in found)
    with pytest.raises(ValueError, match="cam1 is not one of the rig's cameras"):
        session.add_pose("cam1", (41 * PERIOD, scene.points2d[1, 41][None],
                                  scene.confidence[1, 41][None], np.array([0]), ""))  # fmt: skip
    session.flush()
    assert session.set_cameras(NAMES).returned == ["cam1"]
    found = feed(session, labeler, scene, range(41, 60), NAMES)
    assert all(sorted(s.stamps) == [0, 1, 2, 3] for s in found[1:])
    assert len(labeler.cameras) == 4 and not session.joining


def test_before_the_calibration_the_rig_is_the_new_list_with_its_tracks(scene):
    options = LabelingOptions(min_frames=40)
    session = RigSession.from_settings(RigSettings(cameras=NAMES[:3]), options)
    feed(session, None, scene, range(0, 30), NAMES[:3])
    assert session.history.frames_with_people(1) == 30
    session.set_cameras(["cam1", "cam2", "cam3"])  # cam0 out, cam3 in: cam1 is camera 0
    assert session.cameras == ["cam1", "cam2", "cam3"]
    assert [session.history.frames_with_people(c) for c in range(3)] == [30, 30, 0]
    assert not session.ready()
    feed(session, None, scene, range(30, 70), ["cam1", "cam2", "cam3"])
    assert session.ready() and session.history.frames_with_people(2) == 40
    # the backlog's sets from before the change label with the new rig, cam0's views dropped
    labeler = session.install([scene.cameras[c] for c in (1, 2, 3)], None)
    held = list(session.backlog)
    labelled = [session.label(labeler, synced) for synced in held]
    assert len(labelled) == 70 and all(s.people for s in labelled)
    assert {tuple(sorted(s.stamps)) for s in labelled} == {(0, 1), (0, 1, 2)}


@pytest.mark.parametrize("names", [["cam0"], ["cam0", "cam0"]])
def test_a_rig_of_fewer_than_two_different_cameras_is_refused(scene, names):
    session = calibrated_session(scene, NAMES)
    with pytest.raises(ValueError, match="two or more different cameras"):
        session.set_cameras(names)


def test_forgetting_a_changed_rig_leaves_its_cameras_now_with_their_tracks(scene):
    session = calibrated_session(scene, NAMES[:3])
    labeler = session.labeler
    session.set_cameras(NAMES)
    feed(session, labeler, scene, range(0, 20), NAMES)
    session.flush()
    session.set_cameras(["cam0", "cam2", "cam3"])
    session.forget_calibration()
    assert (
        session.cameras == ["cam0", "cam2", "cam3"] and session.active_cameras == session.cameras
    )
    assert session.calibrated is None and session.labeler is None and not session.joining
    assert [session.history.frames_with_people(c) for c in range(3)] == [20, 20, 20]
    assert session.must_hold()
