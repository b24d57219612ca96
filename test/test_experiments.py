"""Tests of ``tri_node experiments``: the paper's protocol, its claims and its outputs.

The whole ``--quick`` run is executed once (module fixture) on the synthetic scenes and on a
small stand-in for the Middlebury matches bag written into ``tmp_path``: a rectified rig with
the Middlebury calibration. The tests then check that every output exists and parses, that the
claims which are exact properties of the methods (3 and 6) pass, and orderings that hold for
every noise draw. Timings are produced but never asserted.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from msg_adapters import create_cloud, create_matches
from tri_node import paper
from tri_node.data import scenes
from tri_node.paper import experiments
from tri_node.triangulation import METHODS, fundamental_from_projections, triangulate

# Middlebury 2014 Motorcycle, quarter size (skimage.data.stereo_motorcycle): calibration.
FOCAL = 994.978
CX0 = 311.193
CY = 254.877
CX1 = CX0 + 31.086
BASELINE = 0.193001

N_STANDIN = 80
#: Ids of the stand-in's ground-truth points written as inf (no ground truth).
UNKNOWN_IDS = (3, 17)
#: Id of a match that has no ground-truth record at all.
ORPHAN_ID = 40


def middlebury_cameras() -> tuple[np.ndarray, np.ndarray]:
    P0 = np.array([[FOCAL, 0.0, CX0, 0.0], [0.0, FOCAL, CY, 0.0], [0.0, 0.0, 1.0, 0.0]])
    P1 = np.array(
        [[FOCAL, 0.0, CX1, -FOCAL * BASELINE], [0.0, FOCAL, CY, 0.0], [0.0, 0.0, 1.0, 0.0]]
    )
    return P0, P1


def write_standin_bag(path: Path, *, topics: tuple[str, ...] | None = None) -> np.ndarray:
    """Write a tiny matches bag like the Middlebury one; return the true points (N, 3)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    rng = np.random.default_rng(7)
    P0, P1 = middlebury_cameras()
    u = rng.uniform(40.0, 700.0, N_STANDIN)
    v = rng.uniform(40.0, 460.0, N_STANDIN)
    z = rng.uniform(2.0, 4.0, N_STANDIN)
    X = np.column_stack(((u - CX0) * z / FOCAL, (v - CY) * z / FOCAL, z))
    x0 = scenes.project(P0, X) + 0.2 * rng.standard_normal((N_STANDIN, 2))
    x1 = scenes.project(P1, X) + 0.2 * rng.standard_normal((N_STANDIN, 2))
    ids = np.arange(N_STANDIN, dtype=np.uint32)

    def header() -> Any:
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="left"
        )

    def info(P: np.ndarray) -> Any:
        return T["sensor_msgs/msg/CameraInfo"](
            header=header(),
            height=500,
            width=741,
            distortion_model="plumb_bob",
            d=np.zeros(5),
            k=P[:, :3].ravel().copy(),
            r=np.eye(3).ravel(),
            p=P.ravel().copy(),
            binning_x=0,
            binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
            ),
        )

    cloud_cls, field_cls = T["sensor_msgs/msg/PointCloud2"], T["sensor_msgs/msg/PointField"]
    extra = np.zeros(N_STANDIN, dtype=[("id", np.uint32), ("score", np.float32)])
    extra["id"] = ids
    matches = create_matches(header(), x0, x1, extra, msg_class=cloud_cls, field_class=field_cls)
    keep = ids != ORPHAN_ID
    truth = np.zeros(int(keep.sum()), dtype=[(k, np.float64) for k in "xyz"] + [("id", np.uint32)])
    truth["x"], truth["y"], truth["z"] = X[keep].T
    truth["id"] = ids[keep]
    for i in UNKNOWN_IDS:
        truth["z"][truth["id"] == i] = np.inf
    gt = create_cloud(header(), truth, msg_class=cloud_cls, field_class=field_cls)
    messages = {
        "/left/camera_info": ("sensor_msgs/msg/CameraInfo", info(P0)),
        "/right/camera_info": ("sensor_msgs/msg/CameraInfo", info(P1)),
        "/matches": ("sensor_msgs/msg/PointCloud2", matches),
        "/ground_truth/points": ("sensor_msgs/msg/PointCloud2", gt),
    }
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        for k, (topic, (msgtype, msg)) in enumerate(messages.items()):
            if topics is not None and topic not in topics:
                continue
            conn = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conn, 1_000_000_000 + k, ts.serialize_cdr(msg, msgtype))
    return X


