"""``tri_node replay``: triangulate the matches of a recorded bag offline, without DDS.

The bag's messages are fed in log-time order to the very code the live node runs
(:func:`tri_node.pipeline.ingest_matches`, :class:`tri_node.pipeline.FrameAssembler`,
:func:`tri_node.pipeline.process_stream`, which gives what :func:`tri_node.pipeline.process_frame`
gives); only the transport differs. Every option of the
node is an option here (``--method``, ``--camera-sync``, ``--max-reprojection-error``, ...), and
``--cameras a,b,c`` names the cameras (default: ``left, right`` when the bag has their
camera_info topics, else every ``<name>/camera_info`` topic of the bag, sorted by name). The
clouds go to ``/points`` in a new rosbag2 bag (MCAP, metadata version 9), stamped and framed
as the node would publish them and logged at the log time of the message that completed the
frame; ``--copy-inputs`` copies the input messages too.

The output is written into a temporary directory and renamed at the end, so an interrupted run
leaves nothing behind; an existing output is replaced only with ``--force``. A missing,
truncated or corrupt bag, or one without the needed topics, stops the run with a message and
exit status 1.

At the end a summary is printed: frames, points, valid fraction, median reprojection error and,
when the bag has ``/ground_truth/points`` (aligned with the matches by ``id``), the median 3D
and depth errors (:mod:`tri_node.bag.summary`: counts exact, medians exact up to
``EXACT_VALUES`` values and within a stated bound past that, in memory that does not grow
with the bag); with three or more cameras, also per number of cameras that saw the points.
"""

from __future__ import annotations

import argparse
import re
import signal
import sys
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from msg_adapters import AdapterError, PointCloudError, parse_cloud, read_points
from tri_node.allocator import keep_freed_memory
from tri_node.bag import (
    POINT_CLOUD2,
    RELIABLE_QOS,
    BagError,
    BagMessage,
    BagReader,
    BagWriter,
    StampedDecoder,
    normalize_topic,
)
from tri_node.bag.summary import EvaluationBuilder, Summary
from tri_node.pipeline import (
    DEFAULT_CAMERAS,
    SYNC_MODES,
    Frame,
    FrameAssembler,
    FrameError,
    FrameOutput,
    MatchesLike,
    PipelineConfig,
    Problem,
    Report,
    ingest_matches,
    process_stream,
    stamp_to_ns,
)
from tri_node.triangulation import METHODS, VIEW_METHODS

__all__ = [
    "CAMERA_SUFFIX",
    "CAMERA_TOPICS",
    "GROUND_TRUTH_TOPIC",
    "MATCHES_TOPIC",
    "MAX_REPORTS",
    "POINTS_TOPIC",
    "EvaluationBuilder",
    "ReplayResult",
    "Summary",
    "add_pipeline_options",
    "bag_cameras",
    "config_from_args",
    "main",
    "replay",
]

#: Topics the replay reads (compared without leading slash) and writes.
MATCHES_TOPIC = "matches"
CAMERA_TOPICS = ("left/camera_info", "right/camera_info")
#: A camera ``<name>`` of the bag has the topic ``<name>/camera_info``.
CAMERA_SUFFIX = "/camera_info"
GROUND_TRUTH_TOPIC = "ground_truth/points"
POINTS_TOPIC = "/points"

#: Exit status for a bag that cannot be read or written.
EXIT_BAG = 1
#: Exit status for bad arguments.
EXIT_USAGE = 2
#: Problem reports a :class:`ReplayResult` keeps (the first ones; ``Summary.problems`` counts
#: every one).
MAX_REPORTS = 1_000


