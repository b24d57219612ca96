"""Edge cases that two-view triangulation code often gets wrong, one named test each.

Each optimality check compares against the independent brute force of ``brute_force.py`` with
the tolerance of ``test_optimality.py`` (1e-9 relative plus the float64 rounding allowance).
"""

from __future__ import annotations

from fractions import Fraction

import cv2
import numpy as np
import pytest
from brute_force import (
    BruteForce,
    CostKind,
    brute_force_correct,
    cost_of,
    epipolar_residual,
    reference_fundamental,
    rounding_allowance,
)
from numpy.typing import NDArray

from tri_node.data import scenes
from tri_node.triangulation import METHODS, correct_matches, triangulate

FloatArray = NDArray[np.float64]
COSTS: tuple[CostKind, ...] = ("l2", "l1")


def _assert_optimal(F: FloatArray, x0: FloatArray, x1: FloatArray, cost: CostKind) -> BruteForce:
    kind: CostKind = cost
    ref = brute_force_correct(F, x0, x1, cost=kind)
    x0_hat, x1_hat = correct_matches(F, x0, x1, cost=cost)
    got = cost_of(F, x0, x1, x0_hat, x1_hat, cost=kind)
    tol = ref.cost * 1e-9 + 1e-18 + rounding_allowance(ref.cost, x0, x1, cost=kind)
    bad = np.flatnonzero(~(got - ref.cost <= tol))
    assert bad.size == 0, [
        (x0[i].tolist(), x1[i].tolist(), float(ref.cost[i]), float(got[i])) for i in bad[:5]
    ]
    assert np.all(epipolar_residual(F, x0_hat, x1_hat) <= 1e-10)
    return ref


def _canonical_f(a: float, b: float, c: float, d: float, f: float, fp: float) -> FloatArray:
    """Build the paper's eq. 4: points at the origin, epipoles (1, 0, f) and (1, 0, f')."""
    return np.array(
        [[f * fp * d, -fp * c, -fp * d], [-f * b, a, b], [-f * d, c, d]], dtype=np.float64
    )


def _rigid(rng: np.random.Generator) -> FloatArray:
    """Draw a random rotation plus translation of the image plane (3x3, pixels)."""
    ang = rng.uniform(-np.pi, np.pi)
    T = np.eye(3)
    T[:2, :2] = [[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]]
    T[:2, 2] = rng.uniform(-400.0, 400.0, 2)
    return T


def _moved(
    F: FloatArray, rng: np.random.Generator, count: int
) -> list[tuple[FloatArray, FloatArray, FloatArray]]:
    """Move the origin-origin problem of ``F`` by ``count`` random rigid image motions."""
    out = []
    for _ in range(count):
        T0, T1 = _rigid(rng), _rigid(rng)
        Fm = np.linalg.inv(T1).T @ F @ np.linalg.inv(T0)
        out.append((Fm / np.linalg.norm(Fm), T0[:2, 2][None, :], T1[:2, 2][None, :]))
    return out


# --------------------------------------------------------------------------------------------
# Where the optimum is awkward for the parametrisation
# --------------------------------------------------------------------------------------------


def test_optimum_at_t_infinity_is_found() -> None:
    """Eq. 4 with a = 1, b = 0, c = 0, d = 2, f = 1, f' = 0: s(t) > s(inf) = 1 for finite t.

    The optimal line of image 0 is the one through the epipole and the parametrisation's point
    at infinity (u = 1/f); the degree-6 coefficient vanishes there too (c = 0).
    """
    F = _canonical_f(1.0, 0.0, 0.0, 2.0, 1.0, 0.0)
    origin = np.zeros((1, 2))
    x0_hat, x1_hat = correct_matches(F, origin, origin)
    np.testing.assert_allclose(x0_hat, [[1.0, 0.0]], atol=1e-9)
    np.testing.assert_allclose(x1_hat, [[0.0, 0.0]], atol=1e-9)
    ref = _assert_optimal(F, origin, origin, "l2")
    assert ref.cost[0] == pytest.approx(1.0, abs=1e-12)
    rng = np.random.default_rng(11)
    for Fm, x0, x1 in _moved(F, rng, 20):
        for cost in COSTS:
            ref = _assert_optimal(Fm, x0, x1, cost)
            if cost == "l2":
                assert ref.cost[0] == pytest.approx(1.0, rel=1e-9)


