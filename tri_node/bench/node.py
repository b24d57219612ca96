"""``tri_node bench node``: the live node's throughput against a relay over the same transport.

One driver (this process) publishes matches clouds and receives the clouds that come back; two
processes under test, started by the driver, sit between:

* **relay** (:class:`tri_node.bench.relay.RelayNode`): subscribes to ``matches`` (serialised,
  as the node does), reads the cloud into numpy (``msg_adapters.parse_cloud`` and
  ``read_matches``, the node's own reader), packs a cloud of the node's output layout and size
  (``x, y, z, reprojection_error`` FLOAT32 plus the carried fields, one point per match) with
  ``msg_adapters.SerializedCloud`` (the records written into the serialised message) and
  publishes it as bytes on ``points``: everything the node does except triangulating;
* **node**: ``triangulation_node`` itself (``python -m tri_node.ros.node``), cameras given as the
  ``left_p`` / ``right_p`` parameters so that only the matches travel;
* with ``--bound``, **glue** (:func:`tri_node.bench.relay.glue_process_frame`):
  ``triangulation_node`` with every frame's triangulation replaced by a copy of the first
  output of its size (the points packed into the frame's own serialised message): everything
  the node does but triangulating, so glue / relay is the most the node / relay ratio can
  reach with a free triangulation.

They run as separate processes with a ``SingleThreadedExecutor`` (as ``ros2 run`` would start
them), on the same DDS transport (Fast DDS over localhost), with the same QoS on both sides: the
node's ``matches`` subscription is switched from its sensor-data default to the benchmark's QoS
with the ``qos_overrides.<topic>.subscription.*`` parameters, and the relay declares the same
overridable QoS (:mod:`tri_node.bench.harness`). The driver (:mod:`tri_node.bench.driver`)
publishes pre-serialised messages (only the stamp is patched) and takes the returned clouds
serialised, so that its own cost per frame is one copy each way and the limit measured is the
transport's and the process under test's.

For each size N (matches per frame) and each process, in alternation (``--rounds`` times):

* **sustained throughput**: a closed loop with ``--window`` frames outstanding; a new frame is
  published each time a cloud comes back. *fps* = (frames received - 1) / (time from the first
  to the last receipt), median over rounds.
* **latency**: a second loop with one frame outstanding; publish to receipt in the driver's
  monotonic clock, p50 and p99 over every round.
* **CPU per frame**: user + system time of the process under test (``/proc/<pid>/stat``, every
  thread, DDS included) over the throughput loop divided by the frames it handled.
* with ``--callback-timing``, the thread CPU time of each process's ``matches`` callback, of
  its ``publish`` and of the node's ``process_frame`` (:mod:`tri_node.bench.callbacks`).

``--cameras N`` (N >= 3) measures a rig of N cameras instead: the node (and the glue) takes its
cameras from ``cam0/camera_info`` ... ``cam{N-1}/camera_info``, which the driver publishes,
restamped, before every frame's matches (as camera drivers publish one with every image), and
triangulates the frames of ``u0, v0, ..., u{N-1}, v{N-1}`` with the N-view method (``optimal``
unless ``--method`` says ``linear_eigen``); the relay gets the same matches. ``--camera-info``
does the same for a stereo rig (``left/camera_info``, ``right/camera_info``): the baseline of
the cost of camera_info traffic.
``--versus-stereo`` (with ``--cameras N``, N >= 3) measures that rig's node and glue against
the stereo rig of its first two cameras publishing camera_info with every frame, the two rigs
alternating round by round (:func:`run_versus_stereo`): the ratios of latency and CPU.

``--loss-test`` instead publishes open loop at ``--rate`` Hz for ``--loss-duration`` seconds
(10,000 matches at 30 Hz for 60 s by default) to the node with reliable QoS and the node's
default depth, and counts the frames that never came back.

DDS isolation: a random ``ROS_DOMAIN_ID`` is chosen if none is set and
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` is set for the driver and its children; the BLAS of
the children is limited to one thread (the machine is shared). Children are stopped with SIGINT
(then killed if they hang) whatever happens. The tables are :mod:`tri_node.bench.node_report`'s.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from tri_node.bench.callbacks import summarise
from tri_node.bench.common import (
    add_json_option,
    make_scene,
    parse_count,
    parse_positive,
    write_json,
)
from tri_node.bench.driver import (
    Driver,
    LossResult,
    Phase,
    Settings,
    SizeResult,
    camera_info_template,
    matches_template,
    percentile_ms,
)
from tri_node.bench.harness import (
    CONNECT_TIMEOUT,
    GLUE,
    TARGETS,
    Child,
    Target,
    params_file,
    ros_environment,
    start_child,
    start_children,
    timing_path,
)
from tri_node.bench.node_report import (
    format_callbacks,
    format_loss,
    format_results,
    format_versus_stereo,
    header_lines,
    json_phase,
    json_result,
)
from tri_node.ros import points_qos, sensor_qos
from tri_node.triangulation import METHODS, VIEW_METHODS

__all__ = [
    "DEFAULT_SIZES",
    "DEFAULT_WINDOW",
    "MIN_FRAMES",
    "QUICK_SIZES",
    "build_parser",
    "main",
    "run_benchmark",
    "run_loss_test",
    "run_versus_stereo",
]

DEFAULT_SIZES = (100, 1_000, 2_000, 10_000, 100_000)
QUICK_SIZES = (100, 1_000)
DEFAULT_WINDOW = 16
DEFAULT_DURATION = 2.0
DEFAULT_ROUNDS = 3
#: Frames per loop at least, even when ``--duration`` has passed.
MIN_FRAMES = 10


def run_benchmark(
    settings: Settings,
    *,
    targets: Sequence[Target] = TARGETS,
    profile_dir: Path | None = None,
    callback_timing: bool = False,
    progress: Callable[[str], None] | None = None,
) -> list[SizeResult]:
    """Measure each process under test at each size, alternating them round by round.

    Parameters
    ----------
    settings : Settings
        Sizes, window, loop duration (seconds), rounds, QoS, method and seed.
    targets : sequence of {"relay", "node", "glue"}, optional
        Processes to measure.
    profile_dir : Path, optional
        Run the processes under pyinstrument and write their reports here.
    callback_timing : bool, optional
        Time the processes' callbacks (:mod:`tri_node.bench.callbacks`): each result then
        holds its :class:`~tri_node.bench.callbacks.CallbackTiming`.
    progress : callable, optional
        Called with a line of text after each loop.

    Returns
    -------
    list of SizeResult
        One per (size, target), sizes in increasing order.
    """
    sizes = sorted(settings.sizes)
    rng = np.random.default_rng(settings.seed)
    scene = make_scene(sizes[-1], rng=rng)
    more_P, more_x = extra_cameras(scene.P0, scene.X, settings.cameras, rng=rng)
    if settings.cameras > 2:
        rig: tuple[str, ...] = tuple(f"cam{k}" for k in range(settings.cameras))
    else:
        rig = ("left", "right") if settings.camera_info else ()
    infos = [
        (f"{name}/camera_info", camera_info_template(P, frame_id=f"{name}_optical_frame"))
        for name, P in zip(rig, (scene.P0, scene.P1, *more_P), strict=False)
    ]
    env = ros_environment(settings.threads)
    results: list[SizeResult] = []
    windows: dict[tuple[Target, int], list[tuple[int, int]]] = {}
    with tempfile.TemporaryDirectory(prefix="tri_bench_node_") as tmp:
        timing_dir = Path(tmp) if callback_timing else None
        with start_children(
            targets,
            Path(tmp),
            env,
            reliable=settings.reliable,
            depth=settings.depth,
            cameras=(scene.P0, scene.P1),
            method=settings.method,
            profile_dir=profile_dir,
            timing_dir=timing_dir,
            rig=rig,
        ) as children:
            driver = Driver(
                targets, reliable=settings.reliable, depth=settings.depth, camera_infos=infos
            )
            try:
                driver.wait_connected(children, CONNECT_TIMEOUT)
                for n in sizes:
                    template = matches_template(
                        scene.x0[:n], scene.x1[:n], more=[x[:n] for x in more_x]
                    )
                    results += _measure_size(
                        driver, children, template, n, settings, windows, progress
                    )
            finally:
                driver.close()
        if timing_dir is not None:  # the processes have exited: their timers are written
            results = [
                dataclasses.replace(
                    r,
                    callbacks=summarise(
                        timing_path(timing_dir, r.target), windows[(r.target, r.n)]
                    ),
                )
                for r in results
            ]
    return results


def run_versus_stereo(
    settings: Settings, *, progress: Callable[[str], None] | None = None
) -> tuple[list[SizeResult], list[SizeResult]]:
    """Measure a rig of ``settings.cameras`` against the stereo rig of its first two cameras.

    Both rigs publish a camera_info per camera with every frame; the stereo node triangulates
    with ``polynomial`` (the two-view optimum), the rig with ``settings.method``. Each rig's
    node and glue (the node without its triangulation) are measured, the two rigs alternating
    round by round (stereo first in even rounds, the rig first in odd ones), each round a
    :func:`run_benchmark` of its own processes.

    Parameters
    ----------
    settings : Settings
        The rig's settings (``cameras`` >= 3); ``rounds`` rounds of each rig.
    progress : callable, optional
        Called with a line of text after each loop.

    Returns
    -------
    stereo, rig : list of SizeResult
        Each rig's node and glue at each size, the loops of every round together.
    """
    if settings.cameras < 3:
        raise ValueError(
            f"a rig of 3 or more cameras is compared with stereo, got {settings.cameras}"
        )
    one = dataclasses.replace(settings, rounds=1)
    stereo = dataclasses.replace(one, cameras=2, camera_info=True, method="polynomial")
    runs: dict[str, list[SizeResult]] = {"stereo": [], "rig": []}
    for k in range(settings.rounds):
        order = [("stereo", stereo), ("rig", one)]
        for name, rig in order if k % 2 == 0 else order[::-1]:
            if progress is not None:
                progress(f"round {k + 1}: {rig.cameras} cameras")
            runs[name] += run_benchmark(rig, targets=("node", GLUE), progress=progress)
    return _merged(runs["stereo"]), _merged(runs["rig"])


def _merged(results: Sequence[SizeResult]) -> list[SizeResult]:
    """Join the loops of results of the same process and size (in their order)."""
    loops: dict[tuple[Target, int], tuple[list[Phase], list[Phase]]] = {}
    for r in results:
        thr, lat = loops.setdefault((r.target, r.n), ([], []))
        thr += r.throughput
        lat += r.latency
    return [
        SizeResult(target, n, tuple(thr), tuple(lat))
        for (target, n), (thr, lat) in sorted(loops.items(), key=lambda kv: kv[0][1])
    ]


def extra_cameras(
    P0: np.ndarray,
    X: np.ndarray,
    cameras: int,
    *,
    rng: np.random.Generator,
    sigma_px: float = 1.0,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Cameras 2, 3, ... of a rig of ``cameras`` and their noisy pixels of the points ``X``.

    Camera ``k`` has camera 0's intrinsics, its centre ``0.2 k`` m to the right and ``0.02 k``
    m down, and is turned ``1.5 k`` degrees towards the scene; the pixels have Gaussian noise of
    ``sigma_px`` per coordinate. Empty lists for a stereo pair.
    """
    K = P0[:, :3]
    Ps, xs = [], []
    X_h = np.column_stack((X, np.ones(X.shape[0])))
    for k in range(2, cameras):
        a = np.deg2rad(-1.5 * k)
        R = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
        centre = np.array([0.2 * k, 0.02 * k, 0.0])
        P = K @ R @ np.hstack((np.eye(3), -centre[:, None]))
        y = X_h @ P.T
        Ps.append(P)
        xs.append(
            np.ascontiguousarray(y[:, :2] / y[:, 2:] + rng.normal(0.0, sigma_px, (X.shape[0], 2)))
        )
    return Ps, xs


