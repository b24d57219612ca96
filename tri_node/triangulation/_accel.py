"""The compiled kernels of the core, when they were built, and the switch for them.

The extension ``_kernel`` (C sources in ``kernel/``) runs, row by row, the same IEEE operations
in the same order as the numpy code of the Polynomial method's certified fast path, Lindstrom's
two iterations, the ray intersection and the derived fields of a two-view result, so the rows it
finishes are bit-identical to numpy's (the tests compare both paths). Its N-view triangulation
(:func:`views`) runs the computation of ``_multiview.py`` row by row and agrees with numpy to
rounding; :func:`views_finish` computes the derived fields of its result (``valid`` and
``points`` bit for bit, the reprojection errors to rounding). Rows it cannot finish (no
certificate, a degenerate intersection) are flagged and solved by numpy. Without a C compiler
at install time the module is absent and numpy does everything.

``TRI_NODE_KERNEL=0`` in the environment, or :func:`use_kernel` (False), turns it off. Calls
over many rows split them over threads (the GIL is released); ``TRI_NODE_THREADS=1`` keeps
them on one core. The threads are a pool started on first use and kept (``kernel/pool.c``),
which also runs :func:`records_start` jobs, so that a caller can triangulate a frame while its
own Python code goes on.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
#: float64, or float32 that the kernel widens (pixels of a message).
Pixels = NDArray[np.floating[Any]]
#: Pixel types the kernels read in place (native byte order; float32 widened exactly).
PIXEL_TYPES = (np.dtype(np.float64), np.dtype(np.float32))

_module: ModuleType | None
try:
    from . import _kernel as _module
except ImportError:  # built without a C compiler
    _module = None

#: Row status returned by :func:`polynomial`.
DONE, UNUSABLE, FALLBACK = 0, 1, 2

_enabled = _module is not None and os.environ.get("TRI_NODE_KERNEL", "1") != "0"

#: Calls with at least this many rows split them over threads (below it, waking a pool thread
#: can cost more than it saves: on this project's 2-vCPU virtual machine a wake-up costs tens
#: of microseconds, see docs/BENCHMARKS.md).
PARALLEL_MIN_ROWS = 32768
#: The N-view kernel hands its rows out in blocks to whichever thread is free (a worker that
#: wakes late takes fewer), and its rows cost more: ``optimal`` splits calls from 512 rows
#: (about 0.1 ms of one thread's work on that machine), the DLT from 8,192 (at 2,000 rows two
#: threads made the node slower: ``tri_node bench node --cameras 3 --threads 2``).
VIEWS_OPTIMAL_PARALLEL_MIN_ROWS = 512
VIEWS_LINEAR_PARALLEL_MIN_ROWS = 8192


def default_threads() -> int:
    """Threads the kernels use when ``TRI_NODE_THREADS`` is not set: the usable cores, at most 4."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, 4))


def _thread_limit() -> int:
    """Threads the kernels may use: ``TRI_NODE_THREADS`` if set, else :func:`default_threads`."""
    text = os.environ.get("TRI_NODE_THREADS", "").strip()
    if text:
        try:
            return max(1, int(text))
        except ValueError:
            pass
    return default_threads()


_threads = _thread_limit()


def threads_for(n: int, min_rows: int = PARALLEL_MIN_ROWS) -> int:
    """Threads a kernel call over ``n`` rows uses (1 below ``min_rows``).

    Rows are independent and each is computed the same way whatever the split, so the result
    never depends on the number of threads.
    """
    return _threads if n >= min_rows else 1


@contextmanager
def use_threads(count: int) -> Iterator[None]:
    """Within the block, let the kernels use up to ``count`` threads (tests, benchmarks)."""
    global _threads
    before = _threads
    _threads = max(1, int(count))
    try:
        yield
    finally:
        _threads = before


def built() -> bool:
    """Tell whether the compiled module was built and imported."""
    return _module is not None


def enabled() -> bool:
    """Tell whether the core uses the compiled kernels now."""
    return _enabled


