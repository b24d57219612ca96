"""Property tests for msg_adapters.read_points: random layouts, random bytes, garbage headers.

Invariants: malformed input raises an AdapterError and nothing else; a well-formed cloud reads
back exactly what struct unpacks from its bytes; create_cloud(read_points(msg)) preserves values.
"""

from __future__ import annotations

import struct
from types import SimpleNamespace
from typing import Any

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from msg_adapters import AdapterError, create_cloud, read_matches, read_points

STRUCT_CHAR = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}
SIZES = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}


class Field(SimpleNamespace):
    """A duck-typed PointField."""


class Cloud(SimpleNamespace):
    """A duck-typed PointCloud2 (neither library validates anything here)."""


# Sizes: mostly plausible small integers, sometimes huge, negative or not integers at all.
sizes = st.one_of(
    st.integers(0, 40),
    st.integers(-3, 2**64),
    st.sampled_from([None, 1.0, "8", True, b"\x01", [4]]),
)
garbage_fields = st.one_of(
    st.lists(
        st.builds(
            Field,
            name=st.one_of(
                st.sampled_from(["x", "y", "u0", "v0", "u1", "v1"]), st.text(max_size=3), st.none()
            ),
            offset=sizes,
            datatype=st.one_of(st.integers(-1, 10), st.sampled_from([None, 7.0, "7"])),
            count=sizes,
        ),
        max_size=4,
    ),
    st.sampled_from([None, 3, "xyz", [object()]]),
)
garbage_data = st.one_of(
    st.binary(max_size=200), st.sampled_from([None, 12, "abc", [1, 2, 3], object()])
)


@given(
    height=sizes,
    width=sizes,
    point_step=sizes,
    row_step=sizes,
    fields=garbage_fields,
    data=garbage_data,
    is_bigendian=st.one_of(st.booleans(), st.sampled_from([0, None, "no", np.zeros(2)])),
)
def test_garbage_clouds_raise_only_adapter_errors(
    height: Any,
    width: Any,
    point_step: Any,
    row_step: Any,
    fields: Any,
    data: Any,
    is_bigendian: Any,
) -> None:
    msg = Cloud(
        height=height,
        width=width,
        point_step=point_step,
        row_step=row_step,
        fields=fields,
        data=data,
        is_bigendian=is_bigendian,
        is_dense=False,
    )
    try:
        points = read_points(msg)
    except AdapterError:
        pass
    else:
        expected_shape = (width,) if height <= 1 else (height, width)
        assert points.shape == expected_shape
        assert points.dtype.itemsize == point_step
        assert len(data) == row_step * height
    try:
        read_matches(msg)
    except AdapterError:
        pass


@st.composite
def valid_clouds(draw: st.DrawFn) -> tuple[Cloud, list[tuple[str, int, int, int]]]:
    """Draw a well-formed cloud: random fields, gaps, padding, byte order and payload."""
    specs: list[tuple[str, int, int, int]] = []
    offset = 0
    for index in range(draw(st.integers(1, 5))):
        offset += draw(st.integers(0, 3))  # gap
        datatype = draw(st.integers(1, 8))
        count = draw(st.integers(1, 3))
        specs.append((f"f{index}", offset, datatype, count))
        offset += SIZES[datatype] * count
    point_step = offset + draw(st.integers(0, 4))
    height = draw(st.integers(1, 3))
    width = draw(st.integers(0 if height == 1 else 1, 4))
    row_step = width * point_step + draw(st.integers(0, 5))
    data = draw(st.binary(min_size=row_step * height, max_size=row_step * height))
    msg = Cloud(
        height=height,
        width=width,
        point_step=point_step,
        row_step=row_step,
        fields=[Field(name=n, offset=o, datatype=d, count=c) for n, o, d, c in specs],
        data=data,
        is_bigendian=draw(st.booleans()),
        is_dense=False,
    )
    return msg, specs


@given(valid_clouds())
def test_valid_clouds_read_what_struct_unpacks(
    cloud: tuple[Cloud, list[tuple[str, int, int, int]]],
) -> None:
    msg, specs = cloud
    points = read_points(msg)
    grid = points.reshape(msg.height, msg.width) if msg.height == 1 else points
    order = ">" if msg.is_bigendian else "<"
    for row in range(msg.height):
        for col in range(msg.width):
            start = row * msg.row_step + col * msg.point_step
            for name, offset, datatype, count in specs:
                fmt = f"{order}{count}{STRUCT_CHAR[datatype]}"
                expected = struct.unpack_from(fmt, msg.data, start + offset)
                got = np.atleast_1d(grid[row, col][name])
                np.testing.assert_array_equal(got, np.array(expected))


@given(valid_clouds())
def test_create_cloud_preserves_values(
    cloud: tuple[Cloud, list[tuple[str, int, int, int]]],
) -> None:
    msg, _ = cloud
    points = read_points(msg)
    rebuilt = create_cloud(None, points, msg_class=Cloud, field_class=Field)
    again = read_points(rebuilt)
    assert again.shape == points.shape
    assert rebuilt.row_step == rebuilt.width * rebuilt.point_step
    for name in points.dtype.names or ():
        # Compare bit patterns so that NaN payloads count too.
        native = points[name].astype(points.dtype[name].base.newbyteorder("="))
        assert again[name].tobytes() == native.tobytes()


@given(
    valid_clouds(),
    st.sampled_from(
        ["height", "width", "point_step", "row_step", "data", "offset", "datatype", "count", "name"]
    ),
    st.one_of(sizes, garbage_data, st.text(max_size=2)),
)
def test_corrupted_valid_clouds_raise_only_adapter_errors(
    cloud: tuple[Cloud, list[tuple[str, int, int, int]]], attribute: str, value: Any
) -> None:
    msg, _ = cloud
    if attribute in ("offset", "datatype", "count", "name"):
        setattr(msg.fields[-1], attribute, value)
    else:
        setattr(msg, attribute, value)
    try:
        points = read_points(msg)
    except AdapterError:
        return
    assert points.dtype.itemsize == msg.point_step
    assert np.shares_memory(points, np.frombuffer(msg.data, np.uint8)) or points.size == 0
