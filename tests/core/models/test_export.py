"""ONNX export and the onnxruntime backend, both monocular kinds, on a committed bag's frames:
real torch against real onnxruntime, in the library and in the inference node over DDS."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from repo_paths import TINY

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

from rclpy.parameter import Parameter  # noqa: E402
from ros_fixtures import RosHarness, wait_for  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage, PointCloud2  # noqa: E402
from torch import nn  # noqa: E402

from epipose_core.models import (  # noqa: E402
    CheckpointError,
    IntegralPoseNet,
    KeypointLifter,
    LifterConfig,
    ModelConfig,
    lifter_inputs,
    normalise_image,
    save_checkpoint,
)
from epipose_core.models.export import (  # noqa: E402
    OPSET,
    OnnxPredictor,
    load_onnx,
    torch_outputs,
)
from epipose_core.training.targets import crop_around, crop_image  # noqa: E402
from epipose_ros import conversions  # noqa: E402
from epipose_ros.bag.reader import BagReader  # noqa: E402
from epipose_ros.cli import main as cli  # noqa: E402
from epipose_ros.commands.offline import read_rig  # noqa: E402
from epipose_ros.nodes.inference import InferenceNode  # noqa: E402
from epipose_ros.topic_qos import RESULT_QOS  # noqa: E402

IMAGE_CONFIG = ModelConfig(backbone=18, n_joints=17, depth_bins=8, input_size=64)
FRAMES = 3
TOLERANCE = 1e-4


class _Frame:
    """One cam0 image of the bag with its camera_info and the ground truth projected into it
    (what a perfect detector's pose2d would hold): keypoints (17, 2), confidence (17,)."""

    def __init__(self, image: CompressedImage, info: CameraInfo, keypoints: np.ndarray):
        self.image, self.info, self.keypoints = image, info, keypoints
        self.confidence = np.ones(len(keypoints))


@pytest.fixture(scope="module")
def frames() -> list[_Frame]:
    rig = read_rig(TINY)
    camera = rig.reference[0]
    reader = BagReader(TINY)
    info = next(reader.messages(topics=["/cam0/camera_info"])).message
    images = reader.messages(topics=[rig.image_topics[0]])
    found = []
    for message in itertools.islice(images, FRAMES):
        stamp = conversions.stamp_to_ns(message.message.header.stamp)
        found.append(_Frame(message.message, info, camera.project(rig.ground_truth[stamp][0])))
    return found


def _model_inputs(kind: str, frames: list[_Frame]) -> tuple[np.ndarray, ...]:
    """The inputs the inference node makes of the frames: (N, 3, 64, 64) crops, or (N, 17, 2)
    keypoints and (N, 17) confidences."""
    size = IMAGE_CONFIG.input_size if kind == "image" else 1.0
    crops = [crop_around(frame.keypoints, frame.confidence, size) for frame in frames]
    if kind == "image":
        pixels = [conversions.image_message_to_array(frame.image) for frame in frames]
        images = [normalise_image(crop_image(p, crop)).numpy() for p, crop in zip(pixels, crops)]
        return (np.stack(images),)
    pairs = [
        lifter_inputs(crop.to_crop(frame.keypoints), frame.confidence, crop.size)
        for frame, crop in zip(frames, crops)
    ]
    return tuple(np.stack(arrays) for arrays in zip(*pairs))


def _torch_model(kind: str, seed: int = 0):
    """A random model whose outputs spread over the crop like a trained one's."""
    torch.manual_seed(seed)
    if kind == "lifter":
        return KeypointLifter(LifterConfig(hidden=64)).eval()
    model = IntegralPoseNet(IMAGE_CONFIG)
    with torch.no_grad():  # the fresh head puts every joint at the centre
        for module in model.deconv_layers.modules():
            if isinstance(module, nn.ConvTranspose2d):
                nn.init.kaiming_normal_(module.weight)
        model.final_layer.weight.normal_(std=5)
    return model.eval()


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict[str, tuple[nn.Module, Path, Path]]:
    """kind -> (torch model, its checkpoint, its .onnx written by `epipose export`)."""
    folder = tmp_path_factory.mktemp("export")
    models = {}
    for kind in ("lifter", "image"):
        model = _torch_model(kind)
        checkpoint = save_checkpoint(folder / f"{kind}.pt", model)
        onnx_path = folder / f"{kind}.onnx"
        assert cli(["export", str(checkpoint), "--out", str(onnx_path)]) == 0
        models[kind] = (model, checkpoint, onnx_path)
    return models


# ------------------------------------------------------------ library


@pytest.mark.parametrize("kind", ["lifter", "image"])
def test_onnxruntime_gives_the_torch_outputs_on_the_bag_at_batch_1_and_3(exported, frames, kind):
    model, _, onnx_path = exported[kind]
    predictor = load_onnx(onnx_path)
    assert predictor.kind == kind and predictor.config == model.config
    assert predictor.providers == ["CPUExecutionProvider"]
    inputs = _model_inputs(kind, frames)
    for batch in (1, FRAMES):  # one exported file serves every batch size
        part = tuple(array[:batch] for array in inputs)
        outputs = predictor(*part)
        assert outputs.shape == (batch, 17, 3) and outputs.dtype == np.float32
        assert np.isfinite(outputs).all() and outputs.std() > 0.01  # not all at the centre
        assert np.abs(outputs - torch_outputs(model, *part)).max() < TOLERANCE


def test_the_cli_summary_names_the_opset_and_the_difference(exported, tmp_path, capsys):
    _, checkpoint, _ = exported["lifter"]
    assert cli(["export", str(checkpoint), "--out", str(tmp_path / "m.onnx")]) == 0
    summary = capsys.readouterr().out
    assert f"opset {OPSET}, dynamic batch" in summary and "max |difference|" in summary
    assert cli(["export", str(checkpoint), "--out", str(tmp_path / "x.onnx"), "--opset", "9"])
    assert "writes opset 18 or newer" in capsys.readouterr().err
    assert cli(["export", str(tmp_path / "none.pt"), "--out", str(tmp_path / "y.onnx")]) == 2
    assert "no such checkpoint file" in capsys.readouterr().err


def test_a_bad_onnx_file_raises_checkpoint_error_naming_the_cause(exported, tmp_path):
    import onnx

    _, checkpoint, onnx_path = exported["lifter"]
    truncated = tmp_path / "truncated.onnx"
    truncated.write_bytes(onnx_path.read_bytes()[:5000])
    bare = onnx.load(onnx_path)
    del bare.metadata_props[:]
    onnx.save(bare, tmp_path / "bare.onnx")
    for path, cause in (
        (tmp_path / "none.onnx", "no such ONNX model file"),
        (truncated, "not a readable ONNX model (truncated or corrupt?)"),
        (checkpoint, "a torch checkpoint, not an ONNX model"),
        (tmp_path / "bare.onnx", "without epipose's metadata"),
    ):
        with pytest.raises(
            CheckpointError, match=cause.replace("(", r"\(").replace("?)", r"\?\)")
        ):
            load_onnx(path)
    with pytest.raises(CheckpointError, match="onnxruntime backend runs on 'cpu' or 'cuda"):
        load_onnx(onnx_path, device="mps")
    predictor = load_onnx(onnx_path)
    with pytest.raises(ValueError, match="must have shapes"):
        predictor(np.zeros((2, 16, 2), np.float32), np.zeros((2, 16), np.float32))


# ------------------------------------------------------------ the node


@pytest.fixture
def ros():
    harness = RosHarness()
    yield harness
    harness.close()


def _node(ros, model_file: Path, backend: str) -> InferenceNode:
    return ros.add(
        InferenceNode(
            context=ros.context,
            parameter_overrides=[
                Parameter("camera", value="cam0"),
                Parameter("checkpoint", value=str(model_file)),
                Parameter("backend", value=backend),
                Parameter("image_transport", value="compressed"),
                Parameter("reliable_images", value=True),
                Parameter("reload_period_s", value=0.1),
            ],
        )
    )


class _Feeder:
    """Publishes the bag's frames to cam0 and collects cam0/pose3d."""

    def __init__(self, ros, kind: str):
        self.kind, self.node = kind, ros.node(f"feeder_{len(ros.nodes)}")
        node = self.node
        self.image = node.create_publisher(CompressedImage, "cam0/image_raw/compressed", 10)
        self.info = node.create_publisher(CameraInfo, "cam0/camera_info", 10)
        self.pose = node.create_publisher(PointCloud2, "cam0/pose2d", RESULT_QOS)
        self.received: list[PointCloud2] = []
        node.create_subscription(PointCloud2, "cam0/pose3d", self.received.append, RESULT_QOS)
        assert wait_for(lambda: self.pose.get_subscription_count() > 0)

    def send(self, inference: InferenceNode, frame: _Frame) -> np.ndarray:
        """(1, 17, 3) the pose3d the node publishes for ``frame``."""
        count = len(self.received)
        self.info.publish(frame.info)
        assert wait_for(lambda: inference._info is not None)
        points, confidence = frame.keypoints[None], frame.confidence[None]
        self.pose.publish(conversions.pose2d_to_cloud(points, confidence, frame.image.header))
        if self.kind == "image":
            self.image.publish(frame.image)
        assert wait_for(lambda: len(self.received) > count, 30)
        return conversions.cloud_to_pose3d(self.received[-1])[0]


def _published(ros, model_file: Path, backend: str, kind: str, frames) -> np.ndarray:
    """(F, 17, 3) what a fresh node of ``backend`` publishes for the frames, one at a time."""
    node = _node(ros, model_file, backend)
    feeder = _Feeder(ros, kind)
    poses = np.concatenate([feeder.send(node, frame) for frame in frames])
    ros.remove(feeder.node)
    ros.remove(node)
    return poses


@pytest.mark.parametrize("kind", ["lifter", "image"])
def test_the_onnxruntime_node_publishes_the_torch_nodes_poses(ros, exported, frames, kind):
    _, checkpoint, onnx_path = exported[kind]
    torch_poses = _published(ros, checkpoint, "torch", kind, frames)
    onnx_poses = _published(ros, onnx_path, "onnxruntime", kind, frames)
    assert np.isfinite(onnx_poses).all() and (onnx_poses[..., 2] > 0).all()
    assert np.abs(onnx_poses - torch_poses).max() < TOLERANCE


def test_the_onnxruntime_node_keeps_its_model_when_the_file_turns_corrupt(
    ros, exported, frames, tmp_path
):
    import os

    _, checkpoint, source = exported["lifter"]
    onnx_path = tmp_path / "model.onnx"
    onnx_path.write_bytes(source.read_bytes())
    node = _node(ros, onnx_path, "onnxruntime")
    assert node.backend == "onnxruntime" and node.kind == "lifter"
    assert isinstance(node._model, OnnxPredictor)
    feeder = _Feeder(ros, "lifter")
    before = feeder.send(node, frames[0])
    staged = tmp_path / "staged.onnx"  # written in one step, as `epipose export` does
    staged.write_bytes(source.read_bytes()[:5000])
    os.utime(staged, ns=(10**18, 10**18))
    os.replace(staged, onnx_path)
    assert wait_for(lambda: "not a readable ONNX model" in node._load_error, 10)
    assert np.abs(feeder.send(node, frames[0]) - before).max() == 0  # still serving
    assert node.errors == 0 and node.reloads == 1
    # a torch checkpoint or a corrupt file given at start: the node does not start, saying why
    for model_file, cause in ((checkpoint, "a torch checkpoint"), (onnx_path, "not a readable")):
        with pytest.raises(ValueError, match=f"cannot start: .*{cause}"):
            _node(ros, model_file, "onnxruntime")


# ------------------------------------------------------------ the pipeline and epipose eval


def test_the_pipeline_serves_its_trained_model_on_onnxruntime_and_eval_scores_it(tmp_path):
    from helpers import SMALL_TRAINER_PARAMS

    from epipose_ros.commands.pipeline import PipelineOptions, run_pipeline

    params = tmp_path / "params.yaml"
    params.write_text(SMALL_TRAINER_PARAMS)  # the image network, 64 px
    options = PipelineOptions(
        detector="ground_truth",
        params_file=str(params),
        train_steps=3,
        inference_backend="onnxruntime",
    )
    summary = run_pipeline(TINY, tmp_path / "out.mcap", options)
    exported = Path(summary.training["checkpoint"]).with_suffix(".onnx")
    assert load_onnx(exported).kind == "image"
    assert summary.monocular["backend"] == "onnxruntime"
    assert summary.monocular["skeletons"] == read_rig(TINY).frames
    poses = [m.message for m in BagReader(tmp_path / "out.mcap").messages(topics=["/cam2/pose3d"])]
    assert all(np.isfinite(conversions.cloud_to_pose3d(pose)[0]).all() for pose in poses)
    scored = summary.scored("monocular")  # epipose eval's figures of the recording
    assert 0 < scored["pmpjpe_mm"] < 1000 and np.isfinite(scored["mpjpe_mm"])
