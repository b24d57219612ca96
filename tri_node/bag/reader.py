"""Reading rosbag2 directories; every failure is a ReaderError naming the bag and the problem.

``rosbags`` reads ``metadata.yaml`` (and sqlite3 storage); the messages of MCAP storage files
come from :class:`tri_node.bag.mcap_reader.McapFile`, which checks every CRC a file carries
(its summary's on opening, each chunk's as it is read, the data section's at its end) in the
one pass over the file that reading the messages takes.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, fields
from functools import cache
from pathlib import Path
from types import TracebackType
from typing import Any

from rosbags.interfaces import (
    Connection,
    ConnectionExtRosbag2,
    Qos,
)
from rosbags.rosbag2 import (
    Reader,
)
from rosbags.rosbag2 import ReaderError as RosbagsReaderError
from rosbags.rosbag2.reader import DirectoryReader
from rosbags.rosbag2.storage_mcap import McapReader

from tri_node.bag.errors import ReaderError
from tri_node.bag.mcap_reader import McapFile, summary_crc_problem
from tri_node.bag.messages import typestore, with_header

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
        ReaderError
            If the bytes do not hold a message of that type.
        """
        try:
            return typestore().deserialize_cdr(self.data, self.msgtype)
        except Exception as err:  # rosbags raises assorted errors on bad CDR
            raise ReaderError(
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
            msg = with_header(msg, type(head)(type(head.stamp)(sec, nanosec), head.frame_id))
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
            or not _startswith_header(msg.__class__)
        ):
            return None
        sec, nanosec = struct.unpack_from(order + "iI", data, _STAMP.start)
        return sec, nanosec, msg


@cache
def _startswith_header(cls: Any) -> bool:
    """Whether a rosbags message class's first field is a ``std_msgs/msg/Header``."""
    first = fields(cls)[0] if fields(cls) else None
    header_type = typestore().types["std_msgs/msg/Header"]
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


#: What rosbags and the libraries under it raise for a bag that cannot be opened.
_OPEN_ERRORS = (RosbagsReaderError, OSError, KeyError, TypeError, ValueError, AssertionError)