def _measure_size(
    driver: Driver,
    children: dict[Target, Child],
    template: bytearray,
    n: int,
    settings: Settings,
    windows: dict[tuple[Target, int], list[tuple[int, int]]],
    progress: Callable[[str], None] | None,
) -> list[SizeResult]:
    """Run the loops of one size through every process; note their spans in ``windows``."""
    targets = list(children)
    phases: dict[Target, tuple[list[Phase], list[Phase]]] = {t: ([], []) for t in targets}
    for target in targets:  # warm-up: first calls, allocations, DDS buffers
        driver.run(target, template, n, window=1, duration=0.0, min_frames=3)
    for _ in range(settings.rounds):
        for target in targets:
            child = children[target]
            child.check_alive()
            start = time.monotonic_ns()
            thr = driver.run(
                target,
                template,
                n,
                window=settings.window,
                duration=settings.duration,
                min_frames=MIN_FRAMES,
                cpu=child.cpu_seconds,
            )
            lat = driver.run(
                target,
                template,
                n,
                window=1,
                duration=settings.duration / 2,
                min_frames=MIN_FRAMES,
                cpu=child.cpu_seconds,
            )
            windows.setdefault((target, n), []).append((start, time.monotonic_ns()))
            phases[target][0].append(thr)
            phases[target][1].append(lat)
            if progress is not None:
                progress(
                    f"N={n:>7,} {target:<5} {thr.fps:9.1f} fps, "
                    f"p50 {percentile_ms(lat.latencies_s, 50):8.2f} ms, "
                    f"CPU {thr.cpu_ms_per_frame:7.2f} ms/frame, "
                    f"lost {thr.lost + lat.lost}, late {thr.late + lat.late}"
                )
    return [SizeResult(t, n, tuple(thr), tuple(lat)) for t, (thr, lat) in phases.items()]


