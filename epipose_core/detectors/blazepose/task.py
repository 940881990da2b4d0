"""The BlazePose ``.task`` bundle of mediapipe's Tasks PoseLandmarker, built from the wheel.

mediapipe==0.10.14 ships the two BlazePose models (``pose_detection.tflite`` and
``pose_landmark_full.tflite``) for its legacy ``solutions.pose`` graph, without the TFLite
metadata the Tasks API reads and without the ``.task`` bundle it loads (those are a download).
The metadata is added here with mediapipe's own writer: the input normalisation of each model
(the detector expects pixels in [-1, 1], the landmark model in [0, 1]) and one entry per output
tensor. Building takes milliseconds, so it happens once per process, on first use, never at
import time.
"""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

__all__ = ["DETECTOR_OUTPUTS", "LANDMARK_OUTPUTS", "pose_landmarker_bundle"]

DETECTOR_OUTPUTS = 2  # box regressors and their scores
LANDMARK_OUTPUTS = 5  # landmarks, presence, segmentation, heatmap, world landmarks

# wheel path -> (bundle name, pixel mean, pixel std, output tensors)
_MODELS = {
    "modules/pose_detection/pose_detection.tflite": (
        "pose_detector.tflite",
        127.5,
        127.5,
        DETECTOR_OUTPUTS,
    ),
    "modules/pose_landmark/pose_landmark_full.tflite": (
        "pose_landmarks_detector.tflite",
        0.0,
        255.0,
        LANDMARK_OUTPUTS,
    ),
}


def _with_metadata(model: bytes, name: str, mean: float, std: float, outputs: int) -> bytes:
    """The TFLite ``model`` with the image input's normalisation and ``outputs`` outputs."""
    from mediapipe.tasks.python.metadata.metadata_writers import metadata_writer

    writer = metadata_writer.MetadataWriter.create(bytearray(model))
    writer.add_general_info(name, "")
    writer.add_image_input(norm_mean=[mean], norm_std=[std])
    for index in range(outputs):
        writer.add_feature_output(name=f"output_{index}")
    with_metadata, _ = writer.populate()
    return bytes(with_metadata)


@functools.cache
def pose_landmarker_bundle() -> bytes:
    """The ``.task`` bundle (a zip of both models) for ``BaseOptions(model_asset_buffer=...)``.

    RuntimeError naming the install when mediapipe==0.10.14 is missing or lacks a model.
    """
    try:
        import mediapipe
        from mediapipe.tasks.python.metadata.metadata_writers import model_asset_bundle_utils
    except ImportError as error:
        raise RuntimeError(
            "the mediapipe backend needs mediapipe==0.10.14: pip install -e '.[mediapipe]'"
        ) from error
    wheel = Path(mediapipe.__file__).parent
    models = {}
    for path, (name, mean, std, outputs) in _MODELS.items():
        if not (wheel / path).is_file():
            raise RuntimeError(
                f"{wheel / path} is missing: the mediapipe backend needs the models that "
                "mediapipe==0.10.14 ships"
            )
        models[name] = _with_metadata((wheel / path).read_bytes(), name, mean, std, outputs)
    # the bundle writer only writes files: a scratch folder, gone once the bytes are read
    with tempfile.TemporaryDirectory(prefix="epipose-blazepose-") as folder:
        bundle = Path(folder) / "pose_landmarker.task"
        model_asset_bundle_utils.create_model_asset_bundle(models, str(bundle))
        return bundle.read_bytes()
