"""Exceptions raised by the message adapters.

Every malformed input raises exactly one of these. All derive from `AdapterError`, which is a
`ValueError`, so callers can catch the whole layer with one clause.
"""

from __future__ import annotations

__all__ = ["AdapterError", "CameraInfoError", "ImageError", "MatchesError", "PointCloudError"]


class AdapterError(ValueError):
    """Base class: a message could not be converted to or from numpy."""


class PointCloudError(AdapterError):
    """A ``sensor_msgs/PointCloud2`` is malformed, or an array cannot be packed into one."""


class CameraInfoError(AdapterError):
    """A ``sensor_msgs/CameraInfo`` does not hold a usable projection matrix."""


class MatchesError(PointCloudError):
    """A cloud does not follow the matches schema (fields ``u0, v0, u1, v1``, height 1)."""


class ImageError(AdapterError):
    """A ``sensor_msgs/Image`` has an unknown encoding or a ``data`` size that does not fit it."""
