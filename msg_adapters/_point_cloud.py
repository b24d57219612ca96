"""``sensor_msgs/PointCloud2`` <-> numpy structured arrays.

Reading is zero-copy: the returned array is a read-only view on the message's ``data`` buffer,
laid out with the message's own offsets, padding, byte order and ``row_step``. Writing builds
the bytes once and stores them the way each message flavour wants them (``array.array('B')``
for rclpy, a ``np.uint8`` array for rosbags).
"""

from __future__ import annotations

import array
import dataclasses
import functools
import itertools
import math
import operator
import sys
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any, Final, Literal, TypeVar, cast

import numpy as np
import numpy.typing as npt

from msg_adapters._protocols import PointCloud2Like
from msg_adapters.errors import PointCloudError

__all__ = ["DEFAULT_MAX_BYTES", "POINTFIELD_DTYPES", "create_cloud", "read_points"]

CloudT = TypeVar("CloudT")

#: Largest cloud (in bytes) that `read_points` accepts unless told otherwise.
DEFAULT_MAX_BYTES: Final = 2**31

#: PointField datatype code -> numpy dtype (native byte order).
POINTFIELD_DTYPES: Final[Mapping[int, np.dtype[Any]]] = MappingProxyType(
    {
        1: np.dtype(np.int8),
        2: np.dtype(np.uint8),
        3: np.dtype(np.int16),
        4: np.dtype(np.uint16),
        5: np.dtype(np.int32),
        6: np.dtype(np.uint32),
        7: np.dtype(np.float32),
        8: np.dtype(np.float64),
    }
)

DATATYPE_NAMES: Final[Mapping[int, str]] = MappingProxyType(
    {
        1: "INT8",
        2: "UINT8",
        3: "INT16",
        4: "UINT16",
        5: "INT32",
        6: "UINT32",
        7: "FLOAT32",
        8: "FLOAT64",
    }
)

# (numpy kind, itemsize) -> PointField datatype code.
_CODE_BY_KIND: Final[Mapping[tuple[str, int], int]] = MappingProxyType(
    {(dtype.kind, dtype.itemsize): code for code, dtype in POINTFIELD_DTYPES.items()}
)


def describe_field_dtype(dtype: np.dtype[Any]) -> str:
    """Name a field dtype the way PointField does.

    Parameters
    ----------
    dtype : numpy dtype
        Dtype of one field of a structured array (possibly a subarray dtype).

    Returns
    -------
    str
        E.g. ``'FLOAT32'``, ``'UINT8 x 3'``, or the numpy name for dtypes PointField lacks.
    """
    base = dtype.base
    code = _CODE_BY_KIND.get((base.kind, base.itemsize))
    name = DATATYPE_NAMES[code] if code is not None else str(base)
    count = math.prod(dtype.shape)
    return name if dtype.shape == () else f"{name} x {count}"


def _as_index(value: object, what: str) -> int:
    """Return ``value`` as a non-negative Python int, or raise PointCloudError."""
    if isinstance(value, bool):
        raise PointCloudError(f"{what} must be an integer, got bool {value!r}")
    try:
        result = operator.index(value)  # type: ignore[arg-type]
    except TypeError as err:
        raise PointCloudError(
            f"{what} must be an integer, got {type(value).__name__} {value!r:.60}"
        ) from err
    if result < 0:
        raise PointCloudError(f"{what} must be >= 0, got {result}")
    return result


def _attr(obj: object, name: str, owner: str) -> Any:
    """Read a message attribute, turning a missing one into PointCloudError."""
    try:
        return getattr(obj, name)
    except AttributeError as err:
        raise PointCloudError(f"{owner} ({type(obj).__name__}) has no attribute {name!r}") from err


@dataclasses.dataclass(frozen=True, slots=True)
class CloudField:
    """One ``sensor_msgs/PointField`` as ``parse_cloud`` reads it (immutable).

    Examples
    --------
    >>> import numpy as np
    >>> from msg_adapters import CloudField, SerializedCloud, parse_cloud
    >>> points = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    >>> view = parse_cloud(SerializedCloud.from_points(0, "left", points).data)
    >>> view.fields[2]
    PointField(name='z', offset=8, datatype=7, count=1)
    >>> view.fields[2] == CloudField(name="z", offset=8, datatype=7, count=1)
    True
    """

    name: str
    offset: int
    datatype: int
    count: int

    def __repr__(self) -> str:
        return (
            f"PointField(name={self.name!r}, offset={self.offset}, datatype={self.datatype}, "
            f"count={self.count})"
        )


