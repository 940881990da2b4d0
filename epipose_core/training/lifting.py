"""Training the keypoint lifter (``epipose_core.models.lifter``) on the rig's pseudo-labels.

A rig of three or four cameras sees each pose from three or four directions; a monocular model
must work from any. So most training pairs are made from virtual cameras: each pseudo-label is
turned about the vertical through its pelvis (by up to ``yaw_deg``), tilted about the camera's
x axis (``pitch_deg``: a camera higher or lower), moved nearer or farther (``depth_scale``),
seen by a camera rolled about its optical axis (``roll_deg``: real rigs mount cameras tilted,
24 degrees for one of Pose2Sim's),
mirrored half of the time (left and right swapped, a valid pose too), and projected with the
camera's intrinsics; noise of ``noise`` x the crop's side is added to the 2D and keypoints are
dropped at random (``dropout``), as a detector does; in a ``limb_dropout`` share of the pairs
(real ones too) one limb's end goes missing, its wrist or ankle alone or with the elbow or knee
before it, as when the limb is hidden behind the body. The rest (``real_fraction``) are the real
detections with their labels, so the detector's own error pattern is learned too.

The vertical is each camera's median spine direction (pelvis to thorax) over its labels: the
person stands upright on average, whatever the camera's tilt.
"""

from __future__ import annotations

import csv
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..models import KeypointLifter, LifterConfig
from ..models.devices import multiplies_bfloat16
from ..models.lifter import MIN_CONFIDENCE, lifter_inputs
from ..skeleton import H36M_FLIP_PERMUTATION
from .online import StepwiseTrainer
from .targets import CROP_MARGIN, ROOT_JOINT
from .trainer import weighted_smooth_l1

__all__ = [
    "LifterTrainer",
    "LiftingAugmentation",
    "LiftingSamples",
    "StoreSamples",
    "train_lifter",
]

logger = logging.getLogger(__name__)
THORAX = 8  # H36M
# What a detector loses together when a limb is hidden behind the body: its end, or its last
# two joints (H36M: wrists 13/16, elbows 12/15, feet 3/6, knees 2/5).
OCCLUDED_LIMB_ENDS = ((13,), (12, 13), (16,), (15, 16), (3,), (2, 3), (6,), (5, 6))
DETECTION_AGREEMENT = 0.05  # crop sides between a detection and its label's projection
DEFAULT_LIFTER = LifterConfig()


@dataclass(frozen=True)
class LiftingAugmentation:
    """How training pairs are made (see the module's docstring)."""

    real_fraction: float = 0.25
    yaw_deg: float = 180.0
    pitch_deg: float = 25.0
    roll_deg: float = 30.0
    depth_scale: tuple[float, float] = (0.8, 1.25)
    mirror_probability: float = 0.5
    noise: float = 0.01
    dropout: float = 0.05
    limb_dropout: float = 0.3


