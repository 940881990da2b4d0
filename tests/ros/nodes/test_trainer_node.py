"""The trainer node over DDS: samples from a replayed pipeline output, training, checkpoints,
and a SIGKILL mid-training followed by a restart that resumes with the store intact."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from repo_paths import TINY

torch = pytest.importorskip("torch")

from rclpy.parameter import Parameter  # noqa: E402
from ros_fixtures import RosHarness, wait_for  # noqa: E402

from epipose_core.models import read_checkpoint  # noqa: E402
from epipose_core.training.online import SampleStore  # noqa: E402
from epipose_ros.commands.pipeline import PipelineOptions, run_pipeline  # noqa: E402
from epipose_ros.nodes.bag_player import BagPlayer  # noqa: E402
from epipose_ros.nodes.trainer import TrainerNode  # noqa: E402

CAMERAS = ["cam0", "cam1", "cam2"]
SMALL = {
    "model_kind": "image",
    "input_size": 64,
    "backbone": 18,
    "depth_bins": 8,
    "batch_size": 8,
    "min_samples": 16,
}


@pytest.fixture(scope="module")
def labelled_bag(tmp_path_factory):
    """The tiny bag through the pipeline, images recorded too: what a live rig would carry."""
    out = tmp_path_factory.mktemp("labelled") / "out.mcap"
    run_pipeline(
        TINY, out, PipelineOptions(detector="ground_truth", record_images=True, learn=False)
    )
    return out


def _parameters(folder: Path, **extra) -> dict:
    return {
        "cameras": CAMERAS,
        "dataset_dir": str(folder / "dataset"),
        "run_dir": str(folder / "run"),
        "image_transport": "compressed",
        "reliable_images": True,
        # a replay at 4x the recorded rate: the subscription keeps every image (live: 5)
        "image_queue_depth": 200,
        "checkpoint_period_s": 0.5,
        **SMALL,
        **extra,
    }


@pytest.fixture(scope="module")
def trained(labelled_bag, tmp_path_factory):
    """A trainer node fed the labelled bag over DDS until its first checkpoint; its folder."""
    tmp_path = tmp_path_factory.mktemp("trained")
    ros = RosHarness()
    try:
        node = ros.add(
            TrainerNode(
                context=ros.context,
                parameter_overrides=[
                    Parameter(k, value=v) for k, v in _parameters(tmp_path).items()
                ],
            )
        )
        player = ros.add(BagPlayer(labelled_bag, rate=4.0, context=ros.context))
        assert wait_for(
            lambda: all(
                player.count_subscribers(t) > 0
                for t in player.topics
                if "image" in t or "label" in t
            )
        )
        player.play()
        assert wait_for(lambda: len(node.store) >= 0.9 * 3 * 60, 30)
        assert wait_for(lambda: node.checkpoints >= 1, 120)
        errors = node.errors
    finally:
        ros.close()
    return tmp_path, errors


def test_trainer_node_stores_samples_and_trains(trained):
    folder, errors = trained
    assert len(SampleStore(folder / "dataset")) >= 0.9 * 3 * 60 and errors == 0
    assert read_checkpoint(folder / "run" / "last.pt")["training"]["step"] >= 1


def _start(folder: Path, **extra) -> subprocess.Popen:
    arguments = []
    for name, value in _parameters(folder, **extra).items():
        text = (
            "[" + ", ".join(value) + "]"
            if isinstance(value, list)
            else str(value).lower()
            if isinstance(value, bool)
            else str(value)
        )
        arguments += ["-p", f"{name}:={text}"]
    return subprocess.Popen(
        [sys.executable, "-m", "epipose_ros.nodes.trainer", "--ros-args", *arguments],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ),
    )


def test_sigkill_mid_training_then_restart_resumes(trained, tmp_path):
    shutil.copytree(trained[0], tmp_path, dirs_exist_ok=True)
    samples = len(SampleStore(tmp_path / "dataset"))
    checkpoint = tmp_path / "run" / "last.pt"
    process = _start(tmp_path)
    try:
        start_step = read_checkpoint(checkpoint)["training"]["step"]
        deadline = time.monotonic() + 120
        while read_checkpoint(checkpoint)["training"]["step"] <= start_step + 1:
            assert time.monotonic() < deadline and process.poll() is None
            time.sleep(0.2)
    finally:
        process.send_signal(signal.SIGKILL)  # no chance to clean up
        output, _ = process.communicate(timeout=30)
    killed_at = read_checkpoint(checkpoint)["training"]["step"]
    assert len(SampleStore(tmp_path / "dataset")) == samples
    process = _start(tmp_path)
    try:
        deadline = time.monotonic() + 120
        while read_checkpoint(checkpoint)["training"]["step"] <= killed_at:
            assert time.monotonic() < deadline and process.poll() is None
            time.sleep(0.2)
    finally:
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=60)
    assert f"training from step {killed_at}" in output, output[-2000:]
    assert process.returncode == 0, output[-2000:]


def test_ctrl_c_writes_a_checkpoint_of_the_step_reached(trained, tmp_path):
    """SIGINT long before the next periodic checkpoint: the step reached is not lost."""
    from diagnostic_msgs.msg import DiagnosticArray

    from epipose_ros import conversions

    shutil.copytree(trained[0], tmp_path, dirs_exist_ok=True)
    checkpoint = tmp_path / "run" / "last.pt"
    start_step = read_checkpoint(checkpoint)["training"]["step"]
    steps: list[int] = []

    def heard(message: DiagnosticArray) -> None:
        status = conversions.diagnostic_values(message).get("epipose/trainer")
        if status and "step" in status:
            steps.append(int(status["step"]))

    ros = RosHarness()
    ros.node("listener").create_subscription(DiagnosticArray, "/diagnostics", heard, 10)
    process = _start(tmp_path, checkpoint_period_s=3600.0)
    try:
        assert wait_for(lambda: steps and steps[-1] >= start_step + 3, 120)
    finally:
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=60)
        ros.close()
    assert process.returncode == 0, output[-2000:]
    final_step = read_checkpoint(checkpoint)["training"]["step"]
    assert final_step >= steps[-1] >= start_step + 3, output[-2000:]
    assert f"checkpoint at step {final_step}" in output


def test_trainer_parameters_pause_and_budget_training_at_run_time(trained, tmp_path):
    shutil.copytree(trained[0], tmp_path, dirs_exist_ok=True)
    start_step = read_checkpoint(tmp_path / "run" / "last.pt")["training"]["step"]
    ros = RosHarness()
    try:
        overrides = _parameters(tmp_path, training_enabled=False, checkpoint_period_s=600.0)
        node = ros.add(
            TrainerNode(
                context=ros.context,
                parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()],
            )
        )
        assert wait_for(lambda: node.idle_passes >= 3, 30)  # the worker looked three times
        assert node.trainer.step_count == start_step  # paused: stores, does not train
        budget = start_step + 2
        results = node.set_parameters(
            [Parameter("max_steps", value=budget), Parameter("training_enabled", value=True)]
        )
        assert all(result.successful for result in results)
        assert wait_for(lambda: node.done, 120)
        assert node.trainer.step_count == budget
        assert read_checkpoint(tmp_path / "run" / "last.pt")["training"]["step"] == budget
        refused = node.set_parameters([Parameter("input_size", value=32)])[0]
        assert not refused.successful and "read-only" in refused.reason
        negative = node.set_parameters([Parameter("max_steps", value=-1)])[0]
        assert not negative.successful
    finally:
        ros.close()


def _cam0_publishers(ros) -> dict:
    """What a rig publishes for cam0, matched by the trainer node's subscriptions."""
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2

    from epipose_ros.topic_qos import RESULT_QOS

    source = ros.node("source")
    publishers = {
        "image": source.create_publisher(Image, "cam0/image_raw", RESULT_QOS),
        "info": source.create_publisher(CameraInfo, "cam0/camera_info", 10),
        "pose": source.create_publisher(PointCloud2, "cam0/pose2d", RESULT_QOS),
        "label": source.create_publisher(PointCloud2, "cam0/pose3d_label", RESULT_QOS),
    }
    assert wait_for(lambda: all(p.get_subscription_count() > 0 for p in publishers.values()))
    return publishers


