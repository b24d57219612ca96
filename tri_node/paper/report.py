"""The outputs of ``tri_node experiments``: the result CSVs and the Markdown report.

The report keeps the hand-written text between :data:`DISCUSSION_BEGIN` and
:data:`DISCUSSION_END` of the file it replaces.
"""

from __future__ import annotations

import csv
import math
import os
import platform
from collections.abc import Iterable, Sequence
from dataclasses import fields
from pathlib import Path

import numpy as np

from tri_node.paper.claims import Claim
from tri_node.paper.real import RealResults
from tri_node.paper.settings import (
    CRITERIA,
    FRAMES,
    ITERATIVE,
    LABELS,
    PAPER_METHODS,
    PLANE_FACTOR,
    SCENARIOS,
    Settings,
)
from tri_node.paper.synthetic import SyntheticResults
from tri_node.paper.timing import TimingRow
from tri_node.triangulation import METHODS

__all__ = [
    "DISCUSSION_BEGIN",
    "DISCUSSION_END",
    "write_csv",
    "write_report",
    "write_timing_csv",
]

DISCUSSION_BEGIN = "<!-- BEGIN DISCUSSION: hand-written, kept when the report is regenerated -->"
DISCUSSION_END = "<!-- END DISCUSSION -->"


def _cell(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.9g}"
    return str(value)


def _write_table(path: Path, header: Sequence[str], rows: Iterable[Iterable[object]]) -> None:
    """Write a header and rows as CSV; an empty file when there is no header."""
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        if header:
            writer.writerow(header)
        for row in rows:
            writer.writerow([_cell(v) for v in row])


def write_csv(path: Path, rows: Sequence[object]) -> None:
    """Write dataclass instances as CSV (one column per field; floats to 9 digits)."""
    names = [f.name for f in fields(rows[0])] if rows else []  # type: ignore[arg-type]
    _write_table(path, names, ([getattr(row, n) for n in names] for row in rows))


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
    _write_table(path, list(rows[0]) if rows else [], (row.values() for row in rows))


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

    def per_method(scenario: str, frame: str, column: str) -> str:
        # The paper's seven methods side by side, one column of one scene and frame.
        return _curve_table(syn, scenario, [(L[m], frame, m, column) for m in PAPER_METHODS]) + "\n"

    def per_frame(scenario: str, methods: Sequence[str], frames: Sequence[str], column: str) -> str:
        # Each method in each frame, headed by the method and the frame's initial (E, A, P).
        series = [(f"{L[m]} {f[0].upper()}", f, m, column) for m in methods for f in frames]
        return _curve_table(syn, scenario, series) + "\n"

    near = "c1_near"
    md.append("## Graphs 1-3: Euclidean frame\n")
    fig("graph1.png")
    md.append(per_method(near, "euclidean", "err3d"))
    fig("graph2.png")
    md.append(per_method("c1_far", "euclidean", "err3d"))
    fig("graph3.png")
    md.append(per_method(near, "euclidean", "err2d_px"))
    md.append(
        "Mean distance instead of RMS (`err2d_l1_px`), the measure Poly-Abs minimises:\n\n"
        + per_method(near, "euclidean", "err2d_l1_px")
    )
    md.append("## Graph 4: projective invariance\n")
    fig("graph4.png")
    md.append(
        per_frame(
            near,
            ("polynomial", "iterative_eigen", "iterative_ls"),
            ("euclidean", "projective"),
            "err2d_converged_px",
        )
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
    md.append(per_method(near, "projective", "err2d_px"))
    fig("graph7.png")
    md.append(per_method(near, "projective", "err3d"))
    md.append("## Graph 8: affine invariance\n")
    fig("graph8.png")
    md.append(per_frame(near, ITERATIVE, ("euclidean", "affine"), "err3d"))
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
    md.append(per_frame("c2", PAPER_METHODS, ("euclidean", "projective"), "err3d"))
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
