"""Frame assembly: matches paired with the camera_info messages of their stamp.

:class:`FrameAssembler` keeps bounded queues of camera_info and matches messages and pairs
them under one of the three ``camera_sync`` modes (exact, approximate, latest), for the two
cameras of a stereo rig or the V cameras of ``PipelineConfig.cameras``; each message added
gives an :class:`Assembly`: the frames it completed, the matches it dropped and why, and notes
about the message itself. No work is done per point, and a camera_info that repeats a matrix
already seen is not read or checked again (the projection is cached per matrix).
"""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any, Generic, TypeVar, cast

import numpy as np
from numpy.typing import NDArray

from msg_adapters import AdapterError, projection_from_camera_info

from .config import Camera, PipelineConfig, Problem, Report

__all__ = ["Assembly", "Frame", "FrameAssembler"]

FloatArray = NDArray[np.float64]
M = TypeVar("M")

_P_PARAMS = ("left_p", "right_p")
#: Validated projection matrices an assembler remembers, by the bytes of their ``p``.
_KNOWN_MAX = 64


@dataclass(frozen=True, eq=False)
class Frame(Generic[M]):
    """Matches with the cameras they were measured in: what a frame is processed from.

    Attributes
    ----------
    stamp_ns : int
        Stamp of the matches (nanoseconds); the output cloud carries it.
    P0, P1 : ndarray, shape (3, 4)
        Cameras of image 0 (left) and image 1 (right), pixels per world unit.
    frame_id : str
        Frame of the output cloud.
    matches : M
        The matches payload, usually ``msg_adapters.Matches``
        (see :class:`~tri_node.pipeline.MatchesLike`).
    camera_infos : tuple of (CameraInfo or None), one per camera
        The camera_info messages used; None for a camera given as a parameter.
    more : tuple of ndarray, shape (3, 4) each
        Cameras of images 2, 3, ... of a rig of more than two cameras (empty for a stereo
        pair).
    """

    stamp_ns: int
    P0: FloatArray
    P1: FloatArray
    frame_id: str
    matches: M
    camera_infos: tuple[Any | None, ...]
    more: tuple[FloatArray, ...] = ()

    @property
    def projections(self) -> tuple[FloatArray, ...]:
        """Every camera of the frame, image 0 first: ``(P0, P1, *more)``."""
        return (self.P0, self.P1, *self.more)


@dataclass(frozen=True, eq=False)
class Assembly(Generic[M]):
    """What one message added to a :class:`FrameAssembler` produced.

    Attributes
    ----------
    frames : tuple of Frame
        Frames now complete, oldest matches first.
    dropped : tuple of Report
        One report per matches message dropped by this call (the one added, or one that was
        waiting), with the reason and the fix.
    notes : tuple of Report
        Reports about the message added that drop no matches: a camera_info that was
        rejected (the matches that pair with it are dropped later, in ``dropped``).
    waiting : int
        Matches still waiting for their camera_info after this message.
    queued : int or None
        Stamp (nanoseconds) of the matches message added by this call if it now waits for its
        camera_info; None otherwise (and for a camera_info).
    """

    frames: tuple[Frame[M], ...] = ()
    dropped: tuple[Report, ...] = ()
    notes: tuple[Report, ...] = ()
    waiting: int = 0
    queued: int | None = None

    @property
    def reports(self) -> tuple[Report, ...]:
        """Every report, in the order to log them: ``notes``, then ``dropped``."""
        return self.notes + self.dropped if self.notes else self.dropped


#: The Assembly of a message that completes nothing and reports nothing, with none waiting.
_NOTHING: Assembly[Any] = Assembly()


@dataclass(frozen=True, eq=False)
class _CameraEntry:
    """A usable camera_info, or the reason it was rejected (``P`` is None then)."""

    stamp_ns: int
    P: FloatArray | None
    info: Any
    rejected: str = ""


@dataclass(frozen=True, eq=False)
class _Pending(Generic[M]):
    stamp_ns: int
    matches: M
    frame_id: str


def _fixed_entries(config: PipelineConfig) -> tuple[_CameraEntry | None, ...]:
    """Return the entries of the cameras given as parameters (None for one from camera_info)."""
    return tuple(None if P is None else _CameraEntry(0, P, None) for P in config.fixed_projections)


def _p_key(raw: Any) -> bytes | None:
    """Return the bytes of a camera_info's ``p`` as 12 float64 numbers, or None if not that."""
    if isinstance(raw, np.ndarray):
        if raw.dtype == np.float64 and raw.size == 12:
            return raw.tobytes()
        return None
    try:
        array = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return array.tobytes() if array.size == 12 else None


