"""Tests of the live demo and of ``tri_node play`` / ``tri_node record`` (real DDS).

The demo test runs the whole chain once on the Middlebury image bag (generated into a
temporary directory from scikit-image, as the demo does on first use): player -> matcher ->
triangulation -> recorder, then checks the printed summary, the recorded bag and the picture.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rclpy.node import Node
from ros_helpers import RosContext
from rosbags.interfaces import QosHistory
from test_bags import BAGS_DIR, check_jazzy_metadata, read_with_mcap

from msg_adapters import read_matches, read_points
from tri_node import demo
from tri_node.bag import (
    INFINITE_TIME,
    POINT_CLOUD2,
    RELIABLE_QOS,
    SENSOR_DATA_QOS,
    BagError,
    BagReader,
    messages,
    normalize_topic,
    play,
    record,
)
from tri_node.data import middlebury
from tri_node.triangulation import triangulate

SIM = BAGS_DIR / "sim_config2"
TOPICS = ["/left/camera_info", "/right/camera_info", "/matches", "/ground_truth/points"]


@pytest.fixture(scope="module")
def image_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return middlebury.ensure_image_bag(tmp_path_factory.mktemp("images") / "motorcycle")


@pytest.fixture
def spinning() -> Iterator[RosContext]:
    ros = RosContext()
    stop = threading.Event()

    def spin() -> None:  # stopped before the context closes: no handle is destroyed under it
        while not stop.is_set():
            ros.executor.spin_once(timeout_sec=0.05)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    try:
        yield ros
    finally:
        stop.set()
        thread.join(timeout=5.0)
        ros.close()


def raw_messages(bag: Path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    with BagReader(bag) as reader:
        for m in reader.messages():
            out.setdefault(m.topic, []).append(m.data)
    return out


def assert_same_payloads(recorded: list[bytes], original: list[bytes]) -> None:
    """Check that recorded CDR is the original up to the DDS padding to 4-byte multiples."""
    assert len(recorded) == len(original)
    for got, sent in zip(recorded, original, strict=True):
        assert got[: len(sent)] == sent
        assert len(got) - len(sent) < 4 and not any(got[len(sent) :])


# -- the image bag ----------------------------------------------------------------------------


def test_image_bag_holds_the_pair_calibration_and_disparity(image_bag: Path) -> None:
    from msg_adapters import image_array

    info = check_jazzy_metadata(image_bag)
    assert {e["topic_metadata"]["name"] for e in info["topics_with_message_count"]} == {
        "/left/image_rect",
        "/right/image_rect",
        "/left/camera_info",
        "/right/camera_info",
        "/ground_truth/disparity",
    }
    with BagReader(image_bag) as reader:
        msgs = {normalize_topic(m.topic): m.decode() for m in reader.messages()}
    pair = middlebury.load_motorcycle()
    np.testing.assert_array_equal(image_array(msgs["left/image_rect"]), pair.left)
    np.testing.assert_array_equal(image_array(msgs["right/image_rect"]), pair.right)
    disparity = image_array(msgs["ground_truth/disparity"])
    np.testing.assert_array_equal(disparity, pair.disparity)
    assert np.isinf(disparity).any() and not np.isnan(disparity).any()  # unknown = inf here
    assert msgs["left/image_rect"].encoding == "rgb8"
    assert (msgs["left/image_rect"].width, msgs["left/image_rect"].height) == (741, 500)
    P0, P1 = middlebury.projections()
    np.testing.assert_array_equal(msgs["right/camera_info"].p, P1.ravel())
    # Depth from disparity: Z = f B / (d + doffs), and triangulating the true match agrees.
    u, v = 400.0, 300.0
    d = float(disparity[300, 400])
    res = triangulate(P0, P1, np.array([[u, v]]), np.array([[u - d, v]]))
    assert res.points[0, 2] == pytest.approx(middlebury.depth_from_disparity(np.array(d)))
    assert middlebury.ensure_image_bag(image_bag) == image_bag  # present: not rewritten


# -- play and record --------------------------------------------------------------------------


def test_play_and_record_round_trip_messages_and_qos(spinning: RosContext, tmp_path: Path) -> None:
    player_node = spinning.add(Node("test_player", context=spinning.context))
    recorder_node = spinning.add(Node("test_recorder", context=spinning.context))
    player = play.BagPlayer(player_node, SIM, rate=4.0)
    recorder = record.BagRecorder(recorder_node, tmp_path / "rec", TOPICS, wait=5.0)
    assert player.wait_for_subscribers(5.0)
    assert player.play() == 32
    assert spinning.spin_until(lambda: sum(recorder.counts.values()) == 32) or (
        sum(recorder.counts.values()) == 32
    )
    counts = recorder.close()
    assert counts == {topic: 8 for topic in TOPICS}
    recorded, original = raw_messages(tmp_path / "rec"), raw_messages(SIM)
    assert sorted(recorded) == sorted(original)
    for topic, payloads in original.items():
        assert_same_payloads(recorded[topic], payloads)
    info = check_jazzy_metadata(tmp_path / "rec")
    with BagReader(SIM) as source, BagReader(tmp_path / "rec") as copy:
        for name, info_in in source.topics.items():
            (offered,) = copy.topics[name].qos
            assert offered.reliability == info_in.qos[0].reliability
            assert offered.durability == info_in.qos[0].durability
            assert copy.topics[name].msgtype == info_in.msgtype
    assert info["message_count"] == 32
    log_times = [t for _, _, t, _ in read_with_mcap(tmp_path / "rec")]
    assert log_times == sorted(log_times)


def test_player_rejects_a_missing_topic_and_a_bad_rate(spinning: RosContext) -> None:
    node = spinning.add(Node("test_player_errors", context=spinning.context))
    with pytest.raises(BagError, match="lacks the topic"):
        play.BagPlayer(node, SIM, topics=["nope"])
    with pytest.raises(ValueError, match="rate must be >= 0"):
        play.BagPlayer(node, SIM, rate=-1.0)


def test_recorder_needs_a_publisher_or_a_type(spinning: RosContext, tmp_path: Path) -> None:
    node = spinning.add(Node("test_recorder_errors", context=spinning.context))
    with pytest.raises(BagError, match="no publisher on /nothing_here"):
        record.BagRecorder(node, tmp_path / "a", ["nothing_here"], wait=0.1)
    rec = record.BagRecorder(
        node, tmp_path / "b", ["nothing_here"], types={"nothing_here": POINT_CLOUD2}
    )
    assert rec.close() == {"/nothing_here": 0}
    assert check_jazzy_metadata(tmp_path / "b")["message_count"] == 0
    assert not list(tmp_path.glob(".*"))  # no temporary directories left


def test_qos_profile_follows_the_recorded_profile() -> None:
    from rclpy.qos import HistoryPolicy, ReliabilityPolicy

    sensor = play.qos_profile([SENSOR_DATA_QOS])
    assert sensor.reliability == ReliabilityPolicy.BEST_EFFORT and sensor.depth == 5
    # As the graph reports a remote publisher: history unknown, depth 0.
    unknown = SENSOR_DATA_QOS._replace(history=QosHistory.UNKNOWN, depth=0)
    profile = play.qos_profile([unknown])
    assert profile.history == HistoryPolicy.KEEP_LAST and profile.depth == 10
    assert play.qos_profile([]).reliability == ReliabilityPolicy.RELIABLE
    back = record.bag_qos(play.qos_profile([RELIABLE_QOS]))
    assert (back.reliability, back.durability, back.history, back.depth) == (
        RELIABLE_QOS.reliability,
        RELIABLE_QOS.durability,
        RELIABLE_QOS.history,
        RELIABLE_QOS.depth,
    )
    assert back.deadline == back.lifespan == INFINITE_TIME


def test_play_and_record_commands_work_together(tmp_path: Path) -> None:
    env = dict(os.environ)
    out = tmp_path / "rec"
    recorder = subprocess.Popen(
        [
            *(sys.executable, "-m", "tri_node", "record", "-o", str(out), "matches"),
            *("--max-messages", "8", "--wait", "30", "--duration", "60"),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    player = subprocess.run(
        [
            *(sys.executable, "-m", "tri_node", "play", str(SIM), "--topics", "matches"),
            *("--wait", "30", "--rate", "4"),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=90,
        check=False,
    )
    try:
        stdout, stderr = recorder.communicate(timeout=90)
    finally:
        if recorder.poll() is None:
            recorder.kill()
    assert player.returncode == 0, player.stderr
    assert recorder.returncode == 0, stderr
    assert "wrote" in stdout
    assert_same_payloads(raw_messages(out)["/matches"], raw_messages(SIM)["/matches"])


@pytest.mark.parametrize(
    ("module", "argv", "status", "needle"),
    [
        (play, [str(BAGS_DIR / "nope")], 1, "does not exist"),
        (play, [str(SIM), "--rate", "-1"], 2, "--rate and --wait must be >= 0"),
        (record, ["-o", "x"], 2, "the following arguments are required: TOPIC"),
        (record, ["points", "-o", str(SIM)], 2, "exists; use --force"),
        (record, ["points", "-o", "x", "--type", "points"], 2, "expected TOPIC=pkg/msg/Type"),
    ],
)
def test_command_errors(
    module: Any, argv: list[str], status: int, needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert module.main(argv) == status
    assert needle in capsys.readouterr().err


# -- the demo ---------------------------------------------------------------------------------


def test_demo_runs_the_live_chain_on_the_middlebury_pair(
    image_bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "demo"
    status = demo.main(["--out", str(out), "--image-bag", str(image_bag), "--timeout", "60"])
    stdout = capsys.readouterr().out
    assert status == 0
    assert "frames                       1" in stdout
    depth_mm = float(stdout.split("median depth error vs truth")[1].split()[0])
    assert 2.0 < depth_mm < 12.0  # about 7 mm
    equal, _, points_n, verdict = stdout.split("rgb vs left image")[1].split()[:4]
    assert equal == points_n and int(points_n) > 500 and verdict == "equal"
    # The recorded bag: the matcher's matches and the node's cloud, readable with mcap.
    bag = out / "clouds"
    info = check_jazzy_metadata(bag)
    names = {e["topic_metadata"]["name"] for e in info["topics_with_message_count"]}
    assert names == {"/matches", "/points"}
    decoded = {topic: msg for topic, _, _, msg in read_with_mcap(bag)}
    with BagReader(bag) as reader:
        msgs = {normalize_topic(m.topic): m.decode() for m in reader.messages()}
    matches = read_matches(msgs["matches"])
    points = read_points(msgs["points"])
    assert bytes(decoded["/points"].data) == bytes(msgs["points"].data)
    assert msgs["points"].header.frame_id == middlebury.LEFT_FRAME
    assert messages.stamp_ns(msgs["points"]) == middlebury.STAMP_NS
    # The cloud is triangulate() on the live matches.
    P0, P1 = middlebury.projections()
    res = triangulate(P0, P1, matches.x0, matches.x1)
    np.testing.assert_array_equal(
        points["z"], np.where(res.valid, res.points[:, 2], np.nan).astype(np.float32)
    )
    # Each point's rgb is the left image's pixel nearest to its match, bit for bit.
    left = middlebury.load_motorcycle().left
    col, row = (np.floor(matches.x0[:, k] + 0.5).astype(int) for k in (0, 1))
    colour = left[row, col].astype(np.uint32)
    expected = (colour[:, 0] << 16) | (colour[:, 1] << 8) | colour[:, 2]
    np.testing.assert_array_equal(np.asarray(points["rgb"]).view(np.uint32), expected)
    np.testing.assert_array_equal(np.asarray(matches.extra["rgb"]).view(np.uint32), expected)
    # The same matches as the committed bag made offline with the same matcher options.
    with BagReader(BAGS_DIR / "middlebury_motorcycle") as reader:
        (committed,) = [read_matches(m.decode()) for m in reader.messages(["matches"])]
    np.testing.assert_array_equal(matches.x0, committed.x0)
    png = out / "cloud.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 50_000


def test_demo_fails_when_the_rgb_check_fails(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    class Summary:
        def lines(self, **_: Any) -> list[str]:
            return ["  frames                       1"]

    def run_live(**_: Any) -> demo.DemoResult:
        return demo.DemoResult(Summary(), tmp_path, None, 2.5, 1.0, rgb_points=939, rgb_equal=938)

    monkeypatch.setattr(demo, "run_live", run_live)
    assert demo.main(["--image-bag", str(tmp_path)]) == 1
    captured = capsys.readouterr()
    assert "rgb vs left image            938 of 939 equal: FAILED" in captured.out
    assert "rgb is not the left image's colour" in captured.err


def test_demo_rejects_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert demo.main(["--timeout", "0"]) == 2
    assert "--timeout" in capsys.readouterr().err
    assert demo.main(["--method", "best"]) == 2
