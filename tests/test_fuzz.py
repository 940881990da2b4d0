"""Malformed input over DDS to the four running nodes, each message followed by a valid probe.

The detector (ground_truth backend, compressed images), the calibration node (known extrinsics,
so that every synchronised set is labelled at once), the trainer (raw images, collecting only)
and the inference node (a small keypoint lifter: pose2d and camera_info) run in one process
over real DDS, on camera names of their own so that no output of one feeds another. For every
topic each node subscribes to, malformed messages go in one at a time: broken cloud layouts
(fields past point_step, float64 fields in a 12-byte point, short and long data, zero and huge
sizes), NaN and Inf values, keypoint counts that change, stamps far in the future or past and
nanosec >= 1e9, wrong encodings and image layouts, random and broken JPEG and PNG bytes, a PNG
header that declares 12000 x 12000, CameraInfo with zero or NaN K, odd distortion lengths and
k1 = 1e6, broken extrinsics. After each one a valid message goes to the same node, and its
output must come: the node survived and still works. At the end every node's /diagnostics must
count each case under its cause (``rejected_<cause>``), no unexpected error, and /rosout must
hold a warning for every cause but far fewer than the messages (one per cause, then at most
every 10 s).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseArray  # noqa: E402
from rcl_interfaces.msg import Log  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from ros_fixtures import RosHarness, wait_for  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField  # noqa: E402

from epipose_core.cameras.calibration_files import save_calibration  # noqa: E402
from epipose_core.models import KeypointLifter, LifterConfig, save_checkpoint  # noqa: E402
from epipose_core.synthetic import (  # noqa: E402
    make_scene,
    render_person_view,
    ring_of_cameras,
    walking_person,
)
from epipose_ros import conversions  # noqa: E402
from epipose_ros.nodes.calibration import CalibrationNode  # noqa: E402
from epipose_ros.nodes.detector import DetectorNode  # noqa: E402
from epipose_ros.nodes.inference import InferenceNode  # noqa: E402
from epipose_ros.nodes.trainer import TrainerNode  # noqa: E402
from epipose_ros.topic_qos import LATCHED_QOS, RESULT_QOS  # noqa: E402

STAMP0 = 1_800_000_000_000_000_000
PERIOD = 33_333_333
DAY = 86_400 * 10**9
CALIBRATION = ["cal0", "cal1", "cal2"]
STATUS = {
    "detector": "epipose/detector",
    "calibration": "epipose/calibration",
    "trainer": "epipose/trainer",
    "inference": "epipose/inference/inf0",
}
PROBE_TIMEOUT_S = 30.0


@dataclasses.dataclass(frozen=True)
class Case:
    """One malformed message: the node it goes to, what it is, the cause it must be counted
    under (None: odd but valid, processed without a rejection), and how it is sent."""

    node: str
    what: str
    cause: str | None
    send: Callable[[Rig, int], None]


# ---------------------------------------------------------------- message builders


def _pose2d(points: np.ndarray, stamp: int, frame: str) -> PointCloud2:
    return conversions.pose2d_to_cloud(
        points[None], np.ones(points.shape[:1])[None], conversions.header(stamp, frame)
    )


def _values(message: PointCloud2, values: np.ndarray) -> PointCloud2:
    """The cloud with its float32 values replaced (same layout)."""
    message.data = np.ascontiguousarray(values, "<f4").tobytes()
    return message


def _set(**changes) -> Callable[[PointCloud2], PointCloud2]:
    def change(message: PointCloud2) -> PointCloud2:
        for name, value in changes.items():
            setattr(message, name, value)
        return message

    return change


def _fields(change: Callable[[list[PointField]], None]) -> Callable[[PointCloud2], PointCloud2]:
    def apply(message: PointCloud2) -> PointCloud2:
        fields = list(message.fields)
        change(fields)
        message.fields = fields
        return message

    return apply


def _field(index: int, **changes) -> Callable[[list[PointField]], None]:
    def change(fields: list[PointField]) -> None:
        for name, value in changes.items():
            setattr(fields[index], name, value)

    return change


def _all_float64(fields: list[PointField]) -> None:
    for field in fields:
        field.datatype = PointField.FLOAT64


def _data(transform: Callable[[bytes], bytes]) -> Callable[[PointCloud2], PointCloud2]:
    def change(message: PointCloud2) -> PointCloud2:
        message.data = transform(bytes(message.data))
        return message

    return change


def _nanosec(message):
    message.header.stamp.nanosec = 1_500_000_000
    return message


# Broken layouts of any pose cloud (pose2d, label, ground truth): (what, cause, change).
CLOUD_LAYOUTS = [
    ("a field missing", "cloud_fields", _fields(lambda fields: fields.pop(0))),
    ("an unknown datatype", "cloud_fields", _fields(_field(0, datatype=42))),
    ("a field with count 0", "cloud_fields", _fields(_field(1, count=0))),
    ("a field offset past point_step", "cloud_layout", _fields(_field(2, offset=64))),
    ("float64 fields in a small point", "cloud_layout", _fields(_all_float64)),
    ("short data", "cloud_layout", _data(lambda data: data[:-4])),
    ("long data", "cloud_layout", _data(lambda data: data + bytes(8))),
    ("point_step 0", "cloud_layout", _set(point_step=0)),
    ("row_step shorter than a row", "cloud_layout", _set(row_step=4)),
    ("a huge width", "cloud_layout", _set(width=1_000_000_000)),
    ("a huge height", "cloud_layout", _set(height=1_000_000)),
    ("width 0 for one person", "keypoint_count", _set(width=0, row_step=0, data=b"")),
    ("nanosec >= 1e9", "stamp", _nanosec),
]


def _png(width: int, height: int) -> bytes:
    return cv2.imencode(".png", np.full((height, width, 3), 100, np.uint8))[1].tobytes()


def _png_declaring(width: int, height: int) -> bytes:
    """A PNG's signature and IHDR that declare a size, and no image data (33 bytes)."""
    header = bytearray(_png(4, 4)[:33])
    header[16:24] = width.to_bytes(4, "big") + height.to_bytes(4, "big")
    return bytes(header)


