"""Frame assembly and per-frame processing, shared by the live node and the offline replay.

Nothing here imports rclpy: messages come in as objects with the fields of
``sensor_msgs/CameraInfo`` (rclpy messages and rosbags dataclasses alike) and stamps as integer
nanoseconds, so the live node (:mod:`tri_node.ros.node`) and a bag replay feed the same code and get
the same clouds.

The flow per message is::

    assembler = FrameAssembler(config)
    assembly = assembler.add_camera_info(LEFT, stamp_ns, camera_info)   # or RIGHT
    assembly = assembler.add_matches(stamp_ns, read_frame_matches(stamp_ns, cloud))
    for frame in assembly.frames:
        output = process_frame(frame, config)        # structured points + stats
    for report in assembly.reports + output.reports:
        ...                                          # log report.message, throttled per problem

An offline loop (the replay) hands its frames to :func:`process_stream` instead, which gives
the same outputs and overlaps each frame's triangulation with reading the next one.

Every way a message can fail (no camera for its stamp, a degenerate camera, a malformed cloud,
too many matches, ...) is a :class:`Problem`; the assembler returns it as a :class:`Report` and
:func:`process_frame` raises it as a :class:`FrameError`. Each message names the problem and the
fix, for a person reading the log.
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field, fields
from enum import StrEnum
from functools import lru_cache
from typing import Any, Generic, Literal, Protocol, TypeVar, cast, get_args

import cv2
import numpy as np
from numpy.typing import NDArray

from msg_adapters import (
    AdapterError,
    PointCloudError,
    SerializedCloud,
    projection_from_camera_info,
    read_matches,
)
from tri_node.triangulation import METHODS, Method, Triangulation, _accel, triangulate
from tri_node.triangulation._accel import RecordsJob
from tri_node.triangulation._core import (  # the pipeline's fast path
    start_records,
    triangulate_records,
)

__all__ = [
    "COVARIANCE_FIELDS",
    "LEFT",
    "OUTPUT_FIELDS",
    "RIGHT",
    "SYNC_MODES",
    "Assembly",
    "Frame",
    "FrameAssembler",
    "FrameError",
    "FrameOutput",
    "FrameStats",
    "MatchesLike",
    "PipelineConfig",
    "Problem",
    "Report",
    "SyncMode",
    "median_of",
    "ns_to_stamp",
    "output_dtype",
    "process_frame",
    "process_stream",
    "projection_from_values",
    "read_frame_matches",
    "stamp_to_ns",
    "undistort_pixels",
]

FloatArray = NDArray[np.float64]

#: Index of the left camera (camera 0, image 0, topic ``left/camera_info``).
LEFT: Literal[0] = 0
#: Index of the right camera (camera 1, image 1, topic ``right/camera_info``).
RIGHT: Literal[1] = 1
Camera = Literal[0, 1]
_CAMERAS: tuple[Camera, Camera] = (LEFT, RIGHT)

SyncMode = Literal["exact", "approximate", "latest"]
#: How matches are paired with camera_info messages (the ``camera_sync`` parameter).
SYNC_MODES: tuple[str, ...] = get_args(SyncMode)

_TOPICS = ("left/camera_info", "right/camera_info")
_P_PARAMS = ("left_p", "right_p")

#: Fields every output cloud starts with, FLOAT32 at offsets 0, 4, 8, 12.
OUTPUT_FIELDS: tuple[str, ...] = ("x", "y", "z", "reprojection_error")
#: Frames with more valid points take ``median_reprojection_error`` over an even sample of
#: at most this many of them.
MEDIAN_SAMPLE = 1024
#: :func:`process_stream` finishes a frame at the latest this many items after it.
STREAM_LAG = 16
#: :func:`process_stream` keeps at most this many frames in flight (started, not finished): a
#: frame's kernel is queued behind the previous ones', so the worker thread is never idle
#: when the caller comes to collect, and the caller rarely waits (or helps) for it. Eight, not
#: two: a worker that is late now and then (a shared machine) still has frames in hand
#: (measured with docs/scripts/replay_ab.py --knob stream-frames: 2 -> 4 -> 8 -> 16 frames).
STREAM_FRAMES = 8
#: Covariance fields appended when ``publish_covariance`` is set (world units squared).
COVARIANCE_FIELDS: tuple[str, ...] = ("cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz")
_COVARIANCE_INDEX = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))

#: Relative singular-value threshold below which a camera given as parameters is rank deficient.
_RANK_TOL = 1e-12
#: Length of the distortion vector D that OpenCV accepts for the pinhole models.
_PINHOLE_D_LENGTHS = (0, 4, 5, 8, 12, 14)

M = TypeVar("M")
T = TypeVar("T")


# --------------------------------------------------------------------------------------------
# Problems and reports
# --------------------------------------------------------------------------------------------


class Problem(StrEnum):
    """Why a message was dropped or some of its points flagged (one log throttle per kind)."""

    #: Exact or approximate sync found no camera_info for the matches' stamp in time.
    NO_MATCHING_STAMP = "no_matching_stamp"
    #: Latest sync: a camera_info topic has not delivered a usable message yet.
    NO_CAMERA_INFO = "no_camera_info"
    #: A camera_info had no usable projection matrix (zeros, non-finite, rank < 3).
    INVALID_CAMERA_INFO = "invalid_camera_info"
    #: A matches cloud did not follow the schema (fields u0, v0, u1, v1, height 1).
    MALFORMED_MATCHES = "malformed_matches"
    #: Some matches had NaN or infinite pixel coordinates (those points are invalid).
    NONFINITE_MATCHES = "nonfinite_matches"
    #: A frame had more matches than ``max_points``.
    TOO_MANY_POINTS = "too_many_points"
    #: The matches could not be undistorted with the camera_info calibration.
    UNDISTORT_FAILED = "undistort_failed"
    #: The triangulation core rejected the frame (e.g. both cameras share a centre).
    TRIANGULATION_FAILED = "triangulation_failed"
    #: A carried-through field of the matches has the name of an output field.
    FIELD_COLLISION = "field_collision"
    #: No point of a frame with finite matches came out valid (swapped or coincident cameras?).
    NO_VALID_POINTS = "no_valid_points"


@dataclass(frozen=True)
class Report:
    """One problem with one message.

    Attributes
    ----------
    problem : Problem
        What kind of problem it is.
    stamp_ns : int
        Stamp of the message concerned (nanoseconds).
    message : str
        What happened and how to fix it, for a log.
    """

    problem: Problem
    stamp_ns: int
    message: str


class FrameError(ValueError):
    """A frame (or a message on its way to become one) cannot be processed.

    Parameters
    ----------
    problem : Problem
        What kind of problem it is.
    stamp_ns : int
        Stamp of the frame (nanoseconds).
    message : str
        What happened and how to fix it.
    """

    def __init__(self, problem: Problem, stamp_ns: int, message: str) -> None:
        super().__init__(message)
        self.report = Report(problem, stamp_ns, message)

    @property
    def problem(self) -> Problem:
        """The kind of problem."""
        return self.report.problem


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


def projection_from_values(values: Sequence[float], name: str = "P") -> FloatArray | None:
    """Build a camera matrix from 12 row-major numbers, or None from an empty sequence.

    Parameters
    ----------
    values : sequence of float, length 0 or 12
        Row-major ``P`` (pixels per world unit); empty means "no camera given".
    name : str
        Parameter name used in error messages.

    Returns
    -------
    ndarray, shape (3, 4), or None
        The camera matrix, None for an empty sequence.

    Raises
    ------
    ValueError
        If the length is not 0 or 12, an entry is not finite, or the rank is below 3.
    """
    if len(values) == 0:
        return None
    if len(values) != 12:
        raise ValueError(
            f"{name} must be empty or hold 12 numbers (row-major 3x4 P), got {len(values)}"
        )
    P = np.asarray(values, dtype=np.float64).reshape(3, 4)
    if not np.all(np.isfinite(P)):
        raise ValueError(f"{name} must hold finite numbers, got {P.ravel().tolist()}")
    singular = np.linalg.svd(P, compute_uv=False)
    if not singular[0] > 0 or singular[2] <= _RANK_TOL * singular[0]:
        raise ValueError(
            f"{name} must be a rank-3 camera matrix, got singular values "
            f"{np.array2string(singular, precision=3)}"
        )
    return P


@dataclass(frozen=True, kw_only=True)
class PipelineConfig:
    """Every option of the pipeline; the node's parameters map one to one onto these fields.

    Attributes
    ----------
    method : Method
        Triangulation method, one of ``tri_node.triangulation.METHODS``.
    camera_sync : {"exact", "approximate", "latest"}
        How matches find their camera_info: same stamp, nearest stamp within ``sync_slop``, or
        the most recent camera_info whatever its stamp (a static rig).
    sync_slop : float
        Largest stamp difference accepted by ``approximate`` sync (seconds).
    queue_size : int
        Camera_info messages kept per camera, and matches kept waiting for theirs.
    frame_id : str
        Frame of the output cloud; empty means the left camera_info's frame (or, when the left
        camera is a parameter, the matches' frame).
    max_reprojection_error : float
        Points whose RMS reprojection error exceeds this are invalid (pixels); 0 disables.
    min_parallax_deg : float
        Points whose rays meet at a smaller angle are invalid (degrees); 0 disables.
    keep_invalid : bool
        Publish invalid points as NaN (one point per match) instead of dropping them.
    left_p, right_p : tuple of float, length 0 or 12
        Row-major camera matrix used instead of that camera's camera_info; empty = camera_info.
    undistort : bool
        Matches are raw (distorted) pixels: undistort and rectify them with each camera_info's
        K, D, R, P before triangulating.
    publish_covariance : bool
        Add the first-order covariance fields ``cov_xx ... cov_zz`` (world units squared).
    pixel_sigma : float
        Standard deviation of the pixel noise per axis for the covariance (pixels), > 0.
    max_points : int
        Frames with more matches are dropped; 0 means unlimited.
    """

    method: Method = "polynomial"
    camera_sync: SyncMode = "exact"
    sync_slop: float = 0.01
    queue_size: int = 10
    frame_id: str = ""
    max_reprojection_error: float = 0.0
    min_parallax_deg: float = 0.0
    keep_invalid: bool = True
    left_p: tuple[float, ...] = ()
    right_p: tuple[float, ...] = ()
    undistort: bool = False
    publish_covariance: bool = False
    pixel_sigma: float = 1.0
    max_points: int = 0
    _fixed: tuple[FloatArray | None, FloatArray | None] = field(
        init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        """Check every option; raise ValueError naming the expected and the actual value."""
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}; got {self.method!r}")
        if self.camera_sync not in SYNC_MODES:
            raise ValueError(
                f"camera_sync must be one of {', '.join(SYNC_MODES)}; got {self.camera_sync!r}"
            )
        _check_number("sync_slop", self.sync_slop, low=0.0)
        _check_int("queue_size", self.queue_size, low=1)
        if not isinstance(self.frame_id, str):
            raise ValueError(f"frame_id must be a string, got {self.frame_id!r}")
        _check_number("max_reprojection_error", self.max_reprojection_error, low=0.0)
        _check_number("min_parallax_deg", self.min_parallax_deg, low=0.0, high=180.0)
        _check_number("pixel_sigma", self.pixel_sigma, low=0.0, low_inclusive=False)
        _check_int("max_points", self.max_points, low=0)
        for name in ("keep_invalid", "undistort", "publish_covariance"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        fixed = (
            projection_from_values(_as_number_tuple("left_p", self.left_p), "left_p"),
            projection_from_values(_as_number_tuple("right_p", self.right_p), "right_p"),
        )
        if self.undistort and any(P is not None for P in fixed):
            raise ValueError(
                "undistort needs the calibration (K, D, R, P) of both cameras from camera_info; "
                "clear left_p and right_p, or set undistort:=false for rectified matches"
            )
        for P in fixed:
            if P is not None:
                P.setflags(write=False)
        object.__setattr__(self, "_fixed", fixed)
        # Store the cameras as tuples of floats whatever sequence was given (keeps it hashable).
        object.__setattr__(self, "left_p", _as_number_tuple("left_p", self.left_p))
        object.__setattr__(self, "right_p", _as_number_tuple("right_p", self.right_p))

    @property
    def fixed_projections(self) -> tuple[FloatArray | None, FloatArray | None]:
        """Cameras given as ``left_p`` / ``right_p``, shape (3, 4) each, or None (read-only)."""
        return self._fixed

    @property
    def slop_ns(self) -> int:
        """``sync_slop`` in nanoseconds."""
        return round(self.sync_slop * 1e9)

    @classmethod
    def from_mapping(cls, values: dict[str, Any]) -> PipelineConfig:
        """Build a config from parameter-style values (unknown keys are an error).

        Lists become tuples and integers become floats where the option is a float, so the
        values read from a params file or a parameter service can be passed as they come.

        Parameters
        ----------
        values : dict
            Option name to value; missing options keep their defaults.

        Returns
        -------
        PipelineConfig
            The validated configuration.

        Raises
        ------
        ValueError
            For an unknown option or an invalid value.
        """
        names = {f.name: f for f in fields(cls) if f.init}
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise ValueError(f"unknown options {unknown}; expected some of {sorted(names)}")
        kwargs: dict[str, Any] = {}
        defaults = cls()
        for name, value in values.items():
            default = getattr(defaults, name)
            if isinstance(default, tuple):
                kwargs[name] = _as_number_tuple(name, value)
            elif isinstance(default, float) and _is_int(value):
                kwargs[name] = float(value)
            else:
                kwargs[name] = value
        return cls(**kwargs)


def _is_int(value: object) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _as_number_tuple(name: str, value: object) -> tuple[float, ...]:
    """Normalise a list-like parameter value (None counts as empty) to a tuple of floats."""
    if value is None:
        return ()
    items: list[object] | None = None
    if not isinstance(value, (str, bytes)):
        try:
            items = list(cast(Any, value))
        except TypeError:
            items = None
    if items is None:
        raise ValueError(
            f"{name} must be empty or a list of 12 numbers (row-major 3x4 P), got {value!r}"
        )
    if not all(_is_int(v) or isinstance(v, (float, np.floating)) for v in items):
        raise ValueError(f"{name} must hold numbers only, got {items!r}")
    return tuple(float(cast(float, v)) for v in items)


def _check_number(
    name: str,
    value: object,
    *,
    low: float,
    high: float = math.inf,
    low_inclusive: bool = True,
) -> None:
    ok_type = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_)
    )
    number = float(cast(float, value)) if ok_type else math.nan
    above = number >= low if low_inclusive else number > low
    if not (ok_type and math.isfinite(number) and above and number <= high):
        bound = f"{'>=' if low_inclusive else '>'} {low:g}"
        if math.isfinite(high):
            bound += f" and <= {high:g}"
        raise ValueError(f"{name} must be a finite number {bound}, got {value!r}")


def _check_int(name: str, value: object, *, low: int) -> None:
    if not _is_int(value) or cast(int, value) < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


def stamp_to_ns(stamp: Any) -> int:
    """Convert a ``builtin_interfaces/Time`` (``sec``, ``nanosec``) to integer nanoseconds.

    Parameters
    ----------
    stamp : builtin_interfaces/Time
        rclpy message or rosbags dataclass.

    Returns
    -------
    int
        ``sec * 10**9 + nanosec``.
    """
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> tuple[int, int]:
    """Split integer nanoseconds into ``(sec, nanosec)`` with ``0 <= nanosec < 10**9``.

    Parameters
    ----------
    stamp_ns : int
        Time in nanoseconds.

    Returns
    -------
    tuple of int
        ``(sec, nanosec)`` for a ``builtin_interfaces/Time``; the inverse of
        :func:`stamp_to_ns`.
    """
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return sec, nanosec


# --------------------------------------------------------------------------------------------
# Frame assembly
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Frame(Generic[M]):
    """Matches with the two cameras they were measured in: the input of :func:`process_frame`.

    Attributes
    ----------
    stamp_ns : int
        Stamp of the matches (nanoseconds); the output cloud carries it.
    P0, P1 : ndarray, shape (3, 4)
        Cameras of image 0 (left) and image 1 (right), pixels per world unit.
    frame_id : str
        Frame of the output cloud.
    matches : M
        The matches payload, usually ``msg_adapters.Matches`` (see :class:`MatchesLike`).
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
    reports : tuple of Report
        Messages dropped (or ignored), with the reason and the fix.
    waiting : int
        Matches still waiting for their camera_info after this message.
    """

    frames: tuple[Frame[M], ...] = ()
    reports: tuple[Report, ...] = ()
    waiting: int = 0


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
    camera_info messages. A waiting matches message is dropped, with a :class:`Report`, when the
    queue overflows, when both camera queues have moved past its stamp (its camera_info can no
    longer arrive in time), or when the camera_info it pairs with was rejected. Messages may
    arrive in any order; no work is done per point.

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
            Frames that the new configuration completes, and reports for messages dropped
            because the queues shrank.
        """
        self._config = config
        self._fixed = _fixed_entries(config)
        for store in self._cameras:
            while len(store) > config.queue_size:
                store.popitem(last=False)
        reports: list[Report] = []
        while len(self._pending) > config.queue_size:
            reports.append(self._unmatched_report(self._pending.popleft(), overflow=True))
        return self._resolve(reports)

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
            Frames completed by this message; a report if the message was rejected.
        """
        if camera not in (LEFT, RIGHT):
            raise ValueError(f"camera must be LEFT (0) or RIGHT (1), got {camera!r}")
        stamp_ns = int(stamp_ns)
        if self._config.fixed_projections[camera] is not None:
            return Assembly(waiting=len(self._pending))  # that camera comes from a parameter
        store = self._cameras[camera]
        reports: list[Report] = []
        try:
            P: FloatArray | None = self._same_projection(camera, info)
            if P is None:
                P = projection_from_camera_info(info)
                P.flags.writeable = False  # frames may share it (see _same_projection)
            entry = _CameraEntry(stamp_ns, P, info)
            self._latest[camera] = entry
        except AdapterError as err:
            entry = _CameraEntry(stamp_ns, None, info, rejected=str(err))
            note = (
                "the last good one stays in use"
                if self._config.camera_sync == "latest" and self._latest[camera] is not None
                else "matches with this stamp are dropped"
            )
            reports.append(
                Report(
                    Problem.INVALID_CAMERA_INFO,
                    stamp_ns,
                    f"ignored {_TOPICS[camera]} with stamp {stamp_ns} ns: {err}; {note}. "
                    f"Publish a calibrated camera_info (P of rank 3), or give the camera as "
                    f"the {_P_PARAMS[camera]} parameter",
                )
            )
        store.pop(stamp_ns, None)
        store[stamp_ns] = entry
        while len(store) > self._config.queue_size:
            store.popitem(last=False)
        if not self._pending and not reports:  # the usual camera_info: ahead of its matches
            return _NOTHING
        return self._resolve(reports)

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
            Frames completed (this one, if its cameras are known) and reports for matches
            dropped to keep the queue bounded.
        """
        pending = _Pending(int(stamp_ns), matches, frame_id)
        if not self._pending:  # the usual case: only this message can settle
            outcome = self._settle(pending)
            if isinstance(outcome, Frame):
                return Assembly(frames=(outcome,))
            if outcome is not None:
                return Assembly(reports=(outcome,))
            self._pending.append(pending)
            return Assembly(waiting=1)
        reports: list[Report] = []
        if len(self._pending) >= self._config.queue_size:
            reports.append(self._unmatched_report(self._pending.popleft(), overflow=True))
        self._pending.append(pending)
        return self._resolve(reports)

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

    def _resolve(self, reports: list[Report]) -> Assembly[M]:
        frames: list[Frame[M]] = []
        still: deque[_Pending[M]] = deque()
        for pending in self._pending:
            outcome = self._settle(pending)
            if outcome is None:
                still.append(pending)
            elif isinstance(outcome, Frame):
                frames.append(outcome)
            else:
                reports.append(outcome)
        self._pending = still
        return Assembly(frames=tuple(frames), reports=tuple(reports), waiting=len(still))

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


