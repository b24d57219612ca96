"""Two-view triangulation: method dispatch and exact triangulation of corrected matches."""

from __future__ import annotations

from functools import lru_cache
from typing import Any, Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _accel, _linear
from ._fundamental import fundamental_raw, shares_centre
from ._lindstrom import lindstrom_columns
from ._polynomial import Cost, conditioned_epipoles, correct_columns, prepare_fundamental
from ._result import Triangulation, build_result, build_two_view, camera_facts
from ._validate import as_camera, as_point_pair

Array = NDArray[np.float64]
#: Pixels as the kernel reads them (float64, or float32 views of a message).
Pixels = NDArray[np.floating[Any]]

Method = Literal[
    "polynomial",
    "poly_abs",
    "linear_eigen",
    "linear_ls",
    "iterative_eigen",
    "iterative_ls",
    "midpoint",
    "lindstrom",
]
#: Largest pixel coordinate magnitude taken as a measurement; rows beyond it are invalid.
MAX_PIXEL = 1e12

#: The two-view methods, by name: the paper's seven (section 5) and Lindstrom's.
METHODS: tuple[str, ...] = get_args(Method)


def intersect_corrected(
    P0: Array, P1: Array, F: Array, u0: Array, v0: Array, u1: Array, v1: Array
) -> tuple[Array, NDArray[np.bool_]]:
    """Intersect the rays of exactly corresponding points.

    The ray of ``x0`` is where the planes ``u0 p3 - p1`` and ``v0 p3 - p2`` of camera 0 meet
    (``p_i`` the rows of ``P0``, eq. 8); it is cut by the plane through the ray of ``x1`` that
    projects to the line through ``x1`` perpendicular to its epipolar line ``l1 = F x0``. Planes
    map covariantly under a change of frame, so the construction is projective invariant, and it
    yields points at infinity as such.

    Parameters
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Camera matrices.
    F : ndarray, shape (3, 3)
        Their fundamental matrix, ``x1^T F x0 = 0``, unit norm.
    u0, v0, u1, v1 : ndarray, shape (N,)
        Pixel coordinates of corresponding points (on corresponding epipolar lines).

    Returns
    -------
    X : ndarray, shape (N, 4)
        Homogeneous points (not normalised).
    degenerate : ndarray of bool, shape (N,)
        Rows where the construction does not fix a point: ``x0`` on the epipole, where
        ``F x0 = 0`` (the point is then camera 1's centre). Callers solve those rows linearly.
    """
    # Perpendicular to l1 through x1: normal (-l1_y, l1_x); the plane is
    # -l1_y (u1 q3 - q1) + l1_x (v1 q3 - q2) with q_i the rows of P1.
    lx = F[0, 0] * u0 + F[0, 1] * v0 + F[0, 2]
    ly = F[1, 0] * u0 + F[1, 1] * v0 + F[1, 2]
    k3 = lx * v1 - ly * u1
    p = [u0 * P0[2, j] - P0[0, j] for j in range(4)]
    q = [v0 * P0[2, j] - P0[1, j] for j in range(4)]
    r = [k3 * P1[2, j] + (ly * P1[0, j] - lx * P1[1, j]) for j in range(4)]
    m01 = p[0] * q[1] - p[1] * q[0]
    m02 = p[0] * q[2] - p[2] * q[0]
    m03 = p[0] * q[3] - p[3] * q[0]
    m12 = p[1] * q[2] - p[2] * q[1]
    m13 = p[1] * q[3] - p[3] * q[1]
    m23 = p[2] * q[3] - p[3] * q[2]
    X = np.empty((u0.shape[0], 4))
    X[:, 0] = r[1] * m23 - r[2] * m13 + r[3] * m12
    X[:, 1] = r[2] * m03 - r[0] * m23 - r[3] * m02
    X[:, 2] = r[0] * m13 - r[1] * m03 + r[3] * m01
    X[:, 3] = r[1] * m02 - r[0] * m12 - r[2] * m01
    with np.errstate(invalid="ignore"):
        # |F x0|^2 against |x0|^2 (|F| = 1): x0 on the epipole leaves l1 undefined.
        degenerate = ~(lx * lx + ly * ly > 1e-24 * (u0 * u0 + v0 * v0 + 1.0))
    return X, degenerate


