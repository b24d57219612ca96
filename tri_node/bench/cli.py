"""``tri_node bench SUITE``: the benchmark suites, one module each, loaded by name.

Every suite module exposes ``main(argv) -> int`` for the arguments after its name (raising
argparse's ``SystemExit`` for a usage error or ``--help``, which becomes the exit status) and
is imported only when it runs. Before that import, and so before numpy loads its BLAS, the thread
counts of :data:`THREAD_VARS` are set to 1 (unless numpy is already loaded): the core's figures
are single-core, and the other suites' processes share the machine with what they measure.
This module imports nothing heavy.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from tri_node.cli import BLAS_THREAD_VARS

__all__ = ["SUITES", "THREAD_VARS", "limit_threads", "main", "threads_limited"]

#: The BLAS libraries' thread counts, and ``TRI_NODE_THREADS``: the core's compiled kernels,
#: which split calls of 32,768 rows or more over threads by default, stay on one core too.
THREAD_VARS = (*BLAS_THREAD_VARS, "TRI_NODE_THREADS")

#: The suites: name -> (module, one line for ``tri_node bench --help``).
SUITES: dict[str, tuple[str, str]] = {
    "core": ("tri_node.bench.core", "throughput of every triangulation method vs OpenCV"),
    "fallback": (
        "tri_node.bench.fallback",
        "how often the Polynomial fast path falls back to the full root set",
    ),
    "node": (
        "tri_node.bench.node",
        "triangulation_node vs a relay over the same DDS transport",
    ),
    "replay": (
        "tri_node.bench.replay",
        "offline replay vs a pure read-and-write of the same bag",
    ),
    "frame": (
        "tri_node.bench.frame",
        "one frame of the node's pipeline, with warm and with evicted caches",
    ),
}


def limit_threads() -> None:
    """Set every variable of :data:`THREAD_VARS` to 1, if numpy is not loaded yet."""
    if "numpy" not in sys.modules:
        for var in THREAD_VARS:
            os.environ[var] = "1"


def threads_limited() -> bool:
    """Tell whether this process runs with every variable of :data:`THREAD_VARS` set to 1."""
    return all(os.environ.get(var) == "1" for var in THREAD_VARS)


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tri_node bench",
        description="Benchmarks of tri_node; `tri_node bench SUITE --help` gives a suite's "
        "options.",
    )
    sub = parser.add_subparsers(dest="suite", metavar="SUITE", required=True)
    for name, (_, summary) in SUITES.items():
        sub.add_parser(name, help=summary, add_help=False)
    return parser


def main(argv: Sequence[str]) -> int:
    """Run ``tri_node bench SUITE ARGS``: ``main(ARGS)`` of the suite's module.

    Parameters
    ----------
    argv : sequence of str
        Arguments after ``tri_node bench``.

    Returns
    -------
    int
        What the suite returns; 0 after ``--help``; 2 for a usage error.
    """
    argv = list(argv)
    try:
        if not argv or argv[0] not in SUITES:
            _build_parser().parse_args(argv)
            return 2  # pragma: no cover - argparse exits for every argv without a known suite
        limit_threads()
        module = importlib.import_module(SUITES[argv[0]][0])
        return int(module.main(argv[1:]))
    except SystemExit as exc:  # a usage error, or --help (argparse)
        return exc.code if isinstance(exc.code, int) else 2
