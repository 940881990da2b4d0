"""What ``epipose pipeline`` prints and writes: the run's summary and its comparisons with the
bag's reference calibration and ground truth."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from epipose_core import metrics, strict_json
from epipose_core.geometry import similarity_transform
from epipose_core.geometry.rotations import apply_similarity

from .offline import BagRig

__all__ = ["PipelineSummary", "label_errors", "monocular_errors"]

_SCALE_TEXT = {
    "height": "metric scale from the person's height",
    "unit_baseline": "unit baseline (no metric scale)",
    "bone_lengths": "metric scale from bone lengths",
    "baseline": "metric scale from the baseline",
}


@dataclass
class PipelineSummary:
    bag: str
    out: str
    detector: str
    cameras: list[str]
    frames: int
    seconds: float
    detector_stats: dict = field(default_factory=dict)
    calibration: dict = field(default_factory=dict)
    labels: dict = field(default_factory=dict)
    against_reference: dict | None = None
    against_ground_truth: dict | None = None
    training: dict | None = None
    monocular: dict | None = None

    def to_json(self) -> str:
        """The summary file's text: strict JSON, where a NaN (a diverged training's loss) is
        null and counted in ``nonfinite_count`` (:mod:`epipose_core.strict_json`)."""
        return strict_json.dumps(asdict(self), indent=2)

    def text(self) -> str:
        lines = [
            f"epipose pipeline: {self.bag} -> {self.out} in {self.seconds:.1f} s",
            f"  cameras: {', '.join(self.cameras)} ({self.frames} frames each), detector: "
            f"{self.detector}, {self.detector_stats.get('published', 0)} 2D poses, "
            f"{self.detector_stats.get('dropped', 0)} frames dropped",
            f"  calibration: {self._calibration_text()}",
            f"  labels: {self.labels.get('labels', 0)} of {self.labels.get('sets', 0)} "
            f"synchronised sets ({self.labels.get('label_messages', 0)} messages), "
            f"{self.labels.get('rejected', 0)} rejected by the reprojection gate, "
            f"{self.labels.get('partial_sets', 0)} sets without every camera, "
            f"{self.labels.get('bad_messages', 0)} bad messages",
        ]
        if self.against_reference:
            report = self.against_reference
            lines.append(
                f"  extrinsics vs the bag's reference: median {report['median_deg']:.2f} deg, "
                f"max {report['max_deg']:.2f} deg over {len(report['pairs'])} camera pairs"
            )
        if self.against_ground_truth:
            report = self.against_ground_truth
            lines.append(
                f"  labels vs ground truth ({report['frames']} frames): MPJPE "
                f"{report['mpjpe_mm']:.1f} mm (scale from person height), "
                f"{report['aligned_mm']:.1f} mm after one similarity"
            )
        if self.training:
            lines.append(f"  training: {self._training_text()}")
        if self.monocular:
            report = self.monocular
            lines.append(
                f"  monocular model on {report['camera']} "
                f"({'held out of training' if report['held_out'] else 'also trained on'}): "
                f"{report['skeletons']} skeletons"
                + (
                    f", vs ground truth MPJPE {report['mpjpe_mm']:.1f} mm (pelvis-centred, scale "
                    f"from person height), PMPJPE {report['pmpjpe_mm']:.1f} mm"
                    if "pmpjpe_mm" in report
                    else ""
                )
            )
        return "\n".join(lines)

    def _training_text(self) -> str:
        training = self.training or {}
        if training.get("error"):
            return f"none: {training['error']}"
        return (
            f"{training['steps']} steps of {training['batch_size']} on {training['samples']} "
            f"samples from {', '.join(training['cameras'])} in {training['seconds']:.1f} s, "
            f"last loss {training['loss']:.4f}, checkpoint {training['checkpoint']}"
        )

    def _calibration_text(self) -> str:
        quality = self.calibration
        if not quality:
            return "none (see the calibration node's log)"
        if "source" in quality:
            return f"known, from {quality['source']}"
        reprojection = quality["reprojection_px"]
        inliers = quality["inlier_fraction"]
        return (
            f"{quality['frames']} frames in {quality['seconds']:.1f} s, reprojection "
            f"{min(reprojection):.2f}-{max(reprojection):.2f} px, inliers "
            f"{100 * min(inliers):.0f}-{100 * max(inliers):.0f} % per camera, "
            f"{_SCALE_TEXT.get(quality['scale'], quality['scale'])}"
        )


def _truth_in_camera(rig: BagRig, camera_index: int, stamps: list[int]) -> np.ndarray:
    """(N, 17, 3) the first person's true joints in camera ``camera_index``'s frame."""
    camera = rig.reference[camera_index]
    return np.stack([camera.to_camera_frame(rig.ground_truth[stamp][0]) for stamp in stamps])


def label_errors(labels: dict[int, np.ndarray], rig: BagRig) -> dict | None:
    """Camera-0 labels {stamp: (17, 3)} against the ground truth seen from camera 0."""
    if not rig.ground_truth or rig.reference is None:
        return None
    stamps = [stamp for stamp in labels if stamp in rig.ground_truth]
    if not stamps:
        return None
    predicted = np.stack([labels[stamp] for stamp in stamps])
    truth = _truth_in_camera(rig, 0, stamps)
    valid = np.isfinite(predicted).all(-1)
    error = np.linalg.norm(predicted - truth, axis=-1)[valid]
    transform = similarity_transform(predicted[valid], truth[valid])
    aligned = apply_similarity(predicted[valid], *transform)
    return {
        "frames": len(stamps),
        "mpjpe_mm": float(np.mean(error) * 1000),
        "aligned_mm": float(np.mean(np.linalg.norm(aligned - truth[valid], axis=-1)) * 1000),
    }


def monocular_errors(
    skeletons: dict[int, np.ndarray], rig: BagRig, camera_index: int
) -> dict[str, float]:
    """Monocular skeletons {stamp: (17, 3)} of one camera against the ground truth.

    MPJPE is pelvis-centred (Human3.6M protocol 1) on the skeletons as published, whose scale
    comes from the person height; PMPJPE aligns each pose by its own similarity (protocol 2).
    """
    stamps = [stamp for stamp in skeletons if stamp in rig.ground_truth]
    if not stamps or rig.reference is None:
        return {}
    predicted = np.stack([skeletons[stamp] for stamp in stamps]) * 1000
    truth = _truth_in_camera(rig, camera_index, stamps) * 1000
    valid = np.isfinite(predicted).all(-1)
    return {
        "frames": len(stamps),
        "mpjpe_mm": metrics.mpjpe(predicted, truth, valid=valid, root_joint=0),
        "pmpjpe_mm": metrics.pmpjpe(predicted, truth, valid=valid),
    }
