"""The compiled kernels (``tri_node/triangulation/kernel/``) against the numpy code they replace.

The kernel claims more than closeness: on every row it finishes it performs numpy's IEEE
operations in numpy's order, so ``points_h``, ``points``, ``valid``, ``in_front`` and the
covariance must be *equal* with and without it (``reprojection_error`` to rounding: numpy sums
the reprojections with BLAS). Rows it cannot certify go to numpy, so those are compared too, and
the split over threads must not change a bit. The optimality of both paths against the brute
force is in test_optimality.py: ``correct_matches`` runs the numpy code, ``triangulate`` the
kernel.
"""

from __future__ import annotations

import importlib.util
import itertools
import math
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import time
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
from brute_force import FAMILIES, case_blocks
from numpy.typing import NDArray

from tri_node.allocator import keep_freed_memory
from tri_node.triangulation import _accel, _polynomial, triangulate
from tri_node.triangulation._core import _pair, intersect_corrected
from tri_node.triangulation._lindstrom import lindstrom_columns

FloatArray = NDArray[np.float64]

pytestmark = pytest.mark.skipif(
    not _accel.built() and os.environ.get("TRI_NODE_ALLOW_NO_KERNEL") == "1",
    reason="built without a C compiler (TRI_NODE_ALLOW_NO_KERNEL=1)",
)


def test_the_kernel_is_built_and_enabled() -> None:
    # The install (.ci/bootstrap, colcon) builds it; without it the core runs at numpy's speed,
    # so its absence must not pass silently.
    assert _accel.built(), "tri_node.triangulation._kernel was not built (no C compiler?)"
    assert _accel.enabled()


def _both(
    P0: FloatArray, P1: FloatArray, x0: FloatArray, x1: FloatArray, **kwargs: object
) -> Iterator[dict[str, FloatArray | None]]:
    for flag in (False, True):
        with _accel.use_kernel(flag):
            r = triangulate(P0, P1, x0, x1, **kwargs)  # type: ignore[arg-type]
            yield {
                "points_h": r.points_h,
                "valid": r.valid,
                "converged": r.converged,
                "points": r.points,
                "in_front": r.in_front,
                "error": r.reprojection_error,
                "covariance": r.covariance,
            }


def _assert_same(
    P0: FloatArray, P1: FloatArray, x0: FloatArray, x1: FloatArray, **kwargs: object
) -> None:
    ref, got = _both(P0, P1, x0, x1, **kwargs)
    for key in ("points_h", "valid", "converged", "points", "in_front", "covariance"):
        if ref[key] is None:
            assert got[key] is None
            continue
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key)  # bit for bit
    # numpy reprojects with a BLAS matmul (its own summation order): equal to rounding where
    # the error is defined by the point; behind a camera or at its centre (x0 on its epipole
    # puts the point at camera 1's centre, projecting to 0/0) it is rounding noise in both.
    # Likewise near a camera centre (|w| of the projection small against |P3| |X|), where the
    # pixel's rounding grows as 1 / |w|.
    Xh = ref["points_h"]
    front = ref["in_front"]
    assert Xh is not None and front is not None
    assert got["error"] is not None and ref["error"] is not None
    with np.errstate(invalid="ignore"):
        for P in (P0, P1):
            w = np.abs(Xh @ P[2]) / np.linalg.norm(P[2])
            front = front & (w > 1e-6)
    np.testing.assert_allclose(got["error"][front], ref["error"][front], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(np.isnan(got["error"]), np.isnan(ref["error"]))


#: The two-view methods the kernel runs: the Polynomial method's fast path and Lindstrom's.
KERNEL_METHODS = ("polynomial", "lindstrom")


@pytest.mark.parametrize("method", KERNEL_METHODS)
@pytest.mark.parametrize("family", FAMILIES)
def test_bit_identical_to_numpy_on_every_family(family: str, method: str) -> None:
    blocks = [b for b in case_blocks() if b.family == family]
    for block in blocks:
        _assert_same(block.P0, block.P1, block.x0, block.x1, method=method)


@pytest.mark.parametrize("method", KERNEL_METHODS)
def test_bit_identical_with_covariance_and_in_one_large_batch(method: str) -> None:
    blocks = [b for b in case_blocks() if b.family == "c1_near"][:5]
    b = blocks[0]
    x0 = np.concatenate([blk.x0 for blk in blocks])
    x1 = np.concatenate([blk.x1 for blk in blocks])
    _assert_same(b.P0, b.P1, x0, x1, sigma_px=1.5, method=method)


def _rig() -> tuple[FloatArray, FloatArray]:
    K = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])
    angle = np.deg2rad(3.0)
    R = np.array(
        [[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0], [-np.sin(angle), 0.0, np.cos(angle)]]
    )
    P0 = K @ np.hstack((np.eye(3), np.zeros((3, 1))))
    P1 = K @ R @ np.hstack((np.eye(3), -np.array([[0.3], [0.05], [0.02]])))
    return P0, P1


def _epipoles_px(P0: FloatArray, P1: FloatArray) -> tuple[FloatArray, FloatArray]:
    F, _ = _pair(P0.tobytes(), P1.tobytes())
    assert F is not None
    U, _, Vt = np.linalg.svd(F)
    e0, e1 = Vt[2], U[:, 2]
    return e0[:2] / e0[2], e1[:2] / e1[2]


