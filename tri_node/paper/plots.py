"""Line and bar plots for ``tri_node experiments``: one PNG per graph, curves labelled by method.

The only module of :mod:`tri_node.paper` that uses matplotlib, so that the protocol and the
claims do not depend on it; it only turns numbers into pictures (which numbers go in which
graph is the table of :mod:`tri_node.paper.graphs`). The Agg backend is selected on first use,
so no display is needed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["LineSpec", "PlotSpec", "save_bar_plot", "save_line_plot"]

#: One colour and marker per method, the same in every graph.
STYLE: dict[str, tuple[str, str]] = {
    "polynomial": ("tab:blue", "o"),
    "poly_abs": ("tab:cyan", "s"),
    "linear_eigen": ("tab:orange", "v"),
    "linear_ls": ("tab:red", "^"),
    "iterative_eigen": ("tab:green", "D"),
    "iterative_ls": ("tab:olive", "P"),
    "midpoint": ("tab:purple", "X"),
    "lindstrom": ("tab:gray", "."),
    "opencv_optimal": ("black", "*"),
    "opencv_linear": ("dimgray", "*"),
}


@dataclass(frozen=True)
class LineSpec:
    """One curve of a graph.

    Attributes
    ----------
    label : str
        Legend text.
    x : ndarray, shape (K,)
        Abscissae (noise level, pixels).
    y : ndarray, shape (K,)
        Ordinates (pixels for 2D error, world units for 3D error, or a rate); ``inf`` and NaN
        are not drawn.
    key : str
        Method name choosing the colour and marker (see :data:`STYLE`).
    dashed : bool
        Draw a dashed line (used for the transformed-frame curve of a pair).
    width : float
        Line width in points.
    """

    label: str
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    key: str
    dashed: bool = False
    width: float = 1.5


@dataclass(frozen=True)
class PlotSpec:
    """A whole graph: title, axes and curves.

    Attributes
    ----------
    title : str
        Figure title (e.g. ``"Graph 1. 3D error, Euclidean (near points)"``).
    xlabel, ylabel : str
        Axis labels, with units.
    lines : tuple of LineSpec
        The curves, in legend order.
    ylim : tuple of float, optional
        Fixed vertical range; curves beyond it are clipped ("off scale").
    note : str
        Small text under the axes (protocol reminder); empty for none.
    percent : bool
        Format the vertical axis as a percentage of 1.
    """

    title: str
    xlabel: str
    ylabel: str
    lines: tuple[LineSpec, ...]
    ylim: tuple[float, float] | None = None
    note: str = ""
    percent: bool = False


def _use_agg() -> None:
    """Select the Agg backend (no display needed) before pyplot is imported."""
    import matplotlib

    matplotlib.use("Agg")


def save_line_plot(path: Path, spec: PlotSpec, *, dpi: int = 90) -> None:
    """Draw ``spec`` and write it as a PNG.

    Parameters
    ----------
    path : pathlib.Path
        Output file (``.png``); its directory must exist.
    spec : PlotSpec
        The graph.
    dpi : int, optional
        Resolution (dots per inch) of the 6.4 x 4.6 inch figure; the default keeps files well
        under 150 KB.
    """
    _use_agg()
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.6), dpi=dpi)
    try:
        for line in spec.lines:
            colour, marker = STYLE.get(line.key, ("black", "."))
            y = np.where(np.isfinite(line.y), line.y, np.nan)
            ax.plot(
                line.x,
                y,
                color=colour,
                marker=marker,
                markersize=4,
                linewidth=line.width,
                linestyle="--" if line.dashed else "-",
                label=line.label,
            )
        ax.set_title(spec.title, fontsize=10)
        ax.set_xlabel(spec.xlabel)
        ax.set_ylabel(spec.ylabel)
        if spec.ylim is not None:
            ax.set_ylim(*spec.ylim)
        else:
            ax.set_ylim(bottom=0.0)
        if spec.percent:
            from matplotlib.ticker import PercentFormatter

            ax.yaxis.set_major_formatter(PercentFormatter(1.0))
        ax.set_xlim(left=0.0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
        if spec.note:
            fig.text(0.01, 0.01, spec.note, fontsize=7, color="dimgray")
        fig.tight_layout(rect=(0.0, 0.03 if spec.note else 0.0, 1.0, 1.0))
        fig.savefig(path, dpi=dpi)
    finally:
        plt.close(fig)


def save_bar_plot(
    path: Path,
    title: str,
    labels: Sequence[str],
    ours: Sequence[float],
    paper: Sequence[float],
    *,
    ylabel: str = "time relative to the fastest (1 = fastest, log scale)",
    dpi: int = 90,
) -> None:
    """Bar chart of relative times: this run next to the paper's table (section 8).

    Parameters
    ----------
    path : pathlib.Path
        Output PNG.
    title : str
        Figure title.
    labels : sequence of str
        One label per case.
    ours : sequence of float
        Relative time of each case in this run (1 = the fastest); NaN for none.
    paper : sequence of float
        The paper's relative time of each case (NaN where the paper has no entry).
    ylabel : str, optional
        Vertical axis label.
    dpi : int, optional
        Resolution.
    """
    _use_agg()
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.6), dpi=dpi)
    try:
        pos = np.arange(len(labels))
        ax.bar(pos - 0.2, ours, width=0.4, label="this run", color="tab:blue")
        ax.bar(pos + 0.2, paper, width=0.4, label="paper (section 8)", color="tab:orange")
        ax.set_xticks(pos, list(labels), rotation=35, ha="right", fontsize=8)
        ax.set_yscale("log")
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(path, dpi=dpi)
    finally:
        plt.close(fig)
