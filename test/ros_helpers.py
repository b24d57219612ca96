"""DDS test fixtures: an rclpy context with an executor, and a feeder node for the node tests.

Everything runs in-process over real DDS (Fast DDS): :class:`RosContext` owns one
``rclpy.context.Context`` and a ``SingleThreadedExecutor``; :class:`Feeder` is a node with the
publishers a stereo front end would have (``left/camera_info``, ``right/camera_info``,
``matches``) and subscriptions to ``points`` and ``/rosout`` (the node's warnings). Everything
is torn down in :meth:`RosContext.close`, which fixtures call in their teardown.

The project's conftest sets ``ROS_DOMAIN_ID`` to a random value and limits discovery to
localhost before any test imports rclpy; :class:`RosContext` passes that domain explicitly.
"""

from __future__ import annotations

import itertools
import os
import random
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import numpy as np
import rclpy
from numpy.typing import NDArray
from rcl_interfaces.msg import Log
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, PointCloud2, PointField
from std_msgs.msg import Header

from msg_adapters import create_matches, read_points
from tri_node.pipeline import ns_to_stamp
from tri_node.ros.node import points_qos

#: Default time to wait for a message (seconds); generous, tests normally take milliseconds.
TIMEOUT = 5.0
#: How long to wait for something that must *not* happen (seconds).
QUIET = 0.3

NodeT = TypeVar("NodeT", bound=Node)

_stamps = itertools.count(1_700_000_000_000_000_000, 100_000_000)


def next_stamp() -> int:
    """Return a fresh stamp (nanoseconds), 0.1 s after the previous one, unique per process."""
    return next(_stamps)


def header(stamp_ns: int, frame_id: str = "") -> Header:
    """Build a ``std_msgs/Header`` with the given stamp (nanoseconds)."""
    msg = Header(frame_id=frame_id)
    msg.stamp.sec, msg.stamp.nanosec = ns_to_stamp(stamp_ns)
    return msg


def matches_message(
    stamp_ns: int,
    x0: NDArray[np.floating],
    x1: NDArray[np.floating],
    extra: NDArray[np.void] | None = None,
    *,
    frame_id: str = "stereo_left",
    dtype: Any = np.float32,
) -> PointCloud2:
    """Pack matches into a PointCloud2 with fields u0, v0, u1, v1 (+ ``extra``)."""
    return create_matches(
        header(stamp_ns, frame_id),
        x0,
        x1,
        extra,
        msg_class=PointCloud2,
        field_class=PointField,
        dtype=dtype,
    )


def cloud_array(msg: PointCloud2) -> NDArray[np.void]:
    """Read a received cloud into a structured array (copied, so it outlives the message)."""
    return np.array(read_points(msg))


class RosContext:
    """One rclpy context, its executor and the nodes spun by it.

    Parameters
    ----------
    args : list of str, optional
        Global ROS arguments for the context (e.g. ``['--ros-args', '--params-file', path]``).
    """

    def __init__(self, args: list[str] | None = None) -> None:
        domain = os.environ.get("ROS_DOMAIN_ID")
        domain_id = int(domain) if domain else random.randint(1, 100)
        self.context = Context()
        rclpy.init(args=args or [], context=self.context, domain_id=domain_id)
        self.executor = SingleThreadedExecutor(context=self.context)
        self._nodes: list[Node] = []

    def add(self, node: NodeT) -> NodeT:
        """Spin ``node`` with this context's executor; it is destroyed by :meth:`close`."""
        self._nodes.append(node)
        self.executor.add_node(node)
        return node

    def remove(self, node: Node) -> None:
        """Stop spinning ``node`` and destroy it (nothing happens if it is already gone)."""
        if node in self._nodes:
            self.executor.remove_node(node)
            self._nodes.remove(node)
            node.destroy_node()

    def spin_until(self, predicate: Callable[[], bool], timeout: float = TIMEOUT) -> bool:
        """Spin until ``predicate()`` is true or ``timeout`` seconds pass; return its value."""
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() >= deadline:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def spin_for(self, seconds: float) -> None:
        """Spin for ``seconds`` (to show that something does not arrive)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)

    def __enter__(self) -> RosContext:
        """Return this object; :meth:`close` runs on leaving the ``with`` block."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the context, whatever happened inside the block."""
        self.close()

    def close(self) -> None:
        """Shut down the executor, destroy every node and shut the context down."""
        self.executor.shutdown()
        for node in reversed(self._nodes):
            node.destroy_node()
        self._nodes.clear()
        rclpy.try_shutdown(context=self.context)


