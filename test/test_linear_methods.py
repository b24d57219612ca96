"""Tests of the non-polynomial two-view methods (Hartley & Sturm 1997, sections 5.1-5.3).

Sections: smoke and shapes, exceptions, accuracy on seeded scenes, agreement with references
(``cv2.triangulatePoints``, ``np.linalg.svd``, ``np.linalg.lstsq``), invariance under changes of
frame, the iterative methods' convergence, and named regressions.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.typing import NDArray

from tri_node.data import scenes
from tri_node.triangulation import Method, _linear, triangulate

Array = NDArray[np.float64]
SceneMaker = Callable[[np.random.Generator], scenes.Scene]

TWO_VIEW = ("linear_eigen", "linear_ls", "midpoint")
ITERATIVE = ("iterative_eigen", "iterative_ls")
ALL = TWO_VIEW + ITERATIVE


def run(method: str, P0: Array, P1: Array, x0: Array, x1: Array) -> Array:
    """Call one of the module's solvers and return the (N, 4) points only."""
    out = getattr(_linear, method)(P0, P1, np.asarray(x0), np.asarray(x1))
    return np.asarray(out[0] if method in ITERATIVE else out, dtype=np.float64)


def euclidean(X: Array) -> Array:
    return X[:, :3] / X[:, 3:]


def equations(P0: Array, P1: Array, x0: Array, x1: Array) -> Array:
    """Write out the 4x4 matrices of eq. 8 independently of the module, shape (N, 4, 4)."""
    rows = []
    for P, x in ((P0, x0), (P1, x1)):
        rows.append(x[:, 0, None] * P[2] - P[0])
        rows.append(x[:, 1, None] * P[2] - P[1])
    return np.stack(rows, axis=1)


def projective_distance(X: Array, Y: Array) -> Array:
    """``min(|x - y|, |x + y|)`` of unit rows: stable for tiny angles."""
    Xn = X / np.linalg.norm(X, axis=1, keepdims=True)
    Yn = Y / np.linalg.norm(Y, axis=1, keepdims=True)
    dist = np.minimum(np.linalg.norm(Xn - Yn, axis=1), np.linalg.norm(Xn + Yn, axis=1))
    return np.asarray(dist, dtype=np.float64)


def assert_smallest_singular_vector(A: Array, X: Array, tol: float = 1e-9) -> None:
    """Every row of X is the smallest right singular vector of its A, as SVD determines it.

    Where the SVD determines that vector to better than ``tol / 30`` (first-order error
    ``eps s1 / (s3 - s4)``), X must agree with it to ``tol``. Where it does not (``s3 ~ s4``),
    no answer is better than another to that precision; X must then still minimise ``|A x|``
    up to rounding.
    """
    _, s, Vt = np.linalg.svd(A)
    eps = np.finfo(np.float64).eps
    determined = eps * s[:, 0] / (s[:, 2] - s[:, 3]) <= tol / 30.0
    dist = projective_distance(X, Vt[:, 3])
    assert np.all(dist[determined] <= tol), dist[determined].max()
    Xn = X / np.linalg.norm(X, axis=1, keepdims=True)
    residual = np.linalg.norm(np.einsum("nij,nj->ni", A, Xn), axis=1)
    assert np.all(residual <= s[:, 3] + 1e-12 * s[:, 0])


@pytest.fixture
def generic() -> scenes.Scene:
    return scenes.random_pose(np.random.default_rng(11), n=200, sigma=1.0)


# --------------------------------------------------------------------------------------------
# Smoke and shapes
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ALL)
def test_smoke_generic_scene(method: str, generic: scenes.Scene) -> None:
    X = run(method, generic.P0, generic.P1, generic.x0, generic.x1)
    assert X.shape == (generic.n, 4)
    assert X.dtype == np.float64
    assert np.isfinite(X).all()
    # Noise of 1 px: every point lands close to the truth (the scene spans ~1 unit at 3-8).
    assert np.median(np.linalg.norm(euclidean(X) - generic.X, axis=1)) < 0.05


