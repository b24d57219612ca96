"""``tri_node bench node --callback-timing``: the thread CPU time of each process's callbacks.

The fps ratio of two processes on a shared machine moves with the load from elsewhere; the
CPU time the process's own thread spends in its calls, measured in the same run, is the
steadier figure of what its code costs. In each process under test, :class:`CallbackTimers`
wraps

* the callback of the ``matches`` subscription: one executor turn's work, the message the
  executor took and those taken behind it in the same turn
  (``tri_node.ros.transport.take_queued``);
* ``publish`` of the ``points`` publisher;
* in the node (and the glue), ``process_frame`` as the node calls it;

with the thread's CPU clock (``time.thread_time_ns``) and notes when each call started
(``time.monotonic_ns``, one clock for every process of the machine), and writes them to a JSON
file as the process exits. The driver keeps the span of each timed loop (not the warm-up), and
:func:`summarise` gives the medians per process and size over the calls inside them.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

__all__ = ["KEYS", "CallbackTimers", "CallbackTiming", "summarise"]

#: The timed calls: the matches callback, publish on ``points``, the node's process_frame.
KEYS = ("callback", "publish", "process_frame")

F = TypeVar("F", bound=Callable[..., Any])


class CallbackTimers:
    """Timers of one process under test (installed in that process).

    Attributes
    ----------
    samples : dict of str to list of (int, int)
        For each of :data:`KEYS`, ``(start, cpu)`` per call: the monotonic clock at the start
        and the thread CPU time of the call (nanoseconds).
    """

    def __init__(self) -> None:
        self.samples: dict[str, list[tuple[int, int]]] = {key: [] for key in KEYS}

    def timed(self, real: F, key: str) -> F:
        """Return ``real`` wrapped with the timer ``key``."""
        record = self.samples[key].append

        def call(*args: Any, **kwargs: Any) -> Any:
            start = time.monotonic_ns()
            cpu = time.thread_time_ns()
            try:
                return real(*args, **kwargs)
            finally:
                record((start, time.thread_time_ns() - cpu))

        return call  # type: ignore[return-value]

    def install(self, *, ros_node: Any = None) -> None:
        """Wrap the calls of every node created from now on in this process.

        Parameters
        ----------
        ros_node : module, optional
            :mod:`tri_node.ros.node`, whose ``process_frame`` is wrapped too (the node's
            module looks it up at every frame).
        """
        from rclpy.node import Node

        create_subscription = Node.create_subscription
        create_publisher = Node.create_publisher
        timers = self

        def subscription(
            node: Node, msg_type: Any, topic: str, callback: Any, *a: Any, **k: Any
        ) -> Any:
            if topic == "matches":
                callback = timers.timed(callback, "callback")
            return create_subscription(node, msg_type, topic, callback, *a, **k)

        def publisher(node: Node, msg_type: Any, topic: str, *a: Any, **k: Any) -> Any:
            made = create_publisher(node, msg_type, topic, *a, **k)
            if topic == "points":
                made.publish = timers.timed(made.publish, "publish")  # type: ignore[method-assign]
            return made

        Node.create_subscription = subscription  # type: ignore[method-assign,assignment]
        Node.create_publisher = publisher  # type: ignore[method-assign,assignment]
        if ros_node is not None:
            ros_node.process_frame = self.timed(ros_node.process_frame, "process_frame")

    def dump(self, path: Path) -> None:
        """Write :attr:`samples` to ``path`` as JSON."""
        path.write_text(json.dumps(self.samples))


@dataclass(frozen=True)
class CallbackTiming:
    """Median thread CPU time per call of one process under test at one size (microseconds).

    Attributes
    ----------
    callback_us : float
        The ``matches`` callback (one executor turn).
    publish_us : float
        ``publish`` on ``points``.
    process_frame_us : float
        The node's ``process_frame`` (NaN for the relay).
    turns : int
        Callbacks timed.
    frames : int
        Clouds published on ``points``.
    """

    callback_us: float
    publish_us: float
    process_frame_us: float
    turns: int
    frames: int

    @property
    def frames_per_turn(self) -> float:
        """Clouds published per executor turn of the ``matches`` subscription."""
        return self.frames / self.turns if self.turns else math.nan


def summarise(path: Path, windows: Sequence[tuple[int, int]]) -> CallbackTiming:
    """Medians of the calls that started inside ``windows``, from the file of one process.

    Parameters
    ----------
    path : Path
        What :meth:`CallbackTimers.dump` wrote.
    windows : sequence of (int, int)
        Spans ``[start, end]`` of the timed loops (``time.monotonic_ns``).

    Returns
    -------
    CallbackTiming
        NaN for a call that was not made in the windows.
    """
    samples: Mapping[str, list[list[int]]] = json.loads(path.read_text())

    def inside(key: str) -> list[int]:
        return [
            cpu
            for start, cpu in samples.get(key, [])
            if any(low <= start <= high for low, high in windows)
        ]

    def median_us(values: list[int]) -> float:
        return statistics.median(values) / 1e3 if values else math.nan

    callbacks, publishes = inside("callback"), inside("publish")
    return CallbackTiming(
        callback_us=median_us(callbacks),
        publish_us=median_us(publishes),
        process_frame_us=median_us(inside("process_frame")),
        turns=len(callbacks),
        frames=len(publishes),
    )
