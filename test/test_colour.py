"""Tests of the ``rgb`` field: sampled by the matcher, carried bit for bit to ``points``.

Sections: the sampling and packing functions of :mod:`tri_node.matching.matcher` (every image
encoding, the nearest-pixel rule, bad input); the feature_matcher_node over real DDS (an image
pair in, matches whose ``rgb`` is the left image's colour at each match); the pipeline's fast
and general paths, the triangulation_node over real DDS and ``tri_node replay``, each passing
an ``rgb`` field through unchanged: colours, and bit patterns no colour has (NaN payloads, a
signalling NaN, infinities, -0) that any float cast or normalisation would change.
"""

from __future__ import annotations

import array
import doctest
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_helpers import Feeder, RosContext, cloud_array, header, matches_message, next_stamp
from sensor_msgs.msg import Image, PointCloud2
from test_matcher_node import PAIR, Rig

import tri_node.pipeline.process as process_module
from msg_adapters import Matches, read_matches, read_points
from tri_node.bag import (
    CAMERA_INFO,
    POINT_CLOUD2,
    BagReader,
    BagWriter,
    messages,
    replay,
    typestore,
)
from tri_node.demo import camera_info_message, demo_scene
from tri_node.matching import matcher
from tri_node.matching.matcher import (
    MatcherConfig,
    match_extra,
    match_stereo,
    sample_rgb,
    unpack_rgb,
)
from tri_node.pipeline import (
    LEFT,
    RIGHT,
    Frame,
    FrameAssembler,
    PipelineConfig,
    ingest_matches,
    process_frame,
)
from tri_node.ros import TriangulationNode
from tri_node.triangulation.records import kernel_enabled, use_kernel

SCENE = demo_scene(np.random.default_rng(21), n=60, sigma=0.5)
N = SCENE.x0.shape[0]
STAMP = 1_700_000_000_000_000_000

#: rgb bit patterns that are no colour: each changes under a float cast or normalisation.
ODD_BITS = np.array(
    [
        0x7FC00001,  # quiet NaN with a payload
        0x7F800001,  # signalling NaN (a float64 round trip sets its quiet bit)
        0xFFFFFFFF,  # negative NaN, all payload bits set
        0x7F800000,  # +inf
        0xFF800000,  # -inf
        0x80000000,  # -0.0
        0x00000001,  # the smallest denormal (flushed to zero by FTZ/DAZ arithmetic)
        0x00800000,  # R = 128: the smallest normal float
        0x00FFFFFF,  # white
    ],
    dtype=np.uint32,
)


def colour_bits(n: int, *, odd: bool) -> NDArray[np.uint32]:
    """Random 0x00RRGGBB colours, the first rows replaced by :data:`ODD_BITS` if ``odd``."""
    bits = np.random.default_rng(5).integers(0, 1 << 24, n, dtype=np.uint32)
    if odd:
        bits[: ODD_BITS.size] = ODD_BITS
    return bits


def matcher_extra(bits: NDArray[np.uint32], dtype: str = "<f4") -> NDArray[np.void]:
    """Build the matcher's fields ``id``, ``score``, ``rgb``, the last holding ``bits``."""
    extra = np.zeros(bits.size, dtype=[("id", "<u4"), ("score", "<f4"), ("rgb", dtype)])
    extra["id"] = np.arange(bits.size)
    extra["score"] = 0.5
    extra["rgb"].view(np.dtype(dtype.replace("f", "u")))[...] = bits
    return extra


def rgb_bits(points: NDArray[np.void]) -> NDArray[np.uint32]:
    """Return the ``rgb`` field of points as uint32 bits (native order)."""
    field = points["rgb"]
    assert field.dtype.kind == "f" and field.dtype.itemsize == 4
    return np.ascontiguousarray(field, dtype=np.float32).view(np.uint32)


def nearest_colour(image: NDArray[Any], x: NDArray[np.floating]) -> NDArray[np.uint8]:
    """R, G, B of the pixel nearest to each position: brute force, one pixel at a time."""
    out = np.zeros((x.shape[0], 3), dtype=np.uint8)
    for k, (u, v) in enumerate(np.asarray(x, dtype=np.float64)):
        col, row = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
        out[k] = image[row, col]
    return out


def packed(rgb: NDArray[np.uint8]) -> NDArray[np.uint32]:
    r, g, b = (rgb[:, k].astype(np.uint32) for k in range(3))
    return np.asarray((r << 16) | (g << 8) | b, dtype=np.uint32)