class Feeder:
    """The other end of the node: publishes its inputs and records its outputs.

    Parameters
    ----------
    ros : RosContext
        The ROS context that spins the feeder.
    matches_topic : str, optional
        Topic to publish matches on (to test remapping).
    name : str, optional
        Node name.
    """

    def __init__(
        self, ros: RosContext, *, matches_topic: str = "matches", name: str = "feeder"
    ) -> None:
        self.ros = ros
        self.node = ros.add(Node(name, context=ros.context))
        self.left = self.node.create_publisher(CameraInfo, "left/camera_info", 10)
        self.right = self.node.create_publisher(CameraInfo, "right/camera_info", 10)
        self.matches = self.node.create_publisher(PointCloud2, matches_topic, 10)
        self.clouds: list[PointCloud2] = []
        self.logs: list[Log] = []
        self.node.create_subscription(PointCloud2, "points", self.clouds.append, points_qos())
        self.node.create_subscription(
            Log,
            "/rosout",
            self.logs.append,
            QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE),
        )

    def wait_connected(self, node: Node, timeout: float = TIMEOUT) -> None:
        """Wait until ``node`` subscribes to our topics and publishes ``points`` to us.

        Only the camera_info topics the node subscribes to (none for a camera given as a
        parameter).
        """
        wanted = {sub.topic_name for sub in node.subscriptions}
        publishers = [p for p in (self.left, self.right, self.matches) if p.topic_name in wanted]

        def connected() -> bool:
            return all(p.get_subscription_count() > 0 for p in publishers) and any(
                info.node_name == node.get_name()
                for info in self.node.get_publishers_info_by_topic(
                    node.resolve_topic_name("points")
                )
            )

        if not self.ros.spin_until(connected, timeout):
            raise TimeoutError(f"{node.get_name()} did not connect to the feeder in {timeout} s")
        # Let the node's publisher see our subscription too.
        self.ros.spin_until(
            lambda: any(
                info.node_name == self.node.get_name()
                for info in node.get_subscriptions_info_by_topic(node.resolve_topic_name("points"))
            ),
            timeout,
        )

    def send_cameras(self, stamp_ns: int, left: CameraInfo, right: CameraInfo) -> None:
        """Publish both camera_infos, restamped with ``stamp_ns``."""
        for publisher, msg in ((self.left, left), (self.right, right)):
            msg.header.stamp.sec, msg.header.stamp.nanosec = ns_to_stamp(stamp_ns)
            publisher.publish(msg)

    def cloud_for(self, stamp_ns: int, timeout: float = TIMEOUT) -> PointCloud2 | None:
        """Wait for the cloud stamped ``stamp_ns``; None if it does not come in ``timeout``."""

        def find() -> PointCloud2 | None:
            for msg in self.clouds:
                if ns_of(msg) == stamp_ns:
                    return msg
            return None

        self.ros.spin_until(lambda: find() is not None, timeout)
        return find()

    def clouds_for(self, stamp_ns: int) -> list[PointCloud2]:
        """Clouds received so far that carry ``stamp_ns``."""
        return [msg for msg in self.clouds if ns_of(msg) == stamp_ns]

    def log_with(self, *needles: str, timeout: float = TIMEOUT) -> Log | None:
        """Wait for a /rosout message that contains every string in ``needles``."""

        def find() -> Log | None:
            for log in self.logs:
                if all(needle in log.msg for needle in needles):
                    return log
            return None

        self.ros.spin_until(lambda: find() is not None, timeout)
        return find()


def ns_of(msg: Any) -> int:
    """``header.stamp`` of a message in nanoseconds."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def iter_fields(cloud: PointCloud2) -> Iterator[tuple[str, int, int, int]]:
    """(name, offset, datatype, count) of each PointField, in order."""
    for f in cloud.fields:
        yield f.name, f.offset, f.datatype, f.count