def test_optimum_at_t_infinity_where_opencv_fails(capsys: pytest.CaptureFixture[str]) -> None:
    """Same case after rigid motions; OpenCV's answer is shown, not asserted."""
    F = _canonical_f(1.0, 0.0, 0.0, 2.0, 1.0, 0.0)
    rng = np.random.default_rng(12)
    outcomes = []
    for Fm, x0, x1 in _moved(F, rng, 10):
        _assert_optimal(Fm, x0, x1, "l2")
        try:
            a, b = cv2.correctMatches(Fm, x0[None], x1[None])
            c = cost_of(Fm, x0, x1, a.reshape(1, 2), b.reshape(1, 2))[0]
            outcomes.append("nan" if not np.isfinite(c) else f"{c:.3g}")
        except cv2.error:
            outcomes.append("error")
    with capsys.disabled():
        print(f"\ncv2.correctMatches at t = inf (optimum 1.0): {outcomes}")
    assert len(outcomes) == 10


def test_leading_polynomial_coefficient_zero() -> None:
    """Eq. 4 with a = 0 or c = 0: the t^6 coefficient of eq. 7, -(ad - bc) f^4 a c, vanishes."""
    rng = np.random.default_rng(13)
    for a, b, c, d in ((0.0, 1.0, 1.0, 2.0), (0.0, 3.0, -2.0, 1.0), (2.0, 1.0, 0.0, -1.5)):
        F = _canonical_f(a, b, c, d, 1.0, 0.7)
        for Fm, x0, x1 in _moved(F, rng, 10):
            for cost in COSTS:
                _assert_optimal(Fm, x0, x1, cost)


def test_epipole_at_infinity_rectified_stereo_has_the_closed_form() -> None:
    """Rows are epipolar lines: the optimum moves both points to the mean row."""
    rng = np.random.default_rng(14)
    sc = scenes.rectified(rng, n=300, sigma=3.0)
    F = reference_fundamental(sc.P0, sc.P1)
    x0_hat, x1_hat = correct_matches(F, sc.x0, sc.x1)
    mean_v = 0.5 * (sc.x0[:, 1] + sc.x1[:, 1])
    np.testing.assert_allclose(x0_hat[:, 1], mean_v, atol=1e-9)
    np.testing.assert_allclose(x1_hat[:, 1], mean_v, atol=1e-9)
    np.testing.assert_allclose(x0_hat[:, 0], sc.x0[:, 0], atol=1e-9)
    np.testing.assert_allclose(x1_hat[:, 0], sc.x1[:, 0], atol=1e-9)
    for cost in COSTS:
        _assert_optimal(F, sc.x0, sc.x1, cost)


def test_forward_motion_points_close_to_the_epipoles() -> None:
    """Configuration 1: epipoles at the principal point, points within 1e-6..10 px of it."""
    rng = np.random.default_rng(15)
    sc = scenes.configuration_1(rng, n=200, sigma=1.0)
    F = reference_fundamental(sc.P0, sc.P1)
    radius = 10.0 ** rng.uniform(-6.0, 1.0, (200, 1))
    angle = rng.uniform(0.0, 2.0 * np.pi, (200, 2))
    x0 = radius * np.column_stack([np.cos(angle[:, 0]), np.sin(angle[:, 0])])
    x1 = radius * np.column_stack([np.cos(angle[:, 1]), np.sin(angle[:, 1])])
    for cost in COSTS:
        _assert_optimal(F, x0, x1, cost)


