"""The ``triangulation_node``: stereo matches and two camera_infos in, a PointCloud2 out.

Subscriptions (sensor-data QoS): ``left/camera_info`` and ``right/camera_info``
(sensor_msgs/CameraInfo; none for a camera given as the ``left_p`` / ``right_p`` parameter),
``matches`` (sensor_msgs/PointCloud2 with fields u0, v0, u1, v1).
Publications (reliable, depth 10): ``points`` (sensor_msgs/PointCloud2 with x, y, z,
reprojection_error, optional covariance, then the matches' other fields) and, once a period,
``/diagnostics`` (diagnostic_msgs/DiagnosticArray: frames in and out, drops by reason, sync waits,
reprojection error, processing time, and an OK/WARN/ERROR level; see
:mod:`tri_node.ros.diagnostics`).
All names but ``/diagnostics`` (absolute by ROS convention) are relative and remappable; QoS can be
overridden with the ``qos_overrides.*`` parameters.

The node is glue: each callback unpacks the message, hands it to the shared pipeline
(:mod:`tri_node.pipeline`, the same code the offline replay runs), packs the result and
publishes it. Bad input never stops it: every problem is logged as a throttled warning that says
what to fix, counted in the diagnostics, and the next valid frame is processed. A matches message
claiming more than ``max_points`` points is dropped before any of it is read.
"""

from __future__ import annotations

import copy
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import fields
from types import FrameType
from typing import Any

import rclpy
import rclpy.logging
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.exceptions import InvalidHandle, InvalidParameterValueException, ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.guard_condition import GuardCondition
from rclpy.logging import LoggingSeverity
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription
from sensor_msgs.msg import CameraInfo, PointCloud2

from msg_adapters import AdapterError, CloudView, parse_cloud
from tri_node.allocator import keep_freed_memory
from tri_node.pipeline import (
    LEFT,
    RIGHT,
    SYNC_MODES,
    Assembly,
    Camera,
    Frame,
    FrameAssembler,
    FrameError,
    MatchesLike,
    PipelineConfig,
    Problem,
    Report,
    process_frame,
    read_frame_matches,
    stamp_to_ns,
)
from tri_node.ros.diagnostics import (
    DIAGNOSTICS_PARAMETERS,
    FLAG_PROBLEMS,
    INTERNAL_ERROR,
    DiagnosticsConfig,
    DiagnosticsSnapshot,
    DiagnosticsTracker,
)
from tri_node.triangulation import METHODS

__all__ = [
    "DIAGNOSTICS_QOS",
    "DIAGNOSTICS_TOPIC",
    "NODE_NAME",
    "PARAMETER_NAMES",
    "POINTS_QOS",
    "QUEUED_PER_TURN",
    "TURN_BUDGET_S",
    "WARN_THROTTLE_SEC",
    "TriangulationNode",
    "diagnostics_qos",
    "main",
    "points_qos",
    "sensor_qos",
    "subscribe_matches",
    "take_queued",
]

#: Default name of the node (``ros2 run tri_node triangulation_node``).
NODE_NAME = "triangulation_node"
#: Each kind of problem is logged at most once per this many seconds.
WARN_THROTTLE_SEC = 5.0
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


