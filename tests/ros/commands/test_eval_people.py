"""`epipose eval --reference-calibration` with several people in view (issue 19).

A bag like a multi-person pipeline output is written here: two people walking crossing paths,
seen by four cameras whose detections list them in an order of their own, labels and
monocular skeletons at another scale than the world (as a self-calibration's are), and a
third person only one camera sees. The reference must tell the two apart through the
calibration, keep each in one row over time and score every pose against its own person.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from epipose_core.cameras.calibration_files import write_epipose_json
from epipose_core.synthetic import ring_of_cameras
from epipose_core.synthetic.crowd import walking_people
from epipose_ros import conversions
from epipose_ros.bag import BagWriter
from epipose_ros.commands.evaluate import evaluate_recording
from epipose_ros.commands.recorded_run import read_recorded_run, truth_from_calibration

FRAMES = 30
PERIOD_NS = 33_333_333
SCALE = 0.8  # the self-calibration's unit is not the metre
LONER_FRAMES = range(10, 15)  # a third person, seen by cam0 only


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, Path, np.ndarray, list]:
    """(the bag, the reference calibration, (2, F, 17, 3) world joints, the cameras)."""
    return _write_scene(tmp_path_factory.mktemp("eval_people"))


def _write_scene(folder: Path, contradicted: int = 0) -> tuple[Path, Path, np.ndarray, list]:
    """The scene's bag; ``contradicted`` cameras (from cam0) see the left wrist 40 px off in
    the first 10 frames, as a detector that contradicts itself across the views."""
    cameras = ring_of_cameras(4, image_size=(640, 480), focal_px=500)
    people = walking_people(2, FRAMES, seed=3)
    loner = walking_people(1, FRAMES, seed=5)[0] + np.array([2.0, 0.0, 0.0])
    rng = np.random.default_rng(0)
    bag = folder / "people_out.mcap"
    with BagWriter(bag) as writer:
        for frame in range(FRAMES):
            stamp = 1_000_000_000 + frame * PERIOD_NS
            for index, camera in enumerate(cameras):
                header = conversions.header(stamp + index * 1_000_000, f"cam{index}_optical")
                topic = f"/cam{index}/"
                if frame == 0:
                    info = conversions.camera_to_camera_info(camera, header)
                    writer.write(topic + "camera_info", info, stamp)
                order = rng.permutation(2)  # every camera lists the people its own way
                world = people[order, frame]
                track_ids = 10 * index + order
                if index == 0 and frame in LONER_FRAMES:
                    world = np.concatenate([world, loner[None, frame]])
                    track_ids = np.append(track_ids, 99)
                pixels = camera.project(world) + rng.normal(scale=0.5, size=(len(world), 17, 2))
                if index < contradicted and frame < 10:
                    pixels[:, 13] += 40.0
                confidence = np.ones(pixels.shape[:2])
                detections = conversions.pose2d_to_cloud(pixels, confidence, header, track_ids)
                writer.write(topic + "pose2d", detections, stamp)
                in_camera = SCALE * camera.to_camera_frame(people[::-1, frame])
                labels = conversions.pose3d_to_cloud(in_camera, None, header, np.array([1, 0]))
                writer.write(topic + "pose3d_label", labels, stamp)
                skeletons = in_camera[order] + rng.normal(scale=0.01, size=in_camera.shape)
                predicted = conversions.pose3d_to_cloud(skeletons, None, header, track_ids[:2])
                writer.write(topic + "pose3d", predicted, stamp)
    calibration = folder / "mocap.json"
    write_epipose_json(calibration, cameras, units="m", scale="mocap")
    return bag, calibration, people, cameras


def test_every_person_two_cameras_see_is_one_reference_row_that_holds_over_time(scene):
    bag, calibration, people, cameras = scene
    truth = truth_from_calibration(read_recorded_run(bag, with_detections=True), calibration)
    assert truth.details["frames"] == FRAMES and truth.details["people"] == 2 * FRAMES
    assert truth.details["frames_with_several_people"] == FRAMES
    rows = np.stack([truth.ground_truth[stamp] for stamp in sorted(truth.ground_truth)])
    assert rows.shape == (FRAMES, 2, 17, 3)  # the loner, seen once, is nobody's reference
    # row r is one true person in every frame (which one is the reference's choice)
    errors = np.linalg.norm(rows - people.transpose(1, 0, 2, 3), axis=-1).mean(axis=(0, 2))
    swapped = np.linalg.norm(rows - people[::-1].transpose(1, 0, 2, 3), axis=-1).mean(axis=(0, 2))
    assert min(errors.max(), swapped.max()) < 0.01, (errors, swapped)
    for camera in cameras:  # each camera's stamps look up the same rows
        by_stamp = truth.by_camera[camera.name]
        assert len(by_stamp) == FRAMES
        assert all(value.shape == (2, 17, 3) for value in by_stamp.values())


def test_both_people_are_scored_against_their_own_reference(scene, tmp_path):
    bag, calibration, _, _ = scene
    report = evaluate_recording(bag, out_dir=tmp_path, reference_calibration=calibration)
    reference = report.numbers["settings"]["reference"]
    assert reference["reprojection_median_px"] < 1.0
    for name, noise_mm in (("labels", 8.0), ("monocular", 30.0)):
        scored = report.numbers["sets"][name]
        assert scored["scored_poses"] == 2 * 4 * FRAMES, scored["note"]
        assert scored["identity_switches"] == 0
        # another scale than the reference's metres: NMPJPE and PMPJPE see through it
        assert scored["protocols"]["h36m17"]["nmpjpe_mm"] < noise_mm
        assert scored["protocols"]["h36m17"]["mpjpe_mm"] > 40.0
    assert "0 without a reference" in report.numbers["sets"]["labels"]["note"]
    assert "60 people in 30 frames" in report.text


def test_the_consistent_reference_leaves_out_joints_two_views_contradict(tmp_path):
    bag, calibration, _, _ = _write_scene(tmp_path, contradicted=2)
    run = read_recorded_run(bag, with_detections=True)
    full = truth_from_calibration(run, calibration)
    consistent = truth_from_calibration(run, calibration, consistent_only=True)
    early = [stamp for stamp in sorted(consistent.ground_truth)][:10]
    late = [stamp for stamp in sorted(consistent.ground_truth)][10:]
    # two of four views off: no three agree on the left wrist, which the robust one still has
    assert all(np.isnan(consistent.ground_truth[stamp][:, 13]).all() for stamp in early)
    assert all(np.isfinite(full.ground_truth[stamp][:, 13]).all() for stamp in early)
    assert all(np.isfinite(consistent.ground_truth[stamp]).all() for stamp in late)
    details = consistent.details
    assert details["consistency_gate_px"] == pytest.approx(5.0 * 640 / 480)  # 640 px wide
    assert details["consistent_only"]
    assert len(details["disagreement_px_per_frame"]) == FRAMES
    # eval scores both, the consistent rows marked, and says what they keep
    report = evaluate_recording(bag, out_dir=tmp_path / "eval", reference_calibration=calibration)
    assert {"labels", "labels*", "monocular*", "mean pose*"} <= set(report.numbers["sets"])
    assert "rows marked *: only the joints 3+ views agree on within 7 px" in report.text