@pytest.mark.parametrize("order", ["label_first", "camera_info_last", "camera_info_after_all"])
def test_trainer_pairs_messages_in_any_order(tmp_path, order):

    from epipose_core.synthetic import render_person_view, ring_of_cameras, walking_person
    from epipose_ros import conversions

    ros = RosHarness()
    try:
        node = ros.add(
            TrainerNode(
                context=ros.context,
                parameter_overrides=[
                    Parameter(k, value=v)
                    for k, v in _parameters(
                        tmp_path, cameras=["cam0"], image_transport="raw"
                    ).items()
                ],
            )
        )
        publishers = _cam0_publishers(ros)
        camera = ring_of_cameras(1, image_size=(160, 120), focal_px=150)[0]
        joints = walking_person(2)[0]
        header = conversions.header(1_000, "cam0_optical_frame")
        messages = {
            "image": conversions.array_to_image(render_person_view(camera, joints), header),
            "info": conversions.camera_to_camera_info(camera, header),
            "pose": conversions.pose2d_to_cloud(
                camera.project(joints)[None], np.ones((1, 17)), header
            ),
            "label": conversions.pose3d_to_cloud(
                camera.to_camera_frame(joints)[None], np.ones((1, 17)), header
            ),
        }
        sequence = {
            "label_first": ["info", "label", "image", "pose"],
            "camera_info_last": ["image", "pose", "info", "label"],
            "camera_info_after_all": ["image", "pose", "label", "info"],
        }[order]
        kinds = {"image": "image", "pose": "pose", "label": "label", "info": "camera_info"}
        for name in sequence:  # the order is the point: each handled before the next is sent
            kind = kinds[name]
            before = node.received[kind]
            publishers[name].publish(messages[name])
            assert wait_for(lambda k=kind, b=before: node.received[k] > b, 15), name
        assert wait_for(lambda: len(node.store) == 1, 10), node.errors
        assert node.errors == 0
        image, targets, _ = node.store.sample(0)
        assert image.shape == (64, 64, 3) and np.abs(targets[:, :2]).max() < 0.5
    finally:
        ros.close()


