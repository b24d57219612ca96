"""``tri_node bench node``: the live node's throughput against a relay over the same transport.

One driver (this process) publishes matches clouds and receives the clouds that come back; two
processes under test, started by the driver, sit between:

* **relay** (:class:`RelayNode`): subscribes to ``matches`` (serialised, as the node does),
  reads the cloud into numpy (``msg_adapters.parse_cloud`` and ``read_matches``, the node's own
  reader), packs a cloud of the node's output
  layout and size (``x, y, z, reprojection_error`` FLOAT32 plus the carried fields, one point
  per match) with ``msg_adapters.SerializedCloud`` (the records written into the serialised
  message) and publishes it as bytes on ``points``: everything the node does except
  triangulating;
* **node**: ``triangulation_node`` itself (``python -m tri_node.ros.node``), cameras given as the
  ``left_p`` / ``right_p`` parameters so that only the matches travel;
* with ``--bound``, **glue** (:func:`glue_main`): ``triangulation_node`` with every frame's
  triangulation replaced by a copy of the first output of its size (the points packed into
  the frame's own serialised message): everything the node does but triangulating, so
  glue / relay is the most the node / relay ratio can reach with a free triangulation.

Both run as separate processes with a ``SingleThreadedExecutor`` (as ``ros2 run`` would start
them), on the same DDS transport (Fast DDS over localhost), with the same QoS on both sides: the
node's ``matches`` subscription is switched from its sensor-data default to the benchmark's QoS
with the ``qos_overrides.<topic>.subscription.*`` parameters, and the relay declares the same
overridable QoS. The driver publishes pre-serialised messages (only the stamp is patched) and
takes the returned clouds serialised (``raw=True``), so that its own cost per frame is one copy
each way and the limit measured is the transport's and the process under test's.

For each size N (matches per frame) and each process, in alternation (``--rounds`` times):

* **sustained throughput**: a closed loop with ``--window`` frames outstanding; a new frame is
  published each time a cloud comes back. *fps* = (frames received - 1) / (time from the first
  to the last receipt), median over rounds.
* **latency**: a second loop with one frame outstanding; publish to receipt in the driver's
  monotonic clock, p50 and p99 over every round.
* **CPU per frame**: user + system time of the process under test (``/proc/<pid>/stat``, every
  thread, DDS included) over the throughput loop divided by the frames it handled.

``--loss-test`` instead publishes open loop at ``--rate`` Hz for ``--loss-duration`` seconds
(10,000 matches at 30 Hz for 60 s by default) to the node with reliable QoS and the node's
default depth, and counts the frames that never came back.

DDS isolation: a random ``ROS_DOMAIN_ID`` is chosen if none is set and
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` is set for the driver and its children; the BLAS of
the children is limited to one thread (the machine is shared). Children are stopped with SIGINT
(then killed if they hang) whatever happens.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import platform
import resource
import secrets
import signal
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import rclpy
from numpy.typing import NDArray
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.serialization import serialize_message
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from msg_adapters import AdapterError, SerializedCloud, create_matches, parse_cloud, read_matches
from tri_node.allocator import keep_freed_memory
from tri_node.pipeline import FrameOutput, output_dtype, stamp_to_ns
from tri_node.ros.node import points_qos, sensor_qos, subscribe_matches
from tri_node.triangulation import METHODS

__all__ = [
    "DEFAULT_SIZES",
    "GLUE",
    "TARGETS",
    "LossResult",
    "Phase",
    "RelayNode",
    "SizeResult",
    "format_loss",
    "format_results",
    "glue_main",
    "main",
    "namespace",
    "relay_main",
    "run_benchmark",
    "run_loss_test",
]

Target = Literal["relay", "node", "glue"]
#: The processes under test, in the order they are measured.
TARGETS: tuple[Target, ...] = ("relay", "node")
#: With ``--bound``: the node without its triangulation (:func:`glue_main`), measured last.
GLUE: Target = "glue"

DEFAULT_SIZES = (100, 1_000, 2_000, 10_000, 100_000)
QUICK_SIZES = (100, 1_000)
DEFAULT_WINDOW = 16
DEFAULT_DURATION = 2.0
DEFAULT_ROUNDS = 3
#: Frames per loop at least, even when ``--duration`` has passed.
MIN_FRAMES = 10
#: Throughput targets of issue 6: node fps / relay fps at these sizes.
RATIO_TARGETS = {2_000: 0.8, 100_000: 0.5}


RELAY_NODE_NAME = "bench_relay"
_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
#: How long the children may take to start and connect (seconds).
CONNECT_TIMEOUT = 60.0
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

FloatArray = NDArray[np.float64]


def namespace(target: Target) -> str:
    """Return the namespace of a process under test (topics ``<ns>/matches``, ``<ns>/points``).

    It carries the driver's process id, so two benchmarks that happen to share a DDS domain
    never exchange frames.
    """
    return f"/tri_bench_{os.getpid()}/{target}"


# --------------------------------------------------------------------------------------------
# The relay: the node's message handling without the triangulation
# --------------------------------------------------------------------------------------------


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


class RelayNode(Node):
    """Subscribe to ``matches``, convert to numpy and back, publish a same-size cloud on ``points``.

    The matches are taken serialised and read with the node's reader (``parse_cloud`` then
    ``read_matches``: zero-copy views of the received bytes; the pixels
    from ``Matches.pixels`` without a cast, as the node's kernel reads them, else the float64
    arrays) and packed into the node's output layout (``output_dtype``), ``x, y, z,
    reprojection_error`` being filled with ``u0, v0, u1, v1``, so that the bytes on the wire
    and the conversions are the node's; the cloud is built serialised and published as bytes,
    as the node publishes its own. QoS defaults and overrides are the node's
    (``qos_overrides.*`` parameters), and so is the subscription: the messages queued behind
    the one the executor took are taken in the same turn (``tri_node.ros.node.take_queued``).

    Parameters
    ----------
    **kwargs
        Passed to :class:`rclpy.node.Node`.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(RELAY_NODE_NAME, **kwargs)
        overrides = QoSOverridingOptions.with_default_policies()
        self._pub = self.create_publisher(
            PointCloud2, "points", points_qos(), qos_overriding_options=overrides
        )
        subscribe_matches(self, self._on_matches)
        self.relayed = 0

    def _on_matches(self, data: bytes) -> bool:
        try:
            msg = parse_cloud(data)
            matches = read_matches(msg)
        except AdapterError as err:
            self.get_logger().warning(f"dropped a malformed matches cloud: {err}")
            return True
        extra = matches.extra
        dtype, _ = output_dtype(extra.dtype if extra.dtype.names else None)
        # The pixels as the node's kernel reads them: the view of the message when there is
        # one (no cast, as in the node), else the float64 arrays.
        pixels = matches.pixels
        if pixels is None:
            pixels = np.concatenate((matches.x0, matches.x1), axis=1)
        # Packed as the node packs its output: records written into the serialised message,
        # which is published as bytes.
        stamp = stamp_to_ns(msg.header.stamp)
        cloud = SerializedCloud(stamp, msg.header.frame_id, dtype, pixels.shape[0])
        out = cloud.points
        for k, name in enumerate(("x", "y", "z", "reprojection_error")):
            out[name] = pixels[:, k]
        for name in extra.dtype.names or ():
            out[name] = extra[name]
        cloud.is_dense = True
        self._pub.publish(cloud.data.tobytes())
        self.relayed += 1
        return True  # the node's take_queued goes on likewise while no frame waits


