"""The real-data bags: the Middlebury 2014 Motorcycle pair as scikit-image ships it.

``skimage.data.stereo_motorcycle()`` returns the rectified left and right images of the
Motorcycle scene down-sampled by 4 (741 x 500 pixels, RGB) and the ground-truth disparity of the
left image; the data are bundled in the scikit-image wheel, so nothing is downloaded. Its
docstring gives the calibration for that size, used here: focal length 994.978 px, principal
point (311.193, 254.877) px in the left image, ``doffs`` = 31.086 px (the right principal point
is at x = 311.193 + 31.086), baseline 193.001 mm. A left pixel with disparity ``d`` therefore
lies at depth ``Z = f * B / (d + doffs)``. Pixels without ground truth hold ``inf`` in this copy
(not NaN, as the docstring says); they are treated as unknown.

The camera_infos are those of a rectified ROS stereo pair (:func:`projections`): ``p`` is
``(fx' 0 cx' Tx; 0 fy' cy' 0; 0 0 1 0)`` with ``Tx = 0`` for the left camera and
``Tx = -f B`` for the right one, ``k = p[:, :3]``, ``r`` the identity, ``plumb_bob`` with zero
coefficients, 741 x 500 pixels. They, the images and the matches are stamped with the cameras'
optical frames (:data:`LEFT_FRAME`, :data:`RIGHT_FRAME`, REP 103), and the ground truth, like the
node's output, with the left one.

Two bags are made from it:

* the **image bag** (``/left/image_rect``, ``/right/image_rect`` as ``rgb8``, both
  camera_infos and ``/ground_truth/disparity`` as ``32FC1``; about 3.7 MB), the input of the
  live demo. It is too big to commit, so it is generated from the pinned scikit-image wheel
  when needed (:func:`ensure_image_bag`);
* the **matches bag** (``bags/middlebury_motorcycle``, committed): both camera_infos, the
  ``/matches`` that :func:`tri_node.matching.matcher.match_stereo` finds with the matcher node's
  default
  options (SIFT, ratio 0.75, epipolar gate 2 px) and ``/ground_truth/points``: for every match
  whose left pixel has a ground-truth disparity, the point at that depth on the left pixel's
  ray (fields ``x, y, z`` FLOAT64 and the match's ``id``).

Run ``python -m tri_node.data.middlebury --matches bags/middlebury_motorcycle --force`` to rebuild
the committed bag, ``--images DIR`` for the image bag.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tri_node.bag import (
    CAMERA_INFO,
    IMAGE,
    POINT_CLOUD2,
    RELIABLE_QOS,
    SENSOR_DATA_QOS,
    BagError,
    BagWriter,
    messages,
)
from tri_node.data import stereo
from tri_node.matching.matcher import MatcherConfig, match_extra, match_stereo, sample_rgb
from tri_node.triangulation import fundamental_from_projections

__all__ = [
    "BASELINE_M",
    "CX0",
    "CY",
    "DOFFS",
    "FOCAL_PX",
    "IMAGE_BAG_DEFAULT",
    "IMAGE_SIZE",
    "LEFT_FRAME",
    "MATCHES_BAG",
    "RIGHT_FRAME",
    "STAMP_NS",
    "StereoPair",
    "depth_from_disparity",
    "ensure_image_bag",
    "ground_truth_points",
    "load_motorcycle",
    "main",
    "projections",
    "write_image_bag",
    "write_matches_bag",
]

#: Focal length of the quarter-size images (pixels).
FOCAL_PX = 994.978
#: Principal point of the left image (pixels).
CX0 = 311.193
CY = 254.877
#: Difference of the principal points' x coordinates, right minus left (pixels).
DOFFS = 31.086
#: Distance between the camera centres (metres).
BASELINE_M = 0.193001
#: Image size (width, height) in pixels.
IMAGE_SIZE = (741, 500)
#: frame_id of the left and right camera: their optical frames (REP 103).
LEFT_FRAME = stereo.LEFT_FRAME
RIGHT_FRAME = stereo.RIGHT_FRAME
#: Stamp of the single frame (2024-01-01T00:00:00Z, nanoseconds), fixed for reproducibility.
STAMP_NS = 1_704_067_200 * 1_000_000_000

#: The committed matches bag, in a source checkout.
MATCHES_BAG = Path(__file__).resolve().parents[2] / "bags" / "middlebury_motorcycle"
#: Where the generated image bag is cached (not committed), relative to the working directory.
IMAGE_BAG_DEFAULT = Path("out") / "bags" / "middlebury_motorcycle_images"

_GT_DTYPE = np.dtype([("x", np.float64), ("y", np.float64), ("z", np.float64), ("id", np.uint32)])


@dataclass(frozen=True, eq=False)
class StereoPair:
    """A rectified stereo pair with ground-truth disparity.

    Attributes
    ----------
    left, right : ndarray of uint8, shape (H, W, 3)
        RGB images.
    disparity : ndarray of float32, shape (H, W)
        Left-image disparity ``u_left - u_right`` (pixels) of the true match; ``inf`` where
        unknown.
    """

    left: NDArray[np.uint8]
    right: NDArray[np.uint8]
    disparity: NDArray[np.float32]


def load_motorcycle() -> StereoPair:
    """Load the Motorcycle pair from scikit-image (offline: the data ship in the wheel).

    Returns
    -------
    StereoPair
        741 x 500 RGB images and their disparity map.

    Raises
    ------
    RuntimeError
        If scikit-image is not installed.
    """
    try:
        from skimage import data
    except ImportError as err:  # pragma: no cover - scikit-image is a pinned requirement
        raise RuntimeError(
            "scikit-image is needed for the Middlebury data; install .ci/requirements.txt"
        ) from err
    left, right, disparity = data.stereo_motorcycle()
    return StereoPair(
        left=np.asarray(left, dtype=np.uint8),
        right=np.asarray(right, dtype=np.uint8),
        disparity=np.asarray(disparity, dtype=np.float32),
    )


def projections() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Camera matrices of the rectified quarter-size pair (metres to pixels).

    Returns
    -------
    P0, P1 : ndarray, shape (3, 4)
        ``P0 = K0 (I | 0)``, ``P1 = K1 (I | (-B, 0, 0))`` with the right principal point
        shifted by ``DOFFS``, as a ROS stereo camera_info writes them (``P1[0, 3] = -f B``).
    """
    f = FOCAL_PX
    P0 = np.array([[f, 0.0, CX0, 0.0], [0.0, f, CY, 0.0], [0.0, 0.0, 1.0, 0.0]])
    P1 = np.array([[f, 0.0, CX0 + DOFFS, -f * BASELINE_M], [0.0, f, CY, 0.0], [0.0, 0.0, 1.0, 0.0]])
    return P0, P1


