"""A stream of frames processed in order, each frame's kernel overlapping the caller's work.

:func:`process_stream` is the offline replay's loop. Each frame runs through the stage in use
(:class:`~tri_node.pipeline.FrameStage`, the triangulating one unless :func:`use_stage` says
otherwise): started as it is read, finished a few frames later.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Any, TypeVar

from .assembly import Frame
from .config import FrameError, PipelineConfig
from .output import FrameOutput
from .process import FrameStage

__all__ = ["STREAM_FRAMES", "STREAM_LAG", "current_stage", "process_stream", "use_stage"]

T = TypeVar("T")

#: :func:`process_stream` finishes a frame at the latest this many items after it.
STREAM_LAG = 16
#: :func:`process_stream` keeps at most this many frames in flight (started, not finished): a
#: frame's kernel is queued behind the previous ones', so the worker thread is never idle
#: when the caller comes to collect, and the caller rarely waits (or helps) for it. Eight
#: rather than two: a worker that is late now and then (a shared machine) still has frames in
#: hand.
STREAM_FRAMES = 8

#: The triangulating stage: :func:`current_stage` outside any :func:`use_stage` block.
_TRIANGULATE = FrameStage()
_STAGE: ContextVar[FrameStage | None] = ContextVar("tri_node_frame_stage", default=None)


def current_stage() -> FrameStage:
    """Return the stage :func:`process_stream` runs frames through here (see :func:`use_stage`).

    Returns
    -------
    FrameStage
        The triangulating stage, unless a :func:`use_stage` block says otherwise.
    """
    return _STAGE.get() or _TRIANGULATE


@contextmanager
def use_stage(stage: FrameStage) -> Iterator[FrameStage]:
    """Run the frames of every :func:`process_stream` started in the block through ``stage``.

    For a caller that does not call :func:`process_stream` itself (the bag replay): a
    benchmark that replaces the triangulation, a test that spies on it. The previous stage is
    back on exit; blocks nest, and each thread (each context) has its own.

    Parameters
    ----------
    stage : FrameStage
        The stage to use, e.g. a subclass that wraps :func:`current_stage`'s.

    Yields
    ------
    FrameStage
        ``stage``.

    Examples
    --------
    >>> from tri_node.pipeline import FrameStage, current_stage, use_stage
    >>> class Counting(FrameStage):
    ...     started = 0
    ...     def start(self, frame, config, **options):
    ...         Counting.started += 1
    ...         return super().start(frame, config, **options)
    >>> with use_stage(Counting()) as stage:
    ...     current_stage() is stage
    True
    >>> type(current_stage()).__name__
    'FrameStage'
    """
    if not isinstance(stage, FrameStage):
        raise TypeError(f"stage must be a FrameStage, got {type(stage).__name__}")
    token = _STAGE.set(stage)
    try:
        yield stage
    finally:
        _STAGE.reset(token)


def process_stream(
    items: Iterable[tuple[T, Any]],
    config: PipelineConfig,
    *,
    serialized: bool = False,
    packed_errors: bool = False,
) -> Iterator[tuple[T, Any]]:
    """Process the frames of a stream in order, each one's kernel overlapping the caller's work.

    The offline replay's loop: the items are ``(tag, item)`` pairs (a tag such as the log time
    travels with its item). Each :class:`~tri_node.pipeline.Frame` comes out as what
    :func:`~tri_node.pipeline.process_frame` gives for it, its
    :class:`~tri_node.pipeline.FrameOutput`, or the :class:`~tri_node.pipeline.FrameError` it
    would raise (yielded, not raised); every other item comes out unchanged; the order is the
    input's. The output of a frame is produced once ``STREAM_FRAMES`` more frames have been
    read (or ``STREAM_LAG`` items after it), so that the frame's kernel (the fast path's, on a
    worker thread) runs while ``items`` is read on and while the caller handles the items
    before it; at most ``STREAM_FRAMES`` frames and ``STREAM_LAG`` items are held. The outputs
    are those of ``process_frame``, bit for bit. The frames run through
    :func:`current_stage`, read when the first item is asked for.

    Parameters
    ----------
    items : iterable of (tag, item)
        Frames and anything else, e.g. reports to log in order.
    config : PipelineConfig
        Method and filters.
    serialized : bool, optional
        As for :func:`~tri_node.pipeline.process_frame`.
    packed_errors : bool, optional
        Have the fast path's kernel also write each frame's errors packed
        (``FrameOutput.valid_errors``), off the caller's thread.

    Yields
    ------
    (tag, FrameOutput or FrameError or item)
        One pair per input pair, in order.
    """
    stage = current_stage()
    start, finish = stage.start, stage.finish
    # The frames in flight, each followed by the items that came after it (the front is
    # always a frame), and whether each entry is a frame.
    waiting: deque[tuple[T, Any, bool]] = deque()
    frames = 0
    for tag, item in items:
        if isinstance(item, Frame):
            started: Any
            try:
                started = start(item, config, serialized=serialized, packed_errors=packed_errors)
            except FrameError as err:
                started = err
            waiting.append((tag, started, True))
            frames += 1
            while frames > STREAM_FRAMES:  # the oldest frame and the items after it
                first_tag, first, _ = waiting.popleft()
                frames -= 1
                yield _collect(finish, first_tag, first, config)
                while waiting and not waiting[0][2]:
                    later_tag, later, _ = waiting.popleft()
                    yield later_tag, later
        elif not waiting:  # no frame in flight: nothing to keep in order with
            yield tag, item
        else:
            waiting.append((tag, item, False))
            if len(waiting) > STREAM_LAG:  # no next frame soon: do not hold the stream back
                frames = 0
                while waiting:
                    held_tag, held, is_frame = waiting.popleft()
                    yield (
                        _collect(finish, held_tag, held, config) if is_frame else (held_tag, held)
                    )
    while waiting:
        held_tag, held, is_frame = waiting.popleft()
        yield _collect(finish, held_tag, held, config) if is_frame else (held_tag, held)


def _collect(
    finish: Callable[[Any, PipelineConfig], FrameOutput],
    tag: T,
    started: Any,
    config: PipelineConfig,
) -> tuple[T, Any]:
    """Finish a started frame: ``(tag, FrameOutput)``, or ``(tag, FrameError)``."""
    if isinstance(started, FrameError):  # raised when it was started
        return tag, started
    try:
        return tag, finish(started, config)
    except FrameError as err:
        return tag, err
