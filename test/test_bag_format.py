"""The bags tri_node writes are laid out as ROS 2 Jazzy's rosbag2 writes them, with every CRC.

Sections: the storage files as Jazzy writes them (names, ``metadata.yaml``, channel metadata,
the ``rosbag2`` metadata record), read by the MCAP reference reader with every CRC checked and
by rosbags, for every kind of bag the project writes (small ones with ``BagWriter``, zstd
chunks, several chunks, no messages, ``tri_node simulate``, ``tri_node replay``); the reader's
CRC checks (a bit flipped in a chunk, a message index, the summary); reading bags without CRCs
(rosbags-written, as tri_node wrote them before, and MCAP files without a chunk index); the
order of the messages against rosbags'; the CRC arithmetic.

The facts checked come from Jazzy's sources: ``rosbag2_storage_mcap/src/mcap_storage.cpp``
(channel metadata keys, the ``rosbag2`` record, profile ``ros2``),
``rosbag2_cpp/src/rosbag2_cpp/writers/sequential_writer.cpp`` (``<bag>_0`` names, the record
written on opening and on closing, ``ros_distro``), ``rosbag2_storage/include/rosbag2_storage/
yaml.hpp`` (the field order of the metadata), ``rosbag2_storage/src/rosbag2_storage/qos.cpp``
(the QoS text) and ``rosbag2_cpp/src/rosbag2_cpp/reindexer.cpp`` (the file-name pattern).
"""

from __future__ import annotations

import random
import re
import shutil
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, DataEnd, Footer, MessageIndex, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import IndexType, Writer
from rosbags.rosbag2 import Reader, StoragePlugin
from rosbags.rosbag2 import Writer as RosbagsWriter
from rosbags.rosbag2.metadata import parse_qos
from ruamel.yaml import YAML

from tri_node.bag import (
    CAMERA_INFO,
    IMAGE,
    POINT_CLOUD2,
    RELIABLE_QOS,
    SENSOR_DATA_QOS,
    BagReader,
    BagWriter,
    ReaderError,
    WriterError,
    messages,
    replay,
    typestore,
)
from tri_node.bag.mcap_format import CHUNK_SIZE, crc32_combine
from tri_node.bag.mcap_reader import McapFile
from tri_node.bag.writer import offered_qos_text, yaml_text
from tri_node.data import simulate

#: rosbag2_cpp's Reindexer keeps the files whose names match this (``regex_bag_pattern_``).
REINDEX_PATTERN = re.compile(r".+_(\d+)\.([a-zA-Z0-9])+")
#: The fields of rosbag2_storage's BagMetadata, in the order its YAML encoder writes them.
METADATA_FIELDS = [
    "version",
    "storage_identifier",
    "duration",
    "starting_time",
    "message_count",
    "topics_with_message_count",
    "compression_format",
    "compression_mode",
    "relative_file_paths",
    "files",
    "custom_data",
    "ros_distro",
]
TOPIC_FIELDS = [
    "name",
    "type",
    "serialization_format",
    "offered_qos_profiles",
    "type_description_hash",
]
#: The channel metadata a Jazzy bag carries (``MCAPStorage::create_topic``).
CHANNEL_KEYS = ["offered_qos_profiles", "topic_type_hash"]
STAMP = 1_700_000_000_000_000_000


def load_yaml(text: str) -> Any:
    return YAML(typ="safe").load(text)