@contextmanager
def use_kernel(flag: bool) -> Iterator[None]:
    """Within the block, use the compiled kernels (True, if built) or numpy only (False)."""
    global _enabled
    before = _enabled
    _enabled = bool(flag) and _module is not None
    try:
        yield
    finally:
        _enabled = before


def polynomial(
    F: Array, e0: Array, e1: Array, P0: Array, P1: Array, x0: Array, x1: Array
) -> tuple[Array, NDArray[np.uint8]]:
    """Certified Polynomial fast path and ray intersection for every row.

    Parameters
    ----------
    F : ndarray, shape (3, 3)
        Prepared fundamental matrix (``x1^T F x0 = 0``, unit norm).
    e0, e1 : ndarray, shape (3,)
        Its conditioned unit epipoles.
    P0, P1 : ndarray, shape (3, 4)
        Cameras.
    x0, x1 : ndarray, shape (N, 2)
        Finite pixels.

    Returns
    -------
    X : ndarray, shape (N, 4)
        Homogeneous points (not normalised) where status is ``DONE``, NaN where ``UNUSABLE``
        (both points on their epipoles), unspecified where ``FALLBACK``.
    status : ndarray of uint8, shape (N,)
    """
    assert _module is not None
    n = x0.shape[0]
    X = np.empty((n, 4))
    status = np.empty(n, dtype=np.uint8)
    _module.polynomial(
        _c(F), _c(e0), _c(e1), _c(P0), _c(P1), _c(x0), _c(x1), X, status, threads_for(n)
    )
    return X, status


def lindstrom(
    F: Array, P0: Array, P1: Array, x0: Array, x1: Array
) -> tuple[Array, NDArray[np.uint8]]:
    """Lindstrom's two iterations, their stationarity test and the ray intersection.

    Parameters
    ----------
    F : ndarray, shape (3, 3)
        Prepared fundamental matrix (``x1^T F x0 = 0``, unit norm).
    P0, P1 : ndarray, shape (3, 4)
        Cameras.
    x0, x1 : ndarray, shape (N, 2)
        Finite pixels.

    Returns
    -------
    X : ndarray, shape (N, 4)
        Homogeneous points (not normalised) where status is ``DONE``, unspecified where
        ``FALLBACK`` (a row not stationary after two iterations, or x0 on its epipole: the
        numpy code solves those).
    status : ndarray of uint8, shape (N,)
    """
    assert _module is not None
    n = x0.shape[0]
    X = np.empty((n, 4))
    status = np.empty(n, dtype=np.uint8)
    _module.lindstrom(_c(F), _c(P0), _c(P1), _c(x0), _c(x1), X, status, threads_for(n))
    return X, status


def finish(
    P0: Array,
    P1: Array,
    facts: Array,
    x0: Array,
    x1: Array,
    X: Array,
    ok: NDArray[np.bool_],
    *,
    overwrite: bool = False,
) -> tuple[Array, NDArray[np.bool_], Array, Array, NDArray[np.bool_]]:
    """Compute the derived fields of a two-view result (see ``_result.build_two_view``).

    ``facts`` is ``_result.CameraFacts.packed`` of the two cameras (25 values: the derived
    fields' and the validity tests' constants); ``valid`` applies ``_validity.determined``.

    Returns ``(points_h, valid, points, reprojection_error, in_front)`` with the shapes of the
    :class:`~tri_node.triangulation.Triangulation` fields of the same names. With
    ``overwrite``, ``X`` (N, 4) itself is normalised into ``points_h`` when it is a writeable
    C-contiguous float64 array (the caller's own temporary), which saves an array per call.
    """
    assert _module is not None
    n = X.shape[0]
    source = X
    X = _c(X)
    # Only an array that owns its memory and was not converted: never a view into other data.
    in_place = overwrite and X is source and X.flags.writeable and X.flags.owndata
    unit = X if in_place else np.empty((n, 4))
    valid = np.empty(n, dtype=np.bool_)
    points = np.empty((n, 3))
    error = np.empty(n)
    in_front = np.empty(n, dtype=np.bool_)
    _module.finish(
        _c(P0),
        _c(P1),
        _c(facts),
        _c(x0),
        _c(x1),
        _c(X),
        np.ascontiguousarray(ok, dtype=np.bool_).view(np.uint8),
        unit,
        valid.view(np.uint8),
        points,
        error,
        in_front.view(np.uint8),
        threads_for(n),
    )
    return unit, valid, points, error, in_front


