"""The real-data experiment of section 7 (Graph 9) on the Middlebury Motorcycle matches.

:func:`load_real_matches` reads the matches, their ground truth and the cameras from a bag
(:func:`find_real_bag` looks for it in ``bags/``); :func:`real_frame` builds a projective frame
from the noise-free matches once, with its plane at infinity well away from the scene;
:func:`run_real` triangulates noisy matches in it (and, for comparison, in the Euclidean frame)
and measures the error in the Euclidean frame.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tri_node.data import scenes
from tri_node.paper.measure import (
    PlaneClearance,
    dehomogenize,
    noisy_views,
    plane_clearance,
    projective_plane,
)
from tri_node.paper.progress import Progress, advance
from tri_node.paper.projective import (
    canonical_cameras,
    canonical_v,
    eight_point,
    fit_homography_3d,
)
from tri_node.paper.settings import PLANE_CLEARANCE, PLANE_FACTOR, Settings, generators
from tri_node.triangulation import METHODS, fundamental_from_projections, triangulate

__all__ = [
    "REAL_FRAMES",
    "TOPIC_CAMERAS",
    "TOPIC_GROUND_TRUTH",
    "TOPIC_MATCHES",
    "RealData",
    "RealDataError",
    "RealFrame",
    "RealResults",
    "RealRow",
    "default_bags_dir",
    "find_real_bag",
    "load_real_matches",
    "real_frame",
    "run_real",
]

Array = NDArray[np.float64]

#: Topics of the real-data bag (see docs/bags.md): the matches cloud, its ground truth and the
#: cameras.
TOPIC_MATCHES = "matches"
TOPIC_GROUND_TRUTH = "ground_truth/points"
TOPIC_CAMERAS = ("left/camera_info", "right/camera_info")
#: Frames the real data are triangulated in: the projective one of Graph 9, and the Euclidean
#: one (the bag's cameras) for comparison.
REAL_FRAMES = ("projective", "euclidean")


class RealDataError(ValueError):
    """The real-data bag is missing a topic or field, or cannot be read."""


@dataclass(frozen=True)
class RealData:
    """Matches with ground truth, as read from a bag.

    Attributes
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Camera matrices of the left and right (rectified) images (metres to pixels).
    x0, x1 : ndarray, shape (N, 2)
        Measured matches (pixels), rows with finite ground truth only.
    X : ndarray, shape (N, 3)
        Ground-truth points in the cameras' frame (metres).
    ids : ndarray of int, shape (N,)
        Match ids (the key joining matches and ground truth).
    source : str
        Where the data came from (the bag path).
    """

    P0: Array
    P1: Array
    x0: Array
    x1: Array
    X: Array
    ids: NDArray[np.int64]
    source: str


def find_real_bag(bags_dir: Path) -> Path | None:
    """Find the Middlebury Motorcycle matches bag under ``bags_dir``.

    A candidate is a directory with a ``metadata.yaml`` whose name contains "motorcycle" or
    "middlebury" and whose metadata lists both the ``matches`` and ``ground_truth/points``
    topics. The first candidate in name order is returned, or None.
    """
    if not bags_dir.is_dir():
        return None
    for path in sorted(bags_dir.iterdir()):
        meta = path / "metadata.yaml"
        name = path.name.lower()
        if not meta.is_file() or not ("motorcycle" in name or "middlebury" in name):
            continue
        text = meta.read_text(errors="replace")
        if re.search(rf"name:\s*/?{TOPIC_MATCHES}\s*$", text, re.M) and TOPIC_GROUND_TRUTH in text:
            return path
    return None


def default_bags_dir() -> Path:
    """Return the repository's ``bags/`` directory (next to the ``tri_node`` package)."""
    return Path(__file__).resolve().parents[2] / "bags"


