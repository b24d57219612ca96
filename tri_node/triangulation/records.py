"""The core's fast path into output records: the one seam the pipeline uses besides ``triangulate``.

A frame of the usual kind (Polynomial method, no covariance, no parallax filter) is triangulated
straight into the records of the output cloud: ``x, y, z, reprojection_error`` as float32 at
offsets 0, 4, 8 and 12, the values :func:`~tri_node.triangulation.triangulate` gives, without
its result object. The compiled kernel does it, on this thread (:func:`triangulate_records`) or
on a worker thread while the caller goes on (:func:`start_records`, then
:meth:`RecordsJob.wait`). Where the kernel is off or any row needs the general path, the answer
is False and the caller runs :func:`~tri_node.triangulation.triangulate` instead, which is what
the records would have held.

The switches for the kernel (:func:`kernel_enabled`, :func:`use_kernel`, :func:`use_threads`,
:func:`default_threads`), the frame statistic the pipeline reports (:func:`sample_median`) and
the count of matches the fast path certifies (:func:`certified_rows`, for ``tri_node bench
fallback``) are here too, so that nothing outside the core reaches its private modules.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _accel, _core, _polynomial
from ._accel import Carry, Median, RecordsJob, carry_plan, default_threads, use_kernel, use_threads
from ._validate import as_fundamental, as_point_pair

__all__ = [
    "RECORD_FIELDS",
    "Carry",
    "Median",
    "RecordsJob",
    "RecordsRequest",
    "carry_plan",
    "certified_rows",
    "default_threads",
    "kernel_enabled",
    "median",
    "sample_median",
    "start_records",
    "triangulate_records",
    "use_kernel",
    "use_threads",
]

#: The fields the kernel writes, float32 at offsets 0, 4, 8 and 12 of each output record.
RECORD_FIELDS: tuple[str, ...] = ("x", "y", "z", "reprojection_error")


@dataclass(slots=True)  # not frozen: a frozen dataclass's __init__ costs ~1.5 µs a frame more
class RecordsRequest:
    """One frame for :func:`triangulate_records` or :func:`start_records`.

    Attributes
    ----------
    P0, P1 : array_like, shape (3, 4)
        Camera matrices of images 0 and 1.
    x0, x1 : ndarray, shape (N, 2)
        Matched pixels, float64 or float32, N >= 1. Rows may lie apart, as in a view of a
        message's ``u0, v0`` fields; float32 is read as float64 (exactly); any other layout is
        copied.
    out : structured ndarray, shape (N,)
        C-contiguous records with :data:`RECORD_FIELDS` float32 at offsets 0, 4, 8 and 12.
    error : ndarray, shape (N,)
        float64, C-contiguous: receives the reprojection errors (RMS pixels).
    carry : (ndarray of uint8, shape (N, S); ndarray of int64, shape (K, 3)), optional
        The input records as bytes and the copies (source offset, output offset, size) that
        move carried fields into ``out`` (see :func:`carry_plan`).
    median : (int, ndarray of float64, shape (1,)), optional
        ``(max_sample, into)``: the kernel writes :func:`sample_median` of the errors into
        ``into[0]`` when every row is done.
    error32 : ndarray of float32, shape (N,), optional
        Receives the errors as packed float32 too.
    """

    P0: ArrayLike
    P1: ArrayLike
    x0: NDArray[np.floating[Any]]
    x1: NDArray[np.floating[Any]]
    out: NDArray[np.void]
    error: NDArray[np.float64]
    carry: Carry | None = None
    median: Median | None = None
    error32: NDArray[np.float32] | None = None


def kernel_enabled() -> bool:
    """Tell whether the compiled kernel is built and switched on (``TRI_NODE_KERNEL``).

    Returns
    -------
    bool
        False without a C compiler at install time, with ``TRI_NODE_KERNEL=0``, or inside
        ``use_kernel(False)``.

    Examples
    --------
    >>> from tri_node.triangulation.records import kernel_enabled, use_kernel
    >>> with use_kernel(False):
    ...     kernel_enabled()
    False
    """
    return _accel.enabled()


def triangulate_records(request: RecordsRequest) -> bool:
    """Triangulate a frame straight into its output records, when it is the usual kind.

    With the compiled kernel, if every match is a plausible pixel pair that the certified
    Polynomial fast path finishes (section 4, eq. 7) and whose point lies in front of both
    cameras, ``out["x"]``, ``["y"]``, ``["z"]`` and ``["reprojection_error"]`` receive exactly
    what ``triangulate(P0, P1, x0, x1)`` gives as ``points`` and ``reprojection_error``, cast to
    float32, and ``error`` the float64 errors. Large frames are split over the kernel's threads.

    Parameters
    ----------
    request : RecordsRequest
        The cameras, pixels and output arrays.

    Returns
    -------
    bool
        True if the frame was done this way (then every error is finite); False, with nothing
        promised about ``out`` and ``error``, when any row needs the general path or has a
        non-finite error, when the kernel is off, or for cameras that ``triangulate`` would
        reject or that share a centre.

    Examples
    --------
    >>> import numpy as np
    >>> from tri_node.triangulation.records import (
    ...     RECORD_FIELDS, RecordsRequest, kernel_enabled, triangulate_records)
    >>> P0 = np.hstack([np.eye(3), np.zeros((3, 1))])           # camera 0 at the origin
    >>> P1 = np.hstack([np.eye(3), [[-1.0], [0.0], [0.0]]])     # camera 1 at x = 1
    >>> x0, x1 = np.array([[0.1, 0.2]]), np.array([[-0.1, 0.2]])  # the point (0.5, 1, 5)
    >>> out = np.zeros(1, dtype=[(name, np.float32) for name in RECORD_FIELDS])
    >>> done = triangulate_records(RecordsRequest(P0, P1, x0, x1, out, np.empty(1)))
    >>> done == kernel_enabled()
    True
    >>> [round(float(out[name][0]), 4) for name in ("x", "y", "z")] if done else [0.5, 1.0, 5.0]
    [0.5, 1.0, 5.0]
    """
    frame = _core.kernel_frame(request.P0, request.P1, request.x0, request.x1)
    if frame is None:
        return False
    return _accel.records(frame, request.out, request.error, _core.MAX_PIXEL, **_options(request))


def start_records(request: RecordsRequest) -> RecordsJob | None:
    """Start :func:`triangulate_records` on a worker thread; the caller goes on meanwhile.

    The conditioning (epipoles) is done here; the rows run on one thread of the kernel's pool,
    without the GIL. Jobs run one after the other in the order they were started; where no
    thread can be started, or the kernel is kept on one thread (``TRI_NODE_THREADS=1``,
    :func:`use_threads`), the job runs at once, here.

    Parameters
    ----------
    request : RecordsRequest
        The cameras, pixels and output arrays. Do not touch ``out`` or ``error`` before
        ``wait()``.

    Returns
    -------
    RecordsJob or None
        None where :func:`triangulate_records` would return False before looking at any row
        (kernel off, cameras rejected or sharing a centre, bad shapes); else a job whose
        ``wait()`` returns what :func:`triangulate_records` would have returned, with the same
        bits in ``out`` and ``error``.

    Examples
    --------
    >>> import numpy as np
    >>> from tri_node.triangulation.records import RECORD_FIELDS, RecordsRequest, start_records
    >>> P0 = np.hstack([np.eye(3), np.zeros((3, 1))])
    >>> P1 = np.hstack([np.eye(3), [[-1.0], [0.0], [0.0]]])
    >>> out = np.zeros(1, dtype=[(name, np.float32) for name in RECORD_FIELDS])
    >>> x0, x1 = np.array([[0.1, 0.2]]), np.array([[-0.1, 0.2]])
    >>> job = start_records(RecordsRequest(P0, P1, x0, x1, out, np.empty(1)))
    >>> done = job is not None and job.wait()  # out is filled only after wait()
    >>> round(float(out["z"][0]), 4) if done else 5.0
    5.0
    """
    frame = _core.kernel_frame(request.P0, request.P1, request.x0, request.x1)
    if frame is None:
        return None
    return _accel.records_start(
        frame, request.out, request.error, _core.MAX_PIXEL, **_options(request)
    )


def _options(request: RecordsRequest) -> dict[str, Any]:
    """Return the optional outputs of ``request`` as the kernel's wrappers take them."""
    return {"carry": request.carry, "median": request.median, "error32": request.error32}