def run_loss_test(
    *,
    n: int,
    rate_hz: float,
    duration: float,
    method: str,
    seed: int,
    progress: Callable[[str], None] | None = None,
) -> LossResult:
    """Publish ``n`` matches per frame at ``rate_hz`` to the node and count what comes back.

    QoS: reliable on ``matches`` and ``points``, the node's default depths (5 for its
    sensor-data ``matches`` subscription, 10 for ``points``); the driver uses depth 10.

    Parameters
    ----------
    n : int
        Matches per frame.
    rate_hz : float
        Publishing rate (Hz), open loop.
    duration : float
        Publishing time (seconds).
    method : str
        Triangulation method of the node.
    seed : int
        Seed of the scene.
    progress : callable, optional
        Called with a line of text when the loop is done.

    Returns
    -------
    LossResult
        Frames sent, received and lost; latencies; the node's CPU time.
    """
    scene = make_scene(n, rng=np.random.default_rng(seed))
    P0, P1, x0, x1 = scene.P0, scene.P1, scene.x0, scene.x1
    env = ros_environment()
    with tempfile.TemporaryDirectory(prefix="tri_bench_loss_") as tmp:
        workdir = Path(tmp)
        params = params_file(
            workdir / "node.yaml",
            "node",
            reliable=True,
            depth=sensor_qos().depth,
            points_depth=points_qos().depth,
            cameras=(P0, P1),
            method=method,
        )
        child = start_child("node", params, workdir / "node.log", env)
        try:
            driver = Driver(["node"], reliable=True, depth=10)
            try:
                driver.wait_connected({"node": child}, CONNECT_TIMEOUT)
                template = matches_template(x0, x1)
                driver.run("node", template, n, window=1, duration=0.0, min_frames=3)
                phase = driver.run(
                    "node",
                    template,
                    n,
                    window=0,
                    duration=duration,
                    min_frames=0,
                    rate_hz=rate_hz,
                    cpu=child.cpu_seconds,
                )
            finally:
                driver.close()
            child.check_alive()
        finally:
            child.stop()
    if progress is not None:
        progress(
            f"loss test: sent {phase.sent}, received {phase.received}, lost {phase.lost}, "
            f"late {phase.late}"
        )
    return LossResult(phase, rate_hz, duration)


