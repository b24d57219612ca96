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

from msg_adapters._point_cloud import _native_layout, has_nan
from msg_adapters.errors import PointCloudError

__all__ = ["SerializedCloud"]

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
    native, fields = _native_layout(dtype)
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
        records = data[start : start + size]
        if gaps:
            records[...] = 0
        points = records.view(native)
        self.data = data
        self.points = points.reshape(height, width) if organised else points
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
            is_dense = not has_nan(cloud.points, _native_layout(points.dtype)[1])
        cloud.is_dense = is_dense
        return cloud
