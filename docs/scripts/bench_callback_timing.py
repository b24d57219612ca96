r"""Time the relay's and the node's matches callbacks inside ``bench node``, in one run.

Used for the twelfth session's figures in docs/BENCHMARKS.md::

    cd /tmp && PYTHONPATH=<repo> <repo>/.venv/bin/python \\
        <repo>/docs/scripts/bench_callback_timing.py --sizes 2000 --rounds 5

Runs ``tri_node bench node`` (relay and node, alternated as usual, or one with ``--only``)
with a ``sitecustomize`` that, in the processes under test only, wraps the callback of every
subscription to a ``matches`` topic, ``Publisher.publish``, the kernel call
``_accel.records`` and (in the node) ``process_frame`` with the thread's CPU clock (Linux, for
``/proc/self/cmdline``). It replaces ``node_frame_timing.py`` (the node's ``process_frame``
and kernel only), with which the seventh to eleventh sessions' figures were taken: ``--only
node`` times the same calls. Prints the benchmark's table, then the
median of each timer per process over every frame but the first 500 of each process, and
the node's callback minus the relay's, and how many frames an executor turn handled (since
item 17, ``tri_node.ros.node.take_queued``, one callback may take several). On a shared machine
the fps ratio of one run moves by ±0.05 with the load; the callbacks' thread CPU, measured
side by side in the same run, is the steadier figure of what the node's code costs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SITECUSTOMIZE = r"""
import atexit, json, os, time
with open("/proc/self/cmdline", "rb") as f:
    argv = f.read().split(b"\0")
which = None
if b"tri_node.ros.node" in argv:
    which = "node"
elif b"tri_node.bench.node" in argv:
    which = "relay"
if os.environ.get("CALLBACK_TIMING_OUT") and which:
    times = {"callback": [], "process_frame": [], "kernel": [], "publish": []}
    def timed(real, key):
        def call(*args, **kwargs):
            start = time.thread_time_ns()
            try:
                return real(*args, **kwargs)
            finally:
                times[key].append(time.thread_time_ns() - start)
        return call
    import rclpy.node
    import rclpy.publisher
    from tri_node import pipeline  # before the node's module imports process_frame from it
    from tri_node.triangulation import _accel
    create = rclpy.node.Node.create_subscription
    def create_subscription(self, msg_type, topic, callback, *args, **kwargs):
        if topic.endswith("matches"):
            callback = timed(callback, "callback")
        return create(self, msg_type, topic, callback, *args, **kwargs)
    rclpy.node.Node.create_subscription = create_subscription
    rclpy.publisher.Publisher.publish = timed(rclpy.publisher.Publisher.publish, "publish")
    _accel.records = timed(_accel.records, "kernel")
    if which == "node":
        pipeline.process_frame = timed(pipeline.process_frame, "process_frame")
    def dump():
        path = os.path.join(os.environ["CALLBACK_TIMING_OUT"], f"{which}.{os.getpid()}.json")
        with open(path, "w") as f:
            json.dump(times, f)
    atexit.register(dump)
"""

#: Frames of each process left out of the medians (start-up, first allocations).
WARM_UP = 500


def main() -> None:
    """Run the benchmark with the timers and print the medians."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["2000"])
    parser.add_argument("--rounds", default="5")
    parser.add_argument("--only", choices=("relay", "node"), help="as for bench node")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        Path(tmp, "sitecustomize.py").write_text(SITECUSTOMIZE)
        env = dict(os.environ, CALLBACK_TIMING_OUT=tmp)
        env["PYTHONPATH"] = os.pathsep.join([tmp, env.get("PYTHONPATH", "")])
        command = [sys.executable, "-m", "tri_node", "bench", "node", "--rounds", args.rounds]
        if args.only:
            command += ["--only", args.only]
        subprocess.run([*command, "--sizes", *args.sizes], env=env, check=True)
        deadline = time.monotonic() + 10.0  # the children write their timers as they exit
        wanted = 1 if args.only else 2
        while len(list(Path(tmp).glob("*.json"))) < wanted and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.5)
        medians: dict[str, dict[str, float]] = {}
        for which in ("relay", "node"):
            merged: dict[str, list[int]] = {}
            for path in Path(tmp).glob(f"{which}.*.json"):
                for key, values in json.loads(path.read_text()).items():
                    merged.setdefault(key, []).extend(values)
            medians[which] = {}
            for key, values in merged.items():
                kept = values[WARM_UP:] if len(values) > 2 * WARM_UP else values
                if kept:
                    medians[which][key] = statistics.median(kept) / 1e3
                    print(
                        f"{which} {key}: median {medians[which][key]:.1f} µs of thread CPU "
                        f"over {len(kept)} calls"
                    )
            calls = merged.get("callback", [])
            frames = len(merged.get("publish", []))  # the node's 1 Hz diagnostics too
            if calls and frames:  # since item 17 a callback may handle several frames
                print(
                    f"{which}: {frames} publishes in {len(calls)} executor turns "
                    f"({frames / len(calls):.2f} a turn); callbacks {sum(calls) / frames / 1e3:.1f}"
                    " µs of thread CPU a publish"
                )
        if "callback" in medians.get("relay", {}) and "callback" in medians.get("node", {}):
            difference = medians["node"]["callback"] - medians["relay"]["callback"]
            print(f"node callback - relay callback: {difference:.1f} µs")


if __name__ == "__main__":
    main()