def build_parser() -> argparse.ArgumentParser:
    """Return the parser of ``tri_node bench node``."""
    parser = argparse.ArgumentParser(
        prog="tri_node bench node",
        description="Throughput, latency and CPU per frame of triangulation_node against a "
        "relay that only converts messages, over the same DDS transport and QoS "
        "(see docs/BENCHMARKS.md).",
    )
    parser.add_argument(
        "--sizes",
        type=parse_count,
        nargs="+",
        metavar="N",
        help="matches per frame (default: " + " ".join(map(str, DEFAULT_SIZES)) + ")",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="a smoke run: N = 100 and 1000, one round of 0.3 s loops (options given win)",
    )
    parser.add_argument(
        "--window",
        type=parse_count,
        default=DEFAULT_WINDOW,
        help=f"frames outstanding in the throughput loop (default {DEFAULT_WINDOW})",
    )
    parser.add_argument(
        "--duration",
        type=parse_positive,
        help=f"seconds per throughput loop (default {DEFAULT_DURATION:g}; latency loops get "
        "half); each loop also runs at least 10 frames",
    )
    parser.add_argument(
        "--rounds",
        type=parse_count,
        help=f"alternations relay/node per size (default {DEFAULT_ROUNDS})",
    )
    parser.add_argument(
        "--best-effort",
        action="store_true",
        help="best-effort QoS on both topics instead of reliable",
    )
    parser.add_argument(
        "--method",
        choices=tuple(dict.fromkeys((*METHODS, *VIEW_METHODS))),
        help="the node's method (default polynomial, optimal with --cameras 3 or more)",
    )
    parser.add_argument(
        "--cameras",
        type=parse_count,
        default=2,
        metavar="N",
        help="cameras of the rig (default 2, given as parameters); 3 or more publish a "
        "camera_info each with every frame",
    )
    parser.add_argument(
        "--camera-info",
        action="store_true",
        help="with 2 cameras: take them from left/camera_info and right/camera_info, published "
        "with every frame, instead of parameters",
    )
    parser.add_argument(
        "--threads",
        type=parse_count,
        default=1,
        metavar="N",
        help="threads the core's compiled kernels may use in the processes under test "
        "(TRI_NODE_THREADS, default 1; the node's own default is the usable cores, at most 4)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene (default 0)")
    parser.add_argument(
        "--only", choices=(*TARGETS, GLUE), help="measure only this process (no ratio table)"
    )
    parser.add_argument(
        "--bound",
        action="store_true",
        help="also measure the node with its triangulation replaced by a copy (glue): the "
        "ratio the node could reach with a free triangulation",
    )
    parser.add_argument(
        "--versus-stereo",
        action="store_true",
        help="with --cameras 3 or more: measure the rig's node and glue against the stereo rig "
        "of its first two cameras, both publishing camera_info with every frame, alternated "
        "round by round (the ratios of latency and CPU)",
    )
    parser.add_argument(
        "--profile",
        type=Path,
        metavar="DIR",
        help="run the processes under pyinstrument; write DIR/profile_<process>.txt",
    )
    parser.add_argument(
        "--callback-timing",
        action="store_true",
        help="also time, in each process, the thread CPU of its matches callback, of publish "
        "and of the node's process_frame (the node then runs from tri_node.bench.relay)",
    )
    add_json_option(parser)
    loss = parser.add_argument_group("loss test")
    loss.add_argument(
        "--loss-test",
        action="store_true",
        help="instead: publish open loop to the node and count lost frames",
    )
    loss.add_argument(
        "--rate", type=parse_positive, default=30.0, help="publishing rate in Hz (default 30)"
    )
    loss.add_argument(
        "--loss-matches",
        type=parse_count,
        default=10_000,
        metavar="N",
        help="matches per frame (default 10000)",
    )
    loss.add_argument(
        "--loss-duration",
        type=parse_positive,
        default=60.0,
        metavar="S",
        help="publishing time in seconds (default 60)",
    )
    return parser


