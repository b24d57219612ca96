"""The output of a frame: the point layout, :class:`FrameOutput` and :class:`FrameStats`.

An output point is packed, in native byte order: ``x, y, z, reprojection_error`` (FLOAT32 at
offsets 0, 4, 8, 12), the six covariance fields when ``publish_covariance`` is set, ``views``
(UINT8, the number of cameras that saw the point) for a rig of three or more cameras, then the
fields of the matches carried through (an ``id``, a score, ...).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from msg_adapters import SerializedCloud

from .config import Report

__all__ = [
    "COVARIANCE_FIELDS",
    "COVARIANCE_INDEX",
    "OUTPUT_FIELDS",
    "VIEWS_FIELD",
    "FrameOutput",
    "FrameStats",
    "output_dtype",
    "output_layout",
]

#: Fields every output cloud starts with, FLOAT32 at offsets 0, 4, 8, 12.
OUTPUT_FIELDS: tuple[str, ...] = ("x", "y", "z", "reprojection_error")
#: Covariance fields appended when ``publish_covariance`` is set (world units squared).
COVARIANCE_FIELDS: tuple[str, ...] = ("cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz")
#: Field of the number of cameras that saw each point (UINT8), for three or more cameras.
VIEWS_FIELD = "views"
#: The entry (row, column) of the 3x3 covariance that each of :data:`COVARIANCE_FIELDS` holds.
COVARIANCE_INDEX: tuple[tuple[int, int], ...] = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))

#: Output fields that hold finite values wherever a point is valid (never scanned for NaN).
_FINITE_FIELDS = frozenset(("x", "y", "z"))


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
        Matches with a NaN or infinite pixel coordinate (two cameras), or seen by fewer than
        two cameras (three or more: a NaN marks a camera that did not see the point).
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
    """The output of one frame, ready to be packed into a PointCloud2.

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
        With ``serialized=True`` (:func:`~tri_node.pipeline.process_frame`,
        :func:`~tri_node.pipeline.process_stream`): the output as a serialised
        ``sensor_msgs/PointCloud2`` (header from ``stamp_ns`` and ``frame_id``, ``is_dense``),
        whose records ``points`` views when the fast path wrote them in place (then nothing
        was copied to pack the message); else None.
    valid_errors : ndarray of float32, shape (n_valid,), or None
        With ``packed_errors=True`` (:func:`~tri_node.pipeline.process_stream`), for a frame
        the fast path did with every point valid and published:
        ``points["reprojection_error"]`` packed (the kernel wrote both), for a caller that
        keeps the errors; else None.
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


def output_dtype(
    extra: np.dtype[Any] | None = None, *, covariance: bool = False, views: bool = False
) -> tuple[np.dtype[np.void], tuple[str, ...]]:
    """Layout of an output point: packed, native byte order.

    Parameters
    ----------
    extra : numpy.dtype, optional
        Structured dtype of the carried-through fields of the matches.
    covariance : bool, optional
        Include the six FLOAT32 covariance fields ``cov_xx, cov_xy, cov_xz, cov_yy, cov_yz,
        cov_zz``.
    views : bool, optional
        Include the UINT8 field ``views`` (a rig of three or more cameras).

    Returns
    -------
    dtype : numpy.dtype
        ``x, y, z, reprojection_error`` (float32, offsets 0, 4, 8, 12), the covariance fields,
        ``views``, then the carried fields in their order (converted to native byte order).
    dropped : tuple of str
        Carried fields left out because their name is an output field's.
    """
    dtype, dropped, _ = output_layout(extra, covariance, views)
    return dtype, dropped


@lru_cache(maxsize=64)
def output_layout(
    extra: np.dtype[Any] | None, covariance: bool, views: bool = False
) -> tuple[np.dtype[np.void], tuple[str, ...], tuple[str, ...]]:
    """:func:`output_dtype`, cached per layout, and the floating-point fields to scan for NaN.

    Parameters
    ----------
    extra : numpy.dtype or None
        Structured dtype of the carried-through fields of the matches (hashable: the cache
        key).
    covariance : bool
        Include the covariance fields.
    views : bool, optional
        Include the ``views`` field.

    Returns
    -------
    dtype : numpy.dtype
        As :func:`output_dtype`.
    dropped : tuple of str
        As :func:`output_dtype`.
    scanned : tuple of str
        The floating-point fields of ``dtype`` that may hold a NaN for a valid point (all but
        x, y and z, which are finite there): those :func:`~tri_node.pipeline.process_frame`
        scans to set ``FrameOutput.is_dense``.

    Examples
    --------
    >>> import numpy as np
    >>> from tri_node.pipeline.output import output_layout
    >>> dtype, dropped, scanned = output_layout(np.dtype([("id", "<u4"), ("score", "<f4")]), False)
    >>> dtype.names, dropped, scanned
    (('x', 'y', 'z', 'reprojection_error', 'id', 'score'), (), ('reprojection_error', 'score'))
    """
    names = list(OUTPUT_FIELDS) + (list(COVARIANCE_FIELDS) if covariance else [])
    formats: list[Any] = [np.float32] * len(names)
    if views:
        names.append(VIEWS_FIELD)
        formats.append(np.uint8)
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
