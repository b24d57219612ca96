"""Tests of the feature_matcher_node through DDS (in-process, launch-free).

A feeder publishes a rendered textured pair as sensor_msgs/Image (and camera_info) and
receives the matches cloud; the cloud must be what tri_node.matching.matcher.match_stereo returns
for
the same images, in the matches schema, with the left image's header.
"""

from __future__ import annotations

import array
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_helpers import RosContext, header, next_stamp
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from msg_adapters import read_matches
from tri_node.data.simulate import TexturedPair, textured_stereo_pair
from tri_node.matching.matcher import MatcherConfig, match_stereo
from tri_node.matching.node import FeatureMatcherNode
from tri_node.triangulation import fundamental_from_projections

PAIR = textured_stereo_pair(np.random.default_rng(1), size=(320, 240), focal_px=300.0)


def image_msg(pixels: np.ndarray, stamp: int, frame_id: str, encoding: str = "mono8") -> Image:
    msg = Image(header=header(stamp, frame_id), encoding=encoding)
    msg.height, msg.width = pixels.shape[:2]
    msg.step = int(pixels.shape[1] * (3 if pixels.ndim == 3 else 1))
    msg.data = array.array("B", np.ascontiguousarray(pixels).tobytes())
    return msg


def info_msg(P: np.ndarray, stamp: int, frame_id: str) -> CameraInfo:
    msg = CameraInfo(header=header(stamp, frame_id), width=320, height=240)
    msg.p = np.asarray(P, dtype=np.float64).ravel()
    msg.k = np.asarray(P[:, :3], dtype=np.float64).ravel()
    return msg


class Rig:
    """The matcher node and a feeder with image/camera_info publishers and a matches sink."""

    def __init__(self, ros: RosContext, **params: Any) -> None:
        reliable = [
            Parameter(f"qos_overrides./{t}.subscription.reliability", value="reliable")
            for t in (
                "left/image_rect",
                "right/image_rect",
                "left/camera_info",
                "right/camera_info",
            )
        ]
        overrides = [Parameter(k, value=v) for k, v in params.items()] + reliable
        self.ros = ros
        self.node = ros.add(FeatureMatcherNode(context=ros.context, parameter_overrides=overrides))
        self.feeder = ros.add(Node("matcher_feeder", context=ros.context))
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.left = self.feeder.create_publisher(Image, "left/image_rect", qos)
        self.right = self.feeder.create_publisher(Image, "right/image_rect", qos)
        self.left_info = self.feeder.create_publisher(CameraInfo, "left/camera_info", qos)
        self.right_info = self.feeder.create_publisher(CameraInfo, "right/camera_info", qos)
        self.matches: list[PointCloud2] = []
        self.feeder.create_subscription(PointCloud2, "matches", self.matches.append, qos)
        publishers = (self.left, self.right, self.left_info, self.right_info)
        assert ros.spin_until(
            lambda: (
                all(p.get_subscription_count() > 0 for p in publishers)
                and self.node.count_subscribers("/matches") > 0
            )
        )

    def send_cameras(self, pair: TexturedPair, stamp: int) -> None:
        self.left_info.publish(info_msg(pair.P0, stamp, "cam_left"))
        self.right_info.publish(info_msg(pair.P1, stamp, "cam_right"))
        self.ros.spin_for(0.05)

    def send_pair(self, pair: TexturedPair, stamp: int, *, right_stamp: int | None = None) -> None:
        self.left.publish(image_msg(pair.left, stamp, "cam_left"))
        self.right.publish(
            image_msg(pair.right, stamp if right_stamp is None else right_stamp, "r")
        )

    def wait(self, count: int) -> bool:
        return self.ros.spin_until(lambda: len(self.matches) >= count)


@pytest.fixture
def ros() -> Iterator[RosContext]:
    s = RosContext()
    try:
        yield s
    finally:
        s.close()


