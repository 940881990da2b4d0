"""The Integral Pose network, its soft-argmax, and checkpoints (ours and the authors' layout)."""

from __future__ import annotations

from collections import OrderedDict

import pytest

torch = pytest.importorskip("torch")

from epipose_core.models import (  # noqa: E402
    CheckpointError,
    IntegralPoseNet,
    ModelConfig,
    config_from_state_dict,
    load_checkpoint,
    save_checkpoint,
    soft_argmax,
)
from epipose_core.models.checkpoints import read_checkpoint, restore_rng_state, rng_state  # noqa: E402

SMALL = ModelConfig(backbone=18, n_joints=17, depth_bins=8, input_size=64)


def _authors_keys(blocks: list[int], bottleneck: bool, outputs: int) -> dict[str, tuple]:
    """Key -> shape of an authors' PoseResNet state dict, written from their architecture
    (conv1/bn1, layer1..4 of Basic or Bottleneck blocks with downsample.0/1, deconv_layers
    {0,1,3,4,6,7} without bias, final_layer 1x1), independently of our model."""

    def batch_norm(prefix, channels):
        return {
            f"{prefix}.{name}": (channels,)
            for name in ("weight", "bias", "running_mean", "running_var")
        } | {f"{prefix}.num_batches_tracked": ()}

    shapes = {"conv1.weight": (64, 3, 7, 7), **batch_norm("bn1", 64)}
    expansion = 4 if bottleneck else 1
    inplanes = 64
    for layer, (count, planes) in enumerate(zip(blocks, (64, 128, 256, 512), strict=True), 1):
        for block in range(count):
            prefix = f"layer{layer}.{block}"
            if bottleneck:
                shapes[f"{prefix}.conv1.weight"] = (planes, inplanes, 1, 1)
                shapes[f"{prefix}.conv2.weight"] = (planes, planes, 3, 3)
                shapes[f"{prefix}.conv3.weight"] = (planes * 4, planes, 1, 1)
                shapes |= batch_norm(f"{prefix}.bn3", planes * 4)
            else:
                shapes[f"{prefix}.conv1.weight"] = (planes, inplanes, 3, 3)
                shapes[f"{prefix}.conv2.weight"] = (planes, planes, 3, 3)
            shapes |= batch_norm(f"{prefix}.bn1", planes) | batch_norm(f"{prefix}.bn2", planes)
            if block == 0 and (layer > 1 or inplanes != planes * expansion):
                shapes[f"{prefix}.downsample.0.weight"] = (planes * expansion, inplanes, 1, 1)
                shapes |= batch_norm(f"{prefix}.downsample.1", planes * expansion)
            inplanes = planes * expansion
    for index in (0, 3, 6):
        shapes[f"deconv_layers.{index}.weight"] = (inplanes, 256, 4, 4)
        shapes |= batch_norm(f"deconv_layers.{index + 1}", 256)
        inplanes = 256
    shapes["final_layer.weight"] = (outputs, 256, 1, 1)
    shapes["final_layer.bias"] = (outputs,)
    return shapes


def test_soft_argmax_of_a_peaked_volume_is_its_voxel():
    volume = torch.full((1, 2 * 4, 6, 5), -1e4)
    volume[0, 0 * 4 + 3, 2, 1] = 1e4  # joint 0: depth 3, y 2, x 1
    volume[0, 1 * 4 + 0, 5, 4] = 1e4  # joint 1: depth 0, y 5, x 4
    joints = soft_argmax(volume, n_joints=2, depth_bins=4)
    expected = torch.tensor([[1 / 5, 2 / 6, 3 / 4], [4 / 5, 5 / 6, 0.0]]) - 0.5
    assert torch.allclose(joints[0], expected, atol=1e-6)


def test_soft_argmax_of_a_flat_volume_is_the_centre_of_mass():
    joints = soft_argmax(torch.zeros(3, 17 * 8, 16, 12), 17, 8)
    centre = torch.tensor([5.5 / 12, 7.5 / 16, 3.5 / 8]) - 0.5  # mean index / size - 1/2
    assert joints.shape == (3, 17, 3) and torch.allclose(joints, centre.expand(3, 17, 3))


def test_soft_argmax_checks_channels():
    with pytest.raises(ValueError, match="expected 17 joints x 8 bins"):
        soft_argmax(torch.zeros(1, 10, 4, 4), 17, 8)


def test_model_shapes_and_gradient():
    model = IntegralPoseNet(SMALL)
    images = torch.randn(2, 3, 64, 64)
    assert model.volume(images).shape == (2, 17 * 8, 16, 16)
    joints = model(images)
    assert joints.shape == (2, 17, 3) and joints.abs().max() <= 0.5
    joints.sum().backward()
    assert model.conv1.weight.grad is not None and model.final_layer.weight.grad is not None
    with pytest.raises(ValueError, match=r"images must be \(N, 3, H, W\)"):
        model(torch.randn(2, 1, 64, 64))


@pytest.mark.parametrize(
    ("backbone", "blocks", "bottleneck"),
    [(18, [2, 2, 2, 2], False), (34, [3, 4, 6, 3], False), (50, [3, 4, 6, 3], True)],
)
def test_our_keys_and_shapes_are_the_authors(backbone, blocks, bottleneck):
    model = IntegralPoseNet(ModelConfig(backbone=backbone, n_joints=17, depth_bins=64))
    ours = {key: tuple(value.shape) for key, value in model.state_dict().items()}
    assert ours == _authors_keys(blocks, bottleneck, 17 * 64)


