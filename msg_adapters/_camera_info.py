"""``sensor_msgs/CameraInfo`` -> projection matrix."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import numpy.typing as npt

from msg_adapters._protocols import CameraInfoLike
from msg_adapters.errors import CameraInfoError

__all__ = ["projection_from_camera_info"]


def projection_from_camera_info(msg: CameraInfoLike) -> npt.NDArray[np.float64]:
    """Return the validated 3x4 projection matrix stored in a CameraInfo message.

    Parameters
    ----------
    msg : CameraInfoLike
        An rclpy ``sensor_msgs.msg.CameraInfo`` or a rosbags CameraInfo dataclass. Only its
        field ``p`` is read: the row-major 3x4 projection matrix of the *rectified* image,
        mapping homogeneous points in the camera's (stereo-rectified) frame, metres, to pixels.

    Returns
    -------
    P : ndarray, shape (3, 4), float64
        A fresh copy of ``p`` (never a view on the message).

    Raises
    ------
    CameraInfoError
        If ``p`` is missing or not numeric, does not hold 12 numbers, holds NaN or inf, is all
        zeros (an uncalibrated camera), or has rank < 3 (no camera has such a projection).

    Examples
    --------
    The right camera of a rectified pair with focal length 500 px, principal point (320, 240) px
    and a baseline of 1 m (``Tx = -fx * baseline``); any object with a field ``p`` will do:

    >>> from types import SimpleNamespace
    >>> from msg_adapters import projection_from_camera_info
    >>> info = SimpleNamespace(p=[500.0, 0.0, 320.0, -500.0,
    ...                           0.0, 500.0, 240.0, 0.0,
    ...                           0.0, 0.0, 1.0, 0.0])
    >>> P = projection_from_camera_info(info)
    >>> P.shape, P[0].tolist()
    ((3, 4), [500.0, 0.0, 320.0, -500.0])
    """
    try:
        raw = msg.p
    except AttributeError as err:
        raise CameraInfoError(
            f"{type(msg).__name__} has no field 'p'; expected a sensor_msgs/CameraInfo"
        ) from err
    try:
        p = np.array(raw, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise CameraInfoError(
            f"camera_info.p must be 12 numbers, got {type(raw).__name__} {raw!r:.80}"
        ) from err
    if p.shape not in ((12,), (3, 4)):
        raise CameraInfoError(
            "camera_info.p must hold 12 numbers (a row-major 3x4 matrix), got "
            f"{p.size} (shape {p.shape})"
        )
    P = p.reshape(3, 4)
    key = P.tobytes()
    if key in _VALID:  # a camera streams one matrix over and over: check it once
        return P
    if not np.isfinite(P).all():
        bad = [int(i) for i in np.flatnonzero(~np.isfinite(P))]
        raise CameraInfoError(
            f"camera_info.p has non-finite entries at flat indices {bad}: {P.ravel().tolist()}"
        )
    if not P.any():
        raise CameraInfoError(
            "camera_info.p is all zeros: the camera is uncalibrated; calibrate it or set the "
            "left_p/right_p parameters"
        )
    singular_values = _singular_values(P.tobytes())
    tolerance = singular_values[0] * max(P.shape) * np.finfo(np.float64).eps
    rank = int(np.count_nonzero(singular_values > tolerance))
    if rank < 3:
        raise CameraInfoError(
            f"camera_info.p has rank {rank} but a projection matrix needs rank 3 "
            f"(singular values, relative to its largest entry, {singular_values.tolist()}): "
            f"{P.ravel().tolist()}"
        )
    if len(_VALID) >= _VALID_MAX:
        _VALID.clear()
    _VALID.add(key)
    return P


#: Bytes of projection matrices that passed the checks, and how many are remembered.
_VALID: set[bytes] = set()
_VALID_MAX = 256


@lru_cache(maxsize=64)
def _singular_values(matrix: bytes) -> npt.NDArray[np.float64]:
    """Singular values of a 3x4 matrix (bytes) scaled to max |entry| 1; cached per rig."""
    P = np.frombuffer(matrix).reshape(3, 4)
    # Scaled to a largest entry of 1 first (the rank test is relative), so that no square of
    # an extreme entry overflows; P is finite and not all zeros here.
    values = np.asarray(np.linalg.svd(P / np.abs(P).max(), compute_uv=False), dtype=np.float64)
    values.flags.writeable = False
    return values