# --------------------------------------------------------------------------------------------
# Options: the node's parameters as command-line flags
# --------------------------------------------------------------------------------------------


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _parse_bool(text: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("true", "1", "yes", "on"):
        return True
    if lowered in ("false", "0", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _parse_matrix(text: str) -> tuple[float, ...]:
    if not text.strip():
        return ()
    try:
        return tuple(float(v) for v in text.replace(" ", ",").split(",") if v)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected 12 comma-separated numbers (row-major 3x4 P), got {text!r}"
        ) from None


def _parse_names(text: str) -> tuple[str, ...]:
    names = tuple(name.strip() for name in text.split(",") if name.strip())
    if len(names) < 2:
        raise argparse.ArgumentTypeError(
            f"expected two or more comma-separated camera names, got {text!r}"
        )
    return names


def add_pipeline_options(parser: argparse.ArgumentParser) -> None:
    """Add one flag per :class:`PipelineConfig` option (``method`` -> ``--method``, ...).

    Parameters
    ----------
    parser : argparse.ArgumentParser
        Parser to extend; the values land under the option names (``args.method``).
    """
    group = parser.add_argument_group("triangulation_node parameters")
    defaults = PipelineConfig()
    for f in fields(PipelineConfig):
        if not f.init:
            continue
        default = getattr(defaults, f.name)
        kwargs: dict[str, Any] = {"dest": f.name, "default": None}
        if f.name == "method":
            choices = tuple(dict.fromkeys((*METHODS, *VIEW_METHODS)))
            kwargs.update(
                choices=choices,
                help=f"triangulation method ({default} for two cameras, optimal for more)",
            )
        elif f.name == "cameras":
            kwargs.update(
                type=_parse_names,
                metavar="A,B[,C...]",
                help="camera names: <name>/camera_info per camera, u<k>, v<k> in the matches "
                "(default: left,right if the bag has them, else every <name>/camera_info topic, "
                "sorted)",
            )
        elif f.name == "camera_sync":
            kwargs.update(choices=SYNC_MODES, help=f"camera_info pairing ({default})")
        elif isinstance(default, bool):
            kwargs.update(
                type=_parse_bool, metavar="{true,false}", help=f"({str(default).lower()})"
            )
        elif isinstance(default, tuple):
            kwargs.update(type=_parse_matrix, metavar="P", help="12 numbers, row-major 3x4 (empty)")
        elif isinstance(default, int):
            kwargs.update(type=int, help=f"({default})")
        elif isinstance(default, float):
            kwargs.update(type=float, help=f"({default:g})")
        else:
            kwargs.update(help=f"({default!r})")
        group.add_argument(_flag(f.name), **kwargs)


def config_from_args(args: argparse.Namespace) -> PipelineConfig:
    """Build the pipeline configuration from the flags that were given.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of a parser extended by :func:`add_pipeline_options`.

    Returns
    -------
    PipelineConfig
        Defaults for every flag not given.

    Raises
    ------
    ValueError
        For an invalid value or combination (the message names it).
    """
    values = {
        f.name: getattr(args, f.name)
        for f in fields(PipelineConfig)
        if f.init and getattr(args, f.name, None) is not None
    }
    return PipelineConfig.from_mapping(values)


# --------------------------------------------------------------------------------------------
# The replay
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReplayResult:
    """Outcome of :func:`replay`.

    Attributes
    ----------
    summary : Summary
        Frames, points, errors and problems.
    messages : int
        Input messages read.
    reports : tuple of tri_node.pipeline.Report
        The problems, in order (the node would have logged each as a warning): the first
        :data:`MAX_REPORTS` of them (``summary.problems`` counts every one).
    world_units : str
        Unit of the world frame from the bag's ``custom_data`` (``tri_node.world_units``, e.g.
        ``m``); empty when the bag does not say.
    config : PipelineConfig or None
        The options the replay ran with (its cameras and method as resolved for the bag).
    """

    summary: Summary
    messages: int
    reports: tuple[Report, ...]
    world_units: str = ""
    config: PipelineConfig | None = None


class _Progress:
    """A one-line progress bar on a terminal stream (silent when disabled)."""

    def __init__(self, total: int, stream: TextIO, *, enabled: bool) -> None:
        self._total = max(total, 1)
        self._stream = stream
        self._enabled = enabled
        self._last = -1.0

    def update(self, done: int, *, final: bool = False) -> None:
        if not self._enabled:
            return
        now = time.monotonic()
        if not final and now - self._last < 0.1:
            return
        self._last = now
        fraction = min(done / self._total, 1.0)
        width = 30
        filled = round(width * fraction)
        bar = "#" * filled + "." * (width - filled)
        self._stream.write(f"\r[{bar}] {100 * fraction:5.1f}% {done}/{self._total} messages")
        if final:
            self._stream.write("\n")
        self._stream.flush()


def bag_cameras(topics: Iterable[str], config: PipelineConfig | None = None) -> tuple[str, ...]:
    """Return the cameras a replay of a bag with ``topics`` uses when none are named.

    ``left, right`` when the bag has the camera_info of each of them not given as a parameter,
    else the names of every ``<name>/camera_info`` topic, sorted with numbers compared as
    numbers (``cam0, cam1, ..., cam10``), else ``left, right`` (whose topics are then missing).

    Parameters
    ----------
    topics : iterable of str
        The bag's topics (with or without leading slash).
    config : PipelineConfig, optional
        Its ``left_p`` / ``right_p`` stand for a missing left or right topic.

    Returns
    -------
    tuple of str
        The camera names.

    Examples
    --------
    >>> from tri_node.bag.replay import bag_cameras
    >>> bag_cameras(["/matches", "/left/camera_info", "/right/camera_info"])
    ('left', 'right')
    >>> bag_cameras(["/matches", "/cam10/camera_info", "/cam0/camera_info", "/cam2/camera_info"])
    ('cam0', 'cam2', 'cam10')
    """
    names = {normalize_topic(topic) for topic in topics}
    fixed = (PipelineConfig() if config is None else config).fixed_projections
    if all(topic in names or P is not None for topic, P in zip(CAMERA_TOPICS, fixed, strict=False)):
        return DEFAULT_CAMERAS
    found = sorted(
        (t[: -len(CAMERA_SUFFIX)] for t in names if t.endswith(CAMERA_SUFFIX)), key=_by_number
    )
    return tuple(found) if len(found) >= 2 else DEFAULT_CAMERAS


def _by_number(name: str) -> tuple[str | int, ...]:
    """Sort key putting ``cam2`` before ``cam10``: runs of digits compare as numbers."""
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name))