def relay_main(args: list[str] | None = None) -> int:
    """Run :class:`RelayNode` until SIGINT or SIGTERM (the benchmark's child process).

    Parameters
    ----------
    args : list of str, optional
        Command line with ROS arguments; ``sys.argv`` when omitted.

    Returns
    -------
    int
        0 after a clean shutdown.
    """
    keep_freed_memory()  # as triangulation_node does, so the two differ only in their work
    rclpy.init(args=args)
    node: RelayNode | None = None
    executor = SingleThreadedExecutor()
    try:
        node = RelayNode()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


#: First argument of ``python -m tri_node.bench.node`` that runs :func:`glue_main`.
GLUE_FLAG = "--glue"


def glue_process_frame(
    real: Callable[..., FrameOutput],
) -> Callable[..., FrameOutput]:
    """Return a stand-in for ``process_frame`` that triangulates only the first frame of a size.

    Every later frame with as many matches gets that frame's output with its own stamp (and,
    when ``serialized``, the points copied into its own serialised message, as the real fast
    path writes them into one): a bound, not a result.

    Parameters
    ----------
    real : callable
        :func:`tri_node.pipeline.process_frame`.

    Returns
    -------
    callable
        Same signature as ``process_frame``.
    """
    first: dict[int, FrameOutput] = {}

    def process_frame(frame: Any, config: Any, *, serialized: bool = False) -> FrameOutput:
        n = int(frame.matches.extra.shape[0])
        output = first.get(n)
        if output is None:
            output = first[n] = real(frame, config)
        wire = None
        if serialized:
            wire = SerializedCloud.from_points(
                frame.stamp_ns, frame.frame_id, output.points, is_dense=output.is_dense
            )
        return dataclasses.replace(output, stamp_ns=frame.stamp_ns, serialized=wire)

    return process_frame


