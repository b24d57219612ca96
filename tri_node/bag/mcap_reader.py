"""Reading an MCAP file with every CRC it carries checked, in one pass over its data section.

:class:`McapFile` reads the files :class:`tri_node.bag.mcap_writer.McapWriter` writes, rosbag2's
own, or any indexed or unindexed MCAP file: it checks the summary CRC when it opens the file,
and :meth:`McapFile.messages` reads the data section once, from start to end, checking each
chunk's CRC as the chunk is read and the data section's at its end. A CRC of zero means "not
written" (rosbag2's default for chunks and the data section) and is not checked. Every failure
is a :class:`ReaderError` whose one-line message names the file and the record.
"""

from __future__ import annotations

import heapq
import struct
import zlib
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from io import BufferedReader
from operator import itemgetter
from pathlib import Path

# The codecs of rosbags' MCAP storage (lz4, zstd: the libraries rosbags itself depends on), so
# that tri_node reads compressed chunks with nothing beyond rosbags.
from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

from tri_node.bag.errors import ReaderError
from tri_node.bag.mcap_format import (
    CHANNEL_AND_TIME,
    CHUNK_HEAD,
    DATA_END,
    FOOTER,
    MAGIC,
    NO_TIME,
    OP_CHUNK,
    OP_CHUNK_INDEX,
    OP_DATA_END,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_METADATA,
    OP_METADATA_INDEX,
    RECORD,
    TAIL,
    U32,
    U64,
    crc32_combine,
)

__all__ = ["McapFile"]

_BY_TIME = itemgetter(0)


@dataclass(frozen=True)
class _ChunkEntry:
    """A chunk index record: where a chunk is, its time range and its channels."""

    offset: int
    start: int
    end: int
    channels: frozenset[int]  # empty: the file has no message indexes (any channel)


