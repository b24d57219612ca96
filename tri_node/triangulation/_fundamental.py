"""Two-view epipolar geometry from projection matrices: F, camera centres and epipoles."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validate import as_camera

#: ||F|| of two unit-norm cameras below which their centres count as coincident.
BASELINE_TOL = 1e-12


def camera_centre(P: NDArray[np.float64]) -> NDArray[np.float64]:
    """Homogeneous camera centre, the right null vector of ``P``.

    Parameters
    ----------
    P : ndarray, shape (3, 4)
        Camera matrix of rank 3.

    Returns
    -------
    ndarray, shape (4,)
        Unit-norm C with ``P @ C = 0``; ``C[3] = 0`` for a camera at infinity. The sign makes the
        last non-negligible coordinate positive, so finite centres have ``C[3] > 0``.
    """
    cols = [np.delete(P, i, axis=1) for i in range(4)]
    centre = np.array([(-1.0) ** i * np.linalg.det(cols[i]) for i in range(4)])
    centre /= np.linalg.norm(centre)
    if centre[3] < 0 or (centre[3] == 0 and centre[np.flatnonzero(centre)[-1]] < 0):
        centre = -centre
    return centre


def fundamental_raw(P0: NDArray[np.float64], P1: NDArray[np.float64]) -> NDArray[np.float64]:
    """F with ``x1^T F x0 = 0`` from 4x4 determinants of the unit-norm cameras; not normalised."""
    A = P0 / np.abs(P0).max()  # max-abs first: norms of tiny or huge entries under/overflow
    B = P1 / np.abs(P1).max()
    A = A / np.linalg.norm(A)
    B = B / np.linalg.norm(B)
    F = np.empty((3, 3))
    for j in range(3):
        b_rows = np.delete(B, j, axis=0)
        for i in range(3):
            a_rows = np.delete(A, i, axis=0)
            F[j, i] = (-1.0) ** (i + j) * np.linalg.det(np.vstack((a_rows, b_rows)))
    return F


def normalise_fundamental(F: NDArray[np.float64]) -> NDArray[np.float64]:
    """Scale ``F`` to unit Frobenius norm with its largest-magnitude entry positive.

    The sign rule is deterministic: of the entries of largest absolute value, the first in
    row-major order is made positive. ``F`` and ``-F`` therefore normalise to the same matrix.
    """
    flat = F.ravel()
    pivot = flat[int(np.argmax(np.abs(flat)))]
    out: NDArray[np.float64] = F / (np.linalg.norm(F) * np.sign(pivot))
    return out


def fundamental_from_projections(P0: ArrayLike, P1: ArrayLike) -> NDArray[np.float64]:
    """Fundamental matrix of two cameras, in the convention ``x1^T F x0 = 0``.

    Parameters
    ----------
    P0, P1 : array_like, shape (3, 4)
        Camera matrices of images 0 and 1, any projective frame, rank 3.

    Returns
    -------
    ndarray, shape (3, 3)
        F of rank 2 with unit Frobenius norm; of its entries of largest magnitude the first (in
        row-major order) is positive, so the sign is deterministic. ``x0`` and ``x1`` are
        homogeneous pixels in images 0 and 1.

    Raises
    ------
    ValueError
        If a camera has the wrong shape, non-finite entries or rank < 3, or if the two cameras
        share their centre (zero baseline or pure rotation), where F is undefined.

    Notes
    -----
    Each entry is a 4x4 determinant of two rows of each camera (Hartley & Zisserman, eq. 17.3),
    which needs neither a pseudo-inverse nor a finite camera centre.

    Examples
    --------
    Two cameras one unit apart along x (normalised image coordinates): the epipolar lines are
    the rows ``v = const``.

    >>> import numpy as np
    >>> from tri_node.triangulation import fundamental_from_projections
    >>> P0 = np.hstack([np.eye(3), np.zeros((3, 1))])  # camera 0 at the origin
    >>> P1 = np.hstack([np.eye(3), [[-1.0], [0.0], [0.0]]])  # camera 1 at x = 1
    >>> F = fundamental_from_projections(P0, P1)
    >>> F.shape, bool(np.allclose(F * np.sqrt(2), [[0, 0, 0], [0, 0, 1], [0, -1, 0]]))
    ((3, 3), True)
    >>> X = np.array([0.2, -0.1, 5.0, 1.0])  # a point 5 units in front of the cameras
    >>> bool(abs((P1 @ X) @ F @ (P0 @ X)) < 1e-12)
    True

    Cameras with one centre have no fundamental matrix:

    >>> fundamental_from_projections(P0, P0)
    Traceback (most recent call last):
        ...
    ValueError: P0 and P1 share their camera centre (zero baseline or pure rotation): ...
    """
    A = as_camera(P0, "P0")
    B = as_camera(P1, "P1")
    F = fundamental_raw(A, B)
    if np.linalg.norm(F) <= BASELINE_TOL:
        raise ValueError(
            "P0 and P1 share their camera centre (zero baseline or pure rotation): "
            "the fundamental matrix is undefined"
        )
    return normalise_fundamental(F)


def epipoles(F: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return the unit epipoles ``e0`` (``F @ e0 = 0``) and ``e1`` (``e1 @ F = 0``).

    Parameters
    ----------
    F : ndarray, shape (3, 3)
        Fundamental matrix, ``x1^T F x0 = 0``. Taken as rank 2: the null vectors come from its
        smallest singular value.

    Returns
    -------
    e0, e1 : ndarray, shape (3,)
        Homogeneous epipoles; ``e[2] = 0`` means the epipole is at infinity.
    """
    U, _, Vt = np.linalg.svd(F)
    return Vt[2].copy(), U[:, 2].copy()
