"""The inference node over DDS: skeletons from one camera, and hot reload of a newer model."""

from __future__ import annotations

import os

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from helpers import facing  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from ros_fixtures import wait_for  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, PointCloud2  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

from epipose_core.models import IntegralPoseNet, ModelConfig, save_checkpoint  # noqa: E402
from epipose_core.synthetic import (  # noqa: E402
    render_person_view,  # noqa: E402
    ring_of_cameras,
    walking_person,
)
from epipose_ros import conversions  # noqa: E402
from epipose_ros.nodes.inference import InferenceNode  # noqa: E402
from epipose_ros.topic_qos import RESULT_QOS  # noqa: E402

CONFIG = ModelConfig(backbone=18, n_joints=17, depth_bins=8, input_size=64)


def _model(seed: int) -> IntegralPoseNet:
    torch.manual_seed(seed)
    model = IntegralPoseNet(CONFIG)
    with torch.no_grad():  # sharp random peaks: joints spread over the crop like a trained
        model.final_layer.weight.normal_(std=1e5)  # model's (a fresh head puts all at the centre)
    return model


def _replace(path, write, mtime_ns: int) -> None:
    """Put new content at ``path`` in one step, with a surely newer mtime, as a trainer's
    atomic write does (the node must never see the content without the mtime)."""
    staged = path.with_name("staged.pt")
    write(staged)
    os.utime(staged, ns=(mtime_ns, mtime_ns))
    os.replace(staged, path)


def test_inference_publishes_skeletons_and_reloads_a_newer_checkpoint(ros, tmp_path):
    checkpoint = save_checkpoint(tmp_path / "model.pt", _model(0))
    node = ros.add(
        InferenceNode(
            context=ros.context,
            parameter_overrides=[
                Parameter("camera", value="cam0"),
                Parameter("checkpoint", value=str(checkpoint)),
                Parameter("reliable_images", value=True),
                Parameter("reload_period_s", value=0.1),
            ],
        )
    )
    source = ros.node("source")
    images = source.create_publisher(Image, "cam0/image_raw", RESULT_QOS)
    infos = source.create_publisher(CameraInfo, "cam0/camera_info", 10)
    poses = source.create_publisher(PointCloud2, "cam0/pose2d", RESULT_QOS)
    received: list[PointCloud2] = []
    source.create_subscription(PointCloud2, "cam0/pose3d", received.append, RESULT_QOS)
    assert wait_for(
        lambda: images.get_subscription_count() > 0 and poses.get_subscription_count() > 0
    )
    camera = ring_of_cameras(1, image_size=(160, 120), focal_px=150)[0]
    joints = walking_person(2)[0]

    def send(stamp_ns: int) -> None:
        message_header = conversions.header(stamp_ns, "cam0_optical_frame")
        infos.publish(conversions.camera_to_camera_info(camera, message_header))
        pose = conversions.pose2d_to_cloud(
            camera.project(joints)[None], np.ones((1, 17)), message_header
        )
        poses.publish(pose)
        images.publish(
            conversions.array_to_image(render_person_view(camera, joints), message_header)
        )

    send(1_000)
    assert wait_for(lambda: len(received) >= 1, 30)
    first, _ = conversions.cloud_to_pose3d(received[-1])
    assert first.shape == (1, 17, 3) and (first[0, :, 2] > 0).all()
    assert received[-1].header.frame_id == "cam0_optical_frame"
    # a trainer writes a newer model: the node picks it up
    _replace(checkpoint, lambda path: save_checkpoint(path, _model(1)), 10**18)
    assert wait_for(lambda: node.reloads == 2, 10)
    count = len(received)
    send(2_000)
    assert wait_for(lambda: len(received) > count, 30)
    second, _ = conversions.cloud_to_pose3d(received[-1])
    assert not np.allclose(first, second)
    # a broken file is reported and the current model kept
    _replace(checkpoint, lambda path: path.write_bytes(b"not a checkpoint"), 2 * 10**18)
    assert wait_for(lambda: "not a readable torch checkpoint" in node._load_error, 10)
    count = len(received)
    send(3_000)
    assert wait_for(lambda: len(received) > count, 30) and node.reloads == 2


