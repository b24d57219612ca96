"""``tri_node demo``: the live chain on the real Middlebury pair, over DDS, with a picture.

The main job of the project. A bag player publishes the Middlebury 2014 Motorcycle image pair
and its camera_info (the image bag, generated from the pinned scikit-image wheel on first use:
see :mod:`tri_node.data.middlebury`); the ``feature_matcher_node`` matches the images (SIFT, ratio
test, epipolar gate); the ``triangulation_node`` triangulates the matches; a recorder writes
``/matches`` and ``/points`` to ``out/demo/clouds/`` (rosbag2, MCAP). All of them run in this
process, each as its own node, and talk through real DDS (rclpy has no intra-process shortcut).
The player and the recorder are tri_node's stand-ins for ``ros2 bag``, which the project's
Python-only environment does not have (:class:`tri_node.bag.play.BagPlayer`,
:class:`tri_node.bag.record.BagRecorder`, the code behind ``tri_node play`` and ``tri_node
record``); the player publishes every topic with the QoS recorded in the bag.

It then prints a summary (frames, points, valid fraction, median reprojection error, median 3D
and depth error against Middlebury's ground-truth disparity) and draws ``out/demo/cloud.png``:
the left image with the matches coloured by triangulated depth, beside a top view of the cloud.

``tri_node demo --synthetic`` runs the earlier single synthetic frame instead (no images).
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tri_node.data import scenes
from tri_node.triangulation import METHODS

__all__ = [
    "DEFAULT_OUT",
    "DEMO_BASELINE_M",
    "DEMO_IMAGE_SIZE",
    "DEMO_K",
    "DemoResult",
    "DemoScene",
    "camera_info_message",
    "demo_scene",
    "main",
    "run_live",
    "run_synthetic",
]

FloatArray = NDArray[np.float64]

#: Where the demo writes its bag and picture, relative to the working directory (the
#: repository root under ``bash .ci/bootstrap demo``).
DEFAULT_OUT = Path("out") / "demo"

# --------------------------------------------------------------------------------------------
# The synthetic scene (kept for ``--synthetic`` and for the pipeline tests)
# --------------------------------------------------------------------------------------------

#: Calibration of both synthetic demo cameras: focal length 700 px, principal point centred.
DEMO_K: FloatArray = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])
DEMO_K.setflags(write=False)
#: Synthetic image size (width, height) in pixels.
DEMO_IMAGE_SIZE = (640, 480)
#: Distance between the synthetic camera centres (metres), along the left camera's x axis.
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
    """Draw the synthetic scene: points 2-8 m in front of a 0.3 m rectified pair.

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


# --------------------------------------------------------------------------------------------
# The live chain on the Middlebury pair
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DemoResult:
    """What the live demo produced.

    Attributes
    ----------
    summary : tri_node.bag.replay.Summary
        Frames, points, errors against the ground truth.
    bag : Path
        The recorded bag (``/matches`` and ``/points``).
    picture : Path or None
        The picture, None if it was not drawn.
    median_depth : float
        Median triangulated depth of the valid points (metres).
    seconds : float
        Wall time from starting the nodes to the last cloud.
    """

    summary: Any
    bag: Path
    picture: Path | None
    median_depth: float
    seconds: float


def _qos_reliable(*topics_and_entities: tuple[str, str]) -> list[Any]:
    """QoS override parameters making the given subscriptions/publishers reliable."""
    from rclpy.parameter import Parameter

    return [
        Parameter(f"qos_overrides.{topic}.{entity}.reliability", value="reliable")
        for topic, entity in topics_and_entities
    ]