def triangulate_corrected(
    P0: Array, P1: Array, F: Array, u0: Array, v0: Array, u1: Array, v1: Array
) -> Array:
    """Homogeneous points (N, 4) of corresponding pixels, with the linear fallback."""
    X, degenerate = intersect_corrected(P0, P1, F, u0, v0, u1, v1)
    if degenerate.any():
        rows = np.flatnonzero(
            degenerate & np.isfinite(u0) & np.isfinite(v0) & np.isfinite(u1) & np.isfinite(v1)
        )
        if rows.size:
            x0 = np.stack((u0[rows], v0[rows]), axis=1)
            x1 = np.stack((u1[rows], v1[rows]), axis=1)
            X[rows] = _linear.linear_eigen(P0, P1, x0, x1)
    return X


#: Rows per block on the optimal path: small enough for the temporaries to stay in cache.
BLOCK = 16384


def _optimal(
    P0: Array, P1: Array, F: Array, x0: Array, x1: Array, method: str
) -> tuple[Array, NDArray[np.bool_], NDArray[np.bool_]]:
    """Corrected-then-intersected methods; returns (X, ok, converged)."""
    # One conditioning frame for the whole call, so the result does not depend on BLOCK.
    epi = conditioned_epipoles(F, x0[:, 0], x0[:, 1], x1[:, 0], x1[:, 1])
    if method == "poly_abs" or not _accel.enabled():
        return _optimal_numpy(P0, P1, F, x0, x1, method, epi)
    # The compiled fast path gives numpy's rows bit for bit; numpy solves the rows it flags.
    if method == "polynomial":
        X, status = _accel.polynomial(F, epi[0], epi[1], P0, P1, x0, x1)
    else:
        X, status = _accel.lindstrom(F, P0, P1, x0, x1)
    converged = np.ones(x0.shape[0], dtype=bool)
    if not status.any():  # every row done on the fast path (the usual case)
        return X, converged.copy(), converged
    ok = np.asarray(status != _accel.UNUSABLE, dtype=bool)
    rows = np.flatnonzero(status == _accel.FALLBACK)
    if rows.size:
        X[rows], ok[rows], converged[rows] = _optimal_numpy(
            P0, P1, F, x0[rows], x1[rows], method, epi
        )
    return X, ok, converged


def _optimal_numpy(
    P0: Array,
    P1: Array,
    F: Array,
    x0: Array,
    x1: Array,
    method: str,
    epi: tuple[Array, Array],
) -> tuple[Array, NDArray[np.bool_], NDArray[np.bool_]]:
    """Run the numpy code of :func:`_optimal`, in blocks of ``BLOCK`` rows."""
    n = x0.shape[0]
    X = np.empty((n, 4))
    ok = np.empty(n, dtype=bool)
    converged = np.ones(n, dtype=bool)
    cost: Cost = "l1" if method == "poly_abs" else "l2"
    for lo in range(0, n, BLOCK):
        hi = min(n, lo + BLOCK)
        u0 = np.ascontiguousarray(x0[lo:hi, 0])
        v0 = np.ascontiguousarray(x0[lo:hi, 1])
        u1 = np.ascontiguousarray(x1[lo:hi, 0])
        v1 = np.ascontiguousarray(x1[lo:hi, 1])
        if method == "lindstrom":
            c0, d0, c1, d1, good = lindstrom_columns(F, u0, v0, u1, v1)
            converged[lo:hi] = good
            if not good.all():
                bad = np.flatnonzero(~good)
                fix = correct_columns(
                    F, u0[bad], v0[bad], u1[bad], v1[bad], cost="l2", epipoles=epi
                )
                c0[bad], d0[bad], c1[bad], d1[bad], good[bad] = fix[:5]
        else:
            c0, d0, c1, d1, good, _ = correct_columns(F, u0, v0, u1, v1, cost=cost, epipoles=epi)
        X[lo:hi] = triangulate_corrected(P0, P1, F, c0, d0, c1, d1)
        ok[lo:hi] = good
    return X, ok, converged


