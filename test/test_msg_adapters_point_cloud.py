"""Tests for msg_adapters: PointCloud2 <-> numpy and the matches schema, on both flavours.

Sections: smoke, round trips, hand-packed layouts (padding, offsets, big-endian, organized),
zero copy, writing, serialisation, malformed input, matches, the README example.
"""

from __future__ import annotations

import array
import re
import struct
import subprocess
import sys
import tracemalloc
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache, partial
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from msg_adapters import (
    DEFAULT_MAX_BYTES,
    POINTFIELD_DTYPES,
    AdapterError,
    Matches,
    MatchesError,
    PointCloudError,
    create_cloud,
    create_matches,
    read_matches,
    read_points,
)

REPO = Path(__file__).resolve().parents[1]

# struct format character of each PointField datatype: an oracle independent of the package.
STRUCT_CHAR = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}
SIZES = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}

FieldSpec = tuple[str, int, int, int]  # name, offset, datatype, count


@cache
def typestore() -> Typestore:
    return get_typestore(Stores.ROS2_JAZZY)


@dataclass(frozen=True)
class Flavour:
    """One message library: its classes and how it stores ``data``."""

    name: str
    cloud: Any
    field: Any
    header: Callable[[], Any]

    def message(
        self,
        fields: Sequence[FieldSpec],
        data: bytes,
        *,
        width: int,
        height: int = 1,
        point_step: int,
        row_step: int | None = None,
        is_bigendian: bool = False,
        is_dense: bool = True,
    ) -> Any:
        """Build a message by hand, bypassing create_cloud."""
        raw: Any
        if self.name == "rclpy":
            raw = array.array("B")
            raw.frombytes(data)
        else:
            raw = np.frombuffer(data, dtype=np.uint8).copy()
        return self.cloud(
            header=self.header(),
            height=height,
            width=width,
            fields=[self.field(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
            is_bigendian=is_bigendian,
            point_step=point_step,
            row_step=width * point_step if row_step is None else row_step,
            data=raw,
            is_dense=is_dense,
        )


def _rosbags_header() -> Any:
    types = typestore().types
    stamp = types["builtin_interfaces/msg/Time"](sec=12, nanosec=34)
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id="left_camera")


RCLPY = Flavour("rclpy", PointCloud2, PointField, lambda: Header(frame_id="left_camera"))


@cache
def rosbags_flavour() -> Flavour:
    types = typestore().types
    return Flavour(
        "rosbags",
        types["sensor_msgs/msg/PointCloud2"],
        types["sensor_msgs/msg/PointField"],
        _rosbags_header,
    )


@pytest.fixture(params=["rclpy", "rosbags"])
def flavour(request: pytest.FixtureRequest) -> Flavour:
    return RCLPY if request.param == "rclpy" else rosbags_flavour()


def data_bytes(msg: Any) -> bytes:
    return bytes(memoryview(msg.data).cast("B"))


def random_values(rng: np.random.Generator, dtype: np.dtype[Any], shape: tuple[int, ...]) -> Any:
    if dtype.kind == "f":
        return rng.normal(scale=1e3, size=shape).astype(dtype)
    info = np.iinfo(dtype)
    return rng.integers(info.min, info.max, size=shape, endpoint=True, dtype=dtype)


def pack_points(
    fields: Sequence[FieldSpec], rows: Sequence[Sequence[Any]], point_step: int, order: str = "<"
) -> bytes:
    """Pack points with struct; ``rows[i][j]`` is field j of point i (a list when count > 1)."""
    out = bytearray(b"\xab" * (point_step * len(rows)))  # 0xAB marks padding
    for i, row in enumerate(rows):
        for (_, offset, datatype, count), value in zip(fields, row, strict=True):
            values = value if count != 1 else [value]
            fmt = f"{order}{count}{STRUCT_CHAR[datatype]}"
            struct.pack_into(fmt, out, i * point_step + offset, *values)
    return bytes(out)


# --------------------------------------------------------------------------------------- smoke


def test_pointfield_dtypes_match_both_libraries() -> None:
    rosbags_field = rosbags_flavour().field
    names = ["INT8", "UINT8", "INT16", "UINT16", "INT32", "UINT32", "FLOAT32", "FLOAT64"]
    for name, struct_char in zip(names, "bBhHiIfd", strict=True):
        code = getattr(PointField, name)
        assert getattr(rosbags_field, name) == code
        assert POINTFIELD_DTYPES[code] == np.dtype(struct_char)
    assert sorted(POINTFIELD_DTYPES) == list(range(1, 9))


def test_errors_form_one_hierarchy() -> None:
    assert issubclass(AdapterError, ValueError)
    assert issubclass(PointCloudError, AdapterError)
    assert issubclass(MatchesError, PointCloudError)


def test_import_pulls_in_neither_rclpy_nor_rosbags() -> None:
    code = (
        "import sys\n"
        "for name in ('rclpy', 'rosbags', 'sensor_msgs', 'std_msgs'):\n"
        "    sys.modules[name] = None  # any import of them now fails\n"
        "import msg_adapters\n"
        "print(sorted(m for m in sys.modules if m.startswith(('rclpy', 'rosbags'))))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "['rclpy', 'rosbags']"  # only the blocking placeholders


# --------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("count", [1, 3])
@pytest.mark.parametrize("datatype", sorted(POINTFIELD_DTYPES))
def test_round_trip_every_datatype(flavour: Flavour, datatype: int, count: int) -> None:
    rng = np.random.default_rng(datatype * 10 + count)
    base = POINTFIELD_DTYPES[datatype]
    dtype = np.dtype([("a", base) if count == 1 else ("a", base, (count,)), ("b", np.float32)])
    points = np.zeros(7, dtype=dtype)
    points["a"] = random_values(rng, base, points["a"].shape)
    points["b"] = rng.normal(size=7)

    msg = create_cloud(flavour.header(), points, msg_class=flavour.cloud, field_class=flavour.field)
    back = read_points(msg)

    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ("a", 0, datatype, count),
        ("b", base.itemsize * count, 7, 1),
    ]
    assert back.shape == (7,)
    assert back["a"].shape == points["a"].shape
    np.testing.assert_array_equal(back["a"], points["a"])
    np.testing.assert_array_equal(back["b"], points["b"])


def test_round_trip_keeps_padding_and_offsets(flavour: Flavour) -> None:
    dtype = np.dtype(
        {
            "names": ["x", "y", "z", "intensity", "ring"],
            "formats": ["<f4", "<f4", "<f4", "<f4", "<u2"],
            "offsets": [0, 4, 8, 16, 20],
            "itemsize": 32,
        }
    )
    rng = np.random.default_rng(1)
    points = np.zeros(5, dtype=dtype)
    for name in ("x", "y", "z", "intensity"):
        points[name] = rng.normal(size=5)
    points["ring"] = rng.integers(0, 64, size=5)

    msg = create_cloud(flavour.header(), points, msg_class=flavour.cloud, field_class=flavour.field)
    back = read_points(msg)

    assert msg.point_step == 32
    assert [f.offset for f in msg.fields] == [0, 4, 8, 16, 20]
    assert back.dtype == dtype
    assert data_bytes(msg) == points.tobytes()


def test_round_trip_multidimensional_subarray_is_flattened(flavour: Flavour) -> None:
    points = np.zeros(2, dtype=[("cov", "<f8", (3, 3))])
    points["cov"] = np.arange(18.0).reshape(2, 3, 3)
    msg = create_cloud(flavour.header(), points, msg_class=flavour.cloud, field_class=flavour.field)
    assert msg.fields[0].count == 9
    np.testing.assert_array_equal(read_points(msg)["cov"], points["cov"].reshape(2, 9))


def test_empty_cloud_round_trips(flavour: Flavour) -> None:
    points = np.zeros(0, dtype=[("x", "<f4"), ("y", "<f4")])
    msg = create_cloud(flavour.header(), points, msg_class=flavour.cloud, field_class=flavour.field)
    assert (msg.height, msg.width, msg.row_step, msg.is_dense) == (1, 0, 0, True)
    back = read_points(msg)
    assert back.shape == (0,)
    assert back.dtype.names == ("x", "y")


def test_default_constructed_message_reads_as_empty(flavour: Flavour) -> None:
    msg = flavour.message([], b"", width=0, height=0, point_step=0, row_step=0)
    back = read_points(msg)
    assert back.shape == (0,)
    assert back.dtype.names == ()


# ------------------------------------------------------------------- hand-packed layouts


def test_reads_hand_packed_layout_with_padding(flavour: Flavour) -> None:
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("t", 16, 8, 1), ("rgb", 24, 2, 3)]
    rows = [(1.5, -2.0, 3.25, 1e9 + 0.5, [1, 2, 3]), (0.0, 7.0, -1.0, -2.5, [255, 0, 128])]
    msg = flavour.message(fields, pack_points(fields, rows, 28), width=2, point_step=28)

    back = read_points(msg)

    assert back.dtype.itemsize == 28
    for i, row in enumerate(rows):
        assert back[i]["x"] == row[0]
        assert back[i]["y"] == row[1]
        assert back[i]["z"] == row[2]
        assert back[i]["t"] == row[3]
        assert back[i]["rgb"].tolist() == row[4]


