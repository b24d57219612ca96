"""Linear, iterative-linear and midpoint triangulation (Hartley & Sturm 1997, sections 5.1-5.3).

Internal module: :func:`tri_node.triangulation.triangulate` calls these functions on validated
input (float64 cameras of rank 3, float64 pixels with finite rows).

Every camera ``P`` with rows ``p1, p2, p3`` and pixel ``(u, v)`` contributes the two equations of
eq. 8, ``(u p3 - p1) . X = 0`` and ``(v p3 - p2) . X = 0``; two views give ``A X = 0`` with ``A``
of shape (4, 4).

How Linear-Eigen is computed fast and still exactly
---------------------------------------------------
The answer is the right singular vector of the smallest singular value of ``A``. A batched
``np.linalg.svd`` pays LAPACK's per-matrix overhead (about 4 µs a point), so each row of ``A`` is
instead kept as a separate array over the points and the work is done with whole-array
operations:

1. *Start.* Row ``i`` of the cofactor matrix of ``A`` is orthogonal to the other three rows of
   ``A``, so ``adj(A) = ± V diag(s2 s3 s4, s1 s3 s4, s1 s2 s4, s1 s2 s3) U^T`` is dominated by the
   wanted vector ``v4``. ``G = adj(A) adj(A)^T`` has eigenvalue ratio ``(s4 / s3)^2`` against the
   rest; its largest-diagonal column, refined by two power steps, starts the next stage.
2. *Polish.* Newton's method for the Rayleigh quotient ``|A x|^2 / |x|^2`` on the sphere: the
   gradient ``A^T (A x)`` is computed from ``A`` itself (not from ``A^T A``), which makes the
   fixed point as accurate as a backward-stable SVD; only the Hessian (which scales the step)
   uses ``A^T A``.
3. *Certificate.* A row is accepted when its last Newton step is below ``1e-9``, the projected
   Hessian is positive definite (so the point is the unique local minimum of the Rayleigh
   quotient, hence ``v4`` and not another singular vector), and the first-order error bound
   ``eps s1 / (s3 - s4)`` of any backward-stable SVD, estimated from the Hessian, is below
   :data:`CERTIFY_TOL`. Rows that are not accepted after further Newton steps are solved by
   ``np.linalg.svd``; those are the nearly degenerate ones (``s3 ~ s4``), whose null vector no
   method determines to 1e-9.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
#: A row-major list of 4 lists of 4 arrays over the points: ``a[i][j]`` is entry (i, j).
_Rows = list[list[Array]]

_EPS = float(np.finfo(np.float64).eps)

#: Points per block: keeps the working arrays in cache (element-wise operations on blocks of
#: this size run about 3x faster per element than on arrays of 1e5 points).
CHUNK = 8192
#: Power steps with ``adj(A) adj(A)^T`` before Newton.
POWER_STEPS = 2
#: Newton steps done on every row; rows not yet certified get up to EXTRA_NEWTON_STEPS more.
NEWTON_STEPS = 1
EXTRA_NEWTON_STEPS = 4
#: A Newton step (on the unit sphere) at most this long ends the polish: the error after it is
#: of the order of its square.
NEWTON_STEP_TOL = 1e-9
#: Largest accepted first-order error estimate ``eps s1 (s3 + s4) / (s3^2 - s4^2)`` of the null
#: vector. The constant in front of this estimate is about 30 in tests, so accepted rows agree
#: with any backward-stable SVD to about 1e-9.
CERTIFY_TOL = 2e-11
#: The iterative methods stop when the ratio of the two views' weights changes by at most this
#: relative amount (see :func:`iterative_eigen`).
ITERATIVE_RTOL = 1e-10
#: Linear-LS returns NaN when the smallest Cholesky pivot of the 3x3 normal matrix is below this
#: multiple of its trace (numerical rank < 3, i.e. cond > ~7e6: a point at infinity).
LS_PIVOT_TOL = 100.0 * _EPS
#: Midpoint returns NaN when the sine of the angle between the two rays is below this.
MIDPOINT_SIN_TOL = 1e-12
#: Relative threshold on the singular values of M in P = (M | -Mc) for the midpoint method.
MIDPOINT_RANK_TOL = 1e-12

_PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


# --------------------------------------------------------------------------------------------
# Equations
# --------------------------------------------------------------------------------------------


def _equations(
    Ps: Array, xs: Array, weights: Array | None = None, observed: BoolArray | None = None
) -> Array:
    """Stack the equations of eq. 8 for every view.

    Parameters
    ----------
    Ps : ndarray, shape (V, 3, 4)
        Camera matrices.
    xs : ndarray, shape (V, N, 2)
        Pixels.
    weights : ndarray, shape (V, N), optional
        Factor applied to both equations of a view (the ``1 / w`` of section 5.2).
    observed : ndarray of bool, shape (V, N), optional
        Views that saw the point; the equations of the others are zero.

    Returns
    -------
    ndarray, shape (2 V, 4, N)
        ``A[2 v + c, :, n] = xs[v, n, c] * Ps[v, 2] - Ps[v, c]`` (times the weight).
    """
    V, n = xs.shape[0], xs.shape[1]
    A = np.empty((2 * V, 4, n))
    for v in range(V):
        x = xs[v] if observed is None else np.where(observed[v][:, None], xs[v], 0.0)
        for c in range(2):
            row = x[:, c][None, :] * Ps[v, 2][:, None] - Ps[v, c][:, None]
            if weights is not None:
                row = row * weights[v][None, :]
            if observed is not None:
                row = np.where(observed[v][None, :], row, 0.0)
            A[2 * v + c] = row
    return A


def _as_rows(A: Array) -> _Rows:
    """View a (4, 4, n) array as the nested list ``a[i][j]`` of contiguous (n,) arrays."""
    return [[A[i, j] for j in range(4)] for i in range(4)]


# --------------------------------------------------------------------------------------------
# Fast null vector of a batch of 4x4 matrices
# --------------------------------------------------------------------------------------------


def _cofactor_rows(a: _Rows) -> _Rows:
    """Cofactor matrix ``C`` (``adj(A) = C^T``); row ``i`` is orthogonal to rows ``k != i``."""
    top = {(j, k): a[0][j] * a[1][k] - a[0][k] * a[1][j] for j, k in _PAIRS}
    bottom = {(j, k): a[2][j] * a[3][k] - a[2][k] * a[3][j] for j, k in _PAIRS}
    cof: _Rows = []
    for i in range(4):
        # The 3x3 minor without row i, expanded along the row it keeps from the other half of
        # A (first row of the minor for i < 2, last row for i >= 2).
        other, minors = (1 - i, bottom) if i < 2 else (5 - i, top)
        row = []
        for j in range(4):
            c0, c1, c2 = (m for m in range(4) if m != j)
            minor = (
                a[other][c0] * minors[c1, c2]
                - a[other][c1] * minors[c0, c2]
                + a[other][c2] * minors[c0, c1]
            )
            row.append(-minor if (i + j) % 2 else minor)
        cof.append(row)
    return cof


def _start_vector(a: _Rows) -> list[Array]:
    """Approximate ``v4`` from ``G = adj(A) adj(A)^T`` and POWER_STEPS power steps (unit)."""
    cof = _cofactor_rows(a)
    G = {}
    for j in range(4):
        for k in range(j, 4):
            G[j, k] = (
                cof[0][j] * cof[0][k]
                + cof[1][j] * cof[1][k]
                + cof[2][j] * cof[2][k]
                + cof[3][j] * cof[3][k]
            )
            G[k, j] = G[j, k]
    # The column of G with the largest diagonal entry has |v4_j| >= 1/2. (Blending with 0/1
    # masks is several times faster than argmax and fancy indexing over the points.)
    x = [G[i, 0] for i in range(4)]
    largest = G[0, 0]
    for j in range(1, 4):
        better = G[j, j] > largest
        largest = np.maximum(largest, G[j, j])
        x = [x[i] + better * (G[i, j] - x[i]) for i in range(4)]
    for _ in range(POWER_STEPS):
        x = _normalise(x)
        x = [G[i, 0] * x[0] + G[i, 1] * x[1] + G[i, 2] * x[2] + G[i, 3] * x[3] for i in range(4)]
    return _normalise(x)


def _normalise(x: list[Array]) -> list[Array]:
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2] + x[3] * x[3])
    return [c * inv for c in x]


def _gram(a: _Rows) -> dict[tuple[int, int], Array]:
    """``S = A^T A`` as a dict of its entries (both triangles)."""
    S = {}
    for i in range(4):
        for j in range(i, 4):
            S[i, j] = a[0][i] * a[0][j] + a[1][i] * a[1][j] + a[2][i] * a[2][j] + a[3][i] * a[3][j]
            S[j, i] = S[i, j]
    return S


def _newton_step(
    a: _Rows, S: dict[tuple[int, int], Array], alpha: Array, x: list[Array]
) -> tuple[list[Array], Array, BoolArray, Array, Array]:
    """One Newton step for the Rayleigh quotient of ``S = A^T A`` at the unit vector ``x``.

    Solves ``M d = -(g - theta x)`` with ``g = A^T (A x)``, ``theta = |A x|^2`` and
    ``M = S - theta I - x g^T - g x^T + (2 theta + alpha) x x^T``; ``M`` equals the projected
    Hessian ``P (S - theta I) P`` on the complement of ``x`` and ``alpha`` along ``x``, so
    ``d`` is orthogonal to ``x``.

    Returns
    -------
    x_new : list of 4 arrays
        ``(x + d) / |x + d|``.
    step : ndarray
        ``|d|``.
    pd : ndarray of bool
        ``M`` is positive definite (all LDL^T pivots > 0).
    gap : ndarray
        ``1 / trace(M^-1)``, a lower bound of the smallest eigenvalue of ``M`` (about
        ``s3^2 - s4^2`` at the solution); 0 where ``M`` is not positive definite.
    theta : ndarray
        ``|A x|^2`` at the input ``x`` (about ``s4^2`` at the solution).
    """
    r = [a[k][0] * x[0] + a[k][1] * x[1] + a[k][2] * x[2] + a[k][3] * x[3] for k in range(4)]
    g = [a[0][j] * r[0] + a[1][j] * r[1] + a[2][j] * r[2] + a[3][j] * r[3] for j in range(4)]
    theta = r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3]
    # -x g^T - g x^T + beta x x^T = x h^T + h x^T with h = (beta / 2) x - g.
    half_beta = theta + 0.5 * alpha
    h = [half_beta * x[i] - g[i] for i in range(4)]
    M = {}
    for i in range(4):
        for j in range(i, 4):
            entry = S[i, j] + x[i] * h[j] + h[i] * x[j]
            M[i, j] = entry - theta if i == j else entry
    # LDL^T, unrolled.
    L: dict[tuple[int, int], Array] = {}
    d: list[Array] = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for j in range(4):
            dj = M[j, j]
            for k in range(j):
                dj = dj - L[j, k] * L[j, k] * d[k]
            d.append(dj)
            inv_dj = 1.0 / dj
            for i in range(j + 1, 4):
                t = M[j, i]
                for k in range(j):
                    t = t - L[i, k] * L[j, k] * d[k]
                L[i, j] = t * inv_dj
        y: list[Array] = []
        for i in range(4):
            t = theta * x[i] - g[i]
            for k in range(i):
                t = t - L[i, k] * y[k]
            y.append(t)
        z: list[Array] = [y[0]] * 4
        for i in range(3, -1, -1):
            t = y[i] / d[i]
            for k in range(i + 1, 4):
                t = t - L[k, i] * z[k]
            z[i] = t
        # trace(M^-1) = sum_k |row k of L^-1|^2 / d_k.
        W: dict[tuple[int, int], Array] = {}
        trace = 1.0 / d[0]
        for i in range(1, 4):
            row_sq: Array = np.ones_like(theta)
            for j in range(i):
                w = -L[i, j]
                for k in range(j + 1, i):
                    w = w - L[i, k] * W[k, j]
                W[i, j] = w
                row_sq = row_sq + w * w
            trace = trace + row_sq / d[i]
        pd = (d[0] > 0) & (d[1] > 0) & (d[2] > 0) & (d[3] > 0)
        gap = np.where(pd, 1.0 / trace, 0.0)
    step = np.sqrt(z[0] * z[0] + z[1] * z[1] + z[2] * z[2] + z[3] * z[3])
    x_new = _normalise([x[i] + z[i] for i in range(4)])
    return x_new, step, pd, gap, theta


def _accept(step: Array, pd: BoolArray, gap: Array, alpha: Array, theta: Array) -> BoolArray:
    """Certificate of a polished null vector (see the module docstring)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma_sum = np.sqrt(gap + theta) + np.sqrt(theta)
        bound = _EPS * np.sqrt(alpha) * sigma_sum / gap
        return np.asarray(pd & (step <= NEWTON_STEP_TOL) & (bound <= CERTIFY_TOL), dtype=bool)