def run_live(
    *,
    out: Path,
    image_bag: Path,
    method: str = "polynomial",
    detector: str = "sift",
    timeout: float = 60.0,
    picture: bool = True,
    log: Callable[[str], object] = print,
) -> DemoResult:
    """Run the live chain once and evaluate it.

    Parameters
    ----------
    out : Path
        Output directory; ``out/clouds`` (bag) and ``out/cloud.png`` are replaced.
    image_bag : Path
        Bag with ``/left/image_rect``, ``/right/image_rect``, both camera_infos and
        ``/ground_truth/disparity``; generated from scikit-image if missing.
    method : str, optional
        Triangulation method.
    detector : str, optional
        ``sift`` or ``orb``.
    timeout : float, optional
        Longest wait for the graph to connect and for the clouds (seconds).
    picture : bool, optional
        Draw ``cloud.png``.
    log : callable, optional
        Progress messages go here.

    Returns
    -------
    DemoResult
        Summary, paths and timings.

    Raises
    ------
    RuntimeError
        If the graph does not connect or no cloud arrives within ``timeout``.
    tri_node.bag.BagError
        If a bag cannot be read or written.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from tri_node.bag import BagReader
    from tri_node.bag.play import BagPlayer
    from tri_node.bag.record import BagRecorder
    from tri_node.data import middlebury
    from tri_node.matching.node import FeatureMatcherNode
    from tri_node.ros.node import TriangulationNode

    if not (image_bag / "metadata.yaml").is_file():
        log(f"generating the image bag {image_bag} from scikit-image's Middlebury data")
    middlebury.ensure_image_bag(image_bag)
    out.mkdir(parents=True, exist_ok=True)
    bag_path = out / "clouds"
    with BagReader(image_bag, require=("left/image_rect", "right/image_rect")) as bag:
        pairs = bag.topics["left/image_rect"].count

    started = time.monotonic()
    context = Context()
    rclpy.init(args=[], context=context)
    executor = MultiThreadedExecutor(num_threads=3, context=context)
    nodes: list[Any] = []
    recorder: BagRecorder | None = None
    spinner: threading.Thread | None = None
    try:
        triangulation = TriangulationNode(
            context=context,
            parameter_overrides=[
                Parameter("method", value=method),
                *_qos_reliable(
                    ("/matches", "subscription"),
                    ("/left/camera_info", "subscription"),
                    ("/right/camera_info", "subscription"),
                ),
            ],
        )
        nodes.append(triangulation)
        matcher = FeatureMatcherNode(
            context=context,
            parameter_overrides=[
                Parameter("detector", value=detector),
                Parameter("epipolar_gating", value="on"),
                *_qos_reliable(
                    ("/left/image_rect", "subscription"),
                    ("/right/image_rect", "subscription"),
                    ("/left/camera_info", "subscription"),
                    ("/right/camera_info", "subscription"),
                ),
            ],
        )
        nodes.append(matcher)
        record_node = Node("tri_node_demo_recorder", context=context)
        nodes.append(record_node)
        play_node = Node("tri_node_demo_player", context=context)
        nodes.append(play_node)
        for node in nodes[:3]:
            executor.add_node(node)
        recorder = BagRecorder(
            record_node, bag_path, ["matches", "points"], wait=timeout, force=True
        )
        player = BagPlayer(
            play_node,
            image_bag,
            topics=["left/camera_info", "right/camera_info", "left/image_rect", "right/image_rect"],
        )
        spinner = threading.Thread(target=executor.spin, name="demo-executor", daemon=True)
        spinner.start()
        if not _wait_connected(player, record_node, timeout):
            raise RuntimeError(f"the demo's nodes did not connect within {timeout:g} s")
        log(f"playing {image_bag.name}: {pairs} image pair(s) into the matcher")
        player.play()
        deadline = time.monotonic() + timeout

        def recorded() -> int:
            counts = recorder.counts if recorder is not None else {}
            return min(counts.get("/points", 0), counts.get("/matches", 0))

        while recorded() < pairs and time.monotonic() < deadline:
            time.sleep(0.01)
        if recorded() < pairs:
            raise RuntimeError(
                f"recorded {recorder.counts} for {pairs} image pair(s) within {timeout:g} s; "
                "expected one message per pair on /matches and on /points"
            )
        seconds = time.monotonic() - started
        recorder.close()
        recorder = None
    finally:
        if recorder is not None:
            recorder.abort()
        executor.shutdown()
        if spinner is not None:
            spinner.join(timeout=5.0)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    evaluation = _evaluate(bag_path, image_bag)
    png = None
    if picture:
        png = out / "cloud.png"
        _draw(png, evaluation)
    depths = evaluation.xyz[np.isfinite(evaluation.xyz).all(axis=1), 2]
    median_depth = float(np.median(depths)) if depths.size else math.nan
    return DemoResult(evaluation.summary, bag_path, png, median_depth, seconds)


def _wait_connected(player: Any, graph: Any, timeout: float) -> bool:
    """Wait until every link of the chain is matched in the DDS graph."""
    # Subscribers per topic: the matcher and the triangulation node read the camera_infos,
    # the triangulation node and the recorder read the matches, the recorder the points.
    wanted = {
        "/left/image_rect": 1,
        "/right/image_rect": 1,
        "/left/camera_info": 2,
        "/right/camera_info": 2,
        "/matches": 2,
        "/points": 1,
    }
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if player.wait_for_subscribers(0.0) and all(
            graph.count_subscribers(topic) >= count for topic, count in wanted.items()
        ):
            return True
        time.sleep(0.02)
    return False


@dataclass(frozen=True, eq=False)
class _Evaluation:
    summary: Any
    left: NDArray[np.uint8]
    uv: NDArray[np.float64]
    xyz: NDArray[np.float64]
    truth: NDArray[np.float64]


_GT_DTYPE = np.dtype([("x", np.float64), ("y", np.float64), ("z", np.float64), ("id", np.uint32)])


def _evaluate(bag_path: Path, image_bag: Path) -> _Evaluation:
    """Compare the recorded clouds with the ground truth of the image bag."""
    from msg_adapters import image_array, read_matches, read_points
    from tri_node.bag import BagReader, messages, normalize_topic
    from tri_node.bag.replay import EvaluationBuilder
    from tri_node.data import middlebury

    inputs = ("ground_truth/disparity", "left/image_rect")
    with BagReader(image_bag, require=inputs) as bag:
        decoded = {normalize_topic(m.topic): m.decode() for m in bag.messages(inputs)}
    disparity = image_array(decoded["ground_truth/disparity"])
    matches_by_stamp: dict[int, Any] = {}
    clouds: list[tuple[int, NDArray[np.void]]] = []
    with BagReader(bag_path, require=("matches", "points")) as bag:
        for message in bag.messages():
            msg = message.decode()
            if normalize_topic(message.topic) == "matches":
                matches_by_stamp[messages.stamp_ns(msg)] = read_matches(msg)
            else:
                clouds.append((messages.stamp_ns(msg), np.array(read_points(msg))))
    evaluation = EvaluationBuilder()
    uv, xyz, truth = [], [], []
    for stamp, matches in matches_by_stamp.items():
        true_xyz = middlebury.ground_truth_points(matches.x0, disparity)
        known = np.isfinite(true_xyz).all(axis=1)
        gt = np.zeros(int(known.sum()), dtype=_GT_DTYPE)
        gt["x"], gt["y"], gt["z"] = true_xyz[known].T
        gt["id"] = matches.extra["id"][known]
        evaluation.add_ground_truth(stamp, gt)
        truth.append(true_xyz[known])
    for stamp, points in clouds:
        evaluation.add_output(stamp, points, n_matches=points.shape[0])
        xyz.append(np.stack([points[n].astype(np.float64) for n in ("x", "y", "z")], axis=1))
        found = matches_by_stamp.get(stamp)
        if found is not None and found.x0.shape[0] == points.shape[0]:
            uv.append(found.x0)
        else:  # points were dropped (keep_invalid false): no pixel to draw them at
            uv.append(np.full((points.shape[0], 2), np.nan))
    return _Evaluation(
        summary=evaluation.summary(),
        left=image_array(decoded["left/image_rect"]),
        uv=np.concatenate(uv) if uv else np.zeros((0, 2)),
        xyz=np.concatenate(xyz) if xyz else np.zeros((0, 3)),
        truth=np.concatenate(truth) if truth else np.zeros((0, 3)),
    )


def _draw(path: Path, result: _Evaluation) -> None:
    """Draw the left image with the matches coloured by depth beside a top view."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = np.isfinite(result.xyz).all(axis=1) & np.isfinite(result.uv).all(axis=1)
    x, z = result.xyz[ok, 0], result.xyz[ok, 2]
    lo, hi = np.percentile(z, [2, 98]) if z.size else (0.0, 1.0)
    fig, (ax_img, ax_top) = plt.subplots(
        1, 2, figsize=(14, 6.2), width_ratios=[1.45, 1], layout="constrained"
    )
    ax_img.imshow(result.left)
    dots = ax_img.scatter(
        result.uv[ok, 0], result.uv[ok, 1], c=z, cmap="turbo", vmin=lo, vmax=hi, s=7, lw=0
    )
    ax_img.set_title("left image: matches coloured by triangulated depth")
    ax_img.set_axis_off()
    ax_top.scatter(
        result.truth[:, 0], result.truth[:, 2], s=5, c="0.75", lw=0, label="ground truth"
    )
    ax_top.scatter(x, z, c=z, cmap="turbo", vmin=lo, vmax=hi, s=5, lw=0, label="triangulated")
    ax_top.set_xlabel("x (m), left camera frame")
    ax_top.set_ylabel("z = depth (m)")
    ax_top.set_title("top view of the cloud")
    ax_top.set_xlim(np.percentile(x, 1) - 0.3, np.percentile(x, 99) + 0.3) if x.size else None
    ax_top.set_ylim(max(0.0, lo - 0.4), hi + 0.4)
    ax_top.grid(True, alpha=0.3)
    ax_top.legend(loc="lower right", markerscale=3)
    fig.colorbar(dots, ax=ax_top, label="depth (m)", shrink=0.9)
    summary = result.summary
    fig.suptitle(
        f"Middlebury 2014 Motorcycle through tri_node: {summary.valid} points, median depth "
        f"error {summary.median_depth_error * 1000.0:.1f} mm vs ground truth "
        f"({summary.compared} points)"
    )
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# The synthetic single frame (``--synthetic``)
# --------------------------------------------------------------------------------------------