@pytest.mark.parametrize("datatype", sorted(POINTFIELD_DTYPES))
def test_reads_big_endian_without_touching_the_buffer(flavour: Flavour, datatype: int) -> None:
    rng = np.random.default_rng(datatype)
    size = SIZES[datatype]
    fields = [("pad", 0, 2, 1), ("a", 1, datatype, 1), ("b", 1 + size, datatype, 2)]
    point_step = 1 + 3 * size
    values = random_values(rng, POINTFIELD_DTYPES[datatype], (4, 3)).tolist()
    rows = [(i, v[0], v[1:]) for i, v in enumerate(values)]
    msg = flavour.message(
        fields,
        pack_points(fields, rows, point_step, ">"),
        width=4,
        point_step=point_step,
        is_bigendian=True,
    )
    before = data_bytes(msg)

    back = read_points(msg)
    as_native = back.astype(back.dtype.newbyteorder("="))

    if size > 1:
        assert back.dtype["a"].byteorder == ">"
    assert back["a"].tolist() == [v[0] for v in values]
    assert back["b"].tolist() == [v[1:] for v in values]
    np.testing.assert_array_equal(as_native["b"], back["b"])
    assert data_bytes(msg) == before


def test_reads_organized_cloud_with_row_padding(flavour: Flavour) -> None:
    fields = [("x", 0, 7, 1), ("label", 4, 6, 1)]
    height, width, point_step, row_step = 3, 4, 8, 4 * 8 + 5
    payload = b"".join(
        pack_points(fields, [(10.0 * r + c, 100 * r + c) for c in range(width)], point_step)
        + b"\xee" * (row_step - width * point_step)
        for r in range(height)
    )
    msg = flavour.message(
        fields, payload, width=width, height=height, point_step=point_step, row_step=row_step
    )

    back = read_points(msg)

    assert back.shape == (height, width)
    assert back.strides == (row_step, point_step)
    np.testing.assert_array_equal(back["x"], 10.0 * np.arange(3)[:, None] + np.arange(4))
    np.testing.assert_array_equal(back["label"], 100 * np.arange(3)[:, None] + np.arange(4))


