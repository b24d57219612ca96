"""Reading and writing rosbag2 directories (MCAP storage, metadata version 9) with ``rosbags``.

This is the one place tri_node touches bag files; :mod:`tri_node.simulate`,
:mod:`tri_node.replay`, :mod:`tri_node.play`, :mod:`tri_node.record` and
:mod:`tri_node.middlebury` go through it. Bags are written the way ROS 2 Jazzy writes them: a
directory holding ``metadata.yaml`` (version 9, the offered QoS profiles of every topic as a
YAML list, RIHS01 type hashes) and one ``.mcap`` file whose messages are CDR-serialised
``sensor_msgs`` types named as in ROS 2 (``sensor_msgs/msg/PointCloud2``).

:class:`BagWriter` builds the bag in a temporary sibling directory and renames it into place
only when it is complete, so a failed or interrupted write never leaves a half-written bag
behind. :class:`BagReader` turns every failure of the underlying libraries (a missing
``metadata.yaml``, a truncated or corrupt ``.mcap``, a missing topic) into one
:class:`BagError` whose message names the bag and the problem.

Messages built here (:func:`header`, :func:`camera_info`, :func:`image`, :func:`matches`,
:func:`cloud`) are rosbags dataclasses; ``msg_adapters`` reads them like rclpy messages.
"""

from __future__ import annotations

import math
import shutil
import struct
import tempfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, fields
from functools import cache
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.interfaces import (
    Connection,
    ConnectionExtRosbag2,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import (
    CompressionFormat,
    CompressionMode,
    Reader,
    ReaderError,
    StoragePlugin,
    Writer,
    WriterError,
)
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from msg_adapters import create_cloud, create_matches
from tri_node.matcher import ENCODINGS as _ENCODINGS

__all__ = [
    "CAMERA_INFO",
    "IMAGE",
    "INFINITE_TIME",
    "POINT_CLOUD2",
    "RELIABLE_QOS",
    "SENSOR_DATA_QOS",
    "BagError",
    "BagMessage",
    "BagReader",
    "BagWriter",
    "StampedDecoder",
    "TopicInfo",
    "camera_info",
    "cloud",
    "header",
    "image",
    "matches",
    "stamp_ns",
    "typestore",
]

#: ROS 2 names of the message types the bags carry.
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMAGE = "sensor_msgs/msg/Image"

#: An infinite duration as ROS 2 Jazzy records it (``RMW_DURATION_INFINITE``).
INFINITE_TIME = QosTime(sec=9223372036, nsec=854775807)


def _qos(reliability: QosReliability, depth: int) -> Qos:
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=depth,
        reliability=reliability,
        durability=QosDurability.VOLATILE,
        deadline=INFINITE_TIME,
        lifespan=INFINITE_TIME,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=INFINITE_TIME,
        avoid_ros_namespace_conventions=False,
    )


#: Offered QoS of a sensor driver (``rclpy.qos.qos_profile_sensor_data``): best effort, depth 5.
SENSOR_DATA_QOS = _qos(QosReliability.BEST_EFFORT, 5)
#: Offered QoS of a reliable publisher, keep last 10 (the node's ``points``, the matcher's
#: ``matches``).
RELIABLE_QOS = _qos(QosReliability.RELIABLE, 10)


class BagError(Exception):
    """A bag cannot be read or written: missing, truncated, corrupt, or lacking a topic."""


@cache
def typestore() -> Typestore:
    """Return the rosbags type store of ROS 2 Jazzy (built once, then shared).

    Returns
    -------
    rosbags.typesys.store.Typestore
        Message classes under their ROS 2 names, e.g. ``types['sensor_msgs/msg/Image']``.
    """
    return get_typestore(Stores.ROS2_JAZZY)


def _types() -> Mapping[str, Any]:
    return typestore().types


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------


def header(stamp: int, frame_id: str) -> Any:
    """Build a rosbags ``std_msgs/msg/Header``.

    Parameters
    ----------
    stamp : int
        Stamp (nanoseconds since the epoch), >= 0.
    frame_id : str
        Coordinate frame of the data.

    Returns
    -------
    std_msgs/msg/Header
        A rosbags dataclass.
    """
    if stamp < 0:
        raise ValueError(f"stamp must be >= 0 ns, got {stamp}")
    sec, nanosec = divmod(int(stamp), 1_000_000_000)
    types = _types()
    time = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
    return types["std_msgs/msg/Header"](stamp=time, frame_id=frame_id)


