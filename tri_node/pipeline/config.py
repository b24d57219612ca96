"""The pipeline's configuration, its problems and reports, and stamps.

:class:`PipelineConfig` holds every option of the pipeline (the node's parameters map one to
one onto its fields) and checks them at construction. Every way a message can fail is a
:class:`Problem`; the assembler returns it as a :class:`Report` and the frame processing
raises it as a :class:`FrameError`, with a message that names the problem and the fix.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from enum import StrEnum
from typing import Any, Literal, cast, get_args

import numpy as np
from numpy.typing import NDArray

from tri_node.triangulation import METHODS, VIEW_METHODS, Method, ViewMethod

__all__ = [
    "DEFAULT_CAMERAS",
    "LEFT",
    "RIGHT",
    "SYNC_MODES",
    "Camera",
    "FrameError",
    "PipelineConfig",
    "Problem",
    "Report",
    "SyncMode",
    "default_method",
    "methods_for",
    "ns_to_stamp",
    "projection_from_values",
    "stamp_to_ns",
]

FloatArray = NDArray[np.float64]

#: Index of the left camera (camera 0, image 0, topic ``left/camera_info``).
LEFT: Literal[0] = 0
#: Index of the right camera (camera 1, image 1, topic ``right/camera_info``).
RIGHT: Literal[1] = 1
#: A camera index, 0 to V - 1 for a rig of V cameras (:data:`LEFT`, :data:`RIGHT` for 0 and 1).
Camera = int
#: The cameras of a stereo rig: topics ``left/camera_info`` and ``right/camera_info``.
DEFAULT_CAMERAS: tuple[str, ...] = ("left", "right")
#: Most cameras a rig may have (the output's ``views`` field is a UINT8).
MAX_CAMERAS = 255
#: A camera name: one or more ROS name tokens separated by ``/`` (a relative topic prefix).
_CAMERA_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*")

SyncMode = Literal["exact", "approximate", "latest"]
#: How matches are paired with camera_info messages (the ``camera_sync`` parameter).
SYNC_MODES: tuple[str, ...] = get_args(SyncMode)

#: Relative singular-value threshold below which a camera given as parameters is rank deficient.
_RANK_TOL = 1e-12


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
    #: A matches cloud did not follow the schema (fields u0, v0, u1, v1, ..., height 1).
    MALFORMED_MATCHES = "malformed_matches"
    #: Some matches had NaN or infinite pixel coordinates (two cameras) or fewer than two
    #: observations (more cameras); those points are invalid.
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
    method : str
        Triangulation method: with two cameras one of ``tri_node.triangulation.METHODS``
        (default ``polynomial``), with more one of ``VIEW_METHODS`` (default ``optimal``);
        empty (the default) means the default for the number of cameras.
    camera_sync : {"exact", "approximate", "latest"}
        How matches find their camera_info: same stamp, nearest stamp within ``sync_slop``, or
        the most recent camera_info whatever its stamp (a static rig).
    sync_slop : float
        Largest stamp difference accepted by ``approximate`` sync (seconds).
    queue_size : int
        Camera_info messages kept per camera, and matches kept waiting for theirs.
    frame_id : str
        Frame of the output cloud; empty means camera 0's camera_info's frame (or, when that
        camera is a parameter, the matches' frame).
    max_reprojection_error : float
        Points whose RMS reprojection error exceeds this are invalid (pixels); 0 disables.
    min_parallax_deg : float
        Points whose widest pair of observing rays meets at a smaller angle are invalid
        (degrees); 0 disables.
    keep_invalid : bool
        Publish invalid points as NaN (one point per match) instead of dropping them.
    left_p, right_p : tuple of float, length 0 or 12
        Row-major camera matrix of camera 0 (1) used instead of its camera_info; empty =
        camera_info.
    undistort : bool
        Matches are raw (distorted) pixels: undistort and rectify them with each camera_info's
        K, D, R, P before triangulating.
    publish_covariance : bool
        Add the first-order covariance fields ``cov_xx ... cov_zz`` (world units squared).
    pixel_sigma : float
        Standard deviation of the pixel noise per axis for the covariance (pixels), > 0.
    max_points : int
        Frames with more matches are dropped; 0 means unlimited.
    cameras : tuple of str
        Names of the cameras, V >= 2 of them: camera ``k`` publishes ``<name>/camera_info``
        and its pixels are the matches' ``u<k>, v<k>``. Default ``("left", "right")``.
    """

    method: Method | ViewMethod | Literal[""] = ""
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
    cameras: tuple[str, ...] = DEFAULT_CAMERAS
    _fixed: tuple[FloatArray | None, ...] = field(init=False, repr=False, compare=False)
    _method_defaulted: bool = field(init=False, repr=False, compare=False, default=False)

    def __post_init__(self) -> None:
        """Check every option; raise ValueError naming the expected and the actual value."""
        cameras = _as_names("cameras", self.cameras)
        object.__setattr__(self, "cameras", cameras)
        if self.method == "":
            object.__setattr__(self, "method", default_method(len(cameras)))
            object.__setattr__(self, "_method_defaulted", True)
        allowed = methods_for(len(cameras))
        if self.method not in allowed:
            rig = "two cameras" if len(cameras) == 2 else f"{len(cameras)} cameras"
            raise ValueError(
                f"method must be one of {', '.join(allowed)} with {rig}; got {self.method!r}"
            )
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
        ) + (None,) * (len(cameras) - 2)
        if self.undistort and any(P is not None for P in fixed):
            raise ValueError(
                "undistort needs the calibration (K, D, R, P) of every camera from camera_info; "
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
    def fixed_projections(self) -> tuple[FloatArray | None, ...]:
        """Per camera, the matrix given as ``left_p`` / ``right_p`` (3, 4) or None (read-only).

        One entry per camera; cameras 2, 3, ... always come from their camera_info.
        """
        return self._fixed

    @property
    def views(self) -> int:
        """Number of cameras V."""
        return len(self.cameras)

    @property
    def camera_topics(self) -> tuple[str, ...]:
        """The camera_info topic of each camera, ``<name>/camera_info`` (relative)."""
        return _camera_topics(self.cameras)

    def with_cameras(self, cameras: Sequence[str]) -> PipelineConfig:
        """Return this configuration for other cameras.

        A method left to its default becomes the default of the new number of cameras.

        Parameters
        ----------
        cameras : sequence of str
            The camera names (see ``cameras``).

        Returns
        -------
        PipelineConfig
            The same options for those cameras.

        Raises
        ------
        ValueError
            For invalid names, or a method given explicitly that the new rig cannot use.
        """
        method = "" if self._method_defaulted else self.method
        return replace(self, cameras=tuple(cameras), method=method)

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
            if name == "cameras":
                kwargs[name] = _as_names(name, value)
            elif isinstance(default, tuple):
                kwargs[name] = _as_number_tuple(name, value)
            elif isinstance(default, float) and _is_int(value):
                kwargs[name] = float(value)
            else:
                kwargs[name] = value
        return cls(**kwargs)


def default_method(views: int) -> str:
    """Return the default method for ``views`` cameras: ``polynomial`` for 2, else ``optimal``.

    Parameters
    ----------
    views : int
        Number of cameras.

    Returns
    -------
    str
        The method ``PipelineConfig`` uses when none is given.

    Examples
    --------
    >>> from tri_node.pipeline import default_method
    >>> default_method(2), default_method(3)
    ('polynomial', 'optimal')
    """
    return "polynomial" if views == 2 else "optimal"


def methods_for(views: int) -> tuple[str, ...]:
    """Return the methods a rig of ``views`` cameras can use.

    Parameters
    ----------
    views : int
        Number of cameras.

    Returns
    -------
    tuple of str
        ``tri_node.triangulation.METHODS`` for two cameras, ``VIEW_METHODS`` for more.
    """
    return METHODS if views == 2 else VIEW_METHODS


def _camera_topics(cameras: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(f"{name}/camera_info" for name in cameras)


def _as_names(name: str, value: object) -> tuple[str, ...]:
    """Check a list of camera names: 2 to 255 distinct relative ROS names."""
    items: list[object] | None = None
    if not isinstance(value, (str, bytes)):
        try:
            items = list(cast(Any, value))
        except TypeError:
            items = None
    if items is None:
        raise ValueError(f"{name} must be a list of camera names, got {value!r}")
    if not 2 <= len(items) <= MAX_CAMERAS:
        raise ValueError(
            f"{name} must name 2 to {MAX_CAMERAS} cameras, got {len(items)}: {items!r}"
        )
    for item in items:
        if not isinstance(item, str) or _CAMERA_NAME.fullmatch(item) is None:
            raise ValueError(
                f"{name} must hold relative ROS names (letters, digits, _ and /, not starting "
                f"with a digit or /), got {item!r}"
            )
    if len(set(items)) != len(items):
        raise ValueError(f"{name} must hold distinct names, got {items!r}")
    return tuple(cast(list[str], items))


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