@pytest.mark.parametrize("method", KERNEL_METHODS)
def test_bit_identical_on_the_hard_rows(method: str) -> None:
    """Compare on the rows where the fast path is most likely to be wrong.

    Epipole neighbourhoods (both orientations), points exactly on the epipoles, outliers, t at
    infinity, NaN, implausible pixels and sizes that are not multiples of the kernel's chunk.
    """
    P0, P1, x0, x1 = _hard_rows()
    for size in (x0.shape[0], 1, 2, 127, 128, 129, 257, 999):
        _assert_same(P0, P1, x0[:size], x1[:size], method=method)
    _assert_same(P0, P1, x0[:0], x1[:0], method=method)


def _hard_rows() -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Return the rig and 1,000 matches, many where the fast path is most likely wrong."""
    P0, P1 = _rig()
    e0, e1 = _epipoles_px(P0, P1)
    rng = np.random.default_rng(7)
    n = 1000
    x0 = rng.uniform(0, 640, (n, 2))
    x1 = x0 + rng.normal(0, 5, (n, 2)) + [-40.0, 0.0]
    x0[:100] = e0 + rng.normal(0, 1e-3, (100, 2)) * rng.choice([1e-6, 1e-2, 1, 1e2], (100, 1))
    x1[100:200] = e1 + rng.normal(0, 1e-3, (100, 2)) * rng.choice([1e-6, 1e-2, 1, 1e2], (100, 1))
    x0[200:210], x1[200:210] = e0, e1  # on both epipoles: no optimum (invalid)
    x0[210:220] = e0  # exactly on one epipole
    x1[220:300] = rng.uniform(-5000, 5000, (80, 2))  # gross outliers
    x0[300, 0] = np.nan
    x1[301, 1] = np.inf
    x0[302] = 1e13  # beyond MAX_PIXEL
    x1[303] = -1e200
    return P0, P1, x0, x1


#: setup.py's compile flags for the kernel (checked against setup.py below).
_KERNEL_FLAGS = ("-O3", "-std=c99", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math")
_ROOT = Path(__file__).resolve().parent.parent
#: The kernel's sources: its C files and the folder of their shared header.
_KERNEL_DIR = _ROOT / "tri_node/triangulation/kernel"
_KERNEL_SOURCES = sorted(_KERNEL_DIR.glob("*.c"))


def test_the_variant_builds_use_setup_py_s_flags_and_sources() -> None:
    setup = (_ROOT / "setup.py").read_text()
    for flag in _KERNEL_FLAGS:
        assert f'"{flag}"' in setup, flag
    assert '"tri_node/triangulation/kernel/*.c"' in setup
    assert _KERNEL_SOURCES and (_KERNEL_DIR / "kernel.h").is_file()


@pytest.fixture(scope="module")
def kernel_variants(tmp_path_factory: pytest.TempPathFactory) -> dict[str, ModuleType]:
    """Build and load the kernel for one x86-64 level at a time (no target_clones)."""
    if platform.machine() != "x86_64" or not sys.platform.startswith("linux"):
        pytest.skip("the kernel's variants are x86-64 Linux builds")
    compiler = shutil.which("gcc")
    if compiler is None:
        pytest.skip("no gcc to build the kernel's variants")
    directory = tmp_path_factory.mktemp("kernel_variants")
    suffix = sysconfig.get_config_var("EXT_SUFFIX")
    include = sysconfig.get_paths()["include"]
    variants = {}
    for march in ("x86-64", "x86-64-v2"):
        path = directory / f"{march}{suffix}"
        subprocess.run(
            [
                compiler,
                "-shared",
                "-fPIC",
                *_KERNEL_FLAGS,
                "-pthread",
                f"-march={march}",
                "-DTRI_NODE_NO_CLONES",
                f"-I{include}",
                f"-I{_KERNEL_DIR}",
                *map(str, _KERNEL_SOURCES),
                "-o",
                str(path),
            ],
            check=True,
            capture_output=True,
            timeout=300,
        )
        spec = importlib.util.spec_from_file_location(f"variant_{march}._kernel", path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        variants[march] = module
    return variants


def test_every_compiled_variant_gives_the_same_bits(
    kernel_variants: dict[str, ModuleType], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The baseline and SSE4.2 builds against the clone this CPU runs (AVX2 or AVX-512).

    The clones differ only in vector width, so every output must be equal; a change that let
    one clone fuse, reorder or shuffle differently would pass the other tests on one machine
    and change the bits on another.
    """
    from tri_node.triangulation import _kernel

    for n, bad in ((1, None), (3, None), (127, None), (129, 5), (2000, None), (5001, 4000)):
        arguments, out, error = _records_case(n, 11, bad)
        rows = _kernel.records(*arguments, out, error, 1e12, 1)
        reference = (rows, out.tobytes(), error.tobytes())
        for march, module in kernel_variants.items():
            out[...], error[...] = 0, 0.0
            rows = module.records(*arguments, out, error, 1e12, 1)
            assert (rows, out.tobytes(), error.tobytes()) == reference, (march, n)
    cases = [_hard_rows()] + [(b.P0, b.P1, b.x0, b.x1) for b in case_blocks()[::7]]
    fields = ("points_h", "valid", "converged", "in_front", "reprojection_error")
    for (P0, P1, x0, x1), method in itertools.product(cases, KERNEL_METHODS):
        r = triangulate(P0, P1, x0, x1, method=method)  # type: ignore[arg-type]
        reference_fields = [getattr(r, f) for f in fields]
        for march, module in kernel_variants.items():
            monkeypatch.setattr(_accel, "_module", module)
            r = triangulate(P0, P1, x0, x1, method=method)  # type: ignore[arg-type]
            monkeypatch.undo()
            for name, want in zip(fields, reference_fields, strict=True):
                message = f"{march} {method} {name}"
                np.testing.assert_array_equal(getattr(r, name), want, err_msg=message)


