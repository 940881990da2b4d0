"""``BagRecorder``: records topics into an MCAP bag, like ``ros2 bag record``.

Topics are found by polling the graph (every ``discovery_period_s``), so a topic that appears
later is recorded from then on; with no topic list every topic is recorded except /rosout,
/parameter_events and hidden ones (a ``/_`` segment), which are recorded only when named.

The subscription's QoS is chosen from what the publishers offer, as rosbag2 does: a reliable
subscription does not match a best-effort publisher, and a transient-local one does not match a
volatile publisher, so it is best effort if any publisher is, and transient local only if all
are (which is what brings in the latched message of, say, the extrinsics). The offers go into
the bag, so that a replay offers the same.

Subscriptions are raw: the CDR bytes go straight into the file, with the middleware's receive
time as log time and the publisher's send time as publish time (with ``use_sim_time`` the node's
clock gives the log time, as in rosbag2). The writer finishes a chunk every ``flush_period_s`` at
the latest, so a recorder killed without warning loses at most that much; SIGINT and SIGTERM
close the file properly and lose nothing.

A write that fails (a full disk, a file size limit) is logged as an error naming the topic and
the cause, and from then on nothing more is written to the file (a half-written chunk would
make what follows it unreadable, and the writer would keep the unwritten chunk in memory): the
chunks finished before stay on disk and readable, every message not recorded is counted per
topic (:attr:`write_errors`, logged at most every 5 s), and the process ends with status 1 so
that a script notices the recording is incomplete.
"""

from __future__ import annotations

import argparse
import os
import threading
import time
from collections.abc import Iterable, Sequence
from functools import partial

import rclpy
import rclpy.logging
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription
from rclpy.topic_endpoint_info import TopicEndpointInfo
from rclpy.utilities import remove_ros_args

from epipose_ros.bag import DEFAULT_CHUNK_SIZE, BagWriter, OfferedQoS, message_class
from epipose_ros.spin import end_process
from epipose_ros.stop_signals import stop_on_signals

__all__ = ["EXCLUDED_BY_DEFAULT", "BagRecorder", "main", "subscription_qos"]

EXCLUDED_BY_DEFAULT = frozenset(("/rosout", "/parameter_events"))
_DRAIN_S = 0.25


def subscription_qos(offers: Sequence[QoSProfile], depth: int = 100) -> QoSProfile:
    """A subscription QoS that matches every publisher offering one of ``offers``."""
    qos = QoSProfile(depth=depth)
    if any(offer.reliability != ReliabilityPolicy.RELIABLE for offer in offers):
        qos.reliability = ReliabilityPolicy.BEST_EFFORT
    if offers and all(offer.durability == DurabilityPolicy.TRANSIENT_LOCAL for offer in offers):
        qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
    return qos


def _hidden(topic: str) -> bool:
    return any(part.startswith("_") for part in topic.split("/"))


