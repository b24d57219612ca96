"""Tests of triangulation_node over real DDS, in-process (no launch).

One rclpy context, executor and feeder node serve the whole module; each test starts its own
``TriangulationNode`` with the parameters it needs and destroys it afterwards. Real publishers
feed it and a real subscriber receives its clouds, which must equal ``triangulate()`` on the
same inputs (after float32 rounding). Its warnings are read back from ``/rosout``.
"""

from __future__ import annotations

import ast
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml
from numpy.typing import NDArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import InvalidHandle
from rclpy.executors import SingleThreadedExecutor
from rclpy.logging import LoggingSeverity
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import ReliabilityPolicy
from rclpy.serialization import serialize_message
from ros_helpers import (
    QUIET,
    TIMEOUT,
    Feeder,
    RosContext,
    cloud_array,
    iter_fields,
    matches_message,
    next_stamp,
    ns_of,
)
from sensor_msgs.msg import CameraInfo, PointCloud2, PointField

from msg_adapters import AdapterError, parse_cloud
from tri_node.demo import DEMO_K, camera_info_message, demo_scene
from tri_node.demo import main as demo_main
from tri_node.pipeline import PipelineConfig, Problem
from tri_node.ros import TriangulationNode
from tri_node.ros.diagnostics import DiagnosticsConfig
from tri_node.ros.node import NODE_NAME
from tri_node.ros.parameters import PARAMETER_NAMES
from tri_node.ros.transport import QUEUED_PER_TURN, deserialize_matches, take_queued
from tri_node.triangulation import triangulate

ROOT = Path(__file__).resolve().parents[1]
PARAMS_FILE = ROOT / "config" / "params.yaml"
SCENE = demo_scene(np.random.default_rng(11), n=60, sigma=0.5)
N = SCENE.x0.shape[0]

StartNode = Callable[..., TriangulationNode]


# --------------------------------------------------------------------------------------------
# Fixtures and helpers
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ros() -> Iterator[RosContext]:
    with RosContext() as ros:
        yield ros


@pytest.fixture(scope="module")
def feeder(ros: RosContext) -> Feeder:
    return Feeder(ros)


@pytest.fixture
def start_node(ros: RosContext, feeder: Feeder) -> Iterator[StartNode]:
    """Start a TriangulationNode with parameters (keyword arguments) and wait for DDS."""
    started: list[TriangulationNode] = []

    def start(*, cli_args: list[str] | None = None, **params: Any) -> TriangulationNode:
        node = TriangulationNode(
            context=ros.context,
            cli_args=cli_args,
            parameter_overrides=[Parameter(name, value=value) for name, value in params.items()],
        )
        started.append(node)
        ros.add(node)
        if cli_args is None:
            feeder.wait_connected(node)
        return node

    try:
        yield start
    finally:
        for node in started:
            ros.remove(node)


def infos(frame: str = "stereo_left") -> tuple[CameraInfo, CameraInfo]:
    return (
        camera_info_message(SCENE.P0, stamp_ns=0, frame_id=frame),
        camera_info_message(SCENE.P1, stamp_ns=0, frame_id="stereo_right"),
    )


def send_frame(
    feeder: Feeder,
    stamp: int,
    x0: NDArray[np.floating] = SCENE.x0,
    x1: NDArray[np.floating] = SCENE.x1,
    extra: NDArray[np.void] | None = None,
    *,
    cameras: tuple[CameraInfo, CameraInfo] | tuple[()] | None = None,
    frame_id: str = "stereo_left",
) -> None:
    """Publish the camera_infos (unless ``cameras`` is ()) and then the matches at ``stamp``."""
    if cameras != ():
        feeder.send_cameras(stamp, *(cameras or infos()))
    feeder.matches.publish(matches_message(stamp, x0, x1, extra, frame_id=frame_id))


def wire(x: NDArray[np.floating]) -> NDArray[np.float64]:
    """Pixels as the node reads them from a FLOAT32 matches cloud."""
    return np.asarray(x, dtype=np.float32).astype(np.float64)


def expect_cloud(feeder: Feeder, stamp: int) -> NDArray[np.void]:
    msg = feeder.cloud_for(stamp)
    assert msg is not None, f"no cloud with stamp {stamp}"
    return cloud_array(msg)


def assert_equals_core(
    cloud: NDArray[np.void],
    x0: NDArray[np.floating] = SCENE.x0,
    x1: NDArray[np.floating] = SCENE.x1,
    *,
    P0: NDArray[np.float64] = SCENE.P0,
    P1: NDArray[np.float64] = SCENE.P1,
    rows: Any = slice(None),
    on_wire: bool = True,
    **options: Any,
) -> Any:
    """Check that x, y, z and reprojection_error are triangulate()'s, rounded to float32.

    The inputs are those the node received: with ``on_wire`` the pixels are rounded to float32
    as the matches cloud carries them.
    """
    if on_wire:
        x0, x1 = wire(x0), wire(x1)
    expected = triangulate(P0, P1, x0, x1, **options)
    ok = expected.valid & expected.in_front
    xyz = np.where(ok[:, None], expected.points, np.nan)[rows]
    for k, name in enumerate("xyz"):
        np.testing.assert_array_equal(cloud[name], xyz[:, k].astype(np.float32))
    np.testing.assert_array_equal(
        cloud["reprojection_error"], expected.reprojection_error[rows].astype(np.float32)
    )
    return expected