def test_the_three_row_outcomes_happen_and_fallback_rows_match_numpy() -> None:
    # Configuration 1 far at the highest noise: the family with most uncertified rows.
    blocks = [
        b
        for b in case_blocks()
        if b.family == "c1_far" and b.sigma == max(blk.sigma for blk in case_blocks())
    ]
    P0, P1 = blocks[0].P0, blocks[0].P1
    x0 = np.concatenate([b.x0 for b in blocks if np.array_equal(b.P0, P0)])
    x1 = np.concatenate([b.x1 for b in blocks if np.array_equal(b.P0, P0)])
    F, _ = _pair(P0.tobytes(), P1.tobytes())
    assert F is not None
    epi = _polynomial.conditioned_epipoles(F, x0[:, 0], x0[:, 1], x1[:, 0], x1[:, 1])
    # Both points on the kernel's own epipoles (to rounding): no optimum.
    x0[:3] = epi[0][:2] / epi[0][2]
    x1[:3] = epi[1][:2] / epi[1][2]
    assert _polynomial.conditioned_epipoles(F, x0[:, 0], x0[:, 1], x1[:, 0], x1[:, 1]) == epi
    X, status = _accel.polynomial(F, epi[0], epi[1], P0, P1, x0, x1)
    assert set(np.unique(status)) == {_accel.DONE, _accel.UNUSABLE, _accel.FALLBACK}
    assert (status[:3] == _accel.UNUSABLE).all() and np.isnan(X[:3]).all()
    _assert_same(P0, P1, x0, x1)


def test_lindstrom_hands_on_the_rows_numpy_hands_on_and_no_others() -> None:
    # numpy gives the Polynomial method the rows Lindstrom's two iterations leave not
    # stationary and the linear method those whose corrected x0 is on its epipole; the kernel
    # flags exactly those rows and finishes every other one.
    P0, P1, x0, x1 = _hard_rows()
    usable = np.isfinite(x0).all(axis=1) & np.isfinite(x1).all(axis=1)
    usable &= (np.abs(x0) <= 1e12).all(axis=1) & (np.abs(x1) <= 1e12).all(axis=1)
    x0, x1 = x0[usable], x1[usable]
    F, _ = _pair(P0.tobytes(), P1.tobytes())
    assert F is not None
    _, status = _accel.lindstrom(F, P0, P1, x0, x1)
    columns = (np.ascontiguousarray(c) for c in (x0[:, 0], x0[:, 1], x1[:, 0], x1[:, 1]))
    *corrected, stationary = lindstrom_columns(F, *columns)
    _, on_epipole = intersect_corrected(P0, P1, F, *corrected)
    assert (~stationary).sum() > 50 and (stationary & on_epipole).sum() > 50
    np.testing.assert_array_equal(status == _accel.FALLBACK, ~stationary | on_epipole)


@pytest.mark.parametrize("method", KERNEL_METHODS)
@pytest.mark.parametrize("threads", [2, 3, 5])
def test_threads_do_not_change_a_bit(threads: int, method: str) -> None:
    P0, P1 = _rig()
    rng = np.random.default_rng(11)
    n = _accel.PARALLEL_MIN_ROWS + 1001
    x0 = rng.uniform(0, 640, (n, 2))
    x1 = x0 + rng.normal(0, 3, (n, 2)) + [-40.0, 0.0]
    x1[::97] = rng.uniform(-3000, 3000, (x1[::97].shape[0], 2))  # some fallback rows
    out = {}
    for count in (1, threads):
        with _accel.use_threads(count):
            assert _accel.threads_for(n) == count
            r = triangulate(P0, P1, x0, x1, method=method)  # type: ignore[arg-type]
            out[count] = (r.points_h, r.points, r.reprojection_error, r.in_front, r.valid)
    for a, b in zip(out[1], out[threads], strict=True):
        np.testing.assert_array_equal(a, b)


def test_small_calls_stay_on_one_thread() -> None:
    with _accel.use_threads(4):
        assert _accel.threads_for(_accel.PARALLEL_MIN_ROWS - 1) == 1
        assert _accel.threads_for(_accel.PARALLEL_MIN_ROWS) == 4


