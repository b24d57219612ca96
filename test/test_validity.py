"""The validity contract of every method and both APIs, on degenerate geometry.

``valid`` promises a finite point, a finite reprojection error and a determined depth: the
point is off the principal planes of the observing cameras, off the baseline of some pair of
observing cameras with distinct centres (so the rays neither coincide nor meet at a centre)
and, with three or more views, off every observing centre; ``in_front`` implies ``valid``.
Each test builds a batch that mixes ordinary rows with rows of one degenerate family:

* shared centres: two cameras with one centre (pure rotation, the same camera twice), and
  rigs of three or four cameras where some share a centre;
* pixels at one or both epipoles, points on the baseline (between the cameras and beyond; in a
  rig of three, seen by the two cameras of that baseline only, or by the third as well);
* points at infinity and zero parallax (a rectified pair at zero disparity);
* a point at the centre of a third camera that observed it.

and checks the contract on every row (independently of the core: distances in the scene's own
Euclidean frame), that the degenerate rows are invalid, and that the ordinary rows are valid
and the same as when they are triangulated without the degenerate ones. The families are run
for every method of ``METHODS`` (``triangulate``, with and without the compiled kernel) and
both of ``VIEW_METHODS`` (``triangulate_views``), in the scene's frame and in affine and
projective frames, as explicit cases and as Hypothesis properties.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.typing import NDArray

from tri_node.data import scenes
from tri_node.triangulation import (
    METHODS,
    VIEW_METHODS,
    Triangulation,
    triangulate,
    triangulate_views,
)
from tri_node.triangulation.records import use_kernel

Array = NDArray[np.float64]
K = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])
#: Ordinary rows per batch, and where the degenerate rows go among them.
N_ORDINARY = 24
#: A valid point must lie at least this far (relative to the rig's scale, or to its distance
#: from the rig when farther) from an observing centre and from some observing baseline; the
#: core's own threshold is 1e-10 in a comparable measure, degenerate rows come out near 1e-15.
INDEPENDENT_TOL = 1e-12


def _centre(P: Array) -> Array:
    """Homogeneous unit centre of a camera (right null vector), last coordinate >= 0."""
    C: Array = np.linalg.svd(P)[2][3]
    return C if C[3] >= 0 else -C


def _pixel(P: Array, X: Array) -> Array:
    """Pixel of the homogeneous point X (4,) in camera P."""
    y = P @ X
    pixel: Array = y[:2] / y[2]
    return pixel


def _look_at(centre: Array, target: Array, roll: float) -> Array:
    z = target - centre
    z = z / np.linalg.norm(z)
    helper = np.eye(3)[int(np.argmin(np.abs(z)))]
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    R = np.vstack([x, np.cross(z, x), z])
    R = scenes.rotation_about_axis(np.array([0.0, 0.0, 1.0]), roll) @ R
    return scenes.camera_matrix(K, R, centre)


# --------------------------------------------------------------------------------------------
# The contract, checked on every row
# --------------------------------------------------------------------------------------------


def _assert_contract(res: Triangulation, Ps: Array, xs: Array, H: Array) -> None:
    """Check what ``valid`` and ``in_front`` promise, on every row, in the Euclidean frame.

    ``Ps`` (V, 3, 4) and ``xs`` (V, N, 2) are what was triangulated, in the frame ``H`` of the
    scene (cameras ``P H^-1``); the distances are measured after mapping back with ``H^-1``.
    """
    valid = res.valid
    assert valid.dtype == np.bool_ and valid.shape == (len(res),)
    assert not (res.in_front & ~valid).any()
    assert np.isfinite(res.points[valid]).all()
    assert np.isfinite(res.reprojection_error[valid]).all()
    assert np.isnan(res.points[~valid]).all()
    assert np.isnan(res.reprojection_error[~valid]).all()
    if not valid.any():
        return
    seen = np.asarray(np.isfinite(xs).all(axis=2), dtype=bool)
    X = res.points_h[valid] @ np.linalg.inv(H).T  # back in the scene's frame
    x = X[:, :3] / X[:, 3:]
    centres = np.array([_centre(P @ H) for P in Ps])
    c = centres[:, :3] / centres[:, 3:]
    scale = max(np.linalg.norm(c - c.mean(axis=0), axis=1).max(), 1e-300)
    reach = np.maximum(scale, np.linalg.norm(x - c.mean(axis=0), axis=1))
    seen = seen[:, valid]
    determined = np.zeros(x.shape[0], dtype=bool)
    for v in range(len(Ps)):
        far = np.linalg.norm(x - c[v], axis=1) > INDEPENDENT_TOL * reach
        assert (far | ~seen[v]).all(), "a valid point at an observing camera's centre"
        for w in range(v + 1, len(Ps)):
            baseline = c[w] - c[v]
            if np.linalg.norm(baseline) <= 1e-9 * scale:
                continue  # the same centre: this pair fixes no depth
            u = baseline / np.linalg.norm(baseline)
            off = x - c[v] - np.outer((x - c[v]) @ u, u)
            clear = np.linalg.norm(off, axis=1) > INDEPENDENT_TOL * reach
            determined |= clear & seen[v] & seen[w]
    assert determined.all(), "a valid point with no observing pair that fixes its depth"


# --------------------------------------------------------------------------------------------
# The degenerate families
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Batch:
    """Cameras (V, 3, 4), pixels (V, N, 2) and which rows are degenerate (N,)."""

    Ps: Array
    xs: Array
    degenerate: NDArray[np.bool_]


def _ordinary_scene(rng: np.random.Generator) -> tuple[Array, Array, Array]:
    """Two cameras ~1 m apart and N_ORDINARY points 4-7 m in front of them, with noise."""
    sc = scenes.random_pose(rng, n=N_ORDINARY, sigma=0.5)
    return sc.P0, sc.P1, np.stack((sc.x0, sc.x1))


def _mix(ordinary: Array, odd: Array, rng: np.random.Generator) -> tuple[Array, NDArray[np.bool_]]:
    """Interleave the rows of ``odd`` (V, M, 2) among ``ordinary`` (V, N, 2) at random places."""
    n, m = ordinary.shape[1], odd.shape[1]
    order = rng.permutation(n + m)
    xs = np.concatenate((ordinary, odd), axis=1)[:, order]
    return xs, order >= n


def _epipole_rows(rng: np.random.Generator, which: str) -> Batch:
    """Pixels at one epipole (``"x0"``, ``"x1"``) or both (``"both"``), 3 rows of each."""
    P0, P1, xs = _ordinary_scene(rng)
    e0, e1 = _pixel(P0, _centre(P1)), _pixel(P1, _centre(P0))
    odd = xs[:, :3].copy() + rng.normal(0.0, 2.0, (2, 3, 2))
    if which in ("x0", "both"):
        odd[0] = e0
    if which in ("x1", "both"):
        odd[1] = e1
    mixed, bad = _mix(xs, odd, rng)
    return Batch(np.stack((P0, P1)), mixed, bad)


def _baseline_points(rng: np.random.Generator) -> Batch:
    """Points on the baseline: between the two centres and beyond either, exact projections."""
    P0, P1, xs = _ordinary_scene(rng)
    c0, c1 = (C[:3] / C[3] for C in (_centre(P0), _centre(P1)))
    ts = np.array([0.3, 0.5, -2.0, 3.0])
    X = np.column_stack((c0 + np.outer(ts, c1 - c0), np.ones(4)))
    odd = np.stack([[_pixel(P, Xi) for Xi in X] for P in (P0, P1)])
    mixed, bad = _mix(xs, odd, rng)
    return Batch(np.stack((P0, P1)), mixed, bad)


def _points_at_infinity(rng: np.random.Generator) -> Batch:
    """Directions (w = 0) in front of the cameras: parallel rays, as seen exactly."""
    P0, P1, xs = _ordinary_scene(rng)
    d = rng.normal(0.0, 0.2, (4, 3)) + np.array([0.0, 0.0, 1.0])
    X = np.column_stack((d, np.zeros(4)))
    odd = np.stack([[_pixel(P, Xi) for Xi in X] for P in (P0, P1)])
    mixed, bad = _mix(xs, odd, rng)
    return Batch(np.stack((P0, P1)), mixed, bad)


def _zero_parallax(rng: np.random.Generator) -> Batch:
    """Build a rectified pair with some rows at zero disparity (one pixel in both images)."""
    sc = scenes.rectified(rng, n=N_ORDINARY, sigma=0.3)
    xs = np.stack((sc.x0, sc.x1))
    odd = np.stack((sc.x0[:4], sc.x0[:4]))
    mixed, bad = _mix(xs, odd, rng)
    return Batch(np.stack((sc.P0, sc.P1)), mixed, bad)


def _shared_centre_pair(rng: np.random.Generator, kind: str) -> Batch:
    """Two cameras with one centre: every row is degenerate."""
    P0, _, xs = _ordinary_scene(rng)
    if kind == "same camera":
        P1 = P0.copy()
    else:  # a pure rotation about the centre of camera 0
        C = _centre(P0)
        R = scenes.rotation_about_axis(rng.normal(size=3), rng.uniform(0.05, 0.5))
        M = P0[:, :3] @ R
        P1 = np.hstack((M, (-M @ (C[:3] / C[3]))[:, None]))
    return Batch(np.stack((P0, P1)), xs, np.ones(xs.shape[1], dtype=bool))


def _rig_with_shared_centres(rng: np.random.Generator, views: int) -> Batch:
    """Cameras 0 and 1 share a centre (1 is 0 rotated, or 0 itself for 4 views); the others not.

    Rows seen only by cameras 0 and 1 are degenerate; rows seen by another camera as well are
    ordinary (the rest of the rig fixes their depth).
    """
    X = np.column_stack((rng.uniform(-1.0, 1.0, (N_ORDINARY, 3)), np.ones(N_ORDINARY)))
    centre = np.array([0.0, 0.0, -6.0])
    P0 = _look_at(centre, np.zeros(3), 0.1)
    if views == 4:
        P1 = P0.copy()  # a duplicated camera
    else:
        P1 = _look_at(centre, np.array([0.3, -0.2, 0.0]), -0.4)
    others = [
        _look_at(np.array([4.0 * np.sin(a), 1.0, -6.0 * np.cos(a)]), np.zeros(3), a)
        for a in np.linspace(0.6, 1.4, views - 2)
    ]
    Ps = np.stack([P0, P1, *others])
    xs = np.stack([[_pixel(P, Xi) for Xi in X] for P in Ps])
    xs = xs + rng.normal(0.0, 0.5, xs.shape)
    only_pair = rng.random(N_ORDINARY) < 0.4
    xs[2:, only_pair] = np.nan
    # Some ordinary rows are seen by one of the pair and one other camera only.
    partly = ~only_pair & (rng.random(N_ORDINARY) < 0.3)
    xs[0, partly] = np.nan
    return Batch(Ps, xs, only_pair)


def _point_at_a_third_centre(rng: np.random.Generator) -> Batch:
    """Three cameras; some points lie at the centre of camera 2, which observed them."""
    X = np.column_stack((rng.uniform(-1.0, 1.0, (N_ORDINARY, 3)), np.ones(N_ORDINARY)))
    Ps = np.stack(
        [
            _look_at(np.array([-1.0, 0.0, -6.0]), np.zeros(3), 0.2),
            _look_at(np.array([1.0, 0.2, -6.0]), np.zeros(3), -0.3),
            _look_at(np.array([0.0, -0.5, -3.0]), np.zeros(3), 0.5),
        ]
    )
    xs = np.stack([[_pixel(P, Xi) for Xi in X] for P in Ps])
    xs = xs + rng.normal(0.0, 0.5, xs.shape)
    C2 = _centre(Ps[2])
    odd = np.stack([np.tile(_pixel(P, C2), (3, 1)) for P in Ps[:2]] + [xs[2, :3]])
    mixed, bad = _mix(xs, odd, rng)
    return Batch(Ps, mixed, bad)


def _baseline_in_a_rig(rng: np.random.Generator) -> Batch:
    """Three cameras; points on the baseline of cameras 0 and 1, some also seen by camera 2.

    Seen by cameras 0 and 1 only, such a point is degenerate (their rays coincide); camera 2,
    off that line, fixes the depth of those it observed as well.
    """
    X = np.column_stack((rng.uniform(-1.0, 1.0, (N_ORDINARY, 3)), np.ones(N_ORDINARY)))
    Ps = np.stack(
        [
            _look_at(np.array([-1.0, 0.0, -6.0]), np.zeros(3), 0.3),
            _look_at(np.array([1.0, 0.1, -6.0]), np.zeros(3), -0.2),
            _look_at(np.array([0.5, 2.0, -5.0]), np.zeros(3), 0.7),
        ]
    )
    xs = np.stack([[_pixel(P, Xi) for Xi in X] for P in Ps])
    xs = xs + rng.normal(0.0, 0.5, xs.shape)
    c0, c1 = (C[:3] / C[3] for C in (_centre(Ps[0]), _centre(Ps[1])))
    ts = np.array([0.4, 0.6, 2.0, -1.5])
    on_line = np.column_stack((c0 + np.outer(ts, c1 - c0), np.ones(4)))
    odd = np.stack([[_pixel(P, Xi) for Xi in on_line] for P in Ps])
    odd[2, :2] = np.nan  # the first two seen by cameras 0 and 1 only
    mixed, placed = _mix(xs, odd, rng)
    degenerate = placed & np.isnan(mixed[2, :, 0])
    return Batch(Ps, mixed, degenerate)


TWO_VIEW_FAMILIES: dict[str, Callable[[np.random.Generator], Batch]] = {
    "one pixel at its epipole (image 0)": lambda rng: _epipole_rows(rng, "x0"),
    "one pixel at its epipole (image 1)": lambda rng: _epipole_rows(rng, "x1"),
    "both pixels at their epipoles": lambda rng: _epipole_rows(rng, "both"),
    "points on the baseline": _baseline_points,
    "points at infinity": _points_at_infinity,
    "zero parallax": _zero_parallax,
    "pure rotation": lambda rng: _shared_centre_pair(rng, "pure rotation"),
    "the same camera twice": lambda rng: _shared_centre_pair(rng, "same camera"),
}
#: Families that are degenerate in every frame (points at infinity are finite in a projective
#: frame, where they are ordinary points).
PROJECTIVE_FAMILIES = [
    f for f in TWO_VIEW_FAMILIES if f not in ("points at infinity", "zero parallax")
]
VIEW_FAMILIES: dict[str, Callable[[np.random.Generator], Batch]] = {
    **TWO_VIEW_FAMILIES,
    "three cameras, two co-centred": lambda rng: _rig_with_shared_centres(rng, 3),
    "four cameras, one duplicated": lambda rng: _rig_with_shared_centres(rng, 4),
    "a point at an observing camera's centre": _point_at_a_third_centre,
    "points on the baseline of two of three cameras": _baseline_in_a_rig,
}
FRAMES = ("scene", "affine", "projective")


def _frame(kind: str, seed: int) -> Array:
    if kind == "scene":
        return np.eye(4)
    rng = np.random.default_rng(seed + 7)
    return scenes.random_projective_frame(rng, affine=kind == "affine")


def _in_frame(batch: Batch, H: Array) -> Array:
    H_inv = np.linalg.inv(H)
    return np.asarray(batch.Ps @ H_inv, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# The checks
# --------------------------------------------------------------------------------------------


def _check_two_view(family: str, method: str, frame: str, seed: int, kernel: bool) -> None:
    batch = TWO_VIEW_FAMILIES[family](np.random.default_rng(seed))
    if method == "midpoint" and frame == "projective":
        return  # Euclidean cameras only
    H = _frame(frame, seed)
    Ps = _in_frame(batch, H)
    with use_kernel(kernel):
        res = triangulate(Ps[0], Ps[1], batch.xs[0], batch.xs[1], method=method)  # type: ignore[arg-type]
        _assert_contract(res, Ps, batch.xs, H)
        assert not res.valid[batch.degenerate].any(), np.flatnonzero(batch.degenerate & res.valid)
        ordinary = ~batch.degenerate
        if ordinary.any():
            alone = triangulate(
                Ps[0],
                Ps[1],
                batch.xs[0, ordinary],
                batch.xs[1, ordinary],
                method=method,  # type: ignore[arg-type]
            )
            assert alone.valid.all()
            np.testing.assert_array_equal(res.valid[ordinary], alone.valid)
            np.testing.assert_allclose(res.points[ordinary], alone.points, rtol=1e-9, atol=1e-12)


def _check_views(family: str, method: str, frame: str, seed: int) -> None:
    batch = VIEW_FAMILIES[family](np.random.default_rng(seed))
    H = _frame(frame, seed)
    Ps = _in_frame(batch, H)
    res = triangulate_views(Ps, batch.xs, method=method)  # type: ignore[arg-type]
    _assert_contract(res, Ps, batch.xs, H)
    assert not res.valid[batch.degenerate].any(), np.flatnonzero(batch.degenerate & res.valid)
    ordinary = ~batch.degenerate
    if ordinary.any():
        alone = triangulate_views(Ps, batch.xs[:, ordinary], method=method)  # type: ignore[arg-type]
        assert alone.valid.all()
        np.testing.assert_array_equal(res.valid[ordinary], alone.valid)
        np.testing.assert_allclose(res.points[ordinary], alone.points, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("kernel", [True, False], ids=["kernel", "numpy"])
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("family", list(TWO_VIEW_FAMILIES))
def test_triangulate_keeps_the_contract(family: str, method: str, kernel: bool) -> None:
    for seed in (1, 2):
        _check_two_view(family, method, "scene", seed, kernel)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("frame", ["affine", "projective"])
@pytest.mark.parametrize("family", PROJECTIVE_FAMILIES)
def test_triangulate_keeps_the_contract_in_other_frames(
    family: str, frame: str, method: str
) -> None:
    _check_two_view(family, method, frame, 3, kernel=True)


@pytest.mark.parametrize("method", VIEW_METHODS)
@pytest.mark.parametrize("family", list(VIEW_FAMILIES))
def test_triangulate_views_keeps_the_contract(family: str, method: str) -> None:
    for seed in (1, 2):
        _check_views(family, method, "scene", seed)
        if family in PROJECTIVE_FAMILIES or family not in TWO_VIEW_FAMILIES:
            _check_views(family, method, "projective", seed)


@given(
    seed=st.integers(0, 2**32 - 1),
    family=st.sampled_from(list(TWO_VIEW_FAMILIES)),
    method=st.sampled_from(METHODS),
    frame=st.sampled_from(FRAMES),
    kernel=st.booleans(),
)
def test_property_triangulate(
    seed: int, family: str, method: str, frame: str, kernel: bool
) -> None:
    if family not in PROJECTIVE_FAMILIES and frame == "projective":
        frame = "affine"
    _check_two_view(family, method, frame, seed, kernel)


@given(
    seed=st.integers(0, 2**32 - 1),
    family=st.sampled_from(list(VIEW_FAMILIES)),
    method=st.sampled_from(VIEW_METHODS),
    frame=st.sampled_from(FRAMES),
)
def test_property_triangulate_views(seed: int, family: str, method: str, frame: str) -> None:
    if family in TWO_VIEW_FAMILIES and family not in PROJECTIVE_FAMILIES and frame == "projective":
        frame = "affine"
    _check_views(family, method, frame, seed)


# --------------------------------------------------------------------------------------------
# Named cases
# --------------------------------------------------------------------------------------------


def test_the_kernel_and_numpy_agree_on_every_family() -> None:
    """Same flags, points and errors (to rounding) with and without the compiled kernel."""
    for family, build in TWO_VIEW_FAMILIES.items():
        batch = build(np.random.default_rng(5))
        P0, P1 = batch.Ps
        for method in METHODS:
            out = []
            for kernel in (True, False):
                with use_kernel(kernel):
                    r = triangulate(P0, P1, batch.xs[0], batch.xs[1], method=method)  # type: ignore[arg-type]
                    out.append((r.valid, r.in_front, r.points, r.points_h, r.reprojection_error))
            for a, b in zip(out[0][:4], out[1][:4], strict=True):
                np.testing.assert_array_equal(a, b, err_msg=f"{family} {method}")
            np.testing.assert_allclose(out[0][4], out[1][4], rtol=1e-9, err_msg=family)


def test_a_point_at_a_centre_that_did_not_observe_it_is_valid() -> None:
    """Camera 2's centre seen by cameras 0 and 1 only: their rays fix it."""
    batch = _point_at_a_third_centre(np.random.default_rng(3))
    xs = batch.xs.copy()
    xs[2, batch.degenerate] = np.nan
    for method in VIEW_METHODS:
        res = triangulate_views(batch.Ps, xs, method=method)  # type: ignore[arg-type]
        assert res.valid.all()
        C2 = _centre(batch.Ps[2])
        np.testing.assert_allclose(
            res.points[batch.degenerate], np.tile(C2[:3] / C2[3], (3, 1)), atol=1e-6
        )


