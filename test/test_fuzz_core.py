"""Property-based fuzzing of the triangulation core's input validation (Hypothesis).

Invariants, for arbitrary arguments of arbitrary shape, dtype and value:

* every public function either returns a result of the documented shapes or raises
  ``ValueError`` (not its subclass ``LinAlgError``, which means a numerical routine failed on
  input that validation let through); never ``TypeError``, ``IndexError``, ``OverflowError``;
* with valid cameras, any real dtype and any values (NaN, inf, tiny, large), a row whose input
  is not finite comes back invalid, every valid row has a finite point, and every valid row in
  front of the cameras a finite reprojection error;
* N = 0 works everywhere.

Finite values are drawn up to ``LARGE`` = 3.4e38 in magnitude, the largest FLOAT32 (what a
FLOAT32 matches cloud can carry): from about 1e70 on the core has known bugs, pinned at the end
as strict xfails (each names the input, the expected and the actual behaviour) for the owner of
``tri_node/triangulation`` to fix; raise ``LARGE`` when they are.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tri_node.triangulation import (
    METHODS,
    VIEW_METHODS,
    Method,
    Triangulation,
    correct_matches,
    fundamental_from_projections,
    triangulate,
    triangulate_views,
)

P0 = np.hstack([np.eye(3), np.zeros((3, 1))])
P1 = np.array([[1.0, 0.0, 0.0, -1.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
F01 = fundamental_from_projections(P0, P1)


@contextmanager
def only_value_errors() -> Iterator[list[ValueError]]:
    """Let a ValueError pass (recorded); anything else propagates and fails the test.

    Floating-point warnings are silenced: huge inputs legitimately overflow on the way.
    """
    caught: list[ValueError] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            yield caught
        except np.linalg.LinAlgError:
            raise
        except ValueError as err:
            caught.append(err)


# --------------------------------------------------------------------------------------------
# Strategies
# --------------------------------------------------------------------------------------------

real_dtypes = st.sampled_from(
    [np.float64, np.float32, np.float16, np.int64, np.int32, np.int8, np.uint8, np.uint64]
)
odd_dtypes = st.sampled_from(
    [np.bool_, np.complex128, np.object_, np.str_, np.bytes_, "datetime64[s]", "timedelta64[s]"]
)
#: Largest finite magnitude drawn (see the module docstring).
LARGE = 3.4e38
wild_floats = st.one_of(
    st.floats(min_value=-LARGE, max_value=LARGE),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e-320, LARGE, -LARGE, 1e-154]),
)
shapes = hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=4)


def _cast(values: np.ndarray, dtype: np.dtype[Any]) -> np.ndarray:
    """Cast float64 values to a narrower float (huge ones become inf, as on the wire)."""
    with np.errstate(over="ignore"):
        return values.astype(dtype)


def _as_array(value: Any) -> np.ndarray | None:
    """``np.asarray(value)``, or None for what numpy cannot make an array of (ragged lists)."""
    try:
        return np.asarray(value)
    except ValueError:
        return None


@st.composite
def arrays_of_any_kind(draw: st.DrawFn, shape: Any = None) -> Any:
    """Arrays of any shape and dtype, or things that are not arrays at all."""
    kind = draw(st.sampled_from(["real", "odd", "python"]))
    the_shape = draw(shapes) if shape is None else shape
    if kind == "real":
        dtype = np.dtype(draw(real_dtypes))
        if dtype.kind == "f":
            return _cast(draw(hnp.arrays(np.float64, the_shape, elements=wild_floats)), dtype)
        return draw(hnp.arrays(dtype, the_shape))
    if kind == "odd":
        return np.zeros(the_shape, dtype=draw(odd_dtypes))
    return draw(
        st.sampled_from(
            [None, "x", b"x", 3, 2.5, [], [[1, 2], [3]], [[1.0, 2.0]], {"u": 1}, object()]
        )
    )


points_any = arrays_of_any_kind()
cameras_any = st.one_of(arrays_of_any_kind(), arrays_of_any_kind(shape=(3, 4)))


@st.composite
def good_points(draw: st.DrawFn, n: int | None = None) -> np.ndarray:
    """(N, 2) real arrays with any values: NaN, inf, huge, tiny."""
    rows = draw(st.integers(0, 6)) if n is None else n
    dtype = np.dtype(draw(st.sampled_from([np.float64, np.float32, np.int32])))
    if dtype.kind == "f":
        return _cast(draw(hnp.arrays(np.float64, (rows, 2), elements=wild_floats)), dtype)
    return draw(hnp.arrays(dtype, (rows, 2)))


@st.composite
def good_cameras(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    """Two finite rank-3 cameras with distinct centres, randomly scaled and perturbed."""
    A = P0 + draw(hnp.arrays(np.float64, (3, 4), elements=st.floats(-0.3, 0.3)))
    B = P1 + draw(hnp.arrays(np.float64, (3, 4), elements=st.floats(-0.3, 0.3)))
    scale = draw(st.sampled_from([1.0, 1e-6, 1e6, 700.0]))
    return A * scale, B * draw(st.sampled_from([1.0, -2.0, 1e3]))


def check_result(res: Triangulation, n: int) -> None:
    """Shapes and the finiteness contract of a Triangulation of ``n`` points."""
    assert res.points_h.shape == (n, 4)
    assert res.points.shape == (n, 3)
    for name in ("reprojection_error", "valid", "in_front", "converged", "parallax_deg"):
        assert getattr(res, name).shape == (n,), name
    assert res.valid.dtype == np.bool_
    ok = res.valid
    assert np.isfinite(res.points[ok]).all()
    # A valid point on a camera's principal plane reprojects to infinity (not in front).
    seen = ok & res.in_front
    assert np.isfinite(res.reprojection_error[seen]).all()
    assert (res.reprojection_error[ok & ~np.isnan(res.reprojection_error)] >= 0).all()


# --------------------------------------------------------------------------------------------
# Anything in, ValueError or a result out
# --------------------------------------------------------------------------------------------


@given(P0_=cameras_any, P1_=cameras_any, x0=points_any, x1=points_any)
def test_triangulate_raises_only_value_errors(P0_: Any, P1_: Any, x0: Any, x1: Any) -> None:
    with only_value_errors() as errors:
        res = triangulate(P0_, P1_, x0, x1)
    if not errors:
        check_result(res, np.asarray(x0).shape[0])


@given(x0=points_any, x1=points_any, method=st.sampled_from(METHODS))
def test_triangulate_with_good_cameras_checks_the_points(x0: Any, x1: Any, method: Method) -> None:
    with only_value_errors() as errors:
        res = triangulate(P0, P1, x0, x1, method=method)
    a0, a1 = _as_array(x0), _as_array(x1)
    well_formed = (
        a0 is not None
        and a1 is not None
        and a0.ndim == 2
        and a0.shape[1:] == (2,)
        and a0.shape == a1.shape
        and a0.dtype.kind in "iuf"
        and a1.dtype.kind in "iuf"
    )
    assert bool(errors) != well_formed, (x0, x1, errors)
    if not errors and a0 is not None:
        check_result(res, a0.shape[0])


@given(
    cameras=good_cameras(),
    data=st.data(),
    method=st.sampled_from(METHODS),
    sigma=st.sampled_from([None, 0.5]),
)
def test_any_values_come_back_flagged_not_raised(
    cameras: tuple[np.ndarray, np.ndarray], data: st.DataObject, method: Method, sigma: Any
) -> None:
    x0 = data.draw(good_points())
    x1 = data.draw(good_points(n=x0.shape[0]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            res = triangulate(*cameras, x0, x1, method=method, sigma_px=sigma)
        except ValueError as err:
            # Only midpoint may refuse cameras, and only for not being of the form (M | -Mc).
            assert method == "midpoint", err
            return
    check_result(res, x0.shape[0])
    finite = np.isfinite(x0.astype(np.float64)).all(axis=1) & np.isfinite(
        x1.astype(np.float64)
    ).all(axis=1)
    assert not res.valid[~finite].any()
    if sigma is not None and res.covariance is not None:
        assert res.covariance.shape == (x0.shape[0], 3, 3)


@given(method=st.one_of(st.text(max_size=12), st.none(), st.integers(), st.just(["polynomial"])))
def test_unknown_method_is_a_value_error_naming_it(method: Any) -> None:
    if method in METHODS:
        return
    with pytest.raises(ValueError, match="method must be one of"):
        triangulate(P0, P1, np.zeros((1, 2)), np.zeros((1, 2)), method=method)


@given(F=arrays_of_any_kind(), x0=points_any, x1=points_any, cost=st.sampled_from(["l2", "l1"]))
def test_correct_matches_raises_only_value_errors(F: Any, x0: Any, x1: Any, cost: str) -> None:
    with only_value_errors() as errors:
        y0, y1 = correct_matches(F, x0, x1, cost=cost)  # type: ignore[arg-type]
    if not errors:
        n = np.asarray(x0).shape[0]
        assert y0.shape == y1.shape == (n, 2)


@given(x0=good_points(), data=st.data(), cost=st.sampled_from(["l2", "l1"]))
def test_correct_matches_with_a_good_f_accepts_any_values(
    x0: np.ndarray, data: st.DataObject, cost: str
) -> None:
    x1 = data.draw(good_points(n=x0.shape[0]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        y0, y1 = correct_matches(F01, x0, x1, cost=cost)  # type: ignore[arg-type]
    assert y0.shape == y1.shape == x0.shape
    assert y0.dtype == y1.dtype == np.float64


@given(A=cameras_any, B=cameras_any)
def test_fundamental_raises_only_value_errors(A: Any, B: Any) -> None:
    with only_value_errors() as errors:
        F = fundamental_from_projections(A, B)
    if not errors:
        assert F.shape == (3, 3)


@given(cameras=good_cameras())
def test_fundamental_of_good_cameras_is_unit_and_finite(
    cameras: tuple[np.ndarray, np.ndarray],
) -> None:
    F = fundamental_from_projections(*cameras)
    assert np.isfinite(F).all()
    assert np.linalg.norm(F) == pytest.approx(1.0)


@given(Ps=arrays_of_any_kind(), xs=arrays_of_any_kind(), method=st.sampled_from(VIEW_METHODS))
def test_triangulate_views_raises_only_value_errors(Ps: Any, xs: Any, method: str) -> None:
    with only_value_errors() as errors:
        res = triangulate_views(Ps, xs, method=method)  # type: ignore[arg-type]
    if not errors:
        check_result(res, np.asarray(xs).shape[1])


@given(data=st.data(), views=st.integers(2, 4), method=st.sampled_from(VIEW_METHODS))
def test_triangulate_views_with_good_cameras_accepts_any_values(
    data: st.DataObject, views: int, method: str
) -> None:
    n = data.draw(st.integers(0, 5))
    Ps = np.stack(
        [P0, P1, P0 + np.array([[0, 0, 0, 0], [0, 0, 0, -1.0], [0, 0, 0, 0]]), P1 * 2][:views]
    )
    xs = np.stack([data.draw(good_points(n=n)).astype(np.float64) for _ in range(views)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = triangulate_views(Ps, xs, method=method)  # type: ignore[arg-type]
    check_result(res, n)
    seen = np.isfinite(xs).all(axis=2).sum(axis=0)
    assert not res.valid[seen < 2].any()


@pytest.mark.parametrize("method", METHODS)
def test_empty_input_works_for_every_method(method: Method) -> None:
    res = triangulate(P0, P1, np.zeros((0, 2)), np.zeros((0, 2), dtype=np.float32), method=method)
    check_result(res, 0)


# --------------------------------------------------------------------------------------------
# Found by the fuzzing: inputs the core does not handle yet (behaviour as of commit 7ea9ae6)
# --------------------------------------------------------------------------------------------
# Without ``raises=``: each stays an expected failure whatever form the bug takes, and turns into
# a failure (XPASS, strict) once fixed, so that its marker is removed.

X = np.array([[0.1, 0.2]])
X1 = np.array([[0.2, 0.2]])


def raises_value_error(call: Callable[[], object]) -> None:
    """Check that ``call`` raises a validation ValueError (a LinAlgError propagates)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            call()
        except np.linalg.LinAlgError:
            raise
        except ValueError:
            return
    pytest.fail("no ValueError raised")