def polynomial_rows(
    P0: Array, P1: Array, F: Array, e0: Array, e1: Array, x0: Array, x1: Array
) -> tuple[Array, NDArray[np.bool_]]:
    """Run the numpy Polynomial method (full root set) on rows that each have their own pair.

    Parameters
    ----------
    P0, P1 : ndarray, shape (N, 3, 4)
        Each row's cameras.
    F : ndarray, shape (N, 3, 3)
        Their prepared fundamental matrices.
    e0, e1 : ndarray, shape (N, 3)
        Their conditioned unit epipoles.
    x0, x1 : ndarray, shape (N, 2)
        Finite pixels.

    Returns
    -------
    X : ndarray, shape (N, 4)
        Homogeneous points (not normalised): row by row the numbers of :func:`_optimal_numpy`
        on that row's pair, so that the rows many pairs leave to numpy run in one batch.
    ok : ndarray of bool, shape (N,)
        A defined optimum.
    """
    Fc = F.transpose(1, 2, 0)
    u0, v0 = np.ascontiguousarray(x0[:, 0]), np.ascontiguousarray(x0[:, 1])
    u1, v1 = np.ascontiguousarray(x1[:, 0]), np.ascontiguousarray(x1[:, 1])
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # as in triangulate
        c0, d0, c1, d1, good, _ = correct_columns(Fc, u0, v0, u1, v1, epipoles=(e0.T, e1.T))
        X, degenerate = intersect_corrected(
            P0.transpose(1, 2, 0), P1.transpose(1, 2, 0), Fc, c0, d0, c1, d1
        )
    finite = np.isfinite(c0) & np.isfinite(d0) & np.isfinite(c1) & np.isfinite(d1)
    for r in np.flatnonzero(degenerate & finite):  # as triangulate_corrected: linearly
        x0r, x1r = np.array([[c0[r], d0[r]]]), np.array([[c1[r], d1[r]]])
        X[r] = _linear.linear_eigen(P0[r], P1[r], x0r, x1r)[0]
    return X, good


def _solve(
    P0: Array,
    P1: Array,
    F: Array,
    x0: Array,
    x1: Array,
    method: str,
    rtol: float = _linear.ITERATIVE_RTOL,
) -> tuple[Array, NDArray[np.bool_], NDArray[np.bool_]]:
    """Dispatch one method on finite rows; returns (X (N, 4), ok (N,), converged (N,)).

    ``rtol`` is the stopping tolerance of the iterative methods.
    """
    if method in ("polynomial", "poly_abs", "lindstrom"):
        return _optimal(P0, P1, F, x0, x1, method)
    n = x0.shape[0]
    converged = np.ones(n, dtype=bool)
    if method == "linear_eigen":
        X = _linear.linear_eigen(P0, P1, x0, x1)
    elif method == "linear_ls":
        X = _linear.linear_ls(P0, P1, x0, x1)
    elif method == "midpoint":
        X = _linear.midpoint(P0, P1, x0, x1)
    else:
        solver = _linear.iterative_eigen if method == "iterative_eigen" else _linear.iterative_ls
        X, converged = solver(P0, P1, x0, x1, max_iter=10, rtol=rtol)
        if not converged.all():
            # Section 5.2: the Polynomial method backs up iterations that did not converge.
            bad = np.flatnonzero(~converged)
            Xb, okb, _ = _optimal(P0, P1, F, x0[bad], x1[bad], "polynomial")
            X = X.copy()
            X[bad] = np.where(okb[:, None], Xb, np.nan)
    ok = np.asarray(np.isfinite(X).all(axis=1), dtype=bool)
    return X, ok, converged


def _solve_finite(
    A: Array,
    B: Array,
    F: Array,
    p0: Array,
    p1: Array,
    observations: Array,
    method: str,
    rtol: float = _linear.ITERATIVE_RTOL,
) -> tuple[Array, NDArray[np.bool_], NDArray[np.bool_]]:
    """Run :func:`_solve` on the rows whose coordinates are plausible pixels; NaN for the rest.

    A coordinate is plausible when it is finite and at most ``MAX_PIXEL`` in magnitude: a
    value like 1e300 px is a corrupt measurement, not a far-off image point.
    """
    # Two reductions without a temporary; False for any NaN.
    if observations.max(initial=0.0) <= MAX_PIXEL and observations.min(initial=0.0) >= -MAX_PIXEL:
        return _solve(A, B, F, p0, p1, method, rtol)
    n = p0.shape[0]
    X = np.full((n, 4), np.nan)
    ok = np.zeros(n, dtype=bool)
    converged = np.ones(n, dtype=bool)
    with np.errstate(invalid="ignore"):
        plausible = (np.abs(observations) <= MAX_PIXEL).all(axis=(0, 2))
    rows = np.flatnonzero(plausible)
    if rows.size:
        X[rows], ok[rows], converged[rows] = _solve(A, B, F, p0[rows], p1[rows], method, rtol)
    return X, ok, converged


