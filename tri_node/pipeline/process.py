"""Per-frame processing: a :class:`~tri_node.pipeline.Frame` in, a :class:`FrameOutput` out.

:func:`process_frame` checks the frame, undistorts its matches if asked, triangulates them
and lays the result out as output points. The usual frame (Polynomial method, every point
valid, no covariance or parallax filter) takes the fast path: one call of the core's kernel
writes the points straight into the output records (``tri_node.triangulation.records``), the
same bits as the general path, which runs ``triangulate`` and the filters with numpy. A frame of
three or more cameras always takes the general path, with ``triangulate_views``.

A frame runs in two halves, started (checks, layout, the kernel's job) and finished (the
kernel's answer, or the general path); :class:`FrameStage` is those two halves as
:func:`~tri_node.pipeline.process_stream` calls them.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from msg_adapters import PointCloudError, SerializedCloud
from tri_node.triangulation import Triangulation, triangulate, triangulate_views
from tri_node.triangulation.records import (
    Carry,
    Median,
    RecordsJob,
    RecordsRequest,
    carry_plan,
    kernel_enabled,
    sample_median,
    start_records,
    triangulate_records,
)

from .assembly import Frame
from .config import FrameError, PipelineConfig, Problem, Report
from .ingest import MatchesLike
from .output import COVARIANCE_FIELDS, COVARIANCE_INDEX, FrameOutput, FrameStats, output_layout
from .undistort import undistort_pixels

__all__ = ["MEDIAN_SAMPLE", "FrameStage", "process_frame"]

FloatArray = NDArray[np.float64]

#: Frames with more valid points take ``median_reprojection_error`` over an even sample of
#: at most this many of them.
MEDIAN_SAMPLE = 1024
#: The fields scanned for NaN when nothing floating-point is carried.
_ERROR_ONLY = ("reprojection_error",)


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
    the output records (:func:`_fast_frame`), with the same output bit for bit. A frame of
    V >= 3 cameras (``frame.more``) is triangulated by ``triangulate_views(Ps, xs, method=...)``
    (NaN pixels: a camera that did not see the point; a point needs two observations) and its
    output has the field ``views``, the number of cameras that saw each point.

    Parameters
    ----------
    frame : Frame
        Cameras and matches; ``frame.matches`` must be :class:`MatchesLike` with ``x0``, ``x1``
        of shape (N, 2) (pixels in image 0 and 1), and ``xs`` of shape (V, N, 2) for V >= 3.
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
    return _finish_frame(_Started(frame, config, background=False, serialized=serialized), config)


class FrameStage:
    """The two halves of a frame as :func:`~tri_node.pipeline.process_stream` runs them.

    ``finish(start(frame, config, ...), config)`` is what :func:`process_frame` gives for the
    frame; between the two the fast path's kernel runs on a worker thread. The stream calls
    the stage in use (:func:`~tri_node.pipeline.use_stage`): subclass this to replace either
    half, e.g. to time the stream's glue without the triangulation.
    """

    __slots__ = ()

    def start(
        self,
        frame: Frame[Any],
        config: PipelineConfig,
        *,
        serialized: bool = False,
        packed_errors: bool = False,
    ) -> Any:
        """Run the checks and lay out the output; start the fast path's kernel on a worker.

        Parameters
        ----------
        frame : Frame
            Cameras and matches, as for :func:`process_frame`.
        config : PipelineConfig
            Method and filters.
        serialized : bool, optional
            As for :func:`process_frame`.
        packed_errors : bool, optional
            Have the kernel also write the errors packed (``FrameOutput.valid_errors``).

        Returns
        -------
        object
            The started frame, for :meth:`finish` only.

        Raises
        ------
        FrameError
            For too many matches, a failed undistortion, or (with ``serialized``) a
            ``frame_id`` the message cannot carry.
        """
        return _Started(
            frame, config, background=True, serialized=serialized, packed_errors=packed_errors
        )

    def finish(self, started: Any, config: PipelineConfig) -> FrameOutput:
        """Wait for the kernel, or run the general path; give the frame's output.

        Parameters
        ----------
        started : object
            What :meth:`start` returned.
        config : PipelineConfig
            The configuration given to :meth:`start`.

        Returns
        -------
        FrameOutput
            What :func:`process_frame` gives for the frame.

        Raises
        ------
        FrameError
            For cameras the core rejects, or an output the message cannot carry.
        """
        return _finish_frame(started, config)


class _Started:
    """A frame between its start and its finish: checks done, layout chosen, kernel started.

    Constructing one runs the first half of :func:`process_frame`. With ``background`` the
    fast path's kernel runs on a worker thread and :func:`_finish_frame` waits for it; else it
    runs here. With ``serialized`` the fast path's records are allocated inside the output
    message; with ``packed_errors`` the kernel writes the errors packed as well. Raises the
    FrameErrors of the checks (too many matches, undistortion, a frame_id the message cannot
    carry).
    """

    __slots__ = (
        "carried",
        "dropped",
        "dtype",
        "error32",
        "extra",
        "extra_dtype",
        "fast",
        "frame",
        "median",
        "scanned",
        "serialized",
        "views",
        "wire",
        "x0",
        "x1",
        "xs",
    )

    frame: Frame[Any]
    #: Pixels as the kernel reads them: float64, or float32 views of the message.
    x0: NDArray[np.floating[Any]]
    x1: NDArray[np.floating[Any]]
    extra: NDArray[np.void] | None
    extra_dtype: np.dtype[np.void] | None
    #: The output layout (:func:`~tri_node.pipeline.output.output_layout`).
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
    carried: bool
    median: FloatArray | None
    #: The errors as float32, packed, if the kernel writes them too.
    error32: NDArray[np.float32] | None
    #: A frame of three or more cameras: every camera's pixels (V, N, 2), float64 (undistorted
    #: if asked), and how many cameras saw each point; None for a stereo frame.
    xs: FloatArray | None
    views: NDArray[np.uint8] | None

    def __init__(
        self,
        frame: Frame[Any],
        config: PipelineConfig,
        *,
        background: bool,
        serialized: bool = False,
        packed_errors: bool = False,
    ) -> None:
        stamp = frame.stamp_ns
        matches: MatchesLike = frame.matches
        if frame.more:
            self._start_views(frame, config, serialized)
            return
        pixels = None if config.undistort else getattr(matches, "pixels", None)
        x0: NDArray[np.floating[Any]]
        x1: NDArray[np.floating[Any]]
        if pixels is not None:  # the message's own u0, v0, u1, v1 (Matches.pixels): no cast
            x0, x1 = pixels[:, :2], pixels[:, 2:]
        else:
            x0 = np.asarray(matches.x0, dtype=np.float64)
            x1 = np.asarray(matches.x1, dtype=np.float64)
        n = int(x0.shape[0]) if x0.ndim == 2 else 0
        _check_size(n, config, stamp)
        if config.undistort:
            x0 = undistort_pixels(x0, frame.camera_infos[0], stamp_ns=stamp)
            x1 = undistort_pixels(x1, frame.camera_infos[1], stamp_ns=stamp)
        extra = matches.extra
        extra_dtype = extra.dtype if extra is not None and extra.dtype.names else None
        dtype, dropped, scanned = output_layout(extra_dtype, config.publish_covariance)
        # The fast path writes its records into the message (unless the kernel is off), with
        # the carried fields and the median; the general path needs neither.
        fast_kernel = kernel_enabled() and _fast_applies(x0, config)
        wire = _wire_for(frame, dtype, n) if serialized and fast_kernel else None
        carry = _carry(extra, extra_dtype, dtype, dropped) if fast_kernel else None
        median = np.empty(1) if fast_kernel else None
        error32 = np.empty(n, dtype=np.float32) if fast_kernel and packed_errors else None
        self.frame = frame
        self.x0 = x0
        self.x1 = x1
        self.extra = extra
        self.extra_dtype = extra_dtype
        self.dtype = dtype
        self.dropped = dropped
        self.scanned = scanned
        self.fast = (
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
        self.serialized = serialized
        self.wire = wire
        self.carried = carry is not None
        self.median = median
        self.error32 = error32
        self.xs = None
        self.views = None

    def _start_views(self, frame: Frame[Any], config: PipelineConfig, serialized: bool) -> None:
        """Run the first half for a frame of three or more cameras (always the general path)."""
        stamp = frame.stamp_ns
        matches = frame.matches
        V = 2 + len(frame.more)
        xs_of = getattr(matches, "xs", None)
        xs = np.asarray(
            xs_of if xs_of is not None else np.stack((matches.x0, matches.x1)),
            dtype=np.float64,
        )
        if xs.ndim != 3 or xs.shape[0] != V or xs.shape[2] != 2:
            raise FrameError(
                Problem.MALFORMED_MATCHES,
                stamp,
                f"dropped frame with stamp {stamp} ns: the matches hold pixels of "
                f"{xs.shape[0] if xs.ndim == 3 else 'no'} cameras (shape {xs.shape}) but the "
                f"rig has {V}; publish u0, v0, ..., u{V - 1}, v{V - 1}",
            )
        n = int(xs.shape[1])
        _check_size(n, config, stamp)
        if config.undistort:
            xs = np.stack(
                [undistort_pixels(xs[k], frame.camera_infos[k], stamp_ns=stamp) for k in range(V)]
            ).reshape(V, n, 2)
        seen = np.isfinite(xs[..., 0]) & np.isfinite(xs[..., 1])
        extra = matches.extra
        extra_dtype = extra.dtype if extra is not None and extra.dtype.names else None
        dtype, dropped, scanned = output_layout(extra_dtype, config.publish_covariance, True)
        self.frame = frame
        self.x0, self.x1 = xs[0], xs[1]
        self.xs = xs
        self.views = seen.sum(axis=0, dtype=np.uint8)  # at most MAX_CAMERAS = 255
        self.extra = extra
        self.extra_dtype = extra_dtype
        self.dtype = dtype
        self.dropped = dropped
        self.scanned = scanned
        self.fast = None
        self.serialized = serialized
        self.wire = None
        self.carried = False
        self.median = None
        self.error32 = None


def _check_size(n: int, config: PipelineConfig, stamp: int) -> None:
    """Raise the FrameError of a frame of ``n`` matches above ``config.max_points``."""
    if config.max_points and n > config.max_points:
        raise FrameError(
            Problem.TOO_MANY_POINTS,
            stamp,
            f"dropped frame with stamp {stamp} ns: {n} matches > "
            f"max_points={config.max_points}; raise max_points (0 = unlimited) or send "
            f"fewer matches",
        )


def _carry(
    extra: NDArray[np.void] | None,
    extra_dtype: np.dtype[np.void] | None,
    dtype: np.dtype[np.void],
    dropped: tuple[str, ...],
) -> Carry | None:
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
    plan = carry_plan(extra_dtype, dtype, names)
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
    # Positional, one field a line: on CPython 3.11 a class call with keywords packs them
    # into a dict first, which costs these two calls ~1.3 µs a frame.
    stats = FrameStats(
        n,  # n_matches
        n,  # n_valid
        n,  # n_published
        0,  # n_nonfinite
        0,  # n_behind
        0,  # n_high_error
        0,  # n_low_parallax
        median,  # median_reprojection_error
    )
    return FrameOutput(
        frame.stamp_ns,  # stamp_ns
        frame.frame_id,  # frame_id
        out,  # points
        _all_valid(n),  # valid
        True,  # is_dense
        stats,  # stats
        (),  # reports
        wire,  # serialized
        started.error32,  # valid_errors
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
        views = started.views
        if started.xs is not None:
            result = _triangulate_views_frame(frame, started.xs, config)
        else:
            if x0.dtype != np.float64:  # views of the message (pixels): its float64 cast
                matches = cast(MatchesLike, frame.matches)
                x0 = np.asarray(matches.x0, dtype=np.float64)
                x1 = np.asarray(matches.x1, dtype=np.float64)
            result = _triangulate_frame(frame, cast(FloatArray, x0), cast(FloatArray, x1), config)
        points = result.points
        error = result.reprojection_error
        # in_front implies valid, and valid implies finite input (two observations or more).
        valid = result.in_front
        all_valid = bool(valid.all())
        if all_valid:  # the usual case: nothing to count
            n_finite, n_behind = n, 0
        else:
            if views is not None:  # a point needs two cameras that saw it
                finite_input = views >= 2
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
        # Every byte of ``out`` is written below (the layout is packed), so no zero-fill; a
        # serialised output is written in its message.
        if started.serialized:
            started.wire = _wire_for(frame, dtype, m)
            out = started.wire.points
        else:
            out = np.empty(m, dtype=dtype)
        invalid_out = None if all_valid or not config.keep_invalid else ~valid
        for k, name in enumerate(("x", "y", "z")):
            column = out[name]
            column[...] = points[rows, k]
            if invalid_out is not None:
                column[invalid_out] = np.nan
        out["reprojection_error"] = error[rows]
        if views is not None:
            out["views"] = views[rows]
        if config.publish_covariance:
            cov = result.covariance
            for name, (i, j) in zip(COVARIANCE_FIELDS, COVARIANCE_INDEX, strict=True):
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
    # With three or more cameras a NaN only says that a camera did not see the point: the
    # rows seen by fewer than two are counted, not reported.
    if n_nonfinite and started.xs is None:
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
            else sample_median(published_error, MEDIAN_SAMPLE)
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
        if wire is not None and out is wire.points:  # written in place
            wire.is_dense = is_dense
        else:  # the fast path's records minus dropped rows: one copy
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
    carry: Carry | None = None,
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
    wanted: Median | None = None if median is None else (MEDIAN_SAMPLE, median)
    # Positional, in the order of the fields (P0, P1, x0, x1, out, error, carry, median,
    # error32): a class call with keywords packs them into a dict first, ~0.5 µs a frame on
    # CPython 3.11.
    request = RecordsRequest(frame.P0, frame.P1, x0, x1, out, error, carry, wanted, error32)
    if background:
        job = start_records(request)
        return None if job is None else (out, error, job)
    if not triangulate_records(request):
        return None
    return out, error, True


def _triangulate_frame(
    frame: Frame[Any], x0: NDArray[np.float64], x1: NDArray[np.float64], config: PipelineConfig
) -> Triangulation:
    """``triangulate`` for :func:`process_frame`, its ValueError turned into a FrameError."""
    sigma = config.pixel_sigma if config.publish_covariance else None
    try:
        method = cast(Any, config.method)
        return triangulate(frame.P0, frame.P1, x0, x1, method=method, sigma_px=sigma)
    except ValueError as err:
        stamp = frame.stamp_ns
        raise FrameError(
            Problem.TRIANGULATION_FAILED,
            stamp,
            f"dropped frame with stamp {stamp} ns: triangulation failed: {err}. Check the "
            f"camera matrices (two distinct centres, rank 3) and the matches' shape",
        ) from err


def _triangulate_views_frame(
    frame: Frame[Any], xs: NDArray[np.float64], config: PipelineConfig
) -> Triangulation:
    """``triangulate_views`` for a frame of V >= 3 cameras, its ValueError a FrameError."""
    sigma = config.pixel_sigma if config.publish_covariance else None
    try:
        return triangulate_views(
            np.stack(frame.projections), xs, method=cast(Any, config.method), sigma_px=sigma
        )
    except ValueError as err:
        stamp = frame.stamp_ns
        raise FrameError(
            Problem.TRIANGULATION_FAILED,
            stamp,
            f"dropped frame with stamp {stamp} ns: triangulation failed: {err}. Check the "
            f"camera matrices (rank 3) and the matches' shape",
        ) from err


def _finite_rows(x: NDArray[np.floating]) -> NDArray[np.bool_]:
    """Rows of an (N, 2) array whose two entries are finite, shape (N,)."""
    if x.ndim != 2 or x.shape[1] != 2:
        return np.asarray(np.isfinite(x).all(axis=-1), dtype=bool).reshape(-1)
    finite: NDArray[np.bool_] = np.isfinite(x[:, 0]) & np.isfinite(x[:, 1])
    return finite
