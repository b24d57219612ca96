"""The derived fields of ``Triangulation``: covariance, parallax, reprojection error, freezing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from numpy.typing import NDArray

from tri_node.data import scenes
from tri_node.triangulation import triangulate

FloatArray = NDArray[np.float64]
K = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])


def _rig(baseline: float = 0.3) -> tuple[FloatArray, FloatArray]:
    P0 = K @ np.c_[np.eye(3), np.zeros(3)]
    P1 = K @ np.c_[np.eye(3), [-baseline, 0.0, 0.0]]
    return P0, P1


def test_covariance_matches_monte_carlo() -> None:
    """sigma^2 (J^T J)^-1 predicts the spread of the optimal points under pixel noise."""
    rng = np.random.default_rng(42)
    P0, P1 = _rig()
    truth = np.array([[0.5, 0.2, 4.0], [-1.0, 0.5, 8.0]])
    sigma, trials = 0.7, 20_000
    x0 = np.repeat(scenes.project(P0, truth), trials, axis=0)
    x1 = np.repeat(scenes.project(P1, truth), trials, axis=0)
    x0 = x0 + rng.normal(scale=sigma, size=x0.shape)
    x1 = x1 + rng.normal(scale=sigma, size=x1.shape)
    res = triangulate(P0, P1, x0, x1, sigma_px=sigma)
    assert res.covariance is not None
    for k in range(len(truth)):
        rows = slice(k * trials, (k + 1) * trials)
        empirical = np.cov(res.points[rows].T)
        predicted = np.median(res.covariance[rows], axis=0)
        # Standard deviations per axis within 5 % (the sample's own error is about 0.5 %;
        # first-order theory is a few per cent off at 8 m with a 0.3 m baseline).
        np.testing.assert_allclose(
            np.sqrt(np.diag(predicted)), np.sqrt(np.diag(empirical)), rtol=0.05
        )
        # The dominant direction (depth) agrees.
        _, v_emp = np.linalg.eigh(empirical)
        _, v_pred = np.linalg.eigh(predicted)
        assert abs(v_emp[:, -1] @ v_pred[:, -1]) > 0.999


def test_covariance_is_none_without_sigma_and_rejects_bad_sigma() -> None:
    P0, P1 = _rig()
    x = scenes.project(P0, np.array([[0.0, 0.0, 5.0]]))
    y = scenes.project(P1, np.array([[0.0, 0.0, 5.0]]))
    assert triangulate(P0, P1, x, y).covariance is None
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="sigma_px"):
            triangulate(P0, P1, x, y, sigma_px=bad)


def test_parallax_is_the_angle_between_the_rays() -> None:
    P0, P1 = _rig(baseline=1.0)
    X = np.array([[0.5, 0.0, 0.5], [0.5, 0.0, 10.0]])  # on the perpendicular bisector
    res = triangulate(P0, P1, scenes.project(P0, X), scenes.project(P1, X))
    expected = 2.0 * np.degrees(np.arctan2(0.5, X[:, 2]))
    np.testing.assert_allclose(res.parallax_deg, expected, rtol=1e-9)


def test_parallax_is_nan_for_a_camera_at_infinity() -> None:
    P0, _ = _rig()
    affine = np.array([[700.0, 0.0, 0.0, 320.0], [0.0, 700.0, 0.0, 240.0], [0.0, 0.0, 0.0, 1.0]])
    R = scenes.rotation_about_axis(np.array([0.0, 1.0, 0.0]), 0.2)
    P1 = affine @ np.block([[R, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])
    X = np.array([[0.1, 0.2, 5.0]])
    res = triangulate(P0, P1, scenes.project(P0, X), scenes.project(P1, X))
    assert res.valid.all()
    np.testing.assert_allclose(res.points, X, rtol=1e-9)
    assert np.isnan(res.parallax_deg).all()


def test_reprojection_error_of_polynomial_is_the_rms_of_the_corrections() -> None:
    rng = np.random.default_rng(3)
    sc = scenes.random_pose(rng, n=200, sigma=2.0)
    res = triangulate(sc.P0, sc.P1, sc.x0, sc.x1)
    q0 = scenes.project(sc.P0, res.points)
    q1 = scenes.project(sc.P1, res.points)
    cost = ((q0 - sc.x0) ** 2).sum(axis=1) + ((q1 - sc.x1) ** 2).sum(axis=1)
    np.testing.assert_allclose(res.reprojection_error, np.sqrt(cost / 2.0), rtol=1e-9)


def test_result_is_frozen_and_sized() -> None:
    P0, P1 = _rig()
    X = np.array([[0.0, 0.0, 5.0], [1.0, 0.0, 6.0]])
    res = triangulate(P0, P1, scenes.project(P0, X), scenes.project(P1, X))
    assert len(res) == 2
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.valid = np.zeros(2, dtype=bool)  # type: ignore[misc]
    np.testing.assert_allclose(np.linalg.norm(res.points_h, axis=1), 1.0)
    assert (res.points_h[:, 3] > 0).all()


def test_a_point_on_one_epipole_triangulates_to_the_other_camera_centre() -> None:
    """Section 4.2: if only one image point is an epipole, the point is the other centre."""
    rng = np.random.default_rng(8)
    sc = scenes.random_pose(rng, n=3, sigma=0.0)
    C1 = scenes.camera_centre(sc.P1)
    e0 = scenes.project(sc.P0, C1[None, :])
    x0 = sc.x0.copy()
    x0[1] = e0[0]
    res = triangulate(sc.P0, sc.P1, x0, sc.x1)
    assert res.valid[[0, 2]].all() and not res.valid[1]  # at a centre: depth undetermined
    np.testing.assert_allclose(res.points_h[1, :3] / res.points_h[1, 3], C1, rtol=1e-6)
    assert not res.in_front[1]
    np.testing.assert_allclose(res.points[[0, 2]], sc.X[[0, 2]], rtol=1e-6)
