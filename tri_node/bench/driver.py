"""The driver of ``tri_node bench node``: it publishes the frames and takes back the clouds.

The driver publishes pre-serialised matches clouds (:func:`matches_template`; only the stamp is
patched, :func:`stamp_message`) and takes the returned clouds serialised (``raw=True``), so
that its own cost per frame is one copy each way and the limit measured is the transport's and
the process under test's. Each frame's stamp numbers it (:func:`frame_of`).

:meth:`Driver.run` runs one loop of frames through one process under test (:class:`Loop`):
closed, with a window of frames outstanding, or open, at a rate; it returns a :class:`Phase`.
:class:`SizeResult` holds every loop of one process at one size, :class:`LossResult` the open
loop of the loss test.
"""

from __future__ import annotations

import math
import os
import resource
import statistics
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rclpy
from numpy.typing import NDArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import CameraInfo, PointCloud2, PointField
from std_msgs.msg import Header

from msg_adapters import create_matches
from tri_node.bench.callbacks import CallbackTiming
from tri_node.bench.harness import Child, Target, namespace

__all__ = [
    "STALL_TIMEOUT",
    "START_NS",
    "Driver",
    "Loop",
    "LossResult",
    "Phase",
    "Settings",
    "SizeResult",
    "bench_qos",
    "camera_info_template",
    "frame_of",
    "matches_template",
    "own_cpu",
    "percentile_ms",
    "stamp_message",
]

#: Time without any returned frame after which the outstanding ones are given up on: the loop
#: sends new ones, and those given up on count as lost unless they come back before the loop
#: ends (late: Fast DDS repairs a lost fragment of a large message at its next heartbeat,
#: seconds later, on each way). A loop whose frames are all back or given up on waits this long
#: for the given-up ones before it ends (seconds).
STALL_TIMEOUT = 5.0
#: First stamp of the benchmark frames; frame ``k`` is stamped ``START_NS + k`` ms.
START_NS = 1_800_000_000 * 1_000_000_000
_STAMP_STEP_NS = 1_000_000
#: CDR little-endian encapsulation header; the Header's stamp follows it (sec, nanosec).
_CDR_LE = b"\x00\x01"
_STAMP = struct.Struct("<iI")
_STAMP_OFFSET = 4


def bench_qos(*, reliable: bool, depth: int) -> QoSProfile:
    """Return the QoS both sides of the benchmark use on ``matches`` and ``points``.

    Parameters
    ----------
    reliable : bool
        Reliable (True) or best effort.
    depth : int
        Keep-last depth, >= 1.

    Returns
    -------
    rclpy.qos.QoSProfile
        Keep last ``depth``, volatile.
    """
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


def matches_template(
    x0: NDArray[np.floating],
    x1: NDArray[np.floating],
    *,
    frame_id: str = "bench_left",
    more: Sequence[NDArray[np.floating]] = (),
) -> bytearray:
    """Serialise a matches cloud (fields u0, v0, u1, v1 FLOAT32 and id UINT32) once.

    Parameters
    ----------
    x0, x1 : ndarray, shape (N, 2)
        Pixels in images 0 and 1.
    frame_id : str, optional
        ``header.frame_id``.
    more : sequence of ndarray, shape (N, 2) each, optional
        Pixels in images 2, 3, ... (fields ``u2, v2``, ...) of a rig of more cameras.

    Returns
    -------
    bytearray
        The CDR bytes (little endian); the stamp sits at bytes 4-12 (see :func:`stamp_message`).
    """
    extra = np.zeros(x0.shape[0], dtype=[("id", np.uint32)])
    extra["id"] = np.arange(x0.shape[0], dtype=np.uint32)
    msg = create_matches(
        Header(frame_id=frame_id),
        x0,
        x1,
        extra,
        msg_class=PointCloud2,
        field_class=PointField,
        more=more,
    )
    return _serialized(msg)


