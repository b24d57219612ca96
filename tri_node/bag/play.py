"""``tri_node play``: publish a bag's messages over DDS, for machines without ``ros2 bag``.

Each topic is published with the QoS profile its publisher offered when the bag was recorded
(``offered_qos_profiles`` in ``metadata.yaml``), and each message as the serialised bytes the bag
holds (rclpy publishes them without deserialising). Messages go out in log-time order, spaced
as they were recorded (divided by ``--rate``). Topic names are published relative to the
player's namespace (the leading slash of a recorded name is dropped), so ``--ros-args -r
__ns:=/stereo`` moves them all.

The whole bag is read once, every CRC and message count checked, before anything is
published: a bag that fails a check fails with one line and publishes nothing.

Before the first message the player waits, up to ``--wait`` seconds, until every topic of the
bag it plays has a subscriber (``/clock`` is not waited for): DDS discovery takes a moment, and
messages published before it completes are lost.

With ``--clock [HZ]`` it also publishes the bag's time on ``/clock`` (``rosgraph_msgs/Clock``,
``HZ`` = 40 messages per wall second by default, keep last 1, best effort: what ``ros2 bag play
--clock`` does), the time source of nodes run with ``use_sim_time:=true``. The clock stands at
the bag's first log time from the player's start (while it waits for subscribers), runs from
the first played message at ``--rate`` times wall speed (moving to each message's log time as
it is published with ``--rate 0``), goes back to the start for each ``--loop`` and keeps
running after the last message until the player exits. A ``/clock`` topic recorded in the bag
is not played then.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import math
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosReliability

from tri_node.bag import BagError, BagReader, normalize_topic

__all__ = [
    "CLOCK_TOPIC",
    "DEFAULT_CLOCK_HZ",
    "BagPlayer",
    "PlaybackClock",
    "clock_qos",
    "main",
    "message_class",
    "qos_profile",
]

#: Topic of the simulated time (absolute: the time source of every rclpy or rclcpp node reads it).
CLOCK_TOPIC = "/clock"
#: /clock messages per wall second for ``--clock`` without a value (``ros2 bag play``'s default).
DEFAULT_CLOCK_HZ = 40.0


def message_class(msgtype: str) -> Any:
    """Import the rclpy message class of a ROS 2 type name.

    Parameters
    ----------
    msgtype : str
        E.g. ``sensor_msgs/msg/Image``.

    Returns
    -------
    type
        E.g. ``sensor_msgs.msg.Image``.

    Raises
    ------
    ValueError
        If the name is malformed or its package is not installed.
    """
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise ValueError(f"message type must look like pkg/msg/Name, got {msgtype!r}")
    package, _, name = parts
    if not _is_interface_package(package):
        raise ValueError(f"message type {msgtype} is not available in this ROS install")
    try:
        return getattr(importlib.import_module(f"{package}.msg"), name)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"message type {msgtype} is not available in this ROS install") from err


def _is_interface_package(package: str) -> bool:
    """Whether ``package`` is an installed ROS interface package, found without importing it.

    A bag names its message types; importing whatever package a name says would run that
    package's code. Only packages that carry rosidl's C type support next to a ``msg``
    subpackage (what every generated ROS 2 interface package installs) are imported.
    """
    if not package.isidentifier():
        return False
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        return False
    if spec is None or not spec.submodule_search_locations:
        return False
    for location in spec.submodule_search_locations:
        root = Path(location)
        if (root / "msg" / "__init__.py").is_file() and any(
            root.glob(f"{package}_s__rosidl_typesupport_c*")
        ):
            return True
    return False


def qos_profile(profiles: Sequence[Qos]) -> Any:
    """Return the rclpy QoS profile to publish a recorded topic with.

    The first recorded profile is used, as ``ros2 bag play`` does for one publisher: its
    reliability, durability and (keep-last) depth; a history the graph reported as unknown
    becomes keep-last, an unknown depth 10. Deadline, lifespan and liveliness keep rclpy's
    defaults (infinite), which is what the bags record.

    Parameters
    ----------
    profiles : sequence of rosbags.interfaces.Qos
        The topic's offered QoS profiles; empty means rclpy's default (reliable, depth 10).

    Returns
    -------
    rclpy.qos.QoSProfile
        A fresh profile.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if not profiles:
        return QoSProfile(depth=10)
    first = profiles[0]
    keep_all = first.history == QosHistory.KEEP_ALL
    reliability = (
        ReliabilityPolicy.BEST_EFFORT
        if first.reliability == QosReliability.BEST_EFFORT
        else ReliabilityPolicy.RELIABLE
    )
    durability = (
        DurabilityPolicy.TRANSIENT_LOCAL
        if first.durability == QosDurability.TRANSIENT_LOCAL
        else DurabilityPolicy.VOLATILE
    )
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if keep_all else HistoryPolicy.KEEP_LAST,
        depth=first.depth if first.depth > 0 else 10,
        reliability=reliability,
        durability=durability,
    )