def sample_median(values: NDArray[np.floating[Any]], max_sample: int) -> float:
    """Median of an even sample of at most ``max_sample`` values, as the pipeline reports it.

    ``np.median(values[::step])`` with ``step = ceil(N / max_sample)`` when N > max_sample, else
    of all values: the compiled kernel's selection for float64, numpy's partition otherwise
    (the same number).

    Parameters
    ----------
    values : ndarray, shape (N,)
        Non-negative values or NaN, such as reprojection errors (pixels).
    max_sample : int
        Largest sample, >= 1.

    Returns
    -------
    float
        NaN for no values or a NaN in the sample.

    Examples
    --------
    >>> import numpy as np
    >>> from tri_node.triangulation.records import sample_median
    >>> sample_median(np.array([3.0, 1.0, 2.0, 10.0]), 1024)
    2.5
    >>> sample_median(np.arange(10.0), 5)  # the sample is 0, 2, 4, 6, 8
    4.0
    """
    if _accel.enabled() and values.dtype == np.float64:
        return _accel.sample_median(np.asarray(values, dtype=np.float64), int(max_sample))
    if values.size > max_sample:
        values = values[:: -(-values.size // max_sample)]
    return median(values)


def median(values: NDArray[np.floating[Any]], *, overwrite: bool = False) -> float:
    """``np.median`` of a 1-D array (NaN if it is empty or holds a NaN), with one partition.

    numpy partitions once per requested index, and a second partition of a large array costs
    several times the first; the lower middle of an even count is the maximum of the lower half.

    Parameters
    ----------
    values : ndarray, shape (N,)
        Real values.
    overwrite : bool, optional
        Partition a writable ``values`` in place (its order is lost), sparing the copy of a
        large array.

    Returns
    -------
    float
        The median, computed in the dtype of ``values``.

    Examples
    --------
    >>> import numpy as np
    >>> from tri_node.triangulation.records import median
    >>> median(np.array([4.0, 1.0, 3.0, 2.0]))
    2.5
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


def certified_rows(
    F: ArrayLike, x0: ArrayLike, x1: ArrayLike
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Tell which matches the Polynomial method's certified fast path solves.

    The L2 correction (section 4) takes, for each match, the stationary point of the cost
    ``s(t)`` (eq. 7) that a few Newton steps reach and certifies it globally optimal with the
    bound ``s(t) >= t^2 / (1 + f^2 t^2)``; a match it cannot certify is solved from the full
    root set of the degree-6 polynomial instead, to the same answer, more slowly. This runs
    that correction as :func:`~tri_node.triangulation.correct_matches` does and reports, per
    match, which way it went.

    Parameters
    ----------
    F : array_like, shape (3, 3)
        Fundamental matrix with ``x1^T F x0 = 0``, rank 2; any scale and sign.
    x0, x1 : array_like, shape (N, 2)
        Measured pixels in images 0 and 1.

    Returns
    -------
    ok : ndarray of bool, shape (N,)
        Finite input and a defined optimum (False when both points sit on their epipoles).
    certified : ndarray of bool, shape (N,)
        The fast path's stationary point was proved global; False for the rows solved from the
        full root set, and for rows that are not ``ok``.

    Raises
    ------
    ValueError
        On wrong shapes, non-finite F or F not of rank 2.

    Examples
    --------
    >>> import numpy as np
    >>> from tri_node.triangulation import fundamental_from_projections
    >>> from tri_node.triangulation.records import certified_rows
    >>> K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    >>> P0 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    >>> P1 = K @ np.hstack([np.eye(3), [[-1.0], [0.0], [0.0]]])
    >>> F = fundamental_from_projections(P0, P1)
    >>> ok, certified = certified_rows(F, [[321.0, 240.0]], [[220.0, 241.0]])
    >>> ok.tolist(), certified.tolist()
    ([True], [True])
    """
    prepared = _polynomial.prepare_fundamental(as_fundamental(F))
    p0, p1 = as_point_pair(x0, x1)
    correction = _polynomial.correct(prepared, p0, p1)
    return correction.ok, correction.certified