@dataclass
class LiftingSamples:
    """The arrays a lifter trains on, N samples of J joints.

    Attributes:
        keypoints: (N, J, 2) detections in crop pixels (NaN where missing).
        keypoint_confidence: (N, J).
        crop_size: (N,) the crop's side in crop pixels.
        targets: (N, J, 3) the labels' normalised targets, weights: (N, J) (0: no label).
        label_camera: (N, J, 3) the labels in the camera's frame (NaN where missing).
        K: (N, 3, 3) intrinsics. camera: (N,) camera index.
    """

    keypoints: np.ndarray
    keypoint_confidence: np.ndarray
    crop_size: np.ndarray
    targets: np.ndarray
    weights: np.ndarray
    label_camera: np.ndarray
    K: np.ndarray
    camera: np.ndarray

    def __len__(self) -> int:
        return len(self.targets)

    @classmethod
    def from_arrays(cls, arrays: dict, crop_size: float) -> LiftingSamples:
        """From a label cache's ``labels.npz`` (or stacked store samples)."""
        keypoints = np.asarray(arrays["keypoints"], dtype=float)
        if "keypoint_confidence" in arrays:
            keypoint_confidence = np.asarray(arrays["keypoint_confidence"], dtype=float)
        else:  # caches written before the lifter: the detected keypoints are the finite ones
            keypoint_confidence = np.isfinite(keypoints).all(-1).astype(float)
        weights = np.asarray(arrays["confidence"], dtype=float)
        targets = np.asarray(arrays["targets"], dtype=float)
        usable = np.isfinite(targets).all(-1) & (weights > 0)
        # A detection far from its label's projection (a left/right swap the label's
        # triangulation outvoted) would teach the lifter a wrong pair: it is left out of the
        # real pairs, as a missing keypoint. Virtual pairs use only the labels.
        with np.errstate(invalid="ignore"):
            apart = np.linalg.norm(keypoints / crop_size - 0.5 - targets[..., :2], axis=-1)
        keypoint_confidence = np.where(
            usable & (apart > DETECTION_AGREEMENT), 0.0, keypoint_confidence
        )
        return cls(
            keypoints=keypoints,
            keypoint_confidence=keypoint_confidence,
            crop_size=np.full(len(keypoints), float(crop_size)),
            targets=np.where(usable[..., None], targets, 0.0),
            weights=np.where(usable, weights, 0.0),
            label_camera=np.asarray(arrays["label_camera"], dtype=float),
            K=np.asarray(arrays["K"], dtype=float),
            camera=np.asarray(arrays["camera"], dtype=int),
        )

    def up_directions(self) -> np.ndarray:
        """(N, 3) unit vertical in each sample's camera frame: its camera's median spine."""
        spine = self.label_camera[:, THORAX] - self.label_camera[:, ROOT_JOINT]
        spine /= np.linalg.norm(spine, axis=-1, keepdims=True)
        up = np.tile([0.0, -1.0, 0.0], (len(self), 1))  # optical frame: y points down
        for camera in np.unique(self.camera):
            mine = (self.camera == camera) & np.isfinite(spine).all(-1)
            if mine.any():
                direction = np.median(spine[mine], axis=0)
                up[self.camera == camera] = direction / np.linalg.norm(direction)
        return up


