"""``tri_node play``: publish a bag's messages over DDS, for machines without ``ros2 bag``.

Each topic is published with the QoS profile its publisher offered when the bag was recorded
(``offered_qos_profiles`` in ``metadata.yaml``), and each message as the serialised bytes the bag
holds (rclpy publishes them without deserialising). Messages go out in log-time order, spaced
as they were recorded (divided by ``--rate``). Topic names are published relative to the
player's namespace (the leading slash of a recorded name is dropped), so ``--ros-args -r
__ns:=/stereo`` moves them all.

Before the first message the player waits, up to ``--wait`` seconds, until every topic it
publishes has a subscriber: DDS discovery takes a moment, and messages published before it
completes are lost.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosReliability

from tri_node.bag import BagError, BagReader, normalize_topic

__all__ = ["BagPlayer", "main", "message_class", "qos_profile"]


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

    Raises
    ------
    tri_node.bag.BagError
        If the bag cannot be read or lacks a requested topic.
    ValueError
        For a negative rate or a message type that is not installed.
    """

    def __init__(
        self,
        node: Any,
        bag: str | Path,
        *,
        topics: Iterable[str] | None = None,
        rate: float = 1.0,
    ) -> None:
        if not rate >= 0:
            raise ValueError(f"rate must be >= 0 (0 = as fast as possible), got {rate!r}")
        self._node = node
        self._bag = Path(bag)
        self._rate = float(rate)
        wanted = None if topics is None else [normalize_topic(t) for t in topics]
        with BagReader(self._bag, require=wanted or ()) as reader:
            infos = reader.topics
        self._topics = list(infos) if wanted is None else wanted
        self._publishers: dict[str, Any] = {}
        for name in self._topics:
            info = infos[name]
            self._publishers[name] = node.create_publisher(
                message_class(info.msgtype), name, qos_profile(info.qos)
            )
        self.published = 0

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
        with BagReader(self._bag) as reader:
            start_wall = time.monotonic()
            first: int | None = None
            for message in reader.messages(self._topics):
                if stop is not None and stop.is_set():
                    break
                if first is None:
                    first = message.log_time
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
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2

    import rclpy
    from rclpy.node import Node

    rclpy.init(args=["tri_node_play", *ros_args])
    node = None
    try:
        node = Node("tri_node_player")
        player = BagPlayer(node, args.bag, topics=args.topics, rate=args.rate)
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
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
