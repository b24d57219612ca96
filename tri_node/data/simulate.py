"""``tri_node simulate``: write a synthetic stereo bag with known ground truth.

The scenes are those of Hartley & Sturm's section 6 (:mod:`tri_node.data.scenes`): configuration 1
(forward motion, points around the baseline) with near (0.15) or far (0.55) points,
configuration 2 (nearly parallel aerial cameras), and configuration 1 with both cameras moved
into a random projective frame. Each bag holds, per frame, ``/left/camera_info`` and
``/right/camera_info`` (the camera matrices in ``p``), ``/matches`` (fields ``u0, v0, u1, v1``
and ``id``) and ``/ground_truth/points`` (the true points, fields ``x, y, z`` FLOAT64 and the
same ``id``, in the frame the cameras' ``p`` take their points in). Frames cycle through several
noise levels; the level of each frame and everything needed to regenerate the bag are recorded
in the ``custom_data`` of ``metadata.yaml``:

* ``tri_node.scene``, ``tri_node.seed``, ``tri_node.points``, ``tri_node.frames_per_level``;
* ``tri_node.noise_px``: JSON list of the pixel noise (standard deviation per axis) of every
  frame, in stamp order;
* ``tri_node.command``: the command line that writes the same bag again;
* ``tri_node.projective_frame`` (the projective scene only): what its ``p``, ``k`` and ``r`` are.

Frames (REP 103) and CameraInfo: the camera_infos are stamped with the cameras' optical frames,
:data:`~tri_node.data.stereo.LEFT_FRAME` and :data:`~tri_node.data.stereo.RIGHT_FRAME`, the
matches with the left one. The scenes' world frame is the left camera's optical frame (camera 0
is ``K (I | 0)``), so ``p`` of both cameras takes points in the left optical frame and the
ground truth is stamped with it, as the node's output is. ``k`` and ``r`` are the
:func:`~tri_node.bag.messages.decompose_projection` of each camera (``P[:, :3] = s k r^T``; for
these scenes ``k = diag(700, 700, 1)`` up to rounding and ``s`` within a few ulps of 1), ``d``
the zeros of ``plumb_bob``, the image 700 x 700 pixels. Configuration 1's cameras are
``k (I | t)`` with ``r = I`` (the rear camera's ``t = (0, 0, 1)``: a Tz that sensor_msgs'
stereo convention does not foresee); configuration 2's right camera is rotated, so its ``r`` is
not the identity and its ``p`` has a left 3x3 of ``s k r^T``, which is not upper triangular.

In the projective scene, ``p`` is ``P H^-1`` and the truth ``H X``: both are in the projective
frame :data:`PROJECTIVE_FRAME`, which is no Euclidean frame, so no ``k``, ``r`` can make such a
``p`` a camera in an optical frame. There ``k`` and ``r`` are those of the Euclidean camera
before the change of frame (the true calibration of the images: ``diag(700, 700, 1)`` and the
identity) and do not describe ``p``; only ``p`` is meant to be used (tri_node reads nothing
else). The ground truth is stamped :data:`PROJECTIVE_FRAME`; the node's output keeps the left
camera_info's frame unless its ``frame_id`` parameter is set (``--frame-id projective_world``).

More than two cameras (``--cameras N``, the ``arc`` scene, :func:`scenes.arc_rig`): cameras
``cam0`` ... ``cam{N-1}`` on a circular arc 20 degrees apart (more than ten share the half circle
evenly: :func:`arc_spacing_deg`), looking at its centre 4 units in front of ``cam0``, above a box
of points wider than one view; ``K`` and the image as above. The
bag holds ``/cam{i}/camera_info`` (frame ``cam{i}_optical_frame``), ``/matches`` with fields
``u0, v0, ..., u{N-1}, v{N-1}`` (FLOAT32, NaN where the camera did not observe the point) and
``id``, stamped ``cam0_optical_frame``, and the ground truth in that frame. A camera observes a
point in front of it and inside its image (``|u|, |v| <= 350`` px), less a fraction
``--missing`` of these observations dropped at random; a point observed by fewer than two
cameras is replaced by another, so every row has two or more. ``custom_data`` also records
``tri_node.cameras`` and ``tri_node.missing``. ``--cameras 2`` (the default) writes the stereo
bags described above.

Everything follows from the seed: stamps start at a fixed epoch and advance by 100 ms, so two
runs write the same messages (the bags in ``bags/`` are checked against a fresh run by the
tests). ``tri_node simulate --bundled bags/`` rewrites all the bundled synthetic bags.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray

from tri_node.bag import (
    CAMERA_INFO,
    POINT_CLOUD2,
    RELIABLE_QOS,
    SENSOR_DATA_QOS,
    BagError,
    BagWriter,
    messages,
)
from tri_node.data import scenes
from tri_node.data.stereo import LEFT_FRAME, RIGHT_FRAME

__all__ = [
    "ARC_SPACING_DEG",
    "BUNDLED",
    "BUNDLED_MULTIVIEW",
    "FRAME_PERIOD_NS",
    "MAX_CAMERAS",
    "NOISE_LEVELS",
    "PROJECTIVE_FRAME",
    "SCENES",
    "START_NS",
    "SceneName",
    "SimulatedFrame",
    "Simulation",
    "TexturedPair",
    "arc_spacing_deg",
    "camera_names",
    "main",
    "simulate_frames",
    "textured_stereo_pair",
    "write_bag",
]

SceneName = Literal["config1_near", "config1_far", "config2", "config1_near_projective", "arc"]
#: The scenes ``--scene`` accepts.
SCENES: tuple[str, ...] = get_args(SceneName)

#: Most cameras ``--cameras`` accepts: beyond ten the arc's spacing narrows to fit them in a half
#: circle (:func:`arc_spacing_deg`).
MAX_CAMERAS = 255
#: Angle between neighbouring cameras of the arc; ten of them fill a half circle.
ARC_SPACING_DEG = 20.0
#: Noise levels of the bundled bags: pixel standard deviation per axis.
NOISE_LEVELS: tuple[float, ...] = (0.5, 1.0, 2.0, 5.0)
#: Stamp of the first frame: 2024-01-01T00:00:00Z in nanoseconds (fixed, for reproducibility).
START_NS = 1_704_067_200 * 1_000_000_000
#: Time between frames (nanoseconds): 10 Hz.
FRAME_PERIOD_NS = 100_000_000
#: Delay from a frame's stamp to its log time, per topic (nanoseconds), as a recorder sees it.
LOG_DELAY_NS = {
    "/left/camera_info": 1_000_000,
    "/right/camera_info": 2_000_000,
    "/matches": 20_000_000,
    "/ground_truth/points": 21_000_000,
}
#: Nominal image size of the paper's cameras (principal point at the image centre, (0, 0)).
PAPER_IMAGE_SIZE = (700, 700)
#: frame_id of the ground truth of the projective scene: points in a projective frame.
PROJECTIVE_FRAME = "projective_world"
#: What the projective scene's camera_infos hold (its bags' ``tri_node.projective_frame``).
_PROJECTIVE_NOTE = (
    "p of both camera_infos and /ground_truth/points are in a projective frame (cameras P H^-1, "
    "points H X); k and r are the cameras' calibration before that change and do not describe p"
)

_GT_DTYPE = np.dtype([("x", np.float64), ("y", np.float64), ("z", np.float64), ("id", np.uint32)])


@dataclass(frozen=True)
class Simulation:
    """Everything that determines a simulated bag.

    Attributes
    ----------
    scene : str
        One of :data:`SCENES`.
    seed : int
        Seed of ``numpy.random.default_rng``.
    points : int
        Matches per frame (the paper uses 50).
    noise_levels : tuple of float
        Pixel noise levels (standard deviation per axis, pixels), cycled through in order.
    frames_per_level : int
        Frames drawn at each level.
    cameras : int
        Number of cameras, 2 to :data:`MAX_CAMERAS`; more than 2 only for the ``arc`` scene.
    missing : float
        Fraction of the visible observations dropped at random, in [0, 1); needs 3 or more
        cameras (every point stays observed by two or more).
    """

    scene: str
    seed: int
    points: int = 50
    noise_levels: tuple[float, ...] = NOISE_LEVELS
    frames_per_level: int = 2
    cameras: int = 2
    missing: float = 0.0

    def __post_init__(self) -> None:
        """Check the options; raise ValueError naming the expected and the actual value."""
        if self.scene not in SCENES:
            raise ValueError(f"scene must be one of {', '.join(SCENES)}, got {self.scene!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if isinstance(self.points, bool) or not isinstance(self.points, int) or self.points < 1:
            raise ValueError(f"points must be a positive integer, got {self.points!r}")
        if not self.noise_levels or not all(np.isfinite(s) and s >= 0 for s in self.noise_levels):
            raise ValueError(
                f"noise_levels must be a non-empty list of finite values >= 0 px, got "
                f"{list(self.noise_levels)}"
            )
        if self.frames_per_level < 1:
            raise ValueError(f"frames_per_level must be >= 1, got {self.frames_per_level!r}")
        cameras = self.cameras
        if isinstance(cameras, bool) or not isinstance(cameras, int):
            raise ValueError(f"cameras must be an integer, got {cameras!r}")
        if not 2 <= cameras <= MAX_CAMERAS:
            raise ValueError(f"cameras must be in [2, {MAX_CAMERAS}], got {cameras}")
        if cameras > 2 and self.scene != "arc":
            raise ValueError(f"scene {self.scene} has two cameras; use scene arc for {cameras}")
        if not (np.isfinite(self.missing) and 0.0 <= self.missing < 1.0):
            raise ValueError(f"missing must be a fraction in [0, 1), got {self.missing!r}")
        if self.missing > 0.0 and cameras < 3:
            raise ValueError("missing needs 3 or more cameras: each point is seen by two or more")

    @property
    def frame_noise(self) -> list[float]:
        """Pixel noise of every frame, in stamp order."""
        return [float(s) for s in self.noise_levels for _ in range(self.frames_per_level)]

    def command(self, out: str) -> str:
        """Return the ``tri_node simulate`` command line that writes this bag to ``out``."""
        noise = ",".join(f"{s:g}" for s in self.noise_levels)
        return (
            f"tri_node simulate {out} --scene {self.scene} --seed {self.seed} "
            f"--points {self.points} --noise {noise} --frames-per-level {self.frames_per_level}"
            + (f" --cameras {self.cameras}" if self.cameras != 2 else "")
            + (f" --missing {self.missing:g}" if self.missing else "")
        )


#: The synthetic bags in ``bags/``: directory name -> parameters.
BUNDLED: dict[str, Simulation] = {
    "sim_config1_near": Simulation("config1_near", seed=1),
    "sim_config1_far": Simulation("config1_far", seed=2),
    "sim_config2": Simulation("config2", seed=3),
    "sim_config1_near_projective": Simulation("config1_near_projective", seed=4),
}
#: The bundled bags of more than two cameras: directory name -> parameters.
BUNDLED_MULTIVIEW: dict[str, Simulation] = {
    "sim_arc3": Simulation("arc", seed=5, points=200, frames_per_level=1, cameras=3, missing=0.2),
}


def arc_spacing_deg(cameras: int) -> float:
    """Return the angle between neighbouring cameras of an arc of ``cameras``.

    :data:`ARC_SPACING_DEG` up to ten cameras; more share the half circle evenly.
    """
    return min(ARC_SPACING_DEG, 180.0 / (cameras - 1))


def camera_names(cameras: int) -> tuple[str, ...]:
    """Return the cameras' names, their topics' namespaces: left, right or cam0, cam1, ...

    Parameters
    ----------
    cameras : int
        Number of cameras (2 or more).

    Returns
    -------
    tuple of str
        ``("left", "right")`` for two cameras, else ``("cam0", ..., "cam{N-1}")``.
    """
    return ("left", "right") if cameras == 2 else tuple(f"cam{i}" for i in range(cameras))


def _optical_frame(name: str) -> str:
    return {"left": LEFT_FRAME, "right": RIGHT_FRAME}.get(name, f"{name}_optical_frame")


@dataclass(frozen=True)
class SimulatedFrame:
    """One frame of a simulation.

    Attributes
    ----------
    stamp : int
        Stamp of every message of the frame (nanoseconds).
    Ps : tuple of ndarray, shape (3, 4)
        The camera matrices (world units to pixels), as the camera_infos' ``p``, camera 0 first.
    X : ndarray, shape (N, 3)
        True points in the world frame of the cameras (world units).
    xs : tuple of ndarray, shape (N, 2)
        Noisy pixels in each image; NaN where the camera did not observe the point.
    ids : ndarray of uint32, shape (N,)
        Match ids, unique within the bag; ``/matches`` and ``/ground_truth/points`` share them.
    sigma : float
        Pixel noise standard deviation per axis (pixels).
    names : tuple of str
        The cameras' names (:func:`camera_names`): their topics are ``/<name>/camera_info``.
    frames : tuple of str
        ``frame_id`` of each camera_info: the cameras' optical frames.
    points_frame : str
        ``frame_id`` of ``X`` (the ground truth): camera 0's optical frame, or
        :data:`PROJECTIVE_FRAME`.
    Ps_metric : tuple of ndarray, shape (3, 4)
        The cameras in camera 0's optical frame (before the projective change of frame; the
        arrays of ``Ps`` themselves in a Euclidean scene): the camera_infos' ``k`` and ``r``
        are their :func:`~tri_node.bag.messages.decompose_projection`.

    ``P0``, ``P1``, ``x0``, ``x1``, ``P0_metric``, ``P1_metric``, ``left_frame`` and
    ``right_frame`` are those of cameras 0 and 1.
    """

    stamp: int
    Ps: tuple[NDArray[np.float64], ...]
    X: NDArray[np.float64]
    xs: tuple[NDArray[np.float64], ...]
    ids: NDArray[np.uint32]
    sigma: float
    names: tuple[str, ...]
    frames: tuple[str, ...]
    points_frame: str
    Ps_metric: tuple[NDArray[np.float64], ...]

    P0 = property(lambda self: self.Ps[0], doc="Camera 0.")
    P1 = property(lambda self: self.Ps[1], doc="Camera 1.")
    x0 = property(lambda self: self.xs[0], doc="Pixels in image 0.")
    x1 = property(lambda self: self.xs[1], doc="Pixels in image 1.")
    P0_metric = property(lambda self: self.Ps_metric[0], doc="Camera 0 in its optical frame.")
    P1_metric = property(lambda self: self.Ps_metric[1], doc="Camera 1 in camera 0's frame.")
    left_frame = property(lambda self: self.frames[0], doc="Camera 0's optical frame.")
    right_frame = property(lambda self: self.frames[1], doc="Camera 1's optical frame.")


def _draw(rng: np.random.Generator, scene: str, n: int, sigma: float) -> scenes.Scene:
    if scene == "config1_far":
        return scenes.configuration_1(rng, n=n, distance=0.55, sigma=sigma)
    if scene == "config2":
        return scenes.configuration_2(rng, n=n, sigma=sigma)
    return scenes.configuration_1(rng, n=n, distance=0.15, sigma=sigma)


def simulate_frames(sim: Simulation) -> list[SimulatedFrame]:
    """Draw every frame of a simulation (deterministic in ``sim``).

    For the projective scene one transformation ``H`` (:func:`scenes.random_projective_frame`)
    is drawn first and applied to every frame: cameras ``P H^-1``, points ``H X`` (in
    :data:`PROJECTIVE_FRAME`).

    Parameters
    ----------
    sim : Simulation
        Scene, seed, points and noise levels.

    Returns
    -------
    list of SimulatedFrame
        ``len(sim.frame_noise)`` frames, stamps ``START_NS + k * FRAME_PERIOD_NS``.
    """
    rng = np.random.default_rng(sim.seed)
    projective = sim.scene.endswith("_projective")
    H = scenes.random_projective_frame(rng) if projective else None
    names = camera_names(sim.cameras)
    optical = tuple(_optical_frame(name) for name in names)
    frames = []
    for k, sigma in enumerate(sim.frame_noise):
        Ps: tuple[NDArray[np.float64], ...]
        if sim.scene == "arc":
            rig = scenes.arc_rig(
                rng,
                cameras=sim.cameras,
                n=sim.points,
                sigma=sigma,
                missing=sim.missing,
                spacing_deg=arc_spacing_deg(sim.cameras),
            )
            Ps, X = tuple(np.array(P) for P in rig.Ps), np.array(rig.X)
            xs = tuple(np.array(x) for x in rig.x)
        else:
            scene = _draw(rng, sim.scene, sim.points, sigma)
            Ps, X = (np.array(scene.P0), np.array(scene.P1)), np.array(scene.X)
            xs = (np.array(scene.x0), np.array(scene.x1))
        Ps_metric = Ps
        if H is not None:
            Ps = scenes.transform_cameras(Ps[0], Ps[1], H)
            X = scenes.transform_points(H, X)
        frames.append(
            SimulatedFrame(
                stamp=START_NS + k * FRAME_PERIOD_NS,
                Ps=Ps,
                X=X,
                xs=xs,
                ids=(np.arange(sim.points) + k * sim.points).astype(np.uint32),
                sigma=float(sigma),
                names=names,
                frames=optical,
                points_frame=PROJECTIVE_FRAME if projective else optical[0],
                Ps_metric=Ps_metric,
            )
        )
    return frames


def write_bag(sim: Simulation, out: str | Path, *, force: bool = False) -> int:
    """Write the bag of a simulation.

    Parameters
    ----------
    sim : Simulation
        What to simulate.
    out : str or Path
        Bag directory to create.
    force : bool, optional
        Replace an existing bag.

    Returns
    -------
    int
        Number of frames written.

    Raises
    ------
    tri_node.bag.BagError
        If ``out`` exists (and not ``force``) or cannot be written.
    """
    out = Path(out)
    frames = simulate_frames(sim)
    custom = {
        "tri_node.scene": sim.scene,
        "tri_node.seed": str(sim.seed),
        "tri_node.points": str(sim.points),
        "tri_node.frames_per_level": str(sim.frames_per_level),
        "tri_node.noise_px": json.dumps(sim.frame_noise),
        "tri_node.command": sim.command(out.name),
    }
    if sim.scene.endswith("_projective"):
        custom["tri_node.projective_frame"] = _PROJECTIVE_NOTE
    if sim.scene == "arc":
        custom["tri_node.cameras"] = str(sim.cameras)
        custom["tri_node.missing"] = f"{sim.missing:g}"
    width, height = PAPER_IMAGE_SIZE
    info_topics = [f"/{name}/camera_info" for name in camera_names(sim.cameras)]
    # Camera i's camera_info logged (i + 1) ms after the stamp, before the matches (20 ms).
    delay = {topic: (i + 1) * 1_000_000 for i, topic in enumerate(info_topics)} | LOG_DELAY_NS
    # Coordinates of cameras 2, 3, ... ride after u1, v1 as further FLOAT32 fields, then id.
    extra_dtype = [(f"{c}{i}", np.float32) for i in range(2, sim.cameras) for c in "uv"]
    with BagWriter(out, force=force, custom_data=custom) as bag:
        for topic in info_topics:
            bag.add_topic(topic, CAMERA_INFO, qos=[SENSOR_DATA_QOS])
        bag.add_topic("/matches", POINT_CLOUD2, qos=[RELIABLE_QOS])
        bag.add_topic("/ground_truth/points", POINT_CLOUD2, qos=[RELIABLE_QOS])
        for frame in frames:
            t = frame.stamp
            for topic, P, metric, frame_id in zip(
                info_topics, frame.Ps, frame.Ps_metric, frame.frames, strict=True
            ):
                cal = messages.decompose_projection(metric)
                info = messages.camera_info(
                    P, stamp=t, frame_id=frame_id, width=width, height=height, K=cal.k, R=cal.r
                )
                bag.write(topic, t + delay[topic], info)
            extra = np.zeros(frame.ids.shape[0], dtype=[*extra_dtype, ("id", np.uint32)])
            for i in range(2, sim.cameras):
                extra[f"u{i}"], extra[f"v{i}"] = frame.xs[i].T
            extra["id"] = frame.ids
            bag.write(
                "/matches",
                t + delay["/matches"],
                messages.matches(t, frame.frames[0], frame.x0, frame.x1, extra),
            )
            truth = np.zeros(frame.ids.shape[0], dtype=_GT_DTYPE)
            truth["x"], truth["y"], truth["z"] = frame.X.T
            truth["id"] = frame.ids
            bag.write(
                "/ground_truth/points",
                t + delay["/ground_truth/points"],
                messages.cloud(t, frame.points_frame, truth),
            )
    return len(frames)


@dataclass(frozen=True, eq=False)
class TexturedPair:
    """A rendered rectified stereo pair of a textured synthetic scene.

    Attributes
    ----------
    left, right : ndarray of uint8, shape (H, W)
        Grayscale images.
    disparity : ndarray, shape (H, W)
        True disparity ``u_left - u_right`` of every left pixel (pixels).
    P0, P1 : ndarray, shape (3, 4)
        Left and right camera matrices (metres to pixels); ``P1[0, 3] = -f * baseline``.
    """

    left: NDArray[np.uint8]
    right: NDArray[np.uint8]
    disparity: NDArray[np.float64]
    P0: NDArray[np.float64]
    P1: NDArray[np.float64]


def _texture(rng: np.random.Generator, shape: tuple[int, int]) -> NDArray[np.float32]:
    """Smooth random texture in [0, 1]: octaves of upsampled noise (blobs at many scales)."""
    import cv2

    height, width = shape
    out = np.zeros(shape, dtype=np.float32)
    for octave, weight in ((8, 1.0), (24, 0.6), (72, 0.35), (216, 0.2)):
        coarse = rng.random((max(octave * height // width, 2), octave)).astype(np.float32)
        out += weight * cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    out -= out.min()
    return out / max(float(out.max()), 1e-6)


def textured_stereo_pair(
    rng: np.random.Generator,
    *,
    size: tuple[int, int] = (640, 480),
    focal_px: float = 500.0,
    baseline: float = 0.12,
    background_depth: float = 4.0,
    foreground_depth: float = 2.0,
) -> TexturedPair:
    """Render a rectified pair of a textured wall with a textured board in front of it.

    The wall is the plane ``Z = background_depth``; the board is a rectangle at
    ``Z = foreground_depth`` covering the middle third of the left image. Both carry their own
    random texture, fixed to the surface, so the two views show the same surface points (no
    lighting effects, exact occlusion). Cameras: ``P0 = K (I | 0)``, ``P1 = K (I | (-B, 0, 0))``
    with the principal point at the image centre.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of the textures.
    size : tuple of int, optional
        Image (width, height) in pixels.
    focal_px : float, optional
        Focal length (pixels).
    baseline : float, optional
        Distance between the camera centres along +X (metres).
    background_depth, foreground_depth : float, optional
        Depth of the wall and of the board (metres), ``0 < foreground < background``.

    Returns
    -------
    TexturedPair
        Images, true left disparity and cameras.
    """
    import cv2

    width, height = size
    if not 0 < foreground_depth < background_depth:
        raise ValueError(
            "need 0 < foreground_depth < background_depth, got "
            f"{foreground_depth!r} and {background_depth!r}"
        )
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    K = np.array([[focal_px, 0.0, cx], [0.0, focal_px, cy], [0.0, 0.0, 1.0]])
    P0 = scenes.camera_matrix(K, np.eye(3), np.zeros(3))
    P1 = scenes.camera_matrix(K, np.eye(3), np.array([baseline, 0.0, 0.0]))
    # The board: the world rectangle seen in the middle third of the left image.
    half_w = (width / 6.0) * foreground_depth / focal_px
    half_h = (height / 6.0) * foreground_depth / focal_px
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    textures = []
    for depth in (background_depth, foreground_depth):
        # Texture grid: finer than a pixel at this depth, covering both views with margin.
        step = depth / focal_px / 1.5
        x_lo = -cx * depth / focal_px - 0.1
        x_hi = (width - cx) * depth / focal_px + baseline + 0.1
        y_lo = -cy * depth / focal_px - 0.1
        y_hi = (height - cy) * depth / focal_px + 0.1
        shape = (int((y_hi - y_lo) / step) + 2, int((x_hi - x_lo) / step) + 2)
        textures.append((depth, step, x_lo, y_lo, _texture(rng, shape)))

    def render(centre_x: float) -> tuple[NDArray[np.uint8], NDArray[np.float64]]:
        image = np.zeros((height, width), dtype=np.float32)
        depth_map = np.zeros((height, width))
        for index, (depth, step, x_lo, y_lo, tex) in enumerate(textures):
            X = centre_x + (u - cx) * depth / focal_px
            Y = (v - cy) * depth / focal_px
            sample = cv2.remap(
                tex,
                ((X - x_lo) / step).astype(np.float32),
                ((Y - y_lo) / step).astype(np.float32),
                interpolation=cv2.INTER_LINEAR,
            )
            mask = np.ones((height, width), dtype=bool)
            if index == 1:
                mask = (np.abs(X) <= half_w) & (np.abs(Y) <= half_h)
            image[mask] = sample[mask]
            depth_map[mask] = depth
        return np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8), depth_map

    left, depth_left = render(0.0)
    right, _ = render(baseline)
    return TexturedPair(
        left=left,
        right=right,
        disparity=focal_px * baseline / depth_left,
        P0=P0,
        P1=P1,
    )


def _noise_list(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated pixel noise levels like 0.5,1,2, got {text!r}"
        ) from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one noise level")
    return values


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tri_node simulate",
        description=(
            "Write a synthetic stereo bag (rosbag2, MCAP) from one of Hartley & Sturm's "
            f"section 6 configurations, or a bag of 3 to {MAX_CAMERAS} cameras on an arc "
            "(--cameras), with ground truth. Deterministic in --seed."
        ),
    )
    parser.add_argument("out", nargs="?", help="bag directory to create")
    parser.add_argument(
        "--scene",
        choices=SCENES,
        help="the scene (config1_near; arc, the only one with more than two cameras, when "
        "--cameras is more than 2)",
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (0)")
    parser.add_argument("--points", type=int, default=50, help="matches per frame (50)")
    parser.add_argument(
        "--noise",
        type=_noise_list,
        default=NOISE_LEVELS,
        help="comma-separated pixel noise levels, sigma per axis (0.5,1,2,5)",
    )
    parser.add_argument(
        "--frames-per-level", type=int, default=2, help="frames at each noise level (2)"
    )
    parser.add_argument(
        "--cameras",
        type=int,
        default=2,
        metavar="N",
        help=f"number of cameras, 2 to {MAX_CAMERAS} (2: /left and /right; more: /cam0 ... "
        "on an arc, the matches with u0, v0 ... u{N-1}, v{N-1}, NaN where a camera did not "
        "observe the point, every point observed by two or more)",
    )
    parser.add_argument(
        "--missing",
        type=float,
        default=0.0,
        metavar="FRACTION",
        help="with 3 or more cameras, drop this fraction of the visible observations at "
        "random, in [0, 1) (0)",
    )
    parser.add_argument(
        "--bundled",
        metavar="DIR",
        help="write every bundled synthetic bag (as in bags/) into DIR instead",
    )
    parser.add_argument("--force", action="store_true", help="replace existing bags")
    return parser


def main(argv: Sequence[str]) -> int:
    """Run ``tri_node simulate``.

    Parameters
    ----------
    argv : sequence of str
        Arguments after ``simulate`` (see ``tri_node simulate --help``).

    Returns
    -------
    int
        0 on success, 1 if a bag cannot be written, 2 for bad arguments.
    """
    parser = _parser()
    try:
        args = parser.parse_args(list(argv))
        if (args.out is None) == (args.bundled is None):
            parser.error("give either OUT or --bundled DIR")
        jobs: list[tuple[Simulation, Path]]
        if args.bundled is not None:
            bundled = BUNDLED | BUNDLED_MULTIVIEW
            jobs = [(sim, Path(args.bundled) / name) for name, sim in bundled.items()]
        else:
            try:
                default_scene = "config1_near" if args.cameras == 2 else "arc"
                sim = Simulation(
                    args.scene or default_scene,
                    seed=args.seed,
                    points=args.points,
                    noise_levels=args.noise,
                    frames_per_level=args.frames_per_level,
                    cameras=args.cameras,
                    missing=args.missing,
                )
            except ValueError as err:
                parser.error(str(err))
            jobs = [(sim, Path(args.out))]
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2
    for sim, out in jobs:
        try:
            frames = write_bag(sim, out, force=args.force)
        except BagError as err:
            print(f"tri_node simulate: {err}", file=sys.stderr)
            return 1
        views = f", {sim.cameras} cameras" if sim.cameras != 2 else ""
        print(f"wrote {out}: {sim.scene}, {frames} frames x {sim.points} points{views}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
