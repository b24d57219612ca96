"""The report of ``tri_node bench node``: Markdown tables and JSON-ready data.

:func:`format_results` renders the loops per process, the node against the relay (with the
ratios :data:`RATIO_TARGETS` asks for) and, with ``--bound``, the glue between them;
:func:`format_loss` the loss test; :func:`format_callbacks` the callbacks' CPU time of
``--callback-timing``. :func:`header_lines` describes the machine and the settings.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

from tri_node.bench.common import MachineInfo
from tri_node.bench.driver import LossResult, Phase, Settings, SizeResult, percentile_ms
from tri_node.bench.harness import GLUE, TARGETS

__all__ = [
    "RATIO_TARGETS",
    "RIG_TARGET",
    "format_callbacks",
    "format_loss",
    "format_results",
    "format_versus_stereo",
    "header_lines",
    "json_phase",
    "json_result",
]

#: Throughput targets: node fps / relay fps at least this at these sizes.
RATIO_TARGETS = {2_000: 0.8, 100_000: 0.5}
#: Latency target of a rig of three or more cameras, each publishing camera_info with every
#: frame: its median latency at most this many times the stereo rig's (``--versus-stereo``).
RIG_TARGET = 1.3


def _fmt(value: float, digits: int = 2) -> str:
    return "n/a" if not math.isfinite(value) else f"{value:,.{digits}f}"


def header_lines(settings: Settings | None = None) -> list[str]:
    """Describe the machine, the transport and the settings (Markdown lines)."""
    machine = MachineInfo.collect()
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    lines = [
        f"CPU: {machine.cpu} ({machine.cpu_count} usable cores; load average {load})  ",
        f"Python {machine.python}, numpy {machine.numpy}, rclpy "
        f"({os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')}), "
        f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID')}, discovery LOCALHOST  ",
        f"Platform: {machine.platform}  ",
    ]
    if settings is not None:
        qos = "reliable" if settings.reliable else "best effort"
        lines.append(
            f"Settings: window {settings.window}, {settings.duration:g} s per throughput loop, "
            f"{settings.rounds} round(s), QoS {qos} keep-last {settings.depth} on both topics, "
            f"method {settings.method}, seed {settings.seed}"
            + (
                ""
                if settings.cameras == 2
                else f", {settings.cameras} cameras each publishing camera_info with every frame"
            )
            + (f", kernels on {settings.threads} threads" if settings.threads != 1 else "")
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


def format_versus_stereo(
    stereo: Sequence[SizeResult], rig: Sequence[SizeResult], settings: Settings
) -> str:
    """Render ``--versus-stereo`` as a Markdown table: each process of the rig against stereo.

    Parameters
    ----------
    stereo, rig : sequence of SizeResult
        From :func:`tri_node.bench.node.run_versus_stereo`.
    settings : Settings
        The rig's settings.

    Returns
    -------
    str
        One row per size and process (node, glue): both rigs' median latency and CPU per
        frame, their ratios, and whether the latency ratio is within :data:`RIG_TARGET`.
    """
    v = settings.cameras
    lines = [
        f"### {v} cameras against stereo, every camera publishing camera_info with every frame",
        "",
        f"Stereo: polynomial; {v} cameras: {settings.method}. glue: the node without its "
        "triangulation (the cost of the messages and of the rig's assembly).",
        "",
        f"| matches/frame | process | stereo p50 [ms] | {v} cameras p50 [ms] | p50 ratio "
        f"| stereo CPU [ms/frame] | {v} cameras CPU [ms/frame] | CPU ratio | target |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    base = {(r.target, r.n): r for r in stereo}
    for r in rig:
        s = base.get((r.target, r.n))
        if s is None:
            continue
        ratio = _ratio(r.p50_ms, s.p50_ms)
        verdict = "met" if ratio <= RIG_TARGET else "NOT met"
        lines.append(
            f"| {r.n:,} | {r.target} | {_fmt(s.p50_ms)} | {_fmt(r.p50_ms)} | {_fmt(ratio)} "
            f"| {_fmt(s.cpu_ms_per_frame)} | {_fmt(r.cpu_ms_per_frame)} "
            f"| {_fmt(_ratio(r.cpu_ms_per_frame, s.cpu_ms_per_frame))} "
            f"| ≤ {RIG_TARGET:g}: {verdict} |"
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
            f"| {_fmt(percentile_ms(p.latencies_s, 50))} "
            f"| {_fmt(percentile_ms(p.latencies_s, 99))} "
            f"| {_fmt(percentile_ms(p.latencies_s, 100))} | {_fmt(p.cpu_ms_per_frame)} "
            f"| {_fmt(100 * result.cpu_load, 0)}% |",
            "",
        ]
    )


def json_phase(p: Phase) -> dict[str, Any]:
    """Return ``p`` as JSON-ready data (every latency; a NaN fps as None)."""
    out = asdict(p)
    out["latencies_s"] = list(p.latencies_s)
    out["fps"] = p.fps if math.isfinite(p.fps) else None
    return out


def format_callbacks(results: Sequence[SizeResult]) -> str:
    """Render the callbacks' thread CPU time (``--callback-timing``) as a Markdown table.

    Parameters
    ----------
    results : sequence of SizeResult
        From :func:`tri_node.bench.node.run_benchmark` with ``callback_timing``.

    Returns
    -------
    str
        One row per size and process: the median thread CPU time of the ``matches`` callback,
        of ``process_frame`` and of ``publish``, the frames an executor turn handled, and the
        callback's time over the relay's.
    """
    lines = [
        "### Callbacks (thread CPU time per call, median over the timed loops)",
        "",
        "| matches/frame | process | callback [µs] | process_frame [µs] | publish [µs] "
        "| turns | frames a turn | callback - relay's [µs] |",
        "|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    relay = {r.n: r.callbacks for r in results if r.target == "relay"}
    for r in results:
        c = r.callbacks
        if c is None:
            continue
        base = relay.get(r.n)
        extra = c.callback_us - base.callback_us if base is not None else math.nan
        lines.append(
            f"| {r.n:,} | {r.target} | {_fmt(c.callback_us, 1)} | {_fmt(c.process_frame_us, 1)} "
            f"| {_fmt(c.publish_us, 1)} | {c.turns} | {_fmt(c.frames_per_turn)} "
            f"| {'' if r.target == 'relay' else _fmt(extra, 1)} |"
        )
    return "\n".join(lines) + "\n"


def json_result(r: SizeResult) -> dict[str, Any]:
    """Return ``r`` as JSON-ready data (its figures, every loop, the callbacks if timed)."""
    out: dict[str, Any] = {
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
        "throughput": [json_phase(p) for p in r.throughput],
        "latency": [json_phase(p) for p in r.latency],
    }
    if r.callbacks is not None:
        out["callbacks"] = {**asdict(r.callbacks), "frames_per_turn": r.callbacks.frames_per_turn}
    return out
