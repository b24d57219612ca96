"""Tests of the node's diagnostics: the ROS-free tracker (fake clock) and ``/diagnostics`` over DDS.

Sections: configuration, levels (OK, WARN and ERROR for drops and for no input), counts and
windowed statistics, bounded memory, then the node: the topic, the counts it publishes against
what was sent, the status under drops and without input, and its read-only parameters.
"""

from __future__ import annotations

import math
import tracemalloc
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_helpers import Feeder, RosContext, matches_message, next_stamp

from tri_node.demo import camera_info_message, demo_scene
from tri_node.pipeline import Problem
from tri_node.ros import DIAGNOSTICS_TOPIC, TriangulationNode
from tri_node.ros.diagnostics import (
    DIAGNOSTICS_PARAMETERS,
    FLAG_PROBLEMS,
    DiagnosticsConfig,
    DiagnosticsTracker,
    Level,
)
from tri_node.triangulation import triangulate

SCENE = demo_scene(np.random.default_rng(5), n=40, sigma=0.5)


class FakeClock:
    """A monotonic clock the test advances by hand (seconds)."""

    def __init__(self, start: float = 1000.0) -> None:
        self.now = start

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


def tracker(**options: Any) -> tuple[DiagnosticsTracker, FakeClock]:
    clock = FakeClock()
    return DiagnosticsTracker(DiagnosticsConfig(**options), clock=clock), clock


def stream(
    diag: DiagnosticsTracker,
    clock: FakeClock,
    *,
    seconds: float,
    rate: float = 30.0,
    drop_every: int = 0,
    problem: Problem = Problem.MALFORMED_MATCHES,
) -> tuple[int, int]:
    """Feed ``rate`` matches per second; every ``drop_every``-th is dropped. Return (in, out)."""
    n = round(seconds * rate)
    out = 0
    for k in range(n):
        clock.advance(1.0 / rate)
        diag.matches_received()
        if drop_every and k % drop_every == 0:
            diag.dropped(problem, k)
        else:
            diag.frame_published(k, seconds=0.002, median_reprojection_error=0.25)
            out += 1
    return n, out


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("options", "needles"),
    [
        ({"period_sec": 0.0}, ["period_sec", "> 0", "0.0"]),
        ({"window_sec": -1.0}, ["window_sec", "-1.0"]),
        ({"drop_warn_fraction": 1.5}, ["drop_warn_fraction", "<= 1", "1.5"]),
        ({"no_input_warn_sec": math.nan}, ["no_input_warn_sec", "nan"]),
        ({"period_sec": "1"}, ["period_sec", "number", "'1'"]),
        ({"period_sec": True}, ["period_sec", "True"]),
        ({"drop_warn_fraction": 0.6}, ["drop_error_fraction", ">= drop_warn_fraction", "0.6"]),
        ({"no_input_error_sec": 2.0}, ["no_input_error_sec", ">= no_input_warn_sec = 5"]),
    ],
)
def test_config_rejects_bad_values_naming_them(options: dict[str, Any], needles: list[str]) -> None:
    with pytest.raises(ValueError) as info:
        DiagnosticsConfig(**options)
    for needle in needles:
        assert needle in str(info.value)


def test_config_defaults_and_parameter_names() -> None:
    cfg = DiagnosticsConfig()
    assert cfg.period_sec == 1.0  # once a second by default
    assert cfg.drop_warn_fraction < cfg.drop_error_fraction
    assert cfg.no_input_warn_sec < cfg.no_input_error_sec
    assert set(DIAGNOSTICS_PARAMETERS) == {
        "diagnostics.period_sec",
        "diagnostics.window_sec",
        "diagnostics.drop_warn_fraction",
        "diagnostics.drop_error_fraction",
        "diagnostics.no_input_warn_sec",
        "diagnostics.no_input_error_sec",
    }
    assert DiagnosticsConfig(period_sec=2).period_sec == 2.0  # integers accepted as floats


# --------------------------------------------------------------------------------------------
# Levels
# --------------------------------------------------------------------------------------------


def test_steady_input_is_ok_with_exact_rates() -> None:
    diag, clock = tracker()
    received, published = stream(diag, clock, seconds=12.0)
    snap = diag.snapshot()
    assert snap.level is Level.OK
    assert snap.message.startswith("ok: 30.0 Hz in, 30.0 Hz out")
    assert (snap.matches_received, snap.frames_published) == (received, published) == (360, 360)
    assert snap.frames_dropped == 0 and snap.drop_fraction == 0.0
    # 20 buckets of 0.5 s: the window holds the last 9.5 to 10 s of events.
    assert 285 <= snap.input_rate_hz * 10 <= 300
    assert snap.median_reprojection_error_px == pytest.approx(0.25)
    assert snap.processing_median_ms == pytest.approx(2.0)


