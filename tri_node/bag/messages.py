"""Messages as tri_node's bags carry them: the Jazzy type store and rosbags message builders.

The builders (:func:`header`, :func:`camera_info`, :func:`image`, :func:`matches`,
:func:`cloud`) return rosbags dataclasses; ``msg_adapters`` reads them like rclpy messages.
:func:`camera_info_fields` fills ``k``, ``r``, ``p`` and ``d`` of a ``sensor_msgs/CameraInfo``
from a camera matrix as the message defines them (:func:`decompose_projection` splits ``P``
into ``k`` and ``r``), for :func:`camera_info` and for the rclpy messages of
:mod:`tri_node.data.stereo`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from msg_adapters import ENCODINGS, create_cloud, create_matches

__all__ = [
    "CAMERA_INFO",
    "DISTORTION_COEFFICIENTS",
    "IMAGE",
    "POINT_CLOUD2",
    "Calibration",
    "CameraInfoFields",
    "camera_info",
    "camera_info_fields",
    "cloud",
    "decompose_projection",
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

#: Number of coefficients in ``CameraInfo.d`` per distortion model (sensor_msgs'
#: ``distortion_models.h``): plumb_bob (k1, k2, t1, t2, k3), rational_polynomial (k1, k2, t1,
#: t2, k3, k4, k5, k6), equidistant (k1, k2, k3, k4).
DISTORTION_COEFFICIENTS: Mapping[str, int] = {
    "plumb_bob": 5,
    "rational_polynomial": 8,
    "equidistant": 4,
}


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


@dataclass(frozen=True, eq=False)
class Calibration:
    """The intrinsics and rotation of a finite camera, as ``CameraInfo.k`` and ``CameraInfo.r``.

    ``P[:, :3] = scale * k @ r.T`` for the camera matrix ``P`` they were decomposed from, so
    ``P = scale * k (r.T | -r.T c)`` with ``c`` the camera centre in the frame of ``P``'s
    points, and the camera looks along ``r``'s third column.

    Attributes
    ----------
    k : ndarray, shape (3, 3)
        Intrinsics (pixels): upper triangular, positive diagonal, ``k[2, 2] = 1``.
    r : ndarray, shape (3, 3)
        Rotation (orthonormal, determinant +1) from the camera's optical frame to the frame in
        which ``P`` takes its points: the rectification rotation of ``sensor_msgs/CameraInfo``
        (for a camera whose ``P`` takes points in its own optical frame, the identity).
    scale : float
        The ``s`` of ``P[:, :3] = s k r^T``: ``+-||P[2, :3]||``, negative when
        ``det P[:, :3] < 0`` (1 for a ``P`` whose left 3x3 is upper triangular with
        ``P[2, 2] = 1``).
    """

    k: NDArray[np.float64]
    r: NDArray[np.float64]
    scale: float


def _row_dot(a: Sequence[float], b: Sequence[float]) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def decompose_projection(P: NDArray[np.floating]) -> Calibration:
    """Split a finite camera matrix into ``CameraInfo``'s ``k`` and ``r`` (RQ decomposition).

    ``P[:, :3] = scale * K R`` with ``K`` upper triangular with a positive diagonal and
    ``K[2, 2] = 1``, ``R`` a rotation (HZ section 6.2.4); ``k = K`` and ``r = R.T``. When the
    left 3x3 of ``P`` is already upper triangular with a diagonal of one sign (a camera that
    takes points in its own optical frame, such as either camera of a rectified stereo pair),
    ``k`` is that 3x3 divided by ``P[2, 2]`` and ``r`` the identity, exactly. Otherwise the rows
    are orthogonalised from the last one up (modified Gram-Schmidt) in Python floats, a fixed
    order of IEEE-754 operations: the same bits on every machine.

    Parameters
    ----------
    P : ndarray, shape (3, 4)
        Finite camera matrix (points in some frame, homogeneous, to pixels).

    Returns
    -------
    Calibration
        ``k``, ``r`` and ``scale`` with ``P[:, :3] = scale * k @ r.T`` up to rounding.

    Raises
    ------
    ValueError
        If ``P`` is not a finite (3, 4) array or its left 3x3 is singular (a camera centre at
        infinity has no such decomposition).

    Examples
    --------
    >>> import numpy as np
    >>> from tri_node.bag.messages import decompose_projection
    >>> P = np.array([[700.0, 0, 320, -210], [0, 700, 240, 0], [0, 0, 1, 0]])
    >>> cal = decompose_projection(P)
    >>> cal.k[0].tolist(), cal.r.tolist() == np.eye(3).tolist(), cal.scale
    ([700.0, 0.0, 320.0], True, 1.0)
    """
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (3, 4) or not np.isfinite(P).all():
        raise ValueError(f"P must be a finite (3, 4) array, got shape {P.shape}")
    m = [[float(P[i, j]) for j in range(3)] for i in range(3)]
    det = (
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    )
    size = math.prod(math.sqrt(_row_dot(row, row)) for row in m)
    if not abs(det) > 1e-12 * size:
        raise ValueError(
            "the left 3x3 of P is singular (the camera centre is at infinity), so P has no "
            f"intrinsics: {P.ravel().tolist()}"
        )
    diagonal = (m[0][0], m[1][1], m[2][2])
    if m[1][0] == m[2][0] == m[2][1] == 0.0 and (
        all(v > 0 for v in diagonal) or all(v < 0 for v in diagonal)
    ):
        w = m[2][2]
        k = np.array([[v / w for v in row] for row in m])
        k[1, 0] = k[2, 0] = k[2, 1] = 0.0
        return Calibration(k=_frozen(k), r=_frozen(np.eye(3)), scale=w)
    sign = 1.0 if det > 0 else -1.0
    a1, a2, a3 = ([sign * v for v in row] for row in m)
    n3 = math.sqrt(_row_dot(a3, a3))
    q3 = [v / n3 for v in a3]
    k12 = _row_dot(a2, q3)
    w2 = [a2[i] - k12 * q3[i] for i in range(3)]
    n2 = math.sqrt(_row_dot(w2, w2))
    q2 = [v / n2 for v in w2]
    k02 = _row_dot(a1, q3)
    w1 = [a1[i] - k02 * q3[i] for i in range(3)]
    k01 = _row_dot(w1, q2)
    w1 = [w1[i] - k01 * q2[i] for i in range(3)]
    n1 = math.sqrt(_row_dot(w1, w1))
    q1 = [v / n1 for v in w1]
    k = np.array([[n1 / n3, k01 / n3, k02 / n3], [0.0, n2 / n3, k12 / n3], [0.0, 0.0, 1.0]])
    # The rows q1, q2, q3 rotate the frame of P's points into the camera's; r is the inverse.
    r = np.array([q1, q2, q3]).T
    return Calibration(k=_frozen(k), r=_frozen(r), scale=sign * n3)


def _frozen(a: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.array(a, dtype=np.float64)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class CameraInfoFields:
    """The arrays of a ``sensor_msgs/CameraInfo``, flat and row-major as the message holds them.

    Attributes
    ----------
    d : ndarray, shape (n,)
        Distortion coefficients of the message's distortion model.
    k : ndarray, shape (9,)
        Intrinsics ``K`` (pixels).
    r : ndarray, shape (9,)
        Rectification rotation ``R``.
    p : ndarray, shape (12,)
        Camera matrix ``P`` (points to pixels).
    """

    d: NDArray[np.float64]
    k: NDArray[np.float64]
    r: NDArray[np.float64]
    p: NDArray[np.float64]


def camera_info_fields(
    P: NDArray[np.floating],
    *,
    K: NDArray[np.floating] | None = None,
    R: NDArray[np.floating] | None = None,
    D: Sequence[float] | None = None,
    distortion_model: str = "plumb_bob",
) -> CameraInfoFields:
    """Fill ``d``, ``k``, ``r`` and ``p`` of a ``sensor_msgs/CameraInfo`` for a camera.

    ``p`` is ``P`` row-major, bit for bit (tri_node triangulates with it). ``k`` and ``r``
    default to :func:`decompose_projection` of ``P`` (for a camera that takes points in its
    own optical frame, ``k = P[:, :3] / P[2, 2]`` and ``r`` the identity, as a ROS stereo
    driver writes them). ``D`` defaults to the zeros of ``distortion_model``
    (:data:`DISTORTION_COEFFICIENTS`): the images ``P`` describes have no distortion. A ``P``
    that is not finite or whose left 3x3 is singular has no intrinsics: ``k`` is then all zeros
    (sensor_msgs' mark of an uncalibrated camera) and ``r`` the identity, unless given. Nothing
    else is checked, so that a broken calibration can be published as a driver would.

    Parameters
    ----------
    P : ndarray, shape (3, 4)
        Camera matrix of the image (points in the triangulation's frame, to pixels).
    K : ndarray, shape (3, 3), optional
        Intrinsics of the raw image (pixels).
    R : ndarray, shape (3, 3), optional
        Rectification rotation: from the camera's optical frame to the frame of ``P``'s points.
    D : sequence of float, optional
        Distortion coefficients of ``distortion_model``.
    distortion_model : str, optional
        ROS distortion model name.

    Returns
    -------
    CameraInfoFields
        New float64 arrays (the message may own them).

    Raises
    ------
    ValueError
        If ``P``, ``K`` or ``R`` have the wrong shape, or if ``D`` is omitted for a model not in
        :data:`DISTORTION_COEFFICIENTS`.
    """
    Pmat = np.asarray(P, dtype=np.float64)
    if Pmat.shape != (3, 4):
        raise ValueError(f"P must have shape (3, 4), got {Pmat.shape}")
    default_k, default_r = np.zeros((3, 3)), np.eye(3)
    if (K is None or R is None) and np.isfinite(Pmat).all():
        try:
            cal = decompose_projection(Pmat)
            default_k, default_r = cal.k, cal.r
        except ValueError:
            pass  # a camera centre at infinity: no intrinsics
    Kmat = default_k if K is None else np.asarray(K, dtype=np.float64)
    Rmat = default_r if R is None else np.asarray(R, dtype=np.float64)
    for name, value in (("K", Kmat), ("R", Rmat)):
        if value.shape != (3, 3):
            raise ValueError(f"{name} must have shape (3, 3), got {value.shape}")
    if D is None:
        if distortion_model not in DISTORTION_COEFFICIENTS:
            raise ValueError(
                f"give D for distortion model {distortion_model!r}; the defaults are for "
                f"{', '.join(DISTORTION_COEFFICIENTS)}"
            )
        Dvec = np.zeros(DISTORTION_COEFFICIENTS[distortion_model])
    else:
        Dvec = np.asarray(D, dtype=np.float64).ravel()
    return CameraInfoFields(
        d=Dvec.copy(), k=Kmat.ravel().copy(), r=Rmat.ravel().copy(), p=Pmat.ravel().copy()
    )


def camera_info(
    P: NDArray[np.floating],
    *,
    stamp: int,
    frame_id: str,
    width: int,
    height: int,
    K: NDArray[np.floating] | None = None,
    R: NDArray[np.floating] | None = None,
    D: Sequence[float] | None = None,
    distortion_model: str = "plumb_bob",
) -> Any:
    """Build a rosbags ``sensor_msgs/msg/CameraInfo``.

    Parameters
    ----------
    P : ndarray, shape (3, 4)
        Camera matrix of the image: points (world units) in the frame the triangulation works
        in -- for a stereo pair the left camera's optical frame -- to pixels. It becomes ``p``
        bit for bit; tri_node triangulates with it.
    stamp : int
        ``header.stamp`` (nanoseconds).
    frame_id : str
        ``header.frame_id``: the camera's optical frame (REP 103: x right, y down, z forward).
    width, height : int
        Image size (pixels).
    K, R, D, distortion_model
        As for :func:`camera_info_fields`: by default ``k`` and ``r`` from
        :func:`decompose_projection` of ``P``, ``plumb_bob`` with zero coefficients.

    Returns
    -------
    sensor_msgs/msg/CameraInfo
        A rosbags dataclass.

    Raises
    ------
    ValueError
        If ``P``, ``K`` or ``R`` have the wrong shape or hold non-finite numbers.
    """
    arrays = camera_info_fields(P, K=K, R=R, D=D, distortion_model=distortion_model)
    for name, value in (("P", arrays.p), ("K", arrays.k), ("R", arrays.r)):
        if not np.isfinite(value).all():
            raise ValueError(f"{name} must be finite, got {value.tolist()}")
    types = _types()
    roi = types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    return types[CAMERA_INFO](
        header=header(stamp, frame_id),
        height=int(height),
        width=int(width),
        distortion_model=distortion_model,
        d=arrays.d,
        k=arrays.k,
        r=arrays.r,
        p=arrays.p,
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