def camera_info_template(P: NDArray[np.floating], *, frame_id: str) -> bytearray:
    """Serialise a ``sensor_msgs/CameraInfo`` with ``p = P`` once (stamp at bytes 4-12).

    Parameters
    ----------
    P : ndarray, shape (3, 4)
        The camera matrix (pixels per world unit).
    frame_id : str
        ``header.frame_id``.

    Returns
    -------
    bytearray
        The CDR bytes (little endian), for :func:`stamp_message`.
    """
    msg = CameraInfo(header=Header(frame_id=frame_id), width=640, height=480)
    msg.distortion_model = "plumb_bob"
    msg.d = [0.0] * 5
    msg.k = np.asarray(P, dtype=np.float64)[:, :3].ravel()
    msg.r = np.eye(3).ravel()
    msg.p = np.asarray(P, dtype=np.float64).ravel()
    return _serialized(msg)


def _serialized(msg: Any) -> bytearray:
    data = bytearray(serialize_message(msg))
    if data[:2] != _CDR_LE:
        raise RuntimeError(f"expected little-endian CDR, got encapsulation {bytes(data[:4])!r}")
    return data


def stamp_message(template: bytearray, seq: int) -> bytes:
    """Return the serialised message with ``header.stamp`` set for frame ``seq``."""
    sec, nanosec = divmod(START_NS + seq * _STAMP_STEP_NS, 1_000_000_000)
    _STAMP.pack_into(template, _STAMP_OFFSET, sec, nanosec)
    return bytes(template)


def frame_of(data: bytes) -> int:
    """Frame number of a serialised cloud, from its ``header.stamp``."""
    sec, nanosec = _STAMP.unpack_from(data, _STAMP_OFFSET)
    return (int(sec) * 1_000_000_000 + int(nanosec) - START_NS) // _STAMP_STEP_NS


@dataclass(frozen=True)
class Phase:
    """One loop of frames through one process under test.

    Attributes
    ----------
    target : {"relay", "node", "glue"}
        Process under test.
    n : int
        Matches per frame.
    window : int
        Frames outstanding (published, not yet returned) at most; 0 for an open loop.
    sent, received, lost : int
        Frames published, returned, and never returned (given up on after the stall timeout,
        and not back before the loop ended).
    late : int
        Frames returned after they had been given up on (counted in ``received``; their
        latencies are in ``latencies_s``).
    span_s : float
        Time from the first to the last receipt (seconds).
    latencies_s : tuple of float
        Publish-to-receipt time of every returned frame (seconds).
    cpu_s : float
        CPU time (user + system) of the process under test during the loop (seconds).
    driver_cpu_s : float
        CPU time of the driver during the loop (seconds).
    """

    target: Target
    n: int
    window: int
    sent: int
    received: int
    lost: int
    late: int
    span_s: float
    latencies_s: tuple[float, ...] = field(repr=False)
    cpu_s: float
    driver_cpu_s: float

    @property
    def fps(self) -> float:
        """Returned frames per second between the first and the last receipt (NaN if < 2)."""
        if self.received < 2 or self.span_s <= 0:
            return math.nan
        return (self.received - 1) / self.span_s

    @property
    def cpu_ms_per_frame(self) -> float:
        """CPU time of the process under test per returned frame (milliseconds)."""
        return 1e3 * self.cpu_s / self.received if self.received else math.nan

    @property
    def driver_cpu_ms_per_frame(self) -> float:
        """CPU time of the driver per returned frame (milliseconds)."""
        return 1e3 * self.driver_cpu_s / self.received if self.received else math.nan


def percentile_ms(values: Sequence[float], q: float) -> float:
    """Percentile ``q`` (0-100) of ``values`` in seconds, as milliseconds (NaN if empty)."""
    return float(1e3 * np.percentile(values, q)) if len(values) else math.nan


