"""``tri_node replay``: triangulate the matches of a recorded bag offline, without DDS.

The bag's messages are fed in log-time order to the very code the live node runs
(:func:`tri_node.pipeline.ingest_matches`, :class:`tri_node.pipeline.FrameAssembler`,
:func:`tri_node.pipeline.process_stream`, which gives what :func:`tri_node.pipeline.process_frame`
gives); only the transport differs. Every option of the
node is an option here (``--method``, ``--camera-sync``, ``--max-reprojection-error``, ...). The
clouds go to ``/points`` in a new rosbag2 bag (MCAP, metadata version 9), stamped and framed
as the node would publish them and logged at the log time of the message that completed the
frame; ``--copy-inputs`` copies the input messages too.

The output is written into a temporary directory and renamed at the end, so an interrupted run
leaves nothing behind; an existing output is replaced only with ``--force``. A missing,
truncated or corrupt bag, or one without the needed topics, stops the run with a message and
exit status 1.

At the end a summary is printed: frames, points, valid fraction, median reprojection error and,
when the bag has ``/ground_truth/points`` (aligned with the matches by ``id``), the median 3D
and depth errors.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field, fields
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
from tri_node.pipeline import (
    LEFT,
    RIGHT,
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
from tri_node.triangulation import METHODS
from tri_node.triangulation.records import median

__all__ = [
    "CAMERA_TOPICS",
    "GROUND_TRUTH_TOPIC",
    "MATCHES_TOPIC",
    "POINTS_TOPIC",
    "EvaluationBuilder",
    "ReplayResult",
    "Summary",
    "add_pipeline_options",
    "config_from_args",
    "main",
    "replay",
]

#: Topics the replay reads (compared without leading slash) and writes.
MATCHES_TOPIC = "matches"
CAMERA_TOPICS = ("left/camera_info", "right/camera_info")
GROUND_TRUTH_TOPIC = "ground_truth/points"
POINTS_TOPIC = "/points"

#: Exit status for a bag that cannot be read or written.
EXIT_BAG = 1
#: Exit status for bad arguments.
EXIT_USAGE = 2


# --------------------------------------------------------------------------------------------
# Summary of a run (shared with the demo)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Summary:
    """What a replay (or the demo) produced.

    Attributes
    ----------
    frames : int
        Clouds produced.
    matches : int
        Matches in those frames.
    points : int
        Points published (``matches`` unless invalid points are dropped).
    valid : int
        Valid points (finite, in front of both cameras, within the thresholds).
    median_reprojection_error : float
        Median RMS reprojection error of the valid points (pixels); NaN without valid points.
    compared : int
        Valid points with a ground-truth point of the same ``id`` and stamp (0 without ground
        truth).
    median_error_3d : float
        Median distance to the ground-truth point (world units, metres for real data); NaN
        when nothing was compared.
    median_depth_error : float
        Median ``|z - z_true|`` (world units); NaN when nothing was compared.
    problems : dict of str to int
        How often each problem (:class:`tri_node.pipeline.Problem`) dropped or flagged
        something.
    """

    frames: int
    matches: int
    points: int
    valid: int
    median_reprojection_error: float
    compared: int
    median_error_3d: float
    median_depth_error: float
    problems: dict[str, int] = field(default_factory=dict)

    @property
    def valid_fraction(self) -> float:
        """Valid points per match (NaN without matches)."""
        return self.valid / self.matches if self.matches else math.nan

    def lines(self, *, unit: str = "world units", scale: float = 1.0) -> list[str]:
        """Return the summary as aligned text lines, for a terminal.

        Parameters
        ----------
        unit : str, optional
            Name of the unit the 3D errors are printed in.
        scale : float, optional
            Errors are multiplied by this first (e.g. 1000 for metres to ``mm``).
        """
        out = [
            f"  frames                       {self.frames}",
            f"  points                       {self.points} (from {self.matches} matches)",
            f"  valid fraction               {self.valid_fraction:.3f}",
            f"  median reprojection error    {self.median_reprojection_error:.3f} px",
        ]
        if self.compared:
            out += [
                f"  median 3D error vs truth     {self.median_error_3d * scale:.4g} {unit} "
                f"({self.compared} points with ground truth)",
                f"  median depth error vs truth  {self.median_depth_error * scale:.4g} {unit}",
            ]
        else:
            out.append("  ground truth                 none in the bag")
        for name, count in sorted(self.problems.items()):
            out.append(f"  problem {name:<21}{count}")
        return out


class EvaluationBuilder:
    """Accumulate output clouds and ground truth into a :class:`Summary`.

    Output points and ground truth are matched by stamp and ``id`` (the matches' ``id`` field
    that the pipeline carries into the output); either may arrive first. A later cloud with the
    stamp of an earlier one replaces it.

    Parameters
    ----------
    compare : bool, optional
        Keep the coordinates and ids of the output for the comparison with ground truth (the
        default). Without it ground truth is still counted but nothing is compared, and each
        cloud costs only its counts and the reprojection errors of its valid points.
    """

    def __init__(self, *, compare: bool = True) -> None:
        self._compare = compare
        self._outputs: dict[int, _FrameEvaluation] = {}
        self._truth: dict[int, NDArray[np.void]] = {}
        self._matches = 0
        self._problems: Counter[str] = Counter()

    def add_output(
        self,
        stamp: int,
        points: NDArray[np.void],
        *,
        n_matches: int,
        valid: NDArray[np.bool_] | None = None,
        valid_errors: NDArray[np.floating] | None = None,
    ) -> None:
        """Add one output cloud.

        Parameters
        ----------
        stamp : int
            Its stamp (nanoseconds).
        points : structured ndarray, shape (M,)
            Fields ``x, y, z, reprojection_error`` (NaN where invalid) and, to compare with
            ground truth, ``id``.
        n_matches : int
            Matches of the frame (>= M).
        valid : ndarray of bool, shape (M,), optional
            Which points are valid, if known (``FrameOutput.valid``); else a point is valid
            where x, y and z are finite.
        valid_errors : ndarray, shape (n_valid,), optional
            ``points["reprojection_error"][valid]`` if the caller has it packed
            (``FrameOutput.valid_errors``): kept as it is (do not change it), no copy.
        """
        names = points.dtype.names or ()
        if valid is None:
            valid = np.isfinite(points["x"]) & np.isfinite(points["y"]) & np.isfinite(points["z"])
        n_valid = int(np.count_nonzero(valid))
        error = points["reprojection_error"]
        if valid_errors is not None and valid_errors.shape == (n_valid,):
            valid_error = valid_errors
        else:
            valid_error = error.copy() if n_valid == valid.shape[0] else error[valid]
        kept = None
        if self._compare and "id" in names:
            kept = _columns(points, ("x", "y", "z", "id"))
        self._outputs[int(stamp)] = _FrameEvaluation(
            points=int(points.shape[0]), valid=n_valid, valid_error=valid_error, columns=kept
        )
        self._matches += int(n_matches)

    def add_ground_truth(self, stamp: int, points: NDArray[np.void]) -> None:
        """Add the ground truth of one frame (fields ``x, y, z, id``).

        Parameters
        ----------
        stamp : int
            Stamp of the frame (nanoseconds).
        points : structured ndarray, shape (K,)
            True points (world units) with the ``id`` of their match.
        """
        self._truth[int(stamp)] = _columns(points, ("x", "y", "z", "id"))

    def note(self, problem: str) -> None:
        """Count one problem (a :class:`tri_node.pipeline.Problem` value)."""
        self._problems[str(problem)] += 1

    @property
    def frames(self) -> int:
        """Output clouds added so far."""
        return len(self._outputs)

    def errors(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """3D and depth errors of every valid point with ground truth.

        Returns
        -------
        error_3d, error_depth : ndarray, shape (K,)
            ``|X - X_true|`` and ``|z - z_true|`` (world units).
        """
        e3: list[NDArray[np.float64]] = []
        ez: list[NDArray[np.float64]] = []
        for stamp, frame in self._outputs.items():
            truth = self._truth.get(stamp)
            out = frame.columns
            if truth is None or out is None or truth.size == 0:
                continue
            order = np.argsort(truth["id"], kind="stable")
            ids = truth["id"][order]
            pos = np.searchsorted(ids, out["id"])
            pos = np.clip(pos, 0, max(ids.size - 1, 0))
            hit = ids[pos] == out["id"]
            xyz = np.stack([out[n].astype(np.float64) for n in ("x", "y", "z")], axis=1)
            hit &= np.isfinite(xyz).all(axis=1)
            rows = order[pos[hit]]
            true_xyz = np.stack([truth[n].astype(np.float64) for n in ("x", "y", "z")], axis=1)
            diff = xyz[hit] - true_xyz[rows]
            e3.append(np.linalg.norm(diff, axis=1))
            ez.append(np.abs(diff[:, 2]))
        if not e3:
            return np.zeros(0), np.zeros(0)
        return np.concatenate(e3), np.concatenate(ez)

    def _median_reprojection_error(self) -> float:
        """Return the median of every kept valid error (``np.median`` of their concatenation)."""
        parts = [f.valid_error for f in self._outputs.values()]
        reproj = np.concatenate(parts) if parts else np.zeros(0)
        return median(reproj, overwrite=True)  # a fresh array

    def summary(self) -> Summary:
        """Build the summary of everything added so far."""
        frames = self._outputs.values()
        e3, ez = self.errors()
        return Summary(
            frames=len(self._outputs),
            matches=self._matches,
            points=sum(f.points for f in frames),
            valid=sum(f.valid for f in frames),
            median_reprojection_error=self._median_reprojection_error(),
            compared=int(e3.size),
            median_error_3d=median(e3, overwrite=True),
            median_depth_error=median(ez, overwrite=True),
            problems=dict(self._problems),
        )


@dataclass(frozen=True)
class _FrameEvaluation:
    """What the summary needs of one output cloud."""

    points: int
    valid: int
    valid_error: NDArray[np.floating]
    columns: NDArray[np.void] | None


def _columns(points: NDArray[np.void], names: Iterable[str]) -> NDArray[np.void]:
    """Copy the named fields that exist into a compact native-order array."""
    present = [n for n in names if n in (points.dtype.names or ())]
    dtype = [(n, points.dtype[n].newbyteorder("=")) for n in present]
    out = np.zeros(points.shape[0], dtype=dtype)
    for n in present:
        out[n] = points[n]
    return out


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
            kwargs.update(choices=METHODS, help=f"triangulation method ({default})")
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
        Every problem, in order (the node would have logged each as a warning).
    world_units : str
        Unit of the world frame from the bag's ``custom_data`` (``tri_node.world_units``, e.g.
        ``m``); empty when the bag does not say.
    """

    summary: Summary
    messages: int
    reports: tuple[Report, ...]
    world_units: str = ""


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