def _fast_null_vectors(A: Array, start: Array | None = None) -> tuple[Array, BoolArray]:
    """Certified smallest right singular vectors of a batch of 4x4 matrices.

    Parameters
    ----------
    A : ndarray, shape (4, 4, n)
        ``A[:, :, k]`` is the k-th matrix.
    start : ndarray, shape (4, n), optional
        Starting vectors for Newton (e.g. the solution for nearby weights); by default the
        adjugate start of :func:`_start_vector`. The certificate does not depend on the start.

    Returns
    -------
    x : ndarray, shape (4, n)
        Unit vectors (not sign-normalised); meaningful only where ``certified``.
    certified : ndarray of bool, shape (n,)
        The vector is the smallest right singular vector to about 1e-9 (see module docstring).
    """
    a = _as_rows(A)
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        x = _start_vector(a) if start is None else _normalise(list(start))
        S = _gram(a)
        alpha = S[0, 0] + S[1, 1] + S[2, 2] + S[3, 3]
        for _ in range(NEWTON_STEPS):
            x, step, pd, gap, theta = _newton_step(a, S, alpha, x)
        certified = _accept(step, pd, gap, alpha, theta)
        X = np.stack(x)
        todo = np.flatnonzero(~certified)
        for _ in range(EXTRA_NEWTON_STEPS):
            if todo.size == 0:
                break
            sub = [[a[i][j][todo] for j in range(4)] for i in range(4)]
            S_sub = {}
            for i in range(4):
                for j in range(i, 4):
                    S_sub[i, j] = S_sub[j, i] = S[i, j][todo]
            x_sub, step, pd, gap, theta = _newton_step(sub, S_sub, alpha[todo], list(X[:, todo]))
            ok = _accept(step, pd, gap, alpha[todo], theta)
            X[:, todo] = np.stack(x_sub)
            certified[todo[ok]] = True
            todo = todo[~ok]
    return X, certified


