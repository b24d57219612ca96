"""Triangulation from V >= 2 views with missing observations.

Two methods:

``"linear_eigen"``
    The DLT of section 5.1 over the views that saw each point: the unit ``X`` minimising
    ``|A X|`` with two rows of eq. 8 per observing view.
``"optimal"``
    The minimum of the sum of squared reprojection errors over the observing views (the cost of
    eq. 2 extended to V views), found by Levenberg-Marquardt. For V = 2 this is exactly the
    Polynomial method, which is used directly. For V > 2 the iteration starts from the better
    (lower cost) of the DLT point and the Polynomial solution of the pair of observing views
    whose rays meet at the widest angle. Points are unit homogeneous 4-vectors and every step
    moves in the 3-D tangent space of the unit sphere, so points at or near infinity are handled
    like any other. For V > 2 the answer is the minimum reached from that start (a local
    minimum in principle; in the tests it matches an independent multi-start search).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _accel
from ._core import MAX_PIXEL, polynomial_rows, triangulate
from ._fundamental import distinct_pairs
from ._linear import linear_eigen_views
from ._polynomial import (
    SAMPLE,
    conditioned_epipoles,
    epipole_table,
    prepare_fundamentals,
)
from ._result import Triangulation, build_result, build_views
from ._validate import as_cameras

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

ViewMethod = Literal["optimal", "linear_eigen"]
#: The methods of :func:`triangulate_views`.
VIEW_METHODS: tuple[str, ...] = get_args(ViewMethod)

#: Levenberg-Marquardt iterations before a point is reported as not converged.
MAX_ITER = 100
#: Converged when the undamped Gauss-Newton step would move the unit point by at most this (a
#: relative change of the point).
STEP_TOL = 1e-10
#: Near the minimum the cost can no longer confirm a step: its rounding error, estimated as
#: ``ROUNDING * eps * sum |r| (|x| + 1)`` over the residuals r and pixels x, exceeds the decrease
#: the Gauss-Newton model promises. Once the promised decrease is below that estimate plus
#: POLISH_FTOL times the cost, undamped Gauss-Newton steps are taken as long as the cost does not
#: rise by more than the estimate; the gradient, accurate to rounding, then drives the step below
#: STEP_TOL. A point still there after MAX_POLISH such steps is converged to the precision its
#: conditioning allows.
ROUNDING = 64.0
POLISH_FTOL = 1e-11
MAX_POLISH = 5

_EPS = float(np.finfo(np.float64).eps)
#: Initial damping (relative to the diagonal of the Gauss-Newton matrix) and its limit.
MU_START = 1e-3
MU_MAX = 1e12
#: A point whose minimum costs more than this many square pixels per observing view (an outlier
#: among its observations, where the cost can have several local minima) is also refined from
#: the DLT and from the Polynomial point of every pair of observing views; the lowest wins.
MULTI_START_COST = 100.0
#: Up to this many observing views; a point seen by more is refined from the Polynomial point of
#: each observing view's widest pair instead (a start a view, not one a pair: a wrong match
#: spoils the pairs of its own view only, and a rig of 64 cameras has 2,016 pairs).
MULTI_START_ALL_PAIRS = 6


# --------------------------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------------------------


def triangulate_views(
    Ps: ArrayLike,
    xs: ArrayLike,
    *,
    method: ViewMethod = "optimal",
    sigma_px: float | None = None,
) -> Triangulation:
    """Triangulate points seen by two or more cameras, some of which may have missed them.

    Parameters
    ----------
    Ps : array_like, shape (V, 3, 4)
        Camera matrices (V >= 2) in any common frame, each of rank 3.
    xs : array_like, shape (V, N, 2)
        Pixels ``(u, v)`` of each point in each image, any real dtype (computed in float64);
        NaN (or any non-finite value) marks a view that did not observe the point. A point with
        an observed coordinate beyond ``MAX_PIXEL`` (1e12 px, a corrupt value) is invalid, as in
        :func:`~tri_node.triangulation.triangulate`.
    method : {"optimal", "linear_eigen"}
        ``"optimal"`` (default) minimises the sum of squared reprojection errors over the
        observing views (for V = 2 it is the Polynomial method of
        :func:`~tri_node.triangulation.triangulate`); ``"linear_eigen"`` is the DLT of section
        5.1 over the observing views.
    sigma_px : float, optional
        Isotropic image noise (pixels per axis); when given, the result carries the first-order
        covariance of each point.

    Returns
    -------
    Triangulation
        Points and quality measures. Points observed in fewer than two views, or only by
        cameras that share one centre, are invalid, and so are points whose depth the
        observing views leave undetermined (see :class:`~tri_node.triangulation.Triangulation`,
        ``valid``). ``converged`` is False where Levenberg-Marquardt stopped before converging.

    Raises
    ------
    ValueError
        If ``Ps`` is not (V, 3, 4) with V >= 2, a camera is not finite or has rank < 3, ``xs``
        is not (V, N, 2) for the same V, or ``method`` is unknown.

    Examples
    --------
    Three cameras 1 m apart along x see the points (0, 0, 5) and (1, 0.5, 4) m; the third
    camera missed the second point, and the third point was seen by one camera only:

    >>> import numpy as np
    >>> from tri_node.triangulation import triangulate_views
    >>> K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    >>> Ps = [K @ np.hstack([np.eye(3), [[-x], [0.0], [0.0]]]) for x in (0.0, 1.0, 2.0)]
    >>> nan = np.nan
    >>> xs = [[[320.0, 240.0], [445.0, 302.5], [300.0, 200.0]],
    ...       [[220.0, 240.0], [320.0, 302.5], [nan, nan]],
    ...       [[120.0, 240.0], [nan, nan], [nan, nan]]]
    >>> result = triangulate_views(Ps, xs)
    >>> result.valid.tolist()
    [True, True, False]
    >>> bool(np.allclose(result.points[:2], [[0.0, 0.0, 5.0], [1.0, 0.5, 4.0]]))
    True
    >>> result.reprojection_error[:2].round(6).tolist()
    [0.0, 0.0]
    """
    if method not in VIEW_METHODS:
        raise ValueError(f"method must be one of {VIEW_METHODS}, got {method!r}")
    cameras = as_cameras(Ps, "Ps")
    V = cameras.shape[0]
    if V < 2:
        raise ValueError(
            f"Ps must hold at least 2 cameras, shape (V >= 2, 3, 4), got {cameras.shape}"
        )
    points = _as_observations(xs, V)
    if method == "optimal" and V == 2:
        return triangulate(
            cameras[0], cameras[1], points[0], points[1], method="polynomial", sigma_px=sigma_px
        )
    n = points.shape[1]
    if n and _accel.enabled() and V <= _accel.VIEWS_MAX:
        # The compiled kernel; the rows it flags are solved by the numpy code.
        E = _frame_epipoles(cameras, points) if method == "optimal" else None
        X, status, rows = _kernel_views(cameras, points, method, epipoles=E)
        converged = np.asarray(status != _accel.VIEW_NOT_CONVERGED, dtype=bool)
        if rows.size:
            sub_x = points[:, rows]
            sub_seen = np.asarray(np.isfinite(sub_x).all(axis=2), dtype=bool)
            # A few rows whose DLT the kernel could not certify: numpy's polish would fail on
            # them too, so their DLT is an SVD's (and the kernel does the rest).
            if method == "linear_eigen":
                X[rows] = linear_eigen_views(cameras, sub_x, sub_seen, svd=True)
            else:
                X[rows], converged[rows] = _uncertified(cameras, sub_x, sub_seen, E)
        return build_views(cameras, points, X, status, converged=converged, sigma_px=sigma_px)
    observed = np.asarray(np.isfinite(points).all(axis=2), dtype=bool)
    enough = np.asarray(observed.sum(axis=0) >= 2, dtype=bool)
    with np.errstate(invalid="ignore"):
        corrupt = (observed[..., None] & (np.abs(points) > MAX_PIXEL)).any(axis=(0, 2))
    enough &= ~corrupt
    X = np.full((n, 4), np.nan)
    converged = np.ones(n, dtype=bool)
    rows = np.flatnonzero(enough)
    if rows.size:
        sub_x, sub_seen = points[:, rows], observed[:, rows]
        if method == "linear_eigen":
            X[rows] = linear_eigen_views(cameras, sub_x, sub_seen)
        else:
            X[rows], converged[rows] = _optimal(cameras, sub_x, sub_seen)
    ok = enough & np.isfinite(X).all(axis=1)
    return build_result(cameras, points, X, ok=ok, converged=converged, sigma_px=sigma_px)


def _as_observations(xs: ArrayLike, V: int) -> Array:
    """Return ``xs`` as float64 (V, N, 2), with messages naming the expected shape."""
    array = np.asarray(xs)
    if array.dtype == np.bool_ or not (
        np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)
    ):
        raise ValueError(f"xs must be a real numeric array, got dtype {array.dtype}")
    if array.ndim != 3 or array.shape[0] != V or array.shape[2] != 2:
        raise ValueError(
            f"xs must have shape (V, N, 2) with V = {V} (one image per camera), got {array.shape}"
        )
    return np.asarray(array, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# The compiled kernel
# --------------------------------------------------------------------------------------------

#: Rows (an even sample) whose observations condition the epipoles: each image's frame is that
#: of at most SAMPLE of them, evenly, of those its camera saw.
EPIPOLE_ROWS = 8192
#: Rigs whose last epipole table is kept, so that a frame recomputes only the pairs of the
#: images whose frame changed.
EPIPOLE_RIGS = 8


@lru_cache(maxsize=32)
def _rig(cameras: bytes, views: int) -> tuple[Array, Array, BoolArray]:
    """Return unit centres (V, 4), the pairs' prepared F (K, 3, 3) and which pairs have one (K,)."""
    Ps = np.frombuffer(cameras).reshape(views, 3, 4)
    centres = np.array([np.linalg.svd(P)[2][3] for P in Ps])
    F_raw, shared = distinct_pairs(Ps)
    has = ~shared
    F = np.zeros_like(F_raw)
    if has.any():
        F[has] = prepare_fundamentals(F_raw[has])
    for array in (centres, F, has):
        array.flags.writeable = False
    return centres, F, has


