"""Fitting the refinement unit to a monocular model with what a label cache holds: the model's
poses on the cache's crops against their pseudo-labels (no 3D ground truth anywhere)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..evaluation.metrics import pmpjpe
from ..models import load_checkpoint
from ..models.refinement import (
    NoiseModel,
    RefinementConfig,
    RefinementNet,
    refine,
    simulated_pairs,
    train_refinement,
)
from .dataset import LabelCache
from .predict import poses_from_targets, predict_targets
from .targets import ROOT_JOINT

__all__ = ["CachePredictions", "RefinementReport", "fit_refinement", "predict_cache"]


@dataclass(frozen=True)
class CachePredictions:
    """The model's poses and the pseudo-labels of the same crops, (N, 17, 3) metres."""

    predicted: np.ndarray
    labels: np.ndarray
    frames: np.ndarray  # (N,) stamps, to split by frame
    cameras: np.ndarray  # (N,) camera index of each crop


@dataclass(frozen=True)
class RefinementReport:
    """What :func:`fit_refinement` trained on and how it did.

    Attributes:
        pairs: the (noisy, clean) pose pairs the unit was trained on.
        validation_pairs: the crops of the held-out frames it was scored on.
        before_mm: PMPJPE of the model's poses against their labels on those crops, in mm.
        after_mm: the same after the refinement.
    """

    pairs: int
    validation_pairs: int
    before_mm: float  # PMPJPE against the labels on the validation frames
    after_mm: float


def predict_cache(model_path: str | Path, cache: LabelCache, indices=None) -> CachePredictions:
    """The monocular model's poses on the crops ``indices`` (all by default), each root at its
    label's depth, so that they compare with the labels pose by pose."""
    indices = np.arange(len(cache)) if indices is None else np.asarray(indices)
    labels = cache.arrays["label_camera"][indices].astype(float)
    if not np.isfinite(labels).all():
        keep = np.isfinite(labels).all((1, 2))
        indices, labels = indices[keep], labels[keep]
    model = load_checkpoint(model_path)
    targets = predict_targets(model, cache, indices)
    predicted = poses_from_targets(targets, cache, indices, labels[:, ROOT_JOINT, 2])
    return CachePredictions(
        predicted, labels, cache.arrays["stamp"][indices], cache.arrays["camera"][indices]
    )


def fit_refinement(
    predictions: CachePredictions,
    mocap: np.ndarray | None = None,
    views: int = 8,
    epochs: int = 30,
    validation_fraction: float = 0.1,
    config: RefinementConfig | None = None,
    seed: int = 0,
    progress=None,
    noise_from: np.ndarray | None = None,
) -> tuple[RefinementNet, RefinementReport]:
    """Train the unit on the model's own (prediction, label) pairs, or, with ``mocap`` (M, 17, 3)
    clean poses, on those poses seen from random views with noise fitted to the model's errors
    (on the crops where the (N,) mask ``noise_from`` is true, e.g. a camera the model did not
    train on, whose errors are like those it will make in use; default: all training frames);
    the last ``validation_fraction`` of the frames (by stamp) are kept out to report on."""
    frames = np.unique(predictions.frames)
    cut = frames[int(len(frames) * (1 - validation_fraction))]
    training = predictions.frames < cut
    validation = ~training
    if training.sum() < 2 or validation.sum() < 1:
        raise ValueError(f"{len(frames)} frames are too few to train and validate a refinement")
    predicted, labels = predictions.predicted, predictions.labels
    if mocap is None:
        noisy, clean = predicted[training], labels[training]
    else:
        fitted = training if noise_from is None else training & noise_from
        noise = NoiseModel.fit(predicted[fitted], labels[fitted])
        noisy, clean = simulated_pairs(mocap, noise, views, np.random.default_rng(seed))
    batch = min(256, len(noisy))
    model = train_refinement(
        noisy,
        clean,
        config or RefinementConfig(),
        epochs=epochs,
        batch_size=batch,
        seed=seed,
        progress=progress,
    )
    refined = refine(model, predicted[validation])
    report = RefinementReport(
        pairs=len(noisy),
        validation_pairs=int(validation.sum()),
        before_mm=pmpjpe(predicted[validation] * 1000, labels[validation] * 1000),
        after_mm=pmpjpe(refined * 1000, labels[validation] * 1000),
    )
    return model, report