def tiny_settings(seed: int = 5) -> paper.Settings:
    return paper.Settings(
        sigmas_px=(0.0, 1.0, 3.0),
        trials=3,
        points=20,
        real_runs=2,
        timing_points=300,
        timing_repeats=1,
        seed=seed,
        quick=True,
    )


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, int]]:
    root = tmp_path_factory.mktemp("experiments")
    bag = root / "middlebury_motorcycle"
    write_standin_bag(bag)
    out = root / "out"
    status = experiments.main(
        ["--quick", "--out", str(out), "--real-bag", str(bag), "--no-progress"]
    )
    yield out, status


@pytest.fixture(scope="module")
def claims(quick_run: tuple[Path, int]) -> dict[str, dict[str, str]]:
    out, _ = quick_run
    return {row["number"]: row for row in read_csv(out / "claims.csv")}


@pytest.fixture(scope="module")
def synthetic(quick_run: tuple[Path, int]) -> dict[tuple[str, str, str], dict[float, dict]]:
    out, _ = quick_run
    table: dict[tuple[str, str, str], dict[float, dict]] = {}
    for row in read_csv(out / "synthetic.csv"):
        key = (row["scenario"], row["frame"], row["method"])
        table.setdefault(key, {})[float(row["sigma_px"])] = {
            k: float(v) for k, v in row.items() if k not in ("scenario", "frame", "method")
        }
    return table


def column(table: dict, scenario: str, frame: str, method: str, name: str) -> np.ndarray:
    rows = table[(scenario, frame, method)]
    return np.array([rows[s][name] for s in sorted(rows) if s > 0])


# --------------------------------------------------------------------------------------------
# Smoke: the --quick run and its outputs
# --------------------------------------------------------------------------------------------


def test_quick_run_succeeds(quick_run: tuple[Path, int]) -> None:
    _, status = quick_run
    assert status == 0


def test_every_graph_is_a_small_png(quick_run: tuple[Path, int]) -> None:
    out, _ = quick_run
    names = [f"graph{i}.png" for i in range(1, 10)]
    names += ["timing.png", "nonconvergence.png", "nonconvergence_frames.png"]
    for name in names:
        data = (out / name).read_bytes()
        assert data.startswith(b"\x89PNG\r\n\x1a\n"), name
        assert 10_000 < len(data) <= 150_000, (name, len(data))


def test_the_graph_table_is_what_is_drawn(quick_run: tuple[Path, int]) -> None:
    out, _ = quick_run
    files = [g.file for g in paper.GRAPHS]
    assert len(set(files)) == len(files)
    assert sorted(p.name for p in out.glob("*.png")) == sorted(files)


def test_synthetic_csv_covers_the_protocol(quick_run: tuple[Path, int]) -> None:
    out, _ = quick_run
    rows = read_csv(out / "synthetic.csv")
    settings = paper.Settings.reduced()
    assert len(rows) == len(paper.SCENARIOS) * len(paper.FRAMES) * len(METHODS) * len(
        settings.sigmas_px
    )
    keys = {(r["scenario"], r["frame"], r["method"], float(r["sigma_px"])) for r in rows}
    assert len(keys) == len(rows)
    assert {r["method"] for r in rows} == set(METHODS)
    for r in rows:
        for name in ("err2d_px", "err3d", "nonconverged_rate", "invalid_rate"):
            value = float(r[name])
            assert value >= 0 and not np.isnan(value), (r, name)