class Loop:
    """State of one loop: what was sent when, what came back.

    Parameters
    ----------
    publish : callable
        Publishes frame ``seq``.
    window : int
        Frames outstanding at most in a closed loop; 0 for an open loop.
    first_seq : int
        Number of the loop's first frame.
    """

    def __init__(self, publish: Callable[[int], None], *, window: int, first_seq: int) -> None:
        self.publish = publish
        self.window = window
        self.next_seq = first_seq
        self.sent_at: dict[int, float] = {}
        self.given_up: dict[int, float] = {}
        self.late = 0
        self.latencies: list[float] = []
        self.receipts: list[float] = []
        self.open = True
        self.last_event = time.perf_counter()

    def send(self) -> None:
        """Publish the next frame."""
        seq = self.next_seq
        self.next_seq += 1
        self.sent_at[seq] = time.perf_counter()
        self.publish(seq)

    @property
    def lost(self) -> int:
        """Frames given up on and not back (yet)."""
        return len(self.given_up)

    def fill(self) -> None:
        """Publish frames until ``window`` are outstanding (while the loop is open)."""
        while self.open and len(self.sent_at) < self.window:
            self.send()

    def receive(self, data: bytes) -> None:
        """Count the returned cloud ``data`` (serialised); refill a closed loop."""
        now = time.perf_counter()
        seq = frame_of(data)
        sent = self.sent_at.pop(seq, None)
        if sent is None:
            sent = self.given_up.pop(seq, None)
            if sent is None:
                return  # a frame of an earlier loop
            self.late += 1
        self.latencies.append(now - sent)
        self.receipts.append(now)
        self.last_event = now
        if self.window:
            self.fill()

    def give_up(self) -> None:
        """Stop waiting for the outstanding frames (lost unless they come back later)."""
        self.given_up.update(self.sent_at)
        self.sent_at.clear()
        self.last_event = time.perf_counter()


