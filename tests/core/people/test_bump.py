"""A bumped camera through the rig's session (epipose_core.people.session with .bump): named
from its leave-one-out errors, left out of the labels, re-estimated alone and installed."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.geometry import rotation_angle_deg
from epipose_core.people.one_person import LabelingOptions
from epipose_core.people.session import RigSession, SetLabels
from epipose_core.people.settings import RigSettings
from epipose_core.synthetic import make_scene, observe, rolled

NAMES = ["cam0", "cam1", "cam2", "cam3"]
BUMPED = 2
BUMP_AT = 60  # sets before the bump
N_SETS = 160
PERIOD = 33_333_333


@pytest.fixture(scope="module")
def scene():
    return make_scene(n_cameras=4, n_frames=N_SETS, noise_px=1.0)


def bumped_detections(scene, degrees: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    """(C, F, J, 2), (C, F, J): camera 2's detections from BUMP_AT on by the rolled camera."""
    points2d, confidence = scene.points2d.copy(), scene.confidence.copy()
    bumped = [rolled(scene.cameras[BUMPED], degrees)]
    later, weights, _ = observe(bumped, scene.points3d[BUMP_AT:], 1.0, seed=7)
    points2d[BUMPED, BUMP_AT:], confidence[BUMPED, BUMP_AT:] = later[0], weights[0]
    return points2d, confidence


def run(cameras, points2d, confidence, **settings) -> tuple[RigSession, list[SetLabels]]:
    """Every frame through a session calibrated with ``cameras``: the labels of each set."""
    rig = RigSettings(cameras=NAMES, **settings)
    options = LabelingOptions()
    session = RigSession.from_settings(rig, options)
    labeler = session.install(list(cameras), None)
    session.calibrated = labeler.cameras
    found = []
    for frame in range(points2d.shape[1]):
        for index, name in enumerate(NAMES):
            item = (frame * PERIOD, points2d[index, frame][None],
                    confidence[index, frame][None], np.array([0]), "")  # fmt: skip
            for synced in session.add_pose(name, item)[0]:
                found.append(session.label(labeler, synced))
    for synced in session.flush():
        found.append(session.label(labeler, synced))
    return session, found


def events(found: list[SetLabels]) -> list[tuple[int, str, int]]:
    return [(i, s.bump.kind, s.bump.camera) for i, s in enumerate(found) if s.bump is not None]


def test_an_unbumped_rig_names_no_camera_and_labels_every_camera(scene):
    session, found = run(scene.cameras, scene.points2d, scene.confidence)
    assert len(found) == N_SETS and events(found) == []
    assert all(sorted(s.stamps) == [0, 1, 2, 3] for s in found)
    values = session.bump_values()
    assert values["drift/state"] == "watching"
    assert sum(values[f"views_left_out/{name}"] for name in NAMES) == 0


def test_a_rolled_camera_is_named_left_out_re_estimated_and_installed(scene):
    session, found = run(scene.cameras, *bumped_detections(scene))
    happened = events(found)
    assert [kind for _, kind, _ in happened] == ["named", "re-estimated"], happened
    (named_at, _, named), (installed_at, _, installed) = happened
    assert named == installed == BUMPED
    assert BUMP_AT <= named_at < BUMP_AT + 30
    # resection_sets (30) sets of its detections with the other cameras' labels
    assert installed_at - named_at == 30
    # while it is out, the others' labels go on, none to it
    for labelled in found[named_at:installed_at]:
        assert BUMPED not in labelled.stamps and len(labelled.people) == 1
        assert all(BUMPED not in person.detections for person in labelled.people)
    # it comes back re-estimated, within 0.2 deg of the rolled truth
    truth = rolled(scene.cameras[BUMPED], 8.0)
    new = session.calibrated[BUMPED]
    assert rotation_angle_deg(new.R @ truth.R.T) < 0.2
    assert np.linalg.norm(new.center - truth.center) < 0.02
    resection = found[installed_at].bump.resection
    assert resection.rotation_change_deg == pytest.approx(8.0, abs=0.2)
    assert sorted(found[-1].stamps) == [0, 1, 2, 3]  # labelled with again
    assert session.bump_values()[f"bumps/{NAMES[BUMPED]}"] == 1


