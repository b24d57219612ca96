"""The experiments of Hartley & Sturm (1997), reproduced (``tri_node experiments``).

:mod:`~tri_node.paper.settings` fixes the protocol (scenes, frames, noise levels, criteria);
:func:`run_synthetic`, :func:`run_real` and :func:`run_timing` run sections 6, 7 and 8;
:func:`evaluate_claims` decides the paper's claims; :mod:`~tri_node.paper.graphs` (the table of
figures), :mod:`~tri_node.paper.report` (CSVs and Markdown) and
:mod:`~tri_node.paper.experiments` (the command line, ``main``; not imported here, so that
``python -m tri_node.paper.experiments`` runs it cleanly) write the outputs.
"""

from __future__ import annotations

from tri_node.paper.claims import Claim, evaluate_claims
from tri_node.paper.graphs import GRAPHS, GraphSpec, Series, make_graphs
from tri_node.paper.measure import (
    PlaneClearance,
    PointErrors,
    frame_transforms,
    mean_of_medians,
    measure,
    plane_clearance,
)
from tri_node.paper.progress import Progress
from tri_node.paper.projective import (
    canonical_cameras,
    canonical_v,
    eight_point,
    fit_homography_3d,
    frame_change,
)
from tri_node.paper.real import (
    REAL_FRAMES,
    RealData,
    RealDataError,
    RealFrame,
    RealResults,
    RealRow,
    find_real_bag,
    load_real_matches,
    real_frame,
    run_real,
)
from tri_node.paper.report import DISCUSSION_BEGIN, DISCUSSION_END, write_report
from tri_node.paper.settings import (
    CONVERGENCE_FRAMES,
    CRITERIA,
    FRAMES,
    OPENCV_CASES,
    PAPER_METHODS,
    PAPER_RELATIVE_TIMES,
    PLANE_CLEARANCE,
    PLANE_FACTOR,
    SCENARIOS,
    Settings,
)
from tri_node.paper.synthetic import (
    ConvergenceRow,
    FramePlane,
    InvarianceRow,
    SyntheticResults,
    SyntheticRow,
    canonical_frame,
    convergence_steps,
    run_synthetic,
)
from tri_node.paper.timing import TimingRow, rank_correlation, run_timing

__all__ = [
    "CONVERGENCE_FRAMES",
    "CRITERIA",
    "DISCUSSION_BEGIN",
    "DISCUSSION_END",
    "FRAMES",
    "GRAPHS",
    "OPENCV_CASES",
    "PAPER_METHODS",
    "PAPER_RELATIVE_TIMES",
    "PLANE_CLEARANCE",
    "PLANE_FACTOR",
    "REAL_FRAMES",
    "SCENARIOS",
    "Claim",
    "ConvergenceRow",
    "FramePlane",
    "GraphSpec",
    "InvarianceRow",
    "PlaneClearance",
    "PointErrors",
    "Progress",
    "RealData",
    "RealDataError",
    "RealFrame",
    "RealResults",
    "RealRow",
    "Series",
    "Settings",
    "SyntheticResults",
    "SyntheticRow",
    "TimingRow",
    "canonical_cameras",
    "canonical_frame",
    "canonical_v",
    "convergence_steps",
    "eight_point",
    "evaluate_claims",
    "find_real_bag",
    "fit_homography_3d",
    "frame_change",
    "frame_transforms",
    "load_real_matches",
    "make_graphs",
    "mean_of_medians",
    "measure",
    "plane_clearance",
    "rank_correlation",
    "real_frame",
    "run_real",
    "run_synthetic",
    "run_timing",
    "write_report",
]