def warned(feeder: Feeder, *needles: str) -> str:
    log = feeder.log_with(*needles)
    assert log is not None, f"no /rosout warning containing {needles}"
    assert log.level == 30  # WARN
    assert log.name == NODE_NAME
    return str(log.msg)


# --------------------------------------------------------------------------------------------
# The output cloud
# --------------------------------------------------------------------------------------------


def test_cloud_equals_triangulate_with_the_documented_layout(
    start_node: StartNode, feeder: Feeder
) -> None:
    node = start_node()
    stamp = next_stamp()
    send_frame(feeder, stamp)
    msg = feeder.cloud_for(stamp)
    assert msg is not None
    assert msg.header.frame_id == "stereo_left"  # from the left camera_info
    assert (msg.height, msg.width) == (1, N)
    assert list(iter_fields(msg)) == [
        ("x", 0, PointField.FLOAT32, 1),
        ("y", 4, PointField.FLOAT32, 1),
        ("z", 8, PointField.FLOAT32, 1),
        ("reprojection_error", 12, PointField.FLOAT32, 1),
    ]
    assert msg.is_dense
    cloud = cloud_array(msg)
    assert_equals_core(cloud)
    xyz = np.stack([cloud[n] for n in "xyz"], axis=1)
    assert np.median(np.linalg.norm(xyz - SCENE.X, axis=1)) < 0.2
    assert node.frames_published == 1


def points_publisher(node: TriangulationNode) -> Any:
    (publisher,) = [p for p in node.publishers if p.topic_name == "/points"]
    return publisher


def test_qos_sensor_data_in_reliable_out_and_overridable(
    start_node: StartNode, feeder: Feeder
) -> None:
    node = start_node()
    graph = feeder.node
    for topic in ("/matches", "/left/camera_info", "/right/camera_info"):
        (sub,) = [
            i for i in graph.get_subscriptions_info_by_topic(topic) if i.node_name == NODE_NAME
        ]
        assert sub.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
    (pub,) = [i for i in graph.get_publishers_info_by_topic("/points") if i.node_name == NODE_NAME]
    assert pub.qos_profile.reliability == ReliabilityPolicy.RELIABLE
    assert points_publisher(node).qos_profile.depth == 10
    assert node.has_parameter("qos_overrides./matches.subscription.depth")
    feeder.ros.remove(node)

    overridden = TriangulationNode(
        context=feeder.ros.context,
        parameter_overrides=[
            Parameter("qos_overrides./points.publisher.reliability", value="best_effort"),
            Parameter("qos_overrides./points.publisher.depth", value=3),
        ],
    )
    feeder.ros.add(overridden)
    try:
        assert feeder.ros.spin_until(
            lambda: any(
                i.node_name == NODE_NAME for i in graph.get_publishers_info_by_topic("/points")
            )
        )
        (pub,) = [
            i for i in graph.get_publishers_info_by_topic("/points") if i.node_name == NODE_NAME
        ]
        assert pub.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        assert points_publisher(overridden).qos_profile.depth == 3
    finally:
        feeder.ros.remove(overridden)


def test_remapped_matches_topic(start_node: StartNode, ros: RosContext) -> None:
    remapped = Feeder(ros, matches_topic="stereo/matches", name="remap_feeder")
    try:
        node = start_node(cli_args=["--ros-args", "-r", "matches:=stereo/matches"])
        remapped.wait_connected(node)
        assert node.resolve_topic_name("matches") == "/stereo/matches"
        stamp = next_stamp()
        send_frame(remapped, stamp)
        assert_equals_core(expect_cloud(remapped, stamp))
    finally:
        ros.remove(remapped.node)


def test_carried_fields_follow_the_points(start_node: StartNode, feeder: Feeder) -> None:
    start_node(keep_invalid=False)
    extra = np.zeros(N, dtype=[("id", "<u4"), ("score", "<f4")])
    extra["id"] = np.arange(N) * 7 + 1
    extra["score"] = np.linspace(0.0, 1.0, N)
    x0 = SCENE.x0.copy()
    x0[[4, 9]] = np.nan
    stamp = next_stamp()
    send_frame(feeder, stamp, x0, SCENE.x1, extra)
    msg = feeder.cloud_for(stamp)
    assert msg is not None
    assert [f[0] for f in iter_fields(msg)] == ["x", "y", "z", "reprojection_error", "id", "score"]
    cloud = cloud_array(msg)
    kept = np.setdiff1d(np.arange(N), [4, 9])
    np.testing.assert_array_equal(cloud["id"], extra["id"][kept])
    np.testing.assert_array_equal(cloud["score"], extra["score"][kept])
    assert_equals_core(cloud, x0, SCENE.x1, rows=kept)
    assert msg.is_dense


def test_keep_invalid_publishes_nan_rows(start_node: StartNode, feeder: Feeder) -> None:
    start_node(keep_invalid=True)
    x1 = SCENE.x1.copy()
    x1[[0, 17]] = np.nan
    stamp = next_stamp()
    send_frame(feeder, stamp, SCENE.x0, x1)
    msg = feeder.cloud_for(stamp)
    assert msg is not None and msg.width == N
    assert not msg.is_dense
    cloud = cloud_array(msg)
    assert np.isnan(cloud["x"][[0, 17]]).all()
    assert_equals_core(cloud, SCENE.x0, x1)


def test_frame_id_parameter_overrides_the_camera_frame(
    start_node: StartNode, feeder: Feeder
) -> None:
    start_node(frame_id="rig")
    stamp = next_stamp()
    send_frame(feeder, stamp)
    msg = feeder.cloud_for(stamp)
    assert msg is not None and msg.header.frame_id == "rig"