@pytest.mark.parametrize("method", ALL)
@pytest.mark.parametrize("n", [0, 1])
def test_shapes_tiny_batches(method: str, n: int, generic: scenes.Scene) -> None:
    out = getattr(_linear, method)(generic.P0, generic.P1, generic.x0[:n], generic.x1[:n])
    if method in ITERATIVE:
        X, converged = out
        assert converged.shape == (n,)
        assert converged.dtype == np.bool_
        assert converged.all()
    else:
        X = out
    assert X.shape == (n, 4)
    if n:
        expected = run(method, generic.P0, generic.P1, generic.x0, generic.x1)[:1]
        np.testing.assert_allclose(X, expected, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("method", ["linear_eigen", "iterative_eigen"])
def test_eigen_methods_return_unit_vectors_with_nonnegative_w(
    method: str, generic: scenes.Scene
) -> None:
    X = run(method, generic.P0, generic.P1, generic.x0, generic.x1)
    np.testing.assert_allclose(np.linalg.norm(X, axis=1), 1.0, rtol=1e-14)
    assert np.all(X[:, 3] >= 0)


@pytest.mark.parametrize("method", ["linear_ls", "iterative_ls", "midpoint"])
def test_affine_methods_return_last_coordinate_one(method: str, generic: scenes.Scene) -> None:
    X = run(method, generic.P0, generic.P1, generic.x0, generic.x1)
    assert np.all(X[:, 3] == 1.0)


@pytest.mark.parametrize("n", [1, 5000, 2 * _linear.CHUNK + 3])
def test_linear_eigen_blocks_do_not_change_the_answer(n: int) -> None:
    scene = scenes.random_pose(np.random.default_rng(5), n=n, sigma=2.0)
    whole = _linear.linear_eigen(scene.P0, scene.P1, scene.x0, scene.x1)
    pieces = np.concatenate(
        [
            _linear.linear_eigen(scene.P0, scene.P1, scene.x0[i : i + 7], scene.x1[i : i + 7])
            for i in range(0, min(n, 70), 7)
        ]
    )
    np.testing.assert_allclose(whole[: pieces.shape[0]], pieces, rtol=0, atol=1e-13)


# --------------------------------------------------------------------------------------------
# Exceptions
# --------------------------------------------------------------------------------------------


def test_midpoint_rejects_camera_with_centre_at_infinity(generic: scenes.Scene) -> None:
    affine_camera = np.array([[700.0, 0, 0, 10], [0, 700.0, 0, 20], [0, 0, 0, 1]])
    with pytest.raises(ValueError, match=r"P1\[:, :3\] has singular values"):
        _linear.midpoint(generic.P0, affine_camera, generic.x0, generic.x1)
    with pytest.raises(ValueError, match=r"P0\[:, :3\]"):
        _linear.midpoint(affine_camera, generic.P1, generic.x0[:0], generic.x1[:0])


@pytest.mark.parametrize("method", ITERATIVE)
@pytest.mark.parametrize("bad", [-1, 2.5, True])
def test_iterative_rejects_bad_max_iter(method: str, bad: object, generic: scenes.Scene) -> None:
    with pytest.raises(ValueError, match="max_iter must be a non-negative integer"):
        getattr(_linear, method)(generic.P0, generic.P1, generic.x0, generic.x1, max_iter=bad)


# --------------------------------------------------------------------------------------------
# Accuracy
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ALL)
@pytest.mark.parametrize(
    "make",
    [
        lambda rng: scenes.random_pose(rng, n=100, sigma=0.0),
        lambda rng: scenes.configuration_1(rng, n=100, sigma=0.0),
        lambda rng: scenes.configuration_2(rng, n=100, sigma=0.0),
        lambda rng: scenes.rectified(rng, n=100, sigma=0.0),
    ],
    ids=["random_pose", "configuration_1", "configuration_2", "rectified"],
)
def test_exact_data_gives_the_true_points(method: str, make: SceneMaker) -> None:
    scene = make(np.random.default_rng(3))
    X = run(method, scene.P0, scene.P1, scene.x0, scene.x1)
    scale = np.linalg.norm(scene.X, axis=1).max()
    np.testing.assert_allclose(euclidean(X), scene.X, rtol=0, atol=1e-9 * scale)