#: Row status returned by :func:`views` (kernel.h, VIEW_*).
VIEW_DONE, VIEW_NOT_CONVERGED, VIEW_UNUSABLE, VIEW_FALLBACK = 0, 1, 2, 3
#: Most cameras :func:`views` takes (kernel.h), as many as the pipeline takes; numpy solves
#: larger rigs.
VIEWS_MAX = 255
#: Room for at least this many further starts that :func:`views` leaves to the caller.
VIEWS_LEFT_MIN = 1024


def views(
    Ps: Array,
    centres: Array,
    xs: Array,
    F: Array,
    E: Array,
    pair_ok: NDArray[np.bool_],
    *,
    optimal: bool,
    max_pixel: float,
    dlt: Array | None = None,
) -> tuple[Array, NDArray[np.uint8], NDArray[np.int64]]:
    """Triangulate every row of ``xs`` from V views (the kernel of ``triangulate_views``).

    Parameters
    ----------
    Ps : ndarray, shape (V, 3, 4)
        Cameras, 2 <= V <= :data:`VIEWS_MAX`.
    centres : ndarray, shape (V, 4)
        Their unit centres.
    xs : ndarray, shape (V, N, 2)
        Pixels; a non-finite coordinate marks a view that did not observe the point.
    F, E : ndarray, shapes (K, 3, 3) and (K, 2, 3)
        For the K = V (V - 1) / 2 pairs ``(i, j)``, ``i < j`` in order: the prepared fundamental
        matrix (``x_j^T F x_i = 0``) and its conditioned epipoles (any values where not
        ``pair_ok``).
    pair_ok : ndarray of bool, shape (K,)
        The pair's centres are distinct.
    optimal : bool
        The optimal method (True) or the DLT (False).
    max_pixel : float
        A row with an observed coordinate beyond it is unusable.
    dlt : ndarray, shape (N, 4), optional
        The rows' DLT points, unit with ``X[3] >= 0``, taken instead of the kernel's own
        certified ones (an SVD's, for rows the certificate did not accept); a non-finite row
        is ``VIEW_FALLBACK``. Only with ``optimal``.

    Returns
    -------
    X : ndarray, shape (N, 4)
        Unit homogeneous points (NaN where unusable or the cost is not finite; unspecified
        where ``VIEW_FALLBACK``).
    status : ndarray of uint8, shape (N,)
        ``VIEW_DONE``, ``VIEW_NOT_CONVERGED``, ``VIEW_UNUSABLE`` or ``VIEW_FALLBACK`` (to be
        solved by the numpy code).
    left : ndarray of int64, shape (L, 2)
        ``(row, pair)`` of each further start of the outlier multi-start whose Polynomial point
        the fast path did not finish (``optimal`` only): the caller refines those rows from it
        too. A row whose starts did not fit in the :data:`VIEWS_LEFT_MIN` (or N) rows of room
        is ``VIEW_FALLBACK`` instead.
    """
    assert _module is not None
    n = xs.shape[1]
    X = np.empty((n, 4))
    status = np.empty(n, dtype=np.uint8)
    left = np.empty((max(n, VIEWS_LEFT_MIN) if optimal else 0, 2), dtype=np.int64)
    left_n = np.zeros(1, dtype=np.int64)
    _module.views(
        _c(Ps),
        _c(centres),
        _c(xs),
        _c(F),
        _c(E),
        np.ascontiguousarray(pair_ok, dtype=np.uint8),
        int(bool(optimal)),
        float(max_pixel),
        X,
        status,
        threads_for(
            n, VIEWS_OPTIMAL_PARALLEL_MIN_ROWS if optimal else VIEWS_LINEAR_PARALLEL_MIN_ROWS
        ),
        None if dlt is None else _c(dlt),
        left,
        left_n,
    )
    return X, status, left[: min(int(left_n[0]), left.shape[0])]


