"""When a triangulated point is valid: the degenerate-geometry tests shared by every method.

Every result, of every method of ``triangulate`` and ``triangulate_views``, is built by
``_result.build_result`` (or, for two views with the compiled kernel, by its ``finish``, which
runs the same tests in the same IEEE operations), and both apply the tests of this module to
each row. A row is valid only if its point is *determined*:

* **Off the principal planes.** In every observing camera ``P``, the depth ``d = p3 . X`` of
  the unit point ``X`` (``p3`` the third row of ``P``) satisfies
  ``d^2 > (DEPTH_TOL |p3 T^-1| |T X|)^2 + (DEPTH_ROUNDING |p3|)^2`` with ``T`` the rig's
  conditioning (below): the point does not project to infinity, so its reprojection error is
  finite (the reprojection is at most 1/DEPTH_TOL times ``|P T^-1| / |p3 T^-1|`` pixels from the
  origin; see :data:`DEPTH_ROW_RATIO` for cameras whose third row is all but zero), and the
  depth is well above its rounding in the coordinates given. A camera centre lies on its
  principal plane.
* **Off the baseline.** Some pair of observing cameras with distinct centres sees the point off
  their baseline: ``X`` is not on the line through the two centres ``Ci``, ``Cj`` to within
  ``RAY_TOL * kappa`` (see below). On that line (the camera centres included) the two rays
  coincide or meet at a centre, and the depth is not fixed by the pair. Two centres are distinct
  when the pair has a fundamental matrix (``_fundamental.shares_centre``), the test
  ``triangulate`` applies to its two cameras.
* **Off the observing centres** (three or more views): ``X`` is not at the centre of any camera
  that observed it (to within ``RAY_TOL * kappa``), where that camera's reprojection is
  undefined. With two views this is implied by the baseline test.

The distances are measured homogeneously, as sines of angles between unit 4-vectors, after a
*conditioning* similarity ``T`` of the cameras' centres (centroid to the origin, RMS distance
from it to 1; the finite centres only, the frame as given when none is finite): for a point
``X`` and a line spanned by ``T Ci`` and ``T Cj``, the sine of the angle between ``T X`` and
that plane of R^4. At the rig's scale this is the distance of the point from the baseline
relative to its distance from the rig (for far points, the angle between the baseline and the
direction of the point), so it does not depend on the units or on where the origin is, and
under a projective change of frame ``H`` (cameras ``P H^-1``, points ``H X``) it changes only
through the conditioning of the frame. The tolerance is ``RAY_TOL * kappa`` with
``kappa = 1 + |m| / d`` for the centroid ``m`` and scale ``d`` of the centres: rounding in the
coordinates given, relative to an origin ``|m|`` away, appears at the rig's scale multiplied by
about ``kappa``, and so does the scatter of a computed point that the data put on the
baseline. Near the baseline the reprojection error of a point at distance ``s`` (in this
measure) is off by about ``1e-13 kappa / s`` of itself (of a pixel, for errors below one), so at
``s = RAY_TOL kappa`` by about 1e-3; rows in exactly degenerate configurations come out at ``s``
below ``1e-13 kappa``, ordinary rows of the scenes measured above ``1e-5 kappa``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ._fundamental import distinct_pairs

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: |p3 . X| / (|p3 T^-1| |T X|) at or below which a point lies on a camera's principal plane, in
#: the rig's conditioned frame ``T``.
DEPTH_TOL = 1e-13
#: The depth must also exceed this times |p3| |X| (unit X): four times the largest rounding of
#: the 4-term dot product in any summation order, so that no evaluation of it is zero.
DEPTH_ROUNDING = 4e-15
#: ``|p3 T^-1|`` is taken as at least DEPTH_ROW_RATIO * ``|P T^-1|``, for cameras whose third
#: row is vanishingly small against the others: a reprojection then stays below 1e113 pixels.
DEPTH_ROW_RATIO = 1e-100
#: Any two evaluations of a 4-term dot product of a unit point with a row of norm r differ by
#: less than SCREEN_DOT * r (2 gamma_4 = 8.9e-16, rounded up).
SCREEN_DOT = 1e-15
#: Relative margin of the screening's sufficient conditions over the exact thresholds.
SCREEN_MARGIN = 1.05
#: Homogeneous distance (a sine, at the rig's scale) from a baseline or an observing centre at or
#: below which, times the rig's ``kappa``, the depth of a point is not determined.
RAY_TOL = 1e-10
#: |C4| / |C| at or below which a camera centre counts as at infinity (as points do).
CENTRE_INFINITY_TOL = 1e-12


@dataclass(frozen=True)
class RigGeometry:
    """The per-rig constants of the row tests, for V cameras.

    Attributes
    ----------
    depth_floor2 : ndarray, shape (V,)
        ``(DEPTH_TOL * max(|p3_v T^-1|, DEPTH_ROW_RATIO |P_v T^-1|))^2`` with ``T`` the rig's
        conditioning (``p3_v`` the third row of camera v, norms Euclidean and Frobenius).
    depth_round2 : ndarray, shape (V,)
        ``(DEPTH_ROUNDING * |p3_v|)^2``.
    depth_screen : ndarray, shape (V,)
        A bound on ``d^2`` above which the plane test surely passes (see :func:`determined`).
    frame : ndarray, shape (4, 4)
        Orthonormal rows times the rig's ``T``: the squares of ``frame @ X`` sum to ``|T X|^2``
        (the line matrix of the pair for two cameras, the first centre matrix for more).
    frame_off : int
        How many rows of ``frame`` are the "off" components of its test (2 or 3).
    pairs : ndarray of intp, shape (K, 2)
        The pairs ``(i, j)``, ``i < j``, of cameras with distinct centres.
    lines : ndarray, shape (K, 4, 4)
        For each pair, ``Q^T T`` with ``T`` the pair's conditioning similarity and ``Q`` an
        orthonormal basis of R^4 whose last two columns span ``T Ci`` and ``T Cj``: for a point
        ``X``, rows 0-1 of ``lines @ X`` are the components of ``T X`` off the baseline, rows
        2-3 those along it.
    line_tol2 : ndarray, shape (K,)
        ``(RAY_TOL * kappa)^2`` of each pair.
    centres : ndarray, shape (V, 4, 4)
        For each camera, as ``lines`` with the rig's conditioning and one vector, ``T C_v``, in
        the last row (rows 0-2 off it).
    centre_tol2 : float
        ``(RAY_TOL * kappa)^2`` of the rig.
    """

    depth_floor2: Array
    depth_round2: Array
    depth_screen: Array
    frame: Array
    frame_off: int
    pairs: NDArray[np.intp]
    lines: Array
    line_tol2: Array
    centres: Array
    centre_tol2: float


def conditioning(centres: Array) -> tuple[Array, float]:
    """Return the conditioning similarity ``T`` (4, 4), unit Frobenius norm, and ``kappa``.

    ``centres`` (M, 4) are unit homogeneous camera centres. Of the finite ones (``|C4|`` above
    :data:`CENTRE_INFINITY_TOL`), ``T`` moves the centroid ``m`` to the origin and scales by
    ``1 / d``, ``d`` the RMS distance of the centres from ``m`` (1 if they coincide or only one
    is finite); ``kappa = 1 + |m| / d``. Without finite centres ``T`` is the identity (scaled)
    and ``kappa = 1``.
    """
    T = np.eye(4)
    kappa = 1.0
    finite = np.abs(centres[:, 3]) > CENTRE_INFINITY_TOL
    if finite.any():
        c = centres[finite, :3] / centres[finite, 3:]
        m = c.mean(axis=0)
        d = float(np.sqrt(np.mean(np.sum((c - m) ** 2, axis=1))))
        if not (d > 0 and np.isfinite(d)):
            d = 1.0
        T[:3, :3] /= d
        T[:3, 3] = -m / d
        kappa = 1.0 + float(np.linalg.norm(m)) / d
    T /= np.linalg.norm(T)
    return T, kappa


def _frame(T: Array, vectors: Array) -> Array:
    """Return ``Q^T T``, ``Q`` orthonormal, its last columns spanning ``T v`` (v in ``vectors``)."""
    k = vectors.shape[0]
    Q, _ = np.linalg.qr((vectors @ T.T).T, mode="complete")
    basis = np.concatenate((Q[:, k:], Q[:, :k]), axis=1)
    out: Array = basis.T @ T
    return out


def _pair_lines(
    centres: Array, first: NDArray[np.intp], second: NDArray[np.intp]
) -> tuple[Array, Array]:
    """Return each pair's line matrix (K, 4, 4) and ``(RAY_TOL * kappa)^2`` (K,).

    :func:`_frame` of :func:`conditioning` of the pair's two centres, pair by pair the same
    numbers; the pairs of two finite centres in one batch (a rig of 255 cameras has 32,385).
    """
    K = first.size
    lines, tol2 = np.empty((K, 4, 4)), np.empty(K)
    finite = np.abs(centres[:, 3]) > CENTRE_INFINITY_TOL
    c = np.zeros((centres.shape[0], 3))
    c[finite] = centres[finite, :3] / centres[finite, 3:]
    both = finite[first] & finite[second]
    a, b = first[both], second[both]
    if a.size:
        # conditioning() of two finite centres, step by step.
        m = (c[a] + c[b]) / 2.0
        d = np.sqrt((((c[a] - m) ** 2).sum(axis=1) + ((c[b] - m) ** 2).sum(axis=1)) / 2.0)
        d = np.where((d > 0) & np.isfinite(d), d, 1.0)
        T = np.zeros((a.size, 4, 4))
        T[:, [0, 1, 2], [0, 1, 2]] = (1.0 / d)[:, None]
        T[:, :3, 3] = -m / d[:, None]
        T[:, 3, 3] = 1.0
        # Norms one at a time, of fresh copies: np.linalg.norm sums in BLAS's order, which can
        # depend on where in memory the vector starts.
        kappa = [
            1.0 + float(np.linalg.norm(mk.copy())) / float(dk) for mk, dk in zip(m, d, strict=True)
        ]
        T /= np.array([np.linalg.norm(t.copy()) for t in T]).reshape(-1, 1, 1)
        # _frame() of the pair.
        spans = np.stack((centres[a], centres[b]), axis=1) @ T.transpose(0, 2, 1)
        Q, _ = np.linalg.qr(spans.transpose(0, 2, 1), mode="complete")
        basis = np.concatenate((Q[:, :, 2:], Q[:, :, :2]), axis=2)
        lines[both] = basis.transpose(0, 2, 1) @ T
        tol2[both] = [(RAY_TOL * k) ** 2 for k in kappa]  # Python's power, as conditioning's users
    for k in np.flatnonzero(~both):  # a centre at infinity: as conditioning() takes it
        pair = centres[[first[k], second[k]]]
        Tk, kappa_k = conditioning(pair)
        lines[k] = _frame(Tk, pair)
        tol2[k] = (RAY_TOL * kappa_k) ** 2
    return lines, tol2


def rig_geometry(cameras: Array, centres: Array) -> RigGeometry:
    """Build the :class:`RigGeometry` of cameras (V, 3, 4) with unit centres (V, 4)."""
    V = cameras.shape[0]
    first, second = np.triu_indices(V, 1)
    distinct = ~distinct_pairs(cameras)[1]
    first, second = first[distinct], second[distinct]
    lines, line_tol2 = _pair_lines(centres, first, second)
    pairs = np.stack((first, second), axis=1)
    T, kappa = conditioning(centres)
    rows = np.array([_frame(T, centres[v : v + 1]) for v in range(V)])
    conditioned = cameras @ np.linalg.inv(T)
    row3 = np.linalg.norm(conditioned[:, 2, :], axis=1)
    floor = DEPTH_TOL * np.maximum(row3, DEPTH_ROW_RATIO * np.linalg.norm(conditioned, axis=(1, 2)))
    p3 = np.linalg.norm(cameras[:, 2, :], axis=1)
    depth_round2 = (DEPTH_ROUNDING * p3) ** 2
    # |T X|^2 <= |T|^2 = 1 (unit Frobenius norm) for a unit X, up to rounding.
    margin = np.sqrt(floor**2 * (1.0 + 1e-12) + depth_round2) + SCREEN_DOT * p3
    two = V == 2 and len(pairs) == 1
    geometry = RigGeometry(
        depth_floor2=floor**2,
        depth_round2=depth_round2,
        depth_screen=SCREEN_MARGIN * margin**2,
        frame=lines[0] if two else rows[0],
        frame_off=2 if two else 3,
        pairs=pairs.astype(np.intp),
        lines=lines,
        line_tol2=line_tol2,
        centres=rows,
        centre_tol2=(RAY_TOL * kappa) ** 2,
    )
    for array in (
        geometry.depth_floor2,
        geometry.depth_round2,
        geometry.depth_screen,
        geometry.pairs,
        geometry.lines,
        geometry.line_tol2,
        geometry.centres,
    ):
        array.flags.writeable = False
    return geometry


def kernel_facts(geometry: RigGeometry) -> Array:
    """Return the two-view tests' constants as the compiled ``finish`` reads them, shape (21,).

    The two squared depth floors and rounding floors, the pair's line matrix (row-major) and its
    squared tolerance; for two cameras that share their centre (no pair) a zero matrix, which no
    row passes.
    """
    if geometry.pairs.shape[0]:
        line, tol2 = geometry.lines[0].ravel(), geometry.line_tol2[:1]
    else:
        line, tol2 = np.zeros(16), np.zeros(1)
    return np.concatenate((geometry.depth_floor2[:2], geometry.depth_round2[:2], line, tol2))


def view_kernel_facts(geometry: RigGeometry, det_sign: Array, row3_norm: Array) -> Array:
    """Return the N-view derived fields' constants as the compiled ``views_finish`` reads them.

    A head (V, the number K of pairs, ``frame_off``, whether the centre tests apply, their
    squared tolerance), then ``det_sign``, ``row3_norm``, the squared depth and rounding floors
    (V each), ``frame`` (16), per pair ``i, j``, its squared tolerance and line matrix (19 each)
    and, for V > 2, the centre matrices (16 each); see ``kernel/kernel.h``.
    """
    V, K = det_sign.shape[0], geometry.pairs.shape[0]
    head = [float(V), float(K), float(geometry.frame_off), float(V > 2), geometry.centre_tol2]
    lines = geometry.lines.reshape(K, 16)
    pairs = np.concatenate(
        (geometry.pairs.astype(np.float64), geometry.line_tol2[:, None], lines), 1
    )
    blocks = [np.array(head), det_sign, row3_norm, geometry.depth_floor2, geometry.depth_round2]
    blocks += [geometry.frame.ravel(), pairs.ravel()]
    if V > 2:
        blocks.append(geometry.centres.ravel())
    out: Array = np.concatenate(blocks)
    out.flags.writeable = False
    return out


def _components(W: Array, off: int, h: list[Array]) -> tuple[Array, Array]:
    """``gg``, ``hh``: squared norms of rows ``:off`` and ``off:`` of ``W h``, in a fixed order.

    Each entry is summed in index order and the squares in row order: the operations of the
    compiled kernel's ``valid_row`` (for ``off = 2``).
    """
    comps = [W[r, 0] * h[0] + W[r, 1] * h[1] + W[r, 2] * h[2] + W[r, 3] * h[3] for r in range(4)]
    gg = comps[0] * comps[0]
    for r in range(1, off):
        gg = gg + comps[r] * comps[r]
    hh = comps[off] * comps[off]
    for r in range(off + 1, 4):
        hh = hh + comps[r] * comps[r]
    return gg, hh


def _exact(
    geometry: RigGeometry, cameras: Array, h: list[Array]
) -> tuple[list[BoolArray], list[BoolArray], list[BoolArray]]:
    """Run the tests by their definition on the rows ``h`` (4 columns): planes, centres, lines.

    A line or centre test passes where ``gg > tol2 (gg + hh)`` (a sine above ``sqrt(tol2)``); a
    plane test where ``d^2 > floor2 |T X|^2 + round2``, ``|T X|^2`` the ``gg + hh`` of
    ``geometry.frame``.
    """
    V = cameras.shape[0]
    with np.errstate(invalid="ignore", over="ignore"):
        gg, hh = _components(geometry.frame, geometry.frame_off, h)
        tt = gg + hh
        planes = []
        for v in range(V):
            p = cameras[v, 2]
            d = p[0] * h[0] + p[1] * h[1] + p[2] * h[2] + p[3] * h[3]
            planes.append(d * d > geometry.depth_floor2[v] * tt + geometry.depth_round2[v])
        lines = []
        for k in range(geometry.pairs.shape[0]):
            gg, hh = _components(geometry.lines[k], 2, h)
            lines.append(gg > geometry.line_tol2[k] * (gg + hh))
        centres = []
        for v in range(V if V > 2 else 0):
            gg, hh = _components(geometry.centres[v], 3, h)
            centres.append(gg > geometry.centre_tol2 * (gg + hh))
    return planes, centres, lines


def _combine(
    geometry: RigGeometry,
    seen: BoolArray | None,
    planes: list[BoolArray],
    centres: list[BoolArray],
    lines: list[BoolArray],
) -> BoolArray:
    """Every observing view's plane (and centre) test and some observing pair's line test.

    ``seen`` None: every view observed every row.
    """
    if seen is None:
        ok = planes[0].copy()
        for clear in planes[1:] + centres:
            ok &= clear
        if not lines:
            ok[:] = False
        else:
            baseline = lines[0]
            for clear in lines[1:]:
                baseline = baseline | clear
            ok &= baseline
        return ok
    ok = planes[0] | ~seen[0]
    for v in range(1, len(planes)):
        ok &= planes[v] | ~seen[v]
    for v, clear in enumerate(centres):
        ok &= clear | ~seen[v]
    baseline = np.zeros_like(ok)
    for (i, j), clear in zip(geometry.pairs, lines, strict=True):
        baseline |= clear & seen[i] & seen[j]
    out: BoolArray = ok & baseline
    return out


def screen_matrix(cameras: Array, geometry: RigGeometry) -> Array:
    """Stack the rows every test's components come from: shape (V + 4 K [+ 4 V], 4).

    The cameras' third rows (depths), the pairs' line matrices and, for V > 2, the centre
    matrices; ``screen_matrix @ X`` gives every component of every test at once.
    """
    blocks = [cameras[:, 2, :], geometry.lines.reshape(-1, 4)]
    if cameras.shape[0] > 2:
        blocks.append(geometry.centres.reshape(-1, 4))
    out: Array = np.ascontiguousarray(np.concatenate(blocks))
    out.flags.writeable = False
    return out


#: Rows per block of the screening (its temporaries stay in cache and off the mmap path).
SCREEN_BLOCK = 16384


def _screened(
    geometry: RigGeometry, screen: Array, unit: Array, seen: BoolArray | None, V: int
) -> BoolArray:
    """Screen the rows of ``unit`` for :func:`determined`: True only where they surely pass."""
    K = geometry.pairs.shape[0]
    with np.errstate(invalid="ignore", over="ignore"):
        Y = screen @ unit.T
        planes = []
        for v in range(V):
            d = Y[v] * Y[v]
            planes.append(d > geometry.depth_screen[v])
        lines = []
        for k in range(K):
            g0, g1 = Y[V + 4 * k], Y[V + 4 * k + 1]
            gg = g0 * g0
            gg += g1 * g1
            lines.append(gg > SCREEN_MARGIN * geometry.line_tol2[k])
        centres = []
        for v in range(V if V > 2 else 0):
            g = Y[V + 4 * K + 4 * v : V + 4 * K + 4 * v + 3]
            gg = g[0] * g[0]
            gg += g[1] * g[1]
            gg += g[2] * g[2]
            centres.append(gg > SCREEN_MARGIN * geometry.centre_tol2)
    return _combine(geometry, seen, planes, centres, lines)


def determined(
    geometry: RigGeometry,
    cameras: Array,
    screen: Array,
    unit: Array,
    seen: BoolArray | None,
    candidates: BoolArray,
) -> BoolArray:
    """Tell which ``candidates`` have a unit point ``unit`` (N, 4) that passes the tests, (N,).

    ``seen`` (V, N) tells which cameras observed each point (None: every camera observed every
    candidate); ``screen`` is :func:`screen_matrix`. The tests are defined by the operations of
    :func:`_exact` (those of the compiled kernel). They are screened first with a matrix
    product, by sufficient conditions: ``|T X| <= 1`` for a unit point (``T`` has unit norm), so
    a sine test passes where ``gg > SCREEN_MARGIN tol2``, a plane test where ``d^2`` exceeds
    ``depth_screen``; the screened components differ from the exact ones by less than
    :data:`SCREEN_DOT` times the norm of their row, which those margins cover. Only the
    candidates the screen does not pass are computed exactly, so every row gets the exact
    answer, the one the compiled kernel computes.
    """
    V = cameras.shape[0]
    n = unit.shape[0]
    every = seen is None or bool(seen.all())
    ok = np.empty(n, dtype=bool)
    for lo in range(0, n, SCREEN_BLOCK):
        hi = min(n, lo + SCREEN_BLOCK)
        block = None if seen is None or every else seen[:, lo:hi]
        ok[lo:hi] = _screened(geometry, screen, unit[lo:hi], block, V)
    ok &= candidates
    rows = np.flatnonzero(candidates & ~ok)
    if rows.size:
        planes, centres, lines = _exact(geometry, cameras, list(np.ascontiguousarray(unit[rows].T)))
        sub = None if seen is None or every else seen[:, rows]
        ok[rows] = _combine(geometry, sub, planes, centres, lines)
    return ok
