"""`epipose pipeline` on the committed tiny bag: real nodes over DDS, outputs recorded to MCAP and
read back by two independent readers; and the bags the project writes."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import SMALL_TRAINER_PARAMS
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from repo_paths import BAGS, TINY
from rosbags.highlevel import AnyReader

from epipose_core.cameras.calibration_files import save_calibration
from epipose_core.geometry import relative_rotation_errors_deg
from epipose_core.models import load_checkpoint
from epipose_core.synthetic import render_person_view, ring_of_cameras, walking_person
from epipose_ros import conversions
from epipose_ros.bag import BagError, BagReader
from epipose_ros.commands.evaluate import evaluate_recording
from epipose_ros.commands.make_bags import SynthOptions, bag_from_videos, synthesize_bag
from epipose_ros.commands.offline import calibrate_bag, read_rig
from epipose_ros.commands.pipeline import PipelineOptions, run_pipeline


@pytest.fixture(scope="module")
def pipeline_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pipeline")
    params = folder / "params.yaml"
    params.write_text(SMALL_TRAINER_PARAMS)
    out = folder / "out.mcap"
    options = PipelineOptions(
        detector="ground_truth", noise_px=1.0, params_file=str(params), train_steps=3
    )
    return run_pipeline(TINY, out, options), out


def _decoded_with_mcap(path: Path) -> dict[str, list]:
    messages: dict[str, list] = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, _, decoded in reader.iter_decoded_messages():
            messages.setdefault(channel.topic, []).append(decoded)
    return messages


def test_pipeline_publishes_a_pose_per_image_and_a_label_per_frame(pipeline_run):
    summary, out = pipeline_run
    rig = read_rig(TINY)
    counts = {topic.name: topic.message_count for topic in BagReader(out).topics()}
    for camera in rig.names:
        assert counts[f"/{camera}/pose2d"] == rig.frames
        assert counts[f"/{camera}/pose3d_label"] >= 0.95 * rig.frames
    assert counts["/epipose/extrinsics"] >= 1
    assert summary.detector_stats["dropped_oldest"] == 0


def test_pipeline_trains_and_the_held_out_camera_gets_monocular_skeletons(pipeline_run):
    summary, out = pipeline_run
    rig = read_rig(TINY)
    assert summary.training["steps"] == 3 and summary.training["cameras"] == ["cam0", "cam1"]
    assert summary.training["samples"] >= 0.9 * 2 * rig.frames
    checkpoint = Path(summary.training["checkpoint"])
    assert checkpoint == out.with_name("out_training") / "run" / "last.pt"
    model = load_checkpoint(checkpoint)
    assert model.config.input_size == 64 and model.config.depth_bins == 8
    counts = {topic.name: topic.message_count for topic in BagReader(out).topics()}
    assert counts["/cam2/pose3d"] == counts["/cam2/skeleton"] == rig.frames
    assert "/cam0/pose3d" not in counts
    monocular = summary.monocular
    assert monocular["camera"] == "cam2" and monocular["held_out"]
    assert monocular["skeletons"] == rig.frames and monocular["skipped"] == 0
    # three steps teach little, but the errors are measured and finite
    scored = summary.scored("monocular")
    assert 0 < scored["pmpjpe_mm"] < 1000 and np.isfinite(scored["mpjpe_mm"])
    skeleton = next(BagReader(out).messages(topics=["/cam2/pose3d"])).message
    assert skeleton.header.frame_id == "cam2_optical_frame"
    assert "monocular model on cam2 (held out of training): 60 skeletons" in summary.text()


def test_a_trained_model_runs_on_another_camera_without_training(pipeline_run, tmp_path):
    trained, _ = pipeline_run
    out = tmp_path / "given.mcap"
    options = PipelineOptions(
        detector="ground_truth", model_checkpoint=trained.training["checkpoint"],
        inference_camera="cam0",
    )  # fmt: skip
    summary = run_pipeline(TINY, out, options)
    assert summary.training == {
        "checkpoint": trained.training["checkpoint"], "cameras": [], "given": True
    }  # fmt: skip
    assert not out.with_name("given_training").exists()
    assert summary.monocular["camera"] == "cam0" and summary.monocular["held_out"] is None
    assert summary.monocular["skeletons"] == read_rig(TINY).frames
    assert "monocular model on cam0 (given model)" in summary.text()
    with pytest.raises(ValueError, match="no such file"):
        run_pipeline(TINY, out, PipelineOptions(model_checkpoint=str(tmp_path / "none.pt")))


def test_pipeline_extrinsics_match_the_bag_reference(pipeline_run):
    _, out = pipeline_run
    rig = read_rig(TINY)
    extrinsics = [m.message for m in BagReader(out).messages(topics=["/epipose/extrinsics"])]
    poses = conversions.pose_array_to_extrinsics(extrinsics[-1])
    assert len(poses) == len(rig.names)  # poses[i] is camera i, in the bag's order
    assert np.allclose(poses[0][0], np.eye(3)) and np.allclose(poses[0][1], 0)
    errors = relative_rotation_errors_deg(
        np.stack([R for R, _ in poses]), np.stack([camera.R for camera in rig.reference])
    )
    assert max(errors.values()) < 1.0


def test_pipeline_labels_are_in_each_camera_frame_and_near_the_truth(pipeline_run):
    summary, out = pipeline_run
    assert summary.scored("labels")["pmpjpe_mm"] < 40
    label = next(BagReader(out).messages(topics=["/cam1/pose3d_label"])).message
    assert label.header.frame_id == "cam1_optical_frame"
    points, _ = conversions.cloud_to_pose3d(label)
    assert np.nanmedian(points[..., 2]) > 1.0  # in front of camera 1
    written = json.loads(out.with_suffix(".summary.json").read_text())
    assert written["evaluation"]["extrinsics"]["max_deg"] < 1.0


def test_pipeline_and_eval_print_the_same_figures(pipeline_run, tmp_path):
    summary, out = pipeline_run
    report = evaluate_recording(out, tmp_path / "eval")
    table = report.text.splitlines()
    printed = summary.text().splitlines()
    # The table and the extrinsics lines, which carry every figure, are the same lines.
    figures = [line for line in table if "mm" in line or "deg" in line]
    assert figures and all(line in printed for line in figures)
    assert (
        report.numbers["sets"]["labels"]["protocols"]
        == summary.evaluation["sets"]["labels"]["protocols"]
    )


def test_pipeline_output_decodes_with_mcap_and_rosbags(pipeline_run):
    _, out = pipeline_run
    by_mcap = _decoded_with_mcap(out)
    with AnyReader([out]) as reader:
        by_rosbags = {}
        for connection, _, raw in reader.messages():
            by_rosbags.setdefault(connection.topic, []).append(
                reader.deserialize(raw, connection.msgtype)
            )
    assert {t: len(m) for t, m in by_mcap.items()} == {t: len(m) for t, m in by_rosbags.items()}
    ours = [m.message for m in BagReader(out).messages(topics=["/cam0/pose2d"])]
    theirs = by_rosbags["/cam0/pose2d"]
    assert bytes(ours[3].data) == bytes(theirs[3].data)
    assert [f.name for f in by_mcap["/cam0/pose2d"][0].fields] == ["u", "v", "confidence", "id"]


def test_pipeline_output_has_every_camera_frame_on_tf_static(pipeline_run):
    _, out = pipeline_run
    rig = read_rig(TINY)
    frames = [f"{name}_optical_frame" for name in rig.names]
    with AnyReader([out]) as reader:
        (connection,) = [c for c in reader.connections if c.topic == "/tf_static"]
        assert connection.msgtype == "tf2_msgs/msg/TFMessage"
        assert "transient_local" in str(connection.ext.offered_qos_profiles).lower()
        (by_rosbags,) = [reader.deserialize(raw, connection.msgtype)
                         for _, _, raw in reader.messages([connection])]  # fmt: skip
    (by_mcap,) = _decoded_with_mcap(out)["/tf_static"]
    for message in (by_rosbags, by_mcap):
        assert [t.child_frame_id for t in message.transforms] == frames
        assert {t.header.frame_id for t in message.transforms} == {"epipose_rig"}
    # The same poses as /epipose/extrinsics, now by name: each camera against the reference.
    named = conversions.tf_to_extrinsics(by_mcap)
    errors = relative_rotation_errors_deg(
        np.stack([named[frame][0] for frame in frames]),
        np.stack([camera.R for camera in rig.reference]),
    )
    assert max(errors.values()) < 1.0
    assert np.allclose(named[frames[0]][0], np.eye(3)) and np.allclose(named[frames[0]][1], 0)


@pytest.mark.parametrize("bag", sorted(BAGS.glob("*.mcap")), ids=lambda p: p.name)
def test_committed_bags_decode_with_both_readers(bag):
    by_mcap = _decoded_with_mcap(bag)
    with AnyReader([bag]) as reader:
        count = sum(
            1
            for connection, _, raw in reader.messages()
            if reader.deserialize(raw, connection.msgtype) is not None
        )
    assert count == sum(len(messages) for messages in by_mcap.values()) > 0


def test_synthesized_bag_is_reproducible(tmp_path):
    # Messages, not bytes: rclpy leaves CDR padding bytes uninitialised.
    options = SynthOptions(cameras=2, frames=3, width=64, height=48, seed=3)
    first = list(BagReader(synthesize_bag(tmp_path / "a.mcap", options)).messages())
    second = list(BagReader(synthesize_bag(tmp_path / "b.mcap", options)).messages())
    assert len(first) == len(second) == 2 + 3 * (1 + 2 * 2)  # the rig as PoseArray and TF
    assert first == second


def test_truncated_bag_reports_and_yields_its_complete_messages(tmp_path):
    cut = tmp_path / "cut.mcap"
    data = (BAGS / "demo.mcap").read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    reader = BagReader(cut)
    complete = list(reader.messages(strict=False))
    assert 0 < len(complete) < BagReader(BAGS / "demo.mcap").message_count
    assert reader.damage is not None and "truncated at byte" in str(reader.damage)
    with pytest.raises(BagError, match=f"after {len(complete)} complete messages"):
        list(BagReader(cut).messages())


def test_offline_calibrate_matches_reference():
    result, rig = calibrate_bag(TINY, "ground_truth")
    errors = relative_rotation_errors_deg(result.rotations, np.stack([c.R for c in rig.reference]))
    assert max(errors.values()) < 1.0


def test_from_videos_names_cameras_after_the_files_and_uses_the_calibration(tmp_path):
    cameras = ring_of_cameras(
        3, image_size=(96, 64), focal_px=90, names=["left", "middle", "right"]
    )
    joints = walking_person(4)
    for camera in cameras:
        writer = cv2.VideoWriter(
            str(tmp_path / f"{camera.name}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 25, (96, 64)
        )
        for frame in joints:
            writer.write(render_person_view(camera, frame))
        writer.release()
    calibration = tmp_path / "rig.json"
    save_calibration(calibration, cameras)
    order = ["right", "left", "middle"]
    out = bag_from_videos(
        [tmp_path / f"{name}.avi" for name in order], tmp_path / "v.mcap", calibration
    )
    rig = read_rig(out)
    assert rig.names == order and rig.frames == 4 and rig.compressed
    by_name = {camera.name: camera for camera in cameras}
    for camera in rig.cameras:
        assert np.allclose(camera.K, by_name[camera.name].K)
    assert np.allclose(rig.reference[0].R, by_name["right"].R)
    with pytest.raises(ValueError, match="cannot open video"):
        bag_from_videos([tmp_path / "left.avi", tmp_path / "nope.avi"], tmp_path / "x.mcap")


def test_label_cache_of_the_tiny_bag(tmp_path):
    from epipose_ros.commands.label import build_label_cache

    meta = build_label_cache(TINY, tmp_path / "cache", "ground_truth", size=64)
    arrays = np.load(tmp_path / "cache" / "labels.npz")
    assert meta["crops"] == len(arrays["targets"]) >= 0.9 * 3 * 60
    assert len(list((tmp_path / "cache" / "images").glob("*.jpg"))) == meta["crops"]
    assert cv2.imread(str(tmp_path / "cache" / "images" / "000000.jpg")).shape == (64, 64, 3)
    # the pseudo-label targets agree with the ground truth's (both scale-free)
    error = np.abs(arrays["targets"] - arrays["truth_targets"])
    assert np.nanmean(error) < 0.03 and np.abs(arrays["targets"][..., :2]).max() < 0.6
    assert meta["against_reference"]["max_deg"] < 1.0


def test_a_wait_that_times_out_is_an_error_naming_what_did_not_come():
    from ros_fixtures import RosHarness

    from epipose_ros.commands.node_session import Monitor, PipelineError

    ros = RosHarness()
    try:
        monitor = ros.add(Monitor(["cam0"], None, context=ros.context))
        with pytest.raises(PipelineError, match="/epipose/flush is not available after 1 s"):
            monitor.call("/epipose/flush", timeout_s=1)
        with pytest.raises(PipelineError, match="parameter services of trainer"):
            monitor.set_parameter("trainer", "training_enabled", True)
    finally:
        ros.close()


def test_pipeline_at_the_recorded_timing_waits_for_what_the_detector_received(tmp_path):
    """--rate replays as a live rig delivers: the detector may drop frames, and the pipeline
    ends once it is idle instead of waiting for every image."""
    summary = run_pipeline(TINY, tmp_path / "out.mcap", PipelineOptions(rate=2.0, learn=False))
    assert summary.calibration and summary.labels["labels"] >= 0.5 * read_rig(TINY).frames
    assert summary.scored("labels")["pmpjpe_mm"] < 40


def test_pipeline_labels_every_person_with_stable_ids_on_cameras_whose_clocks_disagree(tmp_path):
    """Issue 12 end to end over DDS: 2 people on crossing paths, 4 cameras whose clocks are off
    by 0, +33, -50, +67 ms. The calibration node finds the offsets, synchronises by them,
    and publishes both people in every label, with ids that never switch (eval's count)."""
    offsets_ms = (0.0, 33.0, -50.0, 67.0)
    bag = synthesize_bag(tmp_path / "people.mcap",
                         SynthOptions(cameras=4, frames=90, width=240, height=180, people=2,
                                      time_offsets_ms=offsets_ms, seed=2))  # fmt: skip
    calibration = tmp_path / "rig.json"
    options = PipelineOptions(detector="ground_truth", noise_px=0.5, learn=False,
                              calibration_file=str(calibration))  # fmt: skip
    summary = run_pipeline(bag, tmp_path / "out.mcap", options)
    found = json.loads(calibration.read_text())["cameras"]
    estimated = [1e3 * camera["time_offset_s"] for camera in found]
    assert np.abs(np.array(estimated) - offsets_ms).max() < 3.0, estimated
    labels_of_cam1 = BagReader(tmp_path / "out.mcap").messages(topics=["/cam1/pose3d_label"])
    rows = [len(conversions.read_pose3d(item.message).points) for item in labels_of_cam1]
    assert len(rows) >= 0.9 * 90 and np.mean(np.array(rows) == 2) >= 0.9
    # the summary counts the sets labelled and the people in them apart (two per set here)
    counted = summary.labels
    assert counted["labelled_sets"] <= counted["sets"] <= 90, counted
    assert counted["labels"] >= 1.8 * counted["labelled_sets"] >= 1.8 * 0.9 * 90, counted
    assert f"{counted['labelled_sets']} of {counted['sets']} synchronised sets, " in summary.text()
    labels = summary.evaluation["sets"]["labels"]
    assert labels["identity_switches"] == 0
    assert labels["protocols"]["h36m17"]["pmpjpe_mm"] < 40
    assert summary.evaluation["extrinsics"]["max_deg"] < 1.0
    # what the views settled, per camera, in the node's /diagnostics (recorded into OUT):
    # nothing, for detections that are the truth and 0.5 px of noise
    statuses = [
        conversions.diagnostic_values(item.message).get("epipose/calibration", {})
        for item in BagReader(tmp_path / "out.mcap").messages(topics=["/diagnostics"])
    ]
    last = [status for status in statuses if "left_right_repairs/cam0" in status][-1]
    for name in ("left_right_repairs", "unconfirmed_parts"):
        counts = [int(last[f"{name}/cam{index}"]) for index in range(4)]
        assert counts == [0, 0, 0, 0], (name, counts)


def test_two_pipelines_side_by_side_neither_hear_each_other_nor_leak_onto_the_network(tmp_path):
    """Each run's nodes talk on a private domain, discovered on this host only: two at once
    record only their own messages, and a listener on the environment's domain hears none."""
    import threading

    from ros_fixtures import RosHarness
    from sensor_msgs.msg import PointCloud2

    rig = read_rig(TINY)
    heard: list[str] = []
    ros = RosHarness()  # the test's own context: the environment's ROS_DOMAIN_ID
    listener = ros.node("network")
    for camera in rig.names:
        topic = f"/{camera}/pose2d"
        listener.create_subscription(PointCloud2, topic, lambda _, t=topic: heard.append(t), 10)
    summaries = {}

    def run(name: str) -> None:
        options = PipelineOptions(detector="ground_truth", learn=False)
        summaries[name] = run_pipeline(TINY, tmp_path / f"{name}.mcap", options)

    try:
        threads = [threading.Thread(target=run, args=(name,)) for name in ("a", "b")]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=300)
    finally:
        ros.close()
    assert set(summaries) == {"a", "b"}
    for name in ("a", "b"):
        counts = {
            topic.name: topic.message_count
            for topic in BagReader(tmp_path / f"{name}.mcap").topics()
        }
        for camera in rig.names:  # one run's messages each, not both runs'
            assert counts[f"/{camera}/pose2d"] == rig.frames
    assert heard == []
    assert summaries["a"].dds != summaries["b"].dds and "this host only" in summaries["a"].dds