def _records_case(
    n: int, seed: int, bad: int | None = None
) -> tuple[tuple[FloatArray, ...], NDArray[np.void], FloatArray]:
    """Return the inputs of ``_kernel.records`` for n rows of the rig, row ``bad`` behind."""
    from tri_node.triangulation._core import kernel_frame

    P0, P1 = _rig()
    rng = np.random.default_rng(seed)
    X = np.column_stack((rng.uniform(-1, 1, (n, 2)), rng.uniform(2, 6, n), np.ones(n)))
    if bad is not None:
        X[bad, 2] = -3.0
    x0 = (X @ P0.T)[:, :2] / (X @ P0.T)[:, 2:]
    x1 = (X @ P1.T)[:, :2] / (X @ P1.T)[:, 2:]
    x0 += rng.normal(0, 0.5, x0.shape)
    x1 += rng.normal(0, 0.5, x1.shape)
    frame = kernel_frame(P0, P1, x0, x1)
    assert frame is not None
    arguments = frame.arguments()
    out = np.zeros(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("e", "f4"), ("id", "u4")])
    return arguments, out, np.zeros(n)


@pytest.mark.parametrize("bad", [None, 0, 129, 511, 512, 513, 5000, 9999])
def test_records_split_over_threads_and_run_as_jobs_give_the_same_answer(bad: int | None) -> None:
    from tri_node.triangulation import _kernel

    n = 10_000
    arguments, out, error = _records_case(n, 3, bad)
    answers = []
    for threads in (1, 2, 3, 7):
        out[...], error[...] = 0, 0.0
        rows = _kernel.records(*arguments, out, error, 1e12, threads)
        answers.append((rows, out.tobytes(), error.tobytes()))
    # Jobs: the pool thread and the waiting owner share the rows in blocks of 512, in an order
    # that depends on timing; waited at once (the owner takes most blocks) or after a while.
    for pause in (0.0, 0.0, 0.0, 1e-4, 1e-3, 0.0):
        out[...], error[...] = 0, 0.0
        job = _kernel.records_start(*arguments, out, error, 1e12)
        time.sleep(pause)
        answers.append((job.wait(), out.tobytes(), error.tobytes()))
    # The first row that needs the general path, whatever the split (the rows after it may
    # differ: each thread stops at its own first bad row).
    assert {a[0] for a in answers} == {n if bad is None else bad}
    if bad is None:
        assert len({a[1:] for a in answers}) == 1
        r = triangulate(arguments[3], arguments[4], arguments[6], arguments[7])
        assert np.array_equal(out["x"], r.points[:, 0].astype(np.float32))
        assert np.array_equal(error, r.reprojection_error)


@pytest.mark.parametrize("kind", ["behind", "huge u0", "huge v1", "nan u1", "inf v0"])
@pytest.mark.parametrize("row", [0, 1, 127, 128, 200, 299])
def test_records_return_the_first_row_that_needs_the_general_path(kind: str, row: int) -> None:
    # The kernel scans each chunk of 128 rows for a bad one without branching, then looks for
    # it: the answer must still be the first such row, and the rows before it the good ones.
    from tri_node.triangulation import _kernel

    n = 300
    arguments, good_out, good_error = _records_case(n, 5)
    assert _kernel.records(*arguments, good_out, good_error, 1e6) == n
    arguments, out, error = _records_case(n, 5, row if kind == "behind" else None)
    if kind != "behind":
        pixels = [arguments[6].copy(), arguments[7].copy()]
        value, name = kind.split()
        image, column = {"u0": (0, 0), "v0": (0, 1), "u1": (1, 0), "v1": (1, 1)}[name]
        pixels[image][row, column] = 1e7 if value == "huge" else float(value)
        arguments = (*arguments[:6], *pixels)
    assert _kernel.records(*arguments, out, error, 1e6) == row
    chunk_start = row - row % 128  # rows of earlier chunks are final
    assert out[:chunk_start].tobytes() == good_out[:chunk_start].tobytes()
    assert error[:chunk_start].tobytes() == good_error[:chunk_start].tobytes()


def _carry_case(n: int) -> tuple[Any, NDArray[np.void], NDArray[np.void], Any]:
    """Input records with fields to carry, output records with room for them, and the plan."""
    rng = np.random.default_rng(9)
    layout = [("u", "<f4"), ("id", "<u4"), ("pad", "u1"), ("w", "<f8", (2,))]
    source = np.zeros(n, dtype=layout)
    source["id"] = rng.integers(0, 2**32, n, dtype=np.uint64)
    source["w"] = rng.normal(size=(n, 2))
    points = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("e", "f4")]
    out = np.zeros(n, dtype=[*points, ("w", "<f8", (2,)), ("id", "<u4")])
    plan = _accel.carry_plan(source.dtype, out.dtype, ["id", "w"])
    assert plan is not None
    return source, out, source.view(np.uint8).reshape(n, -1), plan