def _jpeg_declaring(jpeg: bytes, width: int, height: int) -> bytes:
    """The JPEG with its frame header (SOF0) patched to declare another size."""
    data = bytearray(jpeg)
    position = data.find(b"\xff\xc0")
    data[position + 5 : position + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(data)


def _compressed_cases(jpeg: bytes, width: int, height: int) -> list[tuple[str, str, bytes]]:
    noise = np.random.default_rng(5).integers(0, 256, 4000, dtype=np.uint8).tobytes()
    return [
        ("random bytes", "compressed_format", b"\x00" + noise),
        ("a JPEG start then random bytes", "compressed_format", b"\xff\xd8\x00" + noise),
        ("no bytes", "compressed_format", b""),
        (
            "a BMP",
            "compressed_format",
            cv2.imencode(".bmp", np.zeros((height, width, 3), np.uint8))[1],
        ),
        ("a PNG header declaring 12000x12000", "image_too_large", _png_declaring(12000, 12000)),
        ("a JPEG declaring 60000x60000", "image_too_large", _jpeg_declaring(jpeg, 60000, 60000)),
        ("a JPEG declaring height 0", "compressed_format", _jpeg_declaring(jpeg, width, 0)),
        ("a PNG of another size than camera_info", "image_size", _png(width // 2, height // 2)),
        ("a PNG header, then garbage", "compressed_decode", _png_declaring(width, height) + noise),
    ]


def _camera_info_cases(
    node: str, camera, publisher: Callable, frame: str, picked: tuple[int, ...] = ()
) -> list[Case]:
    """Broken camera_info for ``node``: ``camera``'s with one thing wrong, sent through the
    rig's ``publisher(rig)``; ``picked`` chooses some of the kinds."""
    k = [float(value) for value in camera.K.reshape(-1)]
    # A K of zeros is ROS's uncalibrated camera: the calibration node takes it (and would find
    # its focal length); it must still go on working after it, but nothing is refused
    zero_k_cause = None if node == "calibration" else "camera_info"
    kinds = [
        ("zero K", zero_k_cause, lambda m: setattr(m, "k", [0.0] * 9)),
        ("NaN K", "camera_info", lambda m: setattr(m, "k", [float("nan")] * 9)),
        ("K with a wrong last row", "camera_info", lambda m: setattr(m, "k", k[:6] + [1.0] * 3)),
        ("negative fx", "camera_info", lambda m: setattr(m, "k", [-k[0]] + k[1:])),
        ("plumb_bob with 3 coefficients", "camera_info", lambda m: setattr(m, "d", [0.1] * 3)),
        ("a distortion with 7 coefficients", "camera_info", lambda m: setattr(m, "d", [0.0] * 7)),
        ("distortion model equidistant", "camera_info", _set(distortion_model="equidistant")),
        ("k1 = 1e6", "camera_info", lambda m: setattr(m, "d", [1e6, 0.0, 0.0, 0.0, 0.0])),
        ("NaN in D", "camera_info", lambda m: setattr(m, "d", [float("nan")] + [0.0] * 4)),
        ("nanosec >= 1e9", "stamp", _nanosec),
    ]
    cases = []
    for what, cause, change in [kinds[i] for i in picked] if picked else kinds:

        def send(rig: Rig, slot: int, change=change) -> None:
            message = rig.camera_info(camera, rig.malformed_stamp(slot), frame)
            change(message)
            publisher(rig).publish(message)

        cases.append(Case(node, f"camera_info: {what}", cause, send))
    return cases


# ---------------------------------------------------------------- the rig under test


class Rig:
    """Publishers into the four nodes, their outputs, /diagnostics and /rosout."""

    def __init__(self, ros: RosHarness, tmp_path):
        self.ros = ros
        self.node = ros.node("fuzzer")
        publish = self.node.create_publisher
        self.lock = threading.Lock()
        self.status: dict[str, dict[str, str]] = {}
        self.warnings: list[tuple[str, str, str]] = []  # (node, cause, text)
        self.outputs: dict[str, set[int]] = defaultdict(set)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_status, 100)
        rosout_qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(Log, "/rosout", self._on_log, rosout_qos)

        # calibration: three cameras of a synthetic scene, their calibration known
        self.scene = make_scene(n_cameras=3, n_frames=120, noise_px=0.5)
        cameras = [
            dataclasses.replace(c, name=name)
            for c, name in zip(self.scene.cameras, CALIBRATION, strict=True)
        ]
        save_calibration(tmp_path / "rig.json", cameras)
        self.calibration_cameras = cameras
        self.cal_pose = {n: publish(PointCloud2, f"{n}/pose2d", RESULT_QOS) for n in CALIBRATION}
        self.cal_info = {n: publish(CameraInfo, f"{n}/camera_info", 10) for n in CALIBRATION}
        for name in CALIBRATION:
            self._listen(f"{name}/pose3d_label")

        # one small camera for the detector, the trainer and the inference node
        self.camera = ring_of_cameras(1, image_size=(160, 120), focal_px=150)[0]
        self.joints = walking_person(2)[0]
        self.pixels = render_person_view(self.camera, self.joints)
        self.jpeg = conversions.array_to_compressed(self.pixels, conversions.header(0, "")).data
        self.points2d = self.camera.project(self.joints)

        self.det_image = publish(CompressedImage, "det0/image_raw/compressed", RESULT_QOS)
        self.det_info = publish(CameraInfo, "det0/camera_info", 10)
        self.truth = publish(PointCloud2, "epipose/ground_truth", RESULT_QOS)
        self.reference = publish(PoseArray, "epipose/reference_extrinsics", LATCHED_QOS)
        self._listen("det0/pose2d")

        self.trn_image = publish(Image, "trn0/image_raw", RESULT_QOS)
        self.trn_info = publish(CameraInfo, "trn0/camera_info", 10)
        self.trn_pose = publish(PointCloud2, "trn0/pose2d", RESULT_QOS)
        self.trn_label = publish(PointCloud2, "trn0/pose3d_label", RESULT_QOS)

        self.inf_info = publish(CameraInfo, "inf0/camera_info", 10)
        self.inf_pose = publish(PointCloud2, "inf0/pose2d", RESULT_QOS)
        self._listen("inf0/pose3d")

        self.trainer_probes = 0

    def _listen(self, topic: str) -> None:
        def arrived(message) -> None:
            with self.lock:
                self.outputs[topic].add(conversions.stamp_to_ns(message.header.stamp))

        self.node.create_subscription(PointCloud2, topic, arrived, RESULT_QOS)

    def _on_status(self, message: DiagnosticArray) -> None:
        with self.lock:
            for status in message.status:
                self.status[status.name] = {item.key: item.value for item in status.values}

    def _on_log(self, message: Log) -> None:
        if message.level == Log.WARN and message.msg.startswith("rejected ("):
            with self.lock:
                cause = message.msg.split("(", 1)[1].split(",")[0]
                self.warnings.append((message.name, cause, message.msg))

    def number(self, node: str, key: str) -> int:
        with self.lock:
            return int(float(self.status.get(STATUS[node], {}).get(key, 0)))

    def got(self, topic: str, stamp: int) -> bool:
        with self.lock:
            return stamp in self.outputs[topic]

    # ------------------------------------------------------------ valid messages

    @staticmethod
    def malformed_stamp(slot: int) -> int:
        return STAMP0 + 2 * slot * PERIOD

    @staticmethod
    def probe_stamp(slot: int) -> int:
        return STAMP0 + (2 * slot + 1) * PERIOD

    def camera_info(self, camera, stamp: int, frame: str) -> CameraInfo:
        return conversions.camera_to_camera_info(camera, conversions.header(stamp, frame))

    def cal_pose2d(self, index: int, slot: int, stamp: int) -> PointCloud2:
        frame = slot % self.scene.points2d.shape[1]
        return conversions.pose2d_to_cloud(
            self.scene.points2d[index, frame][None],
            self.scene.confidence[index, frame][None],
            conversions.header(stamp, f"{CALIBRATION[index]}_optical_frame"),
        )

    def small_pose2d(self, stamp: int, frame: str) -> PointCloud2:
        return _pose2d(self.points2d, stamp, frame)

    def label(self, stamp: int) -> PointCloud2:
        joints = self.camera.to_camera_frame(self.joints)[None]
        return conversions.pose3d_to_cloud(
            joints, np.ones((1, 17)), conversions.header(stamp, "trn0_optical_frame")
        )

    def truth_cloud(self, stamp: int) -> PointCloud2:
        return conversions.pose3d_to_cloud(
            self.joints[None], None, conversions.header(stamp, "world")
        )

    def compressed(self, stamp: int, frame: str, data: bytes | None = None) -> CompressedImage:
        return CompressedImage(
            header=conversions.header(stamp, frame),
            format="jpeg",
            data=self.jpeg if data is None else data,
        )

    def raw(self, stamp: int) -> Image:
        return conversions.array_to_image(
            self.pixels, conversions.header(stamp, "trn0_optical_frame")
        )

    def start(self) -> None:
        """The valid context every node needs: camera_info, the reference, matched topics."""
        publishers = [
            *self.cal_pose.values(),
            self.det_image,
            self.truth,
            self.trn_image,
            self.trn_pose,
            self.trn_label,
            self.inf_pose,
        ]
        assert wait_for(lambda: all(p.get_subscription_count() > 0 for p in publishers), 20)
        self.reference.publish(
            conversions.extrinsics_to_pose_array(
                [self.camera], conversions.header(0, "world"), relative_to_first=False
            )
        )

    # ------------------------------------------------------------ probes

    def probe(self, node: str, slot: int) -> None:
        """A valid message to ``node`` in ``slot``; asserts that its output comes."""
        stamp = self.probe_stamp(slot)
        if node == "calibration":
            for index, name in enumerate(CALIBRATION):
                camera = self.calibration_cameras[index]
                self.cal_info[name].publish(self.camera_info(camera, stamp, f"{name}_optical"))
                self.cal_pose[name].publish(self.cal_pose2d(index, slot, stamp))
            done = lambda: self.got("cal0/pose3d_label", stamp)  # noqa: E731
        elif node == "detector":
            self.det_info.publish(self.camera_info(self.camera, stamp, "det0_optical_frame"))
            self.truth.publish(self.truth_cloud(stamp))
            time.sleep(0.02)  # the detector waits 0.5 s for it: a head start on a busy machine
            self.det_image.publish(self.compressed(stamp, "det0_optical_frame"))
            done = lambda: self.got("det0/pose2d", stamp)  # noqa: E731
        elif node == "trainer":
            self.trn_info.publish(self.camera_info(self.camera, stamp, "trn0_optical_frame"))
            self.trn_image.publish(self.raw(stamp))
            self.trn_pose.publish(self.small_pose2d(stamp, "trn0_optical_frame"))
            self.trn_label.publish(self.label(stamp))
            self.trainer_probes += 1
            probes = self.trainer_probes
            done = lambda: self.number("trainer", "samples") >= probes  # noqa: E731
        else:
            self.inf_info.publish(self.camera_info(self.camera, stamp, "inf0_optical_frame"))
            self.inf_pose.publish(self.small_pose2d(stamp, "inf0_optical_frame"))
            done = lambda: self.got("inf0/pose3d", stamp)  # noqa: E731
        assert wait_for(done, PROBE_TIMEOUT_S), (
            f"{node} did not process the probe of {slot}: {self.status.get(STATUS[node])}"
        )
        assert self.ros._thread.is_alive(), "the executor stopped: a callback raised"


# ---------------------------------------------------------------- the cases


def _calibration_cases(rig: Rig) -> list[Case]:
    cases = []

    def pose2d_case(what: str, cause: str | None, change, camera: int = 0) -> Case:
        def send(rig: Rig, slot: int) -> None:
            message = rig.cal_pose2d(camera, slot, rig.malformed_stamp(slot))
            rig.cal_pose[CALIBRATION[camera]].publish(change(message))

        return Case("calibration", f"pose2d: {what}", cause, send)

    for what, cause, change in CLOUD_LAYOUTS:
        cases.append(pose2d_case(what, cause, change))

    def points(transform):
        def change(message):
            values = np.frombuffer(bytes(message.data), "<f4").copy().reshape(-1, 4)
            transform(values)
            return _values(message, values)

        return change

    cases += [
        pose2d_case(
            "NaN keypoints",
            "non_finite_keypoints",
            points(lambda v: v.__setitem__((3, slice(0, 3)), [np.nan, 1, 1])),
        ),
        pose2d_case(
            "an infinite keypoint",
            "non_finite_keypoints",
            points(lambda v: v.__setitem__((5, slice(0, 3)), [np.inf, 1, 1])),
        ),
        pose2d_case(
            "a NaN confidence",
            "non_finite_keypoints",
            points(lambda v: v.__setitem__((7, 2), np.nan)),
        ),
        pose2d_case(
            "huge coordinates (finite: labelled or gated)",
            None,
            points(lambda v: v.__setitem__((slice(None), 0), 1e30)),
        ),
    ]

    def keypoints(count: int):
        def change(message):
            width = count
            values = np.ones((1, width, 4), "<f4") * 100
            message.width, message.row_step = width, 16 * width
            return _values(message, values)

        return change

    cases += [
        pose2d_case("39 keypoints after 17", "keypoint_count", keypoints(39), camera=1),
        pose2d_case("5 keypoints", "keypoint_count", keypoints(5), camera=2),
    ]

    def stamped(sec: int, nanosec: int = 0):
        def change(message):
            message.header.stamp.sec, message.header.stamp.nanosec = sec, nanosec
            return message

        return change

    now_sec = STAMP0 // 10**9
    for what, sec, cause in [
        ("a stamp a day ahead", now_sec + 86_400, "implausible_stamp"),
        ("a stamp 10 years ahead", now_sec + 315_360_000, "implausible_stamp"),
        ("the largest stamp", 2**31 - 1, "implausible_stamp"),
        ("a stamp in 1970", 1, "out_of_order_stamp"),
        ("a negative stamp", -100, "out_of_order_stamp"),
    ]:
        cases.append(pose2d_case(what, cause, stamped(sec)))
    cases.append(pose2d_case("an empty frame_id", None, lambda m: _set_frame(m, "")))
    cases.append(pose2d_case("nobody (height 0)", None, _set(height=0, data=b"")))

    camera = rig.calibration_cameras[1]
    publisher = lambda rig: rig.cal_info["cal1"]  # noqa: E731
    return cases + _camera_info_cases("calibration", camera, publisher, "cal1_optical_frame")


def _set_frame(message, frame: str):
    message.header.frame_id = frame
    return message


def _detector_cases(rig: Rig) -> list[Case]:
    cases = []
    for what, cause, data in _compressed_cases(rig.jpeg, 160, 120):

        def send(rig: Rig, slot: int, data=bytes(data)) -> None:
            stamp = rig.malformed_stamp(slot)
            rig.truth.publish(rig.truth_cloud(stamp))
            rig.det_image.publish(rig.compressed(stamp, "det0_optical_frame", data))

        cases.append(Case("detector", f"image: {what}", cause, send))

    def image(change, truth: bool = True):
        def send(rig: Rig, slot: int) -> None:
            stamp = rig.malformed_stamp(slot)
            if truth:
                rig.truth.publish(rig.truth_cloud(stamp))
            rig.det_image.publish(change(rig.compressed(stamp, "det0_optical_frame")))

        return send

    cases += [
        Case("detector", "image: nanosec >= 1e9", "stamp", image(_nanosec, truth=False)),
        Case("detector", "image: a format string that lies", None, image(_set(format="tiff"))),
        Case("detector", "image: an empty frame_id", None, image(lambda m: _set_frame(m, ""))),
    ]
    cases += _camera_info_cases(
        "detector", rig.camera, lambda rig: rig.det_info, "det0_optical_frame"
    )
    truth_layouts = [CLOUD_LAYOUTS[i] for i in (3, 4, 5, 12)] + [
        ("10 joints", "keypoint_count", _truth_joints(10))
    ]
    for what, cause, change in truth_layouts:

        def send(rig: Rig, slot: int, change=change) -> None:
            rig.truth.publish(change(rig.truth_cloud(rig.malformed_stamp(slot))))

        cases.append(Case("detector", f"ground truth: {what}", cause, send))

    def reference(change):
        def send(rig: Rig, slot: int) -> None:
            message = conversions.extrinsics_to_pose_array(
                [rig.camera], conversions.header(0, "world"), relative_to_first=False
            )
            change(message.poses[0])
            rig.reference.publish(message)

        return send

    def orientation(x, y, z, w):
        def change(pose):
            pose.orientation.x, pose.orientation.y = x, y
            pose.orientation.z, pose.orientation.w = z, w

        return change

    cases += [
        Case(
            "detector",
            "extrinsics: NaN quaternion",
            "extrinsics",
            reference(orientation(*[float("nan")] * 4)),
        ),
        Case(
            "detector",
            "extrinsics: zero quaternion",
            "extrinsics",
            reference(orientation(0.0, 0.0, 0.0, 0.0)),
        ),
        Case(
            "detector",
            "extrinsics: infinite position",
            "extrinsics",
            reference(lambda pose: setattr(pose.position, "x", float("inf"))),
        ),
    ]
    return cases


def _truth_joints(count: int):
    def change(message):
        values = np.ones((1, count, 5), "<f4")
        message.width, message.row_step = count, 20 * count
        return _values(message, values)

    return change


def _trainer_cases(rig: Rig) -> list[Case]:
    cases = []

    def image(**changes):
        def send(rig: Rig, slot: int) -> None:
            message = rig.raw(rig.malformed_stamp(slot))
            for name, value in changes.items():
                if name == "header":
                    _nanosec(message)
                    continue
                if name == "data":
                    value = value(bytes(message.data))
                setattr(message, name, value)
            rig.trn_image.publish(message)

        return send

    cases += [
        Case("trainer", "image: encoding 32FC1", "image_encoding", image(encoding="32FC1")),
        Case("trainer", "image: no encoding", "image_encoding", image(encoding="")),
        Case("trainer", "image: short data", "image_layout", image(data=lambda d: d[:-10])),
        Case("trainer", "image: long data", "image_layout", image(data=lambda d: d + bytes(7))),
        Case("trainer", "image: width 0", "image_layout", image(width=0)),
        Case("trainer", "image: height 0", "image_layout", image(height=0)),
        Case("trainer", "image: step shorter than a row", "image_layout", image(step=10)),
        Case(
            "trainer",
            "image: 100000 x 100000 declared, 58 kB sent",
            "image_too_large",
            image(width=100_000, height=100_000, step=300_000),
        ),
        Case(
            "trainer",
            "image: another size than camera_info",
            "image_size",
            image(width=80, height=120, step=240, data=lambda d: d[: 240 * 120]),
        ),
        Case("trainer", "image: nanosec >= 1e9", "stamp", image(header=None)),
        Case(
            "trainer",
            "image: mono8 instead of bgr8",
            None,
            image(encoding="mono8", step=160, data=lambda d: d[: 160 * 120]),
        ),
    ]
    for what, cause, change in [CLOUD_LAYOUTS[i] for i in (0, 3, 4, 5, 9, 11, 12)]:

        def send(rig: Rig, slot: int, change=change) -> None:
            stamp = rig.malformed_stamp(slot)
            rig.trn_pose.publish(change(rig.small_pose2d(stamp, "trn0_optical_frame")))

        cases.append(Case("trainer", f"pose2d: {what}", cause, send))
    label_cases = [CLOUD_LAYOUTS[i] for i in (2, 3, 6, 10, 12)] + [
        ("10 joints", "keypoint_count", _truth_joints(10)),
        ("a confident NaN joint", "non_finite_keypoints", _label_nan),
    ]
    for what, cause, change in label_cases:

        def send(rig: Rig, slot: int, change=change) -> None:
            rig.trn_label.publish(change(rig.label(rig.malformed_stamp(slot))))

        cases.append(Case("trainer", f"pose3d_label: {what}", cause, send))
    return cases + _camera_info_cases(
        "trainer", rig.camera, lambda rig: rig.trn_info, "trn0_optical_frame", (0, 1, 4, 7, 9)
    )


def _label_nan(message):
    values = np.frombuffer(bytes(message.data), "<f4").copy().reshape(-1, 5)
    values[4, :3] = np.nan  # confidence stays 1
    return _values(message, values)


def _inference_cases(rig: Rig) -> list[Case]:
    cases = []
    layouts = [CLOUD_LAYOUTS[i] for i in (0, 1, 3, 4, 5, 6, 8, 9, 10, 11, 12)]
    for what, cause, change in layouts + [
        ("5 keypoints", "keypoint_count", _pose_width(5)),
        ("NaN keypoints", "non_finite_keypoints", _pose_nan(3, 0)),
        ("a NaN confidence", "non_finite_keypoints", _pose_nan(5, 2)),
        ("39 keypoints (the first 17 are used)", None, _pose_width(39)),
    ]:

        def send(rig: Rig, slot: int, change=change) -> None:
            stamp = rig.malformed_stamp(slot)
            rig.inf_pose.publish(change(rig.small_pose2d(stamp, "inf0_optical_frame")))

        cases.append(Case("inference", f"pose2d: {what}", cause, send))
    return cases + _camera_info_cases(
        "inference", rig.camera, lambda rig: rig.inf_info, "inf0_optical_frame", (0, 1, 2, 5, 7, 9)
    )


def _pose_nan(joint: int, column: int):
    def change(message):
        values = np.frombuffer(bytes(message.data), "<f4").copy().reshape(-1, 4)
        values[joint, column] = np.nan
        return _values(message, values)

    return change


def _pose_width(count: int):
    def change(message):
        message.width, message.row_step = count, 16 * count
        return _values(message, np.full((1, count, 4), 50.0))

    return change


# ---------------------------------------------------------------- the test


def _inference_checkpoint(path):
    torch.manual_seed(0)
    return save_checkpoint(path, KeypointLifter(LifterConfig(hidden=32)))


@pytest.fixture
def ros():
    harness = RosHarness(single_threaded=True)
    yield harness
    harness.close()


def _start_nodes(ros: RosHarness, tmp_path) -> dict:
    fast = [Parameter("diagnostics_period_s", value=0.25)]
    reliable = Parameter("reliable_images", value=True)
    return {
        "detector": ros.add(
            DetectorNode(
                context=ros.context,
                parameter_overrides=[
                    Parameter("cameras", value=["det0"]),
                    Parameter("backend", value="ground_truth"),
                    Parameter("image_transport", value="compressed"),
                    reliable,
                    *fast,
                ],
            )
        ),
        "calibration": ros.add(
            CalibrationNode(
                context=ros.context,
                parameter_overrides=[
                    Parameter("cameras", value=CALIBRATION),
                    Parameter("extrinsics_file", value=str(tmp_path / "rig.json")),
                    Parameter("publish_markers", value=False),
                    # each probe's label at once: held, one probe a second would wait 4 s each
                    Parameter("label_hold_sets", value=0),
                    *fast,
                ],
            )
        ),
        "trainer": ros.add(
            TrainerNode(
                context=ros.context,
                parameter_overrides=[
                    Parameter("cameras", value=["trn0"]),
                    Parameter("dataset_dir", value=str(tmp_path / "dataset")),
                    Parameter("run_dir", value=str(tmp_path / "run")),
                    Parameter("training_enabled", value=False),
                    Parameter("input_size", value=64),
                    reliable,
                    *fast,
                ],
            )
        ),
        "inference": ros.add(
            InferenceNode(
                context=ros.context,
                parameter_overrides=[
                    Parameter("camera", value="inf0"),
                    Parameter("checkpoint", value=str(_inference_checkpoint(tmp_path / "m.pt"))),
                    *fast,
                ],
            )
        ),
    }


def test_every_node_survives_malformed_input_and_keeps_working(ros, tmp_path):
    started = time.monotonic()
    rig = Rig(ros, tmp_path)
    nodes = _start_nodes(ros, tmp_path)
    rig.start()
    cases = _calibration_cases(rig) + _detector_cases(rig) + _trainer_cases(rig)
    cases += _inference_cases(rig)
    malformed = [case for case in cases if case.cause is not None]
    assert len(malformed) >= 100, len(malformed)
    for node in STATUS:  # each node works before the first case (and the detector is built)
        rig.probe(node, 0)
    slots = Counter()  # per node, so that each node's stamps advance a frame at a time
    failed = []  # every case that broke its node, not only the first
    for case in cases:
        slots[case.node] += 1
        try:
            case.send(rig, slots[case.node])
            rig.probe(case.node, slots[case.node])
        except AssertionError as error:
            failed.append(f"{case.node}: {case.what}: {error}")
    assert not failed, f"{len(failed)} of {len(cases)} cases:\n" + "\n".join(failed)
    fuzzed_s = time.monotonic() - started

    # a burst at 30 Hz: 30 counts, not 30 warnings
    burst = slots["calibration"] + 1
    for index in range(30):
        message = rig.cal_pose2d(0, burst, rig.malformed_stamp(burst) + index)
        rig.cal_pose["cal0"].publish(CLOUD_LAYOUTS[3][2](message))
        time.sleep(1 / 30)
    rig.probe("calibration", burst)

    expected: dict[str, Counter] = {node: Counter() for node in STATUS}
    for case in malformed:
        expected[case.node][case.cause] += 1
    expected["calibration"]["cloud_layout"] += 30

    def counted() -> dict[str, Counter]:
        return {
            node: Counter(
                {
                    key.removeprefix("rejected_"): rig.number(node, key)
                    for key in rig.status.get(STATUS[node], {})
                    if key.startswith("rejected_") and key != "rejected_images"
                }
            )
            for node in STATUS
        }

    assert wait_for(lambda: counted() == expected, 10), {
        node: (counted()[node] - expected[node], expected[node] - counted()[node])
        for node in STATUS
    }  # per node: (more than expected, fewer)
    for node in STATUS:
        assert rig.number(node, "errors") == 0, (node, rig.status[STATUS[node]])
    assert rig.number("calibration", "sync/rejected_implausible") == 3
    assert all(node.context.ok() for node in nodes.values())

    # /rosout: every cause warned about, but once and then at most every 10 s
    def warned() -> Counter:
        with rig.lock:
            return Counter((node, cause) for node, cause, _ in rig.warnings)

    wanted = {(node, cause) for node, causes in expected.items() for cause in causes}
    assert wait_for(lambda: wanted <= set(warned()), 10), wanted - set(warned())
    elapsed_s = time.monotonic() - started
    for (node, cause), warnings in warned().items():
        assert warnings <= min(expected[node][cause], 1 + int(elapsed_s / 10)), (node, cause)
    # and they name the real cause: the field, the value, what was expected
    texts = {(node, cause): text for node, cause, text in reversed(rig.warnings)}
    for key, words in {
        ("calibration", "cloud_layout"): "(4 bytes at offset 64) does not fit in point_step 16",
        ("calibration", "keypoint_count"): "0 keypoints per person, expected the 17 H36M",
        ("calibration", "implausible_stamp"): "far ahead of the other cameras",
        ("calibration", "stamp"): "nanosec is 1500000000, but it must be below 1e9",
        ("calibration", "camera_info"): "cal1' has no valid K",
        ("detector", "image_too_large"): "12000x12000 = 144000000 pixels",
        ("detector", "compressed_format"): "neither PNG nor JPEG",
        ("trainer", "image_encoding"): "encoding '32FC1' is not supported",
        ("inference", "cloud_fields"): "lacks field(s) ['u']",
    }.items():
        assert words in texts[key], (key, texts[key])
    print(
        f"fuzz: {len(malformed)} malformed messages ({len(cases) - len(malformed)} odd but "
        f"valid), all survived, each followed by a processed probe; "
        f"{sum(sum(c.values()) for c in expected.values())} rejections counted, "
        f"{len(rig.warnings)} warnings; {fuzzed_s:.1f} s for the cases, {elapsed_s:.1f} s in all"
    )
