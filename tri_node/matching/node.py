"""The ``feature_matcher_node``: a rectified image pair in, a matches cloud out.

Subscriptions: ``left/image_rect`` and ``right/image_rect`` (sensor_msgs/Image: mono8, rgb8,
bgr8 or mono16; sensor-data QoS), paired by exact stamp; ``left/camera_info`` and
``right/camera_info`` (sensor-data QoS) for the epipolar gate. Publication: ``matches``
(sensor_msgs/PointCloud2 in the matches schema: FLOAT32 ``u0, v0, u1, v1``, then ``id`` UINT32,
``score`` FLOAT32 and ``rgb`` FLOAT32; reliable, depth 10), with the left image's header.
``rgb`` is the colour of the left image's pixel nearest to each match, the uint32
``0x00RRGGBB`` stored as the bits of a FLOAT32 (PCL's and RViz's convention; R = G = B for mono
images, mono16 scaled to 8 bits), from :func:`tri_node.matching.matcher.sample_rgb`. An image
pair in another encoding (``32FC1``: the detectors read integer images) is dropped with a
warning. Topic names are relative and remappable; QoS can be overridden with the
``qos_overrides.*`` parameters (e.g. a reliable image subscription for large images on a lossy
link).

Parameters (validated; changes apply to the next pair):

* ``detector`` (``sift``): ``sift`` or ``orb``;
* ``ratio`` (0.75): Lowe's ratio test;
* ``max_features`` (0): keypoints per image, 0 = all (SIFT) or 5000 (ORB);
* ``epipolar_threshold`` (2.0): gate distance in pixels, 0 = no gate;
* ``epipolar_gating`` (``auto``): ``auto`` gates with the latest camera_info pair when there
  is one, ``on`` holds image pairs until both camera_infos have arrived, ``off`` never gates;
* ``queue_size`` (5): images kept per side while waiting for their partner;
* ``publish_rgb`` (true): add the ``rgb`` field.

The callbacks only unpack, call :func:`tri_node.matching.matcher.match_stereo` and
:func:`~tri_node.matching.matcher.sample_rgb`, and pack: the matching itself lives in
:mod:`tri_node.matching.matcher`, free of ROS.
"""

from __future__ import annotations

import sys
from collections import OrderedDict
from dataclasses import dataclass, fields
from typing import Any

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField

from msg_adapters import AdapterError, create_matches, image_array, projection_from_camera_info
from tri_node.matching.matcher import (
    DETECTORS,
    MatcherConfig,
    match_extra,
    match_stereo,
    sample_rgb,
)
from tri_node.triangulation import fundamental_from_projections

__all__ = ["GATING_MODES", "IMAGE_ENCODINGS", "NODE_NAME", "FeatureMatcherNode", "main"]

#: Default node name.
NODE_NAME = "feature_matcher_node"
#: Values of the ``epipolar_gating`` parameter.
GATING_MODES = ("auto", "on", "off")
#: Image encodings the node matches.
IMAGE_ENCODINGS = ("mono8", "rgb8", "bgr8", "mono16")


@dataclass(frozen=True)
class _Settings:
    """The node's parameters, checked."""

    config: MatcherConfig
    gating: str
    queue_size: int
    publish_rgb: bool


def _sensor_qos() -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=5,
        reliability=ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


def _matches_qos() -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=10,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


