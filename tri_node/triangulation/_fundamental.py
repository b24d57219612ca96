"""Two-view epipolar geometry from projection matrices: F, camera centres and epipoles."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validate import as_camera

#: ||F|| of two unit-norm cameras at or below which their centres may coincide (see
#: :func:`shares_centre`, which then checks F against its rounding).
BASELINE_TOL = 1e-12


def camera_centre(P: NDArray[np.float64]) -> NDArray[np.float64]:
    """Homogeneous camera centre, the right null vector of ``P``.

    Parameters
    ----------
    P : ndarray, shape (3, 4)
        Camera matrix of rank 3.

    Returns
    -------
    ndarray, shape (4,)
        Unit-norm C with ``P @ C = 0``; ``C[3] = 0`` for a camera at infinity. The sign makes the
        last non-negligible coordinate positive, so finite centres have ``C[3] > 0``.
    """
    cols = [np.delete(P, i, axis=1) for i in range(4)]
    centre = np.array([(-1.0) ** i * np.linalg.det(cols[i]) for i in range(4)])
    centre /= np.linalg.norm(centre)
    if centre[3] < 0 or (centre[3] == 0 and centre[np.flatnonzero(centre)[-1]] < 0):
        centre = -centre
    return centre


#: Largest size of F, relative to the rounding scale of the determinants it is made of, at which
#: two cameras count as sharing their centre (see :func:`shares_centre`).
SHARED_CENTRE_TOL = 1e-12


def _unit_cameras(
    P0: NDArray[np.float64], P1: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Scale the two cameras to unit Frobenius norm, as :func:`fundamental_raw` uses them."""
    A = P0 / np.abs(P0).max()  # max-abs first: norms of tiny or huge entries under/overflow
    B = P1 / np.abs(P1).max()
    return A / np.linalg.norm(A), B / np.linalg.norm(B)


#: The two rows of a camera other than row i, for i = 0, 1, 2.
_OTHER_ROWS = np.array([[1, 2], [0, 2], [0, 1]])
#: The sign of each entry of F, (-1)^(i + j).
_SIGNS = np.array([[1.0, -1.0, 1.0], [-1.0, 1.0, -1.0], [1.0, -1.0, 1.0]])


def fundamental_raw(P0: NDArray[np.float64], P1: NDArray[np.float64]) -> NDArray[np.float64]:
    """F with ``x1^T F x0 = 0`` from 4x4 determinants of the unit-norm cameras; not normalised.

    ``F[j, i]`` is ``(-1)^(i + j)`` times the determinant of the rows of camera 0 other than i
    above the rows of camera 1 other than j (the nine determinants in one batch).
    """
    A, B = _unit_cameras(P0, P1)
    blocks = np.empty((3, 3, 4, 4))  # [j, i]
    blocks[:, :, :2] = A[_OTHER_ROWS][None, :]
    blocks[:, :, 2:] = B[_OTHER_ROWS][:, None]
    # A singular block (a zero pivot in its LU factors) has determinant 0, which numpy reports
    # with a divide-by-zero warning: the value is exact, the warning noise.
    with np.errstate(divide="ignore"):
        F: NDArray[np.float64] = _SIGNS * np.linalg.det(blocks)
    return F


def _relative_size(P0: NDArray[np.float64], P1: NDArray[np.float64]) -> float:
    """Largest ``|F_ij|`` over the rounding scale ``sum |cofactor| |entry|`` of its 4x4 determinant.

    The determinant of a matrix ``M`` computed in floating point is off by about ``eps`` times
    ``sum_kl |C_kl| |M_kl|`` (``C`` the cofactors), which scales like the determinant under any
    scaling of the rows (image coordinates) or columns (world coordinates) of the cameras. The
    ratio is therefore about ``eps`` for cameras that share their centre, whatever the frame.
    """
    A, B = _unit_cameras(P0, P1)
    blocks = np.array(
        [
            np.vstack((np.delete(A, i, axis=0), np.delete(B, j, axis=0)))
            for j in range(3)
            for i in range(3)
        ]
    )
    minors = np.empty((9, 4, 4, 3, 3))
    for k in range(4):
        for m in range(4):
            minors[:, k, m] = np.delete(np.delete(blocks, k, axis=1), m, axis=2)
    with np.errstate(all="ignore"):  # extreme but valid cameras: products under/overflow
        scale = np.einsum("bkm,bkm->b", np.abs(np.linalg.det(minors)), np.abs(blocks))
        size = np.abs(np.linalg.det(blocks))
        ratio = np.where(scale > 0, size / scale, 0.0)
    return float(ratio.max())


