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
and depth error against Middlebury's ground-truth disparity, and whether every point's ``rgb``
is the left image's colour at its match: the demo fails if not) and draws
``out/demo/cloud.png``: the left image with the matches coloured by triangulated depth, beside
a top view of the cloud with the points in their ``rgb`` colour (depth colours for a cloud
without ``rgb``).

``tri_node demo --synthetic`` runs a single synthetic frame instead (no images).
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

from tri_node.data.stereo import (
    DEMO_BASELINE_M,
    DEMO_IMAGE_SIZE,
    DEMO_K,
    LEFT_FRAME,
    RIGHT_FRAME,
    camera_info_message,
    demo_scene,
)
from tri_node.triangulation import METHODS

__all__ = [
    "DEFAULT_OUT",
    "DEMO_BASELINE_M",
    "DEMO_IMAGE_SIZE",
    "DEMO_K",
    "DemoResult",
    "camera_info_message",
    "demo_scene",
    "main",
    "run_live",
    "run_synthetic",
]


#: Where the demo writes its bag and picture, relative to the working directory (the
#: repository root under ``bash .ci/bootstrap demo``).
DEFAULT_OUT = Path("out") / "demo"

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
    rgb_points : int
        Points in the recorded clouds.
    rgb_equal : int
        Of them, those whose ``rgb`` field is the colour of the left image's pixel nearest to
        their match (none if the clouds have no ``rgb``).
    """

    summary: Any
    bag: Path
    picture: Path | None
    median_depth: float
    seconds: float
    rgb_points: int = 0
    rgb_equal: int = 0

    @property
    def rgb_ok(self) -> bool:
        """Whether there are points and every one carries its left pixel's colour."""
        return self.rgb_points > 0 and self.rgb_equal == self.rgb_points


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
    stop = threading.Event()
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
        spinner = threading.Thread(
            target=_spin_until, args=(executor, stop), name="demo-executor", daemon=True
        )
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
        stop.set()  # the spinner leaves the executor before it is shut down
        if spinner is not None:
            spinner.join(timeout=5.0)
        executor.shutdown()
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
    return DemoResult(
        evaluation.summary,
        bag_path,
        png,
        median_depth,
        seconds,
        rgb_points=evaluation.xyz.shape[0],
        rgb_equal=evaluation.rgb_equal,
    )


def _spin_until(executor: Any, stop: threading.Event) -> None:
    """Spin ``executor`` until ``stop`` is set.

    Unlike ``executor.spin()``, stopping this loop does not need ``executor.shutdown()``, which
    destroys the executor's guard condition (and then the caller its nodes) while a spinning
    thread may still be waiting on them: rclpy raises ``InvalidHandle`` in that thread.
    """
    while not stop.is_set():
        executor.spin_once(timeout_sec=0.05)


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
    #: Colour of each point from its ``rgb`` field, shape (M, 3); None without the field.
    rgb: NDArray[np.uint8] | None
    #: Points whose ``rgb`` is the left image's colour at their match.
    rgb_equal: int


def _left_colour(left: NDArray[Any], uv: NDArray[np.float64]) -> NDArray[np.uint32]:
    """``0x00RRGGBB`` of the left image's pixel nearest to each match (0 where none is)."""
    out = np.zeros(uv.shape[0], dtype=np.uint32)
    height, width = left.shape[:2]
    with np.errstate(invalid="ignore"):
        col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
        inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    pixel = left[row[inside].astype(np.intp), col[inside].astype(np.intp)].astype(np.uint32)
    if pixel.ndim == 1:  # a mono image: R = G = B
        pixel = np.repeat(pixel[:, None], 3, axis=1)
    out[inside] = (pixel[:, 0] << 16) | (pixel[:, 1] << 8) | pixel[:, 2]
    return out


_GT_DTYPE = np.dtype([("x", np.float64), ("y", np.float64), ("z", np.float64), ("id", np.uint32)])


