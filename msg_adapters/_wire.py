"""``sensor_msgs/PointCloud2`` in its serialised (CDR) form, built without a message object.

A publisher (``Publisher.publish(bytes)`` in rclpy) and a bag writer take a message as its
serialised bytes. :class:`SerializedCloud` allocates those bytes for a cloud of known layout
and size and hands out a writable view of the point records inside them, so that a producer
writes its points once, straight into the message, and nothing is copied or serialised after.
The bytes are what ROS 2's own serialiser (Fast CDR through rclpy's ``serialize_message``) and
rosbags' ``serialize_cdr`` give for the same message: little-endian plain CDR (encapsulation
``00 01 00 00``), ``height = 1`` and ``width = N`` (or the (H, W) shape), packed point
records in the host's byte order, ``row_step = width * point_step``.
"""

from __future__ import annotations

import functools
import struct
import sys
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from msg_adapters._point_cloud import CloudField, has_nan, native_layout
from msg_adapters.errors import PointCloudError

__all__ = ["CloudField", "CloudView", "SerializedCloud", "parse_cloud"]

#: Encapsulation header of little-endian plain CDR (what rmw_fastrtps writes).
_CDR_LE: Final = b"\x00\x01\x00\x00"
_U32: Final = struct.Struct("<I")
#: Largest message this module builds (CDR lengths are uint32).
_MAX_BYTES: Final = 2**32 - 1


def _pad(n: int) -> int:
    """Return the bytes that align position ``n`` of the buffer to 4 (CDR counts after byte 4)."""
    return -n % 4


def _string(text: str, what: str) -> bytes:
    """Return ``text`` as a CDR string: uint32 length with the NUL, UTF-8 bytes, NUL."""
    if not isinstance(text, str):
        raise PointCloudError(f"{what} must be a str, got {type(text).__name__}")
    raw = text.encode("utf-8")
    if b"\0" in raw:
        raise PointCloudError(f"{what} {text!r:.60} holds a NUL character, which CDR cannot carry")
    return _U32.pack(len(raw) + 1) + raw + b"\0"


@functools.lru_cache(maxsize=64)
def _layout(
    dtype: np.dtype[np.void],
) -> tuple[np.dtype[np.void], bytes, bool]:
    """Native twin of ``dtype``, its serialised ``fields`` sequence, and whether it has gaps.

    The sequence starts at a 4-aligned position (after ``width``), so its bytes do not depend
    on where it lies. Gaps are bytes of a record that no field covers (they are zeroed).
    """
    native, fields = native_layout(dtype)
    parts = [_U32.pack(len(fields))]
    size = 4
    covered = np.zeros(native.itemsize, dtype=bool)
    for name, offset, code, count in fields:
        text = _string(name, "a field name")
        block = b"\0" * _pad(size) + text
        block += b"\0" * _pad(size + len(block)) + _U32.pack(offset) + bytes((code,))
        block += b"\0" * _pad(size + len(block)) + _U32.pack(count)
        parts.append(block)
        size += len(block)
        width = native.fields[name][0].itemsize  # type: ignore[index]
        covered[offset : offset + width] = True
    return native, b"".join(parts), not bool(covered.all())


_STAMP: Final = struct.Struct("<iI")


@functools.lru_cache(maxsize=64)
def _head(
    frame_id: str, dtype: np.dtype[np.void], height: int, width: int
) -> tuple[npt.NDArray[np.uint8], np.dtype[np.void], bool]:
    """Bytes of the message before its points (stamp zero), the native layout, and its gaps."""
    native, fields, gaps = _layout(dtype)
    step = native.itemsize
    size = height * width * step
    head = bytearray(_CDR_LE)
    head += _STAMP.pack(0, 0) + _string(frame_id, "frame_id")
    head += b"\0" * _pad(len(head)) + struct.pack("<II", height, width) + fields
    head += bytes((sys.byteorder == "big",))
    head += b"\0" * _pad(len(head)) + struct.pack("<III", step, width * step, size)
    if len(head) + size + 1 > _MAX_BYTES:
        raise PointCloudError(f"a cloud of {size} bytes does not fit a PointCloud2 message")
    array = np.frombuffer(bytes(head), dtype=np.uint8)
    return array, native, gaps


