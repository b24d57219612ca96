"""``tri_node experiments``: the evaluation of Hartley & Sturm (CVIU 1997, sections 6-8) rerun.

The paper's protocol on the core library (:func:`tri_node.triangulation.triangulate`):

* Scenes (section 6): Configuration 1 -- the corridor, cameras one unit apart looking along the
  baseline, 50 points in a ball of radius 0.05 centred on the baseline 0.15 ("near") or 0.55
  ("far") units in front of the front camera, ``K = diag(700, 700, 1)`` -- and Configuration 2
  (nearly parallel aerial cameras), from :mod:`tri_node.data.scenes`. The 50 points and the cameras
  are drawn once per scene; each noise level then has ``trials`` independent noise draws.
* Every method of :data:`~tri_node.triangulation.METHODS` in three frames: Euclidean (no
  change), affine and projective, the transformation ``H`` chosen so that camera 0 becomes
  ``(I | 0)`` (section 6). Points are triangulated with the cameras ``P H^-1`` and mapped back
  with ``H^-1`` before the 3D error is measured.
* 2D error: RMS over the two views of the distance between the measured (noisy) pixels and the
  reprojection of the triangulated point (what ``Triangulation.reprojection_error`` reports;
  the paper's "2D residual error"). 3D error: Euclidean distance to the true point. Each data
  point is the mean over trials of the median over the 50 points (section 6).
* The non-convergence rate of Iterative-LS and Iterative-Eigen; the core answers rows that do
  not converge within 10 iterations with the Polynomial method (section 5.2), which the graphs
  use, except Graph 4 which ignores those rows, as the paper's does.
* A timing table (section 8): every method, OpenCV's ``correctMatches`` + ``triangulatePoints``
  and ``triangulatePoints`` alone, on 100,000 points of Configuration 1, relative to the fastest.
* Graph 9 (section 7) on the Middlebury Motorcycle matches of ``bags/``: matches replaced by the
  projections of the ground truth, a projective frame computed once from those noise-free
  matches, Gaussian noise added, triangulation in the projective frame, error in the Euclidean
  frame against the ground truth.

Outputs: PNG graphs, CSV tables and a Markdown report whose claims table marks each of the
paper's claims PASS or FAIL from the numbers of the run, by criteria fixed in :data:`CRITERIA`.
"""

from __future__ import annotations

import argparse
import csv
import gc
import math
import os
import platform
import re
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, fields
from functools import cached_property
from pathlib import Path
from typing import TextIO

import numpy as np
from numpy.typing import NDArray

from tri_node.data import scenes
from tri_node.triangulation import METHODS, fundamental_from_projections, triangulate

__all__ = [
    "CRITERIA",
    "FRAMES",
    "PAPER_METHODS",
    "PAPER_RELATIVE_TIMES",
    "Claim",
    "RealData",
    "RealDataError",
    "RealResults",
    "Settings",
    "SyntheticResults",
    "TimingRow",
    "evaluate_claims",
    "find_real_bag",
    "load_real_matches",
    "main",
    "run_real",
    "run_synthetic",
    "run_timing",
]

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: The frames of section 6, in the order they are reported.
FRAMES: tuple[str, ...] = ("euclidean", "affine", "projective")
#: The seven methods of the paper (section 5), in the order of its section 8 table.
PAPER_METHODS: tuple[str, ...] = (
    "polynomial",
    "linear_eigen",
    "iterative_eigen",
    "midpoint",
    "poly_abs",
    "linear_ls",
    "iterative_ls",
)
ITERATIVE: tuple[str, ...] = ("iterative_eigen", "iterative_ls")
LABELS: dict[str, str] = {
    "polynomial": "Polynomial",
    "poly_abs": "Poly-Abs",
    "linear_eigen": "Linear-Eigen",
    "linear_ls": "Linear-LS",
    "iterative_eigen": "Iterative-Eigen",
    "iterative_ls": "Iterative-LS",
    "midpoint": "Midpoint",
    "lindstrom": "Lindstrom (not in paper)",
    "opencv_optimal": "OpenCV correctMatches + triangulatePoints",
    "opencv_linear": "OpenCV triangulatePoints alone",
}
#: Section 8: "approximate relative speeds", which are relative *times* (Poly-Abs, the slowest,
#: has the largest number; the text calls Iterative-LS "about three times as fast" as
#: Polynomial).
PAPER_RELATIVE_TIMES: dict[str, float] = {
    "polynomial": 14.0,
    "linear_eigen": 3.0,
    "iterative_eigen": 5.0,
    "midpoint": 2.0,
    "poly_abs": 30.0,
    "linear_ls": 2.0,
    "iterative_ls": 3.0,
}
OPENCV_CASES: tuple[str, ...] = ("opencv_optimal", "opencv_linear")

#: The scenes of section 6: name -> (title, configuration, distance of the point ball).
SCENARIOS: dict[str, tuple[str, str]] = {
    "c1_near": ("Configuration 1, near points (0.15)", "configuration_1"),
    "c1_far": ("Configuration 1, far points (0.55)", "configuration_1"),
    "c2": ("Configuration 2 (aerial)", "configuration_2"),
}
_C1_DISTANCE = {"c1_near": 0.15, "c1_far": 0.55}

FULL_SIGMAS: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0)
QUICK_SIGMAS: tuple[float, ...] = (0.0, 1.0, 2.0, 5.0, 10.0)

#: The decision rules of the claims table, fixed from the paper's wording before any run.
CRITERIA: dict[str, float] = {
    # "close", "almost the same", "almost indistinguishable": max/min of the curves <= 1.2.
    "close_ratio": 1.2,
    # "far below", "far worse", "very bad": at least 3x.
    "far_ratio": 3.0,
    # "exactly invariant", "superimposed": max relative difference of the curves < 1e-6.
    "exact_rtol": 1e-6,
    # "off scale": more than 10x the Polynomial method's 3D error.
    "off_scale_ratio": 10.0,
    # "clearly better": at least 2x.
    "clear_ratio": 2.0,
    # "several thousands of points per second": >= 2000 for every method.
    "min_points_per_s": 2000.0,
    # "the relative speeds of section 8": Spearman rank correlation with the paper's table.
    "min_rank_correlation": 0.5,
    # Non-convergence "about 1 %" ... "perhaps 5 %": same order of magnitude, 0.1 % to 10 %.
    "nonconv_low": 0.001,
    "nonconv_high": 0.10,
    # "non-convergence is not a problem" away from the epipoles: below 0.1 %.
    "nonconv_negligible": 0.001,
}

#: The plane sent to infinity by the projective frame lies this many times the scene's extent
#: (largest distance from camera 0's centre to a point or to camera 1's centre) away from
#: camera 0's centre, in a random direction: a genuinely projective change that leaves every
#: point and both cameras finite.
PLANE_FACTOR = 2.0

DISCUSSION_BEGIN = "<!-- BEGIN DISCUSSION: hand-written, kept when the report is regenerated -->"
DISCUSSION_END = "<!-- END DISCUSSION -->"
DEFAULT_SEED = 1997
#: Real-data topics (docs of issue 4): the matches cloud, its ground truth and the cameras.
TOPIC_MATCHES = "matches"
TOPIC_GROUND_TRUTH = "ground_truth/points"
TOPIC_CAMERAS = ("left/camera_info", "right/camera_info")


