"""``tri_node bench core``: throughput of every triangulation method against OpenCV.

All cases run in one process, one after the other, with BLAS limited to one thread and OpenCV
to one thread, on one seeded stereo scene: a 640x480 rig with f = 700 px, a 0.2 m baseline and a
slight rotation, points 2-20 m in front, 1 px Gaussian noise on every coordinate. For each size N
and each case the wall time of one call is measured ``--repeats`` times and the median reported,
as µs per point, points per second and the speed-up over OpenCV's optimal pipeline
(``cv2.correctMatches`` then ``cv2.triangulatePoints``): ``t_opencv_optimal / t_method``.

The thread limits must be in the environment before numpy loads its BLAS: ``tri_node bench``
sets them before it imports this module (:func:`tri_node.bench.cli.limit_threads`); when numpy
was loaded with other settings (say, by a test runner calling :func:`main`), :func:`main` runs
the benchmark in a child process instead.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

from tri_node.bench.cli import THREAD_VARS, threads_limited
from tri_node.bench.common import (
    MachineInfo,
    add_json_option,
    head,
    make_scene,
    parse_count,
    parse_positive,
    write_json,
)
from tri_node.data.scenes import Scene
from tri_node.triangulation import (
    METHODS,
    Method,
    fundamental_from_projections,
    triangulate,
    triangulate_views,
)
from tri_node.triangulation.records import use_kernel

__all__ = [
    "CASES",
    "CASE_LABELS",
    "OPENCV_LINEAR",
    "OPENCV_OPTIMAL",
    "POLYNOMIAL_NUMPY",
    "VIEW_CASES",
    "CaseResult",
    "ConventionCheck",
    "build_parser",
    "check_opencv_convention",
    "epipolar_residual",
    "format_tables",
    "format_view_tables",
    "main",
    "opencv_correct",
    "opencv_linear",
    "opencv_optimal",
    "run_benchmark",
    "run_case",
    "run_views_benchmark",
    "views_scene",
]

#: The two OpenCV reference cases, after the methods of :data:`METHODS`.
OPENCV_OPTIMAL = "opencv_optimal"
OPENCV_LINEAR = "opencv_linear"
#: The Polynomial method with the compiled kernel switched off, its derived fields included (the
#: kernel computes them in the same pass): the numpy reference, side by side.
POLYNOMIAL_NUMPY = "polynomial_numpy"
CASES: tuple[str, ...] = (*METHODS, POLYNOMIAL_NUMPY, OPENCV_OPTIMAL, OPENCV_LINEAR)
CASE_LABELS = {
    POLYNOMIAL_NUMPY: "polynomial, numpy only (kernel off; with derived fields)",
    OPENCV_OPTIMAL: "OpenCV correctMatches + triangulatePoints",
    OPENCV_LINEAR: "OpenCV triangulatePoints alone",
}

DEFAULT_SIZES = (1_000, 10_000, 100_000, 1_000_000)
QUICK_SIZES = (1_000, 10_000)
DEFAULT_REPEATS = 5
DEFAULT_MAX_SECONDS = 60.0
WARMUP_POINTS = 1_000

Array = NDArray[np.float64]


def opencv_correct(F: Array, x0: Array, x1: Array) -> tuple[Array, Array]:
    """Correct matches with ``cv2.correctMatches`` in tri_node's convention.

    OpenCV's F satisfies ``points2^T F points1 = 0``, so with ``points1 = x0`` and
    ``points2 = x1`` it is the same matrix as tri_node's ``x1^T F x0 = 0``.

    Parameters
    ----------
    F : ndarray, shape (3, 3)
        Fundamental matrix with ``x1^T F x0 = 0``.
    x0, x1 : ndarray, shape (N, 2)
        Pixels in images 0 and 1, N >= 1.

    Returns
    -------
    x0_hat, x1_hat : ndarray, shape (N, 2)
        Corrected pixels (NaN where OpenCV failed).
    """
    new0, new1 = cv2.correctMatches(F, x0.reshape(1, -1, 2), x1.reshape(1, -1, 2))
    return (
        np.asarray(new0, dtype=np.float64).reshape(-1, 2),
        np.asarray(new1, dtype=np.float64).reshape(-1, 2),
    )


def opencv_optimal(P0: Array, P1: Array, F: Array, x0: Array, x1: Array) -> Array:
    """OpenCV's optimal pipeline: correctMatches, then triangulatePoints.

    Returns
    -------
    ndarray, shape (4, N)
        Homogeneous points as ``cv2.triangulatePoints`` returns them.
    """
    x0_hat, x1_hat = opencv_correct(F, x0, x1)
    return np.asarray(cv2.triangulatePoints(P0, P1, x0_hat.T, x1_hat.T))


def opencv_linear(P0: Array, P1: Array, x0: Array, x1: Array) -> Array:
    """``cv2.triangulatePoints`` alone (OpenCV's linear method); returns shape (4, N)."""
    return np.asarray(cv2.triangulatePoints(P0, P1, x0.T, x1.T))


def epipolar_residual(F: Array, x0: Array, x1: Array) -> Array:
    """Normalised epipolar residual ``|x1^T F x0| / (||F|| ||x0|| ||x1||)``, shape (N,).

    ``x0`` and ``x1`` (shape (N, 2), pixels) are taken homogeneous with last coordinate 1.
    """
    h0 = np.column_stack((x0, np.ones(len(x0))))
    h1 = np.column_stack((x1, np.ones(len(x1))))
    num = np.abs(np.einsum("ni,ij,nj->n", h1, F, h0))
    den = np.linalg.norm(F) * np.linalg.norm(h0, axis=1) * np.linalg.norm(h1, axis=1)
    return np.asarray(num / den)


@dataclass(frozen=True)
class ConventionCheck:
    """Evidence that the benchmark feeds OpenCV the right F (``x1^T F x0 = 0``).

    Attributes
    ----------
    residual_as_used : float
        Largest normalised residual ``|x1^T F x0|`` of OpenCV's corrected points.
    residual_transposed : float
        The same with ``F^T``: large when the convention is as used.
    median_shift_px : float
        Median distance (pixels) between measured and corrected points; about the noise level
        when F is right, far larger when OpenCV was given the transposed matrix.
    """

    residual_as_used: float
    residual_transposed: float
    median_shift_px: float

    @property
    def ok(self) -> bool:
        """Whether the corrected points satisfy our F and not its transpose."""
        return self.residual_as_used < 1e-9 and self.residual_transposed > 1e3 * max(
            self.residual_as_used, 1e-15
        )


def check_opencv_convention(scene: Scene) -> ConventionCheck:
    """Run ``cv2.correctMatches`` on ``scene`` and measure which F its output satisfies."""
    F = fundamental_from_projections(scene.P0, scene.P1)
    x0_hat, x1_hat = opencv_correct(F, scene.x0, scene.x1)
    finite = np.isfinite(x0_hat).all(axis=1) & np.isfinite(x1_hat).all(axis=1)
    x0_hat, x1_hat = x0_hat[finite], x1_hat[finite]
    shift = np.hypot(*(x0_hat - scene.x0[finite]).T) + np.hypot(*(x1_hat - scene.x1[finite]).T)
    return ConventionCheck(
        residual_as_used=float(epipolar_residual(F, x0_hat, x1_hat).max()),
        residual_transposed=float(epipolar_residual(F.T, x0_hat, x1_hat).max()),
        median_shift_px=float(np.median(shift)),
    )


@dataclass(frozen=True)
class CaseResult:
    """Timing of one case (a method at one size N).

    Attributes
    ----------
    case : str
        A name of :data:`CASES`.
    n : int
        Number of points per call.
    times_s : tuple of float
        Wall time of each timed call, in seconds (empty when skipped or failed).
    valid_fraction : float
        Fraction of points returned valid (finite and not at infinity for OpenCV), or NaN.
    note : str
        Why the case was skipped or failed; empty otherwise.
    """

    case: str
    n: int
    times_s: tuple[float, ...] = ()
    valid_fraction: float = float("nan")
    note: str = ""

    @property
    def measured(self) -> bool:
        """Whether at least one call was timed."""
        return bool(self.times_s)

    @property
    def median_s(self) -> float:
        """Median wall time of one call in seconds (NaN if not measured)."""
        return statistics.median(self.times_s) if self.times_s else float("nan")

    @property
    def us_per_point(self) -> float:
        """Median time per point in microseconds."""
        return 1e6 * self.median_s / self.n

    @property
    def points_per_s(self) -> float:
        """Median throughput in points per second."""
        return self.n / self.median_s


def _runner(case: str, scene: Scene, F: Array) -> Callable[[], float]:
    """Return a callable that runs ``case`` once on ``scene`` and returns its valid fraction."""
    P0, P1, x0, x1 = scene.P0, scene.P1, scene.x0, scene.x1

    def homogeneous_valid(X_h: Array) -> float:
        w = X_h[3]
        ok = np.isfinite(X_h).all(axis=0) & (np.abs(w) > 1e-12 * np.linalg.norm(X_h, axis=0))
        return float(ok.mean())

    if case == OPENCV_OPTIMAL:
        return lambda: homogeneous_valid(opencv_optimal(P0, P1, F, x0, x1))
    if case == OPENCV_LINEAR:
        return lambda: homogeneous_valid(opencv_linear(P0, P1, x0, x1))
    if case == POLYNOMIAL_NUMPY:

        def numpy_only() -> float:
            with use_kernel(False):
                result = triangulate(P0, P1, x0, x1, method="polynomial")
                _ = result.points, result.reprojection_error, result.in_front
            return float(result.valid.mean())

        return numpy_only
    method = cast(Method, case)
    return lambda: float(triangulate(P0, P1, x0, x1, method=method).valid.mean())


def _time_once(run: Callable[[], float]) -> tuple[float, float]:
    """Time one call of ``run`` with the garbage collector paused; return (seconds, result)."""
    gc.collect()
    gc.disable()
    try:
        start = time.perf_counter()
        result = run()
        elapsed = time.perf_counter() - start
    finally:
        gc.enable()
    return elapsed, result


def run_case(
    case: str,
    scene: Scene,
    F: Array,
    *,
    repeats: int,
    max_seconds: float,
    predicted_s: float | None,
) -> CaseResult:
    """Time ``case`` on ``scene``: up to ``repeats`` calls within ``max_seconds``.

    Parameters
    ----------
    case : str
        A name of :data:`CASES`.
    scene : Scene
        Cameras and N correspondences.
    F : ndarray, shape (3, 3)
        Fundamental matrix of the scene (for OpenCV's pipeline).
    repeats : int
        Number of timed calls wanted.
    max_seconds : float
        Time budget of the case: the case is skipped when ``predicted_s`` exceeds it, and no
        further call starts once the calls so far have used it.
    predicted_s : float or None
        Expected duration of one call (from the previous size), or None if unknown.

    Returns
    -------
    CaseResult
        The timings, or the reason the case was skipped or failed.
    """
    n = len(scene.x0)
    if predicted_s is not None and predicted_s > max_seconds:
        note = f"skipped: one call would take ~{predicted_s:.0f} s > {max_seconds:g} s"
        return CaseResult(case, n, note=note)
    run = _runner(case, scene, F)
    times: list[float] = []
    valid = float("nan")
    try:
        while len(times) < repeats and sum(times) < max_seconds:
            elapsed, valid = _time_once(run)
            times.append(elapsed)
    except Exception as err:  # report the failure in the table, do not lose the other cases
        return CaseResult(case, n, note=f"failed: {type(err).__name__}: {err}")
    return CaseResult(case, n, tuple(times), valid)


def _label(case: str) -> str:
    return CASE_LABELS.get(case, case)


def format_tables(results: Sequence[CaseResult], *, repeats: int) -> str:
    """Render the results as one Markdown table per size N.

    Parameters
    ----------
    results : sequence of CaseResult
        Every case at every size, as :func:`run_benchmark` returns them.
    repeats : int
        Number of calls requested per case (for the table captions).

    Returns
    -------
    str
        Markdown text; the speed-up column is ``t_opencv_optimal / t_method`` per point.
    """
    lines: list[str] = []
    for n in sorted({r.n for r in results}):
        rows = [r for r in results if r.n == n]
        reference = next((r for r in rows if r.case == OPENCV_OPTIMAL and r.measured), None)
        lines += [
            f"### N = {n:,} points (median of up to {repeats} calls)",
            "",
            "| method | calls | median [ms] | µs/point | points/s | valid | speed-up vs OpenCV "
            "optimal |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for r in rows:
            if not r.measured:
                note = r.note if len(r.note) <= 80 else r.note[:77] + "..."
                lines.append(f"| {_label(r.case)} | 0 | {note} | | | | |")
                continue
            speedup = f"{reference.median_s / r.median_s:.2f}×" if reference else "n/a"
            lines.append(
                f"| {_label(r.case)} | {len(r.times_s)} | {1e3 * r.median_s:.3f} "
                f"| {r.us_per_point:.3g} | {r.points_per_s:,.0f} | {100 * r.valid_fraction:.1f}% "
                f"| {speedup} |"
            )
        lines.append("")
    return "\n".join(lines)


def run_benchmark(
    sizes: Sequence[int],
    *,
    cases: Sequence[str] = CASES,
    repeats: int = DEFAULT_REPEATS,
    max_seconds: float = DEFAULT_MAX_SECONDS,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[CaseResult], Scene]:
    """Time every case at every size on one seeded scene.

    Parameters
    ----------
    sizes : sequence of int
        Numbers of points N, each >= 1; run in increasing order so that a slow case can be
        skipped at the larger sizes from its time at the smaller ones.
    cases : sequence of str, optional
        Names from :data:`CASES`.
    repeats : int, optional
        Timed calls per case (the median is reported).
    max_seconds : float, optional
        Time budget per case, in seconds (see :func:`run_case`).
    seed : int, optional
        Seed of the scene.
    progress : callable, optional
        Called with one line of text after each case.

    Returns
    -------
    results : list of CaseResult
        One per (size, case).
    scene : Scene
        The scene of the largest size (every size uses its first N points).
    """
    sizes = sorted(sizes)
    scene = make_scene(sizes[-1], rng=np.random.default_rng(seed))
    F = fundamental_from_projections(scene.P0, scene.P1)
    warm = head(scene, min(WARMUP_POINTS, sizes[0]))
    for case in cases:  # first calls pay for imports and caches; keep them out of the timings
        with contextlib.suppress(Exception):  # a failing case is reported by its timed run
            _runner(case, warm, F)()
    per_point: dict[str, float] = {}
    results: list[CaseResult] = []
    for n in sizes:
        sub = head(scene, n)
        for case in cases:
            predicted = per_point[case] * n if case in per_point else None
            result = run_case(
                case, sub, F, repeats=repeats, max_seconds=max_seconds, predicted_s=predicted
            )
            if result.measured:
                per_point[case] = result.median_s / n
            elif case in per_point and not result.note.startswith("skipped"):
                del per_point[case]
            results.append(result)
            if progress is not None:
                status = f"{1e3 * result.median_s:.2f} ms" if result.measured else result.note
                progress(f"N={n:>9,} {_label(case):<44} {status}")
    return results, scene


#: ``--views V`` (V > 2): ``triangulate_views``' two methods, with the compiled kernel and
#: with numpy only, side by side.
VIEW_CASES: tuple[str, ...] = (
    "optimal",
    "optimal_numpy",
    "linear_eigen",
    "linear_eigen_numpy",
)


def views_scene(n: int, views: int, *, seed: int = 0, outliers: float = 0.0) -> tuple[Array, Array]:
    """Return the benchmark's scene seen by ``views`` cameras: (V, 3, 4) cameras, (V, N, 2) pixels.

    Camera k sits 0.2 k m to the right of camera 0, rotated by k times the stereo rig's small
    rotation; the points and the noise are drawn as in :func:`~tri_node.bench.common.make_scene`
    (f = 700 px, depths 2-20 m, 1 px Gaussian noise); every camera observes every point. In a
    share ``outliers`` of the points one camera, drawn at random, has a wrong match instead: a
    pixel uniform in the 640 x 480 image.
    """
    rng = np.random.default_rng(seed)
    scene = make_scene(n, rng=rng)
    K = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])
    Ps = []
    for k in range(views):
        angle = k * np.array([0.01, -0.03, 0.005])
        R, _ = cv2.Rodrigues(angle)
        Ps.append(K @ R @ np.hstack((np.eye(3), [[-0.2 * k], [0.0], [0.0]])))
    cameras = np.array(Ps)
    X = np.column_stack((scene.X, np.ones(n)))
    y = np.einsum("vij,nj->vni", cameras, X)
    xs = y[..., :2] / y[..., 2:] + rng.standard_normal((views, n, 2))
    if outliers > 0:
        rows = np.flatnonzero(rng.random(n) < outliers)
        wrong = rng.integers(0, views, rows.size)
        xs[wrong, rows] = rng.uniform((0.0, 0.0), (640.0, 480.0), (rows.size, 2))
    return cameras, np.ascontiguousarray(xs)


