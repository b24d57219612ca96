"""Tests of tri_node.pipeline for rigs of three or more cameras (no DDS).

Configuration (cameras, methods), assembly with three cameras in every sync mode, the cached
projection of a repeated camera_info, the in-place camera_info reader, and frames processed
like ``triangulate_views`` with the ``views`` field.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, cast

import numpy as np
import pytest
from numpy.typing import NDArray
from rosbags.typesys import Stores, get_typestore

from msg_adapters import Matches, SerializedCloud, match_fields, read_matches
from tri_node.pipeline import (
    DEFAULT_CAMERAS,
    Frame,
    FrameAssembler,
    PipelineConfig,
    Problem,
    ingest_matches,
    output_dtype,
    parse_camera_info,
    process_frame,
)
from tri_node.pipeline import assembly as assembly_module
from tri_node.triangulation import triangulate_views

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
CAMERAS = ("cam0", "cam1", "cam2")
S0 = 2_000_000_000_000
MS = 1_000_000


def rig(views: int = 3) -> NDArray[np.float64]:
    """Cameras 0.5 m apart along x, each turned a little towards the scene."""
    Ps = []
    for k in range(views):
        a = np.deg2rad(-4.0 * k)
        R = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
        c = np.array([0.5 * k, 0.0, 0.0])
        Ps.append(K @ R @ np.hstack([np.eye(3), -c[:, None]]))
    return np.stack(Ps)


def observations(
    Ps: NDArray[np.float64], n: int = 60, *, seed: int = 0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pixels (V, n, 2) with 0.5 px noise; some views missing (NaN); the true points (n, 3)."""
    rng = np.random.default_rng(seed)
    X = np.column_stack(
        [rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(4, 9, n), np.ones(n)]
    )
    y = np.einsum("vij,nj->vni", Ps, X)
    xs = y[..., :2] / y[..., 2:] + rng.normal(0.0, 0.5, (len(Ps), n, 2))
    xs[2, :10] = np.nan  # seen by cameras 0 and 1 only
    xs[0, 10:15] = np.nan  # seen by cameras 1 and 2
    xs[1:, 15:18] = np.nan  # seen by camera 0 only: an invalid row, not an error
    return xs, X[:, :3]


def info(P: NDArray[np.float64], frame_id: str = "cam0_optical") -> SimpleNamespace:
    return SimpleNamespace(
        p=np.asarray(P, dtype=np.float64).ravel(),
        k=K.ravel(),
        d=np.zeros(5),
        r=np.eye(3).ravel(),
        distortion_model="plumb_bob",
        header=SimpleNamespace(frame_id=frame_id),
    )


def ids(n: int) -> NDArray[np.void]:
    extra = np.zeros(n, dtype=[("id", "<u4"), ("score", "<f4")])
    extra["id"] = np.arange(n)
    extra["score"] = 0.5
    return extra


def view_matches(xs: NDArray[np.float64]) -> Matches:
    return Matches(xs[0], xs[1], ids(xs.shape[1]), more=tuple(xs[2:]))


def serialized(stamp: int, xs: NDArray[np.float64]) -> bytes:
    n = xs.shape[1]
    names = match_fields(xs.shape[0])
    points = np.zeros(n, dtype=[(name, "<f4") for name in names] + [("id", "<u4")])
    for k in range(xs.shape[0]):
        points[f"u{k}"], points[f"v{k}"] = xs[k, :, 0], xs[k, :, 1]
    points["id"] = np.arange(n)
    return bytes(SerializedCloud.from_points(stamp, "cam0", points).data)


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


def test_cameras_default_to_a_stereo_pair_with_its_methods() -> None:
    config = PipelineConfig()
    assert config.cameras == DEFAULT_CAMERAS and config.views == 2
    assert config.method == "polynomial"
    assert config.camera_topics == ("left/camera_info", "right/camera_info")
    assert len(config.fixed_projections) == 2


def test_three_cameras_take_the_view_methods_and_reject_the_others() -> None:
    config = PipelineConfig(cameras=CAMERAS)
    assert config.method == "optimal" and config.views == 3
    assert config.camera_topics == tuple(f"{c}/camera_info" for c in CAMERAS)
    assert config.fixed_projections == (None, None, None)
    assert PipelineConfig(cameras=CAMERAS, method="linear_eigen").method == "linear_eigen"
    with pytest.raises(ValueError, match=r"optimal, linear_eigen with 3 cameras.*'polynomial'"):
        PipelineConfig(cameras=CAMERAS, method="polynomial")
    with pytest.raises(ValueError, match=r"with two cameras.*'optimal'"):
        PipelineConfig(method="optimal")
    values = PipelineConfig.from_mapping({"cameras": list(CAMERAS)})
    assert values.method == "optimal" and values.cameras == CAMERAS