class BagRecorder(Node):
    """Records ``topics`` (all by default) into ``output``; :meth:`close` finishes the file.

    ``queue_depth`` is the subscriptions' keep-last depth: enough to ride out a burst while
    the executor is busy with another topic.
    """

    def __init__(
        self,
        output: str | os.PathLike[str],
        topics: Iterable[str] | None = None,
        *,
        discovery_period_s: float = 0.5,
        flush_period_s: float = 1.0,
        queue_depth: int = 100,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        node_name: str = "epipose_bag_recorder",
        **node_options: object,
    ):
        super().__init__(node_name, **node_options)  # type: ignore[arg-type]
        self._requested = (
            None
            if topics is None
            else {name if name.startswith("/") else f"/{name}" for name in topics}
        )
        if self._requested is not None and not self._requested:
            self._requested = None
        self._queue_depth = queue_depth
        self._use_sim_time = bool(self.get_parameter("use_sim_time").value)
        try:
            self._writer = BagWriter(output, chunk_size=chunk_size, compression=compression)
        except BaseException:
            super().destroy_node()
            raise
        self._topic_subscriptions: dict[str, Subscription] = {}
        self._write_errors: dict[str, int] = {}
        self._last_write_error = ""
        self._writing_failed = False
        self._skipped: set[str] = set()
        self._stopped: frozenset[str] = frozenset()
        self._lock = threading.Lock()
        self._closed = False
        self._discovery_timer = self.create_timer(discovery_period_s, self.discover)
        self._flush_timer = self.create_timer(flush_period_s, self._flush)
        what = "all topics" if self._requested is None else ", ".join(sorted(self._requested))
        self.get_logger().info(f"recording {what} into {output}")
        self.discover()

    @property
    def path(self) -> str:
        """The bag being written."""
        return str(self._writer.path)

    @property
    def recorded_topics(self) -> list[str]:
        """The topics subscribed to so far."""
        with self._lock:
            return list(self._topic_subscriptions)

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written per topic so far."""
        return self._writer.topic_counts

    @property
    def write_errors(self) -> dict[str, int]:
        """Topic (or '(flush)', '(close)') -> writes that failed; empty when all went well."""
        with self._lock:
            return dict(self._write_errors)

    def _write_failed(self, what: str, error: Exception | None) -> None:
        """Count a write that failed (``error``) or was not tried since one failed (None)."""
        with self._lock:
            first = not self._writing_failed
            self._writing_failed = True
            self._write_errors[what] = self._write_errors.get(what, 0) + 1
            total = sum(self._write_errors.values())
            if error is not None and first:
                self._last_write_error = f"{type(error).__name__}: {error}"
        if first:
            self.get_logger().error(
                f"could not write {what} to {self.path}: {self._last_write_error}; recording "
                "stops here, what was written before stays in the file"
            )
        else:
            self.get_logger().error(
                f"{total} message(s) not recorded since the write error "
                f"({self._last_write_error})",
                throttle_duration_sec=5,
            )

    def _flush(self) -> None:
        if self._writing_failed:
            return
        try:
            self._writer.flush()
        except OSError as error:
            self._write_failed("(flush)", error)

    def stop_recording(self, topics: Iterable[str]) -> None:
        """Record nothing more on ``topics``; what they brought so far stays in the file."""
        # Messages are dropped in the callback: destroying a subscription under a spinning
        # executor from another thread is not safe in rclpy.
        self._stopped = self._stopped | {t if t.startswith("/") else f"/{t}" for t in topics}

    def discover(self) -> None:
        """Subscribe to every wanted topic that has publishers and no subscription yet."""
        with self._lock:
            if self._closed:
                return
            for topic, types in self.get_topic_names_and_types():
                if topic in self._topic_subscriptions or topic in self._skipped:
                    continue
                if not self._wanted(topic):
                    continue
                publishers = self.get_publishers_info_by_topic(topic)
                if not publishers:
                    # Only subscribers so far: nothing to record, and no offer to match yet.
                    continue
                self._subscribe(topic, types, publishers)

    def _wanted(self, topic: str) -> bool:
        if self._requested is not None:
            return topic in self._requested
        return topic not in EXCLUDED_BY_DEFAULT and not _hidden(topic)

    def _subscribe(
        self, topic: str, types: Sequence[str], publishers: Sequence[TopicEndpointInfo]
    ) -> None:
        type_name = types[0]
        if len(types) > 1:
            self.get_logger().warning(f"{topic} has several types {types}; recording {type_name}")
        try:
            cls = message_class(type_name)
        except (LookupError, ValueError) as error:
            self._skipped.add(topic)
            self.get_logger().warning(f"not recording {topic}: {error}")
            return
        offers = [info.qos_profile for info in publishers]
        qos = subscription_qos(offers, self._queue_depth)
        self._writer.add_topic(topic, type_name, [OfferedQoS.from_qos_profile(q) for q in offers])
        self._topic_subscriptions[topic] = self.create_subscription(
            cls, topic, partial(self._on_message, topic, type_name), qos, raw=True
        )
        self.get_logger().info(
            f"subscribed to {topic} ({type_name}, {qos.reliability.short_key}/"
            f"{qos.durability.short_key}, {len(publishers)} publisher(s))"
        )

    def _on_message(
        self, topic: str, type_name: str, data: bytes, info: dict[str, int | None]
    ) -> None:
        if self._closed or topic in self._stopped:
            return
        if self._writing_failed:
            self._write_failed(topic, None)
            return
        # The middleware's receive time, as rosbag2 Jazzy records: a busy executor delivers
        # callbacks in bursts, the stamps still say when each message came in. With sim time
        # the node's clock is the bag's time base instead.
        received = info.get("received_timestamp")
        if self._use_sim_time or not received:
            received = self.get_clock().now().nanoseconds
        sent = info.get("source_timestamp") or received
        try:
            self._writer.write(topic, data, received, type_name, publish_time_ns=sent)
        except (OSError, ValueError) as error:
            if self._writer.closed:
                return  # closed between the check and the write: the file is finished
            self._write_failed(topic, error)

    def close(self) -> None:
        """Stop recording and finish the file (summary, index); logs what was recorded."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self.destroy_timer(self._discovery_timer)
            self.destroy_timer(self._flush_timer)
            for subscription in self._topic_subscriptions.values():
                self.destroy_subscription(subscription)
        try:
            self._writer.close()
        except OSError as error:
            self._write_failed("(close)", error)
        counts = self._writer.topic_counts
        detail = ", ".join(f"{topic} {count}" for topic, count in counts.items()) or "no topics"
        errors = self.write_errors
        if not errors:
            self.get_logger().info(
                f"wrote {self._writer.message_count} messages to {self.path} ({detail})"
            )
            return
        listed = ", ".join(f"{what} {count}" for what, count in errors.items())
        self.get_logger().error(
            f"{sum(errors.values())} write(s) failed or not tried ({listed}), the first: "
            f"{self._last_write_error}; of the {self._writer.message_count} messages that "
            f"reached the writer ({detail}), {self.path} holds those of the chunks finished "
            "before it (epipose bag info counts them)"
        )

    def destroy_node(self) -> None:
        """Finish the file (:meth:`close`), then destroy the node."""
        self.close()
        super().destroy_node()


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="recorder", description="record topics into an MCAP bag until SIGINT or SIGTERM"
    )
    parser.add_argument("topics", nargs="*", help="topics to record (default: all)")
    parser.add_argument("-o", "--output", required=True, help="the .mcap file to write")
    parser.add_argument("--flush-period", type=float, default=1.0, help="seconds between chunks")
    parser.add_argument(
        "--compression", choices=("zstd", "lz4", "none"), default="zstd", help="chunk compression"
    )
    return parser


