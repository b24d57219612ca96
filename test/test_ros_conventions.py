"""Two ROS conventions over real DDS: the params file in any namespace, and simulated time.

The parameters tests start the executables as processes (``--ros-args -r __ns:=... --params-file
...``, parsed by rcl and matched by rclpy, as on a robot) and read the values back through each
node's ``get_parameters`` service. The sim-time tests run the node with ``use_sim_time:=true``:
in-process against a hand-made ``/clock``, and as a process fed by ``tri_node play --clock``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from ros_helpers import RosContext, ns_of
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import PointCloud2

from tri_node.bag import BagReader, play
from tri_node.pipeline import ns_to_stamp
from tri_node.ros import DIAGNOSTICS_TOPIC, TriangulationNode, diagnostics_qos, points_qos

ROOT = Path(__file__).resolve().parents[1]
PARAMS_FILE = ROOT / "config" / "params.yaml"
SIM = ROOT / "bags" / "sim_config2"
#: Start-up of a node process (imports of numpy, rclpy, OpenCV) on a loaded 2-core machine.
START_TIMEOUT = 60.0


def start(module: str, *ros_args: str) -> subprocess.Popen[str]:
    """Run ``python -m module --ros-args ...`` in the test's ROS domain."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", RCUTILS_COLORIZED_OUTPUT="0")
    return subprocess.Popen(
        [sys.executable, "-m", module, "--ros-args", *ros_args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def stop(process: subprocess.Popen[str]) -> str:
    """End a node process with SIGINT, check that it exits cleanly, return its stderr."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    try:
        _, stderr = process.communicate(timeout=20)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr, stderr
    return stderr


def python_value(value: ParameterValue) -> Any:
    """Return the Python value of a ``rcl_interfaces/ParameterValue`` (of the types read here)."""
    kinds = {
        ParameterType.PARAMETER_BOOL: "bool_value",
        ParameterType.PARAMETER_INTEGER: "integer_value",
        ParameterType.PARAMETER_DOUBLE: "double_value",
        ParameterType.PARAMETER_STRING: "string_value",
    }
    assert value.type in kinds, f"parameter type {value.type} not read by this test"
    return getattr(value, kinds[value.type])


#: A request to a service just discovered is asked again after this many seconds: the server can
#: see the request before its response writer has matched the client's reader, and Fast DDS
#: then drops the response after waiting 100 ms (ros2/rmw_fastrtps#390); GetParameters is safe
#: to repeat.
RETRY_AFTER = 5.0


def get_parameters(ros: RosContext, client_node: Node, node: str, names: list[str]) -> list[Any]:
    """Read ``names`` from the node ``node`` (fully qualified) through its parameter service."""
    client = client_node.create_client(GetParameters, f"{node}/get_parameters")
    try:
        assert ros.spin_until(client.service_is_ready, START_TIMEOUT), f"{node} did not start"
        # The first call of a process just started: as slow as its start on a loaded machine.
        deadline = time.monotonic() + START_TIMEOUT
        while True:
            future = client.call_async(GetParameters.Request(names=names))
            if ros.spin_until(future.done, RETRY_AFTER):
                break
            client.remove_pending_request(future)
            assert time.monotonic() < deadline, f"{node}/get_parameters did not answer"
        response = future.result()
        assert response is not None
        return [python_value(v) for v in response.values]
    finally:
        client_node.destroy_client(client)


@pytest.fixture
def ros() -> Iterator[RosContext]:
    with RosContext() as context:
        yield context


# --------------------------------------------------------------------------------------------
# The shipped params file in any namespace
# --------------------------------------------------------------------------------------------


def test_params_file_applies_in_any_namespace_and_to_no_other_node(
    ros: RosContext, tmp_path: Path
) -> None:
    text = PARAMS_FILE.read_text()
    assert text.count("\n/**/triangulation_node:\n") == 1  # the key this test relies on
    for old, new in (
        ("\n    method: polynomial\n", "\n    method: midpoint\n"),
        ("\n    queue_size: 10\n", "\n    queue_size: 7\n"),
        ("\n      period_sec: 1.0\n", "\n      period_sec: 0.5\n"),
    ):
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    edited = tmp_path / "params.yaml"
    edited.write_text(text)
    from_file = {"method": "midpoint", "queue_size": 7, "diagnostics.period_sec": 0.5}
    triangulation = "tri_node.ros.node"
    cases: dict[str, tuple[tuple[str, ...], dict[str, Any]]] = {  # node: (command, values)
        "/stereo/triangulation_node": ((triangulation, "-r", "__ns:=/stereo"), from_file),
        "/robot/stereo/triangulation_node": (
            (triangulation, "-r", "__ns:=/robot/stereo"),
            from_file,
        ),
        # Another name: the file's key does not match it, the defaults hold.
        "/stereo/tri": (
            (triangulation, "-r", "__ns:=/stereo", "-r", "__node:=tri"),
            {"method": "polynomial", "queue_size": 10, "diagnostics.period_sec": 1.0},
        ),
        # The matcher's own queue_size (images per side, default 5) is left alone.
        "/feature_matcher_node": (("tri_node.matching.node",), {"queue_size": 5}),
    }
    processes = [
        start(module, *args, "--params-file", str(edited)) for (module, *args), _ in cases.values()
    ]
    try:
        client_node = ros.add(Node("parameter_reader", context=ros.context))
        for node, (_, expected) in cases.items():
            values = get_parameters(ros, client_node, node, list(expected))
            assert dict(zip(expected, values, strict=True)) == expected, node
    finally:
        for process in processes:
            stop(process)


# --------------------------------------------------------------------------------------------
# Simulated time
# --------------------------------------------------------------------------------------------


def clock_message(stamp_ns: int) -> Clock:
    msg = Clock()
    msg.clock.sec, msg.clock.nanosec = ns_to_stamp(stamp_ns)
    return msg


def test_diagnostics_wait_for_the_first_clock_and_follow_it(ros: RosContext) -> None:
    probe = ros.add(Node("sim_time_probe", context=ros.context))
    node = ros.add(
        TriangulationNode(
            context=ros.context,
            parameter_overrides=[
                Parameter("use_sim_time", value=True),
                Parameter("diagnostics.period_sec", value=0.1),
            ],
        )
    )
    arrays: list[DiagnosticArray] = []
    diagnostics = probe.create_subscription(
        DiagnosticArray, DIAGNOSTICS_TOPIC, arrays.append, diagnostics_qos()
    )
    clock = probe.create_publisher(Clock, play.CLOCK_TOPIC, play.clock_qos())
    (publisher,) = [p for p in node.publishers if p.topic_name == DIAGNOSTICS_TOPIC]
    assert ros.spin_until(
        lambda: (
            clock.get_subscription_count() > 0
            and diagnostics.get_publisher_count() > 0
            and publisher.get_subscription_count() > 0
        )
    )
    ros.spin_for(0.6)  # six periods of wall time, and no /clock yet
    assert arrays == []

    start = 1_704_067_200_012_345_678  # not on a period boundary
    later = start + 350_000_000  # past the next period boundary
    clock.publish(clock_message(start))
    assert ros.spin_until(lambda: len(arrays) >= 1)
    clock.publish(clock_message(later))
    assert ros.spin_until(lambda: any(ns_of(a) == later for a in arrays))
    count = len(arrays)
    ros.spin_for(0.3)  # the clock stands still: nothing more
    assert len(arrays) == count
    # Published at the first /clock and when the clock passed the next period, stamped with
    # the simulated time.
    assert {ns_of(a) for a in arrays} == {start, later}
    (status,) = arrays[-1].status
    assert status.hardware_id == node.get_fully_qualified_name()


def test_clock_qos_is_that_of_ros2_bag_play() -> None:
    qos = play.clock_qos()
    assert (qos.history, qos.depth) == (HistoryPolicy.KEEP_LAST, 1)
    assert qos.reliability == ReliabilityPolicy.BEST_EFFORT
    assert qos.durability == DurabilityPolicy.VOLATILE
    assert play.DEFAULT_CLOCK_HZ == 40.0


def test_playback_clock_stands_runs_and_jumps() -> None:
    now = [100.0]
    clock = play.PlaybackClock(5_000, monotonic=lambda: now[0])
    now[0] += 3.0
    assert clock.now_ns() == 5_000  # standing
    clock.run(1_000_000_000, 2.0)
    now[0] += 0.25
    assert clock.now_ns() == 1_500_000_000  # twice wall speed
    clock.run(0, 1.0, wall=now[0] + 1.0)  # a start in the future: stands until then
    assert clock.now_ns() == 0
    clock.hold(42)
    now[0] += 10.0
    assert clock.now_ns() == 42
    for rate in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="rate must be a finite number > 0"):
            clock.run(0, rate)


def test_player_clock_follows_the_bag(ros: RosContext) -> None:
    node = ros.add(Node("clock_player", context=ros.context))
    with BagReader(SIM) as reader:
        log_times = [message.log_time for message in reader.messages()]
    first, last = min(log_times), max(log_times)
    for rate in (0.0, 8.0):
        player = play.BagPlayer(node, SIM, rate=rate, clock_hz=100.0)
        try:
            assert player.clock is not None and player.clock.now_ns() == first
            assert player.play() == 32
            if rate == 0.0:  # as fast as possible: the clock is at the last message
                assert player.clock.now_ns() == last
            else:  # running on after the last message
                assert last <= player.clock.now_ns() < last + 2_000_000_000
        finally:
            player.close()
            player.close()  # a second close does nothing
    with pytest.raises(ValueError, match="clock_hz must be a finite number > 0"):
        play.BagPlayer(node, SIM, clock_hz=0.0)


@pytest.mark.parametrize("value", ["0", "-5", "inf"])
def test_play_rejects_a_bad_clock_rate(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert play.main([str(SIM), "--clock", value]) == 2
    assert "--clock must be a finite number of Hz > 0" in capsys.readouterr().err


def test_play_with_clock_drives_a_node_on_sim_time(ros: RosContext) -> None:
    """``tri_node play --clock`` into ``triangulation_node`` with ``use_sim_time:=true``."""
    with BagReader(SIM) as reader:
        first, end = reader.start_time, reader.start_time + reader.duration
        stamps = sorted(ns_of(message.decode()) for message in reader.messages(["matches"]))
    node = start(
        "tri_node.ros.node", "-p", "use_sim_time:=true", "-p", "diagnostics.period_sec:=0.2"
    )
    player: subprocess.Popen[str] | None = None
    try:
        collector = ros.add(Node("sim_time_collector", context=ros.context))
        clouds: list[PointCloud2] = []
        arrays: list[DiagnosticArray] = []
        ticks: list[int] = []
        points = collector.create_subscription(PointCloud2, "points", clouds.append, points_qos())
        collector.create_subscription(
            DiagnosticArray, DIAGNOSTICS_TOPIC, arrays.append, diagnostics_qos()
        )

        def on_clock(msg: Clock) -> None:
            ticks.append(msg.clock.sec * 1_000_000_000 + msg.clock.nanosec)

        collector.create_subscription(
            Clock,
            play.CLOCK_TOPIC,
            on_clock,
            QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT),
        )
        # The node takes no ground truth: the player, which waits for a subscriber on every
        # topic it plays, then waits for this process, whose /clock subscription it discovers
        # with it (else a loaded machine can end the 0.7 s bag before the two have matched).
        truth: list[PointCloud2] = []
        collector.create_subscription(
            PointCloud2,
            "ground_truth/points",
            truth.append,
            QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT),
        )
        # The node's points publisher must know our subscription before the bag plays.
        assert ros.spin_until(lambda: points.get_publisher_count() > 0, START_TIMEOUT)
        assert ros.spin_until(
            lambda: any(
                info.node_name == "sim_time_collector"
                for info in collector.get_subscriptions_info_by_topic("/points")
            )
        )
        ros.spin_for(1.0)  # no /clock yet: no diagnostics
        assert arrays == []
        player = subprocess.Popen(
            [
                *(sys.executable, "-m", "tri_node", "play", str(SIM), "--clock"),
                *("--topics", "left/camera_info", "right/camera_info", "matches"),
                "ground_truth/points",
                *("--wait", "30"),
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        clock_qos: list[Any] = []

        def done() -> bool:
            if not clock_qos:
                clock_qos.extend(
                    info.qos_profile
                    for info in collector.get_publishers_info_by_topic(play.CLOCK_TOPIC)
                )
            return len(clouds) >= len(stamps) and player.poll() is not None

        assert ros.spin_until(done, START_TIMEOUT), (len(clouds), player.poll())
        ros.spin_for(0.3)
        _, player_err = player.communicate(timeout=20)
        assert player.returncode == 0, player_err
        assert "publishing the bag time on /clock at 40 Hz" in player_err
    finally:
        if player is not None and player.poll() is None:
            player.kill()
            player.communicate()
        node_err = stop(node)
    assert "use_sim_time is true" in node_err
    assert sorted(ns_of(cloud) for cloud in clouds) == stamps  # clouds keep the matches' stamps
    assert ticks and ticks == sorted(ticks) and first <= ticks[0] and ticks[-1] < end + 5e9
    assert clock_qos and all(q.reliability == ReliabilityPolicy.BEST_EFFORT for q in clock_qos)
    statuses = [(ns_of(a), status) for a in arrays for status in a.status]
    assert statuses, "no diagnostics under sim time"
    for stamp, status in statuses:  # stamped with the bag's time
        assert first <= stamp < end + 5_000_000_000, stamp
        assert status.hardware_id == "/triangulation_node"
    assert [stamp for stamp, _ in statuses] == sorted(stamp for stamp, _ in statuses)