class SerializedCloud:
    """A serialised ``sensor_msgs/PointCloud2`` whose point records are written in place.

    Parameters
    ----------
    stamp_ns : int
        ``header.stamp`` (nanoseconds since the epoch; ``sec`` must fit an int32).
    frame_id : str
        ``header.frame_id``.
    dtype : numpy structured dtype
        Layout of one point, as for ``create_cloud`` (fields of the eight PointField types,
        optionally subarrays); the message carries its native-order twin.
    shape : int or (int, int)
        N points (``height = 1``) or an organised (H, W) cloud.

    Attributes
    ----------
    data : ndarray of uint8, shape (B,)
        The whole serialised message (CDR encapsulation header included): pass it, or
        ``bytes(data)``, to a writer or publisher once the points are written.
    points : structured ndarray, shape (N,) or (H, W)
        Writable view of the records inside ``data`` (native byte order). Its bytes are
        uninitialised until written, except gaps between fields, which are zero.

    Raises
    ------
    PointCloudError
        If the dtype has a field PointField cannot carry, the shape is not (N,) or a non-empty
        (H, W), ``frame_id`` or a field name holds a NUL, or the message would exceed 4 GiB.

    Examples
    --------
    Two points written straight into the message, then read back from its bytes:

    >>> import numpy as np
    >>> from msg_adapters import SerializedCloud, parse_cloud, read_points
    >>> dtype = np.dtype([("x", "f4"), ("y", "f4"), ("z", "f4")])
    >>> cloud = SerializedCloud(1_500_000_000, "left", dtype, 2)  # stamp 1.5 s, 2 points
    >>> cloud.points["x"] = cloud.points["y"] = 0.0
    >>> cloud.points["z"] = [5.0, 4.0]
    >>> payload = bytes(cloud.data)  # what Publisher.publish or a bag writer takes
    >>> view = parse_cloud(payload)
    >>> view.header.stamp.sec, view.header.stamp.nanosec, view.width
    (1, 500000000, 2)
    >>> read_points(view)["z"].tolist()
    [5.0, 4.0]
    """

    __slots__ = ("_dense_at", "data", "points")

    data: npt.NDArray[np.uint8]
    points: npt.NDArray[np.void]

    def __init__(
        self,
        stamp_ns: int,
        frame_id: str,
        dtype: np.dtype[np.void],
        shape: int | tuple[int, int],
    ) -> None:
        if dtype.names is None or dtype.itemsize == 0:
            raise PointCloudError(f"points need a structured dtype with bytes, got {dtype}")
        if isinstance(shape, int | np.integer):
            organised, height, width = False, 1, int(shape)
        elif len(shape) == 2:
            organised, height, width = True, int(shape[0]), int(shape[1])
        else:
            raise PointCloudError(f"a cloud has shape (N,) or a non-empty (H, W), got {shape!r}")
        if height < 0 or width < 0 or (organised and height * width == 0):
            raise PointCloudError(f"a cloud has shape (N,) or a non-empty (H, W), got {shape!r}")
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        if not -(2**31) <= sec < 2**31:
            raise PointCloudError(f"stamp {stamp_ns} ns is beyond what header.stamp.sec holds")
        head, native, gaps = _head(frame_id, dtype, height, width)
        start = len(head)
        size = height * width * native.itemsize
        data = np.empty(start + size + 1, dtype=np.uint8)
        data[:start] = head
        _STAMP.pack_into(data, 4, sec, nanosec)  # type: ignore[arg-type]
        if gaps:
            data[start : start + size] = 0
        # np.ndarray on the buffer, not records.view(native): a view to a structured dtype runs
        # numpy's Python-level safety check (~1 µs a message).
        dims = (height, width) if organised else (width,)
        points = np.ndarray(dims, native, data, start)
        self.data = data
        self.points = points
        self._dense_at = start + size
        self.is_dense = True

    @property
    def is_dense(self) -> bool:
        """The message's ``is_dense`` flag (set it once the points are written)."""
        return bool(self.data[self._dense_at])

    @is_dense.setter
    def is_dense(self, value: bool) -> None:
        self.data[self._dense_at] = bool(value)

    @classmethod
    def from_points(
        cls,
        stamp_ns: int,
        frame_id: str,
        points: npt.NDArray[np.void],
        *,
        is_dense: bool | None = None,
    ) -> SerializedCloud:
        """Serialise a structured array (one copy): ``create_cloud`` and serialisation in one.

        Parameters
        ----------
        stamp_ns, frame_id
            As for the constructor.
        points : structured ndarray, shape (N,) or (H, W)
            As for ``create_cloud``; fields in another byte order are converted.
        is_dense : bool or None, optional
            Stored as ``is_dense``; if None, True exactly when no float field holds a NaN.

        Returns
        -------
        SerializedCloud
            Bytes equal to the serialisation of ``create_cloud(header, points, ...)``.

        Raises
        ------
        PointCloudError
            As for the constructor, or if ``points`` is not a structured array of 1 or 2
            dimensions.

        Examples
        --------
        The bytes are those rosbags serialises for the same message:

        >>> import numpy as np
        >>> from rosbags.typesys import Stores, get_typestore
        >>> from msg_adapters import SerializedCloud, create_cloud
        >>> points = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
        >>> points["z"] = [5.0, 4.0]
        >>> cloud = SerializedCloud.from_points(1_000_000_000, "left", points)
        >>> cloud.is_dense, cloud.points["z"].tolist()
        (True, [5.0, 4.0])
        >>> store = get_typestore(Stores.ROS2_JAZZY)
        >>> header = store.types["std_msgs/msg/Header"](
        ...     stamp=store.types["builtin_interfaces/msg/Time"](sec=1, nanosec=0),
        ...     frame_id="left")
        >>> msg = create_cloud(header, points, msg_class=store.types["sensor_msgs/msg/PointCloud2"],
        ...                    field_class=store.types["sensor_msgs/msg/PointField"])
        >>> bytes(cloud.data) == bytes(store.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
        True
        """
        if not isinstance(points, np.ndarray) or points.dtype.names is None:
            raise PointCloudError(
                f"points must be a numpy structured array, got {type(points).__name__}"
            )
        if points.ndim not in (1, 2):
            raise PointCloudError(f"points must have shape (N,) or (H, W), got {points.shape}")
        shape: Any = points.shape[0] if points.ndim == 1 else points.shape
        cloud = cls(stamp_ns, frame_id, points.dtype, shape)
        if points.dtype == cloud.points.dtype and points.flags.c_contiguous:
            # Byte for byte, gaps included, as create_cloud stores such an array.
            cloud.points.reshape(-1).view(np.uint8)[...] = points.reshape(-1).view(np.uint8)
        else:
            cloud.points[...] = points
        if is_dense is None:
            is_dense = not has_nan(cloud.points, native_layout(points.dtype)[1])
        cloud.is_dense = is_dense
        return cloud


