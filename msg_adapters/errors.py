"""Exceptions raised by the message adapters.

Every malformed input raises exactly one of these. All derive from `AdapterError`, which is a
`ValueError`, so callers can catch the whole layer with one clause.
"""

from __future__ import annotations

__all__ = ["AdapterError", "CameraInfoError", "ImageError", "MatchesError", "PointCloudError"]


class AdapterError(ValueError):
    """Base class: a message could not be converted to or from numpy.

    Examples
    --------
    One clause catches a failure of any converter:

    >>> from types import SimpleNamespace
    >>> from msg_adapters import AdapterError, image_array, projection_from_camera_info
    >>> for convert, msg in [(projection_from_camera_info, SimpleNamespace(p=[0.0] * 12)),
    ...                      (image_array, SimpleNamespace(encoding="yuv422"))]:
    ...     try:
    ...         convert(msg)
    ...     except AdapterError as err:
    ...         print(type(err).__name__, isinstance(err, ValueError))
    CameraInfoError True
    ImageError True
    """


class PointCloudError(AdapterError):
    """A ``sensor_msgs/PointCloud2`` is malformed, or an array cannot be packed into one.

    Examples
    --------
    A cloud of two FLOAT32 points whose ``data`` holds only one:

    >>> from types import SimpleNamespace
    >>> from msg_adapters import read_points
    >>> x = SimpleNamespace(name="x", offset=0, datatype=7, count=1)
    >>> cloud = SimpleNamespace(header=None, height=1, width=2, fields=[x], is_bigendian=False,
    ...                         point_step=4, row_step=8, data=bytes(4), is_dense=True)
    >>> read_points(cloud)
    Traceback (most recent call last):
        ...
    msg_adapters.errors.PointCloudError: data holds 4 bytes but row_step * height = 8 * 1 = 8 ...
    """


class CameraInfoError(AdapterError):
    """A ``sensor_msgs/CameraInfo`` does not hold a usable projection matrix.

    Examples
    --------
    An uncalibrated camera publishes ``p`` as zeros:

    >>> from types import SimpleNamespace
    >>> from msg_adapters import projection_from_camera_info
    >>> projection_from_camera_info(SimpleNamespace(p=[0.0] * 12))
    Traceback (most recent call last):
        ...
    msg_adapters.errors.CameraInfoError: camera_info.p is all zeros: the camera is uncalibrated; ...
    """


class MatchesError(PointCloudError):
    """A cloud does not follow the matches schema (fields ``u0, v0, u1, v1``, height 1).

    Examples
    --------
    A cloud of ``x, y, z`` points is not a matches cloud:

    >>> from types import SimpleNamespace
    >>> from msg_adapters import read_matches
    >>> fields = [SimpleNamespace(name=name, offset=4 * k, datatype=7, count=1)
    ...           for k, name in enumerate("xyz")]
    >>> cloud = SimpleNamespace(header=None, height=1, width=1, fields=fields,
    ...                         is_bigendian=False, point_step=12, row_step=12, data=bytes(12),
    ...                         is_dense=True)
    >>> read_matches(cloud)
    Traceback (most recent call last):
        ...
    msg_adapters.errors.MatchesError: matches cloud is missing field(s) ['u0', 'v0', 'u1', 'v1']...
    """


class ImageError(AdapterError):
    """A ``sensor_msgs/Image`` has an unknown encoding or a ``data`` size that does not fit it.

    Examples
    --------
    Two rows of three mono8 pixels need at least 6 bytes:

    >>> from types import SimpleNamespace
    >>> from msg_adapters import image_array
    >>> image = SimpleNamespace(encoding="mono8", height=2, width=3, step=3,
    ...                         is_bigendian=False, data=bytes(5))
    >>> image_array(image)
    Traceback (most recent call last):
        ...
    msg_adapters.errors.ImageError: image data holds 5 bytes; expected step * height = 3 * 2 ...
    """
