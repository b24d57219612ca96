"""``tri_node demo``: one synthetic stereo frame through the live node, over real DDS.

Until the bag demo exists this is the project's main job: it starts ``triangulation_node``
in-process, publishes two camera_info messages and one matches cloud of a seeded synthetic scene
(a rectified 640x480 pair, focal length 700 px, baseline 0.3 m, about 500 points with 0.5 px
noise), waits for the ``points`` cloud and prints how it compares with the known truth.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tri_node import scenes

__all__ = [
    "DEMO_BASELINE_M",
    "DEMO_IMAGE_SIZE",
    "DEMO_K",
    "DemoScene",
    "camera_info_message",
    "demo_scene",
    "main",
]

FloatArray = NDArray[np.float64]

#: Calibration of both demo cameras: focal length 700 px, principal point at the image centre.
DEMO_K: FloatArray = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])
DEMO_K.setflags(write=False)
#: Image size (width, height) in pixels.
DEMO_IMAGE_SIZE = (640, 480)
#: Distance between the camera centres (metres), along the left camera's x axis.
DEMO_BASELINE_M = 0.3


@dataclass(frozen=True)
class DemoScene:
    """A rectified stereo scene whose points are visible in both images.

    Attributes
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Left and right camera matrices (metres to pixels); ``P1[0, 3] = -fx * baseline`` as in
        a ROS stereo camera_info.
    X : ndarray, shape (N, 3)
        True points in the left camera's frame (metres).
    x0, x1 : ndarray, shape (N, 2)
        Noisy pixels in the left and right image.
    sigma : float
        Pixel noise standard deviation per axis (pixels).
    """

    P0: FloatArray
    P1: FloatArray
    X: FloatArray
    x0: FloatArray
    x1: FloatArray
    sigma: float


def demo_scene(rng: np.random.Generator, *, n: int = 500, sigma: float = 0.5) -> DemoScene:
    """Draw the demo scene: points 2-8 m in front of a 0.3 m rectified pair, inside both images.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness (points and noise).
    n : int, optional
        Number of points ``N``, >= 0.
    sigma : float, optional
        Pixel noise standard deviation per axis (pixels), >= 0.

    Returns
    -------
    DemoScene
        ``N`` points whose exact projections fall inside the 640x480 images.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    width, height = DEMO_IMAGE_SIZE
    draw = max(4 * n, 16)
    scene = scenes.rectified(
        rng, n=draw, baseline=DEMO_BASELINE_M, distance=5.0, radius=3.0, sigma=sigma, K=DEMO_K
    )
    inside = np.ones(draw, dtype=bool)
    for x in (scene.x0_true, scene.x1_true):
        inside &= (x[:, 0] >= 0) & (x[:, 0] < width) & (x[:, 1] >= 0) & (x[:, 1] < height)
    inside &= scene.X[:, 2] >= 2.0
    keep = np.flatnonzero(inside)[:n]
    if keep.size < n:  # pragma: no cover - the ball is drawn four times larger than needed
        raise RuntimeError(f"only {keep.size} of {n} demo points fell inside both images")
    return DemoScene(
        P0=np.array(scene.P0),
        P1=np.array(scene.P1),
        X=scene.X[keep].copy(),
        x0=scene.x0[keep].copy(),
        x1=scene.x1[keep].copy(),
        sigma=float(sigma),
    )


def camera_info_message(
    P: NDArray[np.floating],
    *,
    stamp_ns: int,
    frame_id: str,
    K: NDArray[np.floating] | None = None,
    D: Sequence[float] = (),
    R: NDArray[np.floating] | None = None,
    distortion_model: str = "plumb_bob",
    size: tuple[int, int] = DEMO_IMAGE_SIZE,
) -> Any:
    """Build an rclpy ``sensor_msgs/CameraInfo`` for a camera.

    Parameters
    ----------
    P : ndarray, shape (3, 4)
        Projection matrix of the rectified image (metres to pixels).
    stamp_ns : int
        ``header.stamp`` (nanoseconds).
    frame_id : str
        ``header.frame_id``.
    K : ndarray, shape (3, 3), optional
        Intrinsics of the raw image; default ``P[:, :3]``.
    D : sequence of float, optional
        Distortion coefficients (plumb_bob: k1, k2, t1, t2, k3); default none.
    R : ndarray, shape (3, 3), optional
        Rectification rotation; default identity.
    distortion_model : str, optional
        ``plumb_bob``, ``rational_polynomial`` or ``equidistant``.
    size : tuple of int, optional
        Image (width, height) in pixels.

    Returns
    -------
    sensor_msgs.msg.CameraInfo
        The message.
    """
    from sensor_msgs.msg import CameraInfo

    from tri_node.pipeline import ns_to_stamp

    P = np.asarray(P, dtype=np.float64)
    msg = CameraInfo()
    msg.header.stamp.sec, msg.header.stamp.nanosec = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.width, msg.height = int(size[0]), int(size[1])
    msg.distortion_model = distortion_model
    msg.d = [float(v) for v in D]
    msg.k = np.asarray(P[:, :3] if K is None else K, dtype=np.float64).ravel()
    msg.r = np.asarray(np.eye(3) if R is None else R, dtype=np.float64).ravel()
    msg.p = P.ravel()
    return msg


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="tri_node demo",
        description=(
            "Publish one synthetic stereo frame to an in-process triangulation_node over DDS "
            "and summarise the cloud it publishes."
        ),
    )
    parser.add_argument("--points", type=int, default=500, help="number of matches (500)")
    parser.add_argument("--noise", type=float, default=0.5, help="pixel noise sigma (0.5 px)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (0)")
    parser.add_argument("--method", default="polynomial", help="triangulation method")
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds to wait (10)")
    args = parser.parse_args(argv)
    if args.points < 0 or args.noise < 0 or args.timeout <= 0:
        parser.error("--points and --noise must be >= 0 and --timeout > 0")
    return args


