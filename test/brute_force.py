"""Brute-force two-view correction and V-view minimum, independent of the core's formulas.

Test helper. The V-view search (:func:`multiview_minimum`) is described in its own section at
the end of the module; what follows describes the two-view correction.

The problem (Hartley & Sturm 1997, eq. 2 and 3): given measured pixels ``x0 <-> x1`` and a
fundamental matrix ``F`` (``x1^T F x0 = 0``), find the pair of corresponding epipolar lines
``(l0, l1)`` minimising ``d(x0, l0)^2 + d(x1, l1)^2`` (``"l2"``) or ``d(x0, l0) + d(x1, l1)``
(``"l1"``); the corrected points are the orthogonal projections of the measurements onto the
optimal lines.

This module deliberately does not use the paper's ``t`` parametrisation, its rigid
transformations or its polynomials. Instead:

1. Each image is moved by a similarity (translate the measurement to the origin, scale by
   ``1 / s``, the same ``s`` in both images) -- distances scale by ``1 / s`` and nothing else
   changes. ``s`` is the cheap upper bound ``min(d(x1, F x0), d(x0, F^T x1))`` on both
   distances at the optimum, so in the new frame the optimal lines pass within distance 1 of
   the origin and the pencils are well conditioned.
2. The pencil of lines through the epipole ``e0`` (right null vector of ``F``; it may be at
   infinity) is parametrised by an angle: ``l0(theta) = cos(theta) b1 + sin(theta) b2`` with
   ``(b1, b2)`` an orthonormal basis of the orthogonal complement of ``e0``;
   ``theta in [0, pi)`` covers every line once. The corresponding line in image 1 is
   ``l1 = F (e0 x l0)``: ``e0 x l0`` is a point of ``l0`` other than ``e0``. The same is done
   the other way round (``phi`` for the pencil through ``e1``, ``l0 = F^T (e1 x l1)``).
3. A uniform grid of ``samples`` angles in each pencil is evaluated (a dip that is narrow in
   one parametrisation is wide in the other, so one of the two grids resolves it); the best few
   sampled local minima of each grid are refined by golden-section search between their grid
   neighbours, in that grid's own angle, to about 1e-16 rad. The two lines through the
   measurements themselves (the kinks of the l1 cost) are candidates too, and the smallest
   cost wins.

Because every value it reports is the exact cost of an actual pair of corresponding lines, the
brute-force minimum can only err upwards (a missed narrow dip), never below the true minimum, up
to rounding. Everything is vectorised over ``N`` independent cases, each with its own ``F``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "BruteForce",
    "CostKind",
    "ViewsMinimum",
    "brute_force_correct",
    "cost_curve",
    "cost_of",
    "epipolar_distance",
    "epipolar_residual",
    "local_minima_count",
    "multiview_minimum",
    "reference_fundamental",
]

FloatArray = NDArray[np.float64]
CostKind = Literal["l2", "l1"]

_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0


@dataclass(frozen=True)
class BruteForce:
    """Result of :func:`brute_force_correct`.

    Attributes
    ----------
    cost : ndarray, shape (N,)
        Minimum of ``d0^2 + d1^2`` (pixels^2, ``"l2"``) or ``d0 + d1`` (pixels, ``"l1"``).
    x0_hat, x1_hat : ndarray, shape (N, 2)
        Corrected points: orthogonal projections of ``x0`` / ``x1`` onto the optimal lines
        (pixels).
    l0, l1 : ndarray, shape (N, 3)
        The optimal corresponding epipolar lines in pixel coordinates, scaled so that
        ``l[:2]`` has unit norm.
    """

    cost: FloatArray
    x0_hat: FloatArray
    x1_hat: FloatArray
    l0: FloatArray
    l1: FloatArray


# --------------------------------------------------------------------------------------------
# Residuals and costs of given corrected points
# --------------------------------------------------------------------------------------------


def _homog(x: FloatArray) -> FloatArray:
    return np.concatenate([x, np.ones((*x.shape[:-1], 1))], axis=-1)


def _as_points(name: str, x: ArrayLike) -> FloatArray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {a.shape}")
    return a


def _as_fundamental(F: ArrayLike, n: int) -> FloatArray:
    a = np.asarray(F, dtype=np.float64)
    if a.shape == (3, 3):
        return np.broadcast_to(a, (n, 3, 3)).copy()
    if a.shape == (n, 3, 3):
        return a.copy()
    raise ValueError(f"F must have shape (3, 3) or ({n}, 3, 3), got {a.shape}")


def epipolar_residual(F: ArrayLike, x0: ArrayLike, x1: ArrayLike) -> FloatArray:
    """Scale-free algebraic epipolar residual.

    ``|x1^T F x0| / (||F||_F ||x0|| ||x1||)`` with ``x0``, ``x1`` the homogeneous pixel vectors
    ``(u, v, 1)``. It is invariant to the scale and sign of ``F``, is 0 for an exact match and
    at most 1. For pixel coordinates of magnitude ``m`` a value ``r`` corresponds roughly to a
    point-to-epipolar-line distance of ``r * m`` pixels or less.

    Parameters
    ----------
    F : ndarray, shape (3, 3) or (N, 3, 3)
        Fundamental matrix, ``x1^T F x0 = 0``.
    x0, x1 : ndarray, shape (N, 2)
        Points in image 0 and image 1 (pixels).

    Returns
    -------
    residual : ndarray, shape (N,)
        Dimensionless residual.
    """
    a0, a1 = _as_points("x0", x0), _as_points("x1", x1)
    Fs = _as_fundamental(F, a0.shape[0])
    h0, h1 = _homog(a0), _homog(a1)
    num = np.abs(np.einsum("ni,nij,nj->n", h1, Fs, h0))
    den = np.linalg.norm(Fs, axis=(1, 2)) * np.linalg.norm(h0, axis=1) * np.linalg.norm(h1, axis=1)
    return np.asarray(num / den, dtype=np.float64)


def epipolar_distance(F: ArrayLike, x0: ArrayLike, x1: ArrayLike) -> FloatArray:
    """Larger of the two point-to-epipolar-line distances (pixels).

    ``max(d(x1, F x0), d(x0, F^T x1))``; 0 for an exact match.

    Parameters
    ----------
    F : ndarray, shape (3, 3) or (N, 3, 3)
        Fundamental matrix, ``x1^T F x0 = 0``.
    x0, x1 : ndarray, shape (N, 2)
        Points in image 0 and image 1 (pixels).

    Returns
    -------
    distance : ndarray, shape (N,)
        Pixels; ``nan`` where a point is an epipole (its epipolar line is undefined).
    """
    a0, a1 = _as_points("x0", x0), _as_points("x1", x1)
    Fs = _as_fundamental(F, a0.shape[0])
    h0, h1 = _homog(a0), _homog(a1)
    line1 = np.einsum("nij,nj->ni", Fs, h0)
    line0 = np.einsum("nji,nj->ni", Fs, h1)
    with np.errstate(divide="ignore", invalid="ignore"):
        d1 = np.abs(np.sum(line1 * h1, axis=1)) / np.linalg.norm(line1[:, :2], axis=1)
        d0 = np.abs(np.sum(line0 * h0, axis=1)) / np.linalg.norm(line0[:, :2], axis=1)
    return np.asarray(np.maximum(d0, d1), dtype=np.float64)


def cost_of(
    F: ArrayLike,
    x0: ArrayLike,
    x1: ArrayLike,
    x0_hat: ArrayLike,
    x1_hat: ArrayLike,
    *,
    cost: CostKind = "l2",
    feasibility_tol: float | None = None,
) -> FloatArray:
    """Cost of given corrected points.

    ``|x0 - x0_hat|^2 + |x1 - x1_hat|^2`` (``"l2"``, pixels^2) or
    ``|x0 - x0_hat| + |x1 - x1_hat|`` (``"l1"``, pixels).

    Parameters
    ----------
    F : ndarray, shape (3, 3) or (N, 3, 3)
        Fundamental matrix; used only when ``feasibility_tol`` is given.
    x0, x1 : ndarray, shape (N, 2)
        Measured points (pixels).
    x0_hat, x1_hat : ndarray, shape (N, 2)
        Corrected points (pixels).
    cost : {"l2", "l1"}, optional
        Which cost.
    feasibility_tol : float, optional
        If given, rows whose :func:`epipolar_residual` exceeds it get cost ``inf``, so that an
        infeasible pair can never look better than the constrained optimum.

    Returns
    -------
    value : ndarray, shape (N,)
        The cost per row.
    """
    a0, a1 = _as_points("x0", x0), _as_points("x1", x1)
    h0, h1 = _as_points("x0_hat", x0_hat), _as_points("x1_hat", x1_hat)
    d0 = np.linalg.norm(a0 - h0, axis=1)
    d1 = np.linalg.norm(a1 - h1, axis=1)
    if cost == "l2":
        value = d0**2 + d1**2
    elif cost == "l1":
        value = d0 + d1
    else:
        raise ValueError(f"cost must be 'l2' or 'l1', got {cost!r}")
    if feasibility_tol is not None:
        value = np.where(epipolar_residual(F, h0, h1) <= feasibility_tol, value, np.inf)
    return np.asarray(value, dtype=np.float64)


def reference_fundamental(P0: ArrayLike, P1: ArrayLike) -> FloatArray:
    """Fundamental matrix of two cameras, ``F = [e1]_x P1 P0^+`` (HZ eq. 9.1).

    Computed independently of the core (pseudo-inverse construction), normalised to unit
    Frobenius norm; the sign is whatever the construction gives.

    Parameters
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Camera matrices of rank 3 with distinct centres.

    Returns
    -------
    F : ndarray, shape (3, 3)
        ``x1^T F x0 = 0`` for corresponding pixels ``x0`` (image 0) and ``x1`` (image 1).
    """
    A0 = np.asarray(P0, dtype=np.float64)
    A1 = np.asarray(P1, dtype=np.float64)
    C0 = np.linalg.svd(A0)[2][-1]
    e1 = A1 @ C0
    ex = np.array([[0.0, -e1[2], e1[1]], [e1[2], 0.0, -e1[0]], [-e1[1], e1[0], 0.0]])
    F = ex @ A1 @ np.linalg.pinv(A0)
    return np.asarray(F / np.linalg.norm(F), dtype=np.float64)


# --------------------------------------------------------------------------------------------
# The brute force
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Frame:
    """Per-case normalised frame: both measurements at the origin, common scale ``s``.

    ``l0(theta) = cos(theta) b[0] + sin(theta) b[1]`` and its partner
    ``l1(theta) = Fn (e0 x l0(theta)) = cos(theta) g[0] + sin(theta) g[1]``;
    ``l1(phi) = cos(phi) c[0] + sin(phi) c[1]`` and ``l0(phi) = Fn^T (e1 x l1(phi))
    = cos(phi) h[0] + sin(phi) h[1]``.
    """

    Fn: FloatArray  # (N, 3, 3) F in the normalised frames, unit Frobenius norm
    e0: FloatArray  # (N, 3) unit right null vector of Fn
    e1: FloatArray  # (N, 3) unit left null vector of Fn
    b: FloatArray  # (N, 2, 3) orthonormal basis of e0's complement
    c: FloatArray  # (N, 2, 3) orthonormal basis of e1's complement
    g: FloatArray  # (N, 2, 3) Fn (e0 x b[i])
    h: FloatArray  # (N, 2, 3) Fn^T (e1 x c[i])


def _line_distance(line: FloatArray) -> FloatArray:
    """Distance from the origin to lines ``(..., 3)``; ``inf`` for the line at infinity."""
    a, b, c = line[..., 0], line[..., 1], line[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.abs(c) / np.sqrt(a * a + b * b)
    return np.asarray(np.where(np.isnan(d), np.inf, d), dtype=np.float64)


def _bound(Fs: FloatArray, x0: FloatArray, x1: FloatArray) -> FloatArray:
    """``min(d(x1, F x0), d(x0, F^T x1))`` (pixels); ``nan`` if both points are epipoles."""
    h0, h1 = _homog(x0), _homog(x1)
    line1 = np.einsum("nij,nj->ni", Fs, h0)
    line0 = np.einsum("nji,nj->ni", Fs, h1)
    with np.errstate(divide="ignore", invalid="ignore"):
        d1 = np.abs(np.sum(line1 * h1, axis=1)) / np.hypot(line1[:, 0], line1[:, 1])
        d0 = np.abs(np.sum(line0 * h0, axis=1)) / np.hypot(line0[:, 0], line0[:, 1])
    return np.asarray(np.fmin(d0, d1), dtype=np.float64)


def _frame(Fs: FloatArray, x0: FloatArray, x1: FloatArray, s: FloatArray) -> _Frame:
    n = Fs.shape[0]
    # Inverse similarities: x_pixel = Tinv @ x_normalised.
    T0inv = np.zeros((n, 3, 3))
    T1inv = np.zeros((n, 3, 3))
    for Tinv, x in ((T0inv, x0), (T1inv, x1)):
        Tinv[:, 0, 0] = s
        Tinv[:, 1, 1] = s
        Tinv[:, :2, 2] = x
        Tinv[:, 2, 2] = 1.0
    Fn = np.einsum("nji,njk,nkl->nil", T1inv, Fs, T0inv)
    Fn /= np.linalg.norm(Fn, axis=(1, 2))[:, None, None]
    U, _, Vt = np.linalg.svd(Fn)
    e0, e1 = Vt[:, 2, :], U[:, :, 2]
    b = Vt[:, :2, :]
    c = np.transpose(U[:, :, :2], (0, 2, 1))
    g = np.einsum("nij,nkj->nki", Fn, np.cross(e0[:, None, :], b))
    h = np.einsum("nji,nkj->nki", Fn, np.cross(e1[:, None, :], c))
    return _Frame(Fn=Fn, e0=e0, e1=e1, b=b, c=c, g=g, h=h)


def _combine(vectors: FloatArray, angle: FloatArray) -> FloatArray:
    """``cos(angle) v[0] + sin(angle) v[1]`` for ``vectors (N, 2, 3)``, ``angle (N, K)``."""
    return np.asarray(
        np.cos(angle)[..., None] * vectors[:, None, 0, :]
        + np.sin(angle)[..., None] * vectors[:, None, 1, :],
        dtype=np.float64,
    )


def _lines_from_theta(fr: _Frame, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Lines ``(l0, l1)`` for angles ``theta (N, K)`` in the pencil through ``e0``."""
    return _combine(fr.b, theta), _combine(fr.g, theta)


