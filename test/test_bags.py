"""Tests of the bundled bags in bags/ and of the bag helpers (tri_node.bag, simulate).

Sections: the bags as files (size, metadata.yaml and the MCAP storage as Jazzy writes them,
every CRC present and valid, readable with rosbags and with mcap + mcap-ros2-support); their
content (topics, ground truth aligned by id, noise
recorded); reproducibility (tri_node simulate writes the same messages again); and, for every
bundled stereo bag, a launch-free DDS test that feeds every message in order to an in-process
triangulation_node and checks its clouds against triangulate() and the ground truth. The
bags of more than two cameras share the file and content checks; their replay is tested in
test_simulate_multiview.py.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from numpy.typing import NDArray
from ruamel.yaml import YAML
from test_bag_format import REINDEX_PATTERN, check_jazzy_storage

from msg_adapters import projection_from_camera_info, read_matches, read_points
from tri_node.bag import (
    CAMERA_INFO,
    IMAGE,
    POINT_CLOUD2,
    BagError,
    BagReader,
    BagWriter,
    messages,
    normalize_topic,
    typestore,
)
from tri_node.data import middlebury, simulate
from tri_node.matching.matcher import sample_rgb
from tri_node.triangulation import triangulate

ROOT = Path(__file__).resolve().parent.parent
BAGS_DIR = ROOT / "bags"
EVERY_BAG = sorted(p for p in BAGS_DIR.iterdir() if (p / "metadata.yaml").is_file())
EVERY_NAME = [p.name for p in EVERY_BAG]
#: The bags of more than two cameras (cam0, cam1, ...); the others are stereo (left, right).
MULTIVIEW = sorted(simulate.BUNDLED_MULTIVIEW)
#: The bundled stereo bags: what the node and the replay of two cameras are tested on.
BUNDLED = [p for p in EVERY_BAG if p.name not in MULTIVIEW]
ALL_NAMES = [p.name for p in BUNDLED]
SIMULATIONS = simulate.BUNDLED | simulate.BUNDLED_MULTIVIEW
ALL_SIMULATED = sorted(SIMULATIONS)
REQUIRED_TOPICS = ("left/camera_info", "right/camera_info", "matches", "ground_truth/points")
QOS_KEYS = {
    "history",
    "depth",
    "reliability",
    "durability",
    "deadline",
    "lifespan",
    "liveliness",
    "liveliness_lease_duration",
    "avoid_ros_namespace_conventions",
}
MAX_BAG_BYTES = 2 * 1024 * 1024


def check_jazzy_metadata(bag: Path) -> dict[str, Any]:
    """Assert that metadata.yaml has every field Jazzy's `ros2 bag info` reads; return it."""
    info = YAML(typ="safe").load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9
    assert info["storage_identifier"] == "mcap"
    assert info["compression_format"] in ("", "zstd")
    assert info["compression_mode"] in ("", "file", "message")
    assert info["ros_distro"] == "jazzy"
    assert info["custom_data"] is None or isinstance(info["custom_data"], dict)
    paths = info["relative_file_paths"]
    assert paths and all((bag / p).is_file() for p in paths)
    # Named <bag>_<N>.mcap, as Jazzy's recorder names them and `ros2 bag reindex` finds them.
    assert paths == [f"{bag.name}_{k}.mcap" for k in range(len(paths))]
    assert all(REINDEX_PATTERN.fullmatch(p) for p in paths)
    assert [f["path"] for f in info["files"]] == paths
    assert sum(f["message_count"] for f in info["files"]) == info["message_count"]
    assert isinstance(info["starting_time"]["nanoseconds_since_epoch"], int)
    assert info["duration"]["nanoseconds"] >= 0
    total = 0
    for entry in info["topics_with_message_count"]:
        topic = entry["topic_metadata"]
        assert topic["serialization_format"] == "cdr"
        assert re.fullmatch(r"[a-z_]+/msg/[A-Za-z0-9]+", topic["type"])
        assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", topic["type_description_hash"])
        assert topic["type_description_hash"] == typestore().hash_rihs01(topic["type"])
        profiles = topic["offered_qos_profiles"]
        assert isinstance(profiles, list) and profiles, "v9 records the QoS as a YAML list"
        for profile in profiles:
            assert set(profile) == QOS_KEYS
            assert profile["reliability"] in ("reliable", "best_effort")
            assert profile["durability"] in ("volatile", "transient_local")
            assert profile["history"] in ("keep_last", "keep_all", "unknown")
        total += entry["message_count"]
    assert total == info["message_count"]
    return dict(info)