def glue_main(args: list[str] | None = None) -> int:
    """Run ``triangulation_node`` without its triangulation (the ``--bound`` child process).

    Every frame goes through the node as usual (subscription, reading, pairing, diagnostics,
    the output message, publishing) except that :func:`glue_process_frame` stands in for the
    pipeline's ``process_frame``.

    Parameters
    ----------
    args : list of str, optional
        Command line with ROS arguments; ``sys.argv`` when omitted.

    Returns
    -------
    int
        What ``triangulation_node`` returns.
    """
    from tri_node.ros import node

    node.process_frame = glue_process_frame(node.process_frame)
    return node.main(args)


# --------------------------------------------------------------------------------------------
# Child processes
# --------------------------------------------------------------------------------------------


def ros_environment() -> dict[str, str]:
    """Return the environment for the benchmark's DDS graph, setting it in this process too.

    A random ``ROS_DOMAIN_ID`` (0-101) is chosen when none is set, discovery is limited to
    this machine, and the children's BLAS to one thread.

    Returns
    -------
    dict of str to str
        The environment for the child processes.
    """
    if not os.environ.get("ROS_DOMAIN_ID"):
        os.environ["ROS_DOMAIN_ID"] = str(secrets.randbelow(102))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env = dict(os.environ)
    env.update({var: "1" for var in _THREAD_VARS})
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _yaml_value(value: object) -> str:
    """Render a parameter value for a params file (JSON is valid YAML)."""
    return json.dumps(value)


def params_file(
    path: Path,
    target: Target,
    *,
    reliable: bool,
    depth: int,
    cameras: tuple[FloatArray, FloatArray],
    method: str,
    points_depth: int | None = None,
) -> Path:
    """Write the ROS params file of one process under test.

    Parameters
    ----------
    path : Path
        File to write.
    target : {"relay", "node"}
        Process it is for.
    reliable : bool
        Reliability of ``matches`` (subscription) and ``points`` (publisher).
    depth : int
        Keep-last depth of both (of ``matches`` only when ``points_depth`` is given).
    cameras : tuple of ndarray, shape (3, 4) each
        ``left_p`` and ``right_p`` of the node (pixels per world unit).
    method : str
        Triangulation method of the node.
    points_depth : int, optional
        Keep-last depth of ``points``; default ``depth``.

    Returns
    -------
    Path
        ``path``.
    """
    ns = namespace(target)
    reliability = "reliable" if reliable else "best_effort"
    lines = ["/**:", "  ros__parameters:"]
    if target in ("node", GLUE):
        lines += [
            f"    method: {_yaml_value(method)}",
            f"    left_p: {_yaml_value([float(v) for v in cameras[0].ravel()])}",
            f"    right_p: {_yaml_value([float(v) for v in cameras[1].ravel()])}",
        ]
    lines += ["    qos_overrides:"]
    depths = {"matches": depth, "points": depth if points_depth is None else points_depth}
    for topic, kind in (("matches", "subscription"), ("points", "publisher")):
        lines += [
            f"      {ns}/{topic}:",
            f"        {kind}:",
            "          history: keep_last",
            f"          depth: {depths[topic]}",
            f"          reliability: {reliability}",
        ]
    path.write_text("\n".join(lines) + "\n")
    return path