def replay(
    in_bag: str | Path,
    out_bag: str | Path,
    *,
    config: PipelineConfig | None = None,
    cameras: Sequence[str] | None = None,
    copy_inputs: bool = False,
    force: bool = False,
    progress: TextIO | None = None,
) -> ReplayResult:
    """Triangulate every frame of a bag with the node's pipeline and write the clouds.

    Parameters
    ----------
    in_bag : str or Path
        Input rosbag2 directory with ``matches`` and, unless given as ``left_p``/``right_p``,
        the camera_info of every camera: ``left/camera_info`` and ``right/camera_info`` for a
        stereo pair (names with or without leading slash).
    out_bag : str or Path
        Output bag directory, created with ``/points`` (sensor_msgs/msg/PointCloud2).
    config : PipelineConfig, optional
        The node's options; default ``PipelineConfig()``.
    cameras : sequence of str, optional
        The cameras (``<name>/camera_info`` each); by default those of ``config`` if it names
        others than ``left, right``, else those :func:`bag_cameras` finds in the bag. A
        method left to its default becomes that of the number of cameras.
    copy_inputs : bool, optional
        Copy every input message (with its topic, type and QoS) into the output too.
    force : bool, optional
        Replace an existing output bag.
    progress : text stream, optional
        Where to draw a progress bar (e.g. ``sys.stderr``); None draws nothing.

    Returns
    -------
    ReplayResult
        Summary and problem reports.

    Raises
    ------
    tri_node.bag.BagError
        If the input is missing, truncated, corrupt or lacks a topic, or the output exists
        (without ``force``), is the input, or cannot be written. No output is left behind.
    ValueError
        If the cameras are invalid, or the method given cannot be used with that many.
    """
    cfg = PipelineConfig() if config is None else config
    in_path, out_path = Path(in_bag), Path(out_bag)
    if out_path.exists() and not force:
        raise BagError(f"{out_path} exists; refusing to overwrite it (use --force)")
    if out_path.resolve() == in_path.resolve():
        raise BagError(f"the output {out_path} is the input bag; choose another path")
    reports: list[Report] = []
    read = 0
    with BagReader(in_path, require=[MATCHES_TOPIC]) as bag:
        topics = bag.topics
        if cameras is not None:
            cfg = cfg.with_cameras(cameras)
        elif cfg.cameras == DEFAULT_CAMERAS:
            cfg = cfg.with_cameras(bag_cameras(topics, cfg))
        camera_topics = cfg.camera_topics
        missing = [
            t
            for t, P in zip(camera_topics, cfg.fixed_projections, strict=True)
            if P is None and t not in topics
        ]
        if missing:
            present = ", ".join(sorted(topics)) or "none"
            raise BagError(
                f"bag {in_path} lacks the topic(s) {', '.join(missing)} (topics present: "
                f"{present}); name the cameras with --cameras"
            )
        camera_of = {topic: k for k, topic in enumerate(camera_topics)}
        assembler: FrameAssembler[MatchesLike] = FrameAssembler(cfg)
        evaluation = EvaluationBuilder(compare=GROUND_TRUTH_TOPIC in topics)
        world_units = bag.custom_data.get("tri_node.world_units", "")
        needed = {MATCHES_TOPIC, GROUND_TRUTH_TOPIC, *camera_topics}
        wanted = list(topics) if copy_inputs else [t for t in topics if t in needed]
        total = sum(topics[t].count for t in wanted)
        bar = _Progress(total, progress or sys.stderr, enabled=progress is not None)
        with BagWriter(out_path, force=force, custom_data=_custom(in_path, cfg)) as out:
            out.add_topic(POINTS_TOPIC, POINT_CLOUD2, qos=[RELIABLE_QOS])
            if copy_inputs:
                for name in wanted:
                    info = topics[name]
                    if info.name == POINTS_TOPIC or name == POINTS_TOPIC.lstrip("/"):
                        raise BagError(
                            f"{in_path} already has a {info.name} topic; replay it without "
                            "--copy-inputs"
                        )
                    out.add_topic(info.name, info.msgtype, qos=info.qos or (RELIABLE_QOS,))

            # The camera_infos of a fixed rig differ only in their stamps: decoded once.
            decoder = StampedDecoder()

            def stream() -> Iterator[tuple[int, Any]]:
                """Yield the bag's messages as frames, reports and raw copies, in log-time order."""
                nonlocal read
                for message in bag.messages(wanted):
                    read += 1
                    bar.update(read)
                    if copy_inputs:
                        yield message.log_time, message
                    name = normalize_topic(message.topic)
                    for item in _feed(name, message, assembler, decoder, camera_of):
                        yield message.log_time, item

            # Each frame's kernel runs on a worker thread while the next messages are read and
            # the previous frame is written (process_stream keeps the order, so the ground truth
            # meets the output of its frame a few items away).
            for log_time, item in process_stream(
                stream(), cfg, serialized=True, packed_errors=True
            ):
                if isinstance(item, BagMessage):
                    out.write_raw(item.topic, item.log_time, item.data)
                elif isinstance(item, _GroundTruth):
                    evaluation.add_ground_truth(item.stamp_ns, item.points)
                elif isinstance(item, Report):
                    _record(item, reports, evaluation)
                elif isinstance(item, FrameError):
                    _record(item.report, reports, evaluation)
                else:
                    output: FrameOutput = item
                    for report in output.reports:
                        _record(report, reports, evaluation)
                    # The fast path wrote the points into the message: no packing, no copy.
                    assert output.serialized is not None  # process_stream(serialized=True)
                    out.write_raw(POINTS_TOPIC, log_time, output.serialized.data.data)
                    evaluation.add_output(
                        output.stamp_ns,
                        output.points,
                        n_matches=output.stats.n_matches,
                        valid=output.valid,
                        valid_errors=output.valid_errors,
                    )
            bar.update(read, final=True)
        for _ in range(assembler.waiting):
            _record(
                Report(
                    Problem.NO_MATCHING_STAMP,
                    0,
                    "matches still waiting for their camera_info at the end of the bag",
                ),
                reports,
                evaluation,
            )
    return ReplayResult(
        summary=evaluation.summary(),
        messages=read,
        reports=tuple(reports),
        world_units=world_units,
        config=cfg,
    )


