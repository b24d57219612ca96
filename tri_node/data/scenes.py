"""Seeded synthetic two-view scenes for tests, experiments and bag simulation.

Every generator takes a ``numpy.random.Generator`` and returns a frozen :class:`Scene`: two
finite projective cameras of the form ``P = (M | -M c)`` with ``M = K R`` (``R`` rotates world
into camera coordinates, ``c`` is the camera centre in world coordinates), the true points, their
exact projections and the projections perturbed by isotropic Gaussian pixel noise.

The configurations follow Hartley & Sturm, "Triangulation", CVIU 1997, section 6:

* :func:`configuration_1` -- forward motion down a corridor; both epipoles sit at the principal
  point and the points surround the baseline (the paper's hard case).
* :func:`configuration_2` -- nearly parallel cameras as in aerial imaging (the benign case).

plus :func:`random_pose` (generic relative pose), :func:`rectified` (pure x-translation, epipoles
at infinity) and helpers that move the cameras into another projective or affine frame
(:func:`random_projective_frame`, :func:`normalizing_frame`, :func:`affine_normalizing_frame`,
:func:`transform_cameras`).

Only numpy is used. Every number of a scene comes out the same, bit for bit, on every machine
for a given seed (the bundled bags are regenerated from these scenes and compared byte for byte):
matrix products, norms, cube roots and inverses go through :mod:`tri_node.data.exact` (fixed-order
IEEE-754 operations, not BLAS, LAPACK or SVML), and the few transcendental functions of a scalar
(a rotation's sine and cosine, a log-uniform scale) through Python's ``math`` module.

Pixel coordinates are ``(u, v)`` with the principal point wherever ``K``
puts it (``K = diag(700, 700, 1)``, i.e. the principal point at ``(0, 0)``, unless noted).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tri_node.data import exact

__all__ = [
    "PAPER_K",
    "MultiViewScene",
    "Scene",
    "affine_normalizing_frame",
    "arc_rig",
    "camera_centre",
    "camera_matrix",
    "configuration_1",
    "configuration_2",
    "depths",
    "normalizing_frame",
    "project",
    "random_pose",
    "random_projective_frame",
    "random_rotation",
    "rectified",
    "rotation_about_axis",
    "transform_cameras",
    "transform_points",
]

FloatArray = NDArray[np.float64]

#: The calibration of the paper's section 6: focal length 700 px, principal point at (0, 0).
PAPER_K: FloatArray = np.diag([700.0, 700.0, 1.0])
PAPER_K.setflags(write=False)


@dataclass(frozen=True)
class Scene:
    """A two-view scene with ground truth.

    Attributes
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Camera matrices ``(M | -M c)`` of image 0 and image 1 (world units to pixels).
    X : ndarray, shape (N, 3)
        True points in world coordinates (world units), in front of both cameras.
    x0, x1 : ndarray, shape (N, 2)
        Noisy measurements in image 0 and image 1 (pixels): ``x_true + sigma * N(0, I)``.
    x0_true, x1_true : ndarray, shape (N, 2)
        Exact projections of ``X`` (pixels).
    sigma : float
        Standard deviation of the pixel noise in each image axis (pixels).

    All arrays are float64 and read-only.
    """

    P0: FloatArray
    P1: FloatArray
    X: FloatArray
    x0: FloatArray
    x1: FloatArray
    x0_true: FloatArray
    x1_true: FloatArray
    sigma: float

    @property
    def n(self) -> int:
        """Number of points ``N``."""
        return int(self.X.shape[0])

    @property
    def points_h(self) -> FloatArray:
        """True points as homogeneous 4-vectors ``(X, 1)``, shape (N, 4)."""
        return np.hstack([self.X, np.ones((self.n, 1))])


# --------------------------------------------------------------------------------------------
# Small geometric helpers
# --------------------------------------------------------------------------------------------


def rotation_about_axis(axis: NDArray[np.floating], angle_rad: float) -> FloatArray:
    """Rotation matrix for a rotation by ``angle_rad`` about ``axis`` (Rodrigues' formula).

    Parameters
    ----------
    axis : ndarray, shape (3,)
        Rotation axis (any non-zero length).
    angle_rad : float
        Rotation angle (radians, right-handed about ``axis``).

    Returns
    -------
    R : ndarray, shape (3, 3)
        Orthonormal matrix with determinant +1.
    """
    a = np.asarray(axis, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"axis must have shape (3,), got {a.shape}")
    norm = float(exact.norm(a))
    if not np.isfinite(norm) or norm == 0.0:
        raise ValueError(f"axis must be finite and non-zero, got {a.tolist()}")
    k = a / norm
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    angle = float(angle_rad)
    R = np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * exact.dot(kx, kx)
    return np.asarray(R, dtype=np.float64)


def random_rotation(rng: np.random.Generator) -> FloatArray:
    """Rotation drawn uniformly from SO(3) (normalised Gaussian quaternion).

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness.

    Returns
    -------
    R : ndarray, shape (3, 3)
        Orthonormal matrix with determinant +1.
    """
    q = rng.standard_normal(4)
    w, x, y, z = q / exact.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def camera_matrix(
    K: NDArray[np.floating], R: NDArray[np.floating], centre: NDArray[np.floating]
) -> FloatArray:
    """Finite camera ``P = (M | -M c)`` with ``M = K R``.

    Parameters
    ----------
    K : ndarray, shape (3, 3)
        Calibration (pixels).
    R : ndarray, shape (3, 3)
        Rotation from world to camera coordinates.
    centre : ndarray, shape (3,)
        Camera centre ``c`` in world coordinates (world units).

    Returns
    -------
    P : ndarray, shape (3, 4)
        Camera matrix (world homogeneous coordinates to homogeneous pixels).
    """
    M = exact.dot(K, R)
    c = np.asarray(centre, dtype=np.float64).reshape(3)
    return np.hstack([M, (-exact.dot(M, c))[:, None]])


def camera_centre(P: NDArray[np.floating]) -> FloatArray:
    """Camera centre of a finite camera ``P = (M | p4)``: ``c = -M^-1 p4``.

    Parameters
    ----------
    P : ndarray, shape (3, 4)
        Finite camera matrix (``M`` invertible).

    Returns
    -------
    c : ndarray, shape (3,)
        Centre in world coordinates (world units).
    """
    P = np.asarray(P, dtype=np.float64)
    return np.asarray(-np.linalg.solve(P[:, :3], P[:, 3]), dtype=np.float64)


def project(P: NDArray[np.floating], X: NDArray[np.floating]) -> FloatArray:
    """Project points with a camera.

    Parameters
    ----------
    P : ndarray, shape (3, 4)
        Camera matrix.
    X : ndarray, shape (N, 3) or (N, 4)
        Euclidean points (world units) or homogeneous 4-vectors.

    Returns
    -------
    x : ndarray, shape (N, 2)
        Pixel coordinates (``inf``/``nan`` for points on the camera's principal plane).
    """
    X = np.asarray(X, dtype=np.float64)
    if X.shape[-1] == 3:
        X = np.hstack([X, np.ones((X.shape[0], 1))])
    xh = exact.dot(X, np.asarray(P, dtype=np.float64).T)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(xh[:, :2] / xh[:, 2:3], dtype=np.float64)


def depths(P: NDArray[np.floating], X: NDArray[np.floating]) -> FloatArray:
    """Depth of Euclidean points in front of a finite camera (HZ eq. 6.15).

    Parameters
    ----------
    P : ndarray, shape (3, 4)
        Finite camera matrix ``(M | p4)``.
    X : ndarray, shape (N, 3)
        Points in world coordinates (world units).

    Returns
    -------
    depth : ndarray, shape (N,)
        ``sign(det M) w / ||m3||`` with ``w`` the third homogeneous image coordinate; positive
        for points in front of the camera (world units when ``P`` is metric).
    """
    P = np.asarray(P, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    w = exact.dot(X, P[2, :3]) + P[2, 3]
    M = P[:, :3]
    return np.asarray(np.sign(np.linalg.det(M)) * w / exact.norm(M[2]), dtype=np.float64)


def _uniform_ball(rng: np.random.Generator, n: int, radius: float) -> FloatArray:
    v = rng.standard_normal((n, 3))
    v /= exact.norm(v)[:, None]
    r = radius * exact.cube_root(rng.random(n))
    return np.asarray(v * r[:, None], dtype=np.float64)


def _check_common(n: int, sigma: float) -> None:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    if not np.isfinite(sigma) or sigma < 0:
        raise ValueError(f"sigma must be a finite pixel standard deviation >= 0, got {sigma!r}")


def _positive(name: str, value: float) -> None:
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")


def _make_scene(
    rng: np.random.Generator, P0: FloatArray, P1: FloatArray, X: FloatArray, sigma: float
) -> Scene:
    x0_true = project(P0, X)
    x1_true = project(P1, X)
    n = X.shape[0]
    x0 = x0_true + sigma * rng.standard_normal((n, 2))
    x1 = x1_true + sigma * rng.standard_normal((n, 2))
    return Scene(
        P0=exact.frozen(P0),
        P1=exact.frozen(P1),
        X=exact.frozen(X),
        x0=exact.frozen(x0),
        x1=exact.frozen(x1),
        x0_true=exact.frozen(x0_true),
        x1_true=exact.frozen(x1_true),
        sigma=float(sigma),
    )


# --------------------------------------------------------------------------------------------
# The scenes
# --------------------------------------------------------------------------------------------


def configuration_1(
    rng: np.random.Generator,
    *,
    n: int = 50,
    distance: float = 0.15,
    radius: float = 0.05,
    sigma: float = 1.0,
) -> Scene:
    """Generate the paper's configuration 1 (section 6): a robot moving down a corridor.

    Camera 0 (the front camera) is ``K (I | 0)``: centre at the origin, looking down +Z. Camera 1
    (the rear camera) has the same orientation and centre ``(0, 0, -1)``, i.e. one unit behind
    along the viewing direction, so ``P1 = K (I | (0, 0, 1))``. ``K = diag(700, 700, 1)``. Both
    epipoles are at the principal point ``(0, 0)``. The points are uniform in a ball of radius
    ``radius`` centred on the baseline at ``(0, 0, distance)``.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness (points and noise).
    n : int, optional
        Number of points ``N``.
    distance : float, optional
        Distance from the front camera centre to the centre of the ball (world units); the paper
        uses 0.15 ("near points") and 0.55 ("far points"). Must exceed ``radius``.
    radius : float, optional
        Radius of the ball of points (world units); the paper uses 0.05.
    sigma : float, optional
        Pixel noise standard deviation in each image axis (pixels).

    Returns
    -------
    Scene
        ``P0`` is the front camera, ``P1`` the rear one; ``X`` has shape (N, 3).
    """
    _check_common(n, sigma)
    _positive("radius", radius)
    if not np.isfinite(distance) or distance <= radius:
        raise ValueError(
            f"distance must exceed radius={radius} so the points are in front of camera 0, "
            f"got {distance!r}"
        )
    P0 = camera_matrix(PAPER_K, np.eye(3), np.zeros(3))
    P1 = camera_matrix(PAPER_K, np.eye(3), np.array([0.0, 0.0, -1.0]))
    X = _uniform_ball(rng, n, radius) + np.array([0.0, 0.0, distance])
    return _make_scene(rng, P0, P1, X, sigma)


def configuration_2(
    rng: np.random.Generator,
    *,
    n: int = 50,
    distance: float = 2.0,
    baseline: float = 1.0,
    radius: float = 0.5,
    rotation_deg: float = 3.0,
    sigma: float = 1.0,
) -> Scene:
    """Generate the paper's configuration 2 (section 6): nearly parallel aerial cameras.

    Camera 0 is ``K (I | 0)`` looking down +Z. Camera 1 is translated by ``baseline`` along +X
    (perpendicular to the viewing direction) and rotated by exactly ``rotation_deg`` degrees about
    a random axis (uniform on the sphere), so the relative rotation is small and the epipoles lie
    far outside the images (near the u axis for small rotations). ``K = diag(700, 700, 1)``. The
    points are uniform in a ball of radius ``radius`` centred at ``(baseline / 2, 0, distance)``,
    i.e. on the perpendicular bisector of the baseline, so they are roughly equidistant from both
    cameras. With the defaults the points project within about 400 px of the principal point in
    both images and the rays through the ball centre meet at about 28 degrees.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness (rotation axis, points and noise).
    n : int, optional
        Number of points ``N``.
    distance : float, optional
        Depth of the centre of the ball below camera 0 (world units). Must exceed ``radius``.
    baseline : float, optional
        Distance between the camera centres (world units), > 0.
    radius : float, optional
        Radius of the ball of points (world units), > 0.
    rotation_deg : float, optional
        Relative rotation angle between the cameras (degrees), in [0, 30].
    sigma : float, optional
        Pixel noise standard deviation in each image axis (pixels).

    Returns
    -------
    Scene
        Points in front of both cameras.
    """
    _check_common(n, sigma)
    _positive("radius", radius)
    _positive("baseline", baseline)
    if not np.isfinite(distance) or distance <= 2.0 * radius:
        raise ValueError(f"distance must exceed 2 * radius = {2 * radius}, got {distance!r}")
    if not np.isfinite(rotation_deg) or not 0.0 <= rotation_deg <= 30.0:
        raise ValueError(f"rotation_deg must be in [0, 30] degrees, got {rotation_deg!r}")
    axis = rng.standard_normal(3)
    R1 = rotation_about_axis(axis, np.deg2rad(rotation_deg))
    P0 = camera_matrix(PAPER_K, np.eye(3), np.zeros(3))
    P1 = camera_matrix(PAPER_K, R1, np.array([baseline, 0.0, 0.0]))
    X = _uniform_ball(rng, n, radius) + np.array([baseline / 2.0, 0.0, distance])
    return _make_scene(rng, P0, P1, X, sigma)


def random_pose(
    rng: np.random.Generator,
    *,
    n: int = 50,
    sigma: float = 1.0,
    K: NDArray[np.floating] | None = None,
    radius: float = 1.0,
    distance_range: tuple[float, float] = (3.0, 8.0),
    max_off_axis_deg: float = 10.0,
) -> Scene:
    """Two cameras with a random relative rotation and translation.

    The points are uniform in a ball of radius ``radius`` at the world origin. Each camera centre
    is drawn at a uniformly random direction and a distance uniform in ``distance_range`` from
    the origin; the camera looks at the origin up to an off-axis tilt of at most
    ``max_off_axis_deg`` degrees and has a uniformly random roll. The relative pose is therefore a
    generic rotation and translation (including cameras facing each other, with the epipoles
    inside the images, and small baselines). Every point is in front of both cameras by at least
    ``min(distance_range) - radius`` minus the tilt allowance (checked).

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness.
    n : int, optional
        Number of points ``N``.
    sigma : float, optional
        Pixel noise standard deviation in each image axis (pixels).
    K : ndarray, shape (3, 3), optional
        Calibration shared by both cameras (pixels). Default: focal length 700 px and principal
        point (350, 350), i.e. a 700 x 700 image with the origin at a corner.
    radius : float, optional
        Radius of the ball of points (world units), > 0.
    distance_range : tuple of float, optional
        Range of distances from each camera centre to the origin (world units); the lower bound
        must exceed ``radius / cos(max_off_axis_deg)``.
    max_off_axis_deg : float, optional
        Largest angle between the optical axis and the direction to the origin (degrees).

    Returns
    -------
    Scene
        Points in front of both cameras.
    """
    _check_common(n, sigma)
    _positive("radius", radius)
    lo, hi = (float(v) for v in distance_range)
    if not np.isfinite(max_off_axis_deg) or not 0.0 <= max_off_axis_deg < 60.0:
        raise ValueError(f"max_off_axis_deg must be in [0, 60) degrees, got {max_off_axis_deg!r}")
    tilt = np.deg2rad(max_off_axis_deg)
    if not (np.isfinite(lo) and np.isfinite(hi) and radius < lo * np.cos(tilt) and lo <= hi):
        raise ValueError(
            "distance_range must be finite, ordered and start above radius / cos(tilt) = "
            f"{radius / np.cos(tilt):.6g}, got {distance_range!r}"
        )
    if K is None:
        Kmat = np.array([[700.0, 0.0, 350.0], [0.0, 700.0, 350.0], [0.0, 0.0, 1.0]])
    else:
        Kmat = np.asarray(K, dtype=np.float64)
        if Kmat.shape != (3, 3):
            raise ValueError(f"K must have shape (3, 3), got {Kmat.shape}")
    cams = []
    for _ in range(2):
        d = rng.standard_normal(3)
        d /= exact.norm(d)
        centre = d * rng.uniform(lo, hi)
        # Look-at rotation: third row = optical axis pointing from the centre to the origin.
        z = -d
        helper = np.eye(3)[int(np.argmin(np.abs(z)))]
        x = np.cross(helper, z)
        x /= exact.norm(x)
        y = np.cross(z, x)
        R_look = np.vstack([x, y, z])
        roll = rotation_about_axis(np.array([0.0, 0.0, 1.0]), rng.uniform(-np.pi, np.pi))
        off_axis = rotation_about_axis(
            np.array([*rng.standard_normal(2), 0.0]), tilt * np.sqrt(rng.random())
        )
        cams.append(camera_matrix(Kmat, exact.dot(exact.dot(off_axis, roll), R_look), centre))
    X = _uniform_ball(rng, n, radius)
    for P in cams:
        if n and np.min(depths(P, X)) <= 0:  # pragma: no cover - excluded by the bounds above
            raise RuntimeError("random_pose produced a point behind a camera")
    return _make_scene(rng, cams[0], cams[1], X, sigma)


def rectified(
    rng: np.random.Generator,
    *,
    n: int = 50,
    baseline: float = 0.2,
    distance: float = 3.0,
    radius: float = 1.0,
    sigma: float = 1.0,
    K: NDArray[np.floating] | None = None,
) -> Scene:
    """Generate a rectified pair: same calibration and orientation, pure x-translation.

    Camera 0 is ``K (I | 0)``, camera 1 is ``K (I | (-baseline, 0, 0))`` (centre at
    ``(baseline, 0, 0)``). Both epipoles are the point at infinity ``(1, 0, 0)`` and the
    epipolar lines are the image rows, so ``F`` is proportional to ``[[0, 0, 0], [0, 0, -1],
    [0, 1, 0]]`` in normalised coordinates (the ``f = 0`` case of the paper's eq. 4). The points
    are uniform in a ball of radius ``radius`` centred at ``(baseline / 2, 0, distance)``.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness (points and noise).
    n : int, optional
        Number of points ``N``.
    baseline : float, optional
        Distance between the camera centres along +X (world units), > 0.
    distance : float, optional
        Depth of the centre of the ball (world units); must exceed ``radius``.
    radius : float, optional
        Radius of the ball of points (world units), > 0.
    sigma : float, optional
        Pixel noise standard deviation in each image axis (pixels).
    K : ndarray, shape (3, 3), optional
        Shared calibration; default :data:`PAPER_K`.

    Returns
    -------
    Scene
        Points in front of both cameras.
    """
    _check_common(n, sigma)
    _positive("baseline", baseline)
    _positive("radius", radius)
    if not np.isfinite(distance) or distance <= radius:
        raise ValueError(f"distance must exceed radius={radius}, got {distance!r}")
    Kmat = PAPER_K if K is None else np.asarray(K, dtype=np.float64)
    if Kmat.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {Kmat.shape}")
    P0 = camera_matrix(Kmat, np.eye(3), np.zeros(3))
    P1 = camera_matrix(Kmat, np.eye(3), np.array([baseline, 0.0, 0.0]))
    X = _uniform_ball(rng, n, radius) + np.array([baseline / 2.0, 0.0, distance])
    return _make_scene(rng, P0, P1, X, sigma)


# --------------------------------------------------------------------------------------------
# Changes of the world frame
# --------------------------------------------------------------------------------------------


def random_projective_frame(
    rng: np.random.Generator,
    *,
    scale_range: tuple[float, float] = (0.5, 2.0),
    translation: float = 0.5,
    plane_distance: float = 4.0,
    affine: bool = False,
) -> FloatArray:
    """Draw a random, well-conditioned projective (or affine) transformation of 3-space.

    ``H = T [[A, 0], [v^T, 1]]`` where ``A = U diag(s) V^T`` (``U``, ``V`` uniform rotations,
    each ``s`` log-uniform in ``scale_range``), ``v`` has norm ``1 / plane_distance`` in a
    uniformly random direction and ``T`` translates by ``t``, Gaussian with standard deviation
    ``translation`` per axis. ``H`` sends the plane ``v^T X + 1 = 0`` -- at distance
    ``plane_distance`` from the world origin -- to infinity, so points well within
    ``plane_distance`` of the origin stay finite, and ``det(H) = det(A)``. With the defaults
    ``cond(H)`` is typically about 3 and stays below about 15.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness.
    scale_range : tuple of float, optional
        Range of the singular values of the linear part ``A`` (> 0).
    translation : float, optional
        Standard deviation of each component of ``t`` (world units).
    plane_distance : float, optional
        Distance of the plane sent to infinity from the origin (world units), > 0.
    affine : bool, optional
        If True, ``v = 0`` (last row ``(0, 0, 0, 1)``): an affine transformation.

    Returns
    -------
    H : ndarray, shape (4, 4)
        Invertible transformation acting on homogeneous world points, ``X' = H X``.
    """
    lo, hi = (float(v) for v in scale_range)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
        raise ValueError(f"scale_range must be 0 < lo <= hi, got {scale_range!r}")
    _positive("plane_distance", plane_distance)
    if not np.isfinite(translation) or translation < 0:
        raise ValueError(f"translation must be finite and >= 0, got {translation!r}")
    s = np.array([math.exp(x) for x in rng.uniform(math.log(lo), math.log(hi), 3)])
    A = exact.dot(exact.dot(random_rotation(rng), np.diag(s)), random_rotation(rng))
    t = translation * rng.standard_normal(3)
    perspective = np.eye(4)
    perspective[:3, :3] = A
    if not affine:
        v = rng.standard_normal(3)
        perspective[3, :3] = v / (exact.norm(v) * plane_distance)
    shift = np.eye(4)
    shift[:3, 3] = t
    # Translating after the perspective part keeps det(H) = det(A) away from zero.
    return exact.dot(shift, perspective)


def transform_points(H: NDArray[np.floating], X: NDArray[np.floating]) -> FloatArray:
    """Move Euclidean points into the frame changed by ``H``: ``H X``, dehomogenised.

    Parameters
    ----------
    H : ndarray, shape (4, 4)
        Invertible transformation of homogeneous world points.
    X : ndarray, shape (N, 3)
        Points (world units), none on the plane ``H`` sends to infinity.

    Returns
    -------
    ndarray, shape (N, 3)
        The transformed points, computed as the scenes compute (the same bits on every
        machine).
    """
    H = np.asarray(H, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    if H.shape != (4, 4) or X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"need H (4, 4) and X (N, 3), got {H.shape} and {X.shape}")
    Xh = exact.dot(np.hstack([X, np.ones((X.shape[0], 1))]), H.T)
    return np.asarray(Xh[:, :3] / Xh[:, 3:], dtype=np.float64)


def transform_cameras(
    P0: NDArray[np.floating], P1: NDArray[np.floating], H: NDArray[np.floating]
) -> tuple[FloatArray, FloatArray]:
    """Express two cameras in the world frame changed by ``H`` (paper section 2).

    A point ``X`` becomes ``H X`` and the cameras become ``P H^-1``, so image points are
    unchanged: ``(P H^-1)(H X) = P X``.

    Parameters
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Camera matrices.
    H : ndarray, shape (4, 4)
        Invertible transformation of homogeneous world points.

    Returns
    -------
    P0_new, P1_new : ndarray, shape (3, 4)
        ``P0 @ inv(H)`` and ``P1 @ inv(H)``.
    """
    H = np.asarray(H, dtype=np.float64)
    if H.shape != (4, 4):
        raise ValueError(f"H must have shape (4, 4), got {H.shape}")
    H_inv = exact.inverse(H)
    return exact.dot(P0, H_inv), exact.dot(P1, H_inv)


def normalizing_frame(
    P0: NDArray[np.floating], *, plane: NDArray[np.floating] | None = None
) -> FloatArray:
    """Return ``H`` with ``P0 @ inv(H) = (I | 0)`` (the paper's section 6 choice).

    ``H`` stacks ``P0`` on top of a 4-vector ``pi``: ``H = [[P0], [pi^T]]``. Then
    ``(I | 0) H = P0``. The plane ``pi`` is the one that ``H`` sends to infinity; it must not
    contain the centre ``C`` of ``P0``. The default ``pi = C / ||C||^2`` gives
    ``inv(H) = (P0^+ | C)`` (pseudo-inverse), which works for any rank-3 camera.

    Parameters
    ----------
    P0 : ndarray, shape (3, 4)
        Camera matrix of rank 3.
    plane : ndarray, shape (4,), optional
        The plane ``pi`` sent to infinity (homogeneous plane coordinates).

    Returns
    -------
    H : ndarray, shape (4, 4)
        Invertible transformation of homogeneous world points.
    """
    P = np.asarray(P0, dtype=np.float64)
    if P.shape != (3, 4):
        raise ValueError(f"P0 must have shape (3, 4), got {P.shape}")
    _, sv, vt = np.linalg.svd(P)
    if sv[2] <= 1e-12 * sv[0]:
        raise ValueError(f"P0 must have rank 3, got singular values {sv.tolist()}")
    if plane is None:
        C = vt[3]
        pi = C / float(C @ C)
    else:
        pi = np.asarray(plane, dtype=np.float64)
        if pi.shape != (4,):
            raise ValueError(f"plane must have shape (4,), got {pi.shape}")
    H = np.vstack([P, pi])
    if abs(np.linalg.det(H)) <= 1e-12 * np.prod(np.linalg.norm(H, axis=1)):
        raise ValueError("plane contains the camera centre of P0; H would be singular")
    return H


def affine_normalizing_frame(P0: NDArray[np.floating]) -> FloatArray:
    """Affine ``H`` (last row ``(0, 0, 0, 1)``) with ``P0 @ inv(H) = (I | 0)``.

    ``H = [[P0], [0, 0, 0, 1]]``; it keeps the plane at infinity fixed, so it is affine. Requires
    a finite camera (``P0[:, :3]`` invertible).

    Parameters
    ----------
    P0 : ndarray, shape (3, 4)
        Finite camera matrix.

    Returns
    -------
    H : ndarray, shape (4, 4)
        Invertible affine transformation of homogeneous world points.
    """
    return normalizing_frame(P0, plane=np.array([0.0, 0.0, 0.0, 1.0]))


# --------------------------------------------------------------------------------------------
# More than two views
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MultiViewScene:
    """A scene seen by ``V >= 2`` cameras, each point by at least two of them.

    Attributes
    ----------
    Ps : ndarray, shape (V, 3, 4)
        Camera matrices ``(M | -M c)``; camera 0 is ``K (I | 0)``, the world its optical frame.
    X : ndarray, shape (N, 3)
        True points (world units).
    x, x_true : ndarray, shape (V, N, 2)
        Noisy and exact pixels; ``x`` is NaN where the view did not observe the point.
    sigma : float
        Pixel noise standard deviation per axis (pixels).
    """

    Ps: FloatArray
    X: FloatArray
    x: FloatArray
    x_true: FloatArray
    sigma: float


def arc_rig(
    rng: np.random.Generator,
    *,
    cameras: int = 3,
    n: int = 50,
    sigma: float = 1.0,
    missing: float = 0.0,
    distance: float = 4.0,
    spacing_deg: float = 20.0,
    extent: tuple[float, float, float] = (3.2, 2.0, 1.2),
) -> MultiViewScene:
    """Cameras on a circular arc looking at its centre, and a box of points about the centre.

    Camera ``i`` sits at angle ``i * spacing_deg`` on the circle of radius ``distance`` about
    ``(0, 0, distance)`` in the plane ``y = 0`` (camera 0 at the origin, the others towards
    +x), its optical axis through the centre, its y axis the world's; ``K = diag(700, 700, 1)``
    and the 700 x 700 image spans ``|u|, |v| <= 350`` px. The points are uniform in the box of
    half-sizes ``extent`` about the centre, wider than one view. A view observes a point in
    front of the camera and inside its image, less a fraction ``missing`` of these dropped at
    random; a point observed by fewer than two views is replaced by a new one.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of the points and drops (batch by batch), then of the noise.
    cameras : int, optional
        Number of views ``V >= 2``, with ``(V - 1) * spacing_deg <= 180``.
    n, sigma : int, float, optional
        Number of points and pixel noise standard deviation per axis (pixels).
    missing : float, optional
        Probability in [0, 1) that a visible observation is dropped.
    distance, spacing_deg : float, optional
        Radius of the arc (world units) and angle between neighbouring cameras (degrees).
    extent : tuple of float, optional
        Half-sizes of the box along x, y and z (world units).

    Returns
    -------
    MultiViewScene
        Every point observed by at least two views.
    """
    _check_common(n, sigma)
    for name, value in (("distance", distance), ("spacing_deg", spacing_deg)):
        _positive(name, value)
    for value in extent:
        _positive("extent", value)
    if isinstance(cameras, bool) or not isinstance(cameras, int) or cameras < 2:
        raise ValueError(f"cameras must be an integer >= 2, got {cameras!r}")
    if (cameras - 1) * spacing_deg > 180.0:
        raise ValueError(f"the arc spans over 180 degrees: {(cameras - 1) * spacing_deg}")
    if not (np.isfinite(missing) and 0.0 <= missing < 1.0):
        raise ValueError(f"missing must be a probability in [0, 1), got {missing!r}")
    Ps = []
    for i in range(cameras):
        c, s = math.cos(math.radians(i * spacing_deg)), math.sin(math.radians(i * spacing_deg))
        R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        Ps.append(camera_matrix(PAPER_K, R, np.array([distance * s, 0.0, distance * (1.0 - c)])))
    batches: list[tuple[FloatArray, NDArray[np.bool_]]] = []
    while sum(len(b[0]) for b in batches) < n:
        if len(batches) == 1000:
            raise ValueError("the rig observes too few points in two views; widen it or the box")
        X = rng.uniform(-1.0, 1.0, (n, 3)) * np.array(extent) + np.array([0.0, 0.0, distance])
        w = np.stack(
            [exact.dot(X, P[2, :3]) + P[2, 3] for P in Ps]
        )  # det(K R) > 0: in front if w > 0
        inside = np.stack([(np.abs(project(P, X)) <= 350.0).all(axis=1) for P in Ps])
        seen = (w > 0.0) & inside & (rng.random((cameras, n)) >= missing)
        rows = seen.sum(axis=0) >= 2
        batches.append((X[rows], seen[:, rows]))
    X = np.concatenate([b[0] for b in batches])[:n]
    observed = np.concatenate([b[1] for b in batches], axis=1)[:, :n]
    x_true = np.stack([project(P, X) for P in Ps])
    x = x_true + sigma * rng.standard_normal((cameras, n, 2))
    x[~observed] = np.nan
    return MultiViewScene(
        exact.frozen(np.stack(Ps)), exact.frozen(X), exact.frozen(x), exact.frozen(x_true), sigma
    )