def test_trainer_refuses_at_start_a_run_folder_of_another_model(trained, tmp_path):
    from epipose_core.models import CheckpointError

    shutil.copytree(trained[0], tmp_path, dirs_exist_ok=True)
    ros = RosHarness()
    try:
        bigger = _parameters(tmp_path, depth_bins=16)  # the run folder holds an 8-bin model
        with pytest.raises(CheckpointError, match="use another run folder"):
            TrainerNode(
                context=ros.context,
                parameter_overrides=[Parameter(k, value=v) for k, v in bigger.items()],
            )
        assert read_checkpoint(tmp_path / "run" / "last.pt")["config"]["depth_bins"] == 8
    finally:
        ros.close()


@pytest.mark.parametrize("kind", ["image", "lifter"])
def test_a_label_with_a_gated_joint_does_not_make_the_loss_nan(tmp_path, kind):
    """Real detections leave joints the reprojection gate rejects: NaN in the label with
    confidence 0. They must train as weight 0, not turn the loss and the weights NaN."""

    from epipose_core.models import load_checkpoint, non_finite_tensors
    from epipose_core.synthetic import render_person_view, ring_of_cameras, walking_person
    from epipose_ros import conversions

    ros = RosHarness()
    try:
        overrides = _parameters(
            tmp_path,
            cameras=["cam0"],
            image_transport="raw",
            batch_size=4,
            min_samples=4,
            max_steps=3,
            model_kind=kind,
        )
        node = ros.add(
            TrainerNode(
                context=ros.context,
                parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()],
            )
        )
        publishers = _cam0_publishers(ros)
        camera = ring_of_cameras(1, image_size=(160, 120), focal_px=150)[0]
        motion = walking_person(6)
        for frame, joints in enumerate(motion):
            header = conversions.header(1_000 + frame, "cam0_optical_frame")
            label = camera.to_camera_frame(joints)
            confidence = np.ones(17)
            label[13], confidence[13] = np.nan, 0.0  # the left wrist failed the gate
            publishers["info"].publish(conversions.camera_to_camera_info(camera, header))
            publishers["image"].publish(
                conversions.array_to_image(render_person_view(camera, joints), header)
            )
            publishers["pose"].publish(
                conversions.pose2d_to_cloud(camera.project(joints)[None], np.ones((1, 17)), header)
            )
            publishers["label"].publish(
                conversions.pose3d_to_cloud(label[None], confidence[None], header)
            )
            time.sleep(0.05)
        assert wait_for(lambda: node.done, 60), (len(node.store), node.errors)
        assert np.isfinite(node.trainer.last_loss), node.trainer.last_loss
        assert node.trainer.skipped_steps == 0
        _, targets, weights = node.store.sample(0)
        assert np.isfinite(targets).all() and weights[13] == 0 and (weights[:13] > 0).all()
        model = load_checkpoint(tmp_path / "run" / "last.pt")
        assert non_finite_tensors(model.state_dict()) == []
    finally:
        ros.close()