# --------------------------------------------------------------------------------------------
# Reading: a serialised PointCloud2 parsed in place
# --------------------------------------------------------------------------------------------

#: Byte order of the plain CDR encapsulations (big- and little-endian).
_ENCAPSULATIONS: Final = {b"\x00\x00": ">", b"\x00\x01": "<"}


class _Stamp:
    """``builtin_interfaces/Time`` of a :class:`CloudView`."""

    __slots__ = ("nanosec", "sec")

    def __init__(self, sec: int, nanosec: int) -> None:
        self.sec = sec
        self.nanosec = nanosec

    def __repr__(self) -> str:
        return f"Time(sec={self.sec}, nanosec={self.nanosec})"


class _Header:
    """``std_msgs/Header`` of a :class:`CloudView`."""

    __slots__ = ("frame_id", "stamp")

    def __init__(self, stamp: _Stamp, frame_id: str) -> None:
        self.stamp = stamp
        self.frame_id = frame_id

    def __repr__(self) -> str:
        return f"Header(stamp={self.stamp!r}, frame_id={self.frame_id!r})"


class CloudView:
    """A serialised ``sensor_msgs/PointCloud2`` read in place (see :func:`parse_cloud`).

    It has the message's attributes (``header.stamp.sec``, ``header.stamp.nanosec``,
    ``header.frame_id``, ``height``, ``width``, ``fields``, ``is_bigendian``, ``point_step``,
    ``row_step``, ``data``, ``is_dense``), so ``read_points`` and ``read_matches`` take it as
    they take an rclpy message; ``data`` is a read-only ``memoryview`` of the serialised bytes
    (no copy), which stay alive as long as the view does.

    Examples
    --------
    >>> import numpy as np
    >>> from msg_adapters import SerializedCloud, parse_cloud
    >>> points = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    >>> view = parse_cloud(SerializedCloud.from_points(1_000_000_000, "left", points).data)
    >>> view
    CloudView(header=Header(stamp=Time(sec=1, nanosec=0), frame_id='left'), height=1, width=2,
              fields=[x, y, z], point_step=12, 24 bytes of points)
    >>> view.header.frame_id, view.row_step, view.data.readonly
    ('left', 24, True)
    """

    __slots__ = (
        "data",
        "fields",
        "header",
        "height",
        "is_bigendian",
        "is_dense",
        "point_step",
        "row_step",
        "width",
    )

    def __init__(
        self,
        *,
        header: _Header,
        height: int,
        width: int,
        fields: tuple[CloudField, ...],
        is_bigendian: bool,
        point_step: int,
        row_step: int,
        data: memoryview,
        is_dense: bool,
    ) -> None:
        self.header = header
        self.height = height
        self.width = width
        self.fields = fields
        self.is_bigendian = is_bigendian
        self.point_step = point_step
        self.row_step = row_step
        self.data = data
        self.is_dense = is_dense

    def __repr__(self) -> str:
        return (
            f"CloudView(header={self.header!r}, height={self.height}, width={self.width}, "
            f"fields=[{', '.join(f.name for f in self.fields)}], point_step={self.point_step}, "
            f"{len(self.data)} bytes of points)"
        )


