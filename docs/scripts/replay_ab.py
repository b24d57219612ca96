r"""In-process A/B of the replay: one knob of the pipeline switched, everything else the same.

Used for the seventh and eighth sessions' figures in docs/BENCHMARKS.md::

    cd /tmp && OPENBLAS_NUM_THREADS=1 PYTHONPATH=<repo> <repo>/.venv/bin/python \\
        <repo>/docs/scripts/replay_ab.py --bag DIR --knob KNOB [--rounds 30]

Knobs (the first setting is the old way, the second the code's):

* ``stream-frames``: ``process_stream`` with 2 or 8 frames in flight;
* ``reader``: matches deserialised or read in place with ``parse_cloud``;
* ``packed-errors``: the summary's errors gathered from each cloud's records by
  ``EvaluationBuilder.add_output``, or written packed by the kernel (``packed_errors``);
* ``parts-median``: the summary's median by concatenating and partitioning with numpy, or by
  ``_accel.median_of_parts``;
* ``camera-stamps``: a repeated camera_info rebuilt with its own header
  (``StampedDecoder.decode``) or handed on as the first of its run with the stamp beside it
  (``StampedDecoder.decode_stamped``);
* ``free-conditioning``: a bound, not a setting: every frame's conditioning (the epipoles of
  ``_core.conditioned_epipoles``) taken as it is, or replaced by the first frame's.

Each round runs the read + write baseline, then the replay with each setting (in alternating
order); printed: the median wall time of each setting, the median of the paired differences
(same round), the time spent in ``RecordsJob.wait`` and the ratio to read + write.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from tri_node import pipeline
from tri_node.allocator import keep_freed_memory
from tri_node.bag import BagMessage, StampedDecoder, messages
from tri_node.bag import replay as replay_module
from tri_node.bench.replay import read_write
from tri_node.triangulation import _accel, _core

Setting = Callable[[], Any]


@contextmanager
def _patched(owner: Any, name: str, value: Any) -> Iterator[None]:
    real = getattr(owner, name)
    setattr(owner, name, value)
    try:
        yield
    finally:
        setattr(owner, name, real)


def _settings(knob: str) -> dict[str, Callable[[], Any]]:
    """Return the knob's two settings: context managers that apply one around a replay."""
    if knob == "stream-frames":
        return {
            "2 frames in flight": lambda: _patched(pipeline, "STREAM_FRAMES", 2),
            "8 frames in flight": lambda: _patched(pipeline, "STREAM_FRAMES", 8),
        }
    if knob == "reader":
        return {
            "deserialised": lambda: _patched(replay_module, "_read_cloud", lambda m: m.decode()),
            "parse_cloud": lambda: _patched(
                replay_module, "_read_cloud", replay_module._read_cloud
            ),
        }
    if knob == "packed-errors":
        real_stream = replay_module.process_stream

        def unpacked(*args: Any, **kwargs: Any) -> Any:
            return real_stream(*args, **{**kwargs, "packed_errors": False})

        return {
            "gathered in add_output": lambda: _patched(replay_module, "process_stream", unpacked),
            "packed by the kernel": lambda: _patched(replay_module, "process_stream", real_stream),
        }
    if knob == "parts-median":

        def concatenated(parts: list[Any]) -> float:
            return pipeline.median_of(np.concatenate(parts), overwrite=True)

        return {
            "numpy concatenate + partition": lambda: _patched(
                _accel, "median_of_parts", concatenated
            ),
            "median_of_parts": lambda: _patched(_accel, "median_of_parts", _accel.median_of_parts),
        }
    if knob == "camera-stamps":
        real_stamped = StampedDecoder.decode_stamped

        def rebuilt(self: StampedDecoder, message: BagMessage) -> tuple[int, Any]:
            msg = self.decode(message)
            return messages.stamp_ns(msg), msg

        return {
            "rebuilt": lambda: _patched(StampedDecoder, "decode_stamped", rebuilt),
            "stamp beside": lambda: _patched(StampedDecoder, "decode_stamped", real_stamped),
        }
    real_conditioning = _core.conditioned_epipoles
    first: list[Any] = []

    def reused(*args: Any) -> Any:
        if not first:
            first.append(real_conditioning(*args))
        return first[0]

    return {
        "conditioning": lambda: _patched(_core, "conditioned_epipoles", real_conditioning),
        "first frame's reused (bound)": lambda: _patched(_core, "conditioned_epipoles", reused),
    }


def main() -> None:
    """Run the measurement and print it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bag", type=Path, required=True, help="bag of `tri_node bench replay`")
    parser.add_argument(
        "--knob",
        choices=(
            "stream-frames",
            "reader",
            "packed-errors",
            "parts-median",
            "camera-stamps",
            "free-conditioning",
        ),
        required=True,
    )
    parser.add_argument("--rounds", type=int, default=30)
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
    settings = _settings(args.knob)
    names = list(settings)
    out = Path(tempfile.mkdtemp()) / "out"
    results: dict[str, list[tuple[float, float]]] = {name: [] for name in settings}
    baseline = []
    try:
        for k in range(args.rounds):
            start = time.perf_counter()
            read_write(args.bag, out, decode=True)
            baseline.append(time.perf_counter() - start)
            for name in names if k % 2 == 0 else names[::-1]:
                with settings[name]():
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
            f"{name}: replay median {wall * 1e3:.1f} ms, in wait() {wait * 1e3:.1f} ms, "
            f"/ read + write {wall / rw:.3f}"
        )
    old, new = (results[name] for name in names)
    saved = statistics.median(a[0] - b[0] for a, b in zip(old, new, strict=True))
    print(f"paired difference ({names[0]} - {names[1]}), median: {saved * 1e3:.1f} ms")
    print(f"read + write median {rw * 1e3:.0f} ms, {args.rounds} rounds")


if __name__ == "__main__":
    main()