def test_publish_covariance(start_node: StartNode, feeder: Feeder) -> None:
    start_node(publish_covariance=True, pixel_sigma=0.5)
    stamp = next_stamp()
    send_frame(feeder, stamp)
    msg = feeder.cloud_for(stamp)
    assert msg is not None
    names = [f[0] for f in iter_fields(msg)]
    assert names[4:] == ["cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz"]
    assert all(f[2] == PointField.FLOAT32 for f in iter_fields(msg))
    cloud = cloud_array(msg)
    expected = assert_equals_core(cloud, sigma_px=0.5)
    for name, (i, j) in zip(
        names[4:], [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)], strict=True
    ):
        np.testing.assert_array_equal(cloud[name], expected.covariance[:, i, j].astype(np.float32))


def test_cameras_from_parameters_need_no_camera_info(start_node: StartNode, feeder: Feeder) -> None:
    start_node(left_p=SCENE.P0.ravel().tolist(), right_p=SCENE.P1.ravel().tolist())
    stamp = next_stamp()
    send_frame(feeder, stamp, cameras=(), frame_id="matches_frame")
    msg = feeder.cloud_for(stamp)
    assert msg is not None
    assert msg.header.frame_id == "matches_frame"  # no camera_info to take it from
    assert_equals_core(cloud_array(msg))


def camera_info_topics(node: TriangulationNode) -> list[str]:
    return sorted(s.topic_name for s in node.subscriptions if "camera_info" in s.topic_name)


def test_a_camera_given_as_a_parameter_has_no_camera_info_subscription(
    start_node: StartNode, feeder: Feeder, ros: RosContext
) -> None:
    # Each subscription costs the executor's every turn: only those the cameras need.
    node = start_node(left_p=SCENE.P0.ravel().tolist())
    assert camera_info_topics(node) == ["/right/camera_info"]
    (result,) = node.set_parameters([Parameter("right_p", value=SCENE.P1.ravel().tolist())])
    assert result.successful
    assert camera_info_topics(node) == []
    results = node.set_parameters_atomically(
        [Parameter("left_p", value=[]), Parameter("right_p", value=[])]
    )
    assert results.successful, results.reason
    assert camera_info_topics(node) == ["/left/camera_info", "/right/camera_info"]
    # The new subscriptions work: camera_infos pair with the matches again (sent until the
    # new subscriptions have matched the feeder's publishers).
    for _ in range(50):
        stamp = next_stamp()
        send_frame(feeder, stamp, frame_id="matches_frame")
        msg = feeder.cloud_for(stamp, timeout=0.2)
        if msg is not None:
            break
    assert msg is not None
    assert msg.header.frame_id == "stereo_left"  # from the left camera_info
    assert_equals_core(cloud_array(msg))


def test_only_the_data_topics_have_qos_event_handlers(start_node: StartNode) -> None:
    # Each QoS event handler costs the executor's every turn: /diagnostics has none (its
    # subscribers report an incompatible QoS on their side); matches and points keep rclpy's
    # default warnings about incompatible QoS and types.
    node = start_node()
    by_topic = {pub.topic_name: pub for pub in node.publishers}
    by_topic.update({sub.topic_name: sub for sub in node.subscriptions})
    assert by_topic["/diagnostics"].event_handlers == []
    for topic in ("/points", "/matches"):
        assert len(by_topic[topic].event_handlers) == 2, topic
    handlers = {id(h) for entity in by_topic.values() for h in entity.event_handlers}
    assert handlers <= {id(w) for w in node.waitables}


def test_frame_debug_line_is_logged_only_at_debug_level(
    start_node: StartNode, feeder: Feeder, capfd: pytest.CaptureFixture[str]
) -> None:
    # The node skips formatting the per-frame line unless its logger is at DEBUG.
    node = start_node(left_p=SCENE.P0.ravel().tolist(), right_p=SCENE.P1.ravel().tolist())
    n = SCENE.x0.shape[0]
    line = f"{n}/{n} valid, median reprojection error"
    for level, logged in ((LoggingSeverity.DEBUG, True), (LoggingSeverity.INFO, False)):
        node.get_logger().set_level(level)
        stamp = next_stamp()
        send_frame(feeder, stamp, cameras=())
        assert feeder.cloud_for(stamp) is not None
        err = capfd.readouterr().err
        assert (f"frame {stamp} ns: {line}" in err) == logged, err


def test_undistort_matches_cv2_then_triangulate(start_node: StartNode, feeder: Feeder) -> None:
    start_node(undistort=True)
    D = np.array([-0.25, 0.07, 0.0008, -0.0012, -0.008])
    raw = []
    for P in (SCENE.P0, SCENE.P1):
        centre = -np.linalg.solve(P[:, :3], P[:, 3])
        pixels, _ = cv2.projectPoints(SCENE.X - centre, np.zeros(3), np.zeros(3), DEMO_K, D)
        raw.append(np.asarray(pixels, dtype=np.float64).reshape(-1, 2))
    cameras = tuple(
        camera_info_message(P, stamp_ns=0, frame_id=f, K=DEMO_K, D=D.tolist())
        for P, f in ((SCENE.P0, "stereo_left"), (SCENE.P1, "stereo_right"))
    )
    stamp = next_stamp()
    send_frame(feeder, stamp, raw[0], raw[1], cameras=(cameras[0], cameras[1]))
    cloud = expect_cloud(feeder, stamp)
    undistorted = [
        np.asarray(
            cv2.undistortPoints(wire(x).reshape(-1, 1, 2), DEMO_K, D, R=np.eye(3), P=P),
            dtype=np.float64,
        ).reshape(-1, 2)
        for x, P in zip(raw, (SCENE.P0, SCENE.P1), strict=True)
    ]
    assert_equals_core(cloud, undistorted[0], undistorted[1], on_wire=False)
    xyz = np.stack([cloud[n] for n in "xyz"], axis=1)
    assert np.max(np.linalg.norm(xyz - SCENE.X, axis=1)) < 0.05


