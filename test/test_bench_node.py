"""Smoke tests of ``tri_node bench node`` and ``tri_node bench replay`` (no timing asserted).

The node benchmark runs for real (``--quick``: two tiny sizes, one short round) with its own
child processes over DDS; the tests check that every row is there with positive numbers, that
no frame was lost with reliable QoS, and the helpers the numbers rest on (stamps in the
serialised messages, the QoS override parameters, the callback timers, the replay's baseline).
The last section pins the behaviour of the per-frame fast path (NaN placement, ``is_dense``,
the point-layout cache of ``read_points``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import yaml
from numpy.typing import NDArray

from msg_adapters import Matches, PointCloudError, SerializedCloud, read_points
from tri_node.bag import BagReader
from tri_node.bench import callbacks, driver, harness, relay
from tri_node.bench import cli as bench_cli
from tri_node.bench import node as bench_node
from tri_node.bench import replay as bench_replay
from tri_node.bench.common import make_scene
from tri_node.pipeline import Frame, PipelineConfig, process_frame
from tri_node.triangulation import triangulate
from tri_node.triangulation.records import default_threads

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str], tmp_path: Path) -> tuple[str, dict[str, object]]:
    out = tmp_path / "result.json"
    done = subprocess.run(
        [sys.executable, "-m", "tri_node", "bench", *args, "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
        cwd=ROOT,
        env=dict(os.environ),
    )
    assert done.returncode == 0, f"bench failed ({done.returncode}):\n{done.stdout}\n{done.stderr}"
    return done.stdout, json.loads(out.read_text())


def _rows(stdout: str, columns: int) -> list[list[str]]:
    rows = []
    for line in stdout.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and len(cells) == columns and re.fullmatch(r"[\d,]+", cells[0]):
            rows.append(cells)
    return rows


def _number(cell: str) -> float:
    return float(cell.replace(",", ""))


# -- tri_node bench node --quick --------------------------------------------------------------


@pytest.fixture(scope="module")
def node_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, dict[str, object]]:
    return _run(["node", "--quick", "--bound"], tmp_path_factory.mktemp("bench_node"))


def test_quick_run_has_a_row_per_size_and_process_with_positive_numbers(
    node_run: tuple[str, dict[str, object]],
) -> None:
    stdout, _ = node_run
    rows = _rows(stdout, 10)
    seen = {(int(_number(r[0])), r[1]) for r in rows}
    targets = (*harness.TARGETS, harness.GLUE)  # --bound adds the node without triangulation
    assert seen == {(n, t) for n in bench_node.QUICK_SIZES for t in targets}, stdout
    for row in rows:
        fps, p50, p99, cpu, driver_cpu, frames, lost, late = map(_number, row[2:])
        assert fps > 0 and p50 > 0 and p99 >= p50 and cpu > 0 and driver_cpu > 0
        assert frames >= 2 * bench_node.MIN_FRAMES  # a throughput and a latency loop
        assert lost == 0, f"reliable QoS lost frames:\n{stdout}"
        assert 0 <= late <= frames


@pytest.mark.parametrize("rig", [["--camera-info"], ["--cameras", "3"]], ids=["stereo", "three"])
def test_quick_runs_with_camera_info_every_frame_lose_nothing(
    rig: list[str], tmp_path: Path
) -> None:
    stdout, report = _run(["node", "--quick", "--sizes", "100", *rig], tmp_path)
    rows = _rows(stdout, 10)
    assert {r[1] for r in rows} == set(harness.TARGETS), stdout
    for row in rows:
        fps, _, _, cpu, _, frames, lost, _ = map(_number, row[2:])
        assert fps > 0 and cpu > 0 and frames >= 2 * bench_node.MIN_FRAMES and lost == 0
    settings = report["settings"]
    assert isinstance(settings, dict)
    assert settings["cameras"] == (3 if "3" in rig else 2)
    assert settings["method"] == ("optimal" if "3" in rig else "polynomial")
    assert settings["camera_info"] == ("--camera-info" in rig)


def test_quick_run_reports_the_ratio_of_node_to_relay(
    node_run: tuple[str, dict[str, object]],
) -> None:
    stdout, report = node_run
    section = stdout.split("### Node against relay")[1].split("### Bound")[0]
    ratios = {int(_number(r[0])): r for r in _rows(section, 6)}
    assert set(ratios) == set(bench_node.QUICK_SIZES)
    results = report["results"]
    assert isinstance(results, list)
    fps = {(r["target"], r["n"]): r["fps"] for r in results}
    for n, row in ratios.items():
        assert _number(row[3]) == pytest.approx(fps[("node", n)] / fps[("relay", n)], abs=0.006)


def test_bound_table_compares_the_glue_with_the_relay_and_the_node(
    node_run: tuple[str, dict[str, object]],
) -> None:
    stdout, report = node_run
    assert "### Bound: the node without its triangulation (glue)" in stdout
    bound = stdout.split("### Bound")[1]
    rows = {int(_number(r[0])): r for r in _rows(bound, 6)}
    assert set(rows) == set(bench_node.QUICK_SIZES)
    fps = {(r["target"], r["n"]): r["fps"] for r in report["results"]}  # type: ignore[attr-defined]
    for n, row in rows.items():
        assert _number(row[1]) == pytest.approx(fps[("glue", n)], abs=0.06)
        assert _number(row[2]) == pytest.approx(fps[("glue", n)] / fps[("relay", n)], abs=0.006)
        assert _number(row[3]) == pytest.approx(fps[("node", n)] / fps[("glue", n)], abs=0.006)


def test_glue_stand_in_triangulates_the_first_frame_of_each_size_only() -> None:
    calls: list[int] = []

    def real(frame: Frame[Any], config: PipelineConfig, **kwargs: Any) -> Any:
        calls.append(frame.stamp_ns)
        return process_frame(frame, config, **kwargs)

    stand_in = relay.glue_process_frame(real)
    config = PipelineConfig()
    frames = []
    for k, n in enumerate((30, 30, 30, 50, 30)):
        scene = make_scene(n, rng=np.random.default_rng(k), sigma_px=1.0)
        extra = np.zeros(n, dtype=[("id", "<u4")])
        extra["id"] = np.arange(n)
        matches = Matches(scene.x0, scene.x1, extra)
        frames.append(Frame(1000 + k, scene.P0, scene.P1, "left", matches, (None, None)))
    outputs = [stand_in(f, config, serialized=True) for f in frames]
    assert calls == [1000, 1003]  # the first frame of 30 matches and the first of 50
    for frame, output in zip(frames, outputs, strict=True):
        first = outputs[3] if frame.stamp_ns == 1003 else outputs[0]
        assert output.stamp_ns == frame.stamp_ns
        assert output.points is first.points  # the same points, not triangulated again
        assert output.serialized is not None  # this frame's stamp, the first frame's points:
        again = SerializedCloud.from_points(frame.stamp_ns, "left", first.points)
        assert output.serialized.data.tobytes() == again.data.tobytes()
    # The first output of a size is the real one.
    real_output = process_frame(frames[0], config)
    assert outputs[0].points.tobytes() == real_output.points.tobytes()


def test_quick_run_json_holds_every_latency_and_the_settings(
    node_run: tuple[str, dict[str, object]],
) -> None:
    _, report = node_run
    settings = report["settings"]
    assert isinstance(settings, dict)
    assert settings["reliable"] is True and settings["rounds"] == 1
    for r in report["results"]:  # type: ignore[attr-defined]
        (thr,) = r["throughput"]
        (lat,) = r["latency"]
        assert thr["window"] == bench_node.DEFAULT_WINDOW and lat["window"] == 1
        assert len(lat["latencies_s"]) == lat["received"] >= bench_node.MIN_FRAMES
        assert thr["sent"] == thr["received"] + thr["lost"]
        assert 0 <= thr["late"] <= thr["received"]
        assert r["latency_p50_ms"] == pytest.approx(1e3 * np.median(lat["latencies_s"]))


# -- helpers ----------------------------------------------------------------------------------


def test_stamp_patch_round_trips_through_the_serialised_message() -> None:
    x = np.array([[1.0, 2.0], [3.0, 4.0]])
    template = driver.matches_template(x, x + 1)
    for seq in (0, 1, 999, 123_456):
        assert driver.frame_of(driver.stamp_message(template, seq)) == seq
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    msg = deserialize_message(driver.stamp_message(template, 7), PointCloud2)
    stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
    assert stamp == driver.START_NS + 7 * 1_000_000
    assert msg.width == 2 and [f.name for f in msg.fields] == ["u0", "v0", "u1", "v1", "id"]


def test_a_frame_back_after_the_stall_timeout_is_late_and_one_never_back_is_lost() -> None:
    template = driver.matches_template(np.zeros((1, 2)), np.ones((1, 2)))
    published: list[int] = []
    loop = driver.Loop(published.append, window=2, first_seq=10)
    loop.fill()
    assert published == [10, 11] and loop.lost == 0
    loop.give_up()  # 10 and 11 outstanding past the stall timeout
    loop.fill()
    assert published == [10, 11, 12, 13] and loop.lost == 2
    for seq in (12, 10, 13, 10, 9):  # 10 late, then a duplicate; 9 is of an earlier loop
        loop.receive(driver.stamp_message(template, seq))
    assert loop.late == 1 and loop.lost == 1 and len(loop.latencies) == 3
    assert sorted(loop.given_up) == [11] and sorted(loop.sent_at) == [14, 15]


def test_params_file_overrides_the_qos_of_both_topics_of_the_node(tmp_path: Path) -> None:
    P = np.hstack((np.eye(3), np.zeros((3, 1))))
    path = harness.params_file(
        tmp_path / "node.yaml", "node", reliable=True, depth=7, cameras=(P, P), method="midpoint"
    )
    params = yaml.safe_load(path.read_text())["/**"]["ros__parameters"]
    assert params["method"] == "midpoint"
    assert params["left_p"] == P.ravel().tolist()
    ns = harness.namespace("node")
    overrides = params["qos_overrides"]
    assert overrides[f"{ns}/matches"]["subscription"] == {
        "history": "keep_last",
        "depth": 7,
        "reliability": "reliable",
    }
    assert overrides[f"{ns}/points"]["publisher"]["reliability"] == "reliable"
    relay = yaml.safe_load(
        harness.params_file(
            tmp_path / "relay.yaml", "relay", reliable=False, depth=3, cameras=(P, P), method="x"
        ).read_text()
    )["/**"]["ros__parameters"]
    assert "left_p" not in relay
    assert (
        relay["qos_overrides"][f"{harness.namespace('relay')}/matches"]["subscription"][
            "reliability"
        ]
        == "best_effort"
    )


def test_versus_stereo_measures_both_rigs_with_the_ratios_of_their_own_figures(
    tmp_path: Path,
) -> None:
    stdout, report = _run(
        ["node", "--quick", "--sizes", "100", "--cameras", "3", "--versus-stereo"], tmp_path
    )
    section = stdout.split("### 3 cameras against stereo")[1]
    rows = {r[1]: r for r in _rows(section, 9)}
    assert set(rows) == {"node", "glue"}, stdout
    stereo = {r["target"]: r for r in report["stereo"]}  # type: ignore[attr-defined]
    rig = {r["target"]: r for r in report["results"]}  # type: ignore[attr-defined]
    for target, row in rows.items():
        s, r = stereo[target], rig[target]
        assert s["lost"] == r["lost"] == 0 and s["frames"] >= 2 * bench_node.MIN_FRAMES
        assert _number(row[2]) == pytest.approx(s["latency_p50_ms"], abs=0.006)
        assert _number(row[3]) == pytest.approx(r["latency_p50_ms"], abs=0.006)
        ratio = r["latency_p50_ms"] / s["latency_p50_ms"]
        assert _number(row[4]) == pytest.approx(ratio, abs=0.006)
        assert row[8].endswith(": met" if ratio <= 1.3 else ": NOT met")
    assert report["settings"]["cameras"] == 3 and report["settings"]["method"] == "optimal"  # type: ignore[index]


def test_versus_stereo_alternates_the_rigs_and_joins_their_rounds(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[int] = []

    def fake_run(settings: driver.Settings, **_: object) -> list[driver.SizeResult]:
        calls.append(settings.cameras)
        assert settings.rounds == 1 and settings.camera_info == (settings.cameras == 2)
        assert settings.method == ("polynomial" if settings.cameras == 2 else "linear_eigen")
        phase = driver.Phase("node", 10, 1, len(calls), len(calls), 0, 0, 1.0, (0.001,), 0.0, 0.0)
        return [driver.SizeResult(t, 10, (phase,), (phase,)) for t in ("node", "glue")]

    monkeypatch.setattr(bench_node, "run_benchmark", fake_run)
    settings = driver.Settings(
        sizes=(10,), window=1, duration=0.1, rounds=3, reliable=True, depth=10,
        method="linear_eigen", seed=0, cameras=4,
    )  # fmt: skip
    stereo, rig = bench_node.run_versus_stereo(settings)
    assert calls == [2, 4, 4, 2, 2, 4]
    assert [(r.target, [p.sent for p in r.throughput]) for r in stereo] == [
        ("node", [1, 4, 5]),
        ("glue", [1, 4, 5]),
    ]
    assert [[p.sent for p in r.throughput] for r in rig] == [[2, 3, 6], [2, 3, 6]]
    with pytest.raises(ValueError, match="3 or more cameras"):
        bench_node.run_versus_stereo(dataclasses.replace(settings, cameras=2))


@pytest.mark.parametrize(
    "extra", [[], ["--cameras", "3", "--only", "node"], ["--cameras", "3", "--bound"]]
)
def test_versus_stereo_rejects_what_it_cannot_compare(
    extra: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert bench_cli.main(["node", "--versus-stereo", *extra]) == 2
    assert "--versus-stereo needs --cameras 3 or more" in capsys.readouterr().err


def test_bad_options_are_usage_errors() -> None:
    assert bench_cli.main(["node", "--window", "0"]) == 2
    assert bench_cli.main(["node", "--duration", "-1"]) == 2
    assert bench_cli.main(["replay", "--frames", "1.5"]) == 2
    with pytest.raises(SystemExit):  # a suite's main, called directly, exits as argparse does
        bench_node.main(["--rate", "0"])


def test_child_commands_run_the_node_as_it_ships_unless_its_callbacks_are_timed(
    tmp_path: Path,
) -> None:
    params, timing = tmp_path / "p.yaml", tmp_path / "t.json"

    def own(target: harness.Target, **kwargs: Any) -> list[str]:
        command = harness.child_command(target, params, **kwargs)
        ns = harness.namespace(target)
        assert command[-4:] == ["-r", f"__ns:={ns}", "--params-file", str(params)]
        return command[1 : command.index("--ros-args")]

    assert own("node") == ["-m", "tri_node.ros.node"]
    assert own("relay") == ["-m", "tri_node.bench.relay"]
    assert own("glue") == ["-m", "tri_node.bench.relay", "--glue"]
    timed = ["--callback-timing", str(timing)]
    assert own("node", timing=timing) == ["-m", "tri_node.bench.relay", "--node", *timed]
    assert own("relay", timing=timing) == ["-m", "tri_node.bench.relay", *timed]
    assert own("glue", timing=timing) == ["-m", "tri_node.bench.relay", "--glue", *timed]
    profiled = own("relay", profile=tmp_path / "profile.txt")
    assert profiled[:2] == ["-m", "pyinstrument"]
    assert profiled[-2:] == ["-m", "tri_node.bench.relay"]


def test_callback_timers_keep_the_calls_inside_the_timed_loops(tmp_path: Path) -> None:
    timers = callbacks.CallbackTimers()
    work = timers.timed(lambda k: sum(range(k)), "callback")
    assert work(10_000) == sum(range(10_000))  # the wrapped call returns what the call does
    before = time.monotonic_ns()
    for _ in range(5):
        work(10_000)
    window = (before, time.monotonic_ns())
    work(10_000)  # after the window: left out
    timers.dump(tmp_path / "t.json")
    timing = callbacks.summarise(tmp_path / "t.json", [window])
    assert timing.turns == 5 and timing.frames == 0
    assert timing.callback_us > 0
    assert math.isnan(timing.publish_us) and math.isnan(timing.process_frame_us)
    assert timing.frames_per_turn == 0.0
    assert callbacks.summarise(tmp_path / "t.json", []).turns == 0


def test_callback_timing_option_parses() -> None:
    parser = bench_node.build_parser()
    assert parser.parse_args(["--callback-timing"]).callback_timing is True
    assert parser.parse_args([]).callback_timing is False


def test_callback_timing_run_times_each_process(tmp_path: Path) -> None:
    args = ["node", "--sizes", "100", "--rounds", "1", "--duration", "0.2", "--bound"]
    stdout, report = _run([*args, "--callback-timing"], tmp_path)
    section = stdout.split("### Callbacks")[1]
    rows = {r[1]: r for r in _rows(section, 8)}
    assert set(rows) == {*harness.TARGETS, harness.GLUE}, stdout
    for target, row in rows.items():
        callback_us, turns, frames_a_turn = _number(row[2]), _number(row[5]), _number(row[6])
        assert callback_us > 0 and turns >= 2 * bench_node.MIN_FRAMES and frames_a_turn >= 1
        assert (row[3] == "n/a") == (target == "relay")  # process_frame: the node's, the glue's
    assert rows["relay"][7] == "" and _number(rows["node"][7]) == pytest.approx(
        _number(rows["node"][2]) - _number(rows["relay"][2]), abs=0.11
    )
    for r in report["results"]:  # type: ignore[attr-defined]
        assert r["callbacks"]["turns"] == int(_number(rows[r["target"]][5]))


# -- tri_node bench replay --quick ------------------------------------------------------------


def test_replay_quick_run_reports_every_job_and_the_ratio(tmp_path: Path) -> None:
    stdout, report = _run(["replay", "--quick"], tmp_path)
    jobs = {r["job"]: r for r in report["results"]}  # type: ignore[attr-defined]
    assert list(jobs) == list(bench_replay.JOBS)
    for job in bench_replay.JOBS:
        assert jobs[job]["wall_median_s"] > 0
        assert f"| {job} |" in stdout
    ratio = (
        jobs[bench_replay.REPLAY]["wall_median_s"] / jobs[bench_replay.READ_WRITE]["wall_median_s"]
    )
    assert f"replay / read + write = {ratio:.2f}" in stdout
    # The replay runs with the kernels' default threads (as `tri_node replay`), not bench's 1.
    assert report["threads"] == default_threads()
    assert f"the replay's kernels {default_threads()} thread" in stdout


def test_replay_bound_job_replays_every_frame_without_triangulating(tmp_path: Path) -> None:
    from tri_node import pipeline
    from tri_node.bag.replay import replay

    bag = tmp_path / "in"
    bench_replay.generate_bag(bag, frames=5, matches=40, seed=2)
    real = replay(bag, tmp_path / "real")
    calls: list[int] = []

    class Spy(pipeline.FrameStage):
        def start(self, *args: Any, **kwargs: Any) -> Any:
            calls.append(1)
            return super().start(*args, **kwargs)

    spy = Spy()
    with pipeline.use_stage(spy):
        with bench_replay.without_triangulation():
            stubbed = replay(bag, tmp_path / "stub")
        assert calls == [1]  # the first frame only, for the output that stands in for all
        assert pipeline.current_stage() is spy  # restored on exit
    # One cloud per frame, each with its frame's stamp, all holding the first frame's points.
    with BagReader(tmp_path / "real") as a, BagReader(tmp_path / "stub") as b:
        real_clouds = [m.decode() for m in a.messages(["points"])]
        stub_clouds = [m.decode() for m in b.messages(["points"])]
    assert len(stub_clouds) == len(real_clouds) == 5
    for r, t in zip(real_clouds, stub_clouds, strict=True):
        assert (t.header.stamp.sec, t.header.stamp.nanosec) == (
            r.header.stamp.sec,
            r.header.stamp.nanosec,
        )
        assert bytes(t.data) == bytes(stub_clouds[0].data)
    assert bytes(stub_clouds[0].data) == bytes(real_clouds[0].data)
    assert bytes(real_clouds[1].data) != bytes(real_clouds[0].data)  # fresh noise per frame
    assert stubbed.summary.frames == real.summary.frames == 5
    # And the command line's --bound runs it as a fourth job.
    results = bench_replay.run_benchmark(
        bag, frames=5, repeats=1, config=pipeline.PipelineConfig(), bound=True
    )
    assert [r.job for r in results] == [*bench_replay.JOBS, bench_replay.GLUE]
    assert "replay without triangulation / read + write = " in bench_replay.format_results(
        results, repeats=1
    )


def test_read_write_baseline_writes_every_matches_message_unchanged(tmp_path: Path) -> None:
    bag = tmp_path / "in"
    bench_replay.generate_bag(bag, frames=4, matches=50, seed=1)
    for decode in (False, True):
        out = tmp_path / f"out_{decode}"
        assert bench_replay.read_write(bag, out, decode=decode) == 4 * 3
        with BagReader(bag) as src, BagReader(out) as dst:
            originals = [m.data for m in src.messages(["matches"])]
            copies = [m.data for m in dst.messages(["points"])]
        assert copies == originals


# -- the per-frame fast path: the same output as the general path ----------------------------


def _mixed_frame(n: int = 60) -> tuple[Frame[Matches], NDArray[np.bool_]]:
    """Build a frame where some matches are non-finite and some points lie behind a camera."""
    scene = make_scene(n, rng=np.random.default_rng(5))
    x0, x1 = scene.x0.copy(), scene.x1.copy()
    x0[3, 1] = np.nan
    x1[10, 0] = np.inf
    x0[20:25], x1[20:25] = x1[20:25].copy(), x0[20:25].copy()  # swapped: behind or off
    extra = np.zeros(n, dtype=[("id", np.uint32), ("score", np.float32)])
    extra["id"] = np.arange(n)
    extra["score"] = np.linspace(0.0, 1.0, n)
    matches = Matches(x0=x0, x1=x1, extra=extra)
    result = triangulate(scene.P0, scene.P1, x0, x1, sigma_px=0.5)
    finite = np.isfinite(x0).all(axis=1) & np.isfinite(x1).all(axis=1)
    valid = result.valid & result.in_front & finite
    return Frame(7, scene.P0, scene.P1, "cam", matches, (None, None)), valid


@pytest.mark.parametrize("covariance", [False, True])
def test_invalid_points_are_nan_in_every_computed_field_when_kept(covariance: bool) -> None:
    frame, valid = _mixed_frame()
    assert 0 < valid.sum() < valid.size
    config = PipelineConfig(keep_invalid=True, publish_covariance=covariance, pixel_sigma=0.5)
    out = process_frame(frame, config)
    result = triangulate(frame.P0, frame.P1, frame.matches.x0, frame.matches.x1, sigma_px=0.5)
    np.testing.assert_array_equal(out.valid, valid)
    names = ["x", "y", "z"] + (["cov_xx", "cov_yz", "cov_zz"] if covariance else [])
    for name in names:
        assert np.isnan(out.points[name][~valid]).all(), name
        assert np.isfinite(out.points[name][valid]).all(), name
    np.testing.assert_array_equal(
        out.points["x"][valid], result.points[valid, 0].astype(np.float32)
    )
    if covariance:
        assert result.covariance is not None
        np.testing.assert_array_equal(
            out.points["cov_yz"][valid], result.covariance[valid, 1, 2].astype(np.float32)
        )
    np.testing.assert_array_equal(out.points["id"], np.arange(valid.size))
    assert not out.is_dense


def test_dropping_invalid_points_keeps_the_valid_rows_in_order_and_dense() -> None:
    frame, valid = _mixed_frame()
    out = process_frame(frame, PipelineConfig(keep_invalid=False, publish_covariance=True))
    assert out.points.shape == (int(valid.sum()),)
    np.testing.assert_array_equal(out.points["id"], np.flatnonzero(valid))
    assert out.valid.all() and out.is_dense
    assert out.stats.n_nonfinite == 2 and out.stats.n_valid == int(valid.sum())


def test_a_nan_in_a_carried_field_makes_an_all_valid_cloud_not_dense() -> None:
    frame, _ = _mixed_frame()
    x0, x1 = frame.matches.x0[:3], frame.matches.x1[:3]  # all three rows are valid
    extra = frame.matches.extra[:3].copy()
    clean = Frame(1, frame.P0, frame.P1, "cam", Matches(x0, x1, extra), (None, None))
    assert process_frame(clean, PipelineConfig()).is_dense
    extra["score"][1] = np.nan
    dirty = Frame(1, frame.P0, frame.P1, "cam", Matches(x0, x1, extra), (None, None))
    out = process_frame(dirty, PipelineConfig())
    assert out.valid.all() and not out.is_dense


def _fake_cloud(fields: Any, data: bytes = b"\0" * 8) -> SimpleNamespace:
    return SimpleNamespace(
        header=None,
        height=1,
        width=2,
        fields=fields,
        is_bigendian=False,
        point_step=4,
        row_step=8,
        data=data,
        is_dense=True,
    )


def test_layout_cache_never_lets_an_invalid_field_through() -> None:
    good = [SimpleNamespace(name="x", offset=0, datatype=7, count=1)]
    assert read_points(_fake_cloud(good)).dtype.names == ("x",)
    for offset, count in ((0.0, 1), (0, True), (False, 1)):  # equal to the cached values
        bad = [SimpleNamespace(name="x", offset=offset, datatype=7, count=count)]
        with pytest.raises(PointCloudError, match="must be an integer"):
            read_points(_fake_cloud(bad))


def test_fields_given_as_an_iterator_are_read_once_and_fully() -> None:
    fields = [
        SimpleNamespace(name="a", offset=0, datatype=4, count=1),
        SimpleNamespace(name="b", offset=2, datatype=2, count=2),
    ]
    from_list = read_points(_fake_cloud(fields))
    from_iter = read_points(_fake_cloud(iter(fields)))
    assert from_iter.dtype == from_list.dtype and from_iter.dtype.names == ("a", "b")


def test_bench_node_threads_reach_the_processes_under_test(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("ROS_DOMAIN_ID", "7")
    assert harness.ros_environment()["TRI_NODE_THREADS"] == "1"  # as every benchmark runs
    assert harness.ros_environment(2)["TRI_NODE_THREADS"] == "2"
    args = bench_node.build_parser().parse_args(["--threads", "2", "--cameras", "3"])
    assert args.threads == 2
