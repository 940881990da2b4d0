"""``BagPlayer``: publishes a bag's messages on their topics, like ``ros2 bag play``.

Each topic is published with its recorded type and the QoS its recorded publishers offered: best
effort only if every recorded publisher was best effort, transient local if any was (a transient
local, reliable publisher also serves volatile and best-effort subscribers, so these are the
offers that lose no subscriber), keep-last 10 like rosbag2. A topic recorded without offers gets
reliable, volatile, depth 10.

Timing follows the recorded log times divided by ``rate``. With a ``pace`` hook the player does
not sleep at all: it calls ``pace(log_time_ns, topic)`` before each publish and lets the hook
decide when to go on (the offline pipeline moves in lockstep with a slow detector that way).
``clock=True`` publishes rosgraph_msgs/Clock on /clock for nodes with ``use_sim_time``: the log
time of each message just before it, and between messages ``clock_hz`` ticks of the scaled bag
time, so that sim-time timers keep running through gaps.

Messages are published as the recorded CDR bytes, never deserialized: what a subscriber gets is
byte for byte what was recorded.
"""

from __future__ import annotations

import argparse
import os
import threading
import time
from collections.abc import Callable, Iterable, Sequence

import rclpy
import rclpy.logging
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from rclpy.utilities import remove_ros_args
from rosgraph_msgs.msg import Clock

from epipose_ros.bag import BagError, BagReader, OfferedQoS, message_class
from epipose_ros.spin import end_process, ended_by_shutdown

__all__ = ["BagPlayer", "main", "playback_qos"]

Pace = Callable[[int, str], None]
_NS_PER_S = 1_000_000_000


def playback_qos(profiles: Sequence[OfferedQoS]) -> QoSProfile:
    """The QoS to publish a topic with, from its recorded publishers' offers."""
    qos = QoSProfile(depth=10)
    if profiles and all(profile.reliability == "best_effort" for profile in profiles):
        qos.reliability = ReliabilityPolicy.BEST_EFFORT
    if any(profile.durability == "transient_local" for profile in profiles):
        qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
    return qos