# --------------------------------------------------------------------------------------------
# Per-frame processing
# --------------------------------------------------------------------------------------------


class MatchesLike(Protocol):
    """Matched pixels of one frame, as ``msg_adapters.read_matches`` returns them."""

    @property
    def x0(self) -> NDArray[np.floating]:
        """ndarray, shape (N, 2): pixels (u, v) in image 0 (left)."""

    @property
    def x1(self) -> NDArray[np.floating]:
        """ndarray, shape (N, 2): pixels (u, v) in image 1 (right)."""

    @property
    def extra(self) -> NDArray[np.void] | None:
        """Structured ndarray, shape (N,): the other fields, carried to the output."""

    # Optional: ``pixels``, an (N, 4) float32/float64 view of u0, v0, u1, v1 with the values
    # of x0 and x1 (``msg_adapters.Matches.pixels``), which the fast path reads instead.


def read_frame_matches(stamp_ns: int, cloud: Any) -> MatchesLike:
    """Read a matches cloud, turning adapter errors into a :class:`FrameError`.

    Parameters
    ----------
    stamp_ns : int
        Stamp of the cloud (nanoseconds), for the report.
    cloud : PointCloud2
        Matches cloud: FLOAT32/FLOAT64 fields ``u0, v0, u1, v1`` (pixels), height 1.

    Returns
    -------
    MatchesLike
        ``x0``, ``x1`` of shape (N, 2) and the other fields as ``extra``.

    Raises
    ------
    FrameError
        With :attr:`Problem.MALFORMED_MATCHES` if the cloud does not follow the schema.
    """
    try:
        return cast(MatchesLike, read_matches(cloud))
    except AdapterError as err:
        raise FrameError(
            Problem.MALFORMED_MATCHES,
            stamp_ns,
            f"dropped matches with stamp {stamp_ns} ns: {err}. The matches topic carries a "
            f"PointCloud2 of height 1 with FLOAT32/FLOAT64 fields u0, v0, u1, v1 (pixels)",
        ) from err