class McapFile:
    """One MCAP file to read, its summary CRC-checked on :meth:`open`.

    Parameters
    ----------
    path : Path
        The file.

    Raises
    ------
    ReaderError
        On :meth:`open`: the file is too short, lacks the magic or the footer, its summary
        fails its CRC check or is malformed; during :meth:`messages`: a record is cut short or
        malformed, a chunk or the data section fails its CRC check, a chunk cannot be
        decompressed, or (a file without chunk index) the messages are out of log-time order.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._chunks: tuple[_ChunkEntry, ...] = ()
        self._data_end = 0  # offset of the summary (or of the footer if there is none)
        self._data_crc: int | None = None  # DataEnd's CRC (0: none written; None: not found)
        self._metadata: dict[str, tuple[int, int]] = {}  # name -> offset, length (the last)
        self.library = ""
        self._opened = False

    def _fail(self, what: str) -> ReaderError:
        return ReaderError(f"{self.path.name}: {what}; the file is corrupt")

    def open(self) -> None:
        """Read the footer and the summary, and check the summary CRC."""
        with self.path.open("rb") as f:
            size = f.seek(0, 2)
            if size < len(MAGIC) + TAIL:
                raise self._fail(f"{size} bytes is too short for an MCAP file")
            f.seek(0)
            if f.read(len(MAGIC)) != MAGIC:
                raise self._fail("it does not start with the MCAP magic")
            footer = size - TAIL
            f.seek(footer)
            tail = f.read(TAIL)
            opcode, length, summary_start, offsets_start, stored = FOOTER.unpack_from(tail)
            if opcode != OP_FOOTER or length != 20 or tail[FOOTER.size :] != MAGIC:
                raise self._fail("it does not end with an MCAP footer and magic (truncated?)")
            first = summary_start or footer
            if not len(MAGIC) < first <= footer or (
                offsets_start and not first <= offsets_start <= footer
            ):
                raise self._fail(
                    f"its footer gives summary offsets {summary_start} and {offsets_start} "
                    f"outside the file's {size} bytes"
                )
            f.seek(first)
            covered = f.read(footer + FOOTER.size - 4 - first)
            f.seek(len(MAGIC))
            header = f.read(RECORD.size + 1024)  # profile and library: a few bytes
            # The DataEnd record ends the data section: its CRC says whether to compute one.
            self._data_crc = None
            if first - DATA_END.size >= len(MAGIC):
                f.seek(first - DATA_END.size)
                opcode, length, crc = DATA_END.unpack(f.read(DATA_END.size))
                if opcode == OP_DATA_END and length == 4:
                    self._data_crc = crc
        if stored:
            computed = zlib.crc32(covered)
            if computed != stored:
                raise self._fail(
                    f"the summary section (bytes {first} to {footer + FOOTER.size}) "
                    f"fails its CRC check (the footer says {stored:#010x}, the bytes give "
                    f"{computed:#010x})"
                )
        summary = covered[: (offsets_start or footer) - first] if summary_start else b""
        self._metadata = {}
        self._chunks = tuple(sorted(self._chunk_index(summary), key=lambda c: c.offset))
        self.library = _library(header)
        self._data_end = first
        self._opened = True

    def _chunk_index(self, summary: bytes) -> Iterator[_ChunkEntry]:
        position = 0
        try:
            while position < len(summary):
                opcode, length = RECORD.unpack_from(summary, position)
                body = position + RECORD.size
                position = body + length
                if position > len(summary):
                    raise struct.error("record runs past the summary")
                if opcode == OP_CHUNK_INDEX:
                    start, end, offset, _ = struct.unpack_from("<QQQQ", summary, body)
                    (size,) = U32.unpack_from(summary, body + 32)
                    offsets = summary[body + 36 : body + 36 + size]
                    if len(offsets) != size or size % 10:
                        raise struct.error("bad message index offsets")
                    channels = frozenset(c for c, _ in struct.iter_unpack("<HQ", offsets))
                    yield _ChunkEntry(offset, start, end, channels)
                elif opcode == OP_METADATA_INDEX:
                    offset, size, name_size = struct.unpack_from("<QQI", summary, body)
                    name = summary[body + 20 : body + 20 + name_size]
                    if len(name) != name_size or body + 20 + name_size > position:
                        raise struct.error("bad metadata index name")
                    self._metadata[name.decode(errors="replace")] = (offset, size)
        except struct.error as err:
            raise self._fail(f"its summary section is malformed ({err})") from None

    def messages(self, channels: Collection[int]) -> Iterator[tuple[int, int, bytes]]:
        """Yield ``(channel id, log time (ns), data)`` of the messages on ``channels``.

        In log-time order, ties in storage order (a chunk's messages sorted by log time,
        chunks merged by start offset), when the file has a chunk index; in storage order
        otherwise (and the messages must then be in log-time order). The data section is read
        once, from start to end; each chunk's CRC is checked as it is read, the data section's
        at its end (after the last message has been yielded).

        Parameters
        ----------
        channels : collection of int
            Channel ids to read.

        Yields
        ------
        tuple of (int, int, bytes)
            Channel id, log time, the message's data.
        """
        if not self._opened:
            raise ReaderError(f"{self.path.name} is not open")
        wanted = frozenset(channels)
        with self.path.open("rb") as f:
            if self._chunks:
                yield from self._indexed(f, wanted)
            else:
                yield from self._unindexed(f, wanted)

    def verify(self) -> None:
        """Read the data section once and check its records and every CRC written in it.

        What :meth:`messages` checks, without keeping a message: the reader calls it to say
        which file and record are damaged when a bag cannot be opened.

        Raises
        ------
        ReaderError
            As :meth:`messages`.
        """
        if not self._opened:
            raise ReaderError(f"{self.path.name} is not open")
        with self.path.open("rb") as f:
            for _ in self._records(f, frozenset(), bool(self._chunks)):
                pass

    def _records(
        self, f: BufferedReader, wanted: frozenset[int], indexed: bool
    ) -> Iterator[tuple[int, list[tuple[int, int, bytes]]]]:
        """Walk the data section: ``(offset, messages)`` for each chunk and each message record.

        ``messages`` are ``(log time, channel id, data)`` on ``wanted`` channels, of a chunk
        (sorted by log time when ``indexed``) or of a message record outside chunks (only when
        not ``indexed``: an index does not list them). The data section's CRC is computed on
        the way (unless DataEnd says it was not written) and checked at DataEnd.
        """
        by_offset = {c.offset: c for c in self._chunks}
        check = self._data_crc != 0
        f.seek(0)
        crc = zlib.crc32(f.read(len(MAGIC)))
        position = len(MAGIC)
        end = self._data_end
        buffer = bytearray()  # reused from record to record
        while position < end:
            head = f.read(RECORD.size)
            if len(head) < RECORD.size:
                raise self._fail(f"the data section is cut short at byte {position}")
            opcode, length = RECORD.unpack(head)
            after = position + RECORD.size + length
            if after > end:
                raise self._fail(
                    f"the record at byte {position} (opcode {opcode:#04x}, {length} bytes) runs "
                    "past the data section"
                )
            take = opcode != OP_CHUNK or not indexed
            if not take:
                entry = by_offset.get(position)
                take = entry is not None and (
                    not entry.channels or not entry.channels.isdisjoint(wanted)
                )
            if not check and (not take or opcode not in (OP_CHUNK, OP_MESSAGE, OP_DATA_END)):
                f.seek(after)  # nothing to read in it, nor to add to a CRC
                position = after
                continue
            if len(buffer) < length:  # a new one: views of the old one may still be alive
                buffer = bytearray(max(length, 2 * len(buffer)))
            body = memoryview(buffer)[:length]
            if f.readinto(body) < length:
                raise self._fail(f"the record at byte {position} is cut short")
            if opcode == OP_DATA_END:
                (stored,) = U32.unpack_from(body) if length >= 4 else (0,)
                if check and stored and stored != crc:
                    raise self._fail(
                        f"the data section (bytes 0 to {position}) fails its CRC check (DataEnd "
                        f"says {stored:#010x}, the bytes give {crc:#010x})"
                    )
                return
            if opcode == OP_CHUNK:
                crc, found = self._chunk(
                    position, head, body, crc if check else None, wanted if take else None
                )
                if indexed:
                    found.sort(key=_BY_TIME)
                yield position, found
            else:
                if check:
                    crc = zlib.crc32(body, zlib.crc32(head, crc))
                if opcode == OP_MESSAGE and not indexed:
                    yield position, self._parse(head + bytes(body), wanted, position)
            position = after
        raise self._fail(f"its data section (bytes 0 to {end}) does not end with a DataEnd record")

    def metadata(self, name: str) -> tuple[int, dict[str, str]] | None:
        """Return the offset and the key-value map of the file's last Metadata record ``name``.

        Found through the summary's metadata index (None when the file has none or no record
        of that name). The record lies in the data section, whose CRC :meth:`messages` checks
        at its end; its fields are read here as they stand.

        Parameters
        ----------
        name : str
            The record's name (rosbag2 writes ``rosbag2``).

        Returns
        -------
        tuple of (int, dict of str to str) or None
            The record's offset (bytes) and its metadata.

        Raises
        ------
        ReaderError
            If the record is not where the index says, or is malformed.
        """
        if not self._opened:
            raise ReaderError(f"{self.path.name} is not open")
        if name not in self._metadata:
            return None
        offset, length = self._metadata[name]
        if not len(MAGIC) <= offset <= self._data_end - length or length < RECORD.size:
            raise self._fail(f"its metadata index puts {name!r} outside the data section")
        with self.path.open("rb") as f:
            f.seek(offset)
            record = f.read(length)
        try:
            opcode, size = RECORD.unpack_from(record)
            body = record[RECORD.size :]
            (name_size,) = U32.unpack_from(body)
            (map_size,) = U32.unpack_from(body, 4 + name_size)
            if opcode != OP_METADATA or size != len(body) or 8 + name_size + map_size != size:
                raise ValueError("its lengths do not match the index")
            if body[4 : 4 + name_size] != name.encode():
                raise ValueError("its name does not match the index")
            items = list(_strings(body, 8 + name_size))
        except (struct.error, ValueError) as err:  # UnicodeDecodeError is a ValueError
            raise self._fail(
                f"the Metadata record {name!r} at byte {offset} is malformed ({err})"
            ) from None
        if len(items) % 2:
            raise self._fail(f"the Metadata record {name!r} at byte {offset} is malformed")
        return offset, dict(zip(items[::2], items[1::2], strict=True))

    def _indexed(
        self, f: BufferedReader, wanted: frozenset[int]
    ) -> Iterator[tuple[int, int, bytes]]:
        # A message can go once no chunk still to be read can hold an earlier one: chunks after
        # position p start no earlier than floor[k], k the first chunk past p. Later chunks win
        # ties, so messages at exactly that time can go too.
        chunks = self._chunks
        floor = [NO_TIME + 1] * (len(chunks) + 1)
        for k in range(len(chunks) - 1, -1, -1):
            floor[k] = min(chunks[k].start, floor[k + 1])
        heap: list[tuple[int, int, int, int, bytes]] = []
        k = 0
        for position, found in self._records(f, wanted, True):
            while k < len(chunks) and chunks[k].offset <= position:
                k += 1
            bound = floor[k]
            if not heap and (not found or found[-1][0] <= bound):
                for log_time, channel, data in found:
                    yield channel, log_time, data
                continue
            for i, (log_time, channel, data) in enumerate(found):
                heapq.heappush(heap, (log_time, position, i, channel, data))
            while heap and heap[0][0] <= bound:
                log_time, _, _, channel, data = heapq.heappop(heap)
                yield channel, log_time, data
        while heap:
            log_time, _, _, channel, data = heapq.heappop(heap)
            yield channel, log_time, data

    def _unindexed(
        self, f: BufferedReader, wanted: frozenset[int]
    ) -> Iterator[tuple[int, int, bytes]]:
        last = -1
        for position, found in self._records(f, wanted, False):
            for log_time, channel, data in found:
                if log_time < last:
                    raise ReaderError(
                        f"{self.path.name}: the message at byte {position} is older than the one "
                        "before it, and without a chunk index the messages cannot be put in "
                        "log-time order"
                    )
                last = log_time
                yield channel, log_time, data

    def _chunk(
        self,
        position: int,
        head: bytes,
        body: memoryview,
        crc: int | None,
        wanted: frozenset[int] | None,
    ) -> tuple[int, list[tuple[int, int, bytes]]]:
        """Return the data section's CRC after this chunk, and its messages on ``wanted``.

        ``crc`` None: no data-section CRC to carry (0 comes back); ``wanted`` None: the
        chunk's records are not read, only its bytes added to the CRC.
        """
        view = memoryview(body)
        try:
            start, end, size, stored = CHUNK_HEAD.unpack_from(view)
            (name_size,) = U32.unpack_from(view, CHUNK_HEAD.size)
            first = CHUNK_HEAD.size + 4 + name_size
            compression = bytes(view[CHUNK_HEAD.size + 4 : first]).decode()
            (records_size,) = U64.unpack_from(view, first)
        except (struct.error, UnicodeDecodeError):
            raise self._fail(f"the chunk at byte {position} has a malformed header") from None
        first += 8
        last = first + records_size
        if last > len(view):
            raise self._fail(f"the chunk at byte {position} holds more bytes than its record")
        records = view[first:last]
        checked = None
        if crc is None:
            crc = 0
        elif wanted is not None and compression == "" and stored:
            # The chunk's CRC is that of these very bytes: one pass gives both.
            checked = zlib.crc32(records)
            crc = zlib.crc32(view[:first], zlib.crc32(head, crc))
            crc = crc32_combine(crc, checked, records_size)
            crc = zlib.crc32(view[last:], crc)
        else:
            crc = zlib.crc32(view, zlib.crc32(head, crc))
        if wanted is None:
            return crc, []
        raw: bytes | memoryview = records
        if compression:
            codec = DECOMPRESSORS.get(compression)
            if codec is None:
                raise ReaderError(
                    f"{self.path.name}: the chunk at byte {position} is compressed with "
                    f"{compression!r}, which tri_node cannot read (lz4 and zstd it can)"
                )
            try:
                raw = codec(bytes(records), size)
            except Exception as err:  # lz4 and zstd raise their own errors on bad data
                raise self._fail(
                    f"the chunk at byte {position} does not decompress ({compression}: {err})"
                ) from None
        if len(raw) != size:
            raise self._fail(
                f"the chunk at byte {position} holds {len(raw)} bytes of records, not {size}"
            )
        if stored:
            if checked is None:
                checked = zlib.crc32(raw)
            if checked != stored:
                raise self._fail(
                    f"the chunk at byte {position} (log times {start} to {end} ns) fails its CRC "
                    f"check (the chunk says {stored:#010x}, its records give {checked:#010x})"
                )
        return crc, self._parse(raw, wanted, position)

    def _parse(
        self, raw: bytes | memoryview, wanted: frozenset[int], position: int
    ) -> list[tuple[int, int, bytes]]:
        """``(log time, channel id, data)`` of the Message records in ``raw`` on ``wanted``."""
        out = []
        at = 0
        size = len(raw)
        while at < size:
            if at + RECORD.size > size:
                raise self._fail(f"the records of the chunk at byte {position} end mid-record")
            opcode, length = RECORD.unpack_from(raw, at)
            body = at + RECORD.size
            at = body + length
            if at > size:
                raise self._fail(
                    f"a record in the chunk at byte {position} runs past the chunk's records"
                )
            if opcode == OP_MESSAGE:
                if length < 22:
                    raise self._fail(
                        f"a message in the chunk at byte {position} is {length} bytes long"
                    )
                channel, log_time = CHANNEL_AND_TIME.unpack_from(raw, body)
                if channel in wanted:
                    out.append((log_time, channel, bytes(raw[body + 22 : at])))
        return out


def _strings(data: bytes, at: int) -> Iterator[str]:
    """Yield the MCAP strings (``uint32`` length, then UTF-8) from ``at`` to the end of ``data``."""
    while at < len(data):
        (size,) = U32.unpack_from(data, at)
        text = data[at + 4 : at + 4 + size]
        if len(text) != size:
            raise ValueError("a string runs past the record")
        yield text.decode()
        at += 4 + size


def _library(header: bytes) -> str:
    """Return the ``library`` of a Header record's bytes (empty if they are not one)."""
    try:
        opcode, length = RECORD.unpack_from(header)
        (profile,) = U32.unpack_from(header, RECORD.size)
        at = RECORD.size + 4 + profile
        (size,) = U32.unpack_from(header, at)
        if opcode != OP_HEADER or 8 + profile + size != length or at + 4 + size > len(header):
            return ""
        return header[at + 4 : at + 4 + size].decode()
    except (struct.error, UnicodeDecodeError):
        return ""