@pytest.mark.parametrize("job", [False, True])
@pytest.mark.parametrize("bad", [None, 700])
def test_records_carry_fields_and_take_the_median_like_numpy(job: bool, bad: int | None) -> None:
    from tri_node.triangulation import _kernel

    n = 1500  # three blocks of a job, shared by the pool thread and the waiting owner
    arguments, _, error = _records_case(n, 4, bad)
    source, out, src, plan = _carry_case(n)
    median = np.full(1, -1.0)
    call = _kernel.records_start if job else _kernel.records
    answer = call(*arguments, out, error, 1e12, 1, src, plan, 64, median)
    rows = answer.wait() if job else answer
    assert rows == (n if bad is None else bad)
    done = n if bad is None else bad - bad % 128  # whole chunks before the bad one are final
    assert np.array_equal(out["id"][:done], source["id"][:done])
    assert out["w"][:done].tobytes() == source["w"][:done].tobytes()
    if bad is None:
        assert median[0] == _kernel.sample_median(error, 64)
        plain = np.zeros_like(out)
        assert _kernel.records(*arguments, plain, np.empty(n), 1e12) == n
        for name in ("x", "y", "z", "e"):  # the points as without carried fields
            assert plain[name].tobytes() == out[name].tobytes()
    else:
        assert median[0] == -1.0  # not every row done: no median


@pytest.mark.parametrize("job", [False, True])
@pytest.mark.parametrize("bad", [None, 700])
def test_records_write_the_errors_packed_as_the_records_hold_them(
    job: bool, bad: int | None
) -> None:
    from tri_node.triangulation import _kernel

    n = 1500
    arguments, out, error = _records_case(n, 4, bad)
    packed = np.full(n, -1.0, dtype=np.float32)
    call = _kernel.records_start if job else _kernel.records
    answer = call(*arguments, out, error, 1e12, 1, None, None, 0, None, packed)
    rows = answer.wait() if job else answer
    assert rows == (n if bad is None else bad)
    done = n if bad is None else bad - bad % 128  # whole chunks before the bad one are final
    field = out.view(np.float32).reshape(n, -1)[:, 3]  # reprojection_error, offset 12
    assert packed[:done].tobytes() == field[:done].tobytes()
    assert np.array_equal(packed[:done], error[:done].astype(np.float32))
    plain = np.zeros_like(out)
    _kernel.records(*arguments, plain, np.empty(n), 1e12)
    assert plain.tobytes()[: done * out.itemsize] == out.tobytes()[: done * out.itemsize]
    strided = np.zeros(2 * n, np.float32)[::2]
    for wrong in (np.zeros(n, np.float64), np.zeros(n - 1, np.float32), strided):
        with pytest.raises((ValueError, BufferError)):
            call(*arguments, out, error, 1e12, 1, None, None, 0, None, wrong)
    read_only = np.zeros(n, np.float32)
    read_only.flags.writeable = False
    with pytest.raises((ValueError, BufferError)):
        call(*arguments, out, error, 1e12, 1, None, None, 0, None, read_only)


def test_carry_plan_refuses_fields_a_byte_copy_would_not_convert() -> None:
    source = np.dtype([("id", ">u4"), ("k", "<u2")])
    points = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("e", "f4")]
    output = np.dtype([*points, ("id", "<u4"), ("k", "<u2")])
    plan = _accel.carry_plan(source, output, ["k"])
    assert plan is not None and plan.tolist() == [[4, 20, 2]]
    assert _accel.carry_plan(source, output, ["id", "k"]) is None  # another byte order


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ("into x", "over x, y, z"),
        ("past the output", "outside its input or output"),
        ("past the input", "outside its input or output"),
        ("rows", "src must be"),
        ("plan only", "go together"),
        ("no median array", "a sample needs median"),
    ],
)
def test_records_reject_a_bad_carry_or_median(change: str, needle: str) -> None:
    from tri_node.triangulation import _kernel

    n = 20
    arguments, _, error = _records_case(n, 4)
    _, out, src, plan = _carry_case(n)
    plan = plan.copy()
    extras: list[Any] = [src, plan, 0, None]
    if change == "into x":
        plan[0, 1] = 8
    elif change == "past the output":
        plan[0, 1] = out.itemsize - 2
    elif change == "past the input":
        plan[0, 0] = src.shape[1] - 1
    elif change == "rows":
        extras[0] = src[:-1]
    elif change == "plan only":
        extras[0] = None
    elif change == "no median array":
        extras[2] = 16
    for call in (_kernel.records, _kernel.records_start):
        with pytest.raises(ValueError, match=needle):
            call(*arguments, out, error, 1e12, 1, *extras)


def _row_layouts(x: FloatArray) -> Iterator[tuple[str, FloatArray]]:
    """``x`` (N, 2) as the kernel may get it: packed, rows apart, rows apart and unaligned."""
    n = x.shape[0]
    yield "packed", np.ascontiguousarray(x)
    wide = np.zeros((n, 4))
    wide[:, 2:] = x  # x1 of read_matches' (N, 4) array: rows 32 bytes apart
    yield "rows 32 bytes apart", wide[:, 2:]
    raw = bytearray(n * 20 + 4)
    odd: FloatArray = np.ndarray((n, 2), np.float64, buffer=raw, offset=4, strides=(20, 8))
    odd[...] = x
    yield "rows 20 bytes apart, unaligned", odd