def undistort_pixels(x: NDArray[np.floating], info: Any, *, stamp_ns: int = 0) -> FloatArray:
    """Map raw pixels to rectified pixels with a camera_info's calibration.

    Uses ``cv2.undistortPoints(x, K, D, R=R, P=P)`` for the ``plumb_bob`` and
    ``rational_polynomial`` models (and an empty D) and ``cv2.fisheye.undistortPoints`` for
    ``equidistant``. An all-zero R (left unset by some drivers) counts as the identity.

    Parameters
    ----------
    x : ndarray, shape (N, 2)
        Raw (distorted) pixels in the camera's image; NaN rows stay NaN.
    info : CameraInfo
        ``sensor_msgs/CameraInfo`` with ``k``, ``d``, ``r``, ``p`` and ``distortion_model``.
    stamp_ns : int, optional
        Stamp of the frame, for the error report.

    Returns
    -------
    ndarray, shape (N, 2)
        Pixels in the rectified image whose camera matrix is ``info.p``.

    Raises
    ------
    FrameError
        With :attr:`Problem.UNDISTORT_FAILED` for a missing or unusable calibration.
    """
    points = np.asarray(x, dtype=np.float64)

    def fail(why: str) -> FrameError:
        return FrameError(
            Problem.UNDISTORT_FAILED,
            stamp_ns,
            f"dropped frame with stamp {stamp_ns} ns: cannot undistort the matches: {why}. Fix "
            f"the camera_info calibration, or set undistort:=false if the matches are rectified",
        )

    if info is None:
        raise fail("no camera_info (camera given as a parameter)")
    try:
        K = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
        D = np.asarray(info.d, dtype=np.float64).ravel()
        R = np.asarray(info.r, dtype=np.float64).reshape(3, 3)
        P = np.asarray(info.p, dtype=np.float64).reshape(3, 4)
    except (TypeError, ValueError) as err:
        raise fail(f"K, D, R or P malformed ({err})") from err
    model = str(info.distortion_model)
    if not all(np.all(np.isfinite(a)) for a in (K, D, R, P)):
        raise fail("K, D, R or P has non-finite entries")
    if K[0, 0] == 0 or K[1, 1] == 0 or K[2, 2] == 0:
        raise fail(f"K is not a calibration matrix, got {K.ravel().tolist()}")
    if not np.any(R):
        R = np.eye(3)
    if points.shape[0] == 0:
        return points.reshape(0, 2)
    src = points.reshape(-1, 1, 2)
    try:
        if model == "equidistant":
            if D.size != 4:
                raise fail(f"the equidistant model needs 4 coefficients in D, got {D.size}")
            out = cv2.fisheye.undistortPoints(src, K, D, R=R, P=P)
        elif model in ("plumb_bob", "rational_polynomial", "") or D.size == 0:
            if D.size not in _PINHOLE_D_LENGTHS:
                raise fail(
                    f"D must hold one of {_PINHOLE_D_LENGTHS} coefficients for {model!r}, "
                    f"got {D.size}"
                )
            out = cv2.undistortPoints(src, K, D if D.size else None, R=R, P=P)
        else:
            raise fail(
                f"unsupported distortion_model {model!r} (expected plumb_bob, "
                f"rational_polynomial or equidistant)"
            )
    except cv2.error as err:
        raise fail(f"OpenCV rejected the calibration ({err})") from err
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