#: The layout of the last fields given as a tuple of CloudField (``parse_cloud`` hands out
#: the same tuple for a repeated layout): ``(fields, is_bigendian, point_step, dtype)``.
_last_parsed: tuple[tuple[CloudField, ...], bool, int, np.dtype[np.void]] | None = None

#: Point layouts already built, by :func:`_layout_key`; a stream repeats one layout.
_DTYPE_CACHE: dict[tuple[Any, ...], np.dtype[np.void]] = {}
_DTYPE_CACHE_SIZE: Final = 64


def _layout_key(fields: list[Any], is_bigendian: bool, point_step: int) -> tuple[Any, ...] | None:
    """Return a hashable key naming every field attribute with its type, or None.

    Types are part of the key so that a value that compares equal but would fail validation
    (``1.0`` for an offset, ``True`` for a count) never hits an entry built from a valid one.
    None (no caching) when a field lacks an attribute or holds an unhashable value.
    """
    try:
        values = tuple(map(_FIELD_ATTRIBUTES, fields))  # (name, offset, datatype, count) each
        key = (values, tuple(map(type, _chain(values))))
        hash(key)
    except (AttributeError, TypeError):
        return None
    return (is_bigendian, point_step, key)


_FIELD_ATTRIBUTES: Final = operator.attrgetter("name", "offset", "datatype", "count")
_chain: Final = itertools.chain.from_iterable


def _point_dtype(fields: object, *, is_bigendian: bool, point_step: int) -> np.dtype[np.void]:
    """Return the structured dtype of one point of the message, cached per layout."""
    global _last_parsed
    last = _last_parsed
    if last is not None and fields is last[0] and (is_bigendian, point_step) == last[1:3]:
        return last[3]  # the same immutable fields as the last time
    if type(fields) is tuple and all(type(f) is CloudField for f in fields):
        dtype = _point_dtype(list(fields), is_bigendian=is_bigendian, point_step=point_step)
        _last_parsed = (fields, is_bigendian, point_step, dtype)
        return dtype
    try:
        fields = list(fields)  # type: ignore[call-overload]  # once: it may be an iterator
    except TypeError:
        pass  # not a sequence: the builder raises the error that says so
    key = _layout_key(fields, is_bigendian, point_step) if isinstance(fields, list) else None
    if key is not None:
        cached = _DTYPE_CACHE.get(key)
        if cached is not None:
            return cached
    dtype = _build_point_dtype(fields, is_bigendian=is_bigendian, point_step=point_step)
    if key is not None:
        if len(_DTYPE_CACHE) >= _DTYPE_CACHE_SIZE:
            _DTYPE_CACHE.clear()
        _DTYPE_CACHE[key] = dtype
    return dtype


