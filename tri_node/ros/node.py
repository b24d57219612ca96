"""The ``triangulation_node``: matches and the cameras' camera_infos in, a PointCloud2 out.

Subscriptions (sensor-data QoS): ``<name>/camera_info`` for each camera of the ``cameras``
parameter, ``left/camera_info`` and ``right/camera_info`` by default (sensor_msgs/CameraInfo,
taken serialised and read in place; none for a camera given as the ``left_p`` / ``right_p``
parameter), ``matches`` (sensor_msgs/PointCloud2 with fields u0, v0, u1, v1, and so on to
u{V-1}, v{V-1} for V cameras).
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

Clocks: a cloud carries its matches' stamp, whatever the clock. ``/diagnostics`` is timed and
stamped on the node's clock, which is the simulated time of ``/clock`` under
``use_sim_time:=true`` (as for any ROS timer): one message per ``diagnostics.period_sec`` of
that time, the first as soon as the first ``/clock`` message arrives, none before it nor while
the clock stands still. The durations the diagnostics report (rates, window, time without
input, processing and sync waits) are measured on the steady wall clock either way.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

import rclpy
import rclpy.logging
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.guard_condition import GuardCondition
from rclpy.logging import LoggingSeverity
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription
from sensor_msgs.msg import CameraInfo, PointCloud2

from tri_node.allocator import keep_freed_memory
from tri_node.pipeline import (
    DEFAULT_CAMERAS,
    Assembly,
    Camera,
    Frame,
    FrameAssembler,
    FrameError,
    IngestError,
    MatchesLike,
    PipelineConfig,
    Problem,
    Report,
    ingest_matches,
    parse_camera_info,
    process_frame,
    stamp_to_ns,
)
from tri_node.ros.diagnostics import (
    FLAG_PROBLEMS,
    INTERNAL_ERROR,
    DiagnosticsConfig,
    DiagnosticsSnapshot,
    DiagnosticsTracker,
)
from tri_node.ros.parameters import (
    check_parameters,
    declare_diagnostics_parameters,
    declare_pipeline_parameters,
    pipeline_values,
    touches_pipeline,
)
from tri_node.ros.transport import (
    DIAGNOSTICS_TOPIC,
    TURN_BUDGET_S,
    deserialize_matches,
    diagnostics_qos,
    points_qos,
    sensor_qos,
    subscribe_matches,
    take_queued,
)

__all__ = ["NODE_NAME", "USE_SIM_TIME", "WARN_THROTTLE_SEC", "TriangulationNode", "main"]

#: Default name of the node (``ros2 run tri_node triangulation_node``).
NODE_NAME = "triangulation_node"
#: Each kind of problem is logged at most once per this many seconds.
WARN_THROTTLE_SEC = 5.0
#: rclpy's parameter (declared by every node) that puts the node's clock on ``/clock``.
USE_SIM_TIME = "use_sim_time"


class TriangulationNode(Node):
    """Triangulate the matches of two (or more) cameras into a PointCloud2.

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
        self._config = declare_pipeline_parameters(self)
        self._assembler: FrameAssembler[MatchesLike] = FrameAssembler(self._config)
        self._diagnostics = DiagnosticsTracker(
            declare_diagnostics_parameters(self), cameras=self._config.cameras
        )
        self.add_post_set_parameters_callback(self._apply_parameters)

        overrides = QoSOverridingOptions.with_default_policies()
        self._points_pub = self.create_publisher(
            PointCloud2, "points", points_qos(), qos_overriding_options=overrides
        )
        # A camera given as a parameter needs no camera_info: no subscription for it (each
        # costs the executor's every turn), made or dropped as the parameters change.
        self._camera_subs: list[Subscription | None] = [None] * self._config.views
        self._camera_handlers = [
            self.camera_info_callback(camera) for camera in range(self._config.views)
        ]
        self._camera_takers = [_going_on(handler) for handler in self._camera_handlers]
        self._sync_camera_subscriptions()
        self._matches_sub = subscribe_matches(self, self._on_matches, then=self._take_queued)
        # Without rclpy's default QoS event handlers (incompatible QoS / type warnings): each is
        # visited on every executor turn (~3.5 µs each), and a subscriber of /diagnostics
        # with an incompatible QoS or type reports it on its own side.
        self._diagnostics_pub = self.create_publisher(
            DiagnosticArray,
            DIAGNOSTICS_TOPIC,
            diagnostics_qos(),
            event_callbacks=PublisherEventCallbacks(use_default_callbacks=False),
        )
        # On the node's clock: simulated time under use_sim_time (see the module docstring).
        self._diagnostics_timer = self.create_timer(
            self._diagnostics.config.period_sec, self._publish_diagnostics
        )
        cameras = self._config.cameras
        rig = "" if cameras == DEFAULT_CAMERAS else f" from cameras {', '.join(cameras)}"
        self.get_logger().info(
            f"triangulating {self.resolve_topic_name('matches')} into "
            f"{self.resolve_topic_name('points')}{rig} with method={self._config.method}, "
            f"camera_sync={self._config.camera_sync}"
        )
        self._log_clock()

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
    def messages_received(self) -> tuple[int, ...]:
        """Messages received: matches, then each camera's camera_info (all, good or bad)."""
        return self._diagnostics.received

    def diagnostics(self) -> DiagnosticsSnapshot:
        """Return what a ``/diagnostics`` message published now would say."""
        return self._diagnostics.snapshot()

    # -- subscriptions -------------------------------------------------------------------------

    def _sync_camera_subscriptions(self) -> None:
        """Subscribe to the camera_info of each camera not given as a parameter, and only those.

        The messages are taken serialised and read in place
        (:func:`~tri_node.pipeline.parse_camera_info`): a driver publishes one with every
        image, and a message object would build every field of each.
        """
        for camera, topic in enumerate(self._config.camera_topics):
            needed = self._config.fixed_projections[camera] is None
            sub = self._camera_subs[camera]
            if needed and sub is None:
                self._camera_subs[camera] = self.create_subscription(
                    CameraInfo,
                    topic,
                    self._camera_info_turn(camera),
                    sensor_qos(),
                    qos_overriding_options=QoSOverridingOptions.with_default_policies(),
                    raw=True,
                )
            elif not needed and sub is not None:
                self.destroy_subscription(sub)
                self._camera_subs[camera] = None

    def _camera_info_turn(self, camera: Camera) -> Callable[[bytes], None]:
        """Return camera ``camera``'s subscription callback: its message, then what is queued."""
        handler = self._camera_handlers[camera]

        def on_message(data: bytes) -> None:
            deadline = time.monotonic() + TURN_BUDGET_S
            handler(data)
            self._take_queued(deadline)

        return on_message

    def _take_queued(self, deadline: float) -> int:
        """Take the messages queued on the node's subscriptions in this executor turn.

        A frame comes as a camera_info per camera and a matches message, and each turn of
        rclpy's executor (its wait set, the callback's task) costs several times what the node
        does with a camera_info. So the turn that took one of them goes on with what has
        arrived behind it: each camera's queued camera_infos, then the queued matches
        (:func:`~tri_node.ros.transport.take_queued`, which stops at a frame that waits for
        its cameras), again until nothing is queued, a frame waits for camera_infos not yet
        arrived, or ``deadline`` (``time.monotonic()`` seconds) has passed. Messages of one
        topic keep their order; across topics the order is one the executor could also have
        taken. Returns the number of messages taken.
        """
        total = 0
        waiting = bool(self._assembler.waiting)  # a frame waits for its camera_infos
        while time.monotonic() < deadline:
            infos = 0
            for sub, go_on in zip(self._camera_subs, self._camera_takers, strict=True):
                if sub is not None:
                    infos += take_queued(sub, go_on, deadline=deadline)
            if waiting and not infos:
                break  # the camera_infos it waits for have not arrived: the next turn's
            matches = take_queued(self._matches_sub, self._on_matches, deadline=deadline)
            total += infos + matches
            waiting = bool(self._assembler.waiting)
            if not infos + matches or not any(self._camera_subs):
                break  # nothing more queued (matches alone: take_queued emptied the queue)
        return total

    def camera_info_callback(self, camera: Camera) -> Callable[[bytes], None]:
        """Return the callback the node subscribes for camera ``camera``'s camera_info.

        It takes the serialised message, reads it in place and hands it to the assembler,
        publishing the frames it completes; any failure is counted and logged, never raised.
        """
        count = self._diagnostics.camera_info_received
        add = self._assembler.add_camera_info
        handle = self._handle

        def callback(data: bytes) -> None:
            try:  # as _surviving, written out: this runs for every image of every camera
                count(camera)
                try:
                    info: Any = parse_camera_info(data)
                    stamp = info.stamp_ns
                except ValueError:  # not plain CDR: rclpy reads it (or says why not)
                    info = deserialize_message(data, CameraInfo)
                    stamp = stamp_to_ns(info.header.stamp)
                handle(add(camera, stamp, info))
            except Exception as err:
                self._unexpected("camera_info", err)

        return callback

    def _on_matches(self, data: bytes) -> bool:
        """Handle one serialised matches message; return whether no matches wait for cameras.

        The return value lets :func:`~tri_node.ros.transport.take_queued` go on with the next
        queued message only while no frame waits for its camera_info (whose callback then runs
        first).
        """
        try:  # as _surviving, written out: this runs for every frame
            self._diagnostics.matches_received()
            assembly = ingest_matches(self._assembler, data, decode=deserialize_matches)
            if assembly.queued is not None:
                self._diagnostics.sync_wait_started(assembly.queued)
            self._handle(assembly)
            return not assembly.waiting
        except IngestError as err:  # a reader bug: count the loss, keep running
            self._internal_error("matches", err.error, err.stamp_ns)
            return not self._assembler.waiting
        except Exception as err:
            self._unexpected("matches", err)
            return False

    def _handle(self, assembly: Assembly[MatchesLike]) -> None:
        """Log the notes and count the drops of an assembly, then publish its frames."""
        for note in assembly.notes:  # a rejected camera_info
            self._diagnostics.camera_info_rejected()
            self._warn(note)
        for report in assembly.dropped:
            self._drop(report)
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

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """Reject values (or combinations) the pipeline cannot use, saying why."""
        return check_parameters(self, parameters)

    def _log_clock(self) -> None:
        """Say, under ``use_sim_time``, that ``/diagnostics`` waits for ``/clock``."""
        if self.get_parameter(USE_SIM_TIME).value:
            self.get_logger().info(
                f"{USE_SIM_TIME} is true: /diagnostics runs on /clock time, from the first "
                "/clock message on (play a bag with --clock)"
            )

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        """Rebuild the configuration after a successful change; queued messages are kept."""
        if any(p.name == USE_SIM_TIME for p in parameters):
            self._log_clock()
        if not touches_pipeline(parameters):
            return
        self._config = PipelineConfig.from_mapping(pipeline_values(self))
        self._sync_camera_subscriptions()
        changed = ", ".join(f"{p.name}={p.value!r}" for p in parameters)
        self.get_logger().info(f"parameters changed: {changed}")
        self._handle(self._assembler.reconfigure(self._config))


def _going_on(handler: Callable[[bytes], None]) -> Callable[[bytes], bool]:
    """Wrap a camera_info handler for take_queued: a camera_info never stops the turn."""

    def go_on(data: bytes) -> bool:
        handler(data)
        return True

    return go_on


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
