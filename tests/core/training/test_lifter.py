"""The keypoint lifter: shapes, checkpoints of both kinds, virtual cameras that agree with the
crop targets, and a short training run that beats the mean pose on a held-out view."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from epipose_core.cameras.camera import Camera  # noqa: E402
from epipose_core.evaluation.metrics import pmpjpe  # noqa: E402
from epipose_core.models import (  # noqa: E402
    CheckpointError,
    KeypointLifter,
    LifterConfig,
    load_checkpoint,
    save_checkpoint,
)
from epipose_core.skeleton import bone_lengths  # noqa: E402
from epipose_core.synthetic import ring_of_cameras, walking_person  # noqa: E402
from epipose_core.training.lifting import (  # noqa: E402
    LiftingAugmentation,
    LiftingSamples,
    pairs_from_joints,
    real_pairs,
    train_lifter,
    virtual_joints,
    virtual_pairs,
)
from epipose_core.training.samples import build_sample  # noqa: E402
from epipose_core.training.targets import crop_around, targets_from_joints  # noqa: E402

SMALL = LifterConfig(hidden=64, blocks=1, dropout=0.0)
STILL = LiftingAugmentation(
    real_fraction=0.0, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, depth_scale=(1.0, 1.0),
    mirror_probability=0.0, noise=0.0, dropout=0.0, limb_dropout=0.0,
)  # fmt: skip


def _samples(cameras: list[Camera], motion: np.ndarray, size: int = 64) -> LiftingSamples:
    """Samples of ``motion`` (F, 17, 3) seen by every camera, as a label cache holds them."""
    rows = []
    for index, camera in enumerate(cameras):
        for joints in motion:
            built = build_sample(
                camera.project(joints),
                np.ones(17),
                camera.to_camera_frame(joints),
                np.ones(17),
                camera,
                size,
            )
            rows.append((built, index, camera.K))
    arrays = {
        "keypoints": np.stack([r[0].keypoints for r in rows]),
        "keypoint_confidence": np.stack([r[0].keypoint_confidence for r in rows]),
        "targets": np.stack([r[0].targets for r in rows]),
        "confidence": np.stack([r[0].weights for r in rows]),
        "label_camera": np.stack([r[0].joints_camera for r in rows]),
        "K": np.stack([r[2] for r in rows]),
        "camera": np.array([r[1] for r in rows]),
    }
    return LiftingSamples.from_arrays(arrays, size)


def test_lifter_shapes_and_its_check():
    model = KeypointLifter(SMALL).eval()
    out = model(torch.zeros(3, 17, 2), torch.ones(3, 17))
    assert out.shape == (3, 17, 3)
    with pytest.raises(ValueError, match=r"expected \(N, 17, 2\) keypoints"):
        model(torch.zeros(3, 16, 2), torch.ones(3, 16))


def test_bfloat16_hidden_layers_change_training_a_little_and_inference_not_at_all():
    torch.manual_seed(0)
    model = KeypointLifter(LifterConfig(hidden=256, blocks=2, dropout=0.0))
    assert not any(isinstance(module, torch.nn.Dropout) for module in model.modules())
    inputs = (torch.rand(64, 17, 2) - 0.5, torch.rand(64, 17) + 0.1)
    full = model.train()(*inputs)
    model.bfloat16_hidden = True
    half = model(*inputs)
    assert half.dtype == torch.float32
    scale = full.abs().mean()
    assert 0 < (half - full).abs().mean() < 0.02 * scale  # bfloat16's 8 bits, not garbage
    model.eval()
    model.bfloat16_hidden = False
    reference = model(*inputs)
    model.bfloat16_hidden = True
    assert torch.equal(model(*inputs), reference)  # inference stays float32


def test_both_kinds_round_trip_through_checkpoints(tmp_path):
    lifter = KeypointLifter(SMALL)
    path = save_checkpoint(tmp_path / "lifter.pt", lifter)
    loaded = load_checkpoint(path)
    assert loaded.kind == "lifter" and loaded.config == SMALL
    inputs = (torch.rand(2, 17, 2) - 0.5, torch.ones(2, 17))
    assert torch.allclose(loaded(*inputs), lifter.eval()(*inputs))
    from epipose_core.models import ModelConfig

    with pytest.raises(CheckpointError, match="a lifter model, expected an image model"):
        load_checkpoint(path, expected=ModelConfig(backbone=18))


def test_a_still_virtual_camera_gives_the_labels_own_targets():
    cameras = ring_of_cameras(2, image_size=(320, 240), focal_px=300)
    for camera in cameras:
        camera.dist[:] = 0  # virtual cameras are pinholes
    samples = _samples(cameras, walking_person(4))
    indices = np.arange(len(samples))
    inputs, confidence, targets, weights = virtual_pairs(
        samples, indices, STILL, np.random.default_rng(0), samples.up_directions()
    )
    assert np.allclose(targets, samples.targets, atol=1e-6)
    assert np.allclose(inputs, samples.keypoints / 64 - 0.5, atol=1e-6)
    assert (confidence > 0).all() and np.allclose(weights, 1)


def test_real_pairs_turned_in_the_image_are_cropped_again():
    cameras = ring_of_cameras(1, image_size=(320, 240), focal_px=300)
    samples = _samples(cameras, walking_person(4))
    indices = np.arange(len(samples))
    rng = np.random.default_rng(2)
    inputs, _, targets, _ = real_pairs(samples, indices, STILL, rng)
    assert np.allclose(inputs, samples.keypoints / 64 - 0.5, atol=1e-6)
    assert np.allclose(targets, samples.targets, atol=1e-6)
    rolled = LiftingAugmentation(roll_deg=40.0, limb_dropout=0.0)
    inputs, _, targets, _ = real_pairs(samples, indices, rolled, rng)
    for points, original in ((inputs, samples.keypoints / 64), (targets, samples.targets)):
        # a turn and one scale per pose: distances between joints keep their ratios
        before = np.linalg.norm(original[:, :, None, :2] - original[:, None, :, :2], axis=-1)
        after = np.linalg.norm(points[:, :, None, :2] - points[:, None, :, :2], axis=-1)
        ratio = after[:, 1:, 0] / before[:, 1:, 0]
        assert np.allclose(ratio, ratio[:, :1], atol=1e-4)
    # the new crop holds the turned keypoints as crop_around would: extent x 1.3 = 1
    extent = (inputs.max(1) - inputs.min(1)).max(-1)
    assert np.allclose(extent, 1 / 1.3, atol=1e-5)
    assert np.abs(inputs).max() <= 0.5


def test_turned_virtual_views_keep_the_pose_and_change_the_view():
    cameras = ring_of_cameras(1, image_size=(320, 240), focal_px=300)
    samples = _samples(cameras, walking_person(8))
    turning = LiftingAugmentation(
        real_fraction=0.0, mirror_probability=0.5, noise=0.0, dropout=0.0, limb_dropout=0.0
    )
    indices = np.arange(len(samples))
    rng = np.random.default_rng(1)
    joints, weights = virtual_joints(samples, indices, turning, rng, samples.up_directions())
    # a rigid turn (or its mirror image, left and right swapped): the bones keep their lengths
    lengths = np.sort(bone_lengths(joints), axis=-1)
    assert np.allclose(lengths, np.sort(bone_lengths(samples.label_camera), axis=-1), atol=1e-9)
    assert np.abs(joints - samples.label_camera).max() > 0.1  # another view
    K = samples.K
    _, _, targets, _ = pairs_from_joints(joints, weights, K, np.ones((8, 17)), turning, rng)
    pinhole = Camera(K[0], np.zeros(5), np.eye(3), np.zeros(3), 320, 240, "virtual")
    for i in indices:  # the batched crop and targets are those of crop_around and the targets
        crop = crop_around(pinhole.project(joints[i]), np.ones(17), 64)
        assert np.allclose(targets[i], targets_from_joints(joints[i], pinhole, crop), atol=1e-5)


def test_a_short_training_beats_the_mean_pose_on_a_camera_it_never_saw(tmp_path):
    cameras = ring_of_cameras(4, image_size=(320, 240), focal_px=300)
    motion = walking_person(60)
    train = _samples(cameras[:3], motion)
    test = _samples(cameras[3:], motion)
    model = train_lifter(train, tmp_path, steps=800, config=SMALL, batch_size=64, progress=False)
    from epipose_core.models import lifter_inputs

    inputs, confidence = lifter_inputs(test.keypoints, test.keypoint_confidence, 64)
    with torch.no_grad():
        predicted = model(torch.from_numpy(inputs), torch.from_numpy(confidence)).numpy()
    truth = test.targets
    mean = np.repeat(truth.mean(0, keepdims=True), len(truth), 0)
    ratio = pmpjpe(predicted, truth) / pmpjpe(mean, truth)
    assert ratio < 0.8, ratio
    assert (tmp_path / "last.pt").exists() and (tmp_path / "loss.csv").exists()
    resumed = train_lifter(train, tmp_path, steps=800, config=SMALL, progress=False)
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(),
                                                  resumed.state_dict().values()))  # fmt: skip


def test_an_upright_lifter_turns_its_output_with_a_rolled_camera():
    torch.manual_seed(0)
    model = KeypointLifter(LifterConfig(hidden=32, blocks=1)).eval()
    camera = ring_of_cameras(1, image_size=(320, 240), focal_px=300)[0]
    keypoints = torch.from_numpy(camera.project(walking_person(1)[0]) / 320 - 0.5).float()
    confidence = torch.ones(1, 17)
    angle = np.radians(35)
    turn = torch.tensor([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]).float()
    with torch.no_grad():
        straight = model(keypoints[None], confidence)[0]
        rolled = model((keypoints @ turn.T)[None], confidence)[0]
    assert torch.allclose(rolled[:, :2], straight[:, :2] @ turn.T, atol=1e-5)
    assert torch.allclose(rolled[:, 2], straight[:, 2], atol=1e-5)
    plain = KeypointLifter(LifterConfig(hidden=32, blocks=1, upright=False)).eval()
    with torch.no_grad():
        depth_rolled = plain((keypoints @ turn.T)[None], confidence)[0, :, 2]
        depth_straight = plain(keypoints[None], confidence)[0, :, 2]
    assert not torch.allclose(depth_rolled, depth_straight, atol=1e-3)


def test_limb_dropout_hides_one_limb_end_of_each_pose_it_picks():
    from epipose_core.training.lifting import OCCLUDED_LIMB_ENDS, occluded_limbs

    hidden = occluded_limbs(2000, 17, 0.3, np.random.default_rng(0))
    picked = hidden.any(axis=1)
    assert 0.25 < picked.mean() < 0.35
    chains = {tuple(np.flatnonzero(row)) for row in hidden[picked]}
    assert chains == set(OCCLUDED_LIMB_ENDS)  # each chain, and nothing else
    camera = ring_of_cameras(1, image_size=(160, 120), focal_px=150)[0]
    joints = camera.to_camera_frame(walking_person(64))
    always = LiftingAugmentation(**{**STILL.__dict__, "limb_dropout": 1.0})
    _, confidence, _, _ = pairs_from_joints(
        joints, np.ones((64, 17)), np.tile(camera.K, (64, 1, 1)), np.ones((64, 17)), always,
        np.random.default_rng(1),
    )  # fmt: skip
    missing = {tuple(np.flatnonzero(row == 0)) for row in confidence}
    assert missing <= set(OCCLUDED_LIMB_ENDS) and all(missing)