def test_point_exactly_at_one_epipole_costs_nothing() -> None:
    rng = np.random.default_rng(16)
    sc = scenes.random_pose(rng, n=20, sigma=2.0)
    F = reference_fundamental(sc.P0, sc.P1)
    e0 = np.linalg.svd(F)[2][-1]
    e1 = np.linalg.svd(F.T)[2][-1]
    at0 = np.broadcast_to(e0[:2] / e0[2], (20, 2)).copy()
    at1 = np.broadcast_to(e1[:2] / e1[2], (20, 2)).copy()
    for x0, x1 in ((at0, sc.x1), (sc.x0, at1)):
        for cost in COSTS:
            x0_hat, x1_hat = correct_matches(F, x0, x1, cost=cost)
            got = cost_of(F, x0, x1, x0_hat, x1_hat, cost=cost)
            assert np.all(got <= (1e-18 if cost == "l2" else 1e-9)), got


def _conditioning_band(
    F: FloatArray, x0: FloatArray, x1: FloatArray, cost: CostKind, rng: np.random.Generator
) -> FloatArray:
    """Spread of the brute-force optimum over inputs perturbed by a few ulps, shape (N,).

    Near an epipole the float64 inputs fix the optimum only so far: the epipole of F moves by
    about eps * |x| / (sigma_2 / sigma_1) pixels under rounding-level changes of F, and a point
    is itself known to half an ulp, which together turn the direction from the epipole to a point
    within a fraction of a pixel. Both the brute force and the core solve a problem that is
    defined only to within this band.
    """
    costs = [brute_force_correct(F, x0, x1, cost=cost).cost]
    for _ in range(6):
        Fk = F * (1.0 + 4e-16 * rng.standard_normal((3, 3)))
        x0k = x0 + np.spacing(np.abs(x0)) * rng.integers(-1, 2, x0.shape)
        x1k = x1 + np.spacing(np.abs(x1)) * rng.integers(-1, 2, x1.shape)
        costs.append(brute_force_correct(Fk, x0k, x1k, cost=cost).cost)
    stack = np.stack(costs)
    return stack.max(axis=0) - stack.min(axis=0)


def test_points_near_one_or_both_epipoles_match_brute_force() -> None:
    """Points 1e-8 to 1 px from an epipole: optimal to within what the float64 F determines.

    With one point near its epipole the problem stays well conditioned and the plain 1e-9
    tolerance applies. With both near, the optimum is sensitive to rounding-level changes of F
    (measured per case by :func:`_conditioning_band`), and the core must be within that band.
    """
    rng = np.random.default_rng(17)
    sc = scenes.random_pose(rng, n=60, sigma=2.0)
    F = reference_fundamental(sc.P0, sc.P1)
    e0 = np.linalg.svd(F)[2][-1]
    e1 = np.linalg.svd(F.T)[2][-1]
    near0 = e0[:2] / e0[2] + rng.normal(size=(60, 2)) * 10.0 ** rng.uniform(-8, 0, (60, 1))
    near1 = e1[:2] / e1[2] + rng.normal(size=(60, 2)) * 10.0 ** rng.uniform(-8, 0, (60, 1))
    for x0, x1 in ((near0, sc.x1), (sc.x0, near1)):
        for cost in COSTS:
            _assert_optimal(F, x0, x1, cost)
    for cost in COSTS:
        ref = brute_force_correct(F, near0, near1, cost=cost)
        band = _conditioning_band(F, near0, near1, cost, rng)
        x0_hat, x1_hat = correct_matches(F, near0, near1, cost=cost)
        got = cost_of(F, near0, near1, x0_hat, x1_hat, cost=cost)
        tol = ref.cost * 1e-9 + 1e-18 + rounding_allowance(ref.cost, near0, near1, cost=cost)
        assert np.all(got - ref.cost <= tol + 2.0 * band), np.max((got - ref.cost) / (band + tol))
        assert np.all(epipolar_residual(F, x0_hat, x1_hat) <= 1e-10)


