"""Tests of tri_node.pipeline: configuration, frame assembly and per-frame processing (no DDS).

Camera infos are small stand-in dataclasses (the pipeline duck-types them, as it does rosbags
messages), plus one real ``sensor_msgs.msg.CameraInfo``; matches are ``msg_adapters.Matches``.
"""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from msg_adapters import Matches
from tri_node.demo import DEMO_K, camera_info_message, demo_scene
from tri_node.pipeline import (
    COVARIANCE_FIELDS,
    LEFT,
    MEDIAN_SAMPLE,
    OUTPUT_FIELDS,
    RIGHT,
    Frame,
    FrameAssembler,
    FrameError,
    IngestError,
    PipelineConfig,
    Problem,
    ingest_matches,
    ns_to_stamp,
    output_dtype,
    process_frame,
    projection_from_values,
    read_frame_matches,
    stamp_to_ns,
    undistort_pixels,
)
from tri_node.pipeline import process as process_module
from tri_node.pipeline.assembly import _Pending  # the queue's entry, for _AlwaysQueued
from tri_node.triangulation import Method, triangulate
from tri_node.triangulation.records import kernel_enabled, use_kernel, use_threads

SCENE = demo_scene(np.random.default_rng(3), n=40, sigma=0.5)
MS = 1_000_000  # one millisecond in nanoseconds
S0 = 1_000_000_000_000


@dataclass
class FakeHeader:
    frame_id: str = ""


@dataclass
class FakeInfo:
    """Quacks like sensor_msgs/CameraInfo for the fields the pipeline reads."""

    p: list[float]
    k: list[float] = field(default_factory=lambda: DEMO_K.ravel().tolist())
    d: list[float] = field(default_factory=list)
    r: list[float] = field(default_factory=lambda: np.eye(3).ravel().tolist())
    distortion_model: str = "plumb_bob"
    header: FakeHeader = field(default_factory=FakeHeader)


def info(P: NDArray[np.float64], frame_id: str = "cam", **kwargs: Any) -> FakeInfo:
    return FakeInfo(p=np.asarray(P).ravel().tolist(), header=FakeHeader(frame_id), **kwargs)


def matches(
    x0: NDArray[np.floating] = SCENE.x0,
    x1: NDArray[np.floating] = SCENE.x1,
    extra: NDArray[np.void] | None = None,
) -> Matches:
    n = np.asarray(x0).shape[0]
    empty = np.zeros(n, dtype=np.dtype({"names": [], "formats": [], "itemsize": 0}))
    return Matches(
        x0=np.asarray(x0, dtype=np.float64),
        x1=np.asarray(x1, dtype=np.float64),
        extra=empty if extra is None else extra,
    )


def frame(
    m: Matches | None = None, *, P0: Any = SCENE.P0, P1: Any = SCENE.P1, infos: Any = None
) -> Frame[Matches]:
    return Frame(
        stamp_ns=S0,
        P0=np.asarray(P0, dtype=np.float64),
        P1=np.asarray(P1, dtype=np.float64),
        frame_id="cam",
        matches=matches() if m is None else m,
        camera_infos=(info(P0), info(P1)) if infos is None else infos,
    )


def f32(a: NDArray[np.floating]) -> NDArray[np.float32]:
    return np.asarray(a, dtype=np.float32)


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


def test_default_config_is_valid_and_documented_defaults() -> None:
    config = PipelineConfig()
    assert config.method == "polynomial"
    assert config.camera_sync == "exact"
    assert config.fixed_projections == (None, None)
    assert config.slop_ns == round(config.sync_slop * 1e9)


def test_from_mapping_accepts_parameter_style_values() -> None:
    P = SCENE.P0.ravel().tolist()
    config = PipelineConfig.from_mapping(
        {"sync_slop": 1, "left_p": [int(v) if v.is_integer() else v for v in P], "right_p": None}
    )
    assert config.sync_slop == 1.0 and isinstance(config.sync_slop, float)
    assert config.left_p == tuple(P)
    assert config.right_p == ()
    left, right = config.fixed_projections
    assert right is None
    assert left is not None
    np.testing.assert_array_equal(left, SCENE.P0)
    assert not left.flags.writeable


@pytest.mark.parametrize(
    ("values", "needles"),
    [
        ({"method": "bogus"}, ["method", "polynomial", "'bogus'"]),
        ({"camera_sync": "sometimes"}, ["camera_sync", "exact", "'sometimes'"]),
        ({"sync_slop": -0.1}, ["sync_slop", ">= 0", "-0.1"]),
        ({"sync_slop": math.nan}, ["sync_slop", "nan"]),
        ({"queue_size": 0}, ["queue_size", ">= 1", "0"]),
        ({"queue_size": True}, ["queue_size", "True"]),
        ({"max_points": -1}, ["max_points", ">= 0"]),
        ({"min_parallax_deg": 181.0}, ["min_parallax_deg", "<= 180"]),
        ({"pixel_sigma": 0.0}, ["pixel_sigma", "> 0"]),
        ({"keep_invalid": 1}, ["keep_invalid", "true or false"]),
        ({"frame_id": 3}, ["frame_id", "string"]),
        ({"left_p": [1.0] * 5}, ["left_p", "12 numbers", "5"]),
        ({"right_p": "P"}, ["right_p", "12 numbers", "'P'"]),
        ({"right_p": [True] * 12}, ["right_p", "numbers only"]),
        ({"left_p": [math.inf] + [1.0] * 11}, ["left_p", "finite"]),
        ({"left_p": [1.0] * 12}, ["left_p", "rank-3"]),
        (
            {"undistort": True, "right_p": SCENE.P1.ravel().tolist()},
            ["undistort", "left_p and right_p", "undistort:=false"],
        ),
        ({"colour": "red"}, ["unknown", "colour"]),
    ],
)
def test_invalid_options_name_the_expected_and_actual_value(
    values: dict[str, Any], needles: list[str]
) -> None:
    with pytest.raises(ValueError) as excinfo:
        PipelineConfig.from_mapping(values)
    for needle in needles:
        assert needle in str(excinfo.value)


def test_projection_from_values() -> None:
    assert projection_from_values([]) is None
    P = projection_from_values(SCENE.P1.ravel().tolist())
    assert P is not None
    np.testing.assert_array_equal(P, SCENE.P1)


def test_stamps_round_trip_through_sec_nanosec() -> None:
    @dataclass
    class Time:
        sec: int
        nanosec: int

    for ns in (0, 1, 999_999_999, 1_000_000_000, 1_700_000_000_123_456_789, -1, -1_500_000_000):
        sec, nanosec = ns_to_stamp(ns)
        assert 0 <= nanosec < 1_000_000_000
        assert stamp_to_ns(Time(sec, nanosec)) == ns


# --------------------------------------------------------------------------------------------
# Frame assembly
# --------------------------------------------------------------------------------------------


def assembler(**options: Any) -> FrameAssembler[str]:
    return FrameAssembler(PipelineConfig(**options))


def test_exact_sync_pairs_by_stamp_whatever_the_arrival_order() -> None:
    asm = assembler()
    left, right = info(SCENE.P0, "left"), info(SCENE.P1, "right")
    assert asm.add_camera_info(LEFT, S0, left).frames == ()
    assert asm.add_camera_info(RIGHT, S0, right).frames == ()
    done = asm.add_matches(S0, "m0")
    assert len(done.frames) == 1 and done.waiting == 0
    out = done.frames[0]
    assert (out.stamp_ns, out.matches, out.frame_id) == (S0, "m0", "left")
    assert out.camera_infos == (left, right)
    np.testing.assert_array_equal(out.P0, SCENE.P0)
    np.testing.assert_array_equal(out.P1, SCENE.P1)

    # Matches first: the frame completes with the second camera_info.
    later = S0 + 100 * MS
    assert asm.add_matches(later, "m1").waiting == 1
    assert asm.add_camera_info(RIGHT, later, right).frames == ()
    done = asm.add_camera_info(LEFT, later, left)
    assert [f.matches for f in done.frames] == ["m1"]
    assert done.reports == () and asm.waiting == 0


