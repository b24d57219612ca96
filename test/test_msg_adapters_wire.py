"""Tests for msg_adapters.SerializedCloud: a PointCloud2 serialised without a message object.

The oracles are the two serialisers the package does not own: rosbags' ``serialize_cdr``
(whose bytes must be equal, padding included: it zeroes padding as we do) and ROS 2's own
(rclpy's ``serialize_message`` through Fast CDR, which leaves padding bytes undefined, so its
bytes are compared by length and through ``deserialize_message``).
"""

from __future__ import annotations

import struct
import subprocess
import sys
from functools import cache
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from msg_adapters import PointCloudError, SerializedCloud, create_cloud, read_points

TYPES = ["i1", "u1", "<i2", "<u2", "<i4", "<u4", "<f4", "<f8"]


@cache
def typestore() -> Typestore:
    return get_typestore(Stores.ROS2_JAZZY)


def rosbags_bytes(
    stamp: int, frame_id: str, points: NDArray[np.void], is_dense: bool, little: bool = True
) -> bytes:
    """Serialise a cloud with rosbags (the reference), in either CDR byte order."""
    types = typestore().types
    sec, nanosec = divmod(stamp, 1_000_000_000)
    header = types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
    )
    msg = create_cloud(
        header,
        points,
        msg_class=types["sensor_msgs/msg/PointCloud2"],
        field_class=types["sensor_msgs/msg/PointField"],
        is_dense=is_dense,
    )
    return bytes(
        typestore().serialize_cdr(msg, "sensor_msgs/msg/PointCloud2", little_endian=little)
    )


def rclpy_message(stamp: int, frame_id: str, points: NDArray[np.void], is_dense: bool) -> Any:
    header = Header(frame_id=frame_id)
    header.stamp.sec, header.stamp.nanosec = divmod(stamp, 1_000_000_000)
    return create_cloud(
        header, points, msg_class=PointCloud2, field_class=PointField, is_dense=is_dense
    )


def random_points(rng: np.random.Generator) -> NDArray[np.void]:
    """Return a cloud of random layout: 1-5 fields of the 8 types, subarrays, gaps, 0-40 points."""
    k = int(rng.integers(1, 6))
    names = ["f" * int(rng.integers(1, 8)) + str(i) for i in range(k)]
    formats = [
        np.dtype(TYPES[int(rng.integers(0, 8))])
        if rng.random() < 0.8
        else np.dtype((TYPES[int(rng.integers(0, 8))], (int(rng.integers(2, 4)),)))
        for _ in range(k)
    ]
    packed = np.dtype(list(zip(names, formats, strict=True)))
    if rng.random() < 0.3:  # gaps between and after the fields
        offsets, at = [], 0
        for f in formats:
            at += int(rng.integers(0, 3))
            offsets.append(at)
            at += f.itemsize
        dtype = np.dtype(
            {"names": names, "formats": formats, "offsets": offsets, "itemsize": at + 3}
        )
    else:
        dtype = packed
    points = np.zeros(int(rng.integers(0, 41)), dtype=dtype)
    for name in names:
        points[name] = rng.integers(0, 120, points[name].shape)
    return points


@pytest.mark.parametrize("seed", range(60))
def test_bytes_are_rosbags_serialisation_and_ros2_reads_them(seed: int) -> None:
    rng = np.random.default_rng(seed)
    points = random_points(rng)
    frame_id = "frame"[: int(rng.integers(0, 6))] + "é" * int(rng.integers(0, 2))
    stamp = int(rng.integers(-(2**40), 2**50))
    dense = bool(rng.random() < 0.5)
    cloud = SerializedCloud.from_points(stamp, frame_id, points, is_dense=dense)
    got = bytes(cloud.data)
    assert got == rosbags_bytes(stamp, frame_id, points, dense)
    expected = rclpy_message(stamp, frame_id, points, dense)
    assert len(got) == len(serialize_message(expected))
    assert deserialize_message(got, PointCloud2) == expected
    # The records view the message: reading them back gives the points.
    assert points.size == 0 or np.shares_memory(cloud.points, cloud.data)
    assert cloud.points.tobytes() == points.tobytes()
    assert cloud.is_dense is dense


@pytest.mark.parametrize("length", range(9))
def test_every_frame_id_length_aligns_the_rest(length: int) -> None:
    """The frame_id's length moves everything after it by 0-3 bytes of padding."""
    points = np.zeros(3, dtype=[("x", "<f4"), ("i", "<f8"), ("c", "u1")])
    points["i"] = [1.5, -2.0, 3.25]
    frame_id = "abcdefgh"[:length]
    got = bytes(SerializedCloud.from_points(7, frame_id, points, is_dense=True).data)
    assert got == rosbags_bytes(7, frame_id, points, True)


