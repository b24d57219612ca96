"""Writing rosbag2 directories as ROS 2 Jazzy's rosbag2 writes them (MCAP storage), atomically.

A bag is a directory holding ``metadata.yaml`` (version 9: the offered QoS profiles of every
topic as a YAML list, RIHS01 type hashes, ``ros_distro: jazzy``) and one storage file named as
Jazzy's sequential writer names it, ``<bag>_0.mcap`` (the pattern ``ros2 bag reindex`` looks
for). The MCAP file is laid out as Jazzy's MCAP storage plugin writes it
(:mod:`tri_node.bag.mcap_writer`): CDR-serialised messages under their ROS 2 type names
(``sensor_msgs/msg/PointCloud2``), each channel's ``offered_qos_profiles`` and
``topic_type_hash``, and the ``rosbag2`` metadata record holding the serialised bag metadata
(once when the bag is opened, once when it is closed); unlike Jazzy's, it carries every CRC
(chunks, data section, summary). :class:`BagWriter` builds the bag in a temporary sibling
directory and renames it into place only when it is complete, so a failed or interrupted write
never leaves a half-written bag behind.
"""

from __future__ import annotations

import re
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

from tri_node.bag.errors import WriterError
from tri_node.bag.mcap_writer import McapWriter
from tri_node.bag.messages import typestore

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

#: ``ros_distro`` in the metadata (Jazzy's recorder takes it from ``$ROS_DISTRO``).
ROS_DISTRO = "jazzy"
#: Jazzy's ``starting_time`` of a bag without messages (``nanoseconds::max()``).
_NO_START = 2**63 - 1


# --------------------------------------------------------------------------------------------
# The metadata, as rosbag2_storage serialises it
# --------------------------------------------------------------------------------------------


def _qos_fields(qos: Qos) -> dict[str, Any]:
    """One offered QoS profile, its fields in rosbag2's order, policies by their v9 names."""
    return {
        "history": qos.history.name.lower(),
        "depth": qos.depth,
        "reliability": qos.reliability.name.lower(),
        "durability": qos.durability.name.lower(),
        "deadline": {"sec": qos.deadline.sec, "nsec": qos.deadline.nsec},
        "lifespan": {"sec": qos.lifespan.sec, "nsec": qos.lifespan.nsec},
        "liveliness": qos.liveliness.name.lower(),
        "liveliness_lease_duration": {
            "sec": qos.liveliness_lease_duration.sec,
            "nsec": qos.liveliness_lease_duration.nsec,
        },
        "avoid_ros_namespace_conventions": qos.avoid_ros_namespace_conventions,
    }


#: A string that reads back as itself unquoted: a letter, ``_`` or ``/`` first, no ``:``, ``#``
#: or quote, no space at the end.
_PLAIN = re.compile(r"[A-Za-z_/](?:[-A-Za-z0-9_./,=+ ]*[-A-Za-z0-9_./,=+])?")
#: Plain words that YAML 1.1 or 1.2 reads as booleans or null.
_RESERVED = {"y", "n", "yes", "no", "on", "off", "true", "false", "null"}
#: Escapes of a double-quoted YAML scalar.
_ESCAPES = {'"': '\\"', "\\": "\\\\", "\n": "\\n", "\t": "\\t", "\r": "\\r"}


def _scalar(value: Any) -> str:
    """One YAML scalar, as yaml-cpp writes it: ``~``, ``true``, ``12``, plain or double-quoted."""
    if value is None:
        return "~"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    text = str(value)
    if _PLAIN.fullmatch(text) and text.lower() not in _RESERVED:
        return text
    return '"' + "".join(_escape(c) for c in text) + '"'


def _escape(char: str) -> str:
    if char in _ESCAPES:
        return _ESCAPES[char]
    code = ord(char)
    if 0x20 <= code < 0x7F:
        return char
    if code < 0x100:
        return f"\\x{code:02x}"
    return f"\\u{code:04x}" if code < 0x10000 else f"\\U{code:08x}"


def _mapping_lines(data: Mapping[str, Any], indent: int) -> list[str]:
    pad = " " * indent
    lines = []
    for key, value in data.items():
        if isinstance(value, Mapping) and value:
            lines.append(f"{pad}{_scalar(key)}:")
            lines += _mapping_lines(value, indent + 2)
        elif isinstance(value, list) and value:
            lines.append(f"{pad}{_scalar(key)}:")
            lines += _sequence_lines(value, indent + 2)
        elif isinstance(value, Mapping | list):  # empty
            lines.append(f"{pad}{_scalar(key)}: {'{}' if isinstance(value, Mapping) else '[]'}")
        else:
            lines.append(f"{pad}{_scalar(key)}: {_scalar(value)}")
    return lines