def test_a_single_drop_in_a_steady_stream_stays_ok() -> None:
    diag, clock = tracker()
    stream(diag, clock, seconds=10.0)
    diag.dropped(Problem.NO_MATCHING_STAMP, 1)
    snap = diag.snapshot()
    assert snap.level is Level.OK
    assert snap.dropped[Problem.NO_MATCHING_STAMP] == 1
    assert 0 < snap.drop_fraction < 0.01


@pytest.mark.parametrize(
    ("drop_every", "level"),
    [
        (0, Level.OK),
        (20, Level.OK),
        (5, Level.WARN),
        (3, Level.WARN),
        (2, Level.ERROR),
        (1, Level.ERROR),
    ],
)
def test_sustained_drops_turn_warn_then_error(drop_every: int, level: Level) -> None:
    """Defaults: WARN from 10 % dropped over the window, ERROR from 50 % (inclusive)."""
    diag, clock = tracker()
    stream(diag, clock, seconds=10.0, drop_every=drop_every, problem=Problem.NO_MATCHING_STAMP)
    snap = diag.snapshot()
    assert snap.level is level
    if level is not Level.OK:
        assert "no_matching_stamp" in snap.message and "dropped" in snap.message
    expected = 1.0 / drop_every if drop_every else 0.0
    assert snap.drop_fraction == pytest.approx(expected, abs=0.02)


def test_drops_two_in_three_is_error() -> None:
    diag, clock = tracker()
    for k in range(300):
        clock.advance(1 / 30)
        diag.matches_received()
        if k % 3:
            diag.dropped(Problem.TOO_MANY_POINTS, k)
    snap = diag.snapshot()
    assert snap.level is Level.ERROR
    assert "too_many_points" in snap.message


def test_level_recovers_once_the_drops_leave_the_window() -> None:
    diag, clock = tracker(window_sec=4.0)
    stream(diag, clock, seconds=4.0, drop_every=1)
    assert diag.snapshot().level is Level.ERROR
    stream(diag, clock, seconds=4.5)
    snap = diag.snapshot()
    assert snap.level is Level.OK
    assert snap.dropped[Problem.MALFORMED_MATCHES] == 120  # totals are kept


def test_no_input_turns_warn_then_error_then_recovers() -> None:
    diag, clock = tracker(no_input_warn_sec=5.0, no_input_error_sec=30.0)
    clock.advance(4.9)
    assert diag.snapshot().level is Level.OK
    clock.advance(0.2)
    snap = diag.snapshot()
    assert snap.level is Level.WARN and "no matches received for 5.1 s" in snap.message
    clock.advance(25.0)
    assert diag.snapshot().level is Level.ERROR
    stream(diag, clock, seconds=1.0)
    assert diag.snapshot().level is Level.OK
    clock.advance(6.0)
    snap = diag.snapshot()
    assert snap.level is Level.WARN and snap.message.startswith("no matches for 6.0 s")
    assert snap.since_input_sec == pytest.approx(6.0)


def test_both_causes_are_named() -> None:
    diag, clock = tracker(no_input_warn_sec=1.0, no_input_error_sec=2.0)
    stream(diag, clock, seconds=1.0, drop_every=4)
    clock.advance(1.5)
    snap = diag.snapshot()
    assert snap.level is Level.WARN
    assert "no matches for 1.5 s" in snap.message and "malformed_matches" in snap.message


# --------------------------------------------------------------------------------------------
# Counts and windowed statistics
# --------------------------------------------------------------------------------------------


def test_sync_waits_are_timed_from_arrival_to_publication() -> None:
    diag, clock = tracker()
    waits_ms = [10.0, 30.0, 50.0]
    for k, wait in enumerate(waits_ms):
        diag.matches_received()
        diag.sync_wait_started(k)
        diag.set_waiting(k + 1)
        clock.advance(wait / 1e3)
        diag.frame_published(k, seconds=0.001, median_reprojection_error=math.nan)
    diag.matches_received()
    diag.sync_wait_started(99)
    diag.set_waiting(1)
    clock.advance(1.0)
    diag.dropped(Problem.NO_MATCHING_STAMP, 99)  # a dropped wait is not a measured wait
    diag.set_waiting(0)
    snap = diag.snapshot()
    assert snap.sync_waits == 4
    assert snap.sync_wait_median_ms == pytest.approx(30.0)
    assert snap.sync_wait_max_ms == pytest.approx(50.0)
    assert snap.waiting == 0 and snap.waiting_max == 3
    assert math.isnan(snap.median_reprojection_error_px)  # no frame had a valid point


