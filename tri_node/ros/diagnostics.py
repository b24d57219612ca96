"""Diagnostics bookkeeping of the triangulation node: counters, windows and a status level.

Nothing here imports rclpy. The node reports what happens to each message (received, waiting
for its camera_info, published, dropped for a :class:`~tri_node.pipeline.Problem`) to a
:class:`DiagnosticsTracker`; once a period it asks for a :class:`DiagnosticsSnapshot`, which it
turns into a ``diagnostic_msgs/DiagnosticStatus``. Recording an event is O(1) and memory is
bounded whatever the message rate: counts live in a fixed ring of time buckets, samples (per
frame processing times, reprojection errors, sync waits) in bounded deques. Its times are
steady wall-clock seconds (``time.monotonic``), also when the node runs on simulated time
(``use_sim_time``): they describe the node's work, and a simulated clock may stand still or
jump back (a looping bag).

The status level follows these rules, over the last ``window_sec`` seconds:

* ERROR if no matches arrived for ``no_input_error_sec``, or if at least
  ``drop_error_fraction`` of the matches messages were dropped;
* WARN if no matches arrived for ``no_input_warn_sec``, or if at least ``drop_warn_fraction``
  of them were dropped;
* OK otherwise.

Points flagged invalid inside a published cloud (NaN matches, no valid point) are counted but
are not drops: the frame still yields its cloud.
"""

from __future__ import annotations

import math
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, fields
from enum import IntEnum
from typing import Any

import numpy as np

from tri_node.pipeline import Problem

__all__ = [
    "DIAGNOSTICS_PARAMETERS",
    "DROP_REASONS",
    "FLAG_PROBLEMS",
    "INTERNAL_ERROR",
    "DiagnosticsConfig",
    "DiagnosticsSnapshot",
    "DiagnosticsTracker",
    "Level",
]

#: Problems that flag points of a cloud that is still published (never a dropped frame).
FLAG_PROBLEMS: tuple[Problem, ...] = (
    Problem.NONFINITE_MATCHES,
    Problem.NO_VALID_POINTS,
    Problem.FIELD_COLLISION,
)
#: Drop reason of a message lost to an unexpected exception (a bug, logged as an error).
INTERNAL_ERROR = "internal_error"
#: Every reason a matches message can be dropped for, in the order they are listed.
DROP_REASONS: tuple[str, ...] = (
    *(p.value for p in Problem if p not in FLAG_PROBLEMS[:2]),
    INTERNAL_ERROR,
)
#: Number of buckets the window is split into (the resolution of the windowed counts).
_BUCKETS = 20
#: Most samples (frames, sync waits) kept for the windowed medians; older ones are forgotten.
_MAX_SAMPLES = 4096
#: Most matches whose sync wait is being timed at once.
_MAX_WAITING = 10_000


class Level(IntEnum):
    """Status level, with the values of ``diagnostic_msgs/DiagnosticStatus``."""

    OK = 0
    WARN = 1
    ERROR = 2