def test_unorganized_cloud_may_have_a_longer_row(flavour: Flavour) -> None:
    fields = [("x", 0, 7, 1)]
    payload = pack_points(fields, [(1.0,), (2.0,)], 4) + b"\x00" * 3
    msg = flavour.message(fields, payload, width=2, point_step=4, row_step=11)
    np.testing.assert_array_equal(read_points(msg)["x"], [1.0, 2.0])


def test_create_cloud_organized_round_trip(flavour: Flavour) -> None:
    rng = np.random.default_rng(3)
    points = np.zeros((4, 6), dtype=[("x", "<f4"), ("i", "<u2")])
    points["x"] = rng.normal(size=(4, 6))
    points["i"] = rng.integers(0, 1000, size=(4, 6))
    fortran = np.asfortranarray(points)

    msg = create_cloud(
        flavour.header(), fortran, msg_class=flavour.cloud, field_class=flavour.field
    )
    back = read_points(msg)

    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (4, 6, 6, 36)
    assert back.shape == (4, 6)
    np.testing.assert_array_equal(back, points)


# ----------------------------------------------------------------------------------- zero copy


def test_read_points_is_a_read_only_view_on_msg_data(flavour: Flavour) -> None:
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1)]
    msg = flavour.message(fields, pack_points(fields, [(1.0, 2.0)] * 10, 8), width=10, point_step=8)
    back = read_points(msg)
    buffer = np.frombuffer(msg.data, dtype=np.uint8)
    assert np.shares_memory(back, buffer)
    assert not back.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        back["x"][0] = 5.0


def test_read_points_is_zero_copy_for_bytes_and_memoryview() -> None:
    payload = pack_points([("x", 0, 8, 1)], [(0.5,), (1.5,)], 8)
    for data in (payload, memoryview(payload), bytearray(payload)):
        msg = SimpleNamespace(
            height=1,
            width=2,
            point_step=8,
            row_step=16,
            is_bigendian=False,
            is_dense=True,
            fields=[SimpleNamespace(name="x", offset=0, datatype=8, count=1)],
            data=data,
        )
        back = read_points(msg)
        assert np.shares_memory(back, np.frombuffer(data, dtype=np.uint8))
        np.testing.assert_array_equal(back["x"], [0.5, 1.5])


def test_read_points_accepts_other_ndarray_buffers() -> None:
    payload = np.frombuffer(pack_points([("x", 0, 7, 1)], [(0.5,), (1.5,)], 4), np.float32)
    strided = np.zeros(16, np.uint8)
    strided[::2] = np.frombuffer(payload.tobytes(), np.uint8)
    for data, shared in ((payload, True), (strided[::2], False)):
        msg = SimpleNamespace(
            height=1,
            width=2,
            point_step=4,
            row_step=8,
            is_bigendian=False,
            is_dense=True,
            fields=[SimpleNamespace(name="x", offset=0, datatype=7, count=1)],
            data=data,
        )
        back = read_points(msg)
        np.testing.assert_array_equal(back["x"], [0.5, 1.5])
        assert np.shares_memory(back, data) is shared  # a strided buffer has to be copied


def test_read_points_is_zero_copy_on_a_deserialized_rosbags_message() -> None:
    rosbags = rosbags_flavour()
    points = np.zeros(3, dtype=[("x", "<f4")])
    points["x"] = [1, 2, 3]
    msg = create_cloud(rosbags.header(), points, msg_class=rosbags.cloud, field_class=rosbags.field)
    raw = typestore().serialize_cdr(msg, msg.__msgtype__)
    back_msg: Any = typestore().deserialize_cdr(raw, msg.__msgtype__)
    back = read_points(back_msg)
    assert np.shares_memory(back, back_msg.data)
    np.testing.assert_array_equal(back["x"], [1, 2, 3])


# ------------------------------------------------------------------------------------- writing


