"""Making bags: synthetic recordings (``epipose bag synth``) and real rigs' videos
(``epipose bag from-videos``).

Both write what a camera rig's drivers would publish, per camera ``<cam>/camera_info`` and
``<cam>/image_raw/compressed`` (JPEG) or ``<cam>/image_raw``, plus what only these sources know:
``epipose/reference_extrinsics`` (PoseArray in the world frame, ``poses[i]`` = camera i, latched)
from the synthetic rig or the calibration file, and for synthetic ones ``epipose/ground_truth``
(the true 3D joints in the world frame: a pose3d cloud with one row per person, the person's
index as its ``id``, at every stamp a camera's image carries, holding the 3D at that image's
true capture time).

Synthetic cameras may have clocks that disagree (``SynthOptions.time_offsets_ms``): all of them
capture at the true instants START_NS + k / fps, and camera c stamps its images and camera_info
with true time + offset_c. Such a bag also records the true offsets on
``epipose/reference_time_offsets`` (sensor_msgs/TimeReference, latched, one message per camera:
``source`` is the camera's name, ``header.frame_id`` its optical frame, ``header.stamp`` its
stamp of the first frame and ``time_ref`` that frame's true capture time, so offset_c =
header.stamp - time_ref); :func:`reference_time_offsets` reads them back. Messages are written
in stamp (log time) order.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from rclpy.qos import QoSProfile
from sensor_msgs.msg import TimeReference
from tqdm import tqdm

from epipose_core.cameras.calibration_files import load_calibration
from epipose_core.cameras.camera import Camera
from epipose_core.synthetic import Room, render_people_view, ring_of_cameras, walking_people

from .. import conversions
from ..bag import BagReader, BagWriter
from ..topic_qos import LATCHED_QOS

__all__ = [
    "GROUND_TRUTH_TOPIC",
    "REFERENCE_TF_TOPIC",
    "REFERENCE_TOPIC",
    "SynthOptions",
    "TIME_OFFSETS_TOPIC",
    "bag_from_videos",
    "reference_time_offsets",
    "synthesize_bag",
]

GROUND_TRUTH_TOPIC = "/epipose/ground_truth"
REFERENCE_TOPIC = "/epipose/reference_extrinsics"
# The same reference rig by name: world -> each camera's optical frame (tf2_msgs/TFMessage).
REFERENCE_TF_TOPIC = "/epipose/reference_tf"
# Each synthetic camera's true clock offset (sensor_msgs/TimeReference per camera, latched).
TIME_OFFSETS_TOPIC = "/epipose/reference_time_offsets"
WORLD_FRAME = "world"
# A fixed start stamp keeps generated bags byte-for-byte reproducible.
START_NS = 1_700_000_000_000_000_000
logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SynthOptions:
    """What ``epipose bag synth`` renders.

    Attributes:
        cameras: number of cameras on a ring around the people.
        frames: frames per camera.
        fps: frame rate; camera c stamps frame k START_NS + k / fps + its time offset.
        width, height: image size in pixels; focal length scales with the width.
        compressed: JPEG CompressedImage (small bags) instead of raw bgr8 Image.
        jpeg_quality: 1-100.
        seed: motion, camera jitter and room textures.
        people: people walking crossing paths; one walks the single-person loop of old.
        time_offsets_ms: each camera's clock offset in milliseconds (camera c stamps true
            time + offset_c); None: all 0, and no ``epipose/reference_time_offsets``.
    """

    cameras: int = 4
    frames: int = 150
    fps: float = 30.0
    width: int = 320
    height: int = 240
    compressed: bool = True
    jpeg_quality: int = 85
    seed: int = 0
    people: int = 1
    time_offsets_ms: tuple[float, ...] | None = None

    def __post_init__(self):
        if self.cameras < 2 or self.frames < 1 or self.fps <= 0:
            raise ValueError(
                f"need >= 2 cameras, >= 1 frame and fps > 0, got {self.cameras}, "
                f"{self.frames}, {self.fps}"
            )
        if self.width < 32 or self.height < 32:
            raise ValueError(f"images must be at least 32x32, got {self.width}x{self.height}")
        if self.people < 1:
            raise ValueError(f"need at least 1 person, got {self.people}")
        if self.time_offsets_ms is not None:
            offsets = tuple(float(offset) for offset in self.time_offsets_ms)
            if len(offsets) != self.cameras:
                raise ValueError(
                    f"time offsets need one value per camera: got {len(offsets)} for "
                    f"{self.cameras} cameras"
                )
            if not np.isfinite(offsets).all():
                raise ValueError(f"time offsets must be finite milliseconds, got {offsets}")
            object.__setattr__(self, "time_offsets_ms", offsets)
            _check_stamps(self)


def _true_stamps(options: SynthOptions) -> list[int]:
    """The F true capture instants, ns: START_NS + k / fps."""
    return [START_NS + round(frame * 1e9 / options.fps) for frame in range(options.frames)]


def _offsets_ms(options: SynthOptions) -> tuple[float, ...]:
    """Each camera's clock offset, ms (all 0 when the options give none)."""
    return options.time_offsets_ms or (0.0,) * options.cameras


