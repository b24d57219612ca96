"""The summary of a replay (or of the demo), in memory that does not grow with the run.

:class:`EvaluationBuilder` takes a run's output clouds and ground truth one frame at a time
and keeps, however long the run: counts (exact), the frames still waiting for their partner
(at most ``window`` output clouds and ``window`` ground-truth clouds), and one
:class:`StreamingMedian` for each median of the summary (reprojection error, 3D error, depth
error). :meth:`EvaluationBuilder.summary` turns them into a :class:`Summary`. Clouds of three or
more cameras (with the ``views`` field) are also counted per number of cameras that saw each
point (:class:`ViewsGroup`).

A :class:`StreamingMedian` keeps its first ``exact_values`` values (default
:data:`EXACT_VALUES`) and gives their median exactly, as ``np.median`` does. Past that it
counts the values in a histogram whose bins split every octave ``[2**e, 2**(e+1))`` into
``2**13`` bins of equal width, for ``2**-126 <= x < 2**128``, with one bin for the zeros, one for
``(0, 2**-126)`` and one for ``[2**128, inf)``; the middle values (``np.median``'s one or two
order statistics) are found exactly in it, and each is estimated by the middle of its bin. The
estimate ``m`` of the median ``M`` of values below ``2**128`` then obeys::

    |m - M| <= 2**-14 * M + 2**-127        (2**-14 = 6.1e-5, :data:`RELATIVE_ERROR`)

and :class:`MedianEstimate` carries the bound of each estimate (half the width of the bins it
fell in; 0 when exact). The memory of a median is at most ``8 * exact_values`` bytes of values
and 8 bytes per bin over the octaves its values span (64 KiB an octave, under 16 MiB for all
255); its values are counted ``exact_values`` at a time, in a few vectorised passes.
"""

from __future__ import annotations

import copy
import math
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tri_node.triangulation.records import median

__all__ = [
    "EXACT_VALUES",
    "PENDING_FRAMES",
    "RELATIVE_ERROR",
    "EvaluationBuilder",
    "MedianEstimate",
    "StreamingMedian",
    "Summary",
    "ViewsGroup",
]

#: Values a :class:`StreamingMedian` keeps exactly before it counts them in its histogram.
EXACT_VALUES = 1 << 18
#: Output clouds (and, apart, ground-truth clouds) an :class:`EvaluationBuilder` keeps while
#: they wait for their partner of the same stamp.
PENDING_FRAMES = 64

#: Bits of the mantissa that select a bin within an octave: ``2**13`` bins per octave.
_BITS = 13
#: Bound of a histogram median relative to the exact one (half a bin's relative width).
RELATIVE_ERROR = 2.0 ** -(_BITS + 1)
_OCTAVE = 1 << _BITS
_SHIFT = 52 - _BITS
#: Bin keys are the top bits of a float64 (exponent and ``_BITS`` mantissa bits).
_FIRST = (1023 - 126) << _BITS  # the bin that starts at 2**-126 (float32's smallest normal)
_TINY = _FIRST - 1  # (0, 2**-126); zeros are counted apart
_HUGE = (1023 + 128) << _BITS  # [2**128, inf)
#: What turns the key of a float32's bits into that of the same value's float64 bits.
_F32_OFFSET = (1023 - 127) << _BITS
_SMALLEST = 2.0**-126
_LARGEST = 2.0**128


def _edge(key: int) -> float:
    """Lower edge of the bin ``key`` (a float64 whose top bits are ``key``)."""
    return float(np.array(key << _SHIFT, dtype=np.int64).view(np.float64))


@dataclass(frozen=True)
class MedianEstimate:
    """A median and how far from the exact one it can be.

    Attributes
    ----------
    value : float
        The median (NaN without values).
    bound : float
        ``|value - exact median| <= bound`` (the values' unit); 0 when ``value`` is exact.
    count : int
        Values the median is of (finite ones only).
    """

    value: float
    bound: float
    count: int

    @property
    def exact(self) -> bool:
        """Whether ``value`` is the exact median."""
        return self.bound == 0.0