def metadata_of(bag: Path) -> dict[str, Any]:
    return dict(load_yaml((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"])


def storage_files(bag: Path) -> list[Path]:
    return sorted(bag.glob("*.mcap"))


def summary_crc(data: bytes) -> tuple[int, int]:
    """Return the (stored, computed) summary CRC of an MCAP file, computed from the spec."""
    footer = len(data) - 37
    summary_start, _, stored = struct.unpack_from("<QQI", data, footer + 9)
    return stored, zlib.crc32(data[summary_start or footer : footer + 25])


def check_jazzy_storage(bag: Path) -> None:
    """Assert that a bag's files are named, described and laid out as Jazzy writes them.

    Every file is read by the MCAP reference reader with CRC checks on (summary, every
    message, every chunk, the data section) and each CRC is there; the channels carry the
    metadata Jazzy's plugin writes and the last ``rosbag2`` record holds metadata.yaml's
    content.
    """
    info = metadata_of(bag)
    assert list(info) == METADATA_FIELDS
    assert info["ros_distro"] == "jazzy"
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    names = [p.name for p in storage_files(bag)]
    assert names == [f"{bag.name}_{k}.mcap" for k in range(len(names))] and names
    assert all(REINDEX_PATTERN.fullmatch(name) for name in names)
    assert info["relative_file_paths"] == names
    assert [f["path"] for f in info["files"]] == names
    topics = {
        t["topic_metadata"]["name"]: t["topic_metadata"] for t in info["topics_with_message_count"]
    }
    for topic in topics.values():
        assert list(topic) == TOPIC_FIELDS
    for path in storage_files(bag):
        data = path.read_bytes()
        stored, computed = summary_crc(data)
        assert stored != 0 and stored == computed
        with path.open("rb") as f:
            reader = make_reader(f, validate_crcs=True)
            header = reader.get_header()
            assert header.profile == "ros2"
            summary = reader.get_summary()
            assert summary is not None and summary.statistics is not None
            read = list(reader.iter_messages())
            assert len(read) == summary.statistics.message_count == info["message_count"]
            for channel in summary.channels.values():
                assert list(channel.metadata) == CHANNEL_KEYS
                assert channel.message_encoding == "cdr"
                topic = topics[channel.topic]
                assert channel.metadata["topic_type_hash"] == topic["type_description_hash"]
                assert channel.metadata["topic_type_hash"] == typestore().hash_rihs01(topic["type"])
                profiles = load_yaml(channel.metadata["offered_qos_profiles"])
                assert profiles == topic["offered_qos_profiles"]
                schema = summary.schemas[channel.schema_id]
                assert schema.name == topic["type"] and schema.encoding == "ros2msg"
            records = list(reader.iter_metadata())
            assert [r.name for r in records] == ["rosbag2", "rosbag2"]
            assert load_yaml(records[-1].metadata["serialized_metadata"]) == info
            first = load_yaml(records[0].metadata["serialized_metadata"])
            assert first["message_count"] == 0 and first["topics_with_message_count"] == []
        with path.open("rb") as f:  # a linear pass checks the chunks' and the data section's CRCs
            stream = list(StreamReader(f, emit_chunks=True, validate_crcs=True).records)
        chunks = [r for r in stream if isinstance(r, Chunk)]
        assert (chunks and all(c.uncompressed_crc != 0 for c in chunks)) or not read
        (data_end,) = [r for r in stream if isinstance(r, DataEnd)]
        assert data_end.data_section_crc != 0
        with path.open("rb") as f:
            assert len(list(NonSeekingReader(f, validate_crcs=True).iter_messages())) == len(read)


def check_readers_agree(bag: Path) -> None:
    """BagReader, rosbags' Reader and the MCAP reference reader give the same messages."""
    with BagReader(bag) as reader:
        ours = [(m.topic, m.log_time, m.data) for m in reader.messages()]
        assert len(ours) == reader.message_count
    with Reader(bag) as theirs:
        assert [(c.topic, t, bytes(d)) for c, t, d in theirs.messages()] == ours
    (path,) = storage_files(bag)
    with path.open("rb") as f:
        via_mcap = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]
    assert via_mcap == ours


# --------------------------------------------------------------------------------------------
# The bags the project writes
# --------------------------------------------------------------------------------------------


def camera_info(stamp: int) -> Any:
    P = np.array([[500.0, 0, 320, 0], [0, 500, 240, 0], [0, 0, 1, 0]])
    return messages.camera_info(P, stamp=stamp, frame_id="left", width=640, height=480)


def write_small(path: Path, *, compress: bool = False) -> Path:
    with BagWriter(path, compress=compress, custom_data={"b": "2", "a": "[1, 2]"}) as bag:
        bag.add_topic("left/camera_info", CAMERA_INFO, qos=[SENSOR_DATA_QOS])
        bag.add_topic("/image", IMAGE, qos=[SENSOR_DATA_QOS, RELIABLE_QOS])
        bag.add_topic("silent", POINT_CLOUD2)
        for k in range(6):
            stamp = STAMP + k * 1_000_000
            bag.write("left/camera_info", stamp, camera_info(stamp))
            image = np.full((12, 16), k, np.uint8)
            bag.write(
                "/image",
                stamp + 5,
                messages.image(image, stamp=stamp, frame_id="c", encoding="mono8"),
            )
    return path


def write_images(path: Path, count: int, *, size: int = 100_000, shuffle: bool = False) -> Path:
    """``count`` raw messages of ``size`` bytes on two topics: several chunks."""
    times = [STAMP + 1000 * k for k in range(count)]
    if shuffle:
        random.Random(5).shuffle(times)
        times = [t - (t % 3000) for t in times]  # ties across chunks
    with BagWriter(path) as bag:
        bag.add_topic("a", IMAGE)
        bag.add_topic("b", IMAGE)
        for k, t in enumerate(times):
            bag.write_raw("ab"[k % 2], t, bytes([k % 251]) * size)
    return path


def write_empty(path: Path) -> Path:
    with BagWriter(path) as bag:
        bag.add_topic("nothing", POINT_CLOUD2)
    return path


def write_simulated(path: Path) -> Path:
    assert simulate.main([str(path), "--scene", "config2", "--points", "10", "--noise", "1,2"]) == 0
    return path


def write_replayed(path: Path) -> Path:
    source = write_simulated(path.parent / "replay_input")
    assert replay.main([str(source), "-o", str(path), "--copy-inputs", "--no-progress"]) == 0
    return path


WRITERS = {
    "small": write_small,
    "zstd": lambda p: write_small(p, compress=True),
    "chunks": lambda p: write_images(p, 40),
    "empty": write_empty,
    "simulate": write_simulated,
    "replay": write_replayed,
}


@pytest.fixture(params=sorted(WRITERS))
def written(request: pytest.FixtureRequest, tmp_path: Path) -> Path:
    return WRITERS[request.param](tmp_path / "bag")


def test_every_bag_is_laid_out_as_jazzy_writes_it(written: Path) -> None:
    check_jazzy_storage(written)


def test_every_bag_reads_the_same_with_every_reader(written: Path) -> None:
    check_readers_agree(written)


def test_a_bag_of_several_chunks_has_them_all_checked(tmp_path: Path) -> None:
    bag = write_images(tmp_path / "bag", 40)
    (path,) = storage_files(bag)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert len(summary.chunk_indexes) == 40 * 100_000 // CHUNK_SIZE
    # Each schema and channel is in the chunk of its first message (libmcap's layout).
    with path.open("rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert chunks[1].data[:1] == b"\x05"  # the second chunk starts with a message


def test_zstd_chunks_are_compressed_when_it_pays(tmp_path: Path) -> None:
    bag = write_images(tmp_path / "plain", 3, size=50_000)
    with BagWriter(tmp_path / "zstd", compress=True) as out, BagReader(bag) as source:
        out.add_topic("a", IMAGE)
        out.add_topic("b", IMAGE)
        for m in source.messages():
            out.write_raw(m.topic, m.log_time, m.data)
    (path,) = storage_files(tmp_path / "zstd")
    with path.open("rb") as f:
        (chunk,) = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert chunk.compression == "zstd" and len(chunk.data) < 0.1 * chunk.uncompressed_size
    check_readers_agree(tmp_path / "zstd")


def test_the_metadata_is_rosbag2_s(tmp_path: Path) -> None:
    bag = write_small(tmp_path / "bag")
    info = metadata_of(bag)
    assert info["custom_data"] == {"a": "[1, 2]", "b": "2"}
    assert info["compression_format"] == "" and info["compression_mode"] == ""
    assert info["message_count"] == 12 and info["duration"]["nanoseconds"] == 5_000_005
    assert info["starting_time"]["nanoseconds_since_epoch"] == STAMP
    (entry,) = info["files"]
    assert entry["starting_time"] == info["starting_time"] and entry["message_count"] == 12
    counts = {
        t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]
    }
    assert counts == {"left/camera_info": 6, "/image": 6, "silent": 0}
    with BagReader(bag) as reader:
        assert [len(t.qos) for t in reader.topics.values()] == [1, 2, 1]
        assert reader.topics["image"].qos == (SENSOR_DATA_QOS, RELIABLE_QOS)
    empty = metadata_of(write_empty(tmp_path / "empty"))
    assert empty["starting_time"]["nanoseconds_since_epoch"] == 2**63 - 1  # as Jazzy's
    assert empty["duration"]["nanoseconds"] == 0 and empty["custom_data"] is None


def test_the_channel_qos_text_is_rosbag2_s() -> None:
    text = offered_qos_text([RELIABLE_QOS])
    infinite = "    sec: 9223372036\n    nsec: 854775807\n"
    assert text == (
        "- history: keep_last\n  depth: 10\n  reliability: reliable\n  durability: volatile\n"
        f"  deadline:\n{infinite}  lifespan:\n{infinite}  liveliness: automatic\n"
        f"  liveliness_lease_duration:\n{infinite}  avoid_ros_namespace_conventions: false"
    )
    assert parse_qos(offered_qos_text([SENSOR_DATA_QOS, RELIABLE_QOS])) == [
        SENSOR_DATA_QOS,
        RELIABLE_QOS,
    ]
    assert offered_qos_text([]) == "[]" and parse_qos("[]") == []


# --------------------------------------------------------------------------------------------
# CRC checks
# --------------------------------------------------------------------------------------------


def flip(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x10
    path.write_bytes(bytes(data))


def read_all(bag: Path) -> int:
    with BagReader(bag) as reader:
        return sum(1 for _ in reader.messages())


def layout(path: Path) -> tuple[list[Any], list[tuple[int, Any]]]:
    """Return the chunk indexes, and (offset, opcode) of each record of the data section."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    data = path.read_bytes()
    records, at = [], 8
    while True:
        opcode, length = struct.unpack_from("<BQ", data, at)
        records.append((at, opcode))
        if opcode == 0x0F:
            return summary.chunk_indexes, records
        at += 9 + length


def one_line_naming(err: ReaderError, *parts: str) -> None:
    text = str(err)
    assert "\n" not in text
    for part in parts:
        assert part in text, (part, text)


@pytest.mark.parametrize("compress", [False, True], ids=["plain", "zstd"])
@pytest.mark.parametrize("where", [0.3, 0.5, 0.95])
def test_a_bit_flipped_in_a_chunk_names_the_file_and_the_chunk(
    compress: bool, where: float, tmp_path: Path
) -> None:
    bag = (
        write_images(tmp_path / "bag", 20, size=60_000)
        if not compress
        else write_small(tmp_path / "bag", compress=True)
    )
    (path,) = storage_files(bag)
    chunks, _ = layout(path)
    chunk = chunks[-1]
    flip(path, chunk.chunk_start_offset + 60 + int(where * (chunk.chunk_length - 60)))
    with pytest.raises(ReaderError) as caught:
        read_all(bag)
    one_line_naming(caught.value, str(bag), path.name, f"chunk at byte {chunk.chunk_start_offset}")


def test_a_bit_flipped_in_a_message_index_fails_the_data_section_crc(tmp_path: Path) -> None:
    bag = write_images(tmp_path / "bag", 20, size=60_000)
    (path,) = storage_files(bag)
    _, records = layout(path)
    offset = next(at for at, opcode in records if opcode == 0x07)
    flip(path, offset + 20)
    with pytest.raises(ReaderError) as caught:
        read_all(bag)
    one_line_naming(caught.value, path.name, "data section", "CRC")
    with BagReader(bag) as reader:  # a read that skips every chunk never reaches DataEnd's test
        assert list(reader.messages(["no/such/topic"])) == []


def test_a_bit_flipped_in_the_rosbag2_record_fails_the_data_section_crc(tmp_path: Path) -> None:
    bag = write_small(tmp_path / "bag")
    (path,) = storage_files(bag)
    _, records = layout(path)
    offset = [at for at, opcode in records if opcode == 0x0C][-1]
    flip(path, offset + 40)
    with pytest.raises(ReaderError) as caught:
        read_all(bag)
    one_line_naming(caught.value, path.name, "data section")


@pytest.mark.parametrize("where", [0.0, 0.2, 0.5, 0.8, 0.99])
def test_a_bit_flipped_in_the_summary_names_the_file_and_the_summary(
    where: float, tmp_path: Path
) -> None:
    bag = write_small(tmp_path / "bag")
    (path,) = storage_files(bag)
    data = path.read_bytes()
    summary_start, offsets_start = struct.unpack_from("<QQ", data, len(data) - 37 + 9)
    flip(path, summary_start + int(where * (offsets_start - summary_start)))
    with pytest.raises(ReaderError) as caught:
        BagReader(bag).open()
    one_line_naming(caught.value, str(bag), path.name, "summary section", "CRC")


def test_the_reference_reader_sees_the_same_corruption(tmp_path: Path) -> None:
    bag = write_images(tmp_path / "bag", 10, size=60_000)
    (path,) = storage_files(bag)
    chunks, _ = layout(path)
    flip(path, chunks[0].chunk_start_offset + 5000)
    with path.open("rb") as f, pytest.raises(ValueError, match="crc validation failed"):
        list(make_reader(f, validate_crcs=True).iter_messages())


# --------------------------------------------------------------------------------------------
# Bags without CRCs, and files without a chunk index
# --------------------------------------------------------------------------------------------


def write_with_rosbags(path: Path, *, compress: bool = False) -> Path:
    """Write a bag as tri_node did with rosbags' Writer: ``<bag>.mcap``, every CRC zero."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode

    writer = RosbagsWriter(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if compress:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        conn = writer.add_connection(
            "a", IMAGE, typestore=typestore(), offered_qos_profiles=[RELIABLE_QOS]
        )
        other = writer.add_connection("b", CAMERA_INFO, typestore=typestore())
        for k in range(30):
            writer.write(conn, STAMP + 7 * k, bytes([k]) * 70_000)
            writer.write(
                other, STAMP + 7 * k + 3, typestore().serialize_cdr(camera_info(k), CAMERA_INFO)
            )
    return path


@pytest.mark.parametrize("compress", [False, True], ids=["plain", "zstd"])
def test_bags_without_crcs_still_read(compress: bool, tmp_path: Path) -> None:
    bag = write_with_rosbags(tmp_path / "old", compress=compress)
    (path,) = storage_files(bag)
    assert path.name == "old.mcap" and summary_crc(path.read_bytes())[0] == 0
    check_readers_agree(bag)
    with BagReader(bag) as reader:
        assert [m.log_time for m in reader.messages(["b"])] == [
            STAMP + 7 * k + 3 for k in range(30)
        ]


def write_unindexed(path: Path, *, chunked: bool, times: list[int]) -> Path:
    with path.open("wb") as f:
        writer = Writer(f, index_types=IndexType.NONE, use_chunking=chunked, chunk_size=2000)
        writer.start(profile="ros2")
        schema = writer.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        channel = writer.register_channel("s", "cdr", schema, {"offered_qos_profiles": ""})
        for k, t in enumerate(times):
            writer.add_message(channel, t, bytes([k]) * 300, t)
        writer.finish()
    return path


@pytest.mark.parametrize("chunked", [False, True], ids=["messages", "chunks"])
def test_a_file_without_chunk_index_reads_in_storage_order(chunked: bool, tmp_path: Path) -> None:
    from rosbags.rosbag2.storage_mcap import McapReader

    path = write_unindexed(tmp_path / "u.mcap", chunked=chunked, times=list(range(100, 140)))
    file = McapFile(path)
    file.open()
    theirs = McapReader(path)
    theirs.open()
    expected = [(c.id, t, bytes(d)) for c, t, d in theirs.messages(theirs.connections)]
    assert list(file.messages({1})) == expected and len(expected) == 40
    backwards = write_unindexed(tmp_path / "b.mcap", chunked=chunked, times=[5, 4])
    file = McapFile(backwards)
    file.open()
    with pytest.raises(ReaderError, match="log-time order"):
        list(file.messages({1}))


# --------------------------------------------------------------------------------------------
# Order, and the CRC arithmetic
# --------------------------------------------------------------------------------------------


def test_messages_come_in_rosbags_order_across_overlapping_chunks(tmp_path: Path) -> None:
    bag = write_images(tmp_path / "bag", 60, size=40_000, shuffle=True)
    with Reader(bag) as theirs:
        expected = [(c.topic, t, bytes(d)) for c, t, d in theirs.messages()]
        only_b = [(c.topic, t, bytes(d)) for c, t, d in theirs.messages([theirs.connections[1]])]
    with BagReader(bag) as reader:
        assert [(m.topic, m.log_time, m.data) for m in reader.messages()] == expected
        assert [(m.topic, m.log_time, m.data) for m in reader.messages(["b"])] == only_b
    assert [t for _, t, _ in expected] == sorted(t for _, t, _ in expected)


def test_a_copy_in_another_directory_keeps_its_file_names(tmp_path: Path) -> None:
    bag = write_small(tmp_path / "bag")
    copy = tmp_path / "copy"
    shutil.copytree(bag, copy)
    check_readers_agree(copy)  # metadata.yaml names the files; the directory's name does not


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.dictionaries(st.text(min_size=1), st.text(), max_size=4))
def test_the_metadata_yaml_reads_back_whatever_the_custom_data(custom: dict[str, str]) -> None:
    text = yaml_text({"custom_data": custom or None, "list": [{"a": ""}, "x: y"], "empty": []})
    assert load_yaml(text) == {
        "custom_data": custom or None,
        "list": [{"a": ""}, "x: y"],
        "empty": [],
    }


def test_custom_data_must_be_strings(tmp_path: Path) -> None:
    with pytest.raises(WriterError, match="custom_data holds"):
        BagWriter(tmp_path / "a", custom_data={"k": 1}).open()  # type: ignore[dict-item]
    with pytest.raises(WriterError, match="custom_data holds"):
        BagWriter(tmp_path / "b", custom_data={"k": "\ud800"}).open()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("seed", range(5))
def test_crc32_combine_is_zlib_s(seed: int) -> None:
    rng = random.Random(seed)
    for _ in range(20):
        a = rng.randbytes(rng.randrange(0, 5000))
        b = rng.randbytes(rng.choice([0, 1, rng.randrange(0, 5000), 1 << 20]))
        assert crc32_combine(zlib.crc32(a), zlib.crc32(b), len(b)) == zlib.crc32(a + b)


def test_the_message_index_points_at_every_message(tmp_path: Path) -> None:
    bag = write_images(tmp_path / "bag", 20, size=60_000)
    (path,) = storage_files(bag)
    with path.open("rb") as f:
        records = list(StreamReader(f, emit_chunks=True).records)
    chunks = [r for r in records if isinstance(r, Chunk)]
    indexes = [r for r in records if isinstance(r, MessageIndex)]
    assert {i.channel_id for i in indexes} == {1, 2}
    assert sum(len(i.records) for i in indexes) == 20
    assert len([r for r in records if isinstance(r, Metadata)]) == 2
    assert isinstance(records[-1], Footer) and len(chunks) >= 2
