"""``epipose label BAG --out DIR``: the paper's "run the 2D branch once", cached for training.

Detects, synchronises and self-calibrates the bag (:mod:`.offline`), triangulates a
pseudo-label per frame, and writes for every camera that saw the person:

- ``DIR/images/000123.jpg``: the square person crop (``--size`` pixels) around its 2D pose;
- ``DIR/labels.npz``: per crop ``targets`` (17, 3) in the scale-free normalisation of
  ``epipose_core.training.targets``, ``confidence`` (17,) (0 for a joint without a finite label,
  whose target is 0: see ``epipose_core.training.samples``), ``keypoints`` (17, 2) the 2D pose
  in crop pixels, ``keypoint_confidence`` (17,), ``camera`` index, ``stamp`` (ns),
  ``crop_corner`` (2,), ``crop_side``, ``K`` (3, 3), ``label_camera`` (17, 3) the pseudo-label
  in the camera's frame, and, when the bag has ground truth, ``truth_targets`` and
  ``truth_camera`` (NaN otherwise): the fully supervised mode and the evaluation use those;
- ``DIR/meta.json``: the bag, cameras, detector, sizes, counts and the calibration's quality.

The arrays are written atomically after the crops, so an interrupted run leaves no labels that
point at missing images.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from epipose_core import strict_json
from epipose_core.evaluation import rotation_report
from epipose_core.people.one_person import N_H36M, LabelingOptions, label_frame
from epipose_core.training.samples import SKIP_REASONS, SampleSkippedError, build_sample
from epipose_core.training.targets import Crop, crop_image, targets_from_joints

from .. import conversions
from ..bag import BagReader
from .offline import calibrate_frames, read_rig, synchronised_frames

__all__ = ["build_label_cache"]


def _images_by_stamp(path, rig, wanted: set[tuple[int, int]]):
    """Yield (camera index, stamp, BGR pixels) for the wanted (camera, stamp) pairs."""
    index_of = {topic: index for index, topic in enumerate(rig.image_topics)}
    for message in BagReader(path).messages(topics=list(index_of), strict=False):
        index = index_of[message.topic]
        stamp = conversions.stamp_to_ns(message.message.header.stamp)
        if (index, stamp) in wanted:
            yield index, stamp, conversions.image_message_to_array(message.message)


def build_label_cache(
    bag: str | Path,
    out: str | Path,
    backend: str = "mediapipe",
    size: int = 256,
    noise_px: float = 1.0,
    options: LabelingOptions | None = None,
    **detector_options,
) -> dict:
    """Write the crops and labels of ``bag`` into ``out``; returns what meta.json holds."""
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    options = options or LabelingOptions()
    rig = read_rig(bag)
    frames = synchronised_frames(
        bag, rig, backend, noise_px, min_cameras=options.min_cameras, **detector_options
    )
    result = calibrate_frames(frames, rig, options)
    cameras = result.cameras
    samples: dict[tuple[int, int], dict] = {}
    rejected = 0
    skipped = dict.fromkeys(SKIP_REASONS, 0)
    for frame in frames:
        label = label_frame(
            cameras, frame.points2d[:, :N_H36M], frame.confidence[:, :N_H36M], options
        )
        if not label.accepted:
            rejected += 1
            continue
        for index in label.cameras:
            try:
                built = build_sample(
                    frame.points2d[index, :N_H36M],
                    frame.confidence[index, :N_H36M],
                    label.in_camera(cameras[index]),
                    label.confidence,
                    cameras[index],
                    size,
                )
            except SampleSkippedError as skip:
                skipped[skip.reason] += 1
                continue
            sample = {
                "targets": built.targets,
                "confidence": built.weights,
                "keypoints": built.keypoints,
                "keypoint_confidence": built.keypoint_confidence,
                "camera": index,
                "stamp": frame.stamps[index],
                "crop_corner": built.crop.corner,
                "crop_side": built.crop.side,
                "K": cameras[index].K,
                "label_camera": built.joints_camera,
                "truth_targets": np.full((N_H36M, 3), np.nan),
                "truth_camera": np.full((N_H36M, 3), np.nan),
            }
            truth = rig.ground_truth.get(frame.stamps[index])
            if truth is not None and rig.reference is not None:
                truth_camera = rig.reference[index].to_camera_frame(truth[0])
                sample["truth_camera"] = truth_camera
                sample["truth_targets"] = targets_from_joints(
                    truth_camera, rig.reference[index], built.crop
                )
            samples[(index, frame.stamps[index])] = sample
    order = sorted(samples, key=lambda key: (key[1], key[0]))
    position = {key: number for number, key in enumerate(order)}
    if not order:
        raise ValueError(f"{bag}: no frame gave a label; nothing to train on")
    for index, stamp, pixels in tqdm(
        _images_by_stamp(bag, rig, set(samples)), total=len(order), desc="cropping", unit="crop"
    ):
        key = (index, stamp)
        sample = samples[key]
        crop = Crop(sample["crop_corner"], sample["crop_side"], size)
        cv2.imwrite(
            str(out / "images" / f"{position[key]:06d}.jpg"),
            crop_image(pixels, crop),
            [cv2.IMWRITE_JPEG_QUALITY, 95],
        )
    arrays = {name: np.stack([samples[key][name] for key in order]) for name in samples[order[0]]}
    temporary = out / ".labels.npz.partial"
    with open(temporary, "wb") as stream:
        np.savez(stream, allow_pickle=False, **arrays)  # numbers only; np.load refuses pickles
    os.replace(temporary, out / "labels.npz")
    meta = {
        "bag": str(bag),
        "cameras": rig.names,
        "detector": backend,
        "size": size,
        "crops": len(order),
        "frames": len(frames),
        "frames_rejected": rejected,
        "samples_skipped": skipped,
        "reprojection_px": [round(float(v), 3) for v in result.reprojection_error_px],
        "scale": result.scale,
        "has_ground_truth": bool(rig.ground_truth),
        "normalisation": "x, y: crop pixel / size - 0.5; z: (Z - Z_root) / (crop_side * Z_root"
        " / f); see epipose_core.training.targets",
    }
    if rig.reference is not None:
        meta["against_reference"] = rotation_report(cameras, rig.reference)
    (out / "meta.json").write_text(strict_json.dumps(meta, indent=2))
    return meta