def subscribe_matches(node: Node, callback: Callable[[bytes], bool]) -> Subscription:
    """Create ``node``'s ``matches`` subscription as the node has it (the bench relay too).

    Sensor-data QoS, overridable with the ``qos_overrides.*`` parameters, the messages taken
    serialised: ``callback`` gets the CDR bytes, to read in place (``msg_adapters.parse_cloud``)
    instead of through a message object, which would copy the points and build every field's
    object first. ``callback`` returns whether the executor's turn may go on with the next
    message already queued: after the message the executor took, :func:`take_queued` takes
    those behind it in the same turn.
    """
    subscription: Subscription | None = None

    def on_message(data: bytes) -> None:
        deadline = time.monotonic() + TURN_BUDGET_S
        if callback(data) and subscription is not None:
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
    packing of a 2,000-match frame (docs/BENCHMARKS.md, item 17). A node that falls behind
    its input therefore takes what is queued in the turn it is in. It stops when the queue is
    empty, after ``limit`` messages, once ``clock()`` has reached ``deadline`` (seconds, the
    clock's), when ``callback`` returns False (a frame waits for its camera_info: that
    callback's turn comes first), or when the subscription has been destroyed. Each message is
    taken as the executor takes it, so none is lost or reordered, and the QoS is unchanged.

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


def _float_range(low: float, high: float) -> list[FloatingPointRange]:
    return [FloatingPointRange(from_value=low, to_value=high, step=0.0)]


def _int_range(low: int, high: int) -> list[IntegerRange]:
    return [IntegerRange(from_value=low, to_value=high, step=1)]


def _descriptors() -> dict[str, ParameterDescriptor]:
    """One descriptor per :class:`PipelineConfig` option, in declaration order."""
    return {
        "method": ParameterDescriptor(
            description="Triangulation method; polynomial is Hartley & Sturm's optimal one",
            additional_constraints="one of " + ", ".join(METHODS),
        ),
        "camera_sync": ParameterDescriptor(
            description=(
                "How matches find their camera_info: exact (same stamp), approximate (nearest "
                "stamp within sync_slop) or latest (most recent, for a static rig)"
            ),
            additional_constraints="one of " + ", ".join(SYNC_MODES),
        ),
        "sync_slop": ParameterDescriptor(
            description="Largest stamp difference for camera_sync=approximate (seconds)",
            floating_point_range=_float_range(0.0, 60.0),
        ),
        "queue_size": ParameterDescriptor(
            description=(
                "camera_info messages kept per camera, and matches kept waiting for theirs"
            ),
            integer_range=_int_range(1, 10_000),
        ),
        "frame_id": ParameterDescriptor(
            description="frame_id of the output; empty = that of the left camera_info",
        ),
        "max_reprojection_error": ParameterDescriptor(
            description="Points with a larger RMS reprojection error are invalid (pixels); 0 = off",
            floating_point_range=_float_range(0.0, 10_000.0),
        ),
        "min_parallax_deg": ParameterDescriptor(
            description="Points whose rays meet at a smaller angle are invalid (degrees); 0 = off",
            floating_point_range=_float_range(0.0, 180.0),
        ),
        "keep_invalid": ParameterDescriptor(
            description="Publish invalid points as NaN (one point per match) instead of dropping",
        ),
        "left_p": ParameterDescriptor(
            description=(
                "Left camera matrix P, 12 numbers row-major (pixels); used instead of "
                "left/camera_info. Empty = use camera_info"
            ),
            additional_constraints="empty, or 12 finite numbers forming a rank-3 matrix",
            dynamic_typing=True,
        ),
        "right_p": ParameterDescriptor(
            description=(
                "Right camera matrix P, 12 numbers row-major (pixels); used instead of "
                "right/camera_info. Empty = use camera_info"
            ),
            additional_constraints="empty, or 12 finite numbers forming a rank-3 matrix",
            dynamic_typing=True,
        ),
        "undistort": ParameterDescriptor(
            description=(
                "Matches are raw distorted pixels: undistort them with each camera_info's "
                "K, D, R, P (cv2.undistortPoints) before triangulating"
            ),
            additional_constraints="needs camera_info for both cameras (empty left_p, right_p)",
        ),
        "publish_covariance": ParameterDescriptor(
            description="Add the fields cov_xx, cov_xy, cov_xz, cov_yy, cov_yz, cov_zz (m^2)",
        ),
        "pixel_sigma": ParameterDescriptor(
            description="Pixel noise standard deviation per axis for the covariance (pixels)",
            additional_constraints="> 0",
            floating_point_range=_float_range(0.0, 100.0),
        ),
        "max_points": ParameterDescriptor(
            description="Frames with more matches are dropped with a warning; 0 = unlimited",
            integer_range=_int_range(0, 100_000_000),
        ),
    }


#: The node's own parameters, in declaration order (the fields of PipelineConfig).
PARAMETER_NAMES: tuple[str, ...] = tuple(f.name for f in fields(PipelineConfig) if f.init)


def _diagnostics_descriptors() -> dict[str, ParameterDescriptor]:
    """Read-only descriptors of the ``diagnostics.*`` parameters (DiagnosticsConfig fields)."""
    text = {
        "period_sec": "Seconds between two /diagnostics messages",
        "window_sec": "Rates, drop fraction, medians and maxima cover this many last seconds",
        "drop_warn_fraction": "Status WARN from this fraction of dropped matches in the window",
        "drop_error_fraction": "Status ERROR from this fraction of dropped matches in the window",
        "no_input_warn_sec": "Status WARN when no matches arrived for this many seconds",
        "no_input_error_sec": "Status ERROR when no matches arrived for this many seconds",
    }
    limits = {"period_sec": 3600.0, "drop_warn_fraction": 1.0, "drop_error_fraction": 1.0}
    return {
        name: ParameterDescriptor(
            description=text[field],
            read_only=True,
            floating_point_range=_float_range(0.0, limits.get(field, 86_400.0)),
            additional_constraints="> 0",
        )
        for name, field in DIAGNOSTICS_PARAMETERS.items()
    }


def _parameter_default(name: str) -> Any:
    value = getattr(PipelineConfig(), name)
    return list(value) if isinstance(value, tuple) else value


class TriangulationNode(Node):
    """Triangulate stereo matches into a PointCloud2.

    Parameters
    ----------
    node_name : str, optional
        Name of the node.
    **kwargs
        Passed to :class:`rclpy.node.Node` (``context``, ``cli_args``,
        ``parameter_overrides``, ``namespace``, ...).

    Raises
    ------
    rclpy.exceptions.ParameterException
        If a parameter given at start-up (params file, overrides) is invalid.
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        try:
            self._set_up()
        except BaseException:
            # A half-built node would stay registered in its context (its /rosout logger name
            # among others) until garbage collection: destroy it before re-raising.
            self.destroy_node()
            raise

    def _set_up(self) -> None:
        """Declare the parameters, create the publishers, subscriptions and timer."""
        self._logger = self.get_logger()
        self._warners: dict[Problem, Any] = {}
        self._problem_counts: Counter[Problem] = Counter()
        self._frames_published = 0
        self.add_on_set_parameters_callback(self._validate_parameters)
        descriptors = _descriptors()
        for name in PARAMETER_NAMES:
            self.declare_parameter(name, _parameter_default(name), descriptors[name])
        self._config = PipelineConfig.from_mapping(self._parameter_values())
        self._assembler: FrameAssembler[MatchesLike] = FrameAssembler(self._config)
        self._diagnostics = DiagnosticsTracker(self._declare_diagnostics_parameters())
        self.add_post_set_parameters_callback(self._apply_parameters)

        overrides = QoSOverridingOptions.with_default_policies()
        self._points_pub = self.create_publisher(
            PointCloud2, "points", points_qos(), qos_overriding_options=overrides
        )
        # A camera given as a parameter needs no camera_info: no subscription for it (each
        # costs the executor's every turn), made or dropped as the parameters change.
        self._camera_subs: list[Subscription | None] = [None, None]
        self._sync_camera_subscriptions()
        subscribe_matches(self, self._on_matches)
        # Without rclpy's default QoS event handlers (incompatible QoS / type warnings): each is
        # visited on every executor turn (~3.5 µs each), and a subscriber of /diagnostics
        # with an incompatible QoS or type reports it on its own side.
        self._diagnostics_pub = self.create_publisher(
            DiagnosticArray,
            DIAGNOSTICS_TOPIC,
            diagnostics_qos(),
            event_callbacks=PublisherEventCallbacks(use_default_callbacks=False),
        )
        self._diagnostics_timer = self.create_timer(
            self._diagnostics.config.period_sec, self._publish_diagnostics
        )
        self.get_logger().info(
            f"triangulating {self.resolve_topic_name('matches')} into "
            f"{self.resolve_topic_name('points')} with method={self._config.method}, "
            f"camera_sync={self._config.camera_sync}"
        )

    # -- state for tests and diagnostics -------------------------------------------------------

    @property
    def config(self) -> PipelineConfig:
        """The pipeline configuration built from the current parameters."""
        return self._config

    @property
    def problem_counts(self) -> dict[Problem, int]:
        """How often each problem occurred (every occurrence, not only the logged ones)."""
        return dict(self._problem_counts)

    @property
    def frames_published(self) -> int:
        """Number of clouds published."""
        return self._frames_published

    @property
    def diagnostics_config(self) -> DiagnosticsConfig:
        """Period and thresholds of the diagnostics (the ``diagnostics.*`` parameters)."""
        return self._diagnostics.config

    @property
    def messages_received(self) -> tuple[int, int, int]:
        """Messages received: matches, left camera_info, right camera_info (all, good or bad)."""
        return self._diagnostics.received

    def diagnostics(self) -> DiagnosticsSnapshot:
        """Return what a ``/diagnostics`` message published now would say."""
        return self._diagnostics.snapshot()

    def _declare_diagnostics_parameters(self) -> DiagnosticsConfig:
        """Declare the read-only ``diagnostics.*`` parameters and check them together."""
        values: dict[str, Any] = {}
        defaults = DiagnosticsConfig()
        for name, descriptor in _diagnostics_descriptors().items():
            field = DIAGNOSTICS_PARAMETERS[name]
            default = getattr(defaults, field)
            values[field] = self.declare_parameter(name, default, descriptor).value
        try:
            return DiagnosticsConfig(**values)
        except ValueError as err:  # a cross-check: messages start with the field's name
            field = str(err).split()[0]
            name = f"diagnostics.{field}"
            raise InvalidParameterValueException(name, values.get(field), str(err)) from err

    # -- subscriptions -------------------------------------------------------------------------

    def _sync_camera_subscriptions(self) -> None:
        """Subscribe to the camera_info of each camera not given as a parameter, and only those."""
        for camera, topic in ((LEFT, "left/camera_info"), (RIGHT, "right/camera_info")):
            needed = self._config.fixed_projections[camera] is None
            sub = self._camera_subs[camera]
            if needed and sub is None:
                self._camera_subs[camera] = self.create_subscription(
                    CameraInfo,
                    topic,
                    self._camera_info_callback(camera),
                    sensor_qos(),
                    qos_overriding_options=QoSOverridingOptions.with_default_policies(),
                )
            elif not needed and sub is not None:
                self.destroy_subscription(sub)
                self._camera_subs[camera] = None

    def _camera_info_callback(self, camera: Camera) -> Callable[[CameraInfo], None]:
        def callback(msg: CameraInfo) -> None:
            with self._surviving("camera_info"):
                self._diagnostics.camera_info_received(camera)
                stamp = stamp_to_ns(msg.header.stamp)
                before = self._assembler.waiting
                self._handle(self._assembler.add_camera_info(camera, stamp, msg), before)

        return callback

    def _on_matches(self, data: bytes) -> bool:
        """Handle one serialised matches message; return whether no matches wait for cameras.

        The return value lets :func:`take_queued` go on with the next queued message only
        while no frame waits for its camera_info (whose callback then runs first).
        """
        try:  # as _surviving, written out: this runs for every frame
            self._diagnostics.matches_received()
            msg = self._parse_matches(data)
            if msg is None:
                return not self._assembler.waiting
            stamp = stamp_to_ns(msg.header.stamp)
            matches = self._read_matches(stamp, msg)
            if matches is None:
                return not self._assembler.waiting
            before = self._assembler.waiting + 1
            assembly = self._assembler.add_matches(
                stamp, matches, frame_id=str(msg.header.frame_id)
            )
            if assembly.waiting and all(f.stamp_ns != stamp for f in assembly.frames):
                if all(r.stamp_ns != stamp for r in assembly.reports):
                    self._diagnostics.sync_wait_started(stamp)
            self._handle(assembly, before)
            return not assembly.waiting
        except Exception as err:
            self._unexpected("matches", err)
            return False

    def _parse_matches(self, data: bytes) -> CloudView | PointCloud2 | None:
        """Read the serialised matches in place (rclpy's deserialisation for other encodings).

        None (counted, logged) if neither can read the bytes.
        """
        try:
            return parse_cloud(data)
        except AdapterError:
            pass  # not plain CDR (another middleware's encoding?): rclpy knows more of them
        try:
            msg: PointCloud2 = deserialize_message(data, PointCloud2)
        except Exception as err:
            self._drop(
                Report(
                    Problem.MALFORMED_MATCHES,
                    0,
                    f"dropped a matches message of {len(data)} bytes that cannot be "
                    f"deserialised as a sensor_msgs/PointCloud2: {err}",
                )
            )
            return None
        return msg

    def _read_matches(self, stamp: int, msg: CloudView | PointCloud2) -> MatchesLike | None:
        """Check the size claim, then read the cloud; None (counted, logged) if dropped."""
        claimed = int(msg.width) * int(msg.height)
        limit = self._config.max_points
        if limit and claimed > limit:  # before reading anything: bounds the work
            self._drop(
                Report(
                    Problem.TOO_MANY_POINTS,
                    stamp,
                    f"dropped frame with stamp {stamp} ns: {claimed} matches > "
                    f"max_points={limit}; raise max_points (0 = unlimited) or send fewer matches",
                )
            )
            return None
        try:
            return read_frame_matches(stamp, msg)
        except FrameError as err:
            self._drop(err.report)
        except Exception as err:  # an adapter bug: count the loss, keep running
            self._internal_error("matches", err, stamp)
        return None

    def _handle(self, assembly: Assembly[MatchesLike], before: int) -> None:
        """Log and count the reports of an assembly, then publish its frames.

        ``before`` is the number of matches the assembler held before the call (the new one
        included). Each matches that left the queue became a frame or has exactly one report,
        after the report about the message itself (a rejected camera_info), so the last
        ``before - waiting - frames`` reports are drops.
        """
        left = before - assembly.waiting - len(assembly.frames)
        n_dropped = min(max(left, 0), len(assembly.reports))
        n_notes = len(assembly.reports) - n_dropped
        for index, report in enumerate(assembly.reports):
            if index >= n_notes:
                self._drop(report)
            else:
                self._diagnostics.camera_info_rejected()
                self._warn(report)
        self._diagnostics.set_waiting(assembly.waiting)
        for frame in assembly.frames:  # one failing frame must not take the others with it
            try:
                self._publish(frame)
            except Exception as err:
                self._internal_error("a frame", err, frame.stamp_ns)

    def _drop(self, report: Report) -> None:
        """Count a dropped matches message and log why."""
        self._diagnostics.dropped(report.problem, report.stamp_ns)
        self._warn(report)

    def _internal_error(self, what: str, err: Exception, stamp_ns: int) -> None:
        """Count a message lost to an unexpected exception and log it as a bug."""
        self._diagnostics.dropped(INTERNAL_ERROR, stamp_ns)
        self.get_logger().error(
            f"unexpected {type(err).__name__} while handling {what} with stamp {stamp_ns} ns: "
            f"{err}; it was dropped (please report this as a bug)",
            throttle_duration_sec=WARN_THROTTLE_SEC,
        )

    def _publish(self, frame: Frame[MatchesLike]) -> None:
        started = time.perf_counter()
        try:
            # The cloud comes out serialised (the fast path writes the points into it), and is
            # published as such: no message object to build, convert and serialise again.
            output = process_frame(frame, self._config, serialized=True)
        except FrameError as err:
            self._drop(err.report)
            return
        for report in output.reports:
            if report.problem in FLAG_PROBLEMS:
                self._diagnostics.flagged(report.problem)
            self._warn(report)
        assert output.serialized is not None  # process_frame(serialized=True)
        self._points_pub.publish(output.serialized.data.tobytes())
        self._frames_published += 1
        stats = output.stats
        self._diagnostics.frame_published(
            output.stamp_ns,
            seconds=time.perf_counter() - started,
            median_reprojection_error=stats.median_reprojection_error,
        )
        logger = self._logger
        if logger.is_enabled_for(LoggingSeverity.DEBUG):  # no formatting when it is off
            logger.debug(
                f"frame {output.stamp_ns} ns: {stats.n_valid}/{stats.n_matches} valid, "
                f"median reprojection error {stats.median_reprojection_error:.3g} px"
            )

    def _publish_diagnostics(self) -> None:
        """Timer callback: publish the diagnostics snapshot on ``/diagnostics``."""
        with self._surviving("diagnostics"):
            snapshot = self._diagnostics.snapshot()
            status = DiagnosticStatus(
                level=bytes([int(snapshot.level)]),
                name=f"{self.get_name()}: triangulation",
                message=snapshot.message,
                hardware_id=self.get_fully_qualified_name(),
                values=[KeyValue(key=k, value=v) for k, v in snapshot.key_values()],
            )
            array = DiagnosticArray(status=[status])
            array.header.stamp = self.get_clock().now().to_msg()
            self._diagnostics_pub.publish(array)

    @contextmanager
    def _surviving(self, what: str) -> Iterator[None]:
        """Last line of defence: an unexpected error is logged, not raised into the executor.

        Expected problems are handled as reports; anything reaching this is a bug, logged at
        error level with its type so it can be reported, while the node keeps running.
        """
        try:
            yield
        except Exception as err:  # a bad message must never stop the node
            self._unexpected(what, err)

    def _unexpected(self, what: str, err: Exception) -> None:
        """Log an error that reached the last line of defence (:meth:`_surviving`)."""
        self._logger.error(
            f"unexpected {type(err).__name__} while handling {what}: {err}; the message was "
            f"dropped (please report this as a bug)",
            throttle_duration_sec=WARN_THROTTLE_SEC,
        )

    def _warn(self, report: Report) -> None:
        """Log a report as a warning, throttled separately for each kind of problem."""
        self._problem_counts[report.problem] += 1
        logger = self._warners.get(report.problem)
        if logger is None:
            # rclpy throttles per logger object and call site: one logger object per problem.
            logger = rclpy.logging.get_logger(self.get_logger().name)
            self._warners[report.problem] = logger
        logger.warning(
            f"[{report.problem.value}] {report.message}", throttle_duration_sec=WARN_THROTTLE_SEC
        )

    # -- parameters ----------------------------------------------------------------------------

    def _parameter_values(self, changes: list[Parameter] | None = None) -> dict[str, Any]:
        """Return the declared pipeline parameters' values, with ``changes`` applied."""
        values = {
            name: self.get_parameter(name).value
            for name in PARAMETER_NAMES
            if self.has_parameter(name)
        }
        for parameter in changes or ():
            if parameter.name in PARAMETER_NAMES:
                values[parameter.name] = parameter.value
        return values

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """Reject values (or combinations) the pipeline cannot use, saying why."""
        if not any(parameter.name in PARAMETER_NAMES for parameter in parameters):
            return SetParametersResult(successful=True)
        try:
            PipelineConfig.from_mapping(self._parameter_values(parameters))
        except ValueError as err:
            return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        """Rebuild the configuration after a successful change; queued messages are kept."""
        if not any(parameter.name in PARAMETER_NAMES for parameter in parameters):
            return
        self._config = PipelineConfig.from_mapping(self._parameter_values())
        self._sync_camera_subscriptions()
        changed = ", ".join(f"{p.name}={p.value!r}" for p in parameters)
        self.get_logger().info(f"parameters changed: {changed}")
        before = self._assembler.waiting
        self._handle(self._assembler.reconfigure(self._config), before)


def main(args: list[str] | None = None) -> int:
    """Run the node until SIGINT or SIGTERM.

    The two signals only set a flag and wake the executor: rclpy's own handlers are not
    installed, because a KeyboardInterrupt raised while rclpy converts an incoming message
    surfaces as a RuntimeError from inside the executor (seen under load). A Python signal
    handler runs only once the main thread is back from the executor's wait, so the signal is
    also written to a pipe (``signal.set_wakeup_fd``) that a small thread reads, triggering a
    guard condition that ends the wait at once; the executor otherwise waits without a timeout
    (a timeout would cost a timer created and destroyed every turn). The callback in progress
    completes, then the node is destroyed and the process exits with status 0.

    Parameters
    ----------
    args : list of str, optional
        Command line including ROS arguments (``--ros-args -p method:=midpoint ...``);
        ``sys.argv`` when omitted.

    Returns
    -------
    int
        Exit status: 0 after a clean shutdown, 2 if a start-up parameter is invalid.
    """
    keep_freed_memory()  # frames reuse the heap instead of page-faulting fresh mmaps
    stop = threading.Event()

    def request_stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    node: TriangulationNode | None = None
    executor: SingleThreadedExecutor | None = None
    waker: _SignalWaker | None = None
    status = 0
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        executor = SingleThreadedExecutor()
        node = TriangulationNode()
        waker = _SignalWaker(node.create_guard_condition(lambda: None))
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once()
    except ExternalShutdownException:
        pass
    except ParameterException as err:
        rclpy.logging.get_logger(NODE_NAME).fatal(f"invalid parameter: {err}")
        status = 2
    finally:
        if waker is not None:
            waker.close()
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return status


class _SignalWaker:
    """Trigger ``guard`` whenever a signal with a Python handler arrives (see :func:`main`).

    The interpreter's C-level handler writes the signal's number to a pipe at once
    (``signal.set_wakeup_fd``); a daemon thread blocked on the pipe triggers the guard
    condition, which ends the executor's wait so that the main thread runs the Python handler.
    """

    def __init__(self, guard: GuardCondition) -> None:
        self._guard = guard
        self._read, self._write = os.pipe()
        os.set_blocking(self._write, False)
        self._previous = signal.set_wakeup_fd(self._write, warn_on_full_buffer=False)
        self._thread = threading.Thread(target=self._run, name="tri_node-signal-waker", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while os.read(self._read, 64):  # b"" once the write end is closed
            self._guard.trigger()

    def close(self) -> None:
        """Restore the previous wakeup fd and end the thread."""
        signal.set_wakeup_fd(self._previous)
        os.close(self._write)
        self._thread.join(timeout=5.0)
        os.close(self._read)


if __name__ == "__main__":
    sys.exit(main())
