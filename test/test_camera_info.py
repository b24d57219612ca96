"""The CameraInfo tri_node builds: sensor_msgs' definitions, REP 103 frames, ``p`` as the camera.

Sections: :func:`decompose_projection` (RQ: accuracy, exactness for rectified cameras, signs,
failures); :func:`camera_info_fields` defaults; and every CameraInfo that the simulator, the
Middlebury bag maker and the demo rig build: ``k`` upper triangular with ``k[8] = 1``, ``r`` a
rotation, ``p`` the camera bit for bit and consistent with ``k`` and ``r``
(``p[:, :3] = s k r^T``, so ``cv2.undistortPoints`` with the message's ``k, d, r, p`` leaves
the pixels where they are), ``plumb_bob`` with zero coefficients, frames ``*_optical_frame``.
The projective scene is the documented exception: its ``k`` and ``r`` are the Euclidean
camera's and do not describe ``p``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from msg_adapters import projection_from_camera_info
from tri_node.bag import BagReader, messages
from tri_node.bag.messages import camera_info_fields, decompose_projection
from tri_node.data import middlebury, scenes, simulate, stereo

PAPER_K = np.diag([700.0, 700.0, 1.0])


def check_calibration(msg: Any) -> None:
    """Check the fields sensor_msgs defines, whatever ``p`` is."""
    assert msg.header.frame_id.endswith("_optical_frame")
    assert msg.width > 0 and msg.height > 0
    assert msg.distortion_model == "plumb_bob"
    np.testing.assert_array_equal(np.asarray(msg.d), np.zeros(5))
    k = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    r = np.asarray(msg.r, dtype=np.float64).reshape(3, 3)
    assert k[1, 0] == k[2, 0] == k[2, 1] == 0.0 and k[2, 2] == 1.0
    assert k[0, 0] > 0 and k[1, 1] > 0
    np.testing.assert_allclose(r @ r.T, np.eye(3), rtol=0, atol=1e-14)
    assert abs(np.linalg.det(r) - 1.0) < 1e-14


def check_p_described_by_k_r(msg: Any) -> None:
    """``p[:, :3] = s k r^T`` and rectifying with ``k, d, r, p`` keeps every pixel."""
    k = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    r = np.asarray(msg.r, dtype=np.float64).reshape(3, 3)
    P = projection_from_camera_info(msg)
    M = P[:, :3]
    s = np.sign(np.linalg.det(M)) * np.linalg.norm(M[2])
    np.testing.assert_allclose(M, s * k @ r.T, rtol=0, atol=1e-12 * np.abs(M).max())
    x = np.random.default_rng(0).uniform(0, [msg.width, msg.height], (20, 2))
    same = cv2.undistortPoints(x.reshape(-1, 1, 2), k, np.asarray(msg.d), R=r, P=P)
    np.testing.assert_allclose(same.reshape(-1, 2), x, rtol=0, atol=1e-9)


def check_rectified_stereo(left: Any, right: Any, baseline: float) -> None:
    """Check the ROS stereo layout: ``p = (fx 0 cx Tx; 0 fy cy 0; 0 0 1 0)``, ``k = p[:, :3]``."""
    for msg, tx in ((left, 0.0), (right, -left.p[0] * baseline)):
        P = projection_from_camera_info(msg)
        np.testing.assert_array_equal(np.asarray(msg.k).reshape(3, 3), P[:, :3])
        np.testing.assert_array_equal(np.asarray(msg.r), np.eye(3).ravel())
        assert P[0, 1] == P[1, 0] == P[2, 0] == P[2, 1] == 0.0 and P[2, 2] == 1.0
        assert P[1, 3] == P[2, 3] == 0.0
        assert P[0, 3] == pytest.approx(tx, rel=1e-15, abs=0.0)


def camera_infos(bag: Path) -> list[tuple[str, Any]]:
    """Return the decoded camera_infos of a bag with their topics, in log-time order."""
    with BagReader(bag) as reader:
        return [(m.topic, m.decode()) for m in reader.messages() if m.topic.endswith("camera_info")]


# --------------------------------------------------------------------------------------------
# decompose_projection
# --------------------------------------------------------------------------------------------


def random_camera(rng: np.random.Generator) -> np.ndarray:
    K = np.array(
        [
            [rng.uniform(300, 1500), rng.uniform(-5, 5), rng.uniform(-400, 400)],
            [0.0, rng.uniform(300, 1500), rng.uniform(-400, 400)],
            [0.0, 0.0, 1.0],
        ]
    )
    return rng.uniform(0.1, 10) * scenes.camera_matrix(
        K, scenes.random_rotation(rng), rng.standard_normal(3)
    )


def test_decompose_projection_recovers_k_and_r_of_a_general_camera() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        P = random_camera(rng)
        for sign in (1.0, -1.0):  # -P is the same camera
            cal = decompose_projection(sign * P)
            M = sign * P[:, :3]
            np.testing.assert_allclose(cal.scale * cal.k @ cal.r.T, M, atol=1e-12 * abs(M).max())
            assert cal.k[1, 0] == cal.k[2, 0] == cal.k[2, 1] == 0.0 and cal.k[2, 2] == 1.0
            assert cal.k[0, 0] > 0 and cal.k[1, 1] > 0
            np.testing.assert_allclose(cal.r @ cal.r.T, np.eye(3), atol=1e-14)
            assert np.linalg.det(cal.r) == pytest.approx(1.0, abs=1e-14)
            assert np.sign(cal.scale) == np.sign(np.linalg.det(M))
            assert abs(cal.scale) == pytest.approx(np.linalg.norm(M[2]), rel=1e-15)


def test_decompose_projection_agrees_with_an_rq_from_lapack() -> None:
    rng = np.random.default_rng(2)
    J = np.eye(3)[::-1]
    for _ in range(50):
        M = random_camera(rng)[:, :3]
        # RQ from QR: M = K R with K = J U^T J, R = J Q^T for (J M)^T = Q U.
        Q, U = np.linalg.qr((J @ M).T)
        K, R = J @ U.T @ J, J @ Q.T
        D = np.diag(np.sign(np.diag(K)))  # a positive diagonal, as the message wants
        K, R = K @ D, D @ R
        cal = decompose_projection(np.hstack([M, np.zeros((3, 1))]))
        np.testing.assert_allclose(cal.k, K / K[2, 2], rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(cal.r.T, np.sign(np.linalg.det(R)) * R, atol=1e-13)


def test_decompose_projection_is_exact_for_a_camera_in_its_own_frame() -> None:
    P = np.array([[994.978, 0, 342.279, -192.03], [0, 994.978, 254.877, 0], [0, 0, 1, 0]])
    cal = decompose_projection(P)
    np.testing.assert_array_equal(cal.k, P[:, :3])
    np.testing.assert_array_equal(cal.r, np.eye(3))
    assert cal.scale == 1.0
    cal = decompose_projection(-2.0 * P)
    np.testing.assert_array_equal(cal.k, P[:, :3])
    assert cal.scale == -2.0


def test_decompose_projection_refuses_cameras_without_intrinsics() -> None:
    P = np.array([[700.0, 0, 320, 0], [0, 700, 240, 0], [0, 0, 0, 1]])  # centre at infinity
    with pytest.raises(ValueError, match="singular"):
        decompose_projection(P)
    with pytest.raises(ValueError, match="finite"):
        decompose_projection(np.full((3, 4), np.nan))
    with pytest.raises(ValueError, match=r"\(3, 4\)"):
        decompose_projection(np.eye(3))


def test_camera_info_fields_defaults() -> None:
    P = random_camera(np.random.default_rng(3))
    fields = camera_info_fields(P)
    cal = decompose_projection(P)
    assert fields.p.tobytes() == P.tobytes()
    np.testing.assert_array_equal(fields.k, cal.k.ravel())
    np.testing.assert_array_equal(fields.r, cal.r.ravel())
    np.testing.assert_array_equal(fields.d, np.zeros(5))
    assert camera_info_fields(P, distortion_model="rational_polynomial").d.shape == (8,)
    assert camera_info_fields(P, distortion_model="equidistant").d.shape == (4,)
    with pytest.raises(ValueError, match="give D"):
        camera_info_fields(P, distortion_model="fancy")
    # No intrinsics: k zeroed as for an uncalibrated camera; p kept as given.
    for bad in (np.zeros((3, 4)), np.full((3, 4), np.nan)):
        fields = camera_info_fields(bad)
        np.testing.assert_array_equal(fields.k, np.zeros(9))
        np.testing.assert_array_equal(fields.r, np.eye(3).ravel())
        assert fields.p.tobytes() == bad.tobytes()
    with pytest.raises(ValueError, match="P must be finite"):
        messages.camera_info(np.full((3, 4), np.nan), stamp=0, frame_id="c", width=1, height=1)


# --------------------------------------------------------------------------------------------
# What the simulator, the Middlebury maker and the demo build
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(simulate.BUNDLED))
def test_simulated_camera_infos_follow_sensor_msgs(name: str, tmp_path: Path) -> None:
    sim = simulate.BUNDLED[name]
    frames = simulate.simulate_frames(sim)
    simulate.write_bag(sim, tmp_path / name)
    infos = camera_infos(tmp_path / name)
    assert [topic for topic, _ in infos] == ["/left/camera_info", "/right/camera_info"] * len(
        frames
    )
    projective = name.endswith("_projective")
    for k, frame in enumerate(frames):
        left, right = infos[2 * k][1], infos[2 * k + 1][1]
        assert left.header.frame_id == stereo.LEFT_FRAME == frame.left_frame
        assert right.header.frame_id == stereo.RIGHT_FRAME == frame.right_frame
        for msg, P, metric in (
            (left, frame.P0, frame.P0_metric),
            (right, frame.P1, frame.P1_metric),
        ):
            check_calibration(msg)
            assert (msg.width, msg.height) == simulate.PAPER_IMAGE_SIZE
            # p is the camera, bit for bit; k and r are those of the camera in the left
            # optical frame (the same camera unless the scene is projective).
            assert np.asarray(msg.p).tobytes() == np.ascontiguousarray(P).tobytes()
            cal = decompose_projection(metric)
            np.testing.assert_array_equal(np.asarray(msg.k).reshape(3, 3), cal.k)
            np.testing.assert_array_equal(np.asarray(msg.r).reshape(3, 3), cal.r)
            np.testing.assert_allclose(cal.k, PAPER_K, atol=1e-12)
            if projective:
                M = P[:, :3]
                assert not np.allclose(M / np.linalg.norm(M[2]), cal.k @ cal.r.T, atol=1e-3)
            else:
                check_p_described_by_k_r(msg)
        if projective:
            assert frame.points_frame == simulate.PROJECTIVE_FRAME
        else:
            # The world is the left camera's optical frame: P0 = K (I | 0).
            assert frame.points_frame == stereo.LEFT_FRAME
            assert frame.P0_metric is frame.P0 and frame.P1_metric is frame.P1
            np.testing.assert_array_equal(frame.P0, np.hstack([PAPER_K, np.zeros((3, 1))]))
    if sim.scene == "config2":  # a rotated right camera: r is not the identity
        assert not np.allclose(np.asarray(infos[1][1].r), np.eye(3).ravel(), atol=1e-3)
    else:  # configuration 1: both cameras k (I | t), r the identity
        for _, msg in infos:
            np.testing.assert_array_equal(np.asarray(msg.r), np.eye(3).ravel())


def test_projective_bag_says_what_its_camera_infos_are(tmp_path: Path) -> None:
    simulate.write_bag(simulate.BUNDLED["sim_config1_near_projective"], tmp_path / "p")
    simulate.write_bag(simulate.BUNDLED["sim_config2"], tmp_path / "e")
    with BagReader(tmp_path / "p") as reader:
        note = reader.custom_data["tri_node.projective_frame"]
    assert "projective frame" in note and "do not describe p" in note
    with BagReader(tmp_path / "e") as reader:
        assert "tri_node.projective_frame" not in reader.custom_data


def test_middlebury_camera_infos_are_a_rectified_ros_stereo_pair(tmp_path: Path) -> None:
    middlebury.write_image_bag(tmp_path / "images")
    expected = middlebury.projections()
    with BagReader(tmp_path / "images") as reader:
        frames = {m.topic: m.decode().header.frame_id for m in reader.messages()}
    assert frames["/left/image_rect"] == frames["/ground_truth/disparity"] == middlebury.LEFT_FRAME
    assert frames["/right/image_rect"] == middlebury.RIGHT_FRAME
    (_, left), (_, right) = camera_infos(tmp_path / "images")
    assert left.header.frame_id == middlebury.LEFT_FRAME == stereo.LEFT_FRAME
    assert right.header.frame_id == middlebury.RIGHT_FRAME == stereo.RIGHT_FRAME
    for msg, P in zip((left, right), expected, strict=True):
        check_calibration(msg)
        check_p_described_by_k_r(msg)
        assert (msg.width, msg.height) == middlebury.IMAGE_SIZE
        assert np.asarray(msg.p).tobytes() == P.tobytes()
    check_rectified_stereo(left, right, middlebury.BASELINE_M)


def test_demo_camera_infos_are_a_rectified_ros_stereo_pair() -> None:
    scene = stereo.demo_scene(np.random.default_rng(0), n=10)
    left = stereo.camera_info_message(scene.P0, stamp_ns=5, frame_id=stereo.LEFT_FRAME)
    right = stereo.camera_info_message(scene.P1, stamp_ns=5, frame_id=stereo.RIGHT_FRAME)
    for msg, P in ((left, scene.P0), (right, scene.P1)):
        check_calibration(msg)
        check_p_described_by_k_r(msg)
        assert (msg.width, msg.height) == stereo.DEMO_IMAGE_SIZE
        assert np.asarray(msg.p).tobytes() == np.ascontiguousarray(P).tobytes()
        np.testing.assert_array_equal(np.asarray(msg.k).reshape(3, 3), stereo.DEMO_K)
        # The same arrays as the rosbags message the bags carry.
        bag_msg = messages.camera_info(P, stamp=5, frame_id=msg.header.frame_id, width=1, height=1)
        for name in ("d", "k", "r", "p"):
            assert np.asarray(getattr(msg, name)).tobytes() == getattr(bag_msg, name).tobytes()
    check_rectified_stereo(left, right, stereo.DEMO_BASELINE_M)


def test_the_builders_examples_run() -> None:
    import doctest

    result = doctest.testmod(messages, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 1 and result.failed == 0