# --------------------------------------------------------------------------------------------
# Sampling and packing (ROS-free)
# --------------------------------------------------------------------------------------------


def test_examples_of_the_matcher_module_run() -> None:
    finder = doctest.DocTestFinder()
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    report: list[str] = []
    for test in finder.find(matcher, globs={}):
        runner.run(test, out=report.append, clear_globs=True)
    assert runner.tries >= 5
    assert runner.failures == 0, "".join(report)


def colourful(gray: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Make an RGB image whose three channels differ, with the texture of ``gray``."""
    g = gray.astype(np.int32)
    return np.stack([g, np.minimum(g + 40, 255), g // 2], axis=-1).astype(np.uint8)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8", "mono16", "32FC1"])
def test_sample_rgb_is_the_nearest_pixel_in_every_encoding(encoding: str) -> None:
    rng = np.random.default_rng(8)
    h, w = 40, 50
    x = np.column_stack([rng.uniform(-0.5, w - 0.5, 500), rng.uniform(-0.5, h - 0.5, 500)])
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    grey8 = rng.integers(0, 256, (h, w), dtype=np.uint8)
    if encoding in ("rgb8", "bgr8"):
        image: NDArray[Any] = rgb if encoding == "rgb8" else rgb[..., ::-1]
        expected = nearest_colour(rgb, x)
    elif encoding == "mono8":
        image = grey8
        expected = nearest_colour(np.repeat(grey8[..., None], 3, axis=2), x)
    elif encoding == "mono16":
        image = rng.integers(0, 65536, (h, w), dtype=np.uint16)
        scaled = (image // 257).astype(np.uint8)  # 65535 -> 255, as the detectors see it
        expected = nearest_colour(np.repeat(scaled[..., None], 3, axis=2), x)
    else:  # 32FC1: an intensity in [0, 1], clipped; NaN is black
        image = rng.uniform(-0.5, 1.5, (h, w)).astype(np.float32)
        image[0, :5] = [np.nan, np.inf, -np.inf, 0.5, 1.0]
        level = np.rint(np.nan_to_num(np.clip(image.astype(np.float64), 0, 1)) * 255)
        expected = nearest_colour(np.repeat(level[..., None], 3, axis=2).astype(np.uint8), x)
        x[:5] = [[0, 0], [1, 0], [2, 0], [3, 0], [4, 0]]
        expected[:5] = [[0] * 3, [255] * 3, [0] * 3, [128] * 3, [255] * 3]
    got = sample_rgb(image, x, bgr=encoding == "bgr8")
    assert got.dtype == np.float32 and got.shape == (500,)
    np.testing.assert_array_equal(got.view(np.uint32), packed(expected))
    np.testing.assert_array_equal(unpack_rgb(got), expected)


def test_sample_rgb_rounds_half_a_pixel_up_and_stays_inside() -> None:
    image = np.arange(4 * 3, dtype=np.uint8).reshape(3, 4)  # grey value = 4 * row + col
    x = np.array([[-0.5, -0.5], [0.49, 0.49], [0.5, 0.5], [3.49, 2.49], [1.5, 1.0]])
    grey = unpack_rgb(sample_rgb(image, x))[:, 0]
    assert grey.tolist() == [0, 0, 5, 11, 6]


@pytest.mark.parametrize(
    ("image", "x", "needle"),
    [
        (np.zeros((3, 4, 4), np.uint8), np.zeros((1, 2)), r"shape \(H, W\) or \(H, W, 3\)"),
        (np.zeros((3, 4), np.int16), np.zeros((1, 2)), "dtype uint8, uint16 or floating"),
        (np.zeros((3, 4), np.uint8), np.zeros((2, 3)), r"x must have shape \(N, 2\)"),
        (np.zeros((3, 4), np.uint8), np.array([[3.5, 0.0]]), r"got \(3.5, 0\) at row 0"),
        (np.zeros((3, 4), np.uint8), np.array([[0, 0], [0, -0.6]]), "at row 1"),
        (np.zeros((3, 4), np.uint8), np.array([[np.nan, 0.0]]), "finite pixels inside"),
    ],
)
def test_sample_rgb_rejects_bad_input(image: Any, x: Any, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        sample_rgb(image, x)


def test_no_colour_is_a_nan_or_an_infinity() -> None:
    every = np.arange(1 << 24, dtype=np.uint32).view(np.float32)
    assert np.isfinite(every).all() and (every >= 0).all()
    assert unpack_rgb(every[[0xFF8000]]).tolist() == [[255, 128, 0]]


def test_unpack_rgb_reads_bits_in_either_byte_order_and_refuses_casts() -> None:
    bits = colour_bits(50, odd=True)
    expected = np.stack([(bits >> 16) & 255, (bits >> 8) & 255, bits & 255], axis=1)
    np.testing.assert_array_equal(unpack_rgb(bits.view(np.float32)), expected)
    np.testing.assert_array_equal(unpack_rgb(bits.astype(">u4").view(">f4")), expected)
    with pytest.raises(ValueError, match="float32 or uint32"):
        unpack_rgb(np.zeros(3))  # float64


def test_match_extra_adds_the_rgb_field_bit_for_bit() -> None:
    result = match_stereo(PAIR.left, PAIR.right)
    bits = colour_bits(len(result), odd=True)
    extra = match_extra(result, first_id=3, rgb=bits.view(np.float32))
    assert extra.dtype.names == ("id", "score", "rgb")
    assert [extra.dtype.fields[n][1] for n in ("id", "score", "rgb")] == [0, 4, 8]  # type: ignore[index]
    np.testing.assert_array_equal(rgb_bits(extra), bits)
    assert match_extra(result).dtype.names == ("id", "score")
    with pytest.raises(ValueError, match=r"rgb must be a float32 array of shape"):
        match_extra(result, rgb=np.zeros(len(result)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"rgb must be a float32 array of shape"):
        match_extra(result, rgb=bits[:-1].view(np.float32))


# --------------------------------------------------------------------------------------------
# The feature_matcher_node over DDS
# --------------------------------------------------------------------------------------------


def image_msg(pixels: NDArray[Any], stamp: int, frame_id: str, encoding: str) -> Image:
    """Build a little-endian sensor_msgs/Image of any of the encodings, rows unpadded."""
    a = np.ascontiguousarray(pixels)
    msg = Image(header=header(stamp, frame_id), encoding=encoding, is_bigendian=0)
    msg.height, msg.width = a.shape[:2]
    msg.step = int(a.shape[1] * (a.shape[2] if a.ndim == 3 else 1) * a.dtype.itemsize)
    msg.data = array.array("B", a.astype(a.dtype.newbyteorder("<")).tobytes())
    return msg


def stereo_images(encoding: str) -> tuple[NDArray[Any], NDArray[Any], NDArray[np.uint8]]:
    """Left and right image in ``encoding``, and the left one's R, G, B as (H, W, 3) uint8."""
    left, right = colourful(PAIR.left), colourful(PAIR.right)
    if encoding == "rgb8":
        return left, right, left
    if encoding == "bgr8":
        return left[..., ::-1], right[..., ::-1], left
    if encoding == "mono8":
        return PAIR.left, PAIR.right, np.repeat(PAIR.left[..., None], 3, axis=2)
    # mono16: 8-bit texture in the high byte, noise in the low byte; the colour is value // 257
    rng = np.random.default_rng(2)
    wide = [
        g.astype(np.uint16) * 256 + rng.integers(0, 256, g.shape, dtype=np.uint16)
        for g in (PAIR.left, PAIR.right)
    ]
    grey = (wide[0] // 257).astype(np.uint8)
    return wide[0], wide[1], np.repeat(grey[..., None], 3, axis=2)


@pytest.fixture
def ros() -> Iterator[RosContext]:
    s = RosContext()
    try:
        yield s
    finally:
        s.close()


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8", "mono16"])
def test_matcher_node_publishes_the_left_colour_of_each_match(
    ros: RosContext, encoding: str
) -> None:
    rig = Rig(ros)
    assert rig.node.publish_rgb
    left, right, left_rgb = stereo_images(encoding)
    stamp = next_stamp()
    rig.left.publish(image_msg(left, stamp, "cam_left", encoding))
    rig.right.publish(image_msg(right, stamp, "cam_right", encoding))
    assert rig.wait(1)
    (cloud,) = rig.matches
    assert [(f.name, f.offset, f.datatype) for f in cloud.fields][-1] == ("rgb", 24, 7)
    got = read_matches(cloud)
    assert got.x0.shape[0] >= 50
    expected = packed(nearest_colour(left_rgb, got.x0))  # x0: float32 in the message
    np.testing.assert_array_equal(rgb_bits(got.extra), expected)
    # The same bits straight from the message bytes, at the field's offset.
    raw = np.frombuffer(bytes(cloud.data), dtype=np.uint8).reshape(-1, cloud.point_step)
    np.testing.assert_array_equal(raw[:, 24:28].copy().view("<u4").ravel(), expected)
    assert cloud.is_dense
    assert len({int(b) for b in expected}) > 10  # the colours vary from match to match


def test_publish_rgb_false_leaves_the_field_out_and_applies_at_run_time(
    ros: RosContext,
) -> None:
    rig = Rig(ros, publish_rgb=False)
    assert not rig.node.publish_rgb
    left, right, _ = stereo_images("rgb8")
    first, second = next_stamp(), next_stamp()
    rig.left.publish(image_msg(left, first, "cam_left", "rgb8"))
    rig.right.publish(image_msg(right, first, "cam_right", "rgb8"))
    assert rig.wait(1)
    assert [f.name for f in rig.matches[0].fields] == ["u0", "v0", "u1", "v1", "id", "score"]
    expected = match_stereo(left, right, config=MatcherConfig())
    np.testing.assert_array_equal(read_matches(rig.matches[0]).x0, expected.x0.astype(np.float32))
    (result,) = rig.node.set_parameters([Parameter("publish_rgb", value=True)])
    assert result.successful and rig.node.publish_rgb
    rig.left.publish(image_msg(left, second, "cam_left", "rgb8"))
    rig.right.publish(image_msg(right, second, "cam_right", "rgb8"))
    assert rig.wait(2)
    assert [f.name for f in rig.matches[1].fields][-1] == "rgb"
    (result,) = rig.node.set_parameters([Parameter("publish_rgb", value="yes")])
    assert not result.successful  # a string for a bool parameter


def test_matcher_node_drops_a_32fc1_pair_with_a_warning_and_goes_on(ros: RosContext) -> None:
    rig = Rig(ros)
    logs: list[Log] = []
    rig.feeder.create_subscription(
        Log, "/rosout", logs.append, QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    )
    ros.spin_for(0.3)  # /rosout discovery
    stamp = next_stamp()
    depth = PAIR.left.astype(np.float32) / 255.0
    rig.left.publish(image_msg(depth, stamp, "cam_left", "32FC1"))
    rig.right.publish(image_msg(PAIR.right, stamp, "cam_right", "mono8"))
    assert ros.spin_until(lambda: any("32FC1" in log.msg for log in logs))
    (log,) = [log for log in logs if "32FC1" in log.msg]
    assert log.level == 30 and "dropped an image pair" in log.msg
    assert rig.matches == []
    good = next_stamp()
    rig.left.publish(image_msg(PAIR.left, good, "cam_left", "mono8"))
    rig.right.publish(image_msg(PAIR.right, good, "cam_right", "mono8"))
    assert rig.wait(1)  # the node is still matching


# --------------------------------------------------------------------------------------------
# Through the pipeline: fast path and general path
# --------------------------------------------------------------------------------------------


def assembled(data: bytes, config: PipelineConfig) -> Frame[Any]:
    """Assemble serialised matches with the scene's cameras into a frame, as the node does."""
    assembler: FrameAssembler[Any] = FrameAssembler(config)
    for camera, P in ((LEFT, SCENE.P0), (RIGHT, SCENE.P1)):
        info = messages.camera_info(P, stamp=STAMP, frame_id="cam", width=640, height=480)
        assembler.add_camera_info(camera, STAMP, info)
    (frame,) = ingest_matches(assembler, data).frames
    return frame


@pytest.fixture
def kernel_calls(monkeypatch: pytest.MonkeyPatch) -> list[bool]:
    """Answers of the fast path's kernel (``triangulate_records``) during the test."""
    calls: list[bool] = []
    real = process_module.triangulate_records

    def spy(*args: Any, **kwargs: Any) -> bool:
        calls.append(real(*args, **kwargs))
        return calls[-1]

    monkeypatch.setattr(process_module, "triangulate_records", spy)
    return calls


BEHIND = 9  # a row made to triangulate behind the cameras


def behind_pixels() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    x0, x1 = SCENE.x0.copy(), SCENE.x1.copy()
    X = np.array([0.1, -0.2, -3.0, 1.0])
    for x, P in ((x0, SCENE.P0), (x1, SCENE.P1)):
        h = P @ X
        x[BEHIND] = h[:2] / h[2]
    return x0, x1


#: The ways through process_frame: the kernel's records (also written into the serialised
#: message), and the general path (covariance, the kernel off, invalid rows left out).
PATHS = {
    "fast": PipelineConfig(),
    "fast_serialized": PipelineConfig(),
    "general_covariance": PipelineConfig(publish_covariance=True),
    "general_no_kernel": PipelineConfig(),
    "general_dropped_rows": PipelineConfig(keep_invalid=False),
}


def published_rows(path: str) -> NDArray[np.intp]:
    rows = np.arange(N)
    return np.delete(rows, BEHIND) if path.endswith("dropped_rows") else rows


@pytest.mark.parametrize("odd", [False, True], ids=["colours", "odd_bits"])
@pytest.mark.parametrize("path", list(PATHS))
def test_pipeline_carries_rgb_bit_for_bit(kernel_calls: list[bool], path: str, odd: bool) -> None:
    config = PATHS[path]
    bits = colour_bits(N, odd=odd)
    x0, x1 = behind_pixels() if path == "general_dropped_rows" else (SCENE.x0, SCENE.x1)
    msg = messages.matches(STAMP, "cam", x0, x1, matcher_extra(bits))
    frame = assembled(bytes(typestore().serialize_cdr(msg, POINT_CLOUD2)), config)
    with use_kernel(path != "general_no_kernel"):
        output = process_frame(frame, config, serialized=path == "fast_serialized")
    if path.startswith("fast"):
        assert kernel_calls == [kernel_enabled()]  # the kernel wrote the records
    elif path == "general_dropped_rows":
        assert kernel_calls == ([False] if kernel_enabled() else [])  # it declined the frame
    else:
        assert kernel_calls == []
    rows = published_rows(path)
    assert output.points.shape == rows.shape
    np.testing.assert_array_equal(output.points["id"], rows)
    np.testing.assert_array_equal(rgb_bits(output.points), bits[rows])
    assert output.is_dense == (not odd)  # only a NaN in rgb makes the cloud non-dense
    assert (output.serialized is not None) == (path == "fast_serialized")
    if output.serialized is not None:
        cloud: Any = typestore().deserialize_cdr(bytes(output.serialized.data), POINT_CLOUD2)
        np.testing.assert_array_equal(rgb_bits(read_points(cloud)), bits)


@pytest.mark.parametrize("kernel", [True, False], ids=["fast", "general"])
def test_a_big_endian_rgb_field_is_byte_swapped_never_cast(kernel: bool) -> None:
    # Matches read from a big-endian cloud: the output is in native order, the same bits.
    bits = colour_bits(N, odd=True)
    matches = Matches(SCENE.x0, SCENE.x1, matcher_extra(bits, dtype=">f4"))
    frame = Frame(STAMP, SCENE.P0, SCENE.P1, "cam", matches, (None, None))
    with use_kernel(kernel):
        output = process_frame(frame, PipelineConfig())
    assert output.points.dtype["rgb"] == np.dtype("=f4")
    np.testing.assert_array_equal(rgb_bits(output.points), bits)


# --------------------------------------------------------------------------------------------
# The triangulation_node over DDS
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tri_ros() -> Iterator[RosContext]:
    with RosContext() as ros:
        yield ros


@pytest.fixture(scope="module")
def feeder(tri_ros: RosContext) -> Feeder:
    return Feeder(tri_ros, name="colour_feeder")


@pytest.fixture
def start_node(tri_ros: RosContext, feeder: Feeder) -> Iterator[Callable[..., Any]]:
    started: list[TriangulationNode] = []

    def start(**params: Any) -> TriangulationNode:
        node = TriangulationNode(
            context=tri_ros.context,
            parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
        )
        started.append(node)
        tri_ros.add(node)
        feeder.wait_connected(node)
        return node

    try:
        yield start
    finally:
        for node in started:
            tri_ros.remove(node)


NODE_PATHS = {
    "fast": {},
    "general_covariance": {"publish_covariance": True},
    "general_dropped_rows": {"keep_invalid": False},
}


@pytest.mark.parametrize("odd", [False, True], ids=["colours", "odd_bits"])
@pytest.mark.parametrize("path", list(NODE_PATHS))
def test_triangulation_node_passes_rgb_through_bit_for_bit(
    start_node: Callable[..., Any],
    feeder: Feeder,
    kernel_calls: list[bool],
    path: str,
    odd: bool,
) -> None:
    start_node(**NODE_PATHS[path])
    bits = colour_bits(N, odd=odd)
    x0, x1 = behind_pixels() if path == "general_dropped_rows" else (SCENE.x0, SCENE.x1)
    stamp = next_stamp()
    infos = (
        camera_info_message(SCENE.P0, stamp_ns=stamp, frame_id="stereo_left"),
        camera_info_message(SCENE.P1, stamp_ns=stamp, frame_id="stereo_right"),
    )
    feeder.send_cameras(stamp, *infos)
    feeder.matches.publish(matches_message(stamp, x0, x1, matcher_extra(bits)))
    msg = feeder.cloud_for(stamp)
    assert msg is not None
    expected_calls = {
        "fast": [True],
        "general_covariance": [],
        "general_dropped_rows": [False],
    }[path]
    assert kernel_calls == (expected_calls if kernel_enabled() else [])
    points = cloud_array(msg)
    rows = published_rows(path)
    np.testing.assert_array_equal(points["id"], rows)
    np.testing.assert_array_equal(rgb_bits(points), bits[rows])
    # In the message bytes, at the offset its PointField gives.
    (field,) = [f for f in msg.fields if f.name == "rgb"]
    assert (field.datatype, field.count) == (7, 1)
    raw = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(-1, msg.point_step)
    at = field.offset
    np.testing.assert_array_equal(raw[:, at : at + 4].copy().view("<u4").ravel(), bits[rows])
    assert msg.is_dense == (not odd)


def test_matcher_to_triangulation_node_over_dds(ros: RosContext) -> None:
    """The live chain: the points' rgb is the left image's colour at each match."""
    rig = Rig(ros)
    node = ros.add(TriangulationNode(context=ros.context))
    points: list[PointCloud2] = []
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    rig.feeder.create_subscription(PointCloud2, "points", points.append, qos)
    assert ros.spin_until(lambda: node.count_subscribers("/points") > 0)
    assert ros.spin_until(lambda: rig.feeder.count_subscribers("/matches") >= 2)
    left, right, left_rgb = stereo_images("rgb8")
    stamp = next_stamp()
    rig.send_cameras(PAIR, stamp)
    rig.left.publish(image_msg(left, stamp, "cam_left", "rgb8"))
    rig.right.publish(image_msg(right, stamp, "cam_right", "rgb8"))
    assert ros.spin_until(lambda: bool(points) and bool(rig.matches))
    matches = read_matches(rig.matches[0])
    cloud = cloud_array(points[0])
    assert cloud.shape[0] == matches.x0.shape[0] >= 50
    np.testing.assert_array_equal(rgb_bits(cloud), packed(nearest_colour(left_rgb, matches.x0)))


# --------------------------------------------------------------------------------------------
# tri_node replay
# --------------------------------------------------------------------------------------------


def rgb_bag(path: Path, bits: NDArray[np.uint32]) -> Path:
    with BagWriter(path) as bag:
        bag.add_topic("/left/camera_info", CAMERA_INFO)
        bag.add_topic("/right/camera_info", CAMERA_INFO)
        bag.add_topic("/matches", POINT_CLOUD2)
        for k, (camera, P) in enumerate((("left", SCENE.P0), ("right", SCENE.P1))):
            info = messages.camera_info(P, stamp=STAMP, frame_id=camera, width=640, height=480)
            bag.write(f"/{camera}/camera_info", STAMP + k, info)
        matches = messages.matches(STAMP, "left", SCENE.x0, SCENE.x1, matcher_extra(bits))
        bag.write("/matches", STAMP + 10, matches)
    return path


@pytest.mark.parametrize(
    "options",
    [[], ["--publish-covariance", "true"], ["--method", "midpoint"]],
    ids=["fast", "general_covariance", "general_midpoint"],
)
def test_replay_carries_rgb_bit_for_bit(
    tmp_path: Path, options: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    bits = colour_bits(N, odd=True)
    bag = rgb_bag(tmp_path / "in", bits)
    out = tmp_path / "out"
    assert replay.main([str(bag), "-o", str(out), "--no-progress", *options]) == 0
    assert "frames                       1" in capsys.readouterr().out
    with BagReader(out, require=["points"]) as reader:
        clouds: list[Any] = [m.decode() for m in reader.messages(["points"])]
    (cloud,) = clouds
    points = read_points(cloud)
    np.testing.assert_array_equal(points["id"], np.arange(N))
    np.testing.assert_array_equal(rgb_bits(points), bits)
    assert not cloud.is_dense  # the NaN patterns