Frames = tuple[tuple[float, float, float], ...]
#: Per rig (its cameras' bytes): the images' frames and the epipole table of the last call.
_last_table: dict[bytes, tuple[Frames, Array]] = {}


@lru_cache(maxsize=8)
def _epipoles(cameras: bytes, views: int, frames: Frames) -> Array:
    """Return the pairs' conditioned epipoles (K, 2, 3), each image's frame serving its pairs.

    ``frames`` holds each image's frame ``(k, cu, cv)`` (V of them). Zero for pairs that share a
    centre. Cached per rig and frames (quantised: a stream of one rig's frames finds its
    epipoles here); otherwise only the pairs of the images whose frame differs from the rig's
    last table are computed (:func:`epipole_table` gives every pair the numbers of a call of
    its own, so the table is the one computed whole).
    """
    _, F, has = _rig(cameras, views)
    first, second = np.triu_indices(views, 1)
    last = _last_table.get(cameras)
    if last is None:
        E, todo = np.zeros((F.shape[0], 2, 3)), has
    else:
        moved = np.array([a != b for a, b in zip(frames, last[0], strict=True)])
        E, todo = last[1].copy(), has & (moved[first] | moved[second])
    if todo.any():
        of = np.array(frames)
        E[todo] = epipole_table(F[todo], np.stack((of[first[todo]], of[second[todo]]), axis=1))
    E.flags.writeable = False
    _last_table.pop(cameras, None)
    _last_table[cameras] = frames, E
    # The rigs used longest ago go; list() and pop(key, None) are safe beside another thread.
    for old in list(_last_table)[:-EPIPOLE_RIGS]:
        _last_table.pop(old, None)
    return E