def test_convergence_csv_covers_the_study(quick_run: tuple[Path, int]) -> None:
    out, _ = quick_run
    rows = read_csv(out / "convergence.csv")
    settings = paper.Settings.reduced()
    keys = {(r["scenario"], r["frame"], r["method"], float(r["sigma_px"])) for r in rows}
    assert (
        len(keys)
        == len(rows)
        == len(paper.SCENARIOS)
        * len(paper.CONVERGENCE_FRAMES)
        * len(("iterative_eigen", "iterative_ls"))
        * len(settings.sigmas_px)
    )
    for r in rows:
        # A looser stopping tolerance follows the same iterates and stops no later, so it never
        # leaves more rows unconverged.
        assert float(r["nonconverged_rate_paper"]) <= float(r["nonconverged_rate"]), r


def test_convergence_strict_rows_are_the_graph_rows(
    quick_run: tuple[Path, int], synthetic: dict
) -> None:
    out, _ = quick_run
    for r in read_csv(out / "convergence.csv"):
        if r["frame"] in paper.FRAMES:
            graph = synthetic[(r["scenario"], r["frame"], r["method"])][float(r["sigma_px"])]
            assert float(r["nonconverged_rate"]) == graph["nonconverged_rate"]
            assert float(r["err3d"]) == graph["err3d"]


def test_progress_counts_every_call() -> None:
    class Counter(paper.Progress):
        calls = 0

        def step(self, label: str, n: int = 1) -> None:
            Counter.calls += n

    settings = tiny_settings()
    paper.run_synthetic(settings, scenarios=("c1_near",), progress=Counter(1, enabled=False))
    per_level = len(paper.FRAMES) * len(METHODS) + paper.convergence_steps(METHODS)
    assert Counter.calls == len(settings.sigmas_px) * per_level


def test_timing_csv_has_every_case(quick_run: tuple[Path, int]) -> None:
    out, _ = quick_run
    rows = read_csv(out / "timing.csv")
    assert [r["case"] for r in rows] == [*METHODS, *paper.OPENCV_CASES]
    rel = np.array([float(r["relative"]) for r in rows])
    assert rel.min() == 1.0  # normalised to the fastest
    assert np.all(np.array([float(r["points_per_s"]) for r in rows]) > 0)


def test_report_has_claims_graphs_and_discussion(quick_run: tuple[Path, int]) -> None:
    out, _ = quick_run
    text = (out / "EXPERIMENTS.md").read_text()
    for i in range(1, 10):
        assert f"](graph{i}.png)" in text
    assert text.count("| **PASS** |") + text.count("| **FAIL** |") + text.count(
        "| **SKIPPED** |"
    ) == len(read_csv(out / "claims.csv"))
    assert paper.DISCUSSION_BEGIN in text and paper.DISCUSSION_END in text
    assert "tri_node experiments --quick --out" in text


def test_real_data_ran_on_the_standin(
    quick_run: tuple[Path, int], claims: dict[str, dict[str, str]]
) -> None:
    out, _ = quick_run
    rows = read_csv(out / "real.csv")
    assert {r["method"] for r in rows} == set(METHODS)
    assert {r["frame"] for r in rows} == set(paper.REAL_FRAMES)
    assert claims["8"]["status"] in ("PASS", "FAIL")
    assert claims["8b"]["status"] in ("PASS", "FAIL")
    text = (out / "EXPERIMENTS.md").read_text()
    assert f"{N_STANDIN - len(UNKNOWN_IDS) - 1} matches with ground truth" in text


# --------------------------------------------------------------------------------------------
# The exact claims and robust orderings
# --------------------------------------------------------------------------------------------


def test_claim_3_polynomial_is_projective_invariant(claims: dict[str, dict[str, str]]) -> None:
    assert claims["3"]["status"] == "PASS", claims["3"]


def test_claim_6_iterative_ls_is_affine_invariant(claims: dict[str, dict[str, str]]) -> None:
    assert claims["6"]["status"] == "PASS", claims["6"]