def _null_vectors(
    Ps: Array,
    xs: Array,
    weights: Array | None = None,
    observed: BoolArray | None = None,
    start: Array | None = None,
    *,
    svd: bool = False,
) -> Array:
    """Linear-Eigen solutions ``(N, 4)`` of the (weighted) equations, sign fixed to ``w >= 0``.

    ``start`` (N, 4), optional, warm-starts the Newton polish (see :func:`_fast_null_vectors`).
    With ``svd`` every row goes to ``np.linalg.svd``: for a few rows the compiled kernel could
    not certify, where the polish would fail again and its fixed cost (~2 ms a call) dominates.
    """
    n = xs.shape[1]
    out = np.empty((n, 4))
    fallback = [np.arange(n)] if svd else []  # rows for the SVD
    for start_row in () if svd else range(0, n, CHUNK):
        stop = min(start_row + CHUNK, n)
        wts = None if weights is None else weights[:, start_row:stop]
        obs = None if observed is None else observed[:, start_row:stop]
        A = _equations(Ps, xs[:, start_row:stop], wts, obs)
        if A.shape[0] != 4:
            # More than two views: a QR factorisation keeps the right singular vectors.
            R: Array = np.linalg.qr(A.transpose(2, 0, 1), mode="r")  # type: ignore[assignment]
            A = np.ascontiguousarray(R.transpose(1, 2, 0))
        X, certified = _fast_null_vectors(A, None if start is None else start[start_row:stop].T)
        out[start_row:stop] = X.T
        fallback.append(start_row + np.flatnonzero(~certified))
    bad = np.concatenate(fallback) if fallback else np.zeros(0, dtype=np.intp)
    if bad.size:
        wts = None if weights is None else weights[:, bad]
        obs = None if observed is None else observed[:, bad]
        A = _equations(Ps, xs[:, bad], wts, obs).transpose(2, 0, 1)
        with np.errstate(invalid="ignore"):
            finite = np.isfinite(A).all(axis=(1, 2))
        sol = np.full((bad.size, 4), np.nan)
        if finite.any():
            sol[finite] = np.linalg.svd(A[finite])[2][:, 3, :]
        out[bad] = sol
    out[out[:, 3] < 0] *= -1.0
    return out