def child_command(target: Target, params: Path, *, profile: Path | None = None) -> list[str]:
    """Command line of a process under test.

    Parameters
    ----------
    target : {"relay", "node"}
        Which process.
    params : Path
        Its params file (see :func:`params_file`).
    profile : Path, optional
        Run it under pyinstrument and write the text report here.

    Returns
    -------
    list of str
        ``python -m tri_node.ros.node`` or ``python -m tri_node.bench.node`` with ROS arguments.
    """
    module = "tri_node.ros.node" if target == "node" else "tri_node.bench.node"
    prefix = [sys.executable]
    if profile is not None:
        prefix += ["-m", "pyinstrument", "-r", "text", "--no-color", "-o", str(profile)]
    ros = ["--ros-args", "-r", f"__ns:={namespace(target)}", "--params-file", str(params)]
    own = [GLUE_FLAG] if target == GLUE else []
    return [*prefix, "-m", module, *own, *ros]


@dataclass
class _Child:
    """A process under test and its log files."""

    target: Target
    process: subprocess.Popen[bytes]
    log: Path

    @property
    def pid(self) -> int:
        return int(self.process.pid)

    def cpu_seconds(self) -> float:
        """User + system time of the process so far (every thread), in seconds."""
        fields_ = Path(f"/proc/{self.pid}/stat").read_text().rsplit(")", 1)[1].split()
        ticks = int(fields_[11]) + int(fields_[12])  # utime, stime (fields 14, 15 of stat)
        return ticks / os.sysconf("SC_CLK_TCK")

    def check_alive(self) -> None:
        """Raise RuntimeError with the end of its log if the process has exited."""
        code = self.process.poll()
        if code is not None:
            tail = self.log.read_text(errors="replace")[-2000:]
            raise RuntimeError(f"the {self.target} process exited with status {code}:\n{tail}")

    def stop(self, timeout: float = 10.0) -> None:
        """SIGINT, then SIGKILL if it does not exit within ``timeout`` seconds."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=timeout)


@contextlib.contextmanager
def _children(
    targets: Sequence[Target],
    workdir: Path,
    env: dict[str, str],
    *,
    reliable: bool,
    depth: int,
    cameras: tuple[FloatArray, FloatArray],
    method: str,
    profile_dir: Path | None,
) -> Iterator[dict[Target, _Child]]:
    """Start the processes under test; stop them all on exit."""
    started: dict[Target, _Child] = {}
    try:
        for target in targets:
            params = params_file(
                workdir / f"{target}.yaml",
                target,
                reliable=reliable,
                depth=depth,
                cameras=cameras,
                method=method,
            )
            profile = None if profile_dir is None else profile_dir / f"profile_{target}.txt"
            log = workdir / f"{target}.log"
            with log.open("wb") as handle:
                process = subprocess.Popen(
                    child_command(target, params, profile=profile),
                    env=env,
                    stdin=subprocess.DEVNULL,
                    stdout=handle,
                    stderr=subprocess.STDOUT,
                )
            started[target] = _Child(target, process, log)
        yield started
    finally:
        for child in started.values():
            child.stop()


# --------------------------------------------------------------------------------------------
# The driver
# --------------------------------------------------------------------------------------------


def matches_template(
    x0: NDArray[np.floating], x1: NDArray[np.floating], *, frame_id: str = "bench_left"
) -> bytearray:
    """Serialise a matches cloud (fields u0, v0, u1, v1 FLOAT32 and id UINT32) once.

    Parameters
    ----------
    x0, x1 : ndarray, shape (N, 2)
        Pixels in images 0 and 1.
    frame_id : str, optional
        ``header.frame_id``.

    Returns
    -------
    bytearray
        The CDR bytes (little endian); the stamp sits at bytes 4-12 (see :func:`stamp_message`).
    """
    extra = np.zeros(x0.shape[0], dtype=[("id", np.uint32)])
    extra["id"] = np.arange(x0.shape[0], dtype=np.uint32)
    msg = create_matches(
        Header(frame_id=frame_id), x0, x1, extra, msg_class=PointCloud2, field_class=PointField
    )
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
    target : {"relay", "node"}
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


def _percentile_ms(values: Sequence[float], q: float) -> float:
    return float(1e3 * np.percentile(values, q)) if len(values) else math.nan


class _Loop:
    """State of one loop: what was sent when, what came back."""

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
        seq = self.next_seq
        self.next_seq += 1
        self.sent_at[seq] = time.perf_counter()
        self.publish(seq)

    @property
    def lost(self) -> int:
        """Frames given up on and not back (yet)."""
        return len(self.given_up)

    def fill(self) -> None:
        while self.open and len(self.sent_at) < self.window:
            self.send()

    def receive(self, data: bytes) -> None:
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
    targets : sequence of {"relay", "node"}
        Processes under test (in the namespaces of :func:`namespace`).
    reliable : bool
        QoS reliability of both topics.
    depth : int
        QoS keep-last depth of both topics.
    """

    def __init__(self, targets: Sequence[Target], *, reliable: bool, depth: int) -> None:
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
        self._loop: _Loop | None = None
        self._seq = 0
        for target in targets:
            ns = namespace(target)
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

    def wait_connected(self, children: dict[Target, _Child], timeout: float) -> None:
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
        target : {"relay", "node"}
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

        def publish(seq: int) -> None:
            publisher.publish(stamp_message(template, seq))

        first = self._seq
        loop = _Loop(publish, window=window, first_seq=first)
        self._loop = loop
        cpu0 = cpu() if cpu is not None else 0.0
        driver0 = _own_cpu()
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
            driver_cpu_s=_own_cpu() - driver0,
        )


