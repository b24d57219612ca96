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

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _accel
from ._fundamental import normalise_fundamental
from ._validate import as_fundamental, as_point_pair

Array = NDArray[np.float64]
#: float64 or float32 vector (columns of the pixel arrays).
Vector = NDArray[np.floating[Any]]
Cost = Literal["l2", "l1"]

_EPS = np.finfo(np.float64).eps
#: Relative rank threshold for an input F (smallest / largest singular value).
F_RANK_TOL = 1e-7
#: Newton steps of the fast path.
NEWTON_STEPS = 3
#: |t| (pixels) beyond which a root stands for the asymptote t = inf in the full root set.
FAR = 1e9
#: A point within this many rounding units of its epipole counts as on it.
_AT_EPIPOLE = 16 * _EPS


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
    """Normalise the scale and sign of ``F``, projecting it to rank 2 only where needed.

    An F of rank 2 to rounding (smallest singular value at most ``1e-13`` of the largest) is
    kept as it is, since rebuilding it from its SVD would perturb its small entries; one a
    little further from rank 2 is replaced by the nearest rank-2 matrix.

    Raises
    ------
    ValueError
        If ``F`` is far from rank 2 (smallest / largest singular value above ``F_RANK_TOL``).
    """
    F = F / np.abs(F).max()  # exact-enough rescaling before any squares can overflow
    U, s, Vt = np.linalg.svd(F)
    if s[2] > F_RANK_TOL * s[0] or not s[1] > 64 * _EPS * s[0]:
        raise ValueError(
            f"F must have rank 2, got singular values {np.array2string(s, precision=3)}"
        )
    if s[2] > 1e-13 * s[0]:
        F = (U * np.array([s[0], s[1], 0.0])) @ Vt
    return normalise_fundamental(F)