def test_inference_node_refuses_a_missing_checkpoint(ros, tmp_path):
    with pytest.raises(ValueError, match="cannot start"):
        InferenceNode(
            context=ros.context,
            parameter_overrides=[Parameter("checkpoint", value=str(tmp_path / "none.pt"))],
        )


def _one_skeleton(ros, checkpoint, refinement: str = "") -> np.ndarray:
    """(1, 17, 3) what a fresh inference node publishes for one rendered frame."""
    node = ros.add(
        InferenceNode(
            context=ros.context,
            parameter_overrides=[
                Parameter("camera", value="cam0"),
                Parameter("checkpoint", value=str(checkpoint)),
                Parameter("reliable_images", value=True),
                Parameter("refinement", value=refinement),
            ],
        )
    )
    source = ros.node(f"source_{len(ros.nodes)}")
    images = source.create_publisher(Image, "cam0/image_raw", RESULT_QOS)
    infos = source.create_publisher(CameraInfo, "cam0/camera_info", 10)
    poses = source.create_publisher(PointCloud2, "cam0/pose2d", RESULT_QOS)
    received: list[PointCloud2] = []
    source.create_subscription(PointCloud2, "cam0/pose3d", received.append, RESULT_QOS)
    assert wait_for(lambda: images.get_subscription_count() > 0)
    camera = ring_of_cameras(1, image_size=(160, 120), focal_px=150)[0]
    joints = walking_person(2)[0]
    message_header = conversions.header(1_000, "cam0_optical_frame")
    infos.publish(conversions.camera_to_camera_info(camera, message_header))
    poses.publish(
        conversions.pose2d_to_cloud(camera.project(joints)[None], np.ones((1, 17)), message_header)
    )
    images.publish(conversions.array_to_image(render_person_view(camera, joints), message_header))
    assert wait_for(lambda: len(received) >= 1, 30)
    ros.remove(node)
    ros.remove(source)
    return conversions.cloud_to_pose3d(received[0])[0]


def test_inference_applies_the_refinement_unit_when_given_one(ros, tmp_path):
    from epipose_core.models.refinement import (
        RefinementConfig,
        RefinementNet,
        refine,
        save_refinement,
    )

    checkpoint = save_checkpoint(tmp_path / "model.pt", _model(0))
    torch.manual_seed(3)
    unit = RefinementNet(RefinementConfig(width=32, dropout=0.0))
    with torch.no_grad():  # a unit that changes poses (a fresh one is the identity)
        for head in unit.heads:
            head.weight.normal_(std=0.1)
    path = save_refinement(tmp_path / "refine.pt", unit.eval())
    plain = _one_skeleton(ros, checkpoint)
    refined = _one_skeleton(ros, checkpoint, str(path))
    assert not np.allclose(plain, refined, atol=1e-3)
    assert np.allclose(refined, refine(unit, plain), atol=1e-4)
    (tmp_path / "bad.pt").write_bytes(b"not a unit")
    with pytest.raises(ValueError, match="bad.pt: not a readable refinement file"):
        _one_skeleton(ros, checkpoint, str(tmp_path / "bad.pt"))


def _publishers(ros, name: str = "feeder"):
    source = ros.node(name)
    publishers = {
        "image": source.create_publisher(Image, "cam0/image_raw", RESULT_QOS),
        "info": source.create_publisher(CameraInfo, "cam0/camera_info", 10),
        "pose": source.create_publisher(PointCloud2, "cam0/pose2d", RESULT_QOS),
    }
    received: list[PointCloud2] = []
    source.create_subscription(PointCloud2, "cam0/pose3d", received.append, RESULT_QOS)
    return publishers, received


def _node(ros, checkpoint, **parameters) -> InferenceNode:
    extra = [Parameter(name, value=value) for name, value in parameters.items()]
    return ros.add(
        InferenceNode(
            context=ros.context,
            parameter_overrides=[
                Parameter("camera", value="cam0"),
                Parameter("checkpoint", value=str(checkpoint)),
                Parameter("reliable_images", value=True),
                *extra,
            ],
        )
    )


