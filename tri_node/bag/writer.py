"""Writing rosbag2 directories (MCAP storage, metadata version 9) with ``rosbags``, atomically.

Bags are written the way ROS 2 Jazzy writes them: a directory holding ``metadata.yaml``
(version 9, the offered QoS profiles of every topic as a YAML list, RIHS01 type hashes) and an
``.mcap`` file whose messages are CDR-serialised ``sensor_msgs`` types named as in ROS 2
(``sensor_msgs/msg/PointCloud2``). :class:`BagWriter` builds the bag in a temporary sibling
directory and renames it into place only when it is complete, so a failed or interrupted write
never leaves a half-written bag behind.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from rosbags.interfaces import (
    Connection,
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
    StoragePlugin,
    Writer,
)
from rosbags.rosbag2 import WriterError as RosbagsWriterError

from tri_node.bag.errors import WriterError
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
    WriterError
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
            raise WriterError(f"{self.path} exists; refusing to overwrite it (use --force)")
        parent = self.path.parent
        if not parent.is_dir():
            raise WriterError(f"cannot write {self.path}: directory {parent} does not exist")
        self._tmpdir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=parent))
        bag_dir = self._tmpdir / self.path.name
        try:
            writer = Writer(bag_dir, version=9, storage_plugin=StoragePlugin.MCAP)
            if self._compress:
                writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            for key, value in self._custom.items():
                writer.set_custom_data(key, value)
            writer.open()
        except (RosbagsWriterError, OSError) as err:
            self._cleanup()
            raise WriterError(f"cannot create bag {self.path}: {err}") from err
        self._writer = writer

    def _open_writer(self) -> Writer:
        if self._writer is None:
            raise WriterError(f"bag {self.path} is not open for writing")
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
        WriterError
            If the topic was added already or the type is unknown.
        """
        writer = self._open_writer()
        if topic in self._connections:
            raise WriterError(f"topic {topic} was added to {self.path} twice")
        if msgtype not in typestore().types:
            raise WriterError(f"unknown message type {msgtype!r} for topic {topic}")
        try:
            conn = writer.add_connection(
                topic,
                msgtype,
                typestore=typestore(),
                serialization_format="cdr",
                offered_qos_profiles=list(qos),
            )
        except RosbagsWriterError as err:
            raise WriterError(f"cannot add topic {topic} to {self.path}: {err}") from err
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
            raise WriterError(f"cannot serialise a {conn.msgtype} for {topic}: {err}") from err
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
            raise WriterError(f"log_time must be >= 0 ns, got {log_time}")
        try:
            self._open_writer().write(conn, int(log_time), data)
        except (RosbagsWriterError, OSError) as err:
            raise WriterError(f"cannot write to {self.path}: {err}") from err
        self._counts[topic] += 1

    def _connection(self, topic: str) -> Connection:
        try:
            return self._connections[topic]
        except KeyError:
            raise WriterError(
                f"topic {topic} was not added to {self.path} (add_topic first); topics: "
                f"{sorted(self._connections)}"
            ) from None

    def close(self) -> None:
        """Finish the bag and move it to ``path`` (replacing it if ``force``)."""
        writer = self._open_writer()
        tmpdir = self._tmpdir
        if tmpdir is None:  # pragma: no cover - set together with the writer
            raise WriterError(f"bag {self.path} is not open for writing")
        try:
            writer.close()
        except (RosbagsWriterError, OSError) as err:
            self.abort()
            raise WriterError(f"cannot finish bag {self.path}: {err}") from err
        self._writer = None
        built = tmpdir / self.path.name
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