def _own_cpu() -> float:
    """CPU seconds (user + system) of this process so far."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


# --------------------------------------------------------------------------------------------
# The benchmark
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SizeResult:
    """Every loop of one process under test at one size.

    Attributes
    ----------
    target : {"relay", "node"}
        Process under test.
    n : int
        Matches per frame.
    throughput : tuple of Phase
        The closed loops with ``window`` frames outstanding, one per round.
    latency : tuple of Phase
        The closed loops with one frame outstanding, one per round.
    """

    target: Target
    n: int
    throughput: tuple[Phase, ...]
    latency: tuple[Phase, ...]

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
        return _percentile_ms(self.latencies_s, 50)

    @property
    def p99_ms(self) -> float:
        """99th percentile of the latency with one frame outstanding (milliseconds)."""
        return _percentile_ms(self.latencies_s, 99)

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
    """Options of one run (recorded with the results)."""

    sizes: tuple[int, ...]
    window: int
    duration: float
    rounds: int
    reliable: bool
    depth: int
    method: str
    seed: int


def _scene(n: int, seed: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Cameras and noisy matches of the core benchmark's stereo scene (see ``bench core``)."""
    from tri_node.bench.core import make_scene

    scene = make_scene(n, rng=np.random.default_rng(seed))
    return scene.P0, scene.P1, scene.x0, scene.x1