def test_an_image_without_its_own_pose2d_gives_no_skeleton(ros, tmp_path):
    """No old crop stamped anew: an image whose pose2d is missing or empty is skipped."""
    node = _node(ros, save_checkpoint(tmp_path / "model.pt", _model(0)))
    publishers, received = _publishers(ros)
    assert wait_for(lambda: all(p.get_subscription_count() > 0 for p in publishers.values()))
    camera = ring_of_cameras(1, image_size=(160, 120), focal_px=150)[0]
    joints = walking_person(2)[0]
    image = render_person_view(camera, joints)

    def send(stamp_ns: int, people: int | None) -> None:
        header = conversions.header(stamp_ns, "cam0_optical_frame")
        publishers["info"].publish(conversions.camera_to_camera_info(camera, header))
        assert wait_for(lambda: node._info is not None)
        if people is not None:
            points = np.repeat(camera.project(joints)[None], people, axis=0)
            publishers["pose"].publish(
                conversions.pose2d_to_cloud(points, np.ones((people, 17)), header)
            )
        publishers["image"].publish(conversions.array_to_image(image, header))

    send(1_000, 1)
    assert wait_for(lambda: len(received) == 1, 30)
    send(2_000, None)  # the detector never answered this image
    assert wait_for(lambda: node.skipped["no_pose2d"] == 1, 10)
    send(3_000, 0)  # nobody in it
    assert wait_for(lambda: node.skipped["nobody"] == 1, 10)
    send(4_000, 1)
    assert wait_for(lambda: len(received) == 2, 30)
    stamps = [conversions.stamp_to_ns(message.header.stamp) for message in received]
    assert stamps == [1_000, 4_000]


def test_a_lifter_checkpoint_serves_skeletons_from_pose2d_alone(ros, tmp_path):
    from epipose_core.models import KeypointLifter, LifterConfig

    torch.manual_seed(0)
    checkpoint = save_checkpoint(tmp_path / "lifter.pt", KeypointLifter(LifterConfig(hidden=32)))
    node = _node(ros, checkpoint)
    assert node.kind == "lifter"
    publishers, received = _publishers(ros)
    assert wait_for(lambda: publishers["pose"].get_subscription_count() > 0)
    assert publishers["image"].get_subscription_count() == 0  # no image needed
    camera = ring_of_cameras(1, image_size=(160, 120), focal_px=150)[0]
    markers: list[MarkerArray] = []
    for frame, joints in enumerate(walking_person(3)):
        if frame == 1:  # markers are built only for a subscriber (RViz): from frame 1 on
            ros.node("viewer").create_subscription(
                MarkerArray, "cam0/skeleton", markers.append, 10
            )
            assert wait_for(lambda: node._skeleton.get_subscription_count() > 0)
        header = conversions.header(1_000 + frame, "cam0_optical_frame")
        publishers["info"].publish(conversions.camera_to_camera_info(camera, header))
        assert wait_for(lambda: node._info is not None)  # camera_info is best effort
        publishers["pose"].publish(
            conversions.pose2d_to_cloud(camera.project(joints)[None], np.ones((1, 17)), header)
        )
        if frame == 0:
            assert wait_for(lambda: len(received) == 1, 30)
    assert wait_for(lambda: len(received) == 3, 30)
    skeleton, _ = conversions.cloud_to_pose3d(received[-1])
    assert skeleton.shape == (1, 17, 3) and np.isfinite(skeleton).all()
    assert (skeleton[0, :, 2] > 0).all()
    assert wait_for(lambda: len(markers) == 2, 10)  # frames 1 and 2, not 0
    assert markers[-1].markers[0].header.stamp == received[-1].header.stamp
    # an image model written over it is refused: the node serves one kind
    _replace(checkpoint, lambda path: save_checkpoint(path, _model(0)), 10**18)
    assert wait_for(lambda: "this node serves a lifter model" in node._load_error, 10)