class _AlwaysQueued(FrameAssembler[str]):
    """The assembler without its shortcut: every matches message is queued, then resolved."""

    def add_matches(self, stamp_ns: int, matches: str, *, frame_id: str = "") -> Any:
        reports = []
        if len(self._pending) >= self._config.queue_size:
            reports.append(self._unmatched_report(self._pending.popleft(), overflow=True))
        self._pending.append(_Pending(int(stamp_ns), matches, frame_id))
        return self._resolve(reports)


def _outcome(assembly: Any) -> tuple[Any, ...]:
    frames = tuple(
        (f.stamp_ns, f.matches, f.frame_id, f.P0.tobytes(), f.P1.tobytes(), f.camera_infos)
        for f in assembly.frames
    )
    reports = tuple((r.problem, r.stamp_ns, r.message) for r in assembly.reports)
    return frames, reports, assembly.waiting


@pytest.mark.parametrize("seed", range(30))
def test_a_lone_matches_settles_as_if_it_had_been_queued(seed: int) -> None:
    # add_matches settles a message at once when nothing waits; the queue would give the same.
    rng = np.random.default_rng(seed)
    options: dict[str, Any] = {
        "camera_sync": str(rng.choice(["exact", "approximate", "latest"])),
        "sync_slop": 0.002,
        "queue_size": int(rng.integers(1, 4)),
    }
    if rng.random() < 0.3:
        options["left_p"] = tuple(SCENE.P0.ravel())
    if rng.random() < 0.3:
        options["right_p"] = tuple(SCENE.P1.ravel())
    config = PipelineConfig(**options)
    fast: FrameAssembler[str] = FrameAssembler(config)
    queued = _AlwaysQueued(config)
    infos = [info(SCENE.P0, "left"), info(SCENE.P1, "right")]
    for k in range(60):
        stamp = S0 + int(rng.integers(0, 8)) * MS
        kind = rng.integers(0, 3)
        if kind == 2:
            results = [a.add_matches(stamp, f"m{k}", frame_id="own") for a in (fast, queued)]
        else:
            camera = LEFT if kind == 0 else RIGHT
            message = infos[camera] if rng.random() < 0.9 else info(np.zeros((3, 4)))
            results = [a.add_camera_info(camera, stamp, message) for a in (fast, queued)]
        assert _outcome(results[0]) == _outcome(results[1])
        assert fast.waiting == queued.waiting


def test_exact_sync_does_not_pair_different_stamps() -> None:
    asm = assembler()
    asm.add_camera_info(LEFT, S0 + 1, info(SCENE.P0))
    asm.add_camera_info(RIGHT, S0 + 1, info(SCENE.P1))
    done = asm.add_matches(S0, "m")
    assert done.frames == () and done.reports == () and done.waiting == 1


def test_approximate_sync_takes_the_nearest_stamp_within_the_slop() -> None:
    asm = assembler(camera_sync="approximate", sync_slop=0.005)
    # The same camera at different scales, so the chosen message can be told apart.
    for offset in (-4 * MS, 1 * MS, 3 * MS):
        asm.add_camera_info(LEFT, S0 + offset, info(SCENE.P0 * (1 + offset / MS)))
    asm.add_camera_info(RIGHT, S0 - 2 * MS, info(SCENE.P1))
    done = asm.add_matches(S0, "m")
    assert len(done.frames) == 1
    np.testing.assert_allclose(done.frames[0].P0, SCENE.P0 * 2.0)

    # 6 ms away is outside a 5 ms slop: the matches wait.
    asm.add_camera_info(LEFT, S0 + 100 * MS, info(SCENE.P0))
    asm.add_camera_info(RIGHT, S0 + 106 * MS, info(SCENE.P1))
    assert asm.add_matches(S0 + 100 * MS, "far").waiting == 1


def test_latest_sync_uses_the_most_recent_camera_whatever_its_stamp() -> None:
    asm = assembler(camera_sync="latest")
    assert asm.add_matches(S0, "early").waiting == 1  # waits for the first camera_infos
    asm.add_camera_info(LEFT, S0 - 10_000 * MS, info(SCENE.P0))
    done = asm.add_camera_info(RIGHT, S0 + 10_000 * MS, info(SCENE.P1))
    assert [f.matches for f in done.frames] == ["early"]
    asm.add_camera_info(LEFT, S0 + 5 * MS, info(SCENE.P0 * 3.0))
    done = asm.add_matches(S0 + 50_000 * MS, "late")
    np.testing.assert_allclose(done.frames[0].P0, SCENE.P0 * 3.0)

    # A rejected camera_info does not replace the last good one on a static rig.
    bad = asm.add_camera_info(LEFT, S0 + 6 * MS, info(np.zeros((3, 4))))
    assert [r.problem for r in bad.reports] == [Problem.INVALID_CAMERA_INFO]
    assert "last good one stays in use" in bad.reports[0].message
    done = asm.add_matches(S0 + 7 * MS, "after bad")
    np.testing.assert_allclose(done.frames[0].P0, SCENE.P0 * 3.0)


def test_camera_queues_are_bounded_and_a_passed_stamp_is_dropped_with_the_fix() -> None:
    asm = assembler(queue_size=3)
    for k in range(5):
        asm.add_camera_info(LEFT, S0 + k * MS, info(SCENE.P0))
        asm.add_camera_info(RIGHT, S0 + k * MS, info(SCENE.P1))
    done = asm.add_matches(S0, "too old")  # its camera_infos were evicted
    assert done.frames == () and done.waiting == 0
    (report,) = done.reports
    assert report.problem is Problem.NO_MATCHING_STAMP
    assert report.stamp_ns == S0
    message = report.message
    assert f"{S0 + 2 * MS}..{S0 + 4 * MS}" in message  # the stamps the queue holds
    assert "queue_size" in message and "camera_sync:=latest" in message
    assert len(asm.add_matches(S0 + 2 * MS, "kept").frames) == 1


def test_pending_matches_are_bounded_and_overflow_is_reported() -> None:
    asm = assembler(queue_size=2)
    assert asm.add_matches(S0, "a").reports == ()
    assert asm.add_matches(S0 + MS, "b").reports == ()
    done = asm.add_matches(S0 + 2 * MS, "c")
    (report,) = done.dropped
    assert done.notes == ()
    assert (report.problem, report.stamp_ns) == (Problem.NO_MATCHING_STAMP, S0)
    assert "queue full" in report.message
    assert "nothing received on left/camera_info" in report.message
    assert done.waiting == 2


def test_latest_sync_reports_missing_camera_info_topics() -> None:
    asm = assembler(camera_sync="latest", queue_size=1)
    asm.add_camera_info(RIGHT, S0, info(SCENE.P1))
    asm.add_matches(S0, "a")
    (report,) = asm.add_matches(S0 + MS, "b").reports
    assert report.problem is Problem.NO_CAMERA_INFO
    assert "left/camera_info" in report.message and "right/camera_info" not in report.message
    assert "left_p" in report.message


