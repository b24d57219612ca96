"""The ``triangulation_node``: stereo matches and two camera_infos in, a PointCloud2 out.

Subscriptions (sensor-data QoS): ``left/camera_info`` and ``right/camera_info``
(sensor_msgs/CameraInfo), ``matches`` (sensor_msgs/PointCloud2 with fields u0, v0, u1, v1).
Publication (reliable, depth 10): ``points`` (sensor_msgs/PointCloud2 with x, y, z,
reprojection_error, optional covariance, then the matches' other fields). All names are
relative and remappable; QoS can be overridden with the ``qos_overrides.*`` parameters.

The node is glue: each callback unpacks the message, hands it to the shared pipeline
(:mod:`tri_node.pipeline`, the same code the offline replay runs), packs the result and
publishes it. Bad input never stops it: every problem is logged as a throttled warning that says
what to fix, and the next valid frame is processed.
"""

from __future__ import annotations

import copy
import sys
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import fields
from typing import Any

import rclpy
import rclpy.logging
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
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
from sensor_msgs.msg import CameraInfo, PointCloud2, PointField
from std_msgs.msg import Header

from msg_adapters import AdapterError, create_cloud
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
    ns_to_stamp,
    process_frame,
    read_frame_matches,
    stamp_to_ns,
)
from tri_node.triangulation import METHODS

__all__ = [
    "NODE_NAME",
    "PARAMETER_NAMES",
    "POINTS_QOS",
    "WARN_THROTTLE_SEC",
    "TriangulationNode",
    "main",
    "points_qos",
    "sensor_qos",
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


def points_qos() -> QoSProfile:
    """Return a fresh copy of :data:`POINTS_QOS` (rclpy applies QoS overrides in place)."""
    return copy.copy(POINTS_QOS)


def sensor_qos() -> QoSProfile:
    """Return a fresh copy of rclpy's sensor-data profile (best effort, keep last 5)."""
    return copy.copy(qos_profile_sensor_data)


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
        self._warners: dict[Problem, Any] = {}
        self._problem_counts: Counter[Problem] = Counter()
        self._frames_published = 0
        self.add_on_set_parameters_callback(self._validate_parameters)
        descriptors = _descriptors()
        for name in PARAMETER_NAMES:
            self.declare_parameter(name, _parameter_default(name), descriptors[name])
        self._config = PipelineConfig.from_mapping(self._parameter_values())
        self._assembler: FrameAssembler[MatchesLike] = FrameAssembler(self._config)
        self.add_post_set_parameters_callback(self._apply_parameters)

        overrides = QoSOverridingOptions.with_default_policies()
        self._points_pub = self.create_publisher(
            PointCloud2, "points", points_qos(), qos_overriding_options=overrides
        )
        for camera, topic in ((LEFT, "left/camera_info"), (RIGHT, "right/camera_info")):
            self.create_subscription(
                CameraInfo,
                topic,
                self._camera_info_callback(camera),
                sensor_qos(),
                qos_overriding_options=overrides,
            )
        self.create_subscription(
            PointCloud2,
            "matches",
            self._on_matches,
            sensor_qos(),
            qos_overriding_options=overrides,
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

    # -- subscriptions -------------------------------------------------------------------------

    def _camera_info_callback(self, camera: Camera) -> Callable[[CameraInfo], None]:
        def callback(msg: CameraInfo) -> None:
            with self._surviving("camera_info"):
                stamp = stamp_to_ns(msg.header.stamp)
                self._handle(self._assembler.add_camera_info(camera, stamp, msg))

        return callback

    def _on_matches(self, msg: PointCloud2) -> None:
        with self._surviving("matches"):
            stamp = stamp_to_ns(msg.header.stamp)
            try:
                matches = read_frame_matches(stamp, msg)
            except FrameError as err:
                self._warn(err.report)
                return
            assembly = self._assembler.add_matches(
                stamp, matches, frame_id=str(msg.header.frame_id)
            )
            self._handle(assembly)

    def _handle(self, assembly: Assembly[MatchesLike]) -> None:
        for report in assembly.reports:
            self._warn(report)
        for frame in assembly.frames:
            self._publish(frame)

    def _publish(self, frame: Frame[MatchesLike]) -> None:
        try:
            output = process_frame(frame, self._config)
        except FrameError as err:
            self._warn(err.report)
            return
        for report in output.reports:
            self._warn(report)
        sec, nanosec = ns_to_stamp(output.stamp_ns)
        header = Header(frame_id=output.frame_id)
        header.stamp.sec, header.stamp.nanosec = sec, nanosec
        try:
            cloud = create_cloud(
                header,
                output.points,
                msg_class=PointCloud2,
                field_class=PointField,
                is_dense=output.is_dense,
            )
        except AdapterError as err:
            self._warn(
                Report(
                    Problem.FIELD_COLLISION,
                    output.stamp_ns,
                    f"dropped frame with stamp {output.stamp_ns} ns: cannot pack the output "
                    f"cloud: {err}",
                )
            )
            return
        self._points_pub.publish(cloud)
        self._frames_published += 1
        stats = output.stats
        self.get_logger().debug(
            f"frame {output.stamp_ns} ns: {stats.n_valid}/{stats.n_matches} valid, "
            f"median reprojection error {stats.median_reprojection_error:.3g} px"
        )

    @contextmanager
    def _surviving(self, what: str) -> Iterator[None]:
        """Last line of defence: an unexpected error is logged, not raised into the executor.

        Expected problems are handled as reports; anything reaching this is a bug, logged at
        error level with its type so it can be reported, while the node keeps running.
        """
        try:
            yield
        except Exception as err:  # a bad message must never stop the node
            self.get_logger().error(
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
        changed = ", ".join(f"{p.name}={p.value!r}" for p in parameters)
        self.get_logger().info(f"parameters changed: {changed}")
        self._handle(self._assembler.reconfigure(self._config))


def main(args: list[str] | None = None) -> int:
    """Run the node until SIGINT or SIGTERM.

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
    rclpy.init(args=args)
    node: TriangulationNode | None = None
    executor: SingleThreadedExecutor | None = None
    status = 0
    try:
        executor = SingleThreadedExecutor()
        node = TriangulationNode()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ParameterException as err:
        rclpy.logging.get_logger(NODE_NAME).fatal(f"invalid parameter: {err}")
        status = 2
    except Exception:
        if rclpy.ok():
            raise
        # SIGINT/SIGTERM shut ROS down while the node was starting: a normal exit.
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status


if __name__ == "__main__":
    sys.exit(main())
