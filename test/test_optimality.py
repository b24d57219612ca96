"""Global optimality of the optimal methods against an independent brute force.

Sections: the brute force itself (identity, paper examples, dense sampling), global optimality
of ``correct_matches`` (l2 = Polynomial, l1 = Poly-Abs) on 11,250 seeded cases, the triangulated
points reprojecting to the corrected ones, the paper's section 4.4 examples, and the agreement of
``lindstrom`` with ``polynomial`` (with a disagreement summary printed and written to
``/tmp/tri_node_lindstrom_agreement.json``).

Tolerance of every optimality check: ``cost <= min * (1 + 1e-9) + 1e-18 + allowance`` where the
allowance (:func:`brute_force.rounding_allowance`) is what storing the corrected points as float64
pixels can change (a few ulps of the coordinates, first order in the distance).
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from brute_force import (
    FAMILIES,
    BruteForce,
    CostKind,
    brute_force_correct,
    case_blocks,
    cost_curve,
    cost_of,
    epipolar_residual,
    local_minima_count,
    reference_minima,
    rounding_allowance,
    stacked_cases,
)
from numpy.typing import NDArray

from tri_node.triangulation import _lindstrom, correct_matches, triangulate

FloatArray = NDArray[np.float64]
REL = 1e-9
ABS = 1e-18
RESIDUAL_TOL = 1e-10
COSTS: tuple[CostKind, ...] = ("l2", "l1")
SUMMARY_PATH = Path("/tmp/tri_node_lindstrom_agreement.json")


def _tolerance(ref: BruteForce, x0: FloatArray, x1: FloatArray, cost: CostKind) -> FloatArray:
    kind: CostKind = cost
    return np.asarray(
        ref.cost * REL + ABS + rounding_allowance(ref.cost, x0, x1, cost=kind), dtype=np.float64
    )


@cache
def _core_corrections(cost: CostKind) -> tuple[FloatArray, FloatArray]:
    """``correct_matches`` on every block of the case set, concatenated."""
    out = [correct_matches(b.F, b.x0, b.x1, cost=cost) for b in case_blocks()]
    return np.concatenate([o[0] for o in out]), np.concatenate([o[1] for o in out])


def _reprojections(Xh: FloatArray, P0s: FloatArray, P1s: FloatArray) -> tuple[FloatArray, ...]:
    p0 = np.einsum("nij,nj->ni", P0s, Xh)
    p1 = np.einsum("nij,nj->ni", P1s, Xh)
    return p0[:, :2] / p0[:, 2:], p1[:, :2] / p1[:, 2:]


@cache
def _triangulated(method: str) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Reprojections of ``triangulate(method=...)`` points into both cameras, plus ``valid``."""
    blocks = case_blocks()
    results = [triangulate(b.P0, b.P1, b.x0, b.x1, method=method) for b in blocks]  # type: ignore[arg-type]
    sizes = [b.x0.shape[0] for b in blocks]
    Xh = np.concatenate([r.points_h for r in results])
    P0s = np.repeat(np.stack([b.P0 for b in blocks]), sizes, axis=0)
    P1s = np.repeat(np.stack([b.P1 for b in blocks]), sizes, axis=0)
    q0, q1 = _reprojections(Xh, P0s, P1s)
    return q0, q1, np.concatenate([r.valid for r in results])