def _float32_layouts(x: FloatArray) -> Iterator[tuple[str, NDArray[np.float32]]]:
    """float32 ``x`` as a message holds it: packed, or u, v inside 20-byte records."""
    yield "float32 packed", np.ascontiguousarray(x, dtype=np.float32)
    records = np.zeros(x.shape[0], dtype=[("id", "<u4"), ("u", "<f4"), ("v", "<f4"), ("w", "<f8")])
    records["u"], records["v"] = x[:, 0], x[:, 1]
    flat: NDArray[np.float32] = np.ndarray(
        (x.shape[0], 2), np.float32, buffer=records, offset=4, strides=(20, 4)
    )
    yield "float32 in records", flat


def test_records_read_pixel_rows_in_any_row_layout_with_the_same_bits() -> None:
    from tri_node.triangulation import _kernel

    n = 1_000
    arguments, out, error = _records_case(n, 5, None)
    x0, x1 = arguments[6], arguments[7]
    want = None
    for (name0, a), (name1, b) in zip(_row_layouts(x0), _row_layouts(x1), strict=True):
        out[...], error[...] = 0, 0.0
        rows = _kernel.records(*arguments[:6], a, b, out, error, 1e12, 2)
        got = (rows, out.tobytes(), error.tobytes())
        want = got if want is None else want
        assert got == want, (name0, name1)
    assert want is not None and want[0] == n
    # float32 pixels give the bits of their float64 cast (the widening is exact), down to the
    # conditioning frame that the epipoles are computed in.
    from tri_node.triangulation._core import kernel_frame

    P0, P1 = arguments[3], arguments[4]
    a32, b32 = x0.astype(np.float32), x1.astype(np.float32)
    frame64 = kernel_frame(P0, P1, a32.astype(np.float64), b32.astype(np.float64))
    assert frame64 is not None
    cast64 = frame64.arguments()
    out[...], error[...] = 0, 0.0
    rows = _kernel.records(*cast64, out, error, 1e12, 2)
    want32 = (rows, out.tobytes(), error.tobytes())
    assert rows == n
    for (name0, a), (name1, b) in zip(_float32_layouts(a32), _float32_layouts(b32), strict=True):
        frame = kernel_frame(P0, P1, a, b)
        assert frame is not None and frame.x0 is a and frame.x1 is b  # read in place
        direct = frame.arguments()
        for mine, theirs in zip(direct[:6], cast64[:6], strict=True):
            assert mine.tobytes() == theirs.tobytes()
        out[...], error[...] = 0, 0.0
        rows = _kernel.records(*direct, out, error, 1e12, 2)
        assert (rows, out.tobytes(), error.tobytes()) == want32, (name0, name1)
    # x1 alone strided, x0 packed; and a job.
    out[...], error[...] = 0, 0.0
    rows = _kernel.records_start(*arguments[:7], list(_row_layouts(x1))[2][1], out, error, 1e12)
    assert (rows.wait(), out.tobytes(), error.tobytes()) == want


def test_records_refuse_pixel_arrays_whose_pairs_are_not_adjacent() -> None:
    from tri_node.triangulation import _kernel

    arguments, out, error = _records_case(100, 5, None)
    x0 = arguments[6]
    for bad in (x0[::-1], np.asfortranarray(x0), np.ascontiguousarray(x0.T).T, x0.reshape(-1)):
        with pytest.raises(ValueError, match="x0 and x1 must be"):
            _kernel.records(*arguments[:6], bad, arguments[7], out, error, 1e12)
    # _core hands such arrays over as a contiguous copy instead.
    from tri_node.triangulation._core import _pixel_rows

    assert _pixel_rows(x0[::-1]).flags.c_contiguous
    assert np.array_equal(_pixel_rows(x0[::-1]), x0[::-1])


def test_jobs_keep_their_arrays_alive_finish_in_any_wait_order_and_can_be_dropped() -> None:
    import gc

    from tri_node.triangulation import _kernel

    expected, jobs, outputs = [], [], []
    for seed in range(12):
        arguments, out, error = _records_case(3000 + 17 * seed, seed)
        _kernel.records(*arguments, out, error, 1e12)
        expected.append((out.tobytes(), error.tobytes()))
        fresh_out, fresh_error = np.zeros_like(out), np.zeros_like(error)
        copies = tuple(np.array(a) for a in arguments)  # only the job refers to these
        jobs.append(_kernel.records_start(*copies, fresh_out, fresh_error, 1e12))
        outputs.append((fresh_out, fresh_error))
        del copies
    gc.collect()
    arguments, out, error = _records_case(5000, 99)
    dropped = _kernel.records_start(*arguments, out, error, 1e12)
    del dropped  # freed unwaited: it waits for its rows first
    assert np.isfinite(error).all() and (error > 0).all()
    for k in (5, 0, 11, 3, 1, 2, 4, 6, 7, 8, 9, 10):  # any order
        assert jobs[k].wait() == len(outputs[k][1])
        assert jobs[k].wait() == len(outputs[k][1])  # again: the same answer
        assert (outputs[k][0].tobytes(), outputs[k][1].tobytes()) == expected[k]