def run_benchmark(
    settings: Settings,
    *,
    targets: Sequence[Target] = TARGETS,
    profile_dir: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[SizeResult]:
    """Measure each process under test at each size, alternating them round by round.

    Parameters
    ----------
    settings : Settings
        Sizes, window, loop duration (seconds), rounds, QoS, method and seed.
    targets : sequence of {"relay", "node"}, optional
        Processes to measure.
    profile_dir : Path, optional
        Run the processes under pyinstrument and write their reports here.
    progress : callable, optional
        Called with a line of text after each loop.

    Returns
    -------
    list of SizeResult
        One per (size, target), sizes in increasing order.
    """
    sizes = sorted(settings.sizes)
    P0, P1, x0, x1 = _scene(sizes[-1], settings.seed)
    env = ros_environment()
    results: list[SizeResult] = []
    with tempfile.TemporaryDirectory(prefix="tri_bench_node_") as tmp:
        with _children(
            targets,
            Path(tmp),
            env,
            reliable=settings.reliable,
            depth=settings.depth,
            cameras=(P0, P1),
            method=settings.method,
            profile_dir=profile_dir,
        ) as children:
            driver = Driver(targets, reliable=settings.reliable, depth=settings.depth)
            try:
                driver.wait_connected(children, CONNECT_TIMEOUT)
                for n in sizes:
                    template = matches_template(x0[:n], x1[:n])
                    phases: dict[Target, tuple[list[Phase], list[Phase]]] = {
                        t: ([], []) for t in targets
                    }
                    for target in targets:  # warm-up: first calls, allocations, DDS buffers
                        driver.run(target, template, n, window=1, duration=0.0, min_frames=3)
                    for _ in range(settings.rounds):
                        for target in targets:
                            child = children[target]
                            child.check_alive()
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
                            phases[target][0].append(thr)
                            phases[target][1].append(lat)
                            if progress is not None:
                                progress(
                                    f"N={n:>7,} {target:<5} {thr.fps:9.1f} fps, "
                                    f"p50 {_percentile_ms(lat.latencies_s, 50):8.2f} ms, "
                                    f"CPU {thr.cpu_ms_per_frame:7.2f} ms/frame, "
                                    f"lost {thr.lost + lat.lost}, late {thr.late + lat.late}"
                                )
                    for target in targets:
                        thr_list, lat_list = phases[target]
                        results.append(SizeResult(target, n, tuple(thr_list), tuple(lat_list)))
            finally:
                driver.close()
    return results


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
    P0, P1, x0, x1 = _scene(n, seed)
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
        log = workdir / "node.log"
        with log.open("wb") as handle:
            process = subprocess.Popen(
                child_command("node", params),
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=handle,
                stderr=subprocess.STDOUT,
            )
        child = _Child("node", process, log)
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


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


def _fmt(value: float, digits: int = 2) -> str:
    return "n/a" if not math.isfinite(value) else f"{value:,.{digits}f}"


def header_lines(settings: Settings | None = None) -> list[str]:
    """Describe the machine, the transport and the settings (Markdown lines)."""
    from tri_node.bench.core import MachineInfo

    machine = MachineInfo.collect()
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    lines = [
        f"CPU: {machine.cpu} ({machine.cpu_count} usable cores; load average {load})  ",
        f"Python {machine.python}, numpy {machine.numpy}, rclpy "
        f"({os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')}), "
        f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID')}, discovery LOCALHOST  ",
        f"Platform: {platform.platform()}  ",
    ]
    if settings is not None:
        qos = "reliable" if settings.reliable else "best effort"
        lines.append(
            f"Settings: window {settings.window}, {settings.duration:g} s per throughput loop, "
            f"{settings.rounds} round(s), QoS {qos} keep-last {settings.depth} on both topics, "
            f"method {settings.method}, seed {settings.seed}"
        )
    return lines


def format_results(results: Sequence[SizeResult], settings: Settings) -> str:
    """Render the results as Markdown tables (per process, then node / relay).

    Parameters
    ----------
    results : sequence of SizeResult
        From :func:`run_benchmark`.
    settings : Settings
        The settings of the run.

    Returns
    -------
    str
        The tables.
    """
    lines = [
        "### Per process",
        "",
        "| matches/frame | process | fps | latency p50 [ms] | latency p99 [ms] "
        "| CPU [ms/frame] | driver CPU [ms/frame] | frames | lost | late |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        lines.append(
            f"| {r.n:,} | {r.target} | {_fmt(r.fps, 1)} | {_fmt(r.p50_ms)} | {_fmt(r.p99_ms)} "
            f"| {_fmt(r.cpu_ms_per_frame)} | {_fmt(r.driver_cpu_ms_per_frame)} | {r.frames} "
            f"| {r.lost} | {r.late} |"
        )
    by_key = {(r.target, r.n): r for r in results}
    sizes = sorted({r.n for r in results})
    if all(("relay", n) in by_key and ("node", n) in by_key for n in sizes):
        lines += [
            "",
            "### Node against relay",
            "",
            "| matches/frame | relay fps | node fps | node / relay | target | "
            "node CPU - relay CPU [ms/frame] |",
            "|---:|---:|---:|---:|---|---:|",
        ]
        for n in sizes:
            relay, node = by_key[("relay", n)], by_key[("node", n)]
            ratio = node.fps / relay.fps if relay.fps > 0 else math.nan
            goal = RATIO_TARGETS.get(n)
            verdict = "" if goal is None else f"≥ {goal:g}: {'met' if ratio >= goal else 'NOT met'}"
            extra_cpu = node.cpu_ms_per_frame - relay.cpu_ms_per_frame
            lines.append(
                f"| {n:,} | {_fmt(relay.fps, 1)} | {_fmt(node.fps, 1)} | {_fmt(ratio)} "
                f"| {verdict} | {_fmt(extra_cpu)} |"
            )
    if all((t, n) in by_key for t in (*TARGETS, GLUE) for n in sizes):
        lines += [
            "",
            "### Bound: the node without its triangulation (glue)",
            "",
            "| matches/frame | glue fps | glue / relay | node / glue "
            "| glue CPU - relay CPU [ms/frame] | node CPU - glue CPU [ms/frame] |",
            "|---:|---:|---:|---:|---:|---:|",
        ]
        for n in sizes:
            relay, node, glue = (by_key[(t, n)] for t in (*TARGETS, GLUE))
            lines.append(
                f"| {n:,} | {_fmt(glue.fps, 1)} | {_fmt(_ratio(glue.fps, relay.fps))} "
                f"| {_fmt(_ratio(node.fps, glue.fps))} "
                f"| {_fmt(glue.cpu_ms_per_frame - relay.cpu_ms_per_frame)} "
                f"| {_fmt(node.cpu_ms_per_frame - glue.cpu_ms_per_frame)} |"
            )
    return "\n".join(lines) + "\n"


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else math.nan


def format_loss(result: LossResult) -> str:
    """Render the loss test as a Markdown table."""
    p = result.phase
    return "\n".join(
        [
            "### Loss test (open loop, reliable QoS)",
            "",
            "| matches/frame | rate [Hz] | duration [s] | sent | received | lost | late "
            "| achieved [Hz] | latency p50 [ms] | p99 [ms] | max [ms] | node CPU [ms/frame] "
            "| node load |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
            f"| {p.n:,} | {result.rate_hz:g} | {result.duration_s:g} | {p.sent} | {p.received} "
            f"| {p.lost} | {p.late} | {_fmt(result.achieved_hz, 1)} "
            f"| {_fmt(_percentile_ms(p.latencies_s, 50))} "
            f"| {_fmt(_percentile_ms(p.latencies_s, 99))} "
            f"| {_fmt(_percentile_ms(p.latencies_s, 100))} | {_fmt(p.cpu_ms_per_frame)} "
            f"| {_fmt(100 * result.cpu_load, 0)}% |",
            "",
        ]
    )


def _json_phase(p: Phase) -> dict[str, Any]:
    out = asdict(p)
    out["latencies_s"] = list(p.latencies_s)
    out["fps"] = p.fps if math.isfinite(p.fps) else None
    return out


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def _positive_int(text: str) -> int:
    try:
        value = float(text.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if not value.is_integer() or value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return int(value)


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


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
        type=_positive_int,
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
        type=_positive_int,
        default=DEFAULT_WINDOW,
        help=f"frames outstanding in the throughput loop (default {DEFAULT_WINDOW})",
    )
    parser.add_argument(
        "--duration",
        type=_positive,
        help=f"seconds per throughput loop (default {DEFAULT_DURATION:g}; latency loops get "
        "half); each loop also runs at least 10 frames",
    )
    parser.add_argument(
        "--rounds",
        type=_positive_int,
        help=f"alternations relay/node per size (default {DEFAULT_ROUNDS})",
    )
    parser.add_argument(
        "--best-effort",
        action="store_true",
        help="best-effort QoS on both topics instead of reliable",
    )
    parser.add_argument("--method", choices=METHODS, default="polynomial", help="the node's method")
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
        "--profile",
        type=Path,
        metavar="DIR",
        help="run the processes under pyinstrument; write DIR/profile_<process>.txt",
    )
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the results here")
    loss = parser.add_argument_group("loss test")
    loss.add_argument(
        "--loss-test",
        action="store_true",
        help="instead: publish open loop to the node and count lost frames",
    )
    loss.add_argument(
        "--rate", type=_positive, default=30.0, help="publishing rate in Hz (default 30)"
    )
    loss.add_argument(
        "--loss-matches",
        type=_positive_int,
        default=10_000,
        metavar="N",
        help="matches per frame (default 10000)",
    )
    loss.add_argument(
        "--loss-duration",
        type=_positive,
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
        2 for a usage error.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(list(argv))
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2
    if args.profile is not None:
        import importlib.util

        if importlib.util.find_spec("pyinstrument") is None:
            print("tri_node bench node: --profile needs pyinstrument installed", file=sys.stderr)
            return 2
        args.profile.mkdir(parents=True, exist_ok=True)
        args.profile = args.profile.resolve()

    def progress(line: str) -> None:
        print(f"[bench node] {line}", file=sys.stderr, flush=True)

    if args.loss_test:
        try:
            loss = run_loss_test(
                n=args.loss_matches,
                rate_hz=args.rate,
                duration=args.loss_duration,
                method=args.method,
                seed=args.seed,
                progress=progress,
            )
        except RuntimeError as err:
            print(f"tri_node bench node: {err}", file=sys.stderr)
            return 1
        print("# tri_node bench node --loss-test\n")
        print("\n".join(header_lines()) + "\n")
        print(format_loss(loss))
        if args.json is not None:
            loss_payload = {
                "loss_test": {
                    **_json_phase(loss.phase),
                    "rate_hz": loss.rate_hz,
                    "duration_s": loss.duration_s,
                }
            }
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(loss_payload, indent=2) + "\n")
        return 0 if loss.phase.lost == 0 and loss.phase.received == loss.phase.sent else 1

    quick = args.quick
    settings = Settings(
        sizes=tuple(args.sizes or (QUICK_SIZES if quick else DEFAULT_SIZES)),
        window=args.window,
        duration=args.duration or (0.3 if quick else DEFAULT_DURATION),
        rounds=args.rounds or (1 if quick else DEFAULT_ROUNDS),
        reliable=not args.best_effort,
        depth=max(10, args.window),
        method=args.method,
        seed=args.seed,
    )
    targets: tuple[Target, ...] = (args.only,) if args.only else TARGETS
    if args.bound and not args.only:
        targets = (*targets, GLUE)
    try:
        results = run_benchmark(
            settings, targets=targets, profile_dir=args.profile, progress=progress
        )
    except RuntimeError as err:
        print(f"tri_node bench node: {err}", file=sys.stderr)
        return 1
    print("# tri_node bench node\n")
    print("\n".join(header_lines(settings)) + "\n")
    print(format_results(results, settings))
    if args.json is not None:
        payload: dict[str, Any] = {
            "settings": asdict(settings),
            "results": [
                {
                    "target": r.target,
                    "n": r.n,
                    "fps": r.fps,
                    "latency_p50_ms": r.p50_ms,
                    "latency_p99_ms": r.p99_ms,
                    "cpu_ms_per_frame": r.cpu_ms_per_frame,
                    "driver_cpu_ms_per_frame": r.driver_cpu_ms_per_frame,
                    "frames": r.frames,
                    "lost": r.lost,
                    "late": r.late,
                    "throughput": [_json_phase(p) for p in r.throughput],
                    "latency": [_json_phase(p) for p in r.latency],
                }
                for r in results
            ],
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(glue_main() if sys.argv[1:2] == [GLUE_FLAG] else relay_main())