def test_an_authors_state_dict_loads_and_gives_the_same_outputs(tmp_path):
    config = ModelConfig(backbone=18, n_joints=17, depth_bins=64, input_size=64)
    authors = IntegralPoseNet(config).eval()
    with torch.no_grad():  # weights unlike the initial ones
        for parameter in authors.parameters():
            parameter.add_(0.01 * torch.randn_like(parameter))
    prefixed = OrderedDict((f"module.{k}", v) for k, v in authors.state_dict().items())
    torch.save({"epoch": 140, "state_dict": prefixed}, tmp_path / "epipolarpose_h36m.pth")
    loaded = load_checkpoint(tmp_path / "epipolarpose_h36m.pth")
    assert (loaded.config.backbone, loaded.config.n_joints, loaded.config.depth_bins) == (
        18,
        17,
        64,
    )
    assert not loaded.training
    images = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(loaded(images), authors(images))
    # a bare state dict without the prefix loads too
    torch.save(authors.state_dict(), tmp_path / "bare.pth")
    with torch.no_grad():
        assert torch.equal(load_checkpoint(tmp_path / "bare.pth")(images), authors(images))


def test_the_authors_mpii_2d_model_is_recognised():
    state = {
        key: torch.zeros(shape) for key, shape in _authors_keys([3, 4, 6, 3], True, 16).items()
    }
    config = config_from_state_dict(state)
    assert (config.backbone, config.n_joints, config.depth_bins) == (50, 16, 1)
    assert config.joint_order == "mpii"
    self_supervised = {
        key: torch.zeros(shape)
        for key, shape in _authors_keys([3, 4, 6, 3], True, 16 * 64).items()
    }
    assert config_from_state_dict(self_supervised).n_joints == 16


def test_a_2d_model_returns_zero_depth():
    model = IntegralPoseNet(ModelConfig(backbone=18, n_joints=16, depth_bins=1, input_size=64))
    joints = model(torch.randn(1, 3, 64, 64))
    assert joints.shape == (1, 16, 3) and torch.all(joints[..., 2] == 0)


def test_our_checkpoint_round_trip_with_training_state(tmp_path):
    model = IntegralPoseNet(SMALL)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    model(torch.randn(2, 3, 64, 64)).sum().backward()
    optimizer.step()
    state = rng_state()
    expected_draw = torch.rand(3)
    path = save_checkpoint(
        tmp_path / "ckpt" / "last.pt",
        model,
        {"optimizer": optimizer.state_dict(), "epoch": 3, "rng": state},
    )
    loaded = load_checkpoint(path)
    images = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(loaded(images), model.eval()(images))
    training = read_checkpoint(path)["training"]
    assert training["epoch"] == 3 and "state" in training["optimizer"]
    restore_rng_state(training["rng"])
    assert torch.equal(torch.rand(3), expected_draw)
    assert [p.name for p in path.parent.iterdir()] == ["last.pt"]  # no temporary left


def test_bad_checkpoints_are_named(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    corrupt = tmp_path / "corrupt.pt"
    save_checkpoint(corrupt, IntegralPoseNet(SMALL))
    corrupt.write_bytes(corrupt.read_bytes()[: corrupt.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(corrupt)
    other = save_checkpoint(
        tmp_path / "other.pt",
        IntegralPoseNet(ModelConfig(backbone=18, n_joints=16, depth_bins=8, input_size=64)),
    )
    with pytest.raises(CheckpointError, match="made for another model"):
        load_checkpoint(other, expected=SMALL)
    torch.save({"something": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not an Integral Pose ResNet"):
        load_checkpoint(tmp_path / "foreign.pt")
    broken = IntegralPoseNet(SMALL).state_dict()
    broken["final_layer.bias"] = torch.zeros(5)
    torch.save(broken, tmp_path / "broken.pt")
    with pytest.raises(CheckpointError, match="wrong shapes"):
        load_checkpoint(tmp_path / "broken.pt")


def test_letterbox_round_trip():
    import numpy as np

    from epipose_core.models.teacher import letterbox, unletterbox

    image = np.zeros((120, 200, 3), np.uint8)
    image[30, 50] = 255
    pixels, scale, offset = letterbox(image, 64)
    assert pixels.shape == (64, 64, 3) and scale == pytest.approx(64 / 200)
    point = np.array([50.0, 30.0])
    assert np.allclose(unletterbox(point * scale + offset, scale, offset), point)
    assert offset[0] == 0 and offset[1] > 0  # a wide image is padded above and below


def test_torch_backend_runs_an_mpii_2d_checkpoint(tmp_path):
    import numpy as np

    from epipose_core.detectors.backends import DetectorSettings, make_detector

    mpii = IntegralPoseNet(
        ModelConfig(backbone=18, n_joints=16, depth_bins=1, input_size=64, joint_order="mpii")
    )
    torch.save({"state_dict": mpii.state_dict()}, tmp_path / "mpii.pth")  # the authors' layout
    detector = make_detector("torch", DetectorSettings(checkpoint=str(tmp_path / "mpii.pth")))
    image = np.random.default_rng(0).integers(0, 255, (90, 160, 3), dtype=np.uint8)
    points, confidence, ids = detector.detect(image, 0)
    assert points.shape == (1, 17 + 16, 2) and confidence.shape == (1, 33)
    assert ids.tolist() == [0]  # one person, always the same
    assert (points[..., 0] >= 0).all() and (points[..., 0] < 160).all()
    assert (confidence >= 0).all() and (confidence <= 1).all()
    with pytest.raises(ValueError, match="needs a checkpoint"):
        make_detector("torch")