# --------------------------------------------------------------------------------------------
# Section 5.1: Linear-Eigen and Linear-LS
# --------------------------------------------------------------------------------------------


def linear_eigen(P0: Array, P1: Array, x0: Array, x1: Array) -> Array:
    """Linear-Eigen triangulation (section 5.1): ``argmin |A X|`` subject to ``|X| = 1``.

    Parameters
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Camera matrices of rank 3 (float64).
    x0, x1 : ndarray, shape (N, 2)
        Finite pixels in images 0 and 1 (float64); N may be 0.

    Returns
    -------
    X : ndarray, shape (N, 4)
        Unit homogeneous points with ``X[:, 3] >= 0``: the right singular vector of the smallest
        singular value of ``A`` (eq. 8), as ``cv2.triangulatePoints`` computes it up to scale.
        The result depends on the scale of ``P0`` relative to ``P1`` and is not affine invariant.
    """
    return _null_vectors(np.stack((P0, P1)), np.stack((x0, x1)))


def linear_eigen_views(Ps: Array, xs: Array, observed: BoolArray, *, svd: bool = False) -> Array:
    """Linear-Eigen triangulation (DLT) over the views that observed each point.

    Parameters
    ----------
    Ps : ndarray, shape (V, 3, 4)
        Camera matrices of rank 3.
    xs : ndarray, shape (V, N, 2)
        Pixels; rows where ``observed`` is False are ignored (may be NaN).
    observed : ndarray of bool, shape (V, N)
        Which views saw each point; observed rows must be finite.

    svd : bool, optional
        Solve every point by ``np.linalg.svd`` instead of the certified polish (the same
        vectors to rounding where the polish certifies them; cheaper for a few points).

    Returns
    -------
    X : ndarray, shape (N, 4)
        Unit homogeneous points, ``X[:, 3] >= 0``; NaN rows for points seen in fewer than two
        views.
    """
    X = np.full((xs.shape[1], 4), np.nan)
    rows = np.flatnonzero(observed.sum(axis=0) >= 2)
    if rows.size:
        X[rows] = _null_vectors(Ps, xs[:, rows], observed=observed[:, rows], svd=svd)
    return X


