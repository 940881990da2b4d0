"""The label cache as a dataset, augmentation, and the training loop with resume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from repo_paths import TINY

torch = pytest.importorskip("torch")

from epipose_core.models import load_checkpoint  # noqa: E402
from epipose_core.training.dataset import Augmentation, CropDataset, LabelCache  # noqa: E402
from epipose_core.training.trainer import TrainingOptions, train  # noqa: E402
from epipose_ros.commands.label import build_label_cache  # noqa: E402

FAST = TrainingOptions(epochs=2, batch_size=16, backbone=18, depth_bins=8)
# Three batches an epoch of the tiny bag's 180 crops: enough for the shuffle and augmentation
# state that a resume must restore, at a quarter of the full cache's time.
SUBSET = np.arange(48)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cache")
    build_label_cache(TINY, folder, "ground_truth", size=64)
    return folder


def test_dataset_samples(cache):
    dataset = CropDataset(LabelCache(cache))
    image, targets, weights = dataset[0]
    assert image.shape == (3, 64, 64) and targets.shape == (17, 3) and weights.shape == (17,)
    supervised = CropDataset(LabelCache(cache), targets="truth")
    assert not torch.equal(supervised[0][1], targets)  # other targets, same images
    with pytest.raises(ValueError, match="targets must be"):
        CropDataset(LabelCache(cache), targets="imagined")


def test_augmentation_moves_keypoints_with_the_image():
    image = np.zeros((64, 64, 3), np.uint8)
    image[40:44, 10:14] = 255  # a bright square at pixel (11.5, 41.5)
    targets = np.array([[11.5 / 64 - 0.5, 41.5 / 64 - 0.5, 0.2]])
    augmentation = Augmentation(occlusion_probability=0.0, colour=(1.0, 1.0))
    moved, moved_targets = augmentation.apply(image, targets, np.random.default_rng(3))
    rows, columns = np.nonzero(moved[..., 0] > 100)
    centre = np.array([columns.mean(), rows.mean()]) / 64 - 0.5
    assert np.allclose(centre, moved_targets[0, :2], atol=1.5 / 64)
    assert moved_targets[0, 2] != 0.2  # the depth scales with the crop


def test_training_writes_curves_and_checkpoints_and_resumes_exactly(cache, tmp_path):
    whole = train(cache, tmp_path / "whole", FAST, SUBSET)
    assert (tmp_path / "whole" / "loss.png").stat().st_size > 0
    rows = (tmp_path / "whole" / "loss.csv").read_text().splitlines()
    assert rows[0].startswith("epoch,loss") and len(rows) == 3
    # one epoch (as if killed after it), then the same run resumed for the second
    train(cache, tmp_path / "split", FAST, SUBSET, stop_after_epoch=1)
    resumed = train(cache, tmp_path / "split", FAST, SUBSET)
    for (name, a), b in zip(
        whole.state_dict().items(), resumed.state_dict().values(), strict=True
    ):
        assert torch.allclose(a.float(), b.float(), atol=1e-6), name
    model = load_checkpoint(tmp_path / "split" / "last.pt")
    assert model(torch.zeros(1, 3, 64, 64)).shape == (1, 17, 3)


def test_too_small_a_dataset_and_a_missing_cache_are_named(cache, tmp_path):
    with pytest.raises(ValueError, match="fewer than one batch"):
        train(cache, tmp_path / "run", TrainingOptions(batch_size=10_000))
    with pytest.raises(ValueError, match="run `epipose label"):
        LabelCache(tmp_path / "nothing")


def test_refine_command_fits_a_unit_the_inference_node_can_load(cache, tmp_path):
    import subprocess
    import sys

    from epipose_core.models.refinement import load_refinement

    train(
        cache,
        tmp_path / "run",
        TrainingOptions(epochs=1, batch_size=16, depth_bins=8, backbone=18),
        SUBSET,
    )
    epipose = Path(sys.executable).with_name("epipose")
    command = [str(epipose), "refine", str(cache), "--model", str(tmp_path / "run" / "last.pt")]
    for mode in ("simulated", "pairs"):
        out = tmp_path / f"{mode}.pt"
        run = subprocess.run(
            [*command, "--out", str(out), "--mode", mode, "--epochs", "2", "--views", "2"],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert run.returncode == 0, run.stderr[-2000:]
        assert "held-out crops PMPJPE against the pseudo-labels" in run.stdout
        assert load_refinement(out, 17).config.width == 1024
    np.savez(tmp_path / "mocap.npz", joints=np.zeros((3, 17, 3)))
    bad = subprocess.run(
        [*command, "--out", str(tmp_path / "x.pt"), "--mocap", str(tmp_path / "mocap.npz")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode != 0 and "needs 'poses' (N, 17, 3)" in bad.stderr
    assert "Traceback" not in bad.stderr and not (tmp_path / "x.pt").exists()
