"""The synthetic experiments of section 6 (Graphs 1-8): every scene, frame, method and noise.

Beside the graphs' data points (:class:`SyntheticRow`), the run measures how often the
iterative methods stop unconverged (:class:`ConvergenceRow`) in the frames of
:data:`~tri_node.paper.settings.CONVERGENCE_FRAMES`, under the core's stopping rule and under
the paper's kind (``CRITERIA["paper_rtol"]``), and where each projective frame puts its plane
at infinity (:class:`FramePlane`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from tri_node.data import scenes
from tri_node.paper.measure import (
    PlaneClearance,
    PointErrors,
    frame_transforms,
    mean_of_medians,
    measure,
    noisy_views,
    plane_clearance,
)
from tri_node.paper.progress import Progress, advance
from tri_node.paper.projective import canonical_cameras, frame_change
from tri_node.paper.settings import (
    CONVERGENCE_FRAMES,
    CRITERIA,
    FRAMES,
    ITERATIVE,
    SCENARIOS,
    Settings,
    build_scene,
    generators,
)
from tri_node.triangulation import METHODS, fundamental_from_projections

__all__ = [
    "ConvergenceRow",
    "FramePlane",
    "InvarianceRow",
    "SyntheticResults",
    "SyntheticRow",
    "canonical_frame",
    "convergence_steps",
    "run_synthetic",
]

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
class ConvergenceRow:
    """How often an iterative method stops unconverged, under two stopping rules.

    Both rules allow the paper's 10 re-weightings and differ in the tolerance on the relative
    change of the weights' ratio: the core's (1e-10) and the paper's kind
    (``CRITERIA["paper_rtol"]``, 1e-3). Rows not converged are answered by the Polynomial method
    in both (section 5.2).

    Attributes
    ----------
    scenario, frame, method : str
        Scene, frame (one of :data:`~tri_node.paper.settings.CONVERGENCE_FRAMES`) and iterative
        method.
    sigma_px : float
        Noise level (pixels per axis).
    nonconverged_rate, nonconverged_rate_paper : float
        Fraction of rows not converged, core's rule and paper's kind.
    err2d_px, err2d_paper_px : float
        Mean over trials of the median 2D error (pixels), under each rule.
    err3d, err3d_paper : float
        Mean over trials of the median 3D error (world units), under each rule.
    """

    scenario: str
    frame: str
    method: str
    sigma_px: float
    nonconverged_rate: float
    nonconverged_rate_paper: float
    err2d_px: float
    err2d_paper_px: float
    err3d: float
    err3d_paper: float


@dataclass(frozen=True)
class FramePlane:
    """The plane a scene's projective frame sends to infinity.

    Attributes
    ----------
    scenario : str
        Key of :data:`~tri_node.paper.settings.SCENARIOS`.
    frame : str
        ``projective`` or ``canonical``.
    clearance : PlaneClearance
        The plane's distances to the camera centres and the points (world units).
    """

    scenario: str
    frame: str
    clearance: PlaneClearance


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
    convergence : tuple of ConvergenceRow
        Non-convergence of the iterative methods per frame and stopping rule.
    planes : tuple of FramePlane
        Where the projective and canonical frames of each scene put their plane at infinity.
    notes : tuple of str
        Anything that went wrong (a method that refused a frame), for the report.
    """

    sigmas_px: tuple[float, ...]
    rows: tuple[SyntheticRow, ...]
    invariance: tuple[InvarianceRow, ...] = ()
    convergence: tuple[ConvergenceRow, ...] = ()
    planes: tuple[FramePlane, ...] = ()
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

    def convergence_curve(
        self, scenario: str, frame: str, method: str, column: str = "nonconverged_rate"
    ) -> Array:
        """Return one column of :attr:`convergence` over the noise levels.

        Raises
        ------
        KeyError
            If the run did not include that scenario, frame or method.
        """
        rows = sorted(
            (
                r
                for r in self.convergence
                if (r.scenario, r.frame, r.method) == (scenario, frame, method)
            ),
            key=lambda r: r.sigma_px,
        )
        if not rows:
            raise KeyError((scenario, frame, method))
        return np.array([float(getattr(r, column)) for r in rows])

    def plane(self, scenario: str, frame: str) -> PlaneClearance:
        """Return the plane at infinity of ``frame`` (projective or canonical) of a scene."""
        for p in self.planes:
            if (p.scenario, p.frame) == (scenario, frame):
                return p.clearance
        raise KeyError((scenario, frame))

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


