"""``tri_node bench frame``: the cost of one frame of the node's pipeline, with hot and cold caches.

The node spends most of its extra CPU (over a relay that only converts the message) in
:func:`tri_node.pipeline.process_frame`, and inside the node that function runs with cold
caches: DDS and rclpy touch their own memory between two frames. A loop over the same frame in
one process measures something faster. This benchmark times both, in one process, alternated:

* **hot**: ``process_frame`` called frame after frame;
* **cold**: the same, with ``--evict-mb`` megabytes (default 8, more than this machine's L2)
  written before each call, which evicts the caches as the node's surroundings do.

The frames are ``--frames`` distinct frames (default 50, fresh 1 px noise each, as in a stream)
of the core benchmark's stereo scene (``tri_node bench core``), with an ``id`` field carried
through, cameras fixed (``left_p`` / ``right_p``), the node's defaults otherwise
(``--method``). Time is the calling thread's CPU time (``time.thread_time_ns``), median over
``--calls`` calls (default 600), run in blocks of consecutive calls of one variant that
alternate over three rounds; glibc is told to keep freed memory, as the node does. The core's
own share is shown too: ``triangulate`` alone on the same frames, hot. With ``--camera-info``
it also times the node's camera_info callback (:mod:`tri_node.bench.camera_info`).

Compare rows within one run: the machine is shared and the absolute numbers move between runs.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tri_node.allocator import keep_freed_memory
from tri_node.bag import messages
from tri_node.bench.common import make_scene, parse_count, parse_positive
from tri_node.pipeline import (
    Frame,
    FrameAssembler,
    MatchesLike,
    PipelineConfig,
    process_frame,
    read_frame_matches,
)
from tri_node.triangulation import METHODS, triangulate

__all__ = ["FrameTiming", "format_results", "main", "run_benchmark"]

DEFAULT_SIZES: tuple[int, ...] = (100, 2_000, 10_000)
DEFAULT_FRAMES = 50
DEFAULT_CALLS = 600
DEFAULT_EVICT_MB = 8.0
#: Rounds of the three blocks of calls.
ROUNDS = 3


@dataclass(frozen=True)
class FrameTiming:
    """Median thread CPU time of one frame, in microseconds.

    Attributes
    ----------
    n : int
        Matches per frame.
    hot_us, cold_us : float
        ``process_frame`` with warm caches, and with the caches evicted before each call.
    triangulate_us : float
        ``triangulate`` alone on the same frames (warm caches).
    """

    n: int
    hot_us: float
    cold_us: float
    triangulate_us: float


def run_benchmark(
    sizes: Sequence[int],
    *,
    frames: int = DEFAULT_FRAMES,
    calls: int = DEFAULT_CALLS,
    evict_mb: float = DEFAULT_EVICT_MB,
    method: str = "polynomial",
    seed: int = 0,
) -> list[FrameTiming]:
    """Time ``process_frame`` hot and cold at each size (see the module docstring).

    Parameters
    ----------
    sizes : sequence of int
        Matches per frame.
    frames : int, optional
        Distinct frames per size, called in turn.
    calls : int, optional
        Timed calls per variant (in three blocks that alternate with the other variants').
    evict_mb : float, optional
        Megabytes written before each cold call.
    method : str, optional
        The pipeline's method.
    seed : int, optional
        Seed of the scene and the noise.

    Returns
    -------
    list of FrameTiming
        One per size, in order.
    """
    keep_freed_memory()
    junk = np.ones(max(1, int(evict_mb * 2**20) // 8))
    return [_time_size(n, frames, calls, junk, method, seed) for n in sizes]


def _time_size(
    n: int, frames: int, calls: int, junk: NDArray[np.float64], method: str, seed: int
) -> FrameTiming:
    """Build ``frames`` frames of ``n`` matches and time the three variants on them."""
    rng = np.random.default_rng(seed)
    scene = make_scene(n, rng=rng, sigma_px=0.0)
    config = PipelineConfig(
        method=method,  # type: ignore[arg-type]
        left_p=tuple(scene.P0.ravel()),
        right_p=tuple(scene.P1.ravel()),
    )
    assembler: FrameAssembler[MatchesLike] = FrameAssembler(config)
    extra = np.zeros(n, dtype=[("id", np.uint32)])
    extra["id"] = np.arange(n, dtype=np.uint32)
    batch: list[Frame[MatchesLike]] = []
    for k in range(frames):
        x0 = scene.x0 + rng.normal(0.0, 1.0, scene.x0.shape)
        x1 = scene.x1 + rng.normal(0.0, 1.0, scene.x1.shape)
        stamp = 1_000_000_000 + k
        matches = read_frame_matches(stamp, messages.matches(stamp, "left", x0, x1, extra))
        batch.extend(assembler.add_matches(stamp, matches, frame_id="left").frames)

    def frame_call(i: int) -> None:
        process_frame(batch[i % len(batch)], config)

    def core_call(i: int) -> None:
        frame = batch[i % len(batch)]
        triangulate(frame.P0, frame.P1, frame.matches.x0, frame.matches.x1, method=method)  # type: ignore[arg-type]

    for i in range(len(batch)):  # warm-up, untimed
        frame_call(i)
        core_call(i)
    times: dict[str, list[int]] = {"hot": [], "cold": [], "core": []}
    # Each variant runs in blocks of consecutive calls (a hot call must follow hot calls), and
    # the blocks alternate over ROUNDS rounds, so that load from elsewhere falls on all three.
    block = max(1, calls // ROUNDS)
    for _ in range(ROUNDS):
        for name, run in (("hot", frame_call), ("cold", frame_call), ("core", core_call)):
            for i in range(block):
                if name == "cold":  # evict the caches; the eviction is not timed
                    junk[::8] += 1.0  # one write per 64-byte line
                start = time.thread_time_ns()
                run(i)
                times[name].append(time.thread_time_ns() - start)
    return FrameTiming(
        n=n,
        hot_us=statistics.median(times["hot"]) / 1e3,
        cold_us=statistics.median(times["cold"]) / 1e3,
        triangulate_us=statistics.median(times["core"]) / 1e3,
    )


def format_results(results: Sequence[FrameTiming], *, evict_mb: float, method: str) -> str:
    """Markdown table of :func:`run_benchmark`'s results."""
    lines = [
        "# tri_node bench frame",
        "",
        f"process_frame per frame, median thread CPU time; method {method}; cold = "
        f"{evict_mb:g} MB written before each call",
        "",
        "| matches/frame | process_frame hot [µs] | process_frame cold [µs] | cold / hot "
        "| triangulate alone, hot [µs] |",
        "|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        lines.append(
            f"| {r.n:,} | {r.hot_us:.1f} | {r.cold_us:.1f} | {r.cold_us / r.hot_us:.2f} "
            f"| {r.triangulate_us:.1f} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str]) -> int:
    """Run ``tri_node bench frame``, print the table and return 0.

    ``argv`` holds the arguments after ``tri_node bench frame``; a usage error raises
    ``SystemExit`` (status 2), as argparse does.
    """
    parser = argparse.ArgumentParser(
        prog="tri_node bench frame",
        description="Thread CPU time of one frame of the node's pipeline (process_frame), with "
        "warm caches and with the caches evicted before each call, as inside the node.",
    )
    parser.add_argument(
        "--sizes",
        type=parse_count,
        nargs="+",
        metavar="N",
        help="matches per frame (default 100 2000 10000; --quick: 100 1000)",
    )
    parser.add_argument(
        "--frames", type=parse_count, default=DEFAULT_FRAMES, help="distinct frames"
    )
    parser.add_argument("--calls", type=parse_count, default=DEFAULT_CALLS, help="timed calls each")
    parser.add_argument(
        "--evict-mb",
        type=parse_positive,
        default=DEFAULT_EVICT_MB,
        metavar="MB",
        help="megabytes written before each cold call (default 8)",
    )
    parser.add_argument("--method", choices=METHODS, default="polynomial")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--quick", action="store_true", help="a smoke run: N = 100 and 1000, at most 60 calls"
    )
    parser.add_argument(
        "--camera-info",
        action="store_true",
        help="also time the node's camera_info callback: a repeated calibration and a new one "
        "(tri_node.bench.camera_info)",
    )
    args = parser.parse_args(list(argv))
    sizes = args.sizes or ([100, 1000] if args.quick else list(DEFAULT_SIZES))
    calls = min(args.calls, 60) if args.quick else args.calls
    results = run_benchmark(
        sizes,
        frames=args.frames,
        calls=calls,
        evict_mb=args.evict_mb,
        method=args.method,
        seed=args.seed,
    )
    print(format_results(results, evict_mb=args.evict_mb, method=args.method))
    if args.camera_info:
        from tri_node.bench.camera_info import format_camera_info, time_camera_info

        print()
        print(format_camera_info(time_camera_info(200 if args.quick else 2_000)))
    sys.stdout.flush()
    return 0
