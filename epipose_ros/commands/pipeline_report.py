"""What ``epipose pipeline`` prints and writes: the run's summary. Its figures against the
bag's ground truth or a reference calibration are ``epipose eval``'s, from
:func:`epipose_ros.commands.evaluate.evaluate_recording` on the run's OUT (``evaluation``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from epipose_core import strict_json

__all__ = ["PipelineSummary"]

_SCALE_TEXT = {
    "height": "metric scale from the person's height",
    "unit_baseline": "unit baseline (no metric scale)",
    "bone_lengths": "metric scale from bone lengths",
    "baseline": "metric scale from the baseline",
}


@dataclass
class PipelineSummary:
    """One ``epipose pipeline`` run, as printed (:meth:`text`) and written beside OUT as
    ``.summary.json`` (:meth:`to_json`).

    Attributes:
        bag: the input bag.
        out: the OUT.mcap written.
        detector: the 2D detector backend.
        cameras: the camera names, camera 0 first (the pipeline's order).
        frames: image messages of camera 0.
        seconds: the run's wall time.
        detector_stats: the detector's published, dropped_oldest and errors.
        calibration: the calibration's quality figures ({}: it did not calibrate).
        labels: the calibration node's set and label counts.
        training: what the trainer did ({'error': ...}: it did not), None when not learning.
        monocular: what the inference pass published, None without one.
        evaluation: ``epipose eval``'s numbers and text ({'error': ...}: it failed), None
            with nothing to score against.
        dds: where the run's nodes talked (a private domain on this host, by default).
    """

    bag: str
    out: str
    detector: str
    cameras: list[str]
    frames: int
    seconds: float
    detector_stats: dict = field(default_factory=dict)
    calibration: dict = field(default_factory=dict)
    labels: dict = field(default_factory=dict)
    training: dict | None = None
    monocular: dict | None = None
    evaluation: dict | None = None
    dds: str = ""

    @property
    def against_reference(self) -> dict | None:
        """The extrinsics vs the reference, as ``epipose eval`` scored them (None: not scored)."""
        return (self.evaluation or {}).get("extrinsics")

    def scored(self, pose_set: str, protocol: str = "h36m17") -> dict | None:
        """``epipose eval``'s numbers of ``pose_set`` ('labels', 'monocular', 'mean pose')."""
        numbers = ((self.evaluation or {}).get("sets") or {}).get(pose_set)
        return None if numbers is None else numbers["protocols"].get(protocol)

    def to_json(self) -> str:
        """The summary file's text: strict JSON, where a NaN (a diverged training's loss) is
        null and counted in ``nonfinite_count`` (:mod:`epipose_core.strict_json`)."""
        return strict_json.dumps(asdict(self), indent=2)

    def text(self) -> str:
        """The lines ``epipose pipeline`` prints: one per stage, then the evaluation's."""
        lines = [
            f"epipose pipeline: {self.bag} -> {self.out} in {self.seconds:.1f} s",
            f"  cameras: {', '.join(self.cameras)} ({self.frames} frames each), detector: "
            f"{self.detector}, {self.detector_stats.get('published', 0)} 2D poses, "
            f"{self.detector_stats.get('dropped_oldest', 0)} frames dropped, DDS: {self.dds}",
            f"  calibration: {self._calibration_text()}",
            f"  labels: {self.labels.get('labelled_sets', 0)} of {self.labels.get('sets', 0)} "
            f"synchronised sets, {self.labels.get('labels', 0)} people "
            f"({self.labels.get('label_messages', 0)} messages), "
            f"{self.labels.get('rejected', 0)} rejected by the reprojection gate, "
            f"{self.labels.get('partial_sets', 0)} sets without every camera, "
            f"{self.labels.get('bad_messages', 0)} bad messages",
        ]
        if self.training:
            lines.append(f"  training: {self._training_text()}")
        if self.monocular:
            report = self.monocular
            seen = {True: "held out of training", False: "also trained on", None: "given model"}
            lines.append(
                f"  monocular model on {report['camera']} ({seen[report['held_out']]}): "
                f"{report['skeletons']} skeletons, {report['skipped']} images skipped"
            )
        if self.evaluation and "error" in self.evaluation:
            lines.append(f"  evaluation: none: {self.evaluation['error']}")
        elif self.evaluation:
            lines.append(self.evaluation["text"])
        return "\n".join(lines)

    def _training_text(self) -> str:
        training = self.training or {}
        if training.get("error"):
            return f"none: {training['error']}"
        if training.get("given"):
            return f"none: the given model {training['checkpoint']} (--model-checkpoint)"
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
        focal = ""
        if "focal_lengths_px" in quality:  # found from the people
            found = ", ".join(
                f"{value:.0f} +- {std:.0f}"
                for value, std in zip(quality["focal_lengths_px"], quality["focal_std_px"])
            )
            focal = f", focal lengths {found} px"
        return (
            f"{quality['frames']} frames in {quality['seconds']:.1f} s, reprojection "
            f"{min(reprojection):.2f}-{max(reprojection):.2f} px, inliers "
            f"{100 * min(inliers):.0f}-{100 * max(inliers):.0f} % per camera, "
            f"{_SCALE_TEXT.get(quality['scale'], quality['scale'])}{focal}"
        )