def test_trainer_stores_one_sample_per_labelled_person_and_counts_one_without_a_pose2d(
    tmp_path,
):
    """Four people: the detector saw 3, 0 and 1 (track ids 7, 3, 5), the label holds 1, 2 and 0
    (rig-wide ids 1, 2, 0), so 2 has no pose2d row and 3 no label. The trainer pairs them by
    geometry alone: one sample each for 0 and 1 (in label-id order), cropped around its own
    pose2d row, and one labelled person counted without a pose2d on /diagnostics."""
    from diagnostic_msgs.msg import DiagnosticArray
    from people_scene import people_frame

    from epipose_core.training.targets import Crop, crop_image
    from epipose_ros import conversions

    ros = RosHarness()
    try:
        overrides = _parameters(
            tmp_path, cameras=["cam0"], image_transport="raw", diagnostics_period_s=0.1
        )
        node = ros.add(
            TrainerNode(
                context=ros.context,
                parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()],
            )
        )
        publishers = _cam0_publishers(ros)
        statuses: list[dict] = []
        ros.node("listener").create_subscription(
            DiagnosticArray,
            "/diagnostics",
            lambda m: statuses.append(conversions.diagnostic_values(m).get("epipose/trainer")),
            10,
        )
        camera, people, image = people_frame(4)
        header = conversions.header(1_000, "cam0_optical_frame")
        detected, labelled = [3, 0, 1], [1, 2, 0]
        keypoints = camera.project(people[detected])
        keypoints += np.random.default_rng(0).normal(0, 1.0, keypoints.shape)  # detector noise
        publishers["info"].publish(conversions.camera_to_camera_info(camera, header))
        publishers["image"].publish(conversions.array_to_image(image, header))
        publishers["pose"].publish(
            conversions.pose2d_to_cloud(keypoints, np.ones((3, 17)), header, ids=[7, 3, 5])
        )
        labels = camera.to_camera_frame(people[labelled]) * 0.8  # the rig's scale is its own
        publishers["label"].publish(
            conversions.pose3d_to_cloud(labels, np.ones((3, 17)), header, ids=labelled)
        )
        assert wait_for(lambda: node.skipped["no_pose2d_match"] == 1, 10), node.skipped
        assert wait_for(lambda: len(node.store) == 2, 10) and node.errors == 0
        assert node.skipped["no_crop"] == node.skipped["no_pelvis"] == 0
        crops = []
        for position, person in enumerate([0, 1]):
            arrays = node.store.arrays(position)
            crops.append(Crop(arrays["crop_corner"], float(arrays["crop_side"]), 64))
            row = detected.index(person)
            assert np.allclose(crops[-1].to_image(arrays["keypoints"]), keypoints[row], atol=1e-3)
            expected = camera.to_camera_frame(people[person]) * 0.8
            assert np.allclose(arrays["label_camera"], expected, atol=1e-5)
        for position, (own, other) in enumerate([crops, crops[::-1]]):
            stored = node.store.sample(position)[0].astype(float)  # JPEG: compare, not equal
            own_error = np.abs(stored - crop_image(image, own)).mean()
            assert own_error < 0.5 * np.abs(stored - crop_image(image, other)).mean()
        assert wait_for(
            lambda: any(s and s.get("labels_without_pose2d") == "1" for s in statuses), 5
        )
    finally:
        ros.close()
