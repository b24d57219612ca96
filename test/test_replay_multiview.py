"""``tri_node replay`` of a three-camera bag built here with tri_node.bag's writer.

The bag has ``cam0/camera_info``, ``cam1/camera_info``, ``cam2/camera_info`` (one per frame,
as drivers publish them), ``matches`` with ``u0 ... v2`` and ``ground_truth/points``; the
replay finds the cameras itself, triangulates like ``triangulate_views`` and reports the
points per number of observing cameras.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_pipeline_multiview import CAMERAS, ids, observations, rig

from msg_adapters import create_matches, read_points
from tri_node.bag import CAMERA_INFO, POINT_CLOUD2, BagReader, BagWriter, messages, replay
from tri_node.triangulation import triangulate_views

S0 = 1_700_000_000_000_000_000
FRAMES = 3


def write_bag(path: Path) -> None:
    Ps = rig()
    types = messages.typestore().types
    with BagWriter(path) as writer:
        for name in CAMERAS:
            writer.add_topic(f"/{name}/camera_info", CAMERA_INFO)
        writer.add_topic("/matches", POINT_CLOUD2)
        writer.add_topic("/ground_truth/points", POINT_CLOUD2)
        for f in range(FRAMES):
            stamp = S0 + f * 100_000_000
            for k, name in enumerate(CAMERAS):
                info = messages.camera_info(
                    Ps[k], stamp=stamp, frame_id=f"{name}_optical", width=640, height=480
                )
                writer.write(f"/{name}/camera_info", stamp + k, info)
            xs, X = observations(Ps, seed=f)
            msg = create_matches(
                messages.header(stamp, "cam0_optical"),
                xs[0],
                xs[1],
                ids(xs.shape[1]),
                more=[xs[2]],
                msg_class=types["sensor_msgs/msg/PointCloud2"],
                field_class=types["sensor_msgs/msg/PointField"],
            )
            writer.write("/matches", stamp + 10, msg)
            truth = np.zeros(
                X.shape[0], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("id", "<u4")]
            )
            for k, c in enumerate("xyz"):
                truth[c] = X[:, k]
            truth["id"] = np.arange(X.shape[0])
            writer.write(
                "/ground_truth/points", stamp + 11, messages.cloud(stamp, "cam0_optical", truth)
            )


def test_replay_of_a_three_camera_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag, out = tmp_path / "three", tmp_path / "out"
    write_bag(bag)
    status = replay.main([str(bag), "-o", str(out)])
    stdout = capsys.readouterr().out
    assert status == 0, stdout
    assert "cameras=cam0,cam1,cam2, method=optimal" in stdout
    Ps = rig()
    with BagReader(out, require=["points"]) as reader:
        clouds = [read_points(m.decode()) for m in reader.messages(["points"])]
    assert len(clouds) == FRAMES
    counts = np.zeros(4, dtype=int)
    valid_counts = np.zeros(4, dtype=int)
    for f, points in enumerate(clouds):
        xs, _ = observations(Ps, seed=f)
        expected = triangulate_views(Ps, xs.astype(np.float32).astype(np.float64))
        np.testing.assert_array_equal(np.isfinite(points["x"]), expected.in_front)
        valid = expected.in_front
        np.testing.assert_array_equal(points["z"][valid], expected.points[valid, 2].astype("f4"))
        views = np.isfinite(xs).all(axis=2).sum(axis=0)
        np.testing.assert_array_equal(points["views"], views)
        counts += np.bincount(views, minlength=4)
        valid_counts += np.bincount(views[valid], minlength=4)
    result = replay.replay(bag, tmp_path / "again", cameras=CAMERAS)
    groups = {g.views: g for g in result.summary.by_views}
    assert set(groups) == {1, 2, 3}
    for k, group in groups.items():
        assert (group.points, group.valid) == (counts[k], valid_counts[k])
        assert group.compared == valid_counts[k]  # every valid point has its ground truth
    assert groups[1].valid == 0 and np.isnan(groups[1].median_error_3d)
    assert groups[3].median_error_3d > 0
    assert "seen by 3 cameras" in stdout and "seen by 1 camera" in stdout


def test_replay_cameras_option_and_its_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "three"
    write_bag(bag)
    status = replay.main([str(bag), "-o", str(tmp_path / "two"), "--cameras", "cam0,cam2"])
    out = capsys.readouterr()
    assert status == 0, out.err  # a stereo replay of two of the cameras: u2, v2 ride along
    with BagReader(tmp_path / "two", require=["points"]) as reader:
        (first, *_) = [read_points(m.decode()) for m in reader.messages(["points"])]
    assert "views" not in (first.dtype.names or ()) and "u2" in (first.dtype.names or ())
    status = replay.main([str(bag), "-o", str(tmp_path / "x"), "--cameras", "cam0,cam1,cam9"])
    assert status == 1 and "cam9/camera_info" in capsys.readouterr().err
    status = replay.main([str(bag), "-o", str(tmp_path / "y"), "--method", "polynomial"])
    assert status == 2 and "with 3 cameras" in capsys.readouterr().err
    assert replay.bag_cameras(["cam1/camera_info", "left/camera_info"]) == ("cam1", "left")