@dataclass(frozen=True)
class FrameStats:
    """Counts and quality of one processed frame.

    Attributes
    ----------
    n_matches : int
        Matches in the frame.
    n_valid : int
        Points that passed every check.
    n_published : int
        Points in the output (``n_matches`` with ``keep_invalid``, else ``n_valid``).
    n_nonfinite : int
        Matches with a NaN or infinite pixel coordinate.
    n_behind : int
        Points triangulated behind a camera (or at infinity / degenerate).
    n_high_error : int
        Points rejected by ``max_reprojection_error``.
    n_low_parallax : int
        Points rejected by ``min_parallax_deg``.
    median_reprojection_error : float
        Median RMS reprojection error of the valid points (pixels), over an even sample of
        ``MEDIAN_SAMPLE`` (1,024) of them in larger frames; NaN if there are none.
    """

    n_matches: int
    n_valid: int
    n_published: int
    n_nonfinite: int
    n_behind: int
    n_high_error: int
    n_low_parallax: int
    median_reprojection_error: float


@dataclass(frozen=True, eq=False)
class FrameOutput:
    """The result of :func:`process_frame`, ready to be packed into a PointCloud2.

    Attributes
    ----------
    stamp_ns : int
        Stamp for the output header (that of the matches, nanoseconds).
    frame_id : str
        Frame for the output header.
    points : structured ndarray, shape (M,)
        Fields of :func:`output_dtype`: x, y, z (world units, the cameras' frame),
        reprojection_error (pixels), optional covariance, then the carried-through fields.
    valid : ndarray of bool, shape (M,)
        Which published points are valid (all True unless ``keep_invalid``). Read-only when
        every point is valid (one array shared by such frames of a size).
    is_dense : bool
        True exactly when no floating-point field of ``points`` holds a NaN.
    stats : FrameStats
        Counts and quality.
    reports : tuple of Report
        Problems worth a warning that did not stop the frame (non-finite matches, dropped
        carried-through fields).
    serialized : msg_adapters.SerializedCloud or None
        With ``serialized=True`` (:func:`process_frame`, :func:`process_stream`): the output
        as a serialised ``sensor_msgs/PointCloud2`` (header from ``stamp_ns`` and
        ``frame_id``, ``is_dense``), whose records ``points`` views when the fast path wrote
        them in place (then nothing was copied to pack the message); else None.
    valid_errors : ndarray of float32, shape (n_valid,), or None
        With ``packed_errors=True`` (:func:`process_stream`), for a frame the fast path did
        with every point valid and published: ``points["reprojection_error"]`` packed (the
        kernel wrote both), for a caller that keeps the errors; else None.
    """

    stamp_ns: int
    frame_id: str
    points: NDArray[np.void]
    valid: NDArray[np.bool_]
    is_dense: bool
    stats: FrameStats
    reports: tuple[Report, ...]
    serialized: SerializedCloud | None = None
    valid_errors: NDArray[np.float32] | None = None


