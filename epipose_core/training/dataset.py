"""The label cache of ``epipose label`` as a torch dataset, with the paper's augmentation.

Augmentation (training only), applied to the crop and its targets together: rotation by up to
+-30 deg and scaling by 0.8-1.2 about the crop's centre, colour jitter (each channel x 0.8-1.2)
and a synthetic occluder (a random grey-level rectangle over up to a quarter of the crop, half
of the time). Rotation turns x, y; scaling by s scales x, y about the centre and z by s too,
because z is measured in units of the crop's extent, which shrinks by s. Each sample's random
draws come from (seed, epoch, index), so a resumed run sees the same data as an unbroken one.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..models.integral import normalise_image

__all__ = ["Augmentation", "CropDataset", "LabelCache"]


class LabelCache:
    """The folder ``epipose label`` wrote: ``images/``, ``labels.npz``, ``meta.json``."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        labels = self.folder / "labels.npz"
        if not labels.is_file():
            raise ValueError(
                f"{self.folder} holds no labels.npz: run `epipose label BAG --out "
                f"{self.folder}` first"
            )
        with np.load(labels) as arrays:
            self.arrays = {name: arrays[name] for name in arrays.files}
        self.meta = json.loads((self.folder / "meta.json").read_text())
        self.size = int(self.meta["size"])

    def __len__(self) -> int:
        return len(self.arrays["targets"])

    def image(self, index: int) -> np.ndarray:
        """The (S, S, 3) uint8 BGR crop of sample ``index``."""
        path = self.folder / "images" / f"{index:06d}.jpg"
        pixels = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if pixels is None:
            raise ValueError(f"{path} is missing or not an image; rebuild the label cache")
        return pixels


@dataclass(frozen=True)
class Augmentation:
    """The paper's augmentation of a crop and its targets (see the module's text).

    Attributes:
        rotation_deg: rotation by up to this many degrees either way.
        scale: the range of the scale factor.
        colour: the range of each channel's factor.
        occlusion_probability: how often a grey rectangle occludes part of the crop.
        occlusion_max_area: its largest area, as a fraction of the crop.
    """

    rotation_deg: float = 30.0
    scale: tuple[float, float] = (0.8, 1.2)
    colour: tuple[float, float] = (0.8, 1.2)
    occlusion_probability: float = 0.5
    occlusion_max_area: float = 0.25

    def apply(self, image: np.ndarray, targets: np.ndarray, rng: np.random.Generator):
        """Augmented (S, S, 3) image and (J, 3) targets."""
        size = image.shape[0]
        angle = rng.uniform(-self.rotation_deg, self.rotation_deg)
        scale = rng.uniform(*self.scale)
        centre = (size - 1) / 2
        affine = cv2.getRotationMatrix2D((centre, centre), angle, scale)
        image = cv2.warpAffine(
            image, affine, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        )
        pixels = (targets[:, :2] + 0.5) * size
        moved = np.column_stack([pixels, np.ones(len(pixels))]) @ affine.T
        targets = np.column_stack([moved / size - 0.5, targets[:, 2] * scale])
        image = np.clip(image * rng.uniform(*self.colour, size=3), 0, 255).astype(np.uint8)
        if rng.random() < self.occlusion_probability:
            area = rng.uniform(0.02, self.occlusion_max_area) * size * size
            aspect = rng.uniform(0.5, 2.0)
            width = int(min(size, np.sqrt(area * aspect)))
            height = int(min(size, area / max(width, 1)))
            left, top = rng.integers(0, size - width + 1), rng.integers(0, size - height + 1)
            image[top : top + height, left : left + width] = rng.integers(0, 256)
        return image, targets


class CropDataset(Dataset):
    """(image (3, S, S) normalised, targets (J, 3), weights (J,)) samples of a label cache.

    ``targets``: 'pseudo' (the triangulated labels, self-supervised) or 'truth' (the bag's
    ground truth, fully supervised: the same loop with other targets).
    """

    def __init__(
        self,
        cache: LabelCache,
        indices: np.ndarray | None = None,
        targets: str = "pseudo",
        augmentation: Augmentation | None = None,
        seed: int = 0,
    ):
        if targets not in ("pseudo", "truth"):
            raise ValueError(f"targets must be 'pseudo' or 'truth', got '{targets}'")
        key = "targets" if targets == "pseudo" else "truth_targets"
        values = cache.arrays[key]
        weights = (
            cache.arrays["confidence"]
            if targets == "pseudo"
            else np.isfinite(values).all(-1).astype(float)
        )
        if targets == "truth" and not np.isfinite(values).any():
            raise ValueError(f"{cache.folder} has no ground truth: train on 'pseudo' targets")
        self.cache = cache
        self.indices = np.arange(len(cache)) if indices is None else np.asarray(indices)
        self.targets = np.nan_to_num(values).astype(np.float32)
        self.weights = np.where(np.isfinite(values).all(-1), weights, 0.0).astype(np.float32)
        self.augmentation = augmentation
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, position: int | tuple[int, int]):
        """The sample at ``position``, augmented for ``self.epoch``; or, given ``(epoch,
        position)`` (what ``loading.EpochSampler`` hands out to workers kept between epochs,
        whose copy of ``self.epoch`` is never updated), augmented for that epoch."""
        epoch = self.epoch
        if isinstance(position, tuple):
            epoch, position = position
        index = int(self.indices[position])
        image = self.cache.image(index)
        targets = self.targets[index].astype(float)
        if self.augmentation is not None:
            rng = np.random.default_rng((self.seed, epoch, index))
            image, targets = self.augmentation.apply(image, targets, rng)
        return (
            normalise_image(image),
            torch.from_numpy(targets.astype(np.float32)),
            torch.from_numpy(self.weights[index]),
        )