# --------------------------------------------------------------------------------------------
# Synchronisation
# --------------------------------------------------------------------------------------------


def test_exact_sync_in_either_arrival_order(start_node: StartNode, feeder: Feeder) -> None:
    start_node(camera_sync="exact")
    first = next_stamp()
    send_frame(feeder, first)
    assert_equals_core(expect_cloud(feeder, first))
    second = next_stamp()
    feeder.matches.publish(matches_message(second, SCENE.x0, SCENE.x1))
    feeder.ros.spin_for(QUIET)
    assert feeder.clouds_for(second) == []  # waiting for its camera_info
    feeder.send_cameras(second, *infos())
    assert_equals_core(expect_cloud(feeder, second))


def test_approximate_sync_within_the_slop(start_node: StartNode, feeder: Feeder) -> None:
    start_node(camera_sync="approximate", sync_slop=0.01)
    stamp = next_stamp()
    feeder.send_cameras(stamp + 4_000_000, *infos())  # 4 ms later
    feeder.matches.publish(matches_message(stamp, SCENE.x0, SCENE.x1))
    assert_equals_core(expect_cloud(feeder, stamp))


def test_latest_sync_reuses_the_last_camera_info(start_node: StartNode, feeder: Feeder) -> None:
    start_node(camera_sync="latest")
    feeder.send_cameras(next_stamp(), *infos())
    feeder.ros.spin_for(0.05)
    for _ in range(3):
        stamp = next_stamp()
        feeder.matches.publish(matches_message(stamp, SCENE.x0, SCENE.x1))
        assert_equals_core(expect_cloud(feeder, stamp))


def test_never_matching_stamps_warn_with_the_fix_and_the_node_recovers(
    start_node: StartNode, feeder: Feeder
) -> None:
    node = start_node(camera_sync="exact", queue_size=2)
    stamps = [next_stamp() for _ in range(3)]
    for stamp in stamps:
        feeder.send_cameras(stamp + 1_000, *infos())  # 1 µs off: never equal
        feeder.matches.publish(matches_message(stamp, SCENE.x0, SCENE.x1))
        feeder.ros.spin_for(0.02)
    message = warned(feeder, "[no_matching_stamp]", f"stamp {stamps[0]} ns")
    assert "camera_sync:=latest" in message and "camera_sync:=approximate" in message
    assert all(feeder.clouds_for(s) == [] for s in stamps)
    good = next_stamp()
    send_frame(feeder, good)
    assert_equals_core(expect_cloud(feeder, good))
    # Each of the three was dropped once the camera queue had moved past its stamp.
    assert node.problem_counts == {Problem.NO_MATCHING_STAMP: 3}


# --------------------------------------------------------------------------------------------
# Bad input: the node warns, drops or flags, and processes the next valid frame
# --------------------------------------------------------------------------------------------