class StreamingMedian:
    """The median of non-negative values added in batches, in bounded memory.

    Exact (``np.median`` of every value) up to ``exact_values`` values; past that, within
    ``RELATIVE_ERROR * median + 2**-127`` of it (see the module's description). NaN and
    infinite values are left out.

    Parameters
    ----------
    exact_values : int, optional
        Values kept exactly (>= 1); also the batch in which later values are counted.

    Examples
    --------
    >>> import numpy as np
    >>> from tri_node.bag.summary import StreamingMedian
    >>> values = StreamingMedian(exact_values=4)
    >>> values.add(np.array([3.0, 1.0, np.nan, 2.0]))
    >>> values.estimate().value, values.estimate().bound
    (2.0, 0.0)
    >>> values.add(np.arange(100.0))  # 103 values: the histogram's estimate of 48.0
    >>> got = values.estimate()
    >>> got.value, abs(got.value - 48.0) <= got.bound <= 48.0 * 2**-14
    (48.001953125, True)
    """

    def __init__(self, *, exact_values: int = EXACT_VALUES) -> None:
        if isinstance(exact_values, bool) or not isinstance(exact_values, int) or exact_values < 1:
            raise ValueError(f"exact_values must be an integer >= 1, got {exact_values!r}")
        self._limit = exact_values
        self._buffer: NDArray[np.floating[Any]] = np.empty(0, dtype=np.float32)
        self._held = 0  # values in the buffer
        self._binned = 0  # values counted in the histogram
        self._base = 0  # key of self._counts[0]
        self._counts: NDArray[np.int64] = np.zeros(0, dtype=np.int64)
        self._zeros = 0
        self._huge = 0.0  # the largest value counted in the bin [2**128, inf)

    @property
    def count(self) -> int:
        """Finite values added."""
        return self._held + self._binned

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays held (the buffer of values and the histogram)."""
        return int(self._buffer.nbytes + self._counts.nbytes)

    def add(self, values: NDArray[np.floating[Any]]) -> None:
        """Add a batch of values (read, not kept).

        Parameters
        ----------
        values : ndarray, shape (N,)
            Values >= 0 (e.g. errors in pixels or world units); NaN and inf are left out.

        Raises
        ------
        ValueError
            If ``values`` is not 1-D and real, or has a negative value.
        """
        v = np.asarray(values)
        if v.ndim != 1 or v.dtype.kind not in "fiu":
            raise ValueError(f"values must be a 1-D real array, got shape {v.shape} {v.dtype}")
        if v.dtype.kind != "f":
            v = v.astype(np.float64)
        n = v.shape[0]
        if n == 0:
            return
        if not (v.min() >= 0 and v.max() < np.inf):  # a NaN, an inf or a negative value
            v = v[np.isfinite(v)]
            n = v.shape[0]
            if n == 0:
                return
            if v.min() < 0:
                raise ValueError(f"values must be >= 0, got {float(v.min())!r}")
        if self._binned == 0 and self._held + n <= self._limit:
            self._append(v)
            return
        if self._held + n > self._limit:  # the buffer cannot take them: count what it holds
            self._bin(self._buffer[: self._held])
            self._held = 0
        if n > self._limit:
            self._bin(v)
        else:
            self._append(v)

    def estimate(self) -> MedianEstimate:
        """Return the median of every value added so far (nothing is changed).

        Returns
        -------
        MedianEstimate
            Exact (``bound == 0``) while at most ``exact_values`` values were added.
        """
        n = self.count
        if n == 0:
            return MedianEstimate(math.nan, 0.0, 0)
        if self._binned == 0:
            return MedianEstimate(median(self._buffer[: self._held].copy(), overwrite=True), 0.0, n)
        whole = self._merged()
        cumulative = np.cumsum(whole._counts)
        low, high = whole._at((n - 1) // 2, cumulative), whole._at(n // 2, cumulative)
        return MedianEstimate(0.5 * low[0] + 0.5 * high[0], 0.5 * low[1] + 0.5 * high[1], n)

    # ----------------------------------------------------------------------------------------

    def _append(self, v: NDArray[np.floating[Any]]) -> None:
        """Copy ``v`` into the buffer (which has room for it), widening its dtype if needed."""
        need = self._held + v.shape[0]
        dtype = self._buffer.dtype
        if v.dtype != dtype:
            widest = np.result_type(dtype, v.dtype) if self._held else v.dtype
            dtype = np.dtype(widest).newbyteorder("=")
        if need > self._buffer.shape[0] or dtype != self._buffer.dtype:
            size = min(max(need, 2 * self._buffer.shape[0], 1024), self._limit)
            grown = np.empty(size, dtype=dtype)
            grown[: self._held] = self._buffer[: self._held]
            self._buffer = grown
        self._buffer[self._held : need] = v
        self._held = need

    def _bin(self, values: NDArray[np.floating[Any]]) -> None:
        """Count finite values >= 0 in the histogram."""
        if values.shape[0] == 0:
            return
        # The key of a value: its float64 bits from the exponent to the _BITS-th bit of the
        # mantissa, monotone in the value for x >= 0 (-0 and zeros are counted apart). A
        # float32's bits give the same key, from its own exponent bias, for x >= 2**-126.
        small: NDArray[np.signedinteger[Any]]
        if values.dtype == np.float32:
            small = np.ascontiguousarray(values).view(np.int32) >> (23 - _BITS)
            offset = _F32_OFFSET
        else:
            small = np.ascontiguousarray(values, dtype=np.float64).view(np.int64) >> _SHIFT
            offset = 0
        lo, hi = int(small.min()) + offset, int(small.max()) + offset
        if lo < _TINY:
            np.maximum(small, _TINY - offset, out=small)
            lo, hi = _TINY, max(hi, _TINY)
        if hi > _HUGE:
            np.minimum(small, _HUGE - offset, out=small)
            lo, hi = min(lo, _HUGE), _HUGE
        self._cover(lo, hi)
        keys = np.subtract(small, lo - offset, dtype=np.intp)
        start = lo - self._base
        self._counts[start : start + hi - lo + 1] += np.bincount(keys, minlength=hi - lo + 1)
        if lo == _TINY:  # zeros went to the bin of (0, 2**-126): count them apart
            zeros = int(np.count_nonzero(values == 0.0))
            self._counts[_TINY - self._base] -= zeros
            self._zeros += zeros
        if hi == _HUGE:
            self._huge = max(self._huge, float(values.max()))
        self._binned += values.shape[0]

    def _cover(self, lo: int, hi: int) -> None:
        """Widen the histogram to hold the keys ``lo..hi`` (in whole octaves)."""
        start = lo - lo % _OCTAVE
        stop = min(hi - hi % _OCTAVE + _OCTAVE, _HUGE + 1)
        size = self._counts.shape[0]
        if size:
            if start >= self._base and stop <= self._base + size:
                return
            start, stop = min(start, self._base), max(stop, self._base + size)
        counts = np.zeros(stop - start, dtype=np.int64)
        counts[self._base - start : self._base - start + size] = self._counts
        self._base, self._counts = start, counts

    def _merged(self) -> StreamingMedian:
        """Return a copy with the buffered values counted in its histogram too."""
        whole = copy.copy(self)
        whole._counts = self._counts.copy()
        if self._held:
            whole._bin(self._buffer[: self._held])
        whole._held = 0
        return whole

    def _at(self, rank: int, cumulative: NDArray[np.int64]) -> tuple[float, float]:
        """Estimate of the value of 0-based ``rank`` in sorted order, and its bound."""
        if rank < self._zeros:
            return 0.0, 0.0
        key = self._base + int(np.searchsorted(cumulative, rank - self._zeros, side="right"))
        if key == _TINY:
            return 0.5 * _SMALLEST, 0.5 * _SMALLEST
        if key >= _HUGE:
            return _LARGEST + 0.5 * (self._huge - _LARGEST), 0.5 * (self._huge - _LARGEST)
        lo, hi = _edge(key), _edge(key + 1)
        return lo + 0.5 * (hi - lo), 0.5 * (hi - lo)


# --------------------------------------------------------------------------------------------
# The summary
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ViewsGroup:
    """The points seen by one number of cameras (clouds of three or more cameras).

    Attributes
    ----------
    views : int
        Number of cameras that saw each of these points.
    points : int
        Points published with that number.
    valid : int
        Of those, the valid ones.
    compared : int
        Of those, the ones compared with their ground truth.
    median_error_3d : float
        Their median distance to the ground truth (world units); NaN when none was compared.
    error_3d_bound : float
        How far that median can be from the exact one (0 when exact).
    """

    views: int
    points: int
    valid: int
    compared: int = 0
    median_error_3d: float = math.nan
    error_3d_bound: float = 0.0


@dataclass(frozen=True)
class Summary:
    """What a replay (or the demo) produced.

    Attributes
    ----------
    frames : int
        Clouds produced.
    matches : int
        Matches in those frames.
    points : int
        Points published (``matches`` unless invalid points are dropped).
    valid : int
        Valid points (finite, in front of both cameras, within the thresholds).
    median_reprojection_error : float
        Median RMS reprojection error of the valid points (pixels); NaN without valid points.
    compared : int
        Points compared with the ground-truth point of the same ``id`` and stamp, both
        positions finite (0 without ground truth).
    median_error_3d : float
        Median distance to the ground-truth point (world units, metres for real data); NaN
        when nothing was compared.
    median_depth_error : float
        Median ``|z - z_true|`` (world units); NaN when nothing was compared.
    problems : dict of str to int
        How often each problem (:class:`tri_node.pipeline.Problem`) dropped or flagged
        something.
    reprojection_error_bound, error_3d_bound, depth_error_bound : float
        How far each median can be from the exact one (its unit); 0 when it is exact (see
        :class:`StreamingMedian`).
    by_views : tuple of ViewsGroup
        For clouds of three or more cameras, the points by number of cameras that saw them,
        fewest first; empty for a stereo pair.
    """

    frames: int
    matches: int
    points: int
    valid: int
    median_reprojection_error: float
    compared: int
    median_error_3d: float
    median_depth_error: float
    problems: dict[str, int] = field(default_factory=dict)
    reprojection_error_bound: float = 0.0
    error_3d_bound: float = 0.0
    depth_error_bound: float = 0.0
    by_views: tuple[ViewsGroup, ...] = ()

    @property
    def valid_fraction(self) -> float:
        """Valid points per match (NaN without matches)."""
        return self.valid / self.matches if self.matches else math.nan

    def lines(self, *, unit: str = "world units", scale: float = 1.0) -> list[str]:
        """Return the summary as aligned text lines, for a terminal.

        A median that is an estimate says so (``(estimate, ±bound unit)``) only where the
        printed value could be more than one unit of its last digit away from the exact one.

        Parameters
        ----------
        unit : str, optional
            Name of the unit the 3D errors are printed in.
        scale : float, optional
            Errors are multiplied by this first (e.g. 1000 for metres to ``mm``).
        """
        reprojection = self.median_reprojection_error
        reprojection_note = _note(self.reprojection_error_bound, 1e-3, "px")
        out = [
            f"  frames                       {self.frames}",
            f"  points                       {self.points} (from {self.matches} matches)",
            f"  valid fraction               {self.valid_fraction:.3f}",
            f"  median reprojection error    {reprojection:.3f} px{reprojection_note}",
        ]
        if self.compared:
            e3, ez = self.median_error_3d * scale, self.median_depth_error * scale
            e3_bound, ez_bound = self.error_3d_bound * scale, self.depth_error_bound * scale
            e3_note = _note(e3_bound, _unit_4g(e3, e3_bound), unit)
            ez_note = _note(ez_bound, _unit_4g(ez, ez_bound), unit)
            out += [
                f"  median 3D error vs truth     {e3:.4g} {unit}{e3_note} "
                f"({self.compared} points with ground truth)",
                f"  median depth error vs truth  {ez:.4g} {unit}{ez_note}",
            ]
        else:
            out.append("  ground truth                 none in the bag")
        for group in self.by_views:
            label = f"seen by {group.views} camera{'' if group.views == 1 else 's'}"
            line = f"  {label:<29}{group.points} points, {group.valid} valid"
            if group.compared:
                e3, bound = group.median_error_3d * scale, group.error_3d_bound * scale
                note = _note(bound, _unit_4g(e3, bound), unit)
                line += f", median 3D error {e3:.4g} {unit}{note} ({group.compared} compared)"
            out.append(line)
        for name, count in sorted(self.problems.items()):
            out.append(f"  problem {name:<21}{count}")
        return out


def _unit_4g(value: float, bound: float) -> float:
    """Return the last digit's unit of ``f"{x:.4g}"`` for the least ``x`` within ``bound``."""
    low = abs(value) - bound
    if not low > 0.0:
        return 0.0
    return 10.0 ** (math.floor(math.log10(low)) - 3)


