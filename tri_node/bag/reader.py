"""Reading rosbag2 directories; every failure is a ReaderError naming the bag and the problem.

``rosbags`` reads ``metadata.yaml`` (and sqlite3 storage); the messages of MCAP storage files
come from :class:`tri_node.bag.mcap_reader.McapFile`, which checks every CRC a file carries
(its summary's on opening, each chunk's as it is read, the data section's at its end) in the
one pass over the file that reading the messages takes.
"""

from __future__ import annotations

import math
import re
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
from tri_node.bag.mcap_reader import McapFile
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
        # Each MCAP file's magic, footer and summary (its CRC) are checked before rosbags
        # parses them: a damaged summary is never parsed.
        checked: dict[Path, McapFile] = {}
        try:
            for file_path in sorted(self.path.glob("*.mcap")):
                file = McapFile(file_path)
                file.open()
                checked[file_path.resolve()] = file
        except (ReaderError, OSError) as err:
            raise ReaderError(f"cannot open bag {self.path}: {_describe(err)}") from err
        try:
            reader = Reader(self.path)
            reader.open()
        except Exception as err:  # rosbags raises assorted errors (KeyError, struct.error...)
            for file in checked.values():  # a damaged record says so more precisely
                try:
                    file.verify()
                except ReaderError as damage:
                    raise ReaderError(f"cannot open bag {self.path}: {damage}") from err
            raise ReaderError(
                f"cannot open bag {self.path}: {_describe(err)} (metadata.yaml or a storage "
                "file is incomplete or corrupt)"
            ) from err
        self._reader = reader
        try:
            self._files = _mcap_files(reader, checked)
            _check_metadata(self.path, self._files)
            _check_topics(reader.connections, self._files)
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

    def verify(self) -> int:
        """Read every message once, as :meth:`messages` does, and return how many there are.

        Every CRC the storage files carry and every topic's message count are checked; nothing
        is decoded. A player calls it before it publishes anything, so that a bag
        that fails a check publishes nothing.

        Returns
        -------
        int
            The number of messages in the bag.

        Raises
        ------
        ReaderError
            As :meth:`messages`.
        """
        return sum(1 for _ in self.messages())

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
                conn = next((c for c in connections if _same_topic(c, channel)), None)
                if conn is not None:
                    by_channel[channel.id] = conn
            if not by_channel:
                continue
            try:
                for channel_id, log_time, data in file.messages(by_channel):
                    yield by_channel[channel_id], log_time, data
            except ReaderError as err:
                raise ReaderError(f"bag {self.path}: {err}") from err


def _mcap_files(
    reader: Reader, opened: dict[Path, McapFile]
) -> list[tuple[McapReader, McapFile]] | None:
    """Open the MCAP files of a bag that rosbags opened; None where rosbags must read.

    ``opened``: files opened already, by resolved path (the bag's own ``*.mcap``).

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
        path = Path(str(storage.path))
        file = opened.get(path.resolve())
        if file is None:  # a file rosbags decompressed
            file = McapFile(path)
            file.open()
        files.append((storage, file))
    return files


def _same_topic(conn: Connection, channel: Connection) -> bool:
    """Return whether a storage file's channel is a topic of ``metadata.yaml`` (rosbags' match)."""
    return (
        conn.topic == channel.topic
        and conn.msgtype == channel.msgtype
        and conn.ext == channel.ext
        and (not channel.digest or not conn.digest or conn.digest == channel.digest)
    )


def _check_topics(
    connections: list[Connection], files: list[tuple[McapReader, McapFile]] | None
) -> None:
    """Check that each topic of ``metadata.yaml`` with messages is a channel of the storage.

    A topic whose name, type, type hash or QoS in ``metadata.yaml`` matches no channel of the
    MCAP files would read as a topic without messages; the count check of
    :meth:`BagReader.messages` finds it only when that topic is read.
    """
    if files is None:
        return
    channels = [channel for storage, _ in files for channel in storage.connections]
    for conn in connections:
        if conn.msgcount and not any(_same_topic(conn, channel) for channel in channels):
            raise ReaderError(
                f"metadata.yaml lists {conn.msgcount} message(s) on {conn.topic} "
                f"({conn.msgtype}), but no storage file has that topic with that type, type "
                "hash and QoS"
            )


#: The ``library`` of the MCAP files tri_node writes (:data:`tri_node.bag.mcap_format.LIBRARY`).
_TRI_NODE_LIBRARY = "tri_node "


def _check_metadata(path: Path, files: list[tuple[McapReader, McapFile]] | None) -> None:
    """Check ``metadata.yaml`` against the metadata that a bag tri_node wrote keeps inside.

    :class:`tri_node.bag.BagWriter` writes ``metadata.yaml`` from the very metadata it puts in
    its MCAP file's last ``rosbag2`` Metadata record (inside the data section, which its CRC
    covers): so ``metadata.yaml``, which no CRC covers, must be that text under
    ``rosbag2_bagfile_information:``. Only for a bag of one MCAP file whose header names
    tri_node as its writer; rosbag2's own bags are not compared.
    """
    if files is None or len(files) != 1 or not files[0][1].library.startswith(_TRI_NODE_LIBRARY):
        return
    file = files[0][1]
    found = file.metadata("rosbag2")
    if found is None or "serialized_metadata" not in found[1]:
        return
    offset, record = found
    inner = record["serialized_metadata"].split("\n")
    expected = ["rosbag2_bagfile_information:", *(f"  {line}" for line in inner)]
    text = (path / "metadata.yaml").read_bytes().decode(errors="replace")
    lines = text.replace("\r\n", "\n").removesuffix("\n").split("\n")
    if lines == expected:
        return
    line = next(
        (k for k, (a, b) in enumerate(zip(lines, expected, strict=False)) if a != b),
        min(len(lines), len(expected)),
    )
    ours = repr(lines[line]) if line < len(lines) else "the end of the file"
    theirs = repr(expected[line]) if line < len(expected) else "the end of the record"
    raise ReaderError(
        f"metadata.yaml differs from the metadata stored in {file.path.name} (the rosbag2 "
        f"Metadata record at byte {offset}) at line {line + 1}: {ours} against {theirs}; one of "
        "them is corrupt (or metadata.yaml was edited)"
    )


def _describe(err: BaseException) -> str:
    """One line saying what ``err`` is (a YAML parser's several lines: the first and where)."""
    text = str(err).strip() or type(err).__name__
    if "\n" in text:
        first, *rest = text.split("\n")
        where = re.search(r"line \d+, column \d+", " ".join(rest))
        text = first.strip() + (f" (at {where.group()})" if where else "")
    if isinstance(err, (RosbagsReaderError, ReaderError)):
        return text
    return f"{type(err).__name__}: {text}"