@pytest.mark.parametrize(
    ("cameras", "reason"),
    [
        (["only"], "2 to 255 cameras"),
        (["a", "a", "b"], "distinct"),
        (["a", "/b"], "relative ROS names"),
        (["a", "2b"], "relative ROS names"),
        ("ab", "list of camera names"),
    ],
)
def test_bad_camera_names_are_rejected_with_a_reason(cameras: Any, reason: str) -> None:
    with pytest.raises(ValueError, match=reason):
        PipelineConfig.from_mapping({"cameras": cameras})


def test_with_cameras_keeps_an_explicit_method_and_moves_a_default_one() -> None:
    assert PipelineConfig().with_cameras(CAMERAS).method == "optimal"
    assert PipelineConfig(cameras=CAMERAS).with_cameras(DEFAULT_CAMERAS).method == "polynomial"
    assert PipelineConfig(method="midpoint").with_cameras(("a", "b")).method == "midpoint"
    with pytest.raises(ValueError, match="with 3 cameras"):
        PipelineConfig(method="midpoint").with_cameras(CAMERAS)


# --------------------------------------------------------------------------------------------
# Assembly
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("sync", ["exact", "approximate", "latest"])
def test_three_cameras_pair_in_every_sync_mode(sync: str) -> None:
    Ps = rig()
    config = PipelineConfig(cameras=CAMERAS, camera_sync=cast(Any, sync), sync_slop=0.005)
    asm: FrameAssembler[str] = FrameAssembler(config)
    offsets = (0, 2 * MS, -3 * MS) if sync == "approximate" else (0, 0, 0)
    if sync == "latest":
        offsets = (-50 * MS, 70 * MS, 0)
    assert asm.add_matches(S0, "m").waiting == 1  # no camera yet
    for k in (0, 1):
        assert not asm.add_camera_info(k, S0 + offsets[k], info(Ps[k], f"c{k}")).frames
    done = asm.add_camera_info(2, S0 + offsets[2], info(Ps[2], "c2"))
    (frame,) = done.frames
    assert done.waiting == 0 and frame.matches == "m" and frame.stamp_ns == S0
    assert frame.frame_id == "c0"  # camera 0's frame
    for k, P in enumerate(frame.projections):
        np.testing.assert_array_equal(P, Ps[k])
    assert [cast(Any, i).header.frame_id for i in frame.camera_infos] == ["c0", "c1", "c2"]


def test_a_missing_third_camera_drops_the_matches_naming_its_topic() -> None:
    Ps = rig()
    asm: FrameAssembler[str] = FrameAssembler(PipelineConfig(cameras=CAMERAS, queue_size=2))
    asm.add_matches(S0, "m")
    dropped: list[Any] = []
    for stamp in (S0 + MS, S0 + 2 * MS):
        for k in (1, 2):
            done = asm.add_camera_info(k, stamp, info(Ps[k]))
            assert not done.frames
            dropped += done.dropped
    (report,) = dropped  # camera 2's queue moved past it; camera 0 never came
    assert report.problem is Problem.NO_MATCHING_STAMP
    assert "cam0/camera_info" in report.message and "nothing received on" in report.message
    latest: FrameAssembler[str] = FrameAssembler(
        PipelineConfig(cameras=CAMERAS, camera_sync="latest", queue_size=1)
    )
    latest.add_camera_info(0, S0, info(Ps[0]))
    latest.add_matches(S0, "a")
    (report,) = latest.add_matches(S0 + MS, "b").dropped
    assert report.problem is Problem.NO_CAMERA_INFO
    assert "cam1/camera_info and cam2/camera_info" in report.message


def test_an_invalid_third_camera_info_is_noted_and_its_matches_dropped() -> None:
    Ps = rig()
    asm: FrameAssembler[str] = FrameAssembler(PipelineConfig(cameras=CAMERAS))
    for k in (0, 1):
        asm.add_camera_info(k, S0, info(Ps[k]))
    (note,) = asm.add_camera_info(2, S0, info(np.zeros((3, 4)))).notes
    assert note.problem is Problem.INVALID_CAMERA_INFO and "cam2/camera_info" in note.message
    assert note.message.endswith("(P of rank 3)")  # camera 2 has no parameter to suggest
    (report,) = asm.add_matches(S0, "m").dropped
    assert report.problem is Problem.INVALID_CAMERA_INFO


