r"""The ninth session's node changes, each against what it replaced, in one process.

Used for item 12 of *What changed* in docs/BENCHMARKS.md::

    cd /tmp && PYTHONPATH=<repo> <repo>/.venv/bin/python <repo>/docs/scripts/node_read_ab.py

* *read*: a serialised 2,000-match cloud (the bench's layout) read into numpy as rclpy's
  subscription did (``deserialize_message``, then ``read_matches``) and as the node now does
  (``parse_cloud``, then ``read_matches``): µs a message, the best of five repeats of 2,000.
* *turn*: a publish and one ``spin_once`` of a node with one subscription, with the 0.1 s
  timeout the node's loop used (rclpy creates and destroys a timer for every wait) and without
  one: thread CPU µs a turn, the median of ``--rounds`` paired differences (alternating order).
* *handlers*: the same turn for a node that also has a second publisher (the node's
  ``/diagnostics``) with rclpy's default QoS event handlers, with none, and without that
  publisher: thread CPU µs a turn, medians of paired differences.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import timeit

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String

from msg_adapters import parse_cloud, read_matches
from tri_node.bench.node import matches_template


def read_ab(n: int) -> None:
    """Print µs a message for both ways of reading a serialised matches cloud."""
    x0 = np.random.default_rng(0).uniform(0.0, 640.0, (n, 2))
    data = bytes(matches_template(x0, x0 + 3.0))

    def deserialised() -> None:
        read_matches(deserialize_message(data, PointCloud2))

    def in_place() -> None:
        read_matches(parse_cloud(data))

    for name, call in (
        ("deserialise + read_matches", deserialised),
        ("parse_cloud + read_matches", in_place),
    ):
        best = min(timeit.repeat(call, number=2000, repeat=5)) / 2000
        print(f"read {n} matches, {name}: {best * 1e6:.1f} µs")


def turn_ab(rounds: int, turns: int) -> None:
    """Print the thread CPU of a publish + spin_once with and without a timeout."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    rclpy.init(domain_id=int(os.environ.get("ROS_DOMAIN_ID", "97")))
    executor = SingleThreadedExecutor()
    node = Node("turn_ab")
    try:
        node.create_subscription(String, "turn_ab", lambda msg: None, 10)
        publisher = node.create_publisher(String, "turn_ab", 10)
        executor.add_node(node)
        time.sleep(1.0)
        msg = String(data="x")
        times: dict[str, list[float]] = {"timeout 0.1 s": [], "no timeout": []}
        for r in range(rounds):
            order = list(times) if r % 2 else list(reversed(times))
            for name in order:
                timeout = 0.1 if name == "timeout 0.1 s" else None
                start = time.thread_time()
                for _ in range(turns):
                    publisher.publish(msg)
                    executor.spin_once(timeout_sec=timeout)
                times[name].append((time.thread_time() - start) / turns * 1e6)
        a, b = times["timeout 0.1 s"], times["no timeout"]
        medians = {name: round(statistics.median(v), 1) for name, v in times.items()}
        paired = statistics.median(x - y for x, y in zip(a, b, strict=True))
        print(f"turn: µs a turn {medians}; timeout - none, median of {rounds} pairs: {paired:.1f}")
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


def handlers_ab(rounds: int, turns: int) -> None:
    """Print the thread CPU of a turn: a second publisher's default handlers, none, none of it."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    rclpy.init(domain_id=int(os.environ.get("ROS_DOMAIN_ID", "97")))
    executor = SingleThreadedExecutor()
    kinds = ("default handlers", "no handlers", "no publisher")
    nodes: dict[str, tuple[Node, object]] = {}
    try:
        for k, kind in enumerate(kinds):
            node = Node(f"handlers_ab_{k}")
            node.create_subscription(String, f"handlers_ab_{k}", lambda msg: None, 10)
            publisher = node.create_publisher(String, f"handlers_ab_{k}", 10)
            if kind != "no publisher":
                callbacks = (
                    None
                    if kind == "default handlers"
                    else PublisherEventCallbacks(use_default_callbacks=False)
                )
                node.create_publisher(
                    DiagnosticArray, f"/handlers_ab_{k}/diagnostics", 10, event_callbacks=callbacks
                )
            nodes[kind] = (node, publisher)
        time.sleep(1.0)
        msg = String(data="x")
        times: dict[str, list[float]] = {kind: [] for kind in kinds}
        for r in range(rounds):
            for kind in kinds if r % 2 else tuple(reversed(kinds)):
                node, publisher = nodes[kind]
                executor.add_node(node)
                start = time.thread_time()
                for _ in range(turns):
                    publisher.publish(msg)  # type: ignore[attr-defined]
                    executor.spin_once()
                times[kind].append((time.thread_time() - start) / turns * 1e6)
                executor.remove_node(node)
        medians = {kind: round(statistics.median(v), 1) for kind, v in times.items()}

        def paired(a: str, b: str) -> float:
            return statistics.median(x - y for x, y in zip(times[a], times[b], strict=True))

        print(
            f"handlers: µs a turn {medians}; default - none {paired(*kinds[:2]):.1f}, "
            f"none - no publisher {paired(*kinds[1:]):.1f} (medians of {rounds} pairs)"
        )
    finally:
        executor.shutdown()
        for node, _ in nodes.values():
            node.destroy_node()
        rclpy.try_shutdown()


def main() -> None:
    """Run both comparisons."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--matches", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--turns", type=int, default=1000)
    args = parser.parse_args()
    read_ab(args.matches)
    turn_ab(args.rounds, args.turns)
    handlers_ab(args.rounds, args.turns)


if __name__ == "__main__":
    main()
