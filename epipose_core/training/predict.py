"""The monocular model run over a label cache's crops: its poses in each crop's camera frame,
next to the cache's labels and truth, for benchmarks and for the refinement unit."""

from __future__ import annotations

import numpy as np
import torch

from ..cameras.camera import Camera
from .dataset import CropDataset, LabelCache
from .targets import Crop, joints_from_targets

__all__ = ["predict_targets", "poses_from_targets"]


def predict_targets(
    model: torch.nn.Module, cache: LabelCache, indices: np.ndarray, batch_size: int = 64
) -> np.ndarray:
    """(N, J, 3) the model's normalised targets on the crops ``indices`` (no augmentation)."""
    dataset = CropDataset(cache, indices, "pseudo")
    outputs = []
    model.eval()
    with torch.no_grad():
        for start in range(0, len(dataset), batch_size):
            stop = min(start + batch_size, len(dataset))
            outputs.append(model(torch.stack([dataset[i][0] for i in range(start, stop)])))
    return torch.cat(outputs).numpy().astype(float)


def poses_from_targets(
    targets: np.ndarray, cache: LabelCache, indices: np.ndarray, root_depths: np.ndarray
) -> np.ndarray:
    """(N, J, 3) poses in each crop's camera frame from (N, J, 3) targets of the crops
    ``indices``, each root at its (N,) depth (the scale the targets cannot know)."""
    arrays = cache.arrays
    poses = []
    for row, index in enumerate(indices):
        crop = Crop(arrays["crop_corner"][index], float(arrays["crop_side"][index]), cache.size)
        camera = Camera(arrays["K"][index])
        poses.append(joints_from_targets(targets[row], camera, crop, float(root_depths[row])))
    return np.stack(poses)