#: Output fields that hold finite values wherever a point is valid (never scanned for NaN).
_FINITE_FIELDS = frozenset(("x", "y", "z"))
#: The fields scanned for NaN when nothing floating-point is carried.
_ERROR_ONLY = ("reprojection_error",)


def output_dtype(
    extra: np.dtype[Any] | None = None, *, covariance: bool = False
) -> tuple[np.dtype[np.void], tuple[str, ...]]:
    """Layout of an output point: packed, native byte order.

    Parameters
    ----------
    extra : numpy.dtype, optional
        Structured dtype of the carried-through fields of the matches.
    covariance : bool, optional
        Include the six FLOAT32 covariance fields ``cov_xx, cov_xy, cov_xz, cov_yy, cov_yz,
        cov_zz``.

    Returns
    -------
    dtype : numpy.dtype
        ``x, y, z, reprojection_error`` (float32, offsets 0, 4, 8, 12), the covariance fields,
        then the carried fields in their order (converted to native byte order).
    dropped : tuple of str
        Carried fields left out because their name is an output field's.
    """
    dtype, dropped, _ = _output_layout(extra, covariance)
    return dtype, dropped


@lru_cache(maxsize=64)
def _output_layout(
    extra: np.dtype[Any] | None, covariance: bool
) -> tuple[np.dtype[np.void], tuple[str, ...], tuple[str, ...]]:
    """:func:`output_dtype`, cached per layout, and the carried floating-point fields.

    The third item names the floating-point fields that :func:`process_frame` scans for NaN to
    set ``is_dense``: all but x, y and z, which are finite for a valid point.
    """
    names = list(OUTPUT_FIELDS) + (list(COVARIANCE_FIELDS) if covariance else [])
    formats: list[Any] = [np.float32] * len(names)
    dropped: list[str] = []
    if extra is not None and extra.names:
        for name in extra.names:
            if name in names:
                dropped.append(name)
                continue
            sub = extra.fields[name][0] if extra.fields else None
            if sub is None:
                continue
            base = sub.base.newbyteorder("=") if sub.base.byteorder not in "=|" else sub.base
            names.append(name)
            formats.append((base, sub.shape) if sub.shape else base)
    dtype = np.dtype({"names": names, "formats": formats})
    scanned = tuple(
        name
        for name in dtype.names or ()
        if name not in _FINITE_FIELDS and np.issubdtype(dtype[name].base, np.floating)
    )
    return dtype, tuple(dropped), scanned


def process_frame(
    frame: Frame[Any], config: PipelineConfig, *, serialized: bool = False
) -> FrameOutput:
    """Triangulate one frame and lay the result out as output points.

    Steps: reject a frame with more than ``max_points`` matches; undistort the pixels if
    ``undistort``; ``triangulate(P0, P1, x0, x1, method=..., sigma_px=...)``; flag points that
    are invalid in the core (non-finite input, at infinity), behind a camera, above
    ``max_reprojection_error`` or below ``min_parallax_deg``; keep them as NaN or drop them.
    Everything is vectorised over the points. The usual frame (Polynomial method, every point
    valid, no covariance or parallax filter) is triangulated by one kernel call straight into
    the output records (:func:`_fast_frame`), with the same output bit for bit.

    Parameters
    ----------
    frame : Frame
        Cameras and matches; ``frame.matches`` must be :class:`MatchesLike` with ``x0``, ``x1``
        of shape (N, 2) (pixels in image 0 and 1).
    config : PipelineConfig
        Method and filters.
    serialized : bool, optional
        Also give the output as a serialised PointCloud2 (``FrameOutput.serialized``), for a
        publisher or bag writer that takes bytes: the fast path then writes the points
        straight into the message (no packing or serialisation afterwards).

    Returns
    -------
    FrameOutput
        Structured points, validity, stats and non-fatal reports.

    Raises
    ------
    FrameError
        For too many matches, a failed undistortion, or cameras the core rejects; with
        ``serialized``, for an output the message cannot carry (a ``frame_id`` with a NUL).
    """
    started = _start_frame(frame, config, background=False, serialized=serialized)
    return _finish_frame(started, config)


def process_stream(
    items: Iterable[tuple[T, Any]],
    config: PipelineConfig,
    *,
    serialized: bool = False,
    packed_errors: bool = False,
) -> Iterator[tuple[T, Any]]:
    """Process the frames of a stream in order, each one's kernel overlapping the caller's work.

    The offline replay's loop: the items are ``(tag, item)`` pairs (a tag such as the log time
    travels with its item). Each :class:`Frame` comes out as what :func:`process_frame` gives
    for it, its :class:`FrameOutput`, or the :class:`FrameError` it would raise (yielded, not
    raised); every other item comes out unchanged; the order is the input's. The output of a
    frame is produced once ``STREAM_FRAMES`` more frames have been read (or ``STREAM_LAG``
    items after it), so that the frame's kernel (the fast path's, on a worker thread) runs while
    ``items`` is read on and while the caller handles the items before it; at most
    ``STREAM_FRAMES`` frames and ``STREAM_LAG`` items are held. The outputs are those of
    :func:`process_frame`, bit for bit.

    Parameters
    ----------
    items : iterable of (tag, item)
        Frames and anything else, e.g. reports to log in order.
    config : PipelineConfig
        Method and filters.
    serialized : bool, optional
        As for :func:`process_frame`.
    packed_errors : bool, optional
        Have the fast path's kernel also write each frame's errors packed
        (``FrameOutput.valid_errors``), off the caller's thread.

    Yields
    ------
    (tag, FrameOutput or FrameError or item)
        One pair per input pair, in order.
    """
    # The frames in flight, each followed by the items that came after it (the front is
    # always a frame), and whether each entry is a frame.
    waiting: deque[tuple[T, Any, bool]] = deque()
    frames = 0
    for tag, item in items:
        if isinstance(item, Frame):
            started: _Started | FrameError
            try:
                started = _start_frame(
                    item,
                    config,
                    background=True,
                    serialized=serialized,
                    packed_errors=packed_errors,
                )
            except FrameError as err:
                started = err
            waiting.append((tag, started, True))
            frames += 1
            while frames > STREAM_FRAMES:  # the oldest frame and the items after it
                first_tag, first, _ = waiting.popleft()
                frames -= 1
                yield _collect((first_tag, first), config)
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
                    yield _collect((held_tag, held), config) if is_frame else (held_tag, held)
    while waiting:
        held_tag, held, is_frame = waiting.popleft()
        yield _collect((held_tag, held), config) if is_frame else (held_tag, held)