def test_polynomial_has_the_smallest_2d_error_everywhere(synthetic: dict) -> None:
    # The Polynomial method reaches the global minimum of every point's reprojection error, so
    # its median (and the mean of medians) cannot be beaten by any method, in any frame.
    for scenario in paper.SCENARIOS:
        for frame in paper.FRAMES:
            best = column(synthetic, scenario, frame, "polynomial", "err2d_px")
            for method in METHODS:
                other = column(synthetic, scenario, frame, method, "err2d_px")
                assert np.all(best <= other * (1 + 1e-9)), (scenario, frame, method)


def test_lindstrom_matches_polynomial(synthetic: dict) -> None:
    for scenario in paper.SCENARIOS:
        for frame in paper.FRAMES:
            a = column(synthetic, scenario, frame, "polynomial", "err3d")
            b = column(synthetic, scenario, frame, "lindstrom", "err3d")
            np.testing.assert_allclose(b, a, rtol=1e-6)


def test_linear_methods_have_large_euclidean_2d_error_near_the_epipoles(synthetic: dict) -> None:
    poly = column(synthetic, "c1_near", "euclidean", "polynomial", "err2d_px")
    for method in ("linear_eigen", "linear_ls", "midpoint"):
        assert np.all(column(synthetic, "c1_near", "euclidean", method, "err2d_px") > 2 * poly)


def test_midpoint_is_far_off_in_the_projective_frame(synthetic: dict) -> None:
    poly = column(synthetic, "c1_near", "projective", "polynomial", "err3d")
    mid = column(synthetic, "c1_near", "projective", "midpoint", "err3d")
    assert mid[0] > 10 * poly[0]  # at 1 px


def test_closed_form_methods_always_converge(synthetic: dict) -> None:
    for key, rows in synthetic.items():
        if key[2] in ("polynomial", "poly_abs", "linear_eigen", "linear_ls", "midpoint"):
            assert all(r["nonconverged_rate"] == 0 for r in rows.values()), key


def test_errors_vanish_without_noise(synthetic: dict) -> None:
    for key, rows in synthetic.items():
        if key[:2] == ("c1_near", "euclidean"):
            assert rows[0.0]["err2d_px"] < 1e-6 and rows[0.0]["err3d"] < 1e-9, key


# --------------------------------------------------------------------------------------------
# Determinism and the skipped real-data path
# --------------------------------------------------------------------------------------------


def test_same_seed_same_numbers() -> None:
    a = paper.run_synthetic(tiny_settings(), scenarios=("c1_near",))
    b = paper.run_synthetic(tiny_settings(), scenarios=("c1_near",))
    c = paper.run_synthetic(tiny_settings(seed=6), scenarios=("c1_near",))
    assert a.rows == b.rows
    assert a.rows != c.rows


def test_missing_bag_is_skipped_and_discussion_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(experiments, "default_bags_dir", lambda: tmp_path / "no_bags_here")
    monkeypatch.setattr(
        paper.Settings, "reduced", classmethod(lambda cls, *, seed: tiny_settings())
    )
    report = tmp_path / "docs" / "EXPERIMENTS.md"
    report.parent.mkdir()
    report.write_text(f"old\n{paper.DISCUSSION_BEGIN}\nOur notes, kept.\n{paper.DISCUSSION_END}\n")
    out = tmp_path / "docs" / "experiments"
    args = ["--quick", "--out", str(out), "--report", str(report), "--no-progress"]
    assert experiments.main(args) == 0
    text = report.read_text()
    assert "Our notes, kept." in text and not text.startswith("old")
    assert "](experiments/graph1.png)" in text  # links relative to the report
    assert "skipped: bags/" in text and "not found" in text
    status = {r["number"]: r["status"] for r in read_csv(out / "claims.csv")}
    assert status["8"] == status["8b"] == "SKIPPED"
    assert not (out / "graph9.png").exists() and not (out / "real.csv").exists()