class BagPlayer(Node):
    """Publishes a bag; call :meth:`play` (blocking) or :meth:`start` (a thread), :meth:`stop`.

    ``topics`` selects topics by name (all by default; a name not in the bag is a ValueError).
    The publishers exist from construction on, so subscribers can be matched before playing;
    ``start_delay_s`` waits that long in :meth:`play` first, for subscribers that discover
    topics by polling (the recorder does, every 0.5 s).
    """

    def __init__(
        self,
        bag_path: str | os.PathLike[str],
        *,
        rate: float = 1.0,
        loop: bool = False,
        clock: bool = False,
        clock_hz: float = 40.0,
        topics: Iterable[str] | None = None,
        pace: Pace | None = None,
        start_delay_s: float = 0.0,
        node_name: str = "epipose_bag_player",
        **node_options: object,
    ):
        if not rate > 0:
            raise ValueError(f"rate must be positive, got {rate}")
        if clock and not clock_hz > 0:
            raise ValueError(f"clock_hz must be positive, got {clock_hz}")
        # The bag is checked before the node exists, so that a bad bag leaves no node behind.
        self._reader = BagReader(bag_path)
        recorded = {topic.name: topic for topic in self._reader.topics()}
        if topics is None:
            selected = list(recorded)
        else:
            selected = list(dict.fromkeys([topics] if isinstance(topics, str) else topics))
            missing = [name for name in selected if name not in recorded]
            if missing:
                raise ValueError(
                    f"{bag_path}: no topic {', '.join(missing)} in the bag; it has "
                    f"{', '.join(recorded) or 'no topics'}"
                )
        classes = {}
        for name in selected:
            try:
                classes[name] = message_class(recorded[name].type_name)
            except (LookupError, ValueError) as error:
                raise BagError(
                    f"{bag_path}: cannot play {name} ({error})",
                    path=str(bag_path),
                    kind="unknown_type",
                ) from None
        super().__init__(node_name, **node_options)  # type: ignore[arg-type]
        self.rate = float(rate)
        self.loop = loop
        self._clock_period_s = 1.0 / clock_hz
        self._pace = pace
        self.start_delay_s = max(0.0, float(start_delay_s))
        self._topic_publishers: dict[str, Publisher] = {}
        for name, cls in classes.items():
            info = recorded[name]
            qos = playback_qos(info.qos_profiles)
            self._topic_publishers[name] = self.create_publisher(cls, name, qos)
            self.get_logger().debug(
                f"publishing {name} ({info.type_name}, {info.message_count} messages, "
                f"{qos.reliability.short_key}/{qos.durability.short_key})"
            )
        self._clock_publisher = (
            self.create_publisher(Clock, "/clock", QoSProfile(depth=1)) if clock else None
        )
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._playing = threading.Lock()
        self.published = 0
        self.finished: Future = Future()
        self.error: BaseException | None = None

    @property
    def topics(self) -> list[str]:
        """The topics this player publishes."""
        return list(self._topic_publishers)

    @property
    def is_playing(self) -> bool:
        """Whether :meth:`play` is running (in this thread or the player's own)."""
        return self._playing.locked()

    def play(self) -> int:
        """Publish the bag (forever if ``loop``) and return how many messages were published.

        A damaged bag plays up to the damage and then logs what happened. Returns early, with
        the count so far, once :meth:`stop` is called.
        """
        if not self._playing.acquire(blocking=False):
            raise RuntimeError("this player is already playing")
        try:
            if self.start_delay_s and self._stop.wait(self.start_delay_s):
                return self.published
            while not self._stop.is_set():
                published = self._play_once()
                if not self.loop or published == 0:
                    break
            return self.published
        finally:
            self._playing.release()

    def start(self) -> threading.Thread:
        """Play in a daemon thread; :attr:`finished` completes with the count (or the error)."""
        if self._thread is not None and self._thread.is_alive():
            raise RuntimeError("this player is already playing")
        self._thread = threading.Thread(
            target=self._play_in_thread, name="bag_player", daemon=True
        )
        self._thread.start()
        return self._thread

    def stop(self) -> None:
        """Stop playing soon (for good): at the next message, or out of a sleep at once."""
        self._stop.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the playing thread; True once it has ended."""
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def destroy_node(self) -> None:
        """Stop playing (waiting 2 s at most for the thread), then destroy the node."""
        self.stop()
        self.wait(2.0)
        super().destroy_node()

    def _play_in_thread(self) -> None:
        try:
            count = self.play()
        except BaseException as error:  # noqa: BLE001 - handed to whoever waits on it
            self.error = error
            self.get_logger().error(f"playback failed: {error}")
            self.finished.set_exception(error)
            return
        self.finished.set_result(count)

    def _play_once(self) -> int:
        """One pass over the bag; returns the messages published in it."""
        published = 0
        bag_start: int | None = None
        wall_start = 0.0
        clock_ns = -1
        messages = self._reader.messages(self._topic_publishers, raw=True, strict=False)
        for message in messages:
            if self._stop.is_set():
                break
            if self._pace is not None:
                self._pace(message.log_time_ns, message.topic)
                if self._stop.is_set():
                    # Stopped while the hook waited: this message is not wanted any more.
                    break
            else:
                if bag_start is None:
                    bag_start, wall_start = message.log_time_ns, time.monotonic()
                due = wall_start + (message.log_time_ns - bag_start) / _NS_PER_S / self.rate
                if not self._sleep_until(due, bag_start, wall_start, message.log_time_ns):
                    break
            if self._clock_publisher is not None and message.log_time_ns > clock_ns:
                clock_ns = message.log_time_ns
                self._publish_clock(clock_ns)
            self._topic_publishers[message.topic].publish(message.message)
            published += 1
            self.published += 1
        if self._reader.damage is not None:
            self.get_logger().error(f"{self._reader.damage}; played what came before")
        return published

    def _sleep_until(self, due: float, bag_start: int, wall_start: float, until_ns: int) -> bool:
        """Sleep to ``due`` (monotonic seconds), ticking /clock; False when stopped."""
        while True:
            remaining = due - time.monotonic()
            if remaining <= 0:
                return True
            if self._clock_publisher is None:
                return not self._stop.wait(remaining)
            if self._stop.wait(min(remaining, self._clock_period_s)):
                return False
            elapsed_ns = int((time.monotonic() - wall_start) * self.rate * _NS_PER_S)
            self._publish_clock(min(bag_start + elapsed_ns, until_ns))

    def _publish_clock(self, nanoseconds: int) -> None:
        message = Clock()
        message.clock.sec = nanoseconds // _NS_PER_S
        message.clock.nanosec = nanoseconds % _NS_PER_S
        assert self._clock_publisher is not None
        self._clock_publisher.publish(message)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="player", description="publish the messages of an MCAP bag on their topics"
    )
    parser.add_argument("bag", help="the .mcap file")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor")
    parser.add_argument("--loop", action="store_true", help="play again and again")
    parser.add_argument(
        "--clock",
        type=float,
        nargs="?",
        const=40.0,
        default=None,
        metavar="HZ",
        help="publish /clock (rosgraph_msgs/Clock), HZ ticks a second between messages (40)",
    )
    parser.add_argument("--topics", nargs="+", default=None, help="play only these topics")
    parser.add_argument(
        "--delay", type=float, default=0.0, help="seconds to wait before the first message"
    )
    return parser


def main(args: Sequence[str] | None = None) -> None:
    """``ros2 run epipose_ros player BAG [--rate R] [--loop] [--clock [HZ]] [--topics T ...]``.

    ``args`` is a whole command line, program name first (``sys.argv`` when None).
    """
    arguments = _parser().parse_args(remove_ros_args(args)[1:])
    rclpy.init(args=None if args is None else list(args))
    player = None
    failure = None
    try:
        with ended_by_shutdown():
            player = BagPlayer(
                arguments.bag,
                rate=arguments.rate,
                loop=arguments.loop,
                clock=arguments.clock is not None,
                clock_hz=arguments.clock or 40.0,
                topics=arguments.topics,
                start_delay_s=arguments.delay,
            )
            player.get_logger().info(
                f"playing {arguments.bag} at rate {arguments.rate}: {', '.join(player.topics)}"
            )
            player.start()
            rclpy.spin_until_future_complete(player, player.finished)
            if player.finished.done() and player.error is None:
                player.get_logger().info(f"published {player.published} messages")
            failure = player.error
    except (BagError, ValueError) as error:
        failure = error
        rclpy.logging.get_logger("epipose_bag_player").error(str(error))
    finally:
        if player is not None:
            player.destroy_node()
        rclpy.try_shutdown()
    end_process(0 if failure is None else 1)


if __name__ == "__main__":
    main()