def load_real_matches(bag: Path) -> RealData:
    """Read the first matches frame of a rosbag2 bag with its ground truth and cameras.

    Topics: ``matches`` (PointCloud2 with ``u0, v0, u1, v1, id``), ``ground_truth/points``
    (PointCloud2 with ``x, y, z, id``, metres, in the cameras' frame), ``left/camera_info`` and
    ``right/camera_info`` (their projection matrices ``p``). Leading slashes on topic names are
    accepted. Matches and ground truth are joined on ``id``; matches whose ground truth is not
    finite are dropped.

    Parameters
    ----------
    bag : pathlib.Path
        The bag directory (``metadata.yaml`` and its storage files).

    Returns
    -------
    RealData
        Cameras, matches and ground truth.

    Raises
    ------
    RealDataError
        If the bag cannot be read or lacks a topic, field or matching id.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from msg_adapters import AdapterError, projection_from_camera_info, read_matches, read_points

    wanted = (TOPIC_MATCHES, TOPIC_GROUND_TRUTH, *TOPIC_CAMERAS)
    first: dict[str, object] = {}
    try:
        with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            by_topic = {c.topic.lstrip("/"): c for c in reader.connections}
            missing = [t for t in wanted if t not in by_topic]
            if missing:
                raise RealDataError(
                    f"bag {bag} lacks the topics {missing}; it has {sorted(by_topic)}"
                )
            for topic in wanted:
                conn = by_topic[topic]
                for _, _, raw in reader.messages(connections=[conn]):
                    first[topic] = reader.deserialize(raw, conn.msgtype)
                    break
    except RealDataError:
        raise
    except Exception as err:  # rosbags raises several unrelated types for broken bags
        raise RealDataError(f"cannot read bag {bag}: {type(err).__name__}: {err}") from err
    empty = [t for t in wanted if t not in first]
    if empty:
        raise RealDataError(f"bag {bag} has no message on {empty}")
    try:
        matches = read_matches(first[TOPIC_MATCHES])  # type: ignore[arg-type]
        truth = read_points(first[TOPIC_GROUND_TRUTH])  # type: ignore[arg-type]
        P0 = projection_from_camera_info(first[TOPIC_CAMERAS[0]])  # type: ignore[arg-type]
        P1 = projection_from_camera_info(first[TOPIC_CAMERAS[1]])  # type: ignore[arg-type]
    except AdapterError as err:
        raise RealDataError(f"bag {bag}: {err}") from err
    extra_names = matches.extra.dtype.names or ()
    if "id" not in extra_names:
        raise RealDataError(f"bag {bag}: the matches cloud has no 'id' field ({extra_names})")
    truth_names = truth.dtype.names or ()
    if not {"x", "y", "z", "id"} <= set(truth_names):
        raise RealDataError(
            f"bag {bag}: ground_truth/points needs fields x, y, z, id, got {truth_names}"
        )
    truth = truth.reshape(-1)
    gt_ids = np.asarray(truth["id"], dtype=np.int64)
    gt_xyz = np.column_stack([np.asarray(truth[k], dtype=np.float64) for k in "xyz"])
    match_ids = np.asarray(matches.extra["id"], dtype=np.int64)
    lookup = {int(i): k for k, i in enumerate(gt_ids)}
    rows = [k for k, i in enumerate(match_ids) if int(i) in lookup]
    if not rows:
        raise RealDataError(f"bag {bag}: no match id has a ground-truth point")
    sel = np.asarray(rows, dtype=np.int64)
    X = gt_xyz[[lookup[int(i)] for i in match_ids[sel]]]
    keep = np.isfinite(X).all(axis=1)
    keep &= np.isfinite(matches.x0[sel]).all(axis=1) & np.isfinite(matches.x1[sel]).all(axis=1)
    if keep.sum() < 8:
        raise RealDataError(f"bag {bag}: only {int(keep.sum())} matches have finite ground truth")
    sel = sel[keep]
    return RealData(
        P0=P0,
        P1=P1,
        x0=np.ascontiguousarray(matches.x0[sel]),
        x1=np.ascontiguousarray(matches.x1[sel]),
        X=np.ascontiguousarray(X[keep]),
        ids=match_ids[sel],
        source=str(bag),
    )


@dataclass(frozen=True)
class RealFrame:
    """The projective frame of the real-data experiment, computed once from noise-free matches.

    Attributes
    ----------
    Q0, Q1 : ndarray, shape (3, 4)
        The cameras ``(I | 0)`` and ``([e1]_x F + e1 v^T | e1)`` of the eight-point ``F``.
    v : ndarray, shape (3,)
        The free vector of that pair, chosen so that the plane sent to infinity is the one
        drawn by :func:`~tri_node.paper.measure.projective_plane`.
    H : ndarray, shape (4, 4)
        The fitted transformation from this frame to the Euclidean one (``H X ~ (X_true, 1)``).
    residual : float
        Largest 3D distance (metres) between the ground truth and the noise-free reconstruction
        mapped by ``H``.
    clearance : PlaneClearance
        Where the plane that ``H`` sends to infinity lies (metres).
    required : float
        The distance it must keep from every point and camera centre (metres):
        :data:`~tri_node.paper.settings.PLANE_CLEARANCE` times the scene's extent (the largest
        distance from camera 0's centre to a point or to camera 1's centre).
    """

    Q0: Array
    Q1: Array
    v: Array
    H: Array
    residual: float
    clearance: PlaneClearance
    required: float


def real_frame(
    P0: Array, P1: Array, X: Array, x0: Array, x1: Array, rng: np.random.Generator
) -> RealFrame:
    """Build the projective frame of the real-data experiment from noise-free matches.

    ``F`` comes from the matches by the normalised eight-point algorithm and the cameras are its
    canonical pair (HZ 9.15), as in a projective reconstruction. The plane that pair sends to
    infinity depends on ``v``: the plane is drawn as in the synthetic protocol
    (:func:`~tri_node.paper.measure.projective_plane`: a random normal,
    :data:`~tri_node.paper.settings.PLANE_FACTOR` times the scene's extent from camera 0) and
    ``v`` solved for it (:func:`~tri_node.paper.projective.canonical_v`), so that no point is
    near infinity in this frame. The noise-free points are triangulated there and ``H`` fitted
    to bring them onto the ground truth.

    Parameters
    ----------
    P0, P1 : ndarray, shape (3, 4)
        The Euclidean cameras (metres to pixels).
    X : ndarray, shape (N, 3)
        Ground-truth points (metres), N >= 8.
    x0, x1 : ndarray, shape (N, 2)
        Their exact projections (pixels).
    rng : numpy.random.Generator
        Source of the plane's normal (three standard-normal draws).

    Returns
    -------
    RealFrame
        The frame, its fit and where its plane at infinity lies.

    Raises
    ------
    RealDataError
        If the matches' F is not the cameras' or the plane comes closer than
        :attr:`RealFrame.required` to a point or camera centre (the data do not fit the
        cameras).
    """
    F = eight_point(x0, x1)
    c0 = scenes.camera_centre(P0)
    extent = max(
        float(np.max(np.linalg.norm(X - c0, axis=1))),
        float(np.linalg.norm(scenes.camera_centre(P1) - c0)),
    )
    try:
        v = canonical_v(F, P0, P1, projective_plane(P0, P1, X, rng, factor=PLANE_FACTOR))
    except ValueError as err:  # F of the matches is not the cameras' F
        raise RealDataError(f"the matches do not fit the cameras: {err}") from err
    Q0, Q1 = canonical_cameras(F, v)
    noise_free = triangulate(Q0, Q1, x0, x1, method="polynomial")
    H = fit_homography_3d(noise_free.points_h, X)
    back = dehomogenize(noise_free.points_h, H)
    residual = float(np.max(np.linalg.norm(back - X, axis=1)))
    # A point X_f of this frame is H X_f in the Euclidean one: the plane at infinity
    # (X_f[3] = 0) is the last row of inv(H).
    clearance = plane_clearance(np.linalg.inv(H)[3], P0, P1, X)
    required = PLANE_CLEARANCE * extent
    if not clearance.clearance >= required * (1.0 - 1e-9):
        raise RealDataError(
            f"the projective frame's plane at infinity passes {clearance.clearance:.3g} m from "
            f"the scene, closer than {required:.3g} m (the matches do not fit the cameras)"
        )
    return RealFrame(
        Q0=Q0, Q1=Q1, v=v, H=H, residual=residual, clearance=clearance, required=required
    )


@dataclass(frozen=True)
class RealRow:
    """One data point of Graph 9 (or of the same run in the Euclidean frame).

    Attributes
    ----------
    method : str
        Triangulation method.
    frame : str
        One of :data:`REAL_FRAMES`: where the method triangulated.
    sigma_px : float
        Added noise (pixels per axis).
    err3d_mean : float
        Mean 3D error over all points of all runs, in the Euclidean frame (metres).
    err3d_median : float
        Median of the same errors (metres).
    invalid_rate : float
        Fraction of rows without a finite point.
    nonconverged_rate : float
        Fraction of rows on which an iterative method fell back.
    """

    method: str
    frame: str
    sigma_px: float
    err3d_mean: float
    err3d_median: float
    invalid_rate: float
    nonconverged_rate: float


@dataclass(frozen=True)
class RealResults:
    """Outcome of the real-data experiment (or why it was skipped).

    Attributes
    ----------
    source : str
        The bag used, or the one looked for.
    skipped : str
        Empty when the experiment ran; otherwise the reason (starts with "skipped:").
    rows : tuple of RealRow
        Data points.
    n_points : int
        Matches with ground truth.
    correction_px : float
        Mean distance (pixels, over both images) by which the measured matches were moved to
        agree exactly with the ground truth (the paper: 0.02 px).
    fundamental_rel_diff : float
        ``|F_8pt - F_cameras|`` (both unit norm, sign aligned): the eight-point F from the
        corrected matches against the one of the bag's cameras.
    frame_residual : float
        Largest 3D distance (metres) between the ground truth and the noise-free projective
        reconstruction mapped by the fitted ``H``.
    depth_range : tuple of float
        Smallest and largest ground-truth depth (metres).
    frame : RealFrame or None
        The projective frame (None when skipped).
    """

    source: str
    skipped: str = ""
    rows: tuple[RealRow, ...] = ()
    n_points: int = 0
    correction_px: float = math.nan
    fundamental_rel_diff: float = math.nan
    frame_residual: float = math.nan
    depth_range: tuple[float, float] = (math.nan, math.nan)
    frame: RealFrame | None = None

    def curve(self, method: str, column: str = "err3d_mean", frame: str = "projective") -> Array:
        """Return one column over the noise levels for ``method`` in ``frame``."""
        rows = sorted(
            (r for r in self.rows if r.method == method and r.frame == frame),
            key=lambda r: r.sigma_px,
        )
        return np.array([float(getattr(r, column)) for r in rows])

    @property
    def sigmas(self) -> Array:
        """ndarray, shape (K,): the noise levels (pixels)."""
        return np.array(sorted({r.sigma_px for r in self.rows}), dtype=np.float64)


def run_real(
    data: RealData,
    settings: Settings,
    *,
    methods: Sequence[str] = METHODS,
    progress: Progress | None = None,
) -> RealResults:
    """Run the section 7 experiment (Graph 9) on matches with ground truth.

    1. The matches are replaced by the projections of the ground truth with the bag's cameras:
       they now agree exactly with the Euclidean model.
    2. A projective frame is computed once from these noise-free matches (:func:`real_frame`):
       ``F`` by the normalised eight-point algorithm, cameras ``(I | 0)`` and
       ``([e1]_x F + e1 v^T | e1)`` with ``v`` such that the plane sent to infinity is at
       least :data:`~tri_node.paper.settings.PLANE_CLEARANCE` times the scene's extent from
       every point and camera centre (drawn from the seed), and ``H`` fitted (linear DLT) to
       bring the noise-free points triangulated there onto the ground truth.
    3. For each noise level, ``real_runs`` draws of Gaussian noise are added to the noise-free
       matches; every method triangulates in the projective frame; ``H`` maps the points to the
       Euclidean frame, where the error is measured. The data point is the mean error over all
       points of all runs, as in the paper (the median is kept beside it). The same
       measurements are also triangulated with the bag's cameras (the Euclidean frame).

    Parameters
    ----------
    data : RealData
        Cameras, matches and ground truth.
    settings : Settings
        Noise levels, runs and seed.
    methods : sequence of str, optional
        Methods to run.
    progress : Progress, optional
        Advanced by one step per triangulation call.

    Returns
    -------
    RealResults
        Data points and the diagnostics of steps 1 and 2.
    """
    rng = generators(settings.seed)["real"]
    x0 = scenes.project(data.P0, data.X)
    x1 = scenes.project(data.P1, data.X)
    correction = 0.5 * float(
        np.mean(np.linalg.norm(x0 - data.x0, axis=1) + np.linalg.norm(x1 - data.x1, axis=1))
    )
    F = eight_point(x0, x1)
    F_cam = fundamental_from_projections(data.P0, data.P1)
    sign = 1.0 if float(np.sum(F * F_cam)) >= 0 else -1.0
    f_diff = float(np.linalg.norm(F - sign * F_cam))
    frame = real_frame(data.P0, data.P1, data.X, x0, x1, rng)
    cameras = {"projective": (frame.Q0, frame.Q1), "euclidean": (data.P0, data.P1)}
    to_euclidean = {"projective": frame.H, "euclidean": np.eye(4)}
    n = len(data.X)
    runs = settings.real_runs
    noise = rng.standard_normal((runs, 2, n, 2))
    X_true = np.tile(data.X, (runs, 1))
    rows: list[RealRow] = []
    for sigma in settings.sigmas_px:
        m0, m1 = noisy_views(x0, x1, noise, sigma)
        for frame_name, method in ((f, m) for f in REAL_FRAMES for m in methods):
            advance(progress, f"real σ={sigma:g} {frame_name} {method}")
            Q0, Q1 = cameras[frame_name]
            res = triangulate(Q0, Q1, m0, m1, method=method)  # type: ignore[arg-type]
            err = np.linalg.norm(
                dehomogenize(res.points_h, to_euclidean[frame_name]) - X_true, axis=1
            )
            err = np.where(np.isfinite(err), err, np.inf)
            rows.append(
                RealRow(
                    method=method,
                    frame=frame_name,
                    sigma_px=float(sigma),
                    err3d_mean=float(np.mean(err)),
                    err3d_median=float(np.median(err)),
                    invalid_rate=float(np.mean(~np.isfinite(err))),
                    nonconverged_rate=float(np.mean(~res.converged)),
                )
            )
    z = data.X[:, 2]
    return RealResults(
        source=data.source,
        rows=tuple(rows),
        n_points=n,
        correction_px=correction,
        fundamental_rel_diff=f_diff,
        frame_residual=frame.residual,
        depth_range=(float(z.min()), float(z.max())),
        frame=frame,
    )
