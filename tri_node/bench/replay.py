"""``tri_node bench replay``: the offline replay against a pure read-and-write of the same bag.

A bag of ``--frames`` frames (default 1,000) of ``--matches`` matches each (default 5,000) is
generated (or reused with ``--bag``): per frame ``/left/camera_info``, ``/right/camera_info``
and ``/matches`` (``u0, v0, u1, v1`` FLOAT32 and ``id`` UINT32) of the core benchmark's stereo
scene (``tri_node bench core``), with fresh 1 px noise per frame, at 30 Hz. Then three jobs are
run on it in alternation, ``--repeats`` times each, in this process, all through
:mod:`tri_node.bag` (rosbags, MCAP), each writing a new bag next to the input:

* ``raw copy``: read every message of the replay's topics and write the serialised bytes of
  every matches message to ``/points`` (no decoding): the storage limit;
* ``read + write``: the same, but every message is deserialised (``BagMessage.decode``) and
  every matches message serialised again (``BagWriter.write``): the replay minus the pipeline,
  i.e. the pure read-and-write of the same messages with the same library;
* ``replay``: :func:`tri_node.bag.replay.replay` with the node's defaults (``--method``): decode,
  read the matches, pair them with their camera_infos, triangulate, pack and write ``/points``;
* with ``--bound``, ``replay, no triangulation``: the replay :func:`without_triangulation`, a
  lower bound of what its per-frame glue costs (the ratio the replay could reach with a free
  triangulation).

Reported: the median wall time and CPU time of each job, frames per second, and the ratio
replay / read + write (the target: at most 1.5). The input bag is read once before the
timed runs so that every run reads it from the page cache.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from msg_adapters import SerializedCloud
from tri_node.allocator import keep_freed_memory
from tri_node.bag import (
    CAMERA_INFO,
    POINT_CLOUD2,
    RELIABLE_QOS,
    SENSOR_DATA_QOS,
    BagError,
    BagReader,
    BagWriter,
    messages,
    normalize_topic,
)
from tri_node.bag.replay import CAMERA_TOPICS, MATCHES_TOPIC, POINTS_TOPIC, replay
from tri_node.bench.cli import threads_limited
from tri_node.bench.common import (
    MachineInfo,
    add_json_option,
    make_scene,
    package_version,
    parse_count,
    write_json,
)
from tri_node.pipeline import (
    Frame,
    FrameError,
    FrameOutput,
    FrameStage,
    PipelineConfig,
    current_stage,
    use_stage,
)
from tri_node.triangulation import METHODS
from tri_node.triangulation.records import default_threads, use_threads

__all__ = [
    "GLUE",
    "JOBS",
    "JobResult",
    "format_results",
    "generate_bag",
    "main",
    "read_write",
    "run_benchmark",
    "without_triangulation",
]

DEFAULT_FRAMES = 1_000
DEFAULT_MATCHES = 5_000
DEFAULT_REPEATS = 3
#: Target of the replay: its time over the read + write time at most this.
RATIO_TARGET = 1.5
#: Time between frames of the generated bag (nanoseconds): 30 Hz.
FRAME_PERIOD_NS = 33_333_333
START_NS = 1_800_000_000 * 1_000_000_000
#: Delay from a frame's stamp to its log time, per topic (nanoseconds).
LOG_DELAY_NS = {
    "/left/camera_info": 1_000_000,
    "/right/camera_info": 2_000_000,
    "/matches": 5_000_000,
}

RAW_COPY = "raw copy"
READ_WRITE = "read + write"
REPLAY = "replay"
#: With ``--bound``: the replay with every frame's triangulation replaced by a copy.
GLUE = "replay, no triangulation"
#: The jobs, in the order they run in each repeat (and :data:`GLUE` last with ``--bound``).
JOBS: tuple[str, ...] = (RAW_COPY, READ_WRITE, REPLAY)


def generate_bag(path: Path, *, frames: int, matches: int, seed: int = 0) -> None:
    """Write the benchmark bag.

    Parameters
    ----------
    path : Path
        Bag directory to create (replaced if it exists).
    frames : int
        Number of frames F.
    matches : int
        Matches per frame N.
    seed : int, optional
        Seed of the scene and of the noise.

    Raises
    ------
    tri_node.bag.BagError
        If the bag cannot be written.
    """
    rng = np.random.default_rng(seed)
    scene = make_scene(matches, rng=rng, sigma_px=0.0)
    extra = np.zeros(matches, dtype=[("id", np.uint32)])
    extra["id"] = np.arange(matches, dtype=np.uint32)
    custom = {
        "tri_node.bench.core": "replay",
        "tri_node.frames": str(frames),
        "tri_node.points": str(matches),
        "tri_node.seed": str(seed),
    }
    with BagWriter(path, force=True, custom_data=custom) as bag:
        bag.add_topic("/left/camera_info", CAMERA_INFO, qos=[SENSOR_DATA_QOS])
        bag.add_topic("/right/camera_info", CAMERA_INFO, qos=[SENSOR_DATA_QOS])
        bag.add_topic("/matches", POINT_CLOUD2, qos=[RELIABLE_QOS])
        for k in range(frames):
            t = START_NS + k * FRAME_PERIOD_NS
            for topic, P, frame_id in (
                ("/left/camera_info", scene.P0, "left"),
                ("/right/camera_info", scene.P1, "right"),
            ):
                info = messages.camera_info(P, stamp=t, frame_id=frame_id, width=640, height=480)
                bag.write(topic, t + LOG_DELAY_NS[topic], info)
            x0 = scene.x0 + rng.normal(0.0, 1.0, scene.x0.shape)
            x1 = scene.x1 + rng.normal(0.0, 1.0, scene.x1.shape)
            msg = messages.matches(t, "left", x0, x1, extra)
            bag.write("/matches", t + LOG_DELAY_NS["/matches"], msg)


def read_write(in_bag: Path, out_bag: Path, *, decode: bool) -> int:
    """Read the replay's topics and write every matches message to ``/points``.

    Parameters
    ----------
    in_bag : Path
        Input bag (``matches`` and the two camera_info topics).
    out_bag : Path
        Output bag to create (replaced if it exists).
    decode : bool
        Deserialise every message and serialise the matches again (the replay's I/O); if
        False, copy the serialised bytes.

    Returns
    -------
    int
        Messages read.
    """
    read = 0
    wanted = [MATCHES_TOPIC, *CAMERA_TOPICS]
    with (
        BagReader(in_bag, require=wanted) as bag,
        BagWriter(out_bag, force=True) as out,
    ):
        out.add_topic(POINTS_TOPIC, POINT_CLOUD2, qos=[RELIABLE_QOS])
        for message in bag.messages(wanted):
            read += 1
            is_matches = normalize_topic(message.topic) == MATCHES_TOPIC
            if decode:
                msg = message.decode()
                if is_matches:
                    out.write(POINTS_TOPIC, message.log_time, msg)
            elif is_matches:
                out.write_raw(POINTS_TOPIC, message.log_time, message.data)
    return read


@dataclass(frozen=True)
class JobResult:
    """Timings of one job.

    Attributes
    ----------
    job : str
        One of :data:`JOBS`.
    wall_s, cpu_s : tuple of float
        Wall and CPU (process) time of each run (seconds).
    frames : int
        Frames (matches messages) per run.
    """

    job: str
    wall_s: tuple[float, ...]
    cpu_s: tuple[float, ...]
    frames: int

    @property
    def wall_median_s(self) -> float:
        """Median wall time (seconds)."""
        return statistics.median(self.wall_s)

    @property
    def cpu_median_s(self) -> float:
        """Median CPU time (seconds)."""
        return statistics.median(self.cpu_s)

    @property
    def fps(self) -> float:
        """Frames per second of wall time (median run)."""
        return self.frames / self.wall_median_s

    @property
    def ms_per_frame(self) -> float:
        """Median wall time per frame (milliseconds)."""
        return 1e3 * self.wall_median_s / self.frames


@contextmanager
def without_triangulation() -> Iterator[None]:
    """Run the replay's frames without their triangulation: a bound, not a result.

    Inside the block, :func:`tri_node.pipeline.process_stream` runs its frames through a
    :class:`~tri_node.pipeline.FrameStage` (:func:`~tri_node.pipeline.use_stage`) that starts
    no work for a frame and gives, for every frame, the first frame's
    :class:`~tri_node.pipeline.FrameOutput` with the frame's stamp (and its points copied into
    the frame's own serialised message when the stream is serialised); everything else
    (reading, pairing, packing, writing, evaluating) runs as in the replay. The time is a lower
    bound of what the replay's per-frame glue costs, the same array being packed frame after
    frame (so it stays in the caches). The first frame is processed by the stage in use when
    the block is entered; that stage is back on exit.
    """
    real = current_stage()
    first: list[FrameOutput | FrameError] = []

    class Untriangulated(FrameStage):
        def start(
            self,
            frame: Frame[Any],
            config: PipelineConfig,
            *,
            serialized: bool = False,
            packed_errors: bool = False,
        ) -> Any:
            # No work: the frame stands for itself until it is finished.
            return frame, serialized, packed_errors

        def finish(self, started: Any, config: PipelineConfig) -> FrameOutput:
            frame, serialized, packed_errors = started
            if not first:
                try:
                    begun = real.start(frame, config, packed_errors=packed_errors)
                    first.append(real.finish(begun, config))
                except FrameError as err:
                    first.append(err)
            output = first[0]
            if isinstance(output, FrameError):
                raise output.with_traceback(None)
            wire = None
            if serialized:  # the first frame's points copied into this frame's message
                wire = SerializedCloud.from_points(
                    frame.stamp_ns, frame.frame_id, output.points, is_dense=output.is_dense
                )
            return dataclasses.replace(output, stamp_ns=frame.stamp_ns, serialized=wire)

    with use_stage(Untriangulated()):
        yield


def _time(job: Callable[[], Any]) -> tuple[float, float]:
    cpu0, wall0 = time.process_time(), time.perf_counter()
    job()
    return time.perf_counter() - wall0, time.process_time() - cpu0


def run_benchmark(
    bag: Path,
    *,
    frames: int,
    repeats: int,
    config: PipelineConfig,
    progress: Callable[[str], None] | None = None,
    bound: bool = False,
) -> list[JobResult]:
    """Time every job of :data:`JOBS` on ``bag``, ``repeats`` times each, in alternation.

    Parameters
    ----------
    bag : Path
        The input bag (see :func:`generate_bag`).
    frames : int
        Matches messages in the bag (for the per-frame numbers).
    repeats : int
        Runs per job.
    config : PipelineConfig
        Options of the replay.
    progress : callable, optional
        Called with a line of text after each run.
    bound : bool, optional
        Also time :data:`GLUE`, the replay :func:`without_triangulation`.

    Returns
    -------
    list of JobResult
        One per job, in the order of :data:`JOBS` (then :data:`GLUE`).
    """
    jobs = (*JOBS, GLUE) if bound else JOBS
    times: dict[str, tuple[list[float], list[float]]] = {job: ([], []) for job in jobs}
    with tempfile.TemporaryDirectory(prefix="tri_bench_replay_", dir=bag.parent) as tmp:
        out = Path(tmp) / "out"
        read_write(bag, out, decode=False)  # page cache, imports
        shutil.rmtree(out)
        runs: dict[str, Callable[[], Any]] = {
            RAW_COPY: lambda: read_write(bag, out, decode=False),
            READ_WRITE: lambda: read_write(bag, out, decode=True),
            REPLAY: lambda: replay(bag, out, config=config, force=True),
            GLUE: lambda: _replay_without_triangulation(bag, out, config),
        }
        for k in range(repeats):
            for job in jobs:
                wall, cpu = _time(runs[job])
                shutil.rmtree(out)
                times[job][0].append(wall)
                times[job][1].append(cpu)
                if progress is not None:
                    progress(f"run {k + 1}/{repeats} {job:<12} {wall:7.2f} s (CPU {cpu:.2f} s)")
    return [JobResult(job, tuple(w), tuple(c), frames) for job, (w, c) in times.items()]


def _replay_without_triangulation(bag: Path, out: Path, config: PipelineConfig) -> None:
    with without_triangulation():
        replay(bag, out, config=config, force=True)


def profile_replay(bag: Path, out_txt: Path, *, config: PipelineConfig) -> None:
    """Profile one replay of ``bag`` with pyinstrument and write the text report.

    Parameters
    ----------
    bag : Path
        Input bag.
    out_txt : Path
        Report to write.
    config : PipelineConfig
        Options of the replay.
    """
    from pyinstrument import Profiler

    with tempfile.TemporaryDirectory(prefix="tri_bench_replay_", dir=bag.parent) as tmp:
        profiler = Profiler(interval=0.001)
        profiler.start()
        replay(bag, Path(tmp) / "out", config=config)
        profiler.stop()
    out_txt.write_text(profiler.output_text(unicode=False, color=False))


def format_results(results: Sequence[JobResult], *, repeats: int) -> str:
    """Render the results as a Markdown table with the ratios to ``read + write``.

    Parameters
    ----------
    results : sequence of JobResult
        From :func:`run_benchmark`.
    repeats : int
        Runs per job (for the caption).

    Returns
    -------
    str
        The table and the verdict on the target.
    """
    by_job = {r.job: r for r in results}
    base = by_job[READ_WRITE].wall_median_s
    lines = [
        f"| job (median of {repeats}) | wall [s] | CPU [s] | ms/frame | frames/s "
        "| / read + write |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        lines.append(
            f"| {r.job} | {r.wall_median_s:.2f} | {r.cpu_median_s:.2f} | {r.ms_per_frame:.2f} "
            f"| {r.fps:,.0f} | {r.wall_median_s / base:.2f}× |"
        )
    ratio = by_job[REPLAY].wall_median_s / base
    verdict = "met" if ratio <= RATIO_TARGET else "NOT met"
    lines += [
        "",
        f"replay / read + write = {ratio:.2f} (target ≤ {RATIO_TARGET:g}: {verdict}); "
        f"replay / raw copy = {by_job[REPLAY].wall_median_s / by_job[RAW_COPY].wall_median_s:.2f}",
    ]
    if GLUE in by_job:
        lines.append(
            f"replay without triangulation / read + write = "
            f"{by_job[GLUE].wall_median_s / base:.2f} (a lower bound of the replay's glue)"
        )
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    """Return the parser of ``tri_node bench replay``."""
    parser = argparse.ArgumentParser(
        prog="tri_node bench replay",
        description="Time `tri_node replay` on a generated bag against a pure read-and-write of "
        "the same messages with the same library (see docs/BENCHMARKS.md).",
    )
    parser.add_argument(
        "--frames",
        type=parse_count,
        help=f"frames in the generated bag (default {DEFAULT_FRAMES:,}; --quick: 30)",
    )
    parser.add_argument(
        "--matches",
        type=parse_count,
        help=f"matches per frame (default {DEFAULT_MATCHES:,}; --quick: 500)",
    )
    parser.add_argument(
        "--repeats",
        type=parse_count,
        help=f"runs per job, median reported (default {DEFAULT_REPEATS}; --quick: 1)",
    )
    parser.add_argument("--quick", action="store_true", help="a smoke run on a tiny bag")
    parser.add_argument("--method", choices=METHODS, default="polynomial", help="replay method")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bag (default 0)")
    parser.add_argument(
        "--bag",
        type=Path,
        metavar="DIR",
        help="keep the generated bag here, or reuse it if it exists with the same size "
        "(default: a temporary directory)",
    )
    parser.add_argument(
        "--profile",
        type=Path,
        metavar="PATH",
        help="also profile one replay with pyinstrument and write the text report here",
    )
    parser.add_argument(
        "--threads",
        type=parse_count,
        help="threads of the core's kernels during the replay (default: what `tri_node replay` "
        "uses, the usable cores up to 4; `tri_node bench` keeps BLAS on one thread)",
    )
    parser.add_argument(
        "--bound",
        action="store_true",
        help=f"also time {GLUE!r}: the replay with every frame's triangulation replaced by a "
        "copy of the first frame's output, a lower bound of the per-frame glue",
    )
    add_json_option(parser)
    return parser


def _bag_matches(path: Path, frames: int, matches: int, seed: int) -> bool:
    """Whether ``path`` is a bag this benchmark generated with these settings."""
    try:
        with BagReader(path) as bag:
            custom = bag.custom_data
    except BagError:
        return False
    return custom.get("tri_node.bench.core") == "replay" and (
        custom.get("tri_node.frames"),
        custom.get("tri_node.points"),
        custom.get("tri_node.seed"),
    ) == (str(frames), str(matches), str(seed))


def main(argv: Sequence[str]) -> int:
    """Run ``tri_node bench replay``; see ``tri_node bench replay --help``.

    Parameters
    ----------
    argv : sequence of str
        Arguments after ``tri_node bench replay``.

    Returns
    -------
    int
        0 on success; 1 if a bag cannot be written or read; 2 for a usage error.
    """
    args = build_parser().parse_args(list(argv))
    frames = args.frames or (30 if args.quick else DEFAULT_FRAMES)
    matches = args.matches or (500 if args.quick else DEFAULT_MATCHES)
    repeats = args.repeats or (1 if args.quick else DEFAULT_REPEATS)
    config = PipelineConfig(method=args.method)
    threads = args.threads or default_threads()
    keep_freed_memory()  # as `tri_node replay` does; the jobs share this process

    def progress(line: str) -> None:
        print(f"[bench replay] {line}", file=sys.stderr, flush=True)

    machine = MachineInfo.collect()
    with tempfile.TemporaryDirectory(prefix="tri_bench_bag_") as tmp:
        bag = args.bag if args.bag is not None else Path(tmp) / "bench_replay"
        try:
            if not _bag_matches(bag, frames, matches, args.seed):
                start = time.perf_counter()
                generate_bag(bag, frames=frames, matches=matches, seed=args.seed)
                progress(f"generated {bag} in {time.perf_counter() - start:.1f} s")
            size_mb = sum(f.stat().st_size for f in bag.iterdir()) / 1e6
            # `tri_node bench` sets TRI_NODE_THREADS=1 for the core benchmark; the replay runs
            # as `tri_node replay` does unless --threads says otherwise.
            with use_threads(threads):
                results = run_benchmark(
                    bag,
                    frames=frames,
                    repeats=repeats,
                    config=config,
                    progress=progress,
                    bound=args.bound,
                )
                if args.profile is not None:
                    args.profile.parent.mkdir(parents=True, exist_ok=True)
                    profile_replay(bag, args.profile, config=config)
        except BagError as err:
            print(f"tri_node bench replay: {err}", file=sys.stderr)
            return 1
    print("# tri_node bench replay\n")
    print(
        f"CPU: {machine.cpu} ({machine.cpu_count} usable cores; BLAS "
        f"{'1 thread' if threads_limited() else 'default threads'}; the replay's kernels "
        f"{threads} thread{'s' if threads > 1 else ''})  \n"
        f"Python {machine.python}, numpy {machine.numpy}, rosbags "
        f"{package_version('rosbags')} (MCAP)  \n"
        f"Bag: {frames:,} frames × {matches:,} matches (+ 2 camera_info per frame), "
        f"{size_mb:.1f} MB; method {args.method}, seed {args.seed}\n"
    )
    print(format_results(results, repeats=repeats))
    if args.json is not None:
        payload = {
            "frames": frames,
            "matches": matches,
            "method": args.method,
            "threads": threads,
            "bag_mb": size_mb,
            "results": [
                {
                    "job": r.job,
                    "wall_s": list(r.wall_s),
                    "cpu_s": list(r.cpu_s),
                    "wall_median_s": r.wall_median_s,
                    "ms_per_frame": r.ms_per_frame,
                }
                for r in results
            ],
        }
        write_json(args.json, payload)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