def _collect(entry: tuple[T, Any], config: PipelineConfig) -> tuple[T, Any]:
    tag, item = entry
    if not isinstance(item, _Started):
        return entry
    try:
        return tag, _finish_frame(item, config)
    except FrameError as err:
        return tag, err


@dataclass(eq=False, slots=True)  # not frozen: a frozen dataclass's __init__ costs ~2 µs more
class _Started:
    """A frame between :func:`_start_frame` and :func:`_finish_frame`."""

    frame: Frame[Any]
    #: Pixels as the kernel reads them: float64, or float32 views of the message.
    x0: NDArray[np.floating[Any]]
    x1: NDArray[np.floating[Any]]
    extra: NDArray[np.void] | None
    extra_dtype: np.dtype[np.void] | None
    dtype: np.dtype[np.void]
    dropped: tuple[str, ...]
    scanned: tuple[str, ...]
    #: The fast path's output records, float64 errors and answer (a job until it is waited).
    fast: tuple[NDArray[np.void], FloatArray, bool | RecordsJob] | None
    #: Whether the output is wanted serialised, and the message the fast path writes into.
    serialized: bool
    wire: SerializedCloud | None
    #: Whether the fast path's kernel copies the carried fields into the records too, and
    #: where it writes the errors' sample median (every row done), if it does.
    carried: bool = False
    median: FloatArray | None = None
    #: The errors as float32, packed, if the kernel writes them too.
    error32: NDArray[np.float32] | None = None


def _start_frame(
    frame: Frame[Any],
    config: PipelineConfig,
    *,
    background: bool,
    serialized: bool = False,
    packed_errors: bool = False,
) -> _Started:
    """Run the first half of :func:`process_frame`: checks, layout, the fast path's kernel.

    With ``background`` the kernel runs on a worker thread and :func:`_finish_frame` waits for
    it; else it runs here. With ``serialized`` the fast path's records are allocated inside the
    output message; with ``packed_errors`` the kernel writes the errors packed as well. Raises
    the FrameErrors of the checks (too many matches, undistortion, a frame_id the message
    cannot carry).
    """
    stamp = frame.stamp_ns
    matches = cast(MatchesLike, frame.matches)
    pixels = None if config.undistort else getattr(matches, "pixels", None)
    x0: NDArray[np.floating[Any]]
    x1: NDArray[np.floating[Any]]
    if pixels is not None:  # the message's own u0, v0, u1, v1 (Matches.pixels): no cast here
        x0, x1 = pixels[:, :2], pixels[:, 2:]
    else:
        x0 = np.asarray(matches.x0, dtype=np.float64)
        x1 = np.asarray(matches.x1, dtype=np.float64)
    n = int(x0.shape[0]) if x0.ndim == 2 else 0
    if config.max_points and n > config.max_points:
        raise FrameError(
            Problem.TOO_MANY_POINTS,
            stamp,
            f"dropped frame with stamp {stamp} ns: {n} matches > max_points={config.max_points};"
            f" raise max_points (0 = unlimited) or send fewer matches",
        )
    if config.undistort:
        x0 = undistort_pixels(x0, frame.camera_infos[LEFT], stamp_ns=stamp)
        x1 = undistort_pixels(x1, frame.camera_infos[RIGHT], stamp_ns=stamp)
    extra = matches.extra
    extra_dtype = extra.dtype if extra is not None and extra.dtype.names else None
    dtype, dropped, scanned = _output_layout(extra_dtype, config.publish_covariance)
    # The fast path writes its records into the message (unless the kernel is off), with the
    # carried fields and the median; the general path needs neither.
    fast_kernel = _accel.enabled() and _fast_applies(x0, config)
    wire = _wire_for(frame, dtype, n) if serialized and fast_kernel else None
    carry = _carry(extra, extra_dtype, dtype, dropped) if fast_kernel else None
    median = np.empty(1) if fast_kernel else None
    error32 = np.empty(n, dtype=np.float32) if fast_kernel and packed_errors else None
    fast = (
        _fast_frame(
            frame,
            x0,
            x1,
            dtype,
            background=background,
            wire=wire,
            carry=carry,
            median=median,
            error32=error32,
        )
        if fast_kernel
        else None
    )
    return _Started(
        frame,
        x0,
        x1,
        extra,
        extra_dtype,
        dtype,
        dropped,
        scanned,
        fast,
        serialized,
        wire,
        carry is not None,
        median,
        error32,
    )


def _carry(
    extra: NDArray[np.void] | None,
    extra_dtype: np.dtype[np.void] | None,
    dtype: np.dtype[np.void],
    dropped: tuple[str, ...],
) -> _accel.Carry | None:
    """Return the carried fields as byte copies for the kernel, or None (numpy copies them)."""
    if extra is None or extra_dtype is None or extra.ndim != 1 or extra.shape[0] == 0:
        return None
    if extra.strides[0] != extra.itemsize:  # not a run of whole records
        return None
    plan = _carry_plan(extra_dtype, dtype, dropped)
    if plan is None:
        return None
    # Its bytes, (N, S) uint8: np.ndarray on the buffer, not extra.view(np.uint8), which runs
    # numpy's Python-level check of a view of a structured array (~1 µs a frame).
    return np.ndarray((extra.shape[0], extra.itemsize), np.uint8, buffer=extra), plan


@lru_cache(maxsize=64)
def _carry_plan(
    extra_dtype: np.dtype[np.void], dtype: np.dtype[np.void], dropped: tuple[str, ...]
) -> NDArray[np.int64] | None:
    names = [name for name in extra_dtype.names or () if name not in dropped]
    plan = _accel.carry_plan(extra_dtype, dtype, names)
    if plan is not None:
        plan.flags.writeable = False
    return plan


def _finish_frame(started: _Started, config: PipelineConfig) -> FrameOutput:
    """Run the second half of :func:`process_frame` (the general path if the fast one failed)."""
    fast_frame = started.fast
    if (
        fast_frame is not None
        and config.max_reprojection_error <= 0
        and started.median is not None
        and started.scanned == _ERROR_ONLY  # the fast path's errors are finite
        and not started.dropped
        and (started.carried or started.extra_dtype is None)
    ):
        # The usual frame: no filter, nothing carried by numpy, no field to scan for NaN.
        # Only the kernel's answer decides; _finish_any would give the same output. (A job
        # answers a second wait() at once, with the same answer.)
        records, _, answer = fast_frame
        if answer if isinstance(answer, bool) else answer.wait():
            return _finish_usual(started, records)
    return _finish_any(started, config)