def run_synthetic(args: argparse.Namespace) -> int:
    """Publish one synthetic frame to an in-process triangulation_node and summarise its cloud.

    Parameters
    ----------
    args : argparse.Namespace
        ``points``, ``noise``, ``seed``, ``method`` and ``timeout`` from the command line.

    Returns
    -------
    int
        0 if the cloud arrived with one point per match, 1 otherwise.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import CameraInfo, PointCloud2, PointField
    from std_msgs.msg import Header

    from msg_adapters import create_matches, read_points
    from tri_node.pipeline import ns_to_stamp
    from tri_node.ros.node import TriangulationNode, points_qos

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
        feeder.create_subscription(PointCloud2, "points", received.append, points_qos())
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
        f"  valid fraction             {valid.mean() if valid.size else 0.0:.3f}\n"
        f"  median reprojection error  {median_px:.3f} px\n"
        f"  median 3D error vs truth   {median_m * 1000.0:.1f} mm"
    )
    return 0


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------

_SYNTHETIC_DEFAULTS = {"points": 500, "noise": 0.5, "seed": 0}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tri_node demo",
        description=(
            "Run the live chain on the Middlebury Motorcycle pair over DDS: bag player -> "
            "feature_matcher_node -> triangulation_node -> recorder; print a summary against "
            "the ground truth and draw out/demo/cloud.png."
        ),
    )
    parser.add_argument(
        "--method", default="polynomial", choices=METHODS, help="triangulation method (polynomial)"
    )
    parser.add_argument("--detector", default="sift", choices=("sift", "orb"), help="(sift)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory")
    parser.add_argument(
        "--image-bag",
        type=Path,
        default=None,
        help="image bag to play (default out/bags/middlebury_motorcycle_images, made if missing)",
    )
    parser.add_argument("--no-picture", action="store_true", help="do not draw cloud.png")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds to wait (60)")
    synthetic = parser.add_argument_group(
        "synthetic single frame (instead of the images; implied by any of its options)"
    )
    synthetic.add_argument("--synthetic", action="store_true", help="run it")
    synthetic.add_argument("--points", type=int, default=None, help="number of matches (500)")
    synthetic.add_argument("--noise", type=float, default=None, help="pixel noise (0.5 px)")
    synthetic.add_argument("--seed", type=int, default=None, help="random seed (0)")
    return parser


def main(argv: Sequence[str]) -> int:
    """Run ``tri_node demo``.

    Parameters
    ----------
    argv : sequence of str
        Arguments after ``demo`` (see ``tri_node demo --help``).

    Returns
    -------
    int
        0 on success, 1 if the chain produced no cloud in time or a bag failed, 2 for bad
        arguments.
    """
    parser = _parser()
    try:
        args = parser.parse_args(list(argv))
        synthetic = args.synthetic or any(
            getattr(args, name) is not None for name in _SYNTHETIC_DEFAULTS
        )
        for name, default in _SYNTHETIC_DEFAULTS.items():
            if getattr(args, name) is None:
                setattr(args, name, default)
        if args.points < 0 or args.noise < 0 or args.timeout <= 0:
            parser.error("--points and --noise must be >= 0 and --timeout > 0")
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2
    if synthetic:
        return run_synthetic(args)

    from tri_node.bag import BagError
    from tri_node.data import middlebury

    image_bag = args.image_bag or middlebury.IMAGE_BAG_DEFAULT
    try:
        result = run_live(
            out=args.out,
            image_bag=image_bag,
            method=args.method,
            detector=args.detector,
            timeout=args.timeout,
            picture=not args.no_picture,
            log=lambda text: print(f"tri_node demo: {text}", file=sys.stderr),
        )
    except (RuntimeError, BagError) as err:
        print(f"tri_node demo: error: {err}", file=sys.stderr)
        return 1
    summary = result.summary
    print(
        f"tri_node demo: Middlebury 2014 Motorcycle (quarter size) through DDS: player -> "
        f"feature_matcher_node ({args.detector}) -> triangulation_node (method={args.method}) "
        f"-> recorder, {result.seconds:.1f} s"
    )
    for line in summary.lines(unit="mm", scale=1000.0):
        print(line)
    print(f"  median depth                 {result.median_depth:.2f} m")
    print(f"  bag                          {result.bag}")
    if result.picture is not None:
        print(f"  picture                      {result.picture}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