def _sequence_lines(items: Sequence[Any], indent: int) -> list[str]:
    lines = []
    for item in items:
        if isinstance(item, Mapping) and item:
            inner = _mapping_lines(item, indent + 2)
            inner[0] = " " * indent + "- " + inner[0][indent + 2 :]
            lines += inner
        else:
            lines.append(" " * indent + "- " + _scalar(item))
    return lines


def yaml_text(data: Mapping[str, Any] | Sequence[Any]) -> str:
    """Return ``data`` as YAML the way yaml-cpp writes rosbag2's metadata (no final newline).

    Block style, keys in the given order, a list indented under its key, ``~`` for null,
    strings plain where they read back as strings and double-quoted otherwise.

    Parameters
    ----------
    data : mapping or sequence
        Nested mappings (str keys) and lists of str, int, bool and None.

    Returns
    -------
    str
        The YAML text; ``[]`` for an empty sequence, ``{}`` for an empty mapping.
    """
    if isinstance(data, Mapping):
        lines = _mapping_lines(data, 0)
        return "\n".join(lines) or "{}"
    return "\n".join(_sequence_lines(data, 0)) or "[]"


def offered_qos_text(profiles: Sequence[Qos]) -> str:
    """Return the ``offered_qos_profiles`` string of an MCAP channel, as Jazzy writes it.

    rosbag2_storage's ``serialize_rclcpp_qos_vector``: a YAML block sequence of the profiles
    (policies by name, durations as ``sec``/``nsec``), no final newline; ``[]`` for none.

    Parameters
    ----------
    profiles : sequence of rosbags.interfaces.Qos
        Offered QoS profiles.

    Returns
    -------
    str
        The YAML text.
    """
    return yaml_text([_qos_fields(q) for q in profiles])


def _unicode(text: str) -> bool:
    """Whether ``text`` has a UTF-8 encoding (no lone surrogate)."""
    try:
        text.encode()
    except UnicodeEncodeError:
        return False
    return True