def stamp_ns(msg: Any) -> int:
    """Return ``msg.header.stamp`` in nanoseconds (rosbags or rclpy message).

    Parameters
    ----------
    msg : message with a ``std_msgs/Header``
        Any stamped message.

    Returns
    -------
    int
        ``sec * 10**9 + nanosec``.
    """
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def camera_info(
    P: NDArray[np.floating],
    *,
    stamp: int,
    frame_id: str,
    width: int,
    height: int,
    K: NDArray[np.floating] | None = None,
    R: NDArray[np.floating] | None = None,
    D: Sequence[float] = (),
    distortion_model: str = "plumb_bob",
) -> Any:
    """Build a rosbags ``sensor_msgs/msg/CameraInfo``.

    Parameters
    ----------
    P : ndarray, shape (3, 4)
        Camera matrix of the (rectified) image: world units to pixels. tri_node triangulates
        with it.
    stamp : int
        ``header.stamp`` (nanoseconds).
    frame_id : str
        ``header.frame_id``.
    width, height : int
        Image size (pixels).
    K : ndarray, shape (3, 3), optional
        Intrinsics of the raw image (pixels); default ``P[:, :3]``. Pass zeros for a camera
        known only up to a projective frame.
    R : ndarray, shape (3, 3), optional
        Rectification rotation; default the identity.
    D : sequence of float, optional
        Distortion coefficients; default none (a rectified image).
    distortion_model : str, optional
        ROS distortion model name.

    Returns
    -------
    sensor_msgs/msg/CameraInfo
        A rosbags dataclass.

    Raises
    ------
    ValueError
        If ``P``, ``K`` or ``R`` have the wrong shape or hold non-finite numbers.
    """
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (3, 4) or not np.isfinite(P).all():
        raise ValueError(f"P must be a finite (3, 4) array, got shape {P.shape}")
    Kmat = P[:, :3] if K is None else np.asarray(K, dtype=np.float64)
    Rmat = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
    for name, value in (("K", Kmat), ("R", Rmat)):
        if value.shape != (3, 3) or not np.isfinite(value).all():
            raise ValueError(f"{name} must be a finite (3, 3) array, got shape {value.shape}")
    types = _types()
    roi = types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    return types[CAMERA_INFO](
        header=header(stamp, frame_id),
        height=int(height),
        width=int(width),
        distortion_model=distortion_model,
        d=np.asarray(D, dtype=np.float64).ravel(),
        k=Kmat.ravel().copy(),
        r=Rmat.ravel().copy(),
        p=P.ravel().copy(),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def image(array: NDArray[Any], *, stamp: int, frame_id: str, encoding: str) -> Any:
    """Build a rosbags ``sensor_msgs/msg/Image`` from a numpy image.

    Parameters
    ----------
    array : ndarray, shape (H, W) or (H, W, 3)
        Pixels, row-major: uint8 for ``mono8``/``rgb8``/``bgr8``, uint16 for ``mono16``,
        float32 for ``32FC1``.
    stamp : int
        ``header.stamp`` (nanoseconds).
    frame_id : str
        ``header.frame_id`` (the camera's optical frame).
    encoding : str
        One of :data:`tri_node.matcher.ENCODINGS`: ``mono8``, ``rgb8``, ``bgr8``, ``mono16``,
        ``32FC1``.

    Returns
    -------
    sensor_msgs/msg/Image
        Little-endian, ``step = W * channels * itemsize``, no row padding.

    Raises
    ------
    ValueError
        For an unknown encoding or an array whose shape or dtype does not fit it.
    """
    if encoding not in _ENCODINGS:
        raise ValueError(f"encoding must be one of {sorted(_ENCODINGS)}, got {encoding!r}")
    dtype, channels = _ENCODINGS[encoding]
    a = np.asarray(array)
    want = "(H, W)" if channels == 1 else f"(H, W, {channels})"
    if (channels == 1 and a.ndim != 2) or (channels > 1 and (a.ndim != 3 or a.shape[2] != 3)):
        raise ValueError(f"a {encoding} image must have shape {want}, got {a.shape}")
    if a.dtype != dtype:
        raise ValueError(f"a {encoding} image must have dtype {dtype}, got {a.dtype}")
    data = np.ascontiguousarray(a, dtype=dtype.newbyteorder("<")).view(np.uint8).ravel()
    return _types()[IMAGE](
        header=header(stamp, frame_id),
        height=int(a.shape[0]),
        width=int(a.shape[1]),
        encoding=encoding,
        is_bigendian=0,
        step=int(a.shape[1] * channels * dtype.itemsize),
        data=data.copy(),
    )


def cloud(
    stamp: int,
    frame_id: str,
    points: NDArray[np.void],
    *,
    is_dense: bool | None = None,
    copy: bool = True,
) -> Any:
    """Pack a structured array into a rosbags ``sensor_msgs/msg/PointCloud2``.

    Parameters
    ----------
    stamp : int
        ``header.stamp`` (nanoseconds).
    frame_id : str
        ``header.frame_id``.
    points : structured ndarray, shape (N,)
        One field per PointField, as for ``msg_adapters.create_cloud``.
    is_dense : bool, optional
        Passed to ``create_cloud``; None means "no NaN in any float field".
    copy : bool, optional
        Passed to ``create_cloud``: False lets ``data`` view ``points`` (for a message that is
        written at once while ``points`` stays unchanged).

    Returns
    -------
    sensor_msgs/msg/PointCloud2
        ``height = 1``, ``width = N``.
    """
    types = _types()
    return create_cloud(
        header(stamp, frame_id),
        points,
        msg_class=types[POINT_CLOUD2],
        field_class=types["sensor_msgs/msg/PointField"],
        is_dense=is_dense,
        copy=copy,
    )


def matches(
    stamp: int,
    frame_id: str,
    x0: NDArray[np.floating],
    x1: NDArray[np.floating],
    extra: NDArray[np.void] | None = None,
) -> Any:
    """Pack stereo matches into a rosbags matches cloud (fields u0, v0, u1, v1, ...).

    Parameters
    ----------
    stamp : int
        ``header.stamp`` (nanoseconds): that of the image pair.
    frame_id : str
        ``header.frame_id`` (the left camera's).
    x0, x1 : ndarray, shape (N, 2)
        Pixels in the left and right image.
    extra : structured ndarray, shape (N,), optional
        Further fields, e.g. ``id`` (uint32) and ``score`` (float32).

    Returns
    -------
    sensor_msgs/msg/PointCloud2
        FLOAT32 coordinates, then the fields of ``extra``.
    """
    types = _types()
    return create_matches(
        header(stamp, frame_id),
        x0,
        x1,
        extra,
        msg_class=types[POINT_CLOUD2],
        field_class=types["sensor_msgs/msg/PointField"],
    )


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag, as its ``metadata.yaml`` describes it.

    Attributes
    ----------
    name : str
        Topic name as recorded (e.g. ``/left/camera_info`` or ``left/camera_info``).
    msgtype : str
        ROS 2 type name, e.g. ``sensor_msgs/msg/CameraInfo``.
    count : int
        Number of messages.
    qos : tuple of rosbags.interfaces.Qos
        Offered QoS profiles of the publishers that were recorded.
    """

    name: str
    msgtype: str
    count: int
    qos: tuple[Qos, ...]


@dataclass(frozen=True)
class BagMessage:
    """One serialised message of a bag.

    Attributes
    ----------
    topic : str
        Topic name as recorded.
    msgtype : str
        ROS 2 type name.
    log_time : int
        Time the message was recorded (nanoseconds since the epoch).
    data : bytes
        The CDR-serialised message.
    """

    topic: str
    msgtype: str
    log_time: int
    data: bytes

    def decode(self) -> Any:
        """Deserialise the message into a rosbags dataclass.

        Returns
        -------
        object
            An instance of ``typestore().types[self.msgtype]``.

        Raises
        ------
        BagError
            If the bytes do not hold a message of that type.
        """
        try:
            return typestore().deserialize_cdr(self.data, self.msgtype)
        except Exception as err:  # rosbags raises assorted errors on bad CDR
            raise BagError(
                f"cannot decode a {self.msgtype} message on {self.topic} recorded at "
                f"{self.log_time} ns: {type(err).__name__}: {err}"
            ) from err


#: CDR encapsulation headers (representation id, options) and the byte order they give.
_CDR_BYTE_ORDER = {b"\x00\x00\x00\x00": ">", b"\x00\x01\x00\x00": "<"}
#: In a CDR message that starts with a ``std_msgs/Header``, the stamp's ``sec`` (int32) and
#: ``nanosec`` (uint32) are bytes 4 to 12, right after the encapsulation header.
_STAMP = slice(4, 12)
_AFTER_STAMP = slice(12, None)


class StampedDecoder:
    """Decode stamped messages, reusing the previous decode of a topic when only the stamp moved.

    A camera_info topic repeats the same calibration with a new ``header.stamp`` every frame;
    deserialising it anew each time is most of what reading it costs. When a message's bytes
    equal the previous one's of the same topic except for the 8 bytes of the stamp (same CDR
    encapsulation, same length, same everything after the stamp), the answer is the previous
    message with a new ``header`` (the other fields are shared, not copied: treat them as
    read-only); otherwise it is :meth:`BagMessage.decode`. Either way the result equals what
    :meth:`BagMessage.decode` returns. Only for types whose first field is a
    ``std_msgs/msg/Header`` (``CameraInfo``, ``PointCloud2``, ``Image``...); it pays off on
    topics whose messages rarely change (the comparison reads the whole message).
    """

    def __init__(self) -> None:
        self._last: dict[tuple[str, str], tuple[bytes, Any]] = {}

    def decode(self, message: BagMessage) -> Any:
        """Return the message deserialised (see the class); raises as :meth:`BagMessage.decode`."""
        key, data, repeat = self._look_up(message)
        if repeat is None:
            return self._decode(key, data, message)
        sec, nanosec, msg = repeat
        if data[_STAMP] != self._last[key][0][_STAMP]:
            head = msg.header
            msg = _with_header(msg, type(head)(type(head.stamp)(sec, nanosec), head.frame_id))
            self._last[key] = (data, msg)
        return msg

    def decode_stamped(self, message: BagMessage) -> tuple[int, Any]:
        """Return the message's ``header.stamp`` (nanoseconds) and the message deserialised.

        As :meth:`decode`, except that a message that differs from the previous one of its
        topic only in its stamp comes back as that previous message itself, header included
        (its ``header.stamp`` is an earlier one): for a caller that takes the stamp from here
        and reads the rest (a camera_info's calibration), which is the same. Nothing is built
        for such a message. Raises as :meth:`BagMessage.decode`.
        """
        key, data, repeat = self._look_up(message)
        if repeat is None:
            msg = self._decode(key, data, message)
            stamp = msg.header.stamp
            return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec), msg
        sec, nanosec, msg = repeat
        return sec * 1_000_000_000 + nanosec, msg

    def _look_up(
        self, message: BagMessage
    ) -> tuple[tuple[str, str], bytes, tuple[int, int, Any] | None]:
        """Return the topic's key, the message's bytes and :meth:`_repeat` of them."""
        data = bytes(message.data)
        key = (message.topic, message.msgtype)
        return key, data, self._repeat(key, data)

    def _decode(self, key: tuple[str, str], data: bytes, message: BagMessage) -> Any:
        """Decode ``message`` in full and keep it as the topic's last."""
        msg = message.decode()
        self._last[key] = (data, msg)
        return msg

    def _repeat(self, key: tuple[str, str], data: bytes) -> tuple[int, int, Any] | None:
        """Return the stamp in ``data`` and the topic's last message if only the stamp moved."""
        last = self._last.get(key)
        if last is None:
            return None
        seen, msg = last
        order = _CDR_BYTE_ORDER.get(data[:4])
        if (
            order is None
            or len(data) != len(seen)
            or data[:4] != seen[:4]
            or data[_AFTER_STAMP] != seen[_AFTER_STAMP]
            or not _starts_with_header(msg.__class__)
        ):
            return None
        sec, nanosec = struct.unpack_from(order + "iI", data, _STAMP.start)
        return sec, nanosec, msg


def _with_header(msg: Any, head: Any) -> Any:
    """Return a copy of a rosbags message with another ``header`` (its other fields shared)."""
    values = [getattr(msg, name) for name in _field_names(msg.__class__)]
    values[0] = head
    return type(msg)(*values)


@cache
def _field_names(cls: Any) -> tuple[str, ...]:
    """Field names of a rosbags message class, in order."""
    return tuple(f.name for f in fields(cls))


@cache
def _starts_with_header(cls: Any) -> bool:
    """Whether a rosbags message class's first field is a ``std_msgs/msg/Header``."""
    first = fields(cls)[0] if fields(cls) else None
    header_type = _types()["std_msgs/msg/Header"]
    return (
        first is not None
        and first.name == "header"
        and first.type in ("std_msgs__msg__Header", header_type)
    )


def normalize_topic(name: str) -> str:
    """Return a topic name without its leading slash, the form tri_node compares topics in.

    Parameters
    ----------
    name : str
        ``/left/camera_info`` or ``left/camera_info``.

    Returns
    -------
    str
        ``left/camera_info``.
    """
    return name.lstrip("/")


class BagReader:
    """Read a rosbag2 directory; every failure is a :class:`BagError`.

    Use as a context manager::

        with BagReader(path, require=("matches",)) as bag:
            for message in bag.messages():
                ...

    Topic names are compared without their leading slash, so ``matches`` finds ``/matches``.

    Parameters
    ----------
    path : str or Path
        The bag directory (holding ``metadata.yaml``).
    require : iterable of str, optional
        Topics that must be present; a missing one raises :class:`BagError` on opening.

    Raises
    ------
    BagError
        On opening: the path does not exist or is not a directory, ``metadata.yaml`` is missing
        or invalid, a storage file is missing, truncated or corrupt, or a required topic is
        absent.
    """

    def __init__(self, path: str | Path, *, require: Iterable[str] = ()) -> None:
        self.path = Path(path)
        self._require = tuple(normalize_topic(t) for t in require)
        self._reader: Reader | None = None

    def __enter__(self) -> BagReader:
        """Open the bag."""
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Close the bag."""
        self.close()

    def open(self) -> None:
        """Open the bag and check it (see the class docstring for the errors)."""
        if not self.path.exists():
            raise BagError(f"bag {self.path} does not exist")
        if not self.path.is_dir():
            raise BagError(
                f"bag {self.path} is not a directory; a rosbag2 bag is a directory holding "
                "metadata.yaml and the storage files"
            )
        if not (self.path / "metadata.yaml").is_file():
            raise BagError(
                f"bag {self.path} has no metadata.yaml; it is not a complete rosbag2 bag (was "
                "the recording interrupted?)"
            )
        try:
            reader = Reader(self.path)
            reader.open()
        except (ReaderError, OSError, KeyError, TypeError, ValueError, AssertionError) as err:
            raise BagError(
                f"cannot open bag {self.path}: {_describe(err)} (the bag is incomplete or corrupt)"
            ) from err
        self._reader = reader
        topics = self.topics
        missing = [t for t in self._require if t not in topics]
        if missing:
            self.close()
            present = ", ".join(sorted(topics)) or "none"
            raise BagError(
                f"bag {self.path} lacks the topic(s) {', '.join(missing)} (topics present: "
                f"{present})"
            )

    def close(self) -> None:
        """Close the bag (idempotent)."""
        if self._reader is not None:
            reader, self._reader = self._reader, None
            try:
                reader.close()
            except Exception:
                pass

    @property
    def _open_reader(self) -> Reader:
        if self._reader is None:
            raise BagError(f"bag {self.path} is not open")
        return self._reader

    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Topics by name without leading slash, in the order of ``metadata.yaml``."""
        out: dict[str, TopicInfo] = {}
        for conn in self._open_reader.connections:
            name = normalize_topic(conn.topic)
            qos: tuple[Qos, ...] = ()
            if isinstance(conn.ext, ConnectionExtRosbag2):
                qos = tuple(conn.ext.offered_qos_profiles)
            prev = out.get(name)
            count = conn.msgcount + (prev.count if prev is not None else 0)
            out[name] = TopicInfo(conn.topic, conn.msgtype, count, qos)
        return out

    @property
    def custom_data(self) -> dict[str, str]:
        """The ``custom_data`` of ``metadata.yaml`` (empty if there is none)."""
        custom = getattr(self._open_reader.storage.metadata, "custom", None)
        return dict(custom or {})

    @property
    def message_count(self) -> int:
        """Total number of messages according to the metadata."""
        return int(self._open_reader.message_count)

    @property
    def start_time(self) -> int:
        """Log time of the first message (nanoseconds); 0 for an empty bag."""
        return int(self._open_reader.start_time) if self.message_count else 0

    @property
    def duration(self) -> int:
        """Log-time span of the messages (nanoseconds)."""
        return int(self._open_reader.duration) if self.message_count else 0

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Iterate over the messages in log-time order.

        Parameters
        ----------
        topics : iterable of str, optional
            Only these topics (with or without leading slash); default all.

        Yields
        ------
        BagMessage
            Serialised messages, oldest log time first (ties in storage order).

        Raises
        ------
        BagError
            If a storage file turns out to be truncated or corrupt, or holds fewer messages
            than its metadata promises.
        """
        reader = self._open_reader
        wanted = None if topics is None else {normalize_topic(t) for t in topics}
        connections: list[Connection] = [
            c for c in reader.connections if wanted is None or normalize_topic(c.topic) in wanted
        ]
        expected = sum(c.msgcount for c in connections)
        if not connections:  # rosbags reads every topic when given no connection
            return
        seen = 0
        last = -math.inf
        try:
            for conn, log_time, data in reader.messages(connections=connections):
                if log_time < last:  # pragma: no cover - rosbags merges storage in time order
                    raise BagError(f"bag {self.path}: messages are not in log-time order")
                last = log_time
                seen += 1
                yield BagMessage(conn.topic, conn.msgtype, int(log_time), bytes(data))
        except BagError:
            raise
        except Exception as err:  # rosbags, struct, zstd: any failure means a corrupt file
            raise BagError(
                f"bag {self.path} is corrupt after {seen} message(s): {_describe(err)}"
            ) from err
        if seen != expected:
            raise BagError(
                f"bag {self.path} is truncated: its metadata lists {expected} message(s) on "
                f"these topics but the storage holds {seen}"
            )


def _describe(err: BaseException) -> str:
    text = str(err).strip() or type(err).__name__
    return text if isinstance(err, (ReaderError, BagError)) else f"{type(err).__name__}: {text}"


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


class BagWriter:
    """Write a rosbag2 directory (MCAP storage, metadata version 9) atomically.

    The bag is built in a hidden temporary directory next to ``path`` and renamed to ``path``
    when the ``with`` block ends without an exception; on an exception the temporary
    directory is removed and ``path`` is left as it was. Use as a context manager::

        with BagWriter(out, custom_data={"tri_node.seed": "0"}) as bag:
            bag.add_topic("matches", POINT_CLOUD2, qos=[RELIABLE_QOS])
            bag.write("matches", log_time, msg)

    Parameters
    ----------
    path : str or Path
        Directory to create.
    force : bool, optional
        Replace an existing ``path`` (only once the new bag is complete).
    compress : bool, optional
        Compress the MCAP chunks with zstd (as Jazzy's ``--storage-preset-profile zstd_fast``
        does); readers decompress transparently.
    custom_data : mapping of str to str, optional
        Stored in ``metadata.yaml`` under ``custom_data``.

    Raises
    ------
    BagError
        If ``path`` exists and ``force`` is false, or its parent directory does not exist.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        force: bool = False,
        compress: bool = False,
        custom_data: Mapping[str, str] | None = None,
    ) -> None:
        self.path = Path(path)
        self._force = force
        self._compress = compress
        self._custom = dict(custom_data or {})
        self._tmpdir: Path | None = None
        self._writer: Writer | None = None
        self._connections: dict[str, Connection] = {}
        self._counts: dict[str, int] = {}

    def __enter__(self) -> BagWriter:
        """Start writing into a temporary directory."""
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Finish (rename into place) or, after an exception, discard the bag."""
        if exc_type is None:
            self.close()
        else:
            self.abort()

    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return dict(self._counts)

    def open(self) -> None:
        """Create the temporary bag; see the class docstring for the errors."""
        if self.path.exists() and not self._force:
            raise BagError(f"{self.path} exists; refusing to overwrite it (use --force)")
        parent = self.path.parent
        if not parent.is_dir():
            raise BagError(f"cannot write {self.path}: directory {parent} does not exist")
        self._tmpdir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=parent))
        bag_dir = self._tmpdir / self.path.name
        try:
            writer = Writer(bag_dir, version=9, storage_plugin=StoragePlugin.MCAP)
            if self._compress:
                writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            for key, value in self._custom.items():
                writer.set_custom_data(key, value)
            writer.open()
        except (WriterError, OSError) as err:
            self._cleanup()
            raise BagError(f"cannot create bag {self.path}: {err}") from err
        self._writer = writer

    def _open_writer(self) -> Writer:
        if self._writer is None:
            raise BagError(f"bag {self.path} is not open for writing")
        return self._writer

    def add_topic(self, topic: str, msgtype: str, *, qos: Sequence[Qos] = (RELIABLE_QOS,)) -> None:
        """Declare a topic before writing to it.

        Parameters
        ----------
        topic : str
            Topic name, stored as given (tri_node writes relative names, as its nodes use).
        msgtype : str
            ROS 2 type name known to the Jazzy type store, e.g. ``sensor_msgs/msg/Image``.
        qos : sequence of Qos, optional
            Offered QoS profiles recorded for the topic; default :data:`RELIABLE_QOS`.

        Raises
        ------
        BagError
            If the topic was added already or the type is unknown.
        """
        writer = self._open_writer()
        if topic in self._connections:
            raise BagError(f"topic {topic} was added to {self.path} twice")
        if msgtype not in typestore().types:
            raise BagError(f"unknown message type {msgtype!r} for topic {topic}")
        try:
            conn = writer.add_connection(
                topic,
                msgtype,
                typestore=typestore(),
                serialization_format="cdr",
                offered_qos_profiles=list(qos),
            )
        except WriterError as err:
            raise BagError(f"cannot add topic {topic} to {self.path}: {err}") from err
        self._connections[topic] = conn
        self._counts[topic] = 0

    def write(self, topic: str, log_time: int, msg: Any) -> None:
        """Serialise a rosbags message and append it.

        Parameters
        ----------
        topic : str
            A topic declared with :meth:`add_topic`.
        log_time : int
            Recording time (nanoseconds since the epoch).
        msg : rosbags dataclass
            A message of the topic's type.
        """
        conn = self._connection(topic)
        try:
            data = typestore().serialize_cdr(msg, conn.msgtype)
        except Exception as err:  # rosbags raises assorted errors on a malformed message
            raise BagError(f"cannot serialise a {conn.msgtype} for {topic}: {err}") from err
        self.write_raw(topic, log_time, data)

    def write_raw(self, topic: str, log_time: int, data: bytes | memoryview) -> None:
        """Append an already CDR-serialised message.

        Parameters
        ----------
        topic : str
            A topic declared with :meth:`add_topic`.
        log_time : int
            Recording time (nanoseconds since the epoch), >= 0.
        data : bytes
            The serialised message.
        """
        conn = self._connection(topic)
        if log_time < 0:
            raise BagError(f"log_time must be >= 0 ns, got {log_time}")
        try:
            self._open_writer().write(conn, int(log_time), data)
        except (WriterError, OSError) as err:
            raise BagError(f"cannot write to {self.path}: {err}") from err
        self._counts[topic] += 1

    def _connection(self, topic: str) -> Connection:
        try:
            return self._connections[topic]
        except KeyError:
            raise BagError(
                f"topic {topic} was not added to {self.path} (add_topic first); topics: "
                f"{sorted(self._connections)}"
            ) from None

    def close(self) -> None:
        """Finish the bag and move it to ``path`` (replacing it if ``force``)."""
        writer = self._open_writer()
        tmpdir = self._tmpdir
        if tmpdir is None:  # pragma: no cover - set together with the writer
            raise BagError(f"bag {self.path} is not open for writing")
        try:
            writer.close()
        except (WriterError, OSError) as err:
            self.abort()
            raise BagError(f"cannot finish bag {self.path}: {err}") from err
        self._writer = None
        built = tmpdir / self.path.name
        try:
            if self.path.exists():
                old = tmpdir / ".replaced"
                self.path.rename(old)
            built.rename(self.path)
        except OSError as err:
            self._cleanup()
            raise BagError(f"cannot move the finished bag to {self.path}: {err}") from err
        self._cleanup()

    def abort(self) -> None:
        """Discard the bag being written; ``path`` is left untouched."""
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.abort()
            except Exception:
                pass
        self._cleanup()

    def _cleanup(self) -> None:
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None