def _build_point_dtype(fields: object, *, is_bigendian: bool, point_step: int) -> np.dtype[np.void]:
    """Build the structured dtype of one point from the message's PointFields."""
    try:
        field_list = list(fields)  # type: ignore[call-overload]
    except TypeError as err:
        raise PointCloudError(
            f"fields must be a sequence of PointField, got {type(fields).__name__}"
        ) from err
    byteorder: Literal[">", "<"] = ">" if is_bigendian else "<"
    names: list[str] = []
    formats: list[np.dtype[Any]] = []
    offsets: list[int] = []
    seen: set[str] = set()
    for index, field in enumerate(field_list):
        owner = f"fields[{index}]"
        name = _attr(field, "name", owner)
        if not isinstance(name, str) or not name:
            raise PointCloudError(f"{owner}.name must be a non-empty string, got {name!r:.60}")
        label = f"field {name!r}"
        if name in seen:
            raise PointCloudError(f"{label} appears more than once in fields {[*names, name]}")
        seen.add(name)
        offset = _as_index(_attr(field, "offset", owner), f"{label} offset")
        count = _as_index(_attr(field, "count", owner), f"{label} count")
        datatype = _attr(field, "datatype", owner)
        if isinstance(datatype, bool) or not isinstance(datatype, int | np.integer):
            raise PointCloudError(
                f"{label} datatype must be an integer code 1..8, got {datatype!r:.60}"
            )
        if int(datatype) not in POINTFIELD_DTYPES:
            raise PointCloudError(
                f"{label} has datatype {int(datatype)}, outside the PointField codes 1..8 "
                "(INT8=1, UINT8=2, INT16=3, UINT16=4, INT32=5, UINT32=6, FLOAT32=7, FLOAT64=8)"
            )
        base = POINTFIELD_DTYPES[int(datatype)].newbyteorder(byteorder)
        end = offset + base.itemsize * count
        if end > point_step:
            raise PointCloudError(
                f"{label} ({DATATYPE_NAMES[int(datatype)]} x {count} at offset {offset}) ends at "
                f"byte {end}, past the end of the point (point_step = {point_step})"
            )
        names.append(name)
        formats.append(base if count == 1 else np.dtype((base, (count,))))
        offsets.append(offset)
    try:
        return np.dtype(
            {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
        )
    except (TypeError, ValueError) as err:  # pragma: no cover - guarded by the checks above
        raise PointCloudError(f"cannot build a point layout from fields {names}: {err}") from err


def _byte_view(data: object) -> memoryview:
    """Return a flat, read-only byte view on ``data`` without copying if it is contiguous."""
    try:
        view = memoryview(data)  # type: ignore[arg-type]
    except TypeError as err:
        raise PointCloudError(
            "data must be a bytes-like buffer (bytes, array.array('B') or a np.uint8 array), "
            f"got {type(data).__name__}"
        ) from err
    if not view.c_contiguous:
        # Only a hand-made message with a strided numpy array gets here; one copy is unavoidable.
        view = memoryview(view.tobytes())
    elif view.ndim != 1 or view.format != "B":
        view = view.cast("B")
    return view.toreadonly()


def read_points(
    msg: PointCloud2Like, *, max_bytes: int = DEFAULT_MAX_BYTES
) -> npt.NDArray[np.void]:
    """View a PointCloud2 as a numpy structured array, without copying.

    Parameters
    ----------
    msg : PointCloud2Like
        An rclpy ``sensor_msgs.msg.PointCloud2`` or a rosbags PointCloud2 dataclass.
    max_bytes : int, optional
        Largest cloud accepted, in bytes (``width * height * point_step`` and
        ``row_step * height``). Checked before anything else is touched, so a corrupt header
        claiming an enormous cloud fails fast. Default ``2**31``.

    Returns
    -------
    points : ndarray, shape (N,) if ``height <= 1`` else (H, W), structured dtype
        One record per point, with one field per PointField (a subarray of shape ``(count,)``
        when ``count != 1``), the message's offsets, padding (``itemsize == point_step``) and
        byte order (``'>'`` fields for a big-endian cloud). Row ``i`` of an organized cloud
        starts at byte ``i * row_step``. The array is a read-only view on ``msg.data`` (the
        only copy is for a hand-made message whose ``data`` is a non-contiguous array); call
        ``.copy()`` or ``.astype(...)`` to get an independent, native-order array. While the
        view lives, an rclpy ``array.array`` buffer cannot be resized in place.

    Raises
    ------
    PointCloudError
        If the message is malformed: non-integer or negative sizes, a datatype code outside
        1..8, a field reaching past ``point_step``, duplicate or empty field names,
        ``row_step < width * point_step``, a ``data`` length other than ``row_step * height``,
        ``height == 0`` with ``width > 0`` (or ``width == 0`` with ``height > 1``), or a cloud
        larger than ``max_bytes``.

    Examples
    --------
    A two-point cloud packed with rosbags' message classes, read back:

    >>> import numpy as np
    >>> from rosbags.typesys import Stores, get_typestore
    >>> from msg_adapters import create_cloud, read_points
    >>> types = get_typestore(Stores.ROS2_JAZZY).types
    >>> header = types["std_msgs/msg/Header"](
    ...     stamp=types["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="left")
    >>> xyz = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    >>> xyz["z"] = [5.0, 4.0]
    >>> msg = create_cloud(header, xyz, msg_class=types["sensor_msgs/msg/PointCloud2"],
    ...                    field_class=types["sensor_msgs/msg/PointField"])
    >>> points = read_points(msg)
    >>> points.shape, points.dtype.names, points["z"].tolist()
    ((2,), ('x', 'y', 'z'), [5.0, 4.0])

    The records are a read-only view on ``msg.data``; copy them to modify them:

    >>> points.flags.writeable, points.copy().flags.writeable
    (False, True)
    """
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes <= 0:
        raise PointCloudError(f"max_bytes must be a positive integer, got {max_bytes!r}")
    owner = "point cloud"
    height = _as_index(_attr(msg, "height", owner), "height")
    width = _as_index(_attr(msg, "width", owner), "width")
    point_step = _as_index(_attr(msg, "point_step", owner), "point_step")
    row_step = _as_index(_attr(msg, "row_step", owner), "row_step")

    claimed_size = row_step * height  # Python ints: no overflow
    largest = max(width * height * point_step, claimed_size, point_step, row_step)
    if largest > max_bytes:
        raise PointCloudError(
            f"cloud claims width={width}, height={height}, point_step={point_step}, "
            f"row_step={row_step}, i.e. {largest} bytes, more than the limit of {max_bytes} "
            "bytes (max_bytes)"
        )
    if height == 0 and width > 0:
        raise PointCloudError(f"height is 0 but width is {width}: a cloud with no rows is empty")
    if width == 0 and height > 1:
        raise PointCloudError(f"width is 0 but height is {height}: organized rows need points")
    if width * height > 0 and point_step == 0:
        raise PointCloudError(f"point_step is 0 for a cloud of {width * height} points")
    if row_step < width * point_step:
        raise PointCloudError(
            f"row_step {row_step} is smaller than width * point_step = {width} * {point_step} "
            f"= {width * point_step}"
        )

    is_bigendian = _attr(msg, "is_bigendian", owner)
    if not isinstance(is_bigendian, bool | np.bool_ | int):
        raise PointCloudError(f"is_bigendian must be a bool, got {type(is_bigendian).__name__}")
    dtype = _point_dtype(
        _attr(msg, "fields", owner), is_bigendian=bool(is_bigendian), point_step=point_step
    )
    buffer = _byte_view(_attr(msg, "data", owner))
    if buffer.nbytes != claimed_size:
        raise PointCloudError(
            f"data holds {buffer.nbytes} bytes but row_step * height = {row_step} * {height} "
            f"= {claimed_size} bytes were expected"
        )
    if height <= 1:
        shape: tuple[int, ...] = (width,)
        strides: tuple[int, ...] = (point_step,)
    else:
        shape, strides = (height, width), (row_step, point_step)
    try:
        points: npt.NDArray[np.void] = np.ndarray(
            shape, dtype=dtype, buffer=buffer, offset=0, strides=strides
        )
    except (TypeError, ValueError) as err:  # pragma: no cover - sizes checked above
        raise PointCloudError(f"cannot view data as {shape} points: {err}") from err
    return points


def _is_rosbags_class(cls: object) -> bool:
    """Tell a rosbags message dataclass from an rclpy (or other bytes-backed) message class."""
    try:
        return _is_rosbags_type(cls)
    except TypeError:  # unhashable: not a class
        return _rosbags_like(cls)


def _rosbags_like(cls: object) -> bool:
    return dataclasses.is_dataclass(cls) and isinstance(getattr(cls, "__msgtype__", None), str)


#: :func:`_rosbags_like`, cached per class (a stream packs with one class over and over).
_is_rosbags_type: Final = functools.lru_cache(maxsize=64)(_rosbags_like)


@functools.lru_cache(maxsize=64)
def native_layout(
    dtype: np.dtype[np.void],
) -> tuple[np.dtype[np.void], tuple[tuple[str, int, int, int], ...]]:
    """Return the native-order twin of ``dtype`` and its (name, offset, code, count) fields.

    Cached per dtype (a stream packs one layout over and over); the result is immutable.
    """
    names: tuple[str, ...] = dtype.names or ()
    fields: list[tuple[str, int, int, int]] = []
    formats: list[np.dtype[Any]] = []
    offsets: list[int] = []
    for name in names:
        field_dtype, offset = dtype.fields[name][:2]  # type: ignore[index]
        base = field_dtype.base
        if base.names is not None:
            raise PointCloudError(
                f"field {name!r} is itself a structured dtype; PointCloud2 fields are flat"
            )
        code = _CODE_BY_KIND.get((base.kind, base.itemsize))
        if code is None:
            raise PointCloudError(
                f"field {name!r} has dtype {base}, which PointField cannot carry; cast it to "
                "one of int8, uint8, int16, uint16, int32, uint32, float32, float64"
            )
        native = POINTFIELD_DTYPES[code]
        formats.append(native if field_dtype.shape == () else np.dtype((native, field_dtype.shape)))
        offsets.append(offset)
        fields.append((name, offset, code, math.prod(field_dtype.shape)))
    native_dtype: np.dtype[np.void] = np.dtype(
        {"names": list(names), "formats": formats, "offsets": offsets, "itemsize": dtype.itemsize}
    )
    return native_dtype, tuple(fields)


def has_nan(points: npt.NDArray[np.void], layout: tuple[tuple[str, int, int, int], ...]) -> bool:
    """Tell whether a float field (FLOAT32, FLOAT64) of ``points`` holds a NaN.

    ``layout`` is the (name, offset, code, count) of each field, as :func:`native_layout`
    gives it.
    """
    return any(np.isnan(points[name]).any() for name, _, code, _ in layout if code in (7, 8))


def pack_cloud(
    header: object,
    points: npt.NDArray[np.void],
    *,
    msg_class: Callable[..., CloudT],
    field_class: Callable[..., Any],
    is_dense: bool | None,
    owned: bool,
) -> CloudT:
    """Build the message; ``owned`` says ``points`` is a fresh array nobody else holds."""
    if not isinstance(points, np.ndarray) or points.dtype.names is None:
        dtype = getattr(points, "dtype", None)
        raise PointCloudError(
            "points must be a numpy structured array (one field per PointField), got "
            f"{type(points).__name__}" + (f" of dtype {dtype}" if dtype is not None else "")
        )
    if points.ndim not in (1, 2):
        raise PointCloudError(f"points must have shape (N,) or (H, W), got shape {points.shape}")
    if points.ndim == 2 and points.size == 0:
        raise PointCloudError(
            f"an organized cloud needs at least one row and column, got shape {points.shape}; "
            "pass shape (0,) for an empty cloud"
        )
    if points.dtype.itemsize == 0:
        raise PointCloudError("points dtype has itemsize 0; a PointCloud2 point needs bytes")
    rosbags = _is_rosbags_class(msg_class)
    if rosbags != _is_rosbags_class(field_class):
        raise PointCloudError(
            f"msg_class {getattr(msg_class, '__name__', msg_class)!r} and field_class "
            f"{getattr(field_class, '__name__', field_class)!r} come from different message "
            "libraries (one rosbags, one not)"
        )
    if rosbags != _is_rosbags_class(type(header)):
        raise PointCloudError(
            f"header is a {type(header).__module__}.{type(header).__name__}, which does not "
            f"match msg_class {getattr(msg_class, '__name__', msg_class)!r} (rosbags and rclpy "
            "messages cannot be mixed)"
        )
    native_dtype, layout = native_layout(points.dtype)
    if points.dtype == native_dtype and points.flags.c_contiguous:
        packed = points
    else:
        # Zeros so that padding bytes are defined; assignment converts byte order per field.
        packed = np.zeros(points.shape, dtype=native_dtype)
        packed[...] = points
        owned = True
    if is_dense is None:
        is_dense = not has_nan(packed, layout)
    height, width = (1, points.shape[0]) if points.ndim == 1 else points.shape
    raw = packed.reshape(-1).view(np.uint8)
    try:
        fields = [
            field_class(name=name, offset=offset, datatype=code, count=count)
            for name, offset, code, count in layout
        ]
        scalars: dict[str, Any] = {
            "header": header,
            "height": int(height),
            "width": int(width),
            "fields": fields,
            "is_bigendian": sys.byteorder == "big",
            "point_step": int(points.dtype.itemsize),
            "row_step": int(width * points.dtype.itemsize),
            "is_dense": bool(is_dense),
        }
        if rosbags:
            return msg_class(**scalars, data=raw if owned else raw.copy())
        # rclpy copies whatever its constructor is given into a new array.array (element by
        # element for a numpy array or memoryview), so build the array.array('B') from the
        # buffer in one memcpy and assign it afterwards: the setter memcpys it once more, or
        # keeps it as is when the message checks its fields.
        data = array.array("B")
        data.frombytes(raw.data)
        msg: Any = msg_class(**scalars)
        msg.data = data
        return cast(CloudT, msg)
    except (AssertionError, TypeError, ValueError) as err:
        # rclpy checks field types with assert (if enabled); rosbags raises TypeError.
        raise PointCloudError(
            f"cannot build {getattr(msg_class, '__name__', msg_class)}: {err}"
        ) from err


def create_cloud(
    header: object,
    points: npt.NDArray[np.void],
    *,
    msg_class: Callable[..., CloudT],
    field_class: Callable[..., Any],
    is_dense: bool | None = None,
    copy: bool = True,
) -> CloudT:
    """Pack a numpy structured array into a PointCloud2 message.

    Parameters
    ----------
    header : std_msgs/Header
        Header of the same flavour as ``msg_class`` (rclpy ``std_msgs.msg.Header`` or the
        rosbags dataclass); stored as given.
    points : ndarray, shape (N,) or (H, W), structured dtype
        One record per point. Every field must be int8, uint8, int16, uint16, int32, uint32,
        float32 or float64, optionally a subarray (shape ``(count,)``; a multi-dimensional
        subarray is flattened into ``count = prod(shape)``). Offsets and padding are kept
        (``point_step = points.dtype.itemsize``); fields in non-native byte order are
        converted into a copy. ``points`` is never modified.
    msg_class : callable
        The PointCloud2 class to build: ``sensor_msgs.msg.PointCloud2`` (rclpy) or
        ``typestore.types['sensor_msgs/msg/PointCloud2']`` (rosbags).
    field_class : callable
        The matching PointField class of the same library.
    is_dense : bool or None, optional
        Stored as ``is_dense``; if None, True exactly when no float field holds a NaN.
    copy : bool, optional
        With False, a rosbags message's ``data`` may be a view of ``points`` (when it is
        C-contiguous in native byte order) instead of a copy: for a caller that serialises the
        message and does not modify ``points`` while the message lives. rclpy messages always
        copy. Default True.

    Returns
    -------
    msg : instance of ``msg_class``
        ``height, width`` from the shape (``height = 1`` for shape (N,)), ``row_step =
        width * point_step``, ``is_bigendian`` the host's byte order, ``data`` an
        ``array.array('B')`` (rclpy, built from bytes in one copy; never a numpy array) or a
        ``np.uint8`` array (rosbags) not shared with ``points`` unless ``copy`` is False.

    Raises
    ------
    PointCloudError
        If ``points`` is not a 1-D or non-empty 2-D structured array, a field has a dtype PointField
        cannot carry, the two classes come from different libraries, or the message
        constructor rejects a value (e.g. a header of the other flavour).

    Examples
    --------
    Two points with rosbags' message classes (rclpy's ``sensor_msgs.msg.PointCloud2`` and
    ``PointField`` are used the same way):

    >>> import numpy as np
    >>> from rosbags.typesys import Stores, get_typestore
    >>> from msg_adapters import create_cloud
    >>> types = get_typestore(Stores.ROS2_JAZZY).types
    >>> header = types["std_msgs/msg/Header"](
    ...     stamp=types["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="left")
    >>> points = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    >>> points["z"] = [5.0, 4.0]
    >>> msg = create_cloud(header, points, msg_class=types["sensor_msgs/msg/PointCloud2"],
    ...                    field_class=types["sensor_msgs/msg/PointField"])
    >>> msg.height, msg.width, msg.point_step, msg.row_step, msg.is_dense
    (1, 2, 12, 24, True)
    >>> [(field.name, field.offset, field.datatype) for field in msg.fields]
    [('x', 0, 7), ('y', 4, 7), ('z', 8, 7)]

    A NaN in a float field makes the cloud not dense:

    >>> points["x"][0] = np.nan
    >>> create_cloud(header, points, msg_class=types["sensor_msgs/msg/PointCloud2"],
    ...              field_class=types["sensor_msgs/msg/PointField"]).is_dense
    False
    """
    return pack_cloud(
        header,
        points,
        msg_class=msg_class,
        field_class=field_class,
        is_dense=is_dense,
        owned=not copy,
    )