def refine_views(
    Ps: Array, xs: Array, observed: NDArray[np.bool_], X0: Array
) -> tuple[Array, NDArray[np.bool_]]:
    """Levenberg-Marquardt from the starts ``X0`` (the kernel of ``_multiview.refine``).

    Parameters
    ----------
    Ps : ndarray, shape (V, 3, 4)
        Cameras, 2 <= V <= :data:`VIEWS_MAX`.
    xs : ndarray, shape (V, N, 2)
        Pixels (ignored where not ``observed``).
    observed : ndarray of bool, shape (V, N)
        Which views saw each point.
    X0 : ndarray, shape (N, 4)
        Starting homogeneous points (any scale).

    Returns
    -------
    X : ndarray, shape (N, 4)
        Unit end points (the unit start where its cost is not finite).
    converged : ndarray of bool, shape (N,)
        As ``refine`` reports it.
    """
    assert _module is not None
    n = X0.shape[0]
    pixels = np.where(observed[..., None], xs, np.nan)
    X = np.empty((n, 4))
    converged = np.empty(n, dtype=np.uint8)
    cost = np.empty(n)
    _module.refine(
        _c(Ps),
        _c(pixels),
        _c(X0),
        X,
        converged,
        cost,
        threads_for(n, VIEWS_OPTIMAL_PARALLEL_MIN_ROWS),
    )
    return X, converged.view(np.bool_)


def views_finish(
    Ps: Array, facts: Array, xs: Array, X: Array, status: NDArray[np.uint8]
) -> tuple[Array, NDArray[np.bool_], Array, Array, NDArray[np.bool_]]:
    """Compute the derived fields of an N-view result (see ``_result.build_views``).

    ``facts`` is ``_result.CameraFacts.view_facts`` of the cameras ``Ps`` (V, 3, 4); ``xs``
    (V, N, 2) the pixels, ``X`` (N, 4) the solved points and ``status`` (N,) the
    :func:`views` status (a row is used unless it is ``VIEW_UNUSABLE`` or ``X`` is not
    finite). Returns ``(points_h, valid, points, reprojection_error, in_front)`` with the
    shapes of the :class:`~tri_node.triangulation.Triangulation` fields of the same names.
    """
    assert _module is not None
    n = X.shape[0]
    unit = np.empty((n, 4))
    valid = np.empty(n, dtype=np.bool_)
    points = np.empty((n, 3))
    error = np.empty(n)
    in_front = np.empty(n, dtype=np.bool_)
    _module.views_finish(
        _c(Ps),
        _c(facts),
        _c(xs),
        _c(X),
        np.ascontiguousarray(status, dtype=np.uint8),
        unit,
        valid.view(np.uint8),
        points,
        error,
        in_front.view(np.uint8),
        threads_for(n),
    )
    return unit, valid, points, error, in_front


def normalising(u: Pixels, v: Pixels, sample: int) -> tuple[float, float, float]:
    """``_polynomial._normalising`` of two float64 vectors of one length (any stride)."""
    assert _module is not None
    k, cu, cv = _module.normalising(
        np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64), int(sample)
    )
    return float(k), float(cu), float(cv)