class BagReader:
    """Read a rosbag2 directory; every failure is a :class:`ReaderError`.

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
        Topics that must be present; a missing one raises :class:`ReaderError` on opening.

    Raises
    ------
    ReaderError
        On opening: the path does not exist or is not a directory, ``metadata.yaml`` is missing
        or invalid, a storage file is missing, truncated or corrupt (its summary fails its CRC
        check, say), or a required topic is absent.
    """

    def __init__(self, path: str | Path, *, require: Iterable[str] = ()) -> None:
        self.path = Path(path)
        self._require = tuple(normalize_topic(t) for t in require)
        self._reader: Reader | None = None
        # The MCAP storage files and rosbags' view of their channels; None: rosbags reads.
        self._files: list[tuple[McapReader, McapFile]] | None = None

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
            raise ReaderError(f"bag {self.path} does not exist")
        if not self.path.is_dir():
            raise ReaderError(
                f"bag {self.path} is not a directory; a rosbag2 bag is a directory holding "
                "metadata.yaml and the storage files"
            )
        if not (self.path / "metadata.yaml").is_file():
            raise ReaderError(
                f"bag {self.path} has no metadata.yaml; it is not a complete rosbag2 bag (was "
                "the recording interrupted?)"
            )
        try:
            reader = Reader(self.path)
            reader.open()
        except _OPEN_ERRORS as err:
            # A file whose footer or summary fails its CRC check says so more precisely.
            problems = map(summary_crc_problem, sorted(self.path.glob("*.mcap")))
            crc = next((p for p in problems if p is not None), None)
            if crc is not None:
                raise ReaderError(f"cannot open bag {self.path}: {crc}") from err
            raise ReaderError(
                f"cannot open bag {self.path}: {_describe(err)} (the bag is incomplete or corrupt)"
            ) from err
        self._reader = reader
        try:
            self._files = _mcap_files(reader)
        except (ReaderError, OSError) as err:
            self.close()
            raise ReaderError(f"cannot open bag {self.path}: {_describe(err)}") from err
        topics = self.topics
        missing = [t for t in self._require if t not in topics]
        if missing:
            self.close()
            present = ", ".join(sorted(topics)) or "none"
            raise ReaderError(
                f"bag {self.path} lacks the topic(s) {', '.join(missing)} (topics present: "
                f"{present})"
            )

    def close(self) -> None:
        """Close the bag (idempotent)."""
        self._files = None
        if self._reader is not None:
            reader, self._reader = self._reader, None
            try:
                reader.close()
            except Exception:
                pass

    @property
    def _open_reader(self) -> Reader:
        if self._reader is None:
            raise ReaderError(f"bag {self.path} is not open")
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
        ReaderError
            If a storage file turns out to be truncated or corrupt (a chunk fails its CRC check
            as it is read, the data section after its last message; the message names the file
            and the record), or holds fewer messages than its metadata promises.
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
        source: Iterator[tuple[Connection, int, bytes]]
        if self._files is None:
            source = reader.messages(connections=connections)
        else:
            source = self._mcap_messages(self._files, connections)
        try:
            for conn, log_time, data in source:
                if log_time < last:  # pragma: no cover - rosbags merges storage in time order
                    raise ReaderError(f"bag {self.path}: messages are not in log-time order")
                last = log_time
                seen += 1
                yield BagMessage(conn.topic, conn.msgtype, int(log_time), bytes(data))
        except ReaderError:
            raise
        except Exception as err:  # rosbags, struct, zstd: any failure means a corrupt file
            raise ReaderError(
                f"bag {self.path} is corrupt after {seen} message(s): {_describe(err)}"
            ) from err
        if seen != expected:
            raise ReaderError(
                f"bag {self.path} is truncated: its metadata lists {expected} message(s) on "
                f"these topics but the storage holds {seen}"
            )

    def _mcap_messages(
        self, files: list[tuple[McapReader, McapFile]], connections: list[Connection]
    ) -> Iterator[tuple[Connection, int, bytes]]:
        """Yield the messages on ``connections``, file after file, as rosbags gives them."""
        for storage, file in files:
            # rosbags' match of a file's channels to the topics of metadata.yaml.
            by_channel: dict[int, Connection] = {}
            for channel in storage.connections:
                conn = next(
                    (
                        c
                        for c in connections
                        if c.topic == channel.topic
                        and c.msgtype == channel.msgtype
                        and c.ext == channel.ext
                        and (not channel.digest or not c.digest or c.digest == channel.digest)
                    ),
                    None,
                )
                if conn is not None:
                    by_channel[channel.id] = conn
            if not by_channel:
                continue
            try:
                for channel_id, log_time, data in file.messages(by_channel):
                    yield by_channel[channel_id], log_time, data
            except ReaderError as err:
                raise ReaderError(f"bag {self.path}: {err}") from err


def _mcap_files(reader: Reader) -> list[tuple[McapReader, McapFile]] | None:
    """Open the MCAP files of a bag that rosbags opened; None where rosbags must read.

    rosbags reads sqlite3 storage and messages compressed one by one (``compression_mode:
    message``); a file-compressed bag's storage files are the ones rosbags decompressed.
    """
    bag = reader.storage
    if not isinstance(bag, DirectoryReader) or bag.metadata.compression_mode == "message":
        return None
    storages = [s for s in bag.storages if isinstance(s, McapReader)]
    if not storages or len(storages) != len(bag.storages):
        return None
    files = []
    for storage in storages:
        file = McapFile(Path(str(storage.path)))
        file.open()
        files.append((storage, file))
    return files


def _describe(err: BaseException) -> str:
    text = str(err).strip() or type(err).__name__
    if isinstance(err, (RosbagsReaderError, ReaderError)):
        return text
    return f"{type(err).__name__}: {text}"