def test_matches_paired_with_a_rejected_camera_info_are_dropped_at_once() -> None:
    asm = assembler()
    rank2 = SCENE.P0.copy()
    rank2[2] = rank2[0] + rank2[1]
    arrival = asm.add_camera_info(LEFT, S0, info(rank2))
    (report,) = arrival.notes  # about the camera_info: no matches dropped
    assert arrival.dropped == () and arrival.reports == (report,)
    assert report.problem is Problem.INVALID_CAMERA_INFO and "rank" in report.message
    asm.add_camera_info(RIGHT, S0, info(SCENE.P1))
    done = asm.add_matches(S0, "m")
    assert done.frames == () and done.waiting == 0 and done.notes == ()
    assert [r.problem for r in done.dropped] == [Problem.INVALID_CAMERA_INFO]
    assert "left/camera_info" in done.dropped[0].message


def test_a_rejected_camera_info_notes_itself_first_then_drops_the_matches_waiting_for_it() -> None:
    asm = assembler()
    asm.add_camera_info(RIGHT, S0, info(SCENE.P1))
    waiting = asm.add_matches(S0, "m")
    assert waiting.waiting == 1 and waiting.queued == S0
    done = asm.add_camera_info(LEFT, S0, info(np.zeros((3, 4))))
    (note,) = done.notes
    (drop,) = done.dropped
    assert "ignored left/camera_info" in note.message
    assert drop.stamp_ns == S0 and "dropped matches" in drop.message
    assert done.reports == (note, drop) and done.waiting == 0 and done.queued is None


def test_queued_names_the_added_matches_only_while_it_waits() -> None:
    asm = assembler(queue_size=2)
    assert asm.add_matches(S0, "a").queued == S0
    assert asm.add_matches(S0 + MS, "b").queued == S0 + MS  # behind another one
    asm.add_camera_info(LEFT, S0 + 2 * MS, info(SCENE.P0))
    asm.add_camera_info(RIGHT, S0 + 2 * MS, info(SCENE.P1))
    done = asm.add_matches(S0 + 2 * MS, "c")  # completes at once, and drops "a" (queue full)
    assert [f.matches for f in done.frames] == ["c"] and done.queued is None
    assert [r.stamp_ns for r in done.dropped] == [S0]
    assert asm.add_camera_info(LEFT, S0 + 3 * MS, info(SCENE.P0)).queued is None


def test_cameras_given_as_parameters_need_no_camera_info() -> None:
    asm = assembler(left_p=tuple(SCENE.P0.ravel()), right_p=tuple(SCENE.P1.ravel()), frame_id="")
    assert asm.add_camera_info(LEFT, S0, info(np.zeros((3, 4)))).reports == ()  # ignored
    done = asm.add_matches(S0, "m", frame_id="from_matches")
    (out,) = done.frames
    assert out.camera_infos == (None, None)
    assert out.frame_id == "from_matches"
    np.testing.assert_array_equal(out.P1, SCENE.P1)


def test_frame_id_option_overrides_the_camera_frame() -> None:
    asm = assembler(frame_id="map", camera_sync="latest")
    asm.add_camera_info(LEFT, S0, info(SCENE.P0, "left"))
    asm.add_camera_info(RIGHT, S0, info(SCENE.P1, "right"))
    assert asm.add_matches(S0, "m", frame_id="x").frames[0].frame_id == "map"


def test_reconfigure_keeps_queued_messages_and_trims_the_queues() -> None:
    asm = assembler(queue_size=4)
    asm.add_camera_info(LEFT, S0, info(SCENE.P0))
    asm.add_camera_info(RIGHT, S0, info(SCENE.P1))
    for k in range(1, 4):
        asm.add_matches(S0 + k * MS, f"m{k}")  # no camera_info with these stamps
    shrunk = asm.reconfigure(PipelineConfig(queue_size=2))
    assert [r.stamp_ns for r in shrunk.dropped] == [S0 + MS] and shrunk.notes == ()
    released = asm.reconfigure(PipelineConfig(camera_sync="latest"))
    assert [f.matches for f in released.frames] == ["m2", "m3"]
    assert asm.waiting == 0


def test_add_camera_info_rejects_an_unknown_camera() -> None:
    with pytest.raises(ValueError, match="LEFT"):
        assembler().add_camera_info(2, S0, info(SCENE.P0))  # type: ignore[arg-type]


def test_real_camera_info_messages_are_accepted() -> None:
    asm = assembler()
    asm.add_camera_info(LEFT, S0, camera_info_message(SCENE.P0, stamp_ns=S0, frame_id="l"))
    asm.add_camera_info(RIGHT, S0, camera_info_message(SCENE.P1, stamp_ns=S0, frame_id="r"))
    (out,) = asm.add_matches(S0, "m").frames
    assert out.frame_id == "l"
    np.testing.assert_array_equal(out.P0, SCENE.P0)


# --------------------------------------------------------------------------------------------
# Per-frame processing
# --------------------------------------------------------------------------------------------