def _exact_epipole(P: FloatArray, other: FloatArray) -> FloatArray:
    """Pixel of ``P``'s epipole (the image of ``other``'s centre), to the nearest double, (2,).

    In rational arithmetic on the float64 entries: the centre is the null vector of ``other``
    (its 3 x 3 minors), projected by ``P``. An SVD of F in the test instead puts the "exact"
    epipole hundreds of ulps away, by an amount that depends on the CPU's LAPACK kernels.
    """
    A = [[Fraction(float(v)) for v in row] for row in np.asarray(other)]
    centre = [
        (-1) ** k * _det3([[row[j] for j in range(4) if j != k] for row in A]) for k in range(4)
    ]
    x = [sum(Fraction(float(P[i, j])) * centre[j] for j in range(4)) for i in range(3)]
    return np.array([float(x[0] / x[2]), float(x[1] / x[2])])


def _det3(m: list[list[Fraction]]) -> Fraction:
    return (
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    )


def test_both_points_exactly_at_their_epipoles_are_invalid() -> None:
    """The point lies somewhere on the baseline: undetermined, so not valid."""
    rng = np.random.default_rng(18)
    sc = scenes.random_pose(rng, n=4, sigma=1.0)
    x0 = sc.x0.copy()
    x1 = sc.x1.copy()
    x0[1], x1[1] = _exact_epipole(sc.P0, sc.P1), _exact_epipole(sc.P1, sc.P0)
    res = triangulate(sc.P0, sc.P1, x0, x1)
    assert not res.valid[1]
    assert res.valid[[0, 2, 3]].all()
    assert np.isfinite(res.points[[0, 2, 3]]).all()