def test_windowed_medians_forget_old_frames() -> None:
    diag, clock = tracker(window_sec=2.0)
    for k, (seconds, error) in enumerate([(0.010, 1.0), (0.020, 3.0), (0.030, 2.0)]):
        diag.frame_published(k, seconds=seconds, median_reprojection_error=error)
    snap = diag.snapshot()
    assert snap.processing_median_ms == pytest.approx(20.0)
    assert snap.processing_max_ms == pytest.approx(30.0)
    assert snap.median_reprojection_error_px == pytest.approx(2.0)
    clock.advance(2.5)
    diag.frame_published(9, seconds=0.005, median_reprojection_error=0.5)
    snap = diag.snapshot()
    assert snap.processing_max_ms == pytest.approx(5.0)
    assert snap.median_reprojection_error_px == pytest.approx(0.5)
    assert snap.frames_published == 4


def test_camera_info_counts_and_flags() -> None:
    diag, _ = tracker()
    for camera in (0, 1, 1):
        diag.camera_info_received(camera)
    diag.camera_info_rejected()
    diag.flagged(Problem.NONFINITE_MATCHES)
    snap = diag.snapshot()
    assert snap.camera_info_received == (1, 2)
    assert snap.camera_info_rejected == 1
    assert snap.flagged[Problem.NONFINITE_MATCHES] == 1
    assert snap.frames_dropped == 0
    with pytest.raises(ValueError, match="camera must be 0"):
        diag.camera_info_received(2)


def test_key_values_are_stable_and_list_every_reason() -> None:
    diag, clock = tracker()
    empty = [k for k, _ in diag.snapshot().key_values()]
    stream(diag, clock, seconds=1.0, drop_every=3)
    values = dict(diag.snapshot().key_values())
    assert list(values) == empty  # the same keys whatever happened
    assert len(values) == len(empty)
    for problem in Problem:
        if problem not in FLAG_PROBLEMS[:2]:
            assert f"dropped: {problem.value}" in values
    for problem in FLAG_PROBLEMS:
        assert f"flagged: {problem.value}" in values
    assert values["dropped: internal_error"] == "0"
    with pytest.raises(ValueError, match="reason must be one of"):
        diag.dropped(Problem.NONFINITE_MATCHES, 0)  # a flag, never a drop
    assert values["matches received"] == "30"
    assert values["dropped: malformed_matches"] == "10"
    assert values["frames published"] == "20"
    assert int(values["frames dropped"]) + int(values["frames published"]) == 30
    assert float(values["median reprojection error (px)"]) == pytest.approx(0.25)


def test_memory_stays_bounded_under_a_flood() -> None:
    """70,000 more events cost no more memory than 10,000: buckets and samples are bounded."""
    diag, clock = tracker()

    def flood(n: int) -> None:
        for k in range(n):
            clock.advance(1e-3)
            diag.matches_received()
            diag.sync_wait_started(k)
            if k % 2:
                diag.dropped(Problem.MALFORMED_MATCHES, k)
            else:
                diag.frame_published(k, seconds=1e-3, median_reprojection_error=0.1)

    flood(12_000)  # past the 4096 samples and the 10 s window: steady state
    tracemalloc.start()
    try:
        flood(10_000)
        first = tracemalloc.get_traced_memory()[0]
        flood(60_000)
        second = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert second - first < 256 * 1024
    assert diag.snapshot().matches_received == 82_000


# --------------------------------------------------------------------------------------------
# The node over DDS
# --------------------------------------------------------------------------------------------

DIAG_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
StartNode = Callable[..., TriangulationNode]


@pytest.fixture(scope="module")
def ros() -> Iterator[RosContext]:
    with RosContext() as ros:
        yield ros


@pytest.fixture(scope="module")
def feeder(ros: RosContext) -> Feeder:
    return Feeder(ros, name="diagnostics_feeder")


@pytest.fixture(scope="module")
def diagnostics(feeder: Feeder) -> list[DiagnosticArray]:
    received: list[DiagnosticArray] = []
    feeder.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, received.append, DIAG_QOS)
    return received