class FrameAssembler(Generic[M]):
    """Pair matches with camera_info messages by stamp, in bounded queues.

    The sync mode (``config.camera_sync``) decides which camera_info a matches message uses:

    * ``exact``: the one with the same stamp;
    * ``approximate``: the one with the nearest stamp, if within ``sync_slop``;
    * ``latest``: the most recent usable one, whatever its stamp (a static rig).

    Matches wait (at most ``queue_size`` of them) until every camera is there (the two of a
    stereo pair, or the V of ``config.cameras``); a camera given as ``left_p`` / ``right_p``
    is always there. Each camera keeps its last ``queue_size`` camera_info messages. A waiting
    matches message is dropped, with a :class:`Report` in :attr:`Assembly.dropped`, when the
    queue overflows, when a camera queue has moved past its stamp (its camera_info can no
    longer arrive in time), or when a camera_info it pairs with was rejected. Messages may
    arrive in any order; no work is done per point. The projection of a camera_info is read
    and checked once per matrix: one that repeats a matrix seen before (a driver publishes its
    calibration with every image) only costs a look-up.

    Parameters
    ----------
    config : PipelineConfig
        Cameras, sync mode, slop, queue size, frame_id override and fixed cameras are read
        from it.
    """

    def __init__(self, config: PipelineConfig) -> None:
        self._config = config
        views = config.views
        self._topics = config.camera_topics
        self._cameras: tuple[OrderedDict[int, _CameraEntry], ...] = tuple(
            OrderedDict() for _ in range(views)
        )
        self._latest: list[_CameraEntry | None] = [None] * views
        self._pending: deque[_Pending[M]] = deque()
        self._fixed = _fixed_entries(config)
        self._known: dict[bytes, FloatArray] = {}

    @property
    def config(self) -> PipelineConfig:
        """The configuration in use."""
        return self._config

    @property
    def waiting(self) -> int:
        """Number of matches messages waiting for their camera_info."""
        return len(self._pending)

    def reconfigure(self, config: PipelineConfig) -> Assembly[M]:
        """Switch to a new configuration, keeping the queued messages that still fit.

        Parameters
        ----------
        config : PipelineConfig
            The new configuration.

        Returns
        -------
        Assembly
            Frames that the new configuration completes; the matches dropped because the
            queues shrank, or whose camera_info can no longer arrive.

        Raises
        ------
        ValueError
            If the new configuration has other cameras (they are fixed for an assembler).
        """
        if config.cameras != self._config.cameras:
            raise ValueError(
                f"the cameras of an assembler cannot change (from {list(self._config.cameras)} "
                f"to {list(config.cameras)}); make a new FrameAssembler"
            )
        self._config = config
        self._fixed = _fixed_entries(config)
        for store in self._cameras:
            while len(store) > config.queue_size:
                store.popitem(last=False)
        dropped: list[Report] = []
        while len(self._pending) > config.queue_size:
            dropped.append(self._unmatched_report(self._pending.popleft(), overflow=True))
        return self._resolve(dropped)

    def add_camera_info(self, camera: Camera, stamp_ns: int, info: Any) -> Assembly[M]:
        """Add a camera_info message of camera ``camera`` (0 = left, 1 = right, ...).

        Parameters
        ----------
        camera : int
            ``LEFT`` (image 0), ``RIGHT`` (image 1), or the index of the camera in
            ``config.cameras``.
        stamp_ns : int
            ``header.stamp`` of the message (nanoseconds).
        info : CameraInfo
            ``sensor_msgs/CameraInfo`` (rclpy message or rosbags dataclass); its ``p`` must be a
            rank-3 projection matrix.

        Returns
        -------
        Assembly
            Frames completed by this message; a note if the message was rejected, and the
            matches dropped because they pair with a rejected camera_info or theirs can no
            longer arrive.
        """
        views = len(self._cameras)
        if (
            isinstance(camera, bool)
            or not isinstance(camera, (int, np.integer))
            or not 0 <= camera < views
        ):
            names = "LEFT (0) or RIGHT (1)" if views == 2 else f"an index 0..{views - 1}"
            raise ValueError(f"camera must be {names}, got {camera!r}")
        camera = int(camera)
        stamp_ns = int(stamp_ns)
        if self._fixed[camera] is not None:
            return Assembly(waiting=len(self._pending))  # that camera comes from a parameter
        store = self._cameras[camera]
        note: Report | None = None
        try:
            P = self._projection(camera, info)
            entry = _CameraEntry(stamp_ns, P, info)
            self._latest[camera] = entry
        except AdapterError as err:
            entry = _CameraEntry(stamp_ns, None, info, rejected=str(err))
            fate = (
                "the last good one stays in use"
                if self._config.camera_sync == "latest" and self._latest[camera] is not None
                else "matches with this stamp are dropped"
            )
            instead = (
                f", or give the camera as the {_P_PARAMS[camera]} parameter" if camera < 2 else ""
            )
            note = Report(
                Problem.INVALID_CAMERA_INFO,
                stamp_ns,
                f"ignored {self._topics[camera]} with stamp {stamp_ns} ns: {err}; {fate}. "
                f"Publish a calibrated camera_info (P of rank 3){instead}",
            )
        store.pop(stamp_ns, None)
        store[stamp_ns] = entry
        while len(store) > self._config.queue_size:
            store.popitem(last=False)
        if not self._pending and note is None:  # the usual camera_info: ahead of its matches
            return _NOTHING
        return self._resolve([], notes=() if note is None else (note,))

    def _projection(self, camera: Camera, info: Any) -> FloatArray:
        """Return the checked, read-only P of ``info``: cached per matrix, checked once.

        The very same ``p`` array as the camera's last good camera_info (one that views an
        immutable ``bytes`` object, as ``StampedDecoder`` hands out a repeated calibration)
        is not even read; any other ``p`` is looked up by its bytes among the matrices already
        checked, and only a new one goes through ``projection_from_camera_info``. Raises its
        AdapterError for an unusable ``p``.
        """
        raw = getattr(info, "p", None)
        last = self._latest[camera]
        if (
            last is not None
            and last.P is not None
            and isinstance(raw, np.ndarray)
            and isinstance(raw.base, bytes)
            and last.info is not None
            and raw is getattr(last.info, "p", None)
        ):
            return last.P
        key = _p_key(raw)
        if key is not None:
            known = self._known.get(key)
            if known is not None:
                return known
        P = projection_from_camera_info(info)
        P.flags.writeable = False  # frames share it
        if key is not None:
            if len(self._known) >= _KNOWN_MAX:
                self._known.clear()
            self._known[key] = P
        return P

    def add_matches(self, stamp_ns: int, matches: M, *, frame_id: str = "") -> Assembly[M]:
        """Add a matches message; it becomes a frame as soon as every camera is known.

        Parameters
        ----------
        stamp_ns : int
            ``header.stamp`` of the matches (nanoseconds), normally that of the images.
        matches : M
            The payload carried into the frame (usually ``msg_adapters.Matches``).
        frame_id : str, optional
            ``header.frame_id`` of the matches; used as the output frame only when neither the
            ``frame_id`` option nor camera 0's camera_info provides one.

        Returns
        -------
        Assembly
            Frames completed (this one, if its cameras are known), the matches dropped (this
            one, or one that waited and overflowed the queue or can no longer be paired), and
            ``queued``, this message's stamp if it waits.
        """
        pending = _Pending(int(stamp_ns), matches, frame_id)
        if not self._pending:  # the usual case: only this message can settle
            outcome = self._settle(pending)
            if isinstance(outcome, Frame):
                return Assembly(frames=(outcome,))
            if outcome is not None:
                return Assembly(dropped=(outcome,))
            self._pending.append(pending)
            return Assembly(waiting=1, queued=pending.stamp_ns)
        dropped: list[Report] = []
        if len(self._pending) >= self._config.queue_size:
            dropped.append(self._unmatched_report(self._pending.popleft(), overflow=True))
        self._pending.append(pending)
        return self._resolve(dropped, added=pending)

    # -- internals ---------------------------------------------------------------------------

    def _lookup(self, camera: Camera, stamp_ns: int) -> _CameraEntry | None:
        """Return the camera_info that matches at ``stamp_ns`` pair with under the sync mode."""
        mode = self._config.camera_sync
        if mode == "latest":
            return self._latest[camera]
        store = self._cameras[camera]
        if mode == "exact":
            return store.get(stamp_ns)
        slop = self._config.slop_ns
        best: _CameraEntry | None = None
        for entry in store.values():  # at most queue_size entries
            gap = abs(entry.stamp_ns - stamp_ns)
            if gap <= slop and (best is None or gap < abs(best.stamp_ns - stamp_ns)):
                best = entry
        return best

    def _window_passed(self, camera: Camera, stamp_ns: int) -> bool:
        """Whether a camera's queue is full and entirely newer than ``stamp_ns`` + slop."""
        store = self._cameras[camera]
        if self._config.camera_sync == "latest" or len(store) < self._config.queue_size:
            return False
        slop = self._config.slop_ns if self._config.camera_sync == "approximate" else 0
        return min(store) > stamp_ns + slop

    def _resolve(
        self,
        dropped: list[Report],
        *,
        notes: tuple[Report, ...] = (),
        added: _Pending[M] | None = None,
    ) -> Assembly[M]:
        """Settle every waiting matches message; ``added`` is the one this call queued."""
        frames: list[Frame[M]] = []
        still: deque[_Pending[M]] = deque()
        for pending in self._pending:
            outcome = self._settle(pending)
            if outcome is None:
                still.append(pending)
            elif isinstance(outcome, Frame):
                frames.append(outcome)
            else:
                dropped.append(outcome)
        self._pending = still
        queued = added.stamp_ns if added is not None and still and still[-1] is added else None
        return Assembly(
            frames=tuple(frames),
            dropped=tuple(dropped),
            notes=notes,
            waiting=len(still),
            queued=queued,
        )

    def _settle(self, pending: _Pending[M]) -> Frame[M] | Report | None:
        """Return the frame of a waiting matches message, the report dropping it, or None."""
        stamp = pending.stamp_ns
        lookup = self._lookup
        entries = [
            lookup(camera, stamp) if fixed is None else fixed
            for camera, fixed in enumerate(self._fixed)
        ]
        complete = True
        for camera, entry in enumerate(entries):
            if entry is None:
                complete = False
            elif entry.P is None:
                return Report(
                    Problem.INVALID_CAMERA_INFO,
                    stamp,
                    f"dropped matches with stamp {stamp} ns: the "
                    f"{self._topics[camera]} it pairs with (stamp {entry.stamp_ns} ns) was "
                    f"rejected: {entry.rejected}",
                )
        if complete:
            return self._frame(pending, cast(list[_CameraEntry], entries))
        if any(
            entry is None and self._window_passed(camera, stamp)
            for camera, entry in enumerate(entries)
        ):
            return self._unmatched_report(pending, overflow=False)
        return None

    def _frame(self, pending: _Pending[M], entries: list[_CameraEntry]) -> Frame[M]:
        first = entries[0]
        frame_id = self._config.frame_id
        if not frame_id and first.info is not None:
            frame_id = str(first.info.header.frame_id)
        if not frame_id:
            frame_id = pending.frame_id
        P0, P1 = cast(FloatArray, first.P), cast(FloatArray, entries[1].P)
        infos = tuple(entry.info for entry in entries)
        if len(entries) == 2:
            return Frame(pending.stamp_ns, P0, P1, frame_id, pending.matches, infos)
        more = tuple(cast(FloatArray, entry.P) for entry in entries[2:])
        return Frame(pending.stamp_ns, P0, P1, frame_id, pending.matches, infos, more)

    def _unmatched_report(self, pending: _Pending[M], *, overflow: bool) -> Report:
        """Report for matches that found no camera_info, naming the topics and the fix."""
        stamp = pending.stamp_ns
        mode = self._config.camera_sync
        fixed = self._config.fixed_projections
        missing = [
            camera
            for camera in range(len(self._cameras))
            if fixed[camera] is None and self._lookup(camera, stamp) is None
        ]
        topics = " and ".join(self._topics[camera] for camera in missing) or "camera_info"
        if mode == "latest":
            instead = (
                ", or give the cameras as the left_p and right_p parameters"
                if len(self._cameras) == 2
                else ""
            )
            return Report(
                Problem.NO_CAMERA_INFO,
                stamp,
                f"dropped matches with stamp {stamp} ns: no usable message received yet on "
                f"{topics}; check that it is published and remapped{instead}",
            )
        spans = []
        for camera in missing:
            store = self._cameras[camera]
            topic = self._topics[camera]
            if store:
                spans.append(f"{topic} has stamps {min(store)}..{max(store)} ns")
            else:
                spans.append(f"nothing received on {topic}")
        rule = "with stamp" if mode == "exact" else f"within {self._config.sync_slop:g} s of"
        why = "queue full" if overflow else "camera_info queue has moved past it"
        return Report(
            Problem.NO_MATCHING_STAMP,
            stamp,
            f"dropped matches with stamp {stamp} ns ({why}): no camera_info {rule} {stamp} ns "
            f"({'; '.join(spans)}). Stamp the matches with their images' stamp; if the matches "
            f"lag the cameras, increase queue_size; otherwise set camera_sync:=approximate with "
            f"sync_slop, or camera_sync:=latest for a static rig",
        )