def test_iterative_methods_reach_polynomial_accuracy_on_the_paper_near_points() -> None:
    # Graph 3 of the paper: in 2D error the iterative methods are almost indistinguishable
    # from the Polynomial method, while the linear methods and Midpoint are far worse.
    scene = scenes.configuration_1(np.random.default_rng(8), n=400, sigma=5.0)
    methods: tuple[Method, ...] = (
        "polynomial",
        "linear_eigen",
        "linear_ls",
        "midpoint",
        "iterative_eigen",
        "iterative_ls",
    )
    median: dict[str, float] = {}
    for method in methods:
        result = triangulate(scene.P0, scene.P1, scene.x0, scene.x1, method=method)
        median[method] = float(np.median(result.reprojection_error))
    for name in ITERATIVE:
        assert median[name] <= 1.05 * median["polynomial"]
    for name in TWO_VIEW:
        assert median[name] >= 2.0 * median["polynomial"]


# --------------------------------------------------------------------------------------------
# Agreement with reference implementations
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make",
    [
        lambda rng: scenes.random_pose(rng, n=300, sigma=1.0),
        lambda rng: scenes.random_pose(rng, n=300, sigma=10.0),
        lambda rng: scenes.configuration_1(rng, n=300, sigma=2.0),
        lambda rng: scenes.configuration_2(rng, n=300, sigma=2.0),
        lambda rng: scenes.rectified(rng, n=300, sigma=1.0, distance=40.0),
    ],
    ids=["random_pose", "random_pose_10px", "configuration_1", "configuration_2", "far"],
)
def test_linear_eigen_equals_opencv_up_to_scale(make: SceneMaker) -> None:
    scene = make(np.random.default_rng(21))
    X = _linear.linear_eigen(scene.P0, scene.P1, scene.x0, scene.x1)
    reference = cv2.triangulatePoints(
        scene.P0, scene.P1, np.ascontiguousarray(scene.x0.T), np.ascontiguousarray(scene.x1.T)
    ).T
    assert np.max(projective_distance(X, np.asarray(reference, dtype=np.float64))) <= 1e-9


@pytest.mark.parametrize("sigma", [0.0, 1.0, 10.0])
@pytest.mark.parametrize(
    "make",
    [
        lambda rng, s: scenes.configuration_1(rng, n=2000, sigma=s),
        lambda rng, s: scenes.configuration_1(rng, n=2000, sigma=s, distance=0.55),
        lambda rng, s: scenes.random_pose(rng, n=2000, sigma=s),
    ],
    ids=["near", "far", "random_pose"],
)
def test_linear_eigen_equals_svd(
    sigma: float, make: Callable[[np.random.Generator, float], scenes.Scene]
) -> None:
    # Configuration 1 with 10 px noise makes s4 / s3 reach 0.99: nearly degenerate rows.
    scene = make(np.random.default_rng(4), sigma)
    X = _linear.linear_eigen(scene.P0, scene.P1, scene.x0, scene.x1)
    assert_smallest_singular_vector(equations(scene.P0, scene.P1, scene.x0, scene.x1), X)


def test_linear_eigen_equals_svd_on_random_matrices() -> None:
    rng = np.random.default_rng(9)
    P0, P1 = rng.standard_normal((2, 3, 4))
    x0, x1 = rng.standard_normal((2, 3000, 2)) * rng.choice([1e-3, 1.0, 1e3], size=(2, 3000, 1))
    X = _linear.linear_eigen(P0, P1, x0, x1)
    assert_smallest_singular_vector(equations(P0, P1, x0, x1), X)


def _matrices_with_singular_values(rng: np.random.Generator, s: Array) -> Array:
    """Random (n, 4, 4) matrices ``U diag(s_k) V^T`` with Haar-random U, V."""
    n = s.shape[0]
    U = np.linalg.qr(rng.standard_normal((n, 4, 4)))[0]
    V = np.linalg.qr(rng.standard_normal((n, 4, 4)))[0]
    return np.asarray(np.einsum("nij,nj,nkj->nik", U, s, V), dtype=np.float64)