def test_degenerate_rows_keep_the_solvers_homogeneous_answer() -> None:
    """Invalid for a degenerate configuration, ``points_h`` still holds what the solver found."""
    batch = _epipole_rows(np.random.default_rng(4), "x0")
    res = triangulate(batch.Ps[0], batch.Ps[1], batch.xs[0], batch.xs[1], method="linear_eigen")
    C1 = _centre(batch.Ps[1])
    got = res.points_h[batch.degenerate]
    assert np.allclose(np.abs(got @ C1), 1.0, atol=1e-9)  # camera 1's centre, up to sign


def test_the_contract_does_not_depend_on_the_units_or_the_origin() -> None:
    """The same scene in millimetres, in kilometres, and 1000 baselines from the origin."""
    base = _epipole_rows(np.random.default_rng(6), "x0")
    for H in (np.diag([1e3, 1e3, 1e3, 1.0]), np.diag([1e-3, 1e-3, 1e-3, 1.0])):
        Ps = _in_frame(base, H)
        for method in ("polynomial", "linear_ls", "lindstrom"):
            res = triangulate(Ps[0], Ps[1], base.xs[0], base.xs[1], method=method)
            _assert_contract(res, Ps, base.xs, H)
            np.testing.assert_array_equal(res.valid, ~base.degenerate)
    H = np.eye(4)
    H[:3, 3] = [600.0, -480.0, 640.0]
    Ps = _in_frame(base, H)
    for method in ("polynomial", "linear_ls"):
        res = triangulate(Ps[0], Ps[1], base.xs[0], base.xs[1], method=method)  # type: ignore[arg-type]
        _assert_contract(res, Ps, base.xs, H)
        np.testing.assert_array_equal(res.valid, ~base.degenerate)


def test_rigs_in_large_or_small_units_are_not_taken_for_shared_centres() -> None:
    """||F|| of unit-norm cameras scales with a power of the unit; the centres stay apart."""
    rng = np.random.default_rng(0)
    sc = scenes.random_pose(rng, n=30, sigma=0.5)
    ref = triangulate(sc.P0, sc.P1, sc.x0, sc.x1)
    for s in (1e-6, 1e6):
        H = np.diag([s, s, s, 1.0])
        P0, P1 = scenes.transform_cameras(sc.P0, sc.P1, H)
        res = triangulate(P0, P1, sc.x0, sc.x1)
        assert res.valid.all()
        np.testing.assert_allclose(res.points / s, ref.points, rtol=1e-7)


def test_observed_pixels_beyond_max_pixel_make_a_view_row_invalid() -> None:
    P0, P1, xs = _ordinary_scene(np.random.default_rng(8))
    xs = xs.copy()
    xs[1, 3] = [1e13, 5.0]
    for method in VIEW_METHODS:
        res = triangulate_views(np.stack((P0, P1)), xs, method=method)  # type: ignore[arg-type]
        assert not res.valid[3] and res.valid[np.arange(N_ORDINARY) != 3].all()