def _snapped_to_units(frames: Array) -> Array:
    """Snap each frame's centre ``(cu, cv)`` to a whole multiple of its unit ``1 / k``, in place.

    ``conditioned_epipoles`` snaps a frame's centre to an eighth of the unit, fine enough that a
    stereo stream's frames rarely move. An N-view frame comes from a different sample of rows
    every frame (the cameras that missed a point change), and at an eighth of the unit most
    images' frames moved from one frame to the next; each moved image costs its table a row of
    pairs. A centre off by half the unit leaves the normalised pixels within about 1.5 of the
    origin, as well conditioned.
    """
    unit = 1.0 / frames[:, 0]
    ok = np.isfinite(unit)  # a subnormal k keeps its frame, as _quantised does
    frames[ok, 1:] = np.round(frames[ok, 1:] / unit[ok, None]) * unit[ok, None]
    return frames


@lru_cache(maxsize=8)
def _no_epipoles(pairs: int) -> Array:
    """Return zeros (K, 2, 3): the epipoles the DLT of ``linear_eigen`` does not read."""
    E = np.zeros((pairs, 2, 3))
    E.flags.writeable = False
    return E


def _frame_epipoles(cameras: Array, points: Array) -> Array:
    """Return the rig's epipole table (K, 2, 3) for the frame ``points`` (V, N, 2).

    Each pair's epipoles are conditioned in its images' frames, each from an even sample of at
    most SAMPLE of the rows its camera saw, as conditioned_epipoles samples (of every row when
    every row is seen).
    """
    V, n = cameras.shape[0], points.shape[1]
    sample = points[:, :: -(-n // EPIPOLE_ROWS)]
    with np.errstate(invalid="ignore"):  # NaN pixels: not seen
        top = np.maximum(np.abs(sample[..., 0]), np.abs(sample[..., 1]))  # NaN stays NaN
        seen: BoolArray = top <= MAX_PIXEL
    frames = _snapped_to_units(_accel.image_frames(sample, seen, SAMPLE))
    return _epipoles(cameras.tobytes(), V, tuple(tuple(f) for f in frames.tolist()))


def _kernel_views(
    cameras: Array,
    points: Array,
    method: str,
    dlt: Array | None = None,
    epipoles: Array | None = None,
) -> tuple[Array, NDArray[np.uint8], NDArray[np.intp]]:
    """Solve every row in the compiled kernel (from the given DLT points, if ``dlt``).

    Returns the points (N, 4), the rows' ``VIEW_*`` status (N,) and the rows left to the numpy
    code. ``optimal`` uses the epipole table ``epipoles``, by default the frame's own
    (:func:`_frame_epipoles`).
    """
    V = cameras.shape[0]
    rig = cameras.tobytes()
    centres, F, has = _rig(rig, V)
    if method != "optimal":
        E = _no_epipoles(F.shape[0])
    else:
        E = _frame_epipoles(cameras, points) if epipoles is None else epipoles
    X, status, left = _accel.views(
        cameras,
        centres,
        points,
        F,
        E,
        has,
        optimal=method == "optimal",
        max_pixel=MAX_PIXEL,
        dlt=dlt,
    )
    if left.shape[0]:
        _further_starts(cameras, points, X, status, left, E)
    return X, status, np.flatnonzero(status == _accel.VIEW_FALLBACK)


def _lowest(rows: NDArray[np.intp], order: NDArray[np.intp], cost: Array) -> NDArray[np.intp]:
    """Return, of entries (row, start order, cost), each row's entry of lowest cost.

    The earliest start among equals: what refining the starts one at a time, a strictly lower
    cost replacing the point, keeps.
    """
    ranked = np.lexsort((order, cost, rows))
    return ranked[np.r_[True, rows[ranked[1:]] != rows[ranked[:-1]]]]


def _further_starts(
    Ps: Array,
    xs: Array,
    X: Array,
    status: NDArray[np.uint8],
    left: NDArray[np.int64],
    epipoles: Array,
) -> None:
    """Refine rows from the further starts the kernel left them, in place of X and status.

    ``left`` holds ``(row, pair)``: the multi-start's start from that pair's Polynomial point,
    which the fast path did not finish with the rig's ``epipoles``. The full root set finds it
    (:func:`_pairwise_polynomial`, every start in one batch), the kernel refines from it, and a
    lower cost replaces the row's point, as in :func:`_multi_start`. Rows left whole to numpy
    (``VIEW_FALLBACK``) are skipped.
    """
    left = left[status[left[:, 0]] != _accel.VIEW_FALLBACK]
    if not left.shape[0]:
        return
    first, second = np.triu_indices(Ps.shape[0], 1)
    rows, pair = left[:, 0], left[:, 1]
    starts = _pairwise_polynomial(
        Ps, xs[:, rows], np.stack((first[pair], second[pair]), axis=1), epipoles
    )
    sub = xs[:, rows]
    seen = np.asarray(np.isfinite(sub).all(axis=2), dtype=bool)
    found, done = _refine(Ps, sub, seen, starts)
    found_cost = reprojection_cost(Ps, sub, seen, found)
    lead = _lowest(rows, pair, found_cost)
    better = lead[found_cost[lead] < reprojection_cost(Ps, sub, seen, X[rows])[lead]]
    X[rows[better]] = found[better]
    status[rows[better]] = np.where(done[better], _accel.VIEW_DONE, _accel.VIEW_NOT_CONVERGED)


def _uncertified(
    Ps: Array, xs: Array, observed: BoolArray, epipoles: Array | None = None
) -> tuple[Array, BoolArray]:
    """:func:`_optimal` of rows whose DLT the kernel did not certify: the kernel's, from an SVD.

    ``epipoles``: the epipole table of the frame the rows came from (their own by default): a
    few rows would condition the images' frames anew, and the rig's table would follow them
    there and back every frame. Rows the kernel still leaves (a pair the Polynomial fast path
    does not finish, a DLT that is not finite) are solved by numpy.
    """
    X, status, rows = _kernel_views(
        Ps, xs, "optimal", linear_eigen_views(Ps, xs, observed, svd=True), epipoles
    )
    converged = np.asarray(status != _accel.VIEW_NOT_CONVERGED, dtype=bool)
    if rows.size:
        X[rows], converged[rows] = _optimal(Ps, xs[:, rows], observed[:, rows], svd=True)
    return X, converged


# --------------------------------------------------------------------------------------------
# The optimal method for V > 2
# --------------------------------------------------------------------------------------------


def reprojection_cost(Ps: Array, xs: Array, observed: BoolArray, X: Array) -> Array:
    """Sum over the observing views of the squared pixel distances, shape (N,).

    Parameters
    ----------
    Ps : ndarray, shape (V, 3, 4)
        Camera matrices.
    xs : ndarray, shape (V, N, 2)
        Pixels (ignored where not ``observed``).
    observed : ndarray of bool, shape (V, N)
        Which views saw each point.
    X : ndarray, shape (N, 4)
        Homogeneous points.

    Returns
    -------
    ndarray, shape (N,)
        Cost in pixels squared; ``inf`` where X is not finite or projects to infinity in an
        observing view.
    """
    r = _residuals(Ps, xs, observed, X)
    cost = np.einsum("vni,vni->n", r, r)
    return np.where(np.isfinite(cost), cost, np.inf)


def _project(Ps: Array, xs: Array, observed: BoolArray, X: Array) -> tuple[Array, Array, Array]:
    """Residuals ``pi(P X) - x`` (V, N, 2), zero where not observed, projections and ``1 / w``."""
    y = X @ Ps.transpose(0, 2, 1)  # (V, N, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_w = 1.0 / y[..., 2]
        proj = y[..., :2] * inv_w[..., None]
        r = np.where(observed[..., None], proj - np.where(observed[..., None], xs, 0.0), 0.0)
    return r, proj, inv_w


def _residuals(Ps: Array, xs: Array, observed: BoolArray, X: Array) -> Array:
    """Residuals ``pi(P X) - x``, shape (V, N, 2), zero where not observed."""
    return _project(Ps, xs, observed, X)[0]


def _residuals_jacobian(Ps: Array, xs: Array, observed: BoolArray, X: Array) -> tuple[Array, Array]:
    """Residuals (V, N, 2) and their Jacobians in homogeneous X, (V, N, 2, 4)."""
    r, proj, inv_w = _project(Ps, xs, observed, X)
    # d(u)/dX = (p1 - u p3) / w, d(v)/dX = (p2 - v p3) / w.
    with np.errstate(invalid="ignore"):
        J = (Ps[:, None, :2, :] - proj[..., None] * Ps[:, None, 2:3, :]) * inv_w[..., None, None]
    return r, np.where(observed[..., None, None], J, 0.0)


def _tangent_basis(X: Array) -> Array:
    """Orthonormal bases (N, 4, 3) of the complements of the unit rows of X (Householder)."""
    n = X.shape[0]
    k = np.argmax(np.abs(X), axis=1)
    rows = np.arange(n)
    v = X.copy()
    v[rows, k] += np.where(X[rows, k] >= 0, 1.0, -1.0)
    H = (
        np.eye(4)[None]
        - 2.0 * v[:, :, None] * v[:, None, :] / np.einsum("ni,ni->n", v, v)[:, None, None]
    )
    # Column k of H is -+X itself; the other three span its complement.
    others = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])[k]
    return np.take_along_axis(H, others[:, None, :], axis=2)


