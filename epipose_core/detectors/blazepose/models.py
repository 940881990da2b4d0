"""The two BlazePose models inside the mediapipe==0.10.14 wheel, run with LiteRT.

``pose_detection.tflite`` (the person detector) and ``pose_landmark_full.tflite`` (33 landmarks
and 6 auxiliary points of one person in a region) are found inside the installed wheel without
importing mediapipe, and run through ``ai_edge_litert``'s interpreter, one thread each by
default so that one camera's detector takes one core.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from .native_stderr import native_info_to_debug

__all__ = [
    "LandmarkOutput",
    "TfliteModel",
    "landmark_model",
    "person_detector",
    "refined_by_heatmap",
    "wheel_model",
]

_WHEEL = "mediapipe==0.10.14"
_DETECTOR = "modules/pose_detection/pose_detection.tflite"
_LANDMARKS = "modules/pose_landmark/pose_landmark_full.tflite"


def wheel_model(relative: str) -> Path:
    """The model file ``relative`` inside the installed mediapipe package; RuntimeError naming
    the install when it is missing."""
    spec = importlib.util.find_spec("mediapipe")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError(
            f"the BlazePose models ship in the {_WHEEL} wheel: pip install -e '.[mediapipe]'"
        )
    path = Path(next(iter(spec.submodule_search_locations))) / relative
    if not path.is_file():
        raise RuntimeError(f"{path} is missing: reinstall {_WHEEL}")
    return path


class TfliteModel:
    """One TFLite model with one image input: ``run`` takes (H, W, 3) float32 and returns its
    outputs by name, in the interpreter's output order."""

    def __init__(self, path: Path, threads: int = 1):
        try:
            from ai_edge_litert.interpreter import Interpreter
        except ImportError as error:
            raise RuntimeError(
                "the multi-person BlazePose detector runs on ai-edge-litert: "
                "pip install -e '.[mediapipe]'"
            ) from error
        with native_info_to_debug():  # LiteRT's "Created ... XNNPACK delegate" INFO line
            self._interpreter = Interpreter(model_path=str(path), num_threads=threads)
            self._interpreter.allocate_tensors()
        (self._input,) = self._interpreter.get_input_details()
        self.input_size = int(self._input["shape"][1])
        self._outputs = {d["name"]: d["index"] for d in self._interpreter.get_output_details()}

    def run(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """The outputs (batch axis removed) for one (S, S, 3) float32 image, S = ``input_size``."""
        expected = (self.input_size, self.input_size, 3)
        if image.shape != expected:
            raise ValueError(f"the model takes {expected} float32, got {image.shape}")
        self._interpreter.set_tensor(self._input["index"], image[None].astype(np.float32))
        self._interpreter.invoke()
        return {name: self._interpreter.get_tensor(i)[0] for name, i in self._outputs.items()}


def person_detector(threads: int = 1) -> TfliteModel:
    """The SSD person detector: 224 x 224 RGB in [-1, 1] -> 'Identity' (2254, 12) regressors,
    'Identity_1' (2254, 1) score logits."""
    return TfliteModel(wheel_model(_DETECTOR), threads)


def landmark_model(threads: int = 1) -> TfliteModel:
    """The full landmark model: 256 x 256 RGB in [0, 1] -> 'Identity' (195,) = 39 points of
    (x, y, z, visibility, presence) in input pixels and logits, 'Identity_1' (1,) the
    person's presence logit (and a segmentation, a heatmap and world landmarks, unused)."""
    return TfliteModel(wheel_model(_LANDMARKS), threads)


class LandmarkOutput:
    """The landmark model's answer for one region: (39, 2) points in crop pixels, (39,)
    visibility and presence probabilities, and the person's presence probability."""

    def __init__(self, outputs: dict[str, np.ndarray], input_size: int = 256):
        raw = outputs["Identity"].reshape(39, 5)
        self.points = refined_by_heatmap(raw[:, :2].astype(float), outputs["Identity_3"],
                                         input_size)  # fmt: skip
        self.visibility = _sigmoid(raw[:, 3])
        self.presence = _sigmoid(raw[:, 4])
        self.person = float(_sigmoid(outputs["Identity_1"].reshape(-1)[0]))


def refined_by_heatmap(
    points: np.ndarray,
    heatmap: np.ndarray,
    input_size: int,
    kernel: int = 7,
    min_confidence: float = 0.5,
) -> np.ndarray:
    """(J, 2) landmarks in input pixels moved to the confidence-weighted mean of their
    heatmap's (kernel x kernel) cells about them, where the heatmap is confident there
    (MediaPipe's RefineLandmarksFromHeatmap step: the regressed landmarks alone are coarser).

    Args:
        points: (J, 2) regressed landmarks in input pixels.
        heatmap: (H, W, J) logits.
        input_size: the landmark model's input side in pixels.
        kernel: the side of the neighbourhood, in heatmap cells.
        min_confidence: a landmark moves only where its neighbourhood's highest confidence
            (after the sigmoid) reaches this.
    """
    height, width, n_joints = heatmap.shape
    refined = points.copy()
    half = (kernel - 1) // 2
    cells = (points / input_size * [width, height]).astype(int)  # (J, 2) column, row
    for joint in range(min(n_joints, len(points))):
        column, row = cells[joint]
        if not (0 <= column < width and 0 <= row < height):
            continue
        rows = slice(max(0, row - half), min(height, row + half + 1))
        columns = slice(max(0, column - half), min(width, column + half + 1))
        confidence = _sigmoid(heatmap[rows, columns, joint])
        if confidence.max() < min_confidence:
            continue
        grid_rows, grid_columns = np.mgrid[rows, columns]
        total = confidence.sum()
        refined[joint] = [
            (grid_columns * confidence).sum() / total / width * input_size,
            (grid_rows * confidence).sum() / total / height * input_size,
        ]
    return refined


def _sigmoid(logits: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(np.asarray(logits, float), -80, 80)))