@pytest.mark.skipif(not hasattr(os, "fork"), reason="no fork on this platform")
def test_a_job_started_before_fork_finishes_in_the_child() -> None:
    from tri_node.triangulation import _kernel

    arguments, out, error = _records_case(50_000, 4)
    reference_out, reference_error = np.zeros_like(out), np.zeros_like(error)
    _kernel.records(*arguments, reference_out, reference_error, 1e12)
    job = _kernel.records_start(*arguments, out, error, 1e12)
    # And one that carries fields and takes the median, whose last block may be in flight.
    source, carried, src, plan = _carry_case(50_000)
    median, carried_error = np.full(1, -1.0), np.zeros_like(error)
    extras = (1, src, plan, 1024, median)
    job2 = _kernel.records_start(*arguments, carried, carried_error, 1e12, *extras)
    expected_median = _kernel.sample_median(reference_error, 1024)
    pid = os.fork()
    if pid == 0:  # the child: the pool's workers did not come along
        ok = job.wait() == 50_000 and out.tobytes() == reference_out.tobytes()
        ok = ok and job2.wait() == 50_000 and median[0] == expected_median
        ok = ok and np.array_equal(carried["id"], source["id"])
        fresh = _kernel.records_start(*arguments, np.zeros_like(out), np.zeros_like(error), 1e12)
        ok = ok and fresh.wait() == 50_000
        with _accel.use_threads(2):
            ok = ok and _kernel.records(*arguments, out, error, 1e12, 2) == 50_000
        os._exit(0 if ok else 1)
    assert job.wait() == 50_000
    assert out.tobytes() == reference_out.tobytes()
    assert job2.wait() == 50_000 and median[0] == expected_median
    assert np.array_equal(carried["id"], source["id"])
    _, status = os.waitpid(pid, 0)
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0


def _normalising_cases() -> Iterator[tuple[FloatArray, FloatArray]]:
    rng = np.random.default_rng(5)
    for trial in range(600):
        n = int(rng.integers(0, 3000))
        x = rng.normal(size=(n, 2)) * rng.choice([1e-3, 1.0, 300.0, 1e6]) + rng.normal() * 100
        if trial % 3 == 0 and n:
            bad = rng.random(n) < 0.2
            x[bad, int(rng.integers(0, 2))] = rng.choice([np.nan, np.inf, -np.inf, 1e300])
        if trial % 5 == 0:
            x = np.round(x)  # ties
        if trial % 13 == 0:
            x[:] = np.nan
        yield x[:, 0], x[:, 1]  # strided views, as the core passes them


def test_normalising_matches_numpy_exactly() -> None:
    for u, v in _normalising_cases():
        with _accel.use_kernel(False):
            ref = _polynomial._normalising(u, v)
        with _accel.use_kernel(True):
            got = _polynomial._normalising(u, v)
        assert got == ref, (u.shape, ref, got)


def test_frames_match_the_quantised_numpy_frames_exactly() -> None:
    cases = list(_normalising_cases())
    for (u0, v0), (u1, v1) in zip(cases, cases[1:] + cases[:1], strict=True):
        if u0.shape != u1.shape:
            continue
        with _accel.use_kernel(False):
            ref = (
                _polynomial._quantised(*_polynomial._normalising(u0, v0)),
                _polynomial._quantised(*_polynomial._normalising(u1, v1)),
            )
        got = _accel.frames(u0, v0, u1, v1, _polynomial.SAMPLE)
        assert np.array(got).tobytes() == np.array(ref).tobytes(), (u0.shape, ref, got)
    # Rounding half to even, as Python's round: centres on odd and even multiples of half a grid.
    for centre in (0.0625, 0.1875, -0.0625, -0.01, -0.0, 1e300, -1e300):
        u = np.full(3, centre)
        with _accel.use_kernel(False):
            ref = _polynomial._quantised(*_polynomial._normalising(u, u))
        got = _accel.frames(u, u, u, u, 256)
        assert np.array(got).tobytes() == np.array((ref, ref)).tobytes(), (centre, ref, got)


def test_quantised_frame_is_coarse_and_shared_by_similar_batches() -> None:
    for k, cu, cv in [(1.0, 0.3, -7.9), (1 / 300.0, 320.4, 241.0), (1 / 3e6, 1e5, -2e5)]:
        kq, cuq, cvq = _polynomial._quantised(k, cu, cv)
        assert kq <= k < 2 * kq and np.log2(kq) == round(np.log2(kq))
        grid = 0.125 / kq
        assert abs(cuq - cu) <= grid / 2 and abs(cvq - cv) <= grid / 2
    P0, P1 = _rig()
    F, _ = _pair(P0.tobytes(), P1.tobytes())
    assert F is not None
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 640, (2000, 2))
    y = x + rng.normal(0, 0.5, x.shape)  # the next frame: same scene, new noise
    a = _polynomial.conditioned_epipoles(F, x[:, 0], x[:, 1], x[:, 0], x[:, 1])
    b = _polynomial.conditioned_epipoles(F, y[:, 0], y[:, 1], y[:, 0], y[:, 1])
    assert a[0] is b[0] and a[1] is b[1]  # one cached frame
    assert np.linalg.norm(F @ a[0]) < 1e-15 and np.linalg.norm(a[1] @ F) < 1e-15


