"""Training samples from real-looking labels: holes, a missing pelvis, and what never reaches
the weights (a NaN loss, NaN gradients, a checkpoint of NaN weights)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from epipose_core.models import (  # noqa: E402
    CheckpointError,
    IntegralPoseNet,
    ModelConfig,
    load_checkpoint,
    save_checkpoint,
)
from epipose_core.synthetic import ring_of_cameras, walking_person  # noqa: E402
from epipose_core.training.samples import SampleSkippedError, build_sample  # noqa: E402
from epipose_core.training.trainer import apply_if_finite, weighted_smooth_l1  # noqa: E402

SMALL = ModelConfig(backbone=18, n_joints=17, depth_bins=4, input_size=32)


def _view():
    camera = ring_of_cameras(1, image_size=(160, 120), focal_px=150)[0]
    joints = walking_person(1)[0]
    return camera, camera.project(joints), camera.to_camera_frame(joints)


def test_a_gated_joint_gets_target_and_weight_zero():
    camera, pixels, label = _view()
    confidence = np.ones(17)
    label[13], confidence[13] = np.nan, 0.0
    sample = build_sample(pixels, np.ones(17), label, confidence, camera, 64)
    assert np.isfinite(sample.targets).all() and (sample.targets[13] == 0).all()
    assert sample.weights[13] == 0 and (np.delete(sample.weights, 13) == 1).all()
    assert np.abs(sample.targets[:, :2]).max() < 0.5  # the person fills the crop


def test_a_nan_joint_with_confidence_left_on_is_still_weight_zero():
    camera, pixels, label = _view()
    label[5] = np.nan  # a sender that forgot to zero the confidence
    sample = build_sample(pixels, np.ones(17), label, np.ones(17), camera, 64)
    assert sample.weights[5] == 0 and np.isfinite(sample.targets).all()


def test_a_label_without_pelvis_or_a_pose_without_crop_is_skipped_with_its_reason():
    camera, pixels, label = _view()
    no_pelvis = label.copy()
    no_pelvis[0] = np.nan
    with pytest.raises(SampleSkippedError) as skipped:
        build_sample(pixels, np.ones(17), no_pelvis, np.ones(17), camera, 64)
    assert skipped.value.reason == "no_pelvis"
    with pytest.raises(SampleSkippedError) as skipped:
        build_sample(np.full((17, 2), np.nan), np.zeros(17), label, np.ones(17), camera, 64)
    assert skipped.value.reason == "no_crop"
    with pytest.raises(ValueError, match="a label must be"):
        build_sample(pixels, np.ones(17), label[:5], np.ones(17), camera, 64)


def test_the_loss_ignores_nan_targets_of_weight_zero_and_their_gradients():
    predicted = torch.zeros(2, 17, 3, requires_grad=True)
    targets = torch.full((2, 17, 3), 0.1)
    targets[0, 3] = float("nan")
    weights = torch.ones(2, 17)
    weights[0, 3] = 0
    loss = weighted_smooth_l1(predicted, targets, weights)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(predicted.grad).all()
    assert predicted.grad[0, 3].abs().sum() == 0


def test_a_step_with_a_non_finite_loss_is_not_applied():
    model = torch.nn.Linear(3, 1)
    optimizer = torch.optim.Adam(model.parameters(), lr=0.1)
    before = [p.detach().clone() for p in model.parameters()]
    loss = model(torch.tensor([[float("nan"), 1.0, 2.0]])).sum()
    assert not apply_if_finite(loss, model, optimizer)
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters()))
    assert apply_if_finite(model(torch.ones(1, 3)).sum(), model, optimizer)
    assert not all(torch.equal(a, b) for a, b in zip(before, model.parameters()))


def test_the_finiteness_check_goes_by_entries_not_by_sums():
    # one sum per gradient decides the usual step; a sum that overflowed must not skip a step
    # whose entries are all finite, and an infinite entry must skip it
    model = torch.nn.Linear(2, 1, bias=False)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.0)
    with torch.no_grad():
        model.weight.copy_(torch.tensor([[0.5, -0.5]]))
    assert apply_if_finite(model(torch.full((1, 2), 2e38)).sum(), model, optimizer)
    with torch.no_grad():
        model.weight.copy_(torch.tensor([[0.0, 4.0]]))
    loss = model.weight.sqrt().sum()  # finite, with an infinite gradient at 0
    assert torch.isfinite(loss)
    assert not apply_if_finite(loss, model, optimizer)


def test_a_model_with_nan_weights_is_never_written_and_never_loaded(tmp_path):
    model = IntegralPoseNet(SMALL)
    good = save_checkpoint(tmp_path / "last.pt", model)
    with torch.no_grad():
        model.final_layer.weight[0, 0] = float("nan")
    with pytest.raises(CheckpointError, match="non-finite weights.*final_layer.weight"):
        save_checkpoint(good, model)
    assert load_checkpoint(good) is not None  # the good file is still there
    payload = torch.load(good, weights_only=False)
    payload["model"]["final_layer.weight"][0, 0] = float("nan")
    torch.save(payload, tmp_path / "diverged.pt")
    with pytest.raises(CheckpointError, match=r"diverged\.pt: non-finite weights"):
        load_checkpoint(tmp_path / "diverged.pt")
