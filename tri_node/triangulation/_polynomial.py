"""Optimal correction of matches: the Polynomial (L2) and Poly-Abs (L1) methods.

Hartley & Sturm (1997), sections 4 and 5.4. For each match the two images are moved by rigid
motions so that the measured points sit at the origin and the epipoles on the x-axis at
``(1, 0, f)`` and ``(1, 0, f')`` (section 4.3). The fundamental matrix then takes the form of
eq. 4 with four numbers ``a, b, c, d``, and the pencil of epipolar lines through ``(0, t, 1)``
gives the one-dimensional cost ``s(t)`` of eq. 5, whose stationary points are the roots of the
degree-6 polynomial ``r(t)`` of eq. 7.

Speed with exactness. Evaluating all six roots of ``r`` for every match is what makes the method
slow. Here a match first gets a fast stationary point by Newton's method on ``r``; that point is
then *certified* to be the global minimum: since ``s(t) >= t^2 / (1 + f^2 t^2)``, any ``t`` that
beats the candidate's cost ``s*`` lies in ``|t| <= T`` with ``T^2 = s* / (1 - f^2 s*)``, and if
``|r'(t)|`` is bounded away from zero on that interval (a Taylor bound on the coefficients of
``r``) then ``r`` has exactly one root there, so the candidate is the global minimiser (and
``t = inf`` cannot win either, since ``s(inf) >= 1/f^2 > s*``). Only matches that cannot be
certified take the full root set (companion-matrix eigenvalues, real parts polished by Newton,
plus the asymptote ``t = inf``), which is exact as well.

The Poly-Abs cost (sum of distances) has kinks at ``t = 0`` and ``t = -d/c`` that are not roots of
its degree-8 polynomial; they are always evaluated, as is ``t = inf``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._fundamental import epipoles, normalise_fundamental
from ._validate import as_fundamental, as_point_pair

Array = NDArray[np.float64]
Cost = Literal["l2", "l1"]

_EPS = np.finfo(np.float64).eps
#: Relative rank threshold for an input F (smallest / largest singular value).
F_RANK_TOL = 1e-7
#: Newton steps of the fast path.
NEWTON_STEPS = 3


@dataclass(frozen=True)
class Correction:
    """Corrected matches and how they were found (internal result of :func:`correct`).

    Attributes
    ----------
    x0, x1 : ndarray, shape (N, 2)
        Corrected pixels (NaN where ``ok`` is False).
    ok : ndarray of bool, shape (N,)
        Finite input and a defined optimum (False when both points sit on their epipoles).
    certified : ndarray of bool, shape (N,)
        The L2 fast path proved its stationary point global (False for rows that took the full
        root set, and always False for L1).
    """

    x0: Array
    x1: Array
    ok: NDArray[np.bool_]
    certified: NDArray[np.bool_]


def prepare_fundamental(F: NDArray[np.float64]) -> NDArray[np.float64]:
    """Project ``F`` to the nearest rank-2 matrix and normalise its scale and sign.

    Raises
    ------
    ValueError
        If ``F`` is far from rank 2 (smallest / largest singular value above ``F_RANK_TOL``).
    """
    U, s, Vt = np.linalg.svd(F)
    if s[2] > F_RANK_TOL * s[0]:
        raise ValueError(
            f"F must have rank 2, got singular values {np.array2string(s, precision=3)}"
        )
    return normalise_fundamental((U * np.array([s[0], s[1], 0.0])) @ Vt)


def correct_matches(
    F: ArrayLike, x0: ArrayLike, x1: ArrayLike, *, cost: Cost = "l2"
) -> tuple[Array, Array]:
    """Move matched points onto corresponding epipolar lines, optimally.

    Parameters
    ----------
    F : array_like, shape (3, 3)
        Fundamental matrix with ``x1^T F x0 = 0``, rank 2; any scale and sign.
    x0 : array_like, shape (N, 2)
        Measured pixels in image 0, any real dtype.
    x1 : array_like, shape (N, 2)
        Measured pixels in image 1.
    cost : {"l2", "l1"}
        ``"l2"`` minimises the sum of squared image distances, eq. 2 (the Polynomial method,
        section 4); ``"l1"`` the sum of distances (Poly-Abs, section 5.4).

    Returns
    -------
    x0_hat, x1_hat : ndarray, shape (N, 2)
        The global minimisers, pixels, satisfying ``x1_hat^T F x0_hat = 0``. Rows with a
        non-finite input, or with both points exactly on their epipoles (where every pair on the
        baseline is optimal), are NaN.

    Raises
    ------
    ValueError
        On wrong shapes, non-finite F, F not of rank 2, or an unknown ``cost``.
    """
    if cost not in ("l2", "l1"):
        raise ValueError(f"cost must be 'l2' or 'l1', got {cost!r}")
    Fm = prepare_fundamental(as_fundamental(F))
    p0, p1 = as_point_pair(x0, x1)
    result = correct(Fm, p0, p1, cost=cost)
    return result.x0, result.x1


def correct(F: Array, x0: Array, x1: Array, *, cost: Cost = "l2") -> Correction:
    """Optimal correction on validated input (see :func:`correct_matches`).

    ``F`` must already be rank 2 and normalised (:func:`prepare_fundamental`); ``x0`` and ``x1``
    are float64 arrays of shape (N, 2).
    """
    u0, v0, u1, v1, ok, certified = correct_columns(
        F,
        np.ascontiguousarray(x0[:, 0]),
        np.ascontiguousarray(x0[:, 1]),
        np.ascontiguousarray(x1[:, 0]),
        np.ascontiguousarray(x1[:, 1]),
        cost=cost,
    )
    return Correction(np.stack((u0, v0), axis=1), np.stack((u1, v1), axis=1), ok, certified)


def correct_columns(
    F: Array, u0: Array, v0: Array, u1: Array, v1: Array, *, cost: Cost = "l2"
) -> tuple[Array, Array, Array, Array, NDArray[np.bool_], NDArray[np.bool_]]:
    """Optimal correction on coordinate columns, each shape (N,); the core of :func:`correct`.

    Returns
    -------
    u0, v0, u1, v1 : ndarray, shape (N,)
        Corrected pixel coordinates (NaN where ``ok`` is False).
    ok : ndarray of bool, shape (N,)
        Finite input and a defined optimum.
    certified : ndarray of bool, shape (N,)
        Answer from the certified fast path (L2 only).
    """
    e0, e1 = epipoles(F)
    # Each epipole relative to its point: (ex, ey) = e_xy - e_z x. The image where the point is
    # farther from its epipole (smaller |f| = |e_z| / rho) carries the pencil parameter t.
    ex0 = e0[0] - e0[2] * u0
    ey0 = e0[1] - e0[2] * v0
    ex1 = e1[0] - e1[2] * u1
    ey1 = e1[1] - e1[2] * v1
    rho0 = np.hypot(ex0, ey0)
    rho1 = np.hypot(ex1, ey1)
    swap = abs(e0[2]) * rho1 > abs(e1[2]) * rho0
    with np.errstate(invalid="ignore"):
        usable = (rho0 > 0) | (rho1 > 0)  # False for NaN input and for both points on epipoles
    if not swap.any() and usable.all():
        out = _solve(F, e0, e1, u0, v0, u1, v1, ex0, ey0, rho0, ex1, ey1, rho1, cost)
        return out[0], out[1], out[2], out[3], usable, out[4]
    n = u0.shape[0]
    cols = [np.full(n, np.nan) for _ in range(4)]
    certified = np.zeros(n, dtype=bool)
    for rows, flip in ((usable & ~swap, False), (usable & swap, True)):
        if not rows.any():
            continue
        idx = np.flatnonzero(rows)
        if flip:
            ua, va, ub, vb, cert = _solve(
                F.T, e1, e0, u1[idx], v1[idx], u0[idx], v0[idx], ex1[idx], ey1[idx], rho1[idx],
                ex0[idx], ey0[idx], rho0[idx], cost,
            )
            parts = (ub, vb, ua, va)
        else:
            *solved, cert = _solve(
                F, e0, e1, u0[idx], v0[idx], u1[idx], v1[idx], ex0[idx], ey0[idx], rho0[idx],
                ex1[idx], ey1[idx], rho1[idx], cost,
            )
            parts = tuple(solved)
        for col, part in zip(cols, parts, strict=True):
            col[idx] = part
        certified[idx] = cert
    return cols[0], cols[1], cols[2], cols[3], usable, certified


def _solve(
    F: Array,
    eA: Array,
    eB: Array,
    uA: Array,
    vA: Array,
    uB: Array,
    vB: Array,
    exA: Array,
    eyA: Array,
    rhoA: Array,
    exB: Array,
    eyB: Array,
    rhoB: Array,
    cost: Cost,
) -> tuple[Array, Array, Array, Array, NDArray[np.bool_]]:
    """Correct matches with image A carrying the pencil parameter; xA is off its epipole.

    Returns the corrected columns (uA, vA, uB, vB) and the certified flags.
    """
    # Section 4.3: translate each point to the origin, rotate its epipole onto the x-axis:
    # R = [[c, -s], [s, c]] with s ex + c ey = 0, so R e = (rho, 0, e_z) ~ (1, 0, f).
    inv = 1.0 / rhoA
    cA = exA * inv
    sA = -eyA * inv
    fA = eA[2] * inv
    at_epipole = rhoB == 0
    if at_epipole.any():
        with np.errstate(invalid="ignore", divide="ignore"):
            invB = np.where(at_epipole, 0.0, 1.0 / rhoB)
        cB = np.where(at_epipole, 1.0, exB * invB)
    else:
        invB = 1.0 / rhoB
        cB = exB * invB
    sB = -eyB * invB
    fB = eB[2] * invB
    # F' = R_B L_B^{-T} F L_A^{-1} R_A^T; only its lower-right 2x2 block is needed (eq. 4).
    g02 = F[0, 0] * uA + F[0, 1] * vA + F[0, 2]
    g12 = F[1, 0] * uA + F[1, 1] * vA + F[1, 2]
    g20 = F[0, 0] * uB + F[1, 0] * vB + F[2, 0]
    g21 = F[0, 1] * uB + F[1, 1] * vB + F[2, 1]
    d = uB * g02 + vB * g12 + (F[2, 0] * uA + F[2, 1] * vA + F[2, 2])
    a = sB * (sA * F[0, 0] + cA * F[0, 1]) + cB * (sA * F[1, 0] + cA * F[1, 1])
    b = sB * g02 + cB * g12
    c = sA * g20 + cA * g21
    if cost == "l2":
        t, at_inf, certified = _minimise_l2(a, b, c, d, fA, fB)
    else:
        t, at_inf = _minimise_l1(a, b, c, d, fA, fB)
        certified = np.zeros(t.shape, dtype=bool)
    pA, qA, pB, qB = _feet(t, at_inf, a, b, c, d, fA, fB)
    if at_epipole.any():
        # A point exactly on its epipole lies on every epipolar line: nothing moves (cost 0).
        keep = ~at_epipole
        pA, qA, pB, qB = pA * keep, qA * keep, pB * keep, qB * keep
        certified = certified | at_epipole
    return (
        uA + cA * pA + sA * qA,
        vA - sA * pA + cA * qA,
        uB + cB * pB + sB * qB,
        vB - sB * pB + cB * qB,
        certified,
    )


def _feet(
    t: Array, at_inf: NDArray[np.bool_], a: Array, b: Array, c: Array, d: Array, f: Array,
    fp: Array,
) -> tuple[Array, Array, Array, Array]:
    """Feet of the perpendiculars from the origin to lambda(t) and lambda'(t), canonical frame.

    lambda(t) = (t f, 1, -t) and lambda'(t) = (-f'(c t + d), a t + b, c t + d); at t = inf they
    become (f, 0, -1) and (-f' c, a, c).
    """
    if at_inf.any():
        ts = np.where(at_inf, 0.0, t)
    else:
        ts = t
    den0 = 1.0 / (1.0 + (f * ts) ** 2)
    qA = ts * den0
    pA = f * ts * qA
    k = c * ts + d
    m = a * ts + b
    with np.errstate(invalid="ignore", divide="ignore"):
        den1 = k / (m * m + (fp * k) ** 2)
        pB = fp * k * den1
        qB = -m * den1
    if at_inf.any():
        with np.errstate(invalid="ignore", divide="ignore"):
            den_inf = c / (a * a + (fp * c) ** 2)
            pA = np.where(at_inf, 1.0 / f, pA)
            qA = np.where(at_inf, 0.0, qA)
            pB = np.where(at_inf, fp * c * den_inf, pB)
            qB = np.where(at_inf, -a * den_inf, qB)
    bad = ~np.isfinite(pB)
    if bad.any():
        # lambda'(t) undefined (the point maps to the epipole): the image-1 point stays.
        pB = np.where(bad, 0.0, pB)
        qB = np.where(bad, 0.0, qB)
    return pA, qA, pB, qB


def _horner(coeffs: list[Array], t: Array) -> Array:
    """Evaluate a polynomial with coefficients in descending order (lists of arrays) at ``t``."""
    acc = coeffs[0] * np.ones_like(t)
    for coef in coeffs[1:]:
        acc = acc * t + coef
    return acc


def _horner_with_derivative(coeffs: list[Array], t: Array) -> tuple[Array, Array]:
    """Return ``(p(t), p'(t))`` for descending coefficients."""
    p = coeffs[0] * np.ones_like(t)
    dp = np.zeros_like(t)
    for coef in coeffs[1:]:
        dp = dp * t + p
        p = p * t + coef
    return p, dp


def _cost_l2(t: Array, a: Array, b: Array, c: Array, d: Array, f: Array, fp: Array) -> Array:
    """s(t) of eq. 5; +inf where lambda'(t) is undefined."""
    k = c * t + d
    m = a * t + b
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        s = t * t / (1.0 + (f * t) ** 2) + k * k / (m * m + (fp * k) ** 2)
    return np.where(np.isnan(s), np.inf, s)


def _cost_l2_inf(a: Array, b: Array, c: Array, d: Array, f: Array, fp: Array) -> Array:
    """The limit of s(t) as t -> inf."""
    with np.errstate(invalid="ignore", divide="ignore"):
        s = 1.0 / (f * f) + c * c / (a * a + (fp * c) ** 2)
    return np.where(np.isnan(s), np.inf, s)


def _poly_r(a: Array, b: Array, c: Array, d: Array, f: Array, fp: Array) -> list[Array]:
    """Coefficients (descending, degree 6) of r(t) of eq. 7."""
    f2 = f * f
    f4 = f2 * f2
    fp2 = fp * fp
    A2 = a * a + fp2 * c * c
    A1 = 2.0 * (a * b + fp2 * c * d)
    A0 = b * b + fp2 * d * d
    g = a * d - b * c
    ac = a * c
    adbc = a * d + b * c
    bd = b * d
    return [
        -g * f4 * ac,
        A2 * A2 - g * f4 * adbc,
        2.0 * A2 * A1 - g * (2.0 * f2 * ac + f4 * bd),
        A1 * A1 + 2.0 * A2 * A0 - 2.0 * g * f2 * adbc,
        2.0 * A1 * A0 - g * (ac + 2.0 * f2 * bd),
        A0 * A0 - g * adbc,
        -g * bd,
    ]


def _minimise_l2(
    a: Array, b: Array, c: Array, d: Array, f: Array, fp: Array
) -> tuple[Array, NDArray[np.bool_], NDArray[np.bool_]]:
    """Global minimiser of s(t): fast certified path, exact root set for the rest.

    Returns
    -------
    t : ndarray, shape (N,)
        Minimiser (0 where ``at_inf``).
    at_inf : ndarray of bool, shape (N,)
        The minimum is the asymptote t = inf.
    certified : ndarray of bool, shape (N,)
        The fast path's answer was proved global.
    """
    coeffs = _poly_r(a, b, c, d, f, fp)
    A0 = b * b + (fp * d) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        t = -c * d / (A0 + c * c)  # minimiser of the linearised cost
    t = np.where(np.isfinite(t), t, 0.0)
    step = t
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for _ in range(NEWTON_STEPS):
            r, dr = _horner_with_derivative(coeffs, t)
            step = r / dr
            t = t - step
    s_star = _cost_l2(t, a, b, c, d, f, fp)
    with np.errstate(invalid="ignore"):
        settled = np.abs(step) <= 1e-9 * (np.abs(t) + 1e-3)
    certified = _certify(coeffs, s_star, f) & settled
    at_inf = np.zeros(t.shape, dtype=bool)
    todo = ~certified
    if np.any(todo):
        idx = np.flatnonzero(todo)
        t_full, inf_full = _minimise_by_roots(
            [k[idx] for k in coeffs],
            lambda tt, i=idx: _cost_l2(tt, *_rows((a, b, c, d, f, fp), i, tt.ndim)),
            _cost_l2_inf(a[idx], b[idx], c[idx], d[idx], f[idx], fp[idx]),
        )
        t[idx] = t_full
        at_inf[idx] = inf_full
    return t, at_inf, certified


def _rows(arrays: tuple[Array, ...], idx: NDArray[np.intp], ndim: int) -> tuple[Array, ...]:
    """Select rows and add trailing axes so they broadcast against a (n, k) candidate array."""
    shape = (-1,) + (1,) * (ndim - 1)
    return tuple(arr[idx].reshape(shape) for arr in arrays)


def _certify(coeffs: list[Array], s_star: Array, f: Array) -> NDArray[np.bool_]:
    """Prove that r has exactly one root in the interval that must hold the global minimum.

    Any t with s(t) <= s* satisfies t^2 / (1 + f^2 t^2) <= s*, i.e. |t| <= T with
    T^2 = s* / (1 - f^2 s*). With r(t) = sum_k r_k t^k, |r'(t) - r_1| <= sum_{k>=2} k |r_k| T^(k-1)
    on |t| <= T; if |r_1| exceeds that bound, r is strictly monotone there and its one root is the
    only stationary point, hence the global minimiser. Rounding in r_1 is covered by a margin.
    """
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        room = 1.0 - f * f * s_star
        T = np.sqrt(s_star / room)
        # coeffs are descending: coeffs[6 - k] is r_k.
        bound = np.zeros_like(T)
        power = np.ones_like(T)
        for k in range(2, 7):
            power = power * T
            bound = bound + k * np.abs(coeffs[6 - k]) * power
        r1 = np.abs(coeffs[5])
        ok = (room > 1e-9) & np.isfinite(bound) & (r1 * (1.0 - 64 * _EPS) > bound * (1.0 + 1e-6))
    return np.asarray(ok, dtype=bool)


def _minimise_by_roots(
    coeffs: list[Array],
    cost: Callable[[Array], Array],
    cost_inf: Array,
    extra: Array | None = None,
) -> tuple[Array, NDArray[np.bool_]]:
    """Minimise a cost over the real parts of all roots of a polynomial, extra points and inf.

    Parameters
    ----------
    coeffs : list of ndarray, each shape (n,)
        Polynomial coefficients, descending; rows may have leading zeros.
    cost : callable
        ``cost(t)`` for ``t`` of shape (n, k), broadcasting per row.
    cost_inf : ndarray, shape (n,)
        The cost's limit at infinity.
    extra : ndarray, shape (n, m), optional
        Further candidate values of t (kinks of the cost).

    Returns
    -------
    t : ndarray, shape (n,)
        Best finite candidate (0 where the asymptote wins).
    at_inf : ndarray of bool, shape (n,)
        Where the limit at infinity is the minimum.
    """
    C = np.stack(coeffs, axis=1)  # (n, deg+1), descending
    n, width = C.shape
    scale = np.abs(C).max(axis=1, keepdims=True)
    scale[scale == 0] = 1.0
    C = C / scale
    significant = np.abs(C) > 1e-13
    # Index of the first significant coefficient: the effective degree is width - 1 - lead.
    lead = np.where(significant.any(axis=1), significant.argmax(axis=1), width - 1)
    candidates = np.zeros((n, 2 * (width - 1)))
    filled = np.zeros((n, 2 * (width - 1)), dtype=bool)
    for start in np.unique(lead):
        rows = np.flatnonzero(lead == start)
        degree = width - 1 - int(start)
        if degree < 1:
            continue
        sub = C[rows, start:]
        monic = sub[:, 1:] / sub[:, :1]
        companion = np.zeros((rows.size, degree, degree))
        companion[:, 0, :] = -monic
        if degree > 1:
            companion[:, np.arange(1, degree), np.arange(degree - 1)] = 1.0
        roots = np.linalg.eigvals(companion).real
        polished = roots.copy()
        poly = [sub[:, j : j + 1] for j in range(degree + 1)]
        for _ in range(3):
            p, dp = _horner_with_derivative(poly, polished)
            with np.errstate(invalid="ignore", divide="ignore"):
                step = p / dp
            polished = np.where(np.isfinite(step), polished - step, polished)
        candidates[rows, :degree] = roots
        candidates[rows, degree : 2 * degree] = polished
        filled[rows, : 2 * degree] = True
    if extra is not None:
        candidates = np.concatenate((candidates, extra), axis=1)
        filled = np.concatenate((filled, np.isfinite(extra)), axis=1)
    candidates = np.where(filled & np.isfinite(candidates), candidates, 0.0)
    values = cost(candidates)
    best = np.argmin(values, axis=1)
    t = candidates[np.arange(n), best]
    at_inf = cost_inf < values[np.arange(n), best]
    return np.where(at_inf, 0.0, t), at_inf


def _cost_l1(t: Array, a: Array, b: Array, c: Array, d: Array, f: Array, fp: Array) -> Array:
    """Sum of the two point-to-epipolar-line distances as a function of t (section 5.4)."""
    k = c * t + d
    m = a * t + b
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        s = np.abs(t) / np.sqrt(1.0 + (f * t) ** 2) + np.abs(k) / np.sqrt(m * m + (fp * k) ** 2)
    return np.where(np.isnan(s), np.inf, s)


def _polymul(p: list[Array], q: list[Array]) -> list[Array]:
    """Product of two polynomials given as descending coefficient lists of arrays."""
    out: list[Array] = [np.zeros_like(p[0] * q[0]) for _ in range(len(p) + len(q) - 1)]
    for i, pi in enumerate(p):
        for j, qj in enumerate(q):
            out[i + j] = out[i + j] + pi * qj
    return out


def _minimise_l1(
    a: Array, b: Array, c: Array, d: Array, f: Array, fp: Array
) -> tuple[Array, NDArray[np.bool_]]:
    """Global minimiser of the Poly-Abs cost: degree-8 roots, the kinks and the asymptote."""
    f2 = f * f
    fp2 = fp * fp
    zero = np.zeros_like(a)
    A = [a * a + fp2 * c * c, 2.0 * (a * b + fp2 * c * d), b * b + fp2 * d * d]
    g = a * d - b * c
    m2 = [a * a, 2.0 * a * b, b * b]
    w3 = [f2 * f2 * f2, zero, 3.0 * f2 * f2, zero, 3.0 * f2, zero, np.ones_like(a)]
    lhs = _polymul(_polymul(A, A), A)  # degree 6
    rhs = _polymul(m2, w3)  # degree 8
    rhs = [g * g * coef for coef in rhs]
    coeffs = [-rhs[0], -rhs[1]] + [lhs[i] - rhs[i + 2] for i in range(7)]
    with np.errstate(invalid="ignore", divide="ignore"):
        kink = np.where(c != 0, -d / c, np.nan)
        cost_inf = 1.0 / np.abs(f) + np.abs(c) / np.sqrt(a * a + fp2 * c * c)
    cost_inf = np.where(np.isnan(cost_inf), np.inf, cost_inf)
    extra = np.stack((zero, kink), axis=1)
    args = (a, b, c, d, f, fp)
    every = np.arange(a.shape[0])
    return _minimise_by_roots(
        coeffs,
        lambda tt: _cost_l1(tt, *_rows(args, every, tt.ndim)),
        cost_inf,
        extra,
    )
