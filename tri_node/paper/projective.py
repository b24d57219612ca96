"""A projective reconstruction from matches and its upgrade to a known Euclidean frame (section 7).

Used by the real-data experiment: ``F`` by the normalised eight-point algorithm, the canonical
camera pair of that ``F`` (with :func:`canonical_v` choosing which plane it sends to infinity)
and the 3D homography that maps the projective points onto the ground truth; and by the
non-convergence study, whose ``canonical`` frame is related to the Euclidean one by
:func:`frame_change`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["canonical_cameras", "canonical_v", "eight_point", "fit_homography_3d", "frame_change"]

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


#: Largest relative residual of :func:`frame_change` for two pairs with the same F.
FRAME_CHANGE_RTOL = 1e-8


def frame_change(P0: Array, P1: Array, Q0: Array, Q1: Array) -> Array:
    """Return the ``H`` taking the frame of ``(P0, P1)`` to that of ``(Q0, Q1)``.

    ``H`` maps homogeneous points of the first frame to the second, with ``Q0 H = P0`` exactly
    and ``Q1 H = beta P1`` for some scalar ``beta`` (a camera pair is fixed by its fundamental
    matrix up to a 3D homography and the scale of each camera). Found as the linear
    least-squares solution of those 24 equations in the 16 entries of ``H`` and ``beta``.

    Parameters
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Cameras in the first frame.
    Q0, Q1 : ndarray, shape (3, 4)
        Cameras in the second frame, with the same fundamental matrix.

    Returns
    -------
    H : ndarray, shape (4, 4)
        Invertible transformation of homogeneous points, so that ``P_k inv(H)`` is ``Q_k`` up to
        the scale of ``Q1``.

    Raises
    ------
    ValueError
        If the two pairs are not related by a homography (a relative residual above
        :data:`FRAME_CHANGE_RTOL`).
    """
    A = np.zeros((24, 17))
    b = np.zeros(24)
    for i in range(3):
        for j in range(4):
            # (Q0 H)[i, j] = P0[i, j] and (Q1 H)[i, j] - beta P1[i, j] = 0; H[k, j] is entry 4k + j.
            A[4 * i + j, j:16:4] = Q0[i]
            b[4 * i + j] = P0[i, j]
            A[12 + 4 * i + j, j:16:4] = Q1[i]
            A[12 + 4 * i + j, 16] = -P1[i, j]
    sol = np.linalg.lstsq(A, b, rcond=None)[0]
    residual = float(np.linalg.norm(A @ sol - b)) / float(np.linalg.norm(b))
    if not residual <= FRAME_CHANGE_RTOL:
        raise ValueError(
            f"the camera pairs are not related by a homography (relative residual {residual:.2g})"
        )
    return np.asarray(sol[:16].reshape(4, 4), dtype=np.float64)


def canonical_v(F: Array, P0: Array, P1: Array, plane: Array) -> Array:
    """Return the ``v`` of :func:`canonical_cameras` whose frame sends ``plane`` to infinity.

    With ``H0`` the :func:`frame_change` from ``(P0, P1)`` to the pair of ``v = 0``, ``H0``'s
    top three rows are ``P0`` and the pair of ``v`` is the pair of ``0`` followed by
    ``[[I, 0], [v^T, 1]]``; its plane at infinity is the last row of the frame change,
    ``t - P0^T v`` with ``t`` the last row of ``H0``. Solving ``t - P0^T v = k plane`` for ``v``
    and ``k`` gives the frame.

    Parameters
    ----------
    F : ndarray, shape (3, 3)
        Fundamental matrix of the pair (``x1^T F x0 = 0``).
    P0, P1 : ndarray, shape (3, 4)
        The Euclidean cameras (finite, with fundamental matrix ``F``).
    plane : ndarray, shape (4,)
        Homogeneous plane in the Euclidean frame, not through camera 0's centre.

    Returns
    -------
    v : ndarray, shape (3,)
        ``canonical_cameras(F, v)`` is a pair whose frame has ``plane`` at infinity.
    """
    H0 = frame_change(P0, P1, *canonical_cameras(F, np.zeros(3)))
    sol = np.linalg.solve(np.column_stack((P0.T, plane)), H0[3])
    return np.asarray(sol[:3], dtype=np.float64)
