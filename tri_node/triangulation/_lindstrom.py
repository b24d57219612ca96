"""Lindstrom's two-iteration correction ("Triangulation Made Easy", CVPR 2010).

The optimal corrections ``(D0, D1)`` of a match are parallel to the gradients of the epipolar
constraint at the corrected points. Each iteration fixes those gradients at the current estimate
and solves the constraint exactly along them, which for the bilinear constraint is a quadratic in
one step length. Two iterations reach the Polynomial method's minimiser to within rounding for
all but ill-conditioned matches; no rigid transformation or root finding is needed, which is what
makes it fast. Written from the method's description, in this project's conventions
(``x1^T F x0 = 0``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: Largest sin^2 of the angle between the corrections and the gradient accepted as converged;
#: the cost's relative excess is of the order of this number.
STATIONARY_TOL = 1e-10


def _step(c: Array, quad: Array, half_lin: Array) -> Array:
    """Smallest root mu of ``c - 2 half_lin mu + quad mu^2 = 0``; NaN if there is none."""
    with np.errstate(invalid="ignore", divide="ignore"):
        disc = half_lin * half_lin - quad * c
        root = np.sqrt(disc)
        return c / (half_lin + np.copysign(root, half_lin))


def lindstrom_correct(F: Array, x0: Array, x1: Array) -> tuple[Array, Array, NDArray[np.bool_]]:
    """Correct (N, 2) matches; see :func:`lindstrom_columns`, which does the work."""
    u0, v0, u1, v1, ok = lindstrom_columns(
        F,
        np.ascontiguousarray(x0[:, 0]),
        np.ascontiguousarray(x0[:, 1]),
        np.ascontiguousarray(x1[:, 0]),
        np.ascontiguousarray(x1[:, 1]),
    )
    return np.stack((u0, v0), axis=1), np.stack((u1, v1), axis=1), ok


def lindstrom_columns(
    F: Array, u0: Array, v0: Array, u1: Array, v1: Array
) -> tuple[Array, Array, Array, Array, NDArray[np.bool_]]:
    """Correct matches with two iterations of Lindstrom's method.

    Parameters
    ----------
    F : ndarray, shape (3, 3)
        Fundamental matrix with ``x1^T F x0 = 0`` (rank 2, normalised).
    u0, v0, u1, v1 : ndarray, shape (N,)
        Measured pixel coordinates in images 0 and 1 (float64, finite).

    Returns
    -------
    u0, v0, u1, v1 : ndarray, shape (N,)
        Corrected pixel coordinates on corresponding epipolar lines.
    ok : ndarray of bool, shape (N,)
        True where the result is a stationary point of the cost (to ``STATIONARY_TOL``);
        False where a step has no real solution (a gross outlier: the discriminant of the
        quadratic is negative), the result is not finite, or two iterations did not reach a
        stationary point. Callers fall back there.
    """
    f00, f01, f10, f11 = F[0, 0], F[0, 1], F[1, 0], F[1, 1]
    # Gradients of c = x1^T F x0 with respect to the pixel coordinates of x0 and of x1.
    n0x = f00 * u1 + f10 * v1 + F[2, 0]
    n0y = f01 * u1 + f11 * v1 + F[2, 1]
    n1x = f00 * u0 + f01 * v0 + F[0, 2]
    n1y = f10 * u0 + f11 * v0 + F[1, 2]
    c = u1 * n1x + v1 * n1y + (F[2, 0] * u0 + F[2, 1] * v0 + F[2, 2])
    # Iteration 1: D = mu * n; the constraint c - mu (n0.n0 + n1.n1) + mu^2 n1^T F~ n0 = 0.
    quad = n1x * (f00 * n0x + f01 * n0y) + n1y * (f10 * n0x + f11 * n0y)
    mu = _step(c, quad, 0.5 * (n0x * n0x + n0y * n0y + n1x * n1x + n1y * n1y))
    # Gradients at the corrected points: m0 = n0 - F~^T D1, m1 = n1 - F~ D0.
    d0x, d0y, d1x, d1y = mu * n0x, mu * n0y, mu * n1x, mu * n1y
    m0x = n0x - (f00 * d1x + f10 * d1y)
    m0y = n0y - (f01 * d1x + f11 * d1y)
    m1x = n1x - (f00 * d0x + f01 * d0y)
    m1y = n1y - (f10 * d0x + f11 * d0y)
    # Iteration 2: D = mu * m, solved exactly again.
    quad = m1x * (f00 * m0x + f01 * m0y) + m1y * (f10 * m0x + f11 * m0y)
    mu = _step(c, quad, 0.5 * (n0x * m0x + n0y * m0y + n1x * m1x + n1y * m1y))
    # Stationarity at the result: the corrections mu * m must be parallel to the constraint's
    # gradient g there (one Lagrange multiplier for both images). Two iterations leave an angle
    # where the cost is strongly curved along the pencil; flag those rows.
    g0x = n0x - mu * (f00 * m1x + f10 * m1y)
    g0y = n0y - mu * (f01 * m1x + f11 * m1y)
    g1x = n1x - mu * (f00 * m0x + f01 * m0y)
    g1y = n1y - mu * (f10 * m0x + f11 * m0y)
    dot = m0x * g0x + m0y * g0y + m1x * g1x + m1y * g1y
    mm = m0x * m0x + m0y * m0y + m1x * m1x + m1y * m1y
    gg = g0x * g0x + g0y * g0y + g1x * g1x + g1y * g1y
    with np.errstate(invalid="ignore"):
        ok = mm * gg - dot * dot <= STATIONARY_TOL * (mm * gg)
    return u0 - mu * m0x, v0 - mu * m0y, u1 - mu * m1x, v1 - mu * m1y, ok
