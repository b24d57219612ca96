"""A one-line progress bar for ``tri_node experiments``."""

from __future__ import annotations

import math
import sys
import time
from typing import TextIO

__all__ = ["Progress", "advance"]


class Progress:
    """A one-line progress bar on a text stream (stderr by default).

    Parameters
    ----------
    total : int
        Number of steps of the whole run.
    enabled : bool, optional
        Draw nothing when False.
    stream : TextIO, optional
        Where to draw; ``sys.stderr`` when omitted.
    """

    WIDTH = 30
    #: Least time between two redraws (seconds), so that logs stay short.
    INTERVAL_S = 0.5

    def __init__(self, total: int, *, enabled: bool = True, stream: TextIO | None = None):
        self.total = max(int(total), 1)
        self.done = 0
        self.enabled = enabled
        self.stream = sys.stderr if stream is None else stream
        self.start = time.perf_counter()
        self._drawn = -math.inf

    def step(self, label: str, n: int = 1) -> None:
        """Advance by ``n`` steps and redraw with ``label`` (what is running now)."""
        self.done = min(self.total, self.done + n)
        now = time.perf_counter()
        if not self.enabled or (now - self._drawn < self.INTERVAL_S and self.done < self.total):
            return
        self._drawn = now
        frac = self.done / self.total
        filled = round(frac * self.WIDTH)
        elapsed = now - self.start
        bar = "#" * filled + "." * (self.WIDTH - filled)
        self.stream.write(f"\r[{bar}] {100 * frac:5.1f}% {elapsed:6.1f} s  {label:<40.40}")
        self.stream.flush()

    def close(self) -> None:
        """End the bar's line."""
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def advance(progress: Progress | None, label: str) -> None:
    """Advance ``progress`` by one step labelled ``label``; nothing when it is None."""
    if progress is not None:
        progress.step(label)