def _rotations(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(B, 3, 3) rotations by (B,) angles about (B, 3) unit axes (Rodrigues)."""
    x, y, z = axes[:, 0], axes[:, 1], axes[:, 2]
    zero = np.zeros_like(x)
    cross = np.stack(
        [np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)],
        axis=1,
    )
    sin, cos = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + sin * cross + (1 - cos) * cross @ cross


def _batched_crop(pixels: np.ndarray, seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, 2) corners and (B,) sides of the crops ``crop_around`` makes of (B, J, 2) pixels."""
    low = np.where(seen[..., None], pixels, np.inf).min(1)
    high = np.where(seen[..., None], pixels, -np.inf).max(1)
    side = np.maximum((high - low).max(-1) * CROP_MARGIN, 1e-9)  # any unit: pixels or crops
    return (low + high) / 2 - side[:, None] / 2, side


def virtual_joints(
    samples: LiftingSamples,
    indices: np.ndarray,
    augmentation: LiftingAugmentation,
    rng: np.random.Generator,
    up: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(B, J, 3) labels ``indices`` as random virtual cameras see them (turned about the
    vertical, tilted, moved in depth, mirrored), in those cameras' frames, and their (B, J)
    weights (mirroring swaps left and right)."""
    joints = samples.label_camera[indices]
    weights = samples.weights[indices].copy()
    count = len(indices)
    root = joints[:, ROOT_JOINT : ROOT_JOINT + 1]
    yaw = _rotations(up[indices], np.radians(rng.uniform(-1, 1, count) * augmentation.yaw_deg))
    pitch = _rotations(
        np.tile([1.0, 0.0, 0.0], (count, 1)),
        np.radians(rng.uniform(-1, 1, count) * augmentation.pitch_deg),
    )
    moved = np.einsum("bij,bkj->bki", pitch @ yaw, joints - root)
    moved += root * rng.uniform(*augmentation.depth_scale, size=(count, 1, 1))
    roll = _rotations(
        np.tile([0.0, 0.0, 1.0], (count, 1)),
        np.radians(rng.uniform(-1, 1, count) * augmentation.roll_deg),
    )
    moved = np.einsum("bij,bkj->bki", roll, moved)  # the camera turned about its optical axis
    mirror = rng.random(count) < augmentation.mirror_probability
    moved[mirror, :, 0] *= -1
    moved[mirror] = moved[mirror][:, H36M_FLIP_PERMUTATION]
    weights[mirror] = weights[mirror][:, H36M_FLIP_PERMUTATION]
    return moved, weights


def occluded_limbs(
    count: int, n_joints: int, probability: float, rng: np.random.Generator
) -> np.ndarray:
    """(count, n_joints) bool: True for the joints of one limb end (of
    :data:`OCCLUDED_LIMB_ENDS`) hidden in a ``probability`` share of the poses."""
    masks = np.zeros((len(OCCLUDED_LIMB_ENDS), n_joints), dtype=bool)
    for row, joints in enumerate(OCCLUDED_LIMB_ENDS):
        masks[row, list(joints)] = True
    hidden = masks[rng.integers(len(OCCLUDED_LIMB_ENDS), size=count)]
    return hidden & (rng.random(count) < probability)[:, None]


def pairs_from_joints(
    joints: np.ndarray,
    weights: np.ndarray,
    K: np.ndarray,
    keypoint_confidence: np.ndarray,
    augmentation: LiftingAugmentation,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(B, J, 2) inputs, (B, J) confidences, (B, J, 3) targets, (B, J) weights of (B, J, 3)
    joints in pinhole cameras (B, 3, 3): projected, with detector-like noise and dropout on
    the inputs, and the targets in the crop ``crop_around`` makes of the noisy keypoints."""
    with np.errstate(invalid="ignore", divide="ignore"):
        projected = np.einsum("bij,bkj->bki", K, joints)
        pixels = projected[..., :2] / projected[..., 2:]
    seen = np.isfinite(pixels).all(-1) & (joints[..., 2] > 0) & (weights > 0)
    seen &= rng.random(seen.shape) >= augmentation.dropout
    seen &= ~occluded_limbs(len(seen), seen.shape[1], augmentation.limb_dropout, rng)
    _, side = _batched_crop(pixels, seen)
    noisy = pixels + rng.normal(size=pixels.shape) * augmentation.noise * side[:, None, None]
    corner, side = _batched_crop(noisy, seen)
    inputs = np.where(seen[..., None], (noisy - corner[:, None]) / side[:, None, None] - 0.5, 0)
    focal = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    root_depth = joints[:, ROOT_JOINT, 2]
    xy = (pixels - corner[:, None]) / side[:, None, None] - 0.5
    z = (joints[..., 2] - root_depth[:, None]) / (side * root_depth / focal)[:, None]
    targets = np.concatenate([xy, z[..., None]], axis=-1)
    usable = np.isfinite(targets).all(-1) & (weights > 0)
    detected = np.maximum(keypoint_confidence, MIN_CONFIDENCE)
    return (
        np.nan_to_num(inputs).astype(np.float32),
        np.where(seen, detected, 0.0).astype(np.float32),
        np.where(usable[..., None], targets, 0.0).astype(np.float32),
        np.where(usable, weights, 0.0).astype(np.float32),
    )


def virtual_pairs(
    samples: LiftingSamples,
    indices: np.ndarray,
    augmentation: LiftingAugmentation,
    rng: np.random.Generator,
    up: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`pairs_from_joints` of the labels ``indices`` seen from virtual cameras."""
    joints, weights = virtual_joints(samples, indices, augmentation, rng, up)
    return pairs_from_joints(
        joints,
        weights,
        samples.K[indices],
        samples.keypoint_confidence[indices],
        augmentation,
        rng,
    )


def real_pairs(
    samples: LiftingSamples,
    indices: np.ndarray,
    augmentation: LiftingAugmentation,
    rng: np.random.Generator,
):
    """The same four arrays for the real detections of ``indices``, each turned in the image
    by up to ``roll_deg`` (a rolled camera) and cropped again as ``crop_around`` would."""
    inputs, confidence = lifter_inputs(
        samples.keypoints[indices],
        samples.keypoint_confidence[indices],
        samples.crop_size[indices, None, None],
    )
    hidden = occluded_limbs(len(indices), inputs.shape[1], augmentation.limb_dropout, rng)
    inputs = np.where(hidden[..., None], 0.0, inputs).astype(np.float32)
    confidence = np.where(hidden, 0.0, confidence).astype(np.float32)
    targets = samples.targets[indices].copy()
    angles = np.radians(rng.uniform(-1, 1, len(indices)) * augmentation.roll_deg)
    turn = _rotations(np.tile([0.0, 0.0, 1.0], (len(indices), 1)), angles)[:, :2, :2]
    seen = confidence > 0
    # in crop units about the crop's centre; the new crop's side is `side` old crop sides
    corner, side = _batched_crop(np.einsum("bij,bkj->bki", turn, inputs), seen)
    side = side[:, None, None]
    for points in (inputs, targets[..., :2]):
        points[...] = (np.einsum("bij,bkj->bki", turn, points) - corner[:, None]) / side - 0.5
    inputs = np.where(seen[..., None], inputs, 0.0)
    targets[..., 2:] /= side  # z is in units of the crop's side
    return (
        inputs.astype(np.float32),
        confidence,
        targets.astype(np.float32),
        samples.weights[indices].astype(np.float32),
    )


class LifterTrainer(StepwiseTrainer):
    """Adam steps on batches of real and virtual pairs; ``save`` checkpoints, a run folder
    with a ``last.pt`` resumes. ``samples`` may grow between steps (the trainer node's store):
    call ``set_samples``. With ``total_steps`` the rate follows a cosine from
    ``learning_rate`` down to 1 % of it at that step (and stays there); without, it is
    constant."""

    def __init__(
        self,
        run_folder: str | Path,
        config: LifterConfig = DEFAULT_LIFTER,
        batch_size: int = 128,
        learning_rate: float = 1e-3,
        augmentation: LiftingAugmentation = LiftingAugmentation(),
        device: str = "cpu",
        seed: int = 0,
        total_steps: int | None = None,
    ):
        torch.manual_seed(seed)
        model = KeypointLifter(config).to(torch.device(device))
        model.bfloat16_hidden = multiplies_bfloat16(device)
        super().__init__(model, run_folder, batch_size, learning_rate, seed)
        self.learning_rate, self.total_steps = learning_rate, total_steps
        self.augmentation = augmentation
        self.samples: LiftingSamples | None = None
        self._up: np.ndarray | None = None
        if self.checkpoint.exists():
            self._resume()

    min_samples = 1  # batches are drawn with replacement, so any store size will do

    def set_samples(self, samples: LiftingSamples) -> None:
        """The samples the next steps draw from (the store may have grown)."""
        self.samples, self._up = samples, samples.up_directions()

    def step(self) -> float:
        """One step; returns its loss. A non-finite loss or gradient skips (and counts) it."""
        samples, up = self.samples, self._up  # set_samples sets both
        if samples is None or up is None or len(samples) == 0:
            raise ValueError("no samples to train the lifter on")
        started = time.perf_counter()
        indices = self.rng.integers(len(samples), size=self.batch_size)
        real = self.rng.random(self.batch_size) < self.augmentation.real_fraction
        parts = [
            real_pairs(samples, indices[real], self.augmentation, self.rng),
            virtual_pairs(samples, indices[~real], self.augmentation, self.rng, up),
        ]
        inputs, confidence, targets, weights = (
            torch.from_numpy(np.concatenate([part[k] for part in parts])).to(self.device)
            for k in range(4)
        )
        if self.total_steps:
            progress = min(1.0, self.step_count / self.total_steps)
            rate = self.learning_rate * (0.01 + 0.99 * 0.5 * (1 + np.cos(np.pi * progress)))
            for group in self.optimizer.param_groups:
                group["lr"] = rate
        self.model.train()
        # L1 (beta 0): measured better on a held-out real camera than smooth L1 (0.55 vs 0.62
        # of the mean pose's PMPJPE), the lifter then commits to one reading of the depth
        loss = weighted_smooth_l1(self.model(inputs, confidence), targets, weights, beta=0.0)
        return self._finish_step(loss, started)

    def save(self, **training) -> Path:
        """Writes ``last.pt`` as :meth:`StepwiseTrainer.save` does, with the augmentation."""
        return super().save(augmentation=asdict(self.augmentation), **training)


def train_lifter(
    samples: LiftingSamples,
    run_folder: str | Path,
    steps: int = 3000,
    config: LifterConfig = DEFAULT_LIFTER,
    augmentation: LiftingAugmentation = LiftingAugmentation(),
    batch_size: int = 128,
    learning_rate: float = 1e-3,
    device: str = "cpu",
    seed: int = 0,
    progress: bool = True,
) -> KeypointLifter:
    """Train (or resume) a lifter for ``steps`` steps in all; writes ``last.pt`` and
    ``loss.csv`` (one row per 100 steps) into ``run_folder``; returns the model in eval mode."""
    run = Path(run_folder)
    run.mkdir(parents=True, exist_ok=True)
    trainer = LifterTrainer(
        run,
        config,
        batch_size,
        learning_rate,
        augmentation,
        device=device,
        seed=seed,
        total_steps=steps,
    )
    trainer.set_samples(samples)
    rows, losses = [], []
    bar = tqdm(range(trainer.step_count, steps), desc="lifter", unit="step", disable=not progress)
    for _ in bar:
        losses.append(trainer.step())
        if trainer.step_count % 100 == 0 or trainer.step_count == steps:
            rows.append(
                {
                    "step": trainer.step_count,
                    "loss": float(np.nanmean(losses)),
                    "skipped_steps": trainer.skipped_steps,
                }
            )
            bar.set_postfix(loss=f"{rows[-1]['loss']:.4f}")
            losses = []
    trainer.save()
    if rows:
        with open(run / "loss.csv", "a", newline="") as stream:
            writer = csv.DictWriter(stream, fieldnames=list(rows[0]))
            if stream.tell() == 0:
                writer.writeheader()
            writer.writerows(rows)
    return trainer.model.eval()


class StoreSamples:
    """The lifter's view of a growing ``SampleStore``: each sample's arrays are read once."""

    def __init__(self, store, crop_size: int):
        self.store, self.crop_size = store, crop_size
        self._arrays: list[dict[str, np.ndarray]] = []

    def refresh(self) -> LiftingSamples | None:
        """The samples now in the store, or None when none came since the last call."""
        if len(self.store) == len(self._arrays):
            return None
        for position in range(len(self._arrays), len(self.store)):
            self._arrays.append(self.store.arrays(position))
        names = ("keypoints", "keypoint_confidence", "targets", "confidence", "label_camera")
        stacked = {name: np.stack([a[name] for a in self._arrays]) for name in names}
        stacked["K"] = np.stack([a["K"] for a in self._arrays])
        stacked["camera"] = np.array([int(a["camera"]) for a in self._arrays])
        return LiftingSamples.from_arrays(stacked, self.crop_size)