@dataclass(frozen=True, eq=False)
class _GroundTruth:
    """The ground truth of one frame, on its way to the evaluation in the stream's order."""

    stamp_ns: int
    points: NDArray[np.void]


def _feed(
    name: str,
    message: BagMessage,
    assembler: FrameAssembler[MatchesLike],
    decoder: StampedDecoder,
    camera_of: dict[str, int],
) -> list[Report | Frame[MatchesLike] | _GroundTruth]:
    """Hand one bag message to the assembler: its reports, then its frames (or ground truth).

    Matches go through :func:`tri_node.pipeline.ingest_matches`, as in the node: read in place
    (``msg_adapters.parse_cloud``) unless their bytes need ``BagMessage.decode``. camera_infos
    are decoded by ``decoder``: a repeated calibration is decoded once and handed on with each
    message's own stamp (the message object, and so the header the frames keep in
    ``camera_infos``, is the first of the run).
    """
    try:
        if name == MATCHES_TOPIC:
            assembly = ingest_matches(
                assembler,
                message.data if message.msgtype == POINT_CLOUD2 else message.decode(),
                decode=lambda _data: message.decode(),  # says what is wrong, or reads it
            )
            return [*assembly.notes, *assembly.dropped, *assembly.frames]
        camera = camera_of.get(name)
        if camera is not None:
            stamp, msg = decoder.decode_stamped(message)
        elif name == GROUND_TRUTH_TOPIC:
            msg = _read_cloud(message)
            stamp = stamp_to_ns(msg.header.stamp)
        else:
            return []
    except AttributeError as err:
        raise BagError(
            f"{message.topic} holds {message.msgtype}, which has no header.stamp"
        ) from err
    if name == GROUND_TRUTH_TOPIC:
        try:
            points = read_points(msg)
        except AdapterError as err:
            raise BagError(f"malformed ground truth at stamp {stamp} ns: {err}") from err
        missing = [n for n in ("x", "y", "z", "id") if n not in (points.dtype.names or ())]
        if missing:
            raise BagError(
                f"malformed ground truth at stamp {stamp} ns: no field {', '.join(missing)}"
            )
        return [_GroundTruth(stamp, points)]
    assert camera is not None
    assembly = assembler.add_camera_info(camera, stamp, msg)
    return [*assembly.notes, *assembly.dropped, *assembly.frames]


