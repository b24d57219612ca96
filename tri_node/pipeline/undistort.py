"""Undistortion of raw matches with a camera_info's calibration (``undistort:=true``)."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from .config import FrameError, Problem

__all__ = ["undistort_pixels"]

#: Length of the distortion vector D that OpenCV accepts for the pinhole models.
_PINHOLE_D_LENGTHS = (0, 4, 5, 8, 12, 14)


def undistort_pixels(
    x: NDArray[np.floating], info: Any, *, stamp_ns: int = 0
) -> NDArray[np.float64]:
    """Map raw pixels to rectified pixels with a camera_info's calibration.

    Uses ``cv2.undistortPoints(x, K, D, R=R, P=P)`` for the ``plumb_bob`` and
    ``rational_polynomial`` models (and an empty D) and ``cv2.fisheye.undistortPoints`` for
    ``equidistant``. An all-zero R (left unset by some drivers) counts as the identity.

    Parameters
    ----------
    x : ndarray, shape (N, 2)
        Raw (distorted) pixels in the camera's image; NaN rows stay NaN.
    info : CameraInfo
        ``sensor_msgs/CameraInfo`` with ``k``, ``d``, ``r``, ``p`` and ``distortion_model``.
    stamp_ns : int, optional
        Stamp of the frame, for the error report.

    Returns
    -------
    ndarray, shape (N, 2)
        Pixels in the rectified image whose camera matrix is ``info.p``.

    Raises
    ------
    FrameError
        With :attr:`Problem.UNDISTORT_FAILED` for a missing or unusable calibration.
    """
    points = np.asarray(x, dtype=np.float64)

    def fail(why: str) -> FrameError:
        return FrameError(
            Problem.UNDISTORT_FAILED,
            stamp_ns,
            f"dropped frame with stamp {stamp_ns} ns: cannot undistort the matches: {why}. Fix "
            f"the camera_info calibration, or set undistort:=false if the matches are rectified",
        )

    if info is None:
        raise fail("no camera_info (camera given as a parameter)")
    try:
        K = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
        D = np.asarray(info.d, dtype=np.float64).ravel()
        R = np.asarray(info.r, dtype=np.float64).reshape(3, 3)
        P = np.asarray(info.p, dtype=np.float64).reshape(3, 4)
    except (TypeError, ValueError) as err:
        raise fail(f"K, D, R or P malformed ({err})") from err
    model = str(info.distortion_model)
    if not all(np.all(np.isfinite(a)) for a in (K, D, R, P)):
        raise fail("K, D, R or P has non-finite entries")
    if K[0, 0] == 0 or K[1, 1] == 0 or K[2, 2] == 0:
        raise fail(f"K is not a calibration matrix, got {K.ravel().tolist()}")
    if not np.any(R):
        R = np.eye(3)
    if points.shape[0] == 0:
        return points.reshape(0, 2)
    src = points.reshape(-1, 1, 2)
    try:
        if model == "equidistant":
            if D.size != 4:
                raise fail(f"the equidistant model needs 4 coefficients in D, got {D.size}")
            out = cv2.fisheye.undistortPoints(src, K, D, R=R, P=P)
        elif model in ("plumb_bob", "rational_polynomial", "") or D.size == 0:
            if D.size not in _PINHOLE_D_LENGTHS:
                raise fail(
                    f"D must hold one of {_PINHOLE_D_LENGTHS} coefficients for {model!r}, "
                    f"got {D.size}"
                )
            out = cv2.undistortPoints(src, K, D if D.size else None, R=R, P=P)
        else:
            raise fail(
                f"unsupported distortion_model {model!r} (expected plumb_bob, "
                f"rational_polynomial or equidistant)"
            )
    except cv2.error as err:
        raise fail(f"OpenCV rejected the calibration ({err})") from err
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)