def _lines_from_phi(fr: _Frame, phi: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Lines ``(l0, l1)`` for angles ``phi (N, K)`` in the pencil through ``e1``."""
    return _combine(fr.h, phi), _combine(fr.c, phi)


def _own_angle(line: FloatArray, basis: FloatArray) -> FloatArray:
    """Angle in ``[0, pi)`` of lines ``(N, 3)`` in the orthonormal ``basis (N, 2, 3)``."""
    u = np.sum(line * basis[:, 0, :], axis=1)
    v = np.sum(line * basis[:, 1, :], axis=1)
    return np.asarray(np.mod(np.arctan2(v, u), np.pi)[:, None], dtype=np.float64)


def _cost(d0: FloatArray, d1: FloatArray, kind: CostKind) -> FloatArray:
    if kind == "l2":
        return np.asarray(d0 * d0 + d1 * d1, dtype=np.float64)
    return np.asarray(d0 + d1, dtype=np.float64)


def _cost_of_lines(l0: FloatArray, l1: FloatArray, kind: CostKind) -> FloatArray:
    return _cost(_line_distance(l0), _line_distance(l1), kind)


def _golden(
    func: Callable[[FloatArray], FloatArray], lo: FloatArray, hi: FloatArray, iterations: int
) -> tuple[FloatArray, FloatArray]:
    """Vectorised golden-section minimisation of ``func`` on ``[lo, hi]`` (elementwise)."""
    a, b = lo.copy(), hi.copy()
    x1 = b - _GOLDEN * (b - a)
    x2 = a + _GOLDEN * (b - a)
    f1, f2 = func(x1), func(x2)
    for _ in range(iterations):
        left = f1 <= f2  # the minimum is in [a, x2]: drop (x2, b]
        a = np.where(left, a, x1)
        b = np.where(left, x2, b)
        nx1 = np.where(left, b - _GOLDEN * (b - a), x2)
        nx2 = np.where(left, x1, a + _GOLDEN * (b - a))
        fe = func(np.where(left, nx1, nx2))
        f1, f2 = np.where(left, fe, f2), np.where(left, f1, fe)
        x1, x2 = nx1, nx2
    return np.where(f1 <= f2, x1, x2), np.minimum(f1, f2)


def _check_inputs(
    F: ArrayLike, x0: ArrayLike, x1: ArrayLike, cost: str
) -> tuple[FloatArray, FloatArray, FloatArray]:
    a0, a1 = _as_points("x0", x0), _as_points("x1", x1)
    if a0.shape != a1.shape:
        raise ValueError(f"x0 and x1 must have the same shape, got {a0.shape} and {a1.shape}")
    if cost not in ("l2", "l1"):
        raise ValueError(f"cost must be 'l2' or 'l1', got {cost!r}")
    Fs = _as_fundamental(F, a0.shape[0])
    if not (np.all(np.isfinite(a0)) and np.all(np.isfinite(a1)) and np.all(np.isfinite(Fs))):
        raise ValueError("brute force needs finite F, x0 and x1")
    return Fs, a0, a1


def _solve(
    Fs: FloatArray,
    x0: FloatArray,
    x1: FloatArray,
    kind: CostKind,
    samples: int,
    candidates: int,
    iterations: int,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    r = _bound(Fs, x0, x1)
    trivial = ~(r > 0.0)  # exact match, or a point at its epipole: the minimum is 0
    s = np.where(trivial, 1.0, r)
    fr = _frame(Fs, x0, x1, s)

    step = np.pi / samples
    grid = np.arange(samples) * step
    cos, sin = np.cos(grid), np.sin(grid)

    def grid_cost(v0: FloatArray, v1: FloatArray) -> FloatArray:
        """Cost of ``cos(grid) v[0] + sin(grid) v[1]`` line pairs, shape (N, samples)."""
        d = []
        for v in (v0, v1):
            comp = [cos * v[:, 0, j, None] + sin * v[:, 1, j, None] for j in range(3)]
            with np.errstate(divide="ignore", invalid="ignore"):
                dist = np.abs(comp[2]) / np.sqrt(comp[0] ** 2 + comp[1] ** 2)
            d.append(np.where(np.isnan(dist), np.inf, dist))
        return _cost(d[0], d[1], kind)

    def best_local_minima(values: FloatArray) -> NDArray[np.intp]:
        """Return indices (N, k) of the smallest sampled local minima on the circle."""
        prev, nxt = np.roll(values, 1, axis=1), np.roll(values, -1, axis=1)
        masked = np.where((values <= prev) & (values <= nxt), values, np.inf)
        k = min(candidates, samples)
        return np.argpartition(masked, k - 1, axis=1)[:, :k]

    # Each pencil's own uniform grid resolves the dips that are narrow in the other one; every
    # sampled local minimum is bracketed by its two grid neighbours and refined in that
    # parametrisation.
    t_mid = np.asarray(best_local_minima(grid_cost(fr.b, fr.g)) * step, dtype=np.float64)
    p_mid = np.asarray(best_local_minima(grid_cost(fr.h, fr.c)) * step, dtype=np.float64)

    def f_theta(t: FloatArray) -> FloatArray:
        return _cost_of_lines(*_lines_from_theta(fr, t), kind)

    def f_phi(q: FloatArray) -> FloatArray:
        return _cost_of_lines(*_lines_from_phi(fr, q), kind)

    t_best, _ = _golden(f_theta, t_mid - step, t_mid + step, iterations)
    p_best, _ = _golden(f_phi, p_mid - step, p_mid + step, iterations)
    # The two lines through the measurements themselves (the kinks of the l1 cost).
    origin = np.array([0.0, 0.0, 1.0])
    theta_c = _own_angle(np.cross(fr.e0, origin), fr.b)
    phi_d = _own_angle(np.cross(fr.e1, origin), fr.c)
    t_mid = np.concatenate([t_mid, theta_c], axis=1)
    p_mid = np.concatenate([p_mid, phi_d], axis=1)
    cand_t = _lines_from_theta(fr, np.concatenate([t_best, t_mid], axis=1))
    cand_p = _lines_from_phi(fr, np.concatenate([p_best, p_mid], axis=1))
    c0 = np.concatenate([cand_t[0], cand_p[0]], axis=1)
    c1 = np.concatenate([cand_t[1], cand_p[1]], axis=1)
    cvals = _cost_of_lines(c0, c1, kind)
    win = np.argmin(cvals, axis=1)[:, None]
    best0 = np.take_along_axis(c0, win[:, :, None], axis=1)[:, 0, :]
    best1 = np.take_along_axis(c1, win[:, :, None], axis=1)[:, 0, :]
    cost_n = np.take_along_axis(cvals, win, axis=1)[:, 0]

    # Back to pixels: orthogonal projections of the origin, scaled by s and shifted by x.
    def foot(line: FloatArray) -> FloatArray:
        nrm2 = line[:, 0] ** 2 + line[:, 1] ** 2
        return np.asarray(-line[:, 2:3] * line[:, :2] / nrm2[:, None], dtype=np.float64)

    def to_pixels(line: FloatArray, x: FloatArray) -> FloatArray:
        unit = line / np.hypot(line[:, 0], line[:, 1])[:, None]
        off = unit[:, 2] * s - unit[:, 0] * x[:, 0] - unit[:, 1] * x[:, 1]
        return np.column_stack([unit[:, 0], unit[:, 1], off])

    x0_hat = x0 + s[:, None] * foot(best0)
    x1_hat = x1 + s[:, None] * foot(best1)
    cost = cost_n * (s * s if kind == "l2" else s)
    l0_pix, l1_pix = to_pixels(best0, x0), to_pixels(best1, x1)

    if np.any(trivial):
        h0, h1 = _homog(x0[trivial]), _homog(x1[trivial])
        Ft = Fs[trivial]
        with np.errstate(divide="ignore", invalid="ignore"):
            g1 = np.einsum("nij,nj->ni", Ft, h0)
            g0 = np.einsum("nji,nj->ni", Ft, h1)
            g1 /= np.hypot(g1[:, 0], g1[:, 1])[:, None]
            g0 /= np.hypot(g0[:, 0], g0[:, 1])[:, None]
        x0_hat[trivial], x1_hat[trivial] = x0[trivial], x1[trivial]
        cost[trivial] = 0.0
        l0_pix[trivial], l1_pix[trivial] = g0, g1
    return cost, x0_hat, x1_hat, l0_pix, l1_pix


def brute_force_correct(
    F: ArrayLike,
    x0: ArrayLike,
    x1: ArrayLike,
    *,
    cost: CostKind = "l2",
    samples: int = 2048,
    candidates: int = 4,
    iterations: int = 64,
    chunk: int = 512,
) -> BruteForce:
    """Globally minimise the two-view correction cost by dense search plus refinement.

    Parameters
    ----------
    F : ndarray, shape (3, 3) or (N, 3, 3)
        Fundamental matrix (rank 2), one for all cases or one per case; ``x1^T F x0 = 0``.
    x0, x1 : ndarray, shape (N, 2)
        Measured points in image 0 and image 1 (pixels), finite.
    cost : {"l2", "l1"}, optional
        ``d0^2 + d1^2`` (eq. 3) or ``d0 + d1`` (section 5.4).
    samples : int, optional
        Angles sampled uniformly in each of the two pencils (``2 * samples`` line pairs).
    candidates : int, optional
        Number of best sampled local minima refined per case and pencil.
    iterations : int, optional
        Golden-section iterations; 64 shrink a bracket of ``pi / 2048`` below 1e-16 rad.
    chunk : int, optional
        Cases processed at once (bounds memory at about ``chunk * samples * 200`` bytes).

    Returns
    -------
    BruteForce
        Minimum cost, corrected points and optimal lines per case. Rows whose minimum is 0
        because the match is exact or a point is its epipole return the measurements unchanged
        (their lines are ``nan`` where undefined).
    """
    Fs, a0, a1 = _check_inputs(F, x0, x1, cost)
    kind: CostKind = "l2" if cost == "l2" else "l1"
    n = a0.shape[0]
    out_cost = np.zeros(n)
    out0, out1 = np.zeros((n, 2)), np.zeros((n, 2))
    lines0, lines1 = np.zeros((n, 3)), np.zeros((n, 3))
    for start in range(0, n, chunk):
        sl = slice(start, min(n, start + chunk))
        res = _solve(Fs[sl], a0[sl], a1[sl], kind, samples, candidates, iterations)
        out_cost[sl], out0[sl], out1[sl], lines0[sl], lines1[sl] = res
    return BruteForce(cost=out_cost, x0_hat=out0, x1_hat=out1, l0=lines0, l1=lines1)


def cost_curve(
    F: ArrayLike, x0: ArrayLike, x1: ArrayLike, theta: ArrayLike, *, cost: CostKind = "l2"
) -> FloatArray:
    """Evaluate the cost along the pencil angle ``theta`` (pixels^2 for l2, pixels for l1).

    ``theta`` is the angle of :func:`brute_force_correct`'s parametrisation of the pencil
    through ``e0`` in the normalised frame of each case; ``theta`` and ``theta + pi`` are the
    same line. Useful to count local minima (paper section 4.4, Fig. 1 and 2).

    Parameters
    ----------
    F : ndarray, shape (3, 3) or (N, 3, 3)
        Fundamental matrix.
    x0, x1 : ndarray, shape (N, 2)
        Measured points (pixels).
    theta : ndarray, shape (K,)
        Angles (radians).
    cost : {"l2", "l1"}, optional
        Which cost.

    Returns
    -------
    values : ndarray, shape (N, K)
        Cost of the line pair at each angle; ``inf`` where a line is the line at infinity.
    """
    Fs, a0, a1 = _check_inputs(F, x0, x1, cost)
    kind: CostKind = "l2" if cost == "l2" else "l1"
    r = _bound(Fs, a0, a1)
    s = np.where(r > 0.0, r, 1.0)
    fr = _frame(Fs, a0, a1, s)
    t = np.broadcast_to(np.asarray(theta, dtype=np.float64), (a0.shape[0], np.size(theta)))
    values = _cost_of_lines(*_lines_from_theta(fr, t), kind)
    scale = s * s if kind == "l2" else s
    return np.asarray(values * scale[:, None], dtype=np.float64)


def local_minima_count(
    F: ArrayLike, x0: ArrayLike, x1: ArrayLike, *, cost: CostKind = "l2", samples: int = 20000
) -> NDArray[np.int64]:
    """Count the strict local minima of the cost over the whole pencil (sampled).

    Parameters
    ----------
    F : ndarray, shape (3, 3) or (N, 3, 3)
        Fundamental matrix.
    x0, x1 : ndarray, shape (N, 2)
        Measured points (pixels).
    cost : {"l2", "l1"}, optional
        Which cost.
    samples : int, optional
        Uniform angles in ``[0, pi)``; minima narrower than ``pi / samples`` may be missed.

    Returns
    -------
    count : ndarray of int, shape (N,)
        Local minima on the circle of lines (the count does not depend on the
        parametrisation).
    """
    theta = np.arange(samples) * (np.pi / samples)
    v = cost_curve(F, x0, x1, theta, cost=cost)
    is_min = (v < np.roll(v, 1, axis=1)) & (v < np.roll(v, -1, axis=1))
    return np.asarray(np.sum(is_min, axis=1), dtype=np.int64)


# --------------------------------------------------------------------------------------------
# Seeded case sets shared by the optimality, Lindstrom and OpenCV tests
# --------------------------------------------------------------------------------------------

#: Pixel noise levels of the case sets (pixels per axis), the paper's range.
NOISE_LEVELS: tuple[float, ...] = (0.5, 1.0, 2.0, 5.0, 10.0)

#: Families of :func:`case_blocks`; the well-conditioned ones have no point near an epipole.
FAMILIES: tuple[str, ...] = (
    "c1_near",
    "c1_far",
    "c2",
    "random_pose",
    "rectified",
    "c1_near_projective",
    "c2_projective",
    "random_pose_projective",
    "outliers",
)
WELL_CONDITIONED: tuple[str, ...] = ("c2", "random_pose", "rectified", "c2_projective")


@dataclass(frozen=True)
class Block:
    """One scene of a case set: cameras, their reference ``F`` and the measured matches.

    Attributes
    ----------
    family : str
        One of :data:`FAMILIES`.
    sigma : float
        Pixel noise of the scene (pixels per axis).
    P0, P1 : ndarray, shape (3, 4)
        Cameras (moved into a random projective frame for the ``*_projective`` families).
    F : ndarray, shape (3, 3)
        :func:`reference_fundamental` of the cameras.
    x0, x1 : ndarray, shape (n, 2)
        Measured pixels.
    H : ndarray, shape (4, 4)
        Frame change applied to the scene's cameras (identity if none).
    """

    family: str
    sigma: float
    P0: FloatArray
    P1: FloatArray
    F: FloatArray
    x0: FloatArray
    x1: FloatArray
    H: FloatArray


def _scene_for(
    family: str, rng: np.random.Generator, n: int, sigma: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    from tri_node.data import scenes

    H = np.eye(4)
    if family.startswith("c1_near"):
        sc = scenes.configuration_1(rng, n=n, distance=0.15, sigma=sigma)
    elif family == "c1_far":
        sc = scenes.configuration_1(rng, n=n, distance=0.55, sigma=sigma)
    elif family.startswith("c2"):
        sc = scenes.configuration_2(rng, n=n, sigma=sigma)
    elif family.startswith("random_pose") or family == "outliers":
        sc = scenes.random_pose(rng, n=n, sigma=sigma)
    elif family == "rectified":
        sc = scenes.rectified(rng, n=n, sigma=sigma)
    else:  # pragma: no cover - guarded by FAMILIES
        raise ValueError(f"unknown family {family!r}")
    P0, P1 = sc.P0, sc.P1
    if family.endswith("_projective"):
        H = scenes.random_projective_frame(rng)
        P0, P1 = scenes.transform_cameras(P0, P1, H)
    x0, x1 = sc.x0.copy(), sc.x1.copy()
    if family == "outliers":
        # Gross mismatches: image-1 points 100..500 px off in a random direction.
        angle = rng.uniform(0.0, 2.0 * np.pi, n)
        x1 += rng.uniform(100.0, 500.0, n)[:, None] * np.column_stack(
            [np.cos(angle), np.sin(angle)]
        )
    return P0, P1, x0, x1, H


@cache
def case_blocks(
    scenes_per_level: int = 10, points: int = 25, seed: int = 20240611
) -> tuple[Block, ...]:
    """Build the seeded case set: every family x noise level x ``scenes_per_level`` scenes.

    With the defaults: 9 families x 5 noise levels x 10 scenes x 25 points = 11,250 cases.
    """
    rng = np.random.default_rng(seed)
    out = []
    for family in FAMILIES:
        for sigma in NOISE_LEVELS:
            for _ in range(scenes_per_level):
                P0, P1, x0, x1, H = _scene_for(family, rng, points, sigma)
                F = reference_fundamental(P0, P1)
                out.append(Block(family, sigma, P0, P1, F, x0, x1, H))
    return tuple(out)


@dataclass(frozen=True)
class Stacked:
    """All blocks of a case set concatenated (one row per case)."""

    family: NDArray[np.str_]
    block: NDArray[np.intp]
    F: FloatArray
    x0: FloatArray
    x1: FloatArray


@cache
def stacked_cases() -> Stacked:
    """Concatenate :func:`case_blocks` into per-case arrays."""
    blocks = case_blocks()
    sizes = [b.x0.shape[0] for b in blocks]
    return Stacked(
        family=np.repeat(np.array([b.family for b in blocks]), sizes),
        block=np.repeat(np.arange(len(blocks)), sizes),
        F=np.repeat(np.stack([b.F for b in blocks]), sizes, axis=0),
        x0=np.concatenate([b.x0 for b in blocks]),
        x1=np.concatenate([b.x1 for b in blocks]),
    )


@cache
def reference_minima(cost: CostKind) -> BruteForce:
    """Brute-force minima of every case of :func:`stacked_cases` (computed once per run)."""
    st = stacked_cases()
    return brute_force_correct(st.F, st.x0, st.x1, cost=cost)


def rounding_allowance(
    reference_cost: FloatArray, x0: FloatArray, x1: FloatArray, *, cost: CostKind = "l2"
) -> FloatArray:
    """Cost change caused by storing corrected points as float64 pixels (pixels^2 or pixels).

    A corrected coordinate of magnitude ``m`` is only representable to about ``m * eps``, and any
    implementation that moves the points into a translated and rotated frame and back loses a
    few such ulps more; moving a point by ``delta`` changes ``d^2`` by up to
    ``2 d delta + delta^2`` and ``d`` by ``delta``. This uses
    ``delta = 32 eps (max |coordinate| + 1)`` per case (about 7e-12 px at 1000 px), with ``d``
    bounded by ``sqrt(reference_cost)`` (l2) or ``reference_cost`` (l1).

    Parameters
    ----------
    reference_cost : ndarray, shape (N,)
        Brute-force minimum per case.
    x0, x1 : ndarray, shape (N, 2)
        Measured points (pixels).
    cost : {"l2", "l1"}, optional
        Which cost.

    Returns
    -------
    allowance : ndarray, shape (N,)
        Non-negative slack to add to the optimality tolerance.
    """
    m = np.maximum(np.abs(x0).max(axis=1), np.abs(x1).max(axis=1)) + 1.0
    delta = 32.0 * np.finfo(np.float64).eps * m
    if cost == "l2":
        return np.asarray(4.0 * np.sqrt(reference_cost) * delta + 2.0 * delta**2, dtype=np.float64)
    return np.asarray(2.0 * delta, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# V views: multi-start Nelder-Mead in inverse-depth coordinates
# --------------------------------------------------------------------------------------------
#
# The cost of a point seen in V views (the sum over the observing views of the squared pixel
# distances) is minimised without the core's formulas: no DLT, no pair of views, no
# Gauss-Newton. Every point is written in the coordinates of one observing camera a,
# ``(u, v, rho)``: the pixel it projects to in a and its inverse depth along that ray,
# ``X = (rho C_a + M_a^-1 (u, v, 1), rho)`` for ``P_a = (M_a | -M_a C_a)``. These coordinates
# are well scaled (pixels; rho relative to itself) for short baselines as for long ones, and
# ``rho`` running through zero covers the points at infinity and behind the camera.
#
# 1. Candidates: for every observing view, its measured ray sampled at the inverse depths
#    ``0`` and ``+-1 / d`` for ``d`` log-spaced from ``DEPTH_RANGE[0]`` to ``DEPTH_RANGE[1]``
#    scene units; each view's best sample starts a search, and so do the caller's points.
# 2. Each start runs a plain Nelder-Mead (reflect 1, expand 2, contract 1/2, shrink 1/2) for
#    ``iterations`` steps, vectorised over every start of every row.
#
# The minimum reported is the cost of an actual point, so it can only err upwards (a basin no
# start fell into), never below the true minimum.

#: Depths (scene units) of the candidate samples along each measured ray.
DEPTH_RANGE = (0.05, 1e4)


@dataclass(frozen=True)
class ViewsMinimum:
    """Result of :func:`multiview_minimum`.

    Attributes
    ----------
    cost : ndarray, shape (N,)
        Smallest cost found (pixels^2); ``inf`` for rows seen in fewer than two views.
    points : ndarray, shape (N, 4)
        Homogeneous points of that cost (unit norm).
    """

    cost: FloatArray
    points: FloatArray


def _views_cost(
    Ps: FloatArray, xs: FloatArray, seen: NDArray[np.bool_], X: FloatArray
) -> FloatArray:
    """Cost of homogeneous points X (M, 4) for rows whose pixels are xs (V, M, 2); inf if bad."""
    y = np.einsum("vij,mj->vmi", Ps, X)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        d = y[..., :2] / y[..., 2:] - np.where(seen[..., None], xs, 0.0)
        sq = np.where(seen, (d * d).sum(axis=2), 0.0).sum(axis=0)
    return np.where(np.isfinite(sq), sq, np.inf)


def _homogeneous(M_inv: FloatArray, C: FloatArray, p: FloatArray) -> FloatArray:
    """Return ``(rho C + M^-1 (u, v, 1), rho)`` for p (..., 3), M_inv (..., 3, 3), C (..., 3)."""
    ray = np.einsum("...ij,...j->...i", M_inv[..., :, :2], p[..., :2]) + M_inv[..., :, 2]
    return np.concatenate((p[..., 2:3] * C + ray, p[..., 2:3]), axis=-1)


def multiview_minimum(
    Ps: ArrayLike,
    xs: ArrayLike,
    *,
    starts: ArrayLike | None = None,
    samples: int = 20,
    iterations: int = 160,
) -> ViewsMinimum:
    """Minimise the V-view reprojection cost of each row by multi-start Nelder-Mead.

    Parameters
    ----------
    Ps : array_like, shape (V, 3, 4)
        Finite cameras ``(M | -M C)``, M invertible.
    xs : array_like, shape (V, N, 2)
        Pixels, NaN where a view did not observe the point.
    starts : array_like, shape (S, N, 4), optional
        Further starting points per row (homogeneous), e.g. the true points.
    samples : int, optional
        Depths sampled on each side of each measured ray (plus infinity).
    iterations : int, optional
        Nelder-Mead steps per start.

    Returns
    -------
    ViewsMinimum
        The smallest cost found per row and its point.
    """
    cams = np.asarray(Ps, dtype=np.float64)
    pix = np.asarray(xs, dtype=np.float64)
    V, n = pix.shape[0], pix.shape[1]
    seen: NDArray[np.bool_] = np.asarray(np.isfinite(pix).all(axis=2), dtype=bool)
    M_inv = np.linalg.inv(cams[:, :, :3])
    C = -np.einsum("vij,vj->vi", M_inv, cams[:, :, 3])
    depths = np.geomspace(DEPTH_RANGE[0], DEPTH_RANGE[1], samples)
    rhos = np.concatenate((1.0 / depths, [0.0], -1.0 / depths))
    # Starts: (view a, row, params), from the best sample of each observing view's ray.
    start_view, start_row, start_p = [], [], []
    rows = np.arange(n)
    for a in range(V):
        obs = np.flatnonzero(seen[a])
        if obs.size == 0:
            continue
        grid = np.empty((rhos.size, obs.size, 3))
        grid[..., :2] = pix[a, obs]
        grid[..., 2] = rhos[:, None]
        X = _homogeneous(M_inv[a], C[a], grid).reshape(-1, 4)
        rep = np.tile(obs, rhos.size)
        values = _views_cost(cams, pix[:, rep], seen[:, rep], X).reshape(rhos.size, obs.size)
        best = np.argmin(values, axis=0)
        start_view.append(np.full(obs.size, a))
        start_row.append(obs)
        start_p.append(grid[best, np.arange(obs.size)])
    if starts is not None:
        extra = np.asarray(starts, dtype=np.float64).reshape(-1, n, 4)
        first = np.argmax(seen, axis=0)  # one observing view per row
        for X in extra:
            y = np.einsum("nij,nj->ni", cams[first], X)
            uv = y[:, :2] / y[:, 2:]
            ray = np.einsum("nij,nj->ni", M_inv[first][:, :, :2], uv) + M_inv[first][:, :, 2]
            offset = X[:, :3] - X[:, 3:] * C[first]  # = ray * X4 / rho, up to scale
            rho = X[:, 3] * np.einsum("ni,ni->n", ray, ray) / np.einsum("ni,ni->n", ray, offset)
            start_view.append(first)
            start_row.append(rows)
            start_p.append(np.column_stack((uv, rho)))
    view = np.concatenate(start_view)
    row = np.concatenate(start_row)
    p0 = np.concatenate(start_p)
    keep = (seen.sum(axis=0) >= 2)[row] & np.isfinite(p0).all(axis=1)
    view, row, p0 = view[keep], row[keep], p0[keep]
    Mi, Ci = M_inv[view], C[view]
    sub_x, sub_seen = pix[:, row], seen[:, row]

    def f(p: FloatArray) -> FloatArray:
        return _views_cost(cams, sub_x, sub_seen, _homogeneous(Mi, Ci, p))

    m = row.size
    step = np.zeros((m, 3, 3))
    step[:, 0, 0] = step[:, 1, 1] = 2.0
    step[:, 2, 2] = 0.3 * np.abs(p0[:, 2]) + 1e-6
    simplex = np.concatenate((p0[:, None], p0[:, None] + step), axis=1)  # (m, 4, 3)
    values = np.stack([f(simplex[:, k]) for k in range(4)], axis=1)
    every = np.arange(m)
    for _ in range(iterations):
        order = np.argsort(values, axis=1)
        simplex = np.take_along_axis(simplex, order[..., None], axis=1)
        values = np.take_along_axis(values, order, axis=1)
        centroid = simplex[:, :3].mean(axis=1)
        worst = simplex[:, 3]
        reflected = 2.0 * centroid - worst
        fr = f(reflected)
        expanded = 3.0 * centroid - 2.0 * worst
        fe = f(expanded)
        toward = np.where((fr < values[:, 3])[:, None], reflected, worst)
        contracted = 0.5 * (centroid + toward)
        fc = f(contracted)
        new, fnew = worst.copy(), values[:, 3].copy()
        better = fr < values[:, 0]
        use_e = better & (fe < fr)
        use_r = (better & ~use_e) | (~better & (fr < values[:, 2]))
        use_c = ~better & ~use_r & (fc < np.minimum(fr, values[:, 3]))
        new[use_e], fnew[use_e] = expanded[use_e], fe[use_e]
        new[use_r], fnew[use_r] = reflected[use_r], fr[use_r]
        new[use_c], fnew[use_c] = contracted[use_c], fc[use_c]
        simplex[:, 3], values[:, 3] = new, fnew
        shrink = every[~better & ~use_r & ~use_c]
        if shrink.size:
            best = simplex[shrink, :1]
            simplex[shrink, 1:] = best + 0.5 * (simplex[shrink, 1:] - best)
            for k in range(1, 4):
                X = _homogeneous(Mi[shrink], Ci[shrink], simplex[shrink, k])
                values[shrink, k] = _views_cost(cams, sub_x[:, shrink], sub_seen[:, shrink], X)
    k_best = np.argmin(values, axis=1)
    final = simplex[every, k_best]
    final_cost = values[every, k_best]
    cost = np.full(n, np.inf)
    points = np.full((n, 4), np.nan)
    order = np.lexsort((final_cost, row))  # by row, then cost
    first_of_row = order[np.r_[True, row[order][1:] != row[order][:-1]]]
    r = row[first_of_row]
    cost[r] = final_cost[first_of_row]
    X = _homogeneous(Mi[first_of_row], Ci[first_of_row], final[first_of_row])
    points[r] = X / np.linalg.norm(X, axis=1, keepdims=True)
    return ViewsMinimum(cost=cost, points=points)