#: Distinct frames that ``--missing`` cycles through, one a call.
STREAM_FRAMES = 8


def views_stream(
    n: int, views: int, *, seed: int = 0, outliers: float = 0.0, missing: float = 0.0
) -> tuple[Array, list[Array]]:
    """Return the cameras and :data:`STREAM_FRAMES` frames of a stream on :func:`views_scene`.

    Frame k is the scene of seed ``seed + k`` (new points, new noise, new wrong matches) with a
    share ``missing`` of its observations dropped (NaN), at random; a point left with fewer
    than two keeps cameras 0 and 1.
    """
    rng = np.random.default_rng([seed, 1])
    cameras = views_scene(1, views, seed=seed)[0]
    frames = []
    for k in range(STREAM_FRAMES):
        xs = views_scene(n, views, seed=seed + k, outliers=outliers)[1]
        keep = rng.random((views, n)) >= missing
        keep[:2, keep.sum(axis=0) < 2] = True
        xs[~keep] = np.nan
        frames.append(xs)
    return cameras, frames


def run_views_benchmark(
    sizes: Sequence[int],
    views: int,
    *,
    repeats: int = DEFAULT_REPEATS,
    max_seconds: float = DEFAULT_MAX_SECONDS,
    seed: int = 0,
    outliers: float = 0.0,
    missing: float | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[CaseResult]:
    """Time :data:`VIEW_CASES` at every size on the scene of :func:`views_scene`.

    With ``missing`` (a share, 0 included) each call takes the next frame of
    :func:`views_stream` instead of the same frame every time, as a node's stream does.
    """
    sizes = sorted(sizes)
    if missing is None:
        cameras, xs = views_scene(sizes[-1], views, seed=seed, outliers=outliers)
        frames = [xs]
    else:
        cameras, frames = views_stream(
            sizes[-1], views, seed=seed, outliers=outliers, missing=missing
        )

    def runner(case: str, n: int) -> Callable[[], float]:
        method = "optimal" if case.startswith("optimal") else "linear_eigen"
        subs = [xs[:, :n] for xs in frames]
        calls = [0]

        def run() -> float:
            sub = subs[calls[0] % len(subs)]
            calls[0] += 1
            with use_kernel(not case.endswith("_numpy")):
                result = triangulate_views(cameras, sub, method=method)  # type: ignore[arg-type]
            return float(result.valid.mean())

        return run

    for case in VIEW_CASES:  # warm-up: imports and caches
        runner(case, min(WARMUP_POINTS, sizes[0]))()
    results: list[CaseResult] = []
    per_point: dict[str, float] = {}
    for n in sizes:
        for case in VIEW_CASES:
            predicted = per_point[case] * n if case in per_point else None
            if predicted is not None and predicted > max_seconds:
                note = f"skipped: one call would take ~{predicted:.0f} s > {max_seconds:g} s"
                results.append(CaseResult(case, n, note=note))
                continue
            run = runner(case, n)
            times: list[float] = []
            valid = float("nan")
            while len(times) < repeats and sum(times) < max_seconds:
                elapsed, valid = _time_once(run)
                times.append(elapsed)
            result = CaseResult(case, n, tuple(times), valid)
            per_point[case] = result.median_s / n
            results.append(result)
            if progress is not None:
                progress(f"N={n:>9,} views={views} {case:<20} {1e3 * result.median_s:.2f} ms")
    return results


def format_view_tables(results: Sequence[CaseResult], *, views: int, repeats: int) -> str:
    """Render ``--views`` results as one Markdown table per size, kernel against numpy."""
    lines: list[str] = []
    for n in sorted({r.n for r in results}):
        rows = {r.case: r for r in results if r.n == n}
        lines += [
            f"### N = {n:,} points, {views} views (median of up to {repeats} calls)",
            "",
            "| method | calls | median [ms] | µs/point | points/s | valid | speed-up vs numpy |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for case, r in rows.items():
            if not r.measured:
                lines.append(f"| {case} | 0 | {r.note} | | | | |")
                continue
            numpy_case = rows.get(case if case.endswith("_numpy") else f"{case}_numpy")
            speedup = (
                f"{numpy_case.median_s / r.median_s:.2f}×"
                if numpy_case is not None and numpy_case.measured
                else "n/a"
            )
            lines.append(
                f"| {case} | {len(r.times_s)} | {1e3 * r.median_s:.3f} | {r.us_per_point:.3g} "
                f"| {r.points_per_s:,.0f} | {100 * r.valid_fraction:.1f}% | {speedup} |"
            )
        lines.append("")
    return "\n".join(lines)


def _sizes_text(sizes: Sequence[int]) -> str:
    """Render sizes such as 1000 and 1000000 as ``1e3 1e6`` (powers of ten) for the help."""
    texts = []
    for size in sizes:
        exponent = len(str(size)) - 1
        texts.append(f"1e{exponent}" if size == 10**exponent else str(size))
    return " ".join(texts)


def build_parser() -> argparse.ArgumentParser:
    """Return the parser of ``tri_node bench core``."""
    parser = argparse.ArgumentParser(
        prog="tri_node bench core",
        description="Throughput of every triangulation method of the core and of OpenCV's "
        "pipelines on one seeded stereo scene, one thread, median of --repeats calls.",
    )
    parser.add_argument(
        "--sizes",
        type=parse_count,
        nargs="+",
        metavar="N",
        help=f"numbers of points, e.g. 1e5 (default {_sizes_text(DEFAULT_SIZES)})",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"only N = {_sizes_text(QUICK_SIZES)} (--sizes, when given, wins)",
    )
    parser.add_argument(
        "--repeats",
        type=parse_count,
        default=DEFAULT_REPEATS,
        help=f"timed calls per case; the median is reported (default {DEFAULT_REPEATS})",
    )
    parser.add_argument(
        "--max-seconds-per-case",
        type=parse_positive,
        default=DEFAULT_MAX_SECONDS,
        metavar="S",
        help="skip a case predicted to take longer than S seconds per call and stop repeating "
        f"once a case has used S seconds (default {DEFAULT_MAX_SECONDS:g})",
    )
    parser.add_argument(
        "--methods",
        nargs="+",
        choices=CASES,
        default=list(CASES),
        metavar="CASE",
        help="cases to run (default: all): " + ", ".join(CASES),
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene (default 0)")
    parser.add_argument(
        "--views",
        type=parse_count,
        default=2,
        metavar="V",
        help="cameras (default 2: every two-view method and OpenCV); V > 2 times "
        "triangulate_views' optimal and linear_eigen methods, compiled kernel against numpy, "
        "on V cameras 0.2 m apart",
    )
    parser.add_argument(
        "--outliers",
        type=float,
        default=0.0,
        metavar="F",
        help="with --views: the share of points with one wrong match, uniform in the image "
        "(default 0)",
    )
    parser.add_argument(
        "--missing",
        type=float,
        default=None,
        metavar="F",
        help="with --views: a stream, each call the next of 8 frames (new points, noise and "
        "wrong matches) with a share F of the observations missing (default: the same frame, "
        "every point seen)",
    )
    add_json_option(parser)
    return parser


def _main_views(args: argparse.Namespace, sizes: Sequence[int]) -> int:
    """Run the ``--views V`` benchmark (V > 2): tables and optional JSON; return 0."""
    results = run_views_benchmark(
        sizes,
        args.views,
        repeats=args.repeats,
        max_seconds=args.max_seconds_per_case,
        seed=args.seed,
        outliers=args.outliers,
        missing=args.missing,
        progress=lambda line: print(f"[bench] {line}", file=sys.stderr, flush=True),
    )
    print(format_view_tables(results, views=args.views, repeats=args.repeats))
    if args.json is not None:
        payload = {
            "settings": {
                "sizes": list(sizes),
                "views": args.views,
                "repeats": args.repeats,
                "outliers": args.outliers,
                "missing": args.missing,
            },
            "results": [
                {"case": r.case, "n": r.n, "times_s": list(r.times_s), "note": r.note}
                for r in results
            ],
        }
        write_json(args.json, payload)
    return 0


def _rerun_with_thread_limits(argv: Sequence[str]) -> int:
    """Run ``tri_node bench core ARGV`` in a child process whose BLAS is limited to one thread."""
    env = dict(os.environ)
    env.update({var: "1" for var in THREAD_VARS})
    command = [sys.executable, "-m", "tri_node", "bench", "core", *argv]
    return subprocess.run(command, env=env, check=False).returncode


def main(argv: Sequence[str]) -> int:
    """Run ``tri_node bench core``; see ``tri_node bench core --help``.

    The thread limits must be in the environment before numpy loads its BLAS
    (:func:`tri_node.bench.cli.limit_threads`); when they are not, the benchmark runs in a
    child process that has them.

    Parameters
    ----------
    argv : sequence of str
        Arguments after ``tri_node bench core``.

    Returns
    -------
    int
        0 on success; 1 if a case failed or OpenCV's F convention check did not pass.

    Raises
    ------
    SystemExit
        For a usage error (status 2) or ``--help`` (0), as argparse does.
    """
    argv = list(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 0.0 <= args.outliers <= 1.0 or (args.outliers and args.views <= 2):
        parser.error("--outliers takes a share from 0 to 1, with --views 3 or more")
    if args.missing is not None and (not 0.0 <= args.missing < 1.0 or args.views <= 2):
        parser.error("--missing takes a share from 0 to below 1, with --views 3 or more")
    if not threads_limited():
        return _rerun_with_thread_limits(argv)
    cv2.setNumThreads(1)
    sizes = args.sizes or (QUICK_SIZES if args.quick else DEFAULT_SIZES)

    machine = MachineInfo.collect()
    print("# tri_node bench core\n")
    print(
        f"CPU: {machine.cpu} ({machine.cpu_count} usable cores; 1 thread used)  \n"
        f"Python {machine.python}, numpy {machine.numpy}, OpenCV {machine.opencv}  \n"
        f"Platform: {machine.platform}  \n"
        f"Scene: seed {args.seed}, f = 700 px, 640x480, baseline 0.2 m, depth 2-20 m, "
        "1 px noise"
        + (f", {args.outliers:.0%} of the points with a wrong match" if args.outliers else "")
        + (
            f", a stream of {STREAM_FRAMES} frames with {args.missing:.0%} of the observations "
            "missing"
            if args.missing is not None
            else ""
        )
        + "\n"
    )
    sys.stdout.flush()
    if args.views > 2:
        return _main_views(args, sizes)
    results, scene = run_benchmark(
        sizes,
        cases=args.methods,
        repeats=args.repeats,
        max_seconds=args.max_seconds_per_case,
        seed=args.seed,
        progress=lambda line: print(f"[bench] {line}", file=sys.stderr, flush=True),
    )
    check = check_opencv_convention(head(scene, min(len(scene.x0), 10_000)))
    print(format_tables(results, repeats=args.repeats))
    print(
        "OpenCV F convention (points1 = x0, points2 = x1, x1^T F x0 = 0): "
        f"{'confirmed' if check.ok else 'NOT CONFIRMED'}; max residual with F "
        f"{check.residual_as_used:.1e}, with F^T {check.residual_transposed:.1e}, "
        f"median correction {check.median_shift_px:.2f} px"
    )
    if args.json is not None:
        payload = {
            "machine": asdict(machine),
            "settings": {
                "sizes": list(sizes),
                "repeats": args.repeats,
                "max_seconds_per_case": args.max_seconds_per_case,
                "seed": args.seed,
            },
            "opencv_convention": {**asdict(check), "ok": check.ok},
            "results": [
                {
                    "case": r.case,
                    "label": _label(r.case),
                    "n": r.n,
                    "times_s": list(r.times_s),
                    "median_s": r.median_s if r.measured else None,
                    "us_per_point": r.us_per_point if r.measured else None,
                    "points_per_s": r.points_per_s if r.measured else None,
                    "valid_fraction": r.valid_fraction if r.measured else None,
                    "note": r.note,
                }
                for r in results
            ],
        }
        write_json(args.json, payload)
    failed = {r.case: r for r in reversed(results) if r.note.startswith("failed")}
    for r in failed.values():
        print(f"tri_node bench core: {_label(r.case)} (N={r.n}): {r.note}", file=sys.stderr)
    return 1 if failed or not check.ok else 0