def malformed_clouds(stamp: int) -> list[PointCloud2]:
    missing = matches_message(stamp, SCENE.x0, SCENE.x1)
    missing.fields = [f for f in missing.fields if f.name != "v1"]
    tall = matches_message(stamp, SCENE.x0, SCENE.x1)
    tall.height, tall.width = 2, N // 2
    tall.row_step = tall.point_step * tall.width
    short = matches_message(stamp, SCENE.x0, SCENE.x1)
    short.data = short.data[: len(short.data) // 2]
    return [missing, tall, short]


def test_malformed_clouds(start_node: StartNode, feeder: Feeder) -> None:
    node = start_node()
    for msg in malformed_clouds(stamp := next_stamp()):
        feeder.send_cameras(stamp, *infos())
        feeder.matches.publish(msg)
        feeder.ros.spin_for(0.02)
    message = warned(feeder, "[malformed_matches]", f"stamp {stamp} ns")
    assert "u0, v0, u1, v1" in message
    assert node.problem_counts == {Problem.MALFORMED_MATCHES: 3}
    assert feeder.clouds_for(stamp) == []
    good = next_stamp()
    send_frame(feeder, good)
    assert_equals_core(expect_cloud(feeder, good))


def test_matches_are_read_in_place_else_deserialised_else_dropped(
    start_node: StartNode, feeder: Feeder
) -> None:
    """The serialised matches: parse_cloud reads plain CDR; rclpy deserialises what it cannot."""
    node = start_node(left_p=SCENE.P0.ravel().tolist(), right_p=SCENE.P1.ravel().tolist())
    plain = serialize_message(matches_message(0, SCENE.x0, SCENE.x1))
    # parse_cloud refuses more than 3 bytes after the message; rclpy's deserialiser reads it.
    padded = plain + bytes(8)
    with pytest.raises(AdapterError):
        parse_cloud(padded)
    assert isinstance(deserialize_matches(padded), PointCloud2)
    garbage = b"\x00\x07\x00\x00" + bytes(3)  # neither plain CDR nor anything rclpy reads
    with pytest.raises(ValueError):
        deserialize_matches(garbage)
    node._on_matches(garbage)
    assert node.problem_counts == {Problem.MALFORMED_MATCHES: 1}
    assert "cannot be deserialised as a sensor_msgs/PointCloud2" in warned(
        feeder, "[malformed_matches]", "message of 7 bytes"
    )
    for data in (padded, plain):  # both give the frame, through the real subscription path
        stamp = next_stamp()
        msg = matches_message(stamp, SCENE.x0, SCENE.x1)
        raw = serialize_message(msg) + (bytes(8) if data is padded else b"")
        node._on_matches(raw)
        feeder.ros.spin_for(0.05)
        assert_equals_core(expect_cloud(feeder, stamp))
    assert node.problem_counts == {Problem.MALFORMED_MATCHES: 1}


# --------------------------------------------------------------------------------------------
# Messages queued behind the one the executor took
# --------------------------------------------------------------------------------------------


class _FakeHandle:
    """A subscription handle with a queue, as rclpy's executor sees it (``take_message``)."""

    def __init__(self, queue: list[bytes], *, destroyed: bool = False) -> None:
        self.queue = queue
        self.destroyed = destroyed
        self.entered = 0

    def __enter__(self) -> _FakeHandle:
        if self.destroyed:
            raise InvalidHandle("destroyed")
        self.entered += 1
        return self

    def __exit__(self, *exc: object) -> None:
        self.entered -= 1

    def take_message(self, msg_type: type, raw: bool) -> tuple[bytes, dict[str, int]] | None:
        assert self.entered == 1  # only inside the handle's context, as the executor takes
        assert msg_type is PointCloud2 and raw
        return (self.queue.pop(0), {}) if self.queue else None


class _FakeSubscription:
    msg_type = PointCloud2

    def __init__(self, handle: _FakeHandle) -> None:
        self.handle = handle


def test_take_queued_takes_the_queue_in_order_up_to_its_limits() -> None:
    seen: list[bytes] = []

    def callback(data: bytes) -> bool:
        seen.append(data)
        return True

    queue = [bytes([k]) for k in range(40)]
    sub = _FakeSubscription(_FakeHandle(queue))
    assert take_queued(sub, callback, deadline=math.inf) == QUEUED_PER_TURN  # type: ignore[arg-type]
    assert seen == [bytes([k]) for k in range(QUEUED_PER_TURN)]
    assert queue[0] == bytes([QUEUED_PER_TURN])  # the rest stays queued, in order
    assert take_queued(sub, callback, deadline=math.inf, limit=100) == 40 - QUEUED_PER_TURN  # type: ignore[arg-type]
    assert seen == [bytes([k]) for k in range(40)] and queue == []
    assert take_queued(sub, callback, deadline=math.inf) == 0  # type: ignore[arg-type]
    # The deadline: the clock is read before each take.
    queue.extend(bytes([k]) for k in range(5))
    ticks = iter([0.0, 1.0, 2.0, 3.0])
    taken = take_queued(sub, callback, deadline=2.0, clock=lambda: next(ticks))  # type: ignore[arg-type]
    assert taken == 2 and len(queue) == 3


def test_take_queued_stops_when_the_callback_says_so_or_the_handle_is_gone() -> None:
    seen: list[bytes] = []
    queue = [b"a", b"b", b"c"]
    sub = _FakeSubscription(_FakeHandle(queue))
    # The message the callback stops at was handed over; the next stays queued.
    assert take_queued(sub, lambda d: bool(seen.append(d)), deadline=math.inf) == 1  # type: ignore[arg-type]
    assert seen == [b"a"] and queue == [b"b", b"c"]
    gone = _FakeSubscription(_FakeHandle([b"x"], destroyed=True))
    assert take_queued(gone, lambda d: True, deadline=math.inf) == 0  # type: ignore[arg-type]


def _queue_matches(
    ros: RosContext, feeder: Feeder, stamps: list[int], *, cameras: bool = False
) -> None:
    """Publish matches at ``stamps`` (each after its camera_infos if ``cameras``) unspun.

    Nothing spins the node meanwhile. Returns once a probe subscription of this process, spun
    by an executor of its own, has them all, and a little later: by then they wait in the
    node's queues too.
    """
    probe = Node("queue_probe", context=ros.context)
    executor = SingleThreadedExecutor(context=ros.context)
    got: list[bytes] = []
    publishers = [feeder.left, feeder.right, feeder.matches] if cameras else [feeder.matches]
    try:
        probe.create_subscription(PointCloud2, "matches", got.append, 10, raw=True)
        if cameras:
            for topic in ("left/camera_info", "right/camera_info"):
                probe.create_subscription(CameraInfo, topic, got.append, 10, raw=True)
        executor.add_node(probe)
        deadline = time.monotonic() + TIMEOUT
        while (
            any(p.get_subscription_count() < 2 for p in publishers) and time.monotonic() < deadline
        ):
            executor.spin_once(timeout_sec=0.01)
        for stamp in stamps:
            if cameras:
                feeder.send_cameras(stamp, *infos())
            feeder.matches.publish(matches_message(stamp, SCENE.x0, SCENE.x1))
        while len(got) < len(stamps) * len(publishers) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        assert len(got) == len(stamps) * len(publishers), "the probe did not receive them"
        time.sleep(QUIET)
    finally:
        executor.shutdown()
        probe.destroy_node()


def _count_turns(node: TriangulationNode) -> list[int]:
    """Count the executor's calls of the node's matches subscription (one a turn)."""
    (sub,) = [s for s in node.subscriptions if s.topic_name.endswith("/matches")]
    turns = [0]
    callback = sub.callback

    def counted(data: bytes) -> None:
        turns[0] += 1
        callback(data)

    sub.callback = counted
    return turns


def test_queued_matches_are_taken_in_one_turn_none_lost_or_reordered(
    start_node: StartNode, feeder: Feeder, ros: RosContext
) -> None:
    node = start_node(left_p=SCENE.P0.ravel().tolist(), right_p=SCENE.P1.ravel().tolist())
    turns = _count_turns(node)
    stamps = [next_stamp() for _ in range(4)]  # within the sensor-data depth of 5
    _queue_matches(ros, feeder, stamps)
    first = len(feeder.clouds)
    assert ros.spin_until(lambda: len(feeder.clouds) >= first + len(stamps))
    assert [ns_of(msg) for msg in feeder.clouds[first:]] == stamps
    for msg in feeder.clouds[first:]:
        assert_equals_core(cloud_array(msg))
    assert 1 <= turns[0] < len(stamps)  # the executor took one; the node the others


def _count_every_turn(node: TriangulationNode) -> list[int]:
    """Count the executor's calls of the node's matches and camera_info subscriptions."""
    turns = [0]
    for sub in node.subscriptions:
        if sub.topic_name.endswith(("/matches", "/camera_info")):

            def counted(data: bytes, callback: Any = sub.callback) -> None:
                turns[0] += 1
                callback(data)

            sub.callback = counted
    return turns


def test_frames_queued_with_their_camera_infos_are_taken_in_one_turn(
    start_node: StartNode, feeder: Feeder, ros: RosContext
) -> None:
    node = start_node()  # camera_sync exact: the cameras come from camera_info
    turns = _count_every_turn(node)
    stamps = [next_stamp() for _ in range(3)]  # 9 messages, within each topic's depth of 5
    _queue_matches(ros, feeder, stamps, cameras=True)
    first = len(feeder.clouds)
    assert ros.spin_until(lambda: len(feeder.clouds) >= first + len(stamps))
    assert [ns_of(msg) for msg in feeder.clouds[first:]] == stamps
    for msg in feeder.clouds[first:]:
        assert_equals_core(cloud_array(msg))
    # The executor took one message (or two, if its wait saw several topics ready: rclpy then
    # calls each ready subscription, and one finds its queue already taken); the node the rest.
    assert 1 <= turns[0] <= 3 < 3 * len(stamps)
    assert node.messages_received == (3, 3, 3)


def test_queued_matches_wait_their_turn_while_a_frame_waits_for_its_camera_info(
    start_node: StartNode, feeder: Feeder, ros: RosContext
) -> None:
    node = start_node()  # camera_sync exact: each matches waits for its camera_infos
    turns = _count_turns(node)
    stamps = [next_stamp() for _ in range(3)]
    _queue_matches(ros, feeder, stamps)
    assert ros.spin_until(lambda: node.messages_received[0] >= len(stamps))
    # Each turn stopped after its matches, which waited: the camera_info callbacks came next.
    assert turns[0] == len(stamps)
    for stamp in stamps:
        feeder.send_cameras(stamp, *infos())
    for stamp in stamps:
        assert_equals_core(expect_cloud(feeder, stamp))


def test_nan_matches_are_flagged_with_a_warning(start_node: StartNode, feeder: Feeder) -> None:
    start_node()
    x0 = SCENE.x0.copy()
    x0[:5] = np.nan
    stamp = next_stamp()
    send_frame(feeder, stamp, x0, SCENE.x1)
    cloud = expect_cloud(feeder, stamp)
    assert np.isnan(cloud["z"][:5]).all() and np.isfinite(cloud["z"][5:]).all()
    assert "5 of 60" in warned(feeder, "[nonfinite_matches]", f"stamp {stamp} ns")
    good = next_stamp()
    send_frame(feeder, good)
    assert_equals_core(expect_cloud(feeder, good))


@pytest.mark.parametrize("kind", ["zeros", "rank2", "nan"])
def test_degenerate_camera_info(start_node: StartNode, feeder: Feeder, kind: str) -> None:
    start_node()
    left, right = infos()
    P = {"zeros": np.zeros((3, 4)), "rank2": SCENE.P0.copy(), "nan": SCENE.P0.copy()}[kind]
    if kind == "rank2":
        P[2] = P[0] - P[1]
    if kind == "nan":
        P[1, 1] = np.nan
    left.p = P.ravel()
    stamp = next_stamp()
    send_frame(feeder, stamp, cameras=(left, right))
    message = warned(feeder, "[invalid_camera_info]", f"stamp {stamp} ns")
    assert "left/camera_info" in message and "left_p" in message
    feeder.ros.spin_for(QUIET)
    assert feeder.clouds_for(stamp) == []
    good = next_stamp()
    send_frame(feeder, good)
    assert_equals_core(expect_cloud(feeder, good))


def test_missing_camera_info(start_node: StartNode, feeder: Feeder) -> None:
    start_node(camera_sync="latest", queue_size=1)
    first, second = next_stamp(), next_stamp()
    feeder.matches.publish(matches_message(first, SCENE.x0, SCENE.x1))
    feeder.ros.spin_for(0.02)
    feeder.matches.publish(matches_message(second, SCENE.x0, SCENE.x1))
    message = warned(feeder, "[no_camera_info]", f"stamp {first} ns")
    assert "left/camera_info and right/camera_info" in message
    # The second matches is still queued and goes out with the first camera_infos.
    feeder.send_cameras(next_stamp(), *infos())
    assert_equals_core(expect_cloud(feeder, second))
    assert feeder.clouds_for(first) == []


def test_max_points_drops_big_frames(start_node: StartNode, feeder: Feeder) -> None:
    start_node(max_points=N - 1)
    big = next_stamp()
    send_frame(feeder, big)
    assert f"{N} matches > max_points={N - 1}" in warned(feeder, "[too_many_points]", str(big))
    small = next_stamp()
    send_frame(feeder, small, SCENE.x0[:10], SCENE.x1[:10])
    assert_equals_core(expect_cloud(feeder, small), SCENE.x0[:10], SCENE.x1[:10])
    assert feeder.clouds_for(big) == []


def test_warnings_are_throttled_per_problem(start_node: StartNode, feeder: Feeder) -> None:
    node = start_node(max_points=1)
    stamps = [next_stamp() for _ in range(3)]
    for stamp in stamps:
        send_frame(feeder, stamp)
        feeder.ros.spin_for(0.02)
    warned(feeder, "[too_many_points]", str(stamps[0]))
    feeder.ros.spin_for(0.1)
    logged = [log for log in feeder.logs if "[too_many_points]" in log.msg]
    assert sum(str(s) in log.msg for s in stamps for log in logged) == 1
    assert node.problem_counts == {Problem.TOO_MANY_POINTS: 3}
    # A different problem is not silenced by the first one's throttle.
    x0 = SCENE.x0[:1].copy()
    x0[0] = np.nan
    stamp = next_stamp()
    send_frame(feeder, stamp, x0, SCENE.x1[:1])
    warned(feeder, "[nonfinite_matches]", str(stamp))


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------


def test_parameters_are_declared_with_descriptors(start_node: StartNode) -> None:
    node = start_node()
    descriptors = {d.name: d for d in node.describe_parameters(list(PARAMETER_NAMES))}
    assert set(descriptors) == set(PARAMETER_NAMES)
    assert all(d.description for d in descriptors.values())
    for name in ("sync_slop", "max_reprojection_error", "min_parallax_deg", "pixel_sigma"):
        assert len(descriptors[name].floating_point_range) == 1, name
    for name in ("queue_size", "max_points"):
        assert len(descriptors[name].integer_range) == 1, name
    assert "lindstrom" in descriptors["method"].additional_constraints
    defaults = PipelineConfig()
    for name in PARAMETER_NAMES:
        value = node.get_parameter(name).value
        expected = getattr(defaults, name)
        assert (tuple(value) if isinstance(expected, tuple) else value) == expected, name


def test_params_file_matches_the_code_defaults() -> None:
    with PARAMS_FILE.open() as stream:
        values = yaml.safe_load(stream)["/**/triangulation_node"]["ros__parameters"]
    diagnostics = values.pop("diagnostics")
    assert diagnostics == asdict(DiagnosticsConfig())
    assert set(values) == set(PARAMETER_NAMES)
    defaults = PipelineConfig()
    for name, value in values.items():
        expected = getattr(defaults, name)
        assert (tuple(value) if isinstance(expected, tuple) else value) == expected, name
        assert type(value) is type(expected) or isinstance(expected, tuple), name


def test_params_file_through_ros_args(tmp_path: Path) -> None:
    """``--ros-args --params-file``, parsed by rcl, for the shipped file and an edited copy."""
    edited = PARAMS_FILE.read_text()
    for old, new in (
        ("method: polynomial", "method: midpoint"),
        ("camera_sync: exact", "camera_sync: latest"),
        ('frame_id: ""', "frame_id: from_file"),
        ("keep_invalid: true", "keep_invalid: false"),
    ):
        assert old in edited
        edited = edited.replace(old, new)
    custom = tmp_path / "params.yaml"
    custom.write_text(edited)
    for path, expected in (
        (PARAMS_FILE, PipelineConfig()),
        (
            custom,
            PipelineConfig(
                method="midpoint", camera_sync="latest", frame_id="from_file", keep_invalid=False
            ),
        ),
    ):
        ros = RosContext(args=["--ros-args", "--params-file", str(path)])
        try:
            feeder = Feeder(ros)
            node = ros.add(TriangulationNode(context=ros.context))
            assert node.config == expected
            feeder.wait_connected(node)
            stamp = next_stamp()
            feeder.send_cameras(stamp - 5_000_000, *infos())  # different stamp: needs latest
            feeder.matches.publish(matches_message(stamp, SCENE.x0, SCENE.x1))
            if expected.camera_sync == "latest":
                msg = feeder.cloud_for(stamp)
                assert msg is not None and msg.header.frame_id == "from_file"
                assert_equals_core(cloud_array(msg), method="midpoint")
            else:
                ros.spin_for(QUIET)
                assert feeder.clouds_for(stamp) == []
        finally:
            ros.close()


def set_remotely(feeder: Feeder, **params: Any) -> list[SetParametersResult]:
    """Set parameters through the node's parameter service, as ``ros2 param set`` does."""
    client = AsyncParameterClient(feeder.node, NODE_NAME)
    assert client.wait_for_services(timeout_sec=5.0)
    future = client.set_parameters([Parameter(k, value=v) for k, v in params.items()])
    assert feeder.ros.spin_until(future.done)
    response = future.result()
    assert response is not None
    return list(response.results)


def test_parameters_set_at_run_time_take_effect(start_node: StartNode, feeder: Feeder) -> None:
    node = start_node()
    (result,) = set_remotely(feeder, method="midpoint")
    assert result.successful
    assert node.config.method == "midpoint"
    stamp = next_stamp()
    send_frame(feeder, stamp)
    assert_equals_core(expect_cloud(feeder, stamp), method="midpoint")

    # Switching to latest sync keeps the queued matches and releases them.
    queued = next_stamp()
    feeder.matches.publish(matches_message(queued, SCENE.x0, SCENE.x1))
    feeder.ros.spin_for(0.05)
    assert feeder.clouds_for(queued) == []
    assert node.set_parameters([Parameter("camera_sync", value="latest")])[0].successful
    assert_equals_core(expect_cloud(feeder, queued), method="midpoint")


@pytest.mark.parametrize(
    ("params", "needles"),
    [
        ({"method": "bogus"}, ["method", "polynomial", "bogus"]),
        ({"camera_sync": "sometimes"}, ["camera_sync", "sometimes"]),
        ({"queue_size": 0}, ["queue_size"]),
        ({"pixel_sigma": 0.0}, ["pixel_sigma", "> 0"]),
        ({"max_reprojection_error": -1.0}, ["max_reprojection_error"]),
        ({"left_p": [1.0, 2.0, 3.0]}, ["left_p", "12 numbers", "3"]),
        ({"right_p": "twelve numbers"}, ["right_p"]),
        ({"max_points": 2.5}, []),  # wrong type, rejected by rclpy itself
    ],
)
def test_invalid_parameters_are_rejected_with_a_reason(
    start_node: StartNode, feeder: Feeder, params: dict[str, Any], needles: list[str]
) -> None:
    node = start_node()
    before = node.config
    (result,) = set_remotely(feeder, **params)
    assert not result.successful
    for needle in needles:
        assert needle in result.reason
    assert node.config == before
    stamp = next_stamp()
    send_frame(feeder, stamp)
    assert_equals_core(expect_cloud(feeder, stamp))


def test_invalid_parameter_combination_is_rejected(start_node: StartNode) -> None:
    node = start_node(left_p=SCENE.P0.ravel().tolist(), right_p=SCENE.P1.ravel().tolist())
    (result,) = node.set_parameters([Parameter("undistort", value=True)])
    assert not result.successful and "undistort" in result.reason and "left_p" in result.reason
    assert node.config.undistort is False
    # Clearing the cameras and enabling undistort together is accepted (checked atomically).
    results = node.set_parameters_atomically(
        [
            Parameter("left_p", value=[]),
            Parameter("right_p", value=[]),
            Parameter("undistort", value=True),
        ]
    )
    assert results.successful, results.reason
    assert node.config.undistort and node.config.fixed_projections == (None, None)


def test_invalid_startup_parameter_raises(ros: RosContext) -> None:
    from rclpy.exceptions import ParameterException

    with pytest.raises(ParameterException, match="bogus"):
        TriangulationNode(
            context=ros.context, parameter_overrides=[Parameter("method", value="bogus")]
        )


# --------------------------------------------------------------------------------------------
# Executable, demo, launch file
# --------------------------------------------------------------------------------------------


def run_node(*ros_args: str) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1", RCUTILS_COLORIZED_OUTPUT="0")
    return subprocess.Popen(
        [sys.executable, "-m", "tri_node.ros.node", "--ros-args", *ros_args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for_line(process: subprocess.Popen[str], needle: str, timeout: float = 20.0) -> str:
    assert process.stderr is not None
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        if not line:
            break
        seen.append(line)
        if needle in line:
            return "".join(seen)
    raise AssertionError(f"{needle!r} not printed; stderr so far:\n{''.join(seen)}")


@pytest.mark.parametrize("delay", [0.0, 0.5], ids=["starting", "spinning"])
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_main_exits_cleanly_on_signals(signum: int, delay: float) -> None:
    process = run_node("-p", "method:=midpoint")
    try:
        wait_for_line(process, "method=midpoint")
        time.sleep(delay)
        process.send_signal(signum)
        _, stderr = process.communicate(timeout=20)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr


def test_main_rejects_an_invalid_startup_parameter() -> None:
    process = run_node("-p", "camera_sync:=sometimes")
    try:
        _, stderr = process.communicate(timeout=20)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 2
    assert "camera_sync" in stderr and "sometimes" in stderr
    assert "Traceback" not in stderr


def test_demo_prints_a_summary(capsys: pytest.CaptureFixture[str]) -> None:
    assert demo_main(["--points", "80", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    assert "80 points for 80 matches" in out
    assert float(out.split("valid fraction")[1].split()[0]) > 0.95
    error_mm = float(out.split("median 3D error vs truth")[1].split()[0])
    assert 0.0 < error_mm < 200.0


def test_demo_rejects_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert demo_main(["--points", "-3"]) == 2
    assert "--points" in capsys.readouterr().err


def test_launch_file_starts_this_node_with_the_params_file() -> None:
    source = (ROOT / "launch" / "triangulation.launch.py").read_text()
    tree = ast.parse(source)
    calls = {
        node.func.id: node
        for node in ast.walk(tree)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
    }
    keywords = {k.arg: k.value for k in calls["Node"].keywords}
    assert ast.literal_eval(keywords["package"]) == "tri_node"
    assert ast.literal_eval(keywords["executable"]) == NODE_NAME
    assert ast.literal_eval(keywords["name"]) == NODE_NAME
    assert "parameters" in keywords
    assert "params.yaml" in source
    functions = [n.name for n in tree.body if isinstance(n, ast.FunctionDef)]
    assert functions == ["generate_launch_description"]