def _evaluate(bag_path: Path, image_bag: Path) -> _Evaluation:
    """Compare the recorded clouds with the ground truth of the image bag."""
    from msg_adapters import image_array, read_matches, read_points
    from tri_node.bag import BagReader, messages, normalize_topic
    from tri_node.bag.replay import EvaluationBuilder
    from tri_node.data import middlebury
    from tri_node.matching.matcher import unpack_rgb

    inputs = ("ground_truth/disparity", "left/image_rect")
    with BagReader(image_bag, require=inputs) as bag:
        decoded = {normalize_topic(m.topic): m.decode() for m in bag.messages(inputs)}
    disparity = image_array(decoded["ground_truth/disparity"])
    left = image_array(decoded["left/image_rect"])
    matches_by_stamp: dict[int, Any] = {}
    clouds: list[tuple[int, NDArray[np.void]]] = []
    with BagReader(bag_path, require=("matches", "points")) as bag:
        for message in bag.messages():
            msg = message.decode()
            if normalize_topic(message.topic) == "matches":
                matches_by_stamp[messages.stamp_ns(msg)] = read_matches(msg)
            else:
                clouds.append((messages.stamp_ns(msg), np.array(read_points(msg))))
    # Every ground truth is added before the clouds: all of them wait for their cloud.
    evaluation = EvaluationBuilder(window=max(len(matches_by_stamp), 1))
    uv, xyz, truth, rgb = [], [], [], []
    has_rgb = bool(clouds) and all("rgb" in (points.dtype.names or ()) for _, points in clouds)
    rgb_equal = 0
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
        if has_rgb:  # compared as bits: the field holds 0x00RRGGBB, not a number
            bits = np.ascontiguousarray(points["rgb"], dtype=np.float32).view(np.uint32)
            pixel = np.isfinite(uv[-1]).all(axis=1)
            rgb_equal += int(np.count_nonzero(pixel & (bits == _left_colour(left, uv[-1]))))
            rgb.append(unpack_rgb(bits))
    return _Evaluation(
        summary=evaluation.summary(),
        left=left,
        uv=np.concatenate(uv) if uv else np.zeros((0, 2)),
        xyz=np.concatenate(xyz) if xyz else np.zeros((0, 3)),
        truth=np.concatenate(truth) if truth else np.zeros((0, 3)),
        rgb=(np.concatenate(rgb) if rgb else np.zeros((0, 3), np.uint8)) if has_rgb else None,
        rgb_equal=rgb_equal,
    )


def _draw(path: Path, result: _Evaluation) -> None:
    """Draw the left image with the matches coloured by depth beside a top view in rgb."""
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
    if result.rgb is not None:  # the points in their own colour, from the rgb field
        ax_top.scatter(x, z, c=result.rgb[ok] / 255.0, s=9, lw=0, label="triangulated (rgb)")
        ax_top.set_title("top view of the cloud, points in their rgb colour")
    else:
        ax_top.scatter(x, z, c=z, cmap="turbo", vmin=lo, vmax=hi, s=5, lw=0, label="triangulated")
        ax_top.set_title("top view of the cloud")
    ax_top.set_xlabel("x (m), left camera frame")
    ax_top.set_ylabel("z = depth (m)")
    ax_top.set_xlim(np.percentile(x, 1) - 0.3, np.percentile(x, 99) + 0.3) if x.size else None
    ax_top.set_ylim(max(0.0, lo - 0.4), hi + 0.4)
    ax_top.grid(True, alpha=0.3)
    ax_top.legend(loc="lower right", markerscale=3)
    # The depth scale belongs to the image's dots; beside the top view too when it uses it.
    depth_axes = ax_img if result.rgb is not None else ax_top
    fig.colorbar(dots, ax=depth_axes, label="depth (m)", shrink=0.9)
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
        header = Header(frame_id=LEFT_FRAME)
        header.stamp.sec, header.stamp.nanosec = ns_to_stamp(stamp_ns)
        publishers[0].publish(camera_info_message(scene.P0, stamp_ns=stamp_ns, frame_id=LEFT_FRAME))
        publishers[1].publish(
            camera_info_message(scene.P1, stamp_ns=stamp_ns, frame_id=RIGHT_FRAME)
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
        0 on success; 1 if the chain produced no cloud in time, a bag failed, or a point's
        ``rgb`` is not the left image's colour at its match; 2 for bad arguments.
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
    verdict = "equal" if result.rgb_ok else "equal: FAILED"
    print(f"  rgb vs left image            {result.rgb_equal} of {result.rgb_points} {verdict}")
    print(f"  bag                          {result.bag}")
    if result.picture is not None:
        print(f"  picture                      {result.picture}")
    if not result.rgb_ok:
        print(
            "tri_node demo: error: the cloud's rgb is not the left image's colour at every match",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