def test_regression_string_sigma_is_a_value_error() -> None:
    raises_value_error(lambda: triangulate(P0, P1, X, X1, sigma_px="1"))  # type: ignore[arg-type]


def test_regression_huge_sigma_is_a_value_error_or_works() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            res = triangulate(P0, P1, X, X1, sigma_px=1e300)
        except ValueError:
            return
    assert res.covariance is not None


def test_regression_huge_f_is_rejected_or_gives_finite_points() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            y0, y1 = correct_matches(np.full((3, 3), 1e308), X, X1)
        except np.linalg.LinAlgError:
            raise
        except ValueError:
            return
    assert np.isfinite(y0).all() and np.isfinite(y1).all()


def test_regression_tiny_rank_one_f_is_a_value_error() -> None:
    raises_value_error(lambda: correct_matches(np.diag([0.0, 0.0, 1e-300]), X, X1))


def test_regression_subnormal_camera_gives_no_nan_fundamental() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            F = fundamental_from_projections(np.eye(3, 4) * 1e-320, P1)
        except ValueError:
            return
    assert np.isfinite(F).all()


def demo_rows() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    from tri_node.demo import demo_scene

    scene = demo_scene(np.random.default_rng(0), n=50)
    return scene.P0, scene.P1, scene.x0.copy(), scene.x1


def test_regression_one_huge_match_does_not_invalidate_the_others() -> None:
    A, B, x0, x1 = demo_rows()
    x0[7] = 1e160
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = triangulate(A, B, x0, x1)
    assert np.count_nonzero(res.valid) == 49


def test_regression_one_max_float_match_does_not_raise() -> None:
    A, B, x0, x1 = demo_rows()
    x0[7] = 1.7e308
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = triangulate(A, B, x0, x1)
    assert not res.valid[7] and np.count_nonzero(res.valid) == 49


def test_regression_a_1e70_pixel_does_not_raise() -> None:
    A = np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.25]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = triangulate(A, P1, [[1e70, 0.0]], [[1.0, 1.0]], method="poly_abs")
    assert res.valid.shape == (1,)