def test_unreadable_real_bag_is_an_error(tmp_path: Path) -> None:
    args = ["--quick", "--out", str(tmp_path), "--real-bag", str(tmp_path / "nope")]
    assert experiments.main([*args, "--no-progress"]) == 2


def test_usage_error_returns_2() -> None:
    assert experiments.main(["--quick"]) == 2  # --out is required


# --------------------------------------------------------------------------------------------
# Real-data pieces
# --------------------------------------------------------------------------------------------


def test_load_real_matches_joins_on_id(tmp_path: Path) -> None:
    X = write_standin_bag(tmp_path / "bag")
    data = paper.load_real_matches(tmp_path / "bag")
    expected = [i for i in range(N_STANDIN) if i not in (*UNKNOWN_IDS, ORPHAN_ID)]
    assert data.ids.tolist() == expected
    np.testing.assert_allclose(data.X, X[expected])
    np.testing.assert_allclose(data.P0, middlebury_cameras()[0])
    assert data.x0.shape == data.x1.shape == (len(expected), 2)


def test_find_real_bag_needs_the_topics(tmp_path: Path) -> None:
    assert paper.find_real_bag(tmp_path / "absent") is None
    write_standin_bag(tmp_path / "middlebury_images", topics=("/left/camera_info",))
    assert paper.find_real_bag(tmp_path) is None
    write_standin_bag(tmp_path / "middlebury_motorcycle")
    assert paper.find_real_bag(tmp_path) == tmp_path / "middlebury_motorcycle"


def test_bag_without_ground_truth_raises(tmp_path: Path) -> None:
    write_standin_bag(
        tmp_path / "bag", topics=("/left/camera_info", "/right/camera_info", "/matches")
    )
    with pytest.raises(paper.RealDataError, match="ground_truth/points"):
        paper.load_real_matches(tmp_path / "bag")


def test_run_real_recovers_the_frame_exactly(tmp_path: Path) -> None:
    write_standin_bag(tmp_path / "bag")
    data = paper.load_real_matches(tmp_path / "bag")
    res = paper.run_real(data, tiny_settings(), methods=("polynomial", "midpoint"))
    assert res.frame_residual < 1e-8  # metres
    assert res.fundamental_rel_diff < 1e-8
    assert 0.05 < res.correction_px < 0.5  # the stand-in's matches carry 0.2 px noise
    zero = [r.err3d_mean for r in res.rows if r.sigma_px == 0]
    assert len(zero) == 2 * len(paper.REAL_FRAMES) and max(zero) < 1e-8
    noisy = {(r.frame, r.method): r.err3d_mean for r in res.rows if r.sigma_px == 3.0}
    assert noisy[("projective", "midpoint")] > noisy[("projective", "polynomial")]
    # The optimal method is projective invariant: the same answers in both frames.
    assert noisy[("projective", "polynomial")] == pytest.approx(
        noisy[("euclidean", "polynomial")], rel=1e-9
    )


def test_eight_point_and_canonical_cameras_agree_with_the_rig() -> None:
    rng = np.random.default_rng(3)
    scene = scenes.random_pose(rng, n=30, sigma=0.0)
    F_true = fundamental_from_projections(scene.P0, scene.P1)
    F = paper.eight_point(scene.x0_true, scene.x1_true)
    sign = np.sign(np.sum(F * F_true))
    np.testing.assert_allclose(F, sign * F_true, atol=1e-8)
    Q0, Q1 = paper.canonical_cameras(F, rng.standard_normal(3))
    F_q = fundamental_from_projections(Q0, Q1)
    np.testing.assert_allclose(F_q, np.sign(np.sum(F_q * F)) * F, atol=1e-8)
    # The left block of Q1 is invertible, so Midpoint runs in this frame; on exact matches
    # every method meets the rays exactly.
    res = triangulate(Q0, Q1, scene.x0_true, scene.x1_true, method="midpoint")
    assert res.valid.all() and np.max(res.reprojection_error) < 1e-6


