"""``tri_node soak``: run the live node under sustained load and check that it holds up.

The node runs as its own process (``python -m tri_node.ros.node``, exactly what
``ros2 run tri_node triangulation_node`` starts) in a private namespace; this process plays the
stereo front end: it publishes both camera_infos and a matches cloud of ``--points`` matches
``--rate`` times a second, each frame with a fresh stamp, and subscribes to the node's
``points`` and to ``/diagnostics``. While it runs it samples the node's resident memory (RSS,
from ``/proc``) and the sync queue the node reports in its diagnostics. At the end it stops
the node with SIGINT and reports:

* frames sent, clouds received and frames lost (sent without a cloud coming back), the node's
  own counts (received, published, dropped by reason);
* the node's RSS over time and its growth after the warm-up (peak and final, in percent);
* the largest number of matches waiting for their camera_info (the sync queue);
* processing time per frame (from the diagnostics) and the latency matches -> cloud;
* the node's exit status on SIGINT, and whether it printed a traceback.

Before the counted frames, priming frames (stamped before them, not counted) are sent until one
cloud comes back, so DDS discovery is complete. The exit status is 0 when no frame was lost, the
sync queue stayed within ``queue_size``, the RSS grew by at most ``--max-rss-growth`` percent
after the warm-up and the node exited cleanly; 1 otherwise; 2 for bad arguments.

By default the node's three subscriptions and this process's publishers are made reliable
with a history of ``--history`` seconds of frames (5 s: ``qos_overrides`` parameters of the
node), so that a node starved of CPU for less than that loses nothing; ``--qos sensor`` keeps
the node's sensor-data defaults (best effort, depth 5), where a stall of 5 frames loses frames.
Either way a frame lost in transport counts as lost: compare the node's own "matches received"
with the frames sent to tell transport losses from drops by the node.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from tri_node.triangulation import METHODS

__all__ = ["RssSample", "SoakOptions", "SoakResult", "main", "read_rss", "run_soak"]

QosChoice = Literal["reliable", "sensor"]
#: Name of the node process started by the soak (in the namespace ``tri_node_soak_<pid>``).
NODE_NAME = "triangulation_node"
#: Exit status when a check failed (and for a node that does not start).
EXIT_FAILED = 1
#: Exit status for bad arguments.
EXIT_USAGE = 2


@dataclass(frozen=True, kw_only=True)
class SoakOptions:
    """What to run.

    Attributes
    ----------
    duration_sec : float
        Length of the counted part (seconds, > 0); ``round(duration_sec * rate_hz)`` frames.
    rate_hz : float
        Frames per second (> 0).
    points : int
        Matches per frame (>= 1).
    method : str
        The node's ``method`` parameter.
    queue_size : int
        The node's ``queue_size`` parameter (the bound the sync queue is checked against).
    qos : {"reliable", "sensor"}
        QoS of the node's subscriptions (see the module docstring).
    history_sec : float
        With ``qos="reliable"``, the history depth of the publishers and of the node's
        subscriptions, in seconds of frames (> 0).
    warmup_sec : float or None
        RSS growth is measured from the first sample after this many seconds; None means
        ``min(60, duration_sec / 4)``.
    sample_sec : float
        Seconds between two RSS samples (> 0).
    report_sec : float or None
        Seconds between two progress lines; None means ``min(60, duration_sec / 6)``.
    max_rss_growth_pct : float
        Largest accepted RSS growth after the warm-up (percent of the RSS at the warm-up).
    drain_sec : float
        After the last frame, how long to wait for the last clouds (seconds).
    startup_sec : float
        Longest wait for the node to start and answer a priming frame (seconds).
    seed : int
        Seed of the synthetic scenes.
    """

    duration_sec: float = 60.0
    rate_hz: float = 30.0
    points: int = 2000
    method: str = "polynomial"
    queue_size: int = 10
    qos: QosChoice = "reliable"
    history_sec: float = 5.0
    warmup_sec: float | None = None
    sample_sec: float = 1.0
    report_sec: float | None = None
    max_rss_growth_pct: float = 5.0
    drain_sec: float = 10.0
    startup_sec: float = 60.0
    seed: int = 0

    def __post_init__(self) -> None:
        """Check the values; raise ValueError naming the option, the bound and the value."""
        positive = ("duration_sec", "rate_hz", "history_sec", "sample_sec", "drain_sec")
        for name in (*positive, "startup_sec"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        for name in ("warmup_sec", "report_sec"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0 or None, got {value!r}")
        if not (math.isfinite(self.max_rss_growth_pct) and self.max_rss_growth_pct >= 0):
            raise ValueError(f"max_rss_growth_pct must be >= 0, got {self.max_rss_growth_pct!r}")
        for name, low in (("points", 1), ("queue_size", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.qos not in ("reliable", "sensor"):
            raise ValueError(f"qos must be 'reliable' or 'sensor', got {self.qos!r}")

    @property
    def depth(self) -> int:
        """History depth of the reliable profile (messages)."""
        return max(10, math.ceil(self.history_sec * self.rate_hz))

    @property
    def frames(self) -> int:
        """Number of counted frames."""
        return max(1, round(self.duration_sec * self.rate_hz))

    @property
    def warmup(self) -> float:
        """Warm-up length (seconds)."""
        return min(60.0, self.duration_sec / 4) if self.warmup_sec is None else self.warmup_sec

    @property
    def report_every(self) -> float:
        """Seconds between progress lines."""
        return min(60.0, self.duration_sec / 6) if self.report_sec is None else self.report_sec


@dataclass(frozen=True)
class RssSample:
    """The node's resident memory at one time.

    Attributes
    ----------
    t_sec : float
        Seconds since the first counted frame.
    rss_bytes : int
        Resident set size of the node process (bytes).
    """

    t_sec: float
    rss_bytes: int


@dataclass(frozen=True)
class SoakResult:
    """Figures of one soak run (see the module docstring).

    Attributes
    ----------
    options : SoakOptions
        What was run.
    seconds : float
        Wall time of the counted part (seconds).
    frames_sent : int
        Counted frames published.
    clouds_received : int
        Distinct counted frames whose cloud came back.
    frames_lost : int
        ``frames_sent - clouds_received``.
    priming_frames : int
        Frames sent before the counted ones, until the node answered (included in the
        node's own counts).
    duplicate_clouds : int
        Clouds received more than once for one frame.
    malformed_clouds : int
        Clouds whose size is not the number of matches sent.
    node_counts : dict of str to str
        The node's last ``/diagnostics`` values (key -> value).
    diagnostics_messages : int
        ``/diagnostics`` statuses received from the node.
    levels : dict of str to int
        How many of those were OK, WARN, ERROR.
    waiting_max : int
        Largest number of matches the node reported waiting for their camera_info.
    processing_max_ms : float
        Largest per-frame processing time the node reported (milliseconds).
    processing_median_ms : float
        The node's median processing time per frame over its last window with frames
        (milliseconds).
    latency_median_ms, latency_max_ms : float
        Time from publishing a frame to receiving its cloud (milliseconds).
    rss : tuple of RssSample
        The node's RSS over time.
    rss_at_warmup : int
        RSS of the first sample after the warm-up (bytes).
    rss_growth_peak_pct, rss_growth_final_pct : float
        Growth of the peak and of the last RSS after the warm-up over ``rss_at_warmup``
        (percent).
    node_exit_status : int or None
        The node's exit status after SIGINT (None if it had to be killed).
    node_traceback : bool
        Whether the node printed a Python traceback.
    node_died : bool
        Whether the node exited before it was told to.
    failures : tuple of str
        The checks that failed; empty when the run passed.
    """

    options: SoakOptions
    seconds: float
    frames_sent: int
    clouds_received: int
    frames_lost: int
    priming_frames: int
    duplicate_clouds: int
    malformed_clouds: int
    node_counts: dict[str, str]
    diagnostics_messages: int
    levels: dict[str, int]
    waiting_max: int
    processing_max_ms: float
    processing_median_ms: float
    latency_median_ms: float
    latency_max_ms: float
    rss: tuple[RssSample, ...]
    rss_at_warmup: int
    rss_growth_peak_pct: float
    rss_growth_final_pct: float
    node_exit_status: int | None
    node_traceback: bool
    node_died: bool
    failures: tuple[str, ...] = field(default=())

    @property
    def passed(self) -> bool:
        """True when every check passed."""
        return not self.failures

    def to_json(self) -> dict[str, Any]:
        """Return the result as JSON-ready data (NaN becomes None)."""
        data = asdict(self)
        data["passed"] = self.passed
        clean: dict[str, Any] = _finite(data)
        return clean

    def lines(self) -> list[str]:
        """Return the report as text lines."""
        o = self.options
        mb = 1 / 2**20
        counts = self.node_counts
        drops = {
            k.removeprefix("dropped: "): v
            for k, v in counts.items()
            if k.startswith("dropped: ") and v != "0"
        }
        out = [
            f"tri_node soak: {self.seconds:.0f} s at {o.rate_hz:g} Hz x {o.points} matches, "
            f"method={o.method}, qos={o.qos}"
            + (f" (history {o.depth} messages)" if o.qos == "reliable" else "")
            + f", queue_size={o.queue_size}",
            f"  frames sent                  {self.frames_sent}",
            f"  clouds received              {self.clouds_received}",
            f"  frames lost                  {self.frames_lost}",
            f"  priming frames (not counted) {self.priming_frames}",
            f"  node counts                  received {counts.get('matches received', '?')}, "
            f"published {counts.get('frames published', '?')}, dropped "
            f"{counts.get('frames dropped', '?')} {drops or ''}".rstrip(),
            f"  sync queue (waiting matches) max {self.waiting_max} (queue_size {o.queue_size})",
            f"  processing time per frame    median {self.processing_median_ms:.2f} ms, "
            f"max {self.processing_max_ms:.2f} ms",
            f"  latency matches -> cloud     median {self.latency_median_ms:.2f} ms, "
            f"max {self.latency_max_ms:.2f} ms",
            f"  diagnostics                  {self.diagnostics_messages} statuses "
            f"{dict(self.levels)}",
        ]
        if self.rss:
            out.append(
                f"  node RSS                     {self.rss_at_warmup * mb:.1f} MiB after the "
                f"{o.warmup:g} s warm-up; peak after it {self.rss_growth_peak_pct:+.2f} %, "
                f"final {self.rss_growth_final_pct:+.2f} %"
            )
            out.append(
                "  node RSS over time (s: MiB)  "
                + ", ".join(
                    f"{s.t_sec:.0f}: {s.rss_bytes * mb:.1f}"
                    for s in _thin(self.rss, o.report_every)
                )
            )
        status = "killed" if self.node_exit_status is None else f"status {self.node_exit_status}"
        trace = "a traceback" if self.node_traceback else "no traceback"
        out.append(f"  node exit on SIGINT          {status}, {trace}")
        out.append("  result                       " + ("PASS" if self.passed else "FAIL"))
        out += [f"    failed: {failure}" for failure in self.failures]
        return out


def _thin(samples: Sequence[RssSample], every: float) -> list[RssSample]:
    """Pick samples about ``every`` seconds apart, with the first and the last."""
    kept: list[RssSample] = []
    for sample in samples:
        if not kept or sample.t_sec >= kept[-1].t_sec + every - 1e-6:
            kept.append(sample)
    if samples and kept[-1] is not samples[-1]:
        kept.append(samples[-1])
    return kept


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def read_rss(pid: int) -> int:
    """Return the resident set size of a process, in bytes, from ``/proc/<pid>/status``.

    Parameters
    ----------
    pid : int
        Process id.

    Returns
    -------
    int
        ``VmRSS`` in bytes.

    Raises
    ------
    OSError
        If the process does not exist or ``/proc`` is not available (not Linux).
    """
    with open(f"/proc/{pid}/status", encoding="ascii") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise OSError(f"/proc/{pid}/status has no VmRSS line")


def _node_command(options: SoakOptions, namespace: str) -> list[str]:
    cmd = [sys.executable, "-m", "tri_node.ros.node", "--ros-args", "-r", f"__ns:=/{namespace}"]
    cmd += ["-p", f"method:={options.method}", "-p", f"queue_size:={options.queue_size}"]
    if options.qos == "reliable":
        for topic in ("matches", "left/camera_info", "right/camera_info"):
            prefix = f"qos_overrides./{namespace}/{topic}.subscription"
            cmd += ["-p", f"{prefix}.reliability:=reliable"]
            cmd += ["-p", f"{prefix}.depth:={options.depth}"]
    return cmd


class _Driver:
    """The front end: publishers, the cloud and diagnostics subscriptions, and the counts."""

    def __init__(self, options: SoakOptions, namespace: str) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, PointCloud2, PointField
        from std_msgs.msg import Header

        from msg_adapters import create_matches
        from tri_node.data.stereo import camera_info_message, demo_scene
        from tri_node.pipeline import ns_to_stamp
        from tri_node.ros import DIAGNOSTICS_TOPIC, sensor_qos

        self._ns_to_stamp = ns_to_stamp
        self.options = options
        self.context = Context()
        rclpy.init(args=[], context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.node = Node("soak_driver", namespace=namespace, context=self.context)
        self.executor.add_node(self.node)
        self.status_name = f"{NODE_NAME}: triangulation"
        self.hardware_id = f"/{namespace}/{NODE_NAME}"
        pub_qos = (
            QoSProfile(depth=options.depth, reliability=ReliabilityPolicy.RELIABLE)
            if options.qos == "reliable"
            else sensor_qos()
        )
        self.left = self.node.create_publisher(CameraInfo, "left/camera_info", pub_qos)
        self.right = self.node.create_publisher(CameraInfo, "right/camera_info", pub_qos)
        self.matches = self.node.create_publisher(PointCloud2, "matches", pub_qos)
        deep = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(PointCloud2, "points", self._on_cloud, deep)
        self.node.create_subscription(
            DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, deep
        )
        rng = np.random.default_rng(options.seed)
        scenes = [demo_scene(rng, n=options.points) for _ in range(4)]
        self.infos = (
            camera_info_message(scenes[0].P0, stamp_ns=0, frame_id="soak_left"),
            camera_info_message(scenes[0].P1, stamp_ns=0, frame_id="soak_right"),
        )
        self.clouds = [
            create_matches(
                Header(frame_id="soak_left"),
                scene.x0,
                scene.x1,
                msg_class=PointCloud2,
                field_class=PointField,
            )
            for scene in scenes
        ]
        # Counts
        self.sent_at: dict[int, float] = {}
        self.received: set[int] = set()
        self.primed: set[int] = set()
        self.priming: set[int] = set()
        self.duplicates = 0
        self.malformed = 0
        self.latencies: list[float] = []
        self.node_counts: dict[str, str] = {}
        self.statuses = 0
        self.levels: Counter[str] = Counter()
        self.waiting_max = 0
        self.processing_max_ms = 0.0
        self.processing_median_ms = math.nan

    def publish(self, k: int, stamp_ns: int, *, counted: bool = True) -> None:
        sec, nanosec = self._ns_to_stamp(stamp_ns)
        cloud = self.clouds[k % len(self.clouds)]
        for msg in (*self.infos, cloud):
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
        if counted:
            self.sent_at[stamp_ns] = time.perf_counter()
        else:
            self.priming.add(stamp_ns)
        self.left.publish(self.infos[0])
        self.right.publish(self.infos[1])
        self.matches.publish(cloud)

    def _on_cloud(self, msg: Any) -> None:
        stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        if stamp in self.priming:
            self.primed.add(stamp)
            return
        sent = self.sent_at.pop(stamp, None)
        if sent is None:
            if stamp in self.received:
                self.duplicates += 1
            return
        self.latencies.append(time.perf_counter() - sent)
        self.received.add(stamp)
        if int(msg.width) * int(msg.height) != self.options.points:
            self.malformed += 1

    def _on_diagnostics(self, msg: Any) -> None:
        for status in msg.status:
            if status.name != self.status_name or status.hardware_id != self.hardware_id:
                continue
            values = {kv.key: kv.value for kv in status.values}
            self.node_counts = values
            self.statuses += 1
            level = int.from_bytes(bytes(status.level), "little")
            self.levels[{0: "OK", 1: "WARN", 2: "ERROR"}.get(level, str(level))] += 1
            self.waiting_max = max(
                self.waiting_max, int(values.get("matches waiting, max in window", "0"))
            )
            processing = float(values.get("processing time max (ms)", "nan"))
            if math.isfinite(processing):
                self.processing_max_ms = max(self.processing_max_ms, processing)
            median = float(values.get("processing time median (ms)", "nan"))
            if math.isfinite(median):  # the last window with frames in it
                self.processing_median_ms = median

    def spin(self, seconds: float) -> None:
        self.executor.spin_once(timeout_sec=max(seconds, 0.0))

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _stop(process: subprocess.Popen[bytes], timeout: float = 15.0) -> int | None:
    """SIGINT the node and wait for it; kill it (and return None) if it does not exit."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    try:
        return process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        return None


def run_soak(options: SoakOptions, *, log: Callable[[str], object] = print) -> SoakResult:
    """Run the soak (see the module docstring) and return its figures.

    Parameters
    ----------
    options : SoakOptions
        Duration, rate, size and checks.
    log : callable, optional
        Progress lines go here.

    Returns
    -------
    SoakResult
        Figures and failed checks.

    Raises
    ------
    RuntimeError
        If the node does not start or answer a priming frame within ``startup_sec``.
    OSError
        If ``/proc`` is not available to read the node's RSS.
    """
    namespace = f"tri_node_soak_{os.getpid()}"
    env = dict(os.environ, PYTHONUNBUFFERED="1", RCUTILS_COLORIZED_OUTPUT="0")
    with tempfile.TemporaryFile() as stderr:
        process = subprocess.Popen(
            _node_command(options, namespace),
            stdout=subprocess.DEVNULL,
            stderr=stderr,
            env=env,
        )
        driver: _Driver | None = None
        exit_status: int | None = None
        try:
            driver = _Driver(options, namespace)
            result = _run(options, process, driver, log)
        finally:
            exit_status = _stop(process)
            if driver is not None:
                driver.close()
        stderr.seek(0)
        text = stderr.read().decode("utf-8", "replace")
    failures = list(result.failures)
    if exit_status != 0:
        failures.append(f"the node exited with {exit_status} on SIGINT (expected 0)")
    traceback = "Traceback" in text
    if traceback:
        failures.append("the node printed a traceback")
    return replace(
        result,
        node_exit_status=exit_status,
        node_traceback=traceback,
        failures=tuple(failures),
    )


def _run(
    options: SoakOptions,
    process: subprocess.Popen[bytes],
    driver: _Driver,
    log: Callable[[str], object],
) -> SoakResult:
    """Prime, publish the counted frames, drain, and collect the figures (node still up)."""
    period_ns = round(1e9 / options.rate_hz)
    base = time.time_ns()
    # Priming: frames stamped before the counted ones until one cloud comes back.
    deadline = time.monotonic() + options.startup_sec
    k = 0
    while not driver.primed:
        if process.poll() is not None:
            raise RuntimeError(f"the node exited with status {process.returncode} at start-up")
        if time.monotonic() > deadline:
            raise RuntimeError(f"the node did not answer within {options.startup_sec:g} s")
        k += 1
        driver.publish(k, base - k * period_ns, counted=False)
        until = time.monotonic() + 0.25
        while not driver.primed and time.monotonic() < until:
            driver.spin(0.02)
    log(f"tri_node soak: node up (pid {process.pid}); sending {options.frames} frames")

    samples: list[RssSample] = []
    n = options.frames
    sent = 0
    died = False
    t0 = time.monotonic()
    next_sample = t0
    next_report = t0 + options.report_every
    while sent < n:
        now = time.monotonic()
        due = min(n, math.floor((now - t0) * options.rate_hz) + 1)
        while sent < due:
            driver.publish(sent, base + sent * period_ns)
            sent += 1
        if now >= next_sample:
            if process.poll() is not None:
                died = True
                break
            samples.append(RssSample(now - t0, read_rss(process.pid)))
            next_sample += options.sample_sec
        if now >= next_report:
            next_report += options.report_every
            rss = samples[-1].rss_bytes / 2**20 if samples else math.nan
            log(
                f"  t={now - t0:6.0f} s  sent {sent}  received {len(driver.received)}  "
                f"waiting max {driver.waiting_max}  rss {rss:.1f} MiB  "
                f"levels {dict(driver.levels)}"
            )
        wake = min(t0 + sent / options.rate_hz, next_sample)
        driver.spin(min(wake - time.monotonic(), 0.05))
    seconds = time.monotonic() - t0
    drain_until = time.monotonic() + options.drain_sec
    while driver.sent_at and time.monotonic() < drain_until and process.poll() is None:
        driver.spin(0.05)
    # Two more diagnostics so the node's final counts are in.
    statuses = driver.statuses
    until = time.monotonic() + 4.0
    while driver.statuses < statuses + 2 and time.monotonic() < until:
        driver.spin(0.05)
    if process.poll() is None:
        samples.append(RssSample(time.monotonic() - t0, read_rss(process.pid)))
    else:
        died = True
    return _figures(options, driver, samples, seconds=seconds, sent=sent, died=died)


def _figures(
    options: SoakOptions,
    driver: _Driver,
    samples: list[RssSample],
    *,
    seconds: float,
    sent: int,
    died: bool,
) -> SoakResult:
    after = [s for s in samples if s.t_sec >= options.warmup]
    baseline = after[0].rss_bytes if after else 0
    peak = max((s.rss_bytes for s in after), default=0)
    growth_peak = 100.0 * (peak - baseline) / baseline if baseline else math.nan
    growth_final = 100.0 * (after[-1].rss_bytes - baseline) / baseline if baseline else math.nan
    latencies = np.asarray(driver.latencies) * 1e3
    received = len(driver.received)
    lost = sent - received
    failures = []
    if died:
        failures.append("the node died during the run")
    if lost:
        failures.append(f"{lost} of {sent} frames lost")
    if driver.malformed:
        failures.append(f"{driver.malformed} clouds had the wrong size")
    if driver.statuses == 0:
        failures.append("no /diagnostics status from the node")
    if driver.waiting_max > options.queue_size:
        failures.append(
            f"the sync queue reached {driver.waiting_max} > queue_size {options.queue_size}"
        )
    if not math.isfinite(growth_peak):
        failures.append("no RSS sample after the warm-up")
    elif growth_peak > options.max_rss_growth_pct:
        failures.append(
            f"RSS grew by {growth_peak:.2f} % after the warm-up (limit "
            f"{options.max_rss_growth_pct:g} %)"
        )
    return SoakResult(
        options=options,
        seconds=seconds,
        frames_sent=sent,
        clouds_received=received,
        frames_lost=lost,
        priming_frames=len(driver.priming),
        duplicate_clouds=driver.duplicates,
        malformed_clouds=driver.malformed,
        node_counts=dict(driver.node_counts),
        diagnostics_messages=driver.statuses,
        levels=dict(driver.levels),
        waiting_max=driver.waiting_max,
        processing_max_ms=driver.processing_max_ms,
        processing_median_ms=driver.processing_median_ms,
        latency_median_ms=float(np.median(latencies)) if latencies.size else math.nan,
        latency_max_ms=float(latencies.max()) if latencies.size else math.nan,
        rss=tuple(samples),
        rss_at_warmup=baseline,
        rss_growth_peak_pct=growth_peak,
        rss_growth_final_pct=growth_final,
        node_exit_status=None,
        node_traceback=False,
        node_died=died,
        failures=tuple(failures),
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tri_node soak",
        description=(
            "Run triangulation_node under sustained load (a synthetic stereo front end at "
            "--rate Hz with --points matches per frame) and report lost frames, the node's RSS "
            "over time, its sync queue and processing times."
        ),
    )
    length = parser.add_mutually_exclusive_group()
    length.add_argument("--minutes", type=float, help="length of the run (default 1 minute)")
    length.add_argument("--seconds", type=float, help="length of the run, in seconds")
    parser.add_argument("--rate", type=float, default=30.0, help="frames per second (30)")
    parser.add_argument("--points", type=int, default=2000, help="matches per frame (2000)")
    parser.add_argument("--method", default="polynomial", help="the node's method (polynomial)")
    parser.add_argument("--queue-size", type=int, default=10, help="the node's queue_size (10)")
    parser.add_argument(
        "--qos",
        choices=("reliable", "sensor"),
        default="reliable",
        help="QoS of the node's subscriptions: reliable with --history seconds of depth "
        "(default), or the node's sensor-data defaults",
    )
    parser.add_argument(
        "--history", type=float, default=5.0, help="reliable history, seconds of frames (5)"
    )
    parser.add_argument("--warmup", type=float, help="warm-up seconds (min(60, length / 4))")
    parser.add_argument("--sample-every", type=float, default=1.0, help="RSS sample period (1 s)")
    parser.add_argument("--report-every", type=float, help="progress period (min(60, length/6))")
    parser.add_argument(
        "--max-rss-growth", type=float, default=5.0, help="accepted RSS growth, percent (5)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the scenes (0)")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures here")
    return parser


def main(argv: Sequence[str]) -> int:
    """Run ``tri_node soak``.

    Parameters
    ----------
    argv : sequence of str
        Arguments after ``soak`` (see ``tri_node soak --help``).

    Returns
    -------
    int
        0 if every check passed, 1 if one failed or the node did not start, 2 for bad
        arguments.
    """
    parser = _parser()
    try:
        args = parser.parse_args(list(argv))
        if args.seconds is not None:
            duration = args.seconds
        else:
            duration = 60.0 * (1.0 if args.minutes is None else args.minutes)
        try:
            options = SoakOptions(
                duration_sec=duration,
                rate_hz=args.rate,
                points=args.points,
                method=args.method,
                queue_size=args.queue_size,
                qos=args.qos,
                history_sec=args.history,
                warmup_sec=args.warmup,
                sample_sec=args.sample_every,
                report_sec=args.report_every,
                max_rss_growth_pct=args.max_rss_growth,
                seed=args.seed,
            )
        except ValueError as err:
            parser.error(str(err))
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    try:
        result = run_soak(options, log=lambda text: print(text, file=sys.stderr, flush=True))
    except (RuntimeError, OSError) as err:
        print(f"tri_node soak: error: {err}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("tri_node soak: interrupted", file=sys.stderr)
        return 130
    for line in result.lines():
        print(line)
    if args.json is not None:
        args.json.write_text(json.dumps(result.to_json(), indent=1) + "\n")
    return 0 if result.passed else EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