def test_a_model_that_outputs_nan_publishes_nothing(ros, tmp_path):
    from epipose_core.models import KeypointLifter, LifterConfig

    lifter = KeypointLifter(LifterConfig(hidden=32))
    checkpoint = save_checkpoint(tmp_path / "lifter.pt", lifter)
    payload = torch.load(checkpoint, weights_only=False)
    # huge (finite) weights overflow to inf and NaN in float32 at the first layers
    payload["model"] = {
        k: v * 1e30 if v.is_floating_point() else v for k, v in payload["model"].items()
    }
    torch.save(payload, checkpoint)
    node = _node(ros, checkpoint)
    publishers, received = _publishers(ros)
    assert wait_for(lambda: publishers["pose"].get_subscription_count() > 0)
    camera = ring_of_cameras(1, image_size=(160, 120), focal_px=150)[0]
    joints = walking_person(1)[0]
    header = conversions.header(1_000, "cam0_optical_frame")
    publishers["info"].publish(conversions.camera_to_camera_info(camera, header))
    assert wait_for(lambda: node._info is not None)
    publishers["pose"].publish(
        conversions.pose2d_to_cloud(camera.project(joints)[None], np.ones((1, 17)), header)
    )
    assert wait_for(lambda: node.skipped["non_finite"] == 1, 30)
    assert received == []


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("image_transport", "compresed", "choose one of: raw, compressed"),
        ("device", "gpu", "device 'gpu' is not one of"),
        pytest.param(
            "device",
            "cuda",
            "CUDA is not available",
            marks=pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA"),
        ),
    ],
)
def test_a_bad_choice_stops_the_node_at_start_naming_it(ros, tmp_path, name, value, message):
    """A typo in image_transport used to subscribe to raw images; cuda without a GPU read as a
    corrupt checkpoint."""
    checkpoint = save_checkpoint(tmp_path / "model.pt", _model(0))
    with pytest.raises(ValueError, match=message):
        InferenceNode(
            context=ros.context,
            parameter_overrides=[
                Parameter("checkpoint", value=str(checkpoint)),
                Parameter(name, value=value),
            ],
        )


class _CountingModel:
    """The node's model (eager or frozen), noting the batch size of every forward."""

    def __init__(self, model, batches: list[int]):
        self.model, self.batches = model, batches
        self.kind, self.config = model.kind, model.config

    def __call__(self, *inputs):
        output = self.model(*inputs)
        self.batches.append(len(output))
        return output


@pytest.mark.parametrize("kind", ["image", "lifter"])
def test_every_person_of_a_frame_is_published_in_track_id_order(ros, tmp_path, kind):
    """Three people in one pose2d, rows of track ids 7, 3 and 5: one pose3d of three rows with
    ids 3, 5 and 7, from one batched forward, each row what the same frame gives with that
    person alone in its pose2d, and each near its own person in the image."""
    from people_scene import people_frame

    from epipose_core.models import KeypointLifter, LifterConfig
    from epipose_core.training.targets import crop_around

    torch.manual_seed(0)
    model = _model(0) if kind == "image" else KeypointLifter(LifterConfig(hidden=32))
    node = _node(ros, save_checkpoint(tmp_path / "model.pt", model))
    batches: list[int] = []  # the batch size of every forward the node runs
    node._model = _CountingModel(node._model, batches)
    publishers, received = _publishers(ros)
    assert wait_for(lambda: publishers["pose"].get_subscription_count() > 0)
    camera, people, image = people_frame(3)
    keypoints, track_ids = camera.project(people), np.array([7, 3, 5])

    def send(stamp_ns: int, rows: list[int], confidence: np.ndarray | None = None) -> None:
        header = conversions.header(stamp_ns, "cam0_optical_frame")
        publishers["info"].publish(conversions.camera_to_camera_info(camera, header))
        assert wait_for(lambda: node._info is not None)
        count = len(received)
        confidence = np.ones((len(rows), 17)) if confidence is None else confidence
        publishers["pose"].publish(
            conversions.pose2d_to_cloud(keypoints[rows], confidence, header, ids=track_ids[rows])
        )
        if kind == "image":
            publishers["image"].publish(conversions.array_to_image(image, header))
        assert wait_for(lambda: len(received) > count, 30)

    send(1_000, [0, 1, 2])
    assert batches == [3]
    together = conversions.read_pose3d(received[0])
    assert together.ids.tolist() == [3, 5, 7] and together.points.shape == (3, 17, 3)
    for position, row in enumerate([1, 2, 0]):  # in id order
        send(2_000 + position, [row])
        alone = conversions.read_pose3d(received[-1])
        assert alone.ids.tolist() == [track_ids[row]]
        assert np.allclose(together.points[position], alone.points[0], atol=1e-5)
        joints = together.points[position]
        assert np.isfinite(joints).all() and (joints[:, 2] > 0).all()
        crop = crop_around(keypoints[row], np.ones(17), 1)
        pelvis = camera.with_pose(np.eye(3), np.zeros(3)).project(joints[0])  # camera frame
        assert (pelvis >= crop.corner).all() and (pelvis <= crop.corner + crop.side).all()
    assert batches == [3, 1, 1, 1]
    # a person with too few keypoints for a crop is left out; the others are published
    confidence = np.ones((3, 17))
    confidence[1, 1:] = 0
    send(3_000, [0, 1, 2], confidence)
    assert conversions.read_pose3d(received[-1]).ids.tolist() == [5, 7]
    assert node.skipped["no_crop"] == 1 and batches[-1] == 2


