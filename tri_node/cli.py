"""The ``tri_node`` command line: one entry point, subcommands loaded lazily.

Each subcommand lives in its own module ``tri_node.<module>`` exposing
``main(argv: list[str]) -> int``; the module is imported only when its subcommand runs, so
``tri_node --help`` needs neither numpy nor rclpy, and a subcommand whose module has not been
written yet fails with a clear message instead of an ImportError.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import cast

from tri_node import __version__


@dataclass(frozen=True)
class Subcommand:
    """A ``tri_node`` subcommand and the module that implements it.

    Attributes
    ----------
    name : str
        What the user types after ``tri_node``.
    module : str
        Name of the implementing module inside the ``tri_node`` package.
    summary : str
        One line for ``tri_node --help``.
    single_threaded_blas : bool
        Run with BLAS limited to one thread unless the user set its thread count (see
        :func:`_limit_blas_threads`).
    """

    name: str
    module: str
    summary: str
    single_threaded_blas: bool = False

    @property
    def qualified_module(self) -> str:
        """Fully qualified name of the implementing module, e.g. ``tri_node.bench.core``."""
        return f"tri_node.{self.module}"

    def is_available(self) -> bool:
        """Whether the implementing module exists (checked without importing it or its package).

        ``importlib.util.find_spec`` would import the parent packages (``tri_node.bag`` loads
        numpy), which ``tri_node --help`` and the replay's BLAS settings must not do.
        """
        root = importlib.util.find_spec("tri_node")
        if root is None or not root.submodule_search_locations:
            return False
        relative = Path(*self.module.split("."))
        return any(
            (Path(base) / relative).with_suffix(".py").is_file()
            or (Path(base) / relative / "__init__.py").is_file()
            for base in root.submodule_search_locations
        )


SUBCOMMANDS: tuple[Subcommand, ...] = (
    Subcommand("demo", "demo", "run the main job on the bundled data and print a summary"),
    Subcommand("bench", "bench.cli", "benchmarks; `tri_node bench core`: every method vs OpenCV"),
    Subcommand(
        "replay",
        "bag.replay",
        "triangulate the matches of a recorded bag offline",
        single_threaded_blas=True,
    ),
    Subcommand(
        "simulate",
        "data.simulate",
        "write a synthetic bag of two or more cameras with ground truth",
    ),
    Subcommand("experiments", "paper.experiments", "reproduce the experiments of Hartley & Sturm"),
    Subcommand("play", "bag.play", "play a bag into the live node"),
    Subcommand("record", "bag.record", "record the node's output to a bag"),
    Subcommand("soak", "bench.soak", "run the live node under sustained load; check it stays up"),
)

_BY_NAME = {command.name: command for command in SUBCOMMANDS}

#: Exit status of a subcommand whose module is missing or malformed.
EXIT_UNAVAILABLE = 1


def _build_parser() -> argparse.ArgumentParser:
    lines = []
    for command in SUBCOMMANDS:
        note = "" if command.is_available() else " (not implemented yet)"
        lines.append(f"  {command.name:<12} {command.summary}{note}")
    parser = argparse.ArgumentParser(
        prog="tri_node",
        description="Optimal stereo point triangulation (Hartley & Sturm, 1997) for ROS 2.",
        epilog="subcommands:\n" + "\n".join(lines) + "\n\n"
        "Run `tri_node COMMAND --help` for the options of a subcommand.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"tri_node {__version__}")
    parser.add_argument(
        "command",
        choices=[command.name for command in SUBCOMMANDS],
        metavar="COMMAND",
        help="the subcommand to run (listed below)",
    )
    parser.add_argument("args", nargs=argparse.REMAINDER, help="arguments of the subcommand")
    return parser


#: The thread counts of the BLAS libraries numpy may load (read once, when it loads).
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _limit_blas_threads() -> None:
    """Set each of :data:`BLAS_THREAD_VARS` to 1 unless it is set, if numpy is not loaded yet.

    The replay's numpy work is small matrices (3 x 3 and 3 x 4 SVDs), where a BLAS thread pool
    gains nothing and its threads spin after each call on the cores the kernels and the bag
    I/O need: 0.82-0.89 s of CPU for a 1,000 x 5,000 replay with one thread against 0.97-1.10
    s with OpenBLAS's default on two cores (``tri_node bench`` runs with one thread too).
    """
    if "numpy" in sys.modules:
        return  # too late: the library has read them
    for var in BLAS_THREAD_VARS:
        os.environ.setdefault(var, "1")


def _load(command: Subcommand) -> Callable[[list[str]], int] | None:
    """Import the module of ``command`` and return its ``main``, or None if it is missing.

    Only the absence of the module itself counts as "not implemented yet"; an ImportError
    raised from inside an existing module (a broken dependency) propagates unchanged.
    """
    try:
        module = importlib.import_module(command.qualified_module)
    except ModuleNotFoundError as err:
        if err.name == command.qualified_module:
            return None
        raise
    entry = getattr(module, "main", None)
    if not callable(entry):
        return None
    return cast(Callable[[list[str]], int], entry)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``tri_node`` command line.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments after the program name; ``sys.argv[1:]`` when omitted.

    Returns
    -------
    int
        Exit status: that of the subcommand, ``EXIT_UNAVAILABLE`` (1) when its module does not
        exist yet, 2 for a usage error.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    parser = _build_parser()
    try:
        namespace = parser.parse_args(args)
    except SystemExit as exc:  # --help, --version and usage errors
        return exc.code if isinstance(exc.code, int) else EXIT_UNAVAILABLE
    command = _BY_NAME[namespace.command]
    if command.single_threaded_blas:
        _limit_blas_threads()
    entry = _load(command)
    if entry is None:
        print(
            f"tri_node {command.name}: not implemented yet "
            f"(module {command.qualified_module} with a main(argv) function is missing)",
            file=sys.stderr,
        )
        return EXIT_UNAVAILABLE
    status = entry(list(namespace.args))
    return int(status) if status is not None else 0
