"""Property-based fuzzing (Hypothesis) of the adapters with real message classes.

``test_msg_adapters_fuzz.py`` fuzzes ``read_points`` with duck-typed messages; this module
fuzzes what the node and the replay actually receive: rclpy ``sensor_msgs`` messages and rosbags
dataclasses, with every header field drawn over its whole wire range (uint32 sizes up to
4 GiB, any datatype code, any name) and any payload. Invariants:

* ``read_matches`` raises ``MatchesError`` and ``read_points`` ``PointCloudError`` for every
  malformed cloud, nothing else (no IndexError, no numpy error, no hang);
* the memory either needs is bounded by the size of the payload, whatever the header claims
  (checked with tracemalloc, which sees numpy's allocations): lengths are validated before
  anything is allocated;
* no array they return holds Python objects (no dtype is built from the message but from the
  eight PointField codes), and field names are plain data;
* ``projection_from_camera_info`` raises ``CameraInfoError`` or returns a finite rank-3 copy;
* ``read_frame_matches`` turns every adapter error into a ``malformed_matches`` FrameError.
"""

from __future__ import annotations

import tracemalloc
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from sensor_msgs.msg import CameraInfo, PointCloud2, PointField

from msg_adapters import (
    CameraInfoError,
    MatchesError,
    PointCloudError,
    projection_from_camera_info,
    read_matches,
    read_points,
)
from tri_node.bag import messages, typestore
from tri_node.pipeline import FrameError, Problem, read_frame_matches

UINT32 = 2**32 - 1
TYPES = typestore().types
#: Memory allowed beyond a small multiple of the payload (dtype objects, views, the Matches).
SLACK = 256 * 1024

sizes = st.one_of(
    st.integers(0, 64),
    st.integers(0, UINT32),
    st.sampled_from([UINT32, 2**31, 2**31 - 1, 2**16, 16, 32]),
)
names = st.one_of(
    st.sampled_from(["u0", "v0", "u1", "v1", "id", "score", "x"]),
    st.text(max_size=8),
    st.just("__import__('os').system('false')"),
)


@st.composite
def field_specs(draw: st.DrawFn) -> list[tuple[str, int, int, int]]:
    """Fields: mostly a plausible matches layout, mutated; sometimes anything at all."""
    if draw(st.booleans()):
        specs = [(n, 4 * k, 7, 1) for k, n in enumerate(("u0", "v0", "u1", "v1"))]
        for _ in range(draw(st.integers(0, 3))):
            index = draw(st.integers(0, len(specs) - 1))
            name, offset, datatype, count = specs[index]
            what = draw(st.sampled_from(["name", "offset", "datatype", "count", "drop", "add"]))
            if what == "name":
                name = draw(names)
            elif what == "offset":
                offset = draw(sizes)
            elif what == "datatype":
                datatype = draw(st.integers(0, 255))
            elif what == "count":
                count = draw(sizes)
            if what == "drop":
                specs.pop(index)
                if not specs:
                    break
                continue
            if what == "add":
                specs.append((draw(names), draw(sizes), draw(st.integers(0, 255)), draw(sizes)))
            specs[index] = (name, offset, datatype, count)
        return specs
    return draw(
        st.lists(
            st.tuples(names, sizes, st.integers(0, 255), sizes),
            max_size=5,
        )
    )


@st.composite
def cloud_parts(draw: st.DrawFn) -> dict[str, Any]:
    """Draw a well-formed matches cloud, then replace 0 to 3 header or payload values."""
    specs = draw(field_specs())
    n = draw(st.integers(0, 12))
    parts: dict[str, Any] = {
        "specs": specs,
        "height": 1,
        "width": n,
        "point_step": 16,
        "row_step": 16 * n,
        "is_bigendian": draw(st.booleans()),
    }
    length = 16 * n
    for _ in range(draw(st.integers(0, 3))):
        what = draw(st.sampled_from(["height", "width", "point_step", "row_step", "data"]))
        if what == "data":
            length = draw(st.integers(0, 600))
        else:
            parts[what] = draw(sizes)
    parts["data"] = draw(st.binary(min_size=length, max_size=length))
    return parts


def rclpy_cloud(parts: dict[str, Any]) -> PointCloud2:
    msg = PointCloud2()
    msg.height, msg.width = parts["height"], parts["width"]
    msg.point_step, msg.row_step = parts["point_step"], parts["row_step"]
    msg.is_bigendian = parts["is_bigendian"]
    msg.fields = [
        PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in parts["specs"]
    ]
    msg.data = parts["data"]
    return msg


def rosbags_cloud(parts: dict[str, Any]) -> Any:
    field = TYPES["sensor_msgs/msg/PointField"]
    return TYPES["sensor_msgs/msg/PointCloud2"](
        header=messages.header(0, "fuzz"),
        height=parts["height"],
        width=parts["width"],
        fields=[field(name=n, offset=o, datatype=d, count=c) for n, o, d, c in parts["specs"]],
        is_bigendian=parts["is_bigendian"],
        point_step=parts["point_step"],
        row_step=parts["row_step"],
        data=np.frombuffer(parts["data"], dtype=np.uint8),
        is_dense=False,
    )


BUILDERS: dict[str, Callable[[dict[str, Any]], Any]] = {
    "rclpy": rclpy_cloud,
    "rosbags": rosbags_cloud,
}


def traced_peak(call: Callable[[], Any]) -> tuple[Any, BaseException | None, int]:
    """Run ``call`` under tracemalloc; return (result, exception, peak bytes allocated)."""
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        before = tracemalloc.get_traced_memory()[0]
        try:
            result, error = call(), None
        except Exception as err:
            result, error = None, err
        peak = tracemalloc.get_traced_memory()[1] - before
    finally:
        tracemalloc.stop()
    return result, error, peak