def _ls_solve(A: Array) -> Array:
    """Least-squares ``(X, 1)`` of ``A3 X = -a4`` for a batch, shape (m, 4, n) -> (4, n).

    Normal equations (Cholesky of ``A3^T A3``) followed by one step of iterative refinement with
    the residual computed from ``A``: the refined answer is as accurate as a QR solution. NaN
    where the normal matrix is numerically singular (see :data:`LS_PIVOT_TOL`).
    """
    m = A.shape[0]
    a = [[A[k, j] for j in range(4)] for k in range(m)]
    N: dict[tuple[int, int], Array] = {}
    for i in range(3):
        for j in range(i, 4):
            t = a[0][i] * a[0][j]
            for k in range(1, m):
                t = t + a[k][i] * a[k][j]
            N[i, j] = t
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # Cholesky N3 = L L^T, unrolled.
        l00 = np.sqrt(N[0, 0])
        l10 = N[0, 1] / l00
        l20 = N[0, 2] / l00
        d1 = N[1, 1] - l10 * l10
        l11 = np.sqrt(d1)
        l21 = (N[1, 2] - l20 * l10) / l11
        d2 = N[2, 2] - l20 * l20 - l21 * l21
        l22 = np.sqrt(d2)
        trace = N[0, 0] + N[1, 1] + N[2, 2]
        tol = LS_PIVOT_TOL * trace
        singular = ~((N[0, 0] > tol) & (d1 > tol) & (d2 > tol))

        def solve(b0: Array, b1: Array, b2: Array) -> tuple[Array, Array, Array]:
            y0 = b0 / l00
            y1 = (b1 - l10 * y0) / l11
            y2 = (b2 - l20 * y0 - l21 * y1) / l22
            z2 = y2 / l22
            z1 = (y1 - l21 * z2) / l11
            z0 = (y0 - l10 * z1 - l20 * z2) / l00
            return z0, z1, z2

        X = list(solve(-N[0, 3], -N[1, 3], -N[2, 3]))
        # One step of refinement: r = A3 X + a4, X -= (A3^T A3)^-1 A3^T r.
        r = [a[k][0] * X[0] + a[k][1] * X[1] + a[k][2] * X[2] + a[k][3] for k in range(m)]
        g = []
        for j in range(3):
            t = a[0][j] * r[0]
            for k in range(1, m):
                t = t + a[k][j] * r[k]
            g.append(t)
        dX = solve(g[0], g[1], g[2])
        out = np.stack([X[0] - dX[0], X[1] - dX[1], X[2] - dX[2], np.ones_like(X[0])])
    out[:, singular] = np.nan
    return out