def main(args: Sequence[str] | None = None) -> None:
    """``ros2 run epipose_ros recorder -o bag.mcap [topic ...]``; records until SIGINT/SIGTERM.

    ``args`` is a whole command line, program name first (``sys.argv`` when None).
    """
    arguments = _parser().parse_args(remove_ros_args(args)[1:])
    # Our own handlers, not rclpy's: rclpy's shut the context down from inside the signal, and
    # the final log lines would then fail to reach /rosout. Here the loop notices the request,
    # the file is finished and logged while the context is still up, and then ROS shuts down.
    rclpy.init(
        args=None if args is None else list(args), signal_handler_options=SignalHandlerOptions.NO
    )
    recorder = None
    failed = False
    executor = SingleThreadedExecutor()
    with stop_on_signals() as stop:
        try:
            recorder = BagRecorder(
                arguments.output,
                arguments.topics or None,
                flush_period_s=arguments.flush_period,
                compression=arguments.compression,
            )
            executor.add_node(recorder)
            while not stop.is_set() and rclpy.ok():
                # A short timeout: Python runs signal handlers only between these waits.
                executor.spin_once(timeout_sec=0.1)
            # Take what DDS had already received when the signal came, before closing the file.
            drain_until = time.monotonic() + _DRAIN_S
            while rclpy.ok() and time.monotonic() < drain_until:
                executor.spin_once(timeout_sec=0.02)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            if recorder is not None:
                recorder.close()
                failed = bool(recorder.write_errors)
                executor.remove_node(recorder)
                recorder.destroy_node()
            executor.shutdown()
            rclpy.try_shutdown()
    end_process(1 if failed else 0)


if __name__ == "__main__":
    main()
