"""Structural types for the messages the adapters accept.

Both rclpy messages (``sensor_msgs.msg.PointCloud2``) and rosbags' message dataclasses
(``typestore.types['sensor_msgs/msg/PointCloud2']``) satisfy these protocols; nothing here
imports either library. Members are read-only properties so that any attribute type that is a
subtype of the declared one is accepted.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

__all__ = ["CameraInfoLike", "PointCloud2Like", "PointFieldLike"]


class PointFieldLike(Protocol):
    """A ``sensor_msgs/PointField``: one named channel of a point.

    Examples
    --------
    Any object with these four attributes describes a field; here three FLOAT32 (code 7)
    coordinates in one field:

    >>> from types import SimpleNamespace
    >>> import numpy as np
    >>> from msg_adapters import read_points
    >>> xyz = SimpleNamespace(name="xyz", offset=0, datatype=7, count=3)
    >>> cloud = SimpleNamespace(header=None, height=1, width=1, fields=[xyz],
    ...                         is_bigendian=False, point_step=12, row_step=12,
    ...                         data=np.array([0.0, 0.0, 5.0], dtype="<f4").tobytes(),
    ...                         is_dense=True)
    >>> read_points(cloud)["xyz"].tolist()
    [[0.0, 0.0, 5.0]]
    """

    @property
    def name(self) -> str:
        """Field name, e.g. ``'x'``."""

    @property
    def offset(self) -> int:
        """Byte offset of the field from the start of the point."""

    @property
    def datatype(self) -> int:
        """PointField datatype code, INT8=1 ... FLOAT64=8."""

    @property
    def count(self) -> int:
        """Number of elements of ``datatype`` in the field."""


class PointCloud2Like(Protocol):
    """A ``sensor_msgs/PointCloud2``.

    ``data`` is whatever the flavour stores: ``array.array('B')`` for rclpy, a ``np.uint8``
    array for rosbags, or any other object exposing the buffer protocol.

    Examples
    --------
    Besides the rclpy and rosbags messages, any object with these attributes will do, such as
    a hand-made cloud of two little-endian FLOAT32 values:

    >>> from types import SimpleNamespace
    >>> import numpy as np
    >>> from msg_adapters import read_points
    >>> x = SimpleNamespace(name="x", offset=0, datatype=7, count=1)
    >>> cloud = SimpleNamespace(header=None, height=1, width=2, fields=[x], is_bigendian=False,
    ...                         point_step=4, row_step=8,
    ...                         data=np.array([1.5, 2.5], dtype="<f4").tobytes(), is_dense=True)
    >>> read_points(cloud)["x"].tolist()
    [1.5, 2.5]
    """

    @property
    def header(self) -> object:
        """``std_msgs/Header`` of the cloud."""

    @property
    def height(self) -> int:
        """Number of rows (1 for an unorganized cloud)."""

    @property
    def width(self) -> int:
        """Number of points per row."""

    @property
    def fields(self) -> Sequence[PointFieldLike]:
        """Layout of one point."""

    @property
    def is_bigendian(self) -> bool:
        """Byte order of every multi-byte field in ``data``."""

    @property
    def point_step(self) -> int:
        """Size of one point in bytes."""

    @property
    def row_step(self) -> int:
        """Size of one row in bytes (at least ``width * point_step``)."""

    @property
    def data(self) -> object:
        """The raw bytes, ``row_step * height`` of them."""

    @property
    def is_dense(self) -> bool:
        """True if no point is invalid (no NaN)."""


class CameraInfoLike(Protocol):
    """A ``sensor_msgs/CameraInfo``; only the projection matrix ``p`` is read.

    Examples
    --------
    >>> from types import SimpleNamespace
    >>> from msg_adapters import projection_from_camera_info
    >>> info = SimpleNamespace(p=[1.0, 0.0, 0.0, 0.0,
    ...                           0.0, 1.0, 0.0, 0.0,
    ...                           0.0, 0.0, 1.0, 0.0])
    >>> projection_from_camera_info(info).shape
    (3, 4)
    """

    @property
    def p(self) -> object:
        """Row-major 3x4 projection matrix of the rectified image, 12 floats (pixels)."""
