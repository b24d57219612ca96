"""The processes under test of ``tri_node bench node`` that are not the node as it ships.

``python -m tri_node.bench.relay`` runs, in its own process:

* by default, the **relay** (:class:`RelayNode`, :func:`relay_main`): everything the node does
  with a frame but triangulating it;
* with ``--glue``, the **glue**: ``triangulation_node`` with :func:`glue_process_frame` in
  place of ``process_frame``, every frame's triangulation replaced by a copy of the first
  output of its size, a bound;
* with ``--node``, ``triangulation_node`` itself, for ``--callback-timing``;

and with ``--callback-timing PATH`` times their callbacks (:mod:`tri_node.bench.callbacks`)
and writes the timers to ``PATH`` as it exits. Everything from ``--ros-args`` on is ROS's.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import PointCloud2

from msg_adapters import AdapterError, SerializedCloud, parse_cloud, read_matches
from tri_node.allocator import keep_freed_memory
from tri_node.bench.callbacks import CallbackTimers
from tri_node.bench.harness import CHILD_FLAGS, TIMING_FLAG
from tri_node.pipeline import FrameOutput, output_dtype, stamp_to_ns
from tri_node.ros import node as ros_node
from tri_node.ros import points_qos, subscribe_matches

__all__ = [
    "RELAY_NODE_NAME",
    "RelayNode",
    "glue_process_frame",
    "main",
    "relay_main",
]

RELAY_NODE_NAME = "bench_relay"


class RelayNode(Node):
    """Subscribe to ``matches``, convert to numpy and back, publish a same-size cloud on ``points``.

    The matches are taken serialised and read with the node's reader (``parse_cloud`` then
    ``read_matches``: zero-copy views of the received bytes; the pixels
    from ``Matches.pixels`` without a cast, as the node's kernel reads them, else the float64
    arrays) and packed into the node's output layout (``output_dtype``), ``x, y, z,
    reprojection_error`` being filled with ``u0, v0, u1, v1``, so that the bytes on the wire
    and the conversions are the node's; the cloud is built serialised and published as bytes,
    as the node publishes its own. QoS defaults and overrides are the node's
    (``qos_overrides.*`` parameters), and so is the subscription: the messages queued behind
    the one the executor took are taken in the same turn (``tri_node.ros.transport.take_queued``).

    Parameters
    ----------
    **kwargs
        Passed to :class:`rclpy.node.Node`.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(RELAY_NODE_NAME, **kwargs)
        overrides = QoSOverridingOptions.with_default_policies()
        self._pub = self.create_publisher(
            PointCloud2, "points", points_qos(), qos_overriding_options=overrides
        )
        subscribe_matches(self, self._on_matches)
        self.relayed = 0

    def _on_matches(self, data: bytes) -> bool:
        try:
            msg = parse_cloud(data)
            matches = read_matches(msg)
        except AdapterError as err:
            self.get_logger().warning(f"dropped a malformed matches cloud: {err}")
            return True
        extra = matches.extra
        dtype, _ = output_dtype(extra.dtype if extra.dtype.names else None)
        # The pixels as the node's kernel reads them: the view of the message when there is
        # one (no cast, as in the node), else the float64 arrays.
        pixels = matches.pixels
        if pixels is None:
            pixels = np.concatenate((matches.x0, matches.x1), axis=1)
        # Packed as the node packs its output: records written into the serialised message,
        # which is published as bytes.
        stamp = stamp_to_ns(msg.header.stamp)
        cloud = SerializedCloud(stamp, msg.header.frame_id, dtype, pixels.shape[0])
        out = cloud.points
        for k, name in enumerate(("x", "y", "z", "reprojection_error")):
            out[name] = pixels[:, k]
        for name in extra.dtype.names or ():
            out[name] = extra[name]
        cloud.is_dense = True
        self._pub.publish(cloud.data.tobytes())
        self.relayed += 1
        return True  # the node's take_queued goes on likewise while no frame waits


def relay_main(args: list[str] | None = None) -> int:
    """Run :class:`RelayNode` until SIGINT or SIGTERM (the benchmark's child process).

    Parameters
    ----------
    args : list of str, optional
        Command line with ROS arguments; ``sys.argv`` when omitted.

    Returns
    -------
    int
        0 after a clean shutdown.
    """
    keep_freed_memory()  # as triangulation_node does, so the two differ only in their work
    rclpy.init(args=args)
    node: RelayNode | None = None
    executor = SingleThreadedExecutor()
    try:
        node = RelayNode()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def glue_process_frame(
    real: Callable[..., FrameOutput],
) -> Callable[..., FrameOutput]:
    """Return a stand-in for ``process_frame`` that triangulates only the first frame of a size.

    Every later frame with as many matches gets that frame's output with its own stamp (and,
    when ``serialized``, the points copied into its own serialised message, as the real fast
    path writes them into one): a bound, not a result.

    Parameters
    ----------
    real : callable
        :func:`tri_node.pipeline.process_frame`.

    Returns
    -------
    callable
        Same signature as ``process_frame``.
    """
    first: dict[int, FrameOutput] = {}

    def process_frame(frame: Any, config: Any, *, serialized: bool = False) -> FrameOutput:
        n = int(frame.matches.extra.shape[0])
        output = first.get(n)
        if output is None:
            output = first[n] = real(frame, config)
        wire = None
        if serialized:
            wire = SerializedCloud.from_points(
                frame.stamp_ns, frame.frame_id, output.points, is_dense=output.is_dense
            )
        return dataclasses.replace(output, stamp_ns=frame.stamp_ns, serialized=wire)

    return process_frame


def main(argv: Sequence[str] | None = None) -> int:
    """Run one process under test: ``python -m tri_node.bench.relay [OPTIONS] --ros-args ...``.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments after the program name; ``sys.argv[1:]`` when omitted. The ROS arguments
        are read from ``sys.argv`` by rclpy.

    Returns
    -------
    int
        What the process's own main returns.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    own = argv[: argv.index("--ros-args")] if "--ros-args" in argv else argv
    parser = argparse.ArgumentParser(prog="python -m tri_node.bench.relay")
    which = parser.add_mutually_exclusive_group()
    which.add_argument(CHILD_FLAGS["glue"], dest="target", action="store_const", const="glue")
    which.add_argument(CHILD_FLAGS["node"], dest="target", action="store_const", const="node")
    parser.add_argument(TIMING_FLAG, dest="timing", type=Path, metavar="PATH")
    args = parser.parse_args(own)
    if args.target == "glue":  # before the timers, which then time the stand-in
        ros_node.process_frame = glue_process_frame(ros_node.process_frame)
    timers = None
    if args.timing is not None:
        timers = CallbackTimers()
        timers.install(ros_node=None if args.target is None else ros_node)
    try:
        return relay_main() if args.target is None else ros_node.main()
    finally:
        if timers is not None:
            timers.dump(args.timing)


if __name__ == "__main__":
    sys.exit(main())