def _describe(rows: NDArray[np.intp], got: FloatArray, ref: BruteForce) -> str:
    st = stacked_cases()
    lines = []
    for i in rows[:5]:
        lines.append(
            f"case {i} ({st.family[i]}, block {st.block[i]}): x0={st.x0[i].tolist()} "
            f"x1={st.x1[i].tolist()} min={ref.cost[i]:.17g} got={got[i]:.17g} "
            f"rel={(got[i] - ref.cost[i]) / ref.cost[i]:.2e}"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# The brute force itself
# --------------------------------------------------------------------------------------------


def test_pencil_identity_l1_is_f_of_e0_cross_l0() -> None:
    """l1 = F (e0 x l0) is the epipolar line of every point of l0 (random rank-2 F)."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        U, _, Vt = np.linalg.svd(rng.standard_normal((3, 3)))
        F = (U * np.array([1.0, rng.uniform(0.01, 1.0), 0.0])) @ Vt
        e0 = np.linalg.svd(F)[2][-1]
        l0 = np.cross(e0, rng.standard_normal(3))  # a random line through e0
        l1 = F @ np.cross(e0, l0)
        for _ in range(3):
            q = np.cross(l0, rng.standard_normal(3))  # a random point of l0
            assert abs(q @ l0) <= 1e-12 * np.linalg.norm(q) * np.linalg.norm(l0)
            cross = np.cross(F @ q, l1)
            assert np.linalg.norm(cross) <= 1e-12 * np.linalg.norm(F @ q) * np.linalg.norm(l1)


def test_brute_force_matches_the_papers_closed_form_on_example_1() -> None:
    """Fig. 1 of section 4.4: the brute force equals the dense minimum of eq. 5."""
    F = np.array([[4.0, -3.0, -4.0], [-3.0, 2.0, 3.0], [-4.0, 3.0, 4.0]])
    origin = np.zeros((1, 2))
    t = np.tan(np.linspace(-np.pi / 2, np.pi / 2, 400_001)[1:-1])
    s = t**2 / (1 + t**2) + (3 * t + 4) ** 2 / ((2 * t + 3) ** 2 + (3 * t + 4) ** 2)
    s_inf = 1.0 + 9.0 / 13.0  # the limit t -> infinity
    ref = brute_force_correct(F, origin, origin)
    assert ref.cost[0] <= min(s.min(), s_inf) * (1 + 1e-12)
    assert ref.cost[0] >= min(s.min(), s_inf) - 1e-9  # the dense curve is within 1e-9 of it
    assert cost_of(F, origin, origin, ref.x0_hat, ref.x1_hat)[0] == pytest.approx(
        ref.cost[0], rel=1e-12
    )


def test_brute_force_is_feasible_and_self_consistent() -> None:
    st = stacked_cases()
    for kind in COSTS:
        ref = reference_minima(kind)
        assert np.all(epipolar_residual(st.F, ref.x0_hat, ref.x1_hat) <= 1e-13)
        again = cost_of(st.F, st.x0, st.x1, ref.x0_hat, ref.x1_hat, cost=kind)
        assert np.all(np.abs(again - ref.cost) <= _tolerance(ref, st.x0, st.x1, kind))


def test_brute_force_is_not_beaten_by_dense_sampling() -> None:
    st = stacked_cases()
    rows = np.arange(0, st.x0.shape[0], 45)  # 250 cases spread over every family
    theta = np.arange(50_000) * (np.pi / 50_000)
    for kind in COSTS:
        ref = reference_minima(kind)
        dense = cost_curve(st.F[rows], st.x0[rows], st.x1[rows], theta, cost=kind).min(axis=1)
        assert np.all(ref.cost[rows] <= dense * (1 + 1e-12) + 1e-18)


# --------------------------------------------------------------------------------------------
# Global optimality of correct_matches
# --------------------------------------------------------------------------------------------


def test_case_set_is_large_and_covers_every_family() -> None:
    st = stacked_cases()
    assert st.x0.shape[0] >= 10_000
    assert set(st.family.tolist()) == set(FAMILIES)


@pytest.mark.parametrize("cost", ["l2", "l1"])
@pytest.mark.parametrize("family", FAMILIES)
def test_correct_matches_reaches_the_global_minimum(cost: CostKind, family: str) -> None:
    st = stacked_cases()
    ref = reference_minima(cost)
    x0_hat, x1_hat = _core_corrections(cost)
    rows = np.flatnonzero(st.family == family)
    got = cost_of(st.F, st.x0, st.x1, x0_hat, x1_hat, cost=cost)
    excess = got[rows] - ref.cost[rows]
    bad = rows[~(excess <= _tolerance(ref, st.x0, st.x1, cost)[rows])]
    assert bad.size == 0, (
        f"{bad.size}/{rows.size} {family} cases above the brute-force minimum ({cost}):\n"
        + _describe(bad, got, ref)
    )


@pytest.mark.parametrize("cost", ["l2", "l1"])
def test_corrected_points_satisfy_the_epipolar_constraint(cost: CostKind) -> None:
    st = stacked_cases()
    x0_hat, x1_hat = _core_corrections(cost)
    residual = epipolar_residual(st.F, x0_hat, x1_hat)
    assert np.all(residual <= RESIDUAL_TOL), f"max residual {np.nanmax(residual):.2e}"


@pytest.mark.parametrize(("method", "cost"), [("polynomial", "l2"), ("poly_abs", "l1")])
def test_triangulated_points_reproject_to_the_optimum(method: str, cost: CostKind) -> None:
    """``triangulate`` points reproject onto the corrected points: same minimal cost."""
    st = stacked_cases()
    ref = reference_minima(cost)
    q0, q1, valid = _triangulated(method)
    assert valid.all()
    got = cost_of(st.F, st.x0, st.x1, q0, q1, cost=cost)
    # Intersecting and reprojecting adds the rounding of the 3D point; allow 1e-7 relative.
    tol = ref.cost * 1e-7 + _tolerance(ref, st.x0, st.x1, cost)
    bad = np.flatnonzero(~(np.abs(got - ref.cost) <= tol))
    assert bad.size == 0, _describe(bad, got, ref)
    x0_hat, x1_hat = _core_corrections(cost)
    scale = np.sqrt(ref.cost)[:, None] + 1e-6
    assert np.all(np.abs(q0 - x0_hat) <= 1e-5 * scale)
    assert np.all(np.abs(q1 - x1_hat) <= 1e-5 * scale)


# --------------------------------------------------------------------------------------------
# The paper's section 4.4 examples
# --------------------------------------------------------------------------------------------


def test_paper_example_with_three_local_minima_finds_the_global_one() -> None:
    """Section 4.4: f = f' = 1, a = 2, b = 3, c = 3, d = 4, points at the origin (Fig. 1)."""
    F = np.array([[4.0, -3.0, -4.0], [-3.0, 2.0, 3.0], [-4.0, 3.0, 4.0]])
    origin = np.zeros((1, 2))
    assert local_minima_count(F, origin, origin)[0] == 3
    for kind in COSTS:
        ref = brute_force_correct(F, origin, origin, cost=kind)
        x0_hat, x1_hat = correct_matches(F, origin, origin, cost=kind)
        got = cost_of(F, origin, origin, x0_hat, x1_hat, cost=kind)
        assert got[0] <= ref.cost[0] * (1 + REL) + ABS
        assert epipolar_residual(F, x0_hat, x1_hat)[0] <= RESIDUAL_TOL
    # The three minima of the l2 curve have distinct values; the global one is 0.6396...
    assert brute_force_correct(F, origin, origin).cost[0] == pytest.approx(0.63962039, abs=1e-8)


def test_paper_perfect_match_with_a_second_local_minimum_stays_put() -> None:
    """Section 4.4: a = 2, b = -1, c = 1, d = 0, an exact match with two minima (Fig. 2)."""
    F = np.array([[0.0, -1.0, 0.0], [1.0, 2.0, -1.0], [0.0, 1.0, 0.0]])
    origin = np.zeros((1, 2))
    assert local_minima_count(F, origin, origin)[0] == 2
    for cost in COSTS:
        x0_hat, x1_hat = correct_matches(F, origin, origin, cost=cost)
        np.testing.assert_allclose(x0_hat, origin, atol=1e-12)
        np.testing.assert_allclose(x1_hat, origin, atol=1e-12)


# --------------------------------------------------------------------------------------------
# Lindstrom against Polynomial
# --------------------------------------------------------------------------------------------

#: Families where two bare iterations of Lindstrom's method (without the stationarity check
#: and fallback of ``_lindstrom.py``) measurably miss the optimum: high noise on generic poses
#: leaves a small excess, and gross outliers end in another basin of the cost.
LINDSTROM_BARE_MISSES = ("random_pose", "random_pose_projective", "outliers")


@cache
def _lindstrom_summary() -> dict[str, dict[str, float | int]]:
    st = stacked_cases()
    ref = reference_minima("l2")
    cost_of_method: dict[str, FloatArray] = {}
    for method in ("polynomial", "lindstrom"):
        q0, q1, _ = _triangulated(method)
        cost_of_method[method] = cost_of(st.F, st.x0, st.x1, q0, q1)
    lind, poly = cost_of_method["lindstrom"], cost_of_method["polynomial"]
    rel = (lind - poly) / np.maximum(poly, 1e-300)
    summary: dict[str, dict[str, float | int]] = {}
    for family in FAMILIES:
        rows = st.family == family
        r = rel[rows]
        summary[family] = {
            "cases": int(rows.sum()),
            "above_1e-9": int(np.sum(r > 1e-9)),
            "above_1e-6": int(np.sum(r > 1e-6)),
            "above_1e-3": int(np.sum(r > 1e-3)),
            "below_-1e-9": int(np.sum(r < -1e-9)),
            "rate_above_1e-9": float(np.mean(r > 1e-9)),
            "max_rel_excess": float(np.max(r)),
            "max_rel_excess_over_brute_force": float(
                np.max((lind[rows] - ref.cost[rows]) / ref.cost[rows])
            ),
        }
    return summary


def test_lindstrom_disagreement_summary_is_written(capsys: pytest.CaptureFixture[str]) -> None:
    summary = _lindstrom_summary()
    SUMMARY_PATH.write_text(json.dumps(summary, indent=2))
    with capsys.disabled():
        print("\nLindstrom vs Polynomial (relative cost excess), per family:")
        for family, row in summary.items():
            print(
                f"  {family:24s} {row['above_1e-9']:5d}/{row['cases']} > 1e-9, "
                f"{row['above_1e-6']:5d} > 1e-6, {row['above_1e-3']:5d} > 1e-3, "
                f"max {row['max_rel_excess']:.2e}"
            )
    assert set(summary) == set(FAMILIES)


@pytest.mark.parametrize("family", FAMILIES)
def test_lindstrom_agrees_with_polynomial(family: str) -> None:
    """With its stationarity check and fallback, ``lindstrom`` reaches the same minimum."""
    row = _lindstrom_summary()[family]
    assert row["above_1e-9"] == 0, row


def test_bare_lindstrom_iterations_miss_where_the_check_catches_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Without the check, two iterations disagree on the hard families: the check is needed."""
    monkeypatch.setattr(_lindstrom, "STATIONARY_TOL", np.inf)
    bare = dict.fromkeys(FAMILIES, 0)
    for b in case_blocks():
        poly = triangulate(b.P0, b.P1, b.x0, b.x1, method="polynomial")
        lind = triangulate(b.P0, b.P1, b.x0, b.x1, method="lindstrom")
        costs = []
        for res in (poly, lind):
            q0, q1 = _reprojections(res.points_h, b.P0[None], b.P1[None])
            costs.append(cost_of(b.F, b.x0, b.x1, q0, q1))
        bare[b.family] += int(np.sum(costs[1] > costs[0] * (1 + REL) + ABS))
    with_misses = {f for f, hits in bare.items() if hits > 0}
    assert set(LINDSTROM_BARE_MISSES) <= with_misses, bare
