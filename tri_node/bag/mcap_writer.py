"""Writing an MCAP file as ROS 2 Jazzy's rosbag2 lays it out, with every CRC.

:class:`McapWriter` writes a file the way Jazzy's MCAP storage plugin (``rosbag2_storage_mcap``,
through libmcap 1.3.0) does: the ``ros2`` profile, chunks of 768 KiB (optionally zstd at
libmcap's fastest level, kept only when it saves 2 %) that hold each schema and channel just
before the first message on it, one message index per channel after each chunk, ``Metadata``
records outside chunks, and a summary of every schema and channel, the statistics, the chunk
and metadata indexes, with a summary offset for each group present. Unlike rosbag2, which
leaves them out by default, it writes every CRC: each chunk's, the data section's and the
summary's.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import BinaryIO, Literal

# The zstd of rosbags' MCAP storage (the library rosbags itself depends on), so that tri_node
# writes compressed chunks with nothing beyond rosbags.
from rosbags.rosbag2.storage_mcap import zstd

from tri_node.bag.errors import WriterError
from tri_node.bag.mcap_format import (
    CHUNK_HEAD,
    CHUNK_SIZE,
    FOOTER,
    LIBRARY,
    MAGIC,
    MESSAGE_HEAD,
    NO_TIME,
    OP_CHANNEL,
    OP_CHUNK,
    OP_CHUNK_INDEX,
    OP_DATA_END,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_METADATA_INDEX,
    OP_SCHEMA,
    OP_STATISTICS,
    OP_SUMMARY_OFFSET,
    PROFILE,
    RECORD,
    U32,
    U64,
    ZSTD_LEVEL,
    crc32_combine,
)

__all__ = ["McapWriter"]

#: libmcap stores a chunk uncompressed when it is smaller than this (bytes) ...
_MIN_COMPRESSION_SIZE = 1024
#: ... or when compressing does not make it at least this many times smaller.
_MIN_COMPRESSION_RATIO = 1.02
#: Schema and channel ids are uint16, 0 meaning "none".
_MAX_ID = 0xFFFF


def _string(text: str) -> bytes:
    data = text.encode()
    return U32.pack(len(data)) + data


def _string_map(items: Mapping[str, str]) -> bytes:
    body = b"".join(_string(k) + _string(v) for k, v in items.items())
    return U32.pack(len(body)) + body


def _id_map(items: Mapping[int, int]) -> bytes:
    """``Map<uint16, uint64>``, in increasing key order."""
    body = b"".join(struct.pack("<HQ", k, v) for k, v in sorted(items.items()))
    return U32.pack(len(body)) + body


def _record(opcode: int, body: bytes) -> bytes:
    return RECORD.pack(opcode, len(body)) + body


class McapWriter:
    """Write one MCAP file as Jazzy's rosbag2 MCAP plugin lays it out, with every CRC.

    Call :meth:`open`, register schemas and channels, write messages and metadata records,
    then :meth:`close` (or :meth:`abort`). Channel and schema ids count from 1 in registration
    order; a channel's schema and channel records go into the chunk of its first message, so a
    channel without messages appears only in the summary (as libmcap does it).

    Parameters
    ----------
    path : Path
        File to create (it must not exist).
    compression : {"", "zstd"}, optional
        Chunk compression; a chunk that does not shrink by 2 % is stored uncompressed.
    chunk_size : int, optional
        A chunk is closed once its records reach this size (bytes).

    Raises
    ------
    OSError
        If the file cannot be created or written.
    WriterError
        On a message for an unknown channel or a channel with an unknown schema.
    """

    def __init__(
        self,
        path: Path,
        *,
        compression: Literal["", "zstd"] = "",
        chunk_size: int = CHUNK_SIZE,
    ) -> None:
        self.path = path
        self._compression = compression
        self._chunk_size = chunk_size
        self._file: BinaryIO | None = None
        self._offset = 0
        self._crc = 0  # of every byte written so far (the data section's CRC at DataEnd)
        self._schemas: list[bytes] = []  # records, id = position + 1
        self._channels: list[tuple[int, bytes]] = []  # (schema id, record), id = position + 1
        self._schemas_written: set[int] = set()
        self._counts: dict[int, int] = {}  # messages per channel, for channels written
        self._chunk = bytearray()
        self._chunk_start = NO_TIME
        self._chunk_end = 0
        self._index: dict[int, list[int]] = {}  # channel -> log_time, offset, ... in the chunk
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._message_start = NO_TIME
        self._message_end = 0

    def open(self) -> None:
        """Create the file and write the magic and the header (profile ``ros2``)."""
        self._file = self.path.open("xb")
        self._emit(MAGIC + _record(OP_HEADER, _string(PROFILE) + _string(LIBRARY)))

    def _out(self) -> BinaryIO:
        if self._file is None:
            raise WriterError(f"{self.path.name} is not open for writing")
        return self._file

    def _emit(self, data: bytes) -> None:
        self._out().write(data)
        self._crc = zlib.crc32(data, self._crc)
        self._offset += len(data)

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Register a schema (``ros2msg`` text for ROS 2) and return its id."""
        schema_id = len(self._schemas) + 1
        if schema_id > _MAX_ID:
            raise WriterError(f"{self.path.name}: an MCAP file holds at most {_MAX_ID} schemas")
        body = struct.pack("<H", schema_id) + _string(name) + _string(encoding)
        self._schemas.append(_record(OP_SCHEMA, body + U32.pack(len(data)) + data))
        return schema_id

    def add_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: Mapping[str, str]
    ) -> int:
        """Register a channel and return its id."""
        if not 0 <= schema_id <= len(self._schemas):
            raise WriterError(f"{self.path.name}: channel {topic} names unknown schema {schema_id}")
        channel_id = len(self._channels) + 1
        if channel_id > _MAX_ID:
            raise WriterError(f"{self.path.name}: an MCAP file holds at most {_MAX_ID} channels")
        body = struct.pack("<HH", channel_id, schema_id) + _string(topic)
        body += _string(message_encoding) + _string_map(metadata)
        self._channels.append((schema_id, _record(OP_CHANNEL, body)))
        return channel_id

    def write_message(
        self, channel_id: int, log_time: int, data: bytes | memoryview, *, sequence: int = 0
    ) -> None:
        """Append a message (its publish time is its log time) to the open chunk."""
        chunk = self._chunk
        if channel_id not in self._counts:
            if not 1 <= channel_id <= len(self._channels):
                raise WriterError(f"{self.path.name}: no channel {channel_id}")
            schema_id, channel = self._channels[channel_id - 1]
            if schema_id and schema_id not in self._schemas_written:
                chunk += self._schemas[schema_id - 1]
                self._schemas_written.add(schema_id)
            chunk += channel
            self._counts[channel_id] = 0
        offset = len(chunk)
        size = len(data)
        chunk += MESSAGE_HEAD.pack(OP_MESSAGE, 22 + size, channel_id, sequence, log_time, log_time)
        chunk += data
        self._counts[channel_id] += 1
        self._index.setdefault(channel_id, []).extend((log_time, offset))
        self._chunk_start = min(self._chunk_start, log_time)
        self._chunk_end = max(self._chunk_end, log_time)
        if len(chunk) >= self._chunk_size:
            self._write_chunk()

    def _write_chunk(self) -> None:
        out = self._out()
        records = self._chunk
        size = len(records)
        crc = zlib.crc32(records)
        compression = ""
        payload: bytes | bytearray = records
        if self._compression == "zstd" and size >= _MIN_COMPRESSION_SIZE:
            packed = zstd.compress(records, ZSTD_LEVEL)
            if size >= _MIN_COMPRESSION_RATIO * len(packed):
                compression, payload = "zstd", packed
        head = RECORD.pack(OP_CHUNK, 8 + 8 + 8 + 4 + 4 + len(compression) + 8 + len(payload))
        head += CHUNK_HEAD.pack(self._chunk_start, self._chunk_end, size, crc)
        head += _string(compression) + U64.pack(len(payload))
        start = self._offset
        out.write(head)
        out.write(payload)
        self._crc = zlib.crc32(head, self._crc)
        if payload is records:  # the chunk's CRC is that of these bytes
            self._crc = crc32_combine(self._crc, crc, size)
        else:
            self._crc = zlib.crc32(payload, self._crc)
        self._offset += len(head) + len(payload)
        length = self._offset - start
        index_start = self._offset
        offsets = {}
        for channel_id in sorted(self._index):
            entries = self._index[channel_id]
            offsets[channel_id] = self._offset
            body = struct.pack(f"<HI{len(entries)}Q", channel_id, 8 * len(entries), *entries)
            self._emit(_record(OP_MESSAGE_INDEX, body))
        body = struct.pack("<QQQQ", self._chunk_start, self._chunk_end, start, length)
        body += _id_map(offsets) + U64.pack(self._offset - index_start)
        body += _string(compression) + struct.pack("<QQ", len(payload), size)
        self._chunk_indexes.append(_record(OP_CHUNK_INDEX, body))
        self._message_start = min(self._message_start, self._chunk_start)
        self._message_end = max(self._message_end, self._chunk_end)
        self._chunk = bytearray()
        self._chunk_start, self._chunk_end = NO_TIME, 0
        self._index = {}

    def write_metadata(self, name: str, metadata: Mapping[str, str]) -> None:
        """Write a Metadata record (after closing the open chunk, as libmcap does)."""
        if self._chunk:
            self._write_chunk()
        record = _record(OP_METADATA, _string(name) + _string_map(metadata))
        offset = self._offset
        self._emit(record)
        index = struct.pack("<QQ", offset, len(record)) + _string(name)
        self._metadata_indexes.append(_record(OP_METADATA_INDEX, index))

    def close(self) -> None:
        """Write the last chunk, DataEnd, the summary, the footer and the magic; close the file."""
        out = self._out()
        if self._chunk:
            self._write_chunk()
        self._emit(_record(OP_DATA_END, U32.pack(self._crc)))
        summary_start = self._offset
        groups: list[tuple[int, bytes]] = [
            (OP_SCHEMA, b"".join(self._schemas)),
            (OP_CHANNEL, b"".join(record for _, record in self._channels)),
            (OP_STATISTICS, self._statistics()),
            (OP_CHUNK_INDEX, b"".join(self._chunk_indexes)),
            (OP_METADATA_INDEX, b"".join(self._metadata_indexes)),
        ]
        summary = b"".join(body for _, body in groups)
        offsets = b""
        position = summary_start
        for opcode, body in groups:
            if body:
                group = struct.pack("<BQQ", opcode, position, len(body))
                offsets += _record(OP_SUMMARY_OFFSET, group)
            position += len(body)
        footer = FOOTER.pack(OP_FOOTER, 20, summary_start, summary_start + len(summary), 0)
        covered = summary + offsets + footer[:-4]
        out.write(covered + U32.pack(zlib.crc32(covered)) + MAGIC)
        out.close()
        self._file = None

    def _statistics(self) -> bytes:
        messages = sum(self._counts.values())
        body = struct.pack(
            "<QHIIIIQQ",
            messages,
            len(self._schemas_written),
            len(self._counts),
            0,  # attachments
            len(self._metadata_indexes),
            len(self._chunk_indexes),
            self._message_start if messages else 0,
            self._message_end,
        )
        return _record(OP_STATISTICS, body + _id_map(self._counts))

    def abort(self) -> None:
        """Close the file without finishing it (idempotent)."""
        file, self._file = self._file, None
        if file is not None:
            file.close()
