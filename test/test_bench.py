"""Tests of ``tri_node bench core``: it runs every case, reports sane numbers, uses OpenCV right.

No test asserts a timing: only that each case ran and produced a positive throughput.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tri_node.bench import cli as bench_cli
from tri_node.bench import common
from tri_node.bench import core as bench
from tri_node.triangulation import METHODS, fundamental_from_projections

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, dict[str, object]]:
    """Run ``tri_node bench core --quick --sizes 200`` once; return its stdout and JSON."""
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    env = {k: v for k, v in os.environ.items() if k not in bench_cli.THREAD_VARS}
    done = subprocess.run(
        [sys.executable, "-m", "tri_node", "bench", "core", "--quick", "--sizes", "200",
         "--json", str(out)],
        capture_output=True, text=True, timeout=300, check=False, cwd=ROOT, env=env,
    )  # fmt: skip
    assert done.returncode == 0, f"bench failed ({done.returncode}):\n{done.stdout}\n{done.stderr}"
    return done.stdout, json.loads(out.read_text())


def _table_rows(stdout: str) -> dict[str, list[str]]:
    """Map each case label of the Markdown tables to its cells."""
    rows = {}
    for line in stdout.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and len(cells) == 7 and cells[0] != "method":
            rows[cells[0]] = cells
    return rows


def test_quick_run_has_a_row_per_case_with_positive_throughput(
    quick_run: tuple[str, dict[str, object]],
) -> None:
    stdout, _ = quick_run
    assert "### N = 200 points" in stdout
    assert "N = 1,000 points" not in stdout, "--sizes must override the --quick sizes"
    rows = _table_rows(stdout)
    for case in bench.CASES:
        label = bench.CASE_LABELS.get(case, case)
        assert label in rows, f"no table row for {label}:\n{stdout}"
        points_per_s = float(rows[label][4].replace(",", ""))
        assert points_per_s > 0
        assert rows[label][6].endswith("×")


def test_quick_run_json_has_every_method(quick_run: tuple[str, dict[str, object]]) -> None:
    _, report = quick_run
    results = report["results"]
    assert isinstance(results, list)
    assert [r["case"] for r in results] == list(bench.CASES)
    assert list(bench.CASES) == [
        *METHODS,
        bench.POLYNOMIAL_NUMPY,
        bench.OPENCV_OPTIMAL,
        bench.OPENCV_LINEAR,
    ]
    for r in results:
        assert r["n"] == 200
        assert r["note"] == ""
        assert len(r["times_s"]) == bench.DEFAULT_REPEATS
        assert r["points_per_s"] > 0
        assert r["median_s"] == pytest.approx(float(np.median(r["times_s"])))
        assert r["us_per_point"] == pytest.approx(1e6 * r["median_s"] / 200)
        assert r["valid_fraction"] > 0.9  # the scene is benign: almost every point is valid


def test_quick_run_reports_machine_and_single_thread(
    quick_run: tuple[str, dict[str, object]],
) -> None:
    stdout, report = quick_run
    machine = report["machine"]
    assert isinstance(machine, dict)
    assert machine["numpy"] == np.__version__
    assert machine["opencv"] == bench.cv2.__version__
    assert machine["blas_threads_limited"] is True
    assert machine["cpu"] and machine["cpu"] in stdout
    convention = report["opencv_convention"]
    assert isinstance(convention, dict) and convention["ok"] is True


def test_opencv_uses_the_same_fundamental_matrix_convention() -> None:
    scene = common.make_scene(500, rng=np.random.default_rng(3))
    F = fundamental_from_projections(scene.P0, scene.P1)
    # As the benchmark calls it: points1 = x0, points2 = x1, F with x1^T F x0 = 0.
    x0_hat, x1_hat = bench.opencv_correct(F, scene.x0, scene.x1)
    assert bench.epipolar_residual(F, x0_hat, x1_hat).max() < 1e-10
    assert np.median(np.hypot(*(x0_hat - scene.x0).T)) < 3.0  # moved by about the noise
    # The transposed matrix would be the wrong convention: its output violates our F.
    y0, y1 = bench.opencv_correct(F.T, scene.x0, scene.x1)
    assert bench.epipolar_residual(F, y0, y1).max() > 1e-6
    check = bench.check_opencv_convention(scene)
    assert check.ok
    assert check.residual_transposed > 1e3 * check.residual_as_used


def test_scene_matches_its_description() -> None:
    scene = common.make_scene(2000, rng=np.random.default_rng(1))
    again = common.make_scene(2000, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(scene.x0, again.x0)
    assert scene.x0.shape == scene.x1.shape == (2000, 2)
    assert scene.x0.flags.c_contiguous and scene.x1.flags.c_contiguous
    depth = scene.X[:, 2]
    assert depth.min() >= 2.0 and depth.max() <= 20.0
    X_h = np.column_stack((scene.X, np.ones(len(scene.X))))
    true0 = X_h @ scene.P0.T
    true0 = true0[:, :2] / true0[:, 2:]
    assert (true0 >= 0).all() and (true0[:, 0] <= 640).all() and (true0[:, 1] <= 480).all()
    noise = scene.x0 - true0
    assert 0.9 < noise.std() < 1.1  # 1 px Gaussian noise per coordinate
    centre1 = np.linalg.svd(scene.P1)[2][-1]
    np.testing.assert_allclose(centre1[:3] / centre1[3], [0.2, 0.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(scene.x0_true, true0)
    assert scene.sigma == 1.0 and not scene.x0.flags.writeable
    head = common.head(scene, 10)
    assert head.x0.shape == head.x0_true.shape == (10, 2) and head.X.shape == (10, 3)
    assert np.shares_memory(head.x0, scene.x0)


def test_speedup_is_opencv_optimal_time_over_method_time() -> None:
    results = [
        bench.CaseResult("polynomial", 1000, (0.001, 0.002, 0.003), 1.0),
        bench.CaseResult(bench.OPENCV_OPTIMAL, 1000, (0.008, 0.008, 0.009), 1.0),
        bench.CaseResult("lindstrom", 1000, note="skipped: too slow"),
    ]
    rows = _table_rows(bench.format_tables(results, repeats=3))
    # Medians 2 ms and 8 ms: polynomial is 4x faster than OpenCV's optimal pipeline.
    assert rows["polynomial"][6] == "4.00×"
    assert rows["polynomial"][3] == "2"  # µs/point
    assert rows["polynomial"][4] == "500,000"  # points/s
    assert rows[bench.CASE_LABELS[bench.OPENCV_OPTIMAL]][6] == "1.00×"
    assert rows["lindstrom"][1] == "0" and "skipped" in rows["lindstrom"][2]


def test_case_predicted_too_slow_is_skipped_without_running() -> None:
    scene = common.make_scene(50, rng=np.random.default_rng(0))
    F = fundamental_from_projections(scene.P0, scene.P1)
    result = bench.run_case("polynomial", scene, F, repeats=5, max_seconds=1.0, predicted_s=100.0)
    assert not result.measured and result.note.startswith("skipped")
    ran = bench.run_case("polynomial", scene, F, repeats=2, max_seconds=1.0, predicted_s=0.5)
    assert len(ran.times_s) == 2 and ran.points_per_s > 0


def test_failing_case_is_reported_not_raised() -> None:
    scene = common.make_scene(20, rng=np.random.default_rng(0))
    bad = dataclasses.replace(scene, x1=scene.x1[:10])
    F = fundamental_from_projections(scene.P0, scene.P1)
    result = bench.run_case("polynomial", bad, F, repeats=1, max_seconds=1.0, predicted_s=None)
    assert not result.measured
    assert result.note.startswith("failed: ValueError")


@pytest.mark.parametrize(
    ("text", "expected"), [("1000", 1000), ("1e5", 100_000), ("10_000", 10_000)]
)
def test_size_argument_accepts_scientific_notation(text: str, expected: int) -> None:
    assert common.parse_count(text) == expected


@pytest.mark.parametrize("text", ["0", "-5", "1.5", "1e-3", "many"])
def test_size_argument_rejects_non_counts(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError, match=re.escape(repr(text))):
        common.parse_count(text)


@pytest.mark.parametrize("text", ["0", "-1", "inf", "nan", "fast"])
def test_positive_argument_rejects_what_is_not_a_finite_positive_number(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError, match=re.escape(repr(text))):
        common.parse_positive(text)


def test_bench_rejects_bad_options(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_cli.main(["core", "--repeats", "0"]) == 2
    assert "argument --repeats: expected an integer >= 1, got '0'" in capsys.readouterr().err
    assert bench_cli.main(["core", "--methods", "no_such_method"]) == 2
    assert bench_cli.main([]) == 2
    assert bench_cli.main(["no_such_suite"]) == 2


def test_bench_help_lists_every_suite(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_cli.main(["--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())  # the help wraps long lines
    for name, (module, summary) in bench_cli.SUITES.items():
        assert name in out and summary in out
        assert callable(importlib.import_module(module).main)


def test_every_suite_has_its_own_help(capsys: pytest.CaptureFixture[str]) -> None:
    for name in bench_cli.SUITES:
        assert bench_cli.main([name, "--help"]) == 0
        assert f"tri_node bench {name}" in capsys.readouterr().out


def test_bench_fallback_prints_a_row_per_scene_and_path(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_cli.main(["fallback", "--points", "200"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    assert len(rows) == 1 + 2 * 5  # the header, then two paths for each of five scenes
    assert all(row.count("%") == 5 for row in rows[1:])
    assert bench_cli.main(["fallback", "--points", "0"]) == 2


def test_bench_frame_reports_hot_and_cold_times(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_cli.main(["frame", "--sizes", "50", "300", "--frames", "3", "--calls", "9"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if re.match(r"\| [\d,]+ \|", line)]
    assert [row.split("|")[1].strip() for row in rows] == ["50", "300"]
    for row in rows:
        hot, cold, ratio, core = (float(cell) for cell in row.strip().strip("|").split("|")[1:])
        assert hot > 0 and cold > 0 and core > 0
        assert ratio == pytest.approx(cold / hot, abs=0.02)


def test_bench_frame_rejects_bad_options() -> None:
    assert bench_cli.main(["frame", "--sizes", "0"]) == 2
    assert bench_cli.main(["frame", "--evict-mb", "-1"]) == 2
    assert bench_cli.main(["frame", "--method", "best"]) == 2


def test_bench_frame_times_the_node_camera_info_callback(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from tri_node.bench import camera_info as bench_camera_info
    from tri_node.pipeline import assembly

    monkeypatch.setenv("ROS_DOMAIN_ID", str(np.random.default_rng().integers(1, 101)))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    checked: list[object] = []
    check = assembly.projection_from_camera_info

    def counting(info: object) -> object:
        checked.append(info)
        return check(info)  # type: ignore[arg-type]

    monkeypatch.setattr(assembly, "projection_from_camera_info", counting)
    monkeypatch.setattr(bench_camera_info, "ROUNDS", 1)
    timing = bench_camera_info.time_camera_info(40)
    # The repeated calibration is checked once; each new matrix once more.
    assert len(checked) == 1 + 40
    assert 0 < timing.repeated_us and 0 < timing.new_matrix_us and 0 < timing.rclpy_us
    out = bench_camera_info.format_camera_info(timing)
    rows = [line for line in out.splitlines() if re.match(r"\| [a-z]", line)][1:]  # no header
    assert len(rows) == 3 and all(float(row.split("|")[2]) > 0 for row in rows)


def test_bench_core_views_times_both_view_methods(capfd: pytest.CaptureFixture[str]) -> None:
    assert bench_cli.main(["core", "--views", "3", "--sizes", "500", "--repeats", "1"]) == 0
    out = capfd.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| ") and "---" not in line]
    names = " ".join(row.split("|")[1] for row in rows)
    assert "optimal" in names and "linear_eigen" in names and "numpy" in names


def test_bench_core_views_outliers_give_one_wrong_match_to_that_share_of_points() -> None:
    _, clean = bench.views_scene(4_000, 3, seed=5)
    _, noisy = bench.views_scene(4_000, 3, seed=5, outliers=0.25)
    moved = (np.abs(noisy - clean) > 0).any(axis=2)  # (V, N): a camera's pixel replaced
    assert moved.sum(axis=0).max() == 1  # one camera a point at most
    assert 0.2 < moved.any(axis=0).mean() < 0.3
    wrong = noisy.transpose(1, 0, 2)[moved.T]
    assert ((wrong >= 0) & (wrong <= (640.0, 480.0))).all()


def test_bench_core_views_missing_is_a_stream_of_frames_each_point_seen_twice() -> None:
    cameras, frames = bench.views_stream(3_000, 5, seed=7, missing=0.4)
    np.testing.assert_array_equal(cameras, bench.views_scene(1, 5, seed=7)[0])
    assert len(frames) == bench.STREAM_FRAMES
    for k, xs in enumerate(frames):
        seen = np.isfinite(xs).all(axis=2)
        assert (seen.sum(axis=0) >= 2).all()  # every point triangulable
        assert 0.35 < 1.0 - seen.mean() < 0.45
        full = bench.views_scene(3_000, 5, seed=7 + k)[1]
        np.testing.assert_array_equal(xs[seen], full[seen])  # frame k's scene, minus some
    assert not np.array_equal(frames[0], frames[1], equal_nan=True)


def test_bench_core_views_missing_runs_and_needs_views(capfd: pytest.CaptureFixture[str]) -> None:
    argv = ["core", "--views", "3", "--sizes", "300", "--repeats", "2", "--missing", "0.2"]
    assert bench_cli.main(argv) == 0
    out = capfd.readouterr().out
    assert "a stream of 8 frames with 20% of the observations missing" in out
    assert bench_cli.main(["core", "--missing", "0.2"]) == 2
    assert "--missing takes a share" in capfd.readouterr().err


@pytest.mark.parametrize("argv", [["--outliers", "0.1"], ["--views", "3", "--outliers", "1.5"]])
def test_bench_core_outliers_needs_views_and_a_share(
    argv: list[str], capfd: pytest.CaptureFixture[str]
) -> None:
    assert bench_cli.main(["core", *argv]) == 2
    assert "--outliers takes a share from 0 to 1" in capfd.readouterr().err