@pytest.fixture
def start_node(ros: RosContext, feeder: Feeder) -> Iterator[StartNode]:
    started: list[TriangulationNode] = []

    def start(**params: Any) -> TriangulationNode:
        # A fresh name per node: statuses of earlier tests' nodes may still be in the list.
        node = TriangulationNode(
            f"diagnosed_{next_stamp() % 10**12}",
            context=ros.context,
            parameter_overrides=[Parameter(name, value=value) for name, value in params.items()],
        )
        started.append(node)
        ros.add(node)
        feeder.wait_connected(node)
        return node

    try:
        yield start
    finally:
        for node in started:
            ros.remove(node)


def statuses(received: list[DiagnosticArray], node: TriangulationNode) -> list[DiagnosticStatus]:
    name = f"{node.get_name()}: triangulation"
    return [s for array in received for s in array.status if s.name == name]


def wait_status(
    ros: RosContext,
    received: list[DiagnosticArray],
    node: TriangulationNode,
    predicate: Callable[[DiagnosticStatus], bool],
    timeout: float = 8.0,
) -> DiagnosticStatus:
    found: list[DiagnosticStatus] = []

    def check() -> bool:
        found[:] = [s for s in statuses(received, node) if predicate(s)]
        return bool(found)

    assert ros.spin_until(check, timeout), [(s.level, s.message) for s in statuses(received, node)]
    return found[-1]