@lru_cache(maxsize=64)
def _pair(P0: bytes, P1: bytes) -> tuple[Array | None, Array]:
    """Return the prepared F of two (3, 4) float64 cameras (bytes) and the stacked cameras.

    F is None for a shared centre; the cameras have shape (2, 3, 4); both are read-only.
    Cached, so that a node triangulating frame after frame of a fixed rig does this once.
    """
    cameras = np.frombuffer(P0 + P1).reshape(2, 3, 4)
    F_raw = fundamental_raw(cameras[0], cameras[1])
    if shares_centre(cameras[0], cameras[1], F_raw):
        return None, cameras
    F = prepare_fundamental(F_raw)
    F.flags.writeable = False
    return F, cameras


def kernel_frame(
    P0: ArrayLike, P1: ArrayLike, x0: NDArray[np.floating[Any]], x1: NDArray[np.floating[Any]]
) -> _accel.KernelFrame | None:
    """Return the kernel's inputs for a frame's records, or None where the kernel cannot run.

    None when the kernel is off, for no rows, for cameras that :func:`triangulate` rejects or
    that share a centre, and for pixels that are not (N, 2); the records functions of
    ``tri_node.triangulation.records`` then answer False at once.
    """
    if not _accel.enabled() or x0.shape[0] == 0:
        return None
    try:
        A = as_camera(P0, "P0")
        B = as_camera(P1, "P1")
    except ValueError:
        return None  # triangulate() says why
    F, cameras = _pair(A.tobytes(), B.tobytes())
    if F is None:
        return None
    u, v = _pixel_rows(x0), _pixel_rows(x1)
    if u.shape != v.shape or u.ndim != 2 or u.shape[1] != 2:
        return None
    e0, e1 = conditioned_epipoles(F, u[:, 0], u[:, 1], v[:, 0], v[:, 1])
    facts = camera_facts(cameras.tobytes(), 2)
    return _accel.KernelFrame(F, e0, e1, cameras[0], cameras[1], facts.packed, u, v)


def _pixel_rows(x: NDArray[np.floating[Any]]) -> NDArray[np.floating[Any]]:
    """``x`` as the kernel reads pixels: (N, 2) float64 or float32 rows in order, pairs adjacent.

    Rows may lie apart, as in the view of a message's ``u0, v0`` (``Matches.pixels``): the
    kernel gathers them (and widens float32, which is exact). Anything else is copied into a
    C-contiguous float64 array.
    """
    if x.ndim == 2 and x.shape[1] == 2 and x.dtype in _accel.PIXEL_TYPES:
        s0, s1 = x.strides
        if s1 == x.itemsize and s0 >= 2 * x.itemsize:
            return x
    return np.ascontiguousarray(x, dtype=np.float64)