def required_topics(bag: Path) -> tuple[str, ...]:
    """Topics (no leading slash) every frame of a bundled bag has: one camera_info per camera."""
    cameras = SIMULATIONS[bag.name].cameras if bag.name in SIMULATIONS else 2
    infos = tuple(f"{name}/camera_info" for name in simulate.camera_names(cameras))
    return (*infos, "matches", "ground_truth/points")


def read_with_mcap(bag: Path) -> list[tuple[str, str, int, Any]]:
    """(topic, schema name, log time, decoded message) of every message, via mcap."""
    out = []
    (mcap_file,) = sorted(bag.glob("*.mcap"))
    with mcap_file.open("rb") as stream:
        reader = make_reader(stream, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            assert schema is not None
            out.append((channel.topic, schema.name, message.log_time, decoded))
    return out


def frames_of(bag: Path) -> Iterator[dict[str, Any]]:
    """Group the decoded messages of a bag by stamp (topic without slash -> message)."""
    groups: dict[int, dict[str, Any]] = {}
    with BagReader(bag) as reader:
        for message in reader.messages():
            msg = message.decode()
            groups.setdefault(messages.stamp_ns(msg), {})[normalize_topic(message.topic)] = msg
    for stamp in sorted(groups):
        yield {"stamp": stamp, **groups[stamp]}


def noise_of(bag: Path) -> list[float] | None:
    with BagReader(bag) as reader:
        text = reader.custom_data.get("tri_node.noise_px")
    return None if text is None else [float(v) for v in json.loads(text)]


# --------------------------------------------------------------------------------------------
# The bags as files
# --------------------------------------------------------------------------------------------


def test_the_expected_bags_are_bundled() -> None:
    assert set(EVERY_NAME) == {*ALL_SIMULATED, "middlebury_motorcycle"}
    assert MULTIVIEW and not set(MULTIVIEW) & set(ALL_NAMES)


@pytest.mark.parametrize("bag", EVERY_BAG, ids=EVERY_NAME)
def test_bag_is_small_enough_to_commit(bag: Path) -> None:
    size = sum(f.stat().st_size for f in bag.iterdir())
    assert size < MAX_BAG_BYTES


@pytest.mark.parametrize("bag", EVERY_BAG, ids=EVERY_NAME)
def test_metadata_is_what_jazzy_writes(bag: Path) -> None:
    info = check_jazzy_metadata(bag)
    names = {e["topic_metadata"]["name"] for e in info["topics_with_message_count"]}
    assert names == {"/" + t for t in required_topics(bag)}
    types = {
        e["topic_metadata"]["name"]: e["topic_metadata"]["type"]
        for e in info["topics_with_message_count"]
    }
    assert types["/matches"] == "sensor_msgs/msg/PointCloud2"
    for topic in required_topics(bag)[:-2]:
        assert types["/" + topic] == "sensor_msgs/msg/CameraInfo"


@pytest.mark.parametrize("bag", EVERY_BAG, ids=EVERY_NAME)
def test_storage_is_what_jazzy_writes_with_every_crc(bag: Path) -> None:
    check_jazzy_storage(bag)


@pytest.mark.parametrize("bag", EVERY_BAG, ids=EVERY_NAME)
def test_mcap_reader_decodes_the_same_messages_as_rosbags(bag: Path) -> None:
    via_mcap = read_with_mcap(bag)
    with BagReader(bag) as reader:
        via_rosbags = [(m.topic, m.msgtype, m.log_time, m.decode()) for m in reader.messages()]
        assert len(via_rosbags) == reader.message_count
    assert [(t, s, lt) for t, s, lt, _ in via_mcap] == [(t, s, lt) for t, s, lt, _ in via_rosbags]
    for (_, _, _, a), (_, _, _, b) in zip(via_mcap, via_rosbags, strict=True):
        assert a.header.stamp.sec == b.header.stamp.sec
        assert a.header.stamp.nanosec == b.header.stamp.nanosec
        assert a.header.frame_id == b.header.frame_id
        if hasattr(b, "data"):
            assert bytes(a.data) == bytes(b.data)
        if hasattr(b, "p"):
            assert list(a.p) == list(b.p)


# --------------------------------------------------------------------------------------------
# Content
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bag", EVERY_BAG, ids=EVERY_NAME)
def test_every_frame_has_cameras_matches_and_aligned_ground_truth(bag: Path) -> None:
    frames = list(frames_of(bag))
    assert frames
    all_ids: list[int] = []
    first_camera = required_topics(bag)[0]
    for frame in frames:
        assert set(required_topics(bag)) <= set(frame)
        matches = read_matches(frame["matches"])
        truth = read_points(frame["ground_truth/points"])
        ids = matches.extra["id"]
        assert len(set(ids.tolist())) == ids.size  # ids are unique within a frame
        assert np.isin(truth["id"], ids).all()  # ground truth aligned with matches by id
        assert truth.dtype["x"] == np.float64
        assert frame["matches"].header.frame_id == frame[first_camera].header.frame_id
        # The truth is in the frame of the cameras' p: the left optical frame, or a projective one.
        points_frame = (
            simulate.PROJECTIVE_FRAME
            if bag.name.endswith("_projective")
            else frame["matches"].header.frame_id
        )
        assert frame["ground_truth/points"].header.frame_id == points_frame
        all_ids += ids.tolist()
    assert len(set(all_ids)) == len(all_ids)  # and within the bag


@pytest.mark.parametrize("name", ALL_SIMULATED)
def test_simulated_bag_records_its_noise_and_how_to_remake_it(name: str) -> None:
    sim = SIMULATIONS[name]
    with BagReader(BAGS_DIR / name) as reader:
        custom = reader.custom_data
    assert json.loads(custom["tri_node.noise_px"]) == sim.frame_noise
    assert custom["tri_node.scene"] == sim.scene
    assert custom["tri_node.seed"] == str(sim.seed)
    assert custom["tri_node.command"].startswith(f"tri_node simulate {name} --scene {sim.scene}")
    assert len(sim.frame_noise) == len(list(frames_of(BAGS_DIR / name)))
    assert len(set(sim.frame_noise)) >= 3  # several noise levels


def test_simulated_ground_truth_reprojects_to_the_matches_within_the_noise() -> None:
    for name in ALL_SIMULATED:
        noise = noise_of(BAGS_DIR / name)
        assert noise is not None
        for frame, sigma in zip(frames_of(BAGS_DIR / name), noise, strict=True):
            P0 = projection_from_camera_info(frame[required_topics(BAGS_DIR / name)[0]])
            matches = read_matches(frame["matches"])
            truth = read_points(frame["ground_truth/points"])
            X = np.stack([truth[n] for n in ("x", "y", "z")], axis=1)
            xh = np.hstack([X, np.ones((X.shape[0], 1))]) @ P0.T
            residual = matches.x0 - xh[:, :2] / xh[:, 2:]
            residual = residual[np.isfinite(matches.x0).all(axis=1)]  # rows camera 0 observed
            # The matches are the projections plus N(0, sigma^2) noise per axis.
            assert 0.6 * sigma < residual.std() < 1.4 * sigma


def test_projective_bag_cameras_are_not_euclidean() -> None:
    frame = next(frames_of(BAGS_DIR / "sim_config1_near_projective"))
    P0 = projection_from_camera_info(frame["left/camera_info"])
    assert not np.allclose(P0[:, :3] / P0[2, 2], np.diag([700.0, 700.0, 1.0]) / 1.0)
    assert frame["left/camera_info"].header.frame_id == "left_camera_optical_frame"
    assert frame["ground_truth/points"].header.frame_id == "projective_world"
    # k and r are the Euclidean camera's, before the change of frame: they do not describe p.
    np.testing.assert_array_equal(frame["left/camera_info"].k, np.diag([700.0, 700.0, 1.0]).ravel())
    np.testing.assert_array_equal(frame["left/camera_info"].r, np.eye(3).ravel())


def test_middlebury_bag_matches_the_ground_truth_depth() -> None:
    (frame,) = frames_of(BAGS_DIR / "middlebury_motorcycle")
    assert frame["stamp"] == middlebury.STAMP_NS
    P0 = projection_from_camera_info(frame["left/camera_info"])
    P1 = projection_from_camera_info(frame["right/camera_info"])
    expected0, expected1 = middlebury.projections()
    np.testing.assert_allclose(P0, expected0)
    np.testing.assert_allclose(P1, expected1)
    matches = read_matches(frame["matches"])
    truth = read_points(frame["ground_truth/points"])
    assert 800 <= len(matches.x0) <= 1100
    assert set(matches.extra.dtype.names or ()) == {"id", "score", "rgb"}
    # The colour of each match is the left image's at its nearest pixel.
    left = middlebury.load_motorcycle().left
    expected_rgb = sample_rgb(left, matches.x0)
    assert matches.extra["rgb"].tobytes() == expected_rgb.tobytes()
    assert len(truth) >= 0.85 * len(matches.x0)
    res = triangulate(P0, P1, matches.x0, matches.x1)
    row = {int(i): k for k, i in enumerate(matches.extra["id"])}
    rows = np.array([row[int(i)] for i in truth["id"]])
    depth_error = np.abs(res.points[rows, 2] - truth["z"])
    # About 7 mm median depth error at about 2.6 m for the correct matches.
    assert np.median(depth_error) < 0.012
    assert 2.3 < np.median(truth["z"]) < 2.9


# --------------------------------------------------------------------------------------------
# Reproducibility
# --------------------------------------------------------------------------------------------


def bag_messages(bag: Path) -> list[tuple[str, str, int, bytes]]:
    with BagReader(bag) as reader:
        return [(m.topic, m.msgtype, m.log_time, m.data) for m in reader.messages()]


def _numpy_dispatch_targets() -> list[str]:
    """Return the SIMD targets numpy picks from at run time (empty if this numpy does not say)."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__
    except ImportError:  # pragma: no cover - another numpy layout
        return []
    return [str(name) for name in __cpu_dispatch__]


def test_the_simulated_bags_do_not_depend_on_the_cpu_s_kernels(tmp_path: Path) -> None:
    """Regenerated with numpy's baseline loops and OpenBLAS's oldest x86-64 kernels: same bytes.

    numpy runs some functions (``power``: SVML on AVX-512) and OpenBLAS its matrix kernels in
    a variant picked per CPU, with other last bits; the scenes use neither, so a bundled bag
    regenerates byte for byte on any machine. Before that, OPENBLAS_CORETYPE=Prescott alone
    changed two of the four bags here, and an AVX-512 machine's bags did not regenerate on an
    AVX2 one.
    """
    env = dict(os.environ)
    env["NPY_DISABLE_CPU_FEATURES"] = " ".join(_numpy_dispatch_targets())
    env["OPENBLAS_CORETYPE"] = "Prescott"
    script = (
        "import sys\n"
        "from tri_node.data import simulate\n"
        "for name in sys.argv[2:]:\n"
        "    sim = (simulate.BUNDLED | simulate.BUNDLED_MULTIVIEW)[name]\n"
        "    cmd = sim.command(name).split()[3:]\n"
        "    assert simulate.main([sys.argv[1] + '/' + name, *cmd]) == 0\n"
    )
    subprocess.run(
        [sys.executable, "-c", script, str(tmp_path), *ALL_SIMULATED],
        env=env,
        cwd=ROOT,
        check=True,
        capture_output=True,
        timeout=300,
    )
    for name in ALL_SIMULATED:
        assert bag_messages(tmp_path / name) == bag_messages(BAGS_DIR / name), name


@pytest.mark.parametrize("name", ALL_SIMULATED)
def test_regenerating_a_simulated_bag_gives_the_same_messages(name: str, tmp_path: Path) -> None:
    out = tmp_path / name
    assert simulate.main([str(out), *SIMULATIONS[name].command(name).split()[3:]]) == 0
    assert bag_messages(out) == bag_messages(BAGS_DIR / name)
    with BagReader(out) as a, BagReader(BAGS_DIR / name) as b:
        assert a.custom_data == b.custom_data
        assert {k: (v.msgtype, v.count, v.qos) for k, v in a.topics.items()} == {
            k: (v.msgtype, v.count, v.qos) for k, v in b.topics.items()
        }


def test_simulate_bundled_writes_every_synthetic_bag(tmp_path: Path) -> None:
    assert simulate.main(["--bundled", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ALL_SIMULATED


def test_simulate_seed_changes_the_noise_not_the_layout(tmp_path: Path) -> None:
    a = simulate.simulate_frames(simulate.Simulation("config2", seed=10))
    b = simulate.simulate_frames(simulate.Simulation("config2", seed=11))
    assert [f.stamp for f in a] == [f.stamp for f in b]
    assert not np.allclose(a[0].x0, b[0].x0)


def test_regenerating_the_middlebury_bag_finds_the_same_matches(tmp_path: Path) -> None:
    out = tmp_path / "motorcycle"
    middlebury.write_matches_bag(out)
    (ours,) = frames_of(out)
    (theirs,) = frames_of(BAGS_DIR / "middlebury_motorcycle")
    a, b = read_matches(ours["matches"]), read_matches(theirs["matches"])
    assert a.x0.shape == b.x0.shape
    np.testing.assert_allclose(a.x0, b.x0, atol=1e-3)
    np.testing.assert_allclose(a.x1, b.x1, atol=1e-3)


def test_simulate_refuses_to_overwrite_and_rejects_bad_options(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bag"
    assert simulate.main([str(out), "--points", "5", "--noise", "1"]) == 0
    assert simulate.main([str(out), "--points", "5"]) == 1
    assert "refusing to overwrite" in capsys.readouterr().err
    assert simulate.main([str(out), "--points", "5", "--force"]) == 0
    assert simulate.main([str(tmp_path / "x"), "--points", "0"]) == 2
    assert simulate.main([str(tmp_path / "x"), "--noise", "a,b"]) == 2
    assert simulate.main([]) == 2
    with pytest.raises(ValueError, match="scene must be one of"):
        simulate.Simulation("config3", seed=0)


# --------------------------------------------------------------------------------------------
# bagio
# --------------------------------------------------------------------------------------------


def test_writer_is_atomic_and_leaves_nothing_on_error(tmp_path: Path) -> None:
    out = tmp_path / "bag"
    with pytest.raises(RuntimeError, match="boom"), BagWriter(out) as bag:
        bag.add_topic("/x", POINT_CLOUD2)
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_writer_force_replaces_only_when_complete(tmp_path: Path) -> None:
    out = tmp_path / "bag"
    with BagWriter(out) as bag:
        bag.add_topic("/a", CAMERA_INFO)
    with pytest.raises(BagError, match="refusing to overwrite"):
        BagWriter(out).open()
    with pytest.raises(RuntimeError), BagWriter(out, force=True) as bag:
        bag.add_topic("/b", CAMERA_INFO)
        raise RuntimeError
    with BagReader(out) as reader:
        assert list(reader.topics) == ["a"]  # the old bag survived the failed replacement
    with BagWriter(out, force=True) as bag:
        bag.add_topic("/b", CAMERA_INFO)
    with BagReader(out) as reader:
        assert list(reader.topics) == ["b"]
    assert [p.name for p in tmp_path.iterdir()] == ["bag"]


def test_writer_rejects_unknown_topics_and_types(tmp_path: Path) -> None:
    with BagWriter(tmp_path / "bag") as bag:
        with pytest.raises(BagError, match="unknown message type"):
            bag.add_topic("/a", "nope_msgs/msg/Nothing")
        bag.add_topic("/a", CAMERA_INFO)
        with pytest.raises(BagError, match="twice"):
            bag.add_topic("/a", CAMERA_INFO)
        with pytest.raises(BagError, match="was not added"):
            bag.write_raw("/b", 0, b"")


@pytest.mark.parametrize(
    ("encoding", "array"),
    [
        ("mono8", np.arange(12, dtype=np.uint8).reshape(3, 4)),
        ("rgb8", np.arange(36, dtype=np.uint8).reshape(3, 4, 3)),
        ("mono16", np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000),
        ("32FC1", np.array([[1.5, np.inf], [np.nan, -2.0]], dtype=np.float32)),
    ],
)
def test_image_messages_round_trip(encoding: str, array: NDArray[Any], tmp_path: Path) -> None:
    from msg_adapters import image_array

    msg = messages.image(array, stamp=5, frame_id="cam", encoding=encoding)
    with BagWriter(tmp_path / "bag") as bag:
        bag.add_topic("/img", IMAGE)
        bag.write("/img", 1, msg)
    with BagReader(tmp_path / "bag") as reader:
        (message,) = reader.messages()
    back = image_array(message.decode())
    np.testing.assert_array_equal(back, array)
    assert back.dtype == array.dtype


def test_image_rejects_a_wrong_array() -> None:
    with pytest.raises(ValueError, match="must have shape"):
        messages.image(np.zeros((2, 2), np.uint8), stamp=0, frame_id="", encoding="rgb8")
    with pytest.raises(ValueError, match="must have dtype"):
        messages.image(np.zeros((2, 2), np.float64), stamp=0, frame_id="", encoding="mono8")
    with pytest.raises(ValueError, match="encoding must be one of"):
        messages.image(np.zeros((2, 2), np.uint8), stamp=0, frame_id="", encoding="yuv422")


def test_reader_messages_filter_topics_and_empty_selection() -> None:
    bag = BAGS_DIR / "sim_config2"
    with BagReader(bag) as reader:
        only = [m.topic for m in reader.messages(["/matches"])]
        assert set(only) == {"/matches"}
        assert len(only) == reader.topics["matches"].count
        assert list(reader.messages(["no/such/topic"])) == []
        log_times = [m.log_time for m in reader.messages()]
        assert log_times == sorted(log_times)


# --------------------------------------------------------------------------------------------
# Every bundled bag, message by message, through DDS into the live node
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def live_node() -> Iterator[tuple[Any, Any, Any]]:
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from ros_helpers import RosContext

    from tri_node.bag.play import message_class
    from tri_node.ros.node import TriangulationNode, points_qos

    ros = RosContext()
    try:
        # Reliable subscriptions so that no message can be lost (the default is best effort).
        reliable = [
            Parameter(f"qos_overrides./{topic}.subscription.reliability", value="reliable")
            for topic in ("matches", "left/camera_info", "right/camera_info")
        ]
        node = ros.add(TriangulationNode(context=ros.context, parameter_overrides=reliable))
        feeder = ros.add(Node("bag_feeder", context=ros.context))
        publishers = {
            topic: feeder.create_publisher(
                message_class(
                    POINT_CLOUD2 if topic in ("matches", "ground_truth/points") else CAMERA_INFO
                ),
                topic,
                10,
            )
            for topic in REQUIRED_TOPICS
        }
        clouds: list[Any] = []
        feeder.create_subscription(
            message_class(POINT_CLOUD2), "points", clouds.append, points_qos(), raw=True
        )
        assert ros.spin_until(
            lambda: (
                all(publishers[t].get_subscription_count() > 0 for t in REQUIRED_TOPICS[:3])
                and node.count_subscribers("/points") > 0
            )
        )
        yield ros, publishers, clouds
    finally:
        ros.close()


def feed_bag(live: tuple[Any, Any, Any], bag: Path) -> list[bytes]:
    """Publish every message of the bag in log-time order; return one raw cloud per frame."""
    ros, publishers, clouds = live
    out: list[bytes] = []
    with BagReader(bag) as reader:
        for message in reader.messages():
            topic = normalize_topic(message.topic)
            before = len(clouds)
            publishers[topic].publish(message.data)
            if topic == "matches":
                assert ros.spin_until(lambda b=before: len(clouds) > b), f"no cloud for {bag}"
                out.extend(clouds[before:])
            else:
                ros.spin_for(0.002)
    ros.spin_for(0.05)
    return out


def decode_cloud(raw: bytes) -> Any:
    return typestore().deserialize_cdr(raw, POINT_CLOUD2)


@pytest.mark.parametrize("bag", BUNDLED, ids=ALL_NAMES)
def test_bag_through_dds_into_the_node(bag: Path, live_node: tuple[Any, Any, Any]) -> None:
    first = feed_bag(live_node, bag)
    frames = list(frames_of(bag))
    assert len(first) == len(frames)  # one cloud per matches frame
    noise = noise_of(bag)
    by_sigma: dict[float, list[tuple[NDArray[np.float64], NDArray[np.float64]]]] = {}
    depth_errors: list[NDArray[np.float64]] = []
    for k, (raw, frame) in enumerate(zip(first, frames, strict=True)):
        cloud = decode_cloud(raw)
        assert messages.stamp_ns(cloud) == frame["stamp"]
        assert cloud.header.frame_id == frame["left/camera_info"].header.frame_id
        P0 = projection_from_camera_info(frame["left/camera_info"])
        P1 = projection_from_camera_info(frame["right/camera_info"])
        matches = read_matches(frame["matches"])
        points = read_points(cloud)
        res = triangulate(P0, P1, matches.x0, matches.x1, method="polynomial")
        good = res.valid & res.in_front
        expected = np.where(good[:, None], res.points, np.nan).astype(np.float32)
        got = np.stack([points[n] for n in ("x", "y", "z")], axis=1)
        np.testing.assert_array_equal(got, expected)  # identical to triangulate()
        np.testing.assert_array_equal(
            points["reprojection_error"], res.reprojection_error.astype(np.float32)
        )
        np.testing.assert_array_equal(points["id"], matches.extra["id"])
        truth = read_points(frame["ground_truth/points"])
        rows = np.searchsorted(matches.extra["id"], truth["id"])
        X_true = np.stack([truth[n] for n in ("x", "y", "z")], axis=1)
        error = res.points[rows] - X_true
        if noise is None:
            depth_errors.append(np.abs(error[good[rows], 2]))
            continue
        sigma = noise[k]
        cov = triangulate(P0, P1, matches.x0, matches.x1, sigma_px=sigma).covariance
        assert cov is not None
        ok = good[rows] & np.isfinite(cov[rows]).all(axis=(1, 2))
        d2 = np.einsum("ni,nij,nj->n", error[ok], np.linalg.inv(cov[rows][ok]), error[ok])
        by_sigma.setdefault(sigma, []).append((d2, res.reprojection_error[good] / sigma))
    for sigma, parts in by_sigma.items():
        d2 = np.concatenate([p[0] for p in parts])
        reprojection = np.concatenate([p[1] for p in parts])
        assert d2.size >= 0.85 * 50 * len(parts)
        # First-order theory: d2 ~ chi2(3), median 2.37; the optimal residual is sigma times
        # sqrt(chi2(1) / 2) per view, median 0.48 sigma.
        assert 1.0 < np.median(d2) < 4.5, (sigma, np.median(d2))
        assert 0.25 < np.median(reprojection) < 0.75, (sigma, np.median(reprojection))
    if noise is None:
        # Middlebury: about 7 mm median depth error (issue text); correct matches dominate.
        assert np.median(np.concatenate(depth_errors)) < 0.012
    second = feed_bag(live_node, bag)
    assert second == first  # the same output on a second run, byte for byte