@pytest.mark.parametrize("flavour", BUILDERS)
@given(parts=cloud_parts())
def test_read_matches_raises_its_typed_error_with_bounded_memory(
    flavour: str, parts: dict[str, Any]
) -> None:
    msg = BUILDERS[flavour](parts)
    matches, error, peak = traced_peak(lambda: read_matches(msg))
    assert peak <= 4 * len(parts["data"]) + SLACK, (peak, parts)
    if error is not None:
        assert type(error) is MatchesError, repr(error)
        assert str(error)
        return
    n = parts["width"] * parts["height"]
    assert matches.x0.shape == matches.x1.shape == (n, 2)
    assert matches.x0.dtype == np.float64
    assert not matches.extra.dtype.hasobject


@pytest.mark.parametrize("flavour", BUILDERS)
@given(parts=cloud_parts())
def test_read_points_raises_its_typed_error_and_never_builds_objects(
    flavour: str, parts: dict[str, Any]
) -> None:
    msg = BUILDERS[flavour](parts)
    points, error, peak = traced_peak(lambda: read_points(msg))
    assert peak <= 2 * len(parts["data"]) + SLACK, (peak, parts)
    if error is not None:
        assert isinstance(error, PointCloudError), repr(error)
        return
    assert not points.dtype.hasobject
    assert points.dtype.itemsize == parts["point_step"]
    names_read = list(points.dtype.names or ())
    assert names_read == [n for n, *_ in parts["specs"]]


@given(
    width=st.integers(2**20, UINT32),
    height=st.integers(1, UINT32),
    point_step=st.integers(16, UINT32),
    payload=st.integers(0, 64),
)
def test_clouds_claiming_gigabytes_fail_before_allocating(
    width: int, height: int, point_step: int, payload: int
) -> None:
    parts = {
        "specs": [(n, 4 * k, 7, 1) for k, n in enumerate(("u0", "v0", "u1", "v1"))],
        "height": height,
        "width": width,
        "point_step": point_step,
        "row_step": min(width * point_step, UINT32),
        "is_bigendian": False,
        "data": bytes(payload),
    }
    _, error, peak = traced_peak(lambda: read_matches(rclpy_cloud(parts)))
    assert type(error) is MatchesError
    assert peak <= SLACK
    assert "bytes" in str(error)


@given(parts=cloud_parts())
def test_read_frame_matches_reports_malformed_matches(parts: dict[str, Any]) -> None:
    msg = rclpy_cloud(parts)
    try:
        read_frame_matches(42, msg)
    except FrameError as err:
        assert err.problem is Problem.MALFORMED_MATCHES
        assert err.report.stamp_ns == 42
        assert "u0, v0, u1, v1" in err.report.message


def test_a_field_named_like_code_is_only_a_name(tmp_path: Any) -> None:
    """Names are data: a field called like a Python expression is carried, never run."""
    marker = tmp_path / "evaluated"
    name = f"__import__('pathlib').Path({str(marker)!r}).touch()"
    specs = [(n, 4 * k, 7, 1) for k, n in enumerate(("u0", "v0", "u1", "v1", name))]
    parts = {
        "specs": specs,
        "height": 1,
        "width": 3,
        "point_step": 20,
        "row_step": 60,
        "is_bigendian": False,
        "data": np.arange(15, dtype=np.float32).tobytes(),
    }
    matches = read_matches(rclpy_cloud(parts))
    assert matches.extra.dtype.names == (name,)
    np.testing.assert_array_equal(matches.extra[name], [4.0, 9.0, 14.0])
    assert not marker.exists()


# --------------------------------------------------------------------------------------------
# camera_info
# --------------------------------------------------------------------------------------------

entries = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, 1e-320, 1e308, -1e308]),
)


@given(p=st.lists(entries, min_size=12, max_size=12), zero_rows=st.sets(st.integers(0, 2)))
def test_camera_info_p_is_rejected_or_a_finite_rank_3_copy(
    p: list[float], zero_rows: set[int]
) -> None:
    values = np.array(p).reshape(3, 4)
    values[sorted(zero_rows)] = 0.0
    msg = CameraInfo()
    msg.p = values.ravel()
    try:
        P = projection_from_camera_info(msg)
    except CameraInfoError as err:
        assert "camera_info.p" in str(err)
        return
    assert P.shape == (3, 4) and np.isfinite(P).all()
    assert np.linalg.matrix_rank(P) == 3
    np.testing.assert_array_equal(P, values)
    P[0, 0] += 1.0  # a copy: the message is untouched
    assert msg.p[0] == values[0, 0]


garbage_p = st.one_of(
    st.none(),
    st.text(max_size=4),
    st.binary(max_size=8),
    st.integers(),
    st.lists(st.one_of(st.floats(), st.text(max_size=2), st.none()), max_size=14),
    st.lists(st.lists(st.floats(), max_size=5), max_size=4),
    st.just({"p": 1}),
    st.just(object()),
)


@given(p=garbage_p)
def test_camera_info_garbage_raises_only_camera_info_errors(p: Any) -> None:
    class Info:
        pass

    msg = Info()
    msg.p = p  # type: ignore[attr-defined]
    try:
        P = projection_from_camera_info(msg)  # type: ignore[arg-type]
    except CameraInfoError:
        return
    assert P.shape == (3, 4) and np.isfinite(P).all()


def test_camera_info_without_p_is_a_camera_info_error() -> None:
    with pytest.raises(CameraInfoError, match="has no field 'p'"):
        projection_from_camera_info(object())  # type: ignore[arg-type]