def _camera_stamps(options: SynthOptions) -> list[list[int]]:
    """(C, F) the stamps camera c puts on frame k, ns: true time + offset_c."""
    true = _true_stamps(options)
    return [[stamp + round(offset * 1e6) for stamp in true] for offset in _offsets_ms(options)]


def _check_stamps(options: SynthOptions) -> None:
    """Refuse offsets under which two frames would share a stamp (whose truth would that be?),
    or that would stamp before the epoch."""
    frame_at: dict[int, tuple[int, int]] = {}
    for camera, stamps in enumerate(_camera_stamps(options)):
        if stamps[0] < 0:
            raise ValueError(f"camera {camera}'s time offset stamps before 1970: {stamps[0]} ns")
        for frame, stamp in enumerate(stamps):
            other = frame_at.setdefault(stamp, (camera, frame))
            if other[1] != frame:
                raise ValueError(
                    f"time offsets {list(_offsets_ms(options))} ms put camera {other[0]}'s "
                    f"frame {other[1]} and camera {camera}'s frame {frame} on one stamp; "
                    f"offsets that differ by a whole number of frame periods "
                    f"({1e3 / options.fps:g} ms) make the ground truth ambiguous"
                )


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


def _camera_topics(camera_name: str, compressed: bool) -> tuple[str, str]:
    """A camera's camera_info and image topics."""
    image = "image_raw/compressed" if compressed else "image_raw"
    return f"/{camera_name}/camera_info", f"/{camera_name}/{image}"


def _write_frame(
    writer: BagWriter,
    camera: Camera,
    pixels: np.ndarray,
    stamp_ns: int,
    compressed: bool,
    quality: int,
) -> None:
    message_header = conversions.header(stamp_ns, conversions.optical_frame(camera.name))
    info_topic, image_topic = _camera_topics(camera.name, compressed)
    writer.write(info_topic, conversions.camera_to_camera_info(camera, message_header), stamp_ns)
    if compressed:
        image = conversions.array_to_compressed(pixels, message_header, quality)
    else:
        image = conversions.array_to_image(pixels, message_header)
    writer.write(image_topic, image, stamp_ns)


def _write_time_offsets(
    writer: BagWriter, cameras: Sequence[Camera], stamps: list[list[int]], log_time_ns: int
) -> None:
    """One TimeReference per camera: its stamp of frame 0 against frame 0's true time."""
    qos = QoSProfile(
        depth=len(cameras),  # latched for all cameras, not only the last one written
        reliability=LATCHED_QOS.reliability,
        durability=LATCHED_QOS.durability,
    )
    for camera, camera_stamps in zip(cameras, stamps, strict=True):
        message = TimeReference(
            header=conversions.header(camera_stamps[0], conversions.optical_frame(camera.name)),
            time_ref=conversions.ns_to_stamp(START_NS),  # frame 0's true capture time
            source=camera.name,
        )
        writer.write(TIME_OFFSETS_TOPIC, message, log_time_ns, qos=qos)


