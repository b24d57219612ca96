"""A projective reconstruction from matches and its upgrade to a known Euclidean frame (section 7).

Used by the real-data experiment: ``F`` by the normalised eight-point algorithm, the canonical
camera pair of that ``F`` and the 3D homography that maps the projective points onto the
ground truth.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["canonical_cameras", "eight_point", "fit_homography_3d"]

Array = NDArray[np.float64]


def _similarity(points: Array) -> Array:
    """Isotropic normalisation (Hartley): centroid to 0, mean distance to sqrt(dim)."""
    dim = points.shape[1]
    centre = points.mean(axis=0)
    spread = float(np.mean(np.linalg.norm(points - centre, axis=1)))
    s = math.sqrt(dim) / spread
    T = np.eye(dim + 1)
    T[:dim, :dim] *= s
    T[:dim, dim] = -s * centre
    return T


def eight_point(x0: Array, x1: Array) -> Array:
    """Normalised eight-point estimate of ``F`` (``x1^T F x0 = 0``), rank 2, unit norm.

    Parameters
    ----------
    x0, x1 : ndarray, shape (N, 2)
        Corresponding pixels, N >= 8.

    Returns
    -------
    F : ndarray, shape (3, 3)
        Fundamental matrix, unit Frobenius norm.
    """
    T0, T1 = _similarity(x0), _similarity(x1)
    h0 = np.column_stack((x0, np.ones(len(x0)))) @ T0.T
    h1 = np.column_stack((x1, np.ones(len(x1)))) @ T1.T
    A = np.einsum("ni,nj->nij", h1, h0).reshape(len(x0), 9)
    Fn = np.linalg.svd(A)[2][-1].reshape(3, 3)
    U, s, Vt = np.linalg.svd(Fn)
    Fn = U @ np.diag([s[0], s[1], 0.0]) @ Vt
    F = T1.T @ Fn @ T0
    return np.asarray(F / np.linalg.norm(F), dtype=np.float64)


def canonical_cameras(F: Array, v: Array) -> tuple[Array, Array]:
    """Return cameras of a projective reconstruction with fundamental matrix ``F`` (HZ 9.15).

    ``P0 = (I | 0)`` and ``P1 = ([e1]_x F + e1 v^T | e1)`` with ``e1`` the epipole in image 1
    (``F^T e1 = 0``). The vector ``v`` makes the left 3x3 block of ``P1`` invertible (with
    ``v = 0`` it has rank 2), so the Midpoint method can run in this frame too.

    Parameters
    ----------
    F : ndarray, shape (3, 3)
        Fundamental matrix, ``x1^T F x0 = 0``.
    v : ndarray, shape (3,)
        Free vector of the family of camera pairs with this ``F``.

    Returns
    -------
    P0, P1 : ndarray, shape (3, 4)
        Cameras in a projective frame.
    """
    e1 = np.linalg.svd(F.T)[2][-1]
    ex = np.array([[0.0, -e1[2], e1[1]], [e1[2], 0.0, -e1[0]], [-e1[1], e1[0], 0.0]])
    P0 = np.hstack((np.eye(3), np.zeros((3, 1))))
    P1 = np.hstack((ex @ F + np.outer(e1, v), e1[:, None]))
    return P0, P1


def fit_homography_3d(X_from: Array, X_to: Array) -> Array:
    """Least-squares 4x4 ``H`` with ``H X_from ~ (X_to, 1)`` (linear, normalised DLT).

    Parameters
    ----------
    X_from : ndarray, shape (N, 4)
        Homogeneous points in the source frame, N >= 5.
    X_to : ndarray, shape (N, 3)
        Euclidean points in the target frame.

    Returns
    -------
    H : ndarray, shape (4, 4)
        Transformation of homogeneous points, unit Frobenius norm.
    """
    T = _similarity(X_to)
    Y = np.column_stack((X_to, np.ones(len(X_to)))) @ T.T
    Xf = X_from / np.linalg.norm(X_from, axis=1, keepdims=True)
    n = len(Xf)
    A = np.zeros((3 * n, 16))
    for i in range(3):
        # Y_i (h4 . X) - Y_4 (h_i . X) = 0 for the three Euclidean coordinates.
        A[i::3, 4 * i : 4 * i + 4] = -Y[:, 3:4] * Xf
        A[i::3, 12:16] = Y[:, i : i + 1] * Xf
    Hn = np.linalg.svd(A)[2][-1].reshape(4, 4)
    H = np.linalg.inv(T) @ Hn
    return np.asarray(H / np.linalg.norm(H), dtype=np.float64)