def shares_centre(
    P0: NDArray[np.float64], P1: NDArray[np.float64], F_raw: NDArray[np.float64] | None = None
) -> bool:
    """Tell whether two validated cameras share their centre (no fundamental matrix).

    They do when ``||F||`` of the unit-norm cameras (``F_raw``, :func:`fundamental_raw`, computed
    if not given) is at most :data:`BASELINE_TOL` *and* every entry of F is within
    :data:`SHARED_CENTRE_TOL` of the rounding of its determinant (:func:`_relative_size`): a
    small ``||F||`` alone also comes from cameras in a frame of very large or very small units,
    which scale F by a power of the unit without bringing the centres together.
    """
    F = fundamental_raw(P0, P1) if F_raw is None else F_raw
    if np.linalg.norm(F) > BASELINE_TOL:
        return False
    return _relative_size(P0, P1) <= SHARED_CENTRE_TOL


#: Pairs whose 4x4 determinants are taken in one batch (9 x 16 float64 a pair).
PAIR_BLOCK = 4096


def distinct_pairs(Ps: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Return :func:`fundamental_raw` (K, 3, 3) of every pair i < j of a rig, and which share.

    The pairs are in order, ``(0, 1), (0, 2), ..., (V - 2, V - 1)``; the second array tells
    :func:`shares_centre` of each. The same numbers as pair by pair, from batches of
    determinants: a rig of 255 cameras has 32,385 pairs. Cached per rig (the N-view solver's
    tables and the validity tests both ask); both arrays are read-only.
    """
    cameras = np.ascontiguousarray(Ps, dtype=np.float64)
    return _distinct_pairs(cameras.tobytes(), cameras.shape[0])


@lru_cache(maxsize=16)
def _distinct_pairs(cameras: bytes, V: int) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """:func:`distinct_pairs` of V (3, 4) float64 cameras given as bytes."""
    Ps = np.frombuffer(cameras).reshape(V, 3, 4)
    first, second = np.triu_indices(V, 1)
    unit = np.empty((V, 3, 4))
    for v in range(V):  # as _unit_cameras scales each camera
        A = Ps[v] / np.abs(Ps[v]).max()
        unit[v] = A / np.linalg.norm(A)
    others = unit[:, _OTHER_ROWS]  # (V, 3, 2, 4): the rows of each camera other than row i
    F = np.empty((first.size, 3, 3))
    for lo in range(0, first.size, PAIR_BLOCK):
        a, b = first[lo : lo + PAIR_BLOCK], second[lo : lo + PAIR_BLOCK]
        blocks = np.empty((a.size, 3, 3, 4, 4))  # [k, j, i]
        blocks[:, :, :, :2] = others[a][:, None]
        blocks[:, :, :, 2:] = others[b][:, :, None]
        with np.errstate(divide="ignore"):  # see fundamental_raw
            F[lo : lo + PAIR_BLOCK] = _SIGNS * np.linalg.det(blocks)
    # ||F|| is at most BASELINE_TOL only for the pairs below twice it in any summation order;
    # shares_centre decides those.
    small = np.sqrt(np.einsum("kij,kij->k", F, F)) <= 2.0 * BASELINE_TOL
    shared = np.zeros(first.size, dtype=bool)
    for k in np.flatnonzero(small):
        shared[k] = shares_centre(Ps[first[k]], Ps[second[k]], F[k])
    F.flags.writeable = False
    shared.flags.writeable = False
    return F, shared


def normalise_fundamental(F: NDArray[np.float64]) -> NDArray[np.float64]:
    """Scale ``F`` to unit Frobenius norm with its largest-magnitude entry positive.

    The sign rule is deterministic: of the entries of largest absolute value, the first in
    row-major order is made positive. ``F`` and ``-F`` therefore normalise to the same matrix.
    """
    flat = F.ravel()
    pivot = flat[int(np.argmax(np.abs(flat)))]
    out: NDArray[np.float64] = F / (np.linalg.norm(F) * np.sign(pivot))
    return out


def fundamental_from_projections(P0: ArrayLike, P1: ArrayLike) -> NDArray[np.float64]:
    """Fundamental matrix of two cameras, in the convention ``x1^T F x0 = 0``.

    Parameters
    ----------
    P0, P1 : array_like, shape (3, 4)
        Camera matrices of images 0 and 1, any projective frame, rank 3.

    Returns
    -------
    ndarray, shape (3, 3)
        F of rank 2 with unit Frobenius norm; of its entries of largest magnitude the first (in
        row-major order) is positive, so the sign is deterministic. ``x0`` and ``x1`` are
        homogeneous pixels in images 0 and 1.

    Raises
    ------
    ValueError
        If a camera has the wrong shape, non-finite entries or rank < 3, or if the two cameras
        share their centre (zero baseline or pure rotation), where F is undefined.

    Notes
    -----
    Each entry is a 4x4 determinant of two rows of each camera (Hartley & Zisserman, eq. 17.3),
    which needs neither a pseudo-inverse nor a finite camera centre.

    Examples
    --------
    Two cameras one unit apart along x (normalised image coordinates): the epipolar lines are
    the rows ``v = const``.

    >>> import numpy as np
    >>> from tri_node.triangulation import fundamental_from_projections
    >>> P0 = np.hstack([np.eye(3), np.zeros((3, 1))])  # camera 0 at the origin
    >>> P1 = np.hstack([np.eye(3), [[-1.0], [0.0], [0.0]]])  # camera 1 at x = 1
    >>> F = fundamental_from_projections(P0, P1)
    >>> F.shape, bool(np.allclose(F * np.sqrt(2), [[0, 0, 0], [0, 0, 1], [0, -1, 0]]))
    ((3, 3), True)
    >>> X = np.array([0.2, -0.1, 5.0, 1.0])  # a point 5 units in front of the cameras
    >>> bool(abs((P1 @ X) @ F @ (P0 @ X)) < 1e-12)
    True

    Cameras with one centre have no fundamental matrix:

    >>> fundamental_from_projections(P0, P0)
    Traceback (most recent call last):
        ...
    ValueError: P0 and P1 share their camera centre (zero baseline or pure rotation): ...
    """
    A = as_camera(P0, "P0")
    B = as_camera(P1, "P1")
    F = fundamental_raw(A, B)
    if shares_centre(A, B, F):
        raise ValueError(
            "P0 and P1 share their camera centre (zero baseline or pure rotation): "
            "the fundamental matrix is undefined"
        )
    return normalise_fundamental(F)


def epipoles(F: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return the unit epipoles ``e0`` (``F @ e0 = 0``) and ``e1`` (``e1 @ F = 0``).

    Parameters
    ----------
    F : ndarray, shape (3, 3)
        Fundamental matrix, ``x1^T F x0 = 0``. Taken as rank 2: the null vectors come from its
        smallest singular value.

    Returns
    -------
    e0, e1 : ndarray, shape (3,)
        Homogeneous epipoles; ``e[2] = 0`` means the epipole is at infinity.
    """
    U, _, Vt = np.linalg.svd(F)
    return Vt[2].copy(), U[:, 2].copy()