def main(argv: Sequence[str]) -> int:
    """Run ``tri_node bench node``; see ``tri_node bench node --help``.

    Parameters
    ----------
    argv : sequence of str
        Arguments after ``tri_node bench node``.

    Returns
    -------
    int
        0 on success; 1 if a process under test failed, or if the loss test lost a frame;
        2 when ``--profile`` has no pyinstrument.

    Raises
    ------
    SystemExit
        For a usage error (status 2) or ``--help`` (0), as argparse does.
    """
    args = build_parser().parse_args(list(argv))
    if args.profile is not None:
        if importlib.util.find_spec("pyinstrument") is None:
            print("tri_node bench node: --profile needs pyinstrument installed", file=sys.stderr)
            return 2
        args.profile.mkdir(parents=True, exist_ok=True)
        args.profile = args.profile.resolve()
    try:
        return _loss_test(args) if args.loss_test else _benchmark(args)
    except RuntimeError as err:  # a process under test failed
        print(f"tri_node bench node: {err}", file=sys.stderr)
        return 1


def _progress(line: str) -> None:
    print(f"[bench node] {line}", file=sys.stderr, flush=True)


def _benchmark(args: argparse.Namespace) -> int:
    """Run and print the benchmark of ``args``; return 0."""
    quick = args.quick
    if args.cameras < 2:
        print("tri_node bench node: --cameras must be 2 or more", file=sys.stderr)
        return 2
    method = args.method or ("polynomial" if args.cameras == 2 else "optimal")
    allowed = METHODS if args.cameras == 2 else VIEW_METHODS
    if method not in allowed:
        print(
            f"tri_node bench node: --method must be one of {', '.join(allowed)} with "
            f"{args.cameras} cameras, got {method!r}",
            file=sys.stderr,
        )
        return 2
    settings = Settings(
        sizes=tuple(args.sizes or (QUICK_SIZES if quick else DEFAULT_SIZES)),
        window=args.window,
        duration=args.duration or (0.3 if quick else DEFAULT_DURATION),
        rounds=args.rounds or (1 if quick else DEFAULT_ROUNDS),
        reliable=not args.best_effort,
        depth=max(10, args.window),
        method=method,
        seed=args.seed,
        cameras=args.cameras,
        camera_info=args.camera_info,
        threads=args.threads,
    )
    if args.versus_stereo:
        return _versus_stereo(args, settings)
    targets: tuple[Target, ...] = (args.only,) if args.only else TARGETS
    if args.bound and not args.only:
        targets = (*targets, GLUE)
    results = run_benchmark(
        settings,
        targets=targets,
        profile_dir=args.profile,
        callback_timing=args.callback_timing,
        progress=_progress,
    )
    print("# tri_node bench node\n")
    print("\n".join(header_lines(settings)) + "\n")
    print(format_results(results, settings))
    if args.callback_timing:
        print(format_callbacks(results))
    if args.json is not None:
        payload = {"settings": asdict(settings), "results": [json_result(r) for r in results]}
        write_json(args.json, payload)
    return 0


