"""Tests of tri_node.matching.matcher (ROS-free OpenCV matching) on rendered textured stereo pairs.

The pairs come from tri_node.data.simulate.textured_stereo_pair: a textured wall with a textured
board in front, rendered exactly, so every pixel's true disparity is known.
"""

from __future__ import annotations

import array
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from msg_adapters import ENCODINGS, ImageError, image_array
from tri_node.data.simulate import TexturedPair, textured_stereo_pair
from tri_node.matching.matcher import (
    MatcherConfig,
    MatchResult,
    epipolar_distance,
    match_extra,
    match_stereo,
    to_gray,
)
from tri_node.triangulation import fundamental_from_projections


@pytest.fixture(scope="module")
def pair() -> TexturedPair:
    return textured_stereo_pair(np.random.default_rng(0), size=(480, 360), focal_px=400.0)


def disparity_error(pair: TexturedPair, result: MatchResult) -> NDArray[np.float64]:
    col = np.rint(result.x0[:, 0]).astype(int)
    row = np.rint(result.x0[:, 1]).astype(int)
    true = pair.disparity[row, col]
    return np.asarray(np.abs(result.x0[:, 0] - result.x1[:, 0] - true), dtype=np.float64)


# -- smoke and accuracy -----------------------------------------------------------------------


def test_sift_matches_agree_with_the_true_disparity(pair: TexturedPair) -> None:
    result = match_stereo(pair.left, pair.right)
    assert len(result) >= 100
    assert np.mean(disparity_error(pair, result) < 1.0) > 0.9
    assert np.mean(np.abs(result.x0[:, 1] - result.x1[:, 1]) < 1.0) > 0.9
    assert result.keypoints[0] >= len(result) and result.keypoints[1] >= len(result)
    assert result.n_ratio == len(result)  # no F: nothing is gated


def test_orb_matches_agree_with_the_true_disparity(pair: TexturedPair) -> None:
    result = match_stereo(pair.left, pair.right, config=MatcherConfig(detector="orb"))
    assert len(result) >= 50
    assert np.mean(disparity_error(pair, result) < 2.0) > 0.75
    assert result.distance.dtype == np.float32
    assert np.all(result.distance == np.round(result.distance))  # Hamming distances


def test_board_and_wall_are_told_apart(pair: TexturedPair) -> None:
    result = match_stereo(pair.left, pair.right)
    disparity = result.x0[:, 0] - result.x1[:, 0]
    near = pair.P0[0, 0] * 0.12 / 2.0  # f * B / Z for the board at 2 m
    far = pair.P0[0, 0] * 0.12 / 4.0
    assert np.sum(np.abs(disparity - near) < 1) >= 10
    assert np.sum(np.abs(disparity - far) < 1) >= 10


def test_epipolar_gate_keeps_only_matches_near_their_lines(pair: TexturedPair) -> None:
    F = fundamental_from_projections(pair.P0, pair.P1)
    loose = match_stereo(pair.left, pair.right, config=MatcherConfig(ratio=0.95))
    gated = match_stereo(
        pair.left, pair.right, config=MatcherConfig(ratio=0.95, epipolar_threshold=1.0), F=F
    )
    assert gated.n_ratio == len(loose)
    assert 0 < len(gated) < len(loose)  # a loose ratio lets wrong matches through; the gate not
    assert np.all(epipolar_distance(F, gated.x0, gated.x1) <= 1.0)
    off = match_stereo(
        pair.left, pair.right, config=MatcherConfig(ratio=0.95, epipolar_threshold=0.0), F=F
    )
    assert len(off) == len(loose)


def test_stricter_ratio_gives_a_subset(pair: TexturedPair) -> None:
    wide = match_stereo(pair.left, pair.right, config=MatcherConfig(ratio=0.9))
    narrow = match_stereo(pair.left, pair.right, config=MatcherConfig(ratio=0.6))
    assert len(narrow) < len(wide)
    wide_rows = {tuple(r) for r in np.hstack([wide.x0, wide.x1]).round(6)}
    assert all(tuple(r) in wide_rows for r in np.hstack([narrow.x0, narrow.x1]).round(6))
    assert np.all(narrow.score >= 0.4 - 1e-6)  # score = 1 - d1/d2 > 1 - ratio


def test_max_features_limits_the_keypoints(pair: TexturedPair) -> None:
    result = match_stereo(pair.left, pair.right, config=MatcherConfig(max_features=50))
    assert max(result.keypoints) <= 60  # SIFT may keep ties at the cut
    assert len(result) <= 60


def test_matching_is_deterministic(pair: TexturedPair) -> None:
    a = match_stereo(pair.left, pair.right)
    b = match_stereo(pair.left.copy(), pair.right.copy())
    np.testing.assert_array_equal(a.x0, b.x0)
    np.testing.assert_array_equal(a.x1, b.x1)
    np.testing.assert_array_equal(a.score, b.score)


def test_colour_images_match_like_their_gray_version(pair: TexturedPair) -> None:
    rgb0 = np.repeat(pair.left[..., None], 3, axis=2)
    rgb1 = np.repeat(pair.right[..., None], 3, axis=2)
    a = match_stereo(rgb0, rgb1)
    b = match_stereo(pair.left, pair.right)
    np.testing.assert_array_equal(a.x0, b.x0)


def test_featureless_images_give_no_matches() -> None:
    blank = np.full((120, 160), 128, dtype=np.uint8)
    result = match_stereo(blank, blank)
    assert len(result) == 0
    assert result.x0.shape == (0, 2) and result.score.shape == (0,)
    assert match_extra(result).shape == (0,)


