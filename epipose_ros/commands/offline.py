"""Reading a recorded rig out of a bag, and ``epipose calibrate BAG``: the offline equivalent of
the detector and calibration nodes, without DDS.

A bag's cameras are the namespaces of its ``<cam>/camera_info`` topics, in the bag's channel
order; that order is the cameras' order everywhere (camera 0 defines the extrinsics' frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from epipose_core.cameras.camera import Camera
from epipose_core.detectors.backends import DetectorSettings, backend_named, make_detector
from epipose_core.people.one_person import (
    CorrespondenceBuffer,
    LabelingOptions,
    calibrate_from_buffer,
    single_person_frame,
)
from epipose_core.people.session import RigSession
from epipose_core.people.sync import synchronise_recording

from .. import conversions
from ..bag import BagReader
from .make_bags import GROUND_TRUTH_TOPIC, REFERENCE_TF_TOPIC, REFERENCE_TOPIC

__all__ = [
    "BagRig",
    "SyncedFrame",
    "calibrate_bag",
    "calibrate_frames",
    "read_rig",
    "synchronised_frames",
]


@dataclass
class BagRig:
    """What a bag says about its cameras.

    Attributes:
        cameras: intrinsics per camera (pose unknown), bag order.
        image_topics: the image topic of each camera (raw or compressed).
        compressed: whether the images are CompressedImage.
        reference: the reference calibration (world-to-camera poses) when the bag has one.
        ground_truth: {stamp_ns: (P, 17, 3)} world joints when the bag has them.
        frames: image messages of camera 0.
    """

    cameras: list[Camera]
    image_topics: list[str]
    compressed: bool
    reference: list[Camera] | None = None
    ground_truth: dict[int, np.ndarray] = field(default_factory=dict)
    frames: int = 0

    @property
    def names(self) -> list[str]:
        """The camera names, bag order."""
        return [camera.name for camera in self.cameras]


def read_rig(path: str | Path) -> BagRig:
    """Cameras, image topics, reference calibration and ground truth of a bag."""
    reader = BagReader(path)
    topics = {topic.name: topic for topic in reader.topics()}
    names = [name[1 : -len("/camera_info")] for name in topics if name.endswith("/camera_info")]
    if len(names) < 2:
        raise ValueError(
            f"{path}: a rig needs <cam>/camera_info topics for 2 or more cameras, found {names}; "
            f"topics are {sorted(topics)}"
        )
    image_topics, compressed = [], []
    for name in names:
        for suffix, is_compressed in (("/image_raw/compressed", True), ("/image_raw", False)):
            if f"/{name}{suffix}" in topics:
                image_topics.append(f"/{name}{suffix}")
                compressed.append(is_compressed)
                break
        else:
            raise ValueError(f"{path}: camera '{name}' has no /{name}/image_raw[/compressed]")
    if len(set(compressed)) > 1:
        raise ValueError(f"{path}: mixes raw and compressed images; use one transport")
    wanted = [f"/{name}/camera_info" for name in names]
    extras = [
        topic
        for topic in (REFERENCE_TOPIC, REFERENCE_TF_TOPIC, GROUND_TRUTH_TOPIC)
        if topic in topics
    ]
    infos: dict[str, Any] = {}  # CameraInfo messages
    reference: list[tuple[np.ndarray, np.ndarray]] | None = None
    named: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
    truth: dict[int, np.ndarray] = {}
    for message in reader.messages(topics=wanted + extras, strict=False):
        if message.topic == REFERENCE_TOPIC:
            reference = conversions.pose_array_to_extrinsics(message.message)
        elif message.topic == REFERENCE_TF_TOPIC:
            named = conversions.tf_to_extrinsics(message.message)
        elif message.topic == GROUND_TRUTH_TOPIC:
            stamp = conversions.stamp_to_ns(message.message.header.stamp)
            truth[stamp] = conversions.cloud_to_pose3d(message.message)[0]
        else:
            infos.setdefault(message.topic[1 : -len("/camera_info")], message.message)
    missing = [name for name in names if name not in infos]
    if missing:
        raise ValueError(f"{path}: no camera_info message for {missing}")
    cameras = [conversions.camera_info_to_camera(infos[name], name) for name in names]
    reference_cameras = None
    if named is not None:  # by name: each camera by its optical frame
        frames = [conversions.camera_frame(name, infos[name]) for name in names]
        lacking = [frame for frame in frames if frame not in named]
        if lacking:
            raise ValueError(f"{path}: {REFERENCE_TF_TOPIC} has no frame {lacking}")
        reference = [named[frame] for frame in frames]
    if reference is not None and len(reference) == len(cameras):
        reference_cameras = [
            camera.with_pose(R, t) for camera, (R, t) in zip(cameras, reference, strict=True)
        ]
    return BagRig(
        cameras,
        image_topics,
        compressed[0],
        reference_cameras,
        truth,
        topics[image_topics[0]].message_count,
    )


def _detections(path, rig: BagRig, backend: str, noise_px: float, **detector_options):
    """{stamp_ns: {camera index: (points (P, K, 2), confidence (P, K), track ids (P,))}} of
    every image."""
    detectors = []
    for index in range(len(rig.cameras)):
        true_camera = rig.reference[index] if rig.reference else None
        settings = DetectorSettings(true_camera, noise_px, index, **detector_options)
        detectors.append(make_detector(backend, settings))
    index_of = {topic: index for index, topic in enumerate(rig.image_topics)}
    detections: dict[int, dict[int, tuple]] = {}
    reader = BagReader(path)
    total = sum(t.message_count for t in reader.topics() if t.name in index_of)
    for message in tqdm(
        reader.messages(topics=list(index_of), strict=False),
        total=total,
        desc="detecting",
        unit="image",
    ):
        index = index_of[message.topic]
        stamp = conversions.stamp_to_ns(message.message.header.stamp)
        pixels = conversions.image_message_to_array(message.message)
        found = detectors[index].detect(pixels, stamp, rig.ground_truth.get(stamp))
        detections.setdefault(stamp, {})[index] = (found.points, found.confidence, found.ids)
    for detector in detectors:
        detector.close()
    if reader.damage is not None:
        print(f"warning: {reader.damage}")
    return detections


@dataclass(frozen=True)
class SyncedFrame:
    """One person seen at one instant: (C, K, 2) pixels (NaN for absent cameras), (C, K)
    confidences, and {camera index: image stamp}."""

    points2d: np.ndarray
    confidence: np.ndarray
    stamps: dict[int, int]


def synchronised_frames(
    path: str | Path,
    rig: BagRig,
    backend: str,
    noise_px: float = 1.0,
    slop_ms: float = 15.0,
    min_cameras: int = 2,
    **detector_options,
) -> list[SyncedFrame]:
    """Detect every image of a bag and synchronise the detections into single-person frames."""
    if backend_named(backend).needs_truth and (rig.reference is None or not rig.ground_truth):
        raise ValueError(f"{path} has no ground truth for the {backend} detector: use mediapipe")
    detections = _detections(path, rig, backend, noise_px, **detector_options)
    recording: dict[str, dict[int, object]] = {name: {} for name in rig.names}
    for stamp, views in detections.items():
        for index, (points, confidence, _) in views.items():
            recording[rig.names[index]][stamp] = (points, confidence)
    sets = synchronise_recording(recording, int(slop_ms * 1e6), min_sources=min_cameras)
    frames = []
    for synced in sets:
        views = {rig.names.index(name): item for name, (_, item) in synced.members.items()}
        frame = single_person_frame(len(rig.cameras), views)
        if frame is not None:
            stamps = {rig.names.index(name): stamp for name, (stamp, _) in synced.members.items()}
            frames.append(SyncedFrame(frame[0], frame[1], stamps))
    return frames


def calibrate_frames(frames: list[SyncedFrame], rig: BagRig, options: LabelingOptions):
    """Self-calibrate the rig's cameras (intrinsics as given) from synchronised frames."""
    buffer = CorrespondenceBuffer(len(rig.cameras), options)
    for frame in frames:
        buffer.add(frame.points2d, frame.confidence)
    if len(buffer) < 2:
        raise ValueError(f"only {len(buffer)} usable frames with one person in them")
    return calibrate_from_buffer(buffer, rig.cameras, options)


def calibrate_bag(
    path: str | Path,
    backend: str = "mediapipe",
    options: LabelingOptions | None = None,
    noise_px: float = 1.0,
    slop_ms: float = 15.0,
    **detector_options,
):
    """Detect and self-calibrate a bag's cameras from every person in view, their clock
    offsets estimated as the calibration node does; returns (result, rig)."""
    rig = read_rig(path)
    options = options or LabelingOptions()
    if backend_named(backend).needs_truth and (rig.reference is None or not rig.ground_truth):
        raise ValueError(f"{path} has no ground truth for the {backend} detector: use mediapipe")
    detections = _detections(path, rig, backend, noise_px, **detector_options)
    # the calibration node's session, fed the whole bag: every frame kept for calibration
    sync = {"slop_ns": int(slop_ms * 1e6), "min_sources": options.min_cameras}
    session = RigSession(rig.names, options, sync, backlog=1,
                         history_frames=max(len(detections), 2))  # fmt: skip
    for stamp in sorted(detections):
        for index, (points, confidence, ids) in sorted(detections[stamp].items()):
            session.add_pose(rig.names[index], (stamp, points, confidence, ids, ""))
    try:
        return session.calibrate(rig.cameras).result, rig
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from error