@dataclass(frozen=True)
class _Topic:
    """A topic of the bag being written."""

    name: str
    msgtype: str
    qos: tuple[Qos, ...]
    type_hash: str  # RIHS01
    channel: int  # MCAP channel id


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

    The directory holds ``metadata.yaml`` and ``<name>_0.mcap`` (``<name>`` the directory's
    name), as Jazzy's ``ros2 bag record`` writes them.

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
    WriterError
        If ``path`` exists and ``force`` is false, its parent directory does not exist, or a
        ``custom_data`` value is not a string.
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
        self._storage: McapWriter | None = None
        self._file_name = f"{self.path.name}_0.mcap"
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        self._start = _NO_START
        self._end = 0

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
            raise WriterError(f"{self.path} exists; refusing to overwrite it (use --force)")
        parent = self.path.parent
        if not parent.is_dir():
            raise WriterError(f"cannot write {self.path}: directory {parent} does not exist")
        for key, value in self._custom.items():
            if not (isinstance(key, str) and isinstance(value, str) and _unicode(key + value)):
                raise WriterError(
                    f"cannot create bag {self.path}: custom_data holds (Unicode) strings only, "
                    f"got {key!r}: {value!r}"
                )
        self._tmpdir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=parent))
        bag_dir = self._tmpdir / self.path.name
        try:
            bag_dir.mkdir()
            storage = McapWriter(
                bag_dir / self._file_name, compression="zstd" if self._compress else ""
            )
            storage.open()
            # As Jazzy's sequential writer: the metadata so far, once on opening ...
            storage.write_metadata("rosbag2", {"serialized_metadata": self._serialized()})
        except OSError as err:
            self._cleanup()
            raise WriterError(f"cannot create bag {self.path}: {err}") from err
        self._storage = storage

    def _open_storage(self) -> McapWriter:
        if self._storage is None:
            raise WriterError(f"bag {self.path} is not open for writing")
        return self._storage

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
        WriterError
            If the topic was added already or the type is unknown.
        """
        storage = self._open_storage()
        if topic in self._topics:
            raise WriterError(f"topic {topic} was added to {self.path} twice")
        store = typestore()
        if msgtype not in store.types:
            raise WriterError(f"unknown message type {msgtype!r} for topic {topic}")
        try:
            type_hash = store.hash_rihs01(msgtype)
            schema = self._schemas.get(msgtype)
            if schema is None:
                text, _ = store.generate_msgdef(msgtype, ros_version=2)
                idl = text.startswith("=" * 80 + "\nIDL: ")
                schema = storage.add_schema(msgtype, "ros2idl" if idl else "ros2msg", text.encode())
                self._schemas[msgtype] = schema
            profiles = tuple(qos)
            channel = storage.add_channel(
                topic,
                "cdr",
                schema,
                {"offered_qos_profiles": offered_qos_text(profiles), "topic_type_hash": type_hash},
            )
        except Exception as err:  # rosbags raises assorted errors on a type it cannot describe
            raise WriterError(f"cannot add topic {topic} to {self.path}: {err}") from err
        self._topics[topic] = _Topic(topic, msgtype, profiles, type_hash, channel)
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
        info = self._topic(topic)
        try:
            data = typestore().serialize_cdr(msg, info.msgtype)
        except Exception as err:  # rosbags raises assorted errors on a malformed message
            raise WriterError(f"cannot serialise a {info.msgtype} for {topic}: {err}") from err
        self.write_raw(topic, log_time, data)

    def write_raw(self, topic: str, log_time: int, data: bytes | memoryview) -> None:
        """Append an already CDR-serialised message.

        Parameters
        ----------
        topic : str
            A topic declared with :meth:`add_topic`.
        log_time : int
            Recording time (nanoseconds since the epoch), in [0, 2**63).
        data : bytes
            The serialised message.
        """
        info = self._topic(topic)
        if not 0 <= log_time < _NO_START + 1:
            raise WriterError(f"log_time must be in [0, 2**63) ns, got {log_time}")
        try:
            self._open_storage().write_message(info.channel, int(log_time), data)
        except OSError as err:
            raise WriterError(f"cannot write to {self.path}: {err}") from err
        self._counts[topic] += 1
        self._start = min(self._start, int(log_time))
        self._end = max(self._end, int(log_time))

    def _topic(self, topic: str) -> _Topic:
        try:
            return self._topics[topic]
        except KeyError:
            raise WriterError(
                f"topic {topic} was not added to {self.path} (add_topic first); topics: "
                f"{sorted(self._topics)}"
            ) from None

    def _metadata(self) -> dict[str, Any]:
        """Return the bag's metadata so far, fields in rosbag2's order (``BagMetadata`` v9)."""
        count = sum(self._counts.values())
        start = self._start
        duration = max(0, self._end - start) if count else 0
        return {
            "version": 9,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": t.name,
                        "type": t.msgtype,
                        "serialization_format": "cdr",
                        "offered_qos_profiles": [_qos_fields(q) for q in t.qos],
                        "type_description_hash": t.type_hash,
                    },
                    "message_count": self._counts[t.name],
                }
                for t in self._topics.values()
            ],
            # Storage compression (zstd chunks) is not bag compression: rosbag2 leaves these empty.
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self._file_name],
            "files": [
                {
                    "path": self._file_name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": count,
                }
            ],
            "custom_data": dict(sorted(self._custom.items())) or None,
            "ros_distro": ROS_DISTRO,
        }

    def _serialized(self) -> str:
        """``serialized_metadata`` of the ``rosbag2`` record: the metadata, unwrapped."""
        return yaml_text(self._metadata())

    def close(self) -> None:
        """Finish the bag and move it to ``path`` (replacing it if ``force``)."""
        storage = self._open_storage()
        tmpdir = self._tmpdir
        if tmpdir is None:  # pragma: no cover - set together with the storage
            raise WriterError(f"bag {self.path} is not open for writing")
        built = tmpdir / self.path.name
        try:
            # ... and once, complete, on closing; then metadata.yaml, as Jazzy's writer does.
            storage.write_metadata("rosbag2", {"serialized_metadata": self._serialized()})
            storage.close()
            text = yaml_text({"rosbag2_bagfile_information": self._metadata()}) + "\n"
            (built / "metadata.yaml").write_text(text, encoding="utf-8")
        except OSError as err:
            self.abort()
            raise WriterError(f"cannot finish bag {self.path}: {err}") from err
        self._storage = None
        try:
            if self.path.exists():
                old = tmpdir / ".replaced"
                self.path.rename(old)
            built.rename(self.path)
        except OSError as err:
            self._cleanup()
            raise WriterError(f"cannot move the finished bag to {self.path}: {err}") from err
        self._cleanup()

    def abort(self) -> None:
        """Discard the bag being written; ``path`` is left untouched."""
        storage, self._storage = self._storage, None
        if storage is not None:
            try:
                storage.abort()
            except Exception:
                pass
        self._cleanup()

    def _cleanup(self) -> None:
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None
