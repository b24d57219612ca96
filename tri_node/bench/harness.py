"""The processes under test of ``tri_node bench node``: their namespaces, settings and lives.

Each process under test runs in its own namespace (:func:`namespace`), with a params file
(:func:`params_file`) that gives the node its cameras and method, and both sides the
benchmark's QoS through ``qos_overrides``. :func:`start_child` and :func:`start_children` start
them (:func:`child_command`) in the DDS environment of :func:`ros_environment`;
:meth:`Child.stop` ends one with SIGINT, then SIGKILL if it hangs, and
:func:`start_children` stops them all whatever happens.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import signal
import subprocess
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from tri_node.cli import BLAS_THREAD_VARS

__all__ = [
    "CHILD_FLAGS",
    "CONNECT_TIMEOUT",
    "GLUE",
    "TARGETS",
    "TIMING_FLAG",
    "Child",
    "Target",
    "child_command",
    "namespace",
    "params_file",
    "ros_environment",
    "start_child",
    "start_children",
    "timing_path",
]

Target = Literal["relay", "node", "glue"]
#: The processes under test, in the order they are measured.
TARGETS: tuple[Target, ...] = ("relay", "node")
#: With ``--bound``: the node without its triangulation, measured last.
GLUE: Target = "glue"
#: Options of ``python -m tri_node.bench.relay`` that run the glue or the node instead of the
#: relay, and that time the callbacks (followed by the file to write).
CHILD_FLAGS: dict[Target, str] = {"node": "--node", "glue": "--glue"}
TIMING_FLAG = "--callback-timing"
#: How long the children may take to start and connect (seconds).
CONNECT_TIMEOUT = 60.0

FloatArray = NDArray[np.float64]


def namespace(target: Target) -> str:
    """Return the namespace of a process under test (topics ``<ns>/matches``, ``<ns>/points``).

    It carries the driver's process id, so two benchmarks that happen to share a DDS domain
    never exchange frames.
    """
    return f"/tri_bench_{os.getpid()}/{target}"


def ros_environment(threads: int = 1) -> dict[str, str]:
    """Return the environment for the benchmark's DDS graph, setting it in this process too.

    A random ``ROS_DOMAIN_ID`` (0-101) is chosen when none is set, discovery is limited to
    this machine, and the children's BLAS to one thread.

    Parameters
    ----------
    threads : int, optional
        ``TRI_NODE_THREADS`` of the children: the threads the core's compiled kernels may use.

    Returns
    -------
    dict of str to str
        The environment for the child processes.
    """
    if not os.environ.get("ROS_DOMAIN_ID"):
        os.environ["ROS_DOMAIN_ID"] = str(secrets.randbelow(102))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env = dict(os.environ)
    env.update({var: "1" for var in BLAS_THREAD_VARS})
    env["TRI_NODE_THREADS"] = str(threads)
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
    rig: Sequence[str] = (),
) -> Path:
    """Write the ROS params file of one process under test.

    Parameters
    ----------
    path : Path
        File to write.
    target : {"relay", "node", "glue"}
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
    rig : sequence of str, optional
        Camera names of a rig whose cameras come from camera_info (``cameras``, and the QoS of
        each ``<name>/camera_info`` subscription): ``cameras`` then gives no ``left_p`` /
        ``right_p``.

    Returns
    -------
    Path
        ``path``.
    """
    ns = namespace(target)
    reliability = "reliable" if reliable else "best_effort"
    lines = ["/**:", "  ros__parameters:"]
    topics = [("matches", "subscription"), ("points", "publisher")]
    depths = {"matches": depth, "points": depth if points_depth is None else points_depth}
    if target in ("node", GLUE):
        lines.append(f"    method: {_yaml_value(method)}")
        if rig:
            # Matches may wait for their camera_infos: as many as the loop has outstanding.
            lines.append(f"    cameras: {_yaml_value(list(rig))}")
            lines.append(f"    queue_size: {max(10, depth)}")
            for name in rig:  # a frame's camera_infos must wait with its matches
                topics.append((f"{name}/camera_info", "subscription"))
                depths[f"{name}/camera_info"] = depth
        else:
            lines += [
                f"    left_p: {_yaml_value([float(v) for v in cameras[0].ravel()])}",
                f"    right_p: {_yaml_value([float(v) for v in cameras[1].ravel()])}",
            ]
    lines += ["    qos_overrides:"]
    for topic, kind in topics:
        lines += [
            f"      {ns}/{topic}:",
            f"        {kind}:",
            "          history: keep_last",
            f"          depth: {depths[topic]}",
            f"          reliability: {reliability}",
        ]
    path.write_text("\n".join(lines) + "\n")
    return path


def child_command(
    target: Target, params: Path, *, profile: Path | None = None, timing: Path | None = None
) -> list[str]:
    """Command line of a process under test.

    Parameters
    ----------
    target : {"relay", "node", "glue"}
        Which process.
    params : Path
        Its params file (see :func:`params_file`).
    profile : Path, optional
        Run it under pyinstrument and write the text report here.
    timing : Path, optional
        Time its callbacks and write them here as it exits (:mod:`tri_node.bench.callbacks`);
        the node then runs from :mod:`tri_node.bench.relay`, which installs the timers.

    Returns
    -------
    list of str
        ``python -m tri_node.ros.node`` (what ``ros2 run`` starts) or ``python -m
        tri_node.bench.relay`` with its own options, then the ROS arguments.
    """
    as_node = target == "node" and timing is None
    module = "tri_node.ros.node" if as_node else "tri_node.bench.relay"
    own = [] if as_node or target == "relay" else [CHILD_FLAGS[target]]
    if timing is not None:
        own += [TIMING_FLAG, str(timing)]
    prefix = [sys.executable]
    if profile is not None:
        prefix += ["-m", "pyinstrument", "-r", "text", "--no-color", "-o", str(profile)]
    ros = ["--ros-args", "-r", f"__ns:={namespace(target)}", "--params-file", str(params)]
    return [*prefix, "-m", module, *own, *ros]


def timing_path(timing_dir: Path, target: Target) -> Path:
    """Where the process ``target`` writes its callback timers (see :func:`child_command`)."""
    return timing_dir / f"callbacks_{target}.json"


@dataclass
class Child:
    """A process under test and its log file.

    Attributes
    ----------
    target : {"relay", "node", "glue"}
        Which process.
    process : subprocess.Popen
        The running process.
    log : Path
        Its standard output and error.
    """

    target: Target
    process: subprocess.Popen[bytes]
    log: Path

    @property
    def pid(self) -> int:
        """Process id."""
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


def start_child(
    target: Target,
    params: Path,
    log: Path,
    env: dict[str, str],
    *,
    profile: Path | None = None,
    timing: Path | None = None,
) -> Child:
    """Start one process under test (:func:`child_command`), its output going to ``log``."""
    with log.open("wb") as handle:
        process = subprocess.Popen(
            child_command(target, params, profile=profile, timing=timing),
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=handle,
            stderr=subprocess.STDOUT,
        )
    return Child(target, process, log)


@contextlib.contextmanager
def start_children(
    targets: Sequence[Target],
    workdir: Path,
    env: dict[str, str],
    *,
    reliable: bool,
    depth: int,
    cameras: tuple[FloatArray, FloatArray],
    method: str,
    profile_dir: Path | None = None,
    timing_dir: Path | None = None,
    rig: Sequence[str] = (),
) -> Iterator[dict[Target, Child]]:
    """Start the processes under test; stop them all on exit.

    Parameters
    ----------
    targets : sequence of {"relay", "node", "glue"}
        Processes to start, each in its :func:`namespace`.
    workdir : Path
        Folder for their params files and logs.
    env : dict of str to str
        Their environment (see :func:`ros_environment`).
    reliable, depth, cameras, method, rig
        As for :func:`params_file`.
    profile_dir : Path, optional
        Run them under pyinstrument; reports ``profile_<target>.txt`` here.
    timing_dir : Path, optional
        Time their callbacks; ``callbacks_<target>.json`` here (see :func:`child_command`).

    Yields
    ------
    dict
        The running processes by target.
    """
    started: dict[Target, Child] = {}
    try:
        for target in targets:
            params = params_file(
                workdir / f"{target}.yaml",
                target,
                reliable=reliable,
                depth=depth,
                cameras=cameras,
                method=method,
                rig=rig,
            )
            started[target] = start_child(
                target,
                params,
                workdir / f"{target}.log",
                env,
                profile=None if profile_dir is None else profile_dir / f"profile_{target}.txt",
                timing=None if timing_dir is None else timing_path(timing_dir, target),
            )
        yield started
    finally:
        for child in started.values():
            child.stop()