def values(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def send_good(feeder: Feeder, stamp: int) -> None:
    """Publish one frame, then spin a little: the node's sensor-data QoS keeps only 5."""
    for publisher, P in ((feeder.left, SCENE.P0), (feeder.right, SCENE.P1)):
        publisher.publish(camera_info_message(P, stamp_ns=stamp, frame_id="cam"))
    feeder.matches.publish(matches_message(stamp, SCENE.x0, SCENE.x1))
    feeder.ros.spin_for(0.02)


def send_bad(feeder: Feeder, msg: Any) -> None:
    feeder.matches.publish(msg)
    feeder.ros.spin_for(0.02)


def test_node_publishes_counts_on_absolute_diagnostics(
    ros: RosContext, feeder: Feeder, diagnostics: list[DiagnosticArray], start_node: StartNode
) -> None:
    node = start_node()
    assert node.diagnostics_config == DiagnosticsConfig()
    (timer,) = [t for t in node.timers if t is node._diagnostics_timer]
    assert timer.timer_period_ns == 1_000_000_000
    stamps = [next_stamp() for _ in range(5)]
    for stamp in stamps:
        send_good(feeder, stamp)
    assert all(feeder.cloud_for(s) is not None for s in stamps)
    bad = matches_message(next_stamp(), SCENE.x0, SCENE.x1)
    bad.fields = bad.fields[:3]
    send_bad(feeder, bad)
    status = wait_status(ros, diagnostics, node, lambda s: values(s)["matches received"] == "6")
    got = values(status)
    assert status.hardware_id == node.get_fully_qualified_name()
    assert got["frames published"] == "5"
    assert got["dropped: malformed_matches"] == "1"
    assert got["frames dropped"] == "1"
    assert got["left camera_info received"] == got["right camera_info received"] == "5"
    assert got["matches waiting for camera_info"] == "0"
    wire = SCENE.x0.astype(np.float32), SCENE.x1.astype(np.float32)
    expected = np.median(triangulate(SCENE.P0, SCENE.P1, *wire).reprojection_error)
    assert float(got["median reprojection error (px)"]) == pytest.approx(expected, abs=1e-4)
    assert float(got["processing time max (ms)"]) > 0
    # 1 of 6 dropped is above the default 10 % WARN fraction.
    assert status.level == DiagnosticStatus.WARN
    assert "dropped 1 of 6 matches" in status.message and "malformed_matches 1" in status.message


def test_node_status_turns_error_for_sustained_drops(
    ros: RosContext, feeder: Feeder, diagnostics: list[DiagnosticArray], start_node: StartNode
) -> None:
    node = start_node(**{"diagnostics.period_sec": 0.2})
    for _ in range(10):
        bad = matches_message(next_stamp(), SCENE.x0, SCENE.x1)
        bad.data = bad.data[:-4]
        send_bad(feeder, bad)
    status = wait_status(
        ros, diagnostics, node, lambda s: values(s)["dropped: malformed_matches"] == "10"
    )
    assert status.level == DiagnosticStatus.ERROR
    assert "dropped 10 of 10 matches" in status.message and "malformed_matches" in status.message
    assert float(values(status)["drop fraction"]) == 1.0


def test_node_status_warns_for_some_drops_then_recovers(
    ros: RosContext, feeder: Feeder, diagnostics: list[DiagnosticArray], start_node: StartNode
) -> None:
    node = start_node(**{"diagnostics.period_sec": 0.2, "diagnostics.window_sec": 1.5})
    stamps = []
    for k in range(8):
        stamp = next_stamp()
        if k % 4 == 0:  # 2 of 8 dropped: 25 %, between the WARN (10 %) and ERROR (50 %) lines
            bad = matches_message(stamp, SCENE.x0, SCENE.x1)
            bad.height = 2
            send_bad(feeder, bad)
        else:
            send_good(feeder, stamp)
            stamps.append(stamp)
    assert all(feeder.cloud_for(s) is not None for s in stamps)
    # A status published while the eight were still arriving may count fewer (2 of 7 is a WARN
    # too): wait for one that has seen them all.
    status = wait_status(
        ros,
        diagnostics,
        node,
        lambda s: s.level == DiagnosticStatus.WARN and "of 8 matches" in s.message,
    )
    assert "dropped 2 of 8 matches" in status.message
    assert values(status)["dropped: malformed_matches"] == "2"
    # The drops leave the 1.5 s window while good frames keep coming.
    for _ in range(30):
        send_good(feeder, next_stamp())
        ros.spin_for(0.03)
    wait_status(
        ros,
        diagnostics,
        node,
        lambda s: s.level == DiagnosticStatus.OK and values(s)["drop fraction"] == "0.0000",
    )


def test_node_status_without_input_turns_warn_then_error(
    ros: RosContext, diagnostics: list[DiagnosticArray], start_node: StartNode
) -> None:
    node = start_node(
        **{
            "diagnostics.period_sec": 0.1,
            "diagnostics.no_input_warn_sec": 0.3,
            "diagnostics.no_input_error_sec": 0.8,
        }
    )
    warn = wait_status(ros, diagnostics, node, lambda s: s.level == DiagnosticStatus.WARN)
    assert "no matches received for" in warn.message
    error = wait_status(ros, diagnostics, node, lambda s: s.level == DiagnosticStatus.ERROR)
    assert "no matches received for" in error.message
    levels = [s.level for s in statuses(diagnostics, node)]
    assert levels.index(DiagnosticStatus.WARN) < levels.index(DiagnosticStatus.ERROR)


def test_diagnostics_parameters_are_read_only_and_checked(
    ros: RosContext, start_node: StartNode
) -> None:
    node = start_node(**{"diagnostics.window_sec": 3.0})
    assert node.diagnostics_config.window_sec == 3.0
    (result,) = node.set_parameters([Parameter("diagnostics.window_sec", value=4.0)])
    assert not result.successful
    assert node.diagnostics_config.window_sec == 3.0
    for bad in ({"diagnostics.period_sec": 0.0}, {"diagnostics.drop_warn_fraction": 0.9}):
        with pytest.raises(ParameterException) as info:
            TriangulationNode(
                context=ros.context,
                parameter_overrides=[Parameter(k, value=v) for k, v in bad.items()],
            )
        assert next(iter(bad)) in str(info.value) or "drop_error_fraction" in str(info.value)


def test_an_unexpected_error_is_counted_and_spares_the_other_frames(
    ros: RosContext,
    feeder: Feeder,
    start_node: StartNode,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A bug in one frame costs that frame only, counted as ``internal_error``.

    The error is injected here (the core had a real one, pinned in test_fuzz_core.py). The other
    frame completed by the same camera_info is published, and the loss is logged as an error.
    """
    import tri_node.ros.node as node_module

    first, second = next_stamp(), next_stamp()
    real = node_module.process_frame

    def flaky(frame: Any, config: Any, **options: Any) -> Any:
        if frame.stamp_ns == first:
            raise ZeroDivisionError("float division by zero")
        return real(frame, config, **options)

    monkeypatch.setattr(node_module, "process_frame", flaky)
    node = start_node(camera_sync="latest")
    for stamp in (first, second):  # both wait: no camera_info yet
        send_bad(feeder, matches_message(stamp, SCENE.x0, SCENE.x1))
    assert node.diagnostics().waiting == 2
    feeder.left.publish(camera_info_message(SCENE.P0, stamp_ns=1, frame_id="cam"))
    feeder.right.publish(camera_info_message(SCENE.P1, stamp_ns=1, frame_id="cam"))
    assert feeder.cloud_for(second) is not None
    assert feeder.clouds_for(first) == []
    snap = node.diagnostics()
    assert snap.dropped["internal_error"] == 1 and snap.frames_published == 1
    assert snap.matches_received == snap.frames_published + snap.frames_dropped + snap.waiting
    log = feeder.log_with("unexpected ZeroDivisionError", str(first))
    assert log is not None and log.level == 40 and "please report" in log.msg
