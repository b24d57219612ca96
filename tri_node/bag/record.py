"""``tri_node record``: record topics to a rosbag2 bag, for machines without ``ros2 bag``.

For each topic the recorder looks up the publishers in the ROS graph, takes the message type
from them and subscribes with a QoS that every one of them can serve (reliable only if all
offer reliable, transient-local only if all offer it), as ``ros2 bag record`` does. Messages
are written as the serialised bytes that arrive (no deserialisation), logged at their arrival
time, and the publishers' offered QoS profiles go into ``metadata.yaml``. The bag (MCAP,
metadata version 9) is built in a temporary directory and moved into place when recording
stops: after ``--duration`` seconds, after ``--max-messages`` messages, or on SIGINT.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

from tri_node.bag import INFINITE_TIME, RELIABLE_QOS, BagError, BagWriter
from tri_node.bag.play import message_class

__all__ = ["BagRecorder", "bag_qos", "main", "subscription_qos"]

_NS = 1_000_000_000


def _qos_time(duration: Any) -> QosTime:
    nanoseconds = int(duration.nanoseconds)
    if nanoseconds <= 0 or nanoseconds >= 2**63 - 1:
        return INFINITE_TIME
    return QosTime(sec=nanoseconds // _NS, nsec=nanoseconds % _NS)


def bag_qos(profile: Any) -> Qos:
    """Convert an rclpy QoS profile (as the graph reports a publisher's) for the bag metadata.

    Parameters
    ----------
    profile : rclpy.qos.QoSProfile
        Offered QoS of a publisher.

    Returns
    -------
    rosbags.interfaces.Qos
        The same policies; unset or infinite durations are recorded as Jazzy does
        (``sec = 9223372036, nsec = 854775807``).
    """
    return Qos(
        history=QosHistory(int(profile.history)),
        depth=int(profile.depth),
        reliability=QosReliability(int(profile.reliability)),
        durability=QosDurability(int(profile.durability)),
        deadline=_qos_time(profile.deadline),
        lifespan=_qos_time(profile.lifespan),
        liveliness=QosLiveliness(int(profile.liveliness)),
        liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def subscription_qos(offered: Sequence[Any], *, depth: int = 100) -> Any:
    """Return a subscription QoS compatible with every offered publisher profile.

    Parameters
    ----------
    offered : sequence of rclpy.qos.QoSProfile
        The publishers' offered profiles; empty means unknown (best effort, volatile: that
        connects to any publisher).
    depth : int, optional
        Keep-last depth of the subscription.

    Returns
    -------
    rclpy.qos.QoSProfile
        Reliable if all publishers are reliable, transient-local if all are.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    reliable = bool(offered) and all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = bool(offered) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered
    )
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


class BagRecorder:
    """Record topics of a running ROS graph into a bag.

    The publishers of each topic must exist when the recorder starts (it waits up to ``wait``
    seconds for them), unless the topic's type is given in ``types``; such a topic is then
    subscribed best-effort.

    Parameters
    ----------
    node : rclpy.node.Node
        Node to subscribe with; spin it (in any executor) to receive.
    out : str or Path
        Bag directory to create.
    topics : iterable of str
        Topic names, resolved against the node's namespace (``points`` -> ``/points``).
    types : mapping of str to str, optional
        Message type per topic, e.g. ``{"points": "sensor_msgs/msg/PointCloud2"}``.
    wait : float, optional
        Longest wait for the publishers to appear (seconds).
    force : bool, optional
        Replace an existing bag at ``out`` when finished.

    Raises
    ------
    tri_node.bag.BagError
        If ``out`` exists (without ``force``) or a topic has no publisher and no given type.
    """

    def __init__(
        self,
        node: Any,
        out: str | Path,
        topics: Iterable[str],
        *,
        types: Mapping[str, str] | None = None,
        wait: float = 5.0,
        force: bool = False,
    ) -> None:
        self._node = node
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._subscriptions: list[Any] = []
        given = {node.resolve_topic_name(k): v for k, v in (types or {}).items()}
        names = [node.resolve_topic_name(t) for t in topics]
        if not names:
            raise BagError("give at least one topic to record")
        deadline = time.monotonic() + wait
        publishers: dict[str, list[Any]] = {}
        for name in names:
            while True:
                publishers[name] = node.get_publishers_info_by_topic(name)
                if publishers[name] or name in given or time.monotonic() >= deadline:
                    break
                time.sleep(0.02)
            if not publishers[name] and name not in given:
                raise BagError(
                    f"no publisher on {name} after {wait:g} s, so its type is unknown; start "
                    "the publisher first or give the type (--type TOPIC=pkg/msg/Type)"
                )
        writer = BagWriter(out, force=force)
        writer.open()
        self._writer: BagWriter | None = writer
        try:
            for name in names:
                infos = publishers[name]
                msgtype = given.get(name) or str(infos[0].topic_type)
                offered = [info.qos_profile for info in infos]
                writer.add_topic(name, msgtype, qos=[bag_qos(p) for p in offered] or [RELIABLE_QOS])
                self._counts[name] = 0
                self._subscriptions.append(
                    node.create_subscription(
                        message_class(msgtype),
                        name,
                        self._callback(name),
                        subscription_qos(offered),
                        raw=True,
                    )
                )
        except BaseException:
            self._destroy()
            writer.abort()
            raise

    @property
    def topics(self) -> list[str]:
        """Recorded topics (absolute names)."""
        return list(self._counts)

    @property
    def counts(self) -> dict[str, int]:
        """Messages recorded so far, per topic."""
        with self._lock:
            return dict(self._counts)

    def _callback(self, name: str) -> Callable[[bytes], None]:
        def callback(data: bytes) -> None:
            with self._lock:
                if self._writer is None:
                    return
                self._writer.write_raw(name, time.time_ns(), data)
                self._counts[name] += 1

        return callback

    def _destroy(self) -> None:
        for sub in self._subscriptions:
            self._node.destroy_subscription(sub)
        self._subscriptions.clear()

    def close(self) -> dict[str, int]:
        """Stop recording and move the finished bag into place.

        Returns
        -------
        dict of str to int
            Messages recorded per topic.
        """
        self._destroy()
        with self._lock:
            writer, self._writer = self._writer, None
        if writer is not None:
            writer.close()
        return self.counts

    def abort(self) -> None:
        """Stop recording and discard the bag."""
        self._destroy()
        with self._lock:
            writer, self._writer = self._writer, None
        if writer is not None:
            writer.abort()


