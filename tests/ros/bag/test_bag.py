"""epipose_ros.bag: MCAP bags written here must read back here, in mcap's own ROS 2 decoder and
in rosbags; damaged files must yield what is intact and say where the damage is."""

from __future__ import annotations

import array
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseArray, Quaternion
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Header, String
from visualization_msgs.msg import Marker, MarkerArray

from epipose_ros.bag import (
    BagError,
    BagReader,
    BagWriter,
    OfferedQoS,
    describe_bag,
    message_definition,
    qos_profiles_from_yaml,
    qos_profiles_to_yaml,
)

LATCHED = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)


def _header(stamp_ns: int, frame: str = "cam0_optical_frame") -> Header:
    header = Header(frame_id=frame)
    header.stamp.sec, header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return header


def sample_messages(stamp_ns: int = 1_700_000_000_000_000_000) -> list[tuple[str, Any]]:
    """One message of each type the nodes publish, with non-default values everywhere."""
    rng = np.random.default_rng(7)
    points = rng.normal(size=(3, 4)).astype("<f4")
    cloud = PointCloud2(
        header=_header(stamp_ns),
        height=1,
        width=3,
        fields=[
            PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
            for i, name in enumerate("xyzc")
        ],
        is_bigendian=False,
        point_step=16,
        row_step=48,
        data=points.tobytes(),
        is_dense=True,
    )
    poses = PoseArray(
        header=_header(stamp_ns, "cam0"),
        poses=[
            Pose(position=Point(x=1.0, y=-2.0, z=0.5), orientation=Quaternion(w=1.0)),
            Pose(position=Point(x=0.1), orientation=Quaternion(x=0.6, w=0.8)),
        ],
    )
    pixels = rng.integers(0, 255, size=(4, 5, 3), dtype=np.uint8)
    image = Image(
        header=_header(stamp_ns),
        height=4,
        width=5,
        encoding="bgr8",
        is_bigendian=0,
        step=15,
        data=pixels.tobytes(),
    )
    compressed = CompressedImage(
        header=_header(stamp_ns), format="jpeg", data=b"\xff\xd8jpeg\xff\xd9"
    )
    info = CameraInfo(
        header=_header(stamp_ns),
        height=480,
        width=640,
        distortion_model="plumb_bob",
        d=[0.1, -0.05, 0.001, 0.002, 0.0],
        k=[500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0],
        p=[500.0, 0.0, 320.0, 0.0, 0.0, 500.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0],
    )
    info.roi.width = 640
    marker = Marker(
        header=_header(stamp_ns, "world"),
        ns="skeleton",
        id=3,
        type=Marker.LINE_LIST,
        action=Marker.ADD,
        points=[Point(x=0.0, y=0.0, z=1.0), Point(x=0.2, y=0.1, z=1.5)],
        colors=[ColorRGBA(r=1.0, a=1.0), ColorRGBA(g=1.0, a=0.5)],
        text="person 0",
    )
    marker.scale.x = 0.02
    marker.lifetime.sec = 1
    markers = MarkerArray(markers=[marker, Marker(ns="skeleton", id=4, action=Marker.DELETE)])
    diagnostics = DiagnosticArray(
        header=_header(stamp_ns),
        status=[
            DiagnosticStatus(
                level=DiagnosticStatus.WARN,
                name="epipose: calibration",
                message="3 of 4 cameras",
                hardware_id="rig",
                values=[KeyValue(key="inliers", value="812"), KeyValue(key="rms_px", value="1.3")],
            )
        ],
    )
    return [
        ("/cam0/pose2d", cloud),
        ("/epipose/extrinsics", poses),
        ("/cam0/image_raw", image),
        ("/cam0/image_raw/compressed", compressed),
        ("/cam0/camera_info", info),
        ("/epipose/skeletons", markers),
        ("/diagnostics", diagnostics),
    ]


