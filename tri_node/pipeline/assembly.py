"""Frame assembly: matches paired with the camera_info messages of their stamp.

:class:`FrameAssembler` keeps bounded queues of camera_info and matches messages and pairs
them under one of the three ``camera_sync`` modes (exact, approximate, latest); each message
added gives an :class:`Assembly`: the frames it completed, the matches it dropped and why, and
notes about the message itself. No work is done per point.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any, Generic, TypeVar, cast

import numpy as np
from numpy.typing import NDArray

from msg_adapters import AdapterError, projection_from_camera_info

from .config import LEFT, RIGHT, Camera, PipelineConfig, Problem, Report

__all__ = ["Assembly", "Frame", "FrameAssembler"]

FloatArray = NDArray[np.float64]
M = TypeVar("M")

_CAMERAS: tuple[Camera, Camera] = (LEFT, RIGHT)
_TOPICS = ("left/camera_info", "right/camera_info")
_P_PARAMS = ("left_p", "right_p")


@dataclass(frozen=True, eq=False)
class Frame(Generic[M]):
    """Matches with the two cameras they were measured in: what a frame is processed from.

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
    camera_infos : tuple of (CameraInfo or None), length 2
        The left and right camera_info messages used; None for a camera given as a parameter.
    """

    stamp_ns: int
    P0: FloatArray
    P1: FloatArray
    frame_id: str
    matches: M
    camera_infos: tuple[Any | None, Any | None]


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


def _fixed_entries(config: PipelineConfig) -> tuple[_CameraEntry | None, _CameraEntry | None]:
    """Return the entries of the cameras given as parameters (None for one from camera_info)."""
    left, right = config.fixed_projections
    return (
        None if left is None else _CameraEntry(0, left, None),
        None if right is None else _CameraEntry(0, right, None),
    )


class FrameAssembler(Generic[M]):
    """Pair matches with camera_info messages by stamp, in bounded queues.

    The sync mode (``config.camera_sync``) decides which camera_info a matches message uses:

    * ``exact``: the one with the same stamp;
    * ``approximate``: the one with the nearest stamp, if within ``sync_slop``;
    * ``latest``: the most recent usable one, whatever its stamp (a static rig).

    Matches wait (at most ``queue_size`` of them) until both cameras are there; a camera given
    as ``left_p`` / ``right_p`` is always there. Each camera keeps its last ``queue_size``
    camera_info messages. A waiting matches message is dropped, with a :class:`Report` in
    :attr:`Assembly.dropped`, when the queue overflows, when both camera queues have moved past
    its stamp (its camera_info can no longer arrive in time), or when the camera_info it pairs
    with was rejected. Messages may arrive in any order; no work is done per point.

    Parameters
    ----------
    config : PipelineConfig
        Sync mode, slop, queue size, frame_id override and fixed cameras are read from it.
    """

    def __init__(self, config: PipelineConfig) -> None:
        self._config = config
        self._cameras: tuple[OrderedDict[int, _CameraEntry], OrderedDict[int, _CameraEntry]] = (
            OrderedDict(),
            OrderedDict(),
        )
        self._latest: list[_CameraEntry | None] = [None, None]
        self._pending: deque[_Pending[M]] = deque()
        self._fixed = _fixed_entries(config)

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
        """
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
        """Add a camera_info message of the left (0) or right (1) camera.

        Parameters
        ----------
        camera : {0, 1}
            ``LEFT`` (image 0) or ``RIGHT`` (image 1).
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
        if camera not in (LEFT, RIGHT):
            raise ValueError(f"camera must be LEFT (0) or RIGHT (1), got {camera!r}")
        stamp_ns = int(stamp_ns)
        if self._config.fixed_projections[camera] is not None:
            return Assembly(waiting=len(self._pending))  # that camera comes from a parameter
        store = self._cameras[camera]
        note: Report | None = None
        try:
            P: FloatArray | None = self._same_projection(camera, info)
            if P is None:
                P = projection_from_camera_info(info)
                P.flags.writeable = False  # frames may share it (see _same_projection)
            entry = _CameraEntry(stamp_ns, P, info)
            self._latest[camera] = entry
        except AdapterError as err:
            entry = _CameraEntry(stamp_ns, None, info, rejected=str(err))
            fate = (
                "the last good one stays in use"
                if self._config.camera_sync == "latest" and self._latest[camera] is not None
                else "matches with this stamp are dropped"
            )
            note = Report(
                Problem.INVALID_CAMERA_INFO,
                stamp_ns,
                f"ignored {_TOPICS[camera]} with stamp {stamp_ns} ns: {err}; {fate}. "
                f"Publish a calibrated camera_info (P of rank 3), or give the camera as "
                f"the {_P_PARAMS[camera]} parameter",
            )
        store.pop(stamp_ns, None)
        store[stamp_ns] = entry
        while len(store) > self._config.queue_size:
            store.popitem(last=False)
        if not self._pending and note is None:  # the usual camera_info: ahead of its matches
            return _NOTHING
        return self._resolve([], notes=() if note is None else (note,))

    def _same_projection(self, camera: Camera, info: Any) -> FloatArray | None:
        """Return the last good P of ``camera`` if ``info`` holds the very same ``p`` array.

        Only for an array that views an immutable ``bytes`` object (a deserialised message's):
        it cannot have changed, so it need not be read and checked again.
        ``StampedDecoder`` hands out a repeated calibration with the same arrays.
        """
        last = self._latest[camera]
        if last is None or last.info is None:
            return None
        raw = getattr(info, "p", None)
        if (
            isinstance(raw, np.ndarray)
            and isinstance(raw.base, bytes)
            and raw is getattr(last.info, "p", None)
        ):
            return last.P
        return None

    def add_matches(self, stamp_ns: int, matches: M, *, frame_id: str = "") -> Assembly[M]:
        """Add a matches message; it becomes a frame as soon as both cameras are known.

        Parameters
        ----------
        stamp_ns : int
            ``header.stamp`` of the matches (nanoseconds), normally that of the images.
        matches : M
            The payload carried into the frame (usually ``msg_adapters.Matches``).
        frame_id : str, optional
            ``header.frame_id`` of the matches; used as the output frame only when neither the
            ``frame_id`` option nor a left camera_info provides one.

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
        fixed_left, fixed_right = self._fixed
        left = self._lookup(LEFT, stamp) if fixed_left is None else fixed_left
        right = self._lookup(RIGHT, stamp) if fixed_right is None else fixed_right
        entries = ((LEFT, left), (RIGHT, right))
        for camera, entry in entries:
            if entry is not None and entry.P is None:
                return Report(
                    Problem.INVALID_CAMERA_INFO,
                    stamp,
                    f"dropped matches with stamp {stamp} ns: the "
                    f"{_TOPICS[camera]} it pairs with (stamp {entry.stamp_ns} ns) was "
                    f"rejected: {entry.rejected}",
                )
        if left is not None and right is not None:
            return self._frame(pending, left, right)
        if any(entry is None and self._window_passed(camera, stamp) for camera, entry in entries):
            return self._unmatched_report(pending, overflow=False)
        return None

    def _frame(self, pending: _Pending[M], left: _CameraEntry, right: _CameraEntry) -> Frame[M]:
        frame_id = self._config.frame_id
        if not frame_id and left.info is not None:
            frame_id = str(left.info.header.frame_id)
        if not frame_id:
            frame_id = pending.frame_id
        P0, P1 = cast(FloatArray, left.P), cast(FloatArray, right.P)
        return Frame(pending.stamp_ns, P0, P1, frame_id, pending.matches, (left.info, right.info))

    def _unmatched_report(self, pending: _Pending[M], *, overflow: bool) -> Report:
        """Report for matches that found no camera_info, naming the topics and the fix."""
        stamp = pending.stamp_ns
        mode = self._config.camera_sync
        fixed = self._config.fixed_projections
        missing = [
            camera
            for camera in _CAMERAS
            if fixed[camera] is None and self._lookup(camera, stamp) is None
        ]
        topics = " and ".join(_TOPICS[camera] for camera in missing) or "camera_info"
        if mode == "latest":
            return Report(
                Problem.NO_CAMERA_INFO,
                stamp,
                f"dropped matches with stamp {stamp} ns: no usable message received yet on "
                f"{topics}; check that it is published and remapped, or give the cameras as "
                f"the left_p and right_p parameters",
            )
        spans = []
        for camera in missing:
            store = self._cameras[camera]
            if store:
                spans.append(f"{_TOPICS[camera]} has stamps {min(store)}..{max(store)} ns")
            else:
                spans.append(f"nothing received on {_TOPICS[camera]}")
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
