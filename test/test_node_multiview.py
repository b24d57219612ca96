"""Tests of a three-camera triangulation_node over real DDS, in-process (no launch).

A feeder publishes ``cam0/camera_info``, ``cam1/camera_info``, ``cam2/camera_info`` and a
matches cloud with ``u0, v0, u1, v1, u2, v2`` (NaN where a camera missed the point); the
cloud the node publishes must equal ``triangulate_views`` on the same (float32) inputs:
points, validity and the ``views`` field. Methods the rig cannot use are rejected with a reason,
at start-up and on a parameter set; ``cameras`` is read-only.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any, cast

import numpy as np
import pytest
from numpy.typing import NDArray
from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter
from ros_helpers import QUIET, RosContext, cloud_array, header, next_stamp, ns_of
from sensor_msgs.msg import CameraInfo, PointCloud2, PointField
from test_pipeline_multiview import CAMERAS, ids, observations, rig

from msg_adapters import create_matches
from tri_node.demo import camera_info_message
from tri_node.ros import TriangulationNode, points_qos
from tri_node.triangulation import triangulate_views

StartNode = Callable[..., TriangulationNode]


class Feeder:
    """Publishers of a three-camera front end and a subscriber of ``points``."""

    def __init__(self, ros: RosContext) -> None:
        self.ros = ros
        self.node = ros.add(ros_node(ros, "multiview_feeder"))
        self.infos = [
            self.node.create_publisher(CameraInfo, f"{name}/camera_info", 10) for name in CAMERAS
        ]
        self.matches = self.node.create_publisher(PointCloud2, "matches", 10)
        self.clouds: list[PointCloud2] = []
        self.node.create_subscription(PointCloud2, "points", self.clouds.append, points_qos())

    def wait_connected(self, node: TriangulationNode) -> None:
        def connected() -> bool:
            return all(
                p.get_subscription_count() > 0 for p in (*self.infos, self.matches)
            ) and bool(self.node.get_publishers_info_by_topic(node.resolve_topic_name("points")))

        assert self.ros.spin_until(connected), "the node did not connect"
        self.ros.spin_until(
            lambda: bool(node.get_subscriptions_info_by_topic(node.resolve_topic_name("points")))
        )

    def send(self, stamp: int, xs: NDArray[np.float64], Ps: NDArray[np.float64]) -> None:
        for k, (publisher, P) in enumerate(zip(self.infos, Ps, strict=True)):
            publisher.publish(camera_info_message(P, stamp_ns=stamp, frame_id=f"cam{k}_optical"))
        msg = create_matches(
            header(stamp, "cam0_optical"),
            xs[0],
            xs[1],
            ids(xs.shape[1]),
            more=list(xs[2:]),
            msg_class=PointCloud2,
            field_class=PointField,
        )
        self.matches.publish(msg)

    def cloud_for(self, stamp: int) -> PointCloud2 | None:
        def find() -> PointCloud2 | None:
            return next((c for c in self.clouds if ns_of(c) == stamp), None)

        self.ros.spin_until(lambda: find() is not None)
        return find()


def ros_node(ros: RosContext, name: str) -> Any:
    from rclpy.node import Node

    return Node(name, context=ros.context)


@pytest.fixture(scope="module")
def ros() -> Iterator[RosContext]:
    with RosContext() as ros:
        yield ros


@pytest.fixture(scope="module")
def feeder(ros: RosContext) -> Feeder:
    return Feeder(ros)


@pytest.fixture
def start_node(ros: RosContext, feeder: Feeder) -> Iterator[StartNode]:
    started: list[TriangulationNode] = []

    def start(**params: Any) -> TriangulationNode:
        overrides = [Parameter("cameras", value=list(CAMERAS))]
        overrides += [Parameter(name, value=value) for name, value in params.items()]
        node = TriangulationNode(context=ros.context, parameter_overrides=overrides)
        started.append(node)
        ros.add(node)
        feeder.wait_connected(node)
        return node

    try:
        yield start
    finally:
        for node in started:
            ros.remove(node)


@pytest.mark.parametrize("method", ["optimal", "linear_eigen"])
def test_three_camera_cloud_equals_triangulate_views(
    start_node: StartNode, feeder: Feeder, method: str
) -> None:
    node = start_node() if method == "optimal" else start_node(method=method)
    assert node.config.method == method and node.config.cameras == CAMERAS
    Ps = rig()
    xs, _ = observations(Ps)
    stamp = next_stamp()
    feeder.send(stamp, xs, Ps)
    cloud = feeder.cloud_for(stamp)
    assert cloud is not None, "no cloud"
    assert cloud.header.frame_id == "cam0_optical"
    names = [f.name for f in cloud.fields]
    assert names == ["x", "y", "z", "reprojection_error", "views", "id", "score"]
    points = cloud_array(cloud)
    sent = xs.astype(np.float32).astype(np.float64)  # what the wire carries
    expected = triangulate_views(Ps, sent, method=cast(Any, method))
    valid = expected.in_front
    assert valid[:15].all() and not valid[15:18].any()
    np.testing.assert_array_equal(np.isfinite(points["x"]), valid)
    for k, name in enumerate("xyz"):
        np.testing.assert_array_equal(points[name][valid], expected.points[valid, k].astype("f4"))
    np.testing.assert_array_equal(points["views"], np.isfinite(xs).all(axis=2).sum(axis=0))
    np.testing.assert_array_equal(points["id"], np.arange(xs.shape[1]))
    assert node.messages_received == (1, 1, 1, 1)
    snapshot = node.diagnostics()
    assert snapshot.camera_info_received == (1, 1, 1)
    keys = dict(snapshot.key_values())
    assert keys["cam2 camera_info received"] == "1"


def test_methods_the_rig_cannot_use_are_rejected_with_a_reason(
    ros: RosContext, start_node: StartNode
) -> None:
    with pytest.raises(ParameterException, match="optimal, linear_eigen with 3 cameras"):
        TriangulationNode(
            context=ros.context,
            parameter_overrides=[
                Parameter("cameras", value=list(CAMERAS)),
                Parameter("method", value="polynomial"),
            ],
        )
    node = start_node()
    (result,) = node.set_parameters([Parameter("method", value="midpoint")])
    assert not result.successful and "optimal, linear_eigen" in result.reason
    assert node.config.method == "optimal"
    (result,) = node.set_parameters([Parameter("method", value="linear_eigen")])
    now: str = node.config.method
    assert result.successful and now == "linear_eigen"
    (result,) = node.set_parameters([Parameter("cameras", value=["a", "b"])])
    assert not result.successful and node.config.cameras == CAMERAS  # read-only


def test_a_frame_waits_for_the_third_camera(start_node: StartNode, feeder: Feeder) -> None:
    node = start_node()
    Ps = rig()
    xs, _ = observations(Ps, n=20)
    stamp = next_stamp()
    for k in (0, 1):
        feeder.infos[k].publish(camera_info_message(Ps[k], stamp_ns=stamp, frame_id=f"c{k}"))
    msg = create_matches(
        header(stamp, "c0"),
        xs[0],
        xs[1],
        more=[xs[2]],
        msg_class=PointCloud2,
        field_class=PointField,
    )
    feeder.matches.publish(msg)
    feeder.ros.spin_for(QUIET)
    assert not [c for c in feeder.clouds if ns_of(c) == stamp]
    assert node.diagnostics().waiting == 1
    feeder.infos[2].publish(camera_info_message(Ps[2], stamp_ns=stamp, frame_id="c2"))
    assert feeder.cloud_for(stamp) is not None
