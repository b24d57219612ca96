"""Messages as tri_node's bags carry them: the Jazzy type store and rosbags message builders.

The builders (:func:`header`, :func:`camera_info`, :func:`image`, :func:`matches`,
:func:`cloud`) return rosbags dataclasses; ``msg_adapters`` reads them like rclpy messages.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import fields
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from msg_adapters import ENCODINGS, create_cloud, create_matches

__all__ = [
    "CAMERA_INFO",
    "IMAGE",
    "POINT_CLOUD2",
    "camera_info",
    "cloud",
    "header",
    "image",
    "matches",
    "stamp_ns",
    "typestore",
    "with_header",
]

#: ROS 2 names of the message types the bags carry.
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMAGE = "sensor_msgs/msg/Image"


@cache
def typestore() -> Typestore:
    """Return the rosbags type store of ROS 2 Jazzy (built once, then shared).

    Returns
    -------
    rosbags.typesys.store.Typestore
        Message classes under their ROS 2 names, e.g. ``types['sensor_msgs/msg/Image']``.
    """
    return get_typestore(Stores.ROS2_JAZZY)


def _types() -> Mapping[str, Any]:
    return typestore().types


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------


def header(stamp: int, frame_id: str) -> Any:
    """Build a rosbags ``std_msgs/msg/Header``.

    Parameters
    ----------
    stamp : int
        Stamp (nanoseconds since the epoch), >= 0.
    frame_id : str
        Coordinate frame of the data.

    Returns
    -------
    std_msgs/msg/Header
        A rosbags dataclass.
    """
    if stamp < 0:
        raise ValueError(f"stamp must be >= 0 ns, got {stamp}")
    sec, nanosec = divmod(int(stamp), 1_000_000_000)
    types = _types()
    time = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
    return types["std_msgs/msg/Header"](stamp=time, frame_id=frame_id)


def stamp_ns(msg: Any) -> int:
    """Return ``msg.header.stamp`` in nanoseconds (rosbags or rclpy message).

    Parameters
    ----------
    msg : message with a ``std_msgs/Header``
        Any stamped message.

    Returns
    -------
    int
        ``sec * 10**9 + nanosec``.
    """
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def camera_info(
    P: NDArray[np.floating],
    *,
    stamp: int,
    frame_id: str,
    width: int,
    height: int,
    K: NDArray[np.floating] | None = None,
    R: NDArray[np.floating] | None = None,
    D: Sequence[float] = (),
    distortion_model: str = "plumb_bob",
) -> Any:
    """Build a rosbags ``sensor_msgs/msg/CameraInfo``.

    Parameters
    ----------
    P : ndarray, shape (3, 4)
        Camera matrix of the (rectified) image: world units to pixels. tri_node triangulates
        with it.
    stamp : int
        ``header.stamp`` (nanoseconds).
    frame_id : str
        ``header.frame_id``.
    width, height : int
        Image size (pixels).
    K : ndarray, shape (3, 3), optional
        Intrinsics of the raw image (pixels); default ``P[:, :3]``. Pass zeros for a camera
        known only up to a projective frame.
    R : ndarray, shape (3, 3), optional
        Rectification rotation; default the identity.
    D : sequence of float, optional
        Distortion coefficients; default none (a rectified image).
    distortion_model : str, optional
        ROS distortion model name.

    Returns
    -------
    sensor_msgs/msg/CameraInfo
        A rosbags dataclass.

    Raises
    ------
    ValueError
        If ``P``, ``K`` or ``R`` have the wrong shape or hold non-finite numbers.
    """
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (3, 4) or not np.isfinite(P).all():
        raise ValueError(f"P must be a finite (3, 4) array, got shape {P.shape}")
    Kmat = P[:, :3] if K is None else np.asarray(K, dtype=np.float64)
    Rmat = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
    for name, value in (("K", Kmat), ("R", Rmat)):
        if value.shape != (3, 3) or not np.isfinite(value).all():
            raise ValueError(f"{name} must be a finite (3, 3) array, got shape {value.shape}")
    types = _types()
    roi = types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    return types[CAMERA_INFO](
        header=header(stamp, frame_id),
        height=int(height),
        width=int(width),
        distortion_model=distortion_model,
        d=np.asarray(D, dtype=np.float64).ravel(),
        k=Kmat.ravel().copy(),
        r=Rmat.ravel().copy(),
        p=P.ravel().copy(),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def image(array: NDArray[Any], *, stamp: int, frame_id: str, encoding: str) -> Any:
    """Build a rosbags ``sensor_msgs/msg/Image`` from a numpy image.

    Parameters
    ----------
    array : ndarray, shape (H, W) or (H, W, 3)
        Pixels, row-major: uint8 for ``mono8``/``rgb8``/``bgr8``, uint16 for ``mono16``,
        float32 for ``32FC1``.
    stamp : int
        ``header.stamp`` (nanoseconds).
    frame_id : str
        ``header.frame_id`` (the camera's optical frame).
    encoding : str
        One of :data:`msg_adapters.ENCODINGS`: ``mono8``, ``rgb8``, ``bgr8``, ``mono16``,
        ``32FC1``.

    Returns
    -------
    sensor_msgs/msg/Image
        Little-endian, ``step = W * channels * itemsize``, no row padding.

    Raises
    ------
    ValueError
        For an unknown encoding or an array whose shape or dtype does not fit it.
    """
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {sorted(ENCODINGS)}, got {encoding!r}")
    dtype, channels = ENCODINGS[encoding]
    a = np.asarray(array)
    want = "(H, W)" if channels == 1 else f"(H, W, {channels})"
    if (channels == 1 and a.ndim != 2) or (channels > 1 and (a.ndim != 3 or a.shape[2] != 3)):
        raise ValueError(f"a {encoding} image must have shape {want}, got {a.shape}")
    if a.dtype != dtype:
        raise ValueError(f"a {encoding} image must have dtype {dtype}, got {a.dtype}")
    data = np.ascontiguousarray(a, dtype=dtype.newbyteorder("<")).view(np.uint8).ravel()
    return _types()[IMAGE](
        header=header(stamp, frame_id),
        height=int(a.shape[0]),
        width=int(a.shape[1]),
        encoding=encoding,
        is_bigendian=0,
        step=int(a.shape[1] * channels * dtype.itemsize),
        data=data.copy(),
    )


def cloud(
    stamp: int,
    frame_id: str,
    points: NDArray[np.void],
    *,
    is_dense: bool | None = None,
    copy: bool = True,
) -> Any:
    """Pack a structured array into a rosbags ``sensor_msgs/msg/PointCloud2``.

    Parameters
    ----------
    stamp : int
        ``header.stamp`` (nanoseconds).
    frame_id : str
        ``header.frame_id``.
    points : structured ndarray, shape (N,)
        One field per PointField, as for ``msg_adapters.create_cloud``.
    is_dense : bool, optional
        Passed to ``create_cloud``; None means "no NaN in any float field".
    copy : bool, optional
        Passed to ``create_cloud``: False lets ``data`` view ``points`` (for a message that is
        written at once while ``points`` stays unchanged).

    Returns
    -------
    sensor_msgs/msg/PointCloud2
        ``height = 1``, ``width = N``.
    """
    types = _types()
    return create_cloud(
        header(stamp, frame_id),
        points,
        msg_class=types[POINT_CLOUD2],
        field_class=types["sensor_msgs/msg/PointField"],
        is_dense=is_dense,
        copy=copy,
    )


def matches(
    stamp: int,
    frame_id: str,
    x0: NDArray[np.floating],
    x1: NDArray[np.floating],
    extra: NDArray[np.void] | None = None,
) -> Any:
    """Pack stereo matches into a rosbags matches cloud (fields u0, v0, u1, v1, ...).

    Parameters
    ----------
    stamp : int
        ``header.stamp`` (nanoseconds): that of the image pair.
    frame_id : str
        ``header.frame_id`` (the left camera's).
    x0, x1 : ndarray, shape (N, 2)
        Pixels in the left and right image.
    extra : structured ndarray, shape (N,), optional
        Further fields, e.g. ``id`` (uint32) and ``score`` (float32).

    Returns
    -------
    sensor_msgs/msg/PointCloud2
        FLOAT32 coordinates, then the fields of ``extra``.
    """
    types = _types()
    return create_matches(
        header(stamp, frame_id),
        x0,
        x1,
        extra,
        msg_class=types[POINT_CLOUD2],
        field_class=types["sensor_msgs/msg/PointField"],
    )


def with_header(msg: Any, head: Any) -> Any:
    """Return a copy of a rosbags message with another ``header`` (its other fields shared).

    Parameters
    ----------
    msg : rosbags message
        A message whose first field is ``header`` (``CameraInfo``, ``PointCloud2``, ...).
    head : std_msgs/msg/Header
        The new header (see :func:`header`).

    Returns
    -------
    rosbags message
        Of the same type; fields other than ``header`` are the same objects as ``msg``'s.
    """
    values = [getattr(msg, name) for name in _field_names(msg.__class__)]
    values[0] = head
    return type(msg)(*values)


@cache
def _field_names(cls: Any) -> tuple[str, ...]:
    """Field names of a rosbags message class, in order."""
    return tuple(f.name for f in fields(cls))
