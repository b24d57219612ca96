"""The outputs of ``tri_node experiments``: the result CSVs and the Markdown report.

The report keeps the hand-written text between :data:`DISCUSSION_BEGIN` and
:data:`DISCUSSION_END` of the file it replaces.
"""

from __future__ import annotations

import csv
import math
import os
import platform
from collections.abc import Callable, Iterable, Sequence
from dataclasses import fields
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tri_node.paper.claims import HIGH_NOISE_PX, Claim, sci
from tri_node.paper.measure import PlaneClearance
from tri_node.paper.real import RealResults
from tri_node.paper.settings import (
    CONVERGENCE_FRAMES,
    CRITERIA,
    ITERATIVE,
    LABELS,
    PAPER_METHODS,
    PLANE_CLEARANCE,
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

Array = NDArray[np.float64]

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


#: The noise levels (pixels) the report's tables show; the CSVs have every level.
TABLE_SIGMAS = (1.0, 2.0, 5.0, 10.0)


def _sigma_table(
    sigmas: Sequence[float],
    columns: Sequence[tuple[str, Array]],
    *,
    pick: Sequence[float] = TABLE_SIGMAS,
    fmt: Callable[[float], str] = lambda v: _num(v),
) -> str:
    """Table of the noise levels in ``pick`` (rows) against ``columns`` (label, values)."""
    index = [i for i, s in enumerate(sigmas) if s in pick]
    rows = [[f"{sigmas[i]:g}"] + [fmt(float(v[i])) for _, v in columns] for i in index]
    return _table(["σ (px)", *[label for label, _ in columns]], rows)


def _curve_table(
    syn: SyntheticResults, scenario: str, series: Sequence[tuple[str, str, str, str]]
) -> str:
    """Table of selected noise levels (rows) against series (label, frame, method, column)."""
    columns = [
        (label, syn.curve(scenario, frame, method, col)) for label, frame, method, col in series
    ]
    return _sigma_table(syn.sigmas_px, columns)


def _plane_row(scene: str, frame: str, p: PlaneClearance, unit: str) -> list[str]:
    """One row of the table of planes at infinity: distances in ``unit``."""
    side = "both sides" if p.points_min < 0 < p.points_max else "camera 0's side"
    if p.points_max < 0:
        side = "far side"
    u = f" {unit}" if unit else ""
    return [
        scene,
        frame,
        f"{p.camera_0:.3g}{u}",
        f"{p.camera_1:.3g}{u}",
        f"{p.points_nearest:.3g}{u}",
        f"{p.points_min:.3g} to {p.points_max:.3g}{u} ({side})",
    ]


PLANE_HEADER = (
    "scene",
    "frame",
    "camera 0",
    "camera 1",
    "nearest point",
    "points (signed distance)",
)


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
    close = CRITERIA["close_ratio"]
    md.append(
        "Each claim of the paper is decided by the run itself, by a criterion fixed from the "
        'paper\'s wording before any result was seen: "almost equally" / "almost the same" / '
        f'"almost indistinguishable" = within {close}x (max/min); "close to the Polynomial '
        f'method" / "almost as good" = no worse than {close}x Polynomial (one-sided); "far" = '
        f'at least {CRITERIA["far_ratio"]:g}x; "exactly invariant" = curves differ by less '
        f'than {CRITERIA["exact_rtol"]:g} (relative); "off scale" = more than '
        f'{CRITERIA["off_scale_ratio"]:g}x the Polynomial method; "clearly better" = at least '
        f'{CRITERIA["clear_ratio"]:g}x; "about 1 %, perhaps 5 %" = between '
        f"{CRITERIA['nonconv_low']:.1%} and {CRITERIA['nonconv_high']:.0%}; an iterative "
        'method has converged, as section 5.2 stops ("when the change in the weights is '
        'small"), when the ratio of its two weights changes by at most '
        f"{sci(CRITERIA['paper_rtol'])} within 10 iterations (the core's own rule, 1e-10, is "
        "reported beside it). Comparisons use every noise level above 0. Configuration 1 "
        "near points unless stated.\n"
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
        f"{PLANE_FACTOR:g} x the scene's extent (the largest distance from camera 0 to a point "
        "or to camera 1) from camera 0, hence at least "
        f"{PLANE_CLEARANCE:g} x the extent from every point and camera. The methods see the "
        "cameras P H^-1; their points are mapped back with H^-1 before the 3D error is "
        "measured. The non-convergence study adds a fourth frame, the canonical pair "
        "(I | 0), ([e1]x F + e1 v^T | e1) of the cameras' unit-norm F with v drawn from "
        "N(0, 1): a projective reconstruction from F when nothing chooses where its plane at "
        "infinity falls. Where the two projective frames put that plane (units):\n\n"
        + _table(
            PLANE_HEADER,
            (
                _plane_row(scenario, f, syn.plane(scenario, f), "")
                for scenario in SCENARIOS
                for f in ("projective", "canonical")
                if any(p.scenario == scenario and p.frame == f for p in syn.planes)
            ),
        )
        + "\n\n"
        "- 2D error: RMS over the two views of the distance between the measured (noisy) "
        "pixels and the reprojection of the triangulated point, i.e. "
        "`Triangulation.reprojection_error`, which is sqrt(cost (2) / 2) - the paper's 2D "
        "residual. The CSV also has the mean distance (`err2d_l1_px`, what Poly-Abs minimises). "
        "3D error: distance to the true point, in units (Configuration 1's baseline is 1). A "
        "row with no finite point counts as an infinite error. Each data point is the mean "
        "over trials of the median over the 50 points.\n"
        "- Iterative methods: the core stops after 10 re-weightings and answers the rows that "
        "did not converge with the Polynomial method (section 5.2), flagging them; a row has "
        "converged when the ratio of its two weights changed by at most 1e-10 (relative) from "
        "one iteration to the next. The graphs use those answers, except Graph 4, which "
        "ignores the rows that did not converge in some frame, as the paper's does. The "
        "non-convergence study (and claim 9) runs the iterative methods again with the "
        f"paper's kind of rule, {sci(CRITERIA['paper_rtol'])} within the same 10 iterations "
        "(`triangulate(..., iterative_rtol=...)`).\n"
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
    fig("nonconvergence_frames.png")
    md.append(
        "Fraction of rows not converged in 10 iterations, per frame (E Euclidean, A affine, "
        "P projective, C canonical of F), under the paper's kind of stop "
        f"({sci(CRITERIA['paper_rtol'])}) and the core's (1e-10); the last row is the mean "
        "over the noise levels above 2 px (claim 9):\n"
    )
    for scenario in SCENARIOS:
        if not any(r.scenario == scenario for r in syn.convergence):
            continue
        for column, rule in (
            ("nonconverged_rate_paper", f"stop at {sci(CRITERIA['paper_rtol'])}"),
            ("nonconverged_rate", "stop at 1e-10"),
        ):
            md.append(f"{SCENARIOS[scenario][0]}, {rule}:\n")
            columns = [
                (f"{L[m]} {f[0].upper()}", syn.convergence_curve(scenario, f, m, column))
                for m in ITERATIVE
                for f in CONVERGENCE_FRAMES
            ]
            above = syn.sigmas > 2.0
            mean_row = ["mean σ > 2"] + [
                f"{float(np.mean(v[above])):.4g}" if above.any() else "-" for _, v in columns
            ]
            md.append(_sigma_table(syn.sigmas_px, columns) + "\n| " + " | ".join(mean_row) + " |\n")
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
        if real.frame is not None:
            fr = real.frame
            n_, d_ = np.array(fr.clearance.plane[:3]), fr.clearance.plane[3]
            md.append(
                "The projective frame is the canonical pair (I | 0), ([e1]x F + e1 v^T | e1) of "
                "the eight-point F, with v = ("
                + ", ".join(f"{x:.4g}" for x in fr.v)
                + ") chosen so that the plane it sends to infinity is drawn as in the synthetic "
                f"protocol ({PLANE_FACTOR:g} x the scene's extent of "
                f"{fr.required / PLANE_CLEARANCE:.3g} m from camera 0, random normal): the plane "
                "n . X + d = 0 with n = ("
                + ", ".join(f"{x:.3f}" for x in n_)
                + f"), d = {d_:.3g} m. It must keep at least {fr.required:.3g} m "
                f"({PLANE_CLEARANCE:g} x the extent) from every point and camera centre; it "
                f"is at {fr.clearance.clearance:.3g} m from the nearest:\n\n"
                + _table(PLANE_HEADER, [_plane_row("real data", "projective", fr.clearance, "m")])
                + "\n"
            )
        fig("graph9.png")

        def real_table(column: str, frame: str) -> str:
            cols = [(L[m], real.curve(m, column, frame)) for m in METHODS]
            return _sigma_table(list(real.sigmas), cols) + "\n"

        md.append(
            "Mean 3D error (the graph), projective frame:\n\n"
            + real_table("err3d_mean", "projective")
        )
        md.append(
            "Median 3D error, projective frame:\n\n" + real_table("err3d_median", "projective")
        )
        near4 = ("linear_ls", "linear_eigen", "iterative_ls", "iterative_eigen")
        ratios = []
        for m in near4:
            for col in ("err3d_mean", "err3d_median"):
                ratios.append(
                    (
                        f"{L[m]} {col.split('_')[1]}",
                        real.curve(m, col) / real.curve("polynomial", col),
                    )
                )
        high = [float(s) for s in real.sigmas if s >= HIGH_NOISE_PX]
        md.append(
            f"Ratio to Polynomial at high noise (σ >= {HIGH_NOISE_PX:g} px), mean and median, "
            "projective frame (claim 8b):\n\n"
            + _sigma_table(list(real.sigmas), ratios, pick=high, fmt=lambda v: f"{v:.3f}")
            + "\n"
        )
        md.append(
            "The same measurements triangulated with the bag's cameras (Euclidean frame), mean "
            "3D error:\n\n" + real_table("err3d_mean", "euclidean")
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
        "level), `invariance.csv` (point-wise frame comparisons), `convergence.csv` (the "
        "iterative methods per scene, frame and noise level under both stopping rules), "
        "`timing.csv`, `real.csv` (Graph 9 and the Euclidean-frame comparison; absent when "
        "skipped), `claims.csv` and the PNG figures.\n"
    )
    md.append("## Discussion\n")
    md.append(DISCUSSION_BEGIN + "\n" + _preserved_discussion(report) + "\n" + DISCUSSION_END)
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text("\n".join(md) + "\n")
