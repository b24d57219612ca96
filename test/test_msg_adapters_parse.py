"""``msg_adapters.parse_cloud``: a serialised PointCloud2 read in place.

Every message is compared with what rosbags deserialises from the same bytes (the reference):
header, layout, flags and points, for random layouts in both CDR byte orders, organised and
empty clouds; the points must be a view of the bytes. Damaged bytes must give a
PointCloudError, never another exception or a wrong cloud.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from test_msg_adapters_wire import random_points, rosbags_bytes, typestore

from msg_adapters import (
    CloudView,
    PointCloudError,
    SerializedCloud,
    parse_cloud,
    read_matches,
    read_points,
)


def _serialise(
    points: NDArray[np.void], *, stamp: int, frame_id: str, little: bool, dense: bool = True
) -> bytes:
    return rosbags_bytes(stamp, frame_id, points, dense, little)


def _assert_same(view: CloudView, reference: Any) -> None:
    assert (view.header.stamp.sec, view.header.stamp.nanosec) == (
        reference.header.stamp.sec,
        reference.header.stamp.nanosec,
    )
    assert view.header.frame_id == reference.header.frame_id
    for name in ("height", "width", "is_bigendian", "point_step", "row_step", "is_dense"):
        assert getattr(view, name) == getattr(reference, name), name
    assert [(f.name, f.offset, f.datatype, f.count) for f in view.fields] == [
        (f.name, f.offset, f.datatype, f.count) for f in reference.fields
    ]
    assert bytes(view.data) == bytes(reference.data)


@pytest.mark.parametrize("seed", range(40))
def test_every_attribute_equals_rosbags_deserialisation(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    points = random_points(rng)
    if rng.random() < 0.2 and points.size >= 4:
        points = points[: points.size // 2 * 2].reshape(2, -1)  # organised
    if rng.random() < 0.3:  # points stored big-endian (is_bigendian)
        points = points.astype(points.dtype.newbyteorder(">"))
    frame_id = "cam"[: int(rng.integers(0, 4))] + "é" * int(rng.integers(0, 2))
    stamp = int(rng.integers(-(2**40), 2**50))
    for little in (True, False):  # the CDR byte order, independent of the points'
        data = _serialise(
            points, stamp=stamp, frame_id=frame_id, little=little, dense=seed % 2 == 0
        )
        view = parse_cloud(data)
        reference = typestore().deserialize_cdr(data, "sensor_msgs/msg/PointCloud2")
        _assert_same(view, reference)
        got = read_points(view)
        assert got.dtype == read_points(reference).dtype
        assert got.tobytes() == read_points(reference).tobytes()
        assert got.size == 0 or np.shares_memory(got, np.frombuffer(data, np.uint8))


def test_it_reads_serialised_cloud_bytes_and_matches_without_a_copy() -> None:
    rng = np.random.default_rng(7)
    records = np.zeros(50, dtype=[("u0", "<f4"), ("v0", "<f4"), ("u1", "<f4"), ("v1", "<f4")])
    for name in records.dtype.names or ():
        records[name] = rng.uniform(0, 640, 50)
    cloud = SerializedCloud.from_points(123_456_789_012, "left", records)
    for data in (cloud.data, bytes(cloud.data), memoryview(bytes(cloud.data))):
        view = parse_cloud(data)
        matches = read_matches(view)
        np.testing.assert_array_equal(matches.x0[:, 0], records["u0"])
        assert matches.pixels is not None
        assert np.shares_memory(matches.pixels, np.asarray(view.data))
        assert (view.header.stamp.sec, view.header.stamp.nanosec) == (123, 456_789_012)
    # The data is read-only, whatever it came from.
    with pytest.raises(TypeError):
        parse_cloud(cloud.data).data[0] = 1  # type: ignore[index]


def test_a_new_layout_after_a_cached_one_is_parsed_afresh() -> None:
    # The second layout's field bytes start with the whole first layout's: a cache that
    # compared only those bytes would miss the extra field.
    a = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4")])
    b = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    c = np.zeros(3, dtype=[("x", "<f4"), ("w", "<f4")])
    for points in (a, b, a, c, a):
        data = _serialise(points, stamp=0, frame_id="f", little=True)
        assert [f.name for f in parse_cloud(data).fields] == list(points.dtype.names or ())


def _small_points() -> NDArray[np.void]:
    points = np.zeros(3, dtype=[("x", "<f4"), ("n", "<u2", (2,))])
    points["x"] = [1.5, -2.0, 3.25]
    points["n"] = [[1, 2], [3, 4], [5, 6]]
    return points


def _small() -> bytes:
    return _serialise(_small_points(), stamp=5, frame_id="cam", little=True)


@pytest.mark.parametrize("little", [True, False])
def test_every_truncation_is_a_point_cloud_error(little: bool) -> None:
    data = _serialise(_small_points(), stamp=5, frame_id="cam", little=little)
    parse_cloud(data)
    for cut in range(len(data)):
        with pytest.raises(PointCloudError):
            parse_cloud(data[:cut])


def test_damaged_bytes_are_point_cloud_errors_or_other_valid_clouds() -> None:
    # Flip each byte of a message: the answer is an error or a cloud whose bytes rosbags reads
    # the same way (a changed value), never another exception or a different reading.
    data = _small()
    for k in range(len(data)):
        for value in (0x00, 0xFF, 0x7F):
            damaged = bytearray(data)
            damaged[k] = value
            try:
                view = parse_cloud(bytes(damaged))
            except PointCloudError:
                continue
            try:
                reference = typestore().deserialize_cdr(
                    bytes(damaged), "sensor_msgs/msg/PointCloud2"
                )
            except Exception:  # rosbags rejects it: so must we
                pytest.fail(f"byte {k} := {value:#x}: parsed, but rosbags rejects it")
            _assert_same(view, reference)


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        (b"", "not a plain CDR message"),
        (b"\x00\x03\x00\x00" + _small()[4:], "encapsulation 00 03 00 00"),
        (_small()[:12] + struct.pack("<I", 2**31) + _small()[16:], "malformed header.frame_id"),
        (_small()[:16] + b"c\xffm\x00" + _small()[20:], "not UTF-8"),
        (_small() + b"\0" * 4, "4 bytes follow it"),
    ],
)
def test_bad_bytes_say_what_is_wrong(data: bytes, needle: str) -> None:
    with pytest.raises(PointCloudError, match=needle):
        parse_cloud(data)
    with pytest.raises(PointCloudError, match="bytes-like"):
        parse_cloud(12)  # type: ignore[arg-type]


def test_up_to_three_bytes_of_padding_may_follow_the_message() -> None:
    for pad in range(4):
        assert parse_cloud(_small() + b"\0" * pad).width == 3


def test_the_layout_is_reused_whatever_the_alignment_padding_holds() -> None:
    # Serialisers leave padding as the buffer held it (Fast CDR does not clear it): messages
    # of one layout may differ there, and must still be read as that layout (from the cache).
    data = bytearray(_small())
    # Encapsulation 4, stamp 8, frame_id "cam" 8, height/width/count 12: fields from byte 32.
    # Field "x": name 32-37, pad 38-39, offset 40-43, datatype 44, pad 45-47, count 48-51;
    # field "n": name 52-57, pad 58-59, offset 60-63, datatype 64, pad 65-67, count 68-71.
    padding = [38, 39, 45, 46, 47, 58, 59, 65, 66, 67]
    assert all(data[i] == 0 for i in padding)
    reference = parse_cloud(bytes(data))
    for i in padding:
        data[i] = 0xAB
    garbled = parse_cloud(bytes(data))
    assert garbled.fields is reference.fields
    assert np.array_equal(read_points(garbled), _small_points())
    # Parsed afresh (another layout in between), the garbled message gives the same fields.
    parse_cloud(_serialise(np.zeros(1, dtype=[("q", "<f8")]), stamp=0, frame_id="f", little=True))
    fresh = parse_cloud(bytes(data))
    assert fresh.fields == reference.fields and fresh.fields is not reference.fields
    # A byte that is not padding (the datatype of "n") is another layout.
    data[64] = 7  # UINT16 -> FLOAT32
    assert parse_cloud(bytes(data)).fields[1].datatype == 7


def test_the_layout_of_parsed_fields_is_reused_only_for_the_same_layout() -> None:
    import dataclasses

    a = np.zeros(2, dtype=[("x", "<f4"), ("y", "<f4")])
    b = np.zeros(2, dtype=[("x", "<f4"), ("y", "<f8")])
    views = [parse_cloud(_serialise(p, stamp=0, frame_id="f", little=True)) for p in (a, a, b)]
    assert views[0].fields is views[1].fields  # one layout, one tuple: its dtype is kept
    assert read_points(views[1]).dtype == a.dtype
    assert read_points(views[2]).dtype == b.dtype
    assert read_points(views[0]).dtype == a.dtype
    # The same fields tuple with another point_step or byte order is another layout.
    v = views[0]
    wider = CloudView(
        header=v.header,
        height=1,
        width=2,
        fields=v.fields,
        is_bigendian=False,
        point_step=12,
        row_step=24,
        data=memoryview(bytes(24)),
        is_dense=True,
    )
    assert read_points(wider).dtype.itemsize == 12
    big = CloudView(
        header=v.header,
        height=1,
        width=2,
        fields=v.fields,
        is_bigendian=True,
        point_step=8,
        row_step=16,
        data=memoryview(bytes(16)),
        is_dense=True,
    )
    assert read_points(big).dtype["x"].byteorder == ">"
    assert read_points(v).dtype == a.dtype
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.fields[0].offset = 4  # type: ignore[misc]
