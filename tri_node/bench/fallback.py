"""``tri_node bench fallback``: how often the Polynomial fast path gives way to the full root set.

It prints, for the paper's configurations and ordinary stereo, the share
of matches whose fast stationary point could not be proved globally optimal (they are solved
from all six roots instead, exactly as well, but more slowly), and the share of matches where
Lindstrom's two iterations did not reach a stationary point (or had no real step) and were
handed to the Polynomial method. These are counts, not timings: they do not depend on the
machine.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

import numpy as np

from tri_node.bench.common import parse_count
from tri_node.data import scenes
from tri_node.triangulation import fundamental_from_projections, triangulate
from tri_node.triangulation.records import certified_rows

__all__ = ["SIGMAS", "fallback_table", "main"]

SIGMAS = (0.5, 1.0, 2.0, 5.0, 10.0)


def _scene_makers(n: int) -> dict[str, Callable[[np.random.Generator, float], scenes.Scene]]:
    return {
        "Configuration 1, near (0.15)": lambda rng, s: scenes.configuration_1(
            rng, n=n, distance=0.15, sigma=s
        ),
        "Configuration 1, far (0.55)": lambda rng, s: scenes.configuration_1(
            rng, n=n, distance=0.55, sigma=s
        ),
        "Configuration 2": lambda rng, s: scenes.configuration_2(rng, n=n, sigma=s),
        "random pose": lambda rng, s: scenes.random_pose(rng, n=n, sigma=s),
        "rectified": lambda rng, s: scenes.rectified(rng, n=n, sigma=s),
    }


def fallback_table(*, n: int = 20_000, seed: int = 0) -> str:
    """Markdown table of fallback shares (percent of matches) per scene and noise level.

    Parameters
    ----------
    n : int
        Matches per scene and noise level.
    seed : int
        Seed of the scenes.

    Returns
    -------
    str
        The table, one row per scene and method, one column per noise level (pixels).
    """
    header = "| scene | path | " + " | ".join(f"σ = {s:g} px" for s in SIGMAS) + " |"
    rule = "|---|---|" + "---:|" * len(SIGMAS)
    lines = [header, rule]
    for name, make in _scene_makers(n).items():
        roots, lind = [], []
        for k, sigma in enumerate(SIGMAS):
            sc = make(np.random.default_rng([seed, k]), sigma)
            ok, certified = certified_rows(fundamental_from_projections(sc.P0, sc.P1), sc.x0, sc.x1)
            roots.append(100.0 * float(np.mean(~certified[ok])))
            res = triangulate(sc.P0, sc.P1, sc.x0, sc.x1, method="lindstrom")
            lind.append(100.0 * float(np.mean(~res.converged)))
        lines.append(
            f"| {name} | polynomial: full root set | "
            + " | ".join(f"{v:.2f} %" for v in roots)
            + " |"
        )
        lines.append(
            f"| {name} | lindstrom: handed to polynomial | "
            + " | ".join(f"{v:.2f} %" for v in lind)
            + " |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str]) -> int:
    """Run ``tri_node bench fallback``, print the table and return 0.

    ``argv`` holds the arguments after ``tri_node bench fallback``; a usage error raises
    ``SystemExit`` (status 2), as argparse does.
    """
    parser = argparse.ArgumentParser(
        prog="tri_node bench fallback",
        description="Share of matches whose fast stationary point is not certified (solved "
        "from all roots instead) and of Lindstrom rows handed to the Polynomial method, per "
        "scene and noise.",
    )
    parser.add_argument(
        "--points", type=parse_count, default=20_000, help="matches per case (default 20000)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the scenes (default 0)")
    args = parser.parse_args(list(argv))
    print(fallback_table(n=args.points, seed=args.seed))
    sys.stdout.flush()
    return 0
