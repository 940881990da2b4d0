"""Making bags: synthetic recordings (``epipose bag synth``) and real rigs' videos
(``epipose bag from-videos``).

Both write what a camera rig's drivers would publish, per camera ``<cam>/camera_info`` and
``<cam>/image_raw/compressed`` (JPEG) or ``<cam>/image_raw``, plus what only these sources know:
``epipose/reference_extrinsics`` (PoseArray in the world frame, ``poses[i]`` = camera i, latched)
from the synthetic rig or the calibration file, and for synthetic ones ``epipose/ground_truth``
(the true 3D joints in the world frame, one cloud per frame, the frame's stamp).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from epipose_core.calibration_io import load_calibration
from epipose_core.camera import Camera
from epipose_core.synthetic import Room, render_person_view, ring_of_cameras, walking_person

from . import conversions
from .bag import BagWriter
from .qos import LATCHED_QOS

__all__ = [
    "GROUND_TRUTH_TOPIC",
    "REFERENCE_TF_TOPIC",
    "REFERENCE_TOPIC",
    "SynthOptions",
    "bag_from_videos",
    "synthesize_bag",
]

GROUND_TRUTH_TOPIC = "/epipose/ground_truth"
REFERENCE_TOPIC = "/epipose/reference_extrinsics"
# The same reference rig by name: world -> each camera's optical frame (tf2_msgs/TFMessage).
REFERENCE_TF_TOPIC = "/epipose/reference_tf"
WORLD_FRAME = "world"
# A fixed start stamp keeps generated bags byte-for-byte reproducible.
START_NS = 1_700_000_000_000_000_000
logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SynthOptions:
    """What ``epipose bag synth`` renders.

    Attributes:
        cameras: number of cameras on a ring around the person.
        frames: frames per camera.
        fps: frame rate; stamps are START_NS + k / fps.
        width, height: image size in pixels; focal length scales with the width.
        compressed: JPEG CompressedImage (small bags) instead of raw bgr8 Image.
        jpeg_quality: 1-100.
        seed: motion, camera jitter and room textures.
    """

    cameras: int = 4
    frames: int = 150
    fps: float = 30.0
    width: int = 320
    height: int = 240
    compressed: bool = True
    jpeg_quality: int = 85
    seed: int = 0

    def __post_init__(self):
        if self.cameras < 2 or self.frames < 1 or self.fps <= 0:
            raise ValueError(
                f"need >= 2 cameras, >= 1 frame and fps > 0, got {self.cameras}, "
                f"{self.frames}, {self.fps}"
            )
        if self.width < 32 or self.height < 32:
            raise ValueError(f"images must be at least 32x32, got {self.width}x{self.height}")


def _write_rig(writer: BagWriter, cameras: Sequence[Camera], stamp_ns: int) -> None:
    message = conversions.extrinsics_to_pose_array(
        cameras, conversions.header(stamp_ns, WORLD_FRAME), relative_to_first=False
    )
    writer.write(REFERENCE_TOPIC, message, stamp_ns, qos=LATCHED_QOS)
    frames = [conversions.optical_frame(camera.name) for camera in cameras]
    named = conversions.extrinsics_to_tf(
        cameras, frames, WORLD_FRAME, stamp_ns, relative_to_first=False
    )
    writer.write(REFERENCE_TF_TOPIC, named, stamp_ns, qos=LATCHED_QOS)


def _write_frame(
    writer: BagWriter,
    camera: Camera,
    pixels: np.ndarray,
    stamp_ns: int,
    compressed: bool,
    quality: int,
) -> None:
    message_header = conversions.header(stamp_ns, conversions.optical_frame(camera.name))
    writer.write(
        f"/{camera.name}/camera_info",
        conversions.camera_to_camera_info(camera, message_header),
        stamp_ns,
    )
    if compressed:
        image = conversions.array_to_compressed(pixels, message_header, quality)
        writer.write(f"/{camera.name}/image_raw/compressed", image, stamp_ns)
    else:
        writer.write(
            f"/{camera.name}/image_raw",
            conversions.array_to_image(pixels, message_header),
            stamp_ns,
        )


def synthesize_bag(path: str | Path, options: SynthOptions = SynthOptions()) -> Path:
    """Render a synthetic recording into an MCAP bag; returns its path."""
    focal = 0.9 * options.width
    size = (options.width, options.height)
    names = [f"cam{index}" for index in range(options.cameras)]
    cameras = ring_of_cameras(
        options.cameras,
        jitter=0.15,
        seed=options.seed,
        image_size=size,
        focal_px=focal,
        names=names,
    )
    joints = walking_person(options.frames, fps=options.fps, seed=options.seed)
    room = Room(seed=options.seed)
    path = Path(path)
    with BagWriter(path) as writer:
        _write_rig(writer, cameras, START_NS)
        for frame in tqdm(range(options.frames), desc=f"rendering {path.name}", unit="frame"):
            stamp_ns = START_NS + round(frame * 1e9 / options.fps)
            truth = conversions.pose3d_to_cloud(
                joints[frame][None], None, conversions.header(stamp_ns, WORLD_FRAME)
            )
            writer.write(GROUND_TRUTH_TOPIC, truth, stamp_ns)
            for camera in cameras:
                pixels = render_person_view(camera, joints[frame], room)
                _write_frame(
                    writer, camera, pixels, stamp_ns, options.compressed, options.jpeg_quality
                )
    return path


def _camera_for_video(video: Path, index: int, calibration: list[Camera] | None, size):
    width, height = size
    name = video.stem
    if calibration is None:
        # No calibration: a guess a user can replace; self-calibration needs true intrinsics.
        focal = 1.2 * max(width, height)
        logger.warning("%s: no calibration given, camera_info guesses f = %.0f px", name, focal)
        intrinsics = [[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]]
        return Camera(intrinsics, width=width, height=height, name=name)
    by_name = {camera.name: camera for camera in calibration}
    if name in by_name:
        camera = by_name[name]
    elif len(calibration) > index:
        camera = calibration[index]
        logger.warning(
            "%s: not named in the calibration; using its camera %d ('%s')",
            name,
            index,
            camera.name,
        )
    else:
        raise ValueError(f"the calibration has {len(calibration)} cameras, none for {video}")
    if (camera.width, camera.height) not in ((width, height), (0, 0)):
        # Encoders crop a few rows or columns of padding (Pose2Sim's demo: 1088 -> 1080 wide);
        # the principal point stays where it was, so the intrinsics still hold.
        logger.warning(
            "%s: calibration says %dx%d, video is %dx%d; keeping the intrinsics",
            name,
            camera.width,
            camera.height,
            width,
            height,
        )
    return Camera(camera.K, camera.dist, camera.R, camera.t, width, height, name)


def _resized(camera: Camera, width: int, height: int) -> Camera:
    """The camera whose images are its own resized to ``width`` x ``height``.

    Pixel centres sit at integer coordinates (OpenCV), so a resize by s maps u to
    s (u + 0.5) - 0.5: focal lengths scale by s, the principal point by that map. Distortion
    acts on normalised coordinates and stays as it is.
    """
    scale_u, scale_v = width / camera.width, height / camera.height
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    intrinsics = [
        [scale_u * fx, scale_u * camera.K[0, 1], scale_u * (cx + 0.5) - 0.5],
        [0.0, scale_v * fy, scale_v * (cy + 0.5) - 0.5],
        [0.0, 0.0, 1.0],
    ]
    return Camera(intrinsics, camera.dist, camera.R, camera.t, width, height, camera.name)


def bag_from_videos(
    videos: Sequence[str | Path],
    path: str | Path,
    calibration: str | Path | None = None,
    fps: float | None = None,
    jpeg_quality: int = 90,
    max_frames: int | None = None,
    scale: float = 1.0,
) -> Path:
    """Synchronised videos of a real rig (frame k of every video is one instant) into a bag.

    Cameras are named after the videos' file stems, in the order given; the calibration's
    intrinsics go into camera_info and its extrinsics into ``epipose/reference_extrinsics``.
    ``scale`` < 1 writes smaller images (each side times ``scale``, rounded) with camera_info's
    intrinsics and size scaled to match; the distortion coefficients are unchanged.
    """
    if not 0 < scale <= 1:
        raise ValueError(f"scale must be in (0, 1], got {scale}")
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    videos = [Path(video) for video in videos]
    if len(videos) < 2:
        raise ValueError(f"a rig needs at least 2 videos, got {len(videos)}")
    if len({video.stem for video in videos}) != len(videos):
        raise ValueError(f"video file names must differ, they name the cameras: {videos}")
    captures = []
    for video in videos:
        capture = cv2.VideoCapture(str(video))
        if not video.is_file() or not capture.isOpened():
            raise ValueError(f"cannot open video {video}")
        captures.append(capture)
    rig = load_calibration(calibration) if calibration else None
    rates = [capture.get(cv2.CAP_PROP_FPS) for capture in captures]
    fps = fps or (rates[0] if rates[0] > 0 else 30.0)
    counts = [int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) for capture in captures]
    if len(set(counts)) > 1:
        logger.warning("videos have different frame counts %s; stopping at the shortest", counts)
    n_frames = min(counts) if max_frames is None else min(min(counts), max_frames)
    cameras = [
        _camera_for_video(
            video,
            index,
            rig,
            (int(c.get(cv2.CAP_PROP_FRAME_WIDTH)), int(c.get(cv2.CAP_PROP_FRAME_HEIGHT))),
        )
        for index, (video, c) in enumerate(zip(videos, captures, strict=True))
    ]
    if scale != 1:
        cameras = [
            _resized(
                camera, max(1, round(camera.width * scale)), max(1, round(camera.height * scale))
            )
            for camera in cameras
        ]
    path = Path(path)
    with BagWriter(path) as writer:
        if rig is not None:
            _write_rig(writer, cameras, START_NS)
        for frame in tqdm(range(n_frames), desc=f"writing {path.name}", unit="frame"):
            stamp_ns = START_NS + round(frame * 1e9 / fps)
            for camera, capture in zip(cameras, captures, strict=True):
                ok, pixels = capture.read()
                if not ok:
                    raise ValueError(f"{camera.name}: video ended early at frame {frame}")
                if pixels.shape[:2] != (camera.height, camera.width):
                    size = (camera.width, camera.height)
                    pixels = cv2.resize(pixels, size, interpolation=cv2.INTER_AREA)
                _write_frame(writer, camera, pixels, stamp_ns, True, jpeg_quality)
    for capture in captures:
        capture.release()
    return path
