"""Matches ingest: one serialised (or deserialised) matches message into the assembler.

The live node and the offline replay hand every matches message to :func:`ingest_matches`:
it reads the serialised ``sensor_msgs/PointCloud2`` in place (``msg_adapters.parse_cloud``,
or a decoder the caller gives for other encodings), drops a message claiming more than
``max_points`` points before reading any of them, reads the matches
(:func:`read_frame_matches`) and adds them to the :class:`~tri_node.pipeline.FrameAssembler`.
What was dropped, and why, is in the returned :class:`~tri_node.pipeline.Assembly`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, cast

import numpy as np
from numpy.typing import NDArray

from msg_adapters import AdapterError, match_fields, parse_cloud, read_matches

from .assembly import Assembly, FrameAssembler
from .config import FrameError, Problem, Report, stamp_to_ns

__all__ = ["Decode", "IngestError", "MatchesLike", "ingest_matches", "read_frame_matches"]

#: A decoder for serialised matches that ``msg_adapters.parse_cloud`` cannot read: takes the
#: bytes, returns a ``sensor_msgs/PointCloud2`` (any object with its fields), and raises
#: ValueError for bytes it cannot read either.
Decode = Callable[[bytes | bytearray | memoryview], Any]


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
    # of x0 and x1 (``msg_adapters.Matches.pixels``), which the fast path reads instead; and,
    # for a rig of V > 2 cameras, ``xs``, the (V, N, 2) float64 pixels of every camera.


def read_frame_matches(stamp_ns: int, cloud: Any, views: int = 2) -> MatchesLike:
    """Read a matches cloud, turning adapter errors into a :class:`FrameError`.

    Parameters
    ----------
    stamp_ns : int
        Stamp of the cloud (nanoseconds), for the report.
    cloud : PointCloud2
        Matches cloud: FLOAT32/FLOAT64 fields ``u0, v0, u1, v1`` (pixels; ``u0, v0, ...,
        u{V-1}, v{V-1}`` for V cameras), height 1.
    views : int, optional
        Number of cameras V.

    Returns
    -------
    MatchesLike
        ``x0``, ``x1`` of shape (N, 2) (and ``xs``, (V, N, 2)) and the other fields as
        ``extra``.

    Raises
    ------
    FrameError
        With :attr:`Problem.MALFORMED_MATCHES` if the cloud does not follow the schema.
    """
    try:
        return cast(MatchesLike, read_matches(cloud, views=views))
    except AdapterError as err:
        names = match_fields(views)
        listed = ", ".join(names) if views <= 3 else f"u0, v0, ..., {names[-2]}, {names[-1]}"
        raise FrameError(
            Problem.MALFORMED_MATCHES,
            stamp_ns,
            f"dropped matches with stamp {stamp_ns} ns: {err}. The matches topic carries a "
            f"PointCloud2 of height 1 with FLOAT32/FLOAT64 fields {listed} (pixels)",
        ) from err


class IngestError(RuntimeError):
    """An unexpected exception while reading a matches message: a bug, not bad input.

    Bad input is a report in :attr:`Assembly.dropped`; this wraps anything else that reading
    the points raised, with the message's stamp, so that the caller can count the loss.

    Parameters
    ----------
    stamp_ns : int
        Stamp of the matches message (nanoseconds).
    error : Exception
        What was raised (also the ``__cause__``).
    """

    def __init__(self, stamp_ns: int, error: Exception) -> None:
        super().__init__(
            f"{type(error).__name__} while reading the matches with stamp {stamp_ns} ns"
        )
        self.stamp_ns = stamp_ns
        self.error = error


def ingest_matches(
    assembler: FrameAssembler[MatchesLike],
    message: bytes | bytearray | memoryview | Any,
    *,
    decode: Decode | None = None,
) -> Assembly[MatchesLike]:
    """Read one matches message and add it to the assembler: the node's and the replay's way in.

    In order: the serialised bytes are read in place (``msg_adapters.parse_cloud``, plain CDR
    of either byte order), else by ``decode``; a message claiming more than
    ``assembler.config.max_points`` points (``width * height``) is dropped before any of them is
    read; the matches are read (:func:`read_frame_matches`) and added with the message's stamp
    and ``frame_id`` (:meth:`FrameAssembler.add_matches`). No point is copied on the way.

    Parameters
    ----------
    assembler : FrameAssembler
        The assembler to add the matches to; its configuration gives ``max_points``.
    message : bytes-like or PointCloud2
        The serialised ``sensor_msgs/PointCloud2`` (CDR, encapsulation header included), or an
        already deserialised one (rclpy message, rosbags dataclass, ``msg_adapters.CloudView``)
        with FLOAT32/FLOAT64 fields ``u0, v0, u1, v1`` (pixels), height 1.
    decode : callable, optional
        For bytes that ``parse_cloud`` cannot read (another encoding): returns the message, or
        raises ValueError if it cannot read them either (see :data:`Decode`); any other
        exception it raises is passed on. Without it such bytes are dropped.

    Returns
    -------
    Assembly
        What :meth:`FrameAssembler.add_matches` returns; or, for a message dropped here, its
        report in ``dropped`` (:attr:`Problem.MALFORMED_MATCHES` with stamp 0 for bytes that
        cannot be read, :attr:`Problem.TOO_MANY_POINTS`, :attr:`Problem.MALFORMED_MATCHES` for
        a cloud off the schema) and the assembler's ``waiting``.

    Raises
    ------
    IngestError
        For an unexpected exception while reading the points (a bug, with the stamp).
    AttributeError
        For a message without ``header.stamp``.

    Examples
    --------
    >>> import numpy as np
    >>> from msg_adapters import SerializedCloud
    >>> from tri_node.pipeline import FrameAssembler, PipelineConfig, ingest_matches
    >>> P = [1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0]
    >>> assembler = FrameAssembler(PipelineConfig(left_p=P, right_p=P, max_points=2))
    >>> points = np.zeros(3, dtype=[(name, "f4") for name in ("u0", "v0", "u1", "v1")])
    >>> data = SerializedCloud.from_points(7, "cam", points).data.tobytes()
    >>> assembly = ingest_matches(assembler, data)
    >>> assembly.frames, [report.problem.value for report in assembly.dropped]
    ((), ['too_many_points'])
    """
    if isinstance(message, (bytes, bytearray, memoryview)):
        msg = _deserialize(message, decode)
        if isinstance(msg, Report):
            return Assembly(dropped=(msg,), waiting=assembler.waiting)
    else:
        msg = message
    stamp = stamp_to_ns(msg.header.stamp)
    limit = assembler.config.max_points
    if limit:
        claimed = int(msg.width) * int(msg.height)
        if claimed > limit:  # before reading anything: bounds the work
            report = Report(
                Problem.TOO_MANY_POINTS,
                stamp,
                f"dropped frame with stamp {stamp} ns: {claimed} matches > max_points={limit}; "
                f"raise max_points (0 = unlimited) or send fewer matches",
            )
            return Assembly(dropped=(report,), waiting=assembler.waiting)
    views = assembler.config.views
    try:
        matches = (
            read_frame_matches(stamp, msg) if views == 2 else read_frame_matches(stamp, msg, views)
        )
    except FrameError as err:
        return Assembly(dropped=(err.report,), waiting=assembler.waiting)
    except Exception as err:  # a reader bug: the caller counts the loss
        raise IngestError(stamp, err) from err
    return assembler.add_matches(stamp, matches, frame_id=str(msg.header.frame_id))


def _deserialize(data: bytes | bytearray | memoryview, decode: Decode | None) -> Any:
    """Return the message in ``data`` (read in place, else by ``decode``), or the Report."""
    try:
        return parse_cloud(data)
    except AdapterError as err:
        if decode is None:
            return _undecodable(data, err)
        fallback = decode  # not plain CDR (another middleware's encoding?)
    try:
        return fallback(data)
    except ValueError as err:
        return _undecodable(data, err)


def _undecodable(data: bytes | bytearray | memoryview, err: Exception) -> Report:
    return Report(
        Problem.MALFORMED_MATCHES,
        0,
        f"dropped a matches message of {len(data)} bytes that cannot be deserialised as a "
        f"sensor_msgs/PointCloud2: {err}",
    )