def replay(
    in_bag: str | Path,
    out_bag: str | Path,
    *,
    config: PipelineConfig | None = None,
    copy_inputs: bool = False,
    force: bool = False,
    progress: TextIO | None = None,
) -> ReplayResult:
    """Triangulate every frame of a bag with the node's pipeline and write the clouds.

    Parameters
    ----------
    in_bag : str or Path
        Input rosbag2 directory with ``matches`` and, unless given as ``left_p``/``right_p``,
        ``left/camera_info`` and ``right/camera_info`` (names with or without leading slash).
    out_bag : str or Path
        Output bag directory, created with ``/points`` (sensor_msgs/msg/PointCloud2).
    config : PipelineConfig, optional
        The node's options; default ``PipelineConfig()``.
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
    """
    cfg = PipelineConfig() if config is None else config
    in_path, out_path = Path(in_bag), Path(out_bag)
    if out_path.exists() and not force:
        raise BagError(f"{out_path} exists; refusing to overwrite it (use --force)")
    if out_path.resolve() == in_path.resolve():
        raise BagError(f"the output {out_path} is the input bag; choose another path")
    fixed = cfg.fixed_projections
    required = [MATCHES_TOPIC] + [t for t, P in zip(CAMERA_TOPICS, fixed, strict=True) if P is None]
    assembler: FrameAssembler[MatchesLike] = FrameAssembler(cfg)
    reports: list[Report] = []
    read = 0
    with BagReader(in_path, require=required) as bag:
        topics = bag.topics
        evaluation = EvaluationBuilder(compare=GROUND_TRUTH_TOPIC in topics)
        world_units = bag.custom_data.get("tri_node.world_units", "")
        needed = {MATCHES_TOPIC, GROUND_TRUTH_TOPIC, *CAMERA_TOPICS}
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
                    for item in _feed(name, message, assembler, evaluation, decoder):
                        yield message.log_time, item

            # Each frame's kernel runs on a worker thread while the next messages are read and
            # the previous frame is written (process_stream keeps the order).
            for log_time, item in process_stream(
                stream(), cfg, serialized=True, packed_errors=True
            ):
                if isinstance(item, BagMessage):
                    out.write_raw(item.topic, item.log_time, item.data)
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
    )


def _feed(
    name: str,
    message: BagMessage,
    assembler: FrameAssembler[MatchesLike],
    evaluation: EvaluationBuilder,
    decoder: StampedDecoder,
) -> list[Report | Frame[MatchesLike]]:
    """Hand one bag message to the assembler (or the evaluation): its reports, then its frames.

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
        if name in CAMERA_TOPICS:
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
            evaluation.add_ground_truth(stamp, read_points(msg))
        except AdapterError as err:
            raise BagError(f"malformed ground truth at stamp {stamp} ns: {err}") from err
        return []
    camera = LEFT if name == CAMERA_TOPICS[0] else RIGHT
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
            copy_inputs=args.copy_inputs,
            force=args.force,
            progress=sys.stderr if show else None,
        )
    except BagError as err:
        print(f"tri_node replay: error: {err}", file=sys.stderr)
        return EXIT_BAG
    except KeyboardInterrupt:
        print("tri_node replay: interrupted; no output was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    print(
        f"tri_node replay: {args.in_bag} -> {args.output} (method={config.method}, "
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