def test_matches_cloud_is_match_stereo_with_the_epipolar_gate(ros: RosContext) -> None:
    rig = Rig(ros)
    stamp = next_stamp()
    rig.send_cameras(PAIR, stamp)
    rig.send_pair(PAIR, stamp)
    assert rig.wait(1)
    (cloud,) = rig.matches
    assert cloud.header.frame_id == "cam_left"
    assert (cloud.header.stamp.sec, cloud.header.stamp.nanosec) == divmod(stamp, 1_000_000_000)
    assert [(f.name, f.datatype) for f in cloud.fields] == [
        ("u0", 7),
        ("v0", 7),
        ("u1", 7),
        ("v1", 7),
        ("id", 6),
        ("score", 7),
        ("rgb", 7),
    ]
    got = read_matches(cloud)
    F = fundamental_from_projections(PAIR.P0, PAIR.P1)
    expected = match_stereo(PAIR.left, PAIR.right, config=MatcherConfig(), F=F)
    assert len(expected) >= 50
    np.testing.assert_array_equal(got.x0, expected.x0.astype(np.float32))
    np.testing.assert_array_equal(got.x1, expected.x1.astype(np.float32))
    np.testing.assert_array_equal(got.extra["id"], np.arange(len(expected)))
    np.testing.assert_array_equal(got.extra["score"], expected.score)


def test_without_camera_info_auto_gating_does_not_gate(ros: RosContext) -> None:
    rig = Rig(ros, ratio=0.95)
    rig.send_pair(PAIR, next_stamp())
    assert rig.wait(1)
    got = read_matches(rig.matches[0])
    ungated = match_stereo(PAIR.left, PAIR.right, config=MatcherConfig(ratio=0.95))
    assert got.x0.shape == ungated.x0.shape


def test_gating_on_waits_for_camera_info(ros: RosContext) -> None:
    rig = Rig(ros, epipolar_gating="on", detector="orb")
    stamp = next_stamp()
    rig.send_pair(PAIR, stamp)
    ros.spin_for(0.3)
    assert rig.matches == []  # held until the cameras are known
    rig.send_cameras(PAIR, stamp)
    assert rig.wait(1)
    F = fundamental_from_projections(PAIR.P0, PAIR.P1)
    expected = match_stereo(PAIR.left, PAIR.right, config=MatcherConfig(detector="orb"), F=F)
    np.testing.assert_array_equal(read_matches(rig.matches[0]).x0, expected.x0.astype(np.float32))


def test_images_pair_only_with_the_same_stamp(ros: RosContext) -> None:
    rig = Rig(ros)
    a, b = next_stamp(), next_stamp()
    rig.send_pair(PAIR, a, right_stamp=b)
    ros.spin_for(0.3)
    assert rig.matches == []
    rig.send_pair(PAIR, b)  # the left image of b completes the right image of b
    assert rig.wait(1)
    assert (rig.matches[0].header.stamp.sec, rig.matches[0].header.stamp.nanosec) == divmod(
        b, 1_000_000_000
    )


def test_rgb_images_are_accepted(ros: RosContext) -> None:
    rig = Rig(ros)
    stamp = next_stamp()
    rgb0 = np.repeat(PAIR.left[..., None], 3, axis=2)
    rgb1 = np.repeat(PAIR.right[..., None], 3, axis=2)
    rig.left.publish(image_msg(rgb0, stamp, "cam_left", "rgb8"))
    rig.right.publish(image_msg(rgb1, stamp, "cam_right", "bgr8"))
    assert rig.wait(1)
    expected = match_stereo(PAIR.left, PAIR.right)
    assert read_matches(rig.matches[0]).x0.shape == expected.x0.shape


def test_invalid_parameters_are_rejected(ros: RosContext) -> None:
    rig = Rig(ros)
    for name, value in (("detector", "surf"), ("ratio", 2.0), ("epipolar_gating", "maybe")):
        (result,) = rig.node.set_parameters([Parameter(name, value=value)])
        assert not result.successful
        assert name in result.reason
    (result,) = rig.node.set_parameters([Parameter("detector", value="orb")])
    assert result.successful
    assert rig.node.config.detector == "orb"