#: Per byte order: the structs of the header's stamp, of one uint32, of three, and of a
#: PointField's offset and datatype (uint32, uint8: no padding between them).
_STRUCTS: Final = {
    order: (
        struct.Struct(order + "iI"),
        struct.Struct(order + "I"),
        struct.Struct(order + "III"),
        struct.Struct(order + "IB"),
    )
    for order in "<>"
}


def _truncated(what: str, at: int, size: int) -> PointCloudError:
    return PointCloudError(
        f"serialised PointCloud2 truncated or malformed: {what} at byte {at} of {size}"
    )


def _cdr_string(view: memoryview, pos: int, u32: struct.Struct, what: str) -> tuple[str, int]:
    """Read the CDR string at the 4-aligned ``pos``: its text and the position after it."""
    try:
        (size,) = u32.unpack_from(view, pos)
    except struct.error:
        raise _truncated(f"the length of {what}", pos, len(view)) from None
    start, end = pos + 4, pos + 4 + size
    if size == 0 or end > len(view) or view[end - 1] != 0:
        raise PointCloudError(
            f"serialised PointCloud2 has a malformed {what} (length {size} at byte {pos}, "
            f"message of {len(view)} bytes)"
        )
    try:
        return str(view[start : end - 1], "utf-8"), end
    except UnicodeDecodeError as err:
        raise PointCloudError(f"serialised PointCloud2: {what} is not UTF-8: {err}") from err


def _align4(pos: int) -> int:
    """``pos`` moved to the next 4-aligned offset of the payload (which starts at byte 4)."""
    return pos + (-pos % 4)  # the payload starts 4-aligned, so alignment is absolute


#: The fields of the last layout parsed, with the bytes they were parsed from (their length,
#: a mask of the bytes that are not alignment padding, and those bytes under the mask, both
#: as little-endian integers): a stream repeats one layout, so a message whose fields bytes
#: equal these is not parsed again. The padding is left out because serialisers do not clear
#: it (Fast CDR leaves whatever the buffer held): each message of one layout may differ there.
_last_fields: tuple[int, int, int, tuple[CloudField, ...]] | None = None