def _solve_spd3(M: Array, b: Array) -> tuple[Array, BoolArray]:
    """Solve symmetric positive definite 3x3 systems by Cholesky; (x (N, 3), ok (N,))."""
    with np.errstate(divide="ignore", invalid="ignore"):
        l00 = np.sqrt(M[:, 0, 0])
        l10 = M[:, 1, 0] / l00
        l20 = M[:, 2, 0] / l00
        d1 = M[:, 1, 1] - l10 * l10
        l11 = np.sqrt(d1)
        l21 = (M[:, 2, 1] - l20 * l10) / l11
        d2 = M[:, 2, 2] - l20 * l20 - l21 * l21
        l22 = np.sqrt(d2)
        y0 = b[:, 0] / l00
        y1 = (b[:, 1] - l10 * y0) / l11
        y2 = (b[:, 2] - l20 * y0 - l21 * y1) / l22
        z2 = y2 / l22
        z1 = (y1 - l21 * z2) / l11
        z0 = (y0 - l10 * z1 - l20 * z2) / l00
        x = np.stack((z0, z1, z2), axis=1)
        ok = (M[:, 0, 0] > 0) & (d1 > 0) & (d2 > 0) & np.isfinite(x).all(axis=1)
    return x, ok


def refine(
    Ps: Array, xs: Array, observed: BoolArray, X0: Array, *, max_iter: int = MAX_ITER
) -> tuple[Array, BoolArray]:
    """Minimise the reprojection cost from starting points by Levenberg-Marquardt.

    Each step moves the unit point ``X`` in an orthonormal basis ``Q`` of its tangent space
    (``X <- (X + Q d) / |X + Q d|``), so points at infinity need no special case.

    Parameters
    ----------
    Ps : ndarray, shape (V, 3, 4)
        Camera matrices.
    xs : ndarray, shape (V, N, 2)
        Pixels (ignored where not ``observed``).
    observed : ndarray of bool, shape (V, N)
        Which views saw each point (at least two per point for a defined minimum).
    X0 : ndarray, shape (N, 4)
        Starting homogeneous points (any scale).
    max_iter : int, optional
        Iterations before giving up on a point.

    Returns
    -------
    X : ndarray, shape (N, 4)
        Unit homogeneous points, of lower cost than ``X0`` (up to the cost's rounding error).
    converged : ndarray of bool, shape (N,)
        The undamped Gauss-Newton step fell below :data:`STEP_TOL`, or the point sat at the
        precision limit for :data:`MAX_POLISH` steps (see :data:`POLISH_FTOL`). False where the
        start has infinite cost or the iteration ran out of steps or of damping.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        X = X0 / np.linalg.norm(X0, axis=1, keepdims=True)
    n = X.shape[0]
    cost = reprojection_cost(Ps, xs, observed, X)
    converged = np.zeros(n, dtype=bool)
    mu = np.full(n, MU_START)
    polished = np.zeros(n, dtype=np.intp)
    active = np.flatnonzero(np.isfinite(cost))
    eye = np.eye(3)[None]
    for _ in range(max_iter):
        if active.size == 0:
            break
        Xa, seen, xa, ca = X[active], observed[:, active], xs[:, active], cost[active]
        r, J = _residuals_jacobian(Ps, xa, seen, Xa)
        xa_seen = np.where(seen[..., None], xa, 0.0)
        Q = _tangent_basis(Xa)
        # Stack the 2 V residuals of each point: JQ (m, 2 V, 3), res (m, 2 V, 1).
        JQ = (J @ Q[None]).transpose(1, 0, 2, 3).reshape(Xa.shape[0], -1, 3)
        res = r.transpose(1, 0, 2).reshape(Xa.shape[0], -1, 1)
        JQt = JQ.transpose(0, 2, 1)
        H = JQt @ JQ
        g = (JQt @ res)[..., 0]
        newton, spd = _solve_spd3(H, -g)
        promise = np.where(spd, -0.5 * np.einsum("mk,mk->m", g, newton), np.inf)
        small = spd & (np.linalg.norm(newton, axis=1) <= STEP_TOL)
        noise = ROUNDING * _EPS * np.einsum("vmi,vmi->m", np.abs(r), np.abs(xa_seen) + 1.0)
        polish = spd & (promise <= POLISH_FTOL * ca + noise)
        diag = np.einsum("mkk->mk", H) + 1e-12 * np.einsum("mkk->m", H)[:, None] / 3.0
        damped, solved = _solve_spd3(H + mu[active, None, None] * diag[:, :, None] * eye, -g)
        step = np.where(polish[:, None], newton, damped)
        solved = polish | solved
        with np.errstate(invalid="ignore"):
            trial = Xa + (Q @ np.where(solved[:, None], step, 0.0)[..., None])[..., 0]
            trial /= np.linalg.norm(trial, axis=1, keepdims=True)
        trial_cost = reprojection_cost(Ps, xa, seen, trial)
        limit = np.where(polish, ca + noise, ca)
        accept = solved & np.where(polish, trial_cost <= limit, trial_cost < limit)
        X[active[accept]] = trial[accept]
        cost[active[accept]] = trial_cost[accept]
        mu[active] = np.where(accept, np.maximum(mu[active] * 0.3, 1e-12), mu[active] * 10.0)
        polished[active] += polish
        done = (small & (accept | polish)) | (polished[active] >= MAX_POLISH)
        converged[active[done]] = True
        active = active[~done & (mu[active] <= MU_MAX)]
    return X, converged


def _refine(Ps: Array, xs: Array, observed: BoolArray, X0: Array) -> tuple[Array, BoolArray]:
    """:func:`refine`, in the compiled kernel when it is on (the same steps, to rounding)."""
    if _accel.enabled() and Ps.shape[0] <= _accel.VIEWS_MAX and X0.shape[0]:
        return _accel.refine_views(Ps, xs, observed, X0)
    return refine(Ps, xs, observed, X0)


def _widest_pairs(Ps: Array, observed: BoolArray, X: Array) -> NDArray[np.intp]:
    """For each point, the pair of observing views whose rays to X meet at the widest angle.

    The direction of the line from centre ``C`` to ``X`` (homogeneous) is
    ``C4 X[:3] - X4 C[:3]``, which also holds for centres or points at infinity. Returns (N, 2)
    view indices, the first such pair in order; rows with non-finite X get their first two
    observing views.
    """
    V, n = observed.shape
    centres = _rig(Ps.tobytes(), V)[0]
    dirs = centres[:, None, 3:4] * X[None, :, :3] - X[None, :, 3:4] * centres[:, None, :3]
    with np.errstate(divide="ignore", invalid="ignore"):
        dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
    order = np.argsort(~observed, axis=0, kind="stable")  # observing views first
    best = np.stack((order[0], order[1]), axis=1)
    best_cos = np.full(n, np.inf)
    for i in range(V - 1):  # the pairs (i, j > i) at once: V steps, not V^2 / 2
        cos = np.abs(np.einsum("nk,mnk->mn", dirs[i], dirs[i + 1 :]))
        cos = np.where(observed[i] & observed[i + 1 :] & np.isfinite(cos), cos, np.inf)
        j = np.argmin(cos, axis=0)  # the first widest partner after i
        top = cos[j, np.arange(n)]
        wider = top < best_cos
        best[wider, 0] = i
        best[wider, 1] = i + 1 + j[wider]
        best_cos = np.minimum(best_cos, top)
    return best


def _pairwise_polynomial(
    Ps: Array, xs: Array, pairs: NDArray[np.intp], epipoles: Array | None = None
) -> Array:
    """Solve each point by the two-view Polynomial method on its own pair of views.

    ``pairs`` (N, 2) holds view indices i < j. Returns unit points (N, 4) with w >= 0, NaN where
    the pair has no point: the ``points_h`` of :func:`triangulate` on each pair's rows, each
    pair's epipoles conditioned on its rows, or taken from the rig's table ``epipoles``
    (K, 2, 3). Each pair's rows take the compiled fast path; the rows it leaves, of every pair,
    are solved by numpy in one batch.
    """
    V, n = Ps.shape[0], xs.shape[1]
    _, F, has = _rig(Ps.tobytes(), V)
    first, second = pairs[:, 0], pairs[:, 1]
    k = first * V - first * (first + 1) // 2 + (second - first - 1)
    X = np.full((n, 4), np.nan)
    ok = np.zeros(n, dtype=bool)
    E = np.zeros((n, 2, 3))
    order = np.argsort(k, kind="stable")
    named, begin = np.unique(k[order], return_index=True)
    left = []
    for pair, rows in zip(named.tolist(), np.split(order, begin[1:]), strict=True):
        if not has[pair]:
            continue  # a shared centre: no two-view point
        i, j = int(first[rows[0]]), int(second[rows[0]])
        x0, x1 = xs[i, rows], xs[j, rows]
        if epipoles is None:
            e0, e1 = conditioned_epipoles(F[pair], x0[:, 0], x0[:, 1], x1[:, 0], x1[:, 1])
        else:
            e0, e1 = epipoles[pair]
        E[rows, 0], E[rows, 1] = e0, e1
        if not _accel.enabled():
            left.append(rows)
            continue
        X[rows], status = _accel.polynomial(F[pair], e0, e1, Ps[i], Ps[j], x0, x1)
        ok[rows] = status != _accel.UNUSABLE
        left.append(rows[status == _accel.FALLBACK])
    rest = np.concatenate(left) if left else np.zeros(0, dtype=np.intp)
    if rest.size:
        a, b = first[rest], second[rest]
        X[rest], ok[rest] = polynomial_rows(
            Ps[a], Ps[b], F[k[rest]], E[rest, 0], E[rest, 1], xs[a, rest], xs[b, rest]
        )
    # As build_result scales triangulate's points.
    x, y, z, w = X[:, 0], X[:, 1], X[:, 2], X[:, 3]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        norm = np.sqrt(x * x + y * y + z * z + w * w)
        scale = np.copysign(1.0 / norm, w)
        X *= scale[:, None]
    X[~(ok & np.isfinite(scale) & (norm > 0))] = np.nan
    return X


def _optimal(
    Ps: Array, xs: Array, observed: BoolArray, *, svd: bool = False
) -> tuple[Array, BoolArray]:
    """Minimum-reprojection-error points for V > 2; every point has >= 2 observations.

    ``svd``: the DLT start by ``np.linalg.svd`` (see :func:`linear_eigen_views`).
    """
    dlt = linear_eigen_views(Ps, xs, observed, svd=svd)
    pairs = _widest_pairs(Ps, observed, dlt)
    poly = _pairwise_polynomial(Ps, xs, pairs)
    cost_dlt = reprojection_cost(Ps, xs, observed, dlt)
    cost_poly = reprojection_cost(Ps, xs, observed, poly)
    start = np.where((cost_poly < cost_dlt)[:, None], poly, dlt)
    X, converged = _refine(Ps, xs, observed, start)
    cost = reprojection_cost(Ps, xs, observed, X)
    rows = np.flatnonzero(~(cost <= MULTI_START_COST * observed.sum(axis=0)))
    if rows.size:
        X[rows], converged[rows], cost[rows] = _multi_start(
            Ps, xs[:, rows], observed[:, rows], dlt[rows], X[rows], converged[rows], cost[rows]
        )
    X[~np.isfinite(cost)] = np.nan
    return X, converged


def _widest_partners(Ps: Array, observed: BoolArray, X: Array) -> NDArray[np.intp]:
    """Return each observing view's widest partner for each point, shape (V, N).

    The partner is the observing view whose ray to X meets the view's own at the widest angle
    (the first such view; -1 where no angle is finite). The directions and their products are
    summed and scaled in the kernel's order.
    """
    V, n = observed.shape
    centres = _rig(Ps.tobytes(), V)[0]
    d = centres[:, None, 3:4] * X[None, :, :3] - X[None, :, 3:4] * centres[:, None, :3]
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.sqrt((x * x + y * y) + z * z)
        x, y, z = x * inv, y * inv, z * inv
    partner = np.full((V, n), -1, dtype=np.intp)
    for w in range(V):  # (V, N) at a time: a large rig's (V, V, N) would not fit
        with np.errstate(invalid="ignore"):
            cos = np.abs((x[w] * x + y[w] * y) + z[w] * z)
        both = observed[w] & observed
        both[w] = False
        cos = np.where(both & np.isfinite(cos), cos, np.inf)
        best = np.argmin(cos, axis=0)  # the first smallest
        partner[w] = np.where(np.isfinite(cos[best, np.arange(n)]), best, -1)
    return partner


#: Rows of the multi-start whose candidate pairs are listed at once (pairs x rows booleans).
MULTI_START_CELLS = 1 << 22


def _multi_start(
    Ps: Array,
    xs: Array,
    observed: BoolArray,
    dlt: Array,
    X: Array,
    converged: BoolArray,
    cost: Array,
) -> tuple[Array, BoolArray, Array]:
    """Refine from the DLT and observing pairs' Polynomial points; keep the lowest cost.

    The pairs: every pair of observing views for a point seen by at most
    :data:`MULTI_START_ALL_PAIRS` views, else the pairs of each observing view and its widest
    partner (:func:`_widest_partners` at the DLT). The starts are taken in that order (the DLT,
    then the pairs in order); a start's end replaces the point where its cost is lower than
    that of every earlier one.
    """
    V, n = observed.shape
    every = observed.sum(axis=0) <= MULTI_START_ALL_PAIRS
    partner = _widest_partners(Ps, observed, dlt) if not every.all() else None
    first, second = np.triu_indices(V, 1)
    rows_of, pairs_of = [np.arange(n)], [np.full(n, -1)]  # the DLT first
    step = max(1, MULTI_START_CELLS // first.size)
    for lo in range(0, n, step):
        seen = observed[:, lo : lo + step]
        use = seen[first] & seen[second]  # (K, rows)
        if partner is not None:
            p = partner[:, lo : lo + step]
            use &= (
                every[lo : lo + step]
                | (p[first] == second[:, None])
                | (p[second] == first[:, None])
            )
        pair, row = np.nonzero(use)
        rows_of.append(row + lo)
        pairs_of.append(pair)
    rows, pair = np.concatenate(rows_of), np.concatenate(pairs_of)
    starts = np.empty((rows.size, 4))
    starts[:n] = dlt
    starts[n:] = _pairwise_polynomial(
        Ps, xs[:, rows[n:]], np.stack((first[pair[n:]], second[pair[n:]]), axis=1)
    )
    sub_x, sub_seen = xs[:, rows], observed[:, rows]
    found, done = _refine(Ps, sub_x, sub_seen, starts)
    found_cost = reprojection_cost(Ps, sub_x, sub_seen, found)
    lead = _lowest(rows, pair, found_cost)  # the DLT sorts first among equals: pair -1
    X, converged, cost = X.copy(), converged.copy(), cost.copy()
    better = lead[found_cost[lead] < cost[rows[lead]]]
    X[rows[better]] = found[better]
    converged[rows[better]] = done[better]
    cost[rows[better]] = found_cost[better]
    return X, converged, cost