def test_fast_path_certificate_is_never_wrong() -> None:
    # Singular values from benign to s3 == s4 exactly; the certificate must reject every row
    # whose fast answer would differ from the SVD, and accept the benign ones.
    rng = np.random.default_rng(17)
    n = 4000
    gap = 10.0 ** rng.uniform(-14, 0, n)
    s4 = 10.0 ** rng.uniform(-16, -2, n)
    s = np.stack([np.full(n, 1.0), np.full(n, 0.5), s4 + 0.4 * gap, s4], axis=1)
    s[:50, 2] = s[:50, 3]  # exactly degenerate
    A = _matrices_with_singular_values(rng, s)
    X, certified = _linear._fast_null_vectors(np.ascontiguousarray(A.transpose(1, 2, 0)))
    _, _, Vt = np.linalg.svd(A)
    dist = projective_distance(X.T, Vt[:, 3])
    assert np.all(dist[certified] <= 1e-9)
    benign = (s[:, 2] - s[:, 3]) > 1e-3
    assert certified[benign].all()
    assert not certified[:50].any()


def test_uncertified_rows_fall_back_to_svd() -> None:
    # x0 and x1 at the epipoles: the two rays coincide and A has rank 2, so the fast path
    # cannot certify anything; the answer is the SVD's, a unit vector with A X = 0.
    scene = scenes.configuration_1(np.random.default_rng(2), n=4, sigma=0.0)
    x0 = np.zeros((4, 2))
    x1 = np.zeros((4, 2))
    A = equations(scene.P0, scene.P1, x0, x1)
    assert np.linalg.matrix_rank(A[0]) == 2
    X = _linear.linear_eigen(scene.P0, scene.P1, x0, x1)
    np.testing.assert_allclose(np.linalg.norm(X, axis=1), 1.0)
    assert np.abs(np.einsum("nij,nj->ni", A, X)).max() <= 1e-12 * np.abs(A).max()
    svd = np.linalg.svd(A)[2][:, 3]
    assert np.max(projective_distance(X, svd)) <= 1e-15


@pytest.mark.parametrize("sigma", [0.5, 5.0])
def test_linear_ls_equals_lstsq(sigma: float) -> None:
    scene = scenes.random_pose(np.random.default_rng(6), n=50, sigma=sigma)
    X = _linear.linear_ls(scene.P0, scene.P1, scene.x0, scene.x1)
    A = equations(scene.P0, scene.P1, scene.x0, scene.x1)
    for k in range(scene.n):
        ref = np.linalg.lstsq(A[k, :, :3], -A[k, :, 3], rcond=None)[0]
        np.testing.assert_allclose(X[k, :3], ref, rtol=1e-10)


def test_midpoint_is_the_midpoint_of_the_common_perpendicular(generic: scenes.Scene) -> None:
    X = euclidean(_linear.midpoint(generic.P0, generic.P1, generic.x0, generic.x1))
    c0, c1 = scenes.camera_centre(generic.P0), scenes.camera_centre(generic.P1)
    d0 = np.c_[generic.x0, np.ones(generic.n)] @ np.linalg.inv(generic.P0[:, :3]).T
    d1 = np.c_[generic.x1, np.ones(generic.n)] @ np.linalg.inv(generic.P1[:, :3]).T
    for k in range(generic.n):
        # Independent: the closest points solve the 3x2 least-squares problem of section 5.3.
        coef = np.linalg.lstsq(np.c_[d0[k], -d1[k]], c1 - c0, rcond=None)[0]
        p0, p1 = c0 + coef[0] * d0[k], c1 + coef[1] * d1[k]
        np.testing.assert_allclose(X[k], 0.5 * (p0 + p1), rtol=1e-10)
        # The segment p0 p1 is perpendicular to both rays.
        assert abs(np.dot(p1 - p0, d0[k])) <= 1e-9 * np.linalg.norm(d0[k])
        assert abs(np.dot(p1 - p0, d1[k])) <= 1e-9 * np.linalg.norm(d1[k])