# --------------------------------------------------------------------------------------------
# Scale, sign and orientation of F
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scale", [1e-6, 1e-3, 1.0, 1e3, 1e6, -1.0, -1e-6, -1e6])
def test_scale_and_sign_of_f_do_not_change_the_answer(scale: float) -> None:
    rng = np.random.default_rng(19)
    sc = scenes.random_pose(rng, n=200, sigma=2.0)
    F = reference_fundamental(sc.P0, sc.P1)
    for cost in COSTS:
        base = correct_matches(F, sc.x0, sc.x1, cost=cost)
        scaled = correct_matches(scale * F, sc.x0, sc.x1, cost=cost)
        np.testing.assert_allclose(scaled[0], base[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(scaled[1], base[1], rtol=0, atol=1e-9)


def test_opencv_loses_accuracy_when_f_is_small(capsys: pytest.CaptureFixture[str]) -> None:
    """Informative: how cv2.correctMatches' cost moves with the scale of F (not asserted)."""
    rng = np.random.default_rng(20)
    sc = scenes.random_pose(rng, n=200, sigma=2.0)
    F = reference_fundamental(sc.P0, sc.P1)
    ref = brute_force_correct(F, sc.x0, sc.x1)
    rows = []
    for scale in (1e-6, 1e-3, 1.0, 1e3, 1e6):
        try:
            a, b = cv2.correctMatches(scale * F, sc.x0[None], sc.x1[None])
            got = cost_of(F, sc.x0, sc.x1, a.reshape(-1, 2), b.reshape(-1, 2))
            excess = float(np.nanmax((got - ref.cost) / ref.cost))
            rows.append(f"scale {scale:.0e}: max rel excess {excess:.2e}")
        except cv2.error as err:
            rows.append(f"scale {scale:.0e}: cv2.error {str(err).splitlines()[0][:60]}")
        mine = correct_matches(scale * F, sc.x0, sc.x1)
        mine_cost = cost_of(F, sc.x0, sc.x1, mine[0], mine[1])
        assert np.all(mine_cost - ref.cost <= ref.cost * 1e-6 + 1e-12)
    with capsys.disabled():
        print("\ncv2.correctMatches vs brute force by scale of F:\n  " + "\n  ".join(rows))


def test_f_transpose_mixup_is_exposed() -> None:
    """A rotated pose with noise: F with (x0, x1) equals F^T with the images swapped."""
    rng = np.random.default_rng(21)
    sc = scenes.random_pose(rng, n=300, sigma=2.0)
    F = reference_fundamental(sc.P0, sc.P1)
    for cost in COSTS:
        a0, a1 = correct_matches(F, sc.x0, sc.x1, cost=cost)
        b1, b0 = correct_matches(F.T, sc.x1, sc.x0, cost=cost)
        np.testing.assert_allclose(a0, b0, atol=1e-7)
        np.testing.assert_allclose(a1, b1, atol=1e-7)
    # Using F^T for (x0, x1) is a different problem: its "corrected" points violate the true
    # constraint by orders of magnitude and are far from the true optimum.
    w0, w1 = correct_matches(F.T, sc.x0, sc.x1)
    assert np.median(epipolar_residual(F, w0, w1)) > 1e-9  # the right F gives <= 1e-15
    ref = brute_force_correct(F, sc.x0, sc.x1)
    assert np.median(np.abs(w0 - sc.x0).sum(axis=1)) > 10 * np.median(
        np.abs(ref.x0_hat - sc.x0).sum(axis=1)
    )


# --------------------------------------------------------------------------------------------
# Gross outliers
# --------------------------------------------------------------------------------------------


def _lindstrom_discriminant(F: FloatArray, x0: FloatArray, x1: FloatArray) -> FloatArray:
    """``b^2 - a c`` of the first Lindstrom step (negative: the step has no real root)."""
    h0 = np.column_stack([x0, np.ones(len(x0))])
    h1 = np.column_stack([x1, np.ones(len(x1))])
    n1 = (h0 @ F.T)[:, :2]  # gradient of x1^T F x0 with respect to x1
    n0 = (h1 @ F)[:, :2]  # ... with respect to x0
    c = np.einsum("ni,ij,nj->n", h1, F, h0)
    quad = np.einsum("ni,ij,nj->n", n1, F[:2, :2], n0)
    half = 0.5 * (np.sum(n0 * n0, axis=1) + np.sum(n1 * n1, axis=1))
    return np.asarray(half * half - quad * c, dtype=np.float64)


def test_gross_outliers_still_match_brute_force() -> None:
    rng = np.random.default_rng(22)
    sc = scenes.random_pose(rng, n=400, sigma=1.0)
    F = reference_fundamental(sc.P0, sc.P1)
    angle = rng.uniform(0.0, 2.0 * np.pi, 400)
    offset = rng.uniform(100.0, 3000.0, (400, 1))
    x1 = sc.x1 + offset * np.column_stack([np.cos(angle), np.sin(angle)])
    for cost in COSTS:
        _assert_optimal(F, sc.x0, x1, cost)


def test_lindstrom_negative_discriminant_falls_back_to_the_optimum() -> None:
    """Outliers where b^2 - ac < 0: ``lindstrom`` must flag them and still be optimal."""
    rng = np.random.default_rng(23)
    found_x0, found_x1, found_P = [], [], []
    for _ in range(200):
        sc = scenes.random_pose(rng, n=200, sigma=1.0)
        F = reference_fundamental(sc.P0, sc.P1)
        angle = rng.uniform(0.0, 2.0 * np.pi, 200)
        x1 = sc.x1 + rng.uniform(300.0, 5000.0, (200, 1)) * np.column_stack(
            [np.cos(angle), np.sin(angle)]
        )
        neg = _lindstrom_discriminant(F, sc.x0, x1) < 0
        if neg.any():
            found_x0.append(sc.x0[neg])
            found_x1.append(x1[neg])
            found_P.append((sc.P0, sc.P1))
        if sum(len(v) for v in found_x0) >= 5:
            break
    assert found_x0, "no negative-discriminant case found"
    for x0, x1, (P0, P1) in zip(found_x0, found_x1, found_P, strict=True):
        F = reference_fundamental(P0, P1)
        res = triangulate(P0, P1, x0, x1, method="lindstrom")
        assert not res.converged.any()  # the fast path had to fall back
        assert res.valid.all()
        ref = brute_force_correct(F, x0, x1)
        p0 = scenes.project(P0, res.points_h)
        p1 = scenes.project(P1, res.points_h)
        got = cost_of(F, x0, x1, p0, p1)
        # Reprojecting the 3D point adds its own rounding: 1e-7 relative.
        assert np.all(got <= ref.cost * (1 + 1e-7) + 1e-9), (
            x0.tolist(),
            x1.tolist(),
            got,
            ref.cost,
        )


# --------------------------------------------------------------------------------------------
# Degenerate geometry and cheirality
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
def test_parallel_rays_are_invalid_without_nan_in_valid_rows(method: str) -> None:
    """Rectified pair, zero disparity: the rays are parallel and meet at infinity."""
    rng = np.random.default_rng(24)
    sc = scenes.rectified(rng, n=20, sigma=0.0)
    x1 = sc.x1.copy()
    x1[::2] = sc.x0[::2]  # zero disparity on even rows
    res = triangulate(sc.P0, sc.P1, sc.x0, x1, method=method)  # type: ignore[arg-type]
    assert not res.valid[::2].any()
    assert res.valid[1::2].all()
    assert np.isfinite(res.points[res.valid]).all()
    assert np.isnan(res.points[~res.valid]).all()


@pytest.mark.parametrize("kind", ["zero_baseline", "pure_rotation"])
def test_shared_camera_centre_is_invalid_not_an_exception(kind: str) -> None:
    rng = np.random.default_rng(25)
    sc = scenes.configuration_2(rng, n=10, sigma=1.0)
    R = np.eye(3) if kind == "zero_baseline" else scenes.rotation_about_axis(np.ones(3), 0.1)
    P1 = scenes.camera_matrix(scenes.PAPER_K, R, np.zeros(3))
    res = triangulate(sc.P0, P1, sc.x0, sc.x1)
    assert not res.valid.any()
    assert np.isnan(res.points).all()


def test_points_behind_a_camera_are_not_in_front() -> None:
    rng = np.random.default_rng(26)
    sc = scenes.configuration_2(rng, n=30, sigma=0.0)
    X = sc.X.copy()
    X[:10, 2] = -X[:10, 2]  # mirrored behind both cameras (same image rays, other side)
    X[10:20, 2] = 0.5 * X[10:20, 2]  # still in front
    x0, x1 = scenes.project(sc.P0, X), scenes.project(sc.P1, X)
    behind = scenes.depths(sc.P0, X) < 0
    res = triangulate(sc.P0, sc.P1, x0, x1)
    assert res.valid.all()
    np.testing.assert_array_equal(res.in_front, ~behind)
    np.testing.assert_allclose(res.points, X, atol=1e-6)


# --------------------------------------------------------------------------------------------
# Input types, sizes and validation
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
def test_int_float32_and_float64_inputs_give_the_same_result(method: str) -> None:
    rng = np.random.default_rng(27)
    sc = scenes.random_pose(rng, n=30, sigma=2.0)
    x0 = np.round(sc.x0)  # integers, exactly representable in every dtype
    x1 = np.round(sc.x1)
    results = [
        triangulate(sc.P0, sc.P1, x0.astype(dt), x1.astype(dt), method=method)  # type: ignore[arg-type]
        for dt in (np.int32, np.int64, np.float32, np.float64)
    ]
    for r in results[1:]:
        np.testing.assert_array_equal(r.points_h, results[0].points_h)
        np.testing.assert_array_equal(r.valid, results[0].valid)
    F = reference_fundamental(sc.P0, sc.P1)
    base = correct_matches(F, x0, x1)
    for dt in (np.int32, np.float32):
        other = correct_matches(F, x0.astype(dt), x1.astype(dt))
        np.testing.assert_array_equal(other[0], base[0])
        np.testing.assert_array_equal(other[1], base[1])


@pytest.mark.parametrize("n", [0, 1])
@pytest.mark.parametrize("method", METHODS)
def test_zero_and_one_rows(n: int, method: str) -> None:
    rng = np.random.default_rng(28)
    sc = scenes.configuration_2(rng, n=n, sigma=1.0)
    res = triangulate(sc.P0, sc.P1, sc.x0, sc.x1, method=method, sigma_px=1.0)  # type: ignore[arg-type]
    assert res.points_h.shape == (n, 4)
    assert res.points.shape == (n, 3)
    assert res.valid.shape == res.in_front.shape == res.reprojection_error.shape == (n,)
    assert res.covariance is not None and res.covariance.shape == (n, 3, 3)
    if n:
        assert res.valid.all()
        np.testing.assert_allclose(res.points, sc.X, rtol=0, atol=0.05)
    F = reference_fundamental(sc.P0, sc.P1)
    for cost in COSTS:
        a, b = correct_matches(F, sc.x0, sc.x1, cost=cost)
        assert a.shape == b.shape == (n, 2)


@pytest.mark.parametrize("method", METHODS)
def test_nan_and_inf_rows_are_invalid_and_leave_other_rows_alone(method: str) -> None:
    rng = np.random.default_rng(29)
    sc = scenes.configuration_2(rng, n=12, sigma=1.0)
    x0, x1 = sc.x0.copy(), sc.x1.copy()
    x0[1, 0] = np.nan
    x1[4, 1] = np.inf
    x0[7] = -np.inf
    x1[9] = np.nan
    bad = np.zeros(12, dtype=bool)
    bad[[1, 4, 7, 9]] = True
    res = triangulate(sc.P0, sc.P1, x0, x1, method=method)  # type: ignore[arg-type]
    np.testing.assert_array_equal(res.valid, ~bad)
    clean = triangulate(sc.P0, sc.P1, x0[~bad], x1[~bad], method=method)  # type: ignore[arg-type]
    np.testing.assert_allclose(res.points[~bad], clean.points, rtol=1e-12, atol=1e-12)
    F = reference_fundamental(sc.P0, sc.P1)
    a, b = correct_matches(F, x0, x1)
    assert np.isnan(a[bad]).all() and np.isnan(b[bad]).all()
    assert np.isfinite(a[~bad]).all() and np.isfinite(b[~bad]).all()


@pytest.mark.parametrize(
    ("P0_shape", "x0_shape", "needle"),
    [
        ((3, 3), (5, 2), "(3, 3)"),
        ((4, 4), (5, 2), "(4, 4)"),
        ((3, 4), (2, 5), "(2, 5)"),
        ((3, 4), (5,), "(5,)"),
        ((3, 4), (5, 3), "(5, 3)"),
    ],
)
def test_wrong_shapes_raise_with_the_shape_in_the_message(
    P0_shape: tuple[int, ...], x0_shape: tuple[int, ...], needle: str
) -> None:
    rng = np.random.default_rng(30)
    sc = scenes.configuration_2(rng, n=5, sigma=1.0)
    P0 = np.ones(P0_shape) if P0_shape != (3, 4) else sc.P0
    x0 = np.ones(x0_shape) if x0_shape != (5, 2) else sc.x0
    with pytest.raises(ValueError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        triangulate(P0, sc.P1, x0, sc.x1)


def test_mismatched_point_counts_raise() -> None:
    rng = np.random.default_rng(31)
    sc = scenes.configuration_2(rng, n=5, sigma=1.0)
    with pytest.raises(ValueError, match=r"\(4, 2\)|5 and 4"):
        triangulate(sc.P0, sc.P1, sc.x0, sc.x1[:4])


def test_rank_deficient_camera_raises() -> None:
    rng = np.random.default_rng(32)
    sc = scenes.configuration_2(rng, n=5, sigma=1.0)
    P_bad = sc.P0.copy()
    P_bad[2] = P_bad[0] + P_bad[1]  # rank 2
    with pytest.raises(ValueError, match="rank"):
        triangulate(P_bad, sc.P1, sc.x0, sc.x1)
    with pytest.raises(ValueError, match="rank"):
        triangulate(sc.P0, P_bad, sc.x0, sc.x1)


def test_bad_fundamental_matrix_raises() -> None:
    x = np.zeros((3, 2))
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        correct_matches(np.ones((2, 3)), x, x)
    with pytest.raises(ValueError, match="rank"):
        correct_matches(np.eye(3), x, x)
    with pytest.raises(ValueError, match="cost"):
        correct_matches(np.diag([1.0, 1.0, 0.0]), x, x, cost="l3")  # type: ignore[arg-type]
