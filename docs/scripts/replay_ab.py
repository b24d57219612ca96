r"""In-process A/B of the replay: one knob of the pipeline switched, everything else the same.

Used for the seventh session's figures in docs/BENCHMARKS.md (item 10 of *What changed*)::

    cd /tmp && PYTHONPATH=<repo> <repo>/.venv/bin/python <repo>/docs/scripts/replay_ab.py \\
        --bag DIR --knob stream-frames      # process_stream with 1 or 2 frames in flight
    ... --knob reader                       # matches read with parse_cloud or deserialised

Each round runs the read + write baseline, then the replay with each setting; medians are
printed (wall ms per replay, and for stream-frames the time spent in RecordsJob.wait).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tri_node import pipeline
from tri_node import replay as replay_module
from tri_node.allocator import keep_freed_memory
from tri_node.bench_replay import read_write
from tri_node.triangulation import _accel


def main() -> None:
    """Run the measurement and print it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bag", type=Path, required=True, help="bag of `tri_node bench replay`")
    parser.add_argument("--knob", choices=("stream-frames", "reader"), required=True)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    keep_freed_memory()
    waited = [0]
    real_wait = _accel.RecordsJob.wait

    def timed_wait(self: _accel.RecordsJob) -> bool:
        start = time.perf_counter_ns()
        try:
            return real_wait(self)
        finally:
            waited[0] += time.perf_counter_ns() - start

    _accel.RecordsJob.wait = timed_wait  # type: ignore[method-assign]
    real_reader = replay_module._read_cloud
    settings: dict[str, Callable[[], Any]]
    if args.knob == "stream-frames":
        settings = {
            "1 frame in flight": lambda: setattr(pipeline, "STREAM_FRAMES", 1),
            "2 frames in flight": lambda: setattr(pipeline, "STREAM_FRAMES", 2),
        }
    else:
        settings = {
            "deserialised": lambda: setattr(replay_module, "_read_cloud", lambda m: m.decode()),
            "parse_cloud": lambda: setattr(replay_module, "_read_cloud", real_reader),
        }
    out = Path(tempfile.mkdtemp()) / "out"
    results: dict[str, list[tuple[float, float]]] = {name: [] for name in settings}
    baseline = []
    try:
        for _ in range(args.rounds):
            start = time.perf_counter()
            read_write(args.bag, out, decode=True)
            baseline.append(time.perf_counter() - start)
            for name, apply in settings.items():
                apply()
                waited[0] = 0
                start = time.perf_counter()
                replay_module.replay(args.bag, out, force=True)
                results[name].append((time.perf_counter() - start, waited[0] / 1e9))
    finally:
        shutil.rmtree(out.parent)
    rw = statistics.median(baseline)
    for name, runs in results.items():
        wall = statistics.median(r[0] for r in runs)
        wait = statistics.median(r[1] for r in runs)
        print(
            f"{name}: replay median {wall * 1e3:.0f} ms, in wait() {wait * 1e3:.1f} ms, "
            f"/ read + write {wall / rw:.3f}"
        )
    print(f"read + write median {rw * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
