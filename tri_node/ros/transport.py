"""How the node talks to DDS: topics, QoS profiles and the serialised ``matches`` subscription.

The ``points`` and ``/diagnostics`` publishers are reliable (keep last 10, volatile), the
subscriptions use the sensor-data profile; the ``matches`` subscription takes its messages
serialised (:func:`subscribe_matches`), to be read in place by the pipeline, and takes those
queued behind the executor's message in the same turn (:func:`take_queued`). Every profile is
handed out as a fresh copy, because rclpy writes QoS overrides into the profile it is given.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable

from rclpy.exceptions import InvalidHandle
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.serialization import deserialize_message
from rclpy.subscription import Subscription
from sensor_msgs.msg import PointCloud2

__all__ = [
    "DIAGNOSTICS_QOS",
    "DIAGNOSTICS_TOPIC",
    "POINTS_QOS",
    "QUEUED_PER_TURN",
    "TURN_BUDGET_S",
    "deserialize_matches",
    "diagnostics_qos",
    "points_qos",
    "sensor_qos",
    "subscribe_matches",
    "take_queued",
]

#: QoS of the ``points`` publisher: reliable, keep last 10, volatile. Never hand this object to
#: rclpy with QoS overrides enabled (they are written into the profile): use :func:`points_qos`.
POINTS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)


#: One executor turn of the ``matches`` subscription takes, after the message the executor
#: took, at most this many more already queued behind it (:func:`take_queued`) ...
QUEUED_PER_TURN = 15
#: ... and none once the turn has lasted this long (seconds), so that a node behind its input
#: still serves its timers, services and camera_info subscriptions several times a second.
TURN_BUDGET_S = 0.02

#: Topic of the diagnostics, absolute by ROS convention (diagnostic_aggregator listens there).
DIAGNOSTICS_TOPIC = "/diagnostics"
#: QoS of the ``/diagnostics`` publisher: reliable, keep last 10, volatile.
DIAGNOSTICS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)


def points_qos() -> QoSProfile:
    """Return a fresh copy of :data:`POINTS_QOS` (rclpy applies QoS overrides in place)."""
    return copy.copy(POINTS_QOS)


def sensor_qos() -> QoSProfile:
    """Return a fresh copy of rclpy's sensor-data profile (best effort, keep last 5)."""
    return copy.copy(qos_profile_sensor_data)


def diagnostics_qos() -> QoSProfile:
    """Return a fresh copy of :data:`DIAGNOSTICS_QOS`."""
    return copy.copy(DIAGNOSTICS_QOS)


def subscribe_matches(
    node: Node,
    callback: Callable[[bytes], bool],
    *,
    then: Callable[[float], object] | None = None,
) -> Subscription:
    """Create ``node``'s ``matches`` subscription as the node has it (the bench relay too).

    Sensor-data QoS, overridable with the ``qos_overrides.*`` parameters, the messages taken
    serialised: ``callback`` gets the CDR bytes, to read in place (``msg_adapters.parse_cloud``)
    instead of through a message object, which would copy the points and build every field's
    object first. ``callback`` returns whether the executor's turn may go on with the next
    message already queued: after the message the executor took, :func:`take_queued` takes
    those behind it in the same turn. With ``then``, ``then(deadline)`` is called instead
    after the executor's message, to take what is queued on this and other subscriptions until
    ``deadline`` (``time.monotonic()`` seconds).
    """
    subscription: Subscription | None = None

    def on_message(data: bytes) -> None:
        deadline = time.monotonic() + TURN_BUDGET_S
        going_on = callback(data)
        if then is not None:
            then(deadline)
        elif going_on and subscription is not None:
            take_queued(subscription, callback, deadline=deadline)

    subscription = node.create_subscription(
        PointCloud2,
        "matches",
        on_message,
        sensor_qos(),
        qos_overriding_options=QoSOverridingOptions.with_default_policies(),
        raw=True,
    )
    return subscription


def take_queued(
    subscription: Subscription,
    callback: Callable[[bytes], bool],
    *,
    deadline: float,
    limit: int = QUEUED_PER_TURN,
    clock: Callable[[], float] = time.monotonic,
) -> int:
    """Run ``callback`` on the serialised messages already queued in ``subscription``.

    rclpy's executor takes one message a turn, and a turn (its wait set built again, the
    callback scheduled as a task) costs about as much CPU as the node's whole reading and
    packing of a 2,000-match frame. A node that falls behind its input therefore takes what is
    queued in the turn it is in. It stops when the queue is empty, after ``limit`` messages,
    once ``clock()`` has reached ``deadline`` (seconds, the clock's), when ``callback`` returns
    False (a frame waits for its camera_info: that callback's turn comes first), or when the
    subscription has been destroyed. Each message is taken as the executor takes it, so none
    is lost or reordered, and the QoS is unchanged.

    Parameters
    ----------
    subscription : rclpy.subscription.Subscription
        A subscription created with ``raw=True``.
    callback : callable
        Takes the CDR bytes of one message; returns whether to go on.
    deadline : float
        ``clock()`` value after which no further message is taken.
    limit : int, optional
        Most messages taken.
    clock : callable, optional
        Monotonic clock in seconds.

    Returns
    -------
    int
        Number of messages taken (each handed to ``callback``).
    """
    handle = subscription.handle
    taken = 0
    while taken < limit and clock() < deadline:
        try:
            with handle:
                message = handle.take_message(subscription.msg_type, True)
        except InvalidHandle:  # destroyed meanwhile (the node is shutting down)
            break
        if message is None:
            break
        taken += 1
        if not callback(message[0]):
            break
    return taken


def deserialize_matches(data: bytes | bytearray | memoryview) -> PointCloud2:
    """Deserialise a matches message with rclpy, for encodings ``parse_cloud`` does not read.

    The decoder the node hands to :func:`tri_node.pipeline.ingest_matches` (which reads plain
    CDR in place first).

    Parameters
    ----------
    data : bytes-like
        A serialised ``sensor_msgs/PointCloud2``.

    Returns
    -------
    sensor_msgs.msg.PointCloud2
        The message.

    Raises
    ------
    ValueError
        If rclpy cannot deserialise the bytes either (its message).
    """
    try:
        msg: PointCloud2 = deserialize_message(bytes(data), PointCloud2)
    except Exception as err:  # rclpy raises assorted errors on bad bytes
        raise ValueError(str(err)) from err
    return msg