def main(argv: list[str]) -> int:
    """Run the demo.

    Parameters
    ----------
    argv : list of str
        Command-line arguments after ``demo`` (see ``tri_node demo --help``).

    Returns
    -------
    int
        0 if the cloud arrived with one point per match, 1 otherwise, 2 for bad arguments.
    """
    try:
        args = _parse(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import CameraInfo, PointCloud2, PointField
    from std_msgs.msg import Header

    from msg_adapters import create_matches, read_points
    from tri_node.node import POINTS_QOS, TriangulationNode
    from tri_node.pipeline import ns_to_stamp

    scene = demo_scene(np.random.default_rng(args.seed), n=args.points, sigma=args.noise)
    stamp_ns = time.time_ns()
    context = Context()
    rclpy.init(args=[], context=context)
    executor = SingleThreadedExecutor(context=context)
    nodes: list[Node] = []
    try:
        node = TriangulationNode(
            context=context, parameter_overrides=[Parameter("method", value=args.method)]
        )
        nodes.append(node)
        feeder = Node("tri_node_demo", context=context)
        nodes.append(feeder)
        for each in nodes:
            executor.add_node(each)
        received: list[PointCloud2] = []
        feeder.create_subscription(PointCloud2, "points", received.append, POINTS_QOS)
        publishers = [
            feeder.create_publisher(CameraInfo, "left/camera_info", 10),
            feeder.create_publisher(CameraInfo, "right/camera_info", 10),
            feeder.create_publisher(PointCloud2, "matches", 10),
        ]
        deadline = time.monotonic() + args.timeout
        while time.monotonic() < deadline and not (
            all(pub.get_subscription_count() > 0 for pub in publishers)
            and feeder.count_publishers("points") > 0
        ):
            executor.spin_once(timeout_sec=0.01)
        header = Header(frame_id="stereo_left")
        header.stamp.sec, header.stamp.nanosec = ns_to_stamp(stamp_ns)
        publishers[0].publish(
            camera_info_message(scene.P0, stamp_ns=stamp_ns, frame_id="stereo_left")
        )
        publishers[1].publish(
            camera_info_message(scene.P1, stamp_ns=stamp_ns, frame_id="stereo_right")
        )
        publishers[2].publish(
            create_matches(
                header, scene.x0, scene.x1, msg_class=PointCloud2, field_class=PointField
            )
        )
        while not received and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown()
        for each in nodes:
            each.destroy_node()
        rclpy.try_shutdown(context=context)

    if not received:
        print(f"tri_node demo: no cloud on 'points' within {args.timeout:g} s", file=sys.stderr)
        return 1
    cloud = read_points(received[0])
    if len(cloud) != scene.x0.shape[0]:
        print(
            f"tri_node demo: got {len(cloud)} points for {scene.x0.shape[0]} matches",
            file=sys.stderr,
        )
        return 1
    xyz = np.stack([cloud[name].astype(np.float64) for name in ("x", "y", "z")], axis=1)
    valid = np.isfinite(xyz).all(axis=1)
    error_3d = np.linalg.norm(xyz[valid] - scene.X[valid], axis=1)
    median_px = float(np.median(cloud["reprojection_error"][valid])) if valid.any() else np.nan
    median_m = float(np.median(error_3d)) if valid.any() else np.nan
    print(
        f"tri_node demo: method={args.method}, {len(cloud)} points for {scene.x0.shape[0]} "
        f"matches (noise {scene.sigma:g} px, seed {args.seed})\n"
        f"  valid fraction             {valid.mean() if len(valid) else 0.0:.3f}\n"
        f"  median reprojection error  {median_px:.3f} px\n"
        f"  median 3D error vs truth   {median_m * 1000.0:.1f} mm"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
