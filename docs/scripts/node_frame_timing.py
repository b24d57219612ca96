r"""Time ``process_frame`` and its kernel call inside the running node during ``bench node``.

Used for the bound in docs/BENCHMARKS.md (*Why the 2,000-match target is out of reach*)::

    cd /tmp && PYTHONPATH=<repo> <repo>/.venv/bin/python \\
        <repo>/docs/scripts/node_frame_timing.py --sizes 2000

Runs ``tri_node bench node --only node`` with a ``sitecustomize`` that wraps the node's
``process_frame`` and ``_accel.records`` with the thread's CPU clock (only in the node
process; Linux, for ``/proc/self/cmdline``), then prints the medians over every frame.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

SITECUSTOMIZE = r'''
import atexit, json, os, time
with open("/proc/self/cmdline", "rb") as f:
    is_node = b"tri_node.node" in f.read().split(b"\0")
if os.environ.get("TIMING_OUT") and is_node:
    from tri_node import pipeline  # before the node's module imports process_frame from it
    from tri_node.triangulation import _accel
    times = {"process_frame": [], "kernel": []}
    def timed(real, key):
        def call(*args, **kwargs):
            start = time.thread_time_ns()
            try:
                return real(*args, **kwargs)
            finally:
                times[key].append(time.thread_time_ns() - start)
        return call
    pipeline.process_frame = timed(pipeline.process_frame, "process_frame")
    _accel.records = timed(_accel.records, "kernel")
    def dump():
        with open(os.path.join(os.environ["TIMING_OUT"], f"{os.getpid()}.json"), "w") as f:
            json.dump(times, f)
    atexit.register(dump)
'''


def main() -> None:
    """Run the benchmark with the timers and print the medians."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["2000"])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        Path(tmp, "sitecustomize.py").write_text(SITECUSTOMIZE)
        env = dict(os.environ, TIMING_OUT=tmp)
        env["PYTHONPATH"] = os.pathsep.join([tmp, env.get("PYTHONPATH", "")])
        command = [sys.executable, "-m", "tri_node", "bench", "node", "--only", "node"]
        subprocess.run([*command, "--sizes", *args.sizes], env=env, check=True)
        for path in Path(tmp).glob("*.json"):
            times = json.loads(path.read_text())
            for key, values in times.items():
                if values:
                    median = statistics.median(values) / 1e3
                    print(f"{key}: median {median:.1f} µs of thread CPU over {len(values)} calls")


if __name__ == "__main__":
    main()
