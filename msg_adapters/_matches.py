"""The matches schema: stereo correspondences carried in a ``sensor_msgs/PointCloud2``.

One point per match, ``height = 1``, fields ``u0, v0`` (pixel in the left image, camera 0) and
``u1, v1`` (pixel in the right image, camera 1), each FLOAT32 or FLOAT64 with count 1. A rig of
V > 2 cameras adds ``u2, v2, ..., u{V-1}, v{V-1}`` (:func:`match_fields`), NaN where a camera
did not see the point. Any further fields (an ``id``, a ``score``, ...) ride along untouched.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Final, TypeVar

import numpy as np
import numpy.typing as npt

from msg_adapters._point_cloud import (
    DEFAULT_MAX_BYTES,
    describe_field_dtype,
    pack_cloud,
    read_points,
)
from msg_adapters._protocols import PointCloud2Like
from msg_adapters.errors import MatchesError, PointCloudError

__all__ = ["MATCH_FIELDS", "Matches", "create_matches", "match_fields", "read_matches"]

CloudT = TypeVar("CloudT")

#: Names of the coordinate fields of two cameras, in the order they are written.
MATCH_FIELDS: Final = ("u0", "v0", "u1", "v1")


@functools.lru_cache(maxsize=16)
def match_fields(views: int = 2) -> tuple[str, ...]:
    """Return the coordinate fields of a matches cloud of ``views`` cameras, in order.

    Parameters
    ----------
    views : int, optional
        Number of cameras V >= 2.

    Returns
    -------
    tuple of str
        ``u0, v0, u1, v1, ..., u{V-1}, v{V-1}``.

    Raises
    ------
    MatchesError
        If ``views`` is not an integer >= 2.

    Examples
    --------
    >>> from msg_adapters import match_fields
    >>> match_fields(3)
    ('u0', 'v0', 'u1', 'v1', 'u2', 'v2')
    """
    if isinstance(views, bool) or not isinstance(views, int) or views < 2:
        raise MatchesError(f"views must be an integer >= 2, got {views!r}")
    return tuple(name for k in range(views) for name in (f"u{k}", f"v{k}"))


def _field_list(views: int) -> str:
    names = match_fields(views)
    return ", ".join(names) if views <= 3 else f"u0, v0, ..., {names[-2]}, {names[-1]}"


class Matches:
    """Stereo (or V-camera) correspondences read from a matches cloud.

    ``Matches(x0, x1, extra)`` holds the given arrays (``more`` the pixels of cameras 2, 3, ...
    for a rig of more than two); :func:`read_matches` builds one whose ``x0`` and ``x1`` are
    cast from the message when first read, so that a consumer that can read ``pixels`` (the
    triangulation kernel) never pays for the cast. Attributes are read-only.

    Attributes
    ----------
    x0 : ndarray, shape (N, 2), float64
        ``(u0, v0)``: pixels in image 0 (left camera).
    x1 : ndarray, shape (N, 2), float64
        ``(u1, v1)``: pixels in image 1 (right camera).
    extra : ndarray, shape (N,), structured dtype
        Every other field of the cloud, names and dtypes preserved (a dtype with no fields if
        there are none); a read-only view on the message buffer.
    pixels : ndarray, shape (N, 2 V), float32 or float64, or None
        ``u0, v0, u1, v1`` (and so on for V > 2 cameras) as a read-only view on the message
        buffer (rows ``point_step`` bytes apart) when the cloud stores them side by side in one
        native-order type, the usual layout; else None. ``x0`` and ``x1`` hold the same values
        as float64.
    views : int
        Number of cameras V (2 unless the cloud was read with ``views``).
    xs : ndarray, shape (V, N, 2), float64
        The pixels of every camera (``x0``, ``x1``, then those of cameras 2, 3, ...), NaN where
        a camera did not see the point.

    Examples
    --------
    Two matches with an ``id`` field, packed and read back:

    >>> import numpy as np
    >>> from rosbags.typesys import Stores, get_typestore
    >>> from msg_adapters import create_matches, read_matches
    >>> types = get_typestore(Stores.ROS2_JAZZY).types
    >>> header = types["std_msgs/msg/Header"](
    ...     stamp=types["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="left")
    >>> ids = np.array([(7,), (9,)], dtype=[("id", "u4")])
    >>> msg = create_matches(header, [[320, 240], [445, 302.5]], [[220, 240], [320, 302.5]],
    ...                      ids, msg_class=types["sensor_msgs/msg/PointCloud2"],
    ...                      field_class=types["sensor_msgs/msg/PointField"])
    >>> matches = read_matches(msg)
    >>> matches
    Matches(N=2, extra fields ['id'])
    >>> matches.x1.tolist(), matches.extra["id"].tolist()
    ([[220.0, 240.0], [320.0, 302.5]], [7, 9])
    >>> matches.pixels.shape, str(matches.pixels.dtype)  # u0, v0, u1, v1 in the message
    ((2, 4), 'float32')
    """

    __slots__ = ("_extra", "_more", "_pixels", "_views", "_x0", "_x1", "_xs")

    def __init__(
        self,
        x0: npt.NDArray[np.float64],
        x1: npt.NDArray[np.float64],
        extra: npt.NDArray[np.void],
        *,
        more: Sequence[npt.NDArray[np.float64]] = (),
    ) -> None:
        self._x0: npt.NDArray[np.float64] | None = x0
        self._x1: npt.NDArray[np.float64] | None = x1
        self._pixels: npt.NDArray[np.floating[Any]] | None = None
        self._extra = extra
        self._more: tuple[npt.NDArray[np.float64], ...] | None = tuple(more)
        self._views = 2 + len(self._more)
        self._xs: npt.NDArray[np.float64] | None = None

    @classmethod
    def _from_pixels(
        cls, pixels: npt.NDArray[np.floating[Any]], extra: npt.NDArray[np.void]
    ) -> Matches:
        """Build Matches that view the (N, 2 V) ``pixels``; x0, x1, ... are cast on first use."""
        matches = cls.__new__(cls)
        matches._x0 = matches._x1 = None
        matches._pixels = pixels
        matches._extra = extra
        matches._views = pixels.shape[1] // 2
        matches._more = () if matches._views == 2 else None
        matches._xs = None
        return matches

    @classmethod
    def _from_views(cls, xs: npt.NDArray[np.float64], extra: npt.NDArray[np.void]) -> Matches:
        """Build Matches of the (V, N, 2) float64 ``xs``."""
        matches = cls(xs[0], xs[1], extra, more=tuple(xs[2:]))
        matches._xs = xs
        return matches

    def _cast(self) -> None:
        assert self._pixels is not None
        if self._views > 2:
            xs = self.xs
            self._x0, self._x1, self._more = xs[0], xs[1], tuple(xs[2:])
            return
        # Column by column: one cast of the (N, 4) view has an inner loop of 4 and is slower.
        x0 = np.empty((self._pixels.shape[0], 2), dtype=np.float64)
        x1 = np.empty_like(x0)
        x0[:, 0], x0[:, 1] = self._pixels[:, 0], self._pixels[:, 1]
        x1[:, 0], x1[:, 1] = self._pixels[:, 2], self._pixels[:, 3]
        self._x0, self._x1 = x0, x1

    @property
    def x0(self) -> npt.NDArray[np.float64]:
        """ndarray, shape (N, 2), float64: ``(u0, v0)``, pixels in image 0 (left camera)."""
        if self._x0 is None:
            self._cast()
        assert self._x0 is not None
        return self._x0

    @property
    def x1(self) -> npt.NDArray[np.float64]:
        """ndarray, shape (N, 2), float64: ``(u1, v1)``, pixels in image 1 (right camera)."""
        if self._x1 is None:
            self._cast()
        assert self._x1 is not None
        return self._x1

    @property
    def views(self) -> int:
        """int: number of cameras V."""
        return self._views

    @property
    def xs(self) -> npt.NDArray[np.float64]:
        """ndarray, shape (V, N, 2), float64: the pixels of every camera (cast once)."""
        if self._xs is None:
            if self._pixels is not None:
                pixels = self._pixels
                xs = np.empty((self._views, pixels.shape[0], 2), dtype=np.float64)
                for k in range(self._views):
                    xs[k, :, 0], xs[k, :, 1] = pixels[:, 2 * k], pixels[:, 2 * k + 1]
            else:
                assert self._more is not None
                xs = np.stack((self.x0, self.x1, *self._more)).astype(np.float64, copy=False)
            self._xs = xs
        return self._xs

    @property
    def extra(self) -> npt.NDArray[np.void]:
        """Structured ndarray, shape (N,): the other fields (a view on the message buffer)."""
        return self._extra

    @property
    def pixels(self) -> npt.NDArray[np.floating[Any]] | None:
        """ndarray, shape (N, 2 V), or None: ``u0, v0, u1, v1, ...`` viewed in the message."""
        return self._pixels

    def __repr__(self) -> str:
        n = self._extra.shape[0]
        fields = list(self._extra.dtype.names or ())
        views = "" if self._views == 2 else f", {self._views} views"
        return f"Matches(N={n}{views}, extra fields {fields})"


def read_matches(
    msg: PointCloud2Like, *, max_bytes: int = DEFAULT_MAX_BYTES, views: int = 2
) -> Matches:
    """Read a matches cloud into pixel arrays.

    Parameters
    ----------
    msg : PointCloud2Like
        An rclpy or rosbags PointCloud2 following the matches schema.
    max_bytes : int, optional
        Largest cloud accepted, in bytes, as in `read_points`.
    views : int, optional
        Number of cameras V >= 2: the cloud has the fields of :func:`match_fields` (V); any
        further ``u<k>, v<k>`` are extra fields like any other.

    Returns
    -------
    Matches
        ``x0, x1`` as fresh float64 arrays of shape (N, 2) (pixels; cast, so copied: when the
        four coordinates lie side by side in one native type, on first use) and ``extra``, a
        zero-copy view of the remaining fields; ``pixels`` views the four coordinates in that
        layout.

    Raises
    ------
    MatchesError
        If the cloud is malformed (any `read_points` failure), its height is not 1, a
        coordinate field is missing, or one is not FLOAT32/FLOAT64 with count 1, or ``views``
        is not an integer >= 2.

    Examples
    --------
    >>> import numpy as np
    >>> from rosbags.typesys import Stores, get_typestore
    >>> from msg_adapters import create_matches, read_matches
    >>> types = get_typestore(Stores.ROS2_JAZZY).types
    >>> header = types["std_msgs/msg/Header"](
    ...     stamp=types["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="left")
    >>> msg = create_matches(header, [[320, 240], [445, 302.5]], [[220, 240], [320, 302.5]],
    ...                      msg_class=types["sensor_msgs/msg/PointCloud2"],
    ...                      field_class=types["sensor_msgs/msg/PointField"])
    >>> matches = read_matches(msg)
    >>> matches.x0.shape, str(matches.x0.dtype)
    ((2, 2), 'float64')
    >>> matches.x0.tolist()
    [[320.0, 240.0], [445.0, 302.5]]
    """
    names = match_fields(views)
    try:
        cloud = read_points(msg, max_bytes=max_bytes)
    except PointCloudError as err:
        raise MatchesError(f"malformed matches cloud: {err}") from err
    height = msg.height  # an integer, validated by read_points
    if height != 1:
        raise MatchesError(
            f"a matches cloud must have height 1 (one point per match), got height {height}"
        )
    extra_dtype, block = _match_layout(cloud.dtype, views)
    n = cloud.shape[0]
    # The same view as cloud.view(extra_dtype) (extra_dtype keeps the itemsize), without
    # numpy's Python-level check of a structured view (~1 µs a message).
    if n and cloud.flags.c_contiguous:
        extra = np.ndarray((n,), extra_dtype, buffer=cloud)
    else:
        extra = cloud.view(extra_dtype)
    if block is not None:
        # u0, v0, u1, v1 side by side in one native type: an (N, 4) view of them, cast later.
        offset, coordinate = block
        pixels = np.ndarray(
            (n, len(names)),
            coordinate,
            buffer=cloud,
            offset=offset if n else 0,
            strides=(cloud.strides[0], coordinate.itemsize),
        )
        return Matches._from_pixels(pixels, extra)
    if views > 2:
        xs = np.empty((views, n, 2), dtype=np.float64)
        for k in range(views):
            xs[k, :, 0], xs[k, :, 1] = cloud[f"u{k}"], cloud[f"v{k}"]
        return Matches._from_views(xs, extra)
    x0 = np.empty((n, 2), dtype=np.float64)
    x1 = np.empty((n, 2), dtype=np.float64)
    x0[:, 0], x0[:, 1] = cloud["u0"], cloud["v0"]
    x1[:, 0], x1[:, 1] = cloud["u1"], cloud["v1"]
    return Matches(x0=x0, x1=x1, extra=extra)


@functools.lru_cache(maxsize=64)
def _match_layout(
    cloud_dtype: np.dtype[np.void], views: int = 2
) -> tuple[np.dtype[np.void], tuple[int, np.dtype[Any]] | None]:
    """Check the coordinate fields of a matches layout of ``views`` cameras.

    Returns the view of the other fields and, when ``u0, v0, u1, v1, ...`` follow each other in
    that order with one native-order type and no gap (the usual layout), the offset of ``u0``
    and that type; else None. Cached per layout (a stream carries one layout over and over); a bad
    layout raises on every call.
    """
    names = match_fields(views)
    fields: Mapping[str, tuple[Any, ...]] = cloud_dtype.fields or {}
    present = list(cloud_dtype.names or ())
    missing = [name for name in names if name not in fields]
    if missing:
        raise MatchesError(
            f"matches cloud is missing field(s) {missing}; fields present: {present}; "
            f"expected {_field_list(views)} (FLOAT32 or FLOAT64)"
        )
    for name in names:
        field_dtype = fields[name][0]
        if field_dtype.shape != () or field_dtype.kind != "f":
            raise MatchesError(
                f"matches field {name!r} must be FLOAT32 or FLOAT64 with count 1, "
                f"got {describe_field_dtype(field_dtype)}"
            )
    others = [name for name in present if name not in names]
    extra_dtype: np.dtype[np.void] = np.dtype(
        {
            "names": others,
            "formats": [fields[name][0] for name in others],
            "offsets": [fields[name][1] for name in others],
            "itemsize": cloud_dtype.itemsize,
        }
    )
    coordinate = fields["u0"][0]
    start = fields["u0"][1]
    side_by_side = coordinate.isnative and all(
        fields[name][0] == coordinate and fields[name][1] == start + k * coordinate.itemsize
        for k, name in enumerate(names)
    )
    return extra_dtype, ((start, coordinate) if side_by_side else None)


def _pixel_array(x: npt.ArrayLike, name: str) -> npt.NDArray[Any]:
    """Check that ``x`` is a real (N, 2) array."""
    try:
        array = np.asarray(x)
    except (TypeError, ValueError) as err:
        raise MatchesError(f"{name} must be an array of shape (N, 2), got {x!r:.60}") from err
    if array.ndim != 2 or array.shape[1] != 2:
        raise MatchesError(f"{name} must have shape (N, 2), got {array.shape}")
    if array.dtype.kind not in "biuf":
        raise MatchesError(f"{name} must hold real numbers, got dtype {array.dtype}")
    return array


def create_matches(
    header: object,
    x0: npt.ArrayLike,
    x1: npt.ArrayLike,
    extra: npt.NDArray[np.void] | None = None,
    *,
    msg_class: Callable[..., CloudT],
    field_class: Callable[..., Any],
    dtype: npt.DTypeLike = np.float32,
    more: Sequence[npt.ArrayLike] = (),
) -> CloudT:
    """Pack stereo (or V-camera) correspondences into a matches cloud.

    Parameters
    ----------
    header : std_msgs/Header
        Header of the same flavour as ``msg_class`` (usually the left image's header).
    x0 : array_like, shape (N, 2)
        Pixels in image 0 (left camera), ``(u, v)`` per row; any real dtype.
    x1 : array_like, shape (N, 2)
        Matching pixels in image 1 (right camera).
    extra : ndarray, shape (N,), structured dtype, optional
        Further per-match fields (e.g. ``id`` uint32, ``score`` float32), appended after the
        coordinates; their names must not be one of ``u0, v0, u1, v1``.
    msg_class, field_class : callable
        PointCloud2 and PointField classes of one library, as in `create_cloud`.
    dtype : float32 or float64, optional
        Storage type of the coordinate fields. Default float32.
    more : sequence of array_like, shape (N, 2) each, optional
        Pixels in images 2, 3, ... of a rig of more than two cameras (fields ``u2, v2``, ...),
        NaN where that camera did not see the point (as may ``x0`` and ``x1`` then).

    Returns
    -------
    msg : instance of ``msg_class``
        ``height = 1``, ``width = N``, fields ``u0, v0, u1, v1`` (and those of ``more``) then
        the fields of ``extra``, packed; ``is_dense`` False if any float value is NaN. Inputs
        are not modified.

    Raises
    ------
    MatchesError
        If ``x0``/``x1`` are not real (N, 2) arrays of equal N, ``dtype`` is not float32 or
        float64, ``extra`` is not a structured (N,) array, reuses a coordinate name, or has a
        field dtype PointField cannot carry.

    Examples
    --------
    Two matches, pixel ``(u, v)`` in the left image and in the right one:

    >>> import numpy as np
    >>> from rosbags.typesys import Stores, get_typestore
    >>> from msg_adapters import create_matches
    >>> types = get_typestore(Stores.ROS2_JAZZY).types
    >>> header = types["std_msgs/msg/Header"](
    ...     stamp=types["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="left")
    >>> msg = create_matches(header, [[320, 240], [445, 302.5]], [[220, 240], [320, 302.5]],
    ...                      msg_class=types["sensor_msgs/msg/PointCloud2"],
    ...                      field_class=types["sensor_msgs/msg/PointField"])
    >>> msg.height, msg.width, [field.name for field in msg.fields]
    (1, 2, ['u0', 'v0', 'u1', 'v1'])
    >>> msg.point_step  # four float32 coordinates
    16

    Three cameras, the third of which missed the second point:

    >>> nan = float("nan")
    >>> msg = create_matches(header, [[320, 240], [445, 302.5]], [[220, 240], [320, 302.5]],
    ...                      more=[[[120, 240], [nan, nan]]],
    ...                      msg_class=types["sensor_msgs/msg/PointCloud2"],
    ...                      field_class=types["sensor_msgs/msg/PointField"])
    >>> [field.name for field in msg.fields]
    ['u0', 'v0', 'u1', 'v1', 'u2', 'v2']
    """
    try:
        coord_dtype = np.dtype(dtype)
    except TypeError as err:
        raise MatchesError(f"dtype must be float32 or float64, got {dtype!r}") from err
    if coord_dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise MatchesError(f"dtype must be float32 or float64, got {coord_dtype}")
    a0, a1 = _pixel_array(x0, "x0"), _pixel_array(x1, "x1")
    if a0.shape != a1.shape:
        raise MatchesError(f"x0 and x1 must have the same shape, got {a0.shape} and {a1.shape}")
    views = [a0, a1]
    for k, x in enumerate(more, start=2):
        a = _pixel_array(x, f"x{k}")
        if a.shape != a0.shape:
            raise MatchesError(f"x{k} must have the shape of x0, {a0.shape}, got {a.shape}")
        views.append(a)
    names = match_fields(len(views))
    layout: list[tuple[str, Any]] = [(name, coord_dtype) for name in names]
    if extra is not None:
        if not isinstance(extra, np.ndarray) or extra.dtype.names is None:
            raise MatchesError(
                f"extra must be a numpy structured array of shape (N,), got {type(extra).__name__}"
                + (f" of dtype {extra.dtype}" if isinstance(extra, np.ndarray) else "")
            )
        if extra.shape != (a0.shape[0],):
            raise MatchesError(
                f"extra must have shape ({a0.shape[0]},) to match x0, got {extra.shape}"
            )
        clash = [name for name in extra.dtype.names if name in names]
        if clash:
            raise MatchesError(f"extra must not contain the coordinate field(s) {clash}")
        extra_fields: Mapping[str, tuple[Any, ...]] = extra.dtype.fields or {}
        layout += [(name, extra_fields[name][0].newbyteorder("=")) for name in extra.dtype.names]
    try:
        points = np.zeros(a0.shape[0], dtype=layout)
        for k, a in enumerate(views):
            points[f"u{k}"], points[f"v{k}"] = a[:, 0], a[:, 1]
        if extra is not None:
            for name in extra.dtype.names or ():
                points[name] = extra[name]
        return pack_cloud(
            header,
            points,
            msg_class=msg_class,
            field_class=field_class,
            is_dense=None,
            owned=True,
        )
    except (TypeError, ValueError) as err:  # PointCloudError is a ValueError
        raise MatchesError(f"cannot build a matches cloud: {err}") from err