def test_median_of_a_large_frame_is_taken_over_an_even_sample() -> None:
    big = demo_scene(np.random.default_rng(8), n=3 * MEDIAN_SAMPLE + 7, sigma=0.5)
    out = process_frame(frame(matches(big.x0, big.x1), P0=big.P0, P1=big.P1), PipelineConfig())
    expected = triangulate(big.P0, big.P1, big.x0, big.x1).reprojection_error
    assert out.valid.all()
    step = -(-expected.size // MEDIAN_SAMPLE)
    sample = expected[::step]
    assert sample.size <= MEDIAN_SAMPLE
    assert out.stats.median_reprojection_error == float(np.median(sample))
    # and it is a fair stand-in for the median of all points
    assert out.stats.median_reprojection_error == pytest.approx(np.median(expected), rel=0.1)


@pytest.mark.parametrize("size", [1, 2, 3, 4, 40])
def test_median_of_a_small_frame_is_exact(size: int) -> None:
    out = process_frame(frame(matches(SCENE.x0[:size], SCENE.x1[:size])), PipelineConfig())
    expected = triangulate(SCENE.P0, SCENE.P1, SCENE.x0[:size], SCENE.x1[:size])
    assert out.stats.median_reprojection_error == float(np.median(expected.reprojection_error))


def test_counts_are_right_with_and_without_non_finite_input() -> None:
    x0 = SCENE.x0.copy()
    clean = process_frame(frame(matches(x0, SCENE.x1)), PipelineConfig())
    assert (clean.stats.n_nonfinite, clean.stats.n_behind) == (0, 0)
    x0[3] = np.nan
    x0[5, 1] = np.inf
    x0[7] = -1e300  # finite but absurd: counted as behind / degenerate, not as non-finite
    dirty = process_frame(frame(matches(x0, SCENE.x1)), PipelineConfig())
    assert dirty.stats.n_nonfinite == 2
    assert dirty.stats.n_behind == 1
    assert dirty.stats.n_valid == SCENE.x0.shape[0] - 3
    assert not dirty.is_dense


def test_output_equals_the_core_on_the_same_inputs() -> None:
    out = process_frame(frame(), PipelineConfig())
    expected = triangulate(SCENE.P0, SCENE.P1, SCENE.x0, SCENE.x1)
    assert out.points.shape == (SCENE.x0.shape[0],)
    for k, name in enumerate("xyz"):
        np.testing.assert_array_equal(out.points[name], f32(expected.points[:, k]))
    np.testing.assert_array_equal(
        out.points["reprojection_error"], f32(expected.reprojection_error)
    )
    assert out.valid.all() and out.is_dense
    assert out.stats.n_valid == out.stats.n_published == SCENE.x0.shape[0]
    assert out.stats.median_reprojection_error == pytest.approx(
        float(np.median(expected.reprojection_error))
    )
    assert out.reports == ()
    # Sanity: the points are where the scene put them.
    xyz = np.stack([out.points[n] for n in "xyz"], axis=1)
    assert np.median(np.linalg.norm(xyz - SCENE.X, axis=1)) < 0.2


@pytest.mark.parametrize("method", ["midpoint", "linear_eigen", "lindstrom"])
def test_method_option_reaches_the_core(method: Method) -> None:
    out = process_frame(frame(), PipelineConfig(method=method))
    expected = triangulate(SCENE.P0, SCENE.P1, SCENE.x0, SCENE.x1, method=method)
    np.testing.assert_array_equal(out.points["z"], f32(expected.points[:, 2]))


def test_output_layout_starts_with_xyz_and_error_then_covariance_then_carried_fields() -> None:
    extra_dtype = np.dtype([("id", "<u4"), ("score", ">f8"), ("desc", "u1", (4,))])
    dtype, dropped = output_dtype(extra_dtype, covariance=True)
    assert dtype.fields is not None
    assert dtype.names == (*OUTPUT_FIELDS, *COVARIANCE_FIELDS, "id", "score", "desc")
    assert [dtype.fields[n][1] for n in ("x", "y", "z", "reprojection_error")] == [0, 4, 8, 12]
    assert all(dtype.fields[n][0] == np.float32 for n in OUTPUT_FIELDS + COVARIANCE_FIELDS)
    assert dtype.fields["score"][0] == np.dtype("=f8")  # native byte order
    assert dtype.itemsize == 4 * 10 + 4 + 8 + 4  # packed
    assert dropped == ()


def test_carried_fields_follow_their_points_and_collisions_are_reported() -> None:
    n = SCENE.x0.shape[0]
    x0 = SCENE.x0.copy()
    x0[[2, 5]] = np.nan
    extra = np.zeros(n, dtype=[("id", "<u4"), ("x", "<f4"), ("desc", "u1", (3,))])
    extra["id"] = np.arange(n) + 100
    extra["desc"] = (np.arange(3 * n) % 251).reshape(n, 3)
    for keep in (True, False):
        out = process_frame(frame(matches(x0, SCENE.x1, extra)), PipelineConfig(keep_invalid=keep))
        kept = np.arange(n) if keep else np.setdiff1d(np.arange(n), [2, 5])
        np.testing.assert_array_equal(out.points["id"], extra["id"][kept])
        np.testing.assert_array_equal(out.points["desc"], extra["desc"][kept])
        problems = {r.problem for r in out.reports}
        assert Problem.FIELD_COLLISION in problems
        collision = next(r for r in out.reports if r.problem is Problem.FIELD_COLLISION)
        assert "['x']" in collision.message
        # The triangulated x wins over the carried one.
        expected = triangulate(SCENE.P0, SCENE.P1, x0, SCENE.x1)
        np.testing.assert_array_equal(out.points["x"], f32(expected.points[kept, 0]))


def test_nonfinite_matches_are_flagged_or_dropped() -> None:
    x1 = SCENE.x1.copy()
    x1[0, 0] = np.inf
    x1[3, 1] = np.nan
    kept = process_frame(frame(matches(SCENE.x0, x1)), PipelineConfig(keep_invalid=True))
    assert kept.points.shape == (SCENE.x0.shape[0],)
    assert np.isnan(kept.points["x"][[0, 3]]).all()
    assert not kept.valid[[0, 3]].any() and kept.valid.sum() == SCENE.x0.shape[0] - 2
    assert not kept.is_dense
    (report,) = kept.reports
    assert report.problem is Problem.NONFINITE_MATCHES
    assert "2 of 40" in report.message and "published as NaN" in report.message
    dropped = process_frame(frame(matches(SCENE.x0, x1)), PipelineConfig(keep_invalid=False))
    assert dropped.points.shape == (SCENE.x0.shape[0] - 2,)
    assert dropped.is_dense and dropped.valid.all()
    assert dropped.stats.n_nonfinite == 2
    assert "dropped" in dropped.reports[0].message


def test_empty_frame() -> None:
    out = process_frame(frame(matches(np.zeros((0, 2)), np.zeros((0, 2)))), PipelineConfig())
    assert out.points.shape == (0,) and out.is_dense and out.reports == ()
    assert out.stats.n_matches == 0 and math.isnan(out.stats.median_reprojection_error)


def test_max_reprojection_error_invalidates_points_and_keeps_their_error() -> None:
    expected = triangulate(SCENE.P0, SCENE.P1, SCENE.x0, SCENE.x1)
    limit = float(np.median(expected.reprojection_error))
    out = process_frame(frame(), PipelineConfig(max_reprojection_error=limit))
    above = expected.reprojection_error > limit
    assert above.any() and not above.all()
    np.testing.assert_array_equal(out.valid, ~above)
    assert np.isnan(out.points["z"][above]).all() and np.isfinite(out.points["z"][~above]).all()
    np.testing.assert_array_equal(
        out.points["reprojection_error"], f32(expected.reprojection_error)
    )
    assert out.stats.n_high_error == int(above.sum())


def test_min_parallax_invalidates_narrow_rays() -> None:
    expected = triangulate(SCENE.P0, SCENE.P1, SCENE.x0, SCENE.x1)
    limit = float(np.median(expected.parallax_deg))
    out = process_frame(frame(), PipelineConfig(min_parallax_deg=limit, keep_invalid=False))
    wide = expected.parallax_deg >= limit
    assert out.points.shape == (int(wide.sum()),)
    np.testing.assert_array_equal(out.points["z"], f32(expected.points[wide, 2]))
    assert out.stats.n_low_parallax == int((~wide).sum())


def test_points_behind_a_camera_are_invalid() -> None:
    # Swapping the cameras puts every point behind them: the classic wiring mistake.
    out = process_frame(frame(P0=SCENE.P1, P1=SCENE.P0), PipelineConfig())
    assert not out.valid.any() and out.stats.n_behind == SCENE.x0.shape[0]
    assert [r.problem for r in out.reports] == [Problem.NO_VALID_POINTS]
    assert "swapped" in out.reports[0].message


def test_max_points_drops_big_frames() -> None:
    n = SCENE.x0.shape[0]
    with pytest.raises(FrameError) as excinfo:
        process_frame(frame(), PipelineConfig(max_points=n - 1))
    assert excinfo.value.problem is Problem.TOO_MANY_POINTS
    assert f"{n} matches > max_points={n - 1}" in str(excinfo.value)
    assert process_frame(frame(), PipelineConfig(max_points=n)).stats.n_published == n
    assert process_frame(frame(), PipelineConfig(max_points=0)).stats.n_published == n


def test_covariance_fields_are_the_core_covariance() -> None:
    out = process_frame(frame(), PipelineConfig(publish_covariance=True, pixel_sigma=0.7))
    expected = triangulate(SCENE.P0, SCENE.P1, SCENE.x0, SCENE.x1, sigma_px=0.7)
    assert expected.covariance is not None
    index = {"xx": (0, 0), "xy": (0, 1), "xz": (0, 2), "yy": (1, 1), "yz": (1, 2), "zz": (2, 2)}
    for suffix, (i, j) in index.items():
        np.testing.assert_array_equal(
            out.points[f"cov_{suffix}"], f32(expected.covariance[:, i, j])
        )
    assert (out.points["cov_zz"] > 0).all()
    assert "cov_xx" not in (process_frame(frame(), PipelineConfig()).points.dtype.names or ())


def test_degenerate_cameras_are_a_frame_error() -> None:
    with pytest.raises(FrameError) as excinfo:
        process_frame(frame(P0=np.zeros((3, 4))), PipelineConfig())
    assert excinfo.value.problem is Problem.TRIANGULATION_FAILED
    assert excinfo.value.report.stamp_ns == S0


def distorted_scene() -> tuple[Any, Any, NDArray[np.float64], NDArray[np.float64]]:
    """Camera infos with plumb_bob distortion and the raw pixels of SCENE's points."""
    D = np.array([-0.28, 0.09, 0.001, -0.0015, -0.01])
    raw = []
    for P in (SCENE.P0, SCENE.P1):
        # World-to-camera for a rectified pair with identity R: X_cam = X - centre.
        centre = -np.linalg.solve(P[:, :3], P[:, 3])
        pixels, _ = cv2.projectPoints(SCENE.X - centre, np.zeros(3), np.zeros(3), DEMO_K, D)
        raw.append(np.asarray(pixels, dtype=np.float64).reshape(-1, 2))
    infos = tuple(info(P, d=D.tolist()) for P in (SCENE.P0, SCENE.P1))
    return infos[0], infos[1], raw[0], raw[1]


def test_undistort_matches_cv2_and_recovers_the_scene() -> None:
    left, right, raw0, raw1 = distorted_scene()
    out = process_frame(
        frame(matches(raw0, raw1), infos=(left, right)), PipelineConfig(undistort=True)
    )
    K, D = DEMO_K, np.asarray(left.d)
    x0 = cv2.undistortPoints(raw0.reshape(-1, 1, 2), K, D, R=np.eye(3), P=SCENE.P0).reshape(-1, 2)
    x1 = cv2.undistortPoints(raw1.reshape(-1, 1, 2), K, D, R=np.eye(3), P=SCENE.P1).reshape(-1, 2)
    expected = triangulate(SCENE.P0, SCENE.P1, x0, x1)
    for k, name in enumerate("xyz"):
        np.testing.assert_array_equal(out.points[name], f32(expected.points[:, k]))
    xyz = np.stack([out.points[n] for n in "xyz"], axis=1)
    assert np.max(np.linalg.norm(xyz - SCENE.X, axis=1)) < 0.05  # noise-free raw pixels
    raw_result = process_frame(frame(matches(raw0, raw1), infos=(left, right)), PipelineConfig())
    raw_xyz = np.stack([raw_result.points[n] for n in "xyz"], axis=1)
    assert np.nanmedian(np.linalg.norm(raw_xyz - SCENE.X, axis=1)) > 0.05  # it mattered


def test_undistort_equidistant_uses_the_fisheye_model() -> None:
    D = np.array([0.05, -0.01, 0.002, 0.0])
    left = info(SCENE.P0, d=D.tolist(), distortion_model="equidistant")
    x = SCENE.x0[:5]
    expected = cv2.fisheye.undistortPoints(x.reshape(-1, 1, 2), DEMO_K, D, R=np.eye(3), P=SCENE.P0)
    np.testing.assert_array_equal(undistort_pixels(x, left), expected.reshape(-1, 2))


def test_undistort_treats_an_unset_rotation_as_identity() -> None:
    D = [0.1, 0.0, 0.0, 0.0, 0.0]
    unset = info(SCENE.P0, d=D, r=[0.0] * 9)
    identity = info(SCENE.P0, d=D)
    np.testing.assert_array_equal(
        undistort_pixels(SCENE.x0, unset), undistort_pixels(SCENE.x0, identity)
    )


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        (
            {"distortion_model": "mystery", "d": [0.1] * 5},
            "unsupported distortion_model 'mystery'",
        ),
        ({"d": [0.1, 0.2, 0.3]}, "got 3"),
        ({"distortion_model": "equidistant", "d": [0.1] * 5}, "4 coefficients"),
        ({"k": [0.0] * 9}, "not a calibration matrix"),
        ({"k": [math.nan] * 9}, "non-finite"),
        ({"k": [1.0] * 4}, "malformed"),
    ],
)
def test_undistort_failures_name_the_problem(overrides: dict[str, Any], needle: str) -> None:
    bad = info(SCENE.P0, **overrides)
    with pytest.raises(FrameError) as excinfo:
        process_frame(frame(infos=(bad, info(SCENE.P1))), PipelineConfig(undistort=True))
    assert excinfo.value.problem is Problem.UNDISTORT_FAILED
    assert needle in str(excinfo.value) and "undistort:=false" in str(excinfo.value)