class Driver:
    """Publisher and receiver of the benchmark, one pair of topics per process under test.

    Parameters
    ----------
    targets : sequence of {"relay", "node", "glue"}
        Processes under test (in the namespaces of :func:`namespace`).
    reliable : bool
        QoS reliability of both topics.
    depth : int
        QoS keep-last depth of both topics.
    camera_infos : sequence of (str, bytearray), optional
        Topics (relative to each process's namespace) and serialised camera_infos published,
        restamped, before every frame's matches to the processes that take their cameras from
        camera_info (the node and the glue), as drivers publish one with every image.
    """

    def __init__(
        self,
        targets: Sequence[Target],
        *,
        reliable: bool,
        depth: int,
        camera_infos: Sequence[tuple[str, bytearray]] = (),
    ) -> None:
        domain = int(os.environ.get("ROS_DOMAIN_ID", "0"))
        self.context = Context()
        rclpy.init(args=[], context=self.context, domain_id=domain)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.node = Node("bench_driver", context=self.context)
        self.executor.add_node(self.node)
        qos = bench_qos(reliable=reliable, depth=depth)
        #: Reliability policy name of both topics, as endpoint info reports it.
        self.reliability = qos.reliability.name
        self._pubs: dict[Target, Any] = {}
        self._subs: dict[Target, Any] = {}
        self._loop: Loop | None = None
        self._seq = 0
        self._infos: dict[Target, list[tuple[Any, bytearray]]] = {}
        for target in targets:
            ns = namespace(target)
            if target != "relay":
                self._infos[target] = [
                    (self.node.create_publisher(CameraInfo, f"{ns}/{topic}", qos), template)
                    for topic, template in camera_infos
                ]
            self._pubs[target] = self.node.create_publisher(PointCloud2, f"{ns}/matches", qos)
            self._subs[target] = self.node.create_subscription(
                PointCloud2, f"{ns}/points", self._on_points, qos, raw=True
            )

    def close(self) -> None:
        """Destroy the node and shut the context down."""
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def _on_points(self, data: bytes) -> None:
        if self._loop is not None:
            self._loop.receive(data)

    def wait_connected(self, children: dict[Target, Child], timeout: float) -> None:
        """Wait until every process under test is matched both ways, with the right QoS.

        Raises
        ------
        RuntimeError
            If a child exits or ``timeout`` seconds pass first, or if a child's ``matches``
            subscription or ``points`` publisher does not have the benchmark's reliability
            (a QoS override that did not apply).
        """
        deadline = time.monotonic() + timeout
        while True:
            for child in children.values():
                child.check_alive()
            if all(
                self._pubs[t].get_subscription_count() > 0
                and self._subs[t].get_publisher_count() > 0
                for t in children
            ):
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"the processes under test did not connect in {timeout:g} s")
            self.executor.spin_once(timeout_sec=0.05)
        for target in children:
            self.check_remote_qos(target)

    def remote_reliability(self, target: Target) -> tuple[set[str], set[str]]:
        """Reliability of ``target``'s ``matches`` subscriptions and ``points`` publishers.

        Returns
        -------
        tuple of set of str
            Policy names (e.g. ``{"RELIABLE"}``) seen on the remote endpoints, for
            ``matches`` subscriptions and ``points`` publishers other than the driver's own.
        """
        ns = namespace(target)
        me = self.node.get_name()
        subs = {
            info.qos_profile.reliability.name
            for info in self.node.get_subscriptions_info_by_topic(f"{ns}/matches")
            if info.node_name != me
        }
        pubs = {
            info.qos_profile.reliability.name
            for info in self.node.get_publishers_info_by_topic(f"{ns}/points")
            if info.node_name != me
        }
        return subs, pubs

    def check_remote_qos(self, target: Target) -> None:
        """Raise RuntimeError if ``target`` does not use the benchmark's reliability."""
        subs, pubs = self.remote_reliability(target)
        if subs != {self.reliability} or pubs != {self.reliability}:
            raise RuntimeError(
                f"the {target} process does not use the benchmark's QoS: matches subscription "
                f"{sorted(subs)}, points publisher {sorted(pubs)}, expected {self.reliability} "
                "(were the qos_overrides parameters applied?)"
            )

    def run(
        self,
        target: Target,
        template: bytearray,
        n: int,
        *,
        window: int,
        duration: float,
        min_frames: int,
        rate_hz: float = 0.0,
        cpu: Callable[[], float] | None = None,
    ) -> Phase:
        """Run one loop of frames through ``target``.

        Parameters
        ----------
        target : {"relay", "node", "glue"}
            Process under test.
        template : bytearray
            Serialised matches cloud (:func:`matches_template`).
        n : int
            Matches per frame (for the record).
        window : int
            Closed loop with this many frames outstanding; 0 for an open loop at ``rate_hz``.
        duration : float
            Publish for at least this long (seconds) ...
        min_frames : int
            ... and at least this many frames (closed loop only).
        rate_hz : float, optional
            Publishing rate of an open loop (Hz).
        cpu : callable, optional
            Returns the CPU seconds of the process under test so far.

        Returns
        -------
        Phase
            Counts, latencies and CPU times.
        """
        publisher = self._pubs[target]
        infos = self._infos.get(target, [])

        def publish(seq: int) -> None:
            for info_publisher, info in infos:  # each camera's camera_info, then the matches
                info_publisher.publish(stamp_message(info, seq))
            publisher.publish(stamp_message(template, seq))

        first = self._seq
        loop = Loop(publish, window=window, first_seq=first)
        self._loop = loop
        cpu0 = cpu() if cpu is not None else 0.0
        driver0 = own_cpu()
        start = time.perf_counter()
        try:
            if window:
                loop.fill()
            next_open = start
            while True:
                now = time.perf_counter()
                elapsed = now - start
                if loop.open:
                    enough = elapsed >= duration and (
                        window == 0 or len(loop.latencies) + loop.lost >= min_frames
                    )
                    if enough:
                        loop.open = False
                    elif not window and now >= next_open:
                        loop.send()
                        next_open += 1.0 / rate_hz
                if not loop.open and not loop.sent_at:
                    if not loop.given_up or now - loop.last_event > STALL_TIMEOUT:
                        break
                if loop.sent_at and now - loop.last_event > STALL_TIMEOUT:
                    loop.give_up()
                    loop.fill()
                wait = max(0.0, next_open - time.perf_counter()) if not window else 0.05
                self.executor.spin_once(timeout_sec=min(wait, 0.05) if loop.open else 0.05)
        finally:
            self._loop = None
            self._seq = loop.next_seq
        receipts = loop.receipts
        return Phase(
            target=target,
            n=n,
            window=window,
            sent=loop.next_seq - first,
            received=len(loop.latencies),
            lost=loop.lost,
            late=loop.late,
            span_s=receipts[-1] - receipts[0] if len(receipts) > 1 else 0.0,
            latencies_s=tuple(loop.latencies),
            cpu_s=(cpu() - cpu0) if cpu is not None else math.nan,
            driver_cpu_s=own_cpu() - driver0,
        )