def prepare_fundamentals(F: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`prepare_fundamental` of a stack of matrices (K, 3, 3): the same numbers, batched.

    Raises
    ------
    ValueError
        As :func:`prepare_fundamental`, for the first F far from rank 2.
    """
    F = F / np.abs(F).max(axis=(1, 2), keepdims=True)
    U, s, Vt = np.linalg.svd(F)
    far = (s[:, 2] > F_RANK_TOL * s[:, 0]) | ~(s[:, 1] > 64 * _EPS * s[:, 0])
    if far.any():
        prepare_fundamental(F[int(np.argmax(far))])  # raises, naming its singular values
    out = F.copy()
    for r in np.flatnonzero(s[:, 2] > 1e-13 * s[:, 0]):
        out[r] = (U[r] * np.array([s[r, 0], s[r, 1], 0.0])) @ Vt[r]
    for k in range(out.shape[0]):
        out[k] = normalise_fundamental(out[k])
    return out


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

    Examples
    --------
    In a rectified pair corresponding points share their row ``v``; a match one pixel off is
    split evenly between the two images:

    >>> import numpy as np
    >>> from tri_node.triangulation import correct_matches, fundamental_from_projections
    >>> K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    >>> P0 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    >>> P1 = K @ np.hstack([np.eye(3), [[-1.0], [0.0], [0.0]]])  # 1 m to the right
    >>> F = fundamental_from_projections(P0, P1)
    >>> x0_hat, x1_hat = correct_matches(F, [[321.0, 240.0]], [[220.0, 241.0]])
    >>> x0_hat.round(6).tolist(), x1_hat.round(6).tolist()
    ([[321.0, 240.5]], [[220.0, 240.5]])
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


#: At most this many points, evenly spaced by index, choose the conditioning frame of the
#: epipoles (a median of 256 is as good a centre and scale for conditioning as one of all).
SAMPLE = 256


def _normalising(u: Vector, v: Vector) -> tuple[float, float, float]:
    """Hartley similarity of the points as ``(k, cu, cv)``: ``x' = k (x - c)``.

    Median centre 0 and median distance 1, but never magnifying (``k <= 1``: clustered points keep
    pixel units). Only the frame's conditioning depends on it, so an even sample of at most
    ``SAMPLE`` points stands in for all of them. (The compiled kernel computes the same numbers.)
    """
    if _accel.enabled():
        return _accel.normalising(u, v, SAMPLE)
    if u.shape[0] > SAMPLE:
        step = -(-u.shape[0] // SAMPLE)  # ceil: at most SAMPLE points
        u, v = u[::step], v[::step]
    finite = np.isfinite(u) & np.isfinite(v)
    if not finite.all():
        u, v = u[finite], v[finite]
    if u.shape[0] == 0:
        return 1.0, 0.0, 0.0
    # Medians: one absurd match (a corrupt value in a FLOAT64 cloud) must not move the frame.
    cu, cv = float(np.median(u)), float(np.median(v))
    with np.errstate(over="ignore", invalid="ignore"):
        du, dv = u - cu, v - cv
        spread = float(np.median(np.sqrt(du * du + dv * dv)))
    if not (np.isfinite(cu) and np.isfinite(cv) and np.isfinite(spread)):
        return 1.0, 0.0, 0.0
    return 1.0 / max(spread, 1.0), cu, cv


def conditioned_epipoles(
    F: Array, u0: Vector, v0: Vector, u1: Vector, v1: Vector
) -> tuple[Array, Array]:
    """Epipoles of ``F`` computed in the data's normalised frames (Hartley normalisation).

    In pixel coordinates F can be close to rank 1 (its second singular value tiny), and the null
    vectors an SVD returns then carry an error of eps times the singular value ratio. Moving each
    image so that its points have centroid 0 and unit mean distance balances F, and the epipoles
    mapped back are accurate to rounding. The frame is snapped to a coarse grid
    (:func:`_quantised`) and the epipoles are cached per F and frame.

    Returns
    -------
    e0, e1 : ndarray, shape (3,)
        Unit homogeneous epipoles, ``F e0 = 0`` and ``e1^T F = 0``.
    """
    types = _accel.PIXEL_TYPES  # four plain tests: a generator here costs a frame ~2 µs
    if (
        _accel.enabled()
        and u0.dtype in types
        and v0.dtype in types
        and u1.dtype in types
        and v1.dtype in types
    ):
        frame0, frame1 = _accel.frames(u0, v0, u1, v1, SAMPLE)  # the same numbers, in C
    else:  # in float64, as the kernel computes (float32 pixels widened exactly)
        u0, v0, u1, v1 = (np.asarray(x, dtype=np.float64) for x in (u0, v0, u1, v1))
        frame0 = _quantised(*_normalising(u0, v0))
        frame1 = _quantised(*_normalising(u1, v1))
    return _epipoles_in_frame(F.tobytes(), frame0, frame1)


def image_frame(u: Vector, v: Vector) -> tuple[float, float, float]:
    """Return the frame ``(k, cu, cv)`` in which :func:`conditioned_epipoles` puts one image.

    Rigs of more views share an image's frame among its pairs (see :func:`epipole_table`); the
    same numbers as ``conditioned_epipoles`` computes.
    """
    return _quantised(
        *_normalising(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64))
    )


def epipole_table(F: Array, frames: Array) -> Array:
    """Return :func:`conditioned_epipoles` of many pairs from their images' :func:`image_frame`.

    Parameters
    ----------
    F : ndarray, shape (K, 3, 3)
        Fundamental matrices.
    frames : ndarray, shape (K, 2, 3)
        The frames ``(k, cu, cv)`` of both images of each pair.

    Returns
    -------
    ndarray, shape (K, 2, 3)
        The unit epipoles ``e0`` and ``e1`` of each pair: the same numbers, pair by pair, as a
        call for that pair alone (a rig's pairs in one batch of 3 x 3 products and SVDs).
    """
    # With T = [[k, 0, -k cu], [0, k, -k cv], [0, 0, 1]]: Fn = T1^-T F T0^-1.
    inv = np.zeros((F.shape[0], 2, 3, 3))
    inv[..., 0, 0] = inv[..., 1, 1] = 1.0 / frames[..., 0]
    inv[..., 0, 2] = frames[..., 1]
    inv[..., 1, 2] = frames[..., 2]
    inv[..., 2, 2] = 1.0
    inv0, inv1 = inv[:, 0], inv[:, 1]
    U, _, Vt = np.linalg.svd(inv1.transpose(0, 2, 1) @ F @ inv0)  # epipoles() of each Fn
    E = np.stack(((inv0 @ Vt[:, 2, :, None])[..., 0], (inv1 @ U[:, :, 2, None])[..., 0]), axis=1)
    E /= np.linalg.norm(E, axis=2, keepdims=True)
    return E


def _quantised(k: float, cu: float, cv: float) -> tuple[float, float, float]:
    """Snap a normalising similarity ``(k, cu, cv)`` to a coarse grid.

    ``k`` goes to the power of two at or below it, the centre to a multiple of an eighth of the
    spread (a power of two in pixels).
    Conditioning needs the frame only roughly; on the grid, batches of similar points share one
    frame, so a node with a fixed rig computes its epipoles once (:func:`_epipoles_in_frame` is
    cached) and the result of a row depends on the rest of its batch more rarely.
    """
    _, exponent = math.frexp(k)  # k = mantissa * 2**exponent, 0.5 <= mantissa < 1
    kq = math.ldexp(1.0, exponent - 1)
    grid = 0.125 / kq
    if not math.isfinite(grid):  # k subnormal: points spread over ~1e308 px; keep the frame
        return k, cu, cv
    return kq, round(cu / grid) * grid, round(cv / grid) * grid


# Room for every pair of a 32-camera rig (496) a few frames over: a least-recently-used cache
# smaller than the pairs a frame asks for misses on every one of them.
@lru_cache(maxsize=2048)
def _epipoles_in_frame(
    F: bytes, frame0: tuple[float, float, float], frame1: tuple[float, float, float]
) -> tuple[Array, Array]:
    """Find the unit epipoles of ``F`` (bytes of a (3, 3) float64) in the frames ``(k, cu, cv)``."""
    E = epipole_table(np.frombuffer(F).reshape(1, 3, 3), np.array([[frame0, frame1]]))
    E.flags.writeable = False
    return E[0, 0], E[0, 1]


def correct_columns(
    F: Array,
    u0: Array,
    v0: Array,
    u1: Array,
    v1: Array,
    *,
    cost: Cost = "l2",
    epipoles: tuple[Array, Array] | None = None,
) -> tuple[Array, Array, Array, Array, NDArray[np.bool_], NDArray[np.bool_]]:
    """Optimal correction on coordinate columns, each shape (N,); the core of :func:`correct`.

    ``F`` is (3, 3), or (3, 3, N) for rows of different pairs (then ``epipoles`` is required,
    each (3, N)): the same numbers, row by row, as a call per pair.

    Returns
    -------
    u0, v0, u1, v1 : ndarray, shape (N,)
        Corrected pixel coordinates (NaN where ``ok`` is False).
    ok : ndarray of bool, shape (N,)
        Finite input and a defined optimum.
    certified : ndarray of bool, shape (N,)
        Answer from the certified fast path (L2 only).
    """
    e0, e1 = conditioned_epipoles(F, u0, v0, u1, v1) if epipoles is None else epipoles
    per_row = F.ndim == 3
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.isfinite(u0) & np.isfinite(v0) & np.isfinite(u1) & np.isfinite(v1)
        # Each epipole relative to its point: (ex, ey) = e_xy - e_z x. The image where the point
        # is farther from its epipole (smaller |f| = |e_z| / rho) carries the pencil parameter.
        ex0 = e0[0] - e0[2] * u0
        ey0 = e0[1] - e0[2] * v0
        ex1 = e1[0] - e1[2] * u1
        ey1 = e1[1] - e1[2] * v1
        # Not np.hypot: |ex|, |ey| <= ~1e12 here (MAX_PIXEL), so the squares cannot overflow,
        # and this is the expression the compiled kernel reproduces bit for bit.
        rho0 = np.sqrt(ex0 * ex0 + ey0 * ey0)
        rho1 = np.sqrt(ex1 * ex1 + ey1 * ey1)
        # A point on its epipole to within the rounding of (ex, ey).
        at0 = rho0 <= _AT_EPIPOLE * (abs(e0[0]) + abs(e0[1]) + abs(e0[2]) * (abs(u0) + abs(v0)))
        at1 = rho1 <= _AT_EPIPOLE * (abs(e1[0]) + abs(e1[1]) + abs(e1[2]) * (abs(u1) + abs(v1)))
        swap = abs(e0[2]) * rho1 > abs(e1[2]) * rho0
    # Both points on their epipoles: the point is anywhere on the baseline, no optimum to take.
    usable = finite & ~(at0 & at1)
    if usable.all() and not swap.any():
        out = _solve(F, e0, e1, uA=u0, vA=v0, uB=u1, vB=v1, exA=ex0, eyA=ey0, rhoA=rho0, cost=cost)
        return out[0], out[1], out[2], out[3], usable, out[4]
    n = u0.shape[0]
    cols = [np.full(n, np.nan) for _ in range(4)]
    certified = np.zeros(n, dtype=bool)
    for rows, flip in ((usable & ~swap, False), (usable & swap, True)):
        if not rows.any():
            continue
        idx = np.flatnonzero(rows)
        Fr, e0r, e1r = (F[..., idx], e0[:, idx], e1[:, idx]) if per_row else (F, e0, e1)
        if flip:
            ua, va, ub, vb, cert = _solve(
                np.swapaxes(Fr, 0, 1),
                e1r,
                e0r,
                uA=u1[idx],
                vA=v1[idx],
                uB=u0[idx],
                vB=v0[idx],
                exA=ex1[idx],
                eyA=ey1[idx],
                rhoA=rho1[idx],
                cost=cost,
            )
            parts = (ub, vb, ua, va)
        else:
            ua, va, ub, vb, cert = _solve(
                Fr,
                e0r,
                e1r,
                uA=u0[idx],
                vA=v0[idx],
                uB=u1[idx],
                vB=v1[idx],
                exA=ex0[idx],
                eyA=ey0[idx],
                rhoA=rho0[idx],
                cost=cost,
            )
            parts = (ua, va, ub, vb)
        for col, part in zip(cols, parts, strict=True):
            col[idx] = part
        certified[idx] = cert
    return cols[0], cols[1], cols[2], cols[3], usable, certified


def _solve(
    F: Array,
    eA: Array,
    eB: Array,
    *,
    uA: Array,
    vA: Array,
    uB: Array,
    vB: Array,
    exA: Array,
    eyA: Array,
    rhoA: Array,
    cost: Cost,
) -> tuple[Array, Array, Array, Array, NDArray[np.bool_]]:
    """Correct matches with image A carrying the pencil parameter; xA is off its epipole.

    Returns the corrected columns (uA, vA, uB, vB) and the certified flags.

    Image A is moved as in section 4.3: its point to the origin and its epipole onto the x-axis
    at (1, 0, f). The pencil line through (0, t, 1) is then the line through the original point
    ``p(t) = xA + t (sA, cA)``, and its corresponding line in image B, ``F p(t)``, is taken in a
    frame translated to xB but not rotated: ``lambda'(t) = alpha t + beta``. Its squared distance
    to xB is ``k^2 / A`` with ``k = c t + d`` (the third components) and ``A`` the quadratic
    ``|alpha_xy t + beta_xy|^2``. This is eq. 5 written without image B's rotation, which would be
    ill-conditioned when xB is near its epipole; it needs neither a, b nor f'.
    """
    inv = 1.0 / rhoA
    cA = exA * inv
    sA = -eyA * inv
    f = eA[2] * inv
    # alpha = F (sA, cA, 0), beta = F (uA, vA, 1); third components moved to xB's frame.
    al0 = F[0, 0] * sA + F[0, 1] * cA
    al1 = F[1, 0] * sA + F[1, 1] * cA
    # Near a finite epipole e (pixels), F x = F (x - e) loses nothing to cancellation, and
    # x_B . F p = (x_B - e_B) . (F p)_xy since e_B^T F = 0: use the offsets there.
    nearA = _near_epipole(eA, uA, vA)
    if nearA.all():
        dAx = -exA / eA[2]
        dAy = -eyA / eA[2]
        be0 = F[0, 0] * dAx + F[0, 1] * dAy
        be1 = F[1, 0] * dAx + F[1, 1] * dAy
        be2 = F[2, 0] * dAx + F[2, 1] * dAy
    else:
        be0 = F[0, 0] * uA + F[0, 1] * vA + F[0, 2]
        be1 = F[1, 0] * uA + F[1, 1] * vA + F[1, 2]
        be2 = F[2, 0] * uA + F[2, 1] * vA + F[2, 2]
        if nearA.any():
            with np.errstate(invalid="ignore", divide="ignore"):
                dAx = -exA / eA[2]
                dAy = -eyA / eA[2]
            be0 = np.where(nearA, F[0, 0] * dAx + F[0, 1] * dAy, be0)
            be1 = np.where(nearA, F[1, 0] * dAx + F[1, 1] * dAy, be1)
            be2 = np.where(nearA, F[2, 0] * dAx + F[2, 1] * dAy, be2)
    nearB = _near_epipole(eB, uB, vB)
    if nearB.any():
        with np.errstate(invalid="ignore", divide="ignore"):
            dBx = uB - eB[0] / eB[2]
            dBy = vB - eB[1] / eB[2]
        c = al0 * dBx + al1 * dBy
        d = be0 * dBx + be1 * dBy
        if not nearB.all():
            c = np.where(nearB, c, (F[2, 0] * sA + F[2, 1] * cA) + al0 * uB + al1 * vB)
            d = np.where(nearB, d, be2 + be0 * uB + be1 * vB)
    else:
        c = (F[2, 0] * sA + F[2, 1] * cA) + al0 * uB + al1 * vB
        d = be2 + be0 * uB + be1 * vB
    quad = _Quadratic(al0 * al0 + al1 * al1, 2.0 * (al0 * be0 + al1 * be1), be0 * be0 + be1 * be1)
    if cost == "l2":
        t, at_inf, certified = _minimise_l2(quad, c, d, f)
    else:
        t, at_inf = _minimise_l1(quad, c, d, f)
        certified = np.zeros(t.shape, dtype=bool)
    pA, qA = _foot_a(t, at_inf, f)
    # Foot of the perpendicular from xB to lambda'(t) = (l0, l1, k): -k (l0, l1) / A.
    if at_inf.any():
        ts = np.where(at_inf, 0.0, t)
        l0 = np.where(at_inf, al0, al0 * ts + be0)
        l1 = np.where(at_inf, al1, al1 * ts + be1)
        k = np.where(at_inf, c, c * ts + d)
    else:
        l0 = al0 * t + be0
        l1 = al1 * t + be1
        k = c * t + d
    with np.errstate(invalid="ignore", divide="ignore"):
        w = -k / (l0 * l0 + l1 * l1)
    w = np.where(np.isfinite(w), w, 0.0)  # xB on its epipole: it stays
    return (
        uA + cA * pA + sA * qA,
        vA - sA * pA + cA * qA,
        uB + w * l0,
        vB + w * l1,
        certified,
    )


@dataclass(frozen=True)
class _Quadratic:
    """Coefficients of ``A(t) = a2 t^2 + a1 t + a0``, each shape (N,)."""

    a2: Array
    a1: Array
    a0: Array

    def rows(self, idx: NDArray[np.intp]) -> _Quadratic:
        """Select rows."""
        return _Quadratic(self.a2[idx], self.a1[idx], self.a0[idx])

    def __call__(self, t: Array) -> Array:
        """Evaluate at ``t`` (broadcasting rows against a trailing axis if ``t`` is 2-D)."""
        if t.ndim == 2:
            return (self.a2[:, None] * t + self.a1[:, None]) * t + self.a0[:, None]
        return (self.a2 * t + self.a1) * t + self.a0


def _near_epipole(e: Array, u: Array, v: Array) -> NDArray[np.bool_]:
    """Rows whose point lies within a few times its own magnitude of a finite epipole ``e``."""
    return np.asarray(
        4.0 * abs(e[2]) * (np.abs(u) + np.abs(v) + 1.0) >= abs(e[0]) + abs(e[1]), dtype=bool
    )


def _foot_a(t: Array, at_inf: NDArray[np.bool_], f: Array) -> tuple[Array, Array]:
    """Foot of the perpendicular from the origin to lambda(t) = (t f, 1, -t), rotated frame.

    At t = inf the line is (f, 0, -1) with foot (1 / f, 0).
    """
    ts = np.where(at_inf, 0.0, t) if at_inf.any() else t
    den = 1.0 / (1.0 + (f * ts) ** 2)
    qA = ts * den
    pA = f * ts * qA
    if at_inf.any():
        with np.errstate(divide="ignore"):
            pA = np.where(at_inf, 1.0 / f, pA)
        qA = np.where(at_inf, 0.0, qA)
    return pA, qA


def _horner_with_derivative(coeffs: list[Array], t: Array) -> tuple[Array, Array]:
    """Return ``(p(t), p'(t))`` for descending coefficients (degree >= 1)."""
    dp = coeffs[0] * np.ones_like(t)
    p = coeffs[0] * t + coeffs[1]
    for coef in coeffs[2:]:
        dp = dp * t + p
        p = p * t + coef
    return p, dp


def _bcast(arr: Array, t: Array) -> Array:
    """Give a per-row array a trailing axis when ``t`` is (n, k)."""
    return arr[:, None] if t.ndim == 2 else arr


def _cost_l2(t: Array, quad: _Quadratic, c: Array, d: Array, f: Array) -> Array:
    """s(t) of eq. 5, ``t^2 / (1 + f^2 t^2) + k^2 / A``; +inf where lambda'(t) is undefined."""
    k = _bcast(c, t) * t + _bcast(d, t)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        s = t * t / (1.0 + (_bcast(f, t) * t) ** 2) + k * k / quad(t)
    return np.where(np.isnan(s), np.inf, s)


def _cost_l2_inf(quad: _Quadratic, c: Array, f: Array) -> Array:
    """Return the limit of s(t) as t -> inf, ``1 / f^2 + c^2 / a2``."""
    with np.errstate(invalid="ignore", divide="ignore"):
        s = 1.0 / (f * f) + c * c / quad.a2
    return np.where(np.isnan(s), np.inf, s)


def _half_q(quad: _Quadratic, c: Array, d: Array) -> tuple[Array, Array]:
    """Coefficients of ``Q(t) / 2 = (c A - k A' / 2)``, linear in t: (slope, intercept).

    Then ``d/dt (k^2 / A) = k Q / A^2``; in the paper's notation ``Q / 2 = -(ad - bc)(at + b)``.
    """
    return 0.5 * c * quad.a1 - d * quad.a2, c * quad.a0 - 0.5 * d * quad.a1


def _poly_r(quad: _Quadratic, c: Array, d: Array, f: Array) -> list[Array]:
    """Coefficients (descending, degree 6) of r(t) of eq. 7, ``t A^2 + h (1 + f^2 t^2)^2``.

    ``h = k Q / 2 = h2 t^2 + h1 t + h0``; the paper's r is this r up to the factor relating
    its form (4) of F to ours, so the roots are the same.
    """
    q1, q0 = _half_q(quad, c, d)
    h2 = c * q1
    h1 = c * q0 + d * q1
    h0 = d * q0
    f2 = f * f
    f4 = f2 * f2
    A2, A1, A0 = quad.a2, quad.a1, quad.a0
    return [
        f4 * h2,
        A2 * A2 + f4 * h1,
        2.0 * A2 * A1 + f4 * h0 + 2.0 * f2 * h2,
        A1 * A1 + 2.0 * A2 * A0 + 2.0 * f2 * h1,
        2.0 * A1 * A0 + 2.0 * f2 * h0 + h2,
        A0 * A0 + h1,
        h0,
    ]


def _minimise_l2(
    quad: _Quadratic, c: Array, d: Array, f: Array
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
    coeffs = _poly_r(quad, c, d, f)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = -c * d / (quad.a0 + c * c)  # minimiser of the linearised cost
    t = np.where(np.isfinite(t), t, 0.0)
    step = t
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for _ in range(NEWTON_STEPS):
            r, dr = _horner_with_derivative(coeffs, t)
            step = r / dr
            t = t - step
        settled = np.abs(step) <= 1e-9 * (np.abs(t) + 1e-3)
    s_star = _cost_l2(t, quad, c, d, f)
    certified = _certify(coeffs, s_star, f) & settled
    at_inf = np.zeros(t.shape, dtype=bool)
    todo = ~certified
    if np.any(todo):
        idx = np.flatnonzero(todo)
        q, ci, di, fi = quad.rows(idx), c[idx], d[idx], f[idx]

        def cost(tt: Array) -> Array:
            return _cost_l2(tt, q, ci, di, fi)

        t_full, inf_full = _minimise_by_roots(
            [k[idx] for k in coeffs], cost, _cost_l2_inf(q, ci, fi)
        )
        t[idx] = t_full
        at_inf[idx] = inf_full
    return t, at_inf, certified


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
    broken = np.asarray(~np.isfinite(C).all(axis=1), dtype=bool)  # overflowed: no answer
    if broken.any():
        C = np.where(broken[:, None], 0.0, C)
    powers = np.arange(width - 1, -1, -1)
    # Size of each term at |t| = FAR: a leading term below rounding of the others there only
    # moves roots beyond FAR, which the asymptote candidate stands for. Logs avoid overflow.
    with np.errstate(divide="ignore"):
        logc = np.log2(np.abs(C))
    logterm = logc + powers * np.log2(FAR)
    keep = logterm >= logterm.max(axis=1, keepdims=True) - 60.0
    lead = np.where(keep.any(axis=1), keep.argmax(axis=1), width - 1)
    candidates = np.zeros((n, 2 * (width - 1)))
    filled = np.zeros((n, 2 * (width - 1)), dtype=bool)
    for start in np.unique(lead):
        rows = np.flatnonzero(lead == start)
        degree = width - 1 - int(start)
        if degree < 1:
            continue
        sub = C[rows, start:]
        # Scale t by a power of two near the Fujiwara root bound, so the companion matrix is
        # balanced whatever the units: t = sigma * tau.
        with np.errstate(divide="ignore", invalid="ignore"):
            ratios = (logc[rows, start + 1 :] - logc[rows, start : start + 1]) / np.arange(
                1, degree + 1
            )
        exponent = np.nanmax(np.where(np.isfinite(ratios), ratios, -np.inf), axis=1)
        exponent = np.clip(np.round(np.where(np.isfinite(exponent), exponent, 0.0)), -60, 60)
        sigma = np.exp2(exponent)[:, None]
        scaled = sub * sigma ** np.arange(degree, -1, -1)
        monic = scaled[:, 1:] / scaled[:, :1]
        bad = ~np.isfinite(monic).all(axis=1)
        if bad.any():  # overflowed in the scaling: no roots for those rows
            broken[rows[bad]] = True
            monic[bad] = 0.0
        companion = np.zeros((rows.size, degree, degree))
        companion[:, 0, :] = -monic
        if degree > 1:
            companion[:, np.arange(1, degree), np.arange(degree - 1)] = 1.0
        roots = np.linalg.eigvals(companion).real * sigma
        polished = roots.copy()
        poly = [sub[:, j : j + 1] for j in range(degree + 1)]
        for _ in range(3):
            p, dp = _horner_with_derivative(poly, polished)
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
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
    value = values[np.arange(n), best]
    # Polish the winner on the full polynomial; keep each step only where it lowers the cost.
    full = [C[:, j] for j in range(width)]
    for _ in range(3):
        p, dp = _horner_with_derivative(full, t)
        with np.errstate(invalid="ignore", divide="ignore"):
            trial = t - p / dp
        trial_value = cost(np.where(np.isfinite(trial), trial, t)[:, None])[:, 0]
        better = trial_value < value
        t = np.where(better, trial, t)
        value = np.where(better, trial_value, value)
    at_inf = (cost_inf < value) & ~broken
    t = np.where(at_inf, 0.0, t)
    return np.where(broken, np.nan, t), at_inf


def _cost_l1(t: Array, quad: _Quadratic, c: Array, d: Array, f: Array) -> Array:
    """Sum of the two point-to-epipolar-line distances as a function of t (section 5.4)."""
    k = _bcast(c, t) * t + _bcast(d, t)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        s = np.abs(t) / np.sqrt(1.0 + (_bcast(f, t) * t) ** 2) + np.abs(k) / np.sqrt(quad(t))
    return np.where(np.isnan(s), np.inf, s)


def _polymul(p: list[Array], q: list[Array]) -> list[Array]:
    """Product of two polynomials given as descending coefficient lists of arrays."""
    out: list[Array] = [np.zeros_like(p[0] * q[0]) for _ in range(len(p) + len(q) - 1)]
    for i, pi in enumerate(p):
        for j, qj in enumerate(q):
            out[i + j] = out[i + j] + pi * qj
    return out


def _minimise_l1(quad: _Quadratic, c: Array, d: Array, f: Array) -> tuple[Array, NDArray[np.bool_]]:
    """Global minimiser of the Poly-Abs cost: degree-8 roots, the kinks and the asymptote.

    Stationary points satisfy ``A^3 = (Q/2)^2 (1 + f^2 t^2)^3`` (the paper's squared condition,
    section 5.4); the kinks are ``t = 0`` and ``t = -d / c``.
    """
    f2 = f * f
    zero = np.zeros_like(c)
    A = [quad.a2, quad.a1, quad.a0]
    q1, q0 = _half_q(quad, c, d)
    w3 = [f2 * f2 * f2, zero, 3.0 * f2 * f2, zero, 3.0 * f2, zero, np.ones_like(c)]
    lhs = _polymul(_polymul(A, A), A)  # degree 6
    rhs = _polymul(_polymul([q1, q0], [q1, q0]), w3)  # degree 8
    coeffs = [-rhs[0], -rhs[1]] + [lhs[i] - rhs[i + 2] for i in range(7)]
    with np.errstate(invalid="ignore", divide="ignore"):
        kink = np.where(c != 0, -d / c, np.nan)
        cost_inf = 1.0 / np.abs(f) + np.abs(c) / np.sqrt(quad.a2)
    cost_inf = np.where(np.isnan(cost_inf), np.inf, cost_inf)
    extra = np.stack((zero, kink), axis=1)

    def cost(tt: Array) -> Array:
        return _cost_l1(tt, quad, c, d, f)

    return _minimise_by_roots(coeffs, cost, cost_inf, extra)