def _finish_usual(started: _Started, out: NDArray[np.void]) -> FrameOutput:
    """:func:`_finish_frame` of a fast frame whose every point is valid and published."""
    frame = started.frame
    n = out.shape[0]
    assert started.median is not None
    median = float(started.median[0])
    wire = None
    if started.serialized:
        wire = started.wire
        if wire is not None and out is wire.points:
            wire.is_dense = True
        else:
            wire = _wire_for(frame, started.dtype, out, is_dense=True)
    return FrameOutput(
        frame.stamp_ns,
        frame.frame_id,
        out,
        _all_valid(n),
        True,
        FrameStats(n, n, n, 0, 0, 0, 0, median),
        (),
        wire,
        started.error32,
    )


def _finish_any(started: _Started, config: PipelineConfig) -> FrameOutput:
    """:func:`_finish_frame` in general."""
    frame, x0, x1 = started.frame, started.x0, started.x1
    extra, extra_dtype, dtype = started.extra, started.extra_dtype, started.dtype
    dropped, scanned = started.dropped, started.scanned
    stamp = frame.stamp_ns
    n = int(x0.shape[0]) if x0.ndim == 2 else 0
    fast = None
    if started.fast is not None:
        records, errors, answer = started.fast
        if answer if isinstance(answer, bool) else answer.wait():
            fast = records, errors
    if fast is not None:  # every point valid before the filters (the usual frame)
        out, error = fast
        valid = _all_valid(n)
        n_finite, n_behind = n, 0
        n_high_error = 0
        if config.max_reprojection_error > 0:
            valid = error <= config.max_reprojection_error
            n_high_error = n - int(np.count_nonzero(valid))
        all_valid = n_high_error == 0
        rows: slice | NDArray[np.bool_] = slice(None) if config.keep_invalid or all_valid else valid
        invalid_out = None if all_valid or not config.keep_invalid else ~valid
        if invalid_out is not None:
            for name in ("x", "y", "z"):
                out[name][invalid_out] = np.nan
        elif not isinstance(rows, slice):
            out = out[rows]
        n_low_parallax = 0
    else:
        if x0.dtype != np.float64:  # views of the message (pixels): its float64 cast
            matches = cast(MatchesLike, frame.matches)
            x0 = np.asarray(matches.x0, dtype=np.float64)
            x1 = np.asarray(matches.x1, dtype=np.float64)
        result = _triangulate_frame(frame, cast(FloatArray, x0), cast(FloatArray, x1), config)
        points = result.points
        error = result.reprojection_error
        # in_front implies valid, and valid implies finite input.
        valid = result.in_front
        all_valid = bool(valid.all())
        if all_valid:  # the usual case: nothing to count
            n_finite, n_behind = n, 0
        else:
            # Column by column: numpy's all(axis=1) over two columns is ten times slower.
            finite_input = _finite_rows(x0) & _finite_rows(x1)
            valid = valid & finite_input
            n_finite = int(np.count_nonzero(finite_input))
            n_behind = int(np.count_nonzero(finite_input & ~valid))
        n_high_error = n_low_parallax = 0
        if config.max_reprojection_error > 0:
            high_error = valid & ~(error <= config.max_reprojection_error)
            valid = valid & ~high_error
            n_high_error = int(np.count_nonzero(high_error))
        if config.min_parallax_deg > 0:
            low_parallax = valid & ~(result.parallax_deg >= config.min_parallax_deg)
            valid = valid & ~low_parallax
            n_low_parallax = int(np.count_nonzero(low_parallax))
        if n_high_error or n_low_parallax:  # the filters above cleared some
            all_valid = False
        # Rows of the core's arrays that are published: all of them, or only the valid ones.
        rows = slice(None) if config.keep_invalid or all_valid else valid
        m = n if isinstance(rows, slice) else int(np.count_nonzero(valid))
        # Every byte of ``out`` is written below (the layout is packed), so no zero-fill.
        out = np.empty(m, dtype=dtype)
        invalid_out = None if all_valid or not config.keep_invalid else ~valid
        for k, name in enumerate(("x", "y", "z")):
            column = out[name]
            column[...] = points[rows, k]
            if invalid_out is not None:
                column[invalid_out] = np.nan
        out["reprojection_error"] = error[rows]
        if config.publish_covariance:
            cov = result.covariance
            for name, (i, j) in zip(COVARIANCE_FIELDS, _COVARIANCE_INDEX, strict=True):
                column = out[name]
                if cov is None:  # not expected: the core returns it when sigma_px is given
                    column[...] = np.nan
                    continue
                column[...] = cov[rows, i, j]
                if invalid_out is not None:
                    column[invalid_out] = np.nan
    carried = fast is not None and started.carried  # the kernel copied them into every record
    if extra is not None and extra_dtype is not None and not carried:
        for name in extra_dtype.names or ():
            if name not in dropped:
                out[name] = extra[name][rows]

    reports: list[Report] = []
    n_nonfinite = n - n_finite
    if n_nonfinite:
        fate = "published as NaN" if config.keep_invalid else "dropped"
        reports.append(
            Report(
                Problem.NONFINITE_MATCHES,
                stamp,
                f"frame with stamp {stamp} ns: {n_nonfinite} of {n} matches have NaN or "
                f"infinite pixel coordinates; their points are {fate}. Check the matcher output",
            )
        )
    if dropped:
        reports.append(
            Report(
                Problem.FIELD_COLLISION,
                stamp,
                f"frame with stamp {stamp} ns: the matches' fields {list(dropped)} have names "
                f"of output fields and are not carried through; rename them upstream",
            )
        )
    n_valid = n if all_valid else int(np.count_nonzero(valid))
    if n_valid == 0 and n > n_nonfinite:
        reports.append(
            Report(
                Problem.NO_VALID_POINTS,
                stamp,
                f"frame with stamp {stamp} ns: none of its {n - n_nonfinite} finite matches gave "
                f"a valid point ({n_behind} behind a camera or degenerate, "
                f"{n_high_error} above max_reprojection_error, "
                f"{n_low_parallax} below min_parallax_deg). Check that the "
                f"cameras have distinct centres, that left and right are not swapped, and the "
                f"thresholds",
            )
        )
    published_error = error[valid] if n_valid < n else error
    stats = FrameStats(
        n_matches=n,
        n_valid=n_valid,
        n_published=int(out.shape[0]),
        n_nonfinite=n_nonfinite,
        n_behind=n_behind,
        n_high_error=n_high_error,
        n_low_parallax=n_low_parallax,
        median_reprojection_error=(
            float(started.median[0])  # the kernel's, over the same sample of the same errors
            if fast is not None and n_valid == n and started.median is not None
            else _median_error(published_error)
        ),
    )
    # Invalid points published as NaN make the cloud non-dense without looking further; the
    # coordinates of valid points are finite (|x| < 1e12, see Triangulation.valid), and so are
    # the errors of a frame the fast path did (the kernel checks them).
    is_dense = invalid_out is None and not any(
        np.isnan(out[name]).any()
        for name in scanned
        if fast is None or name != "reprojection_error"
    )
    wire = None
    if started.serialized:
        wire = started.wire
        if wire is not None and out is wire.points:  # written in place by the fast path
            wire.is_dense = is_dense
        else:  # the general path's records, or the fast path's minus dropped rows: one copy
            wire = _wire_for(frame, dtype, out, is_dense=is_dense)
    return FrameOutput(
        stamp_ns=stamp,
        frame_id=frame.frame_id,
        points=out,
        valid=valid if isinstance(rows, slice) else valid[rows],  # a mask indexes a copy
        is_dense=is_dense,
        stats=stats,
        reports=tuple(reports),
        serialized=wire,
        valid_errors=started.error32 if fast is not None and n_valid == n else None,
    )