def _read_cloud(message: BagMessage) -> Any:
    """Return a PointCloud2 of the bag read in place (``msg_adapters.parse_cloud``).

    No copy and no deserialisation of the points; any other type, or bytes that
    ``parse_cloud`` cannot read, go through ``BagMessage.decode``.
    """
    if message.msgtype == POINT_CLOUD2:
        try:
            return parse_cloud(message.data)
        except PointCloudError:
            pass  # decode() says what is wrong, or reads an encoding parse_cloud does not
    return message.decode()


def _record(report: Report, reports: list[Report], evaluation: EvaluationBuilder) -> None:
    if len(reports) < MAX_REPORTS:
        reports.append(report)
    evaluation.note(report.problem.value)


def _custom(in_path: Path, cfg: PipelineConfig) -> dict[str, str]:
    options = {
        f.name: getattr(cfg, f.name)
        for f in fields(PipelineConfig)
        if f.init and getattr(cfg, f.name) != getattr(PipelineConfig(), f.name)
    }
    return {
        "tri_node.replay_of": in_path.name,
        "tri_node.options": ", ".join(f"{k}={v!r}" for k, v in options.items()) or "defaults",
    }


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tri_node replay",
        description=(
            "Triangulate the matches of a rosbag2 bag offline with the triangulation node's "
            "pipeline (no DDS) and write the clouds to /points in a new MCAP bag."
        ),
    )
    parser.add_argument("in_bag", metavar="IN_BAG", help="input bag directory")
    parser.add_argument("-o", "--output", required=True, metavar="OUT_BAG", help="output bag")
    parser.add_argument("--copy-inputs", action="store_true", help="copy the input messages")
    parser.add_argument("--force", action="store_true", help="replace an existing output")
    bar = parser.add_mutually_exclusive_group()
    bar.add_argument("--progress", dest="progress", action="store_true", default=None)
    bar.add_argument(
        "--no-progress",
        dest="progress",
        action="store_false",
        help="draw (or not) the progress bar; default: when stderr is a terminal",
    )
    add_pipeline_options(parser)
    return parser


#: Exit status after SIGINT or SIGTERM (the shell's 128 + SIGINT).
EXIT_INTERRUPTED = 130


def _interrupt(signum: int, frame: object) -> None:
    """Turn SIGTERM into KeyboardInterrupt, so clean-up code runs."""
    raise KeyboardInterrupt


def main(argv: Sequence[str]) -> int:
    """Run ``tri_node replay``.

    Parameters
    ----------
    argv : sequence of str
        Arguments after ``replay`` (see ``tri_node replay --help``).

    Returns
    -------
    int
        0 on success, 1 for a bag that cannot be read or written, 2 for bad arguments, 130
        after SIGINT or SIGTERM (nothing is written then).
    """
    parser = _parser()
    try:
        args = parser.parse_args(list(argv))
        try:
            config = config_from_args(args)
        except ValueError as err:
            parser.error(str(err))
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    show = sys.stderr.isatty() if args.progress is None else args.progress
    keep_freed_memory()
    # SIGTERM takes the same way out as SIGINT, so the temporary bag is removed either way.
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        result = replay(
            args.in_bag,
            args.output,
            config=config,
            cameras=args.cameras,
            copy_inputs=args.copy_inputs,
            force=args.force,
            progress=sys.stderr if show else None,
        )
    except BagError as err:
        print(f"tri_node replay: error: {err}", file=sys.stderr)
        return EXIT_BAG
    except ValueError as err:  # cameras, or a method, that the bag's rig cannot use
        print(f"tri_node replay: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("tri_node replay: interrupted; no output was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    used = result.config or config
    rig = "" if used.cameras == DEFAULT_CAMERAS else f"cameras={','.join(used.cameras)}, "
    print(
        f"tri_node replay: {args.in_bag} -> {args.output} ({rig}method={used.method}, "
        f"{result.messages} messages)"
    )
    if result.world_units == "m":
        lines = result.summary.lines(unit="mm", scale=1000.0)
    else:
        lines = result.summary.lines(unit=result.world_units or "world units")
    for line in lines:
        print(line)
    if result.summary.frames == 0:
        print("tri_node replay: warning: no frame was triangulated", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
