r"""Where the replay's main thread spends a frame: its functions wrapped with timers.

Used for the seventh session's breakdown in docs/BENCHMARKS.md::

    cd /tmp && PYTHONPATH=<repo> <repo>/.venv/bin/python \\
        <repo>/docs/scripts/replay_breakdown.py --bag DIR

Prints µs a frame per function (wrapper overhead included; nested: the job's wait is inside
the frame's finish) for each of ``--runs`` replays after a warm-up one.
"""

from __future__ import annotations

import argparse
import collections
import functools
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from tri_node import pipeline
from tri_node.allocator import keep_freed_memory
from tri_node.bag import BagReader, BagWriter, StampedDecoder
from tri_node.bag import replay as replay_module
from tri_node.triangulation import _accel

TIMES: collections.Counter[str] = collections.Counter()
CALLS: collections.Counter[str] = collections.Counter()


def _wrap(owner: Any, name: str, label: str) -> None:
    real = getattr(owner, name)

    @functools.wraps(real)
    def timed(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter_ns()
        try:
            return real(*args, **kwargs)
        finally:
            TIMES[label] += time.perf_counter_ns() - start
            CALLS[label] += 1

    setattr(owner, name, timed)


def main() -> None:
    """Run the measurement and print it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bag", type=Path, required=True, help="bag of `tri_node bench replay`")
    parser.add_argument("--runs", type=int, default=2)
    args = parser.parse_args()
    keep_freed_memory()
    for owner, name, label in (
        (replay_module, "_read_cloud", "parse_cloud (matches)"),
        (replay_module, "read_frame_matches", "read_frame_matches"),
        (StampedDecoder, "decode", "camera_info decode"),
        (pipeline.FrameAssembler, "add_camera_info", "add_camera_info"),
        (pipeline.FrameAssembler, "add_matches", "add_matches"),
        (pipeline, "_start_frame", "start the frame"),
        (pipeline, "_finish_frame", "finish the frame"),
        (_accel.RecordsJob, "wait", "  of it: the job's wait"),
        (BagWriter, "write_raw", "write the message"),
        (replay_module.EvaluationBuilder, "add_output", "evaluation"),
        (replay_module.EvaluationBuilder, "summary", "summary"),
        (BagReader, "open", "open the input"),
        (BagWriter, "close", "close the output"),
    ):
        _wrap(owner, name, label)
    out = Path(tempfile.mkdtemp()) / "out"
    try:
        replay_module.replay(args.bag, out, force=True)  # warm-up
        for _ in range(args.runs):
            TIMES.clear()
            CALLS.clear()
            start = time.perf_counter_ns()
            result = replay_module.replay(args.bag, out, force=True)
            total = time.perf_counter_ns() - start
            frames = max(result.summary.frames, 1)
            print(f"total {total / 1e3 / frames:.0f} µs a frame ({frames} frames)")
            for label, spent in TIMES.most_common():
                per_frame = spent / 1e3 / frames
                print(f"  {label:26s} {per_frame:7.1f} µs a frame  ({CALLS[label]} calls)")
            outer = sum(v for k, v in TIMES.items() if not k.startswith(" "))
            print(f"  {'the rest':26s} {(total - outer) / 1e3 / frames:7.1f} µs a frame")
    finally:
        shutil.rmtree(out.parent)


if __name__ == "__main__":
    main()
