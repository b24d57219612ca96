"""Agreement with OpenCV on the optimality case set.

``correct_matches`` (Polynomial) must never cost more than ``cv2.correctMatches`` beyond 1e-9
relative plus the float64 rounding allowance; OpenCV's NaN outputs and exceptions are skipped
but counted (and printed). ``linear_eigen`` equals ``cv2.triangulatePoints`` up to scale.
"""

from __future__ import annotations

from functools import cache

import cv2
import numpy as np
import pytest
from brute_force import case_blocks, cost_of, rounding_allowance, stacked_cases
from numpy.typing import NDArray

from tri_node.data import scenes
from tri_node.triangulation import correct_matches, triangulate

FloatArray = NDArray[np.float64]


def _cv_correct(F: FloatArray, x0: FloatArray, x1: FloatArray) -> tuple[FloatArray, FloatArray]:
    """cv2.correctMatches per block, per point where OpenCV raises (NaN for those points)."""
    try:
        a, b = cv2.correctMatches(F, x0[None], x1[None])
        return np.asarray(a, np.float64).reshape(-1, 2), np.asarray(b, np.float64).reshape(-1, 2)
    except cv2.error:
        out0, out1 = np.full_like(x0, np.nan), np.full_like(x1, np.nan)
        for i in range(x0.shape[0]):
            try:
                a, b = cv2.correctMatches(F, x0[i : i + 1][None], x1[i : i + 1][None])
                out0[i], out1[i] = a.reshape(2), b.reshape(2)
            except cv2.error:
                pass
        return out0, out1


@cache
def _costs() -> tuple[FloatArray, FloatArray]:
    """(core cost, OpenCV cost) per case of the optimality case set."""
    st = stacked_cases()
    core0, core1, cv0, cv1 = [], [], [], []
    for b in case_blocks():
        a0, a1 = correct_matches(b.F, b.x0, b.x1)
        c0, c1 = _cv_correct(b.F, b.x0, b.x1)
        core0.append(a0)
        core1.append(a1)
        cv0.append(c0)
        cv1.append(c1)
    core = cost_of(st.F, st.x0, st.x1, np.concatenate(core0), np.concatenate(core1))
    with np.errstate(invalid="ignore"):
        cv = cost_of(st.F, st.x0, st.x1, np.concatenate(cv0), np.concatenate(cv1))
    return core, cv


def test_polynomial_is_never_worse_than_opencv(capsys: pytest.CaptureFixture[str]) -> None:
    st = stacked_cases()
    core, cv = _costs()
    usable = np.isfinite(cv)
    tol = cv * 1e-9 + 1e-18 + rounding_allowance(np.where(usable, cv, 0.0), st.x0, st.x1)
    worse = usable & ~(core - cv <= tol)
    better = usable & (cv - core > tol)
    with capsys.disabled():
        print(
            f"\ncv2.correctMatches on {usable.size} cases: {np.sum(~usable)} NaN or errors, "
            f"polynomial strictly better on {np.sum(better)}, worse on {np.sum(worse)}"
        )
        for family in sorted(set(st.family.tolist())):
            rows = st.family == family
            print(
                f"  {family:24s} opencv NaN/error {np.sum(~usable[rows]):4d}, "
                f"opencv worse {np.sum(better[rows]):4d}"
            )
    rows = np.flatnonzero(worse)
    assert rows.size == 0, [
        (st.family[i], st.x0[i].tolist(), st.x1[i].tolist(), float(core[i]), float(cv[i]))
        for i in rows[:5]
    ]


@pytest.mark.parametrize("kind", ["c1_near", "c2", "random_pose", "projective"])
def test_linear_eigen_equals_cv2_triangulate_points_up_to_scale(kind: str) -> None:
    rng = np.random.default_rng(41)
    if kind == "c1_near":
        sc = scenes.configuration_1(rng, n=200, sigma=2.0)
    elif kind == "c2":
        sc = scenes.configuration_2(rng, n=200, sigma=2.0)
    else:
        sc = scenes.random_pose(rng, n=200, sigma=2.0)
    P0, P1 = sc.P0, sc.P1
    if kind == "projective":
        P0, P1 = scenes.transform_cameras(P0, P1, scenes.random_projective_frame(rng))
    res = triangulate(P0, P1, sc.x0, sc.x1, method="linear_eigen")
    ref = cv2.triangulatePoints(P0, P1, sc.x0.T.copy(), sc.x1.T.copy()).T
    ours = res.points_h / np.linalg.norm(res.points_h, axis=1, keepdims=True)
    theirs = ref / np.linalg.norm(ref, axis=1, keepdims=True)
    theirs *= np.sign(np.sum(ours * theirs, axis=1))[:, None]
    np.testing.assert_allclose(ours, theirs, atol=1e-9)
