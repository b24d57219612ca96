"""Faults: broken bags, signals during a replay, signals to the node under load.

* A truncated or corrupt MCAP file makes ``tri_node replay`` fail with a clear message and
  status 1, leaving no output and no temporary directory (cut at twenty points, scrambled at
  eight, and once through the real command line, checked for a traceback): the bundled bags
  carry every MCAP CRC, so no damage reads as good data (test_bag_integrity.py samples every
  record kind).
* SIGINT during a replay leaves either a valid bag or nothing, never a corrupt file or a
  half-written temporary directory (at the start and half-way).
* The node exits with status 0 and no traceback on SIGINT and on SIGTERM while it is busy with
  a stream of valid and malformed frames.

Regressions: SIGINT used to print a KeyboardInterrupt traceback and SIGTERM used to leave the
replay's temporary directory behind; both now end with a one-line message and nothing written.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_helpers import RosContext, matches_message, next_stamp
from sensor_msgs.msg import CameraInfo, PointCloud2

from tri_node.bag import BagReader, replay
from tri_node.data import simulate
from tri_node.demo import camera_info_message, demo_scene

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "bags" / "sim_config2"
ENV = dict(os.environ, PYTHONUNBUFFERED="1", RCUTILS_COLORIZED_OUTPUT="0")


def storage(bag: Path) -> Path:
    (path,) = bag.glob("*.mcap")
    return path


def copy_bag(source: Path, target: Path) -> Path:
    shutil.copytree(source, target)
    return target


def run_replay(bag: Path, out: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    status = replay.main([str(bag), "-o", str(out)])
    return status, capsys.readouterr().err


def leftovers(directory: Path, *keep: str) -> list[str]:
    """Entries of ``directory`` other than ``keep`` (a temporary bag would show here)."""
    return sorted(p.name for p in directory.iterdir() if p.name not in keep)


def assert_readable(bag: Path) -> int:
    """Open a bag and decode every cloud in it (BagError if it is corrupt); count them."""
    with BagReader(bag, require=["points"]) as reader:
        return sum(1 for m in reader.messages(["points"]) if m.decode() is not None)


# --------------------------------------------------------------------------------------------
# Truncated and corrupt bags
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fraction", [k / 20 for k in range(20)])
def test_a_truncated_bag_fails_cleanly(
    fraction: float, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = copy_bag(SMALL, tmp_path / "in")
    data = storage(bag).read_bytes()
    storage(bag).write_bytes(data[: int(fraction * len(data))])
    status, err = run_replay(bag, tmp_path / "out", capsys)
    assert status == 1
    assert err.startswith("tri_node replay: error: ") and "bag" in err
    assert leftovers(tmp_path, "in") == []


@pytest.mark.parametrize("where", [0.0, 0.1, 0.25, 0.4, 0.55, 0.7, 0.85, 0.97])
def test_a_scrambled_bag_fails_cleanly(
    where: float, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = copy_bag(SMALL, tmp_path / "in")
    data = bytearray(storage(bag).read_bytes())
    start = int(where * (len(data) - 512))
    data[start : start + 512] = np.random.default_rng(7).integers(0, 256, 512, np.uint8).tobytes()
    storage(bag).write_bytes(bytes(data))
    status, err = run_replay(bag, tmp_path / "out", capsys)
    assert status == 1
    assert err.startswith("tri_node replay: error: ") and err.count("\n") == 1
    assert leftovers(tmp_path, "in") == []


def test_the_command_line_reports_a_corrupt_bag_without_a_traceback(tmp_path: Path) -> None:
    bag = copy_bag(SMALL, tmp_path / "in")
    data = storage(bag).read_bytes()
    storage(bag).write_bytes(data[: len(data) * 2 // 3])
    done = subprocess.run(
        [sys.executable, "-m", "tri_node", "replay", str(bag), "-o", str(tmp_path / "out")],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 1
    assert "tri_node replay: error:" in done.stderr and "Traceback" not in done.stderr
    assert leftovers(tmp_path, "in") == []


# --------------------------------------------------------------------------------------------
# Signals during a replay
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def big_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """1,200 frames of 2000 matches (~110 MB): a replay that lasts long enough to interrupt.

    The replay draws its progress every 0.1 s; it must still be running at the second draw
    (300 frames took under 0.2 s once the replay got faster, and showed only the final 100 %).
    """
    bag = tmp_path_factory.mktemp("big") / "in"
    sim = simulate.Simulation(
        "config1_near", seed=0, points=2000, noise_levels=(0.5,), frames_per_level=1200
    )
    simulate.write_bag(sim, bag)
    return bag


def interrupted_replay(bag: Path, out: Path, signum: int, at_percent: float) -> tuple[int, str]:
    """Start ``tri_node replay --progress``; send ``signum`` once it shows ``at_percent``."""
    process = subprocess.Popen(
        [sys.executable, "-m", "tri_node", "replay", str(bag), "-o", str(out), "--progress"],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    assert process.stderr is not None
    seen = b""
    sent = False
    try:
        while not sent:
            char = process.stderr.read(1)
            if not char:
                break
            seen += char
            if char == b"%" and b"]" in seen:
                percent = float(seen.rsplit(b"]", 1)[1].strip(b" %"))
                if at_percent <= percent < 100.0:  # still running: the final draw is 100 %
                    process.send_signal(signum)
                    sent = True
        rest = process.communicate(timeout=60)[1]
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert sent, f"the replay ended before {at_percent} %: {seen.decode()[-300:]}"
    return process.returncode, (seen + rest).decode("utf-8", "replace")


@pytest.mark.parametrize("at_percent", [0.0, 50.0], ids=["start", "half-way"])
def test_sigint_during_a_replay_leaves_a_valid_bag_or_nothing(
    big_bag: Path, tmp_path: Path, at_percent: float
) -> None:
    out = tmp_path / "out"
    status, _ = interrupted_replay(big_bag, out, signal.SIGINT, at_percent)
    assert status != 0
    left = leftovers(tmp_path)
    assert left in ([], ["out"]), left
    if left:  # then complete: the bag is renamed into place only once it is finished
        assert assert_readable(out) == 1200


def test_regression_sigint_during_a_replay_prints_no_traceback(
    big_bag: Path, tmp_path: Path
) -> None:
    _, stderr = interrupted_replay(big_bag, tmp_path / "out", signal.SIGINT, 30.0)
    assert "Traceback" not in stderr


def test_regression_sigterm_during_a_replay_leaves_nothing(big_bag: Path, tmp_path: Path) -> None:
    interrupted_replay(big_bag, tmp_path / "out", signal.SIGTERM, 30.0)
    assert leftovers(tmp_path) == []


# --------------------------------------------------------------------------------------------
# Signals to the node while it is busy
# --------------------------------------------------------------------------------------------

SCENE = demo_scene(np.random.default_rng(9), n=500, sigma=0.5)
RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)


@pytest.fixture(scope="module")
def ros() -> Iterator[RosContext]:
    with RosContext() as ros:
        yield ros


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_the_node_exits_cleanly_on_signals_under_load(ros: RosContext, signum: int) -> None:
    """Regression: SIGINT while rclpy converted an incoming message gave a RuntimeError.

    rclpy's KeyboardInterrupt, raised inside ``take_message``, surfaced as ``RuntimeError:
    Unable to convert call argument '0' to Python object`` and a traceback with status 1 (seen
    in about one run in ten with both cores busy). ``main`` now handles the signals itself.
    """
    namespace = f"busy_{os.getpid()}_{int(signum)}"
    process = subprocess.Popen(
        [sys.executable, "-m", "tri_node.ros.node", "--ros-args", "-r", f"__ns:=/{namespace}"],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    feeder = ros.add(Node("busy_feeder", namespace=namespace, context=ros.context))
    clouds: list[PointCloud2] = []
    try:
        left = feeder.create_publisher(CameraInfo, "left/camera_info", RELIABLE)
        right = feeder.create_publisher(CameraInfo, "right/camera_info", RELIABLE)
        matches = feeder.create_publisher(PointCloud2, "matches", RELIABLE)
        feeder.create_subscription(PointCloud2, "points", clouds.append, RELIABLE)
        infos = [camera_info_message(P, stamp_ns=0, frame_id="c") for P in (SCENE.P0, SCENE.P1)]
        deadline = time.monotonic() + 30.0
        while len(clouds) < 20 and time.monotonic() < deadline and process.poll() is None:
            stamp = next_stamp()
            for publisher, info in zip((left, right), infos, strict=True):
                info.header.stamp.sec, info.header.stamp.nanosec = divmod(stamp, 10**9)
                publisher.publish(info)
            good = matches_message(stamp, SCENE.x0, SCENE.x1)
            bad = matches_message(next_stamp(), SCENE.x0, SCENE.x1)
            bad.data = bad.data[:-1]
            matches.publish(good)
            matches.publish(bad)
            ros.spin_for(0.005)
        assert len(clouds) >= 20, "the node did not get busy"
        process.send_signal(signum)  # while frames keep arriving
        for _ in range(20):
            matches.publish(matches_message(next_stamp(), SCENE.x0, SCENE.x1))
        _, stderr = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
        ros.remove(feeder)
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr
