"""Malformed-input barrage over DDS: more than 10,000 bad messages mixed with valid frames.

One ``TriangulationNode`` (default parameters) receives, through real DDS, rounds of bad
messages: matches clouds with missing, misnamed, duplicated or empty fields, wrong datatypes and
counts, fields past the point, ``data`` shorter or longer than declared, sizes claiming gigabytes,
zero or tiny steps, organised or empty clouds; camera_infos with all-zero, rank-deficient, NaN
and inf ``P`` (each with matches at its stamp); matches and camera_infos stamped in the past and
in the far future that never pair. Between them come frames that must each yield exactly one
cloud: valid frames, frames with NaN or inf matches, empty frames, frames from two cameras with
the same centre, and valid frames stamped in the past and in the future.

Delivery: the node's three subscriptions are made reliable with depth 500 through its
``qos_overrides.*`` parameters, and the test's publishers are reliable with depth 500; the test
waits at the end of every round (about 40 messages) until the node has taken every message it
was sent. So DDS loses nothing, the counts below are exact, and what is measured is the node.
The cameras of each frame that must yield a cloud are published, and taken by the node, before
its matches: the test pins what bad input does to good frames, not the sync policy for late
camera_infos (that is ``test_node.py``'s job).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from rcl_interfaces.msg import Log
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_helpers import RosContext, cloud_array, matches_message, next_stamp, ns_of
from sensor_msgs.msg import CameraInfo, PointCloud2

from tri_node.demo import camera_info_message, demo_scene
from tri_node.pipeline import Problem
from tri_node.ros.node import WARN_THROTTLE_SEC, TriangulationNode
from tri_node.triangulation import triangulate

SCENE = demo_scene(np.random.default_rng(23), n=8, sigma=0.5)
N = SCENE.x0.shape[0]
DEPTH = 500
RELIABLE = QoSProfile(depth=DEPTH, reliability=ReliabilityPolicy.RELIABLE)
#: Malformed messages the barrage must send at least (the issue's figure).
AT_LEAST = 10_000
#: Name of the node under test.
TARGET = "barraged_node"

Maker = Callable[[int], PointCloud2]


def good(stamp: int) -> PointCloud2:
    return matches_message(stamp, SCENE.x0, SCENE.x1)


def edit(change: Callable[[PointCloud2], None]) -> Maker:
    def make(stamp: int) -> PointCloud2:
        msg = good(stamp)
        change(msg)
        return msg

    return make


def set_field(index: int, **values: Any) -> Callable[[PointCloud2], None]:
    def change(msg: PointCloud2) -> None:
        for name, value in values.items():
            setattr(msg.fields[index], name, value)

    return change


def set_attrs(**values: Any) -> Callable[[PointCloud2], None]:
    def change(msg: PointCloud2) -> None:
        for name, value in values.items():
            setattr(msg, name, value)

    return change


def drop_field(name: str) -> Callable[[PointCloud2], None]:
    def change(msg: PointCloud2) -> None:
        msg.fields = [f for f in msg.fields if f.name != name]

    return change


def truncate(msg: PointCloud2) -> None:
    msg.data = msg.data[: len(msg.data) // 2]


def extend(msg: PointCloud2) -> None:
    msg.data = msg.data + msg.data[:7]


#: Matches clouds that break the schema: each must be dropped as malformed_matches.
MALFORMED_MATCHES: dict[str, Maker] = {
    "missing v1": edit(drop_field("v1")),
    "no fields": edit(set_attrs(fields=[])),
    "misnamed u0": edit(set_field(0, name="U0")),
    "code as a name": edit(set_field(2, name="__import__('os').system('false')")),
    "duplicate name": edit(set_field(3, name="u0")),
    "empty name": edit(set_field(1, name="")),
    "datatype 0": edit(set_field(0, datatype=0)),
    "datatype 9": edit(set_field(1, datatype=9)),
    "datatype 255": edit(set_field(2, datatype=255)),
    "INT32 coordinate": edit(set_field(0, datatype=5)),
    "UINT8 coordinate": edit(set_field(3, datatype=2)),
    "FLOAT64 past the point": edit(set_field(3, datatype=8)),
    "count 0": edit(set_field(1, count=0)),
    "count 3": edit(set_field(2, count=3)),
    "offset past the point": edit(set_field(3, offset=1000)),
    "data too short": edit(truncate),
    "data too long": edit(extend),
    "data empty": edit(set_attrs(data=[])),
    "width claims 64 GiB": edit(set_attrs(width=2**32 - 1, row_step=2**32 - 1)),
    "height claims 32 GiB": edit(set_attrs(height=2**31)),
    "point_step claims 4 GiB": edit(set_attrs(point_step=2**32 - 1)),
    "point_step 0": edit(set_attrs(point_step=0)),
    "row_step too small": edit(set_attrs(row_step=5)),
    "height 0": edit(set_attrs(height=0)),
    "organised 2 x 4": edit(set_attrs(height=2, width=N // 2, row_step=16 * (N // 2))),
    "empty, height 0": edit(set_attrs(height=0, width=0, row_step=0, data=[])),
}


def bad_p(kind: str) -> np.ndarray:
    P = SCENE.P0.copy()
    if kind == "zeros":
        P[:] = 0.0
    elif kind == "rank 2":
        P[2] = P[0] - P[1]
    elif kind == "rank 1":
        P[1] = 2 * P[0]
        P[2] = -P[0]
    elif kind == "nan":
        P[1, 2] = np.nan
    elif kind == "inf":
        P[0, 3] = -np.inf
    return P


BAD_CAMERAS = ("zeros", "rank 2", "rank 1", "nan", "inf")


def past(k: int) -> int:
    """Return a stamp in 1970 (seconds 1..), unique per k."""
    return 1_000_000_000 + 1_000 * k


def future(k: int) -> int:
    """Return a stamp near the end of int32 seconds (2038), unique per k."""
    return (2**31 - 10) * 1_000_000_000 + 1_000 * k


@dataclass
class Expected:
    """What was sent, and what must come back."""

    malformed: int = 0
    valid_frames: list[int] = field(default_factory=list)
    flagged_frames: dict[int, str] = field(default_factory=dict)
    no_cloud: set[int] = field(default_factory=set)
    malformed_matches: int = 0
    rejected_cameras: int = 0
    sent: list[int] = field(default_factory=lambda: [0, 0, 0])  # matches, left, right


class Barrage:
    """Publishers to the node, a subscription to its clouds and logs, and the bookkeeping."""

    def __init__(self, ros: RosContext, node: TriangulationNode) -> None:
        self.ros = ros
        self.node = node
        self.me = ros.add(Node("barrage", context=ros.context))
        self.left = self.me.create_publisher(CameraInfo, "left/camera_info", RELIABLE)
        self.right = self.me.create_publisher(CameraInfo, "right/camera_info", RELIABLE)
        self.matches = self.me.create_publisher(PointCloud2, "matches", RELIABLE)
        self.clouds: list[PointCloud2] = []
        self.logs: list[Log] = []
        self.me.create_subscription(PointCloud2, "points", self.clouds.append, RELIABLE)
        self.me.create_subscription(
            Log,
            "/rosout",
            self.logs.append,
            QoSProfile(depth=10_000, reliability=ReliabilityPolicy.RELIABLE),
        )
        self.expected = Expected()

    def wait_connected(self) -> None:
        def connected() -> bool:
            publishers = (self.left, self.right, self.matches)
            return all(p.get_subscription_count() > 0 for p in publishers) and (
                self.me.count_publishers("/points") > 0
            )

        assert self.ros.spin_until(connected, 10.0)
        self.ros.spin_for(0.2)  # let the node's writer match our reader too

    # -- publishing ----------------------------------------------------------------------------

    def camera(self, side: int, stamp: int, P: np.ndarray, *, malformed: bool) -> None:
        msg = camera_info_message(P, stamp_ns=stamp, frame_id="barrage_left")
        (self.left if side == 0 else self.right).publish(msg)
        self.expected.sent[1 + side] += 1
        self.expected.malformed += malformed

    def send_matches(self, msg: PointCloud2, *, malformed: bool) -> None:
        self.matches.publish(msg)
        self.expected.sent[0] += 1
        self.expected.malformed += malformed

    def caught_up(self) -> bool:
        return list(self.node.messages_received) == self.expected.sent

    def wait_caught_up(self) -> None:
        assert self.ros.spin_until(self.caught_up, 10.0), (
            f"the node took {self.node.messages_received} of {self.expected.sent} messages"
        )

    def frame(
        self, stamp: int, msg: PointCloud2, *, P1: np.ndarray = SCENE.P1, kind: str = ""
    ) -> None:
        """Cameras first (and taken by the node), then the matches: must yield one cloud."""
        malformed = bool(kind)
        self.camera(0, stamp, SCENE.P0, malformed=malformed)
        self.camera(1, stamp, P1, malformed=malformed)
        self.wait_caught_up()
        self.send_matches(msg, malformed=malformed)
        if kind:
            self.expected.flagged_frames[stamp] = kind
        else:
            self.expected.valid_frames.append(stamp)

    def round(self, r: int) -> None:
        exp = self.expected
        for make in MALFORMED_MATCHES.values():
            stamp = next_stamp()
            self.send_matches(make(stamp), malformed=True)
            exp.no_cloud.add(stamp)
            exp.malformed_matches += 1
        # A bad camera on one side, a good one on the other, and matches at that stamp.
        stamp = next_stamp()
        side = r % 2
        self.camera(side, stamp, bad_p(BAD_CAMERAS[r % len(BAD_CAMERAS)]), malformed=True)
        self.camera(1 - side, stamp, SCENE.P1 if side == 0 else SCENE.P0, malformed=True)
        self.send_matches(good(stamp), malformed=True)
        exp.no_cloud.add(stamp)
        exp.rejected_cameras += 1
        # Matches and a camera_info that never pair: in the past, in the far future, at 0.
        for stamp in (past(r), future(r)) if r % 3 else (0 + r, future(r)):
            self.send_matches(good(stamp), malformed=True)
            exp.no_cloud.add(stamp)
        self.camera(r % 2, future(r) + 500, SCENE.P0, malformed=True)
        # A frame that must yield its cloud with flagged points, or from a degenerate rig.
        stamp = next_stamp()
        special = r % 7
        if special == 0:
            x0 = SCENE.x0.copy()
            x0[::3] = np.nan
            self.frame(stamp, matches_message(stamp, x0, SCENE.x1), kind="nan")
        elif special == 1:
            x1 = SCENE.x1.copy()
            x1[1, 0] = np.inf
            self.frame(stamp, matches_message(stamp, SCENE.x0, x1), kind="inf")
        elif special == 2:
            empty = np.zeros((0, 2))
            self.frame(stamp, matches_message(stamp, empty, empty), kind="empty")
        elif special == 3:
            self.frame(stamp, good(stamp), P1=SCENE.P0, kind="identical centres")
        elif special == 4:
            self.frame(past(r) + 1, good(past(r) + 1), kind="past")
        elif special == 5:
            self.frame(future(r) + 1, good(future(r) + 1), kind="future")
        else:
            all_nan = np.full((N, 2), np.nan)
            self.frame(stamp, matches_message(stamp, all_nan, all_nan), kind="all nan")
        # And a valid frame.
        stamp = next_stamp()
        self.frame(stamp, good(stamp))
        self.wait_caught_up()


@pytest.fixture(scope="module")
def ros() -> Iterator[RosContext]:
    with RosContext() as ros:
        yield ros


@dataclass(frozen=True)
class Outcome:
    barrage: Barrage
    seconds: float


@pytest.fixture(scope="module")
def outcome(ros: RosContext) -> Outcome:
    overrides = [
        Parameter(f"qos_overrides./{topic}.subscription.{policy}", value=value)
        for topic in ("matches", "left/camera_info", "right/camera_info")
        for policy, value in (("reliability", "reliable"), ("depth", DEPTH))
    ]
    overrides.append(Parameter("qos_overrides./points.publisher.depth", value=DEPTH))
    # Its own name: /rosout routes logs by logger name, shared with other modules' nodes.
    node = ros.add(TriangulationNode(TARGET, context=ros.context, parameter_overrides=overrides))
    barrage = Barrage(ros, node)
    barrage.wait_connected()
    started = time.monotonic()
    r = 0
    while barrage.expected.malformed < AT_LEAST:
        barrage.round(r)
        r += 1
    expected_clouds = len(barrage.expected.valid_frames) + len(barrage.expected.flagged_frames)
    ros.spin_until(lambda: len(barrage.clouds) >= expected_clouds, 10.0)
    ros.spin_for(0.3)  # anything extra (a cloud that must not come) would arrive now
    return Outcome(barrage, time.monotonic() - started)


def test_more_than_ten_thousand_malformed_messages_went_through_dds(outcome: Outcome) -> None:
    exp = outcome.barrage.expected
    assert exp.malformed >= AT_LEAST
    assert list(outcome.barrage.node.messages_received) == exp.sent
    assert sum(exp.sent) > exp.malformed


def test_every_valid_frame_yields_exactly_its_cloud(outcome: Outcome) -> None:
    exp = outcome.barrage.expected
    counts = Counter(ns_of(msg) for msg in outcome.barrage.clouds)
    assert len(exp.valid_frames) > 250
    assert [s for s in exp.valid_frames if counts[s] != 1] == []
    wire = SCENE.x0.astype(np.float32), SCENE.x1.astype(np.float32)
    expected = triangulate(SCENE.P0, SCENE.P1, *wire)
    assert expected.valid.all()
    xyz = expected.points.astype(np.float32)
    by_stamp = {ns_of(msg): msg for msg in outcome.barrage.clouds}
    for stamp in exp.valid_frames:
        cloud = cloud_array(by_stamp[stamp])
        got = np.stack([cloud[n] for n in "xyz"], axis=1)
        np.testing.assert_array_equal(got, xyz)


def test_flagged_frames_yield_their_cloud_and_bad_messages_none(outcome: Outcome) -> None:
    exp = outcome.barrage.expected
    clouds = {ns_of(msg): cloud_array(msg) for msg in outcome.barrage.clouds}
    counts = Counter(ns_of(msg) for msg in outcome.barrage.clouds)
    assert [s for s in exp.flagged_frames if counts[s] != 1] == []
    assert [s for s in exp.no_cloud if counts[s]] == []
    assert set(counts) == set(exp.valid_frames) | set(exp.flagged_frames)
    for stamp, kind in exp.flagged_frames.items():
        z = clouds[stamp]["z"]
        if kind == "empty":
            assert z.shape == (0,)
        elif kind in ("identical centres", "all nan"):
            assert z.shape == (N,) and np.isnan(z).all(), kind
        elif kind == "nan":
            assert np.isnan(z[::3]).all() and np.isfinite(np.delete(z, np.s_[::3])).all()
        elif kind == "inf":
            assert np.isnan(z[1]) and np.isfinite(np.delete(z, 1)).all()
        else:  # stamped in the past or the future, otherwise valid
            assert np.isfinite(z).all(), kind


def test_every_message_is_accounted_for(outcome: Outcome) -> None:
    node = outcome.barrage.node
    exp = outcome.barrage.expected
    snap = node.diagnostics()
    assert snap.matches_received == exp.sent[0]
    assert snap.frames_published == node.frames_published == len(outcome.barrage.clouds)
    # Every matches message was published, dropped for a reason, or is still waiting.
    assert snap.matches_received == snap.frames_published + snap.frames_dropped + snap.waiting
    assert snap.waiting <= node.config.queue_size
    assert snap.dropped[Problem.MALFORMED_MATCHES] == exp.malformed_matches
    assert snap.camera_info_rejected == exp.rejected_cameras
    counts = node.problem_counts
    assert counts[Problem.MALFORMED_MATCHES] == exp.malformed_matches
    assert counts[Problem.INVALID_CAMERA_INFO] >= exp.rejected_cameras
    flagged = Counter(exp.flagged_frames.values())
    assert snap.flagged[Problem.NO_VALID_POINTS] == flagged["identical centres"]
    nonfinite = flagged["nan"] + flagged["inf"] + flagged["all nan"]
    assert snap.flagged[Problem.NONFINITE_MATCHES] == nonfinite
    # The degenerate messages were dropped for what they are, nothing crashed into a bug.
    reasons = {p for p, n in snap.dropped.items() if n}
    assert reasons <= {
        Problem.MALFORMED_MATCHES,
        Problem.INVALID_CAMERA_INFO,
        Problem.NO_MATCHING_STAMP,
    }


def test_the_node_never_hit_an_unexpected_error_and_still_works(
    outcome: Outcome, ros: RosContext
) -> None:
    barrage = outcome.barrage
    mine = [log for log in barrage.logs if log.name == TARGET]
    assert [log.msg for log in mine if log.level >= 40] == []  # no error, no fatal
    stamp = next_stamp()
    before = len(barrage.clouds)
    barrage.frame(stamp, good(stamp))
    assert ros.spin_until(lambda: len(barrage.clouds) > before)
    assert ns_of(barrage.clouds[-1]) == stamp


def test_warnings_are_throttled(outcome: Outcome) -> None:
    """At most one warning per kind of problem per throttle period (5 s) reaches the log."""
    node = outcome.barrage.node
    logged = Counter(
        log.msg.split("]", 1)[0] + "]"
        for log in outcome.barrage.logs
        if log.name == TARGET and log.level == 30
    )
    periods = outcome.seconds / WARN_THROTTLE_SEC
    assert logged, "no warning at all"
    for tag, count in logged.items():
        assert count <= periods + 2, (tag, count, outcome.seconds)
    exp = outcome.barrage.expected
    problems = sum(node.problem_counts.values())
    assert problems >= exp.malformed_matches + exp.rejected_cameras > AT_LEAST / 2
    assert sum(logged.values()) < problems / 100
