"""Message <-> numpy conversions: round trips through real CDR serialization, and bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField

from epipose_core.synthetic import ring_of_cameras
from epipose_ros import conversions
from epipose_ros.conversions import MessageError


def _through_cdr(message):
    return deserialize_message(serialize_message(message), type(message))


def test_stamp_round_trip():
    for value in (0, 1, 999_999_999, 1_700_000_000_123_456_789):
        assert conversions.stamp_to_ns(conversions.ns_to_stamp(value)) == value


def test_pose2d_round_trip_marks_nan_with_zero_confidence(rng):
    points = rng.uniform(0, 640, (2, 39, 2))
    confidence = rng.uniform(0.1, 1.0, (2, 39))
    points[1, 5] = np.nan
    message = _through_cdr(
        conversions.pose2d_to_cloud(points, confidence, conversions.header(42, "cam0_optical"))
    )
    assert (message.height, message.width) == (2, 39)
    assert [field.name for field in message.fields] == ["u", "v", "confidence", "id"]
    back, back_confidence = conversions.cloud_to_pose2d(message)
    assert np.allclose(back[0], points[0], atol=1e-3)
    assert np.isnan(back[1, 5]).all() and back_confidence[1, 5] == 0
    assert np.allclose(back_confidence[0], confidence[0], atol=1e-6)


def test_person_ids_travel_with_every_point_of_a_row(rng):
    points = rng.uniform(0, 640, (3, 17, 2))
    message = _through_cdr(
        conversions.pose2d_to_cloud(
            points, np.ones((3, 17)), conversions.header(1, "f"), ids=np.array([7, 2, 40])
        )
    )
    assert conversions.read_pose2d(message).ids.tolist() == [7, 2, 40]
    label = conversions.pose3d_to_cloud(
        rng.normal(size=(2, 17, 3)), None, conversions.header(1, "f"), ids=np.array([5, 1])
    )
    assert conversions.read_pose3d(_through_cdr(label)).ids.tolist() == [5, 1]
    without = conversions.pose3d_to_cloud(rng.normal(size=(2, 17, 3)), None,
                                          conversions.header(1, "f"))  # fmt: skip
    assert conversions.read_pose3d(without).ids.tolist() == [0, 1]


@pytest.mark.parametrize(
    "ids, cause",
    [(np.array([1, 1]), "repeat"), (np.array([0.5, 1]), "integers"), (np.array([1]), "integers")],
)
def test_bad_person_ids_are_refused_with_the_cause(ids, cause):
    with pytest.raises(conversions.MessageError, match=cause):
        conversions.pose2d_to_cloud(np.zeros((2, 17, 2)), np.ones((2, 17)),
                                    conversions.header(1, "f"), ids=ids)  # fmt: skip


@pytest.mark.parametrize(
    "points, confidence, text",
    [
        ((2, 17), (2, 17), r"points2d must be \(P, J, 2\), got shape \(2, 17\)"),
        ((2, 17, 2), (3, 17), "confidence must be .* with P = 2"),
    ],
)
def test_misshapen_2d_poses_are_a_message_error(points, confidence, text):
    with pytest.raises(conversions.MessageError, match=text) as caught:
        conversions.pose2d_to_cloud(np.zeros(points), np.ones(confidence),
                                    conversions.header(1, "f"))  # fmt: skip
    assert isinstance(caught.value.__cause__, ValueError)  # the core's ShapeError


def test_a_row_whose_points_disagree_on_the_id_is_refused():
    message = conversions.pose2d_to_cloud(
        np.zeros((1, 17, 2)), np.ones((1, 17)), conversions.header(1, "f")
    )
    values = np.frombuffer(bytes(message.data), "<f4").reshape(1, 17, 4).copy()
    values[0, 3, 3] = 9.0
    message.data = values.tobytes()
    with pytest.raises(conversions.MessageError, match="one integer per row"):
        conversions.read_pose2d(message)


def test_pose2d_with_nan_confidence_or_inf_point_is_missing():
    points = np.array([[[1.0, 2.0], [np.inf, 3.0], [4.0, 5.0]]])
    confidence = np.array([[0.9, 0.9, np.nan]])
    message = conversions.pose2d_to_cloud(points, confidence, conversions.header(0, "f"))
    back, back_confidence = conversions.cloud_to_pose2d(message)
    assert back_confidence.tolist() == [[pytest.approx(0.9), 0.0, 0.0]]
    assert np.isnan(back[0, 1:]).all()


def test_empty_pose2d_means_nobody_seen():
    message = conversions.pose2d_to_cloud(
        np.zeros((0, 17, 2)), np.zeros((0, 17)), conversions.header(0, "f")
    )
    points, confidence = conversions.cloud_to_pose2d(_through_cdr(message))
    assert points.shape == (0, 17, 2) and confidence.shape == (0, 17)


def test_cloud_reader_honours_offsets_float64_and_padding():
    # A cloud another node could publish: float64 fields, a padding byte, other field order.
    dtype = np.dtype(
        {
            "names": ["confidence", "v", "u"],
            "formats": ["<f8", "<f8", "<f8"],
            "offsets": [0, 8, 17],
            "itemsize": 32,
        }
    )
    values = np.zeros((1, 2), dtype)
    values["u"], values["v"], values["confidence"] = [[10, 20]], [[30, 40]], [[0.5, 0.7]]
    message = PointCloud2(
        height=1,
        width=2,
        point_step=32,
        row_step=64,
        data=values.tobytes(),
        fields=[
            PointField(name="confidence", offset=0, datatype=8, count=1),
            PointField(name="v", offset=8, datatype=8, count=1),
            PointField(name="u", offset=17, datatype=8, count=1),
        ],
    )
    points, confidence = conversions.cloud_to_pose2d(message)
    assert points.tolist() == [[[10, 30], [20, 40]]]
    assert confidence.tolist() == [[0.5, 0.7]]


@pytest.mark.parametrize(
    ("change", "message_part"),
    [
        (lambda m: setattr(m, "fields", m.fields[:2]), "lacks field"),
        (lambda m: setattr(m, "data", bytes(m.data)[:-4]), "holds"),
        (lambda m: setattr(m, "point_step", 0), "point_step"),
        (lambda m: setattr(m.fields[0], "datatype", 42), "unknown datatype"),
        (lambda m: setattr(m.fields[2], "offset", 16), "does not fit in point_step 16"),
        (lambda m: setattr(m.fields[1], "count", 0), "count 0"),
        # float64 fields in a 16-byte point: the id at 12 would reach byte 20
        (
            lambda m: [setattr(f, "datatype", PointField.FLOAT64) for f in m.fields],
            "8 bytes at offset 12",
        ),
    ],
)
def test_malformed_pose2d_is_named(change, message_part):
    message = conversions.pose2d_to_cloud(
        np.ones((1, 17, 2)), np.ones((1, 17)), conversions.header(0, "f")
    )
    change(message)
    with pytest.raises(MessageError, match=message_part):
        conversions.cloud_to_pose2d(message)


def test_non_finite_keypoints_are_counted_unless_marked_missing():
    points = np.ones((1, 4, 2))
    confidence = np.ones((1, 4))
    message = conversions.pose2d_to_cloud(points, confidence, conversions.header(0, "f"))
    values = np.frombuffer(bytes(message.data), "<f4").copy().reshape(4, 4)
    values[0, :3] = [np.nan, 1, 0]  # missing, as a detector marks it: not counted
    values[1, :3] = [np.inf, 1, 0.9]  # a confident keypoint at infinity
    values[2, :3] = [1, 1, np.nan]  # a NaN confidence
    message.data = values.tobytes()
    reading = conversions.read_pose2d(message)
    assert reading.non_finite == 2 and reading.confidence.tolist() == [[0, 0, 0, 1]]
    label = conversions.pose3d_to_cloud(np.ones((1, 2, 3)), np.ones((1, 2)), message.header)
    values = np.frombuffer(bytes(label.data), "<f4").copy().reshape(2, 5)
    values[1, 2] = np.nan
    label.data = values.tobytes()
    reading = conversions.read_pose3d(label)
    assert reading.non_finite == 1 and reading.confidence.tolist() == [[1, 0]]


def test_pose3d_round_trip(rng):
    points = rng.normal(size=(1, 17, 3))
    message = _through_cdr(conversions.pose3d_to_cloud(points, None, conversions.header(0, "w")))
    back, confidence = conversions.cloud_to_pose3d(message)
    assert np.allclose(back, points, atol=1e-6) and (confidence == 1).all()


def test_camera_info_round_trip():
    camera = ring_of_cameras(2, distortion=(-0.1, 0.02, 0.001, 0.0, 0.0))[0]
    message = _through_cdr(conversions.camera_to_camera_info(camera, conversions.header(0, "c")))
    back = conversions.camera_info_to_camera(message, "cam0")
    assert np.allclose(back.K, camera.K) and np.allclose(back.dist, camera.dist)
    assert (back.width, back.height, back.name) == (camera.width, camera.height, "cam0")


def test_camera_info_problems_are_named():
    with pytest.raises(MessageError, match="no valid K"):
        conversions.camera_info_to_camera(CameraInfo(), "cam3")
    info = CameraInfo(k=[500.0, 0, 320, 0, 500, 240, 0, 0, 1], distortion_model="equidistant")
    with pytest.raises(MessageError, match="equidistant"):
        conversions.camera_info_to_camera(info, "cam3")
    k = [500.0, 0, 320, 0, 500, 240, 0, 0, 1]
    problems = {
        "no valid K": CameraInfo(k=[float("nan")] * 9),
        "last row 0 0 1": CameraInfo(k=k[:6] + [0.0, 0.0, 0.0]),
        "takes 4 or 5 coefficients, d has 3": CameraInfo(
            k=k, distortion_model="plumb_bob", d=[0.1, 0.0, 0.0]
        ),
        "not a real lens": CameraInfo(
            k=k, width=640, height=480, distortion_model="plumb_bob", d=[1e6, 0, 0, 0, 0]
        ),
    }
    for text, message in problems.items():
        with pytest.raises(MessageError, match=text) as caught:
            conversions.camera_info_to_camera(message, "cam3")
        assert caught.value.cause == "camera_info"


def test_extrinsics_round_trip_is_relative_to_camera_zero():
    cameras = ring_of_cameras(4, jitter=0.2)
    message = _through_cdr(
        conversions.extrinsics_to_pose_array(cameras, conversions.header(0, ""))
    )
    extrinsics = conversions.pose_array_to_extrinsics(message)
    assert np.allclose(extrinsics[0][0], np.eye(3), atol=1e-9)
    assert np.allclose(extrinsics[0][1], 0, atol=1e-9)
    # camera i's pose in camera 0's frame: a point's coordinates in camera i are unchanged
    point = np.array([0.3, -0.2, 1.1])
    in_zero = cameras[0].to_camera_frame(point)
    for camera, (R, t) in zip(cameras, extrinsics, strict=True):
        assert np.allclose(R @ in_zero + t, camera.to_camera_frame(point), atol=1e-9)
    # the position of camera 1 in camera 0's frame is where camera 0 sees camera 1's centre
    position = message.poses[1].position
    assert np.allclose(
        [position.x, position.y, position.z], cameras[0].to_camera_frame(cameras[1].center)
    )


@pytest.mark.parametrize("encoding", ["bgr8", "rgb8", "mono8", "bgra8"])
def test_image_encodings(encoding, rng):
    bgr = rng.integers(0, 255, (6, 5, 3), dtype=np.uint8)
    channels = {
        "bgr8": bgr,
        "rgb8": bgr[..., ::-1],
        "mono8": bgr[..., :1],
        "bgra8": np.concatenate([bgr, np.full((6, 5, 1), 255, np.uint8)], -1),
    }[encoding]
    step = channels.shape[1] * channels.shape[2] + 3  # rows padded, as some drivers do
    padded = np.zeros((6, step), np.uint8)
    padded[:, : channels.shape[1] * channels.shape[2]] = channels.reshape(6, -1)
    message = Image(height=6, width=5, encoding=encoding, step=step, data=padded.tobytes())
    pixels = conversions.image_to_array(_through_cdr(message))
    expected = np.repeat(bgr[..., :1], 3, -1) if encoding == "mono8" else bgr
    assert pixels.shape == (6, 5, 3) and np.array_equal(pixels, expected)


def test_image_round_trip_and_jpeg(rng):
    pixels = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    message = conversions.array_to_image(pixels, conversions.header(0, "c"))
    assert np.array_equal(conversions.image_message_to_array(message), pixels)
    smooth = np.full((48, 64, 3), 120, np.uint8)
    compressed = conversions.array_to_compressed(smooth, conversions.header(0, "c"))
    assert isinstance(compressed, CompressedImage) and "jpeg" in compressed.format
    decoded = conversions.image_message_to_array(_through_cdr(compressed))
    assert np.abs(decoded.astype(int) - 120).max() <= 2


def test_bad_images_are_named():
    with pytest.raises(MessageError, match="encoding '32FC1' is not supported"):
        conversions.image_to_array(
            Image(height=1, width=1, encoding="32FC1", step=4, data=bytes(4))
        )
    with pytest.raises(MessageError, match="holds 5 bytes"):
        conversions.image_to_array(
            Image(height=2, width=1, encoding="mono8", step=1, data=bytes(5))
        )
    info = CameraInfo(width=640, height=480)
    with pytest.raises(MessageError, match="image is 1x2 but its camera_info says 640x480"):
        conversions.image_to_array(
            Image(height=2, width=1, encoding="mono8", step=1, data=bytes(2)), info
        )
    with pytest.raises(MessageError, match="neither PNG nor JPEG"):
        conversions.compressed_to_array(CompressedImage(format="jpeg", data=b"not a jpeg"))
    with pytest.raises(MessageError, match="does not decode") as caught:
        header = _png(4, 4)[:33]  # a PNG's header, then no image data
        conversions.compressed_to_array(CompressedImage(format="png", data=header + b"junk"))
    assert caught.value.cause == "compressed_decode"


def _png(width: int, height: int) -> bytes:
    ok, encoded = cv2.imencode(".png", np.zeros((height, width, 3), np.uint8))
    assert ok
    return encoded.tobytes()


def test_compressed_size_comes_from_the_header_before_decoding():
    for extension in (".png", ".jpg"):
        ok, encoded = cv2.imencode(extension, np.zeros((37, 53, 3), np.uint8))
        assert conversions.compressed_image_size(encoded.tobytes()) == (53, 37)
    # A PNG that declares 12000 x 12000 (a decompression bomb) in 33 bytes: refused unread.
    bomb = bytearray(_png(4, 4)[:33])
    bomb[16:24] = (12000).to_bytes(4, "big") * 2
    message = CompressedImage(format="png", data=bytes(bomb))
    with pytest.raises(MessageError, match="12000x12000 = 144000000 pixels") as caught:
        conversions.compressed_to_array(message, max_pixels=40_000_000)
    assert caught.value.cause == "image_too_large"
    info = CameraInfo(width=640, height=480)
    with pytest.raises(MessageError, match="camera_info says 640x480"):
        conversions.check_image_message(message, info)  # no decoding to learn that either
    with pytest.raises(MessageError, match="frame header"):
        conversions.compressed_image_size(b"\xff\xd8\xff\xe0\x00\x10" + bytes(20))
    # metadata before the frame header (two 60 kB comments, as EXIF or ICC data can be)
    ok, encoded = cv2.imencode(".jpg", np.zeros((37, 53, 3), np.uint8))
    comment = b"\xff\xfe" + (60_002).to_bytes(2, "big") + bytes(60_000)
    padded = encoded.tobytes()[:2] + 2 * comment + encoded.tobytes()[2:]
    assert conversions.compressed_image_size(padded) == (53, 37)
    assert conversions.compressed_to_array(CompressedImage(data=padded)).shape == (37, 53, 3)


def test_a_huge_raw_image_is_refused_by_its_size():
    image = Image(height=5000, width=10000, encoding="mono8", step=10000, data=bytes(10))
    with pytest.raises(MessageError, match="larger than max_image_pixels") as caught:
        conversions.image_to_array(image, max_pixels=40_000_000)
    assert caught.value.cause == "image_too_large"


def test_stamps_with_nanoseconds_past_a_second_are_refused():
    message_header = conversions.header(5, "f")
    assert conversions.message_stamp_ns(message_header) == 5
    message_header.stamp.nanosec = 1_500_000_000
    with pytest.raises(MessageError, match="nanosec is 1500000000") as caught:
        conversions.message_stamp_ns(message_header)
    assert caught.value.cause == "stamp"


def test_image_transports_are_named():
    assert conversions.image_topic("compressed")[1] == "image_raw/compressed"
    with pytest.raises(ValueError, match="'compresed' is not one of"):
        conversions.image_topic("compresed")


def test_skeleton_markers_skip_missing_joints(rng):
    points = rng.normal(size=(1, 17, 3))
    points[0, 3] = np.nan
    markers = conversions.skeleton_markers(points, conversions.header(0, "cam0"), "test")
    bones, spheres = markers.markers
    assert len(spheres.points) == 16
    assert len(bones.points) == 2 * 15  # the one bone to the missing foot is left out
    assert len(bones.colors) == len(bones.points)


def test_diagnostics():
    from diagnostic_msgs.msg import DiagnosticStatus

    array = _through_cdr(
        conversions.diagnostic_array(5, "epipose/x", DiagnosticStatus.WARN, "hello", {"count": 3})
    )
    status = array.status[0]
    assert status.level == DiagnosticStatus.WARN and status.values[0].value == "3"


def test_a_repeated_camera_info_is_converted_once_and_a_changed_one_again():
    import logging

    from epipose_ros.rejections import RejectionLog

    log = RejectionLog(logging.getLogger("test"))
    camera = ring_of_cameras(2, distortion=(-0.1, 0.02, 0.001, 0.0, 0.0))[0]
    first = log.camera_info(
        "cam0", conversions.camera_to_camera_info(camera, conversions.header(1, "c"))
    )
    again = log.camera_info(
        "cam0", conversions.camera_to_camera_info(camera, conversions.header(2, "c"))
    )
    assert again is first  # same intrinsics, another stamp: the Camera already made
    zoomed = camera.__class__(camera.K * [[1.1], [1.1], [1.0]], camera.dist, width=camera.width,
                              height=camera.height)  # fmt: skip
    changed = log.camera_info(
        "cam0", conversions.camera_to_camera_info(zoomed, conversions.header(3, "c"))
    )
    assert changed is not first and np.allclose(changed.K, zoomed.K)
    broken = conversions.camera_to_camera_info(camera, conversions.header(4, "c"))
    broken.d = [1e6, 0.0, 0.0, 0.0, 0.0]
    assert log.camera_info("cam0", broken) is None
    assert log.diagnostic_values()["rejected_camera_info"] == 1
