"""Integrity of the bags tri_node writes: a bit flipped anywhere, or a cut anywhere, is caught.

Every bag tri_node writes carries the MCAP CRCs (each chunk's, the data section's, the
summary's), and ``metadata.yaml`` repeats the ``rosbag2`` Metadata record that the data section's
CRC covers. So in such a bag:

* a bit flipped in any record of any kind (magic, header, schema, channel, chunk and the
  schemas, channels and messages inside it, message index, metadata, data end, statistics,
  chunk index, metadata index, summary offset, footer) or in ``metadata.yaml`` makes
  :class:`tri_node.bag.BagReader` fail with a one-line :class:`tri_node.bag.ReaderError` that
  names the file;
* ``tri_node replay`` then exits with status 1, one line on stderr, no traceback, no summary and
  nothing left in the output's directory; ``tri_node play`` publishes nothing; ``tri_node
  record`` refuses to overwrite a bag without ``--force``;
* seeded fuzzing (flips of one to three bits and truncations of either file) lets no error
  other than ``ReaderError`` escape, and never reads a damaged bag as good.

Bags without CRCs (rosbag2's own, rosbags') are fuzzed too: there only ``ReaderError`` may
escape, and a damaged bag may read (docs/RELIABILITY.md says what is caught there).
"""

from __future__ import annotations

import os
import random
import shutil
import struct
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from tri_node.bag import (
    CAMERA_INFO,
    IMAGE,
    SENSOR_DATA_QOS,
    BagReader,
    BagWriter,
    ReaderError,
    messages,
    play,
    record,
    replay,
    typestore,
)

ROOT = Path(__file__).resolve().parents[1]
BUNDLED = ROOT / "bags" / "sim_config2"
ENV = dict(os.environ, PYTHONUNBUFFERED="1", RCUTILS_COLORIZED_OUTPUT="0")

#: MCAP opcodes (the MCAP specification) and the names the tests give the records.
KINDS = {
    0x01: "header",
    0x02: "footer",
    0x03: "schema",
    0x04: "channel",
    0x05: "message",
    0x06: "chunk",
    0x07: "message index",
    0x08: "chunk index",
    0x09: "attachment",
    0x0A: "attachment index",
    0x0B: "statistics",
    0x0C: "metadata",
    0x0D: "metadata index",
    0x0E: "summary offset",
    0x0F: "data end",
}
#: Record kinds every bag tri_node writes holds (``in chunk``: inside an uncompressed chunk).
EXPECTED = {
    "magic",
    "header",
    "chunk",
    "schema in chunk",
    "channel in chunk",
    "message in chunk",
    "message index",
    "metadata",
    "data end",
    "schema",
    "channel",
    "statistics",
    "chunk index",
    "metadata index",
    "summary offset",
    "footer",
}


# --------------------------------------------------------------------------------------------
# An independent walk over an MCAP file's records
# --------------------------------------------------------------------------------------------


def mcap_records(data: bytes) -> Iterator[tuple[str, int, int]]:
    """Yield ``(kind, start, end)`` of each record of an MCAP file, byte offsets in the file.

    The magic at either end is a record ``magic``; a chunk is a record ``chunk`` from its
    opcode to the end of its fields (its records excluded), and the records inside an
    uncompressed chunk are ``<kind> in chunk``; a compressed chunk's records are ``compressed
    records``.
    """
    yield "magic", 0, 8
    at, end = 8, len(data) - 8
    while at < end:
        opcode, length = struct.unpack_from("<BQ", data, at)
        body = at + 9
        if opcode != 0x06:
            yield KINDS[opcode], at, body + length
            at = body + length
            continue
        # start u64, end u64, uncompressed size u64, CRC u32, compression, records (u64 length)
        (name_size,) = struct.unpack_from("<I", data, body + 28)
        compression = data[body + 32 : body + 32 + name_size]
        fields_end = body + 32 + name_size + 8
        (size,) = struct.unpack_from("<Q", data, fields_end - 8)
        yield "chunk", at, fields_end
        if compression:
            yield "compressed records", fields_end, fields_end + size
        else:
            inner = fields_end
            while inner < fields_end + size:
                op, n = struct.unpack_from("<BQ", data, inner)
                yield f"{KINDS[op]} in chunk", inner, inner + 9 + n
                inner += 9 + n
        at = body + length
    yield "magic", end, len(data)


