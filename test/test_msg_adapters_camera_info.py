"""Tests for msg_adapters.projection_from_camera_info on rclpy and rosbags CameraInfo."""

from __future__ import annotations

from collections.abc import Callable
from functools import cache
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import CameraInfo

from msg_adapters import AdapterError, CameraInfoError, projection_from_camera_info


@cache
def rosbags_camera_info_class() -> Any:
    return get_typestore(Stores.ROS2_JAZZY).types["sensor_msgs/msg/CameraInfo"]


def rclpy_camera_info(p: Any) -> Any:
    msg = CameraInfo(width=640, height=480, distortion_model="plumb_bob")
    msg.p = p
    return msg


def rosbags_camera_info(p: Any) -> Any:
    types = get_typestore(Stores.ROS2_JAZZY).types
    header = types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="left_camera"
    )
    roi = types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    return rosbags_camera_info_class()(
        header=header,
        height=480,
        width=640,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=np.eye(3).ravel(),
        r=np.eye(3).ravel(),
        p=np.asarray(p, np.float64),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


@pytest.fixture(params=["rclpy", "rosbags"])
def make_msg(request: pytest.FixtureRequest) -> Callable[[Any], Any]:
    return rclpy_camera_info if request.param == "rclpy" else rosbags_camera_info


def stereo_right_projection(rng: np.random.Generator) -> np.ndarray:
    """K [I | -K b] of a rectified right camera, with a random focal length and baseline."""
    f = rng.uniform(300, 1200)
    K = np.array([[f, 0.0, rng.uniform(300, 340)], [0.0, f, rng.uniform(220, 260)], [0, 0, 1]])
    P = np.hstack([K, np.zeros((3, 1))])
    P[0, 3] = -f * rng.uniform(0.05, 0.5)  # Tx = -fx * baseline, metres -> pixels
    return P


def test_good_projection_is_returned_as_a_fresh_3x4_copy(make_msg: Callable[[Any], Any]) -> None:
    P = stereo_right_projection(np.random.default_rng(0))
    msg = make_msg(P.ravel())

    result = projection_from_camera_info(msg)

    assert result.shape == (3, 4)
    assert result.dtype == np.float64
    np.testing.assert_array_equal(result, P)
    assert not np.shares_memory(result, msg.p)
    result[0, 0] = -1.0
    assert msg.p[0] == P[0, 0]


def test_a_repeated_matrix_is_a_fresh_copy_every_time(make_msg: Callable[[Any], Any]) -> None:
    P = stereo_right_projection(np.random.default_rng(7))
    msg = make_msg(P.ravel())
    first = projection_from_camera_info(msg)  # checked, then remembered by its bytes
    second = projection_from_camera_info(msg)
    np.testing.assert_array_equal(second, P)
    assert not np.shares_memory(first, second) and not np.shares_memory(second, msg.p)
    first[0, 0] = -1.0
    assert second[0, 0] == P[0, 0]
    for _ in range(2):  # a bad matrix is never remembered: it fails every time
        with pytest.raises(CameraInfoError, match="all zeros"):
            projection_from_camera_info(make_msg(np.zeros(12)))


def test_accepts_a_plain_list_and_a_3x4_array() -> None:
    P = stereo_right_projection(np.random.default_rng(1))
    for p in (P.ravel().tolist(), P):
        np.testing.assert_array_equal(projection_from_camera_info(SimpleNamespace(p=p)), P)


def test_all_zeros_says_uncalibrated(make_msg: Callable[[Any], Any]) -> None:
    with pytest.raises(CameraInfoError, match=r"all zeros: the camera is uncalibrated.*left_p"):
        projection_from_camera_info(make_msg(np.zeros(12)))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_is_rejected(make_msg: Callable[[Any], Any], bad: float) -> None:
    p = stereo_right_projection(np.random.default_rng(2)).ravel()
    p[5] = bad
    with pytest.raises(CameraInfoError, match=r"non-finite entries at flat indices \[5\]"):
        projection_from_camera_info(make_msg(p))


@pytest.mark.parametrize("rank", [1, 2])
def test_rank_deficient_is_rejected(make_msg: Callable[[Any], Any], rank: int) -> None:
    rng = np.random.default_rng(3 + rank)
    P = rng.normal(size=(3, rank)) @ rng.normal(size=(rank, 4))
    with pytest.raises(CameraInfoError, match=rf"has rank {rank} but a projection .* rank 3"):
        projection_from_camera_info(make_msg(P.ravel()))


@pytest.mark.parametrize("length", [0, 9, 11, 13, 16])
def test_wrong_length_is_rejected(make_msg: Callable[[Any], Any], length: int) -> None:
    with pytest.raises(CameraInfoError, match=rf"must hold 12 numbers .*got {length} "):
        projection_from_camera_info(make_msg(np.arange(1.0, length + 1)))


@pytest.mark.parametrize(
    ("msg", "pattern"),
    [
        (SimpleNamespace(k=[1.0] * 9), r"has no field 'p'"),
        (SimpleNamespace(p=["a"] * 12), r"must be 12 numbers, got list"),
        (SimpleNamespace(p=None), r"must hold 12 numbers .*got 1 \(shape \(\)\)"),
        (SimpleNamespace(p=[[1.0, 2.0], [3.0]]), r"must be 12 numbers"),
    ],
)
def test_malformed_message(msg: Any, pattern: str) -> None:
    with pytest.raises(CameraInfoError, match=pattern) as info:
        projection_from_camera_info(msg)
    assert isinstance(info.value, AdapterError)