# --------------------------------------------------------------------------------------------
# Settings and progress
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Settings:
    """The knobs of one run.

    Attributes
    ----------
    sigmas_px : tuple of float
        Noise levels (pixels, standard deviation per image axis), ascending, starting at 0.
    trials : int
        Noise draws per noise level (the paper: 100).
    points : int
        Points per scene (the paper: 50).
    real_runs : int
        Noise draws per noise level on the real data (the paper: 10).
    timing_points : int
        Points per timed call (Configuration 1, near).
    timing_repeats : int
        Timed calls per case; the median is reported.
    seed : int
        Seed of everything random; the same seed gives the same result CSVs.
    quick : bool
        Whether this is the reduced ``--quick`` run.
    """

    sigmas_px: tuple[float, ...]
    trials: int
    points: int = 50
    real_runs: int
    timing_points: int
    timing_repeats: int
    seed: int = DEFAULT_SEED
    quick: bool = False

    def __post_init__(self) -> None:
        """Validate the settings."""
        s = self.sigmas_px
        if not s or any(not math.isfinite(v) or v < 0 for v in s) or list(s) != sorted(s):
            raise ValueError(f"sigmas_px must be ascending finite values >= 0, got {s!r}")
        for name in ("trials", "points", "real_runs", "timing_points", "timing_repeats"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")

    @classmethod
    def full(cls, *, seed: int = DEFAULT_SEED) -> Settings:
        """Return the paper's protocol: 100 trials, 50 points, 10 real-data runs."""
        return cls(
            sigmas_px=FULL_SIGMAS,
            trials=100,
            real_runs=10,
            timing_points=100_000,
            timing_repeats=5,
            seed=seed,
        )

    @classmethod
    def reduced(cls, *, seed: int = DEFAULT_SEED) -> Settings:
        """Return the reduced protocol of ``--quick``: 20 trials at 5 noise levels."""
        return cls(
            sigmas_px=QUICK_SIGMAS,
            trials=20,
            real_runs=3,
            timing_points=10_000,
            timing_repeats=3,
            seed=seed,
            quick=True,
        )


class Progress:
    """A one-line progress bar on a text stream (stderr by default).

    Parameters
    ----------
    total : int
        Number of steps of the whole run.
    enabled : bool, optional
        Draw nothing when False.
    stream : TextIO, optional
        Where to draw; ``sys.stderr`` when omitted.
    """

    WIDTH = 30
    #: Least time between two redraws (seconds), so that logs stay short.
    INTERVAL_S = 0.5

    def __init__(self, total: int, *, enabled: bool = True, stream: TextIO | None = None):
        self.total = max(int(total), 1)
        self.done = 0
        self.enabled = enabled
        self.stream = sys.stderr if stream is None else stream
        self.start = time.perf_counter()
        self._drawn = -math.inf

    def step(self, label: str, n: int = 1) -> None:
        """Advance by ``n`` steps and redraw with ``label`` (what is running now)."""
        self.done = min(self.total, self.done + n)
        now = time.perf_counter()
        if not self.enabled or (now - self._drawn < self.INTERVAL_S and self.done < self.total):
            return
        self._drawn = now
        frac = self.done / self.total
        filled = round(frac * self.WIDTH)
        elapsed = now - self.start
        bar = "#" * filled + "." * (self.WIDTH - filled)
        self.stream.write(f"\r[{bar}] {100 * frac:5.1f}% {elapsed:6.1f} s  {label:<40.40}")
        self.stream.flush()

    def close(self) -> None:
        """End the bar's line."""
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


# --------------------------------------------------------------------------------------------
# Frames and errors
# --------------------------------------------------------------------------------------------


def projective_plane(
    P0: Array, P1: Array, X: Array, rng: np.random.Generator, *, factor: float = PLANE_FACTOR
) -> Array:
    """Draw the plane that the projective frame sends to infinity.

    The plane ``n . (X - c0) = D`` has a uniformly random unit normal ``n`` and lies at
    ``D = factor * extent`` from camera 0's centre ``c0``, ``extent`` being the largest distance
    from ``c0`` to a point or to camera 1's centre; so no point and neither camera centre is on
    it or near it.

    Parameters
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Finite cameras (world units to pixels).
    X : ndarray, shape (N, 3)
        Scene points (world units).
    rng : numpy.random.Generator
        Source of the normal's direction.
    factor : float, optional
        ``D / extent`` (> 1).

    Returns
    -------
    pi : ndarray, shape (4,)
        Homogeneous plane, scaled so that ``pi . (c0, 1) = 1``.
    """
    c0 = scenes.camera_centre(P0)
    c1 = scenes.camera_centre(P1)
    extent = max(float(np.max(np.linalg.norm(X - c0, axis=1))), float(np.linalg.norm(c1 - c0)))
    n = rng.standard_normal(3)
    n /= np.linalg.norm(n)
    distance = factor * extent
    # n . X - (D + n . c0) = 0, divided by -(D + n . c0) ... rescaled so that pi . C0 = 1.
    pi = np.concatenate((n, [-(distance + float(n @ c0))]))
    return np.asarray(pi / float(pi @ np.append(c0, 1.0)), dtype=np.float64)


def frame_transforms(P0: Array, P1: Array, X: Array, rng: np.random.Generator) -> dict[str, Array]:
    """Return the section 6 frame changes ``H`` (4, 4) by name, each with ``P0 H^-1 = (I | 0)``.

    ``euclidean`` is the identity; ``affine`` is the unique affine ``H`` with that property
    (:func:`tri_node.data.scenes.affine_normalizing_frame`); ``projective`` also sends the plane of
    :func:`projective_plane` to infinity (:func:`tri_node.data.scenes.normalizing_frame`).
    """
    return {
        "euclidean": np.eye(4),
        "affine": scenes.affine_normalizing_frame(P0),
        "projective": scenes.normalizing_frame(P0, plane=projective_plane(P0, P1, X, rng)),
    }


@dataclass(frozen=True)
class PointErrors:
    """Per-point errors of one triangulation, measured as in section 6.

    Attributes
    ----------
    err2d : ndarray, shape (N,)
        RMS over the two views of the distance between measured and reprojected pixels
        (pixels); ``inf`` where the method gave no point.
    err2d_l1 : ndarray, shape (N,)
        Mean over the two views of that distance (pixels), the quantity Poly-Abs minimises.
    err3d : ndarray, shape (N,)
        Distance to the true point in the Euclidean frame (world units); ``inf`` where no
        finite point came back.
    X : ndarray, shape (N, 3)
        The point mapped back to the Euclidean frame (world units), NaN where none.
    converged : ndarray of bool, shape (N,)
        The core's convergence flag (False where an iterative method fell back).
    """

    err2d: Array
    err2d_l1: Array
    err3d: Array
    X: Array
    converged: BoolArray


def measure(
    P0: Array,
    P1: Array,
    H: Array,
    x0: Array,
    x1: Array,
    X_true: Array,
    method: str,
) -> PointErrors:
    """Triangulate in the frame ``H`` and measure the errors of every point.

    Parameters
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Euclidean cameras.
    H : ndarray, shape (4, 4)
        Frame change: the method sees the cameras ``P H^-1``.
    x0, x1 : ndarray, shape (N, 2)
        Measured pixels in images 0 and 1.
    X_true : ndarray, shape (N, 3)
        True points (world units, Euclidean frame).
    method : str
        One of :data:`~tri_node.triangulation.METHODS`.

    Returns
    -------
    PointErrors
        Errors of every point. A ``ValueError`` of the core (a camera the method cannot take)
        propagates.
    """
    H_inv = np.linalg.inv(H)
    Q0, Q1 = P0 @ H_inv, P1 @ H_inv
    res = triangulate(Q0, Q1, x0, x1, method=method)  # type: ignore[arg-type]
    Xh = res.points_h  # unit norm, NaN where the method produced nothing
    # 2D residual in the frame used (the reprojection does not depend on the frame).
    d = []
    for Q, x in ((Q0, x0), (Q1, x1)):
        proj = Xh @ Q.T
        with np.errstate(divide="ignore", invalid="ignore"):
            d.append(np.hypot(proj[:, 0] / proj[:, 2] - x[:, 0], proj[:, 1] / proj[:, 2] - x[:, 1]))
    err2d = np.sqrt(0.5 * (d[0] ** 2 + d[1] ** 2))
    err2d_l1 = 0.5 * (d[0] + d[1])
    back = Xh @ H_inv.T
    with np.errstate(divide="ignore", invalid="ignore"):
        X = back[:, :3] / back[:, 3:]
    err3d = np.linalg.norm(X - X_true, axis=1)
    inf = np.inf
    return PointErrors(
        err2d=np.where(np.isfinite(err2d), err2d, inf),
        err2d_l1=np.where(np.isfinite(err2d_l1), err2d_l1, inf),
        err3d=np.where(np.isfinite(err3d), err3d, inf),
        X=np.where(np.isfinite(X).all(axis=1, keepdims=True), X, np.nan),
        converged=np.asarray(res.converged, dtype=bool),
    )


def mean_of_medians(err: Array, trials: int, mask: BoolArray | None = None) -> float:
    """Mean over trials of the median over points (section 6).

    Parameters
    ----------
    err : ndarray, shape (trials * N,)
        Per-point errors, trial-major; ``inf`` counts as a gross error.
    trials : int
        Number of trials.
    mask : ndarray of bool, shape (trials * N,), optional
        Points to keep (the others are ignored); a trial with none left is skipped.

    Returns
    -------
    float
        The data point of a graph (``inf`` if some trial's median is infinite, NaN if every
        trial was emptied by ``mask``).
    """
    e = err.reshape(trials, -1)
    if mask is None:
        return float(np.mean(np.median(e, axis=1)))
    m = mask.reshape(trials, -1)
    medians = [float(np.median(row[keep])) for row, keep in zip(e, m, strict=True) if keep.any()]
    return float(np.mean(medians)) if medians else math.nan


# --------------------------------------------------------------------------------------------
# Synthetic experiments (section 6, Graphs 1-8)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SyntheticRow:
    """One data point: a scene, a frame, a method and a noise level.

    Attributes
    ----------
    scenario : str
        Key of :data:`SCENARIOS`.
    frame : str
        One of :data:`FRAMES`.
    method : str
        One of :data:`~tri_node.triangulation.METHODS`.
    sigma_px : float
        Noise level (pixels per axis).
    err2d_px : float
        Mean over trials of the median 2D error (RMS over the views; pixels).
    err2d_l1_px : float
        The same for the mean distance over the views (pixels).
    err3d : float
        Mean over trials of the median 3D error (world units).
    err3d_mean : float
        Mean over trials of the mean 3D error (world units): sensitive to gross errors.
    err2d_converged_px, err3d_converged : float
        As ``err2d_px`` and ``err3d`` ignoring the rows on which Iterative-Eigen or
        Iterative-LS did not converge in some frame (Graph 4); the same rows for every method.
    nonconverged_rate : float
        Fraction of rows not converged (answered by the Polynomial fallback).
    invalid_rate : float
        Fraction of rows with no finite point in the Euclidean frame.
    """

    scenario: str
    frame: str
    method: str
    sigma_px: float
    err2d_px: float
    err2d_l1_px: float
    err3d: float
    err3d_mean: float
    err2d_converged_px: float
    err3d_converged: float
    nonconverged_rate: float
    invalid_rate: float


@dataclass(frozen=True)
class InvarianceRow:
    """Point-wise disagreement between a method's answers in two frames.

    Attributes
    ----------
    scenario, method : str
        Scene and method.
    frame : str
        ``affine`` or ``projective``, compared with ``euclidean``.
    sigma_px : float
        Noise level (pixels).
    max_rel_diff : float
        Largest ``|X_frame - X_euclidean| / |X_euclidean - c0|`` over all points of all trials
        (``c0`` camera 0's centre), both mapped back to the Euclidean frame.
    """

    scenario: str
    method: str
    frame: str
    sigma_px: float
    max_rel_diff: float


@dataclass(frozen=True)
class SyntheticResults:
    """Every data point of the synthetic experiments.

    Attributes
    ----------
    sigmas_px : tuple of float
        The noise levels.
    rows : tuple of SyntheticRow
        One row per scenario, frame, method and noise level.
    invariance : tuple of InvarianceRow
        Point-wise frame comparisons.
    notes : tuple of str
        Anything that went wrong (a method that refused a frame), for the report.
    """

    sigmas_px: tuple[float, ...]
    rows: tuple[SyntheticRow, ...]
    invariance: tuple[InvarianceRow, ...] = ()
    notes: tuple[str, ...] = ()

    @cached_property
    def _index(self) -> dict[tuple[str, str, str], list[SyntheticRow]]:
        index: dict[tuple[str, str, str], list[SyntheticRow]] = {}
        for row in self.rows:
            index.setdefault((row.scenario, row.frame, row.method), []).append(row)
        for rows in index.values():
            rows.sort(key=lambda r: r.sigma_px)
        return index

    def curve(self, scenario: str, frame: str, method: str, column: str = "err3d") -> Array:
        """Return one column over the noise levels, shape (len(sigmas_px),).

        Raises
        ------
        KeyError
            If the run did not include that scenario, frame or method.
        """
        rows = self._index[(scenario, frame, method)]
        return np.array([float(getattr(r, column)) for r in rows])

    @property
    def sigmas(self) -> Array:
        """ndarray, shape (K,): the noise levels (pixels)."""
        return np.asarray(self.sigmas_px, dtype=np.float64)


def build_scene(name: str, points: int, rng: np.random.Generator) -> scenes.Scene:
    """Draw the noise-free scene ``name`` of :data:`SCENARIOS` with ``points`` points."""
    if name in _C1_DISTANCE:
        return scenes.configuration_1(rng, n=points, distance=_C1_DISTANCE[name], sigma=0.0)
    if name == "c2":
        return scenes.configuration_2(rng, n=points, sigma=0.0)
    raise ValueError(f"scenario must be one of {tuple(SCENARIOS)}, got {name!r}")


def _rngs(seed: int) -> dict[str, np.random.Generator]:
    """Independent generators for the parts of a run, fixed by ``seed``."""
    names = (*SCENARIOS, "timing", "real")
    children = np.random.SeedSequence(seed).spawn(len(names))
    return {name: np.random.default_rng(child) for name, child in zip(names, children, strict=True)}


def run_synthetic(
    settings: Settings,
    *,
    scenarios: Sequence[str] = tuple(SCENARIOS),
    methods: Sequence[str] = METHODS,
    progress: Progress | None = None,
) -> SyntheticResults:
    """Run the section 6 protocol.

    For each scenario the points, cameras, projective plane and a standard-normal noise array of
    shape (trials, 2, points, 2) are drawn once; noise level ``sigma`` uses ``sigma`` times that
    array (common random numbers: the curves are smooth, every method and frame sees the same
    measurements). One :func:`~tri_node.triangulation.triangulate` call per (scenario, noise
    level, frame, method) covers all trials x points.

    Parameters
    ----------
    settings : Settings
        Noise levels, trials, points and seed.
    scenarios : sequence of str, optional
        Keys of :data:`SCENARIOS`.
    methods : sequence of str, optional
        Methods to run.
    progress : Progress, optional
        Advanced by one step per triangulation call.

    Returns
    -------
    SyntheticResults
        All data points and the point-wise invariance comparisons.
    """
    rngs = _rngs(settings.seed)
    rows: list[SyntheticRow] = []
    invariance: list[InvarianceRow] = []
    notes: list[str] = []
    for name in scenarios:
        rng = rngs[name]
        scene = build_scene(name, settings.points, rng)
        transforms = frame_transforms(scene.P0, scene.P1, scene.X, rng)
        noise = rng.standard_normal((settings.trials, 2, settings.points, 2))
        X_true = np.tile(scene.X, (settings.trials, 1))
        c0 = scenes.camera_centre(scene.P0)
        for sigma in settings.sigmas_px:
            x0 = (scene.x0_true[None] + sigma * noise[:, 0]).reshape(-1, 2)
            x1 = (scene.x1_true[None] + sigma * noise[:, 1]).reshape(-1, 2)
            measured: dict[tuple[str, str], PointErrors] = {}
            for method in methods:
                for frame in FRAMES:
                    if progress is not None:
                        progress.step(f"{name} σ={sigma:g} {frame} {method}")
                    try:
                        measured[(method, frame)] = measure(
                            scene.P0, scene.P1, transforms[frame], x0, x1, X_true, method
                        )
                    except ValueError as err:
                        notes.append(f"{name}, {frame}, {method}, σ={sigma:g}: {err}")
            # Graph 4 ignores the rows on which an iterative method did not converge; the same
            # rows are left out of every method's *_converged columns, so that those curves
            # compare methods and frames on one set of points.
            converged_all = np.ones(len(X_true), dtype=bool)
            for (method, _), e in measured.items():
                if method in ITERATIVE:
                    converged_all &= e.converged
            for (method, frame), e in measured.items():
                rows.append(
                    SyntheticRow(
                        scenario=name,
                        frame=frame,
                        method=method,
                        sigma_px=float(sigma),
                        err2d_px=mean_of_medians(e.err2d, settings.trials),
                        err2d_l1_px=mean_of_medians(e.err2d_l1, settings.trials),
                        err3d=mean_of_medians(e.err3d, settings.trials),
                        err3d_mean=float(np.mean(e.err3d)),
                        err2d_converged_px=mean_of_medians(e.err2d, settings.trials, converged_all),
                        err3d_converged=mean_of_medians(e.err3d, settings.trials, converged_all),
                        nonconverged_rate=float(np.mean(~e.converged)),
                        invalid_rate=float(np.mean(~np.isfinite(e.err3d))),
                    )
                )
                base = measured.get((method, "euclidean"))
                if frame == "euclidean" or base is None:
                    continue
                diff = np.linalg.norm(e.X - base.X, axis=1) / np.linalg.norm(base.X - c0, axis=1)
                finite = np.isfinite(diff)
                invariance.append(
                    InvarianceRow(
                        scenario=name,
                        method=method,
                        frame=frame,
                        sigma_px=float(sigma),
                        max_rel_diff=float(diff[finite].max()) if finite.any() else math.nan,
                    )
                )
    return SyntheticResults(
        sigmas_px=tuple(float(s) for s in settings.sigmas_px),
        rows=tuple(rows),
        invariance=tuple(invariance),
        notes=tuple(notes),
    )


# --------------------------------------------------------------------------------------------
# Timing (section 8)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TimingRow:
    """Timing of one case.

    Attributes
    ----------
    case : str
        A method of :data:`~tri_node.triangulation.METHODS` or one of :data:`OPENCV_CASES`.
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
        One row per case, methods first, in the order of :data:`METHODS`.
    """
    import cv2

    from tri_node.bench.core import opencv_linear, opencv_optimal

    rng = _rngs(settings.seed)["timing"]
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
            if progress is not None:
                progress.step(f"timing {case}")
            run()
        # Rounds in which every case runs once: load from other processes on a shared machine
        # then falls on all cases alike instead of on whichever case happened to run during it.
        for k in range(settings.timing_repeats):
            for case, run in cases:
                if progress is not None:
                    progress.step(f"timing round {k + 1}: {case}")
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


# --------------------------------------------------------------------------------------------
# Real data (section 7, Graph 9)
# --------------------------------------------------------------------------------------------


class RealDataError(ValueError):
    """The real-data bag is missing a topic or field, or cannot be read."""


@dataclass(frozen=True)
class RealData:
    """Matches with ground truth, as read from a bag.

    Attributes
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Camera matrices of the left and right (rectified) images (metres to pixels).
    x0, x1 : ndarray, shape (N, 2)
        Measured matches (pixels), rows with finite ground truth only.
    X : ndarray, shape (N, 3)
        Ground-truth points in the cameras' frame (metres).
    ids : ndarray of int, shape (N,)
        Match ids (the key joining matches and ground truth).
    source : str
        Where the data came from (the bag path).
    """

    P0: Array
    P1: Array
    x0: Array
    x1: Array
    X: Array
    ids: NDArray[np.int64]
    source: str


def find_real_bag(bags_dir: Path) -> Path | None:
    """Find the Middlebury Motorcycle matches bag under ``bags_dir``.

    A candidate is a directory with a ``metadata.yaml`` whose name contains "motorcycle" or
    "middlebury" and whose metadata lists both the ``matches`` and ``ground_truth/points``
    topics. The first candidate in name order is returned, or None.
    """
    if not bags_dir.is_dir():
        return None
    for path in sorted(bags_dir.iterdir()):
        meta = path / "metadata.yaml"
        name = path.name.lower()
        if not meta.is_file() or not ("motorcycle" in name or "middlebury" in name):
            continue
        text = meta.read_text(errors="replace")
        if re.search(rf"name:\s*/?{TOPIC_MATCHES}\s*$", text, re.M) and TOPIC_GROUND_TRUTH in text:
            return path
    return None


def default_bags_dir() -> Path:
    """Return the repository's ``bags/`` directory (next to the ``tri_node`` package)."""
    return Path(__file__).resolve().parents[2] / "bags"


def load_real_matches(bag: Path) -> RealData:
    """Read the first matches frame of a rosbag2 bag with its ground truth and cameras.

    Topics: ``matches`` (PointCloud2 with ``u0, v0, u1, v1, id``), ``ground_truth/points``
    (PointCloud2 with ``x, y, z, id``, metres, in the cameras' frame), ``left/camera_info`` and
    ``right/camera_info`` (their projection matrices ``p``). Leading slashes on topic names are
    accepted. Matches and ground truth are joined on ``id``; matches whose ground truth is not
    finite are dropped.

    Parameters
    ----------
    bag : pathlib.Path
        The bag directory (``metadata.yaml`` and its storage files).

    Returns
    -------
    RealData
        Cameras, matches and ground truth.

    Raises
    ------
    RealDataError
        If the bag cannot be read or lacks a topic, field or matching id.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from msg_adapters import AdapterError, projection_from_camera_info, read_matches, read_points

    wanted = (TOPIC_MATCHES, TOPIC_GROUND_TRUTH, *TOPIC_CAMERAS)
    first: dict[str, object] = {}
    try:
        with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            by_topic = {c.topic.lstrip("/"): c for c in reader.connections}
            missing = [t for t in wanted if t not in by_topic]
            if missing:
                raise RealDataError(
                    f"bag {bag} lacks the topics {missing}; it has {sorted(by_topic)}"
                )
            for topic in wanted:
                conn = by_topic[topic]
                for _, _, raw in reader.messages(connections=[conn]):
                    first[topic] = reader.deserialize(raw, conn.msgtype)
                    break
    except RealDataError:
        raise
    except Exception as err:  # rosbags raises several unrelated types for broken bags
        raise RealDataError(f"cannot read bag {bag}: {type(err).__name__}: {err}") from err
    empty = [t for t in wanted if t not in first]
    if empty:
        raise RealDataError(f"bag {bag} has no message on {empty}")
    try:
        matches = read_matches(first[TOPIC_MATCHES])  # type: ignore[arg-type]
        truth = read_points(first[TOPIC_GROUND_TRUTH])  # type: ignore[arg-type]
        P0 = projection_from_camera_info(first[TOPIC_CAMERAS[0]])  # type: ignore[arg-type]
        P1 = projection_from_camera_info(first[TOPIC_CAMERAS[1]])  # type: ignore[arg-type]
    except AdapterError as err:
        raise RealDataError(f"bag {bag}: {err}") from err
    extra_names = matches.extra.dtype.names or ()
    if "id" not in extra_names:
        raise RealDataError(f"bag {bag}: the matches cloud has no 'id' field ({extra_names})")
    truth_names = truth.dtype.names or ()
    if not {"x", "y", "z", "id"} <= set(truth_names):
        raise RealDataError(
            f"bag {bag}: ground_truth/points needs fields x, y, z, id, got {truth_names}"
        )
    truth = truth.reshape(-1)
    gt_ids = np.asarray(truth["id"], dtype=np.int64)
    gt_xyz = np.column_stack([np.asarray(truth[k], dtype=np.float64) for k in "xyz"])
    match_ids = np.asarray(matches.extra["id"], dtype=np.int64)
    lookup = {int(i): k for k, i in enumerate(gt_ids)}
    rows = [k for k, i in enumerate(match_ids) if int(i) in lookup]
    if not rows:
        raise RealDataError(f"bag {bag}: no match id has a ground-truth point")
    sel = np.asarray(rows, dtype=np.int64)
    X = gt_xyz[[lookup[int(i)] for i in match_ids[sel]]]
    keep = np.isfinite(X).all(axis=1)
    keep &= np.isfinite(matches.x0[sel]).all(axis=1) & np.isfinite(matches.x1[sel]).all(axis=1)
    if keep.sum() < 8:
        raise RealDataError(f"bag {bag}: only {int(keep.sum())} matches have finite ground truth")
    sel = sel[keep]
    return RealData(
        P0=P0,
        P1=P1,
        x0=np.ascontiguousarray(matches.x0[sel]),
        x1=np.ascontiguousarray(matches.x1[sel]),
        X=np.ascontiguousarray(X[keep]),
        ids=match_ids[sel],
        source=str(bag),
    )


def _similarity(points: Array) -> Array:
    """Isotropic normalisation (Hartley): centroid to 0, mean distance to sqrt(dim)."""
    dim = points.shape[1]
    centre = points.mean(axis=0)
    spread = float(np.mean(np.linalg.norm(points - centre, axis=1)))
    s = math.sqrt(dim) / spread
    T = np.eye(dim + 1)
    T[:dim, :dim] *= s
    T[:dim, dim] = -s * centre
    return T


def eight_point(x0: Array, x1: Array) -> Array:
    """Normalised eight-point estimate of ``F`` (``x1^T F x0 = 0``), rank 2, unit norm.

    Parameters
    ----------
    x0, x1 : ndarray, shape (N, 2)
        Corresponding pixels, N >= 8.

    Returns
    -------
    F : ndarray, shape (3, 3)
        Fundamental matrix, unit Frobenius norm.
    """
    T0, T1 = _similarity(x0), _similarity(x1)
    h0 = np.column_stack((x0, np.ones(len(x0)))) @ T0.T
    h1 = np.column_stack((x1, np.ones(len(x1)))) @ T1.T
    A = np.einsum("ni,nj->nij", h1, h0).reshape(len(x0), 9)
    Fn = np.linalg.svd(A)[2][-1].reshape(3, 3)
    U, s, Vt = np.linalg.svd(Fn)
    Fn = U @ np.diag([s[0], s[1], 0.0]) @ Vt
    F = T1.T @ Fn @ T0
    return np.asarray(F / np.linalg.norm(F), dtype=np.float64)


def canonical_cameras(F: Array, v: Array) -> tuple[Array, Array]:
    """Return cameras of a projective reconstruction with fundamental matrix ``F`` (HZ 9.15).

    ``P0 = (I | 0)`` and ``P1 = ([e1]_x F + e1 v^T | e1)`` with ``e1`` the epipole in image 1
    (``F^T e1 = 0``). The vector ``v`` makes the left 3x3 block of ``P1`` invertible (with
    ``v = 0`` it has rank 2), so the Midpoint method can run in this frame too.

    Parameters
    ----------
    F : ndarray, shape (3, 3)
        Fundamental matrix, ``x1^T F x0 = 0``.
    v : ndarray, shape (3,)
        Free vector of the family of camera pairs with this ``F``.

    Returns
    -------
    P0, P1 : ndarray, shape (3, 4)
        Cameras in a projective frame.
    """
    e1 = np.linalg.svd(F.T)[2][-1]
    ex = np.array([[0.0, -e1[2], e1[1]], [e1[2], 0.0, -e1[0]], [-e1[1], e1[0], 0.0]])
    P0 = np.hstack((np.eye(3), np.zeros((3, 1))))
    P1 = np.hstack((ex @ F + np.outer(e1, v), e1[:, None]))
    return P0, P1


def fit_homography_3d(X_from: Array, X_to: Array) -> Array:
    """Least-squares 4x4 ``H`` with ``H X_from ~ (X_to, 1)`` (linear, normalised DLT).

    Parameters
    ----------
    X_from : ndarray, shape (N, 4)
        Homogeneous points in the source frame, N >= 5.
    X_to : ndarray, shape (N, 3)
        Euclidean points in the target frame.

    Returns
    -------
    H : ndarray, shape (4, 4)
        Transformation of homogeneous points, unit Frobenius norm.
    """
    T = _similarity(X_to)
    Y = np.column_stack((X_to, np.ones(len(X_to)))) @ T.T
    Xf = X_from / np.linalg.norm(X_from, axis=1, keepdims=True)
    n = len(Xf)
    A = np.zeros((3 * n, 16))
    for i in range(3):
        # Y_i (h4 . X) - Y_4 (h_i . X) = 0 for the three Euclidean coordinates.
        A[i::3, 4 * i : 4 * i + 4] = -Y[:, 3:4] * Xf
        A[i::3, 12:16] = Y[:, i : i + 1] * Xf
    Hn = np.linalg.svd(A)[2][-1].reshape(4, 4)
    H = np.linalg.inv(T) @ Hn
    return np.asarray(H / np.linalg.norm(H), dtype=np.float64)


@dataclass(frozen=True)
class RealRow:
    """One data point of Graph 9.

    Attributes
    ----------
    method : str
        Triangulation method.
    sigma_px : float
        Added noise (pixels per axis).
    err3d_mean : float
        Mean 3D error over all points of all runs, in the Euclidean frame (metres).
    err3d_median : float
        Median of the same errors (metres).
    invalid_rate : float
        Fraction of rows without a finite point.
    nonconverged_rate : float
        Fraction of rows on which an iterative method fell back.
    """

    method: str
    sigma_px: float
    err3d_mean: float
    err3d_median: float
    invalid_rate: float
    nonconverged_rate: float


@dataclass(frozen=True)
class RealResults:
    """Outcome of the real-data experiment (or why it was skipped).

    Attributes
    ----------
    source : str
        The bag used, or the one looked for.
    skipped : str
        Empty when the experiment ran; otherwise the reason (starts with "skipped:").
    rows : tuple of RealRow
        Data points.
    n_points : int
        Matches with ground truth.
    correction_px : float
        Mean distance (pixels, over both images) by which the measured matches were moved to
        agree exactly with the ground truth (the paper: 0.02 px).
    fundamental_rel_diff : float
        ``|F_8pt - F_cameras|`` (both unit norm, sign aligned): the eight-point F from the
        corrected matches against the one of the bag's cameras.
    frame_residual : float
        Largest 3D distance (metres) between the ground truth and the noise-free projective
        reconstruction mapped by the fitted ``H``.
    depth_range : tuple of float
        Smallest and largest ground-truth depth (metres).
    """

    source: str
    skipped: str = ""
    rows: tuple[RealRow, ...] = ()
    n_points: int = 0
    correction_px: float = math.nan
    fundamental_rel_diff: float = math.nan
    frame_residual: float = math.nan
    depth_range: tuple[float, float] = (math.nan, math.nan)

    def curve(self, method: str, column: str = "err3d_mean") -> Array:
        """Return one column over the noise levels for ``method``."""
        rows = sorted((r for r in self.rows if r.method == method), key=lambda r: r.sigma_px)
        return np.array([float(getattr(r, column)) for r in rows])

    @property
    def sigmas(self) -> Array:
        """ndarray, shape (K,): the noise levels (pixels)."""
        return np.array(sorted({r.sigma_px for r in self.rows}), dtype=np.float64)


def run_real(
    data: RealData,
    settings: Settings,
    *,
    methods: Sequence[str] = METHODS,
    progress: Progress | None = None,
) -> RealResults:
    """Run the section 7 experiment (Graph 9) on matches with ground truth.

    1. The matches are replaced by the projections of the ground truth with the bag's cameras:
       they now agree exactly with the Euclidean model.
    2. A projective frame is computed once from these noise-free matches: ``F`` by the
       normalised eight-point algorithm, cameras ``(I | 0)`` and ``([e1]_x F + e1 v^T | e1)``
       (``v`` random, fixed by the seed), the noise-free points triangulated there and ``H``
       fitted (linear DLT) to bring them onto the ground truth.
    3. For each noise level, ``real_runs`` draws of Gaussian noise are added to the noise-free
       matches; every method triangulates in the projective frame; ``H`` maps the points to the
       Euclidean frame, where the error is measured. The data point is the mean error over all
       points of all runs, as in the paper.

    Parameters
    ----------
    data : RealData
        Cameras, matches and ground truth.
    settings : Settings
        Noise levels, runs and seed.
    methods : sequence of str, optional
        Methods to run.
    progress : Progress, optional
        Advanced by one step per triangulation call.

    Returns
    -------
    RealResults
        Data points and the diagnostics of steps 1 and 2.
    """
    rng = _rngs(settings.seed)["real"]
    x0 = scenes.project(data.P0, data.X)
    x1 = scenes.project(data.P1, data.X)
    correction = 0.5 * float(
        np.mean(np.linalg.norm(x0 - data.x0, axis=1) + np.linalg.norm(x1 - data.x1, axis=1))
    )
    F = eight_point(x0, x1)
    F_cam = fundamental_from_projections(data.P0, data.P1)
    sign = 1.0 if float(np.sum(F * F_cam)) >= 0 else -1.0
    f_diff = float(np.linalg.norm(F - sign * F_cam))
    Q0, Q1 = canonical_cameras(F, rng.standard_normal(3))
    noise_free = triangulate(Q0, Q1, x0, x1, method="polynomial")
    H = fit_homography_3d(noise_free.points_h, data.X)
    back = noise_free.points_h @ H.T
    residual = float(np.max(np.linalg.norm(back[:, :3] / back[:, 3:] - data.X, axis=1)))
    n = len(data.X)
    runs = settings.real_runs
    noise = rng.standard_normal((runs, 2, n, 2))
    X_true = np.tile(data.X, (runs, 1))
    rows: list[RealRow] = []
    for sigma in settings.sigmas_px:
        m0 = (x0[None] + sigma * noise[:, 0]).reshape(-1, 2)
        m1 = (x1[None] + sigma * noise[:, 1]).reshape(-1, 2)
        for method in methods:
            if progress is not None:
                progress.step(f"real σ={sigma:g} {method}")
            res = triangulate(Q0, Q1, m0, m1, method=method)  # type: ignore[arg-type]
            Xe = res.points_h @ H.T
            with np.errstate(divide="ignore", invalid="ignore"):
                err = np.linalg.norm(Xe[:, :3] / Xe[:, 3:] - X_true, axis=1)
            err = np.where(np.isfinite(err), err, np.inf)
            rows.append(
                RealRow(
                    method=method,
                    sigma_px=float(sigma),
                    err3d_mean=float(np.mean(err)),
                    err3d_median=float(np.median(err)),
                    invalid_rate=float(np.mean(~np.isfinite(err))),
                    nonconverged_rate=float(np.mean(~res.converged)),
                )
            )
    z = data.X[:, 2]
    return RealResults(
        source=data.source,
        rows=tuple(rows),
        n_points=n,
        correction_px=correction,
        fundamental_rel_diff=f_diff,
        frame_residual=residual,
        depth_range=(float(z.min()), float(z.max())),
    )


# --------------------------------------------------------------------------------------------
# Claims
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Claim:
    """One of the paper's claims, checked against this run.

    Attributes
    ----------
    number : str
        Its number in the report ("1" ... "10", "8b").
    text : str
        The claim, in the paper's words where possible, with the graph it refers to.
    criterion : str
        The decision rule (from :data:`CRITERIA`).
    measured : str
        The numbers the decision was made on.
    status : str
        ``PASS``, ``FAIL`` or ``SKIPPED``.
    """

    number: str
    text: str
    criterion: str
    measured: str
    status: str


def _status(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def _rel_diff(a: Array, b: Array) -> float:
    """Largest ``|a - b| / max(|a|, |b|)`` over the entries (0 where both are 0)."""
    num = np.abs(a - b)
    den = np.maximum(np.abs(a), np.abs(b))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(den > 0, num / den, 0.0)
    r = np.where(np.isnan(r), np.inf, r)  # inf - inf: not comparable
    return float(np.max(r)) if r.size else math.nan


def _spread(curves: Iterable[Array]) -> Array:
    """Return max / min over the methods at each noise level."""
    stack = np.vstack(list(curves))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.asarray(stack.max(axis=0) / stack.min(axis=0), dtype=np.float64)


def _fmt(v: float) -> str:
    return f"{v:.3g}"


def evaluate_claims(
    syn: SyntheticResults, timing: Sequence[TimingRow], real: RealResults | None
) -> tuple[Claim, ...]:
    """Decide every claim of the table from the numbers of a run.

    Only noise levels above 0 enter the comparisons (at 0 every error is rounding noise).

    Parameters
    ----------
    syn : SyntheticResults
        Must include the ``c1_near``, ``c1_far`` and ``c2`` scenarios and the paper's methods.
    timing : sequence of TimingRow
        Output of :func:`run_timing`.
    real : RealResults or None
        Output of :func:`run_real`; None or a skipped result marks claim 8 SKIPPED.

    Returns
    -------
    tuple of Claim
        In report order.
    """
    c = CRITERIA
    pos = syn.sigmas > 0
    sig = syn.sigmas[pos]

    def cur(scenario: str, frame: str, method: str, column: str = "err3d") -> Array:
        return syn.curve(scenario, frame, method, column)[pos]

    claims: list[Claim] = []

    # 1. Euclidean 3D error: all methods close (Graphs 1-2).
    spreads = {
        s: _spread(cur(s, "euclidean", m) for m in PAPER_METHODS) for s in ("c1_near", "c1_far")
    }
    worst = {s: float(v.max()) for s, v in spreads.items()}
    claims.append(
        Claim(
            "1",
            "Euclidean 3D error: all methods perform almost equally (Graphs 1-2, near and far).",
            f"max/min over the 7 methods <= {c['close_ratio']} at every σ > 0, near and far",
            f"largest max/min: near {_fmt(worst['c1_near'])}, far {_fmt(worst['c1_far'])}",
            _status(all(v <= c["close_ratio"] for v in worst.values())),
        )
    )

    # 2. Euclidean 2D error, near: the good four close, the bad three far above (Graph 3).
    good = ("poly_abs", "polynomial", "iterative_ls", "iterative_eigen")
    bad = ("linear_eigen", "linear_ls", "midpoint")
    g = np.vstack([cur("c1_near", "euclidean", m, "err2d_px") for m in good])
    b = np.vstack([cur("c1_near", "euclidean", m, "err2d_px") for m in bad])
    good_spread = float((g.max(axis=0) / g.min(axis=0)).max())
    gap = float((b.min(axis=0) / g.max(axis=0)).min())
    claims.append(
        Claim(
            "2",
            "Euclidean 2D error, near points: Poly-Abs, Polynomial, Iterative-LS and "
            "Iterative-Eigen almost indistinguishable, Linear-Eigen, Linear-LS and Midpoint "
            "very bad (Graph 3).",
            f"good four: max/min <= {c['close_ratio']}; bad three: min(bad) >= "
            f"{c['far_ratio']} x max(good); at every σ > 0",
            f"good four max/min {_fmt(good_spread)}; smallest min(bad)/max(good) {_fmt(gap)}",
            _status(good_spread <= c["close_ratio"] and gap >= c["far_ratio"]),
        )
    )

    # 3. Projective invariance: Polynomial exactly, Iterative-Eigen almost (Graph 4).
    poly_diff = max(
        _rel_diff(
            cur("c1_near", "euclidean", "polynomial", col),
            cur("c1_near", "projective", "polynomial", col),
        )
        for col in ("err2d_px", "err3d")
    )
    ie_diff = _rel_diff(
        cur("c1_near", "euclidean", "iterative_eigen", "err2d_converged_px"),
        cur("c1_near", "projective", "iterative_eigen", "err2d_converged_px"),
    )
    claims.append(
        Claim(
            "3",
            "Polynomial is exactly projective invariant (Euclidean and projective curves "
            "superimposed); Iterative-Eigen almost (Graph 4, 2D error, non-converged ignored).",
            f"Polynomial: max relative difference of the 2D and 3D curves < {c['exact_rtol']:g}; "
            f"Iterative-Eigen 2D curves: max relative difference <= {c['close_ratio'] - 1:.2g}",
            f"Polynomial {poly_diff:.2e}; Iterative-Eigen {ie_diff:.3g}",
            _status(poly_diff < c["exact_rtol"] and ie_diff <= c["close_ratio"] - 1),
        )
    )

    # 4. Projective 2D error: Poly-Abs and Polynomial best, iterative close, others far worse.
    proj2 = {m: cur("c1_near", "projective", m, "err2d_px") for m in PAPER_METHODS}
    others = [m for m in PAPER_METHODS if m not in ("polynomial", "poly_abs")]
    best_all = np.vstack(list(proj2.values())).min(axis=0)
    best_opt = np.minimum(proj2["polynomial"], proj2["poly_abs"])
    best_other = np.vstack([proj2[m] for m in others]).min(axis=0)
    opt_spread = float((np.maximum(proj2["polynomial"], proj2["poly_abs"]) / best_all).max())
    it_ratio = float(max((proj2[m] / proj2["polynomial"]).max() for m in ITERATIVE))
    far = float((np.vstack([proj2[m] for m in bad]).min(axis=0) / proj2["polynomial"]).min())
    ok4 = (
        bool(np.all(best_opt <= best_other))
        and opt_spread <= c["close_ratio"]
        and it_ratio <= c["close_ratio"]
        and far >= c["far_ratio"]
    )
    claims.append(
        Claim(
            "4",
            "Projective 2D error, near points: Poly-Abs and Polynomial best, Iterative-Eigen and "
            "Iterative-LS almost as good, Linear-Eigen, Linear-LS and Midpoint far worse "
            "(Graphs 5-6).",
            f"the best curve is Polynomial or Poly-Abs and both are within {c['close_ratio']} x "
            f"the best; iterative <= {c['close_ratio']} x Polynomial; linear and Midpoint >= "
            f"{c['far_ratio']} x Polynomial; at every σ > 0",
            f"best is optimal at all σ: {bool(np.all(best_opt <= best_other))}; optimal/best "
            f"<= {_fmt(opt_spread)}; iterative/Polynomial <= {_fmt(it_ratio)}; "
            f"bad/Polynomial >= {_fmt(far)}",
            _status(ok4),
        )
    )

    # 5. Projective 3D error: Midpoint off scale from 1 px (Graph 7).
    ge1 = sig >= 1.0
    mid = cur("c1_near", "projective", "midpoint")[ge1]
    poly = cur("c1_near", "projective", "polynomial")[ge1]
    ratio5 = mid / poly
    claims.append(
        Claim(
            "5",
            "Projective 3D error, near points: the Midpoint method goes off scale already for "
            "a noise of one pixel (Graph 7).",
            f"Midpoint >= {c['off_scale_ratio']:g} x Polynomial at every σ >= 1 px",
            f"Midpoint/Polynomial: {_fmt(float(ratio5[0]))} at {sig[ge1][0]:g} px, smallest "
            f"{_fmt(float(ratio5.min()))}",
            _status(bool(ratio5.size) and bool(np.all(ratio5 >= c["off_scale_ratio"]))),
        )
    )

    # 6. Affine invariance: Iterative-LS exactly, Iterative-Eigen not (Graph 8).
    ils = max(
        _rel_diff(
            cur("c1_near", "euclidean", "iterative_ls", col),
            cur("c1_near", "affine", "iterative_ls", col),
        )
        for col in ("err2d_px", "err3d")
    )
    iev = max(
        _rel_diff(
            cur("c1_near", "euclidean", "iterative_eigen", col),
            cur("c1_near", "affine", "iterative_eigen", col),
        )
        for col in ("err2d_px", "err3d")
    )
    claims.append(
        Claim(
            "6",
            "Iterative-LS is precisely affine invariant, Iterative-Eigen is not (but almost) "
            "(Graph 8).",
            f"Iterative-LS: max relative difference of the Euclidean and affine 2D and 3D "
            f"curves < {c['exact_rtol']:g}; Iterative-Eigen: >= {c['exact_rtol']:g}",
            f"Iterative-LS {ils:.2e}; Iterative-Eigen {iev:.3g}",
            _status(ils < c["exact_rtol"] and iev >= c["exact_rtol"]),
        )
    )

    # 7. Timing (section 8).
    by_case = {t.case: t for t in timing}
    slowest = min(by_case[m].points_per_s for m in METHODS if m in by_case)
    have = [m for m in PAPER_METHODS if m in by_case]
    rho = rank_correlation(
        [by_case[m].median_s for m in have], [PAPER_RELATIVE_TIMES[m] for m in have]
    )
    claims.append(
        Claim(
            "7",
            "Relative speeds as in section 8, and all methods process several thousands of "
            "points per second.",
            f"every method >= {c['min_points_per_s']:g} points/s; Spearman rank correlation of "
            f"the relative times with the paper's >= {c['min_rank_correlation']}",
            f"slowest method {slowest:,.0f} points/s; rank correlation {rho:.2f}",
            _status(slowest >= c["min_points_per_s"] and rho >= c["min_rank_correlation"]),
        )
    )

    # 8. Real data (Graph 9).
    if real is None or real.skipped:
        reason = real.skipped if real is not None else "skipped: no real data"
        for number, text in (
            (
                "8",
                "Real data: Polynomial clearly better than Midpoint in the projective frame "
                "(Graph 9).",
            ),
            (
                "8b",
                "Real data: Linear-LS, Linear-Eigen, Iterative-LS and Iterative-Eigen close "
                "to Polynomial (Graph 9).",
            ),
        ):
            claims.append(Claim(number, text, "-", reason, "SKIPPED"))
    else:
        rpos = real.sigmas > 0
        rp = real.curve("polynomial")[rpos]
        ratio8 = real.curve("midpoint")[rpos] / rp
        claims.append(
            Claim(
                "8",
                "Real data: Polynomial clearly better than Midpoint in the projective frame "
                "(Graph 9).",
                f"mean 3D error of Midpoint >= {c['clear_ratio']:g} x Polynomial at every σ > 0",
                f"smallest Midpoint/Polynomial {_fmt(float(ratio8.min()))}",
                _status(bool(ratio8.size) and bool(np.all(ratio8 >= c["clear_ratio"]))),
            )
        )
        near = ("linear_ls", "linear_eigen", "iterative_ls", "iterative_eigen")
        r8b = float(max((real.curve(m)[rpos] / rp).max() for m in near))
        l8b = float(min((real.curve(m)[rpos] / rp).min() for m in near))
        claims.append(
            Claim(
                "8b",
                "Real data: Linear-LS, Linear-Eigen, Iterative-LS and Iterative-Eigen close to "
                "Polynomial (Graph 9).",
                f"each within {c['close_ratio']} x of Polynomial (either way) at every σ > 0",
                f"ratio to Polynomial from {_fmt(l8b)} to {_fmt(r8b)}",
                _status(r8b <= c["close_ratio"] and l8b >= 1.0 / c["close_ratio"]),
            )
        )

    # 9. Non-convergence near the epipoles.
    above = sig > 2.0
    rates = {
        m: float(np.mean([cur("c1_near", f, m, "nonconverged_rate")[above].mean() for f in FRAMES]))
        for m in ITERATIVE
    }
    claims.append(
        Claim(
            "9",
            "Iterative-LS and Iterative-Eigen fail to converge near the epipoles about 1 % of "
            "the time above 2 px (perhaps 5 %) (Graph 4, section 5.2).",
            f"for each, the rate over σ > 2 px (mean of the three frames, near points) is in "
            f"[{c['nonconv_low']:.1%}, {c['nonconv_high']:.0%}]",
            "; ".join(f"{LABELS[m]} {v:.2%}" for m, v in rates.items()),
            _status(
                bool(above.any())
                and all(c["nonconv_low"] <= v <= c["nonconv_high"] for v in rates.values())
            ),
        )
    )

    # 10. Configuration 2 is benign.
    worst_rate = max(
        float(cur("c2", f, m, "nonconverged_rate").max()) for m in ITERATIVE for f in FRAMES
    )
    spread2 = float(_spread(cur("c2", "euclidean", m) for m in PAPER_METHODS).max())
    claims.append(
        Claim(
            "10",
            "Configuration 2 is benign: most methods work well and non-convergence is not a "
            "problem away from the epipoles (section 6, Graph 4).",
            f"Euclidean 3D max/min over the 7 methods <= {c['close_ratio']}; iterative "
            f"non-convergence < {c['nonconv_negligible']:.1%} in every frame, at every σ",
            f"max/min {_fmt(spread2)}; worst non-convergence {worst_rate:.2%}",
            _status(spread2 <= c["close_ratio"] and worst_rate < c["nonconv_negligible"]),
        )
    )
    return tuple(claims)


# --------------------------------------------------------------------------------------------
# Outputs: CSV, graphs, report
# --------------------------------------------------------------------------------------------


def _cell(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.9g}"
    return str(value)


def write_csv(path: Path, rows: Sequence[object]) -> None:
    """Write dataclass instances as CSV (one column per field; floats to 9 digits)."""
    if not rows:
        path.write_text("")
        return
    names = [f.name for f in fields(rows[0])]  # type: ignore[arg-type]
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(names)
        for row in rows:
            writer.writerow([_cell(getattr(row, n)) for n in names])


def _timing_table_rows(timing: Sequence[TimingRow]) -> list[dict[str, object]]:
    return [
        {
            "case": t.case,
            "n": t.n,
            "median_s": t.median_s,
            "points_per_s": t.points_per_s,
            "relative": t.relative,
            "relative_paper_set": t.relative_paper_set,
            "paper_relative": t.paper_relative,
        }
        for t in timing
    ]


def write_timing_csv(path: Path, timing: Sequence[TimingRow]) -> None:
    """Write the timing table (with throughput) as CSV."""
    rows = _timing_table_rows(timing)
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        if rows:
            writer.writerow(list(rows[0]))
        for row in rows:
            writer.writerow([_cell(v) for v in row.values()])


def make_graphs(
    syn: SyntheticResults, real: RealResults | None, timing: Sequence[TimingRow], out: Path
) -> list[tuple[str, str]]:
    """Draw Graphs 1-9 and the supplementary figures into ``out``.

    Returns
    -------
    list of (str, str)
        ``(file name, caption)`` of every figure written, in report order.
    """
    from tri_node.paper.plots import LineSpec, PlotSpec, save_bar_plot, save_line_plot

    x = syn.sigmas
    noise = "noise σ (pixels per axis)"
    unit3 = "3D error (units; camera baseline = 1)"
    unit2 = "2D error (pixels, RMS over the two views)"
    protocol = "Mean over trials of the median over 50 points."

    def line(
        s: str, f: str, m: str, col: str = "err3d", *, dashed: bool = False, suffix: str = ""
    ) -> LineSpec:
        return LineSpec(f"{LABELS[m]}{suffix}", x, syn.curve(s, f, m, col), m, dashed)

    written: list[tuple[str, str]] = []

    def save(file: str, spec: PlotSpec, caption: str) -> None:
        save_line_plot(out / file, spec)
        written.append((file, caption))

    everything = tuple(METHODS)
    save(
        "graph1.png",
        PlotSpec(
            "Graph 1. 3D error, Euclidean reconstruction (near points)",
            noise,
            unit3,
            tuple(line("c1_near", "euclidean", m) for m in everything),
            note=protocol,
        ),
        "Graph 1. 3D error, Euclidean frame, Configuration 1 near points: all methods.",
    )
    save(
        "graph2.png",
        PlotSpec(
            "Graph 2. 3D error, Euclidean reconstruction (far points)",
            noise,
            unit3,
            tuple(line("c1_far", "euclidean", m) for m in everything),
            note=protocol,
        ),
        "Graph 2. 3D error, Euclidean frame, Configuration 1 far points: all methods.",
    )
    save(
        "graph3.png",
        PlotSpec(
            "Graph 3. 2D error, Euclidean reconstruction (near points)",
            noise,
            unit2,
            tuple(line("c1_near", "euclidean", m, "err2d_px") for m in everything),
            note=protocol,
        ),
        "Graph 3. 2D error (RMS residual), Euclidean frame, near points: all methods.",
    )
    g4 = []
    for m, width in (("iterative_eigen", 2.0), ("polynomial", 1.0), ("iterative_ls", 1.0)):
        g4.append(
            LineSpec(
                f"{LABELS[m]} (Euclidean)",
                x,
                syn.curve("c1_near", "euclidean", m, "err2d_converged_px"),
                m,
                False,
                width,
            )
        )
        g4.append(
            LineSpec(
                f"{LABELS[m]} (projective)",
                x,
                syn.curve("c1_near", "projective", m, "err2d_converged_px"),
                m,
                True,
                width,
            )
        )
    save(
        "graph4.png",
        PlotSpec(
            "Graph 4. 2D error, Euclidean vs projective (near points)",
            noise,
            unit2,
            tuple(g4),
            note=protocol + " Non-converged rows ignored.",
        ),
        "Graph 4. 2D error in the Euclidean (solid) and projective (dashed) frames, near "
        "points; rows where an iterative method did not converge are ignored.",
    )
    g5 = ("poly_abs", "polynomial", "iterative_eigen", "iterative_ls", "lindstrom")
    save(
        "graph5.png",
        PlotSpec(
            "Graph 5. 2D error, projective reconstruction (near points)",
            noise,
            unit2,
            tuple(line("c1_near", "projective", m, "err2d_px") for m in g5),
            note=protocol,
        ),
        "Graph 5. 2D error, projective frame, near points: the good performers.",
    )
    g6 = ("poly_abs", "linear_eigen", "linear_ls", "midpoint")
    save(
        "graph6.png",
        PlotSpec(
            "Graph 6. 2D error, projective reconstruction (near points), continued",
            noise,
            unit2,
            tuple(line("c1_near", "projective", m, "err2d_px") for m in g6),
            note=protocol,
        ),
        "Graph 6. 2D error, projective frame, near points: Poly-Abs (reference) and the bad "
        "performers.",
    )
    rest = [m for m in everything if m != "midpoint"]
    top = max(
        float(np.nanmax(np.where(np.isfinite(c), c, np.nan)))
        for c in (syn.curve("c1_near", "projective", m) for m in rest)
    )
    g7 = [line("c1_near", "projective", m) for m in rest]
    g7.append(line("c1_near", "projective", "midpoint", suffix=" (off scale)"))
    save(
        "graph7.png",
        PlotSpec(
            "Graph 7. 3D error, projective reconstruction (near points)",
            noise,
            unit3,
            tuple(g7),
            ylim=(0.0, 1.5 * top),
            note=protocol,
        ),
        "Graph 7. 3D error, projective frame, near points: all methods (Midpoint clipped).",
    )
    g8 = [
        line("c1_near", "euclidean", "iterative_eigen", suffix=" (Euclidean)"),
        line("c1_near", "euclidean", "iterative_ls", suffix=" (Euclidean)"),
        line("c1_near", "affine", "iterative_ls", dashed=True, suffix=" (affine)"),
        line("c1_near", "affine", "iterative_eigen", dashed=True, suffix=" (affine)"),
    ]
    save(
        "graph8.png",
        PlotSpec(
            "Graph 8. Affine invariance: 3D error (near points)",
            noise,
            unit3,
            tuple(g8),
            note=protocol + " Polynomial fallback used where not converged.",
        ),
        "Graph 8. 3D error in the Euclidean (solid) and affine (dashed) frames for the two "
        "iterative methods, near points.",
    )
    if real is not None and not real.skipped:
        rx = real.sigmas
        g9 = []
        for m in METHODS:
            emphasis = m in ("polynomial", "midpoint")
            g9.append(
                LineSpec(LABELS[m], rx, real.curve(m), m, not emphasis, 2.0 if emphasis else 1.0)
            )
        save(
            "graph9.png",
            PlotSpec(
                "Graph 9. Real data (Middlebury Motorcycle), projective frame",
                noise,
                "3D error (metres, Euclidean frame)",
                tuple(g9),
                note="Mean over all points of all runs.",
            ),
            "Graph 9. Mean 3D error on the Middlebury Motorcycle matches, triangulated in a "
            "projective frame and measured in the Euclidean frame.",
        )
    for frame in ("euclidean", "projective"):
        save(
            f"config2_{frame}.png",
            PlotSpec(
                f"Configuration 2: 3D error, {frame} frame",
                noise,
                unit3,
                tuple(line("c2", frame, m) for m in everything),
                note=protocol,
            ),
            f"Supplementary: 3D error, {frame} frame, Configuration 2 (aerial).",
        )
    nc = []
    for m in ITERATIVE:
        for f, dashed in (("euclidean", False), ("projective", True)):
            nc.append(
                LineSpec(
                    f"{LABELS[m]} ({f})",
                    x,
                    syn.curve("c1_near", f, m, "nonconverged_rate"),
                    m,
                    dashed,
                )
            )
    save(
        "nonconvergence.png",
        PlotSpec(
            "Non-convergence of the iterative methods (near points)",
            noise,
            "rows not converged in 10 iterations",
            tuple(nc),
            percent=True,
        ),
        "Non-convergence rate of Iterative-Eigen and Iterative-LS, near points, per frame.",
    )
    paper_rows = [t for t in timing if t.case in PAPER_METHODS]
    save_bar_plot(
        out / "timing.png",
        "Relative times (1 = fastest of the paper's seven methods)",
        [LABELS[t.case] for t in paper_rows],
        [t.relative_paper_set for t in paper_rows],
        [t.paper_relative for t in paper_rows],
    )
    written.append(
        ("timing.png", "Relative times of the paper's seven methods: this run and section 8.")
    )
    return written


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _num(v: float) -> str:
    if not math.isfinite(v):
        return "inf" if v > 0 else ("NaN" if math.isnan(v) else "-inf")
    return f"{v:.4g}"


def _curve_table(
    syn: SyntheticResults, scenario: str, series: Sequence[tuple[str, str, str, str]]
) -> str:
    """Table of selected noise levels (rows) against series (label, frame, method, column)."""
    pick = [i for i, s in enumerate(syn.sigmas_px) if s in (1.0, 2.0, 5.0, 10.0)]
    header = ["σ (px)", *[label for label, *_ in series]]
    rows = []
    for i in pick:
        row = [f"{syn.sigmas_px[i]:g}"]
        for _, frame, method, col in series:
            row.append(_num(float(syn.curve(scenario, frame, method, col)[i])))
        rows.append(row)
    return _table(header, rows)


def _preserved_discussion(report: Path) -> str:
    if report.is_file():
        text = report.read_text()
        start, end = text.find(DISCUSSION_BEGIN), text.find(DISCUSSION_END)
        if 0 <= start < end:
            return text[start + len(DISCUSSION_BEGIN) : end].strip("\n")
    return "_No discussion written yet._"


def write_report(
    report: Path,
    out: Path,
    *,
    settings: Settings,
    syn: SyntheticResults,
    timing: Sequence[TimingRow],
    real: RealResults,
    claims: Sequence[Claim],
    figures: Sequence[tuple[str, str]],
    elapsed_s: float,
    command: str,
    load: tuple[float, float] = (math.nan, math.nan),
) -> None:
    """Write the Markdown report, keeping the hand-written discussion of an existing one.

    Parameters
    ----------
    report : pathlib.Path
        The Markdown file to (re)write.
    out : pathlib.Path
        Directory of the figures and CSVs (linked relative to the report).
    settings : Settings
        The run's settings.
    syn, timing, real, claims : results
        What to report.
    figures : sequence of (str, str)
        Figure files (in ``out``) and captions.
    elapsed_s : float
        Wall time of the run (seconds).
    command : str
        The command line that regenerates the report.
    load : tuple of float, optional
        1-minute load average at the start of the run and before the timing.
    """
    rel = Path(os.path.relpath(out.resolve(), report.resolve().parent))
    link = {file: (rel / file).as_posix() for file, _ in figures}
    captions = dict(figures)
    L = LABELS
    md: list[str] = []
    md.append("# Experiments: Hartley & Sturm (1997), sections 6-8, rerun on tri_node\n")
    md.append(
        "This file is written by `tri_node experiments`; do not edit it by hand except inside "
        "the Discussion block at the end, which is kept when it is regenerated. Regenerate "
        f"with:\n\n```bash\n{command}\n```\n"
    )
    kind = "quick (reduced)" if settings.quick else "full (the paper's protocol)"
    md.append(
        f"Run: {kind}; seed {settings.seed}; {settings.trials} trials x {settings.points} "
        f"points per noise level; noise levels {', '.join(f'{s:g}' for s in settings.sigmas_px)}"
        f" px; {settings.real_runs} runs per level on real data; took {elapsed_s:.0f} s on "
        f"{len(os.sched_getaffinity(0))} cores (Python {platform.python_version()}, numpy "
        f"{np.__version__}); 1-minute load average {load[0]:.2f} at the start and "
        f"{load[1]:.2f} before the timing (other work on the machine slows the timed cases). "
        "On one machine the same seed gives the same synthetic and real-data CSVs (the "
        "timings differ from run to run); on a CPU of another kind the values at rounding "
        "level (no noise, the invariance differences) and a few rows of the iterative "
        "methods and Poly-Abs differ in their last digits, since the core runs LAPACK, "
        "whose kernels are picked per CPU (the scenes are the same everywhere).\n"
    )
    md.append("## Claims\n")
    md.append(
        "Each claim of the paper is decided by the run itself, by a criterion fixed from the "
        'paper\'s wording before any result was seen: "close" / "almost the same" = within '
        f'{CRITERIA["close_ratio"]}x (max/min), "far" = at least {CRITERIA["far_ratio"]:g}x, '
        f'"exactly invariant" = curves differ by less than {CRITERIA["exact_rtol"]:g} '
        f'(relative), "off scale" = more than {CRITERIA["off_scale_ratio"]:g}x the '
        f'Polynomial method, "clearly better" = at least {CRITERIA["clear_ratio"]:g}x. '
        "Comparisons use every noise level above 0. Configuration 1 near points unless "
        "stated.\n"
    )
    md.append(
        _table(
            ["#", "claim (paper)", "criterion", "measured", "result"],
            ([c.number, c.text, c.criterion, c.measured, f"**{c.status}**"] for c in claims),
        )
        + "\n"
    )
    md.append("## Protocol\n")
    md.append(
        "- Scenes (section 6, `tri_node.data.scenes`): Configuration 1, cameras 1 unit apart on "
        "the "
        "optical axis, 50 points uniform in a ball of radius 0.05 centred on the baseline at "
        "0.15 (near) or 0.55 (far) units in front of the front camera, K = diag(700, 700, 1); "
        "Configuration 2, camera 1 translated 1 unit sideways and rotated 3 degrees, 50 points "
        "in a ball of radius 0.5 about 2 units away. Points and cameras are drawn once per "
        "scene; every noise level has its own noise draws per trial, scaled from one "
        "standard-normal array (common random numbers), and every method and frame sees the "
        "same measurements.\n"
        "- Frames: Euclidean (no change); affine and projective with H chosen so that camera 0 "
        "becomes (I | 0) (section 6). The affine H is then unique (H = [[K, 0], [0, 1]] here); "
        "the projective one also sends to infinity a plane with a random normal at "
        f"{PLANE_FACTOR:g} x the scene's extent from camera 0. The methods see the cameras "
        "P H^-1; their points are mapped back with H^-1 before the 3D error is measured.\n"
        "- 2D error: RMS over the two views of the distance between the measured (noisy) "
        "pixels and the reprojection of the triangulated point, i.e. "
        "`Triangulation.reprojection_error`, which is sqrt(cost (2) / 2) - the paper's 2D "
        "residual. The CSV also has the mean distance (`err2d_l1_px`, what Poly-Abs minimises). "
        "3D error: distance to the true point, in units (Configuration 1's baseline is 1). A "
        "row with no finite point counts as an infinite error. Each data point is the mean "
        "over trials of the median over the 50 points.\n"
        "- Iterative methods: the core stops after 10 re-weightings and answers the rows that "
        "did not converge with the Polynomial method (section 5.2), flagging them; the graphs "
        "use those answers, except Graph 4, which ignores the rows that did not converge in "
        "some frame, as the paper's does.\n"
    )
    if syn.notes:
        md.append("Notes from the run:\n\n" + "\n".join(f"- {n}" for n in syn.notes) + "\n")

    def fig(file: str) -> None:
        if file in link:
            md.append(f"![{captions[file]}]({link[file]})\n\n{captions[file]}\n")

    near = "c1_near"
    md.append("## Graphs 1-3: Euclidean frame\n")
    fig("graph1.png")
    md.append(
        _curve_table(syn, near, [(L[m], "euclidean", m, "err3d") for m in PAPER_METHODS]) + "\n"
    )
    fig("graph2.png")
    md.append(
        _curve_table(syn, "c1_far", [(L[m], "euclidean", m, "err3d") for m in PAPER_METHODS]) + "\n"
    )
    fig("graph3.png")
    md.append(
        _curve_table(syn, near, [(L[m], "euclidean", m, "err2d_px") for m in PAPER_METHODS]) + "\n"
    )
    md.append(
        "Mean distance instead of RMS (`err2d_l1_px`), the measure Poly-Abs minimises:\n\n"
        + _curve_table(syn, near, [(L[m], "euclidean", m, "err2d_l1_px") for m in PAPER_METHODS])
        + "\n"
    )
    md.append("## Graph 4: projective invariance\n")
    fig("graph4.png")
    md.append(
        _curve_table(
            syn,
            near,
            [
                (f"{L[m]} {f[0].upper()}", f, m, "err2d_converged_px")
                for m in ("polynomial", "iterative_eigen", "iterative_ls")
                for f in ("euclidean", "projective")
            ],
        )
        + "\n"
    )
    inv = [
        r
        for r in syn.invariance
        if r.scenario == near
        and r.method in ("polynomial", "poly_abs", "lindstrom", "iterative_ls")
    ]
    if inv:
        worst: dict[tuple[str, str], float] = {}
        for r in inv:
            key = (r.method, r.frame)
            worst[key] = max(worst.get(key, 0.0), r.max_rel_diff)
        md.append(
            "Point by point (all trials, all noise levels), the largest relative difference "
            "between a point triangulated in the Euclidean frame and the same point "
            "triangulated in another frame and mapped back:\n\n"
            + _table(
                ["method", "frame", "largest relative point difference"],
                ([L[m], f, f"{v:.2e}"] for (m, f), v in sorted(worst.items())),
            )
            + "\n"
        )
    md.append("## Graphs 5-7: projective frame\n")
    fig("graph5.png")
    fig("graph6.png")
    md.append(
        _curve_table(syn, near, [(L[m], "projective", m, "err2d_px") for m in PAPER_METHODS]) + "\n"
    )
    fig("graph7.png")
    md.append(
        _curve_table(syn, near, [(L[m], "projective", m, "err3d") for m in PAPER_METHODS]) + "\n"
    )
    md.append("## Graph 8: affine invariance\n")
    fig("graph8.png")
    md.append(
        _curve_table(
            syn,
            near,
            [
                (f"{L[m]} {f[0].upper()}", f, m, "err3d")
                for m in ITERATIVE
                for f in ("euclidean", "affine")
            ],
        )
        + "\n"
    )
    md.append("## Non-convergence of the iterative methods\n")
    fig("nonconvergence.png")
    for scenario in SCENARIOS:
        md.append(f"{SCENARIOS[scenario][0]}, fraction of rows not converged in 10 iterations:\n")
        md.append(
            _curve_table(
                syn,
                scenario,
                [(f"{L[m]} {f}", f, m, "nonconverged_rate") for m in ITERATIVE for f in FRAMES],
            )
            + "\n"
        )
    md.append("## Graph 9: real data\n")
    if real.skipped:
        md.append(f"{real.skipped}\n")
    else:
        md.append(
            f"Bag `{Path(real.source).name}`: {real.n_points} matches with ground truth at "
            f"depths {real.depth_range[0]:.2f}-{real.depth_range[1]:.2f} m. The matches were "
            f"moved by {real.correction_px:.3g} px on average (the paper: 0.02 px) to agree "
            "exactly with the ground truth. The eight-point F of those matches differs from "
            f"the cameras' F by {real.fundamental_rel_diff:.1e} (unit norm); the fitted H maps "
            "the noise-free projective reconstruction onto the ground truth to within "
            f"{real.frame_residual:.1e} m. Errors are in metres.\n"
        )
        fig("graph9.png")
        pick = [s for s in real.sigmas if s in (1.0, 2.0, 5.0, 10.0)]
        md.append(
            _table(
                ["σ (px)", *[L[m] for m in METHODS]],
                (
                    [f"{s:g}"]
                    + [_num(float(real.curve(m)[list(real.sigmas).index(s)])) for m in METHODS]
                    for s in pick
                ),
            )
            + "\n"
        )
    md.append("## Timing (section 8)\n")
    n = timing[0].n if timing else 0
    md.append(
        f"One call on {n:,} points of Configuration 1 (near, 1 px noise), median of "
        f"{settings.timing_repeats} interleaved rounds (every case once per round) after a "
        "warm-up call, all cases in one process, OpenCV "
        "limited to one thread. The paper's table gives relative times (larger = slower; "
        "Poly-Abs is the slowest); both are normalised here to the fastest of the paper's "
        "seven methods.\n"
    )
    md.append(
        _table(
            ["case", "µs / point", "points / s", "relative (all)", "relative (paper's 7)", "paper"],
            (
                [
                    L[t.case],
                    f"{1e6 * t.median_s / t.n:.3g}",
                    f"{t.points_per_s:,.0f}",
                    f"{t.relative:.3g}",
                    _num(t.relative_paper_set) if t.case in PAPER_METHODS else "-",
                    _num(t.paper_relative) if t.case in PAPER_METHODS else "-",
                ]
                for t in timing
            ),
        )
        + "\n"
    )
    fig("timing.png")
    md.append("## Configuration 2 (supplementary)\n")
    md.append(
        'The paper shows no graph of Configuration 2 ("a fairly benign configuration for which '
        'most of the methods worked relatively well").\n'
    )
    fig("config2_euclidean.png")
    fig("config2_projective.png")
    md.append(
        _curve_table(
            syn,
            "c2",
            [
                (f"{L[m]} {f[0].upper()}", f, m, "err3d")
                for m in PAPER_METHODS
                for f in ("euclidean", "projective")
            ],
        )
        + "\n"
    )
    md.append("## Files\n")
    md.append(
        "In `" + rel.as_posix() + "/`: `synthetic.csv` (every scene, frame, method and noise "
        "level), `invariance.csv` (point-wise frame comparisons), `timing.csv`, `real.csv` "
        "(Graph 9; absent when skipped), `claims.csv` and the PNG figures.\n"
    )
    md.append("## Discussion\n")
    md.append(DISCUSSION_BEGIN + "\n" + _preserved_discussion(report) + "\n" + DISCUSSION_END)
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text("\n".join(md) + "\n")


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tri_node experiments",
        description="Rerun the experiments of Hartley & Sturm, Triangulation (CVIU 1997), "
        "sections 6-8, and check the paper's claims.",
    )
    p.add_argument("--out", required=True, type=Path, help="directory for the PNGs and CSVs")
    p.add_argument(
        "--report",
        type=Path,
        default=None,
        help="the Markdown report to write (default: OUT/EXPERIMENTS.md)",
    )
    p.add_argument("--quick", action="store_true", help="fewer trials and noise levels (<1 min)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of everything random")
    p.add_argument(
        "--real-bag",
        type=Path,
        default=None,
        help="bag with the Middlebury matches (default: found in bags/; Graph 9 is skipped "
        "when there is none)",
    )
    p.add_argument("--no-progress", action="store_true", help="do not draw the progress bar")
    return p


def main(argv: list[str]) -> int:
    """Run ``tri_node experiments``.

    Parameters
    ----------
    argv : list of str
        Arguments after ``experiments``.

    Returns
    -------
    int
        0 when the outputs were written (whatever the claims' results), 2 on a usage error or
        an unreadable ``--real-bag``.
    """
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2
    settings = Settings.reduced(seed=args.seed) if args.quick else Settings.full(seed=args.seed)
    out: Path = args.out
    report: Path = args.report if args.report is not None else out / "EXPERIMENTS.md"
    out.mkdir(parents=True, exist_ok=True)

    data: RealData | None = None
    skipped = ""
    if args.real_bag is not None:
        try:
            data = load_real_matches(args.real_bag)
        except (RealDataError, OSError) as err:
            print(f"tri_node experiments: {err}", file=sys.stderr)
            return 2
        source = str(args.real_bag)
    else:
        found = find_real_bag(default_bags_dir())
        source = str(found) if found else "bags/"
        if found is None:
            skipped = (
                "skipped: bags/ has no Middlebury Motorcycle matches bag (a directory named "
                f"*motorcycle* or *middlebury* with the topics `{TOPIC_MATCHES}` and "
                f"`{TOPIC_GROUND_TRUTH}`) - not found."
            )
        else:
            try:
                data = load_real_matches(found)
            except RealDataError as err:
                skipped = f"skipped: {err}"

    n_syn = len(SCENARIOS) * len(settings.sigmas_px) * len(FRAMES) * len(METHODS)
    n_real = len(settings.sigmas_px) * len(METHODS) if data is not None else 0
    n_time = (len(METHODS) + len(OPENCV_CASES)) * (1 + settings.timing_repeats)
    progress = Progress(n_syn + n_real + n_time, enabled=not args.no_progress)
    start = time.perf_counter()
    load_start = os.getloadavg()[0]
    syn = run_synthetic(settings, progress=progress)
    real = (
        run_real(data, settings, progress=progress)
        if data is not None
        else RealResults(source=source, skipped=skipped)
    )
    load_timing = os.getloadavg()[0]
    timing = run_timing(settings, progress=progress)
    progress.close()
    claims = evaluate_claims(syn, timing, real)

    write_csv(out / "synthetic.csv", syn.rows)
    write_csv(out / "invariance.csv", syn.invariance)
    write_timing_csv(out / "timing.csv", timing)
    write_csv(out / "claims.csv", claims)
    real_csv = out / "real.csv"
    if real.rows:
        write_csv(real_csv, real.rows)
    elif real_csv.exists():
        real_csv.unlink()
    figures = make_graphs(syn, real, timing, out)
    elapsed = time.perf_counter() - start
    command = "tri_node experiments" + (" --quick" if settings.quick else "")
    command += f" --out {out}" + (f" --report {args.report}" if args.report else "")
    if args.seed != DEFAULT_SEED:
        command += f" --seed {args.seed}"
    write_report(
        report,
        out,
        settings=settings,
        syn=syn,
        timing=timing,
        real=real,
        claims=claims,
        figures=figures,
        elapsed_s=elapsed,
        command=command,
        load=(load_start, load_timing),
    )
    for c in claims:
        print(f"claim {c.number:>3}: {c.status:<7} {c.measured}")
    print(f"wrote {report} and {len(figures)} figures to {out} in {elapsed:.0f} s")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(sys.argv[1:]))
