"""The scene generators: projections, cheirality, documented geometry, determinism, frames."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from tri_node.data import exact, scenes

GENERATORS: dict[str, Callable[..., scenes.Scene]] = {
    "configuration_1": scenes.configuration_1,
    "configuration_2": scenes.configuration_2,
    "random_pose": scenes.random_pose,
    "rectified": scenes.rectified,
}


def _epipoles(P0: np.ndarray, P1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Images of the other camera's centre (homogeneous, unit norm)."""
    c0 = np.append(scenes.camera_centre(P0), 1.0)
    c1 = np.append(scenes.camera_centre(P1), 1.0)
    e0, e1 = P0 @ c1, P1 @ c0
    return e0 / np.linalg.norm(e0), e1 / np.linalg.norm(e1)


@pytest.mark.parametrize("name", sorted(GENERATORS))
def test_projections_of_x_reproduce_x_true_and_noise_has_sigma(name: str) -> None:
    sc = GENERATORS[name](np.random.default_rng(1), n=4000, sigma=2.0)
    np.testing.assert_allclose(scenes.project(sc.P0, sc.X), sc.x0_true, atol=1e-9)
    np.testing.assert_allclose(scenes.project(sc.P1, sc.X), sc.x1_true, atol=1e-9)
    for noisy, true in ((sc.x0, sc.x0_true), (sc.x1, sc.x1_true)):
        err = noisy - true
        assert np.all(np.abs(err.mean(axis=0)) < 0.1)
        np.testing.assert_allclose(err.std(axis=0), 2.0, rtol=0.05)
    assert sc.sigma == 2.0
    assert sc.n == 4000 and sc.X.shape == (4000, 3) and sc.points_h.shape == (4000, 4)


@pytest.mark.parametrize("name", sorted(GENERATORS))
def test_points_are_in_front_of_both_cameras(name: str) -> None:
    for seed in range(20):
        sc = GENERATORS[name](np.random.default_rng(seed), n=200, sigma=1.0)
        assert np.all(scenes.depths(sc.P0, sc.X) > 0)
        assert np.all(scenes.depths(sc.P1, sc.X) > 0)


@pytest.mark.parametrize("name", sorted(GENERATORS))
def test_fixed_seed_is_deterministic_and_seeds_differ(name: str) -> None:
    a = GENERATORS[name](np.random.default_rng(5), n=30, sigma=1.0)
    b = GENERATORS[name](np.random.default_rng(5), n=30, sigma=1.0)
    c = GENERATORS[name](np.random.default_rng(6), n=30, sigma=1.0)
    for field in ("P0", "P1", "X", "x0", "x1", "x0_true", "x1_true"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.X, c.X)


def test_scene_arrays_are_read_only() -> None:
    sc = scenes.configuration_2(np.random.default_rng(0), n=3)
    with pytest.raises(ValueError, match="read-only"):
        sc.x0[0, 0] = 1.0


