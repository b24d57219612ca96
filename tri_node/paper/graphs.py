"""The figures of the report as a table: one :class:`GraphSpec` per PNG in :data:`GRAPHS`.

A row names the file, the title, the axes, the curves (:class:`Series`: which results, scene,
frame, method and column) and the caption; :func:`make_graphs` draws every row with
:mod:`tri_node.paper.plots`. Adding a graph is adding a row.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from tri_node.paper.plots import LineSpec, PlotSpec, save_bar_plot, save_line_plot
from tri_node.paper.real import RealResults
from tri_node.paper.settings import ITERATIVE, LABELS, PAPER_METHODS
from tri_node.paper.synthetic import SyntheticResults
from tri_node.paper.timing import TimingRow
from tri_node.triangulation import METHODS

__all__ = ["GRAPHS", "GraphSpec", "Series", "make_graphs"]

Array = NDArray[np.float64]

NOISE_AXIS = "noise σ (pixels per axis)"
AXIS_3D = "3D error (units; camera baseline = 1)"
AXIS_2D = "2D error (pixels, RMS over the two views)"
PROTOCOL_NOTE = "Mean over trials of the median over 50 points."
#: The frames of the graphs that compare two.
FRAME_PAIR = ("euclidean", "projective")


@dataclass(frozen=True)
class Series:
    """One curve of a graph: a column of the results over the noise levels.

    Attributes
    ----------
    method : str
        The method (or, in the timing graph, the timed case); also picks colour and marker.
    scenario : str
        Key of :data:`~tri_node.paper.settings.SCENARIOS` (synthetic graphs only).
    frame : str
        One of :data:`~tri_node.paper.settings.FRAMES` (synthetic graphs; for the
        non-convergence graphs one of :data:`~tri_node.paper.settings.CONVERGENCE_FRAMES`) or of
        :data:`~tri_node.paper.real.REAL_FRAMES` (the real-data graph).
    column : str
        Field of :class:`~tri_node.paper.synthetic.SyntheticRow`,
        :class:`~tri_node.paper.synthetic.ConvergenceRow` or :class:`~tri_node.paper.real.RealRow`
        drawn.
    suffix : str
        Appended to the method's label in the legend.
    dashed : bool
        Draw a dashed line.
    width : float
        Line width (points).
    off_scale : bool
        Leave this curve out of the vertical range of a graph with ``headroom``.
    """

    method: str
    scenario: str = "c1_near"
    frame: str = "euclidean"
    column: str = "err3d"
    suffix: str = ""
    dashed: bool = False
    width: float = 1.5
    off_scale: bool = False


@dataclass(frozen=True)
class GraphSpec:
    """One figure of the report.

    Attributes
    ----------
    file : str
        PNG file name in the output directory.
    title : str
        Figure title.
    ylabel : str
        Vertical axis label, with units.
    series : tuple of Series
        The curves (bars for ``source="timing"``), in legend order.
    caption : str
        Caption in the report.
    source : {"synthetic", "convergence", "real", "timing"}
        The results drawn: the section 6 runs, their non-convergence study, the real data
        (drawn only when it ran) or the section 8 timing (a bar chart of relative times next to
        the paper's).
    xlabel : str
        Horizontal axis label (line graphs).
    note : str
        Small text under the axes; empty for none.
    percent : bool
        Format the vertical axis as a percentage of 1.
    headroom : float or None
        When set, the vertical range is 0 to ``headroom`` times the largest finite value of the
        curves that are not ``off_scale``; those are clipped.
    """

    file: str
    title: str
    ylabel: str
    series: tuple[Series, ...]
    caption: str
    source: Literal["synthetic", "convergence", "real", "timing"] = "synthetic"
    xlabel: str = NOISE_AXIS
    note: str = PROTOCOL_NOTE
    percent: bool = False
    headroom: float | None = None


def _each(
    methods: Sequence[str],
    *,
    scenario: str = "c1_near",
    frame: str = "euclidean",
    column: str = "err3d",
) -> tuple[Series, ...]:
    """One plain curve per method."""
    return tuple(Series(m, scenario, frame, column) for m in methods)


def _euclidean_projective(
    methods: Sequence[tuple[str, float]], column: str, labels: tuple[str, str]
) -> tuple[Series, ...]:
    """Per (method, width): the near-point curve, Euclidean (solid) then projective (dashed).

    ``labels`` are the legend suffixes of the two frames.
    """
    return tuple(
        Series(m, "c1_near", frame, column, f" ({label})", dashed, width)
        for m, width in methods
        for frame, label, dashed in zip(FRAME_PAIR, labels, (False, True), strict=True)
    )


_EMPHASIS = ("polynomial", "midpoint")

#: Every figure of the report, in report order.
GRAPHS: tuple[GraphSpec, ...] = (
    GraphSpec(
        "graph1.png",
        "Graph 1. 3D error, Euclidean reconstruction (near points)",
        AXIS_3D,
        _each(METHODS),
        "Graph 1. 3D error, Euclidean frame, Configuration 1 near points: all methods.",
    ),
    GraphSpec(
        "graph2.png",
        "Graph 2. 3D error, Euclidean reconstruction (far points)",
        AXIS_3D,
        _each(METHODS, scenario="c1_far"),
        "Graph 2. 3D error, Euclidean frame, Configuration 1 far points: all methods.",
    ),
    GraphSpec(
        "graph3.png",
        "Graph 3. 2D error, Euclidean reconstruction (near points)",
        AXIS_2D,
        _each(METHODS, column="err2d_px"),
        "Graph 3. 2D error (RMS residual), Euclidean frame, near points: all methods.",
    ),
    GraphSpec(
        "graph4.png",
        "Graph 4. 2D error, Euclidean vs projective (near points)",
        AXIS_2D,
        _euclidean_projective(
            (("iterative_eigen", 2.0), ("polynomial", 1.0), ("iterative_ls", 1.0)),
            "err2d_converged_px",
            ("Euclidean", "projective"),
        ),
        "Graph 4. 2D error in the Euclidean (solid) and projective (dashed) frames, near "
        "points; rows where an iterative method did not converge are ignored.",
        note=PROTOCOL_NOTE + " Non-converged rows ignored.",
    ),
    GraphSpec(
        "graph5.png",
        "Graph 5. 2D error, projective reconstruction (near points)",
        AXIS_2D,
        _each(
            ("poly_abs", "polynomial", "iterative_eigen", "iterative_ls", "lindstrom"),
            frame="projective",
            column="err2d_px",
        ),
        "Graph 5. 2D error, projective frame, near points: the good performers.",
    ),
    GraphSpec(
        "graph6.png",
        "Graph 6. 2D error, projective reconstruction (near points), continued",
        AXIS_2D,
        _each(
            ("poly_abs", "linear_eigen", "linear_ls", "midpoint"),
            frame="projective",
            column="err2d_px",
        ),
        "Graph 6. 2D error, projective frame, near points: Poly-Abs (reference) and the bad "
        "performers.",
    ),
    GraphSpec(
        "graph7.png",
        "Graph 7. 3D error, projective reconstruction (near points)",
        AXIS_3D,
        (
            *_each([m for m in METHODS if m != "midpoint"], frame="projective"),
            Series("midpoint", frame="projective", suffix=" (off scale)", off_scale=True),
        ),
        "Graph 7. 3D error, projective frame, near points: all methods (Midpoint clipped).",
        headroom=1.5,
    ),
    GraphSpec(
        "graph8.png",
        "Graph 8. Affine invariance: 3D error (near points)",
        AXIS_3D,
        (
            Series("iterative_eigen", suffix=" (Euclidean)"),
            Series("iterative_ls", suffix=" (Euclidean)"),
            Series("iterative_ls", frame="affine", suffix=" (affine)", dashed=True),
            Series("iterative_eigen", frame="affine", suffix=" (affine)", dashed=True),
        ),
        "Graph 8. 3D error in the Euclidean (solid) and affine (dashed) frames for the two "
        "iterative methods, near points.",
        note=PROTOCOL_NOTE + " Polynomial fallback used where not converged.",
    ),
    GraphSpec(
        "graph9.png",
        "Graph 9. Real data (Middlebury Motorcycle), projective frame",
        "3D error (metres, Euclidean frame)",
        tuple(
            Series(
                m,
                frame="projective",
                column="err3d_mean",
                dashed=m not in _EMPHASIS,
                width=2.0 if m in _EMPHASIS else 1.0,
            )
            for m in METHODS
        ),
        "Graph 9. Mean 3D error on the Middlebury Motorcycle matches, triangulated in a "
        "projective frame and measured in the Euclidean frame.",
        source="real",
        note="Mean over all points of all runs.",
    ),
    *(
        GraphSpec(
            f"config2_{frame}.png",
            f"Configuration 2: 3D error, {frame} frame",
            AXIS_3D,
            _each(METHODS, scenario="c2", frame=frame),
            f"Supplementary: 3D error, {frame} frame, Configuration 2 (aerial).",
        )
        for frame in FRAME_PAIR
    ),
    GraphSpec(
        "nonconvergence.png",
        "Non-convergence in the projective frame (near points)",
        "rows not converged in 10 iterations",
        tuple(
            Series(m, frame="projective", column=column, suffix=suffix, dashed=dashed)
            for m in ITERATIVE
            for column, suffix, dashed in (
                ("nonconverged_rate_paper", " (stop at 1e-3)", False),
                ("nonconverged_rate", " (stop at 1e-10)", True),
            )
        ),
        "Non-convergence rate of Iterative-Eigen and Iterative-LS in the projective frame, near "
        "points: stopping as the paper does, when the weights' ratio changes by at most 1e-3 "
        "(solid), and by the core's rule, 1e-10 (dashed).",
        source="convergence",
        note="",
        percent=True,
    ),
    GraphSpec(
        "nonconvergence_frames.png",
        "Non-convergence: projective vs canonical frame of F (near points)",
        "rows not converged in 10 iterations",
        tuple(
            Series(m, frame=frame, column="nonconverged_rate_paper", suffix=suffix, dashed=dashed)
            for m in ITERATIVE
            for frame, suffix, dashed in (
                ("projective", " (projective)", False),
                ("canonical", " (canonical of F)", True),
            )
        ),
        "Non-convergence rate (stop at 1e-3) of the iterative methods in the projective frame "
        "(solid, plane at infinity 2x the scene's extent away) and in the canonical frame of F "
        "(dashed, random v), near points.",
        source="convergence",
        note="",
        percent=True,
    ),
    GraphSpec(
        "timing.png",
        "Relative times (1 = fastest of the paper's seven methods)",
        "time relative to the fastest (1 = fastest, log scale)",
        tuple(Series(m) for m in METHODS if m in PAPER_METHODS),
        "Relative times of the paper's seven methods: this run and section 8.",
        source="timing",
    ),
)


def _line(series: Series, x: Array, y: Array) -> LineSpec:
    return LineSpec(
        f"{LABELS[series.method]}{series.suffix}", x, y, series.method, series.dashed, series.width
    )


def draw(
    spec: GraphSpec,
    out: Path,
    *,
    syn: SyntheticResults,
    real: RealResults | None,
    timing: Sequence[TimingRow],
) -> bool:
    """Draw one figure of :data:`GRAPHS` into ``out / spec.file``.

    Parameters
    ----------
    spec : GraphSpec
        The figure.
    out : pathlib.Path
        Output directory (must exist).
    syn, real, timing : results
        The run's results; ``real`` may be None or skipped.

    Returns
    -------
    bool
        Whether the figure was written (a real-data figure is not when that part was skipped).
    """
    if spec.source == "timing":
        by_case = {t.case: t for t in timing}
        rows = [by_case[s.method] for s in spec.series if s.method in by_case]
        save_bar_plot(
            out / spec.file,
            spec.title,
            [LABELS[t.case] for t in rows],
            [t.relative_paper_set for t in rows],
            [t.paper_relative for t in rows],
            ylabel=spec.ylabel,
        )
        return True
    if spec.source == "real":
        if real is None or real.skipped:
            return False
        x = real.sigmas
        curves = [real.curve(s.method, s.column, s.frame) for s in spec.series]
    elif spec.source == "convergence":
        x = syn.sigmas
        curves = [
            syn.convergence_curve(s.scenario, s.frame, s.method, s.column) for s in spec.series
        ]
    else:
        x = syn.sigmas
        curves = [syn.curve(s.scenario, s.frame, s.method, s.column) for s in spec.series]
    ylim = None
    if spec.headroom is not None:
        top = max(
            float(np.nanmax(np.where(np.isfinite(c), c, np.nan)))
            for s, c in zip(spec.series, curves, strict=True)
            if not s.off_scale
        )
        ylim = (0.0, spec.headroom * top)
    plot = PlotSpec(
        spec.title,
        spec.xlabel,
        spec.ylabel,
        tuple(_line(s, x, c) for s, c in zip(spec.series, curves, strict=True)),
        ylim=ylim,
        note=spec.note,
        percent=spec.percent,
    )
    save_line_plot(out / spec.file, plot)
    return True


def make_graphs(
    syn: SyntheticResults, real: RealResults | None, timing: Sequence[TimingRow], out: Path
) -> list[tuple[str, str]]:
    """Draw every figure of :data:`GRAPHS` into ``out``.

    Returns
    -------
    list of (str, str)
        ``(file name, caption)`` of every figure written, in report order.
    """
    return [
        (spec.file, spec.caption)
        for spec in GRAPHS
        if draw(spec, out, syn=syn, real=real, timing=timing)
    ]
