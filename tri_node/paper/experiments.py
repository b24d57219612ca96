"""``tri_node experiments``: rerun the evaluation of Hartley & Sturm (CVIU 1997, sections 6-8).

The command runs the protocol of :mod:`tri_node.paper.settings` -- the synthetic scenes in three
frames (:mod:`~tri_node.paper.synthetic`), the Middlebury Motorcycle matches of ``bags/``
(:mod:`~tri_node.paper.real`) and the timing (:mod:`~tri_node.paper.timing`) -- decides the
paper's claims (:mod:`~tri_node.paper.claims`) and writes the PNG graphs
(:mod:`~tri_node.paper.graphs`), the CSV tables and the Markdown report
(:mod:`~tri_node.paper.report`), whose claims table marks each claim PASS or FAIL.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from tri_node.paper.claims import evaluate_claims
from tri_node.paper.graphs import make_graphs
from tri_node.paper.progress import Progress
from tri_node.paper.real import (
    REAL_FRAMES,
    TOPIC_GROUND_TRUTH,
    TOPIC_MATCHES,
    RealData,
    RealDataError,
    RealResults,
    default_bags_dir,
    find_real_bag,
    load_real_matches,
    run_real,
)
from tri_node.paper.report import write_csv, write_report, write_timing_csv
from tri_node.paper.settings import DEFAULT_SEED, FRAMES, OPENCV_CASES, SCENARIOS, Settings
from tri_node.paper.synthetic import convergence_steps, run_synthetic
from tri_node.paper.timing import run_timing
from tri_node.triangulation import METHODS

__all__ = ["main"]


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

    steps = len(FRAMES) * len(METHODS) + convergence_steps(METHODS)
    n_syn = len(SCENARIOS) * len(settings.sigmas_px) * steps
    n_real = len(settings.sigmas_px) * len(METHODS) * len(REAL_FRAMES) if data is not None else 0
    n_time = (len(METHODS) + len(OPENCV_CASES)) * (1 + settings.timing_repeats)
    progress = Progress(n_syn + n_real + n_time, enabled=not args.no_progress)
    start = time.perf_counter()
    load_start = os.getloadavg()[0]
    syn = run_synthetic(settings, progress=progress)
    real = RealResults(source=source, skipped=skipped)
    if data is not None:
        try:
            real = run_real(data, settings, progress=progress)
        except RealDataError as err:
            real = RealResults(source=source, skipped=f"skipped: {err}")
    load_timing = os.getloadavg()[0]
    timing = run_timing(settings, progress=progress)
    progress.close()
    claims = evaluate_claims(syn, timing, real)

    write_csv(out / "synthetic.csv", syn.rows)
    write_csv(out / "invariance.csv", syn.invariance)
    write_csv(out / "convergence.csv", syn.convergence)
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