def linear_ls(P0: Array, P1: Array, x0: Array, x1: Array) -> Array:
    """Linear-LS triangulation (section 5.1): least squares with ``X = (x, y, z, 1)``.

    Parameters
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Camera matrices of rank 3 (float64).
    x0, x1 : ndarray, shape (N, 2)
        Finite pixels in images 0 and 1 (float64); N may be 0.

    Returns
    -------
    X : ndarray, shape (N, 4)
        Homogeneous points with last coordinate 1; NaN rows where the 4x3 system is
        numerically rank deficient (a point at or extremely close to infinity). Affine
        invariant: cameras ``P H^-1`` with ``H`` affine give ``H X``.
    """
    return _ls_rows(np.stack((P0, P1)), np.stack((x0, x1)))


def _ls_rows(Ps: Array, xs: Array, weights: Array | None = None) -> Array:
    n = xs.shape[1]
    out = np.empty((n, 4))
    for start in range(0, n, CHUNK):
        stop = min(start + CHUNK, n)
        wts = None if weights is None else weights[:, start:stop]
        out[start:stop] = _ls_solve(_equations(Ps, xs[:, start:stop], wts)).T
    return out


# --------------------------------------------------------------------------------------------
# Section 5.2: Iterative-Eigen and Iterative-LS
# --------------------------------------------------------------------------------------------