def triangulate(
    P0: ArrayLike,
    P1: ArrayLike,
    x0: ArrayLike,
    x1: ArrayLike,
    *,
    method: Method = "polynomial",
    sigma_px: float | None = None,
    iterative_rtol: float | None = None,
) -> Triangulation:
    """Triangulate matched points seen by two cameras.

    Parameters
    ----------
    P0, P1 : array_like, shape (3, 4)
        Camera matrices of images 0 and 1 in any common frame (Euclidean, affine or projective),
        rank 3.
    x0, x1 : array_like, shape (N, 2)
        Matched pixels (u, v) in images 0 and 1, any real dtype (computed in float64). Rows with
        NaN, inf or a coordinate beyond ``MAX_PIXEL`` (1e12 px, a corrupt value) come back
        invalid; the other rows are unaffected.
    method : str
        One of :data:`METHODS`. ``"polynomial"`` (default) is the optimal method of section 4:
        the global minimum of the squared reprojection error, eq. 2, projective invariant.
        ``"poly_abs"`` minimises the sum of distances (section 5.4). ``"lindstrom"`` reaches the
        Polynomial minimiser by two fast iterations (falling back to it where a step has no real
        solution). ``"linear_eigen"``, ``"linear_ls"`` (section 5.1), ``"iterative_eigen"``,
        ``"iterative_ls"`` (section 5.2; rows not converged within 10 iterations are solved by
        the Polynomial method and flagged in ``converged``) and ``"midpoint"`` (section 5.3;
        needs cameras ``(M | -Mc)`` with M invertible).
    sigma_px : float, optional
        Isotropic image noise (pixels per axis). When given, the result carries the first-order
        covariance of each point.
    iterative_rtol : float, optional
        Stopping tolerance of ``"iterative_eigen"`` and ``"iterative_ls"`` (> 0, ignored by the
        other methods): a row has converged when the ratio of its two views' weights changes by
        at most this relative amount from one iteration to the next within the 10 iterations.
        Default 1e-10 (a fixed point to far below pixel rounding).

    Returns
    -------
    Triangulation
        Points and quality measures; see :class:`Triangulation`.

    Raises
    ------
    ValueError
        On wrong shapes, a camera with non-finite entries or rank < 3, an unknown method, or a
        midpoint camera that is not of the form (M | -Mc).

    Notes
    -----
    Cameras that share their centre (zero baseline, pure rotation) give no depth: every row is
    returned invalid. So is every row whose depth the two views leave undetermined (a pixel at
    its epipole, a point on the baseline); see :class:`Triangulation` for what ``valid`` means.

    Examples
    --------
    Two cameras 1 m apart (focal length 500 px) see the points (0, 0, 5) and (1, 0.5, 4) m:

    >>> import numpy as np
    >>> from tri_node.triangulation import triangulate
    >>> K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    >>> P0 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])  # camera 0 at the origin
    >>> P1 = K @ np.hstack([np.eye(3), [[-1.0], [0.0], [0.0]]])  # camera 1 at x = 1 m
    >>> x0 = [[320.0, 240.0], [445.0, 302.5]]
    >>> x1 = [[220.0, 240.0], [320.0, 302.5]]
    >>> result = triangulate(P0, P1, x0, x1)
    >>> result.points.shape, result.valid.tolist(), result.in_front.tolist()
    ((2, 3), [True, True], [True, True])
    >>> bool(np.allclose(result.points, [[0.0, 0.0, 5.0], [1.0, 0.5, 4.0]]))
    True

    With noise the optimal point reprojects as close as the epipolar geometry allows: a match
    one pixel off its epipolar line leaves half a pixel in each image.

    >>> noisy = triangulate(P0, P1, [[320.0, 240.0]], [[220.0, 241.0]])
    >>> print(f"{noisy.reprojection_error[0]:.3f} px, depth {noisy.points[0, 2]:.3f} m")
    0.500 px, depth 5.000 m
    >>> linear = triangulate(P0, P1, [[320.0, 240.0]], [[220.0, 241.0]], method="linear_ls")
    >>> bool(linear.reprojection_error[0] >= noisy.reprojection_error[0])
    True
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    rtol = _linear.ITERATIVE_RTOL if iterative_rtol is None else iterative_rtol
    if isinstance(rtol, bool) or not isinstance(rtol, (int, float)) or not 0 < rtol < np.inf:
        raise ValueError(f"iterative_rtol must be a positive finite number, got {rtol!r}")
    A = as_camera(P0, "P0")
    B = as_camera(P1, "P1")
    p0, p1 = as_point_pair(x0, x1)
    n = p0.shape[0]
    F, cameras = _pair(A.tobytes(), B.tobytes())
    observations = np.empty((2, n, 2))
    observations[0], observations[1] = p0, p1
    if F is not None and n:
        # Absurd but finite pixels (1e160) overflow in their own rows only; those rows come
        # out non-finite and so invalid, without warnings for the rest of the batch.
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            X, ok, converged = _solve_finite(A, B, F, p0, p1, observations, method, rtol)
        # Rows with ok set have finite observations, which is what build_two_view needs.
        return build_two_view(
            cameras, observations, X, ok=ok, converged=converged, sigma_px=sigma_px
        )
    else:
        if method == "midpoint":
            _linear.midpoint(A, B, p0[:0], p1[:0])  # raises for cameras of the wrong form
        X = np.full((n, 4), np.nan)
        ok = np.zeros(n, dtype=bool)
        converged = np.ones(n, dtype=bool)
    return build_result(cameras, observations, X, ok=ok, converged=converged, sigma_px=sigma_px)