def test_match_extra_numbers_the_matches(pair: TexturedPair) -> None:
    result = match_stereo(pair.left, pair.right)
    extra = match_extra(result, first_id=7)
    assert extra.dtype.names == ("id", "score")
    np.testing.assert_array_equal(extra["id"], np.arange(7, 7 + len(result)))
    np.testing.assert_array_equal(extra["score"], result.score)
    assert np.all((result.score >= 0) & (result.score <= 1))


# -- options ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"detector": "surf"}, "detector must be one of sift, orb"),
        ({"ratio": 0.0}, "ratio must be a number in (0, 1]"),
        ({"ratio": 1.5}, "ratio must be a number in (0, 1]"),
        ({"ratio": True}, "ratio must be a number"),
        ({"max_features": -1}, "max_features must be an integer >= 0"),
        ({"max_features": 2.5}, "max_features must be an integer >= 0"),
        ({"epipolar_threshold": float("nan")}, "epipolar_threshold must be a finite number"),
        ({"epipolar_threshold": -1.0}, "epipolar_threshold must be a finite number"),
    ],
)
def test_bad_options_are_rejected(kwargs: dict[str, Any], needle: str) -> None:
    with pytest.raises(ValueError, match=needle.replace("(", r"\(").replace("]", r"\]")):
        MatcherConfig(**kwargs)


def test_bad_images_are_rejected() -> None:
    with pytest.raises(ValueError, match="must have dtype uint8 or uint16"):
        to_gray(np.zeros((4, 4), dtype=np.float32))
    with pytest.raises(ValueError, match=r"must have shape \(H, W\) or \(H, W, 3\)"):
        to_gray(np.zeros((4, 4, 4), dtype=np.uint8))


def test_to_gray_handles_channel_order_and_depth() -> None:
    rgb = np.zeros((2, 2, 3), dtype=np.uint8)
    rgb[..., 0] = 255  # pure red
    assert to_gray(rgb)[0, 0] == 76  # 0.299 * 255
    assert to_gray(rgb, bgr=True)[0, 0] == 29  # read as blue: 0.114 * 255
    wide = np.full((2, 2), 65535, dtype=np.uint16)
    assert to_gray(wide)[0, 0] == 255


# -- epipolar distance ------------------------------------------------------------------------


def test_epipolar_distance_is_the_point_line_distance() -> None:
    rng = np.random.default_rng(5)
    F = rng.standard_normal((3, 3))
    x0 = rng.uniform(0, 100, (20, 2))
    x1 = rng.uniform(0, 100, (20, 2))
    got = epipolar_distance(F, x0, x1)
    for k in range(20):
        h0, h1 = np.append(x0[k], 1.0), np.append(x1[k], 1.0)
        line1, line0 = F @ h0, F.T @ h1
        d1 = abs(h1 @ line1) / np.hypot(line1[0], line1[1])
        d0 = abs(h0 @ line0) / np.hypot(line0[0], line0[1])
        assert got[k] == pytest.approx(max(d0, d1))


def test_epipolar_distance_for_a_rectified_pair_is_the_row_difference() -> None:
    F = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    x0 = np.array([[10.0, 20.0], [5.0, 7.5]])
    x1 = np.array([[3.0, 22.5], [9.0, 7.5]])
    np.testing.assert_allclose(epipolar_distance(F, x0, x1), [2.5, 0.0])
    with pytest.raises(ValueError, match=r"F must have shape \(3, 3\)"):
        epipolar_distance(np.eye(2), x0, x1)
    with pytest.raises(ValueError, match=r"must both have shape \(N, 2\)"):
        epipolar_distance(F, x0, x1[:1])


# -- image messages ---------------------------------------------------------------------------


@dataclass
class FakeImage:
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: Any


def test_image_array_reads_padded_rows_and_big_endian() -> None:
    pixels = np.arange(12, dtype=np.uint16).reshape(3, 4) * 300
    rows = pixels.astype(">u2").view(np.uint8).reshape(3, 8)
    padded = np.hstack([rows, np.zeros((3, 4), dtype=np.uint8)])  # step 12 > 8
    msg = FakeImage(3, 4, "mono16", 1, 12, array.array("B", padded.tobytes()))
    got = image_array(msg)
    np.testing.assert_array_equal(got, pixels)
    assert got.dtype == np.uint16 and got.dtype.isnative
    assert list(msg.data) == list(padded.tobytes())  # the message is not modified


def test_image_array_rejects_bad_messages() -> None:
    with pytest.raises(ImageError, match="image encoding must be one of"):
        image_array(FakeImage(1, 1, "yuv422", 0, 2, b"\x00\x00"))
    with pytest.raises(ValueError, match="expected step \\* height"):
        image_array(FakeImage(2, 2, "mono8", 0, 2, b"\x00\x00\x00"))
    with pytest.raises(ValueError, match="step >= 6"):
        image_array(FakeImage(1, 2, "rgb8", 0, 4, b"\x00" * 4))
    assert set(ENCODINGS) == {"mono8", "rgb8", "bgr8", "mono16", "32FC1"}


def test_rendered_pair_has_the_promised_geometry(pair: TexturedPair) -> None:
    assert pair.left.shape == pair.right.shape == (360, 480)
    f, baseline = pair.P0[0, 0], 0.12
    assert set(np.unique(pair.disparity).round(9)) == {
        round(f * baseline / 4.0, 9),
        round(f * baseline / 2.0, 9),
    }
    np.testing.assert_allclose(pair.P1[0, 3], -f * baseline)
    with pytest.raises(ValueError, match="foreground_depth < background_depth"):
        textured_stereo_pair(np.random.default_rng(0), foreground_depth=5.0)