def _note(bound: float, last_digit: float, unit: str) -> str:
    """`` (estimate, ±bound unit)`` where ``bound`` reaches the unit of the last digit."""
    if bound == 0.0 or bound < last_digit:
        return ""
    return f" (estimate, ±{bound:.2g} {unit})"


# --------------------------------------------------------------------------------------------
# The evaluation
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Truth:
    """Ground truth of one frame, ready to be looked up by ``id``."""

    x: NDArray[Any]
    y: NDArray[Any]
    z: NDArray[Any]
    #: The ids in increasing order.
    ids: NDArray[Any]
    #: Row of each of ``ids`` (None: the ids were strictly increasing as given).
    order: NDArray[np.intp] | None

    @classmethod
    def of(cls, points: NDArray[np.void]) -> _Truth:
        """Take views of ``points`` (fields ``x, y, z, id``), sorted by ``id`` if need be."""
        ids = points["id"]
        if ids.shape[0] < 2 or bool((ids[1:] > ids[:-1]).all()):
            return cls(points["x"], points["y"], points["z"], ids, None)
        order = np.argsort(ids, kind="stable")
        return cls(points["x"], points["y"], points["z"], ids[order], order)

    def compact(self) -> _Truth:
        """Return a copy that holds only its own arrays (not the message they came from)."""
        return _Truth(
            np.array(self.x),
            np.array(self.y),
            np.array(self.z),
            np.array(self.ids),
            self.order,
        )

    @property
    def nbytes(self) -> int:
        arrays = (self.x, self.y, self.z, self.ids, self.order)
        return sum(int(a.nbytes) for a in arrays if a is not None)