def frames(
    u0: Pixels, v0: Pixels, u1: Pixels, v1: Pixels, sample: int
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """``_polynomial._quantised(*_polynomial._normalising(u, v))`` of both images in one call.

    ``u0, v0, u1, v1`` are float64 or float32 vectors of one length (any stride: columns of
    the (N, 2) pixel arrays); float32 values are widened exactly, so they give the frames of
    their float64 cast.
    """
    assert _module is not None
    f0, f1 = _module.frames(u0, v0, u1, v1, sample)
    return f0, f1


def image_frames(xs: Array, seen: NDArray[np.bool_], sample: int) -> Array:
    """:func:`frames` of every view's image, each from the rows that view saw.

    Parameters
    ----------
    xs : ndarray, shape (V, S, 2)
        Pixels of V views (float64).
    seen : ndarray of bool, shape (V, S)
        Which view saw which row (its pixels plausible).
    sample : int
        Rows (an even sample of those the view saw) that an image's frame is taken from at
        most; a view that saw no row gets the frame of the pixel (0, 0).

    Returns
    -------
    ndarray, shape (V, 3)
        The frame ``(k, cu, cv)`` of each image.
    """
    assert _module is not None
    V = xs.shape[0]
    out = np.empty((V, 3))
    _module.image_frames(_c(xs), np.ascontiguousarray(seen, dtype=np.uint8), V, int(sample), out)
    return out


#: Carried fields for :func:`records`: the (N, S) uint8 input records and the (K, 3) int64 plan.
Carry = tuple[NDArray[np.uint8], NDArray[np.int64]]
#: Median for :func:`records`: the sample size and the float64 array of one it is written to.
Median = tuple[int, Array]


@dataclass(frozen=True, slots=True)
class KernelFrame:
    """A frame as :func:`records` reads it: the prepared rig and the pixels.

    Attributes
    ----------
    F, e0, e1, P0, P1 : ndarray
        As for :func:`polynomial` (C-contiguous float64).
    facts : ndarray, shape (25,)
        The cameras' packed facts (``_result.CameraFacts.packed``), as for :func:`finish`.
    x0, x1 : ndarray, shape (N, 2)
        Pixels, float64 or float32, N >= 1: rows in order with each row's two values adjacent
        (strides ``(s, itemsize)``, ``s >= 2 itemsize``); rows that are not packed, aligned
        float64 are gathered per chunk (float32 widened exactly, so the same bits as for the
        float64 cast).
    """

    F: Array
    e0: Array
    e1: Array
    P0: Array
    P1: Array
    facts: Array
    x0: Pixels
    x1: Pixels

    def arguments(self) -> tuple[Any, ...]:
        """Return the compiled functions' first eight arguments, in their order."""
        return self.F, self.e0, self.e1, self.P0, self.P1, self.facts, self.x0, self.x1


def records(
    frame: KernelFrame,
    out: NDArray[np.void],
    error: Array,
    max_pixel: float,
    *,
    carry: Carry | None = None,
    median: Median | None = None,
    error32: NDArray[np.float32] | None = None,
) -> bool:
    """:func:`polynomial` and :func:`finish` in one pass, written into output records.

    Parameters
    ----------
    frame : KernelFrame
        The prepared rig and the pixels.
    out : structured ndarray, shape (N,)
        C-contiguous records whose first 16 bytes are ``x, y, z, reprojection_error``
        float32; only those bytes are written.
    error : ndarray, shape (N,)
        Receives the float64 reprojection errors.
    max_pixel : float
        Largest plausible coordinate magnitude (``_core.MAX_PIXEL``).
    carry : (src, plan), optional
        Fields to copy into each record of ``out`` with its points (see :func:`carry_plan`):
        ``src`` (N, S) uint8, the input records, and ``plan`` (K, 3) int64 triples
        ``(source offset, output offset, size)`` in bytes, outputs past the first 16.
    median : (sample, into), optional
        With every row done, ``into[0] = sample_median(error, sample)`` (``into``: float64,
        shape (1,)); untouched otherwise.
    error32 : ndarray, shape (N,), optional
        C-contiguous float32: receives the errors as the records hold them (packed), so that
        a caller that keeps them needs no gather from the records.

    Returns
    -------
    bool
        True when every row was plausible, finished on the certified fast path, in front of
        both cameras and with a finite error: then ``out`` holds exactly
        ``Triangulation.points`` and
        ``reprojection_error`` cast to float32, and ``error`` the latter. False otherwise
        (``out`` and ``error`` partly written): the caller takes the general path.
    """
    assert _module is not None
    n = frame.x0.shape[0]
    done = _module.records(
        *frame.arguments(), out, error, max_pixel, threads_for(n), *_extras(carry, median, error32)
    )
    return bool(done == n)


def _extras(
    carry: Carry | None, median: Median | None, error32: NDArray[np.float32] | None
) -> tuple[Any, Any, int, Any, Any]:
    src, plan = (None, None) if carry is None else carry
    sample, into = (0, None) if median is None else median
    return src, plan, sample, into, error32


def carry_plan(
    source: np.dtype[np.void], output: np.dtype[np.void], names: Sequence[str]
) -> NDArray[np.int64] | None:
    """Return the byte copies that move the fields ``names`` from ``source`` to ``output`` records.

    One ``(source offset, output offset, size)`` row per field, shape (K, 3), for
    :func:`records`; None if a field's type differs between the two (another byte order, say),
    which a byte copy would not convert.
    """
    rows = []
    for name in names:
        src_type, src_offset = source.fields[name][:2]  # type: ignore[index]
        out_type, out_offset = output.fields[name][:2]  # type: ignore[index]
        if src_type != out_type:
            return None
        rows.append((src_offset, out_offset, out_type.itemsize))
    return np.array(rows, dtype=np.int64).reshape(-1, 3)


class RecordsJob:
    """:func:`records` running on a worker thread (see :func:`records_start`).

    Holds the arrays until :meth:`wait`; a job that is dropped unwaited waits when it is freed.
    """

    def __init__(self, job: Any, n: int) -> None:  # the compiled RecordsJob, or rows done
        self._job = job
        self._n = n

    def wait(self) -> bool:
        """Block until the rows are done (the GIL released); then what :func:`records` returns."""
        done = self._job if isinstance(self._job, int) else self._job.wait()
        return bool(done == self._n)


def records_start(
    frame: KernelFrame,
    out: NDArray[np.void],
    error: Array,
    max_pixel: float,
    *,
    carry: Carry | None = None,
    median: Median | None = None,
    error32: NDArray[np.float32] | None = None,
) -> RecordsJob:
    """Start :func:`records` (same arguments) on a worker thread of the kernels' pool.

    The caller goes on (its Python code runs meanwhile on another core) and collects the answer
    with :meth:`RecordsJob.wait`; ``out`` and ``error`` must not be touched before that. Rows are
    computed as by :func:`records`, bit for bit. Jobs run one after the other in the order they
    were started; where no thread can be started, or the kernels are kept on one thread
    (``TRI_NODE_THREADS=1``, :func:`use_threads`), the job runs at once, here.
    """
    assert _module is not None
    extras = _extras(carry, median, error32)
    n = frame.x0.shape[0]
    if _threads <= 1:
        done = _module.records(*frame.arguments(), out, error, max_pixel, 1, *extras)
        return RecordsJob(done, n)
    job = _module.records_start(*frame.arguments(), out, error, max_pixel, 1, *extras)
    return RecordsJob(job, n)


def sample_median(values: Array, max_sample: int) -> float:
    """``np.median(values[::step])``, ``step = ceil(N / max_sample)`` when N > max_sample.

    NaN for no values or a NaN in the sample. ``values``: float64, shape (N,), non-negative or
    NaN (as reprojection errors are; the sign of a zero is not kept). One C call instead of
    numpy's partition, which costs more than the selection itself on a frame's thousand errors.
    """
    assert _module is not None
    return float(_module.sample_median(_c(values), int(max_sample)))


#: C-contiguous float64 view or copy of an array (a partial: no Python frame per call).
_c: Callable[[Array], Array] = partial(np.ascontiguousarray, dtype=np.float64)