def _type_pair(text: str) -> tuple[str, str]:
    topic, sep, msgtype = text.partition("=")
    if not sep or not topic or msgtype.count("/") != 2:
        raise argparse.ArgumentTypeError(
            f"expected TOPIC=pkg/msg/Type, e.g. points=sensor_msgs/msg/PointCloud2, got {text!r}"
        )
    return topic, msgtype


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tri_node record",
        description=(
            "Record topics to a rosbag2 bag (MCAP) with the publishers' offered QoS (a small "
            "stand-in for `ros2 bag record`). Stops on SIGINT, --duration or --max-messages."
        ),
    )
    parser.add_argument("topics", nargs="+", metavar="TOPIC", help="topics to record")
    parser.add_argument("-o", "--output", required=True, metavar="BAG", help="bag to create")
    parser.add_argument("--type", dest="types", action="append", type=_type_pair, default=[])
    parser.add_argument("--duration", type=float, default=0.0, help="seconds, 0 = until SIGINT")
    parser.add_argument("--max-messages", type=int, default=0, help="stop after N, 0 = never")
    parser.add_argument("--wait", type=float, default=5.0, help="wait for publishers (5.0 s)")
    parser.add_argument("--force", action="store_true", help="replace an existing bag")
    return parser


def main(argv: Sequence[str]) -> int:
    """Run ``tri_node record``.

    Parameters
    ----------
    argv : sequence of str
        Arguments after ``record``; ROS arguments after ``--ros-args``.

    Returns
    -------
    int
        0 after writing the bag, 1 if it cannot be written, 2 for bad arguments.
    """
    args_list = list(argv)
    ros_args: list[str] = []
    if "--ros-args" in args_list:
        cut = args_list.index("--ros-args")
        args_list, ros_args = args_list[:cut], args_list[cut:]
    parser = _parser()
    try:
        args = parser.parse_args(args_list)
        if args.duration < 0 or args.max_messages < 0 or args.wait < 0:
            parser.error("--duration, --max-messages and --wait must be >= 0")
        if Path(args.output).exists() and not args.force:
            parser.error(f"{args.output} exists; use --force to replace it")
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2

    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.node import Node

    rclpy.init(args=["tri_node_record", *ros_args])
    node = Node("tri_node_recorder")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    recorder: BagRecorder | None = None
    status = 0
    try:
        recorder = BagRecorder(
            node, args.output, args.topics, types=dict(args.types), wait=args.wait, force=args.force
        )
        node.get_logger().info(f"recording {', '.join(recorder.topics)} to {args.output}")
        end = time.monotonic() + args.duration if args.duration > 0 else float("inf")
        while rclpy.ok() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
            if args.max_messages and sum(recorder.counts.values()) >= args.max_messages:
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (BagError, ValueError) as err:
        print(f"tri_node record: error: {err}", file=sys.stderr)
        status = 1
    finally:
        if recorder is not None:
            try:
                counts = recorder.close()
                total = sum(counts.values())
                print(f"tri_node record: wrote {args.output}: {total} messages {counts}")
            except BagError as err:
                print(f"tri_node record: error: {err}", file=sys.stderr)
                status = 1
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