def _all_valid(n: int) -> NDArray[np.bool_]:
    """Return a read-only (n,) array of True: ``valid`` of a frame whose points all are."""
    global _ALL_VALID
    mask = _ALL_VALID
    if mask.shape[0] != n:
        mask = np.ones(n, dtype=bool)
        mask.flags.writeable = False
        _ALL_VALID = mask
    return mask


_ALL_VALID: NDArray[np.bool_] = np.ones(0, dtype=bool)


def _wire_for(
    frame: Frame[Any],
    dtype: np.dtype[np.void],
    points: int | NDArray[np.void],
    *,
    is_dense: bool = True,
) -> SerializedCloud:
    """Return the frame's output message: room for ``points`` records (a count), or their copy."""
    stamp = frame.stamp_ns
    try:
        if isinstance(points, int):
            return SerializedCloud(stamp, frame.frame_id, dtype, points)
        return SerializedCloud.from_points(stamp, frame.frame_id, points, is_dense=is_dense)
    except PointCloudError as err:
        raise FrameError(
            Problem.FIELD_COLLISION,
            stamp,
            f"dropped frame with stamp {stamp} ns: cannot pack the output cloud: {err}",
        ) from err


def _fast_applies(x0: NDArray[np.floating[Any]], config: PipelineConfig) -> bool:
    """Whether :func:`_fast_frame` may take the frame (else the general path does)."""
    return not (
        config.method != "polynomial"
        or config.publish_covariance
        or config.min_parallax_deg > 0
        or x0.ndim != 2
        or x0.shape[0] == 0
    )


def _fast_frame(
    frame: Frame[Any],
    x0: NDArray[np.floating[Any]],
    x1: NDArray[np.floating[Any]],
    dtype: np.dtype[np.void],
    *,
    background: bool,
    wire: SerializedCloud | None = None,
    carry: _accel.Carry | None = None,
    median: FloatArray | None = None,
    error32: NDArray[np.float32] | None = None,
) -> tuple[NDArray[np.void], NDArray[np.float64], bool | RecordsJob] | None:
    """Start the fast path of a frame: output records, float64 errors and the kernel's answer.

    The core's ``triangulate_records`` writes the points straight into the output layout: the
    same values as :func:`triangulate`, without its result object, for the Polynomial method
    without covariance or a parallax filter. The answer is True when every point is valid (a
    job that says so when waited, with ``background``); None or a False answer means the general
    path handles the frame (and reports why). With ``wire`` the records are its points; with
    ``carry`` the kernel copies the carried fields into them too; with ``median`` it writes
    the errors' median (over ``MEDIAN_SAMPLE`` of them) into ``median[0]`` when every row is
    done; with ``error32`` it writes the errors there as float32 too. Only for a frame that
    :func:`_fast_applies` to.
    """
    n = x0.shape[0]
    out = np.empty(n, dtype=dtype) if wire is None else wire.points
    error = np.empty(n)
    wanted: _accel.Median | None = None if median is None else (MEDIAN_SAMPLE, median)
    if background:
        job = start_records(
            frame.P0, frame.P1, x0, x1, out, error, carry=carry, median=wanted, error32=error32
        )
        return None if job is None else (out, error, job)
    if not triangulate_records(
        frame.P0, frame.P1, x0, x1, out, error, carry=carry, median=wanted, error32=error32
    ):
        return None
    return out, error, True


def _triangulate_frame(
    frame: Frame[Any], x0: NDArray[np.float64], x1: NDArray[np.float64], config: PipelineConfig
) -> Triangulation:
    """``triangulate`` for :func:`process_frame`, its ValueError turned into a FrameError."""
    sigma = config.pixel_sigma if config.publish_covariance else None
    try:
        return triangulate(frame.P0, frame.P1, x0, x1, method=config.method, sigma_px=sigma)
    except ValueError as err:
        stamp = frame.stamp_ns
        raise FrameError(
            Problem.TRIANGULATION_FAILED,
            stamp,
            f"dropped frame with stamp {stamp} ns: triangulation failed: {err}. Check the "
            f"camera matrices (two distinct centres, rank 3) and the matches' shape",
        ) from err


def _finite_rows(x: NDArray[np.floating]) -> NDArray[np.bool_]:
    """Rows of an (N, 2) array whose two entries are finite, shape (N,)."""
    if x.ndim != 2 or x.shape[1] != 2:
        return np.asarray(np.isfinite(x).all(axis=-1), dtype=bool).reshape(-1)
    finite: NDArray[np.bool_] = np.isfinite(x[:, 0]) & np.isfinite(x[:, 1])
    return finite


def _median_error(errors: NDArray[np.floating]) -> float:
    """Median of an even sample of at most ``MEDIAN_SAMPLE`` errors: the statistic, not the cost.

    The kernel computes the same number in one call (``_accel.sample_median``); numpy's
    partition path is the reference (the tests compare the two).
    """
    if _accel.enabled() and errors.dtype == np.float64:
        return _accel.sample_median(cast(FloatArray, errors), MEDIAN_SAMPLE)
    if errors.size > MEDIAN_SAMPLE:
        errors = errors[:: -(-errors.size // MEDIAN_SAMPLE)]
    return median_of(errors)


def median_of(values: NDArray[np.floating], *, overwrite: bool = False) -> float:
    """``np.median`` of a 1-D array (NaN if it is empty or holds a NaN), with one partition.

    numpy partitions once per requested index, and a second partition of a large array costs
    several times the first; the lower middle of an even count is the maximum of the lower half.
    With ``overwrite`` a writable ``values`` is partitioned in place (its order is lost), which
    spares the copy of a large array.
    """
    m = values.shape[0]
    if m == 0:
        return math.nan
    half = m // 2
    if overwrite and values.flags.writeable:
        values.partition(half)
        part = values
    else:
        part = np.partition(values, half)
    if np.isnan(part[-1]):  # NaN sorts last
        return math.nan
    if m % 2:
        return float(part[half])
    return float((part[:half].max() + part[half]) / 2.0)