def _stamp(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


class FeatureMatcherNode(Node):
    """Match rectified stereo images and publish the matches cloud.

    Parameters
    ----------
    node_name : str, optional
        Name of the node.
    **kwargs
        Passed to :class:`rclpy.node.Node` (``context``, ``parameter_overrides``, ...).

    Raises
    ------
    rclpy.exceptions.ParameterException
        If a start-up parameter is invalid.
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.add_on_set_parameters_callback(self._validate)
        defaults = MatcherConfig()
        self.declare_parameter(
            "detector",
            defaults.detector,
            ParameterDescriptor(
                description="Keypoint detector", additional_constraints=" or ".join(DETECTORS)
            ),
        )
        self.declare_parameter(
            "ratio", defaults.ratio, ParameterDescriptor(description="Lowe's ratio, (0, 1]")
        )
        self.declare_parameter(
            "max_features",
            defaults.max_features,
            ParameterDescriptor(description="Keypoints per image; 0 = all (SIFT) or 5000 (ORB)"),
        )
        self.declare_parameter(
            "epipolar_threshold",
            defaults.epipolar_threshold,
            ParameterDescriptor(description="Epipolar gate (pixels); 0 = no gate"),
        )
        self.declare_parameter(
            "epipolar_gating",
            "auto",
            ParameterDescriptor(
                description=(
                    "auto: gate when camera_info is there; on: wait for camera_info; off: never"
                ),
                additional_constraints=", ".join(GATING_MODES),
            ),
        )
        self.declare_parameter(
            "queue_size", 5, ParameterDescriptor(description="Images kept per side, >= 1")
        )
        self.declare_parameter(
            "publish_rgb",
            True,
            ParameterDescriptor(
                description="Add the rgb field: the left image's colour at each match"
            ),
        )
        self._settings = self._read(self._values())
        self.add_post_set_parameters_callback(self._apply)
        self._images: tuple[OrderedDict[int, Image], OrderedDict[int, Image]] = (
            OrderedDict(),
            OrderedDict(),
        )
        self._projections: list[Any] = [None, None]
        self._fundamental: Any = None
        self.pairs_matched = 0
        overrides = QoSOverridingOptions.with_default_policies()
        self._publisher = self.create_publisher(
            PointCloud2, "matches", _matches_qos(), qos_overriding_options=overrides
        )
        for side, topic in enumerate(("left/image_rect", "right/image_rect")):
            self.create_subscription(
                Image,
                topic,
                self._image_callback(side),
                _sensor_qos(),
                qos_overriding_options=overrides,
            )
        for side, topic in enumerate(("left/camera_info", "right/camera_info")):
            self.create_subscription(
                CameraInfo,
                topic,
                self._info_callback(side),
                _sensor_qos(),
                qos_overriding_options=overrides,
            )
        self.get_logger().info(
            f"matching {self.resolve_topic_name('left/image_rect')} and "
            f"{self.resolve_topic_name('right/image_rect')} into "
            f"{self.resolve_topic_name('matches')} with {self._settings.config.detector}"
        )

    # -- parameters ----------------------------------------------------------------------------

    _NAMES = (
        "detector",
        "ratio",
        "max_features",
        "epipolar_threshold",
        "epipolar_gating",
        "queue_size",
        "publish_rgb",
    )
    _OWN = frozenset(_NAMES)

    def _values(self, changes: list[Parameter] | None = None) -> dict[str, Any]:
        values = {
            name: self.get_parameter(name).value for name in self._NAMES if self.has_parameter(name)
        }
        for p in changes or ():
            if p.name in self._OWN:
                values[p.name] = p.value
        return values

    @staticmethod
    def _read(values: dict[str, Any]) -> _Settings:
        names = {f.name for f in fields(MatcherConfig)}
        config = MatcherConfig(**{k: v for k, v in values.items() if k in names})
        gating = values.get("epipolar_gating", "auto")
        if gating not in GATING_MODES:
            raise ValueError(f"epipolar_gating must be one of {GATING_MODES}, got {gating!r}")
        queue = values.get("queue_size", 5)
        if isinstance(queue, bool) or not isinstance(queue, int) or queue < 1:
            raise ValueError(f"queue_size must be an integer >= 1, got {queue!r}")
        publish_rgb = values.get("publish_rgb", True)
        if not isinstance(publish_rgb, bool):
            raise ValueError(f"publish_rgb must be true or false, got {publish_rgb!r}")
        return _Settings(config, str(gating), int(queue), publish_rgb)

    def _validate(self, parameters: list[Parameter]) -> SetParametersResult:
        if not any(p.name in self._OWN for p in parameters):
            return SetParametersResult(successful=True)
        try:
            self._read(self._values(parameters))
        except (TypeError, ValueError) as err:
            return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def _apply(self, parameters: list[Parameter]) -> None:
        parameters = [p for p in parameters if p.name in self._OWN]
        if not parameters:
            return
        self._settings = self._read(self._values())
        changed = ", ".join(f"{p.name}={p.value!r}" for p in parameters)
        self.get_logger().info(f"parameters changed: {changed}")

    @property
    def config(self) -> MatcherConfig:
        """The matcher options in use."""
        return self._settings.config

    @property
    def publish_rgb(self) -> bool:
        """Whether the matches carry the ``rgb`` field."""
        return self._settings.publish_rgb

    # -- callbacks -----------------------------------------------------------------------------

    def _info_callback(self, side: int) -> Any:
        def callback(msg: CameraInfo) -> None:
            try:
                P = projection_from_camera_info(msg)
            except AdapterError as err:
                self.get_logger().warning(
                    f"ignored a camera_info: {err}", throttle_duration_sec=5.0
                )
                return
            self._projections[side] = P
            left, right = self._projections
            if left is not None and right is not None:
                try:
                    self._fundamental = fundamental_from_projections(left, right)
                except ValueError as err:
                    self._fundamental = None
                    self.get_logger().warning(
                        f"no epipolar gate: the cameras give no fundamental matrix ({err})",
                        throttle_duration_sec=5.0,
                    )
                self._drain()

        return callback

    def _image_callback(self, side: int) -> Any:
        def callback(msg: Image) -> None:
            queue = self._images[side]
            queue[_stamp(msg)] = msg
            while len(queue) > self._settings.queue_size:
                queue.popitem(last=False)
            self._drain()

        return callback

    def _drain(self) -> None:
        """Match every pair whose two images (and, with gating ``on``, cameras) are there."""
        if self._settings.gating == "on" and self._fundamental is None:
            return
        left, right = self._images
        for stamp in [s for s in left if s in right]:
            self._match(left.pop(stamp), right.pop(stamp))

    def _match(self, left: Image, right: Image) -> None:
        settings = self._settings
        try:
            other = [e for e in (left.encoding, right.encoding) if e not in IMAGE_ENCODINGS]
            if other:
                raise ValueError(
                    f"the matcher reads {', '.join(IMAGE_ENCODINGS)} images, got {other[0]!r}"
                )
            image0, image1 = image_array(left), image_array(right)
        except ValueError as err:
            self.get_logger().warning(f"dropped an image pair: {err}", throttle_duration_sec=5.0)
            return
        F = None if settings.gating == "off" else self._fundamental
        bgr = (left.encoding == "bgr8", right.encoding == "bgr8")
        if any(bgr):
            image0 = image0[..., ::-1] if bgr[0] else image0
            image1 = image1[..., ::-1] if bgr[1] else image1
        result = match_stereo(image0, image1, config=settings.config, F=F)
        rgb = sample_rgb(image0, result.x0) if settings.publish_rgb else None
        extra = match_extra(result, rgb=rgb)
        cloud = create_matches(
            left.header,
            result.x0,
            result.x1,
            extra,
            msg_class=PointCloud2,
            field_class=PointField,
        )
        self._publisher.publish(cloud)
        self.pairs_matched += 1
        self.get_logger().debug(
            f"pair {_stamp(left)} ns: {len(result)} matches ({result.keypoints} keypoints, "
            f"{result.n_ratio} after the ratio test, gate {'on' if F is not None else 'off'})"
        )


def main(args: list[str] | None = None) -> int:
    """Run the node until SIGINT or SIGTERM.

    Parameters
    ----------
    args : list of str, optional
        Command line including ROS arguments; ``sys.argv`` when omitted.

    Returns
    -------
    int
        0 after a clean shutdown, 2 if a start-up parameter is invalid.
    """
    rclpy.init(args=args)
    node: FeatureMatcherNode | None = None
    executor = SingleThreadedExecutor()
    status = 0
    try:
        node = FeatureMatcherNode()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ParameterException, ValueError) as err:
        rclpy.logging.get_logger(NODE_NAME).fatal(f"invalid parameter: {err}")
        status = 2
    finally:
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status


if __name__ == "__main__":
    sys.exit(main())