def _check_positive(name: str, value: object, *, high: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    number = float(value)
    if not (math.isfinite(number) and 0.0 < number <= high):
        bound = f"> 0 and <= {high:g}" if math.isfinite(high) else "> 0 and finite"
        raise ValueError(f"{name} must be {bound}, got {value!r}")
    return number


@dataclass(frozen=True, kw_only=True)
class DiagnosticsConfig:
    """When the node publishes diagnostics and when its status turns WARN or ERROR.

    Attributes
    ----------
    period_sec : float
        Seconds between two ``DiagnosticArray`` messages (> 0).
    window_sec : float
        Rates, drop fraction, medians and maxima cover the last this many seconds (> 0).
    drop_warn_fraction : float
        WARN when at least this fraction of the matches messages in the window was dropped,
        in (0, 1].
    drop_error_fraction : float
        ERROR from this fraction on, in [``drop_warn_fraction``, 1].
    no_input_warn_sec : float
        WARN when no matches message arrived for this many seconds (> 0).
    no_input_error_sec : float
        ERROR from this many seconds on (>= ``no_input_warn_sec``).

    Raises
    ------
    ValueError
        If a value is out of range, naming it, the bound and the value.
    """

    period_sec: float = 1.0
    window_sec: float = 10.0
    drop_warn_fraction: float = 0.1
    drop_error_fraction: float = 0.5
    no_input_warn_sec: float = 5.0
    no_input_error_sec: float = 30.0

    def __post_init__(self) -> None:
        """Check every value (see the class docstring)."""
        for name, high in (
            ("period_sec", 3600.0),
            ("window_sec", 86_400.0),
            ("drop_warn_fraction", 1.0),
            ("drop_error_fraction", 1.0),
            ("no_input_warn_sec", 86_400.0),
            ("no_input_error_sec", 86_400.0),
        ):
            object.__setattr__(self, name, _check_positive(name, getattr(self, name), high=high))
        if self.drop_error_fraction < self.drop_warn_fraction:
            raise ValueError(
                f"drop_error_fraction must be >= drop_warn_fraction = {self.drop_warn_fraction:g},"
                f" got {self.drop_error_fraction:g}"
            )
        if self.no_input_error_sec < self.no_input_warn_sec:
            raise ValueError(
                f"no_input_error_sec must be >= no_input_warn_sec = {self.no_input_warn_sec:g}, "
                f"got {self.no_input_error_sec:g}"
            )


#: The node's parameter for each field of DiagnosticsConfig (``diagnostics.period_sec``, ...).
DIAGNOSTICS_PARAMETERS: dict[str, str] = {
    f"diagnostics.{f.name}": f.name for f in fields(DiagnosticsConfig)
}


@dataclass(frozen=True)
class DiagnosticsSnapshot:
    """The node's state at one instant, as published on ``/diagnostics``.

    Totals count since start-up; ``window`` values cover the last ``window_sec`` seconds.

    Attributes
    ----------
    level : Level
        OK, WARN or ERROR (rules in the module docstring).
    message : str
        One line: why the level is not OK, or the rates.
    uptime_sec : float
        Seconds since the tracker was created.
    matches_received : int
        Matches messages received (total).
    camera_info_received : tuple of int, one per camera
        Camera_info messages received per camera (total): left and right for a stereo pair.
    camera_info_rejected : int
        Camera_info messages ignored for an unusable ``P`` (total).
    frames_published : int
        Clouds published (total).
    dropped : dict of str to int
        Matches messages dropped, by reason (total; every one of :data:`DROP_REASONS`,
        zeros included; a :class:`~tri_node.pipeline.Problem` works as a key).
    flagged : dict of Problem to int
        Published clouds with flagged points, by reason (total).
    waiting : int
        Matches waiting for their camera_info now.
    waiting_max : int
        Largest number waiting at once in the window.
    sync_waits : int
        Matches that had to wait for their camera_info (total).
    sync_wait_median_ms, sync_wait_max_ms : float
        Median and largest wait of the waits that ended in the window (milliseconds; NaN if
        none).
    input_rate_hz, output_rate_hz : float
        Matches received and clouds published per second over the window.
    drop_fraction : float
        Dropped / received matches messages in the window (0 without input).
    median_reprojection_error_px : float
        Median over the window's frames of their median reprojection error (pixels; NaN if
        no valid point).
    processing_median_ms, processing_max_ms : float
        Median and largest time from frame complete to cloud published (milliseconds; NaN
        without frames).
    since_input_sec : float
        Seconds since the last matches message (since start-up if none came).
    window_sec : float
        Length of the window (seconds).
    cameras : tuple of str
        The cameras' names, in the order of ``camera_info_received``.
    """

    level: Level
    message: str
    uptime_sec: float
    matches_received: int
    camera_info_received: tuple[int, ...]
    camera_info_rejected: int
    frames_published: int
    dropped: dict[str, int]
    flagged: dict[Problem, int]
    waiting: int
    waiting_max: int
    sync_waits: int
    sync_wait_median_ms: float
    sync_wait_max_ms: float
    input_rate_hz: float
    output_rate_hz: float
    drop_fraction: float
    median_reprojection_error_px: float
    processing_median_ms: float
    processing_max_ms: float
    since_input_sec: float
    window_sec: float
    cameras: tuple[str, ...] = ("left", "right")

    @property
    def frames_dropped(self) -> int:
        """Matches messages dropped, all reasons (total)."""
        return sum(self.dropped.values())

    def key_values(self) -> list[tuple[str, str]]:
        """Return the snapshot as ``(key, value)`` strings for ``DiagnosticStatus.values``.

        The keys are stable (every problem is listed, zeros included), so a monitor can parse
        them; numbers are plain decimals, ``nan`` where undefined.
        """
        items: list[tuple[str, Any]] = [
            ("uptime (s)", f"{self.uptime_sec:.1f}"),
            ("matches received", self.matches_received),
        ]
        items += [
            (f"{name} camera_info received", count)
            for name, count in zip(self.cameras, self.camera_info_received, strict=True)
        ]
        items += [
            ("camera_info rejected", self.camera_info_rejected),
            ("frames published", self.frames_published),
            ("frames dropped", self.frames_dropped),
        ]
        items += [(f"dropped: {reason}", n) for reason, n in self.dropped.items()]
        items += [(f"flagged: {p.value}", n) for p, n in self.flagged.items()]
        items += [
            ("matches waiting for camera_info", self.waiting),
            ("matches waiting, max in window", self.waiting_max),
            ("sync waits", self.sync_waits),
            ("sync wait median (ms)", _fmt(self.sync_wait_median_ms)),
            ("sync wait max (ms)", _fmt(self.sync_wait_max_ms)),
            ("input rate (Hz)", _fmt(self.input_rate_hz)),
            ("output rate (Hz)", _fmt(self.output_rate_hz)),
            ("drop fraction", _fmt(self.drop_fraction, 4)),
            ("median reprojection error (px)", _fmt(self.median_reprojection_error_px, 4)),
            ("processing time median (ms)", _fmt(self.processing_median_ms)),
            ("processing time max (ms)", _fmt(self.processing_max_ms)),
            ("seconds since last matches", _fmt(self.since_input_sec)),
            ("window (s)", _fmt(self.window_sec)),
        ]
        return [(key, str(value)) for key, value in items]


def _fmt(value: float, digits: int = 3) -> str:
    return "nan" if math.isnan(value) else f"{value:.{digits}f}"


@dataclass
class _Bucket:
    index: int
    counts: Counter[str] = field(default_factory=Counter)
    waiting_max: int = 0


class DiagnosticsTracker:
    """Count what happens to the node's messages and summarise it on demand.

    Parameters
    ----------
    config : DiagnosticsConfig
        Window length and level thresholds.
    clock : callable, optional
        Returns the current time in seconds (monotonic); ``time.monotonic`` by default.
    cameras : sequence of str, optional
        Names of the cameras whose camera_infos are counted (``left``, ``right`` by default).
    """

    def __init__(
        self,
        config: DiagnosticsConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        cameras: Sequence[str] = ("left", "right"),
    ) -> None:
        self._config = config
        self._cameras = tuple(cameras)
        self._camera_keys = tuple(f"camera_info{k}" for k in range(len(self._cameras)))
        self._clock = clock
        self._start = clock()
        self._resolution = config.window_sec / _BUCKETS
        self._buckets: deque[_Bucket] = deque(maxlen=_BUCKETS + 1)
        self._totals: Counter[str] = Counter()
        self._dropped: Counter[str] = Counter()
        self._flagged: Counter[Problem] = Counter()
        self._frames: deque[tuple[float, float, float]] = deque(maxlen=_MAX_SAMPLES)
        self._waits: deque[tuple[float, float]] = deque(maxlen=_MAX_SAMPLES)
        self._arrivals: OrderedDict[int, float] = OrderedDict()
        self._last_matches: float | None = None
        self._waiting = 0

    @property
    def config(self) -> DiagnosticsConfig:
        """Window and thresholds in use."""
        return self._config

    @property
    def received(self) -> tuple[int, ...]:
        """Messages received so far: matches, then each camera's camera_info (cheap)."""
        totals = self._totals
        return (totals["matches"], *(totals[key] for key in self._camera_keys))

    # -- events --------------------------------------------------------------------------------

    def _bucket(self, now: float) -> _Bucket:
        index = math.floor(now / self._resolution)
        if not self._buckets or self._buckets[-1].index != index:
            self._buckets.append(_Bucket(index, waiting_max=self._waiting))
        return self._buckets[-1]

    def _count(self, key: str, now: float) -> None:
        self._totals[key] += 1
        self._bucket(now).counts[key] += 1

    def matches_received(self) -> None:
        """Count a matches message that arrived (well-formed or not)."""
        now = self._clock()
        self._last_matches = now
        self._count("matches", now)

    def camera_info_received(self, camera: int) -> None:
        """Count a camera_info message of camera ``camera`` (0 = left, 1 = right, ...)."""
        keys = self._camera_keys
        if isinstance(camera, bool) or not isinstance(camera, int) or not 0 <= camera < len(keys):
            names = "0 (left) or 1 (right)" if len(keys) == 2 else f"0..{len(keys) - 1}"
            raise ValueError(f"camera must be {names}, got {camera!r}")
        self._count(keys[camera], self._clock())

    def camera_info_rejected(self) -> None:
        """Count a camera_info ignored because its ``P`` is unusable."""
        self._count("camera_info_rejected", self._clock())

    def sync_wait_started(self, stamp_ns: int) -> None:
        """Start timing the wait of the matches stamped ``stamp_ns`` for their camera_info."""
        now = self._clock()
        self._count("sync_waits", now)
        self._arrivals.pop(stamp_ns, None)
        self._arrivals[stamp_ns] = now
        while len(self._arrivals) > _MAX_WAITING:
            self._arrivals.popitem(last=False)

    def _end_wait(self, stamp_ns: int, now: float, *, completed: bool) -> None:
        started = self._arrivals.pop(stamp_ns, None)
        if started is not None and completed:
            self._waits.append((now, now - started))

    def frame_published(
        self, stamp_ns: int, *, seconds: float, median_reprojection_error: float
    ) -> None:
        """Count the published cloud of the matches stamped ``stamp_ns``.

        Parameters
        ----------
        stamp_ns : int
            Stamp of the frame (nanoseconds).
        seconds : float
            Time taken from the complete frame to the published cloud (seconds).
        median_reprojection_error : float
            Median reprojection error of the frame's valid points (pixels; NaN if none).
        """
        now = self._clock()
        self._count("published", now)
        self._end_wait(stamp_ns, now, completed=True)
        self._frames.append((now, float(seconds), float(median_reprojection_error)))

    def dropped(self, reason: Problem | str, stamp_ns: int) -> None:
        """Count the matches message stamped ``stamp_ns`` as dropped for ``reason``.

        ``reason`` is a :class:`~tri_node.pipeline.Problem` or :data:`INTERNAL_ERROR`.
        """
        if reason not in DROP_REASONS:
            raise ValueError(f"reason must be one of {', '.join(DROP_REASONS)}, got {reason!r}")
        now = self._clock()
        key = str(reason)
        self._dropped[key] += 1
        self._count("dropped", now)
        self._bucket(now).counts[f"dropped:{key}"] += 1
        self._end_wait(stamp_ns, now, completed=False)

    def flagged(self, problem: Problem) -> None:
        """Count a published cloud with points flagged for ``problem`` (not a drop)."""
        self._flagged[problem] += 1
        self._count(f"flagged:{problem.value}", self._clock())

    def set_waiting(self, waiting: int) -> None:
        """Set the number of matches waiting for their camera_info right now."""
        if not waiting and not self._waiting:
            return  # nothing to record (the usual frame, with nothing waiting)
        self._waiting = int(waiting)
        bucket = self._bucket(self._clock())
        bucket.waiting_max = max(bucket.waiting_max, self._waiting)

    # -- summary -------------------------------------------------------------------------------

    def _window(self, now: float) -> tuple[list[_Bucket], float]:
        """Buckets inside the window ending at ``now``, and the time they span (seconds)."""
        first = math.floor((now - self._config.window_sec) / self._resolution) + 1
        buckets = [b for b in self._buckets if b.index >= first]
        span = min(self._config.window_sec, max(now - self._start, 1e-9))
        return buckets, span

    def snapshot(self) -> DiagnosticsSnapshot:
        """Summarise the counters now; see :class:`DiagnosticsSnapshot`."""
        now = self._clock()
        cfg = self._config
        buckets, span = self._window(now)
        counts: Counter[str] = Counter()
        for bucket in buckets:
            counts.update(bucket.counts)
        waiting_max = max([self._waiting, *(b.waiting_max for b in buckets)])
        since = now - (self._start if self._last_matches is None else self._last_matches)
        received, dropped = counts["matches"], counts["dropped"]
        fraction = min(1.0, dropped / max(received, dropped)) if dropped else 0.0
        horizon = now - cfg.window_sec
        frames = [(s, e) for t, s, e in self._frames if t > horizon]
        waits = [w for t, w in self._waits if t > horizon]
        errors = [e for _, e in frames if not math.isnan(e)]

        level, reasons = Level.OK, []
        if since >= cfg.no_input_warn_sec:
            level = Level.ERROR if since >= cfg.no_input_error_sec else Level.WARN
            what = "no matches received" if self._last_matches is None else "no matches"
            reasons.append(f"{what} for {since:.1f} s")
        if dropped and fraction >= cfg.drop_warn_fraction:
            level = max(level, Level.ERROR if fraction >= cfg.drop_error_fraction else Level.WARN)
            causes = Counter(
                {k.split(":", 1)[1]: n for k, n in counts.items() if k.startswith("dropped:")}
            )
            top = ", ".join(f"{name} {n}" for name, n in causes.most_common(3))
            reasons.append(
                f"dropped {dropped} of {max(received, dropped)} matches in the last "
                f"{span:.0f} s ({top})"
            )
        input_rate, output_rate = received / span, counts["published"] / span
        message = "; ".join(reasons) or (
            f"ok: {input_rate:.1f} Hz in, {output_rate:.1f} Hz out, {self._waiting} waiting"
        )
        return DiagnosticsSnapshot(
            level=level,
            message=message,
            uptime_sec=now - self._start,
            matches_received=self._totals["matches"],
            camera_info_received=tuple(self._totals[key] for key in self._camera_keys),
            camera_info_rejected=self._totals["camera_info_rejected"],
            frames_published=self._totals["published"],
            dropped={reason: self._dropped[reason] for reason in DROP_REASONS},
            flagged={p: self._flagged[p] for p in FLAG_PROBLEMS},
            waiting=self._waiting,
            waiting_max=waiting_max,
            sync_waits=self._totals["sync_waits"],
            sync_wait_median_ms=_median_ms(waits),
            sync_wait_max_ms=1e3 * max(waits) if waits else math.nan,
            input_rate_hz=input_rate,
            output_rate_hz=output_rate,
            drop_fraction=fraction,
            median_reprojection_error_px=float(np.median(errors)) if errors else math.nan,
            processing_median_ms=_median_ms(s for s, _ in frames),
            processing_max_ms=1e3 * max((s for s, _ in frames), default=math.nan),
            since_input_sec=since,
            window_sec=cfg.window_sec,
            cameras=self._cameras,
        )


def _median_ms(seconds: Iterable[float]) -> float:
    values = list(seconds)
    return 1e3 * float(np.median(values)) if values else math.nan