@pytest.mark.parametrize("distance", [0.15, 0.55])
def test_configuration_1_is_the_papers_corridor(distance: float) -> None:
    sc = scenes.configuration_1(np.random.default_rng(2), n=2000, distance=distance)
    np.testing.assert_allclose(scenes.camera_centre(sc.P0), [0.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(scenes.camera_centre(sc.P1), [0.0, 0.0, -1.0], atol=1e-15)
    np.testing.assert_allclose(sc.P0[:, :3], np.diag([700.0, 700.0, 1.0]))
    np.testing.assert_allclose(sc.P1[:, :3], np.diag([700.0, 700.0, 1.0]))
    e0, e1 = _epipoles(sc.P0, sc.P1)  # both at the principal point (0, 0)
    np.testing.assert_allclose(np.abs(e0), [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(np.abs(e1), [0.0, 0.0, 1.0], atol=1e-15)
    r = np.linalg.norm(sc.X - [0.0, 0.0, distance], axis=1)
    assert r.max() <= 0.05 and r.max() > 0.045  # uniform in the ball: reaches near the surface
    assert np.mean(r < 0.05 * 0.5 ** (1 / 3)) == pytest.approx(0.5, abs=0.05)  # volume-uniform


def test_configuration_2_is_nearly_parallel_and_equidistant() -> None:
    for seed in range(10):
        sc = scenes.configuration_2(np.random.default_rng(seed), n=500, rotation_deg=3.0)
        c0, c1 = scenes.camera_centre(sc.P0), scenes.camera_centre(sc.P1)
        np.testing.assert_allclose(c1 - c0, [1.0, 0.0, 0.0], atol=1e-12)
        R0 = np.linalg.solve(scenes.PAPER_K, sc.P0[:, :3])
        R1 = np.linalg.solve(scenes.PAPER_K, sc.P1[:, :3])
        angle = np.degrees(np.arccos((np.trace(R1 @ R0.T) - 1) / 2))
        assert angle == pytest.approx(3.0, abs=1e-9)
        centre = sc.X.mean(axis=0)
        np.testing.assert_allclose(centre, [0.5, 0.0, 2.0], atol=0.05)
        d0 = np.linalg.norm(centre - c0)
        d1 = np.linalg.norm(centre - c1)
        assert abs(d0 - d1) < 0.05 * d0
        e0, _ = _epipoles(sc.P0, sc.P1)  # far outside the 700 px image
        assert abs(e0[2]) < np.hypot(e0[0], e0[1]) / 700.0
        assert np.abs(np.vstack([sc.x0_true, sc.x1_true])).max() < 450.0


def test_rectified_has_epipoles_at_infinity_and_row_epipolar_lines() -> None:
    sc = scenes.rectified(np.random.default_rng(3), n=300, sigma=0.0)
    e0, e1 = _epipoles(sc.P0, sc.P1)
    np.testing.assert_allclose(np.abs(e0), [1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(np.abs(e1), [1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(sc.x0_true[:, 1], sc.x1_true[:, 1], atol=1e-9)
    assert np.all(sc.x0_true[:, 0] > sc.x1_true[:, 0])  # positive disparity


def test_random_pose_is_a_generic_rigid_motion() -> None:
    angles = []
    for seed in range(30):
        sc = scenes.random_pose(np.random.default_rng(seed), n=50)
        K = np.array([[700.0, 0.0, 350.0], [0.0, 700.0, 350.0], [0.0, 0.0, 1.0]])
        R0 = np.linalg.solve(K, sc.P0[:, :3])
        R1 = np.linalg.solve(K, sc.P1[:, :3])
        for R in (R0, R1):
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
        angles.append(np.degrees(np.arccos(np.clip((np.trace(R1 @ R0.T) - 1) / 2, -1, 1))))
        assert np.linalg.norm(sc.X, axis=1).max() <= 1.0
    assert min(angles) < 60.0 < max(angles)  # relative rotations of every size


def test_transform_cameras_keeps_the_images() -> None:
    rng = np.random.default_rng(4)
    sc = scenes.random_pose(rng, n=50, sigma=0.0)
    for affine in (False, True):
        H = scenes.random_projective_frame(rng, affine=affine)
        P0, P1 = scenes.transform_cameras(sc.P0, sc.P1, H)
        Xh = sc.points_h @ H.T
        np.testing.assert_allclose(scenes.project(P0, Xh), sc.x0_true, atol=1e-8)
        np.testing.assert_allclose(scenes.project(P1, Xh), sc.x1_true, atol=1e-8)
        assert np.all(np.abs(Xh[:, 3]) > 0.5)  # the scene stays finite
        if affine:
            np.testing.assert_array_equal(H[3], [0.0, 0.0, 0.0, 1.0])
        else:
            assert np.linalg.norm(H[3, :3]) == pytest.approx(0.25)


def test_transform_points_is_h_x_and_keeps_the_images() -> None:
    rng = np.random.default_rng(6)
    sc = scenes.random_pose(rng, n=50, sigma=0.0)
    H = scenes.random_projective_frame(rng)
    X = scenes.transform_points(H, sc.X)
    Xh = sc.points_h @ H.T
    np.testing.assert_allclose(X, Xh[:, :3] / Xh[:, 3:], rtol=1e-12, atol=1e-12)
    P0, P1 = scenes.transform_cameras(sc.P0, sc.P1, H)
    np.testing.assert_allclose(scenes.project(P0, X), sc.x0_true, atol=1e-8)
    np.testing.assert_allclose(scenes.project(P1, X), sc.x1_true, atol=1e-8)
    with pytest.raises(ValueError, match="need H"):
        scenes.transform_points(H[:3], sc.X)


def test_the_deterministic_helpers_match_numpy() -> None:
    """_dot, _norm, _cube_root and _inverse: numpy's answers to rounding, on any CPU."""
    rng = np.random.default_rng(7)
    A, B = rng.standard_normal((40, 4)), rng.standard_normal((4, 3))
    np.testing.assert_allclose(exact.dot(A, B), A @ B, rtol=0, atol=1e-14)
    np.testing.assert_allclose(exact.dot(A, B[:, 0]), A @ B[:, 0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(exact.norm(A), np.linalg.norm(A, axis=1), rtol=1e-15)
    u = np.concatenate([[0.0, 2.0**-53, 0.5, 1.0 - 2.0**-53], rng.random(10_000)])
    root = exact.cube_root(u)
    assert root[0] == 0.0
    np.testing.assert_allclose(root, np.cbrt(u), rtol=4 * np.finfo(float).eps, atol=0)
    H = scenes.random_projective_frame(rng)
    np.testing.assert_allclose(exact.inverse(H) @ H, np.eye(4), atol=1e-13)
    with pytest.raises(np.linalg.LinAlgError):
        exact.inverse(np.zeros((4, 4)))


def test_random_projective_frame_is_well_conditioned() -> None:
    rng = np.random.default_rng(5)
    conds = [np.linalg.cond(scenes.random_projective_frame(rng)) for _ in range(2000)]
    assert max(conds) < 15.0


@pytest.mark.parametrize("name", ["configuration_1", "random_pose"])
def test_normalizing_frames_give_identity_camera(name: str) -> None:
    sc = GENERATORS[name](np.random.default_rng(6), n=10)
    for H in (scenes.normalizing_frame(sc.P0), scenes.affine_normalizing_frame(sc.P0)):
        P0, _ = scenes.transform_cameras(sc.P0, sc.P1, H)
        np.testing.assert_allclose(P0, np.eye(3, 4), atol=1e-12)
    np.testing.assert_array_equal(scenes.affine_normalizing_frame(sc.P0)[3], [0, 0, 0, 1])
    plane = np.array([0.0, 0.0, 0.3, 1.0])
    H = scenes.normalizing_frame(sc.P0, plane=plane)
    np.testing.assert_array_equal(H[3], plane)


def test_generators_validate_their_options() -> None:
    rng = np.random.default_rng(7)
    with pytest.raises(ValueError, match="distance"):
        scenes.configuration_1(rng, distance=0.04)
    with pytest.raises(ValueError, match="sigma"):
        scenes.configuration_2(rng, sigma=-1.0)
    with pytest.raises(ValueError, match="n must"):
        scenes.random_pose(rng, n=-3)
    with pytest.raises(ValueError, match="rotation_deg"):
        scenes.configuration_2(rng, rotation_deg=45.0)
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        scenes.rectified(rng, K=np.eye(2))
    with pytest.raises(ValueError, match="rank 3"):
        scenes.normalizing_frame(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="camera centre"):
        scenes.normalizing_frame(np.hstack([np.eye(3), np.zeros((3, 1))]), plane=np.eye(4)[0])