def clock_qos() -> Any:
    """Return the QoS profile ``/clock`` is published with.

    rclcpp's ``ClockQoS``, which ``ros2 bag play --clock`` uses: the sensor-data profile with a
    depth of 1 (keep last 1, best effort, volatile). rclpy's time source subscribes with best
    effort and depth 1, so only the newest time counts.

    Returns
    -------
    rclpy.qos.QoSProfile
        A fresh profile.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=1,
        reliability=ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


class PlaybackClock:
    """The bag time a player is at: standing at one instant, or running from one at a rate.

    Parameters
    ----------
    start_ns : int
        Bag time it stands at first (nanoseconds).
    monotonic : callable, optional
        Wall clock (seconds); ``time.monotonic`` by default.
    """

    def __init__(self, start_ns: int, *, monotonic: Callable[[], float] = time.monotonic) -> None:
        self._monotonic = monotonic
        # (bag time at the reference instant ns, wall time of that instant s, speed factor)
        self._state = (int(start_ns), monotonic(), 0.0)

    def hold(self, bag_ns: int) -> None:
        """Stand at ``bag_ns`` (nanoseconds) until told otherwise."""
        self._state = (int(bag_ns), self._monotonic(), 0.0)

    def run(self, bag_ns: int, rate: float, *, wall: float | None = None) -> None:
        """Run from ``bag_ns`` (nanoseconds) at ``wall`` (default now), ``rate`` times wall speed.

        Raises
        ------
        ValueError
            If ``rate`` is not a finite number > 0.
        """
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"rate must be a finite number > 0, got {rate!r}")
        start = self._monotonic() if wall is None else float(wall)
        self._state = (int(bag_ns), start, float(rate))

    def now_ns(self) -> int:
        """Return the bag time now (nanoseconds)."""
        bag_ns, wall, rate = self._state  # one tuple: consistent when read from another thread
        if rate == 0.0:
            return bag_ns
        return bag_ns + max(0, round((self._monotonic() - wall) * rate * 1e9))


class _ClockPublisher:
    """Publish a :class:`PlaybackClock` on ``/clock`` from a thread, ``hz`` times a second.

    The node need not spin (a thread, not an rclpy timer); the thread ends on :meth:`close`,
    or once publishing fails because the node or its context was destroyed.
    """

    def __init__(self, node: Any, clock: PlaybackClock, hz: float) -> None:
        from rosgraph_msgs.msg import Clock

        self._message = Clock
        self._clock = clock
        self._period = 1.0 / hz
        self._publisher = node.create_publisher(Clock, CLOCK_TOPIC, clock_qos())
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tri_node-play-clock", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.publish()
            except Exception:  # the node or its context is gone: the player has finished
                return
            self._stop.wait(self._period)

    def publish(self) -> None:
        """Publish the clock's time now."""
        with self._lock:
            if self._stop.is_set():
                return
            msg = self._message()
            msg.clock.sec, msg.clock.nanosec = divmod(self._clock.now_ns(), 1_000_000_000)
            self._publisher.publish(msg)

    def close(self) -> None:
        """Stop publishing (the thread ends within one period)."""
        with self._lock:
            self._stop.set()
        self._thread.join(timeout=5.0)


