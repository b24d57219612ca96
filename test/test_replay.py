"""Tests of ``tri_node replay``: good bags, the node's options, and broken bags.

The output bags are read back both with rosbags (tri_node.bag) and with mcap plus
mcap-ros2-support, and their metadata.yaml is checked for what Jazzy's ``ros2 bag info`` needs.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_bags import BAGS_DIR, BUNDLED, check_jazzy_metadata, frames_of, read_with_mcap

from msg_adapters import projection_from_camera_info, read_matches, read_points
from tri_node import cli
from tri_node.bag import (
    CAMERA_INFO,
    POINT_CLOUD2,
    BagReader,
    BagWriter,
    messages,
    normalize_topic,
    replay,
)
from tri_node.pipeline import PipelineConfig
from tri_node.triangulation import triangulate

SIM = BAGS_DIR / "sim_config2"


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    status = replay.main(argv)
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def output_clouds(bag: Path) -> list[Any]:
    with BagReader(bag, require=["points"]) as reader:
        return [m.decode() for m in reader.messages(["points"])]


# --------------------------------------------------------------------------------------------
# Good bags
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bag", BUNDLED, ids=[p.name for p in BUNDLED])
def test_replay_triangulates_every_frame_like_triangulate(
    bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    status, stdout, _ = run([str(bag), "-o", str(out)], capsys)
    assert status == 0
    frames = list(frames_of(bag))
    clouds = output_clouds(out)
    assert len(clouds) == len(frames)
    for cloud, frame in zip(clouds, frames, strict=True):
        assert messages.stamp_ns(cloud) == frame["stamp"]
        assert cloud.header.frame_id == frame["left/camera_info"].header.frame_id
        matches = read_matches(frame["matches"])
        res = triangulate(
            projection_from_camera_info(frame["left/camera_info"]),
            projection_from_camera_info(frame["right/camera_info"]),
            matches.x0,
            matches.x1,
        )
        points = read_points(cloud)
        good = res.valid & res.in_front
        expected = np.where(good[:, None], res.points, np.nan).astype(np.float32)
        np.testing.assert_array_equal(np.stack([points[n] for n in "xyz"], axis=1), expected)
        np.testing.assert_array_equal(points["id"], matches.extra["id"])
    assert f"frames                       {len(frames)}" in stdout
    assert "median 3D error vs truth" in stdout
    assert "median reprojection error" in stdout


def test_replay_output_is_a_jazzy_bag_readable_with_mcap(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    assert run([str(SIM), "-o", str(out)], capsys)[0] == 0
    info = check_jazzy_metadata(out)
    (topic,) = info["topics_with_message_count"]
    assert topic["topic_metadata"]["name"] == "/points"
    assert topic["topic_metadata"]["type"] == "sensor_msgs/msg/PointCloud2"
    assert topic["topic_metadata"]["offered_qos_profiles"][0]["reliability"] == "reliable"
    via_mcap = read_with_mcap(out)
    via_rosbags = output_clouds(out)
    assert [t for t, *_ in via_mcap] == ["/points"] * len(via_rosbags)
    for (_, schema, _, a), b in zip(via_mcap, via_rosbags, strict=True):
        assert schema == "sensor_msgs/msg/PointCloud2"
        assert bytes(a.data) == bytes(b.data)
        assert [f.name for f in a.fields] == [f.name for f in b.fields]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary directory left


def test_replay_writes_clouds_in_log_time_order_after_their_inputs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    assert run([str(SIM), "-o", str(out), "--copy-inputs"], capsys)[0] == 0
    with BagReader(out) as reader:
        order = [(m.log_time, normalize_topic(m.topic)) for m in reader.messages()]
    assert [t for t, _ in order] == sorted(t for t, _ in order)
    matches_times = [t for t, name in order if name == "matches"]
    points_times = [t for t, name in order if name == "points"]
    assert points_times == matches_times  # each cloud logged when its matches completed it


def test_copy_inputs_copies_every_message_with_topic_and_qos(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    assert run([str(SIM), "-o", str(out), "--copy-inputs"], capsys)[0] == 0
    with BagReader(SIM) as a, BagReader(out) as b:
        original = [(m.topic, m.log_time, m.data) for m in a.messages()]
        copied = [(m.topic, m.log_time, m.data) for m in b.messages() if m.topic != "/points"]
        assert copied == original
        for name, topic in a.topics.items():
            assert b.topics[name].qos == topic.qos
            assert b.topics[name].msgtype == topic.msgtype


def test_replay_uses_the_node_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    argv = [str(SIM), "-o", str(out), "--method", "midpoint", "--max-reprojection-error", "0.3"]
    argv += ["--keep-invalid", "false"]
    status, stdout, _ = run(argv, capsys)
    assert status == 0
    assert "method=midpoint" in stdout
    frame = next(frames_of(SIM))
    cloud = output_clouds(out)[0]
    matches = read_matches(frame["matches"])
    res = triangulate(
        projection_from_camera_info(frame["left/camera_info"]),
        projection_from_camera_info(frame["right/camera_info"]),
        matches.x0,
        matches.x1,
        method="midpoint",
    )
    keep = res.valid & res.in_front & (res.reprojection_error <= 0.3)
    assert 0 < keep.sum() < keep.size  # the threshold does drop points
    points = read_points(cloud)
    np.testing.assert_array_equal(points["id"], matches.extra["id"][keep])
    np.testing.assert_array_equal(points["x"], res.points[keep, 0].astype(np.float32))


def test_replay_with_cameras_as_parameters_needs_no_camera_info(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source = BAGS_DIR / "middlebury_motorcycle"
    stripped = tmp_path / "only_matches"
    with BagReader(source) as reader, BagWriter(stripped) as writer:
        writer.add_topic("/matches", POINT_CLOUD2)
        for m in reader.messages(["matches"]):
            writer.write_raw("/matches", m.log_time, m.data)
    from tri_node.data.middlebury import projections

    P0, P1 = projections()
    left = ",".join(f"{v:.17g}" for v in P0.ravel())
    right = ",".join(f"{v:.17g}" for v in P1.ravel())
    out = tmp_path / "out"
    status, stdout, _ = run(
        [str(stripped), "-o", str(out), "--left-p", left, "--right-p", right], capsys
    )
    assert status == 0
    assert "frames                       1" in stdout
    assert "ground truth                 none" in stdout


def test_replay_through_the_cli_with_progress(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    status = cli.main(["replay", str(SIM), "-o", str(tmp_path / "out"), "--progress"])
    captured = capsys.readouterr()
    assert status == 0
    assert "100.0% 32/32 messages" in captured.err
    assert "valid fraction               1.000" in captured.out


def test_replay_function_returns_a_summary_consistent_with_the_output(tmp_path: Path) -> None:
    result = replay.replay(SIM, tmp_path / "out", config=PipelineConfig(method="linear_ls"))
    clouds = output_clouds(tmp_path / "out")
    assert result.summary.frames == len(clouds) == 8
    assert result.summary.points == sum(c.width for c in clouds) == 400
    assert result.summary.compared == 400
    assert result.messages == 32
    assert result.reports == ()
    assert 0 < result.summary.median_error_3d < 0.05


def test_a_result_keeps_the_first_reports_and_the_summary_counts_every_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(replay, "MAX_REPORTS", 3)
    result = replay.replay(SIM, tmp_path / "out", config=PipelineConfig(max_points=10))
    assert [r.problem.value for r in result.reports] == ["too_many_points"] * 3
    assert result.summary.problems == {"too_many_points": 8}
    assert result.summary.frames == 0


def test_summary_counts_and_medians_match_a_direct_computation() -> None:
    rng = np.random.default_rng(5)
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("reprojection_error", "<f4"), ("id", "<u4")]
    clouds = []
    for size in (7, 10, 1):
        cloud = np.zeros(size, dtype=dtype)
        for name in ("x", "y", "z", "reprojection_error"):
            cloud[name] = rng.random(size)
        cloud["id"] = np.arange(size)
        cloud["z"][::3] = np.nan  # invalid points published as NaN
        clouds.append(cloud)
    truth = clouds[0][["x", "y", "z", "id"]].copy()
    truth["z"] = 1.0
    for compare, given in ((True, False), (False, False), (True, True)):
        evaluation = replay.EvaluationBuilder(compare=compare)
        evaluation.add_ground_truth(0, truth)
        for stamp, cloud in enumerate(clouds):
            mask = np.isfinite(cloud["z"]) if given else None  # the pipeline's valid, if given
            evaluation.add_output(stamp, cloud, n_matches=cloud.shape[0] + 2, valid=mask)
        summary = evaluation.summary()
        valid = [c[np.isfinite(c["z"])] for c in clouds]
        assert summary.frames == 3
        assert summary.matches == 24
        assert summary.points == 18
        assert summary.valid == sum(v.shape[0] for v in valid) == 10
        errors = np.concatenate([v["reprojection_error"] for v in valid])
        assert summary.median_reprojection_error == float(np.median(errors))
        if compare:  # the valid points of frame 0 against z = 1
            assert summary.compared == valid[0].shape[0]
            expected = np.median(np.abs(valid[0]["z"].astype(np.float64) - 1.0))
            assert summary.median_depth_error == pytest.approx(expected)
        else:
            assert summary.compared == 0
            assert np.isnan(summary.median_depth_error)


def test_summary_counts_every_cloud_exactly_across_buffer_growth() -> None:
    # Every cloud counts, a repeated stamp too; the exact median must keep every value through
    # the growth of its buffer (past the first 1,024 slots) and a float64 cloud among float32
    # ones, and a summary must not disturb the next one.
    rng = np.random.default_rng(11)
    layout = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("reprojection_error", "<f4")]
    evaluation = replay.EvaluationBuilder(compare=False)
    kept: list[np.ndarray] = []
    for step, (stamp, size) in enumerate(((0, 900), (1, 700), (0, 5), (2, 3000), (1, 1))):
        dtype = layout if step != 3 else [(n, "<f8") for n, _ in layout]
        cloud = np.zeros(size, dtype=dtype)
        cloud["reprojection_error"] = rng.random(size) + 10.0 * stamp + step
        cloud["z"][::4] = np.nan
        evaluation.add_output(stamp, cloud, n_matches=size)
        kept.append(cloud[np.isfinite(cloud["z"])]["reprojection_error"])
        summary, again = evaluation.summary(), evaluation.summary()  # a summary changes nothing
        assert again == summary
        expected = np.concatenate(kept)
        assert summary.median_reprojection_error == float(np.median(expected))
        assert summary.reprojection_error_bound == 0.0
        assert summary.valid == expected.shape[0]
        assert summary.frames == step + 1


# --------------------------------------------------------------------------------------------
# Broken bags and refusals
# --------------------------------------------------------------------------------------------


def copy_bag(tmp_path: Path, source: Path = SIM) -> Path:
    target = tmp_path / "in"
    shutil.copytree(source, target)
    return target


def mcap_of(bag: Path) -> Path:
    (path,) = bag.glob("*.mcap")
    return path


def assert_failed_cleanly(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str], *needles: str
) -> None:
    before = sorted(p.name for p in tmp_path.iterdir())
    status, stdout, stderr = run(argv, capsys)
    assert status == 1
    assert "tri_node replay: error:" in stderr
    for needle in needles:
        assert needle in stderr
    assert "frames" not in stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no output, no temp dir


def test_truncated_bag_fails_with_a_clear_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = copy_bag(tmp_path)
    data = mcap_of(bag).read_bytes()
    mcap_of(bag).write_bytes(data[: len(data) // 2])
    assert_failed_cleanly(
        [str(bag), "-o", str(tmp_path / "out")], tmp_path, capsys, "cannot open bag", "in"
    )


def test_bag_cut_just_before_its_end_fails(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = copy_bag(tmp_path)
    data = mcap_of(bag).read_bytes()
    mcap_of(bag).write_bytes(data[:-10])
    assert_failed_cleanly([str(bag), "-o", str(tmp_path / "out")], tmp_path, capsys, "bag")


def scramble_middle(bag: Path) -> None:
    """Overwrite the middle third of the storage file with (seeded) random bytes."""
    data = bytearray(mcap_of(bag).read_bytes())
    third = len(data) // 3
    noise = np.random.default_rng(0).integers(0, 256, third, dtype=np.uint8)
    data[third : 2 * third] = noise.tobytes()
    mcap_of(bag).write_bytes(bytes(data))


def test_corrupt_chunk_fails(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = copy_bag(tmp_path)
    scramble_middle(bag)
    assert_failed_cleanly([str(bag), "-o", str(tmp_path / "out")], tmp_path, capsys, "corrupt")


def test_empty_storage_file_fails(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = copy_bag(tmp_path)
    mcap_of(bag).write_bytes(b"")
    assert_failed_cleanly([str(bag), "-o", str(tmp_path / "out")], tmp_path, capsys, "empty")


def test_missing_metadata_fails(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = copy_bag(tmp_path)
    (bag / "metadata.yaml").unlink()
    assert_failed_cleanly(
        [str(bag), "-o", str(tmp_path / "out")], tmp_path, capsys, "has no metadata.yaml"
    )


def test_missing_storage_file_fails(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = copy_bag(tmp_path)
    mcap_of(bag).unlink()
    assert_failed_cleanly([str(bag), "-o", str(tmp_path / "out")], tmp_path, capsys, "missing")


def test_garbage_metadata_fails(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = copy_bag(tmp_path)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    assert_failed_cleanly([str(bag), "-o", str(tmp_path / "out")], tmp_path, capsys, "metadata")


def test_missing_bag_fails(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert_failed_cleanly(
        [str(tmp_path / "nope"), "-o", str(tmp_path / "out")], tmp_path, capsys, "does not exist"
    )


def test_missing_topic_fails_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / "in"
    with BagReader(SIM) as reader, BagWriter(bag) as writer:
        writer.add_topic("/left/camera_info", CAMERA_INFO)
        writer.add_topic("/matches", POINT_CLOUD2)
        for m in reader.messages(["left/camera_info", "matches"]):
            writer.write_raw(m.topic, m.log_time, m.data)
    assert_failed_cleanly(
        [str(bag), "-o", str(tmp_path / "out")],
        tmp_path,
        capsys,
        "lacks the topic(s) right/camera_info",
    )


def test_existing_output_is_refused_then_replaced_with_force(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert_failed_cleanly([str(SIM), "-o", str(out)], tmp_path, capsys, "refusing to overwrite")
    assert (out / "keep.txt").read_text() == "mine"
    status, _, _ = run([str(SIM), "-o", str(out), "--force"], capsys)
    assert status == 0
    assert not (out / "keep.txt").exists()
    assert len(output_clouds(out)) == 8


def test_failed_forced_replay_keeps_the_old_output(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    assert run([str(SIM), "-o", str(out)], capsys)[0] == 0
    before = (out / "metadata.yaml").read_text()
    bag = copy_bag(tmp_path)
    scramble_middle(bag)
    assert run([str(bag), "-o", str(out), "--force"], capsys)[0] == 1
    assert (out / "metadata.yaml").read_text() == before


def test_output_equal_to_input_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = copy_bag(tmp_path)
    status, _, stderr = run([str(bag), "-o", str(bag), "--force"], capsys)
    assert status == 1
    assert "is the input bag" in stderr


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--method", "best"], "invalid choice"),
        (["--left-p", "1,2,3"], "left_p must be empty or hold 12 numbers"),
        (["--keep-invalid", "maybe"], "expected true or false"),
        (["--queue-size", "0"], "queue_size must be an integer >= 1"),
        (["--undistort", "true", "--left-p", "1,0,0,0,0,1,0,0,0,0,1,0"], "undistort needs"),
    ],
)
def test_bad_options_are_usage_errors(
    argv: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    status, _, stderr = run([str(SIM), "-o", str(tmp_path / "out"), *argv], capsys)
    assert status == 2
    assert needle in stderr
    assert not (tmp_path / "out").exists()


def test_output_flag_is_required(capsys: pytest.CaptureFixture[str]) -> None:
    status, _, stderr = run([str(SIM)], capsys)
    assert status == 2
    assert "-o/--output" in stderr
