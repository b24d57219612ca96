"""The timing of section 8: every method and OpenCV's two pipelines on one Configuration 1 scene."""

from __future__ import annotations

import gc
import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tri_node.data import scenes
from tri_node.paper.progress import Progress, advance
from tri_node.paper.settings import PAPER_METHODS, PAPER_RELATIVE_TIMES, Settings, generators
from tri_node.triangulation import METHODS, fundamental_from_projections, triangulate

__all__ = ["TimingRow", "rank_correlation", "run_timing"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class TimingRow:
    """Timing of one case.

    Attributes
    ----------
    case : str
        A method of :data:`~tri_node.triangulation.METHODS` or one of
        :data:`~tri_node.paper.settings.OPENCV_CASES`.
    n : int
        Points per call.
    median_s : float
        Median wall time of one call (seconds).
    relative : float
        ``median_s`` over the fastest case's (1 = fastest).
    relative_paper_set : float
        ``median_s`` over the fastest of the paper's seven methods (NaN for other cases), the
        normalisation of the paper's table.
    paper_relative : float
        The paper's relative time, normalised the same way (NaN where it has no entry).
    """

    case: str
    n: int
    median_s: float
    relative: float
    relative_paper_set: float
    paper_relative: float

    @property
    def points_per_s(self) -> float:
        """Throughput (points per second)."""
        return self.n / self.median_s if self.median_s > 0 else math.inf


def _time_once(run: Callable[[], object]) -> float:
    """Wall time (seconds) of one call of ``run``, the garbage collector paused."""
    gc.collect()
    gc.disable()
    try:
        start = time.perf_counter()
        run()
        return time.perf_counter() - start
    finally:
        gc.enable()


def run_timing(settings: Settings, *, progress: Progress | None = None) -> tuple[TimingRow, ...]:
    """Time every method and OpenCV's two pipelines on one Configuration 1 scene.

    All cases run in this process on the same ``timing_points`` points (Configuration 1, near,
    1 px noise), OpenCV limited to one thread: one untimed warm-up call each, then
    ``timing_repeats`` rounds in which every case is timed once; the median is reported.

    Parameters
    ----------
    settings : Settings
        Sizes, repeats and seed.
    progress : Progress, optional
        Advanced by one step per case.

    Returns
    -------
    tuple of TimingRow
        One row per case, methods first, in the order of :data:`~tri_node.triangulation.METHODS`.
    """
    import cv2

    from tri_node.bench.core import opencv_linear, opencv_optimal

    rng = generators(settings.seed)["timing"]
    scene = scenes.configuration_1(rng, n=settings.timing_points, distance=0.15, sigma=1.0)
    P0, P1 = scene.P0, scene.P1
    x0, x1 = np.ascontiguousarray(scene.x0), np.ascontiguousarray(scene.x1)
    F = fundamental_from_projections(P0, P1)
    cases: list[tuple[str, Callable[[], object]]] = []
    for method in METHODS:

        def call(m: str = method) -> object:
            return triangulate(P0, P1, x0, x1, method=m)  # type: ignore[arg-type]

        cases.append((method, call))
    cases.append(("opencv_optimal", lambda: opencv_optimal(P0, P1, F, x0, x1)))
    cases.append(("opencv_linear", lambda: opencv_linear(P0, P1, x0, x1)))
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    times: dict[str, list[float]] = {case: [] for case, _ in cases}
    try:
        for case, run in cases:  # warm-up, untimed
            advance(progress, f"timing {case}")
            run()
        # Rounds in which every case runs once: load from other processes on a shared machine
        # then falls on all cases alike instead of on whichever case happened to run during it.
        for k in range(settings.timing_repeats):
            for case, run in cases:
                advance(progress, f"timing round {k + 1}: {case}")
                times[case].append(_time_once(run))
    finally:
        cv2.setNumThreads(threads)
    medians = {case: statistics.median(t) for case, t in times.items()}
    fastest = min(medians.values())
    fastest_paper = min(medians[m] for m in PAPER_METHODS)
    paper_fastest = min(PAPER_RELATIVE_TIMES.values())
    return tuple(
        TimingRow(
            case=case,
            n=settings.timing_points,
            median_s=t,
            relative=t / fastest,
            relative_paper_set=t / fastest_paper if case in PAPER_METHODS else math.nan,
            paper_relative=PAPER_RELATIVE_TIMES[case] / paper_fastest
            if case in PAPER_RELATIVE_TIMES
            else math.nan,
        )
        for case, t in medians.items()
    )


def rank_correlation(a: Sequence[float], b: Sequence[float]) -> float:
    """Spearman's rank correlation of two equal-length sequences (ties get average ranks)."""

    def ranks(values: Sequence[float]) -> Array:
        v = np.asarray(values, dtype=np.float64)
        order = np.argsort(v, kind="stable")
        r = np.empty(len(v))
        r[order] = np.arange(1, len(v) + 1, dtype=np.float64)
        for value in np.unique(v):
            tied = v == value
            r[tied] = r[tied].mean()
        return r

    ra, rb = ranks(a), ranks(b)
    ra -= ra.mean()
    rb -= rb.mean()
    denom = float(np.sqrt((ra @ ra) * (rb @ rb)))
    return float(ra @ rb) / denom if denom > 0 else math.nan