def _plain(value: Any) -> Any:
    """A value as plain Python, whatever library decoded it (numpy, array, bytes, lists)."""
    if isinstance(value, np.ndarray | array.array | bytes | bytearray | memoryview):
        return [_plain(item) for item in list(value)]
    if isinstance(value, list | tuple):
        return [_plain(item) for item in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def assert_same_fields(original: Any, decoded: Any, where: str = "") -> None:
    """Every field of the rclpy message ``original`` equals the same field of ``decoded``."""
    for name, field_type in original.get_fields_and_field_types().items():
        expected = getattr(original, name)
        if field_type == "octet":
            # rclpy holds a ``byte`` as a one-byte bytes object, the decoders as an int.
            expected = expected[0]
        actual = getattr(decoded, name)
        path = f"{where}.{name}"
        if hasattr(expected, "get_fields_and_field_types"):
            assert_same_fields(expected, actual, path)
        elif (
            isinstance(expected, list)
            and expected
            and hasattr(expected[0], "_fields_and_field_types")
        ):
            assert len(actual) == len(expected), path
            for index, (item, other) in enumerate(zip(expected, actual)):
                assert_same_fields(item, other, f"{path}[{index}]")
        else:
            plain_expected, plain_actual = _plain(expected), _plain(actual)
            if isinstance(plain_expected, float):
                assert plain_actual == pytest.approx(plain_expected), path
            elif (
                plain_expected
                and isinstance(plain_expected, list)
                and isinstance(plain_expected[0], float)
            ):
                assert plain_actual == pytest.approx(plain_expected), path
            else:
                assert plain_actual == plain_expected, path


def write_samples(path: Path, repeats: int = 2) -> list[tuple[str, int, Any]]:
    """A bag of the sample messages ``repeats`` times, 0.1 s apart; returns what was written."""
    written = []
    with BagWriter(path) as writer:
        for repeat in range(repeats):
            for index, (topic, message) in enumerate(sample_messages()):
                log_time = 1_000_000_000 + repeat * 100_000_000 + index * 1_000_000
                qos = LATCHED if topic == "/epipose/extrinsics" else None
                writer.write(topic, message, log_time, qos=qos)
                written.append((topic, log_time, message))
    return written


# ---------------------------------------------------------------- round trip


def test_round_trip_through_our_reader(tmp_path: Path):
    path = tmp_path / "samples.mcap"
    written = write_samples(path)
    reader = BagReader(path)
    assert reader.complete
    assert reader.profile == "ros2"
    assert "epipose" in reader.library
    read = list(reader.messages())
    assert [(m.topic, m.log_time_ns) for m in read] == [(t, s) for t, s, _ in written]
    for message, (_, _, original) in zip(read, written):
        assert message.message == original
    assert reader.damage is None
    assert reader.message_count == len(written)
    assert reader.start_ns == written[0][1]
    assert reader.end_ns == written[-1][1]


def test_topics_in_channel_order_with_types_counts_and_qos(tmp_path: Path):
    path = tmp_path / "samples.mcap"
    write_samples(path, repeats=3)
    topics = BagReader(path).topics()
    assert [topic.name for topic in topics] == [topic for topic, _ in sample_messages()]
    by_name = {topic.name: topic for topic in topics}
    assert by_name["/cam0/pose2d"].type_name == "sensor_msgs/msg/PointCloud2"
    assert by_name["/diagnostics"].type_name == "diagnostic_msgs/msg/DiagnosticArray"
    assert all(topic.message_count == 3 for topic in topics)
    (latched,) = by_name["/epipose/extrinsics"].qos_profiles
    assert (latched.reliability, latched.durability, latched.depth) == (
        "reliable",
        "transient_local",
        1,
    )
    (default,) = by_name["/cam0/image_raw"].qos_profiles
    assert (default.reliability, default.durability) == ("reliable", "volatile")


def test_raw_reading_gives_the_cdr_bytes(tmp_path: Path):
    # Compared with what mcap reads, not with a fresh serialization: rclpy leaves CDR padding
    # bytes uninitialized (a Marker serializes differently each time).
    path = tmp_path / "samples.mcap"
    written = write_samples(path, repeats=1)
    raw = list(BagReader(path).messages(raw=True))
    with open(path, "rb") as stream:
        stored = [message.data for _, _, message in make_reader(stream).iter_messages()]
    assert [m.message for m in raw] == stored
    assert [deserialize_message(m.message, type(o)) for m, (_, _, o) in zip(raw, written)] == [
        o for _, _, o in written
    ]


def test_topic_selection(tmp_path: Path):
    path = tmp_path / "samples.mcap"
    write_samples(path)
    read = list(BagReader(path).messages(topics=["/cam0/camera_info", "/diagnostics"]))
    assert [m.topic for m in read] == ["/cam0/camera_info", "/diagnostics"] * 2


def test_mcap_ros2_decoder_reads_every_message(tmp_path: Path):
    path = tmp_path / "samples.mcap"
    written = write_samples(path)
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        decoded = list(reader.iter_decoded_messages())
    assert len(decoded) == len(written)
    for (schema, channel, message, value), (topic, log_time, original) in zip(decoded, written):
        assert channel.topic == topic
        assert channel.message_encoding == "cdr"
        assert schema.encoding == "ros2msg"
        assert message.log_time == log_time
        assert_same_fields(original, value, topic)


def test_rosbags_reads_the_bare_mcap_file(tmp_path: Path):
    from rosbags.highlevel import AnyReader

    path = tmp_path / "samples.mcap"
    written = write_samples(path)
    with AnyReader([path]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {
            topic: f"{type(m).__module__.split('.')[0]}/msg/{type(m).__name__}"
            for topic, m in sample_messages()
        }
        read = [
            (c.topic, t, reader.deserialize(data, c.msgtype)) for c, t, data in reader.messages()
        ]
        latched = next(c for c in reader.connections if c.topic == "/epipose/extrinsics")
        assert latched.ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
    assert len(read) == len(written)
    for (topic, log_time, value), (expected_topic, expected_time, original) in zip(read, written):
        assert (topic, log_time) == (expected_topic, expected_time)
        assert_same_fields(original, value, topic)


def test_rosbag2_file_metadata_record(tmp_path: Path):
    path = tmp_path / "samples.mcap"
    write_samples(path, repeats=2)
    with open(path, "rb") as stream:
        records = list(make_reader(stream).iter_metadata())
    (record,) = [r for r in records if r.name == "rosbag2"]
    metadata = yaml.safe_load(record.metadata["serialized_metadata"])
    assert metadata["version"] == 9
    assert metadata["storage_identifier"] == "mcap"
    assert metadata["message_count"] == 14
    assert metadata["duration"]["nanoseconds"] == 106_000_000
    topics = {t["topic_metadata"]["name"]: t for t in metadata["topics_with_message_count"]}
    extrinsics = topics["/epipose/extrinsics"]
    assert extrinsics["message_count"] == 2
    assert extrinsics["topic_metadata"]["type"] == "geometry_msgs/msg/PoseArray"
    profiles = qos_profiles_from_yaml(extrinsics["topic_metadata"]["offered_qos_profiles"])
    assert profiles[0].durability == "transient_local"


def test_written_bytes_need_a_type_name(tmp_path: Path):
    with BagWriter(tmp_path / "x.mcap") as writer:
        with pytest.raises(ValueError, match="type_name"):
            writer.write("/chatter", b"\x00\x01\x00\x00", 1)
        with pytest.raises(ValueError, match="already recorded"):
            writer.write("/chatter", String(data="a"), 1)
            writer.write("/chatter", Header(), 2)


# ---------------------------------------------------------------- the stored definitions and QoS


def test_message_definition_is_laid_out_as_rosbag2_does():
    text = message_definition("sensor_msgs/msg/PointCloud2")
    assert text is not None
    top, *nested = text.split("\n" + "=" * 80 + "\n")
    assert "PointField[] fields" in top and "std_msgs/Header header" in top
    names = [block.splitlines()[0] for block in nested]
    assert names == [
        "MSG: sensor_msgs/PointField",
        "MSG: std_msgs/Header",
        "MSG: builtin_interfaces/Time",
    ]
    assert "int32 sec" in nested[-1]


def test_qos_yaml_is_rosbag2_jazzy_layout_and_round_trips():
    profile = OfferedQoS(depth=1, durability="transient_local")
    text = qos_profiles_to_yaml([profile])
    assert text.splitlines()[:4] == [
        "- history: keep_last",
        "  depth: 1",
        "  reliability: reliable",
        "  durability: transient_local",
    ]
    assert "  deadline:\n    sec: 9223372036\n    nsec: 854775807" in text
    assert text.rstrip().endswith("avoid_ros_namespace_conventions: false")
    assert qos_profiles_from_yaml(text) == (profile,)


def test_qos_yaml_of_older_bags_with_integer_policies():
    text = (
        "- history: 3\n  depth: 0\n  reliability: 2\n  durability: 1\n"
        "  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n"
        "  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: 1\n"
        "  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n"
        "  avoid_ros_namespace_conventions: false\n"
    )
    (profile,) = qos_profiles_from_yaml(text)
    assert (profile.history, profile.reliability, profile.durability, profile.liveliness) == (
        "unknown",
        "best_effort",
        "transient_local",
        "automatic",
    )
    qos = profile.to_qos_profile()
    assert qos.durability == DurabilityPolicy.TRANSIENT_LOCAL and qos.depth == 10
    assert qos_profiles_from_yaml("") == () and qos_profiles_from_yaml("{not: [yaml") == ()


# ---------------------------------------------------------------- damaged files


def _many_chunks(path: Path, count: int = 60) -> list[bytes]:
    """A bag of ``count`` 1.5 kB images in chunks of ~4 kB; returns their CDR bytes."""
    rng = np.random.default_rng(3)
    payloads = []
    with BagWriter(path, chunk_size=4096) as writer:
        extrinsics = serialize_message(PoseArray(poses=[Pose()]))
        writer.write(
            "/epipose/extrinsics", extrinsics, 999_000_000, "geometry_msgs/PoseArray", LATCHED
        )
        payloads.append(extrinsics)
        for index in range(count):
            image = Image(
                header=_header(index),
                height=1,
                width=1500,
                encoding="mono8",
                step=1500,
                data=rng.integers(0, 255, 1500, dtype=np.uint8).tobytes(),
            )
            # Written as bytes: a second serialization may differ in its padding bytes.
            payload = serialize_message(image)
            writer.write(
                "/cam0/image_raw", payload, 1_000_000_000 + index * 33_000_000, "sensor_msgs/Image"
            )
            payloads.append(payload)
    return payloads


def _chunk_indexes(path: Path) -> list[Any]:
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    return sorted(summary.chunk_indexes, key=lambda index: index.chunk_start_offset)


def _messages_before(path: Path, chunk: Any) -> int:
    """How many messages precede ``chunk`` (log times increase through these bags)."""
    with open(path, "rb") as stream:
        times = [message.log_time for _, _, message in make_reader(stream).iter_messages()]
    return sum(1 for log_time in times if log_time < chunk.message_start_time)


def test_file_cut_off_mid_chunk_yields_the_complete_chunks_then_says_where(tmp_path: Path):
    path = tmp_path / "cut.mcap"
    payloads = _many_chunks(path)
    chunks = _chunk_indexes(path)
    assert len(chunks) >= 10
    late = chunks[-3]
    before = _messages_before(path, late)
    assert 0 < before < len(payloads)
    data = path.read_bytes()
    cut = late.chunk_start_offset + late.chunk_length // 2
    path.write_bytes(data[:cut])

    reader = BagReader(path)
    assert not reader.complete
    read = []
    with pytest.raises(BagError) as caught:
        for message in reader.messages(raw=True):
            read.append(message.message)
    assert read == payloads[:before]
    error = caught.value
    assert (error.kind, error.offset, error.messages_read) == (
        "truncated",
        late.chunk_start_offset,
        before,
    )
    assert str(error).startswith(f"{path}: truncated at byte {late.chunk_start_offset} of {cut}")
    assert str(error).endswith(
        f"after {before} complete messages; re-record or use the {before} messages"
    )


def test_cut_off_file_without_strict_records_the_damage(tmp_path: Path):
    path = tmp_path / "cut.mcap"
    payloads = _many_chunks(path)
    late = _chunk_indexes(path)[-2]
    before = _messages_before(path, late)
    path.write_bytes(path.read_bytes()[: late.chunk_start_offset + 20])
    reader = BagReader(path)
    read = list(reader.messages(raw=True, strict=False))
    assert [m.message for m in read] == payloads[:before]
    assert reader.damage is not None and reader.damage.kind == "truncated"
    topics = {topic.name: topic.message_count for topic in reader.topics()}
    assert topics == {"/epipose/extrinsics": 1, "/cam0/image_raw": len(read) - 1}
    with pytest.raises(BagError, match="truncated at byte"):
        describe_bag(path)


def test_corrupt_chunk_is_reported_with_its_offset(tmp_path: Path):
    path = tmp_path / "corrupt.mcap"
    payloads = _many_chunks(path)
    chunk = _chunk_indexes(path)[4]
    data = bytearray(path.read_bytes())
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle : middle + 16] = bytes(16)
    path.write_bytes(bytes(data))
    reader = BagReader(path)
    assert reader.complete  # the summary is intact; only reading the chunk finds the damage
    with pytest.raises(BagError) as caught:
        read = [m.message for m in reader.messages(raw=True)]
    assert caught.value.kind == "corrupt"
    assert caught.value.offset == chunk.chunk_start_offset
    assert f"corrupt at byte {chunk.chunk_start_offset}" in str(caught.value)
    read = list(reader.messages(raw=True, strict=False))
    assert [m.message for m in read] == payloads[: caught.value.messages_read]
    with pytest.raises(BagError, match="corrupt"):
        describe_bag(path)


def test_a_flushed_file_is_readable_while_still_open(tmp_path: Path):
    """What a kill leaves behind: chunks flushed so far, no summary."""
    path = tmp_path / "open.mcap"
    writer = BagWriter(path)
    for index in range(5):
        writer.write("/chatter", String(data=f"hello {index}"), 1_000 + index)
    writer.flush()
    writer.write("/chatter", String(data="not flushed"), 2_000)
    snapshot = tmp_path / "killed.mcap"
    snapshot.write_bytes(path.read_bytes())
    writer.close()

    reader = BagReader(snapshot)
    read = [m.message.data for m in reader.messages(strict=False)]
    assert read == [f"hello {index}" for index in range(5)]
    assert reader.damage is not None
    assert "after 5 complete messages; re-record or use the 5 messages" in str(reader.damage)
    assert [m.message.data for m in BagReader(path).messages()][-1] == "not flushed"


@pytest.mark.parametrize(
    ("content", "expected"),
    [(b"PK\x03\x04 a zip file", "not an MCAP file (starts with"), (b"", "empty file")],
)
def test_a_file_that_is_not_mcap(tmp_path: Path, content: bytes, expected: str):
    path = tmp_path / "notes.mcap"
    path.write_bytes(content)
    with pytest.raises(BagError) as caught:
        BagReader(path)
    assert caught.value.kind == "not_mcap"
    assert expected in str(caught.value)
    assert str(caught.value).startswith(f"{path}: ")
    with pytest.raises(BagError, match="not an MCAP file"):
        describe_bag(path)


def test_a_missing_file(tmp_path: Path):
    with pytest.raises(BagError, match="no such file") as caught:
        BagReader(tmp_path / "nothing.mcap")
    assert caught.value.kind == "missing"


def test_unknown_message_type_is_named_before_reading(tmp_path: Path):
    path = tmp_path / "foreign.mcap"
    with BagWriter(path) as writer:
        writer.write("/chatter", String(data="hi"), 1)
        writer.write("/foreign", b"\x00\x01\x00\x00\x05\x00\x00\x00", 2, type_name="foo_msgs/Bar")
    reader = BagReader(path)
    assert reader.topics()[1].type_name == "foo_msgs/msg/Bar"
    with pytest.raises(BagError, match="topic /foreign has type foo_msgs/msg/Bar") as caught:
        next(reader.messages())
    assert caught.value.kind == "unknown_type"
    assert [m.topic for m in reader.messages(raw=True)] == ["/chatter", "/foreign"]
    assert [m.message.data for m in reader.messages(topics=["/chatter"])] == ["hi"]


# ---------------------------------------------------------------- bag info


def test_describe_bag(tmp_path: Path):
    path = tmp_path / "info.mcap"
    with BagWriter(path) as writer:
        writer.write("/epipose/extrinsics", PoseArray(), 1_700_000_000_000_000_000, qos=LATCHED)
        for index in range(11):
            writer.write(
                "/cam0/camera_info", CameraInfo(), 1_700_000_000_000_000_000 + index * 100_000_000
            )
    text = describe_bag(path)
    lines = text.splitlines()
    assert lines[0] == f"path:      {path}"
    assert "size:" in text and "KiB" in text
    assert "profile ros2" in text
    assert "duration:  1.000 s" in text
    assert "start:     2023-11-14 22:13:20.000 UTC (1700000000.000000000)" in text
    assert "end:       2023-11-14 22:13:21.000 UTC (1700000001.000000000)" in text
    assert "messages:  12" in text
    info_line = next(line for line in lines if "/cam0/camera_info" in line)
    assert "sensor_msgs/msg/CameraInfo" in info_line
    assert "11 msgs" in info_line and "10.00 Hz" in info_line
    extrinsics_line = next(line for line in lines if "/epipose/extrinsics" in line)
    assert "1 msgs" in extrinsics_line and "- Hz" in extrinsics_line
    assert "reliable/transient_local" in extrinsics_line