def _skeletons_of(ros, checkpoint, camera, pixels: np.ndarray, **parameters) -> np.ndarray:
    """(F, 17, 3) one person's skeletons from a node (with ``parameters``) fed the (F, 17, 2)
    ``pixels``."""
    node = _node(ros, checkpoint, **parameters)
    feeder = "feeder_" + "_".join(f"{key}_{value}" for key, value in parameters.items())
    publishers, received = _publishers(ros, feeder)
    assert wait_for(lambda: publishers["pose"].get_subscription_count() > 0)
    for frame, frame_pixels in enumerate(pixels):
        header = conversions.header(1_000_000_000 + frame * 33_333_333, "cam0_optical_frame")
        publishers["info"].publish(conversions.camera_to_camera_info(camera, header))
        assert wait_for(lambda: node._info is not None)
        publishers["pose"].publish(
            conversions.pose2d_to_cloud(
                frame_pixels[None], np.ones((1, 17)), header, np.array([7])
            )
        )
        count = frame + 1
        assert wait_for(lambda: len(received) == count, 30)  # noqa: B023 (called at once)
    ros.remove(node)
    return np.stack([conversions.cloud_to_pose3d(message)[0][0] for message in received])


def test_smoothing_steadies_each_persons_skeleton_over_time(ros, tmp_path):
    """The same jittery 2D poses through a node with and one without the One Euro filter."""
    from epipose_core.models import KeypointLifter, LifterConfig

    torch.manual_seed(0)
    checkpoint = save_checkpoint(tmp_path / "lifter.pt", KeypointLifter(LifterConfig(hidden=32)))
    camera = ring_of_cameras(1, image_size=(160, 120), focal_px=150)[0]
    still = camera.project(walking_person(1)[0])  # one person standing still, 2D jitter 1 px
    pixels = still + np.random.default_rng(0).normal(scale=1.0, size=(40, 17, 2))
    spreads = {}
    for smoothing in (False, True):
        skeletons = _skeletons_of(ros, checkpoint, camera, pixels, smoothing=smoothing)
        assert np.isfinite(skeletons).all()
        spreads[smoothing] = np.linalg.norm(np.diff(skeletons[10:], axis=0), axis=-1).mean()
    assert spreads[True] < 0.5 * spreads[False], spreads


def test_a_stretch_the_detector_reads_swapped_is_lifted_as_the_pose_before_it(ros, tmp_path):
    """A still person whose left and right the detector swaps in frames 4-7: with
    left_right_continuity (the default) those frames give the skeleton of frames 0-3."""
    from epipose_core.models import KeypointLifter, LifterConfig
    from epipose_core.people.left_right import SWAPS

    torch.manual_seed(0)
    checkpoint = save_checkpoint(tmp_path / "lifter.pt", KeypointLifter(LifterConfig(hidden=32)))
    camera = ring_of_cameras(1, image_size=(160, 120), focal_px=150)[0]
    still = camera.project(facing(camera, walking_person(1))[0])
    pixels = np.stack([still] * 4 + [still[SWAPS["all"]]] * 4)
    repaired = _skeletons_of(ros, checkpoint, camera, pixels)
    np.testing.assert_allclose(repaired[4:], repaired[:4], atol=1e-6)
    as_detected = _skeletons_of(ros, checkpoint, camera, pixels, left_right_continuity=False)
    assert np.abs(as_detected[4:] - as_detected[:4]).max() > 0.05  # metres: a mirrored pose
