"""The committed real bag (Pose2Sim's Demo_SinglePerson, 4 real cameras) through the four nodes
over DDS with mediapipe's BlazePose: detections, self-calibration against the Qualisys
extrinsics, a finite training loss and finite monocular skeletons; and the from-videos scaling
that made the bag."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import SMALL_TRAINER_PARAMS
from repo_paths import BAGS

from epipose_core.cameras.calibration_files import save_calibration
from epipose_core.synthetic import render_person_view, ring_of_cameras, walking_person
from epipose_ros import conversions
from epipose_ros.bag import BagReader
from epipose_ros.cli import main
from epipose_ros.commands.offline import read_rig
from epipose_ros.commands.pipeline import PipelineOptions, run_pipeline

REAL = BAGS / "real.mcap"
QUALISYS = REAL.with_name("real_Calib.qca.txt")
CAMERAS = ["cam01", "cam02", "cam03", "cam04"]
FRAMES = 100
# Measured on this bag with mediapipe 0.10.14: median 0.86 deg, max 1.25 deg over the 6 camera
# pairs, the same in repeated runs (the full-resolution videos: 0.86 / 1.45). The bounds leave
# a margin for other mediapipe and OpenCV builds.
MEDIAN_DEG, MAX_DEG = 1.5, 2.5
TRAIN_STEPS = 4


@pytest.fixture(scope="module", params=["lifter", "image"])
def real_run(tmp_path_factory, request):
    """The pipeline with each monocular model kind (the lifter is the default)."""
    pytest.importorskip("mediapipe", reason="the real bag needs the mediapipe detector")
    pytest.importorskip("torch", reason="the trainer and inference nodes need torch")
    folder = tmp_path_factory.mktemp("real")
    params = folder / "params.yaml"
    params.write_text(SMALL_TRAINER_PARAMS)
    out = folder / "out.mcap"
    options = PipelineOptions(
        detector="mediapipe",
        params_file=str(params),
        model_kind=request.param,
        train_steps=TRAIN_STEPS,
        reference_calibration=str(QUALISYS),
        protocols=("limbs12",),
    )
    return run_pipeline(REAL, out, options), out


def _messages(path: Path, topic: str) -> list:
    return [record.message for record in BagReader(path).messages(topics=[topic])]


# --- the bag itself (no DDS) ---------------------------------------------------------------


def test_real_bag_holds_four_cameras_of_real_footage_and_the_qualisys_reference():
    assert REAL.stat().st_size <= 10_000_000
    rig = read_rig(REAL)
    assert rig.names == CAMERAS and rig.frames == FRAMES and rig.compressed
    assert not rig.ground_truth  # real footage: no 3D truth, only the Qualisys rig
    assert rig.reference is not None and len(rig.reference) == len(CAMERAS)
    for camera in rig.cameras:
        assert camera.height == 480 and camera.width in (270, 272)
        assert camera.dist.size == 5 and abs(camera.dist[0]) > 0.01  # Qualisys' own k1
        # Qualisys: f = 1674-1682 px at 1920 rows, so a quarter of that at 480
        assert 415 < camera.K[0, 0] < 425 and abs(camera.K[1, 2] - 240) < 10
    first = _messages(REAL, "/cam03/image_raw/compressed")[0]
    assert conversions.compressed_to_array(first).shape == (480, 272, 3)


# --- the four nodes on it, over DDS --------------------------------------------------------


def test_mediapipe_finds_the_person_in_every_camera(real_run):
    summary, out = real_run
    assert summary.detector == "mediapipe" and summary.detector_stats["dropped_oldest"] == 0
    for camera in CAMERAS:
        found = [cloud.height for cloud in _messages(out, f"/{camera}/pose2d")]
        assert len(found) == FRAMES
        assert sum(people == 1 for people in found) >= 0.95 * FRAMES, camera


def test_self_calibration_matches_the_qualisys_extrinsics(real_run):
    summary, _ = real_run
    against = summary.against_reference
    assert against is not None and len(against["pairs"]) == 6
    assert against["median_deg"] <= MEDIAN_DEG and against["max_deg"] <= MAX_DEG, against


def test_labels_cover_the_recording(real_run):
    summary, out = real_run
    assert summary.labels["label_messages"] >= 0.9 * FRAMES * len(CAMERAS)
    # The pipeline's figure is epipose eval's: the labels against the detections triangulated
    # through the Qualisys calibration (21.7 mm measured by make demo).
    assert summary.scored("labels", "limbs12")["pmpjpe_mm"] < 40
    label = _messages(out, "/cam01/pose3d_label")[0]
    points, _ = conversions.cloud_to_pose3d(label)
    assert np.nanmedian(points[..., 2]) > 1.0  # metres in front of cam01


def test_training_loss_on_real_labels_is_finite(real_run):
    summary, _ = real_run
    training = summary.training
    assert "error" not in training, training
    assert training["steps"] == TRAIN_STEPS and training["cameras"] == CAMERAS[:3]
    assert math.isfinite(training["loss"]), training
    import torch

    from epipose_core.models import read_checkpoint

    weights = read_checkpoint(training["checkpoint"])["model"]
    broken = [name for name, tensor in weights.items() if not torch.isfinite(tensor).all()]
    assert broken == [], f"non-finite weights in the checkpoint: {broken[:5]}"


def test_every_published_monocular_skeleton_is_finite(real_run):
    summary, out = real_run
    assert summary.monocular["camera"] == "cam04" and summary.monocular["held_out"]
    topics = [topic.name for topic in BagReader(out).topics() if topic.name.endswith("/pose3d")]
    assert topics == ["/cam04/pose3d"]
    skeletons = [conversions.cloud_to_pose3d(cloud)[0] for cloud in _messages(out, topics[0])]
    assert len(skeletons) >= 0.95 * FRAMES
    finite = sum(bool(np.isfinite(points).all()) for points in skeletons)
    assert finite == len(skeletons), f"{finite} of {len(skeletons)} skeletons are finite"


# --- from-videos with --scale (how the bag was made) ----------------------------------------


def test_from_videos_scale_shrinks_images_and_scales_the_intrinsics(tmp_path, capsys):
    cameras = ring_of_cameras(2, image_size=(96, 64), focal_px=90, names=["left", "right"])
    for camera in cameras:
        writer = cv2.VideoWriter(
            str(tmp_path / f"{camera.name}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 25, (96, 64)
        )
        for frame in walking_person(3):
            writer.write(render_person_view(camera, frame))
        writer.release()
    calibration = tmp_path / "rig.json"
    save_calibration(calibration, cameras)
    out = tmp_path / "small.mcap"
    videos = [str(tmp_path / f"{camera.name}.avi") for camera in cameras]
    arguments = ["--calibration", str(calibration), "--out", str(out), "--scale", "0.5"]
    assert main(["bag", "from-videos", *videos, *arguments, "--max-frames", "2"]) == 0
    assert "wrote" in capsys.readouterr().out
    rig = read_rig(out)
    assert rig.frames == 2
    for camera, original in zip(rig.cameras, cameras, strict=True):
        assert (camera.width, camera.height) == (48, 32)
        # pixel centres at integers: u' = (u + 0.5) / 2 - 0.5
        assert np.allclose(camera.K[[0, 1], [0, 1]], original.K[[0, 1], [0, 1]] / 2)
        assert np.allclose(camera.K[:2, 2], (original.K[:2, 2] + 0.5) / 2 - 0.5)
        assert np.allclose(camera.dist, original.dist)
    image = _messages(out, "/left/image_raw/compressed")[0]
    assert conversions.compressed_to_array(image).shape == (32, 48, 3)
    assert np.allclose(rig.reference[1].R, cameras[1].R)


@pytest.mark.parametrize("scale", [0.0, 1.5])
def test_from_videos_refuses_a_scale_outside_zero_to_one(tmp_path, scale):
    from epipose_ros.commands.make_bags import bag_from_videos

    with pytest.raises(ValueError, match="scale must be in"):
        bag_from_videos([tmp_path / "a.avi", tmp_path / "b.avi"], tmp_path / "x.mcap", scale=scale)