def test_create_cloud_leaves_input_untouched_and_unshared(flavour: Flavour) -> None:
    rng = np.random.default_rng(4)
    points = np.zeros(50, dtype=[("x", ">f4"), ("n", ">u4"), ("c", "u1", (3,))])
    points["x"] = rng.normal(size=50)
    points["n"] = rng.integers(0, 2**32, size=50)
    before = points.tobytes()
    writeable = points.flags.writeable

    msg = create_cloud(flavour.header(), points, msg_class=flavour.cloud, field_class=flavour.field)

    assert points.tobytes() == before
    assert points.dtype["x"].byteorder == ">"
    assert points.flags.writeable == writeable
    assert msg.is_bigendian == (sys.byteorder == "big")
    back = read_points(msg)
    assert back.dtype["x"].isnative
    np.testing.assert_array_equal(back, points)  # values equal despite the byte-order change
    assert not np.shares_memory(np.frombuffer(msg.data, np.uint8), points)


def test_create_cloud_native_contiguous_input_is_not_shared(flavour: Flavour) -> None:
    points = np.zeros(8, dtype=[("x", "<f8")])
    msg = create_cloud(flavour.header(), points, msg_class=flavour.cloud, field_class=flavour.field)
    points["x"] = 1.0
    np.testing.assert_array_equal(read_points(msg)["x"], 0.0)


def test_create_cloud_copy_false_views_native_input_in_rosbags_only(flavour: Flavour) -> None:
    points = np.zeros(8, dtype=[("x", "<f8"), ("n", "<u2")])
    points["x"] = np.arange(8)
    msg = create_cloud(
        flavour.header(), points, msg_class=flavour.cloud, field_class=flavour.field, copy=False
    )
    shared = np.shares_memory(np.frombuffer(msg.data, np.uint8), points)
    assert shared == (flavour.name == "rosbags")  # rclpy messages always own their bytes
    np.testing.assert_array_equal(read_points(msg), points)
    swapped = points.astype([("x", ">f8"), ("n", "<u2")])  # not native: converted, so a copy
    msg = create_cloud(
        flavour.header(), swapped, msg_class=flavour.cloud, field_class=flavour.field, copy=False
    )
    assert not np.shares_memory(np.frombuffer(msg.data, np.uint8), swapped)
    np.testing.assert_array_equal(read_points(msg)["x"], np.arange(8))


def test_create_cloud_data_type_per_flavour(flavour: Flavour) -> None:
    points = np.zeros(4, dtype=[("x", "<f4")])
    msg = create_cloud(flavour.header(), points, msg_class=flavour.cloud, field_class=flavour.field)
    if flavour.name == "rclpy":
        assert type(msg.data) is array.array
        assert msg.data.typecode == "B"
    else:
        assert type(msg.data) is np.ndarray
        assert msg.data.dtype == np.uint8
    assert len(msg.data) == 16


def test_create_cloud_of_a_strided_view(flavour: Flavour) -> None:
    points = np.zeros(10, dtype=[("x", "<f4"), ("y", "<f4")])
    points["x"] = np.arange(10)
    msg = create_cloud(
        flavour.header(), points[::3], msg_class=flavour.cloud, field_class=flavour.field
    )
    np.testing.assert_array_equal(read_points(msg)["x"], [0, 3, 6, 9])


@pytest.mark.parametrize(
    ("x", "given", "expected"),
    [
        ([1.0, 2.0], None, True),
        ([1.0, np.nan], None, False),
        ([1.0, np.nan], True, True),
        ([1.0, 2.0], False, False),
    ],
)
def test_is_dense(flavour: Flavour, x: list[float], given: bool | None, expected: bool) -> None:
    points = np.zeros(2, dtype=[("x", "<f4"), ("count", "<u1")])
    points["x"] = x
    msg = create_cloud(
        flavour.header(),
        points,
        msg_class=flavour.cloud,
        field_class=flavour.field,
        is_dense=given,
    )
    assert msg.is_dense is expected


def test_is_dense_sees_nan_in_a_subarray(flavour: Flavour) -> None:
    points = np.zeros(3, dtype=[("xyz", "<f8", (3,))])
    points["xyz"][2, 1] = np.nan
    msg = create_cloud(flavour.header(), points, msg_class=flavour.cloud, field_class=flavour.field)
    assert msg.is_dense is False


# ------------------------------------------------------------------------------- serialisation


def test_rosbags_cdr_round_trip_of_created_cloud() -> None:
    rosbags = rosbags_flavour()
    rng = np.random.default_rng(5)
    points = np.zeros((2, 3), dtype=[("x", "<f4"), ("y", "<f8"), ("id", "<u4")])
    points["x"], points["y"] = rng.normal(size=(2, 3)), rng.normal(size=(2, 3))
    points["id"] = np.arange(6).reshape(2, 3)
    msg = create_cloud(rosbags.header(), points, msg_class=rosbags.cloud, field_class=rosbags.field)

    raw = typestore().serialize_cdr(msg, msg.__msgtype__)
    back_msg: Any = typestore().deserialize_cdr(raw, msg.__msgtype__)

    assert back_msg.header.frame_id == "left_camera"
    assert (back_msg.height, back_msg.width) == (2, 3)
    np.testing.assert_array_equal(read_points(back_msg), points)


