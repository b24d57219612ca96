"""The MCAP records of rosbag2's storage: opcodes, layouts, constants and CRC-32 arithmetic.

Shared by :mod:`tri_node.bag.mcap_writer` and :mod:`tri_node.bag.mcap_reader`. Records are
``<opcode: uint8><content length: uint64><content>``, integers little-endian (the MCAP
specification, format version 0).
"""

from __future__ import annotations

import struct
from functools import lru_cache

from tri_node import __version__

__all__ = [
    "CHANNEL_AND_TIME",
    "CHUNK_HEAD",
    "CHUNK_SIZE",
    "DATA_END",
    "FOOTER",
    "LIBRARY",
    "MAGIC",
    "MESSAGE_HEAD",
    "NO_TIME",
    "OP_CHANNEL",
    "OP_CHUNK",
    "OP_CHUNK_INDEX",
    "OP_DATA_END",
    "OP_FOOTER",
    "OP_HEADER",
    "OP_MESSAGE",
    "OP_MESSAGE_INDEX",
    "OP_METADATA",
    "OP_METADATA_INDEX",
    "OP_SCHEMA",
    "OP_STATISTICS",
    "OP_SUMMARY_OFFSET",
    "PROFILE",
    "RECORD",
    "TAIL",
    "U32",
    "U64",
    "ZSTD_LEVEL",
    "crc32_combine",
]

#: The magic that opens and closes an MCAP file (format version 0).
MAGIC = b"\x89MCAP0\r\n"
#: The MCAP profile of ROS 2 bags.
PROFILE = "ros2"
#: The ``library`` field of the header (rosbag2 writes libmcap's, ``libmcap 1.3.0``).
LIBRARY = f"tri_node {__version__}"
#: libmcap's default chunk size, which Jazzy's plugin keeps unless a preset changes it (bytes).
CHUNK_SIZE = 768 * 1024
#: libmcap's ``CompressionLevel::Fastest`` for zstd, the level of Jazzy's ``zstd_fast`` preset.
ZSTD_LEVEL = -5
#: The largest time (ns) rosbag2 can hold (int64), and its "no message yet".
NO_TIME = 2**63 - 1

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_STATISTICS = 0x0B
OP_METADATA = 0x0C
OP_METADATA_INDEX = 0x0D
OP_SUMMARY_OFFSET = 0x0E
OP_DATA_END = 0x0F

#: Opcode and content length of a record.
RECORD = struct.Struct("<BQ")
#: Footer: opcode, length (20), summary_start, summary_offset_start, summary_crc.
FOOTER = struct.Struct("<BQQQI")
#: The footer record and the closing magic.
TAIL = FOOTER.size + len(MAGIC)
#: A Message record up to its data: opcode, length, channel_id, sequence, log_time, publish_time.
MESSAGE_HEAD = struct.Struct("<BQHIQQ")
#: The fixed start of a Chunk record's content: start and end time, uncompressed size and CRC.
CHUNK_HEAD = struct.Struct("<QQQI")
#: A DataEnd record: opcode, length (4), data_section_crc.
DATA_END = struct.Struct("<BQI")
#: channel_id and log_time of a Message record's content.
CHANNEL_AND_TIME = struct.Struct("<H4xQ")
U32 = struct.Struct("<I")
U64 = struct.Struct("<Q")


# --------------------------------------------------------------------------------------------
# CRC-32 arithmetic
# --------------------------------------------------------------------------------------------

_CRC_POLYNOMIAL = 0xEDB88320  # CRC-32 (ISO-HDLC, as zlib), bit-reflected


def _multiply(a: int, b: int) -> int:
    """Return ``a * b`` modulo the CRC-32 polynomial (bit-reflected, as zlib's ``multmodp``)."""
    if a == 0:
        return 0
    m = 1 << 31
    p = 0
    while True:
        if a & m:
            p ^= b
            if a & (m - 1) == 0:
                return p
        m >>= 1
        b = (b >> 1) ^ _CRC_POLYNOMIAL if b & 1 else b >> 1


def _powers() -> tuple[int, ...]:
    """``x^(2^k)`` modulo the polynomial for k = 0..31."""
    out = []
    p = 1 << 30  # x^1
    for _ in range(32):
        out.append(p)
        p = _multiply(p, p)
    return tuple(out)


_X2N = _powers()


def crc32_combine(crc1: int, crc2: int, length2: int) -> int:
    """Return the CRC-32 of ``a + b`` from ``crc1 = crc32(a)``, ``crc2 = crc32(b)`` and ``len(b)``.

    As zlib's ``crc32_combine`` (which Python's zlib does not expose): a few dozen integer
    operations instead of a pass over ``b``, so a chunk's CRC also serves the CRC of the data
    section around it.

    Parameters
    ----------
    crc1, crc2 : int
        CRC-32 values (``zlib.crc32``) of the first and the second part.
    length2 : int
        Length of the second part (bytes), >= 0.

    Returns
    -------
    int
        ``zlib.crc32(a + b)``.
    """
    return _multiply(_shift(length2), crc1) ^ crc2


@lru_cache(maxsize=256)
def _shift(length: int) -> int:
    """``x^(8 * length)`` modulo the polynomial, by the binary expansion of ``length``."""
    p = 1 << 31  # x^0
    k = 3  # bytes to bits
    while length:
        if length & 1:
            p = _multiply(_X2N[k & 31], p)
        length >>= 1
        k += 1
    return p