class BagPlayer:
    """Publish the messages of a bag on a node, with the recorded QoS and timing.

    Parameters
    ----------
    node : rclpy.node.Node
        Node to create the publishers on (it need not be spinning).
    bag : str or Path
        rosbag2 directory.
    topics : iterable of str, optional
        Only these topics (with or without leading slash); default all.
    rate : float, optional
        Playback speed factor; 0 publishes as fast as possible.
    clock_hz : float, optional
        Also publish the bag time on ``/clock`` this many times a wall second (see the module
        docstring; a recorded ``/clock`` topic is then not played). Default: no ``/clock``.
        Call :meth:`close` to stop it.

    Raises
    ------
    tri_node.bag.BagError
        If the bag cannot be read, fails a check (it is read through once, every CRC
        checked, before a publisher is created) or lacks a requested topic.
    ValueError
        For a negative rate, a ``clock_hz`` that is not > 0, or a message type that is not
        installed.

    Attributes
    ----------
    published : int
        Messages published so far (every :meth:`play`).
    clock : PlaybackClock or None
        The bag time published on ``/clock``; None without ``clock_hz``.
    """

    def __init__(
        self,
        node: Any,
        bag: str | Path,
        *,
        topics: Iterable[str] | None = None,
        rate: float = 1.0,
        clock_hz: float | None = None,
    ) -> None:
        if not rate >= 0:
            raise ValueError(f"rate must be >= 0 (0 = as fast as possible), got {rate!r}")
        if clock_hz is not None and not (math.isfinite(clock_hz) and clock_hz > 0):
            raise ValueError(f"clock_hz must be a finite number > 0, got {clock_hz!r}")
        self._node = node
        self._bag = Path(bag)
        self._rate = float(rate)
        wanted = None if topics is None else [normalize_topic(t) for t in topics]
        with BagReader(self._bag, require=wanted or ()) as reader:
            reader.verify()  # a damaged bag fails here, before anything is published
            infos = reader.topics
            start_ns = reader.start_time
        self._topics = list(infos) if wanted is None else wanted
        if clock_hz is not None:  # the player is the time source: not the recorded one
            self._topics = [t for t in self._topics if t != normalize_topic(CLOCK_TOPIC)]
        self._publishers: dict[str, Any] = {}
        for name in self._topics:
            info = infos[name]
            self._publishers[name] = node.create_publisher(
                message_class(info.msgtype), name, qos_profile(info.qos)
            )
        self.published = 0
        self.clock: PlaybackClock | None = None
        self._clock_publisher: _ClockPublisher | None = None
        if clock_hz is not None:
            self.clock = PlaybackClock(start_ns)
            self._clock_publisher = _ClockPublisher(node, self.clock, clock_hz)

    @property
    def topics(self) -> list[str]:
        """Topics published (relative names)."""
        return list(self._topics)

    def wait_for_subscribers(self, timeout: float, *, topics: Iterable[str] | None = None) -> bool:
        """Wait until every topic (or each of ``topics``) has at least one subscriber.

        Parameters
        ----------
        timeout : float
            Longest wait (seconds).
        topics : iterable of str, optional
            The topics to wait for; default all that are published.

        Returns
        -------
        bool
            True if they all have one, False after the timeout.
        """
        names = self._topics if topics is None else [normalize_topic(t) for t in topics]
        deadline = time.monotonic() + timeout
        while True:
            if all(self._publishers[n].get_subscription_count() > 0 for n in names):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)

    def play(self, *, stop: threading.Event | None = None) -> int:
        """Publish every message once, in log-time order.

        Parameters
        ----------
        stop : threading.Event, optional
            Set it to stop early.

        Returns
        -------
        int
            Messages published.

        Raises
        ------
        tri_node.bag.BagError
            If the bag turns out to be truncated or corrupt.
        """
        count = 0
        clock, ticker = self.clock, self._clock_publisher
        with BagReader(self._bag) as reader:
            start_wall = time.monotonic()
            first: int | None = None
            for message in reader.messages(self._topics):
                if stop is not None and stop.is_set():
                    break
                if first is None:
                    first = message.log_time
                    if clock is not None and ticker is not None and self._rate > 0:
                        clock.run(first, self._rate, wall=start_wall)
                        ticker.publish()  # the jump to the start, without waiting for a tick
                if clock is not None and ticker is not None and self._rate == 0:
                    clock.hold(message.log_time)
                    ticker.publish()
                if self._rate > 0:
                    due = start_wall + (message.log_time - first) / 1e9 / self._rate
                    delay = due - time.monotonic()
                    if delay > 0:
                        if stop is not None:
                            if stop.wait(delay):
                                break
                        else:
                            time.sleep(delay)
                self._publishers[normalize_topic(message.topic)].publish(message.data)
                count += 1
        self.published += count
        return count

    def wait_for_acks(self, timeout: float) -> bool:
        """Wait until reliable subscribers have acknowledged everything published.

        Parameters
        ----------
        timeout : float
            Longest wait per topic (seconds).

        Returns
        -------
        bool
            True if every publisher's messages were acknowledged in time.
        """
        from rclpy.duration import Duration

        wait = Duration(nanoseconds=int(timeout * 1e9))
        return all(pub.wait_for_all_acked(wait) for pub in self._publishers.values())

    def close(self) -> None:
        """Stop publishing ``/clock`` (nothing to do without ``clock_hz``); safe to repeat."""
        if self._clock_publisher is not None:
            self._clock_publisher.close()
            self._clock_publisher = None


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tri_node play",
        description=(
            "Publish the messages of a rosbag2 bag over DDS with their recorded QoS and timing "
            "(a small stand-in for `ros2 bag play`). ROS arguments go after --ros-args."
        ),
    )
    parser.add_argument("bag", metavar="BAG", help="bag directory")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    parser.add_argument("--rate", type=float, default=1.0, help="speed factor, 0 = max (1.0)")
    parser.add_argument(
        "--wait",
        type=float,
        default=5.0,
        metavar="SECONDS",
        help="wait this long for every topic to have a subscriber first (5.0)",
    )
    parser.add_argument("--loop", action="store_true", help="play again and again until SIGINT")
    parser.add_argument(
        "--clock",
        type=float,
        nargs="?",
        const=DEFAULT_CLOCK_HZ,
        default=None,
        metavar="HZ",
        help=(
            "publish the bag time on /clock, HZ times a second "
            f"({DEFAULT_CLOCK_HZ:g} without a value), for nodes with use_sim_time:=true"
        ),
    )
    return parser


