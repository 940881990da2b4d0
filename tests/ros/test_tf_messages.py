"""tf2_msgs/msg/TFMessage as tools/build_interfaces.py builds it: latched over real DDS, with
the upstream type name and hash, and its CDR bytes decoded by rosbags and by mcap's decoder.

The Makefile builds tf2_msgs into the venv, so its absence is a failure here, not a skip."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from geometry_msgs.msg import Quaternion, TransformStamped, Vector3
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from ros_fixtures import RosHarness, wait_for
from rosbags.typesys import Stores, get_typestore

from epipose_ros.bag import message_definition

TYPE_NAME = "tf2_msgs/msg/TFMessage"
LATCHED = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)


@pytest.fixture(scope="module")
def tf_message_class() -> type:
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError as error:
        pytest.fail(
            f"tf2_msgs is not built in {sys.prefix} ({error}): run `make venv` or "
            f"`{sys.executable} tools/build_interfaces.py`",
            pytrace=False,
        )
    return TFMessage


def _transform(child: str, translation: tuple, rotation: tuple, stamp_ns: int) -> Any:
    x, y, z, w = np.asarray(rotation, dtype=float) / np.linalg.norm(rotation)
    transform = TransformStamped(child_frame_id=child)
    transform.header.frame_id = "world"
    transform.header.stamp.sec, transform.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    transform.transform.translation = Vector3(x=translation[0], y=translation[1], z=translation[2])
    transform.transform.rotation = Quaternion(x=x, y=y, z=z, w=w)
    return transform


@pytest.fixture
def sample(tf_message_class: type) -> Any:
    """Two cameras' optical frames, with rotations that are not the identity."""
    return tf_message_class(
        transforms=[
            _transform(
                "cam0_optical_frame",
                (0.5, -1.25, 2.0),
                (0.1, -0.7, 0.2, 0.6),
                1_700_000_000_123_456_789,
            ),
            _transform(
                "cam1_optical_frame",
                (-3.0, 0.25, 1.5),
                (-0.5, 0.5, -0.5, 0.5),
                1_700_000_001_000_000_001,
            ),
        ]
    )


def _fields(message: Any) -> list[tuple]:
    """The values of a TFMessage, read by attribute name (rclpy, rosbags and mcap agree)."""
    rows = []
    for transform in message.transforms:
        translation, rotation = transform.transform.translation, transform.transform.rotation
        rows.append(
            (
                transform.header.stamp.sec,
                transform.header.stamp.nanosec,
                transform.header.frame_id,
                transform.child_frame_id,
                (translation.x, translation.y, translation.z),
                (rotation.x, rotation.y, rotation.z, rotation.w),
            )
        )
    return rows


@pytest.fixture
def two_processes_worth() -> Iterator[tuple[RosHarness, RosHarness]]:
    """Two contexts of their own (two DDS participants), as a publisher and a later viewer."""
    publisher_side = RosHarness()
    subscriber_side = RosHarness()
    try:
        yield publisher_side, subscriber_side
    finally:
        subscriber_side.close()
        publisher_side.close()


def test_latched_tf_static_reaches_a_later_subscriber_over_dds(
    tf_message_class: type, sample: Any, two_processes_worth: tuple[RosHarness, RosHarness]
):
    publisher_side, subscriber_side = two_processes_worth
    publisher = publisher_side.node("calibration").create_publisher(
        tf_message_class, "/tf_static", LATCHED
    )
    publisher.publish(sample)

    received = []
    viewer = subscriber_side.node("viewer")
    viewer.create_subscription(tf_message_class, "/tf_static", received.append, LATCHED)
    assert wait_for(lambda: received), "the latched TFMessage never arrived"
    assert received[0] == sample
    assert _fields(received[0]) == _fields(sample)

    assert wait_for(lambda: viewer.get_publishers_info_by_topic("/tf_static"))
    (offer,) = viewer.get_publishers_info_by_topic("/tf_static")
    assert offer.topic_type == TYPE_NAME
    # The hash of ros2/geometry2's definition: an apt ROS, RViz or Foxglove sees the same type.
    expected_hash = get_typestore(Stores.ROS2_JAZZY).hash_rihs01(TYPE_NAME)
    assert str(offer.topic_type_hash) == expected_hash
    assert offer.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL


def test_cdr_bytes_decode_in_rosbags_and_mcap(tf_message_class: type, sample: Any):
    data = serialize_message(sample)
    assert deserialize_message(data, tf_message_class) == sample

    typestore = get_typestore(Stores.ROS2_JAZZY)
    decoded = typestore.deserialize_cdr(data, TYPE_NAME)
    assert _fields(decoded) == _fields(sample)
    # And back: rosbags' bytes (padding aside, which Fast CDR leaves uninitialised) in rclpy.
    rewritten = bytes(typestore.serialize_cdr(decoded, TYPE_NAME))
    assert deserialize_message(rewritten, tf_message_class) == sample

    definition = message_definition(TYPE_NAME)
    assert definition is not None, "share/tf2_msgs/msg/TFMessage.msg is not installed"
    assert "MSG: geometry_msgs/TransformStamped" in definition
    schema = Schema(id=1, name=TYPE_NAME, encoding="ros2msg", data=definition.encode())
    decoder = DecoderFactory().decoder_for("cdr", schema)
    assert _fields(decoder(data)) == _fields(sample)


def test_ament_index_finds_the_definition(tf_message_class: type, monkeypatch: pytest.MonkeyPatch):
    from ament_index_python.packages import get_package_share_directory

    # <prefix>/lib/python3.X/site-packages/tf2_msgs/msg/_tf_message.py: the prefix it lies in
    prefix = Path(sys.modules[tf_message_class.__module__].__file__).parents[5]
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    share = Path(get_package_share_directory("tf2_msgs"))
    assert (
        (share / "msg" / "TFMessage.msg")
        .read_text()
        .strip()
        .endswith("geometry_msgs/TransformStamped[] transforms")
    )