def depth_from_disparity(disparity: NDArray[np.floating]) -> NDArray[np.float64]:
    """Depth of left pixels from their disparity: ``Z = f * B / (d + doffs)``.

    Parameters
    ----------
    disparity : ndarray, any shape
        Disparity (pixels); ``inf`` or NaN where unknown.

    Returns
    -------
    ndarray, same shape
        Depth along the left optical axis (metres); NaN where unknown.
    """
    d = np.asarray(disparity, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = FOCAL_PX * BASELINE_M / (d + DOFFS)
    return np.where(np.isfinite(d) & (d + DOFFS > 0), z, np.nan)


def ground_truth_points(
    x0: NDArray[np.floating], disparity: NDArray[np.floating]
) -> NDArray[np.float64]:
    """Ground-truth 3D points of left pixels from a disparity map.

    The disparity is read at the pixel nearest to ``x0``; the point is on the left pixel's ray
    at the depth of that disparity.

    Parameters
    ----------
    x0 : ndarray, shape (N, 2)
        Pixels in the left image.
    disparity : ndarray, shape (H, W)
        Left-image disparity map (pixels), ``inf``/NaN where unknown.

    Returns
    -------
    ndarray, shape (N, 3)
        Points in the left camera's optical frame (metres); NaN rows where there is no ground
        truth or the pixel is outside the image.
    """
    x = np.asarray(x0, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"x0 must have shape (N, 2), got {x.shape}")
    d_map = np.asarray(disparity)
    height, width = d_map.shape
    out = np.full((x.shape[0], 3), np.nan)
    finite = np.isfinite(x).all(axis=1)
    col = np.full(x.shape[0], -1)
    row = np.full(x.shape[0], -1)
    col[finite] = np.rint(x[finite, 0]).astype(int)
    row[finite] = np.rint(x[finite, 1]).astype(int)
    inside = finite & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    z = np.full(x.shape[0], np.nan)
    z[inside] = depth_from_disparity(d_map[row[inside], col[inside]])
    ok = np.isfinite(z)
    out[ok, 0] = (x[ok, 0] - CX0) * z[ok] / FOCAL_PX
    out[ok, 1] = (x[ok, 1] - CY) * z[ok] / FOCAL_PX
    out[ok, 2] = z[ok]
    return out


def _camera_infos(stamp: int) -> tuple[Any, Any]:
    P0, P1 = projections()
    width, height = IMAGE_SIZE
    left = messages.camera_info(P0, stamp=stamp, frame_id=LEFT_FRAME, width=width, height=height)
    right = messages.camera_info(P1, stamp=stamp, frame_id=RIGHT_FRAME, width=width, height=height)
    return left, right


def _versions() -> dict[str, str]:
    from importlib.metadata import version

    import cv2

    return {"tri_node.scikit_image": version("scikit-image"), "tri_node.opencv": cv2.__version__}


def write_image_bag(out: str | Path, *, force: bool = False) -> Path:
    """Write the image bag: both images, both camera_infos and the ground-truth disparity.

    Topics (one message each, stamped :data:`STAMP_NS`, all offered reliable, depth 10):
    ``/left/camera_info``, ``/right/camera_info``, ``/left/image_rect``, ``/right/image_rect``
    (``rgb8``) and ``/ground_truth/disparity`` (``32FC1``, pixels, ``inf`` where unknown).

    Parameters
    ----------
    out : str or Path
        Bag directory to create.
    force : bool, optional
        Replace an existing bag.

    Returns
    -------
    Path
        ``out``.
    """
    out = Path(out)
    pair = load_motorcycle()
    t = STAMP_NS
    left_info, right_info = _camera_infos(t)
    custom = {
        "tri_node.source": "skimage.data.stereo_motorcycle(): Middlebury 2014 Motorcycle, 1/4",
        "tri_node.command": f"python -m tri_node.data.middlebury --images {out.name}",
        "tri_node.world_units": "m",
        **_versions(),
    }
    with BagWriter(out, force=force, custom_data=custom) as bag:
        # Reliable, as camera drivers publish images and camera_info by default: a single
        # 1.1 MB image must not be lost.
        bag.add_topic("/left/camera_info", CAMERA_INFO, qos=[RELIABLE_QOS])
        bag.add_topic("/right/camera_info", CAMERA_INFO, qos=[RELIABLE_QOS])
        bag.add_topic("/left/image_rect", IMAGE, qos=[RELIABLE_QOS])
        bag.add_topic("/right/image_rect", IMAGE, qos=[RELIABLE_QOS])
        bag.add_topic("/ground_truth/disparity", IMAGE, qos=[RELIABLE_QOS])
        bag.write("/left/camera_info", t + 1_000_000, left_info)
        bag.write("/right/camera_info", t + 2_000_000, right_info)
        bag.write(
            "/left/image_rect",
            t + 10_000_000,
            messages.image(pair.left, stamp=t, frame_id=LEFT_FRAME, encoding="rgb8"),
        )
        bag.write(
            "/right/image_rect",
            t + 11_000_000,
            messages.image(pair.right, stamp=t, frame_id=RIGHT_FRAME, encoding="rgb8"),
        )
        bag.write(
            "/ground_truth/disparity",
            t + 12_000_000,
            messages.image(pair.disparity, stamp=t, frame_id=LEFT_FRAME, encoding="32FC1"),
        )
    return out


def ensure_image_bag(path: str | Path = IMAGE_BAG_DEFAULT) -> Path:
    """Return the image bag at ``path``, generating it first if it is not there.

    Parameters
    ----------
    path : str or Path, optional
        Where the image bag lives; default ``out/bags/middlebury_motorcycle_images``.

    Returns
    -------
    Path
        ``path``, holding a complete bag.
    """
    path = Path(path)
    if not (path / "metadata.yaml").is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        write_image_bag(path, force=path.exists())
    return path


def write_matches_bag(
    out: str | Path, *, force: bool = False, config: MatcherConfig | None = None
) -> int:
    """Match the pair and write the matches bag (camera_infos, matches, ground truth).

    Parameters
    ----------
    out : str or Path
        Bag directory to create.
    force : bool, optional
        Replace an existing bag.
    config : MatcherConfig, optional
        Matcher options; default those of the matcher node (SIFT, ratio 0.75, gate 2 px).

    Returns
    -------
    int
        Number of matches written.
    """
    out = Path(out)
    cfg = MatcherConfig() if config is None else config
    pair = load_motorcycle()
    P0, P1 = projections()
    result = match_stereo(pair.left, pair.right, config=cfg, F=fundamental_from_projections(P0, P1))
    # The colour of each match, sampled from the left image as the matcher node does.
    extra = match_extra(result, rgb=sample_rgb(pair.left, result.x0))
    truth_xyz = ground_truth_points(result.x0, pair.disparity)
    known = np.isfinite(truth_xyz).all(axis=1)
    truth = np.zeros(int(known.sum()), dtype=_GT_DTYPE)
    truth["x"], truth["y"], truth["z"] = truth_xyz[known].T
    truth["id"] = extra["id"][known]
    t = STAMP_NS
    left_info, right_info = _camera_infos(t)
    custom = {
        "tri_node.source": "skimage.data.stereo_motorcycle(): Middlebury 2014 Motorcycle, 1/4",
        "tri_node.matching.matcher": (
            f"{cfg.detector}, ratio {cfg.ratio:g}, epipolar gate {cfg.epipolar_threshold:g} px, "
            f"max_features {cfg.max_features}"
        ),
        "tri_node.command": f"python -m tri_node.data.middlebury --matches {out.name}",
        "tri_node.world_units": "m",
        **_versions(),
    }
    with BagWriter(out, force=force, custom_data=custom) as bag:
        bag.add_topic("/left/camera_info", CAMERA_INFO, qos=[SENSOR_DATA_QOS])
        bag.add_topic("/right/camera_info", CAMERA_INFO, qos=[SENSOR_DATA_QOS])
        bag.add_topic("/matches", POINT_CLOUD2, qos=[RELIABLE_QOS])
        bag.add_topic("/ground_truth/points", POINT_CLOUD2, qos=[RELIABLE_QOS])
        bag.write("/left/camera_info", t + 1_000_000, left_info)
        bag.write("/right/camera_info", t + 2_000_000, right_info)
        bag.write(
            "/matches",
            t + 300_000_000,
            messages.matches(t, LEFT_FRAME, result.x0, result.x1, extra),
        )
        bag.write("/ground_truth/points", t + 301_000_000, messages.cloud(t, LEFT_FRAME, truth))
    return len(result)


def main(argv: Sequence[str] | None = None) -> int:
    """Build the Middlebury bags (``python -m tri_node.data.middlebury --help``).

    Parameters
    ----------
    argv : sequence of str, optional
        Command-line arguments; ``sys.argv[1:]`` when omitted.

    Returns
    -------
    int
        0 on success, 1 if a bag cannot be written, 2 for bad arguments.
    """
    parser = argparse.ArgumentParser(
        prog="python -m tri_node.data.middlebury",
        description="Write the Middlebury Motorcycle bags from scikit-image's bundled data.",
    )
    parser.add_argument("--images", metavar="DIR", help="write the image bag to DIR")
    parser.add_argument("--matches", metavar="DIR", help="write the matches bag to DIR")
    parser.add_argument("--force", action="store_true", help="replace existing bags")
    try:
        args = parser.parse_args(sys.argv[1:] if argv is None else list(argv))
        if args.images is None and args.matches is None:
            parser.error("give --images DIR and/or --matches DIR")
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2
    try:
        if args.images is not None:
            write_image_bag(args.images, force=args.force)
            print(f"wrote {args.images}")
        if args.matches is not None:
            n = write_matches_bag(args.matches, force=args.force)
            print(f"wrote {args.matches}: {n} matches")
    except BagError as err:
        print(f"tri_node.data.middlebury: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