def main(argv: Sequence[str]) -> int:
    """Run ``tri_node play``.

    Parameters
    ----------
    argv : sequence of str
        Arguments after ``play``; ROS arguments after ``--ros-args``.

    Returns
    -------
    int
        0 after playing (or SIGINT), 1 for a bag that cannot be read, 2 for bad arguments.
    """
    args_list = list(argv)
    ros_args: list[str] = []
    if "--ros-args" in args_list:
        cut = args_list.index("--ros-args")
        args_list, ros_args = args_list[:cut], args_list[cut:]
    parser = _parser()
    try:
        args = parser.parse_args(args_list)
        if not args.rate >= 0 or not args.wait >= 0:
            parser.error("--rate and --wait must be >= 0")
        if args.clock is not None and not (math.isfinite(args.clock) and args.clock > 0):
            parser.error(f"--clock must be a finite number of Hz > 0, got {args.clock:g}")
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2

    import rclpy
    from rclpy.node import Node

    rclpy.init(args=["tri_node_play", *ros_args])
    node = None
    player: BagPlayer | None = None
    try:
        node = Node("tri_node_player")
        player = BagPlayer(node, args.bag, topics=args.topics, rate=args.rate, clock_hz=args.clock)
        if args.clock is not None:
            node.get_logger().info(f"publishing the bag time on {CLOCK_TOPIC} at {args.clock:g} Hz")
        if not player.wait_for_subscribers(args.wait):
            lonely = [t for t in player.topics if node.count_subscribers(t) == 0]
            node.get_logger().warning(
                f"no subscriber after {args.wait:g} s on {', '.join(lonely)}; playing anyway"
            )
        while True:
            count = player.play()
            node.get_logger().info(f"published {count} messages from {args.bag}")
            if not args.loop:
                break
        player.wait_for_acks(2.0)
    except (BagError, ValueError) as err:
        print(f"tri_node play: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        pass
    finally:
        if player is not None:
            player.close()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