_TRUTH_FIELDS = ("x", "y", "z", "id")
#: The output field with the number of cameras that saw each point (three or more cameras).
_VIEWS = "views"


class EvaluationBuilder:
    """Accumulate output clouds and ground truth into a :class:`Summary`, in bounded memory.

    Every cloud added counts in the frames, points and reprojection errors when it is added.
    Output points and ground truth are matched by stamp and ``id`` (the matches' ``id`` field
    that the pipeline carries into the output); either may come first: a cloud whose partner
    has not come yet waits, the ground truth of a stamp replacing a waiting one of that stamp.
    At most ``window`` output clouds wait (their points with a finite position, 16 bytes a
    point), and at most ``window`` ground-truth clouds: past that the oldest is given up, and an
    output given up, or one whose ground truth never comes, is simply not compared (nor is a
    ground truth that no output matched); a ground truth meets the first output of its stamp.

    Parameters
    ----------
    compare : bool, optional
        Compare with ground truth (the default). Without it ground truth is ignored and each
        cloud costs only its counts and the reprojection errors of its valid points.
    window : int, optional
        Clouds of each kind that may wait for their partner (>= 1).
    exact_values : int, optional
        Values each median keeps exactly (see :class:`StreamingMedian`).
    """

    def __init__(
        self,
        *,
        compare: bool = True,
        window: int = PENDING_FRAMES,
        exact_values: int = EXACT_VALUES,
    ) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window must be an integer >= 1, got {window!r}")
        self._compare = compare
        self._window = window
        self._reprojection = StreamingMedian(exact_values=exact_values)
        self._error_3d = StreamingMedian(exact_values=exact_values)
        self._depth_error = StreamingMedian(exact_values=exact_values)
        self._frames = self._matches = self._points = self._valid = 0
        self._truth: OrderedDict[int, _Truth] = OrderedDict()
        self._outputs: OrderedDict[int, list[NDArray[np.void]]] = OrderedDict()
        self._waiting_outputs = 0
        self._problems: Counter[str] = Counter()
        self._exact_values = exact_values
        #: Per number of cameras: points, valid points (index = views), and the 3D errors.
        self._views_points: NDArray[np.int64] = np.zeros(0, dtype=np.int64)
        self._views_valid: NDArray[np.int64] = np.zeros(0, dtype=np.int64)
        self._views_error: dict[int, StreamingMedian] = {}

    def add_output(
        self,
        stamp: int,
        points: NDArray[np.void],
        *,
        n_matches: int,
        valid: NDArray[np.bool_] | None = None,
        valid_errors: NDArray[np.floating[Any]] | None = None,
    ) -> None:
        """Add one output cloud (read, not kept: what waits for ground truth is a copy).

        Parameters
        ----------
        stamp : int
            Its stamp (nanoseconds).
        points : structured ndarray, shape (M,)
            Fields ``x, y, z, reprojection_error`` (NaN where invalid) and, to compare with
            ground truth, ``id``.
        n_matches : int
            Matches of the frame (>= M).
        valid : ndarray of bool, shape (M,), optional
            Which points are valid, if known (``FrameOutput.valid``); else a point is valid
            where x, y and z are finite.
        valid_errors : ndarray, shape (n_valid,), optional
            ``points["reprojection_error"][valid]`` if the caller has it packed
            (``FrameOutput.valid_errors``).
        """
        names = points.dtype.names or ()
        if valid is None:
            valid = np.isfinite(points["x"]) & np.isfinite(points["y"]) & np.isfinite(points["z"])
        n_valid = int(np.count_nonzero(valid))
        if valid_errors is not None and valid_errors.shape == (n_valid,):
            errors = valid_errors
        else:
            error = points["reprojection_error"]
            errors = error if n_valid == valid.shape[0] else error[valid]
        self._reprojection.add(errors)
        self._frames += 1
        self._matches += int(n_matches)
        self._points += int(points.shape[0])
        self._valid += n_valid
        if _VIEWS in names:
            self._count_views(points[_VIEWS], valid)
        if not (self._compare and "id" in names):
            return
        stamp = int(stamp)
        truth = self._truth.pop(stamp, None)
        if truth is not None:
            self._evaluate(points, truth)
            return
        finite = np.isfinite(points["x"]) & np.isfinite(points["y"]) & np.isfinite(points["z"])
        every = bool(finite.all())
        kept = _TRUTH_FIELDS + ((_VIEWS,) if _VIEWS in names else ())
        layout = [(n, points.dtype[n].newbyteorder("=")) for n in kept]
        columns = np.empty(points.shape[0] if every else int(np.count_nonzero(finite)), layout)
        for name in kept:
            columns[name] = points[name] if every else points[name][finite]
        self._outputs.setdefault(stamp, []).append(columns)
        self._outputs.move_to_end(stamp)
        self._waiting_outputs += 1
        while self._waiting_outputs > self._window:  # the oldest never met its ground truth
            _, dropped = self._outputs.popitem(last=False)
            self._waiting_outputs -= len(dropped)

    def add_ground_truth(self, stamp: int, points: NDArray[np.void]) -> None:
        """Add the ground truth of one frame (read; kept, as a copy, only while it waits).

        Parameters
        ----------
        stamp : int
            Stamp of the frame (nanoseconds).
        points : structured ndarray, shape (K,)
            True points (world units) with the ``id`` of their match: fields ``x, y, z, id``.

        Raises
        ------
        ValueError
            If a field is missing.
        """
        if not self._compare:
            return
        missing = [n for n in _TRUTH_FIELDS if n not in (points.dtype.names or ())]
        if missing:
            raise ValueError(f"ground truth needs the fields x, y, z, id; missing {missing}")
        stamp = int(stamp)
        truth = _Truth.of(points)
        waiting = self._outputs.pop(stamp, None)
        if waiting is not None:
            self._waiting_outputs -= len(waiting)
            for output in waiting:
                self._evaluate(output, truth)
            return
        self._truth[stamp] = truth.compact()
        self._truth.move_to_end(stamp)
        while len(self._truth) > self._window:  # the oldest never met its output
            self._truth.popitem(last=False)

    def _count_views(self, views: NDArray[Any], valid: NDArray[np.bool_]) -> None:
        """Count the points and valid points of a cloud by number of observing cameras."""
        counts = np.bincount(views.astype(np.intp), minlength=self._views_points.shape[0])
        good = np.bincount(views[valid].astype(np.intp), minlength=counts.shape[0])
        size = counts.shape[0]
        if self._views_points.shape[0] < size:
            self._views_points = np.pad(self._views_points, (0, size - self._views_points.shape[0]))
            self._views_valid = np.pad(self._views_valid, (0, size - self._views_valid.shape[0]))
        self._views_points[:size] += counts
        self._views_valid[: good.shape[0]] += good

    def note(self, problem: str) -> None:
        """Count one problem (a :class:`tri_node.pipeline.Problem` value)."""
        self._problems[str(problem)] += 1

    @property
    def frames(self) -> int:
        """Output clouds added so far."""
        return self._frames

    @property
    def waiting(self) -> tuple[int, int]:
        """Output clouds and ground-truth clouds waiting for their partner."""
        return self._waiting_outputs, len(self._truth)

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays held: the medians' and the waiting clouds'."""
        medians = (
            self._reprojection,
            self._error_3d,
            self._depth_error,
            *self._views_error.values(),
        )
        outputs = sum(int(c.nbytes) for waiting in self._outputs.values() for c in waiting)
        truth = sum(t.nbytes for t in self._truth.values())
        return sum(m.nbytes for m in medians) + outputs + truth

    def summary(self) -> Summary:
        """Build the summary of everything added so far (nothing is changed).

        Returns
        -------
        Summary
            Counts exact; each median exact or within its stated bound.
        """
        reprojection = self._reprojection.estimate()
        error_3d = self._error_3d.estimate()
        depth = self._depth_error.estimate()
        return Summary(
            frames=self._frames,
            matches=self._matches,
            points=self._points,
            valid=self._valid,
            median_reprojection_error=reprojection.value,
            compared=error_3d.count,
            median_error_3d=error_3d.value,
            median_depth_error=depth.value,
            problems=dict(self._problems),
            reprojection_error_bound=reprojection.bound,
            error_3d_bound=error_3d.bound,
            depth_error_bound=depth.bound,
            by_views=self._groups(),
        )

    def _groups(self) -> tuple[ViewsGroup, ...]:
        groups = []
        for k in np.flatnonzero(self._views_points):
            views = int(k)
            median_of = self._views_error.get(views)
            estimate = median_of.estimate() if median_of is not None else None
            groups.append(
                ViewsGroup(
                    views=views,
                    points=int(self._views_points[views]),
                    valid=int(self._views_valid[views]),
                    compared=0 if estimate is None else estimate.count,
                    median_error_3d=math.nan if estimate is None else estimate.value,
                    error_3d_bound=0.0 if estimate is None else estimate.bound,
                )
            )
        return tuple(groups)

    def _evaluate(self, points: NDArray[np.void], truth: _Truth) -> None:
        """Add the 3D and depth errors of the points of ``points`` found in ``truth``."""
        if truth.ids.shape[0] == 0:
            return
        x, y, z, ids = points["x"], points["y"], points["z"], points["id"]
        found = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
        if ids.shape == truth.ids.shape and truth.order is None and np.array_equal(ids, truth.ids):
            rows: NDArray[np.intp] | None = None  # the same points in the same order
        else:
            pos = np.searchsorted(truth.ids, ids)
            np.clip(pos, 0, truth.ids.shape[0] - 1, out=pos)
            found &= truth.ids[pos] == ids
            rows = pos if truth.order is None else truth.order[pos]
        pairs = ((x, truth.x), (y, truth.y), (z, truth.z))
        if rows is None and found.all():
            dx, dy, dz = (np.subtract(a, t, dtype=np.float64) for a, t in pairs)
        else:
            at = np.flatnonzero(found) if rows is None else rows[found]
            dx, dy, dz = (np.subtract(a[found], t[at], dtype=np.float64) for a, t in pairs)
        # The order of np.linalg.norm(axis=1): ((dx^2 + dy^2) + dz^2).
        error = np.sqrt(dx * dx + dy * dy + dz * dz)
        self._error_3d.add(error)
        self._depth_error.add(np.abs(dz))
        if _VIEWS in (points.dtype.names or ()):
            views = points[_VIEWS] if rows is None and found.all() else points[_VIEWS][found]
            for k in np.unique(views):
                median_of = self._views_error.get(int(k))
                if median_of is None:
                    median_of = StreamingMedian(exact_values=self._exact_values)
                    self._views_error[int(k)] = median_of
                median_of.add(error[views == k])
