"""The frozen graph the inference node serves: the same outputs as the eager model."""

from __future__ import annotations

import pytest
import torch

from epipose_core.models import IntegralPoseNet, KeypointLifter, LifterConfig, ModelConfig
from epipose_core.models.export import example_inputs
from epipose_core.models.frozen import FrozenModel, freeze_for_inference


@pytest.mark.parametrize("kind", ["image", "lifter"])
def test_both_kinds_freeze_to_the_eager_outputs_at_any_batch(kind):
    torch.manual_seed(0)
    if kind == "image":
        model = IntegralPoseNet(ModelConfig(backbone=18, depth_bins=8, input_size=64))
    else:
        model = KeypointLifter(LifterConfig(hidden=32))
    frozen = freeze_for_inference(model)
    assert isinstance(frozen, FrozenModel)
    assert (frozen.kind, frozen.config) == (model.kind, model.config)
    for batch in (1, 2, 5):
        inputs = example_inputs(model, batch=batch, seed=10 + batch)
        with torch.no_grad():
            expected = model(*inputs)
        output = frozen(*inputs)
        assert output.shape == expected.shape
        torch.testing.assert_close(output, expected, atol=1e-5, rtol=1e-5)
        assert torch.isfinite(output).all()