def _add_topics(writer: BagWriter, cameras: Sequence[Camera], compressed: bool) -> None:
    """The truth's and the cameras' topics in camera order, as with equal clocks: readers take
    the cameras in the bag's topic order, not that of the earliest stamp."""
    writer.add_topic(GROUND_TRUTH_TOPIC, "sensor_msgs/msg/PointCloud2")
    image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    for camera in cameras:
        info_topic, image_topic = _camera_topics(camera.name, compressed)
        writer.add_topic(info_topic, "sensor_msgs/msg/CameraInfo")
        writer.add_topic(image_topic, image_type)


def reference_time_offsets(path: str | Path) -> dict[str, float]:
    """The true clock offset of each camera of a synthetic bag, in seconds (a camera's stamp
    minus the true capture time), by camera name; empty when the bag records none (a bag
    synthesized without ``time_offsets_ms``, whose offsets are all 0, or a real rig's)."""
    offsets = {}
    for item in BagReader(path).messages(topics=[TIME_OFFSETS_TOPIC]):
        message = item.message
        offset_ns = conversions.stamp_to_ns(message.header.stamp) - conversions.stamp_to_ns(
            message.time_ref
        )
        offsets[message.source] = offset_ns / 1e9
    return offsets


def _writing_order(stamps: list[list[int]]) -> list[tuple[int, int, int]]:
    """(stamp, camera, frame) of every message to write, camera -1 for the ground truth.

    Stamp order, as log time must not decrease; at one stamp the truth comes first, then the
    cameras in order: with equal clocks, frame by frame as a rig publishes. One truth per
    distinct stamp (cameras with equal offsets share it).
    """
    truth_at = {stamp: frame for row in stamps for frame, stamp in enumerate(row)}
    images = [(stamp, c, frame) for c, row in enumerate(stamps) for frame, stamp in enumerate(row)]
    return sorted([(stamp, -1, frame) for stamp, frame in truth_at.items()] + images)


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
    people = walking_people(options.people, options.frames, fps=options.fps, seed=options.seed)
    ids = np.arange(options.people)
    room = Room(seed=options.seed)
    stamps = _camera_stamps(options)
    steps = _writing_order(stamps)
    first_ns = min(START_NS, steps[0][0])
    path = Path(path)
    with (
        BagWriter(path) as writer,
        tqdm(
            total=options.cameras * options.frames, desc=f"rendering {path.name}", unit="image"
        ) as progress,
    ):
        _write_rig(writer, cameras, first_ns)
        if options.time_offsets_ms is not None:
            _write_time_offsets(writer, cameras, stamps, first_ns)
            _add_topics(writer, cameras, options.compressed)
        for stamp_ns, camera_index, frame in steps:
            if camera_index < 0:
                truth = conversions.pose3d_to_cloud(
                    people[:, frame], None, conversions.header(stamp_ns, WORLD_FRAME), ids=ids
                )
                writer.write(GROUND_TRUTH_TOPIC, truth, stamp_ns)
                continue
            camera = cameras[camera_index]
            pixels = render_people_view(camera, people[:, frame], room)
            _write_frame(
                writer, camera, pixels, stamp_ns, options.compressed, options.jpeg_quality
            )
            progress.update()
    return path


def _camera_for_video(video: Path, index: int, calibration: list[Camera] | None, size):
    width, height = size
    name = video.stem
    if calibration is None:
        # No calibration: a guess a user can replace; self-calibration needs true intrinsics.
        focal = 1.2 * max(width, height)
        logger.warning("%s: no calibration given, camera_info guesses f = %.0f px", name, focal)
        intrinsics = np.array(
            [[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]], dtype=float
        )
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
    intrinsics = np.array(
        [
            [scale_u * fx, scale_u * camera.K[0, 1], scale_u * (cx + 0.5) - 0.5],
            [0.0, scale_v * fy, scale_v * (cy + 0.5) - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )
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