def test_fit_homography_3d_recovers_a_known_transform() -> None:
    rng = np.random.default_rng(4)
    H = scenes.random_projective_frame(rng)
    X = rng.uniform(-1.0, 1.0, (20, 3))
    Xh = np.column_stack((X, np.ones(20))) @ np.linalg.inv(H).T  # points in H's source frame
    H_fit = paper.fit_homography_3d(Xh, X)
    back = np.column_stack((X, np.ones(20))) @ np.linalg.inv(H).T @ H_fit.T
    np.testing.assert_allclose(back[:, :3] / back[:, 3:], X, atol=1e-9)


# --------------------------------------------------------------------------------------------
# The projective frames and the stopping tolerance
# --------------------------------------------------------------------------------------------


def standin_scene(n: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the stand-in rig with points 2-5 m away across the image: (P0, P1, X)."""
    rng = np.random.default_rng(8)
    P0, P1 = middlebury_cameras()
    u, v = rng.uniform(40.0, 700.0, n), rng.uniform(40.0, 460.0, n)
    z = rng.uniform(2.0, 5.0, n)
    return P0, P1, np.column_stack(((u - CX0) * z / FOCAL, (v - CY) * z / FOCAL, z))


def assert_plane_at_infinity_off_the_scene(
    frame: paper.RealFrame, P0: np.ndarray, P1: np.ndarray, X: np.ndarray
) -> None:
    c0, c1 = scenes.camera_centre(P0), scenes.camera_centre(P1)
    extent = max(float(np.linalg.norm(X - c0, axis=1).max()), float(np.linalg.norm(c1 - c0)))
    required = paper.PLANE_CLEARANCE * extent
    assert paper.PLANE_CLEARANCE >= 1.0
    assert frame.required == pytest.approx(required, rel=1e-12)
    # The plane the frame sends to infinity, twice: from the fitted map back to the Euclidean
    # frame (a frame point with last coordinate 0) and from the cameras alone.
    from_fit = np.linalg.inv(frame.H)[3]
    from_cameras = paper.frame_change(P0, P1, frame.Q0, frame.Q1)[3]
    for plane in (from_fit, from_cameras):
        targets = np.vstack((X, c0, c1))
        distance = np.abs(targets @ plane[:3] + plane[3]) / np.linalg.norm(plane[:3])
        assert distance.min() >= required * (1 - 1e-9), (distance.min(), required)
    assert frame.clearance.clearance >= required * (1 - 1e-9)
    # In the frame itself no point is near infinity: the noise-free points triangulated there
    # have a last coordinate of one sign, well away from 0.
    res = triangulate(frame.Q0, frame.Q1, scenes.project(P0, X), scenes.project(P1, X))
    w = res.points_h[:, 3] / np.linalg.norm(res.points_h[:, :3], axis=1)
    assert np.all(w * np.sign(w[0]) > 0)


@pytest.mark.parametrize("seed", [paper.settings.DEFAULT_SEED, 5, 11, 12345])
def test_real_frame_keeps_its_plane_at_infinity_off_the_scene(seed: int) -> None:
    P0, P1, X = standin_scene()
    x0, x1 = scenes.project(P0, X), scenes.project(P1, X)
    frame = paper.real_frame(P0, P1, X, x0, x1, paper.settings.generators(seed)["real"])
    assert_plane_at_infinity_off_the_scene(frame, P0, P1, X)
    assert frame.residual < 1e-8


def test_real_frame_of_the_middlebury_bag_keeps_its_plane_off_the_scene() -> None:
    bag = paper.find_real_bag(paper.real.default_bags_dir())
    if bag is None:
        pytest.skip("no Middlebury matches bag in bags/")
    data = paper.load_real_matches(bag)
    x0, x1 = scenes.project(data.P0, data.X), scenes.project(data.P1, data.X)
    rng = paper.settings.generators(paper.settings.DEFAULT_SEED)["real"]
    frame = paper.real_frame(data.P0, data.P1, data.X, x0, x1, rng)
    assert_plane_at_infinity_off_the_scene(frame, data.P0, data.P1, data.X)


def test_real_frame_is_fixed_by_the_seed() -> None:
    P0, P1, X = standin_scene()
    x0, x1 = scenes.project(P0, X), scenes.project(P1, X)

    def draw(seed: int) -> paper.RealFrame:
        return paper.real_frame(P0, P1, X, x0, x1, paper.settings.generators(seed)["real"])

    a, b, c = draw(3), draw(3), draw(4)
    np.testing.assert_array_equal(a.v, b.v)
    np.testing.assert_array_equal(a.Q1, b.Q1)
    np.testing.assert_array_equal(a.H, b.H)
    assert a.clearance == b.clearance
    assert not np.allclose(a.v, c.v)
    # run_real draws the same frame from the run's seed.
    data = paper.RealData(P0, P1, x0, x1, X, np.arange(len(X)), "stand-in")
    res = paper.run_real(data, tiny_settings(seed=3), methods=("polynomial",))
    assert res.frame is not None
    np.testing.assert_array_equal(res.frame.v, draw(3).v)


def test_real_frame_rejects_matches_of_other_cameras() -> None:
    P0, P1, X = standin_scene()
    other = P1.copy()
    other[1, 3] = 0.2 * FOCAL  # a vertical baseline as well: another F
    with pytest.raises(paper.RealDataError, match="do not fit the cameras"):
        paper.real_frame(
            P0, P1, X, scenes.project(P0, X), scenes.project(other, X), np.random.default_rng(0)
        )


def test_frame_change_recovers_a_known_transform() -> None:
    rng = np.random.default_rng(9)
    scene = scenes.random_pose(rng, n=10, sigma=0.0)
    H = scenes.random_projective_frame(rng)
    Q0, Q1 = scene.P0 @ np.linalg.inv(H), 3.7 * scene.P1 @ np.linalg.inv(H)
    np.testing.assert_allclose(paper.frame_change(scene.P0, scene.P1, Q0, Q1), H, atol=1e-9)
    with pytest.raises(ValueError, match="not related by a homography"):
        paper.frame_change(scene.P0, scene.P1, Q0, scenes.random_pose(rng, n=10).P1)


def test_canonical_v_sends_the_chosen_plane_to_infinity() -> None:
    rng = np.random.default_rng(10)
    scene = scenes.random_pose(rng, n=10, sigma=0.0)
    F = fundamental_from_projections(scene.P0, scene.P1)
    plane = np.append(rng.standard_normal(3), 5.0)
    v = paper.canonical_v(F, scene.P0, scene.P1, plane)
    H = paper.frame_change(scene.P0, scene.P1, *paper.canonical_cameras(F, v))
    got = H[3] / np.linalg.norm(H[3])
    want = plane / np.linalg.norm(plane)
    np.testing.assert_allclose(got * np.sign(got @ want), want, atol=1e-9)  # up to scale


def test_canonical_frame_of_a_scene_maps_back_exactly() -> None:
    rng = np.random.default_rng(2)
    scene = scenes.configuration_1(rng, n=10, sigma=0.0)
    (Q0, Q1), H = paper.canonical_frame(scene.P0, scene.P1, rng)
    np.testing.assert_array_equal(Q0, np.hstack((np.eye(3), np.zeros((3, 1)))))
    errors = paper.measure(
        scene.P0,
        scene.P1,
        H,
        scene.x0_true,
        scene.x1_true,
        scene.X,
        "polynomial",
        cameras=(Q0, Q1),
    )
    assert errors.err3d.max() < 1e-9 and errors.err2d.max() < 1e-6


def test_plane_clearance_measures_signed_distances() -> None:
    P0, P1 = middlebury_cameras()  # camera 0 at the origin, camera 1 at x = 0.193
    X = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 3.0]])
    c = paper.plane_clearance(np.array([0.0, 0.0, -2.0, 4.0]), P0, P1, X)  # the plane z = 2
    assert c.plane == pytest.approx((0.0, 0.0, -1.0, 2.0))
    assert (c.camera_0, c.camera_1) == pytest.approx((2.0, 2.0))
    assert (c.points_min, c.points_max, c.points_nearest) == pytest.approx((-1.0, 1.0, 1.0))
    assert c.clearance == pytest.approx(1.0) and c.splits_scene


def test_iterative_rtol_is_the_stopping_tolerance() -> None:
    rng = np.random.default_rng(1)
    scene = scenes.configuration_1(rng, n=400, distance=0.15, sigma=5.0)
    H = paper.frame_transforms(scene.P0, scene.P1, scene.X, rng)["projective"]
    Q0, Q1 = scene.P0 @ np.linalg.inv(H), scene.P1 @ np.linalg.inv(H)
    for method in ("iterative_eigen", "iterative_ls"):
        default = triangulate(Q0, Q1, scene.x0, scene.x1, method=method)
        strict = triangulate(Q0, Q1, scene.x0, scene.x1, method=method, iterative_rtol=1e-10)
        loose = triangulate(Q0, Q1, scene.x0, scene.x1, method=method, iterative_rtol=1e-3)
        np.testing.assert_array_equal(default.points_h, strict.points_h)
        np.testing.assert_array_equal(default.converged, strict.converged)
        assert np.all(loose.converged[strict.converged])  # stops no later
    assert not triangulate(Q0, Q1, scene.x0, scene.x1, method="iterative_eigen").converged.all()
    bad_values: tuple[Any, ...] = (0.0, -1e-3, float("nan"), float("inf"), True, "1e-3")
    for bad in bad_values:
        with pytest.raises(ValueError, match="iterative_rtol"):
            triangulate(Q0, Q1, scene.x0, scene.x1, method="iterative_ls", iterative_rtol=bad)


# --------------------------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------------------------


def test_frames_normalise_camera_0() -> None:
    rng = np.random.default_rng(2)
    scene = scenes.configuration_1(rng, n=10, sigma=0.0)
    hs = paper.frame_transforms(scene.P0, scene.P1, scene.X, rng)
    identity = np.hstack((np.eye(3), np.zeros((3, 1))))
    for name in ("affine", "projective"):
        P = scene.P0 @ np.linalg.inv(hs[name])
        np.testing.assert_allclose(P / P[0, 0], identity, atol=1e-12)
    np.testing.assert_array_equal(hs["affine"][3], [0, 0, 0, 1])
    assert np.any(hs["projective"][3, :3] != 0)
    # No point is sent near infinity: the last coordinate stays well away from 0.
    w = np.column_stack((scene.X, np.ones(10))) @ hs["projective"][3]
    assert np.all(w > 0.3)


def test_mean_of_medians() -> None:
    err = np.array([1.0, 2.0, 3.0, 10.0, 20.0, np.inf])
    assert paper.mean_of_medians(err, 2) == pytest.approx((2.0 + 20.0) / 2)
    mask = np.array([True, True, False, True, True, False])
    assert paper.mean_of_medians(err, 2, mask) == pytest.approx((1.5 + 15.0) / 2)


def test_rank_correlation() -> None:
    assert paper.rank_correlation([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert paper.rank_correlation([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert -1.0 < paper.rank_correlation([1, 2, 2, 3], [1, 3, 2, 4]) < 1.0


def test_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="sigmas_px"):
        replace(tiny_settings(), sigmas_px=(1.0, 0.0))
    with pytest.raises(ValueError, match="trials"):
        replace(tiny_settings(), trials=0)


def test_progress_bar_reaches_100_percent() -> None:
    stream = io.StringIO()
    bar = paper.Progress(3, stream=stream)
    for _ in range(3):
        bar.step("work")
    bar.close()
    assert "100.0%" in stream.getvalue() and stream.getvalue().endswith("\n")
    quiet = io.StringIO()
    paper.Progress(2, enabled=False, stream=quiet).step("x")
    assert quiet.getvalue() == ""