def own_cpu() -> float:
    """CPU seconds (user + system) of this process so far."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


@dataclass(frozen=True)
class SizeResult:
    """Every loop of one process under test at one size.

    Attributes
    ----------
    target : {"relay", "node", "glue"}
        Process under test.
    n : int
        Matches per frame.
    throughput : tuple of Phase
        The closed loops with ``window`` frames outstanding, one per round.
    latency : tuple of Phase
        The closed loops with one frame outstanding, one per round.
    callbacks : CallbackTiming or None
        The thread CPU time of the process's callbacks in those loops, with
        ``--callback-timing``.
    """

    target: Target
    n: int
    throughput: tuple[Phase, ...]
    latency: tuple[Phase, ...]
    callbacks: CallbackTiming | None = None

    @property
    def fps(self) -> float:
        """Median sustained frames per second over the rounds."""
        values = [p.fps for p in self.throughput if math.isfinite(p.fps)]
        return statistics.median(values) if values else math.nan

    @property
    def latencies_s(self) -> tuple[float, ...]:
        """Every publish-to-receipt time of the one-outstanding loops (seconds)."""
        return tuple(t for p in self.latency for t in p.latencies_s)

    @property
    def p50_ms(self) -> float:
        """Median latency with one frame outstanding (milliseconds)."""
        return percentile_ms(self.latencies_s, 50)

    @property
    def p99_ms(self) -> float:
        """99th percentile of the latency with one frame outstanding (milliseconds)."""
        return percentile_ms(self.latencies_s, 99)

    @property
    def cpu_ms_per_frame(self) -> float:
        """Median over rounds of the CPU time per frame of the process under test (ms)."""
        values = [p.cpu_ms_per_frame for p in self.throughput if math.isfinite(p.cpu_ms_per_frame)]
        return statistics.median(values) if values else math.nan

    @property
    def driver_cpu_ms_per_frame(self) -> float:
        """Median over rounds of the driver's CPU time per frame (ms)."""
        values = [p.driver_cpu_ms_per_frame for p in self.throughput if p.received]
        return statistics.median(values) if values else math.nan

    @property
    def frames(self) -> int:
        """Frames returned over every loop."""
        return sum(p.received for p in (*self.throughput, *self.latency))

    @property
    def lost(self) -> int:
        """Frames that never came back, over every loop."""
        return sum(p.lost for p in (*self.throughput, *self.latency))

    @property
    def late(self) -> int:
        """Frames that came back after the stall timeout, over every loop."""
        return sum(p.late for p in (*self.throughput, *self.latency))


@dataclass(frozen=True, kw_only=True)
class Settings:
    """Options of one run (recorded with the results).

    Attributes
    ----------
    sizes : tuple of int
        Matches per frame, one size after the other.
    window : int
        Frames outstanding in the throughput loops.
    duration : float
        Seconds per throughput loop (the latency loops get half).
    rounds : int
        Alternations of the processes per size.
    reliable : bool
        Reliable QoS on both topics (else best effort).
    depth : int
        Keep-last depth of both topics.
    method : str
        The node's triangulation method.
    seed : int
        Seed of the scene.
    cameras : int
        Cameras of the rig: 2 (given as parameters, only the matches travel, unless
        ``camera_info``) or more (each publishing its camera_info with every frame).
    camera_info : bool
        A stereo rig too takes its cameras from ``left/camera_info`` and ``right/camera_info``,
        published with every frame.
    threads : int
        Threads the core's compiled kernels may use in the processes under test
        (``TRI_NODE_THREADS``; 1 by default, as every benchmark runs).
    """

    sizes: tuple[int, ...]
    window: int
    duration: float
    rounds: int
    reliable: bool
    depth: int
    method: str
    seed: int
    cameras: int = 2
    camera_info: bool = False
    threads: int = 1


@dataclass(frozen=True)
class LossResult:
    """Outcome of the open-loop loss test.

    Attributes
    ----------
    phase : Phase
        The open loop (``window == 0``).
    rate_hz : float
        Requested publishing rate (Hz).
    duration_s : float
        Requested publishing time (seconds).
    """

    phase: Phase
    rate_hz: float
    duration_s: float

    @property
    def achieved_hz(self) -> float:
        """Frames published per second of the requested duration."""
        return self.phase.sent / self.duration_s

    @property
    def cpu_load(self) -> float:
        """CPU time of the node over wall time of the run (1.0 = one core busy)."""
        return self.phase.cpu_s / self.duration_s
