"""The paper's refinement unit: a small residual MLP that maps the monocular model's noisy 3D pose
to a refined one (Martinez et al.'s lifting block reused as a denoiser).

It sees poses without position and size: each pose is root-centred and divided by its RMS joint
distance from the root, and the output is put back with the input's root and scale. So it only
learns structure, which is what the monocular model gets wrong and what PMPJPE measures.

Two ways to make its training pairs (both without 3D ground truth of the rig):
- ``pairs from predictions``: the monocular model's poses on its training crops against the
  pseudo-labels of the same crops;
- ``simulated``: any set of clean poses (motion capture, or the rig's own pseudo-labels) seen
  from random camera directions, with noise drawn from a Gaussian fitted to the model's own
  residuals (:class:`NoiseModel`).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import nn

__all__ = [
    "NoiseModel",
    "RefinementConfig",
    "RefinementNet",
    "load_refinement",
    "centre_and_scale",
    "refine",
    "save_refinement",
    "simulated_pairs",
    "train_refinement",
]

FORMAT = "epipose-refinement"
_ROOT = 0


@dataclass(frozen=True)
class RefinementConfig:
    """Shape of the unit: ``blocks`` residual blocks of two ``width``-wide linear layers."""

    n_joints: int = 17
    width: int = 1024
    blocks: int = 2
    dropout: float = 0.5

    def __post_init__(self):
        # the last block's output is the answer: without a block there is none to train or use
        if self.blocks < 1:
            raise ValueError(f"a refinement unit needs at least one block, got {self.blocks}")


class _ResidualBlock(nn.Module):
    def __init__(self, width: int, dropout: float):
        super().__init__()
        layers = []
        for _ in range(2):
            layers += [
                nn.Linear(width, width),
                nn.BatchNorm1d(width),
                nn.LeakyReLU(0.2),
                nn.Dropout(dropout),
            ]
        self.layers = nn.Sequential(*layers)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return features + self.layers(features)


class RefinementNet(nn.Module):
    """(N, J*3) normalised noisy poses -> a list of (N, J*3) refined poses, one per block (the
    earlier ones feed the intermediate loss; the last is the answer)."""

    def __init__(self, config: RefinementConfig = RefinementConfig()):
        super().__init__()
        self.config = config
        size = config.n_joints * 3
        self.stem = nn.Sequential(
            nn.Linear(size, config.width),
            nn.BatchNorm1d(config.width),
            nn.LeakyReLU(0.2),
            nn.Dropout(config.dropout),
        )
        self.blocks = nn.ModuleList(
            _ResidualBlock(config.width, config.dropout) for _ in range(config.blocks)
        )
        heads = [nn.Linear(config.width, size) for _ in range(config.blocks)]
        for head in heads:  # start as the identity: an untrained unit changes nothing
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
        self.heads = nn.ModuleList(heads)

    def forward(self, poses: torch.Tensor) -> list[torch.Tensor]:
        """(N, J*3) poses -> one (N, J*3) refined pose per block; the last is the answer."""
        features = self.stem(poses)
        outputs = []
        for block, head in zip(self.blocks, self.heads, strict=True):
            features = block(features)
            outputs.append(poses + head(features))  # a correction of the input
        return outputs


def centre_and_scale(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, J, 3) poses -> (N, J, 3) root-centred unit-RMS poses, (N, 1, 3) roots, (N,) scales."""
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 3 or poses.shape[-1] != 3:
        raise ValueError(f"poses must be (N, J, 3), got {poses.shape}")
    if not np.isfinite(poses).all():
        raise ValueError("poses contain NaN or infinite values")
    roots = poses[:, _ROOT : _ROOT + 1]
    centred = poses - roots
    scales = np.sqrt((centred**2).sum(-1).mean(-1))
    if (scales < 1e-9).any():
        raise ValueError(f"{int((scales < 1e-9).sum())} poses have all joints at the root")
    return centred / scales[:, None, None], roots, scales