def test_undistort_without_camera_info_is_a_frame_error() -> None:
    with pytest.raises(FrameError, match="no camera_info"):
        process_frame(frame(infos=(None, None)), PipelineConfig(undistort=True))


def test_read_frame_matches_wraps_adapter_errors() -> None:
    from sensor_msgs.msg import PointCloud2, PointField

    good = PointCloud2()
    good.height, good.width = 1, 0
    good.fields = [
        PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
        for i, n in enumerate(("u0", "v0", "u1", "v1"))
    ]
    good.point_step, good.row_step = 16, 0
    assert read_frame_matches(S0, good).x0.shape == (0, 2)
    bad = PointCloud2()
    bad.height, bad.width = 1, 0
    bad.fields = good.fields[:3]
    bad.point_step = 12
    with pytest.raises(FrameError) as excinfo:
        read_frame_matches(S0, bad)
    assert excinfo.value.problem is Problem.MALFORMED_MATCHES
    assert "v1" in str(excinfo.value) and str(S0) in str(excinfo.value)


# --------------------------------------------------------------------------------------------
# Matches ingest: the node's and the replay's way in
# --------------------------------------------------------------------------------------------


def _serialized_matches(stamp: int, x0: NDArray[np.floating], x1: NDArray[np.floating]) -> bytes:
    from msg_adapters import SerializedCloud

    n = x0.shape[0]
    points = np.zeros(n, dtype=[(k, "<f4") for k in ("u0", "v0", "u1", "v1")] + [("id", "<u4")])
    points["u0"], points["v0"] = x0[:, 0], x0[:, 1]
    points["u1"], points["v1"] = x1[:, 0], x1[:, 1]
    points["id"] = np.arange(n)
    return SerializedCloud.from_points(stamp, "cam", points).data.tobytes()


def _fixed_assembler(**options: Any) -> FrameAssembler[Any]:
    return assembler(left_p=tuple(SCENE.P0.ravel()), right_p=tuple(SCENE.P1.ravel()), **options)


def test_ingest_reads_plain_cdr_in_place_and_other_bytes_with_the_decoder() -> None:
    from msg_adapters import parse_cloud

    data = _serialized_matches(S0, SCENE.x0, SCENE.x1)
    decoded: list[int] = []

    def decode(raw: Any) -> Any:
        decoded.append(len(raw))
        return parse_cloud(bytes(raw)[: len(data)])  # stands in for another decoder

    asm = _fixed_assembler()
    (f,) = ingest_matches(asm, data, decode=decode).frames
    assert decoded == [] and f.stamp_ns == S0 and f.frame_id == "cam"
    np.testing.assert_array_equal(f.matches.x0, SCENE.x0.astype(np.float32))
    assert f.matches.extra["id"].tolist() == list(range(SCENE.x0.shape[0]))
    padded = data + bytes(8)  # parse_cloud refuses more than 3 bytes after the message
    (g,) = ingest_matches(asm, padded, decode=decode).frames
    assert decoded == [len(padded)] and g.matches.x0.tobytes() == f.matches.x0.tobytes()
    # An already deserialised message takes the same way.
    (h,) = ingest_matches(asm, parse_cloud(data)).frames
    assert h.matches.x0.tobytes() == f.matches.x0.tobytes()


