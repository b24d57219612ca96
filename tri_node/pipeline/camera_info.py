"""A serialised ``sensor_msgs/CameraInfo`` read in place: what the assembler needs, no copy.

A camera driver publishes its camera_info with every image, so a rig of V cameras sends V
camera_infos a frame, nearly always the same calibration with a new stamp. Deserialising each
into a message object builds every field (strings, the ``d`` sequence, three matrices, the
ROI) only for the assembler to read the stamp, the frame and ``p``. :func:`parse_camera_info`
reads the CDR bytes where they lie instead: the header, the image size and the distortion
model are unpacked, ``d``, ``k``, ``r`` and ``p`` are read-only numpy views of the bytes. The
view quacks like the message for everything the pipeline reads (``header.stamp``,
``header.frame_id``, ``p``, and ``k``, ``d``, ``r``, ``distortion_model`` for ``undistort``).
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["CameraInfoView", "parse_camera_info"]

#: CDR encapsulation identifiers: plain CDR big and little endian (XCDR1 and XCDR2 plain).
_BIG = (b"\x00\x00", b"\x00\x06")
_LITTLE = (b"\x00\x01", b"\x00\x07")
#: The encapsulation header precedes the data; alignment counts from the data's start.
_START = 4


class _Stamp:
    """``builtin_interfaces/Time``: ``sec``, ``nanosec``."""

    __slots__ = ("nanosec", "sec")

    def __init__(self, sec: int, nanosec: int) -> None:
        self.sec = sec
        self.nanosec = nanosec


class _Header:
    """``std_msgs/Header``: ``stamp``, ``frame_id``."""

    __slots__ = ("frame_id", "stamp")

    def __init__(self, stamp: _Stamp, frame_id: str) -> None:
        self.stamp = stamp
        self.frame_id = frame_id


class CameraInfoView:
    """The fields of a serialised CameraInfo that the pipeline reads (see the module).

    Attributes
    ----------
    header : object
        ``stamp`` (``sec``, ``nanosec``) and ``frame_id``.
    height, width : int
        Image size (pixels).
    distortion_model : str
        Name of the distortion model.
    d : ndarray, shape (D,)
        Distortion coefficients (read-only view of the message's bytes).
    k, r : ndarray, shape (9,)
        Intrinsics and rectification rotation, row-major (read-only views).
    p : ndarray, shape (12,)
        Projection matrix, row-major (read-only view).
    stamp_ns : int
        ``header.stamp`` in nanoseconds.
    """

    __slots__ = (
        "_buffer",
        "_count",
        "_dtype",
        "_offset",
        "distortion_model",
        "header",
        "height",
        "p",
        "stamp_ns",
        "width",
    )

    header: _Header
    height: int
    width: int
    distortion_model: str
    p: NDArray[np.float64]
    stamp_ns: int
    #: The message, where ``d`` starts (8-aligned), its length and the numbers' byte order.
    _buffer: bytes
    _offset: int
    _count: int
    _dtype: np.dtype[Any]

    @property
    def d(self) -> NDArray[np.float64]:
        """ndarray, shape (D,): the distortion coefficients (a view, read on first use)."""
        return np.frombuffer(self._buffer, self._dtype, self._count, self._offset)

    @property
    def k(self) -> NDArray[np.float64]:
        """ndarray, shape (9,): the intrinsics K, row-major (a view)."""
        return np.frombuffer(self._buffer, self._dtype, 9, self._offset + 8 * self._count)

    @property
    def r(self) -> NDArray[np.float64]:
        """ndarray, shape (9,): the rectification rotation R, row-major (a view)."""
        return np.frombuffer(self._buffer, self._dtype, 9, self._offset + 8 * self._count + 72)


def parse_camera_info(data: bytes | bytearray | memoryview) -> CameraInfoView:
    """Read a serialised ``sensor_msgs/CameraInfo`` (plain CDR, either byte order) in place.

    Parameters
    ----------
    data : bytes-like
        The message as DDS carries it, encapsulation header included. Keep it alive and
        unchanged while the view is used: ``d``, ``k``, ``r`` and ``p`` view it (``bytes``, as
        rclpy hands a raw subscription, cannot change).

    Returns
    -------
    CameraInfoView
        The header, image size, distortion model and matrices.

    Raises
    ------
    ValueError
        For bytes that are not a plain-CDR CameraInfo (another encoding, truncated data, a
        string without its terminating NUL), with the reason.

    Examples
    --------
    >>> import numpy as np
    >>> from rosbags.typesys import Stores, get_typestore
    >>> from tri_node.pipeline.camera_info import parse_camera_info
    >>> store = get_typestore(Stores.ROS2_JAZZY)
    >>> t = store.types
    >>> msg = t["sensor_msgs/msg/CameraInfo"](
    ...     header=t["std_msgs/msg/Header"](
    ...         stamp=t["builtin_interfaces/msg/Time"](sec=3, nanosec=5), frame_id="cam0"),
    ...     height=480, width=640, distortion_model="plumb_bob", d=np.zeros(5),
    ...     k=np.eye(3).ravel(), r=np.eye(3).ravel(), p=np.arange(12.0),
    ...     binning_x=0, binning_y=0,
    ...     roi=t["sensor_msgs/msg/RegionOfInterest"](
    ...         x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
    >>> view = parse_camera_info(store.serialize_cdr(msg, "sensor_msgs/msg/CameraInfo"))
    >>> view.stamp_ns, view.header.frame_id, view.width, view.distortion_model
    (3000000005, 'cam0', 640, 'plumb_bob')
    >>> view.p.tolist()[:4]
    [0.0, 1.0, 2.0, 3.0]
    """
    buffer = bytes(data) if not isinstance(data, bytes) else data
    kind = buffer[:2]
    if kind in _LITTLE:
        order = "<"
    elif kind in _BIG:
        order = ">"
    else:
        raise ValueError(f"not plain CDR (encapsulation {buffer[:4]!r})")
    try:
        return _parse(buffer, order)
    except (struct.error, ValueError, UnicodeDecodeError) as err:
        raise ValueError(f"not a sensor_msgs/CameraInfo of {len(buffer)} bytes: {err}") from err


_U32 = {"<": struct.Struct("<I"), ">": struct.Struct(">I")}
_STAMP = {"<": struct.Struct("<iI"), ">": struct.Struct(">iI")}
_SIZE = {"<": struct.Struct("<II"), ">": struct.Struct(">II")}
_F64 = {"<": np.dtype("<f8"), ">": np.dtype(">f8")}


def _string(buffer: bytes, offset: int, u32: struct.Struct) -> tuple[str, int]:
    """Read a CDR string at ``offset`` (aligned to 4 first); return it and the next offset."""
    offset += -(offset - _START) % 4
    (length,) = u32.unpack_from(buffer, offset)
    offset += 4
    end = offset + length
    if length == 0 or end > len(buffer) or buffer[end - 1] != 0:
        raise ValueError(f"a string at byte {offset - 4} is not NUL-terminated in the message")
    return buffer[offset : end - 1].decode(), end


def _parse(buffer: bytes, order: str) -> CameraInfoView:
    u32, f64 = _U32[order], _F64[order]
    sec, nanosec = _STAMP[order].unpack_from(buffer, _START)
    frame_id, offset = _string(buffer, _START + 8, u32)
    offset += -(offset - _START) % 4
    height, width = _SIZE[order].unpack_from(buffer, offset)
    model, offset = _string(buffer, offset + 8, u32)
    offset += -(offset - _START) % 4
    (count,) = u32.unpack_from(buffer, offset)
    offset += 4
    offset += -(offset - _START) % 8  # d, k, r and p follow each other, 8-aligned
    end = offset + 8 * (count + 30)
    if end > len(buffer):
        raise ValueError(f"d ({count} numbers), k, r and p run past the end")
    view = CameraInfoView()
    view.header = _Header(_Stamp(sec, nanosec), frame_id)
    view.height, view.width = height, width
    view.distortion_model = model
    view.p = np.frombuffer(buffer, f64, 12, end - 96)
    view._buffer, view._offset, view._count, view._dtype = buffer, offset, count, f64
    view.stamp_ns = sec * 1_000_000_000 + nanosec
    return view
