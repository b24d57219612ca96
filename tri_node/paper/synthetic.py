"""The synthetic experiments of section 6 (Graphs 1-8): every scene, frame, method and noise."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from tri_node.data import scenes
from tri_node.paper.measure import (
    PointErrors,
    frame_transforms,
    mean_of_medians,
    measure,
    noisy_views,
)
from tri_node.paper.progress import Progress, advance
from tri_node.paper.settings import FRAMES, ITERATIVE, SCENARIOS, Settings, build_scene, generators
from tri_node.triangulation import METHODS

__all__ = ["InvarianceRow", "SyntheticResults", "SyntheticRow", "run_synthetic"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class SyntheticRow:
    """One data point: a scene, a frame, a method and a noise level.

    Attributes
    ----------
    scenario : str
        Key of :data:`~tri_node.paper.settings.SCENARIOS`.
    frame : str
        One of :data:`~tri_node.paper.settings.FRAMES`.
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


def _row(
    name: str,
    frame: str,
    method: str,
    sigma: float,
    e: PointErrors,
    trials: int,
    keep: NDArray[np.bool_],
) -> SyntheticRow:
    """Summarise the per-point errors ``e`` of one call as a data point.

    ``keep`` (bool, shape (trials * N,)) marks the rows every iterative method converged on.
    """
    return SyntheticRow(
        scenario=name,
        frame=frame,
        method=method,
        sigma_px=float(sigma),
        err2d_px=mean_of_medians(e.err2d, trials),
        err2d_l1_px=mean_of_medians(e.err2d_l1, trials),
        err3d=mean_of_medians(e.err3d, trials),
        err3d_mean=float(np.mean(e.err3d)),
        err2d_converged_px=mean_of_medians(e.err2d, trials, keep),
        err3d_converged=mean_of_medians(e.err3d, trials, keep),
        nonconverged_rate=float(np.mean(~e.converged)),
        invalid_rate=float(np.mean(~np.isfinite(e.err3d))),
    )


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
        Keys of :data:`~tri_node.paper.settings.SCENARIOS`.
    methods : sequence of str, optional
        Methods to run.
    progress : Progress, optional
        Advanced by one step per triangulation call.

    Returns
    -------
    SyntheticResults
        All data points and the point-wise invariance comparisons.
    """
    rngs = generators(settings.seed)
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
            x0, x1 = noisy_views(scene.x0_true, scene.x1_true, noise, sigma)
            measured: dict[tuple[str, str], PointErrors] = {}
            for method in methods:
                for frame in FRAMES:
                    advance(progress, f"{name} σ={sigma:g} {frame} {method}")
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
                rows.append(_row(name, frame, method, sigma, e, settings.trials, converged_all))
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
