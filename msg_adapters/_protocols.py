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
    """A ``sensor_msgs/PointField``: one named channel of a point."""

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
    """A ``sensor_msgs/CameraInfo``; only the projection matrix ``p`` is read."""

    @property
    def p(self) -> object:
        """Row-major 3x4 projection matrix of the rectified image, 12 floats (pixels)."""