def test_ingest_drops_bytes_that_neither_reader_reads_with_stamp_zero() -> None:
    garbage = b"\x00\x07\x00\x00" + bytes(3)

    def refuse(raw: Any) -> Any:
        raise ValueError("not a PointCloud2")

    for decode in (None, refuse):
        asm = _fixed_assembler()
        done = ingest_matches(asm, garbage, decode=decode)
        (report,) = done.dropped
        assert done.frames == () and done.notes == () and done.waiting == 0
        assert (report.problem, report.stamp_ns) == (Problem.MALFORMED_MATCHES, 0)
        assert "matches message of 7 bytes that cannot be deserialised" in report.message
    assert "not a PointCloud2" in report.message

    def broken(raw: Any) -> Any:
        raise RuntimeError("decoder bug")

    with pytest.raises(RuntimeError, match="decoder bug"):  # only ValueError means "unreadable"
        ingest_matches(_fixed_assembler(), garbage, decode=broken)


def test_ingest_drops_a_cloud_claiming_more_than_max_points_before_reading_it() -> None:
    claim = SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=5, nanosec=7), frame_id="cam"),
        width=3_000_000_000,
        height=1,
    )  # no fields, no data: reading it would fail
    asm = _fixed_assembler(max_points=100)
    done = ingest_matches(asm, claim)
    (report,) = done.dropped
    assert (report.problem, report.stamp_ns) == (Problem.TOO_MANY_POINTS, 5_000_000_007)
    assert "3000000000 matches > max_points=100" in report.message
    n = SCENE.x0.shape[0]
    at_limit = _fixed_assembler(max_points=n)
    assert len(ingest_matches(at_limit, _serialized_matches(S0, SCENE.x0, SCENE.x1)).frames) == 1
    below = _fixed_assembler(max_points=n - 1)
    (report,) = ingest_matches(below, _serialized_matches(S0, SCENE.x0, SCENE.x1)).dropped
    assert f"{n} matches > max_points={n - 1}" in report.message


def test_ingest_drops_a_cloud_off_the_schema_and_keeps_the_waiting_count() -> None:
    from sensor_msgs.msg import PointCloud2, PointField

    asm = assembler()
    asm.add_matches(S0 - MS, "waiting")
    bad = PointCloud2()
    bad.header.stamp.sec = 3
    bad.height, bad.width = 1, 0
    bad.fields = [PointField(name="u0", offset=0, datatype=PointField.FLOAT32, count=1)]
    bad.point_step = 4
    done = ingest_matches(asm, bad)
    (report,) = done.dropped
    assert (report.problem, report.stamp_ns) == (Problem.MALFORMED_MATCHES, 3_000_000_000)
    assert done.waiting == 1 == asm.waiting and done.queued is None


def test_ingest_wraps_a_reader_bug_with_the_stamp(monkeypatch: pytest.MonkeyPatch) -> None:
    from tri_node.pipeline import ingest as ingest_module

    def buggy(stamp_ns: int, cloud: Any) -> Any:
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr(ingest_module, "read_frame_matches", buggy)
    with pytest.raises(IngestError) as excinfo:
        ingest_matches(_fixed_assembler(), _serialized_matches(S0, SCENE.x0, SCENE.x1))
    assert excinfo.value.stamp_ns == S0
    assert isinstance(excinfo.value.error, ZeroDivisionError)
    assert excinfo.value.__cause__ is excinfo.value.error


def test_ingest_queues_matches_that_wait_for_their_camera_info() -> None:
    asm = assembler()
    done = ingest_matches(asm, _serialized_matches(S0, SCENE.x0, SCENE.x1))
    assert (done.frames, done.dropped, done.waiting, done.queued) == ((), (), 1, S0)
    asm.add_camera_info(LEFT, S0, info(SCENE.P0))
    (f,) = asm.add_camera_info(RIGHT, S0, info(SCENE.P1)).frames
    assert f.stamp_ns == S0 and f.frame_id == "cam"


