"""The result type shared by every triangulation method, and its builder."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import _accel
from ._fundamental import camera_centre
from ._validity import (
    RigGeometry,
    determined,
    kernel_facts,
    rig_geometry,
    screen_matrix,
    view_kernel_facts,
)

#: |w| / ||X|| below which a homogeneous point counts as lying at infinity.
INFINITY_TOL = 1e-12


@dataclass(frozen=True, eq=False)
class Triangulation:
    """Triangulated points with their quality measures; N points seen in V >= 2 views.

    The derived quantities (``points``, ``reprojection_error``, ``in_front``, ``parallax_deg``)
    are computed on first access and then cached, so callers pay only for what they read.

    Attributes
    ----------
    points_h : ndarray, shape (N, 4)
        Homogeneous points in the cameras' frame, unit norm (rows of an invalid input are NaN).
    valid : ndarray of bool, shape (N,)
        The point was computed from finite data, is finite (not at infinity) and its depth is
        determined: it lies off the principal plane of every camera that observed it (so its
        reprojection error is finite), off the baseline of some pair of observing cameras with
        distinct centres (so the rays neither coincide nor meet at a camera centre) and, with
        three or more views, off the centre of every observing camera. The tests are relative
        to the rig's scale; see docs/triangulation.md, "When a point is valid".
    converged : ndarray of bool, shape (N,)
        False where an iterative method did not converge (those rows hold the Polynomial
        method's answer) or where a fast path had to fall back; True for closed-form methods.
    covariance : ndarray, shape (N, 3, 3), or None
        First-order covariance of each Euclidean point (world units squared) under isotropic
        Gaussian image noise of ``sigma_px`` pixels per axis; None unless ``sigma_px`` was given.
        NaN rows where the point is invalid or the Jacobian is singular.
    cameras : ndarray, shape (V, 3, 4)
        The camera matrices used (for two views a read-only array shared by the results of one
        pair of cameras).
    observations : ndarray, shape (V, N, 2)
        The measured pixels (NaN where a view did not observe the point).

    Examples
    --------
    The result of :func:`~tri_node.triangulation.triangulate` for a point at (0, 0, 5) m seen
    by two cameras 1 m apart, with 0.5 px image noise:

    >>> import numpy as np
    >>> from tri_node.triangulation import triangulate
    >>> K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    >>> P0 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    >>> P1 = K @ np.hstack([np.eye(3), [[-1.0], [0.0], [0.0]]])
    >>> result = triangulate(P0, P1, [[320.0, 240.0]], [[220.0, 240.0]], sigma_px=0.5)
    >>> len(result), result.points_h.shape, result.points.shape, result.covariance.shape
    (1, (1, 4), (1, 3), (1, 3, 3))
    >>> result.valid.tolist(), result.in_front.tolist(), result.converged.tolist()
    ([True], [True], [True])
    >>> print(f"depth {result.points[0, 2]:.3f} m, parallax {result.parallax_deg[0]:.2f} deg")
    depth 5.000 m, parallax 11.31 deg
    >>> print(f"depth standard deviation {np.sqrt(result.covariance[0, 2, 2]):.4f} m")
    depth standard deviation 0.0354 m
    """

    points_h: NDArray[np.float64]
    valid: NDArray[np.bool_]
    converged: NDArray[np.bool_]
    covariance: NDArray[np.float64] | None
    cameras: NDArray[np.float64] = field(repr=False)
    observations: NDArray[np.float64] = field(repr=False)

    def __len__(self) -> int:
        """Return the number of points N."""
        return int(self.points_h.shape[0])

    @cached_property
    def points(self) -> NDArray[np.float64]:
        """ndarray, shape (N, 3): Euclidean points, NaN where invalid or at infinity."""
        out = np.full((len(self), 3), np.nan)
        rows = self.valid
        out[rows] = self.points_h[rows, :3] / self.points_h[rows, 3:]
        return out

    @cached_property
    def _projections(self) -> NDArray[np.float64]:
        """Homogeneous reprojections, shape (V, N, 3)."""
        proj: NDArray[np.float64] = self.points_h @ self.cameras.transpose(0, 2, 1)
        return proj

    @cached_property
    def _seen(self) -> NDArray[np.bool_]:
        """Which view observed which point, shape (V, N)."""
        obs = self.observations
        return np.isfinite(obs[..., 0]) & np.isfinite(obs[..., 1])

    @cached_property
    def reprojection_error(self) -> NDArray[np.float64]:
        """ndarray, shape (N,): RMS pixel distance between measured and reprojected points.

        The mean of the squared distances is taken over the views that observed the point; NaN
        for invalid points.
        """
        proj = self._projections
        with np.errstate(divide="ignore", invalid="ignore"):
            du = proj[..., 0] / proj[..., 2] - self.observations[..., 0]
            dv = proj[..., 1] / proj[..., 2] - self.observations[..., 1]
        sq = du * du + dv * dv
        seen = self._seen
        count = seen.sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.sqrt(np.where(seen, sq, 0.0).sum(axis=0) / count)
        return np.where(self.valid, rms, np.nan)

    @cached_property
    def in_front(self) -> NDArray[np.bool_]:
        """Ndarray of bool, shape (N,): positive depth in every camera (cheirality).

        Depth sign is ``sign(det M) * w * X4`` for ``P = (M | p4)`` and ``P X = w (u, v, 1)``
        (Hartley & Zisserman, section 6.2.3). It needs no decomposition of P, so it applies to
        cameras in any frame; there it tells on which side of each camera's principal plane the
        point lies relative to the frame's plane at infinity.
        """
        facts = camera_facts(self.cameras.tobytes(), self.cameras.shape[0])
        depth = facts.det_sign[:, None] * self._projections[..., 2] * self.points_h[:, 3][None, :]
        # A point on a camera's principal plane (its centre included) has depth 0 up to
        # rounding: it is not in front. points_h has unit norm, so the scale is |P row 3|.
        floor = 1e-12 * facts.row3_norm[:, None]
        seen = self._seen
        ok = np.where(seen, depth > floor, True).all(axis=0)
        return ok & self.valid

    @cached_property
    def parallax_deg(self) -> NDArray[np.float64]:
        """ndarray, shape (N,): largest angle in degrees between the rays to the point.

        Rays run from each finite camera centre that observed the point to the point; NaN where
        a camera centre is at infinity, the point is invalid, or fewer than two views saw it.
        """
        centres = camera_facts(self.cameras.tobytes(), self.cameras.shape[0]).centres
        if np.any(np.abs(centres[:, 3]) <= INFINITY_TOL):
            return np.full(len(self), np.nan)
        c = centres[:, :3] / centres[:, 3:]
        rays = self.points[None, :, :] - c[:, None, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            rays /= np.linalg.norm(rays, axis=2, keepdims=True)
        seen = self._seen
        rays[~seen] = np.nan
        best = np.full(len(self), np.nan)
        views = len(self.cameras)
        for i in range(views):
            for j in range(i + 1, views):
                cosang = np.clip(np.einsum("nk,nk->n", rays[i], rays[j]), -1.0, 1.0)
                angle = np.degrees(np.arccos(cosang))
                best = np.fmax(best, angle)
        return best


@dataclass(frozen=True)
class CameraFacts:
    """What the derived fields and the validity tests need from the cameras alone (V cameras)."""

    det_sign: NDArray[np.float64]
    row3_norm: NDArray[np.float64]
    centres: NDArray[np.float64]
    #: The constants of the validity tests (``_validity``) and their stacked rows.
    geometry: RigGeometry
    screen: NDArray[np.float64]
    #: For two cameras: ``det_sign``, ``row3_norm`` and ``_validity.kernel_facts`` (25 values),
    #: as the compiled kernel's ``finish`` takes them; for more, ``det_sign`` and ``row3_norm``.
    packed: NDArray[np.float64]
    #: The constants of the compiled ``views_finish`` (``_validity.view_kernel_facts``).
    view_facts: NDArray[np.float64]


def camera_facts(cameras: bytes, views: int) -> CameraFacts:
    """Sign of det M, |P row 3|, the centres and the validity tests' constants (cached per rig).

    Rigs of three or more cameras have a cache of their own: the numpy code of a large rig
    solves some of its rows pair by pair, and those pairs must not push the rig out.
    """
    return _rig_facts(cameras, views) if views > 2 else _pair_facts(cameras)


@lru_cache(maxsize=1024)
def _pair_facts(cameras: bytes) -> CameraFacts:
    """:func:`camera_facts` of two cameras."""
    return _camera_facts(cameras, 2)


@lru_cache(maxsize=16)
def _rig_facts(cameras: bytes, views: int) -> CameraFacts:
    """:func:`camera_facts` of three or more cameras."""
    return _camera_facts(cameras, views)


def _camera_facts(cameras: bytes, views: int) -> CameraFacts:
    """Compute :func:`camera_facts`."""
    Ps = np.frombuffer(cameras).reshape(views, 3, 4)
    det_sign = np.sign(np.linalg.det(Ps[:, :, :3]))
    row3_norm = np.linalg.norm(Ps[:, 2, :], axis=1)
    centres = np.array([camera_centre(P) for P in Ps])
    geometry = rig_geometry(Ps, centres)
    packed = [det_sign, row3_norm] + ([kernel_facts(geometry)] if views == 2 else [])
    facts = CameraFacts(
        det_sign=det_sign,
        row3_norm=row3_norm,
        centres=centres,
        geometry=geometry,
        screen=screen_matrix(Ps, geometry),
        packed=np.concatenate(packed),
        view_facts=view_kernel_facts(geometry, det_sign, row3_norm),
    )
    for array in (facts.det_sign, facts.row3_norm, facts.centres, facts.packed):
        array.flags.writeable = False
    return facts


def _covariance(
    cameras: NDArray[np.float64],
    observations: NDArray[np.float64],
    points: NDArray[np.float64],
    sigma_px: float,
) -> NDArray[np.float64]:
    """First-order covariance sigma^2 (J^T J)^-1 of Euclidean points, shape (N, 3, 3).

    J stacks, over the observing views, the 2x3 Jacobians of the pixel projection with respect
    to the Euclidean point, evaluated at the estimate.
    """
    n = points.shape[0]
    xh = np.concatenate((points, np.ones((n, 1))), axis=1)
    proj = np.einsum("vij,nj->vni", cameras, xh)  # (V, N, 3)
    seen = np.asarray(np.isfinite(observations).all(axis=2), dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_w = 1.0 / proj[..., 2]
        u = proj[..., 0] * inv_w
        v = proj[..., 1] * inv_w
    M = cameras[:, :, :3]  # (V, 3, 3)
    # d(u)/dX = (m1 - u m3) / w, d(v)/dX = (m2 - v m3) / w; rows (V, N, 3).
    ju = (M[:, None, 0, :] - u[..., None] * M[:, None, 2, :]) * inv_w[..., None]
    jv = (M[:, None, 1, :] - v[..., None] * M[:, None, 2, :]) * inv_w[..., None]
    ju = np.where(seen[..., None], ju, 0.0)
    jv = np.where(seen[..., None], jv, 0.0)
    info = np.einsum("vni,vnj->nij", ju, ju) + np.einsum("vni,vnj->nij", jv, jv)
    out = np.full((n, 3, 3), np.nan)
    # A point seen along a single direction (or with a degenerate Jacobian) has no finite
    # covariance; keep NaN there rather than an inverse dominated by rounding.
    good = np.asarray(np.isfinite(info).all(axis=(1, 2)), dtype=bool)
    good[good] = np.linalg.cond(info[good]) < 1e14
    out[good] = sigma_px**2 * np.linalg.inv(info[good])
    return out


def _covariance_field(
    cameras: NDArray[np.float64],
    observations: NDArray[np.float64],
    valid: NDArray[np.bool_],
    points: NDArray[np.float64],
    sigma_px: float,
) -> NDArray[np.float64]:
    """``Triangulation.covariance``: (N, 3, 3), NaN except at the ``valid`` rows.

    ``points`` holds the Euclidean points of the valid rows only, shape (M, 3).
    """
    _check_sigma(sigma_px)
    covariance = np.full((valid.shape[0], 3, 3), np.nan)
    if points.shape[0]:
        covariance[valid] = _covariance(cameras, observations[:, valid], points, sigma_px)
    return covariance


def _check_sigma(sigma_px: object) -> None:
    """Raise ValueError unless ``sigma_px`` is a real number with 0 < sigma^2 < inf."""
    ok = isinstance(sigma_px, int | float | np.integer | np.floating) and not isinstance(
        sigma_px, bool | np.bool_
    )
    if ok:
        value = float(sigma_px)  # type: ignore[arg-type]
        ok = value > 0 and np.isfinite(value * value)
    if not ok:
        raise ValueError(f"sigma_px must be a positive finite number of pixels, got {sigma_px!r}")


def build_result(
    cameras: NDArray[np.float64],
    observations: NDArray[np.float64],
    points_h: NDArray[np.float64],
    *,
    ok: NDArray[np.bool_],
    converged: NDArray[np.bool_] | None = None,
    sigma_px: float | None = None,
) -> Triangulation:
    """Assemble a :class:`Triangulation` from a solver's output.

    Parameters
    ----------
    cameras : ndarray, shape (V, 3, 4)
        Camera matrices.
    observations : ndarray, shape (V, N, 2)
        Measured pixels, NaN where a view did not observe the point.
    points_h : ndarray, shape (N, 4)
        Homogeneous solutions (any scale; rows where ``ok`` is False are ignored).
    ok : ndarray of bool, shape (N,)
        Where the solver produced a usable answer; for two views, only rows that both views
        observed (finite observations).
    converged : ndarray of bool, shape (N,), optional
        Convergence flags (all True if omitted).
    sigma_px : float, optional
        Image noise (pixels, per axis) for the first-order covariance.

    Returns
    -------
    Triangulation
        ``valid`` is ``ok``, a finite point not at infinity and a determined depth
        (``_validity.determined``); rows of ``points_h`` where ``ok`` is False or the solution
        is not finite are NaN (a point at infinity or in a degenerate configuration keeps the
        solver's answer).
    """
    n = points_h.shape[0]
    x, y, z, w = points_h[:, 0], points_h[:, 1], points_h[:, 2], points_h[:, 3]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        norm = np.sqrt(x * x + y * y + z * z + w * w)
        # Deterministic sign: w >= 0, so finite points get w > 0.
        scale = np.copysign(1.0 / norm, w)
        unit = points_h * scale[:, None]
        ok = np.asarray(ok, dtype=bool) & np.isfinite(scale) & (norm > 0)
        valid = ok & (np.abs(w) * (1.0 / INFINITY_TOL) > norm)
    if not ok.all():
        unit[~ok] = np.nan
    if n and valid.any():
        # Two views: a row with ``ok`` set was observed by both (every caller ensures it).
        seen = None
        if cameras.shape[0] > 2:
            seen = np.isfinite(observations[..., 0]) & np.isfinite(observations[..., 1])
        facts = camera_facts(cameras.tobytes(), cameras.shape[0])
        valid = determined(facts.geometry, cameras, facts.screen, unit, seen, valid)
    conv = np.ones(n, dtype=bool) if converged is None else np.asarray(converged, dtype=bool)
    covariance = None
    if sigma_px is not None:
        eucl = unit[valid, :3] / unit[valid, 3:]
        covariance = _covariance_field(cameras, observations, valid, eucl, sigma_px)
    return Triangulation(
        points_h=unit,
        valid=valid,
        converged=conv,
        covariance=covariance,
        cameras=cameras,
        observations=observations,
    )


def build_two_view(
    cameras: NDArray[np.float64],
    observations: NDArray[np.float64],
    points_h: NDArray[np.float64],
    *,
    ok: NDArray[np.bool_],
    converged: NDArray[np.bool_],
    sigma_px: float | None = None,
) -> Triangulation:
    """:func:`build_result` for two views; rows with ``ok`` set must have finite observations.

    With the compiled kernels, ``points``, ``reprojection_error`` and ``in_front`` are computed
    in the same pass as the normalisation and stored in the result's cache (the values
    :class:`Triangulation` would compute lazily, to rounding: the reprojections are summed in a
    fixed order rather than by BLAS). Without them this is :func:`build_result`. ``points_h`` is
    the solver's own array: it may be normalised in place.
    """
    if not _accel.enabled() or cameras.shape[0] != 2:
        return build_result(
            cameras, observations, points_h, ok=ok, converged=converged, sigma_px=sigma_px
        )
    facts = camera_facts(cameras.tobytes(), 2)
    unit, valid, points, error, in_front = _accel.finish(
        cameras[0],
        cameras[1],
        facts.packed,
        observations[0],
        observations[1],
        points_h,
        ok,
        overwrite=True,
    )
    return _with_fields(
        cameras,
        observations,
        (unit, valid, points, error, in_front),
        converged=converged,
        sigma_px=sigma_px,
    )


def build_views(
    cameras: NDArray[np.float64],
    observations: NDArray[np.float64],
    points_h: NDArray[np.float64],
    status: NDArray[np.uint8],
    *,
    converged: NDArray[np.bool_],
    sigma_px: float | None = None,
) -> Triangulation:
    """:func:`build_result` for the compiled N-view kernel's answer (``_accel.views``).

    A row counts as ``ok`` where ``status`` is not ``VIEW_UNUSABLE`` and ``points_h`` is
    finite (rows the kernel left to numpy hold numpy's answer by now). ``points``,
    ``reprojection_error`` and ``in_front`` are computed in the same pass and stored in the
    result's cache: the values :class:`Triangulation` would compute lazily, ``points`` and
    ``valid`` bit for bit, the other two to rounding (the reprojections are summed in a fixed
    order rather than by BLAS).
    """
    facts = camera_facts(cameras.tobytes(), cameras.shape[0])
    unit, valid, points, error, in_front = _accel.views_finish(
        cameras, facts.view_facts, observations, points_h, status
    )
    return _with_fields(
        cameras,
        observations,
        (unit, valid, points, error, in_front),
        converged=converged,
        sigma_px=sigma_px,
    )


def _with_fields(
    cameras: NDArray[np.float64],
    observations: NDArray[np.float64],
    fields: tuple[NDArray[Any], ...],
    *,
    converged: NDArray[np.bool_],
    sigma_px: float | None,
) -> Triangulation:
    """Return the result of a compiled finish: ``(unit, valid, points, error, in_front)``.

    ``points``, ``reprojection_error`` and ``in_front`` go into the result's cache (the values
    its cached properties would compute); the covariance is computed here if ``sigma_px``.
    """
    unit, valid, points, error, in_front = fields
    covariance = None
    if sigma_px is not None:
        covariance = _covariance_field(cameras, observations, valid, points[valid], sigma_px)
    result = Triangulation(
        points_h=unit,
        valid=valid,
        converged=converged,
        covariance=covariance,
        cameras=cameras,
        observations=observations,
    )
    # Fill the cached properties (functools.cached_property reads the instance __dict__).
    cache = result.__dict__
    cache["points"] = points
    cache["reprojection_error"] = error
    cache["in_front"] = in_front
    return result
