"""The cost of one camera_info in the node: its own callback, a repeated and a new calibration.

A camera driver publishes a camera_info with every image, so a rig of V cameras sends V of them
a frame, nearly always with the calibration of the previous one. The node's camera_info
callback (:class:`tri_node.ros.TriangulationNode`, on the serialised bytes rclpy hands it) reads
the message in place and checks a projection matrix once: a repeated ``p`` costs a look-up.
This measures that callback, called directly on a node of three cameras (no DDS traffic: the
node is created in a context of its own, on the local host only), with:

* **repeated**: the same calibration with a new stamp each call (what a driver sends);
* **new matrix**: a different ``p`` each call (each one read and checked in full);
* **rclpy + check**: for reference, ``deserialize_message`` and ``projection_from_camera_info``
  on the same bytes, what a callback taking the message object would pay for each.

Time is the calling thread's CPU time, median of ``ROUNDS`` blocks of ``calls`` calls each.
"""

from __future__ import annotations

import os
import random
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["CameraInfoTiming", "format_camera_info", "time_camera_info"]

#: Blocks of calls per variant, alternated.
ROUNDS = 5
#: The rig: three cameras, the third the one timed.
CAMERAS = ("cam0", "cam1", "cam2")


@dataclass(frozen=True)
class CameraInfoTiming:
    """Median thread CPU time of one camera_info, in microseconds."""

    repeated_us: float
    new_matrix_us: float
    rclpy_us: float
    calls: int


def _serialized(count: int, *, vary_p: bool) -> list[bytes]:
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import CameraInfo

    K = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])
    msg = CameraInfo()
    msg.header.frame_id = "cam2_optical_frame"
    msg.width, msg.height = 640, 480
    msg.distortion_model = "plumb_bob"
    msg.d = [0.0] * 5
    msg.k = K.ravel().tolist()
    msg.r = np.eye(3).ravel().tolist()
    out = []
    for k in range(count):
        P = np.hstack([K, [[-140.0 - (k + 1 if vary_p else 0) * 1e-3], [0.0], [0.0]]])
        msg.p = P.ravel().tolist()
        msg.header.stamp.sec = 1_000 + k
        out.append(serialize_message(msg))
    return out


def _median_us(call: Callable[[bytes], object], datas: Sequence[bytes]) -> float:
    start = time.thread_time_ns()
    for data in datas:
        call(data)
    return (time.thread_time_ns() - start) / len(datas) / 1e3


def time_camera_info(calls: int = 2_000) -> CameraInfoTiming:
    """Time the node's camera_info callback (see the module docstring).

    Parameters
    ----------
    calls : int, optional
        Calls per block.

    Returns
    -------
    CameraInfoTiming
        The medians.
    """
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CameraInfo

    from msg_adapters import projection_from_camera_info
    from tri_node.ros import TriangulationNode

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randrange(1, 101)))
    context = rclpy.Context()
    rclpy.init(context=context, args=["tri_node_bench_camera_info"])
    node = None
    try:
        node = TriangulationNode(
            context=context,
            parameter_overrides=[
                Parameter("cameras", Parameter.Type.STRING_ARRAY, list(CAMERAS)),
                Parameter("camera_sync", Parameter.Type.STRING, "latest"),
            ],
        )
        callback = node.camera_info_callback(len(CAMERAS) - 1)
        repeated, changed = _serialized(calls, vary_p=False), _serialized(calls, vary_p=True)

        def rclpy_check(data: bytes) -> object:
            return projection_from_camera_info(deserialize_message(data, CameraInfo))

        runs: dict[str, list[float]] = {"repeated": [], "new": [], "rclpy": []}
        for _ in range(ROUNDS):
            runs["repeated"].append(_median_us(callback, repeated))
            runs["new"].append(_median_us(callback, changed))
            runs["rclpy"].append(_median_us(rclpy_check, repeated))
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    return CameraInfoTiming(
        repeated_us=statistics.median(runs["repeated"]),
        new_matrix_us=statistics.median(runs["new"]),
        rclpy_us=statistics.median(runs["rclpy"]),
        calls=calls,
    )


def format_camera_info(result: CameraInfoTiming) -> str:
    """Markdown table of :func:`time_camera_info`'s result."""
    return "\n".join(
        [
            "## camera_info in the node (3 cameras; the callback on serialised bytes)",
            "",
            f"median thread CPU per message over {ROUNDS} blocks of {result.calls:,} calls; "
            "target for a repeated calibration: at most 50 µs",
            "",
            "| camera_info | µs per message |",
            "|---|---:|",
            f"| repeated calibration, new stamp | {result.repeated_us:.1f} |",
            f"| new projection matrix each time | {result.new_matrix_us:.1f} |",
            f"| rclpy deserialisation + the full check (reference) | {result.rclpy_us:.1f} |",
        ]
    )
