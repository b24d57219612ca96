"""Tests of what the N-view methods compute for all pairs of views at once.

A rig's pair tables (each pair's F, whether it shares a centre, its prepared F and its line
matrix for the validity tests) come from batches over the pairs: here they are checked against
the two-view functions called pair by pair, in rigs with shared and infinite centres. The
two-view Polynomial points that start Levenberg-Marquardt (each row's widest pair, and the
pairs of the multi-start) are solved for all pairs at once, the rows the compiled fast path
leaves going to the numpy root set in one batch: they are checked against ``triangulate``
called pair by pair, and the multi-start against the same starts taken one at a time.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray
from test_multiview import multi_view_scene

from tri_node.triangulation import (
    _accel,
    _core,
    _fundamental,
    _multiview,
    _polynomial,
    _validity,
    triangulate,
)
from tri_node.triangulation.records import use_kernel

Array = NDArray[np.float64]


def _awkward_rigs() -> list[Array]:
    """Rigs of 2 to 14 cameras in frames of any scale, some with shared or infinite centres."""
    rng = np.random.default_rng(11)
    rigs = []
    for k in range(24):
        V = int(rng.integers(2, 15))
        Ps = multi_view_scene(rng, views=V, n=1)[0] * np.exp(rng.uniform(-8.0, 8.0, (V, 1, 1)))
        if k % 3 == 0:
            Ps[1] = -2.5 * Ps[0]  # one centre
        if k % 4 == 0:
            Ps[-1, :, :3] = Ps[-1, :, :3] @ np.diag([1.0, 1.0, 1e-30])  # a far centre
            Ps[-1, :, 3] = rng.standard_normal(3)
            Ps[-1, :, 2] = 0.0  # its centre at infinity: (0, 0, 1, 0)
        rigs.append(Ps)
    return rigs


def test_the_rigs_pair_tables_are_the_two_view_functions_pair_by_pair() -> None:
    shared_seen = infinite_seen = 0
    for Ps in _awkward_rigs():
        V = Ps.shape[0]
        F, shared = _fundamental.distinct_pairs(Ps)
        centres = np.array([_fundamental.camera_centre(P) for P in Ps])
        first, second = np.triu_indices(V, 1)
        lines, tol2 = _validity._pair_lines(centres, first, second)
        prepared = _polynomial.prepare_fundamentals(F[~shared])
        kept = 0
        for k, (i, j) in enumerate(zip(first, second, strict=True)):
            F_ij = _fundamental.fundamental_raw(Ps[i], Ps[j])
            np.testing.assert_array_equal(F[k], F_ij)
            assert shared[k] == _fundamental.shares_centre(Ps[i], Ps[j], F_ij)
            pair = centres[[i, j]]
            T, kappa = _validity.conditioning(pair)
            np.testing.assert_array_equal(lines[k], _validity._frame(T, pair))
            assert tol2[k] == (_validity.RAY_TOL * kappa) ** 2
            if not shared[k]:
                np.testing.assert_array_equal(prepared[kept], _polynomial.prepare_fundamental(F_ij))
                kept += 1
        shared_seen += int(shared.sum())
        infinite_seen += int((np.abs(centres[:, 3]) <= _validity.CENTRE_INFINITY_TOL).sum())
    assert shared_seen >= 8 and infinite_seen >= 6


def test_prepare_fundamentals_raises_as_prepare_fundamental() -> None:
    F = np.stack([np.diag([1.0, 0.5, 0.0]), np.eye(3)])  # the second has rank 3
    with pytest.raises(ValueError, match="F must have rank 2") as batch:
        _polynomial.prepare_fundamentals(F)
    with pytest.raises(ValueError, match="F must have rank 2") as single:
        _polynomial.prepare_fundamental(F[1])
    assert str(batch.value) == str(single.value)


def _rows_and_pairs(rng: np.random.Generator, views: int, n: int) -> tuple[Array, Array, Array]:
    """Draw a rig with noisy and outlying rows, each row given a random pair of its views."""
    Ps, xs, _ = multi_view_scene(rng, views=views, n=n, sigma=2.0)
    wrong = rng.random((views, n)) < 0.2
    xs[wrong] += rng.normal(0.0, 60.0, (int(wrong.sum()), 2))
    pairs = np.sort(np.stack([rng.choice(views, 2, replace=False) for _ in range(n)]), axis=1)
    return Ps, xs, pairs


def _pair_by_pair(Ps: Array, xs: Array, pairs: Array) -> Array:
    """``triangulate(...).points_h`` of each row on its own pair, one call per pair."""
    X = np.full((xs.shape[1], 4), np.nan)
    for i, j in {(int(a), int(b)) for a, b in pairs}:
        rows = np.flatnonzero((pairs[:, 0] == i) & (pairs[:, 1] == j))
        X[rows] = triangulate(Ps[i], Ps[j], xs[i, rows], xs[j, rows]).points_h
    return X


@pytest.mark.parametrize("kernel", [True, False], ids=["kernel", "numpy"])
def test_pairwise_polynomial_is_triangulate_on_each_pair(kernel: bool) -> None:
    if kernel and not _accel.built():
        pytest.skip("compiled kernel not built")
    Ps, xs, pairs = _rows_and_pairs(np.random.default_rng(7), 6, 3000)
    with use_kernel(kernel):
        batch = _multiview._pairwise_polynomial(Ps, xs, pairs)
        one_by_one = _pair_by_pair(Ps, xs, pairs)
    np.testing.assert_array_equal(batch, one_by_one)  # bit for bit, NaN where no point
    assert np.isfinite(batch).all(axis=1).mean() > 0.99


def test_the_root_set_batch_across_pairs_is_each_pairs_own() -> None:
    # polynomial_rows on rows of many pairs (F, epipoles and cameras a row) gives the numbers
    # of the numpy two-view code run pair by pair, rows in both images' branches included.
    Ps, xs, pairs = _rows_and_pairs(np.random.default_rng(8), 5, 2000)
    _, F, _ = _multiview._rig(Ps.tobytes(), 5)
    first, second = pairs[:, 0], pairs[:, 1]
    k = first * 5 - first * (first + 1) // 2 + (second - first - 1)
    E = np.zeros((pairs.shape[0], 2, 3))
    expected = np.empty((pairs.shape[0], 4))
    for pair in np.unique(k):
        rows = np.flatnonzero(k == pair)
        i, j = int(first[rows[0]]), int(second[rows[0]])
        x0, x1 = xs[i, rows], xs[j, rows]
        epi = _polynomial.conditioned_epipoles(F[pair], x0[:, 0], x0[:, 1], x1[:, 0], x1[:, 1])
        E[rows, 0], E[rows, 1] = epi
        with np.errstate(all="ignore"):
            solved = _core._optimal_numpy(Ps[i], Ps[j], F[pair], x0, x1, "polynomial", epi)
        expected[rows] = solved[0]
    X, ok = _core.polynomial_rows(
        Ps[first], Ps[second], F[k], E[:, 0], E[:, 1], xs[first, np.arange(k.size)],
        xs[second, np.arange(k.size)],
    )  # fmt: skip
    np.testing.assert_array_equal(X, expected)
    assert ok.all()


def _one_start_at_a_time(
    Ps: Array, xs: Array, observed: NDArray[np.bool_], dlt: Array, cost: Array
) -> Array:
    """Run the multi-start as a loop: each start refined in turn, a strictly lower cost kept."""
    V = Ps.shape[0]
    every = observed.sum(axis=0) <= _multiview.MULTI_START_ALL_PAIRS
    partner = _multiview._widest_partners(Ps, observed, dlt)
    starts = [dlt]
    for i in range(V):
        for j in range(i + 1, V):
            use = observed[i] & observed[j] & (every | (partner[i] == j) | (partner[j] == i))
            rows = np.flatnonzero(use)
            start = np.full_like(dlt, np.nan)
            if rows.size:
                start[rows] = _pair_by_pair(Ps, xs[:, rows], np.tile([i, j], (rows.size, 1)))
            starts.append(start)
    best, best_cost = np.full_like(dlt, np.nan), cost.copy()
    for start in starts:
        found, _ = _multiview._refine(Ps, xs, observed, start)
        found_cost = _multiview.reprojection_cost(Ps, xs, observed, found)
        better = found_cost < best_cost
        best[better], best_cost[better] = found[better], found_cost[better]
    return best


@pytest.mark.parametrize("views", [4, 9])
def test_the_batched_multi_start_keeps_what_one_start_at_a_time_keeps(views: int) -> None:
    # Four cameras: every pair of a row's views; nine: most rows are seen by more than
    # MULTI_START_ALL_PAIRS views and start from each view's widest partner.
    rng = np.random.default_rng(20 + views)
    Ps, xs, _ = multi_view_scene(rng, views=views, n=400, sigma=1.0, missing=0.15)
    wrong = rng.random((views, 400)) < 0.15
    xs[wrong] += rng.normal(0.0, 80.0, (int(wrong.sum()), 2))
    observed = np.asarray(np.isfinite(xs).all(axis=2), dtype=bool)
    rows = np.flatnonzero(observed.sum(axis=0) >= 2)
    xs, observed = xs[:, rows], observed[:, rows]
    dlt = _multiview.linear_eigen_views(Ps, xs, observed)
    X0 = np.full_like(dlt, np.nan)
    cost = np.full(rows.size, np.inf)  # every start's end is kept where it is finite
    X, _, found_cost = _multiview._multi_start(
        Ps, xs, observed, dlt, X0, np.zeros(rows.size, dtype=bool), cost
    )
    expected = _one_start_at_a_time(Ps, xs, observed, dlt, cost)
    np.testing.assert_array_equal(X, expected)
    assert np.isfinite(found_cost).mean() > 0.99
    if views > _multiview.MULTI_START_ALL_PAIRS:
        assert (observed.sum(axis=0) > _multiview.MULTI_START_ALL_PAIRS).mean() > 0.5
