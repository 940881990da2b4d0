"""The refinement unit: it learns to undo a model's structural error, keeps root and scale, and
its files are checked."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from epipose_core.evaluation.metrics import pmpjpe  # noqa: E402
from epipose_core.models import IntegralPoseNet, ModelConfig, save_checkpoint  # noqa: E402
from epipose_core.models.refinement import (  # noqa: E402
    NoiseModel,
    RefinementConfig,
    RefinementNet,
    centre_and_scale,
    load_refinement,
    refine,
    save_refinement,
    simulated_pairs,
    train_refinement,
)
from epipose_core.skeleton import bone_lengths  # noqa: E402
from epipose_core.synthetic import walking_person  # noqa: E402

SMALL = RefinementConfig(width=128, dropout=0.1)


def _poses(count: int) -> np.ndarray:
    """(count, 17, 3) walking poses in metres, turned and placed around a camera."""
    rng = np.random.default_rng(0)
    poses = walking_person(count)
    poses = poses - poses[:, :1]
    return poses + np.array([0.0, 0.0, 4.0]) + rng.normal(0, 0.3, (count, 1, 3))


def _biased(poses: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A model's typical error: the right arm's wrist pulled towards the body, plus noise."""
    noisy = poses + rng.normal(0, 0.01, poses.shape)
    noisy[:, 16] = 0.5 * (noisy[:, 16] + noisy[:, 15])
    return noisy


def test_the_unit_returns_one_pose_per_block():
    model = RefinementNet(RefinementConfig(width=64, blocks=3)).eval()
    outputs = model(torch.zeros(5, 51))
    assert len(outputs) == 3 and all(out.shape == (5, 51) for out in outputs)


def test_centre_and_scale_removes_position_and_size():
    poses = _poses(4)
    normalised, roots, scales = centre_and_scale(poses)
    assert np.allclose(normalised[:, 0], 0)
    assert np.allclose(np.sqrt((normalised**2).sum(-1).mean(-1)), 1)
    assert np.allclose(normalised * scales[:, None, None] + roots, poses)
    with pytest.raises(ValueError, match="NaN"):
        centre_and_scale(np.where(np.arange(17)[None, :, None] == 3, np.nan, poses))
    with pytest.raises(ValueError, match="all joints at the root"):
        centre_and_scale(np.zeros((1, 17, 3)))


def test_training_undoes_a_systematic_error_on_new_poses():
    rng = np.random.default_rng(1)
    poses = _poses(400)
    held = np.arange(len(poses)) % 4 == 0  # poses between the training ones
    training, held_out = poses[~held], poses[held]
    config = RefinementConfig(width=128, dropout=0.0)
    model = train_refinement(_biased(training, rng), training, config, epochs=100, batch_size=32)
    noisy = _biased(held_out, rng)
    refined = refine(model, noisy)
    before, after = pmpjpe(noisy * 1000, held_out * 1000), pmpjpe(refined * 1000, held_out * 1000)
    assert after < 0.75 * before  # 23.5 -> 14.1 mm when written
    # root and size of the input are kept: the unit only changes structure
    assert np.allclose(refined[:, 0], noisy[:, 0], atol=0.05)


def test_noise_model_recovers_a_known_gaussian():
    rng = np.random.default_rng(2)
    clean = _poses(3000)
    normalised = centre_and_scale(clean)[0]
    offset = np.zeros((17, 3))
    offset[5, 2] = 0.05
    noisy = normalised + offset + rng.normal(0, 0.02, normalised.shape)
    noisy[:, 0] = 0  # the root stays the root
    noise = NoiseModel.fit(noisy, normalised)
    assert noise.mean.reshape(17, 3)[5, 2] == pytest.approx(0.05, abs=0.01)
    assert np.sqrt(np.diag(noise.covariance)).reshape(17, 3)[8].mean() == pytest.approx(
        0.02, abs=0.005
    )
    with pytest.raises(ValueError, match="shapes differ"):
        NoiseModel.fit(noisy[:, :16], normalised)


def test_simulated_pairs_turn_the_clean_poses_rigidly():
    rng = np.random.default_rng(3)
    clean = _poses(20)
    noise = NoiseModel(np.zeros(51), np.eye(51) * 1e-6)
    noisy, turned = simulated_pairs(clean, noise, views=3, rng=rng)
    assert noisy.shape == turned.shape == (60, 17, 3)
    original = centre_and_scale(clean)[0]
    assert np.allclose(bone_lengths(turned), np.repeat(bone_lengths(original), 3, axis=0))
    assert not np.allclose(turned[0], turned[1])  # different views of one pose
    assert np.abs(noisy - turned).max() < 0.01


def test_saved_unit_gives_the_same_poses_and_bad_files_are_named(tmp_path):
    model = RefinementNet(SMALL).eval()
    path = save_refinement(tmp_path / "refine.pt", model)
    poses = _poses(3)
    assert np.allclose(refine(load_refinement(path, 17), poses), refine(model, poses))
    with pytest.raises(ValueError, match="refines 17 joints, the model has 16"):
        load_refinement(path, 16)
    pose_model = save_checkpoint(
        tmp_path / "pose.pt",
        IntegralPoseNet(ModelConfig(backbone=18, depth_bins=4, input_size=32)),
    )
    with pytest.raises(ValueError, match="not an epipose refinement file"):
        load_refinement(pose_model)
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="bad.pt: not a readable refinement file"):
        load_refinement(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="no such refinement file"):
        load_refinement(tmp_path / "none.pt")
