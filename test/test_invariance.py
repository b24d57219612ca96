"""Transformational invariance (paper sections 2 and 5.1), as Hypothesis properties.

A method is invariant under ``H`` if triangulating with the cameras ``P H^-1`` and mapping the
result back with ``H^-1`` gives the original answer. Polynomial and Poly-Abs are projective
invariant, Linear-LS and Iterative-LS affine invariant; Linear-Eigen and Midpoint are not even
affine invariant, which the last test shows with a clear margin.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from tri_node.data import scenes
from tri_node.triangulation import triangulate

FloatArray = NDArray[np.float64]
SEEDS = st.integers(min_value=0, max_value=2**32 - 1)
NOISE = st.sampled_from([0.5, 1.0, 2.0, 5.0])


def _scene(seed: int, kind: int, sigma: float) -> scenes.Scene:
    rng = np.random.default_rng(seed)
    if kind == 0:
        return scenes.configuration_2(rng, n=40, sigma=sigma)
    return scenes.random_pose(rng, n=40, sigma=sigma)


def _back(res_h: FloatArray, H: FloatArray) -> FloatArray:
    X = res_h @ np.linalg.inv(H).T
    return np.asarray(X[:, :3] / X[:, 3:], dtype=np.float64)


def _relative_change(sc: scenes.Scene, H: FloatArray, method: str) -> FloatArray:
    base = triangulate(sc.P0, sc.P1, sc.x0, sc.x1, method=method)  # type: ignore[arg-type]
    P0, P1 = scenes.transform_cameras(sc.P0, sc.P1, H)
    moved = triangulate(P0, P1, sc.x0, sc.x1, method=method)  # type: ignore[arg-type]
    assert base.valid.all() and moved.valid.all()
    back = _back(moved.points_h, H)
    scale = np.linalg.norm(base.points, axis=1)
    return np.asarray(np.linalg.norm(back - base.points, axis=1) / scale, dtype=np.float64)


@settings(max_examples=30)
@given(seed=SEEDS, kind=st.integers(0, 1), sigma=NOISE)
def test_optimal_methods_are_projective_invariant(seed: int, kind: int, sigma: float) -> None:
    sc = _scene(seed, kind, sigma)
    H = scenes.random_projective_frame(np.random.default_rng(seed + 1))
    for method in ("polynomial", "poly_abs"):
        assert np.max(_relative_change(sc, H, method)) <= 1e-8, method


@settings(max_examples=15)
@given(seed=SEEDS, sigma=NOISE)
def test_optimal_methods_are_invariant_under_the_papers_normalizing_frame(
    seed: int, sigma: float
) -> None:
    """Section 6: the frame in which P0 = (I | 0), for the corridor configuration."""
    sc = scenes.configuration_1(np.random.default_rng(seed), n=40, distance=0.55, sigma=sigma)
    v = np.random.default_rng(seed + 1).standard_normal(3)
    plane = np.append(0.3 * v / np.linalg.norm(v), 1.0)  # sends a plane ~3 units away to infinity
    for H in (scenes.normalizing_frame(sc.P0, plane=plane), scenes.affine_normalizing_frame(sc.P0)):
        P0, _ = scenes.transform_cameras(sc.P0, sc.P1, H)
        np.testing.assert_allclose(P0 / P0[0, 0], np.eye(3, 4), atol=1e-12)
        for method in ("polynomial", "poly_abs"):
            assert np.max(_relative_change(sc, H, method)) <= 1e-8, method


@settings(max_examples=30)
@given(seed=SEEDS, kind=st.integers(0, 1), sigma=NOISE)
def test_ls_methods_are_affine_invariant(seed: int, kind: int, sigma: float) -> None:
    sc = _scene(seed, kind, sigma)
    H = scenes.random_projective_frame(np.random.default_rng(seed + 1), affine=True)
    for method in ("linear_ls", "iterative_ls"):
        assert np.max(_relative_change(sc, H, method)) <= 1e-8, method


@settings(max_examples=20)
@given(seed=SEEDS, kind=st.integers(0, 1))
def test_eigen_and_midpoint_are_not_affine_invariant(seed: int, kind: int) -> None:
    """With 2 px noise some point moves by > 1e-5 relative under an affine change.

    That is over 1000 times the 1e-8 the invariant methods are held to (they move by about
    1e-16); the translation of 5 units moves the points away from the origin, where the unit-norm
    constraint of Linear-Eigen weighs them differently.
    """
    sc = _scene(seed, kind, 2.0)
    H = scenes.random_projective_frame(
        np.random.default_rng(seed + 1), affine=True, scale_range=(0.3, 3.0), translation=5.0
    )
    for method in ("linear_eigen", "midpoint"):
        change = _relative_change(sc, H, method)
        assert np.max(change) > 1e-5, (method, float(np.max(change)))
    # ... while the affine-invariant method does not move under the same H.
    assert np.max(_relative_change(sc, H, "linear_ls")) <= 1e-8