def test_a_camera_index_outside_the_rig_is_rejected() -> None:
    asm: FrameAssembler[str] = FrameAssembler(PipelineConfig(cameras=CAMERAS))
    with pytest.raises(ValueError, match=r"index 0\.\.2"):
        asm.add_camera_info(3, S0, info(rig()[0]))
    with pytest.raises(ValueError, match="cannot change"):
        asm.reconfigure(PipelineConfig())


def test_a_repeated_camera_info_is_not_validated_again(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[Any] = []
    real = assembly_module.projection_from_camera_info

    def counting(msg: Any) -> Any:
        calls.append(msg)
        return real(msg)

    monkeypatch.setattr(assembly_module, "projection_from_camera_info", counting)
    Ps = rig()
    asm: FrameAssembler[str] = FrameAssembler(PipelineConfig(cameras=CAMERAS))
    store = get_typestore(Stores.ROS2_JAZZY)
    from tri_node.bag import messages

    for frame in range(20):  # every camera, every frame: a fresh message with the same p
        stamp = S0 + frame * 33 * MS
        for k in range(3):
            msg = messages.camera_info(Ps[k], stamp=stamp, frame_id=f"c{k}", width=640, height=480)
            data = store.serialize_cdr(msg, "sensor_msgs/msg/CameraInfo")
            view = parse_camera_info(data)
            assert view.stamp_ns == stamp
            asm.add_camera_info(k, stamp, view)
        (done,) = asm.add_matches(stamp, f"m{frame}").frames
        np.testing.assert_array_equal(done.projections[2], Ps[2])
    assert len(calls) == 3  # once per matrix
    asm.add_camera_info(1, S0, info(2.0 * Ps[1]))  # a new matrix is checked
    assert len(calls) == 4


def test_parse_camera_info_reads_both_byte_orders_and_rejects_junk() -> None:
    from tri_node.bag import messages

    store = get_typestore(Stores.ROS2_JAZZY)
    P = rig()[1]
    msg = messages.camera_info(
        P, stamp=S0 + 5, frame_id="cam1_optical", width=640, height=480, D=[0.1, -0.2, 0, 0, 0.01]
    )
    for little in (True, False):
        data = store.serialize_cdr(msg, "sensor_msgs/msg/CameraInfo", little_endian=little)
        view = parse_camera_info(data)
        assert view.stamp_ns == S0 + 5 and view.header.frame_id == "cam1_optical"
        assert (view.width, view.height, view.distortion_model) == (640, 480, "plumb_bob")
        np.testing.assert_array_equal(view.p, msg.p)
        np.testing.assert_array_equal(view.k, msg.k)
        np.testing.assert_array_equal(view.r, msg.r)
        np.testing.assert_array_equal(view.d, msg.d)
    with pytest.raises(ValueError, match="not plain CDR"):
        parse_camera_info(b"\x01\x02\x00\x00" + bytes(200))
    with pytest.raises(ValueError, match="CameraInfo"):
        parse_camera_info(data[:60])


# --------------------------------------------------------------------------------------------
# Processing
# --------------------------------------------------------------------------------------------


def three_view_frame(xs: NDArray[np.float64], Ps: NDArray[np.float64]) -> Frame[Matches]:
    infos = tuple(info(P) for P in Ps)
    return Frame(S0, Ps[0], Ps[1], "cam0", view_matches(xs), infos, tuple(Ps[2:]))


@pytest.mark.parametrize("method", ["optimal", "linear_eigen"])
def test_a_three_camera_frame_is_triangulate_views_with_the_views_field(method: Any) -> None:
    Ps = rig()
    xs, truth = observations(Ps)
    config = PipelineConfig(cameras=CAMERAS, method=method)
    out = process_frame(three_view_frame(xs, Ps), config, serialized=True)
    expected = triangulate_views(Ps, xs, method=method)
    valid = expected.in_front
    names = out.points.dtype.names
    assert names == ("x", "y", "z", "reprojection_error", "views", "id", "score")
    assert out.points.dtype["views"] == np.uint8
    np.testing.assert_array_equal(out.valid, valid)
    assert not valid[15:18].any() and valid[:15].all()  # one observation: invalid
    seen = np.isfinite(xs).all(axis=2).sum(axis=0)
    np.testing.assert_array_equal(out.points["views"], seen)
    for k, name in enumerate("xyz"):
        np.testing.assert_array_equal(
            out.points[name][valid], expected.points[valid, k].astype("f4")
        )
        assert np.isnan(out.points[name][~valid]).all()
    np.testing.assert_array_equal(out.points["id"], np.arange(xs.shape[1]))
    assert out.stats.n_nonfinite == 3 and out.stats.n_valid == int(valid.sum())
    assert not out.reports  # rows seen once are counted, not reported
    assert out.serialized is not None
    back = read_points(out.serialized)
    np.testing.assert_array_equal(back["views"], seen)
    assert (
        np.nanmax(np.linalg.norm(np.column_stack([out.points[c] for c in "xyz"]) - truth, axis=1))
        < 0.5
    )


def read_points(cloud: SerializedCloud) -> NDArray[np.void]:
    from msg_adapters import parse_cloud
    from msg_adapters import read_points as read

    return read(parse_cloud(bytes(cloud.data)))


def test_filters_covariance_and_dropping_work_for_three_cameras() -> None:
    Ps = rig()
    xs, _ = observations(Ps)
    xs[:, 20] += [[0.0, 0.0], [9.0, 0.0], [0.0, -9.0]]  # a bad match: high error
    reference = triangulate_views(Ps, xs, sigma_px=0.7)
    limit = float(np.nanmedian(reference.reprojection_error)) * 3
    parallax = float(np.nanmedian(reference.parallax_deg))
    config = PipelineConfig(
        cameras=CAMERAS,
        max_reprojection_error=limit,
        min_parallax_deg=parallax,
        publish_covariance=True,
        pixel_sigma=0.7,
        keep_invalid=False,
    )
    out = process_frame(three_view_frame(xs, Ps), config)
    high = reference.in_front & ~(reference.reprojection_error <= limit)
    low = reference.in_front & ~high & ~(reference.parallax_deg >= parallax)
    keep = reference.in_front & ~high & ~low
    assert high[20] and out.stats.n_high_error == int(high.sum())
    assert out.stats.n_low_parallax == int(low.sum()) > 0
    assert out.points.shape[0] == int(keep.sum()) == out.stats.n_published
    np.testing.assert_array_equal(out.points["id"], np.flatnonzero(keep))
    assert reference.covariance is not None
    np.testing.assert_array_equal(
        out.points["cov_zz"], reference.covariance[keep, 2, 2].astype("f4")
    )
    dtype, _ = output_dtype(ids(1).dtype, covariance=True, views=True)
    assert out.points.dtype == dtype


def test_matches_of_three_cameras_are_ingested_from_the_wire() -> None:
    Ps = rig()
    xs, _ = observations(Ps, n=30)
    config = PipelineConfig(cameras=CAMERAS, camera_sync="latest")
    asm: FrameAssembler[Any] = FrameAssembler(config)
    for k in range(3):
        asm.add_camera_info(k, 0, info(Ps[k]))
    (frame,) = ingest_matches(asm, serialized(S0, xs)).frames
    np.testing.assert_array_equal(cast(Any, frame.matches).xs, xs.astype("f4").astype("f8"))
    out = process_frame(frame, config)
    expected = triangulate_views(Ps, xs.astype("f4"))
    np.testing.assert_array_equal(out.valid, expected.in_front)
    # A stereo cloud given to a three-camera node is malformed: it has no u2, v2.
    (report,) = ingest_matches(asm, serialized(S0 + 1, xs[:2])).dropped
    assert report.problem is Problem.MALFORMED_MATCHES and "u2" in report.message


def test_read_matches_views_and_create_matches_more() -> None:
    from rosbags.typesys import Stores as St

    types = get_typestore(St.ROS2_JAZZY).types
    from msg_adapters import create_matches

    xs, _ = observations(rig(), n=5)
    header = types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="cam0"
    )
    msg = create_matches(
        header,
        xs[0],
        xs[1],
        ids(5),
        more=[xs[2]],
        msg_class=types["sensor_msgs/msg/PointCloud2"],
        field_class=types["sensor_msgs/msg/PointField"],
        dtype=np.float64,
    )
    got = read_matches(cast(Any, msg), views=3)
    assert got.views == 3 and got.pixels is not None and got.pixels.shape == (5, 6)
    np.testing.assert_array_equal(got.xs, xs)
    np.testing.assert_array_equal(got.x1, xs[1])
    assert got.extra.dtype.names == ("id", "score")
    stereo = read_matches(cast(Any, msg))  # as a stereo cloud, u2 and v2 ride along
    assert stereo.views == 2 and stereo.extra.dtype.names == ("u2", "v2", "id", "score")