def test_pipeline_imports_without_rclpy() -> None:
    code = (
        "import sys\n"
        "sys.modules['rclpy'] = None  # any import of rclpy now fails\n"
        "import tri_node.pipeline\n"
        "assert not any(name.startswith('rclpy') for name in sys.modules if sys.modules[name])\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


# --------------------------------------------------------------------------------------------
# The fast path (triangulate_records) against the general one
# --------------------------------------------------------------------------------------------


def _carried(n: int, rng: np.random.Generator) -> NDArray[np.void]:
    """Carried fields of several types, one of them named like an output field."""
    dtype = np.dtype(
        [("id", "<u4"), ("score", "<f4"), ("weight", ">f8"), ("x", "<f4"), ("flag", "u1")]
    )
    extra = np.zeros(n, dtype=dtype)
    extra["id"] = np.arange(n)
    extra["score"] = rng.random(n)
    extra["weight"] = rng.random(n)
    extra["score"][::7] = np.nan  # a NaN carried through makes the cloud non-dense
    return extra


@pytest.mark.parametrize("keep_invalid", [True, False])
@pytest.mark.parametrize("max_error", [0.0, 0.4])
@pytest.mark.parametrize("bad_row", [None, "nan", "implausible", "behind"])
@pytest.mark.parametrize("with_extra", [False, True])
@pytest.mark.parametrize("from_message", [False, True])
def test_fast_path_gives_the_general_paths_output_bit_for_bit(
    monkeypatch: pytest.MonkeyPatch,
    keep_invalid: bool,
    max_error: float,
    bad_row: str | None,
    with_extra: bool,
    from_message: bool,
) -> None:
    rng = np.random.default_rng(11)
    scene = demo_scene(rng, n=300, sigma=0.5)
    x0, x1 = scene.x0.copy(), scene.x1.copy()
    if bad_row == "nan":
        x0[5, 1] = np.nan
    elif bad_row == "implausible":
        x1[17, 0] = 1e13
    elif bad_row == "behind":  # the match of a point behind the cameras
        X = np.array([0.1, -0.2, -3.0, 1.0])
        for x, P in ((x0, scene.P0), (x1, scene.P1)):
            h = P @ X
            x[9] = h[:2] / h[2]
    m = matches(x0, x1, _carried(300, rng) if with_extra else None)
    if from_message:  # FLOAT32 pixels that the kernel reads in the message (Matches.pixels)
        from msg_adapters import read_matches
        from tri_node.bag import (
            POINT_CLOUD2,
            messages,
            typestore,
        )

        m = read_matches(messages.matches(S0, "cam", x0, x1, m.extra))
        assert m.pixels is not None and m.pixels.dtype == np.float32
    config = PipelineConfig(keep_invalid=keep_invalid, max_reprojection_error=max_error)
    f = frame(m, P0=scene.P0, P1=scene.P1)
    calls: list[bool] = []
    real = process_module.triangulate_records

    def spy(*args: Any, **kwargs: Any) -> bool:
        calls.append(real(*args, **kwargs))
        return calls[-1]

    usual: list[int] = []
    real_usual = process_module._finish_usual  # white box: which finish ran

    def spy_usual(*args: Any) -> Any:
        usual.append(1)
        return real_usual(*args)

    monkeypatch.setattr(process_module, "triangulate_records", spy)
    monkeypatch.setattr(process_module, "_finish_usual", spy_usual)
    fast = process_frame(f, config)
    monkeypatch.setattr(process_module, "triangulate_records", lambda *args, **kwargs: False)
    general = process_frame(f, config)
    # The fast path takes the frame exactly when every point is valid before the filters;
    # its short finish when, besides, no filter is on and nothing is left to numpy.
    assert calls == [bad_row is None and kernel_enabled()]
    if calls[0] and not max_error and not with_extra:
        assert usual == [1]
    elif not calls[0]:
        assert usual == []
    assert fast.points.dtype == general.points.dtype
    assert fast.points.tobytes() == general.points.tobytes()
    assert np.array_equal(fast.valid, general.valid)
    assert fast.is_dense == general.is_dense
    assert fast.stats == general.stats
    assert fast.reports == general.reports
    if max_error:
        assert 0 < fast.stats.n_high_error < 300  # the filter had work to do
    # Serialised output: the bytes rosbags gives for the same cloud, on both paths; the fast
    # path writes its records straight into the message unless rows were dropped.
    from tri_node.bag import (
        POINT_CLOUD2,
        messages,
        typestore,
    )

    monkeypatch.setattr(process_module, "triangulate_records", spy)
    fast_wire = process_frame(f, config, serialized=True)
    monkeypatch.setattr(process_module, "triangulate_records", lambda *args, **kwargs: False)
    general_wire = process_frame(f, config, serialized=True)
    cloud = messages.cloud(f.stamp_ns, f.frame_id, general.points, is_dense=general.is_dense)
    expected = bytes(typestore().serialize_cdr(cloud, POINT_CLOUD2))
    assert fast_wire.serialized is not None and general_wire.serialized is not None
    assert bytes(fast_wire.serialized.data) == expected
    assert bytes(general_wire.serialized.data) == expected
    assert fast_wire.points.tobytes() == fast.points.tobytes()
    assert (fast_wire.stats, fast_wire.is_dense) == (fast.stats, fast.is_dense)
    # In place unless the fast path's records lost rows to a filter (then one copy).
    in_place = not calls[-1] or fast.points.shape[0] == 300
    assert np.shares_memory(fast_wire.points, fast_wire.serialized.data) == in_place
    assert fast.serialized is None  # only when asked for


def test_fast_path_splits_a_large_frame_over_threads_with_the_same_bits() -> None:
    if not kernel_enabled():
        pytest.skip("the compiled kernel is not built or switched off")
    # Above the kernel's threshold for splitting a call over threads (32,768 rows).
    scene = demo_scene(np.random.default_rng(12), n=32_768 + 300, sigma=0.5)
    f = frame(matches(scene.x0, scene.x1), P0=scene.P0, P1=scene.P1)
    got = {}
    for threads in (1, 2, 3):
        with use_threads(threads):
            out = process_frame(f, PipelineConfig())
        got[threads] = (out.points.tobytes(), out.stats)
    assert got[1] == got[2] == got[3]
    reference = triangulate(scene.P0, scene.P1, scene.x0, scene.x1)
    assert np.array_equal(out.points["x"], reference.points[:, 0].astype(np.float32))
    assert np.array_equal(
        out.points["reprojection_error"], reference.reprojection_error.astype(np.float32)
    )


# --------------------------------------------------------------------------------------------
# process_stream: the replay's loop, each frame's kernel on a worker thread
# --------------------------------------------------------------------------------------------


def _outputs_equal(a: Any, b: Any) -> bool:
    wires = [None if o.serialized is None else bytes(o.serialized.data) for o in (a, b)]
    return (
        wires[0] == wires[1]
        and a.points.dtype == b.points.dtype
        and a.points.tobytes() == b.points.tobytes()
        and np.array_equal(a.valid, b.valid)
        and (a.stamp_ns, a.frame_id, a.is_dense, a.stats, a.reports)
        == (b.stamp_ns, b.frame_id, b.is_dense, b.stats, b.reports)
    )


def test_process_stream_packs_the_errors_of_frames_the_kernel_did_whole() -> None:
    from tri_node.pipeline import process_stream

    rng = np.random.default_rng(23)
    items: list[tuple[int, Any]] = []
    for k in range(6):
        scene = demo_scene(rng, n=400 + 50 * k, sigma=0.5)
        x0 = scene.x0.copy()
        if k == 2:  # a NaN match: the general path, nothing packed
            x0[7, 1] = np.nan
        extra = np.zeros(x0.shape[0], dtype=[("id", "<u4")])
        f = Frame(S0 + k, scene.P0, scene.P1, "cam", matches(x0, scene.x1, extra), (None, None))
        items.append((k, f))
    for config in (PipelineConfig(), PipelineConfig(max_reprojection_error=0.6)):
        for packed in (False, True):
            results = list(process_stream(iter(items), config, packed_errors=packed))
            for (k, _), (_, out) in zip(items, results, strict=True):
                whole = packed and kernel_enabled() and k != 2
                if config.max_reprojection_error:  # points dropped: not the whole frame
                    whole = whole and out.stats.n_valid == out.stats.n_matches
                if not whole:
                    assert out.valid_errors is None
                    continue
                assert out.valid_errors is not None
                assert out.valid_errors.dtype == np.float32 and out.valid_errors.flags.c_contiguous
                expected = out.points["reprojection_error"][out.valid]
                assert out.valid_errors.tobytes() == expected.tobytes()


def test_process_stream_keeps_the_order_and_gives_process_frames_answers(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from tri_node.pipeline import process_stream

    jobs: list[Any] = []
    real = process_module.start_records

    def spy(*args: Any, **kwargs: Any) -> Any:
        jobs.append(real(*args, **kwargs))
        return jobs[-1]

    monkeypatch.setattr(process_module, "start_records", spy)

    rng = np.random.default_rng(21)
    config = PipelineConfig(max_points=2500, max_reprojection_error=0.6)
    items: list[tuple[int, Any]] = []
    for k in range(14):
        n = int(rng.integers(1, 2400))
        scene = demo_scene(rng, n=n, sigma=0.5)
        x0, x1 = scene.x0.copy(), scene.x1.copy()
        if k % 4 == 1:  # a NaN match: the general path
            x0[n // 2, 0] = np.nan
        extra = np.zeros(n, dtype=[("id", "<u4")])
        extra["id"] = np.arange(n)
        if k % 5 == 3:  # too many matches: a FrameError
            x0, x1 = np.tile(x0, (3, 1)), np.tile(x1, (3, 1))
            extra = np.zeros(3 * n, dtype=[("id", "<u4")])
        f = Frame(S0 + k, scene.P0, scene.P1, "cam", matches(x0, x1, extra), (None, None))
        items.append((k, f))
        if k % 3 == 0:
            items.append((k, f"note after frame {k}"))  # passed through in place
    for serialized in (False, True):
        jobs.clear()
        results = list(process_stream(iter(items), config, serialized=serialized))
        assert [tag for tag, _ in results] == [tag for tag, _ in items]
        kinds = set()
        for (_, item), (_, result) in zip(items, results, strict=True):
            if not isinstance(item, Frame):
                assert result is item
                continue
            try:
                expected = process_frame(item, config, serialized=serialized)
            except FrameError as err:
                assert isinstance(result, FrameError)
                assert result.report == err.report
                kinds.add("error")
                continue
            assert _outputs_equal(result, expected)
            assert (result.serialized is not None) == serialized
            kinds.add("nan" if expected.stats.n_nonfinite else "usual")
        assert kinds == {"error", "nan", "usual"}
        # The frames that got past the checks ran as background jobs (with the kernel built).
        processed = sum(1 for _, r in results if hasattr(r, "stats"))
        assert len(jobs) == (processed if kernel_enabled() else 0)


def test_process_stream_without_the_kernel_is_process_frame() -> None:
    from tri_node.pipeline import process_stream

    scene = demo_scene(np.random.default_rng(22), n=500, sigma=0.5)
    f = Frame(S0, scene.P0, scene.P1, "cam", matches(scene.x0, scene.x1), (None, None))
    config = PipelineConfig()
    with use_kernel(False):
        ((tag, result),) = list(process_stream([("only", f)], config))
        assert tag == "only"
        assert _outputs_equal(result, process_frame(f, config))
        # Serialised without the kernel: the general path writes its records in the message.
        ((_, wired),) = list(process_stream([("only", f)], config, serialized=True))
        assert wired.serialized is not None
        assert np.shares_memory(wired.points, wired.serialized.data)
        assert wired.serialized.points.tobytes() == result.points.tobytes()


def test_a_frame_id_the_message_cannot_carry_drops_only_that_frame_when_serialised() -> None:
    from tri_node.pipeline import process_stream

    scene = demo_scene(np.random.default_rng(24), n=50, sigma=0.5)
    m = matches(scene.x0, scene.x1)
    config = PipelineConfig()
    bad = Frame(S0, scene.P0, scene.P1, "cam\0era", m, (None, None))
    good = Frame(S0 + 1, scene.P0, scene.P1, "camera", m, (None, None))
    assert process_frame(bad, config).points.shape == (50,)  # unserialised: no message to build
    for fast in (True, False):
        with use_kernel(fast):
            with pytest.raises(FrameError) as excinfo:
                process_frame(bad, config, serialized=True)
            assert excinfo.value.problem is Problem.FIELD_COLLISION
            assert "NUL" in str(excinfo.value) and str(S0) in str(excinfo.value)
            results = [r for _, r in process_stream([(0, bad), (1, good)], config, serialized=True)]
            assert isinstance(results[0], FrameError)
            assert results[1].serialized is not None and results[1].stats.n_matches == 50


def test_process_stream_keeps_stream_frames_in_flight() -> None:
    from tri_node.pipeline import STREAM_FRAMES, process_stream

    scene = demo_scene(np.random.default_rng(25), n=100, sigma=0.5)
    f = Frame(S0, scene.P0, scene.P1, "cam", matches(scene.x0, scene.x1), (None, None))
    frames_read = 0

    def items() -> Any:
        nonlocal frames_read
        for k in range(10):  # frames back to back, a note after every third
            frames_read += 1
            yield k, f
            if k % 3 == 2:
                yield k, "note"

    order, read_when_out = [], []
    for tag, result in process_stream(items(), PipelineConfig()):
        order.append((tag, result == "note"))
        if result != "note":
            read_when_out.append(frames_read)
    assert order == [
        entry for k in range(10) for entry in [(k, False)] + ([(k, True)] if k % 3 == 2 else [])
    ]
    # Frame k comes out once the STREAM_FRAMES frames after it have been started (or at the
    # end of the stream): the kernels of those run meanwhile.
    assert STREAM_FRAMES >= 1
    assert read_when_out == [min(k + STREAM_FRAMES, 9) + 1 for k in range(10)]


def test_process_stream_holds_back_at_most_stream_frames_and_stream_lag_items() -> None:
    from tri_node.pipeline import STREAM_LAG, process_stream

    scene = demo_scene(np.random.default_rng(23), n=200, sigma=0.5)
    f = Frame(S0, scene.P0, scene.P1, "cam", matches(scene.x0, scene.x1), (None, None))
    consumed = 0

    def items() -> Any:
        nonlocal consumed
        for k in range(200):  # a frame, then a long run of other messages (say, images)
            consumed += 1
            yield k, f if k in (0, 150) else f"message {k}"

    seen = []
    for tag, result in process_stream(items(), PipelineConfig()):
        seen.append(tag)
        assert consumed - len(seen) <= STREAM_LAG + 1  # never more held than promised
        if tag in (0, 150):
            assert result.stats.n_matches == 200
        else:
            assert result == f"message {tag}"
    assert seen == list(range(200))


def test_use_stage_runs_the_streams_frames_through_the_stage_and_restores_it() -> None:
    from tri_node.pipeline import FrameStage, current_stage, process_stream, use_stage

    scene = demo_scene(np.random.default_rng(26), n=80, sigma=0.5)
    m = matches(scene.x0[:40], scene.x1[:40])
    good = Frame(S0, scene.P0, scene.P1, "cam", m, (None, None))
    bad = Frame(S0 + 1, scene.P0, scene.P1, "cam", matches(scene.x0, scene.x1), (None, None))
    calls: list[str] = []

    class Spy(FrameStage):
        def start(self, frame: Any, config: PipelineConfig, **options: Any) -> Any:
            calls.append("start")
            return super().start(frame, config, **options)

        def finish(self, started: Any, config: PipelineConfig) -> Any:
            calls.append("finish")
            return super().finish(started, config)

    config = PipelineConfig(max_points=60)
    items = [(0, good), (1, "note"), (2, bad), (3, good)]
    plain = list(process_stream(items, config))
    default = current_stage()
    with use_stage(Spy()) as spy:
        assert current_stage() is spy
        spied = list(process_stream(items, config))
    assert current_stage() is default
    # All three in flight, then collected; the frame that fails to start is not finished.
    assert calls == ["start"] * 3 + ["finish"] * 2
    assert [tag for tag, _ in spied] == [0, 1, 2, 3] and spied[1] == (1, "note")
    assert isinstance(spied[2][1], FrameError)
    assert spied[2][1].problem is Problem.TOO_MANY_POINTS
    for (_, a), (_, b) in zip(plain, spied, strict=True):
        assert a == b if isinstance(a, str) else (type(a) is type(b))
    assert _outputs_equal(plain[0][1], spied[0][1]) and _outputs_equal(plain[3][1], spied[3][1])
    with pytest.raises(TypeError, match="FrameStage"):
        with use_stage(object()):  # type: ignore[arg-type]
            pass


def test_a_repeated_calibration_is_read_once_and_a_changed_one_again() -> None:
    from tri_node.bag import (
        CAMERA_INFO,
        BagMessage,
        StampedDecoder,
        messages,
        typestore,
    )

    scene = demo_scene(np.random.default_rng(31), n=20, sigma=0.5)
    decoder = StampedDecoder()
    assembler: FrameAssembler[Any] = FrameAssembler(PipelineConfig())
    P1_moved = scene.P1.copy()
    P1_moved[0, 3] -= 0.05
    frames = []
    for k, right in enumerate([scene.P1, scene.P1, P1_moved, P1_moved]):
        stamp = S0 + k
        for camera, P, topic in ((LEFT, scene.P0, "/left"), (RIGHT, right, "/right")):
            info = messages.camera_info(P, stamp=stamp, frame_id="cam", width=640, height=480)
            data = typestore().serialize_cdr(info, CAMERA_INFO)
            message = BagMessage(topic, CAMERA_INFO, stamp, bytes(data))
            assembler.add_camera_info(camera, stamp, decoder.decode(message))
        (frame,) = assembler.add_matches(stamp, matches(scene.x0, scene.x1)).frames
        frames.append(frame)
    assert [f.P0 is frames[0].P0 for f in frames] == [True] * 4  # read once
    assert [f.P1 is frames[0].P1 for f in frames] == [True, True, False, False]
    assert frames[3].P1 is frames[2].P1
    np.testing.assert_array_equal(frames[2].P1, P1_moved)
    assert not frames[0].P0.flags.writeable  # shared by frames: read-only
    # A message whose p is a writable array (rclpy's, a hand-made one) is read every time.
    hand = SimpleNamespace(p=scene.P0.ravel().copy(), header=SimpleNamespace(frame_id="cam"))
    assembler.add_camera_info(LEFT, S0 + 10, hand)
    first = assembler._latest[LEFT]
    hand.p[3] = 0.5
    assembler.add_camera_info(LEFT, S0 + 11, hand)
    assert first is not None and assembler._latest[LEFT] is not None
    assert assembler._latest[LEFT].P[0, 3] == 0.5 != first.P[0, 3]  # type: ignore[union-attr]
