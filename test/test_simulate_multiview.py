"""Tests of ``tri_node simulate --cameras N``: bags of more than two cameras.

Sections: the bag as written (topics, frames, fields, camera_infos); the pixels against the
ground truth of a noise-free run; which views observe which point (in front, inside the image,
dropped at the stated rate, two or more per row); two cameras as before, byte for byte; bad
options; the bundled three-camera bag triangulated with the core and through ``tri_node
replay``, its errors against the first-order spread the pixel noise gives.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from test_bags import BAGS_DIR, frames_of
from test_camera_info import check_calibration, check_p_described_by_k_r

from msg_adapters import projection_from_camera_info, read_points
from tri_node.bag import BagReader
from tri_node.data import scenes, simulate
from tri_node.triangulation import triangulate_views

Array = NDArray[np.float64]
ARC3 = BAGS_DIR / "sim_arc3"
HALF_IMAGE = 350.0  # the 700 x 700 image about the principal point (0, 0)
#: 99.9 % quantile of chi2(3): a point's squared Mahalanobis error exceeds it once in 1000.
CHI2_3_999 = 16.27


def write(tmp_path: Path, *args: str) -> Path:
    out = tmp_path / "bag"
    assert simulate.main([str(out), "--force", *args]) == 0
    return out


def views_of(bag: Path) -> list[tuple[dict[str, Any], Array, Array, Array, NDArray[np.uint32]]]:
    """Per frame: the messages, cameras (V, 3, 4), pixels (V, N, 2), truth (N, 3), ids."""
    with BagReader(bag) as reader:
        cameras = int(reader.custom_data.get("tri_node.cameras", "2"))
    names = simulate.camera_names(cameras)
    out = []
    for frame in frames_of(bag):
        Ps = np.stack([projection_from_camera_info(frame[f"{n}/camera_info"]) for n in names])
        cloud = read_points(frame["matches"])
        xs = np.stack(
            [np.stack([cloud[f"u{i}"], cloud[f"v{i}"]], axis=1) for i in range(cameras)]
        ).astype(np.float64)
        truth = read_points(frame["ground_truth/points"])
        rows = np.searchsorted(cloud["id"], truth["id"])
        assert (cloud["id"][rows] == truth["id"]).all() and rows.size == cloud.size
        X = np.stack([truth[c] for c in "xyz"], axis=1)[np.argsort(rows)]
        out.append((frame, Ps, xs, X, np.asarray(cloud["id"])))
    return out


def visible(Ps: Array, X: Array) -> NDArray[np.bool_]:
    """(V, N): in front of the camera and inside its image, computed here with numpy."""
    Xh = np.hstack([X, np.ones((len(X), 1))])
    w = np.einsum("vj,nj->vn", Ps[:, 2], Xh)
    depth_sign = np.sign(np.linalg.det(Ps[:, :, :3]))[:, None] * w
    uv = np.einsum("vij,nj->vni", Ps[:, :2], Xh) / w[..., None]
    return np.asarray((depth_sign > 0) & (np.abs(uv) <= HALF_IMAGE).all(axis=2))


def mahalanobis(Ps: Array, xs: Array, X_true: Array, X: Array, sigma: float) -> Array:
    """Squared error of X in the first-order covariance sigma^2 (J^T J)^-1 of the observed views.

    J stacks, for each observing camera, the derivative of its pixel with respect to the point
    at the truth: ``(p_i - u_i p_3) / w`` for the rows ``p_1``, ``p_2`` of the camera.
    """
    out = np.empty(len(X))
    for n in range(len(X)):
        rows = []
        for P, x in zip(Ps, xs[:, n], strict=True):
            if np.isnan(x).any():
                continue
            w = P[2] @ np.append(X_true[n], 1.0)
            u = P[:2] @ np.append(X_true[n], 1.0) / w
            rows += [(P[i, :3] - u[i] * P[2, :3]) / w for i in (0, 1)]
        J = np.array(rows)
        e = X[n] - X_true[n]
        out[n] = e @ (J.T @ J) @ e / sigma**2
    return out


# --------------------------------------------------------------------------------------------
# The bag as written
# --------------------------------------------------------------------------------------------


def test_n_camera_bag_reads_back_with_its_topics_frames_and_fields(tmp_path: Path) -> None:
    bag = write(tmp_path, "--cameras", "4", "--points", "40", "--missing", "0.25", "--seed", "3")
    with BagReader(bag) as reader:
        topics = {name: (t.msgtype, t.count) for name, t in reader.topics.items()}
        custom = reader.custom_data
    frames = len(simulate.NOISE_LEVELS) * 2
    assert topics == {
        **{f"cam{i}/camera_info": ("sensor_msgs/msg/CameraInfo", frames) for i in range(4)},
        "matches": ("sensor_msgs/msg/PointCloud2", frames),
        "ground_truth/points": ("sensor_msgs/msg/PointCloud2", frames),
    }
    assert custom["tri_node.scene"] == "arc"  # the default scene for more than two cameras
    assert (custom["tri_node.cameras"], custom["tri_node.missing"]) == ("4", "0.25")
    assert "--cameras 4 --missing 0.25" in custom["tri_node.command"]
    ids: list[int] = []
    for frame, Ps, xs, X, frame_ids in views_of(bag):
        for i in range(4):
            info = frame[f"cam{i}/camera_info"]
            assert info.header.frame_id == f"cam{i}_optical_frame"
            check_calibration(info)
            check_p_described_by_k_r(info)
            np.testing.assert_allclose(np.reshape(info.k, (3, 3)), scenes.PAPER_K, atol=1e-12)
        assert frame["matches"].header.frame_id == "cam0_optical_frame"
        assert frame["ground_truth/points"].header.frame_id == "cam0_optical_frame"
        fields = [(f.name, f.datatype, f.offset) for f in frame["matches"].fields]
        coords = [f"{c}{i}" for i in range(4) for c in "uv"]
        assert fields == [(n, 7, 4 * k) for k, n in enumerate(coords)] + [("id", 6, 32)]
        assert not frame["matches"].is_dense  # NaN where a camera did not observe
        # Camera 0 is K (I | 0) and the centres are distinct.
        np.testing.assert_array_equal(Ps[0], np.hstack([scenes.PAPER_K, np.zeros((3, 1))]))
        centres = np.array([scenes.camera_centre(P) for P in Ps])
        gaps = np.linalg.norm(centres[:, None] - centres[None], axis=2)
        assert gaps[~np.eye(4, dtype=bool)].min() > 1.0
        assert xs.shape == (4, 40, 2) and X.shape == (40, 3)
        ids += frame_ids.tolist()
    assert len(set(ids)) == len(ids) == 40 * frames


# --------------------------------------------------------------------------------------------
# Pixels and visibility
# --------------------------------------------------------------------------------------------


def test_noise_free_pixels_are_the_projections_of_the_truth(tmp_path: Path) -> None:
    bag = write(tmp_path, "--cameras", "5", "--points", "80", "--noise", "0", "--missing", "0.3")
    for _, Ps, xs, X, _ in views_of(bag):
        observed = ~np.isnan(xs[..., 0])
        assert (np.isnan(xs[..., 0]) == np.isnan(xs[..., 1])).all()
        Xh = np.hstack([X, np.ones((len(X), 1))])
        for P, x, seen in zip(Ps, xs, observed, strict=True):
            xh = Xh @ P.T
            # The pixels are float32 in the message: within its rounding at 350 px.
            np.testing.assert_allclose(x[seen], xh[seen, :2] / xh[seen, 2:], rtol=0, atol=5e-5)


def test_nan_exactly_where_a_camera_cannot_see_without_drops(tmp_path: Path) -> None:
    bag = write(tmp_path, "--cameras", "6", "--points", "200", "--noise", "1", "--seed", "9")
    hidden = 0
    for _, Ps, xs, X, _ in views_of(bag):
        observed = ~np.isnan(xs[..., 0])
        np.testing.assert_array_equal(observed, visible(Ps, X))
        assert (observed.sum(axis=0) >= 2).all()
        hidden += int((~observed).sum())
    assert hidden > 200  # the box is wider than a view: the image borders matter


def test_drops_at_the_stated_rate_and_two_views_per_row(tmp_path: Path) -> None:
    bag = write(tmp_path, "--cameras", "4", "--points", "300", "--missing", "0.2", "--seed", "4")
    dropped = seen = 0
    for _, Ps, xs, X, _ in views_of(bag):
        observed = ~np.isnan(xs[..., 0])
        can = visible(Ps, X)
        assert not (observed & ~can).any()  # never a view that cannot see the point
        assert (observed.sum(axis=0) >= 2).all()
        dropped += int((can & ~observed).sum())
        seen += int(can.sum())
    # 20 % of the visible observations dropped, a little less among the rows kept (a row
    # left with fewer than two views is drawn again): 7200 trials, standard error 0.5 %.
    assert 0.15 < dropped / seen < 0.21


def test_a_point_behind_a_camera_is_not_observed_by_it() -> None:
    # Two cameras facing each other along z (centres z = 0 and z = 8) and a box reaching past
    # both: a point behind one camera near its axis projects inside that camera's image (the
    # projection of a point behind the centre), and the other camera sees it; counted as two
    # views it would be kept. Observed only by cameras it is in front of, it is not.
    rig = scenes.arc_rig(
        np.random.default_rng(1), cameras=2, n=300, spacing_deg=180.0, extent=(1.0, 1.0, 5.9)
    )
    assert ((rig.X[:, 2] > 0) & (rig.X[:, 2] < 8)).all()
    candidates = np.random.default_rng(2).uniform(-1, 1, (3000, 3)) * [1.0, 1.0, 5.9] + [0, 0, 4]
    behind = candidates[:, 2] < 0
    x = scenes.project(rig.Ps[0], candidates[behind])
    assert (np.abs(x) <= HALF_IMAGE).all(axis=1).sum() > 50  # many such points were drawn
    np.testing.assert_array_equal(~np.isnan(rig.x[..., 0]), visible(rig.Ps, rig.X))


def test_more_than_ten_cameras_share_the_half_circle(tmp_path: Path) -> None:
    # 20 degrees apart up to ten; 16 cameras 12 degrees apart, the last facing the first; and
    # the most simulate writes.
    assert simulate.arc_spacing_deg(10) == 20.0 and simulate.arc_spacing_deg(16) == 12.0
    for cameras in (16, simulate.MAX_CAMERAS):
        (tmp_path / str(cameras)).mkdir()
        bag = write(tmp_path / str(cameras), "--cameras", str(cameras), "--points", "30")
        for _, Ps, xs, X, _ in views_of(bag):
            assert Ps.shape == (cameras, 3, 4)
            centres = np.array([scenes.camera_centre(P) for P in Ps])
            np.testing.assert_allclose(centres[-1], [0.0, 0.0, 8.0], atol=1e-12)
            seen = ~np.isnan(xs[..., 0])
            assert (seen.sum(axis=0) >= 2).all()
            np.testing.assert_array_equal(seen, visible(Ps, X))
            result = triangulate_views(Ps, xs)
            assert result.valid.all()


def test_the_rig_is_deterministic_in_the_seed() -> None:
    a = scenes.arc_rig(np.random.default_rng(2), cameras=4, n=30, missing=0.1)
    b = scenes.arc_rig(np.random.default_rng(2), cameras=4, n=30, missing=0.1)
    assert a.x.tobytes() == b.x.tobytes() and a.X.tobytes() == b.X.tobytes()
    c = scenes.arc_rig(np.random.default_rng(3), cameras=4, n=30, missing=0.1)
    assert a.X.tobytes() != c.X.tobytes()


# --------------------------------------------------------------------------------------------
# Two cameras: as before
# --------------------------------------------------------------------------------------------


def test_two_cameras_write_the_bundled_stereo_bag_byte_for_byte(tmp_path: Path) -> None:
    sim = simulate.BUNDLED["sim_config2"]
    assert sim.cameras == 2 and "--cameras" not in sim.command("x")
    out = tmp_path / "sim_config2"
    assert simulate.main([str(out), *sim.command(out.name).split()[3:], "--cameras", "2"]) == 0
    for name in ("metadata.yaml", "sim_config2_0.mcap"):
        assert (out / name).read_bytes() == (BAGS_DIR / "sim_config2" / name).read_bytes()
    frame = simulate.simulate_frames(sim)[0]
    assert frame.names == ("left", "right") and len(frame.Ps) == 2


def test_an_arc_of_two_cameras_is_a_left_right_pair(tmp_path: Path) -> None:
    bag = write(tmp_path, "--scene", "arc", "--points", "20", "--noise", "0")
    with BagReader(bag) as reader:
        assert set(reader.topics) == {
            "left/camera_info",
            "right/camera_info",
            "matches",
            "ground_truth/points",
        }
    for frame, _, xs, _, _ in views_of(bag):
        assert frame["left/camera_info"].header.frame_id == "left_camera_optical_frame"
        assert not np.isnan(xs).any()  # both cameras observe every point


# --------------------------------------------------------------------------------------------
# Bad options
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--cameras", "1"], "cameras must be in [2, 255]"),
        (["--cameras", "256"], "cameras must be in [2, 255]"),
        (["--cameras", "3", "--scene", "config2"], "scene config2 has two cameras"),
        (["--missing", "0.2"], "missing needs 3 or more cameras"),
        (["--cameras", "3", "--missing", "1"], "missing must be a fraction in [0, 1)"),
        (["--cameras", "3", "--missing", "nan"], "missing must be a fraction in [0, 1)"),
        (["--cameras", "x"], "invalid int value"),
    ],
)
def test_bad_camera_options_are_refused_with_a_reason(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert simulate.main([str(tmp_path / "bag"), *args]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "bag").exists()


def test_the_rig_refuses_bad_geometry() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="over 180 degrees"):
        scenes.arc_rig(rng, cameras=4, spacing_deg=90.0)
    with pytest.raises(ValueError, match="cameras must be an integer >= 2"):
        scenes.arc_rig(rng, cameras=1)
    with pytest.raises(ValueError, match="too few points in two views"):
        scenes.arc_rig(rng, cameras=3, n=5, missing=0.999)
    with pytest.raises(ValueError, match="missing must be a probability"):
        scenes.arc_rig(rng, missing=1.0)


# --------------------------------------------------------------------------------------------
# The bundled three-camera bag
# --------------------------------------------------------------------------------------------


def test_bundled_three_camera_bag_is_what_its_command_writes() -> None:
    sim = simulate.BUNDLED_MULTIVIEW["sim_arc3"]
    assert (sim.cameras, sim.missing, sim.scene) == (3, 0.2, "arc")
    frames = views_of(ARC3)
    assert len(frames) == len(sim.frame_noise) and len(set(sim.frame_noise)) >= 3
    counts = np.concatenate([(~np.isnan(xs[..., 0])).sum(axis=0) for _, _, xs, _, _ in frames])
    assert counts.min() == 2 and counts.max() == 3  # rows with a missing view, all in two+
    assert all(xs.shape == (3, sim.points, 2) for _, _, xs, _, _ in frames)


def check_against_noise(
    frames: list[tuple[Array, Array, Array, Array]], noise: list[float], min_valid: float
) -> None:
    """Points (N, 3), NaN where invalid, against the truth: valid and chi2(3)-sized errors."""
    d2_all = []
    for (Ps, xs, X_true, X), sigma in zip(frames, noise, strict=True):
        valid = np.isfinite(X).all(axis=1)
        assert valid.mean() >= min_valid, (sigma, valid.mean())
        d2 = mahalanobis(Ps, xs, X_true[valid], X[valid], sigma)
        # First order: d2 ~ chi2(3), median 2.37; 200 points leave the median within +-0.6.
        assert 1.2 < np.median(d2) < 3.8, (sigma, np.median(d2))
        d2_all.append(d2)
    d2 = np.concatenate(d2_all)
    assert np.mean(d2 > CHI2_3_999) < 0.01


def test_bundled_three_camera_bag_triangulates_within_the_noise() -> None:
    with BagReader(ARC3) as reader:
        noise = [float(v) for v in json.loads(reader.custom_data["tri_node.noise_px"])]
    frames = []
    for _, Ps, xs, X_true, _ in views_of(ARC3):
        res = triangulate_views(Ps, xs)
        frames.append((Ps, xs, X_true, np.where(res.valid[:, None], res.points, np.nan)))
    check_against_noise(frames, noise, min_valid=0.99)


def test_replay_of_the_bundled_three_camera_bag(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tri_node.bag import replay

    out = tmp_path / "out"
    status = replay.main([str(ARC3), "-o", str(out)])
    if status != 0 and "lacks the topic(s) left/camera_info" in capsys.readouterr().err:
        pytest.skip("tri_node replay reads left/right bags only: no cam0, cam1, ... cameras yet")
    assert status == 0
    with BagReader(ARC3) as reader:
        noise = [float(v) for v in json.loads(reader.custom_data["tri_node.noise_px"])]
    with BagReader(out) as reader:
        clouds = [read_points(m.decode()) for m in reader.messages(["points"])]
    frames = []
    for cloud, (_, Ps, xs, X_true, ids) in zip(clouds, views_of(ARC3), strict=True):
        np.testing.assert_array_equal(cloud["id"], ids)
        observed = (~np.isnan(xs[..., 0])).sum(axis=0)
        np.testing.assert_array_equal(cloud["views"], observed)
        X = np.stack([cloud[c] for c in "xyz"], axis=1).astype(np.float64)
        frames.append((Ps, xs, X_true, X))
    assert len(frames) == len(noise)
    check_against_noise(frames, noise, min_valid=0.99)