@dataclass(frozen=True)
class NoiseModel:
    """A Gaussian over the (J*3) residuals of normalised poses: the model's own error."""

    mean: np.ndarray  # (J*3,)
    covariance: np.ndarray  # (J*3, J*3)

    @classmethod
    def fit(cls, predicted: np.ndarray, reference: np.ndarray) -> NoiseModel:
        """From (N, J, 3) predictions and what they should have been (labels or truth)."""
        if predicted.shape != reference.shape:
            raise ValueError(f"shapes differ: {predicted.shape} vs {reference.shape}")
        if len(predicted) < 2:
            raise ValueError("fitting a noise model needs at least 2 poses")
        residuals = (centre_and_scale(predicted)[0] - centre_and_scale(reference)[0]).reshape(
            len(predicted), -1
        )
        return cls(residuals.mean(0), np.cov(residuals, rowvar=False))

    def sample(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """(count, J, 3) residuals."""
        draws = rng.multivariate_normal(self.mean, self.covariance, size=count, method="eigh")
        return draws.reshape(count, -1, 3)


def simulated_pairs(
    clean_poses: np.ndarray,
    noise: NoiseModel,
    views: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """(N, J, 3) clean poses in any frame -> (N*views, J, 3) noisy and clean normalised poses,
    each copy turned to a random viewing direction (a yaw about the body's vertical, a pitch of
    up to 30 deg) so that the unit sees every side of every pose."""
    clean = centre_and_scale(clean_poses)[0]
    yaw = rng.uniform(-np.pi, np.pi, len(clean) * views)
    pitch = rng.uniform(-np.pi / 6, np.pi / 6, len(clean) * views)
    # camera frames: y down; a yaw about y, then a pitch about x
    turns = Rotation.from_euler("xy", np.stack([pitch, yaw], axis=1)).as_matrix()
    repeated = np.repeat(clean, views, axis=0)
    turned = np.einsum("nij,nkj->nki", turns, repeated)
    noisy = turned + noise.sample(len(turned), rng)
    return noisy, turned


def train_refinement(
    noisy: np.ndarray,
    clean: np.ndarray,
    config: RefinementConfig = RefinementConfig(),
    epochs: int = 30,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
    seed: int = 0,
    progress=None,
) -> RefinementNet:
    """Train on (N, J, 3) pairs (normalised by :func:`centre_and_scale` here when they are not
    yet): L1 on every block's output (the intermediate loss), Adam with a cosine decay."""
    if noisy.shape != clean.shape or noisy.shape[1] != config.n_joints:
        raise ValueError(
            f"pairs must both be (N, {config.n_joints}, 3), got {noisy.shape} and {clean.shape}"
        )
    if len(noisy) < batch_size:
        raise ValueError(f"{len(noisy)} pairs is fewer than one batch of {batch_size}")
    torch.manual_seed(seed)
    inputs = torch.from_numpy(centre_and_scale(noisy)[0].reshape(len(noisy), -1)).float()
    targets = torch.from_numpy(centre_and_scale(clean)[0].reshape(len(clean), -1)).float()
    model = RefinementNet(config)
    optimizer = torch.optim.Adam(model.parameters(), lr=learning_rate)
    steps = epochs * (len(inputs) // batch_size)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, max(1, steps))
    generator = torch.Generator().manual_seed(seed)
    model.train()
    for epoch in range(epochs):
        order = torch.randperm(len(inputs), generator=generator)
        for start in range(0, len(order) - batch_size + 1, batch_size):
            batch = order[start : start + batch_size]
            outputs = model(inputs[batch])
            loss = sum(
                (torch.nn.functional.l1_loss(out, targets[batch]) for out in outputs),
                start=torch.zeros(()),
            )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            schedule.step()
        if progress is not None:
            progress(epoch + 1, float(loss.detach()))
    return model.eval()


def refine(model: RefinementNet, poses: np.ndarray) -> np.ndarray:
    """(N, J, 3) poses -> (N, J, 3) refined, with each input's root and scale."""
    normalised, roots, scales = centre_and_scale(poses)
    with torch.no_grad():
        flat = torch.from_numpy(normalised.reshape(len(poses), -1)).float()
        refined = model.eval()(flat)[-1].numpy().reshape(poses.shape).astype(float)
    return refined * scales[:, None, None] + roots


def save_refinement(path: str | Path, model: RefinementNet) -> Path:
    """Write the unit atomically (a crash leaves the previous file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "config": asdict(model.config), "model": model.state_dict()}
    descriptor, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(descriptor, "wb") as stream:
            torch.save(payload, stream)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def load_refinement(path: str | Path, n_joints: int | None = None) -> RefinementNet:
    """A saved unit, ready to :func:`refine`; ValueError naming the file when it is not one
    (or is for another joint count than ``n_joints``)."""
    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such refinement file") from None
    except Exception as error:  # torch raises many kinds for a damaged file
        raise ValueError(f"{path}: not a readable refinement file ({error})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path}: not an epipose refinement file (a pose model checkpoint?)")
    config = RefinementConfig(**payload["config"])
    if n_joints is not None and config.n_joints != n_joints:
        raise ValueError(f"{path}: refines {config.n_joints} joints, the model has {n_joints}")
    model = RefinementNet(config)
    model.load_state_dict(payload["model"])
    return model.eval()