def test_rclpy_serialization_round_trip_of_created_cloud() -> None:
    from rclpy.serialization import deserialize_message, serialize_message

    points = np.zeros(4, dtype=[("u", "<i2"), ("v", "<f4", (2,))])
    points["u"] = [-3, 0, 7, 32767]
    points["v"] = np.arange(8.0).reshape(4, 2)
    msg = create_cloud(RCLPY.header(), points, msg_class=PointCloud2, field_class=PointField)

    back_msg = deserialize_message(serialize_message(msg), PointCloud2)

    np.testing.assert_array_equal(read_points(back_msg), points)


# ---------------------------------------------------------------------------- malformed input

XYZ = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]


def rosbags_msg(**overrides: Any) -> Any:
    """Build a valid 2-point xyz cloud as a rosbags dataclass, then override attributes."""
    rosbags = rosbags_flavour()
    msg = rosbags.message(XYZ, bytes(24), width=2, point_step=12)
    for key, value in overrides.items():
        setattr(msg, key, value)
    return msg


def fields_of(*specs: tuple[Any, ...]) -> list[Any]:
    return [rosbags_flavour().field(name=n, offset=o, datatype=d, count=c) for n, o, d, c in specs]


MALFORMED: dict[str, tuple[dict[str, Any], str]] = {
    "datatype 0": (dict(fields=fields_of(("x", 0, 0, 1))), r"field 'x' has datatype 0.*1\.\.8"),
    "datatype 9": (dict(fields=fields_of(("x", 0, 9, 1))), r"datatype 9, outside .*1\.\.8"),
    "datatype not int": (dict(fields=fields_of(("x", 0, "f4", 1))), r"'x' datatype must be an"),
    "past point end": (
        dict(fields=fields_of(("x", 0, 7, 1), ("z", 8, 8, 1))),
        r"field 'z' \(FLOAT64 x 1 at offset 8\) ends at byte 16.*point_step = 12",
    ),
    "count past end": (dict(fields=fields_of(("xyz", 0, 7, 4))), r"'xyz'.*ends at byte 16"),
    "data short": (
        dict(data=np.zeros(23, np.uint8)),
        r"data holds 23 bytes but row_step \* height = 24 \* 1 = 24",
    ),
    "data long": (dict(data=np.zeros(30, np.uint8)), r"data holds 30 bytes .* = 24 bytes"),
    "row_step small": (
        dict(row_step=20),
        r"row_step 20 is smaller than width \* point_step = 2 \* 12 = 24",
    ),
    "height 0": (dict(height=0), r"height is 0 but width is 2"),
    "width 0 organized": (dict(width=0, height=3, row_step=0), r"width is 0 but height is 3"),
    "point_step 0": (dict(fields=[], point_step=0, row_step=0), r"point_step is 0"),
    "negative width": (dict(width=-1), r"width must be >= 0, got -1"),
    "float height": (dict(height=1.0), r"height must be an integer, got float"),
    "bool point_step": (dict(point_step=True), r"point_step must be an integer, got bool"),
    "duplicate name": (
        dict(fields=fields_of(("x", 0, 7, 1), ("x", 4, 7, 1))),
        r"field 'x' appears more than once",
    ),
    "empty name": (dict(fields=fields_of(("", 0, 7, 1))), r"fields\[0\]\.name must be a non-empty"),
    "negative offset": (dict(fields=fields_of(("x", -4, 7, 1))), r"'x' offset must be >= 0"),
    "fields not a list": (dict(fields=7), r"fields must be a sequence of PointField, got int"),
    "field lacks datatype": (
        dict(fields=[SimpleNamespace(name="x", offset=0, count=1)]),
        r"fields\[0\] \(SimpleNamespace\) has no attribute 'datatype'",
    ),
    "data not bytes": (dict(data=[0] * 24), r"data must be a bytes-like buffer.*got list"),
    "huge width": (dict(width=2**40), r"width=1099511627776.*more than the limit of 2147483648"),
    "huge point_step": (dict(width=0, point_step=2**40), r"point_step=1099511627776.*i\.e\. 1099"),
    "is_bigendian not bool": (dict(is_bigendian="yes"), r"is_bigendian must be a bool, got str"),
    "huge everything": (
        dict(width=2**32 - 1, height=2**32 - 1, point_step=2**32 - 1, row_step=2**32 - 1),
        r"more than the limit",
    ),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_cloud_raises_point_cloud_error(case: str) -> None:
    overrides, pattern = MALFORMED[case]
    msg = rosbags_msg(**overrides)
    with pytest.raises(PointCloudError, match=pattern) as info:
        read_points(msg)
    assert type(info.value) is PointCloudError


def test_missing_message_attribute() -> None:
    with pytest.raises(PointCloudError, match=r"has no attribute 'height'"):
        read_points(SimpleNamespace(width=1))


def test_huge_claim_fails_before_allocating() -> None:
    msg = rosbags_msg(width=2**40, row_step=2**40 * 12)
    tracemalloc.start()
    try:
        with pytest.raises(PointCloudError, match="max_bytes"):
            read_points(msg)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1_000_000


def test_max_bytes_is_configurable() -> None:
    msg = rosbags_msg()
    assert read_points(msg, max_bytes=24).shape == (2,)
    with pytest.raises(PointCloudError, match=r"24 bytes, more than the limit of 23 bytes"):
        read_points(msg, max_bytes=23)
    with pytest.raises(PointCloudError, match="max_bytes must be a positive integer"):
        read_points(msg, max_bytes=0)
    assert DEFAULT_MAX_BYTES == 2**31


def test_rclpy_message_with_short_data() -> None:
    msg = RCLPY.message(XYZ, bytes(20), width=2, point_step=12, row_step=24)
    with pytest.raises(PointCloudError, match=r"data holds 20 bytes .* 24 bytes"):
        read_points(msg)


@pytest.mark.parametrize(
    ("points", "pattern"),
    [
        (np.zeros((2, 3), np.float32), r"structured array .*got ndarray of dtype float32"),
        ([(1.0, 2.0)], r"structured array .*got list"),
        (np.zeros((1, 2, 3), [("x", "<f4")]), r"shape \(N,\) or \(H, W\), got shape \(1, 2, 3\)"),
        (np.zeros(3, [("ok", "<f4"), ("flag", "?")]), r"field 'flag' has dtype bool"),
        (np.zeros(3, [("t", "<i8")]), r"field 't' has dtype int64.*cast it"),
        (np.zeros(3, [("h", "<f2")]), r"field 'h' has dtype float16"),
        (np.zeros(3, [("s", [("a", "<f4")])]), r"field 's' is itself a structured dtype"),
        (np.zeros(3, np.dtype([])), r"itemsize 0"),
        (np.zeros((0, 4), [("x", "<f4")]), r"at least one row and column, got shape \(0, 4\)"),
        (np.zeros((3, 0), [("x", "<f4")]), r"at least one row and column, got shape \(3, 0\)"),
    ],
)
def test_create_cloud_rejects_bad_points(flavour: Flavour, points: Any, pattern: str) -> None:
    with pytest.raises(PointCloudError, match=pattern):
        create_cloud(flavour.header(), points, msg_class=flavour.cloud, field_class=flavour.field)


def test_create_cloud_rejects_mixed_flavours() -> None:
    points = np.zeros(2, dtype=[("x", "<f4")])
    with pytest.raises(PointCloudError, match="different message libraries"):
        create_cloud(
            RCLPY.header(), points, msg_class=PointCloud2, field_class=rosbags_flavour().field
        )


@pytest.mark.parametrize("header_flavour", ["rclpy", "rosbags"])
def test_create_cloud_rejects_header_of_the_other_flavour(header_flavour: str) -> None:
    points = np.zeros(2, dtype=[("x", "<f4")])
    header = RCLPY.header() if header_flavour == "rclpy" else _rosbags_header()
    target = rosbags_flavour() if header_flavour == "rclpy" else RCLPY
    with pytest.raises(PointCloudError, match=r"header is a .*Header, which does not match"):
        create_cloud(header, points, msg_class=target.cloud, field_class=target.field)


def test_create_cloud_wraps_constructor_errors() -> None:
    rosbags = rosbags_flavour()
    points = np.zeros(2, dtype=[("x", "<f4")])
    with pytest.raises(PointCloudError, match=r"cannot build .*PointField.*header") as info:
        create_cloud(rosbags.header(), points, msg_class=rosbags.field, field_class=rosbags.field)
    assert isinstance(info.value.__cause__, TypeError)


def test_create_cloud_with_checked_rclpy_fields() -> None:
    points = np.zeros(3, dtype=[("x", "<f4")])
    points["x"] = [1, 2, 3]
    msg = create_cloud(
        RCLPY.header(),
        points,
        msg_class=partial(PointCloud2, check_fields=True),
        field_class=partial(PointField, check_fields=True),
    )
    assert type(msg.data) is array.array
    np.testing.assert_array_equal(read_points(msg)["x"], [1, 2, 3])


# ------------------------------------------------------------------------------------ matches


@pytest.mark.parametrize("coord_dtype", [np.float32, np.float64])
def test_matches_round_trip_carries_extra_fields(flavour: Flavour, coord_dtype: type) -> None:
    rng = np.random.default_rng(6)
    x0 = rng.uniform(0, 640, size=(9, 2))
    x1 = x0 - [rng.uniform(5, 50), 0.0]
    extra = np.zeros(9, dtype=[("id", "<u4"), ("score", "<f4"), ("desc", "u1", (4,))])
    extra["id"] = rng.permutation(9) + 100
    extra["score"] = rng.uniform(size=9)
    extra["desc"] = rng.integers(0, 256, size=(9, 4))
    x0_before, extra_before = x0.copy(), extra.copy()

    msg = create_matches(
        flavour.header(),
        x0,
        x1,
        extra,
        msg_class=flavour.cloud,
        field_class=flavour.field,
        dtype=coord_dtype,
    )
    matches = read_matches(msg)

    code = 7 if coord_dtype is np.float32 else 8
    assert [(f.name, f.datatype, f.count) for f in msg.fields] == [
        ("u0", code, 1),
        ("v0", code, 1),
        ("u1", code, 1),
        ("v1", code, 1),
        ("id", 6, 1),
        ("score", 7, 1),
        ("desc", 2, 4),
    ]
    assert msg.height == 1
    assert isinstance(matches, Matches)
    assert matches.x0.dtype == np.float64
    assert matches.x0.shape == matches.x1.shape == (9, 2)
    np.testing.assert_array_equal(matches.x0, x0.astype(coord_dtype))
    np.testing.assert_array_equal(matches.x1, x1.astype(coord_dtype))
    assert matches.extra.dtype.names == ("id", "score", "desc")
    assert matches.extra.dtype["desc"] == np.dtype(("u1", (4,)))
    for name in ("id", "score", "desc"):
        np.testing.assert_array_equal(matches.extra[name], extra[name])
    assert np.shares_memory(matches.extra, np.frombuffer(msg.data, np.uint8))
    np.testing.assert_array_equal(x0, x0_before)
    np.testing.assert_array_equal(extra, extra_before)


def test_matches_without_extra(flavour: Flavour) -> None:
    x = np.array([[1, 2], [3, 4]])  # integer pixels are accepted
    msg = create_matches(
        flavour.header(), x, x + 1, msg_class=flavour.cloud, field_class=flavour.field
    )
    matches = read_matches(msg)
    assert matches.extra.shape == (2,)
    assert matches.extra.dtype.names == ()
    np.testing.assert_array_equal(matches.x1, [[2, 3], [4, 5]])


def test_matches_nan_makes_cloud_not_dense(flavour: Flavour) -> None:
    x = np.array([[1.0, np.nan]])
    msg = create_matches(flavour.header(), x, x, msg_class=flavour.cloud, field_class=flavour.field)
    assert msg.is_dense is False
    assert np.isnan(read_matches(msg).x0[0, 1])


def test_reads_hand_packed_big_endian_matches(flavour: Flavour) -> None:
    fields = [
        ("id", 0, 6, 1),
        ("v1", 4, 8, 1),
        ("u0", 12, 7, 1),
        ("v0", 16, 7, 1),
        ("u1", 20, 8, 1),
    ]
    rows = [(7, 10.25, 1.5, 2.5, 3.75), (8, -1.0, 100.0, 200.0, 300.0)]
    msg = flavour.message(
        fields, pack_points(fields, rows, 32, ">"), width=2, point_step=32, is_bigendian=True
    )
    before = data_bytes(msg)

    matches = read_matches(msg)

    np.testing.assert_array_equal(matches.x0, [[1.5, 2.5], [100.0, 200.0]])
    np.testing.assert_array_equal(matches.x1, [[3.75, 10.25], [300.0, -1.0]])
    assert matches.extra["id"].tolist() == [7, 8]
    assert data_bytes(msg) == before


MATCH_XY = [("u0", 0, 7, 1), ("v0", 4, 7, 1), ("u1", 8, 7, 1), ("v1", 12, 7, 1)]


@pytest.mark.parametrize(
    ("fields", "viewed"),
    [
        (MATCH_XY, True),  # side by side: ``pixels`` views them
        ([("id", 0, 6, 1), *[(n, o + 4, 7, 1) for n, o, _, _ in MATCH_XY]], True),
        ([(n, 2 * o + 8, 8, 1) for n, o, _, _ in MATCH_XY], True),  # FLOAT64 after 8 bytes
        ([("u0", 0, 7, 1), ("v0", 4, 7, 1), ("u1", 12, 7, 1), ("v1", 16, 7, 1)], False),  # gap
        ([("u0", 0, 7, 1), ("u1", 4, 7, 1), ("v0", 8, 7, 1), ("v1", 12, 7, 1)], False),  # order
        ([("u0", 0, 7, 1), ("v0", 4, 7, 1), ("u1", 8, 8, 1), ("v1", 16, 8, 1)], False),  # types
    ],
)
@pytest.mark.parametrize("byte_order", ["<", ">"])
def test_matches_in_any_field_layout_read_the_same_pixels(
    flavour: Flavour, fields: list[tuple[str, int, int, int]], viewed: bool, byte_order: str
) -> None:
    rng = np.random.default_rng(11)
    n = 7
    pixels = np.round(rng.uniform(-50, 700, (n, 4)), 2).astype(np.float32).astype(np.float64)
    column = {"u0": 0, "v0": 1, "u1": 2, "v1": 3}
    rows = [
        tuple(7 + i if name == "id" else pixels[i, column[name]] for name, *_ in fields)
        for i in range(n)
    ]
    step = 40
    msg = flavour.message(
        fields,
        pack_points(fields, rows, step, byte_order),
        width=n,
        point_step=step,
        is_bigendian=byte_order == ">",
    )
    before = data_bytes(msg)
    buffer = np.frombuffer(memoryview(msg.data).cast("B"), np.uint8)

    matches = read_matches(msg)

    # ``pixels`` views u0, v0, u1, v1 in the message (native byte order only) ...
    view = matches.pixels
    if viewed and byte_order == "<":
        assert view is not None and view.shape == (n, 4) and not view.flags.writeable
        assert np.shares_memory(view, buffer)
        np.testing.assert_array_equal(view, pixels)
    else:
        assert view is None
    # ... and x0, x1 are the same values, cast into fresh float64 arrays, in any layout.
    np.testing.assert_array_equal(matches.x0, pixels[:, :2])
    np.testing.assert_array_equal(matches.x1, pixels[:, 2:])
    assert matches.x0.dtype == matches.x1.dtype == np.float64
    assert matches.x0.flags.c_contiguous and matches.x1.flags.c_contiguous
    assert not np.shares_memory(matches.x0, buffer)
    assert matches.x0 is matches.x0  # cast once
    with pytest.raises(AttributeError):
        matches.x0 = pixels[:, :2]  # type: ignore[misc]
    assert data_bytes(msg) == before


@pytest.mark.parametrize(
    ("fields", "height", "pattern"),
    [
        (MATCH_XY[:3], 1, r"missing field\(s\) \['v1'\]; fields present: \['u0', 'v0', 'u1'\]"),
        ([("u0", 0, 6, 1), *MATCH_XY[1:]], 1, r"'u0' must be FLOAT32 or FLOAT64.*got UINT32"),
        ([("u0", 0, 7, 1), ("v0", 4, 7, 3)], 1, r"missing field"),
        ([*MATCH_XY[:3], ("v1", 12, 7, 2)], 1, r"'v1' must be .*count 1, got FLOAT32 x 2"),
        (MATCH_XY, 2, r"must have height 1 .*got height 2"),
        (MATCH_XY, 0, r"malformed matches cloud: height is 0"),
        ([*MATCH_XY[:3], ("v1", 14, 7, 1)], 1, r"malformed matches cloud: .*'v1'.*point_step"),
    ],
)
def test_malformed_matches(
    flavour: Flavour, fields: list[FieldSpec], height: int, pattern: str
) -> None:
    point_step = 16 if fields[-1] == ("v1", 14, 7, 1) else 20
    msg = flavour.message(
        fields,
        bytes(point_step * 2 * max(height, 1)),
        width=2,
        height=max(height, 1),
        point_step=point_step,
    )
    if height == 0:
        msg.height = 0
    with pytest.raises(MatchesError, match=pattern):
        read_matches(msg)


@pytest.mark.parametrize(
    ("x0", "x1", "extra", "kwargs", "pattern"),
    [
        (np.zeros((3, 2)), np.zeros((4, 2)), None, {}, r"same shape, got \(3, 2\) and \(4, 2\)"),
        (np.zeros((3, 3)), np.zeros((3, 3)), None, {}, r"x0 must have shape \(N, 2\), got \(3, 3"),
        (np.zeros(2), np.zeros(2), None, {}, r"x0 must have shape \(N, 2\), got \(2,\)"),
        (np.zeros((1, 2), complex), np.zeros((1, 2)), None, {}, r"x0 must hold real numbers"),
        (np.zeros((1, 2)), np.zeros((1, 2)), None, {"dtype": np.float16}, r"float32 or float64"),
        (np.zeros((1, 2)), np.zeros((1, 2)), None, {"dtype": "nonsense"}, r"float32 or float64"),
        ([[1.0, 2.0], [3.0]], np.zeros((2, 2)), None, {}, r"x0 must be an array of shape"),
        (np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(2, [("id", "<u4")]), {}, r"shape \(1,\)"),
        (np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(1), {}, r"extra must be a numpy structured"),
        (np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(1, [("u1", "<f4")]), {}, r"\['u1'\]"),
        (np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(1, [("t", "<i8")]), {}, r"'t' has dtype"),
    ],
)
def test_create_matches_rejects_bad_input(
    flavour: Flavour, x0: Any, x1: Any, extra: Any, kwargs: dict[str, Any], pattern: str
) -> None:
    with pytest.raises(MatchesError, match=pattern):
        create_matches(
            flavour.header(),
            x0,
            x1,
            extra,
            msg_class=flavour.cloud,
            field_class=flavour.field,
            **kwargs,
        )


# ----------------------------------------------------------------------------- README example


def test_matches_schema_example_runs() -> None:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    section = readme.split("## Message schema", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.DOTALL)
    assert len(blocks) == 2  # reading matches, then a cloud built serialised (same namespace)
    namespace: dict[str, Any] = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    matches = namespace["matches"]
    np.testing.assert_allclose(matches.x0, namespace["x0"], rtol=1e-6)
    np.testing.assert_allclose(matches.x1, namespace["x1"], rtol=1e-6)
    assert matches.extra.dtype.names == namespace["extra"].dtype.names
    exec(compile(blocks[1], "README.md", "exec"), namespace)
    from rclpy.serialization import deserialize_message

    header = Header(frame_id="left_camera_optical_frame")
    header.stamp.sec = 1_700_000_000
    expected = create_cloud(
        header, namespace["points"], msg_class=PointCloud2, field_class=PointField
    )
    assert deserialize_message(namespace["data"], PointCloud2) == expected