def test_kernel_rejects_buffers_of_the_wrong_size() -> None:
    from tri_node.triangulation import _kernel  # type: ignore[attr-defined]

    P0, P1 = _rig()
    F = np.eye(3)
    e = np.ones(3)
    x = np.zeros((4, 2))
    X = np.empty((3, 4))  # one row short
    with pytest.raises(ValueError, match="X: expected"):
        _kernel.polynomial(F, e, e, P0, P1, x, x, X, np.empty(4, dtype=np.uint8))
    with pytest.raises(ValueError, match="P0: expected"):
        _kernel.polynomial(F, e, e, P0[:2], P1, x, x, np.empty((4, 4)), np.empty(4, np.uint8))
    with pytest.raises(ValueError, match="two float64 or float32 vectors"):
        _kernel.normalising(np.zeros(3), np.zeros(4), 256)
    out = np.zeros(4, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("e", "<f4")])
    with pytest.raises(ValueError, match="wrong size"):  # error one row short
        _kernel.records(F, e, e, P0, P1, np.ones(4), x, x, out, np.empty(3), 1e12)
    with pytest.raises(ValueError, match="float64 or float32"):  # pixels: no other type
        x16 = x.astype(np.float16)
        _kernel.records(F, e, e, P0, P1, np.ones(4), x16, x, out, np.empty(4), 1e12)
    with pytest.raises(ValueError, match="expected float64"):  # the rest: float64 only
        e32 = e.astype(np.float32)
        _kernel.records(F, e32, e, P0, P1, np.ones(4), x, x, out, np.empty(4), 1e12)
    with pytest.raises(ValueError, match="wrong size"):  # records shorter than 16 bytes
        small = np.zeros(4, dtype=[("x", "<f4"), ("y", "<f4")])
        _kernel.records(F, e, e, P0, P1, np.ones(4), x, x, small, np.empty(4), 1e12)
    with pytest.raises(ValueError, match="four float64 or float32 vectors"):
        _kernel.frames(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3, np.int32), 256)
    with pytest.raises(TypeError):
        _kernel.polynomial(F, e, e, P0, P1, x, x, X)  # missing status
    with pytest.raises(ValueError, match="X: expected"):
        _kernel.lindstrom(F, P0, P1, x, x, X, np.empty(4, dtype=np.uint8))
    with pytest.raises(ValueError, match="x1: expected"):
        _kernel.lindstrom(F, P0, P1, x, x[:3], np.empty((4, 4)), np.empty(4, np.uint8))


def test_keep_freed_memory_applies_on_linux() -> None:
    import sys

    applied = keep_freed_memory()
    assert applied is sys.platform.startswith("linux")  # glibc here
    assert keep_freed_memory() is applied  # idempotent


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc")
@pytest.mark.parametrize(("threads", "expected"), [("1", 1), ("2", 2)])
def test_tri_node_threads_1_keeps_background_jobs_on_the_calling_thread(
    threads: str, expected: int
) -> None:
    import subprocess
    import sys

    script = (
        "import os, numpy as np\n"
        "from test_kernel import _records_case\n"
        "from tri_node.triangulation import _accel, _core\n"
        "arguments, out, error = _records_case(2000, 1)\n"
        "job = _accel.records_start(_accel.KernelFrame(*arguments), out, error, 1e12)\n"
        "assert job.wait()\n"
        "print(len(os.listdir('/proc/self/task')))\n"
    )
    env = dict(
        os.environ,
        TRI_NODE_THREADS=threads,
        OPENBLAS_NUM_THREADS="1",
        OMP_NUM_THREADS="1",
        MKL_NUM_THREADS="1",
    )
    here = os.path.dirname(__file__)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [here, env.get("PYTHONPATH", "")]))
    result = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert int(result.stdout.strip()) == expected  # the main thread (+ one pool worker)


def test_sample_median_is_the_pipelines_numpy_median_bit_for_bit() -> None:
    from tri_node.triangulation.records import median as median_of

    MEDIAN_SAMPLE = 1024  # the pipeline's sample

    rng = np.random.default_rng(8)
    sizes = [0, 1, 2, 3, 4, 1023, 1024, 1025, 2047, 2048, 2049, 5000, 100_003]
    sizes += [int(k) for k in rng.integers(1, 20_000, 60)]
    for trial, n in enumerate(sizes):
        values = rng.gamma(2.0, 0.3, n)  # reprojection errors: non-negative
        if trial % 4 == 1:
            values = np.round(values, 1)  # ties
        if trial % 7 == 2 and n:
            values[int(rng.integers(0, n))] = np.inf
        if trial % 5 == 3 and n:
            values[:: max(1, n // 3)] = np.nan  # NaN in the sample (index 0 is always in it)
        if trial % 9 == 4:
            values = np.zeros(n) if trial % 2 else rng.integers(0, 2, n) * 0.5  # few values
        step = -(-n // MEDIAN_SAMPLE) if n > MEDIAN_SAMPLE else 1
        expected = median_of(values[::step])
        got = _accel.sample_median(values, MEDIAN_SAMPLE)
        assert (math.isnan(got) and math.isnan(expected)) or got == expected, (n, got, expected)
        assert math.isnan(expected) or np.float64(got).tobytes() == np.float64(expected).tobytes()
