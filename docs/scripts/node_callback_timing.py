r"""Time the node's and the relay's matches callbacks in one process, hot, and their parts.

Used for item 13 of *What changed* in docs/BENCHMARKS.md; run it with each tree in turn::

    cd /tmp && PYTHONPATH=<tree> <repo>/.venv/bin/python <repo>/docs/scripts/node_callback_timing.py

A ``TriangulationNode`` (cameras as ``left_p`` / ``right_p``, as in ``bench node``) and the
bench's ``RelayNode`` are created in one context; their ``_on_matches`` are called directly on
the bench's serialised 2,000-match message (one template, the stamp patched for each of 50
frames, as the bench driver sends them); nothing subscribes to their output. Each line is the
best of five repeats of ``--calls`` calls, µs a call, thread CPU time of the caller. Inside the
node during ``bench node`` every Python call costs about twice as much (cold caches).
"""

from __future__ import annotations

import argparse
import os
import random
import time

import numpy as np
import rclpy
from rclpy.parameter import Parameter

from msg_adapters import parse_cloud
from tri_node.allocator import keep_freed_memory
from tri_node.bench.core import make_scene
from tri_node.bench.node import RelayNode, matches_template, stamp_message
from tri_node.pipeline import process_frame, read_frame_matches
from tri_node.ros.node import TriangulationNode


def best(call: object, data: list[bytes], calls: int) -> float:
    """Best of five repeats of ``calls`` calls of ``call(data[i % len(data)])``, µs a call."""
    times = []
    for _ in range(5):
        start = time.thread_time()
        for i in range(calls):
            call(data[i % len(data)])  # type: ignore[operator]
        times.append((time.thread_time() - start) / calls * 1e6)
    return min(times)


def main() -> None:
    """Print the per-call times."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--matches", type=int, default=2000)
    parser.add_argument("--calls", type=int, default=2000)
    args = parser.parse_args()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    keep_freed_memory()
    scene = make_scene(args.matches, rng=np.random.default_rng(0), sigma_px=0.0)
    template = matches_template(scene.x0, scene.x1)
    data = [stamp_message(template, k) for k in range(50)]
    rclpy.init(domain_id=int(os.environ.get("ROS_DOMAIN_ID", random.randint(100, 200))))
    cameras = [
        Parameter("left_p", value=[float(v) for v in scene.P0.ravel()]),
        Parameter("right_p", value=[float(v) for v in scene.P1.ravel()]),
    ]
    node = TriangulationNode(parameter_overrides=cameras)
    relay = RelayNode()
    try:
        config = node.config
        frames = []
        for k, message in enumerate(data):
            matches = read_frame_matches(k, parse_cloud(message))
            frames.extend(node._assembler.add_matches(k, matches, frame_id="left").frames)
        rows = {
            "node._on_matches": best(node._on_matches, data, args.calls),
            "relay._on_matches": best(relay._on_matches, data, args.calls),
            "process_frame(serialized=True)": best(
                lambda f: process_frame(f, config, serialized=True), frames, args.calls
            ),
            "assembler.add_matches": best(
                lambda m: node._assembler.add_matches(0, m, frame_id="left"),
                [f.matches for f in frames],
                args.calls,
            ),
            "parse_cloud": best(parse_cloud, data, args.calls),
        }
        for name, value in rows.items():
            print(f"{name:32s} {value:7.1f} µs")
    finally:
        node.destroy_node()
        relay.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