def _versus_stereo(args: argparse.Namespace, settings: Settings) -> int:
    """Run and print ``--versus-stereo``; return 0, or 2 for options it does not take."""
    unsupported = [
        flag
        for flag, given in (
            ("--cameras 2", settings.cameras < 3),
            ("--camera-info", args.camera_info),
            ("--only", args.only is not None),
            ("--bound", args.bound),
            ("--profile", args.profile is not None),
            ("--callback-timing", args.callback_timing),
        )
        if given
    ]
    if unsupported:
        print(
            f"tri_node bench node: --versus-stereo needs --cameras 3 or more and does not take "
            f"{', '.join(unsupported)}",
            file=sys.stderr,
        )
        return 2
    stereo, rig = run_versus_stereo(settings, progress=_progress)
    print("# tri_node bench node --versus-stereo\n")
    print("\n".join(header_lines(settings)) + "\n")
    print(format_versus_stereo(stereo, rig, settings))
    if args.json is not None:
        payload = {
            "settings": asdict(settings),
            "stereo": [json_result(r) for r in stereo],
            "results": [json_result(r) for r in rig],
        }
        write_json(args.json, payload)
    return 0


def _loss_test(args: argparse.Namespace) -> int:
    """Run and print the loss test of ``args``; return 0 if every frame came back, else 1."""
    loss = run_loss_test(
        n=args.loss_matches,
        rate_hz=args.rate,
        duration=args.loss_duration,
        method=args.method or "polynomial",
        seed=args.seed,
        progress=_progress,
    )
    print("# tri_node bench node --loss-test\n")
    print("\n".join(header_lines()) + "\n")
    print(format_loss(loss))
    if args.json is not None:
        phase = {**json_phase(loss.phase), "rate_hz": loss.rate_hz, "duration_s": loss.duration_s}
        write_json(args.json, {"loss_test": phase})
    return 0 if loss.phase.lost == 0 and loss.phase.received == loss.phase.sent else 1