def test_the_sets_before_it_is_named_leave_the_stale_view_out(scene):
    _, found = run(scene.cameras, *bumped_detections(scene))
    named_at = events(found)[0][0]
    stale = [BUMPED in person.detections for s in found[BUMP_AT:named_at] for person in s.people]
    # measured: 1 of the 17 sets before it was named still used the rolled view (a roll moves
    # the joints near the image centre least; in that set its error stayed under the limit)
    assert sum(stale) <= 1 and len(stale) >= 10
    _, kept = run(scene.cameras, *bumped_detections(scene), drop_departed_views=False)
    stale = [BUMPED in person.detections for s in kept[BUMP_AT:named_at] for person in s.people]
    assert sum(stale) == len(stale) > 0  # without the per-set check every one did


def test_a_re_estimate_that_does_not_fit_is_refused_and_collection_goes_on(scene):
    # a limit no re-estimate from noisy detections meets: refused, tried again 5 sets on
    session, found = run(scene.cameras, *bumped_detections(scene), resection_max_error_px=0.1)
    kinds = [kind for _, kind, _ in events(found)]
    assert kinds[0] == "named" and set(kinds[1:]) == {"refused"} and len(kinds) > 2
    assert session.watch.suspended == BUMPED
    assert session.bump_values()["drift/state"].startswith("re-estimating cam2")
    assert all(BUMPED not in s.stamps for s in found[events(found)[0][0] :])


def test_a_camera_that_only_got_noisy_is_kept_as_installed(scene):
    """A detector gone noisy on one camera (6 px) makes it look departed; its re-estimate fits
    that noise no better than the installed pose, which stays, and it labels again."""
    points2d, confidence = scene.points2d.copy(), scene.confidence.copy()
    rng = np.random.default_rng(3)
    points2d[BUMPED, BUMP_AT:] += rng.normal(scale=6.0, size=points2d[BUMPED, BUMP_AT:].shape)
    session, found = run(scene.cameras, points2d, confidence)
    kinds = [kind for _, kind, _ in events(found)]
    assert kinds[:2] == ["named", "kept"], kinds
    assert "re-estimated" not in kinds
    installed = session.calibrated[BUMPED]
    assert rotation_angle_deg(installed.R @ scene.cameras[BUMPED].R.T) < 1e-9
    assert "explains the same detections about as well" in found[events(found)[1][0]].bump.reason


def test_a_watch_needs_three_cameras(scene):
    rig = RigSettings(cameras=NAMES[:2])
    session = RigSession.from_settings(rig, LabelingOptions())
    session.install(list(scene.cameras[:2]), None)
    assert session.watch is None and session.bump_values() == {}


def test_held_labels_go_out_without_the_camera_once_it_is_named(scene):
    """label_and_hold: the labels wait label_hold_sets sets, so the sets between the bump and
    the naming are labelled again without the rolled view; none is lost."""
    points2d, confidence = bumped_detections(scene)
    rig = RigSettings(cameras=NAMES, drop_departed_views=False)  # the hold alone
    session = RigSession.from_settings(rig, LabelingOptions())
    labeler = session.install(list(scene.cameras), None)
    session.calibrated = labeler.cameras
    published, named_at = [], None
    for frame in range(points2d.shape[1]):
        for index, name in enumerate(NAMES):
            item = (frame * PERIOD, points2d[index, frame][None],
                    confidence[index, frame][None], np.array([0]), "")  # fmt: skip
            for synced in session.add_pose(name, item)[0]:
                found, released = session.label_and_hold(labeler, synced)
                if found.bump is not None and found.bump.kind == "named":
                    named_at = frame
                # a set goes out label_hold_sets (30) sets after it came
                assert len(released) == (1 if frame >= rig.label_hold_sets else 0)
                published += released
    published += session.release_held()
    assert named_at is not None and BUMP_AT <= named_at < BUMP_AT + rig.label_hold_sets
    assert len(published) == N_SETS  # every set, once
    between = published[BUMP_AT:named_at]  # with the stale pose, were they not held
    assert len(between) >= 10
    assert not any(BUMPED in person.detections for s in between for person in s.people)
    assert all(BUMPED not in s.stamps for s in between)
    # the other cameras' labels of those sets stayed: one person, ids kept
    assert all(len(s.people) == 1 for s in between)
    assert {p.person_id for s in published for p in s.people} == {0}
