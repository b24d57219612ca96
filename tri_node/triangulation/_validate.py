"""Input validation at the boundary of the triangulation core.

Everything public in :mod:`tri_node.triangulation` funnels its arguments through these helpers, so
that the numerical code behind them can assume float64 arrays of the right shape.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: Relative singular-value threshold below which a camera matrix counts as rank deficient.
RANK_TOL = 1e-12


def _as_real_float64(value: ArrayLike, name: str) -> NDArray[np.float64]:
    if type(value) is np.ndarray and value.dtype == np.float64:
        return value  # the usual case, without the dtype tests
    array = np.asarray(value)
    if array.dtype == np.bool_ or not (
        np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)
    ):
        raise ValueError(f"{name} must be a real numeric array, got dtype {array.dtype}")
    return np.asarray(array, dtype=np.float64)


def as_camera(P: ArrayLike, name: str = "P") -> NDArray[np.float64]:
    """Return ``P`` as a float64 (3, 4) camera matrix, checking shape, finiteness and rank.

    Parameters
    ----------
    P : array_like, shape (3, 4)
        Projection matrix mapping homogeneous world points to homogeneous pixels.
    name : str
        Name used in error messages.

    Returns
    -------
    ndarray, shape (3, 4)
        ``P`` as float64 (a copy only when a conversion was needed).

    Raises
    ------
    ValueError
        If the shape is not (3, 4), an entry is not finite, or the rank is below 3.
    """
    if (
        type(P) is np.ndarray
        and P.dtype == np.float64
        and P.shape == (3, 4)
        and P.tobytes() in _VALID_CAMERAS
    ):
        return P  # checked before (a node sees the same two matrices frame after frame)
    camera = _as_real_float64(P, name)
    if camera.shape != (3, 4):
        raise ValueError(f"{name} must have shape (3, 4), got {camera.shape}")
    if not np.all(np.isfinite(camera)):
        raise ValueError(f"{name} has non-finite entries")
    if not camera.any():
        raise ValueError(f"{name} is all zeros")
    singular = _singular_values(camera.tobytes())
    if not singular[0] > 0 or singular[2] <= RANK_TOL * singular[0]:
        raise ValueError(
            f"{name} must have rank 3, got singular values {np.array2string(singular, precision=3)}"
        )
    if len(_VALID_CAMERAS) >= 128:
        _VALID_CAMERAS.clear()
    _VALID_CAMERAS.add(camera.tobytes())
    return camera


#: Bytes of float64 (3, 4) cameras that passed :func:`as_camera` (bounded; cleared when full).
_VALID_CAMERAS: set[bytes] = set()


@lru_cache(maxsize=128)
def _singular_values(camera: bytes) -> NDArray[np.float64]:
    """Singular values of a (3, 4) camera (bytes) scaled to max |entry| 1; cached per rig."""
    P = np.frombuffer(camera).reshape(3, 4)
    values = np.asarray(np.linalg.svd(P / np.abs(P).max(), compute_uv=False), dtype=np.float64)
    values.flags.writeable = False
    return values


def as_cameras(Ps: ArrayLike, name: str = "Ps") -> NDArray[np.float64]:
    """Return a stack of cameras as float64 (V, 3, 4), each validated as in :func:`as_camera`."""
    cameras = _as_real_float64(Ps, name)
    if cameras.ndim != 3 or cameras.shape[1:] != (3, 4):
        raise ValueError(f"{name} must have shape (V, 3, 4), got {cameras.shape}")
    key = cameras.tobytes()
    if key in _VALID_RIGS:
        return cameras  # checked before: a rig of more cameras than _VALID_CAMERAS holds too
    for index in range(cameras.shape[0]):
        as_camera(cameras[index], f"{name}[{index}]")
    if len(_VALID_RIGS) >= 32:
        _VALID_RIGS.clear()
    _VALID_RIGS.add(key)
    return cameras


#: Bytes of float64 (V, 3, 4) stacks that passed :func:`as_cameras` (bounded; cleared when full).
_VALID_RIGS: set[bytes] = set()


def as_points(x: ArrayLike, name: str = "x") -> NDArray[np.float64]:
    """Return image points as a float64 (N, 2) array.

    Parameters
    ----------
    x : array_like, shape (N, 2)
        Pixel coordinates (u, v), any real dtype. Rows may hold NaN or inf: they are flagged
        invalid downstream, not rejected here.
    name : str
        Name used in error messages.

    Returns
    -------
    ndarray, shape (N, 2)
        float64 copy or view of ``x``.

    Raises
    ------
    ValueError
        If ``x`` is not two-dimensional with two columns, or not real numeric.
    """
    points = _as_real_float64(x, name)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {points.shape}")
    return points


def as_point_pair(x0: ArrayLike, x1: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Validate two matched point arrays of equal length, shape (N, 2) each."""
    p0 = as_points(x0, "x0")
    p1 = as_points(x1, "x1")
    if p0.shape[0] != p1.shape[0]:
        raise ValueError(
            f"x0 and x1 must hold the same number of points, got {p0.shape[0]} and {p1.shape[0]}"
        )
    return p0, p1


def as_fundamental(F: ArrayLike) -> NDArray[np.float64]:
    """Return ``F`` as a finite float64 (3, 3) matrix that is not zero."""
    matrix = _as_real_float64(F, "F")
    if matrix.shape != (3, 3):
        raise ValueError(f"F must have shape (3, 3), got {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise ValueError("F has non-finite entries")
    if not np.any(matrix):
        raise ValueError("F is all zeros")
    return matrix
