"""Tests of triangulation from V >= 2 views with missing observations.

Sections: smoke and shapes, exceptions, missing observations, the V = 2 special case, accuracy
against an independent brute-force minimiser (Nelder-Mead written here), agreement between the
methods, points far away and at infinity, named regressions, the compiled kernel against the
numpy code (the solve and the derived fields), and the global minimum of 10,000 rows against
an independent multi-start search (``brute_force.multiview_minimum``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from brute_force import multiview_minimum
from numpy.typing import NDArray

from tri_node.data import scenes
from tri_node.pipeline.config import MAX_CAMERAS
from tri_node.triangulation import (
    _accel,
    _linear,
    _multiview,
    _polynomial,
    _result,
    triangulate,
    triangulate_views,
)
from tri_node.triangulation.records import use_kernel, use_threads

Array = NDArray[np.float64]

K = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])


def look_at(centre: Array, target: Array, rng: np.random.Generator) -> Array:
    """Camera ``K (R | -R c)`` at ``centre`` looking at ``target`` with a random roll."""
    z = target - centre
    z /= np.linalg.norm(z)
    helper = np.eye(3)[int(np.argmin(np.abs(z)))]
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    R = np.vstack([x, np.cross(z, x), z])
    roll = scenes.rotation_about_axis(np.array([0.0, 0.0, 1.0]), rng.uniform(-np.pi, np.pi))
    return scenes.camera_matrix(K, roll @ R, centre)


def multi_view_scene(
    rng: np.random.Generator,
    *,
    views: int = 4,
    n: int = 50,
    sigma: float = 1.0,
    missing: float = 0.0,
    distance: tuple[float, float] = (4.0, 7.0),
) -> tuple[Array, Array, Array]:
    """V cameras around a unit ball of points; returns (Ps, xs, X) with NaN for missing."""
    X = rng.uniform(-1.0, 1.0, (n, 3))
    Ps = []
    for _ in range(views):
        d = rng.standard_normal(3)
        d /= np.linalg.norm(d)
        Ps.append(look_at(d * rng.uniform(*distance), np.zeros(3), rng))
    cameras = np.array(Ps)
    xs = np.stack([scenes.project(P, X) for P in cameras])
    xs = xs + sigma * rng.standard_normal(xs.shape)
    xs[rng.random((views, n)) < missing] = np.nan
    return cameras, xs, X


def cost(Ps: Array, xs: Array, X: Array) -> Array:
    """Sum of squared reprojection errors over observing views; X (N, 3) or (N, 4)."""
    if X.shape[1] == 3:
        X = np.hstack([X, np.ones((X.shape[0], 1))])
    total = np.zeros(X.shape[0])
    for P, x in zip(Ps, xs, strict=True):
        y = X @ P.T
        err = np.sum((y[:, :2] / y[:, 2:] - x) ** 2, axis=1)
        total += np.where(np.isfinite(x).all(axis=1), err, 0.0)
    return total


def nelder_mead(
    f: Callable[[Array], float], x0: Array, *, scale: float, iters: int = 3000
) -> tuple[Array, float]:
    """Plain Nelder-Mead (reflect 1, expand 2, contract 1/2, shrink 1/2) in R^3."""
    simplex = np.vstack([x0, x0 + scale * np.eye(3)])
    values = np.array([f(p) for p in simplex])
    for _ in range(iters):
        order = np.argsort(values)
        simplex, values = simplex[order], values[order]
        if np.max(np.abs(simplex[1:] - simplex[0])) < 1e-12 * (1 + np.abs(simplex[0]).max()):
            break
        centroid = simplex[:3].mean(axis=0)
        reflected = centroid + (centroid - simplex[3])
        fr = f(reflected)
        if fr < values[0]:
            expanded = centroid + 2.0 * (centroid - simplex[3])
            fe = f(expanded)
            simplex[3], values[3] = (expanded, fe) if fe < fr else (reflected, fr)
        elif fr < values[2]:
            simplex[3], values[3] = reflected, fr
        else:
            # Contract towards the better of the reflected and the worst point.
            toward = reflected if fr < values[3] else simplex[3]
            contracted = centroid + 0.5 * (toward - centroid)
            fc = f(contracted)
            if fc < min(fr, values[3]):
                simplex[3], values[3] = contracted, fc
            else:
                simplex[1:] = simplex[0] + 0.5 * (simplex[1:] - simplex[0])
                values[1:] = [f(p) for p in simplex[1:]]
    best = int(np.argmin(values))
    return simplex[best], float(values[best])


@pytest.fixture
def scene4() -> tuple[Array, Array, Array]:
    return multi_view_scene(np.random.default_rng(7), views=4, n=60, sigma=1.0, missing=0.25)


# --------------------------------------------------------------------------------------------
# Smoke and shapes
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["optimal", "linear_eigen"])
@pytest.mark.parametrize("views", [3, 5])
def test_smoke(method: str, views: int) -> None:
    Ps, xs, X = multi_view_scene(np.random.default_rng(views), views=views, n=40, missing=0.2)
    result = triangulate_views(Ps, xs, method=method)  # type: ignore[arg-type]
    assert len(result) == 40
    assert result.points.shape == (40, 3)
    assert result.points_h.shape == (40, 4)
    assert result.reprojection_error.shape == (40,)
    enough = np.isfinite(xs).all(axis=2).sum(axis=0) >= 2
    np.testing.assert_array_equal(result.valid, enough)
    assert np.median(np.linalg.norm(result.points[enough] - X[enough], axis=1)) < 0.05
    assert result.converged.all()
    assert result.covariance is None


@pytest.mark.parametrize("method", ["optimal", "linear_eigen"])
@pytest.mark.parametrize("n", [0, 1])
def test_tiny_batches(method: str, n: int) -> None:
    Ps, xs, _ = multi_view_scene(np.random.default_rng(1), views=3, n=max(n, 1))
    result = triangulate_views(Ps, xs[:, :n], method=method)  # type: ignore[arg-type]
    assert result.points.shape == (n, 3)
    assert result.valid.shape == (n,)
    if n:
        assert result.valid.all()


def test_accepts_any_real_dtype(scene4: tuple[Array, Array, Array]) -> None:
    Ps, xs, _ = scene4
    rows = np.isfinite(xs).all(axis=(0, 2))
    as_float = triangulate_views(Ps, np.round(xs[:, rows]))
    as_int = triangulate_views(Ps.astype(np.float32), np.round(xs[:, rows]).astype(np.int32))
    np.testing.assert_allclose(as_int.points, as_float.points, rtol=1e-5)


def test_covariance_when_sigma_is_given(scene4: tuple[Array, Array, Array]) -> None:
    Ps, xs, _ = scene4
    result = triangulate_views(Ps, xs, sigma_px=1.0)
    assert result.covariance is not None
    assert result.covariance.shape == (xs.shape[1], 3, 3)
    assert np.isfinite(result.covariance[result.valid]).all()
    assert np.isnan(result.covariance[~result.valid]).all()


# --------------------------------------------------------------------------------------------
# Exceptions
# --------------------------------------------------------------------------------------------


def test_rejects_wrong_camera_shapes(scene4: tuple[Array, Array, Array]) -> None:
    Ps, xs, _ = scene4
    with pytest.raises(ValueError, match=r"Ps must have shape \(V, 3, 4\), got \(3, 4\)"):
        triangulate_views(Ps[0], xs)
    with pytest.raises(ValueError, match=r"at least 2 cameras.*got \(1, 3, 4\)"):
        triangulate_views(Ps[:1], xs[:1])
    with pytest.raises(ValueError, match=r"Ps must have shape \(V, 3, 4\), got \(4, 4, 4\)"):
        triangulate_views(np.zeros((4, 4, 4)), xs)


def test_rejects_wrong_observation_shapes(scene4: tuple[Array, Array, Array]) -> None:
    Ps, xs, _ = scene4
    n = xs.shape[1]
    with pytest.raises(
        ValueError, match=rf"xs must have shape \(V, N, 2\) with V = 4.*\(3, {n}, 2\)"
    ):
        triangulate_views(Ps, xs[:3])
    with pytest.raises(ValueError, match=rf"got \(4, {n}, 3\)"):
        triangulate_views(Ps, np.concatenate([xs, xs[..., :1]], axis=2))
    with pytest.raises(ValueError, match=r"got \(4, 2\)"):
        triangulate_views(Ps, xs[:, 0])
    with pytest.raises(ValueError, match="real numeric"):
        triangulate_views(Ps, xs.astype(complex))


def test_rejects_rank_deficient_and_non_finite_cameras(scene4: tuple[Array, Array, Array]) -> None:
    Ps, xs, _ = scene4
    bad = Ps.copy()
    bad[2, 2] = bad[2, 0] + bad[2, 1]
    with pytest.raises(ValueError, match=r"Ps\[2\] must have rank 3"):
        triangulate_views(bad, xs)
    bad = Ps.copy()
    bad[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"Ps\[1\] has non-finite entries"):
        triangulate_views(bad, xs)


def test_rejects_unknown_method(scene4: tuple[Array, Array, Array]) -> None:
    Ps, xs, _ = scene4
    with pytest.raises(ValueError, match="method must be one of"):
        triangulate_views(Ps, xs, method="polynomial")  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# Missing observations
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["optimal", "linear_eigen"])
def test_points_seen_once_or_never_are_invalid(method: str) -> None:
    Ps, xs, _ = multi_view_scene(np.random.default_rng(3), views=4, n=6, sigma=0.5)
    xs[:, 0] = np.nan  # never seen
    xs[1:, 1] = np.nan  # seen once
    xs[0, 2, 1] = np.nan  # half a pixel missing: that view counts as missing
    xs[1, 3, 0] = np.inf  # so does an infinite coordinate
    result = triangulate_views(Ps, xs, method=method)  # type: ignore[arg-type]
    np.testing.assert_array_equal(result.valid, [False, False, True, True, True, True])
    assert np.isnan(result.points[:2]).all()


def test_a_point_seen_in_two_of_four_views_is_the_two_view_optimum() -> None:
    Ps, xs, _ = multi_view_scene(np.random.default_rng(5), views=4, n=30, sigma=1.5)
    xs[[0, 2]] = np.nan  # only views 1 and 3 remain
    result = triangulate_views(Ps, xs)
    pair = triangulate(Ps[1], Ps[3], xs[1], xs[3], method="polynomial")
    np.testing.assert_allclose(result.points, pair.points, rtol=1e-9)


def test_points_are_solved_independently_of_the_batch(scene4: tuple[Array, Array, Array]) -> None:
    Ps, xs, _ = scene4
    full = triangulate_views(Ps, xs)
    sub = triangulate_views(Ps, xs[:, :10])
    np.testing.assert_allclose(sub.points, full.points[:10], rtol=1e-12, equal_nan=True)


# --------------------------------------------------------------------------------------------
# V = 2
# --------------------------------------------------------------------------------------------


def test_two_views_optimal_is_the_polynomial_method() -> None:
    scene = scenes.random_pose(np.random.default_rng(2), n=100, sigma=2.0)
    xs = np.stack((scene.x0, scene.x1))
    xs[0, 5] = np.nan
    result = triangulate_views(np.stack((scene.P0, scene.P1)), xs, sigma_px=1.0)
    reference = triangulate(scene.P0, scene.P1, xs[0], xs[1], method="polynomial", sigma_px=1.0)
    np.testing.assert_array_equal(result.points_h, reference.points_h)
    np.testing.assert_array_equal(result.valid, reference.valid)
    np.testing.assert_array_equal(result.covariance, reference.covariance)
    assert not result.valid[5]


@pytest.mark.parametrize(
    "make",
    [
        lambda rng: scenes.random_pose(rng, n=300, sigma=1.0),
        lambda rng: scenes.configuration_2(rng, n=300, sigma=3.0),
        lambda rng: scenes.rectified(rng, n=300, sigma=0.5),
    ],
    ids=["random_pose", "configuration_2", "rectified"],
)
def test_two_view_lm_from_dlt_reaches_the_polynomial_point(
    make: Callable[[np.random.Generator], scenes.Scene],
) -> None:
    scene = make(np.random.default_rng(8))
    Ps, xs = np.stack((scene.P0, scene.P1)), np.stack((scene.x0, scene.x1))
    seen = np.ones((2, scene.n), dtype=bool)
    X, converged = _multiview.refine(Ps, xs, seen, _linear.linear_eigen_views(Ps, xs, seen))
    assert converged.all()
    poly = triangulate(scene.P0, scene.P1, scene.x0, scene.x1, method="polynomial")
    np.testing.assert_allclose(X[:, :3] / X[:, 3:], poly.points, rtol=1e-9)


def test_two_views_linear_eigen_is_the_two_view_method() -> None:
    scene = scenes.configuration_2(np.random.default_rng(4), n=100, sigma=2.0)
    Ps, xs = np.stack((scene.P0, scene.P1)), np.stack((scene.x0, scene.x1))
    views = triangulate_views(Ps, xs, method="linear_eigen")
    two = triangulate(scene.P0, scene.P1, scene.x0, scene.x1, method="linear_eigen")
    np.testing.assert_allclose(views.points_h, two.points_h, rtol=0, atol=1e-14)


# --------------------------------------------------------------------------------------------
# Accuracy
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["optimal", "linear_eigen"])
def test_exact_data_gives_the_true_points(method: str) -> None:
    Ps, xs, X = multi_view_scene(np.random.default_rng(6), views=5, n=80, sigma=0.0, missing=0.3)
    result = triangulate_views(Ps, xs, method=method)  # type: ignore[arg-type]
    v = result.valid
    np.testing.assert_allclose(result.points[v], X[v], rtol=0, atol=1e-9)
    assert result.reprojection_error[v].max() < 1e-8


@pytest.mark.parametrize("views", [3, 4, 5])
def test_optimal_matches_brute_force_minimiser(views: int) -> None:
    rng = np.random.default_rng(100 + views)
    Ps, xs, X = multi_view_scene(rng, views=views, n=8, sigma=3.0, missing=0.2)
    result = triangulate_views(Ps, xs)
    ours = cost(Ps, xs, result.points)
    for k in np.flatnonzero(result.valid):
        Pk, xk = Ps, xs[:, k : k + 1]

        def f(p: Array, Pk: Array = Pk, xk: Array = xk) -> float:
            return float(cost(Pk, xk, p[None, :])[0])

        starts = [X[k], X[k] + rng.uniform(-0.3, 0.3, 3), X[k] + rng.uniform(-0.3, 0.3, 3)]
        found = [nelder_mead(f, s, scale=0.05) for s in starts]
        best_point, best_cost = min(found, key=lambda item: item[1])
        assert ours[k] <= best_cost * (1 + 1e-9) + 1e-12
        np.testing.assert_allclose(result.points[k], best_point, rtol=0, atol=1e-6)


def test_optimal_beats_its_starts_on_noisy_data() -> None:
    Ps, xs, _ = multi_view_scene(np.random.default_rng(9), views=5, n=300, sigma=4.0, missing=0.3)
    optimal = triangulate_views(Ps, xs)
    dlt = triangulate_views(Ps, xs, method="linear_eigen")
    c_opt, c_dlt = cost(Ps, xs, optimal.points_h), cost(Ps, xs, dlt.points_h)
    v = optimal.valid
    assert np.all(c_opt[v] <= c_dlt[v] * (1 + 1e-12) + 1e-12)
    assert np.median(c_dlt[v] - c_opt[v]) > 0


def test_linear_eigen_views_is_the_svd_of_the_stacked_equations(
    scene4: tuple[Array, Array, Array],
) -> None:
    Ps, xs, _ = scene4
    seen = np.asarray(np.isfinite(xs).all(axis=2), dtype=bool)
    rows = np.flatnonzero(seen.sum(axis=0) >= 2)
    X = _linear.linear_eigen_views(Ps, xs[:, rows], seen[:, rows])
    by_svd = _linear.linear_eigen_views(Ps, xs[:, rows], seen[:, rows], svd=True)
    assert np.all(by_svd[:, 3] >= 0)
    for i, k in enumerate(rows):
        A = np.vstack(
            [
                np.vstack([xs[v, k, 0] * Ps[v, 2] - Ps[v, 0], xs[v, k, 1] * Ps[v, 2] - Ps[v, 1]])
                for v in np.flatnonzero(seen[:, k])
            ]
        )
        null = np.linalg.svd(A)[2][3]
        assert min(np.linalg.norm(X[i] - null), np.linalg.norm(X[i] + null)) < 1e-9
        assert min(np.linalg.norm(by_svd[i] - null), np.linalg.norm(by_svd[i] + null)) < 1e-12


# --------------------------------------------------------------------------------------------
# Far points and points at infinity
# --------------------------------------------------------------------------------------------


def test_far_points_converge_in_the_homogeneous_parametrisation() -> None:
    rng = np.random.default_rng(12)
    Ps, _, _ = multi_view_scene(rng, views=4, n=1)
    directions = rng.standard_normal((40, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    # Keep points in front of camera 0; put them between 1e3 and 1e6 units away.
    axis = Ps[0, 2, :3] / np.linalg.norm(Ps[0, 2, :3])
    directions = 0.3 * directions + axis
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    X = directions * 10.0 ** rng.uniform(3, 6, (40, 1))
    xs = np.stack([scenes.project(P, X) for P in Ps]) + 0.3 * rng.standard_normal((4, 40, 2))
    result = triangulate_views(Ps, xs)
    assert result.converged.all()
    dlt = triangulate_views(Ps, xs, method="linear_eigen")
    assert np.all(cost(Ps, xs, result.points_h) <= cost(Ps, xs, dlt.points_h) + 1e-12)


def test_points_at_infinity_are_found_and_flagged() -> None:
    Ps, _, _ = multi_view_scene(np.random.default_rng(13), views=3, n=1)
    axis = Ps[0, 2, :3] / np.linalg.norm(Ps[0, 2, :3])
    D = np.array([axis, axis + np.array([0.1, 0.0, 0.0]), axis + np.array([0.0, -0.1, 0.05])])
    X = np.hstack([D, np.zeros((3, 1))])  # X4 = 0
    xs = np.stack([scenes.project(P, X) for P in Ps])
    result = triangulate_views(Ps, xs)
    assert not result.valid.any()  # at infinity: no Euclidean point
    start = X + np.array([0.01, 0.0, 0.0, 1e-3])
    found = _multiview.refine(Ps, xs, np.ones((3, 3), dtype=bool), start)[0]
    unit = X / np.linalg.norm(X, axis=1, keepdims=True)
    dist = np.minimum(np.linalg.norm(found - unit, axis=1), np.linalg.norm(found + unit, axis=1))
    assert dist.max() < 1e-9


# --------------------------------------------------------------------------------------------
# Convergence reporting and named regressions
# --------------------------------------------------------------------------------------------


def test_refine_reports_nonconvergence_when_out_of_iterations() -> None:
    Ps, xs, X = multi_view_scene(np.random.default_rng(14), views=4, n=50, sigma=1.0)
    seen = np.ones((4, 50), dtype=bool)
    far_start = np.hstack([X + 0.5, np.ones((50, 1))])
    _, short = _multiview.refine(Ps, xs, seen, far_start, max_iter=2)
    X_long, long_run = _multiview.refine(Ps, xs, seen, far_start)
    assert not short.all()
    assert long_run.all()
    reference = triangulate_views(Ps, xs).points_h
    dist = np.minimum(
        np.linalg.norm(X_long - reference, axis=1), np.linalg.norm(X_long + reference, axis=1)
    )
    assert dist.max() < 1e-9


def test_refine_never_increases_the_cost() -> None:
    Ps, xs, _ = multi_view_scene(np.random.default_rng(15), views=3, n=200, sigma=5.0)
    seen = np.ones((3, 200), dtype=bool)
    start = _linear.linear_eigen_views(Ps, xs, seen)
    X, _ = _multiview.refine(Ps, xs, seen, start, max_iter=3)
    assert np.all(cost(Ps, xs, X) <= cost(Ps, xs, start) * (1 + 1e-12))


def test_regression_lm_stops_at_the_cost_rounding_not_before() -> None:
    # An early version stopped when the cost could no longer confirm a decrease and left the
    # point ~1e-8 (relative) off the minimum; the Gauss-Newton polish reaches it to rounding.
    scene = scenes.random_pose(np.random.default_rng(0), n=500, sigma=1.0)
    Ps, xs = np.stack((scene.P0, scene.P1)), np.stack((scene.x0, scene.x1))
    seen = np.ones((2, scene.n), dtype=bool)
    X, _ = _multiview.refine(Ps, xs, seen, _linear.linear_eigen_views(Ps, xs, seen))
    poly = triangulate(scene.P0, scene.P1, scene.x0, scene.x1).points
    err = np.linalg.norm(X[:, :3] / X[:, 3:] - poly, axis=1) / np.linalg.norm(poly, axis=1)
    assert err.max() < 1e-10


def test_regression_unobserved_rows_may_hold_garbage() -> None:
    Ps, xs, _ = multi_view_scene(np.random.default_rng(16), views=3, n=20, sigma=1.0)
    xs_missing = xs.copy()
    xs_missing[2, :10] = np.nan
    xs_garbage = xs_missing.copy()
    xs_garbage[2, :10, 0] = 1e300  # v stays NaN: still missing, u must not leak in
    a = triangulate_views(Ps, xs_missing)
    b = triangulate_views(Ps, xs_garbage)
    np.testing.assert_array_equal(a.points, b.points)


# --------------------------------------------------------------------------------------------
# The compiled kernel against the numpy code
# --------------------------------------------------------------------------------------------


def _awkward_rows(rng: np.random.Generator, views: int) -> tuple[Array, Array]:
    """Build a rig with every kind of row: missing, corrupt, degenerate, outlying, far."""
    Ps, xs, _ = multi_view_scene(rng, views=views, n=400, sigma=1.0, missing=0.25)
    xs = xs.copy()
    xs[:, 0] = np.nan  # never seen
    xs[1:, 1] = np.nan  # seen once
    xs[0, 2, 0] = 2e12  # a corrupt coordinate
    xs[:, 3] = np.stack([scenes.project(P, np.zeros((1, 3)))[0] for P in Ps])  # exact
    centres = np.array([np.linalg.svd(P)[2][3] for P in Ps])
    c = centres[:, :3] / centres[:, 3:]
    on_baseline = np.vstack([c[0] + t * (c[1] - c[0]) for t in (-0.5, 0.3, 2.0)])
    xs[:, 4:7] = np.stack([scenes.project(P, on_baseline) for P in Ps])  # degenerate rows
    xs[:, 7] = np.stack([scenes.project(P, c[:1])[0] for P in Ps])  # a camera's own centre
    axis = Ps[0, 2, :3]
    far = np.hstack([np.outer(10.0 ** np.arange(3, 9), axis), np.ones((6, 1))])
    xs[:, 8:14] = np.stack([(far @ P.T)[:, :2] / (far @ P.T)[:, 2:] for P in Ps])
    outliers = rng.random(xs.shape[:2]) < 0.1
    xs[outliers] = rng.uniform(0.0, 640.0, (int(outliers.sum()), 2))
    return Ps, xs


@pytest.mark.skipif(not _accel.built(), reason="compiled kernel not built")
@pytest.mark.parametrize("method", ["optimal", "linear_eigen"])
@pytest.mark.parametrize("views", [2, 3, 4, 6, 20, 33])
def test_kernel_and_numpy_give_the_same_rows(method: str, views: int) -> None:
    Ps, xs = _awkward_rows(np.random.default_rng(40 + views), views)
    with use_kernel(True):
        fast = triangulate_views(Ps, xs, method=method)  # type: ignore[arg-type]
    with use_kernel(False):
        slow = triangulate_views(Ps, xs, method=method)  # type: ignore[arg-type]
    np.testing.assert_array_equal(fast.valid, slow.valid)
    # Where the stopping rule meets rounding on a degenerate row (a camera's own centre) the
    # two paths may stop one step apart; on valid rows they agree.
    np.testing.assert_array_equal(fast.converged[fast.valid], slow.converged[fast.valid])
    assert fast.valid[15:].mean() > 0.5
    np.testing.assert_array_equal(
        np.isfinite(fast.points_h).all(axis=1), np.isfinite(slow.points_h).all(axis=1)
    )
    # On valid rows (a degenerate row's point is not determined by its data): the same minimum,
    # the same cost to rounding, and the same point where the minimum is sharp (an RMS error
    # within 10 px: no outlier flattens it to a few 1e-8 of the point).
    both = fast.valid
    c_fast = cost(Ps, xs[:, both], fast.points_h[both])
    c_slow = cost(Ps, xs[:, both], slow.points_h[both])
    np.testing.assert_allclose(c_fast, c_slow, rtol=1e-9, atol=1e-12)
    seen = np.isfinite(xs[:, both]).all(axis=2).sum(axis=0)
    sharp = c_slow <= 100.0 * seen
    dot = np.einsum("ni,ni->n", fast.points_h[both], slow.points_h[both])
    a, b = fast.points_h[both][sharp], (np.sign(dot)[:, None] * slow.points_h[both])[sharp]
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    v = fast.valid
    np.testing.assert_allclose(
        fast.reprojection_error[v], slow.reprojection_error[v], rtol=1e-9, atol=1e-9
    )


@pytest.mark.skipif(not _accel.built(), reason="compiled kernel not built")
@pytest.mark.parametrize("views", [3, 5])
def test_the_kernels_refine_takes_the_steps_of_numpys(views: int) -> None:
    # From the DLT of rows with outliers and missing views, and from starts of infinite cost
    # (NaN, zero): the same stops, the same cost to rounding.
    Ps, xs, _ = _rig(np.random.default_rng(90 + views), views, 1500, 1.0, 0.1)
    seen = np.asarray(np.isfinite(xs).all(axis=2), dtype=bool)
    keep = seen.sum(axis=0) >= 2
    xs, seen = xs[:, keep], seen[:, keep]
    start = _linear.linear_eigen_views(Ps, xs, seen)
    start[:2] = np.nan
    start[2:4] = 0.0
    bad = np.arange(start.shape[0]) < 4
    slow, slow_done = _multiview.refine(Ps, xs, seen, start)
    fast, fast_done = _accel.refine_views(Ps, xs, seen, start)
    np.testing.assert_array_equal(fast_done, slow_done)
    c_slow = _multiview.reprojection_cost(Ps, xs, seen, slow)
    c_fast = _multiview.reprojection_cost(Ps, xs, seen, fast)
    finite = np.isfinite(c_slow)
    assert not finite[bad].any() and finite[~bad].mean() > 0.99
    np.testing.assert_array_equal(np.isfinite(c_fast), finite)
    np.testing.assert_allclose(c_fast[finite], c_slow[finite], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fast[~finite], slow[~finite], rtol=0, atol=1e-15)  # NaN == NaN


@pytest.mark.skipif(not _accel.built(), reason="compiled kernel not built")
@pytest.mark.parametrize("method", ["optimal", "linear_eigen"])
@pytest.mark.parametrize("threads", [2, 5])
def test_a_node_sized_frame_splits_over_threads_without_changing_a_bit(
    method: Any, threads: int
) -> None:
    # Just above the method's split threshold (blocks taken by whichever thread is free:
    # 2,000 rows for optimal, a node's frame), with missing views and outliers.
    least = (
        _accel.VIEWS_OPTIMAL_PARALLEL_MIN_ROWS
        if method == "optimal"
        else _accel.VIEWS_LINEAR_PARALLEL_MIN_ROWS
    )
    n = max(2_000, least + 300)
    Ps, xs, _ = multi_view_scene(np.random.default_rng(51), views=3, n=n, missing=0.2)
    xs[:, ::37] += np.random.default_rng(52).normal(0.0, 40.0, xs[:, ::37].shape)
    with use_threads(threads):
        assert _accel.threads_for(n, least) == threads
        assert _accel.threads_for(least - 1, least) == 1
        split = triangulate_views(Ps, xs, method=method)
    with use_threads(1):
        one = triangulate_views(Ps, xs, method=method)
    for a, b in (
        (one.points_h, split.points_h),
        (one.valid, split.valid),
        (one.converged, split.converged),
        (one.reprojection_error, split.reprojection_error),
    ):
        np.testing.assert_array_equal(a, b)


@pytest.mark.skipif(not _accel.built(), reason="compiled kernel not built")
def test_kernel_rows_do_not_depend_on_the_threads_or_the_batch() -> None:
    Ps, xs, _ = multi_view_scene(np.random.default_rng(50), views=4, n=40_000, missing=0.2)
    with use_threads(1):
        one = triangulate_views(Ps, xs)
    with use_threads(3):
        three = triangulate_views(Ps, xs)
    np.testing.assert_array_equal(one.points_h, three.points_h)
    # A batch conditions the pairs' epipoles on its own rows: the same points to rounding.
    part = triangulate_views(Ps, xs[:, 137:537])
    np.testing.assert_allclose(part.points_h, one.points_h[137:537], rtol=0, atol=1e-12)


def _rigs_for_derived_fields() -> list[tuple[str, Array, Array]]:
    """Build rigs and rows for the compiled derived fields.

    Awkward rows, every row seen, a shared and an infinite camera centre, rows behind cameras.
    """
    out = []
    for views in (2, 3, 4, 6):
        Ps, xs = _awkward_rows(np.random.default_rng(70 + views), views)
        out.append((f"awkward-{views}", Ps, xs))
    Ps, xs, _ = multi_view_scene(np.random.default_rng(80), views=3, n=300, sigma=0.5)
    out.append(("every-row-seen", Ps, xs))
    shared = np.concatenate((Ps, Ps[:1] * 2.0))  # camera 3 shares camera 0's centre
    rows = np.concatenate((xs, xs[:1]))
    rows[1:3, :40] = np.nan  # rows seen by cameras 0 and 3 only: no baseline
    out.append(("shared-centre", shared, rows))
    affine = Ps.copy()
    affine[2, 2, :3] = 0.0  # a camera whose centre is at infinity
    affine[2, 2, 3] = 1.0
    X = np.random.default_rng(81).uniform(-1.0, 1.0, (300, 3))
    behind = X.copy()
    behind[:50] = -X[:50] * 20.0  # far behind some cameras
    for name, rig in (("behind", Ps), ("affine", affine)):
        out.append((name, rig, np.stack([scenes.project(P, behind) for P in rig])))
    return out


@pytest.mark.skipif(not _accel.built(), reason="compiled kernel not built")
@pytest.mark.parametrize("method", ["optimal", "linear_eigen"])
@pytest.mark.parametrize("case", range(8))
def test_kernel_derived_fields_are_build_results(
    method: str, case: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The kernel's result carries points, reprojection_error and in_front computed with the
    # solve; build_result (the numpy code) on the same solutions gives the same fields.
    name, Ps, xs = _rigs_for_derived_fields()[case]
    calls: list[tuple[tuple[Any, ...], dict[str, Any]]] = []
    real = _multiview.build_views

    def record(*args: Any, **kwargs: Any) -> _result.Triangulation:
        calls.append((args, kwargs))
        return real(*args, **kwargs)

    monkeypatch.setattr(_multiview, "build_views", record)
    with use_kernel(True):
        fast = triangulate_views(Ps, xs, method=method)  # type: ignore[arg-type]
    if method == "optimal" and Ps.shape[0] == 2:
        assert not calls  # the two-view Polynomial method
        return
    ((cameras, points, X, status), kwargs) = calls[0]
    ok = (status != _accel.VIEW_UNUSABLE) & np.isfinite(X).all(axis=1)
    slow = _result.build_result(cameras, points, X, ok=ok, converged=kwargs["converged"])
    assert "points" in fast.__dict__ and "parallax_deg" not in fast.__dict__, name
    np.testing.assert_array_equal(fast.valid, slow.valid)
    assert fast.points_h.tobytes() == slow.points_h.tobytes()
    assert fast.points.tobytes() == slow.points.tobytes()
    np.testing.assert_array_equal(fast.in_front, slow.in_front)
    np.testing.assert_array_equal(fast.converged, slow.converged)
    # The reprojections are summed in a fixed order rather than by BLAS: the same errors to
    # rounding, 1e-12 of the row's largest pixel coordinate (about 1e-14 in these rows).
    e_fast, e_slow = fast.reprojection_error, slow.reprojection_error
    np.testing.assert_array_equal(np.isnan(e_fast), np.isnan(e_slow))
    scale = np.abs(np.nan_to_num(xs, nan=0.0, posinf=0.0, neginf=0.0)).max(axis=(0, 2)) + 1.0
    v = ~np.isnan(e_slow)
    assert (np.abs(e_fast[v] - e_slow[v]) <= 1e-12 * (e_slow[v] + scale[v])).all(), name
    np.testing.assert_allclose(fast.parallax_deg, slow.parallax_deg, rtol=0, atol=0)
    if name == "behind":
        assert 0 < slow.in_front[slow.valid].mean() < 1  # both kinds of row
    if name == "shared-centre":
        assert not slow.valid[:40].any() and slow.valid[40:].mean() > 0.9


@pytest.mark.skipif(not _accel.built(), reason="compiled kernel not built")
def test_kernel_derived_fields_reject_bad_facts() -> None:
    Ps, xs, _ = multi_view_scene(np.random.default_rng(82), views=3, n=5, sigma=0.5)
    facts = _result.camera_facts(Ps.tobytes(), 3).view_facts
    X, status = np.ones((5, 4)), np.zeros(5, dtype=np.uint8)
    with pytest.raises(ValueError, match="facts"):
        _accel.views_finish(Ps, facts[:-1], xs, X, status)
    with pytest.raises(ValueError, match="view facts"):
        _accel.views_finish(Ps[:2], facts, xs[:2], X, status)
    wrong = facts.copy()
    wrong[_VFACT_HEAD] = 7.0  # pair (7, ...) of three cameras
    wrong[_VFACT_HEAD + 4 * 3 + 16] = 7.0
    with pytest.raises(ValueError, match="pair"):
        _accel.views_finish(Ps, wrong, xs, X, status)


def _numpy_image_frames(sample: Array, seen: NDArray[np.bool_]) -> list[Any]:
    """Each image's frame by numpy: an even sample of at most SAMPLE of the rows it saw."""
    frames = []
    with use_kernel(False):
        for x, saw in zip(sample, seen, strict=True):
            x = x[saw] if saw.any() else np.zeros((1, 2))
            x = x[:: -(-x.shape[0] // _polynomial.SAMPLE)]
            frames.append(_polynomial.image_frame(x[:, 0], x[:, 1]))
    return frames


@pytest.mark.skipif(not _accel.built(), reason="compiled kernel not built")
@pytest.mark.parametrize("layout", ["every-row-seen", "missing", "long", "camera-sees-none"])
def test_kernel_epipoles_are_conditioned_in_each_images_frame(
    layout: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Each pair's epipoles are those of conditioned_epipoles in its two images' frames, each
    # from the rows (of the even sample of EPIPOLE_ROWS) that its own camera observed, its
    # centre snapped to whole units of its scale.
    n = 20_000 if layout == "long" else 900
    Ps, xs, _ = multi_view_scene(np.random.default_rng(83), views=4, n=n, sigma=0.5)
    if layout != "every-row-seen":
        xs[np.random.default_rng(84).random(xs.shape[:2]) < 0.3] = np.nan
    if layout == "camera-sees-none":
        xs[3] = np.nan
    seen_E = []
    real = _accel.views

    def record(*args: Any, **kwargs: Any) -> Any:
        seen_E.append(args[4].copy())
        return real(*args, **kwargs)

    monkeypatch.setattr(_accel, "views", record)
    with use_kernel(True):
        result = triangulate_views(Ps, xs)
    assert result.valid.mean() > 0.5
    sample = xs[:, :: -(-n // _multiview.EPIPOLE_ROWS)]
    plausible = np.abs(np.nan_to_num(sample, nan=np.inf)) <= _multiview.MAX_PIXEL
    frames = [
        (k, round(cu * k) / k, round(cv * k) / k)
        for k, cu, cv in _numpy_image_frames(sample, np.asarray(plausible.all(axis=2), dtype=bool))
    ]
    F = _multiview._rig(Ps.tobytes(), 4)[1]
    pairs = [(i, j) for i in range(4) for j in range(i + 1, 4)]
    for k, (i, j) in enumerate(pairs):
        expected = _polynomial._epipoles_in_frame(F[k].tobytes(), frames[i], frames[j])
        np.testing.assert_array_equal(seen_E[0][k], np.stack(expected))


@pytest.mark.skipif(not _accel.built(), reason="compiled kernel not built")
@pytest.mark.parametrize("rows", [0, 1, 255, 257, 3000])
def test_image_frames_are_numpys_frames_of_the_rows_each_view_saw(rows: int) -> None:
    # The kernel's frames of every image against numpy's medians (the kernel off) of an even
    # sample of at most SAMPLE of the rows its view saw; (0, 0) for a view that saw none.
    rng = np.random.default_rng(rows)
    xs = rng.uniform(-50.0, 700.0, (5, rows, 2))
    seen = rng.random((5, rows)) < 0.7
    seen[3] = True
    seen[4] = False
    frames = _accel.image_frames(xs, seen, _polynomial.SAMPLE)
    assert frames.shape == (5, 3)
    np.testing.assert_array_equal(frames, _numpy_image_frames(xs, seen))


@pytest.mark.skipif(not _accel.built(), reason="compiled kernel not built")
def test_image_frames_rejects_buffers_of_the_wrong_size() -> None:
    from tri_node.triangulation import _kernel

    xs, seen, out = np.zeros((3, 10, 2)), np.ones((3, 10), np.uint8), np.empty((3, 3))
    _kernel.image_frames(xs, seen, 3, 256, out)  # the right sizes
    with pytest.raises(ValueError, match="V >= 1"):
        _kernel.image_frames(xs, seen, 0, 256, out)
    with pytest.raises(ValueError, match="sample >= 1"):
        _kernel.image_frames(xs, seen, 3, 0, out)
    with pytest.raises(ValueError, match="xs: expected"):
        _kernel.image_frames(np.zeros((3, 9, 2)), seen, 3, 256, out)
    with pytest.raises(ValueError, match="frames: expected"):
        _kernel.image_frames(xs, seen, 3, 256, out[:2])
    with pytest.raises(ValueError, match="V >= 1"):  # seen not V x S
        _kernel.image_frames(xs, np.ones(29, np.uint8), 3, 256, out)


def test_a_streams_epipole_table_is_the_table_computed_whole(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A rig's table is updated for the pairs of the images whose frame moved; the result is the
    # table of those frames computed from nothing.
    Ps = multi_view_scene(np.random.default_rng(85), views=7, n=1)[0]
    rig = Ps.tobytes()
    frames = [(2.0**-8, 320.0, 240.0)] * 7
    moved = list(frames)
    moved[2], moved[5] = (2.0**-7, 304.0, 240.0), (2.0**-8, 336.0, 224.0)
    monkeypatch.setattr(_multiview, "_last_table", {})
    _multiview._epipoles.cache_clear()
    _multiview._epipoles(rig, 7, tuple(frames))
    updated = _multiview._epipoles(rig, 7, tuple(moved))
    monkeypatch.setattr(_multiview, "_last_table", {})
    _multiview._epipoles.cache_clear()
    whole = _multiview._epipoles(rig, 7, tuple(moved))
    np.testing.assert_array_equal(updated, whole)
    assert not np.array_equal(updated, _multiview._epipoles(rig, 7, tuple(frames)))
    _multiview._epipoles.cache_clear()


#: The head of ``CameraFacts.view_facts`` (kernel.h, VFACT_HEAD).
_VFACT_HEAD = 5


def test_rigs_beyond_the_kernel_use_numpy() -> None:
    views = _accel.VIEWS_MAX + 1
    Ps, xs, X = multi_view_scene(np.random.default_rng(51), views=views, n=30, sigma=0.0)
    result = triangulate_views(Ps, xs)
    np.testing.assert_allclose(result.points, X, atol=1e-9)


@pytest.mark.skipif(not _accel.built(), reason="compiled kernel not built")
def test_the_kernel_takes_rigs_of_as_many_cameras_as_the_node() -> None:
    # Its buffers are sized by the rig: the node's most cameras, with missing views, solved in
    # the kernel (no row left to numpy) and agreeing with numpy.
    views = _accel.VIEWS_MAX
    assert views == MAX_CAMERAS
    Ps, xs, _ = multi_view_scene(np.random.default_rng(52), views=views, n=24, missing=0.25)
    for method in ("optimal", "linear_eigen"):
        assert _multiview._kernel_views(Ps, xs, method)[2].size == 0
        with use_kernel(True):
            fast = triangulate_views(Ps, xs, method=method)  # type: ignore[arg-type]
        with use_kernel(False):
            slow = triangulate_views(Ps, xs, method=method)  # type: ignore[arg-type]
        assert fast.valid.all()
        np.testing.assert_array_equal(fast.valid, slow.valid)
        np.testing.assert_allclose(
            cost(Ps, xs, fast.points_h), cost(Ps, xs, slow.points_h), rtol=1e-9, atol=1e-12
        )
        np.testing.assert_allclose(fast.points, slow.points, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------------------------
# Global minimum: every row against an independent multi-start search
# --------------------------------------------------------------------------------------------


def _rig(
    rng: np.random.Generator, views: int, n: int, baseline: float, outliers: float
) -> tuple[Array, Array, Array]:
    """V cameras about 5 units from a unit ball, scattered by ``baseline``; outliers uniform."""
    X = rng.uniform(-1.0, 1.0, (n, 3))
    direction = rng.standard_normal(3)
    direction /= np.linalg.norm(direction)
    Ps = np.array(
        [
            look_at(5.0 * direction + baseline * rng.standard_normal(3), np.zeros(3), rng)
            for _ in range(views)
        ]
    )
    xs = np.stack([scenes.project(P, X) for P in Ps]) + rng.standard_normal((views, n, 2))
    wild = rng.random((views, n)) < outliers
    xs[wild] = rng.uniform(0.0, 640.0, (int(wild.sum()), 2))
    xs[rng.random((views, n)) < 0.2] = np.nan
    return Ps, xs, np.hstack([X, np.ones((n, 1))])


@pytest.mark.skipif(not _accel.built(), reason="the compiled kernel is not built")
def test_rows_whose_dlt_the_kernel_does_not_certify_are_solved_from_an_svd_as_numpy_would() -> None:
    # A short baseline: rows with a wrong match where the DLT's two smallest singular values
    # come close, so that its certificate does not hold.
    Ps, xs, _ = _rig(np.random.default_rng(64), 4, 2500, 0.02, 0.1)
    rows = _multiview._kernel_views(Ps, xs, "linear_eigen")[2]
    assert rows.size >= 10
    sub = np.ascontiguousarray(xs[:, rows])
    seen = np.asarray(np.isfinite(sub).all(axis=2), dtype=bool)
    dlt = _linear.linear_eigen_views(Ps, sub, seen, svd=True)
    left = _multiview._kernel_views(Ps, sub, "optimal", dlt)[2]
    assert left.size <= rows.size // 2  # the kernel finishes most of them from the SVD's DLT
    ours, ours_converged = _multiview._uncertified(Ps, sub, seen)
    numpy_X, numpy_converged = _multiview._optimal(Ps, sub, seen, svd=True)
    np.testing.assert_array_equal(ours_converged, numpy_converged)
    c_ours, c_numpy = cost(Ps, sub, ours), cost(Ps, sub, numpy_X)
    np.testing.assert_array_equal(np.isfinite(c_ours), np.isfinite(c_numpy))
    finite = np.isfinite(c_ours)
    np.testing.assert_allclose(c_ours[finite], c_numpy[finite], rtol=1e-12, atol=1e-12)


@pytest.mark.skipif(not _accel.built(), reason="the compiled kernel is not built")
def test_uncertified_rows_are_solved_with_the_epipole_table_of_their_frame(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Conditioned in the frames of those few rows, the rig's table would move there and back
    # every frame of a stream: the frame's one table serves both kernel calls.
    Ps, xs, _ = _rig(np.random.default_rng(64), 4, 2500, 0.02, 0.1)
    assert _multiview._kernel_views(Ps, xs, "optimal")[2].size >= 10
    tables: list[tuple[object, ...]] = []
    real = _multiview._epipoles

    def spy(rig: bytes, V: int, frames: tuple[tuple[float, ...], ...]) -> Array:
        tables.append(frames)
        return real(rig, V, frames)

    monkeypatch.setattr(_multiview, "_epipoles", spy)
    result = triangulate_views(Ps, xs)
    assert len(tables) == 1
    monkeypatch.setattr(_multiview, "_epipoles", real)
    np.testing.assert_array_equal(result.points_h, triangulate_views(Ps, xs).points_h)
    seen = np.asarray(np.isfinite(xs).all(axis=2), dtype=bool)
    numpy_X, _ = _multiview._optimal(Ps, xs, seen)
    ours, theirs = cost(Ps, xs, result.points_h), cost(Ps, xs, numpy_X)
    finite = np.isfinite(theirs)
    assert (ours[finite] <= theirs[finite] * (1 + 1e-9) + 1e-9).all()


#: Allowed excess of a row's cost over the brute force's minimum: relative, and absolute (px^2).
GLOBAL_RTOL = 1e-9
GLOBAL_ATOL = 1e-9


@pytest.mark.parametrize(
    ("views", "baseline", "n"),
    [(3, 2.0, 2500), (3, 0.05, 2500), (4, 2.0, 2500), (4, 0.02, 2500), (8, 2.0, 1500),
     (12, 0.05, 1000)],
    ids=["3-wide", "3-short", "4-wide", "4-short", "8-wide", "12-short"],
)  # fmt: skip
def test_optimal_is_the_global_minimum_of_every_row(views: int, baseline: float, n: int) -> None:
    # 2,500 rows per rig of 3 and 4 cameras, 10,000 in all; 10% outlying observations, 20%
    # missing. On 8 and 12 cameras most outlying rows are seen by more than
    # MULTI_START_ALL_PAIRS views: searched from each view's widest pair, not from every pair.
    Ps, xs, X = _rig(np.random.default_rng(60 + views), views, n, baseline, 0.1)
    result = triangulate_views(Ps, xs)
    search = multiview_minimum(Ps, xs, starts=X[None])
    rows = np.isfinite(search.cost)
    assert rows.sum() > 0.8 * n
    ours = cost(Ps, xs[:, rows], result.points_h[rows])
    excess = ours - search.cost[rows] * (1.0 + GLOBAL_RTOL) - GLOBAL_ATOL
    assert excess.max() <= 0.0, f"{int((excess > 0).sum())} rows above the search's minimum"
    assert result.converged[rows].mean() > 0.99
    seen = np.isfinite(xs[:, rows, 0]).sum(0)
    outlying = ~(ours <= _multiview.MULTI_START_COST * seen)
    if views > _multiview.MULTI_START_ALL_PAIRS:
        assert (outlying & (seen > _multiview.MULTI_START_ALL_PAIRS)).sum() > 0.2 * n
    elif _accel.built():
        # The kernel searches the outlier rows from every start itself; numpy takes only the
        # rows where a pair's Polynomial fast path or the DLT's certificate gives way.
        left = _multiview._kernel_views(Ps, xs, "optimal")[2]
        assert outlying.sum() > 200 and left.size <= 0.3 * outlying.sum()