def parse_cloud(data: bytes | bytearray | memoryview | npt.NDArray[np.uint8]) -> CloudView:
    """Read a serialised ``sensor_msgs/PointCloud2`` without deserialising its points.

    The counterpart of :class:`SerializedCloud`: what a bag stores or a raw subscription
    (``create_subscription(..., raw=True)``) delivers, plain CDR of either byte order. The
    fields are parsed (once per layout: a stream repeats one) and the points stay where they
    are: ``CloudView.data`` is a view of ``data``.

    Parameters
    ----------
    data : bytes-like, shape (B,)
        The whole message, CDR encapsulation header included.

    Returns
    -------
    CloudView
        The message's attributes; ``read_points(view)`` gives the points without a copy.

    Raises
    ------
    PointCloudError
        If the bytes are not plain CDR (encapsulation ``00 00`` or ``00 01``), are truncated,
        hold a malformed string, or go on for more than 3 bytes (padding) after the message.
        The layout itself (field types, sizes) is checked by ``read_points``, as for any
        message.

    Examples
    --------
    >>> import numpy as np
    >>> from msg_adapters import SerializedCloud, parse_cloud, read_points
    >>> points = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    >>> points["z"] = [5.0, 4.0]
    >>> payload = bytes(SerializedCloud.from_points(1_000_000_000, "left", points).data)
    >>> view = parse_cloud(payload)
    >>> view.header.frame_id, view.width, [field.name for field in view.fields]
    ('left', 2, ['x', 'y', 'z'])
    >>> read_points(view)["z"].tolist()  # a view on ``payload``, not a copy
    [5.0, 4.0]

    Anything but plain CDR is refused:

    >>> parse_cloud(bytes([0, 7]) + payload[2:])
    Traceback (most recent call last):
        ...
    msg_adapters.errors.PointCloudError: not a plain CDR message (encapsulation 00 07 00 00; ...
    """
    try:
        view = memoryview(data)  # type: ignore[arg-type]  # an ndarray is a buffer
    except TypeError as err:
        raise PointCloudError(
            f"a serialised PointCloud2 is bytes-like, got {type(data).__name__}"
        ) from err
    if view.ndim != 1 or view.format != "B":
        view = view.cast("B")
    view = view.toreadonly()
    order = _ENCAPSULATIONS.get(bytes(view[:2]))
    if order is None or len(view) < 4:
        raise PointCloudError(
            f"not a plain CDR message (encapsulation {bytes(view[:4]).hex(' ') or 'missing'}; "
            "expected 00 01 00 00 or 00 00 00 00)"
        )
    stamp, u32, u32x3, offset_type = _STRUCTS[order]
    size = len(view)
    pos = 4
    try:
        sec, nanosec = stamp.unpack_from(view, pos)
    except struct.error:
        raise _truncated("header.stamp", pos, size) from None
    frame_id, pos = _cdr_string(view, pos + 8, u32, "header.frame_id")
    pos = _align4(pos)
    try:
        height, width, n_fields = u32x3.unpack_from(view, pos)
    except struct.error:
        raise _truncated("height, width and the field count", pos, size) from None
    pos += 12
    global _last_fields
    fields = None
    last = _last_fields  # one read: another thread may replace it meanwhile
    if last is not None:
        length, mask, value, parsed = last
        if (
            len(parsed) == n_fields
            and pos + length <= size
            and int.from_bytes(view[pos : pos + length], "little") & mask == value
        ):
            fields, pos = parsed, pos + length
    if fields is None:
        start = pos
        if n_fields > size:
            raise PointCloudError(f"serialised PointCloud2 claims {n_fields} fields")
        parsed_fields = []
        meaningful = []  # (start, end) of the bytes that are not padding
        for k in range(n_fields):
            at = _align4(pos)
            name, pos = _cdr_string(view, at, u32, f"fields[{k}].name")
            meaningful.append((at, pos))
            pos = _align4(pos)
            try:
                offset, datatype = offset_type.unpack_from(view, pos)
                (count,) = u32.unpack_from(view, _align4(pos + 5))
            except struct.error:
                raise _truncated(f"fields[{k}]", pos, size) from None
            meaningful += [(pos, pos + 5), (_align4(pos + 5), _align4(pos + 5) + 4)]
            pos = _align4(pos + 5) + 4
            parsed_fields.append(CloudField(name, offset, datatype, count))
        fields = tuple(parsed_fields)
        mask_bytes = bytearray(pos - start)
        for lo, hi in meaningful:
            mask_bytes[lo - start : hi - start] = b"\xff" * (hi - lo)
        mask = int.from_bytes(mask_bytes, "little")
        value = int.from_bytes(view[start:pos], "little") & mask
        _last_fields = (pos - start, mask, value, fields)
    if pos >= size:
        raise _truncated("is_bigendian", pos, size)
    is_bigendian = bool(view[pos])
    pos = _align4(pos + 1)
    try:
        point_step, row_step, n_bytes = u32x3.unpack_from(view, pos)
    except struct.error:
        raise _truncated("point_step, row_step and the data length", pos, size) from None
    pos += 12
    if pos + n_bytes >= size:  # the points, then is_dense
        raise PointCloudError(
            f"serialised PointCloud2 truncated: {n_bytes} bytes of points and is_dense "
            f"announced at byte {pos}, the message has {size}"
        )
    points = view[pos : pos + n_bytes]
    is_dense = bool(view[pos + n_bytes])
    trailing = size - (pos + n_bytes + 1)
    if trailing > 3:  # up to 3 bytes of padding may end a message (rosbags allows as many)
        raise PointCloudError(
            f"serialised PointCloud2 of {size} bytes ends at byte {size - trailing}: "
            f"{trailing} bytes follow it (a wrong length or a misread field)"
        )
    header = _Header(_Stamp(sec, nanosec), frame_id)
    return CloudView(
        header=header,
        height=height,
        width=width,
        fields=fields,
        is_bigendian=is_bigendian,
        point_step=point_step,
        row_step=row_step,
        data=points,
        is_dense=is_dense,
    )