def test_written_in_place_equals_serialising_a_copy() -> None:
    rng = np.random.default_rng(3)
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("id", "<u4")])
    points = np.zeros(100, dtype=dtype)
    for name in ("x", "y", "z"):
        points[name] = rng.normal(size=100)
    points["id"] = np.arange(100)
    points["z"][4] = np.nan
    cloud = SerializedCloud(1_700_000_000_123_456_789, "map", dtype, 100)
    assert cloud.points.shape == (100,) and cloud.points.flags.writeable
    for name in dtype.names or ():
        cloud.points[name] = points[name]
    cloud.is_dense = False
    assert bytes(cloud.data) == bytes(
        SerializedCloud.from_points(1_700_000_000_123_456_789, "map", points).data
    )  # is_dense=None finds the NaN
    assert bytes(cloud.data) == rosbags_bytes(1_700_000_000_123_456_789, "map", points, False)


def test_gaps_are_zero_and_other_byte_orders_are_converted() -> None:
    dtype = np.dtype(
        {"names": ["a", "b"], "formats": ["<u2", "<f4"], "offsets": [0, 4], "itemsize": 12}
    )
    cloud = SerializedCloud(0, "", dtype, 5)
    cloud.points["a"], cloud.points["b"] = 0xFFFF, 1.0
    raw = cloud.points.view(np.uint8).reshape(5, 12)
    assert not raw[:, 2:4].any() and not raw[:, 8:].any()
    big = np.zeros(4, dtype=[("v", ">f8"), ("n", ">i4")])
    big["v"], big["n"] = [1.0, 2.0, np.nan, 4.0], [1, -2, 3, -4]
    cloud = SerializedCloud.from_points(5, "cam", big)
    assert cloud.points.dtype == np.dtype([("v", "=f8"), ("n", "=i4")])
    assert cloud.is_dense is False
    assert bytes(cloud.data) == rosbags_bytes(5, "cam", big.astype(cloud.points.dtype), False)


def test_organised_and_empty_clouds() -> None:
    grid = np.zeros((3, 4), dtype=[("x", "<f4"), ("rgb", "u1", (3,))])
    grid["x"] = np.arange(12, dtype=np.float32).reshape(3, 4)
    cloud = SerializedCloud.from_points(9, "cam", grid)
    assert cloud.points.shape == (3, 4)
    msg = deserialize_message(bytes(cloud.data), PointCloud2)
    assert (msg.height, msg.width, msg.row_step) == (3, 4, 4 * 7)
    assert bytes(cloud.data) == rosbags_bytes(9, "cam", grid, True)
    assert np.array_equal(read_points(msg), grid)
    empty = np.zeros(0, dtype=[("x", "<f4")])
    cloud = SerializedCloud.from_points(9, "cam", empty)
    assert bytes(cloud.data) == rosbags_bytes(9, "cam", empty, True)
    assert (deserialize_message(bytes(cloud.data), PointCloud2).width, cloud.points.size) == (0, 0)


def test_the_stamp_is_split_as_header_stamp_is() -> None:
    for stamp in (0, 1, 999_999_999, 1_000_000_000, -1, -(2**31) * 10**9, 2**31 * 10**9 - 1):
        data = bytes(SerializedCloud(stamp, "", np.dtype([("x", "<f4")]), 0).data)
        sec, nanosec = struct.unpack_from("<iI", data, 4)
        assert sec * 1_000_000_000 + nanosec == stamp and 0 <= nanosec < 1_000_000_000


@pytest.mark.parametrize(
    ("call", "needle"),
    [
        (lambda: SerializedCloud(0, "a\0b", np.dtype([("x", "<f4")]), 1), "NUL"),
        (lambda: SerializedCloud(2**31 * 10**9, "", np.dtype([("x", "<f4")]), 1), "stamp"),
        (lambda: SerializedCloud(0, "", np.dtype([("x", "<f2")]), 1), "cannot carry"),
        (lambda: SerializedCloud(0, "", np.dtype([("x", "<c8")]), 1), "cannot carry"),
        (lambda: SerializedCloud(0, "", np.dtype("<f4"), 1), "structured"),
        (lambda: SerializedCloud(0, "", np.dtype([("x", "<f4")]), -1), "shape"),
        (lambda: SerializedCloud(0, "", np.dtype([("x", "<f4")]), (0, 3)), "shape"),
        (lambda: SerializedCloud(0, 5, np.dtype([("x", "<f4")]), 1), "frame_id must be a str"),
        (lambda: SerializedCloud.from_points(0, "", np.zeros(3), is_dense=True), "structured"),
        (
            lambda: SerializedCloud.from_points(0, "", np.zeros((1, 1, 1), "<f4,<f4")),
            "shape",
        ),
    ],
)
def test_bad_input_is_a_clear_error(call: Any, needle: str) -> None:
    with pytest.raises(PointCloudError, match=needle):
        call()


def test_msg_adapters_still_imports_neither_rclpy_nor_rosbags() -> None:
    code = (
        "import sys\n"
        "import msg_adapters\n"
        "assert 'SerializedCloud' in msg_adapters.__all__\n"
        "assert not any(m.split('.')[0] in ('rclpy', 'rosbags') for m in sys.modules)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