def canonical_frame(
    P0: Array, P1: Array, rng: np.random.Generator
) -> tuple[tuple[Array, Array], Array]:
    """Return the ``canonical`` frame of a scene: its cameras and the frame change ``H``.

    The cameras are :func:`~tri_node.paper.projective.canonical_cameras` of the pair's unit-norm
    fundamental matrix with ``v`` drawn from N(0, 1); ``H`` is their
    :func:`~tri_node.paper.projective.frame_change` from ``(P0, P1)``.
    """
    F = fundamental_from_projections(P0, P1)
    Q = canonical_cameras(F / np.linalg.norm(F), rng.standard_normal(3))
    return Q, frame_change(P0, P1, *Q)


def _convergence_row(
    key: tuple[str, str, str, float], strict: PointErrors, paper: PointErrors, trials: int
) -> ConvergenceRow:
    """Summarise one method's answers under the two stopping rules."""
    return ConvergenceRow(
        *key,
        nonconverged_rate=float(np.mean(~strict.converged)),
        nonconverged_rate_paper=float(np.mean(~paper.converged)),
        err2d_px=mean_of_medians(strict.err2d, trials),
        err2d_paper_px=mean_of_medians(paper.err2d, trials),
        err3d=mean_of_medians(strict.err3d, trials),
        err3d_paper=mean_of_medians(paper.err3d, trials),
    )


def convergence_steps(methods: Sequence[str]) -> int:
    """Triangulation calls of the non-convergence study per scenario and noise level."""
    return sum(m in methods for m in ITERATIVE) * (len(CONVERGENCE_FRAMES) + 1)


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
    level, frame, method) covers all trials x points. The iterative methods are run again on the
    same measurements for the non-convergence study: in the :func:`canonical_frame` (its ``v``
    from the scenario's own generator) and, in every frame of
    :data:`~tri_node.paper.settings.CONVERGENCE_FRAMES`, with the paper's kind of stopping
    tolerance.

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
    convergence: list[ConvergenceRow] = []
    planes: list[FramePlane] = []
    notes: list[str] = []
    for name in scenarios:
        rng = rngs[name]
        scene = build_scene(name, settings.points, rng)
        transforms = frame_transforms(scene.P0, scene.P1, scene.X, rng)
        noise = rng.standard_normal((settings.trials, 2, settings.points, 2))
        canonical, H_canonical = canonical_frame(scene.P0, scene.P1, rngs[f"canonical_{name}"])
        study: dict[str, tuple[Array, tuple[Array, Array] | None]] = {
            f: (transforms[f], None) for f in FRAMES
        }
        study["canonical"] = (H_canonical, canonical)
        for frame, H in (("projective", transforms["projective"]), ("canonical", H_canonical)):
            clearance = plane_clearance(H[3], scene.P0, scene.P1, scene.X)
            planes.append(FramePlane(name, frame, clearance))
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
            for method in (m for m in ITERATIVE if m in methods):
                for frame in CONVERGENCE_FRAMES:
                    H, cameras = study[frame]
                    runs = {}
                    for rule, rtol in (("strict", None), ("paper", CRITERIA["paper_rtol"])):
                        if rule == "strict" and (method, frame) in measured:
                            runs[rule] = measured[(method, frame)]
                            continue
                        advance(progress, f"{name} σ={sigma:g} {frame} {method} ({rule} stop)")
                        runs[rule] = measure(
                            scene.P0,
                            scene.P1,
                            H,
                            x0,
                            x1,
                            X_true,
                            method,
                            cameras=cameras,
                            iterative_rtol=rtol,
                        )
                    key = (name, frame, method, float(sigma))
                    convergence.append(
                        _convergence_row(key, runs["strict"], runs["paper"], settings.trials)
                    )
    return SyntheticResults(
        sigmas_px=tuple(float(s) for s in settings.sigmas_px),
        rows=tuple(rows),
        invariance=tuple(invariance),
        convergence=tuple(convergence),
        planes=tuple(planes),
        notes=tuple(notes),
    )