def _weight_ratio(Ps: Array, X: Array) -> Array:
    """``|w1 / w0|`` with ``w_k = p3_k . X`` for rows of X (N, 4); NaN where undefined."""
    w0 = X @ Ps[0, 2]
    w1 = X @ Ps[1, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.abs(w1 / w0)
    return np.where(np.isfinite(ratio) & (ratio > 0), ratio, np.nan)


def _iterate(
    Ps: Array, xs: Array, eigen: bool, max_iter: int, rtol: float
) -> tuple[Array, BoolArray]:
    """Section 5.2 reweighting around Linear-Eigen (``eigen``) or Linear-LS; (X, converged)."""
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 0:
        raise ValueError(f"max_iter must be a non-negative integer, got {max_iter!r}")
    n = xs.shape[1]
    X = _null_vectors(Ps, xs) if eigen else _ls_rows(Ps, xs)
    used = np.ones(n)  # iteration 0 weighs both views by 1
    converged = np.zeros(n, dtype=bool)
    active = np.arange(n)
    for iteration in range(max_iter + 1):
        ratio = _weight_ratio(Ps, X[active])
        with np.errstate(invalid="ignore"):
            done = np.abs(ratio - used[active]) <= rtol * ratio
        converged[active[done]] = True
        keep = ~done & np.isfinite(ratio)  # an undefined weight stops the row, unconverged
        active, ratio = active[keep], ratio[keep]
        if active.size == 0 or iteration == max_iter:
            break
        # Weights 1/w0 and 1/w1, scaled so that the larger one is 1 (only the ratio matters).
        weights = np.stack((np.minimum(1.0, ratio), np.minimum(1.0, 1.0 / ratio)))
        sub = xs[:, active]
        if eigen:
            X[active] = _null_vectors(Ps, sub, weights, start=X[active])
        else:
            X[active] = _ls_rows(Ps, sub, weights)
        used[active] = ratio
    return X, converged


def iterative_eigen(
    P0: Array,
    P1: Array,
    x0: Array,
    x1: Array,
    *,
    max_iter: int = 10,
    rtol: float = ITERATIVE_RTOL,
) -> tuple[Array, BoolArray]:
    """Iterative-Eigen triangulation (section 5.2): Linear-Eigen with adaptive weights.

    Iteration 0 is :func:`linear_eigen` (weights 1). Each further iteration weighs the equations
    of view ``k`` by ``1 / w_k`` with ``w_k = p3_k . X`` at the previous solution and solves
    again. Both Linear methods are unchanged by a common factor on all equations, so the
    iteration depends on the weights only through ``rho = |w1 / w0|``; a row has converged when
    ``rho`` computed from its current solution differs from the ``rho`` that produced it by at
    most ``rtol * rho`` (by default ``ITERATIVE_RTOL``, 1e-10: the solution is then a fixed point
    to far below pixel rounding, yet well above the ~1e-15 relative rounding of ``rho`` itself).

    Parameters
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Camera matrices of rank 3 (float64).
    x0, x1 : ndarray, shape (N, 2)
        Finite pixels in images 0 and 1 (float64); N may be 0.
    max_iter : int, optional
        Re-weighted solves after iteration 0 (the paper uses 10).
    rtol : float, optional
        Largest relative change of ``rho`` that counts as converged (> 0).

    Returns
    -------
    X : ndarray, shape (N, 4)
        Unit homogeneous points (``X[:, 3] >= 0``), the last iterate where not converged.
    converged : ndarray of bool, shape (N,)
        False where the weights did not settle within ``max_iter`` iterations or a weight
        became zero or undefined (a point on a camera's principal plane or at infinity).
    """
    return _iterate(np.stack((P0, P1)), np.stack((x0, x1)), True, max_iter, rtol)


def iterative_ls(
    P0: Array,
    P1: Array,
    x0: Array,
    x1: Array,
    *,
    max_iter: int = 10,
    rtol: float = ITERATIVE_RTOL,
) -> tuple[Array, BoolArray]:
    """Iterative-LS triangulation (section 5.2): Linear-LS with adaptive weights.

    As :func:`iterative_eigen`, with :func:`linear_ls` as the solver. Affine invariant.

    Parameters
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Camera matrices of rank 3 (float64).
    x0, x1 : ndarray, shape (N, 2)
        Finite pixels in images 0 and 1 (float64); N may be 0.
    max_iter : int, optional
        Re-weighted solves after iteration 0 (the paper uses 10).
    rtol : float, optional
        As for :func:`iterative_eigen`.

    Returns
    -------
    X : ndarray, shape (N, 4)
        Homogeneous points with last coordinate 1 (NaN rows where the system is singular),
        the last iterate where not converged.
    converged : ndarray of bool, shape (N,)
        As for :func:`iterative_eigen`.
    """
    return _iterate(np.stack((P0, P1)), np.stack((x0, x1)), False, max_iter, rtol)


# --------------------------------------------------------------------------------------------
# Section 5.3: Midpoint
# --------------------------------------------------------------------------------------------


def _finite_camera(P: Array, name: str) -> tuple[Array, Array]:
    """Decompose ``P = (M | -M c)``; returns ``(M^-1, c)`` or raises ValueError."""
    M = P[:, :3]
    singular = np.linalg.svd(M, compute_uv=False)
    if not singular[0] > 0 or singular[2] <= MIDPOINT_RANK_TOL * singular[0]:
        raise ValueError(
            f"midpoint needs cameras (M | -Mc) with M invertible; {name}[:, :3] has singular "
            f"values {np.array2string(singular, precision=3)}"
        )
    M_inv = np.asarray(np.linalg.inv(M), dtype=np.float64)
    centre: Array = -M_inv @ P[:, 3]
    return M_inv, centre


def midpoint(P0: Array, P1: Array, x0: Array, x1: Array) -> Array:
    """Midpoint triangulation (section 5.3): midpoint of the common perpendicular of the rays.

    With ``P = (M | -M c)`` the ray of pixel ``u`` is ``c + alpha M^-1 (u, v, 1)``. The two ray
    parameters minimise the distance between the rays (the least-squares solution of
    ``alpha d0 - alpha' d1 = c1 - c0``, here in closed form with cross products) and the
    point is the midpoint of the two closest points.

    Parameters
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Finite camera matrices ``(M | -M c)``, M invertible (float64).
    x0, x1 : ndarray, shape (N, 2)
        Finite pixels in images 0 and 1 (float64); N may be 0.

    Returns
    -------
    X : ndarray, shape (N, 4)
        Homogeneous points with last coordinate 1; NaN rows where the rays are parallel (sine
        of their angle below :data:`MIDPOINT_SIN_TOL`). Neither affine nor projective invariant.

    Raises
    ------
    ValueError
        If ``P0[:, :3]`` or ``P1[:, :3]`` is singular (a camera centre at infinity).
    """
    M0_inv, c0 = _finite_camera(P0, "P0")
    M1_inv, c1 = _finite_camera(P1, "P1")
    n = x0.shape[0]
    d0 = x0 @ M0_inv[:, :2].T + M0_inv[:, 2]
    d1 = x1 @ M1_inv[:, :2].T + M1_inv[:, 2]
    b = c1 - c0
    cross = np.cross(d0, d1)
    cross_sq = np.einsum("ni,ni->n", cross, cross)
    with np.errstate(divide="ignore", invalid="ignore"):
        # alpha  = ((b x d1) . (d0 x d1)) / |d0 x d1|^2, alpha' = ((b x d0) . (d0 x d1)) / ...
        alpha0 = np.einsum("ni,ni->n", np.cross(b, d1), cross) / cross_sq
        alpha1 = np.einsum("ni,ni->n", np.cross(b, d0), cross) / cross_sq
        sin_sq = cross_sq / (np.einsum("ni,ni->n", d0, d0) * np.einsum("ni,ni->n", d1, d1))
    X = np.empty((n, 4))
    X[:, :3] = 0.5 * (c0 + alpha0[:, None] * d0 + c1 + alpha1[:, None] * d1)
    X[:, 3] = 1.0
    X[~(sin_sq > MIDPOINT_SIN_TOL**2)] = np.nan
    return X