# --------------------------------------------------------------------------------------------
# Invariance under changes of frame (section 5.1 discussion, Graph 8)
# --------------------------------------------------------------------------------------------


def _in_frame(method: str, scene: scenes.Scene, H: Array) -> Array:
    """Triangulate with cameras ``P H^-1`` and map the answer back by ``H^-1``."""
    P0, P1 = scenes.transform_cameras(scene.P0, scene.P1, H)
    X = run(method, P0, P1, scene.x0, scene.x1)
    return np.asarray(X @ np.linalg.inv(H).T, dtype=np.float64)


@pytest.mark.parametrize("method", ["linear_ls", "iterative_ls"])
@given(seed=st.integers(0, 2**32 - 1))
def test_ls_methods_are_affine_invariant(method: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    scene = scenes.random_pose(rng, n=20, sigma=1.0)
    H = scenes.random_projective_frame(rng, affine=True)
    X = run(method, scene.P0, scene.P1, scene.x0, scene.x1)
    Y = _in_frame(method, scene, H)
    np.testing.assert_allclose(euclidean(Y), euclidean(X), rtol=1e-9, atol=0)


@pytest.mark.parametrize("method", ["linear_eigen", "midpoint"])
def test_eigen_and_midpoint_are_not_affine_invariant(method: str) -> None:
    # The paper's affine normalisation P0 -> (I | 0) (section 6) is a strong distortion.
    scene = scenes.configuration_1(np.random.default_rng(12), n=200, sigma=2.0)
    H = scenes.affine_normalizing_frame(scene.P0)
    X = euclidean(run(method, scene.P0, scene.P1, scene.x0, scene.x1))
    Y = euclidean(_in_frame(method, scene, H))
    relative = np.linalg.norm(X - Y, axis=1) / np.linalg.norm(X, axis=1)
    assert np.median(relative) > 1e-3
    # ... whereas Linear-LS, on the same data and frame, is unchanged.
    X_ls = euclidean(run("linear_ls", scene.P0, scene.P1, scene.x0, scene.x1))
    Y_ls = euclidean(_in_frame("linear_ls", scene, H))
    np.testing.assert_allclose(Y_ls, X_ls, rtol=1e-9)


def test_linear_ls_is_not_projective_invariant() -> None:
    scene = scenes.random_pose(np.random.default_rng(13), n=200, sigma=2.0)
    H = scenes.random_projective_frame(np.random.default_rng(14))
    X = euclidean(run("linear_ls", scene.P0, scene.P1, scene.x0, scene.x1))
    Y = euclidean(_in_frame("linear_ls", scene, H))
    assert np.median(np.linalg.norm(X - Y, axis=1) / np.linalg.norm(X, axis=1)) > 1e-5


def test_linear_eigen_is_invariant_to_a_common_scale_of_the_cameras(
    generic: scenes.Scene,
) -> None:
    X = _linear.linear_eigen(generic.P0, generic.P1, generic.x0, generic.x1)
    Y = _linear.linear_eigen(1e-3 * generic.P0, 1e-3 * generic.P1, generic.x0, generic.x1)
    Z = _linear.linear_eigen(generic.P0, 1e-3 * generic.P1, generic.x0, generic.x1)
    assert np.max(projective_distance(X, Y)) <= 1e-12
    assert np.median(projective_distance(X, Z)) > 1e-6  # relative scale reweights the views


# --------------------------------------------------------------------------------------------
# Iterative methods (section 5.2)
# --------------------------------------------------------------------------------------------


def _resolve(
    method: str, P0: Array, P1: Array, x0: Array, x1: Array, X: Array
) -> tuple[Array, Array]:
    """Re-solve once with the weights ``1 / w_k`` that X itself induces.

    Returns the new points and the relative change of the weight ratio ``|w1 / w0|`` between X
    and them (0 for an exact fixed point of the section 5.2 iteration).
    """
    w = np.abs(np.stack((X @ P0[2], X @ P1[2])))
    weights = (1.0 / w) / (1.0 / w).max(axis=0)
    Ps, xs = np.stack((P0, P1)), np.stack((x0, x1))
    if method == "iterative_eigen":
        again = _linear._null_vectors(Ps, xs, weights)
    else:
        again = _linear._ls_rows(Ps, xs, weights)
    ratio = w[1] / w[0]
    ratio_again = np.abs((again @ P1[2]) / (again @ P0[2]))
    return again, np.abs(ratio_again - ratio) / ratio_again


def _is_fixed_point(
    method: str, P0: Array, P1: Array, x0: Array, x1: Array, X: Array
) -> NDArray[np.bool_]:
    """Tell where re-solving with X's own weights gives X back (1e-8) and the same weights."""
    again, change = _resolve(method, P0, P1, x0, x1, X)
    return (projective_distance(again, X) <= 1e-8) & (change <= 10 * _linear.ITERATIVE_RTOL)


@pytest.mark.parametrize("method", ITERATIVE)
def test_iteration_zero_is_the_linear_method(method: str, generic: scenes.Scene) -> None:
    X, _ = getattr(_linear, method)(generic.P0, generic.P1, generic.x0, generic.x1, max_iter=0)
    linear = run(method.replace("iterative", "linear"), *_cams(generic))
    np.testing.assert_array_equal(X, linear)


def _cams(scene: scenes.Scene) -> tuple[Array, Array, Array, Array]:
    return scene.P0, scene.P1, np.asarray(scene.x0), np.asarray(scene.x1)


@pytest.mark.parametrize("method", ITERATIVE)
def test_iterative_converges_to_fixed_points_on_a_generic_scene(
    method: str, generic: scenes.Scene
) -> None:
    X, converged = getattr(_linear, method)(*_cams(generic))
    assert converged.all()
    assert _is_fixed_point(method, *_cams(generic), X).all()
    # The fixed point weighs the equations by depth: it beats the linear method in 2D error.
    linear = run(method.replace("iterative", "linear"), *_cams(generic))

    def rms(Y: Array) -> float:
        return float(
            np.median(triangulate_error(generic.P0, generic.P1, generic.x0, generic.x1, Y))
        )

    assert rms(X) < rms(linear)


def triangulate_error(P0: Array, P1: Array, x0: Array, x1: Array, X: Array) -> Array:
    """Squared reprojection error of eq. 2, summed over both images (pixels squared)."""
    total = np.zeros(X.shape[0])
    for P, x in ((P0, x0), (P1, x1)):
        y = X @ P.T
        total += np.sum((y[:, :2] / y[:, 2:] - x) ** 2, axis=1)
    return total


def test_iterative_eigen_reports_nonconvergence_near_the_epipoles() -> None:
    # The paper's hard case: Configuration 1, near points, 10 px noise, in the frame where
    # P0 = (I | 0) (section 6). Iterative-Eigen fails to converge within 10 iterations for a
    # fraction of the points and must say so; every point it calls converged is a genuine fixed
    # point of the reweighting.
    scene = scenes.configuration_1(np.random.default_rng(1), n=400, sigma=10.0)
    P0, P1 = scenes.transform_cameras(scene.P0, scene.P1, scenes.affine_normalizing_frame(scene.P0))
    X, converged = _linear.iterative_eigen(P0, P1, scene.x0, scene.x1)
    assert 0.02 < np.mean(~converged) < 0.5
    assert _is_fixed_point("iterative_eigen", P0, P1, scene.x0, scene.x1, X)[converged].all()
    # Some are slow, but some never settle (cycles, divergence): 100 iterations do not help.
    _, long_run = _linear.iterative_eigen(P0, P1, scene.x0, scene.x1, max_iter=100)
    assert np.all(long_run[converged])
    assert np.mean(~long_run) > 0.01
    # The non-converged rows are reported as such: their weights were still moving.
    _, change = _resolve("iterative_eigen", P0, P1, scene.x0, scene.x1, X)
    assert np.median(change[~converged]) > 100 * _linear.ITERATIVE_RTOL


def test_triangulate_backs_up_nonconverged_rows_with_polynomial() -> None:
    scene = scenes.configuration_1(np.random.default_rng(1), n=400, sigma=10.0)
    P0, P1 = scenes.transform_cameras(scene.P0, scene.P1, scenes.affine_normalizing_frame(scene.P0))
    iterative = triangulate(P0, P1, scene.x0, scene.x1, method="iterative_eigen")
    polynomial = triangulate(P0, P1, scene.x0, scene.x1, method="polynomial")
    bad = ~iterative.converged
    assert bad.any()
    np.testing.assert_allclose(iterative.points[bad], polynomial.points[bad], rtol=1e-9)


@pytest.mark.parametrize("method", ITERATIVE)
def test_more_iterations_never_unconverge(method: str) -> None:
    scene = scenes.configuration_1(np.random.default_rng(4), n=300, sigma=8.0, distance=0.55)
    P0, P1 = scenes.transform_cameras(scene.P0, scene.P1, scenes.affine_normalizing_frame(scene.P0))
    _, few = getattr(_linear, method)(P0, P1, scene.x0, scene.x1, max_iter=2)
    _, many = getattr(_linear, method)(P0, P1, scene.x0, scene.x1, max_iter=10)
    assert np.all(many[few])
    assert many.sum() >= few.sum()


# --------------------------------------------------------------------------------------------
# Named regressions
# --------------------------------------------------------------------------------------------


def test_regression_linear_ls_point_at_infinity_is_nan() -> None:
    # Parallel rays (a point at infinity): the 4x3 system is rank deficient.
    scene = scenes.rectified(np.random.default_rng(0), n=3, sigma=0.0)
    x = np.array([[100.0, 50.0], [-30.0, 20.0], [0.0, 0.0]])
    X = _linear.linear_ls(scene.P0, scene.P1, x, x)  # zero disparity
    assert np.isnan(X).all()
    M = _linear.midpoint(scene.P0, scene.P1, x, x)
    assert np.isnan(M).all()
    E = _linear.linear_eigen(scene.P0, scene.P1, x, x)
    assert np.abs(E[:, 3]).max() <= 1e-12  # Linear-Eigen returns the point at infinity


def test_regression_huge_coordinates_still_match_svd() -> None:
    # Cofactors of A grow like |A|^3 and the start matrix like |A|^6; at pixel-unit cameras
    # scaled by 1e40 they overflow, the certificate fails and the SVD answers.
    scene = scenes.random_pose(np.random.default_rng(3), n=20, sigma=1.0)
    X = _linear.linear_eigen(1e40 * scene.P0, 1e40 * scene.P1, scene.x0, scene.x1)
    reference = _linear.linear_eigen(scene.P0, scene.P1, scene.x0, scene.x1)
    assert np.isfinite(X).all()
    assert np.max(projective_distance(X, reference)) <= 1e-12


def test_regression_iterative_ls_at_infinity_is_unconverged_not_an_error() -> None:
    # Zero disparity in a rectified pair: Linear-LS has no finite solution, so there is no
    # weight to iterate with; the row must come back NaN and unconverged.
    scene = scenes.rectified(np.random.default_rng(0), n=2, sigma=0.0)
    x = np.array([[100.0, 50.0], [-30.0, 20.0]])
    X, converged = _linear.iterative_ls(scene.P0, scene.P1, x, x)
    assert np.isnan(X).all()
    assert not converged.any()
    # Iterative-Eigen handles the same rows: the point at infinity has finite weights.
    X, converged = _linear.iterative_eigen(scene.P0, scene.P1, x, x)
    assert converged.all()
    assert np.abs(X[:, 3]).max() <= 1e-12


def test_regression_weight_ratio_undefined_on_a_principal_plane() -> None:
    P = np.hstack([np.eye(3), np.zeros((3, 1))])
    Ps = np.stack((P, P))
    X = np.array([[1.0, 2.0, 0.0, 1.0], [1.0, 2.0, 3.0, 1.0]])  # first row has w = 0
    ratio = _linear._weight_ratio(Ps, X)
    assert np.isnan(ratio[0])
    assert ratio[1] == 1.0
