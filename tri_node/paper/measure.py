"""Frames and errors of section 6: the frame changes, the noisy views and the per-point errors."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tri_node.data import scenes
from tri_node.paper.settings import PLANE_FACTOR
from tri_node.triangulation import triangulate

__all__ = [
    "PlaneClearance",
    "PointErrors",
    "dehomogenize",
    "frame_transforms",
    "mean_of_medians",
    "measure",
    "noisy_views",
    "plane_clearance",
    "projective_plane",
]

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def projective_plane(
    P0: Array, P1: Array, X: Array, rng: np.random.Generator, *, factor: float = PLANE_FACTOR
) -> Array:
    """Draw the plane that the projective frame sends to infinity.

    The plane ``n . (X - c0) = D`` has a uniformly random unit normal ``n`` and lies at
    ``D = factor * extent`` from camera 0's centre ``c0``, ``extent`` being the largest distance
    from ``c0`` to a point or to camera 1's centre; so no point and neither camera centre is on
    it or near it.

    Parameters
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Finite cameras (world units to pixels).
    X : ndarray, shape (N, 3)
        Scene points (world units).
    rng : numpy.random.Generator
        Source of the normal's direction.
    factor : float, optional
        ``D / extent`` (> 1).

    Returns
    -------
    pi : ndarray, shape (4,)
        Homogeneous plane, scaled so that ``pi . (c0, 1) = 1``.
    """
    c0 = scenes.camera_centre(P0)
    c1 = scenes.camera_centre(P1)
    extent = max(float(np.max(np.linalg.norm(X - c0, axis=1))), float(np.linalg.norm(c1 - c0)))
    n = rng.standard_normal(3)
    n /= np.linalg.norm(n)
    distance = factor * extent
    # n . X - (D + n . c0) = 0, divided by -(D + n . c0) ... rescaled so that pi . C0 = 1.
    pi = np.concatenate((n, [-(distance + float(n @ c0))]))
    return np.asarray(pi / float(pi @ np.append(c0, 1.0)), dtype=np.float64)


@dataclass(frozen=True)
class PlaneClearance:
    """Where the plane a frame sends to infinity lies relative to the scene.

    Distances are signed, in world units, positive on camera 0's side of the plane.

    Attributes
    ----------
    plane : tuple of float
        ``(n, d)`` with ``n`` a unit normal: the plane is ``n . X + d = 0`` and the signed
        distance of ``X`` is ``n . X + d`` (> 0 at camera 0's centre).
    camera_0, camera_1 : float
        Signed distances of the two camera centres.
    points_min, points_max : float
        Smallest and largest signed distance of a point.
    points_nearest : float
        Smallest absolute distance of a point.
    """

    plane: tuple[float, float, float, float]
    camera_0: float
    camera_1: float
    points_min: float
    points_max: float
    points_nearest: float

    @property
    def clearance(self) -> float:
        """float: Smallest distance to a point or a camera centre."""
        return min(abs(self.camera_0), abs(self.camera_1), self.points_nearest)

    @property
    def splits_scene(self) -> bool:
        """bool: Whether the plane has scene points or camera 1 on the far side from camera 0."""
        return self.points_min < 0 or self.camera_1 < 0


def plane_clearance(plane: Array, P0: Array, P1: Array, X: Array) -> PlaneClearance:
    """Measure the distances from ``plane`` to the camera centres and the points.

    Parameters
    ----------
    plane : ndarray, shape (4,)
        Homogeneous plane (world frame), not through camera 0's centre.
    P0, P1 : ndarray, shape (3, 4)
        Finite cameras.
    X : ndarray, shape (N, 3)
        Points (world units), N >= 1.

    Returns
    -------
    PlaneClearance
        The plane with a unit normal and the signed distances.
    """
    c0 = np.append(scenes.camera_centre(P0), 1.0)
    c1 = np.append(scenes.camera_centre(P1), 1.0)
    pi = np.asarray(plane, dtype=np.float64) / float(np.linalg.norm(plane[:3]))
    if float(pi @ c0) < 0:
        pi = -pi
    d = X @ pi[:3] + pi[3]
    return PlaneClearance(
        plane=(float(pi[0]), float(pi[1]), float(pi[2]), float(pi[3])),
        camera_0=float(pi @ c0),
        camera_1=float(pi @ c1),
        points_min=float(d.min()),
        points_max=float(d.max()),
        points_nearest=float(np.abs(d).min()),
    )


def frame_transforms(P0: Array, P1: Array, X: Array, rng: np.random.Generator) -> dict[str, Array]:
    """Return the section 6 frame changes ``H`` (4, 4) by name, each with ``P0 H^-1 = (I | 0)``.

    ``euclidean`` is the identity; ``affine`` is the unique affine ``H`` with that property
    (:func:`tri_node.data.scenes.affine_normalizing_frame`); ``projective`` also sends the plane of
    :func:`projective_plane` to infinity (:func:`tri_node.data.scenes.normalizing_frame`).
    """
    return {
        "euclidean": np.eye(4),
        "affine": scenes.affine_normalizing_frame(P0),
        "projective": scenes.normalizing_frame(P0, plane=projective_plane(P0, P1, X, rng)),
    }


def noisy_views(x0: Array, x1: Array, noise: Array, sigma: float) -> tuple[Array, Array]:
    """Add ``sigma`` times a standard-normal draw to noise-free matches, for every trial.

    Parameters
    ----------
    x0, x1 : ndarray, shape (N, 2)
        Noise-free pixels in images 0 and 1.
    noise : ndarray, shape (T, 2, N, 2)
        Standard-normal draws: trial, image, point, axis.
    sigma : float
        Noise level (pixels per axis).

    Returns
    -------
    m0, m1 : ndarray, shape (T * N, 2)
        Measured pixels, trial-major.
    """
    m0 = (x0[None] + sigma * noise[:, 0]).reshape(-1, 2)
    m1 = (x1[None] + sigma * noise[:, 1]).reshape(-1, 2)
    return m0, m1


def dehomogenize(Xh: Array, H: Array) -> Array:
    """Map homogeneous points by ``H`` and divide by the last coordinate.

    Parameters
    ----------
    Xh : ndarray, shape (N, 4)
        Homogeneous points.
    H : ndarray, shape (4, 4)
        Transformation of homogeneous points.

    Returns
    -------
    X : ndarray, shape (N, 3)
        ``H Xh`` in Euclidean coordinates; ``inf`` or NaN where its last coordinate is 0 (no
        warning).
    """
    back = Xh @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(back[:, :3] / back[:, 3:], dtype=np.float64)


@dataclass(frozen=True)
class PointErrors:
    """Per-point errors of one triangulation, measured as in section 6.

    Attributes
    ----------
    err2d : ndarray, shape (N,)
        RMS over the two views of the distance between measured and reprojected pixels
        (pixels); ``inf`` where the method gave no point.
    err2d_l1 : ndarray, shape (N,)
        Mean over the two views of that distance (pixels), the quantity Poly-Abs minimises.
    err3d : ndarray, shape (N,)
        Distance to the true point in the Euclidean frame (world units); ``inf`` where no
        finite point came back.
    X : ndarray, shape (N, 3)
        The point mapped back to the Euclidean frame (world units), NaN where none.
    converged : ndarray of bool, shape (N,)
        The core's convergence flag (False where an iterative method fell back).
    """

    err2d: Array
    err2d_l1: Array
    err3d: Array
    X: Array
    converged: BoolArray


def measure(
    P0: Array,
    P1: Array,
    H: Array,
    x0: Array,
    x1: Array,
    X_true: Array,
    method: str,
    *,
    cameras: tuple[Array, Array] | None = None,
    iterative_rtol: float | None = None,
) -> PointErrors:
    """Triangulate in the frame ``H`` and measure the errors of every point.

    Parameters
    ----------
    P0, P1 : ndarray, shape (3, 4)
        Euclidean cameras.
    H : ndarray, shape (4, 4)
        Frame change: the method sees the cameras ``P H^-1``.
    x0, x1 : ndarray, shape (N, 2)
        Measured pixels in images 0 and 1.
    X_true : ndarray, shape (N, 3)
        True points (world units, Euclidean frame).
    method : str
        One of :data:`~tri_node.triangulation.METHODS`.
    cameras : tuple of ndarray, optional
        The cameras the method sees, when they are ``P H^-1`` only up to the scale of each (a
        canonical pair of F and its :func:`~tri_node.paper.projective.frame_change`); default
        ``P H^-1``.
    iterative_rtol : float, optional
        Stopping tolerance of the iterative methods (``triangulate``'s; default the core's).

    Returns
    -------
    PointErrors
        Errors of every point. A ``ValueError`` of the core (a camera the method cannot take)
        propagates.
    """
    H_inv = np.asarray(np.linalg.inv(H), dtype=np.float64)
    Q0, Q1 = (P0 @ H_inv, P1 @ H_inv) if cameras is None else cameras
    res = triangulate(
        Q0,
        Q1,
        x0,
        x1,
        method=method,  # type: ignore[arg-type]
        iterative_rtol=iterative_rtol,
    )
    Xh = res.points_h  # unit norm, NaN where the method produced nothing
    # 2D residual in the frame used (the reprojection does not depend on the frame).
    d = []
    for Q, x in ((Q0, x0), (Q1, x1)):
        proj = Xh @ Q.T
        with np.errstate(divide="ignore", invalid="ignore"):
            d.append(np.hypot(proj[:, 0] / proj[:, 2] - x[:, 0], proj[:, 1] / proj[:, 2] - x[:, 1]))
    err2d = np.sqrt(0.5 * (d[0] ** 2 + d[1] ** 2))
    err2d_l1 = 0.5 * (d[0] + d[1])
    X = dehomogenize(Xh, H_inv)
    err3d = np.linalg.norm(X - X_true, axis=1)
    inf = np.inf
    return PointErrors(
        err2d=np.where(np.isfinite(err2d), err2d, inf),
        err2d_l1=np.where(np.isfinite(err2d_l1), err2d_l1, inf),
        err3d=np.where(np.isfinite(err3d), err3d, inf),
        X=np.where(np.isfinite(X).all(axis=1, keepdims=True), X, np.nan),
        converged=np.asarray(res.converged, dtype=bool),
    )


def mean_of_medians(err: Array, trials: int, mask: BoolArray | None = None) -> float:
    """Mean over trials of the median over points (section 6).

    Parameters
    ----------
    err : ndarray, shape (trials * N,)
        Per-point errors, trial-major; ``inf`` counts as a gross error.
    trials : int
        Number of trials.
    mask : ndarray of bool, shape (trials * N,), optional
        Points to keep (the others are ignored); a trial with none left is skipped.

    Returns
    -------
    float
        The data point of a graph (``inf`` if some trial's median is infinite, NaN if every
        trial was emptied by ``mask``).
    """
    e = err.reshape(trials, -1)
    if mask is None:
        return float(np.mean(np.median(e, axis=1)))
    m = mask.reshape(trials, -1)
    medians = [float(np.median(row[keep])) for row, keep in zip(e, m, strict=True) if keep.any()]
    return float(np.mean(medians)) if medians else math.nan