def storage(bag: Path) -> Path:
    (path,) = bag.glob("*.mcap")
    return path


def flip(path: Path, offset: int, bit: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 1 << bit
    path.write_bytes(bytes(data))


def spots(start: int, end: int, rng: random.Random) -> list[int]:
    """Offsets to damage in a record: opcode, length, first, middle and last byte, two more."""
    chosen = {start, start + 1, start + 8, min(start + 9, end - 1), (start + end) // 2, end - 1}
    chosen |= {rng.randrange(start, end) for _ in range(2)}
    return sorted(at for at in chosen if start <= at < end)


def read_through(bag: Path) -> int:
    """Open a bag and read every message (what replay and play do first); count them."""
    with BagReader(bag) as reader:
        return reader.verify()


def assert_caught(bag: Path, *names: str) -> str:
    """Assert that the bag fails to read with one line naming ``names``; return that line."""
    with pytest.raises(ReaderError) as caught:
        read_through(bag)
    text = str(caught.value)
    assert "\n" not in text, text
    for name in names:
        assert name in text, (name, text)
    return text


# --------------------------------------------------------------------------------------------
# The bags
# --------------------------------------------------------------------------------------------


def write_zstd(path: Path) -> Path:
    """Write a bag of zstd-compressed chunks: camera infos and images."""
    P = np.array([[500.0, 0, 320, 0], [0, 500, 240, 0], [0, 0, 1, 0]])
    with BagWriter(path, compress=True, custom_data={"a": "1"}) as bag:
        bag.add_topic("left/camera_info", CAMERA_INFO, qos=[SENSOR_DATA_QOS])
        bag.add_topic("image", IMAGE)
        for k in range(8):
            stamp = 1_700_000_000_000_000_000 + k * 1_000_000
            info = messages.camera_info(
                P, stamp=stamp, frame_id="left_optical_frame", width=640, height=480
            )
            bag.write("left/camera_info", stamp, info)
            image = np.full((24, 32), k, np.uint8)
            bag.write(
                "image", stamp, messages.image(image, stamp=stamp, frame_id="c", encoding="mono8")
            )
    return path


def write_replayed(path: Path) -> Path:
    assert replay.main([str(BUNDLED), "-o", str(path), "--copy-inputs", "--no-progress"]) == 0
    return path


def write_with_rosbags(path: Path) -> Path:
    """Write a bag with rosbags: MCAP without any CRC, and no ``rosbag2`` metadata record."""
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/image", IMAGE, typestore=typestore())
        for k in range(6):
            image = messages.image(
                np.full((8, 8), k, np.uint8), stamp=k, frame_id="c", encoding="mono8"
            )
            writer.write(conn, 1_000 + k, typestore().serialize_cdr(image, IMAGE))
    return path


def write_rosbag2_like(path: Path) -> Path:
    """Copy the bundled bag as rosbag2 would have written it: no chunk or data-section CRC.

    rosbag2's MCAP plugin leaves the chunk CRCs out, and libmcap the data section's; the
    summary keeps its CRC. The library is renamed so that the reader treats the copy as not
    tri_node's (its ``metadata.yaml`` is then not compared with the stored metadata).
    """
    shutil.copytree(BUNDLED, path)
    file = storage(path)
    data = bytearray(file.read_bytes())
    for kind, start, _ in list(mcap_records(bytes(data))):
        if kind == "chunk":  # opcode, length, start and end times, uncompressed size, CRC
            data[start + 33 : start + 37] = bytes(4)
        elif kind == "data end":
            data[start + 9 : start + 13] = bytes(4)
    at = data.index(b"tri_node ")
    data[at : at + 9] = b"libmcap! "
    file.write_bytes(bytes(data))
    return path


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Pristine bags: the bundled one, a replay's output with its inputs, zstd; two without CRCs."""
    root = tmp_path_factory.mktemp("pristine")
    made = {
        "bundled": Path(shutil.copytree(BUNDLED, root / "bundled")),
        "replayed": write_replayed(root / "replayed"),
        "zstd": write_zstd(root / "zstd"),
        "rosbags": write_with_rosbags(root / "rosbags"),
        "rosbag2-like": write_rosbag2_like(root / "rosbag2-like"),
    }
    for bag in made.values():
        assert read_through(bag) > 0
    return made


def damaged(bags: dict[str, Path], name: str, tmp_path: Path) -> Path:
    return Path(shutil.copytree(bags[name], tmp_path / name))


# --------------------------------------------------------------------------------------------
# Every record kind, every bag tri_node writes
# --------------------------------------------------------------------------------------------


#: The record kinds of each bag tri_node writes: the zstd bag's chunk records are compressed.
KINDS_OF = {
    "bundled": EXPECTED,
    "replayed": EXPECTED,
    "zstd": {k for k in EXPECTED if not k.endswith(" in chunk")} | {"compressed records"},
}


def records_of(bags: dict[str, Path], name: str) -> dict[str, list[tuple[int, int]]]:
    by_kind: dict[str, list[tuple[int, int]]] = {}
    for kind, start, end in mcap_records(storage(bags[name]).read_bytes()):
        by_kind.setdefault(kind, []).append((start, end))
    return by_kind


@pytest.mark.parametrize("name", sorted(KINDS_OF))
def test_the_walk_sees_every_record_kind(name: str, bags: dict[str, Path]) -> None:
    assert set(records_of(bags, name)) == KINDS_OF[name]


@pytest.mark.parametrize(
    ("name", "kind"), [(name, kind) for name in sorted(KINDS_OF) for kind in sorted(KINDS_OF[name])]
)
def test_a_bit_flipped_in_any_record_is_caught(
    name: str, kind: str, bags: dict[str, Path], tmp_path: Path
) -> None:
    found = records_of(bags, name)[kind]
    rng = random.Random(f"{name} {kind}")
    bag = damaged(bags, name, tmp_path)
    file = storage(bag)
    pristine = file.read_bytes()
    tried = 0
    for start, end in rng.sample(found, min(3, len(found))):
        for at in spots(start, end, rng):
            file.write_bytes(pristine)
            flip(file, at, rng.randrange(8))
            assert_caught(bag, file.name)
            tried += 1
    assert tried >= 4


#: The records the summary CRC covers, and the footer and magic that locate them.
SUMMARY_KINDS = [
    "schema",
    "channel",
    "statistics",
    "chunk index",
    "metadata index",
    "summary offset",
    "footer",
    "magic",
]


@pytest.mark.parametrize("kind", SUMMARY_KINDS)
def test_without_chunk_crcs_the_summary_is_still_checked(
    kind: str, bags: dict[str, Path], tmp_path: Path
) -> None:
    found = records_of(bags, "rosbag2-like")[kind]
    rng = random.Random(kind)
    bag = damaged(bags, "rosbag2-like", tmp_path)
    file = storage(bag)
    pristine = file.read_bytes()
    for start, end in found:
        for at in spots(start, end, rng):
            file.write_bytes(pristine)
            flip(file, at, rng.randrange(8))
            assert_caught(bag, file.name)


def test_the_message_names_the_record(bags: dict[str, Path], tmp_path: Path) -> None:
    bag = damaged(bags, "bundled", tmp_path)
    file = storage(bag)
    by_kind = records_of(bags, "bundled")
    pristine = file.read_bytes()
    (start, end), *_ = by_kind["message in chunk"]
    flip(file, (start + end) // 2, 3)
    assert "chunk" in assert_caught(bag, file.name)
    file.write_bytes(pristine)
    (start, end), *_ = by_kind["chunk index"]
    flip(file, end - 3, 0)
    assert "summary" in assert_caught(bag, file.name)
    file.write_bytes(pristine)
    (start, end), *_ = by_kind["metadata"]
    flip(file, end - 3, 0)
    assert "data section" in assert_caught(bag, file.name)


def test_a_bit_flipped_in_metadata_yaml_is_caught(bags: dict[str, Path], tmp_path: Path) -> None:
    bag = damaged(bags, "replayed", tmp_path)
    path = bag / "metadata.yaml"
    pristine = path.read_bytes()
    rng = random.Random(11)
    for at in sorted(rng.sample(range(len(pristine)), 60)):
        path.write_bytes(pristine)
        flip(path, at, rng.randrange(8))
        assert_caught(bag, "metadata.yaml")


def test_a_cut_anywhere_is_caught(bags: dict[str, Path], tmp_path: Path) -> None:
    bag = damaged(bags, "replayed", tmp_path)
    file, yaml = storage(bag), bag / "metadata.yaml"
    data, text = file.read_bytes(), yaml.read_bytes()
    for cut in sorted(random.Random(3).sample(range(len(data)), 30)):
        file.write_bytes(data[:cut])
        assert_caught(bag, file.name)
    file.write_bytes(data)
    for cut in sorted(random.Random(4).sample(range(len(text)), 15)):
        yaml.write_bytes(text[:cut])
        assert_caught(bag)


# --------------------------------------------------------------------------------------------
# Fuzz: flips and cuts anywhere in either file
# --------------------------------------------------------------------------------------------


def mutate(bag: Path, rng: random.Random) -> str:
    """Damage one of the bag's two files: flip one to three bits, or cut it; say how."""
    path = rng.choice([storage(bag), bag / "metadata.yaml"])
    data = bytearray(path.read_bytes())
    if rng.random() < 0.25:
        cut = rng.randrange(len(data))
        path.write_bytes(bytes(data[:cut]))
        return f"{path.name} cut at {cut}"
    where = [rng.randrange(len(data)) for _ in range(rng.randint(1, 3))]
    for at in where:
        data[at] ^= 1 << rng.randrange(8)
    path.write_bytes(bytes(data))
    return f"{path.name} flipped at {where}"


@pytest.mark.parametrize("name", ["bundled", "replayed", "zstd", "rosbags", "rosbag2-like"])
def test_fuzzed_bags_raise_only_reader_errors(
    name: str, bags: dict[str, Path], tmp_path: Path
) -> None:
    rng = random.Random(f"fuzz {name}")
    read = 0
    for trial in range(60):
        bag = tmp_path / f"t{trial}"
        shutil.copytree(bags[name], bag)
        how = mutate(bag, rng)
        try:
            read_through(bag)
        except ReaderError as err:
            assert "\n" not in str(err), (how, str(err))
        else:  # only a bag without CRCs may read after damage
            assert name in ("rosbags", "rosbag2-like"), f"{name}: {how} was not caught"
            read += 1
        shutil.rmtree(bag)
    assert read < 60


# --------------------------------------------------------------------------------------------
# The commands on a damaged bag
# --------------------------------------------------------------------------------------------


def entries(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


def damage_kind(bag: Path, kind: str, rng: random.Random) -> None:
    file = storage(bag)
    if kind == "metadata.yaml":
        path = bag / "metadata.yaml"
        flip(path, rng.randrange(path.stat().st_size), rng.randrange(7))
        return
    found = [(s, e) for k, s, e in mcap_records(file.read_bytes()) if k == kind]
    start, end = rng.choice(found)
    flip(file, rng.randrange(start, end), rng.randrange(8))


#: What the commands are run on: damage to each record kind (the magic aside) and to the YAML.
DAMAGED_KINDS = [*sorted(EXPECTED - {"magic"}), "metadata.yaml"]


@pytest.mark.parametrize("kind", DAMAGED_KINDS)
def test_replay_of_a_damaged_bag_fails_cleanly(
    kind: str, bags: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = damaged(bags, "bundled", tmp_path)
    damage_kind(bag, kind, random.Random(kind))
    before = entries(tmp_path)
    status = replay.main([str(bag), "-o", str(tmp_path / "out"), "--no-progress"])
    out, err = capsys.readouterr()
    assert status == 1
    assert err.startswith("tri_node replay: error: ") and err.count("\n") == 1, err
    assert out == ""  # no summary of damaged data
    assert entries(tmp_path) == before  # no output, no temporary directory


def test_the_replay_command_line_reports_damage_without_a_traceback(
    bags: dict[str, Path], tmp_path: Path
) -> None:
    bag = damaged(bags, "bundled", tmp_path)
    damage_kind(bag, "message in chunk", random.Random(1))
    done = subprocess.run(
        [sys.executable, "-m", "tri_node", "replay", str(bag), "-o", str(tmp_path / "out")],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 1
    assert done.stderr.startswith("tri_node replay: error: ") and done.stderr.count("\n") == 1
    assert "Traceback" not in done.stderr and "frames" not in done.stdout
    assert entries(tmp_path) == ["bundled"]


class _Publisher:
    def __init__(self, sent: list[Any]) -> None:
        self._sent = sent

    def publish(self, data: Any) -> None:
        self._sent.append(data)


class _Node:
    """Enough of an rclpy node for a BagPlayer: it counts publishers and what they publish."""

    def __init__(self) -> None:
        self.publishers: list[str] = []
        self.sent: list[Any] = []

    def create_publisher(self, _type: Any, topic: str, _qos: Any) -> _Publisher:
        self.publishers.append(topic)
        return _Publisher(self.sent)


@pytest.mark.parametrize("kind", ["message in chunk", "data end", "metadata", "metadata.yaml"])
def test_play_of_a_damaged_bag_publishes_nothing(
    kind: str, bags: dict[str, Path], tmp_path: Path
) -> None:
    good = _Node()
    player = play.BagPlayer(good, bags["bundled"], rate=0)
    assert player.play() == read_through(bags["bundled"]) == len(good.sent)
    bag = damaged(bags, "bundled", tmp_path)
    damage_kind(bag, kind, random.Random(kind))
    node = _Node()
    with pytest.raises(ReaderError) as caught:
        play.BagPlayer(node, bag, rate=0)
    assert "\n" not in str(caught.value)
    assert node.publishers == [] and node.sent == []


def test_the_play_command_line_reports_damage_without_a_traceback(
    bags: dict[str, Path], tmp_path: Path
) -> None:
    bag = damaged(bags, "bundled", tmp_path)
    damage_kind(bag, "message in chunk", random.Random(2))
    env = dict(
        ENV,
        ROS_DOMAIN_ID=str(random.SystemRandom().randrange(1, 101)),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
    )
    done = subprocess.run(
        [sys.executable, "-m", "tri_node", "play", str(bag), "--wait", "0"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 1
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert lines and lines[-1].startswith("tri_node play: error: "), done.stderr
    assert storage(bag).name in lines[-1]
    assert "Traceback" not in done.stderr and "published" not in done.stderr + done.stdout


def test_record_keeps_a_bag_that_exists(
    bags: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = damaged(bags, "bundled", tmp_path)
    damage_kind(bag, "message in chunk", random.Random(3))
    kept = {p.name: p.read_bytes() for p in bag.iterdir()}
    assert record.main(["/matches", "-o", str(bag), "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "exists" in err and "Traceback" not in err
    assert {p.name: p.read_bytes() for p in bag.iterdir()} == kept
