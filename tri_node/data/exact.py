"""Arithmetic with the same bits on every machine, for the seeded synthetic data.

A scene's numbers must come out the same, bit for bit, on every machine for a given seed (the
bundled bags are regenerated from the scenes and compared byte for byte). numpy hands matrix
products, inverses and vector norms to BLAS and LAPACK, whose kernels OpenBLAS picks per CPU, and
runs ``power`` with Intel's SVML on CPUs with AVX-512: both give other last bits on another
machine. The functions here use IEEE-754 additions, products, quotients and square roots in a
fixed order instead.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["cube_root", "dot", "frozen", "inverse", "norm"]

FloatArray = NDArray[np.float64]


def frozen(a: NDArray[np.floating]) -> FloatArray:
    """Return a read-only float64 copy of ``a``."""
    out = np.array(a, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out


def dot(A: NDArray[np.floating], B: NDArray[np.floating]) -> FloatArray:
    """Multiply (N, K) ``A`` by (K, M) or (K,) ``B``, summing in the order k = 0, 1, ...

    Elementwise products and sums only, so the result does not depend on the BLAS kernel the
    CPU selects (``@`` on float64 matrices calls BLAS, whose kernels differ per CPU in their
    order of summation and use of fused multiply-adds).
    """
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    vector = B.ndim == 1
    B2 = B[:, None] if vector else B
    if A.ndim != 2 or A.shape[1] != B2.shape[0]:
        raise ValueError(f"cannot multiply shapes {A.shape} and {B.shape}")
    out = A[:, :1] * B2[:1, :]
    for k in range(1, A.shape[1]):
        out = out + A[:, k : k + 1] * B2[k : k + 1, :]
    return np.asarray(out[:, 0] if vector else out, dtype=np.float64)


def norm(v: NDArray[np.floating]) -> FloatArray:
    """Euclidean norm along the last axis, the squares summed in index order (not BLAS's nrm2)."""
    v = np.asarray(v, dtype=np.float64)
    total = v[..., 0] * v[..., 0]
    for k in range(1, v.shape[-1]):
        total = total + v[..., k] * v[..., k]
    return np.asarray(np.sqrt(total), dtype=np.float64)


def cube_root(u: NDArray[np.floating]) -> FloatArray:
    """Cube root of numbers in [0, 1), within 3 ulps and the same bits on every machine.

    ``u ** (1 / 3)`` is numpy's ``power``, which runs SVML on CPUs with AVX-512 and the C
    library elsewhere. Here: Newton's iteration ``y <- y - (y^3 - u) / (3 y^2)`` from
    ``2^ceil(e / 3)`` (``u = m 2^e``, ``1/2 <= m < 1``), at most twice the root, from where
    eight steps converge in double precision.
    """
    u = np.asarray(u, dtype=np.float64)
    _, e = np.frexp(u)
    y = np.ldexp(1.0, -((-e) // 3))  # 2 ** ceil(e / 3), exact
    for _ in range(8):
        y = y - (y * y * y - u) / (3.0 * (y * y))
    return np.asarray(np.where(u > 0.0, y, 0.0), dtype=np.float64)


def inverse(H: NDArray[np.floating]) -> FloatArray:
    """Inverse of a square matrix by Gauss-Jordan elimination with partial pivoting.

    Row operations on numpy arrays in a fixed order, so the same bits on every machine
    (``numpy.linalg.inv`` runs LAPACK on OpenBLAS's per-CPU kernels).

    Raises
    ------
    numpy.linalg.LinAlgError
        If a pivot is zero (the matrix is singular).
    """
    H = np.asarray(H, dtype=np.float64)
    n = H.shape[0]
    if H.shape != (n, n):
        raise ValueError(f"need a square matrix, got shape {H.shape}")
    aug = np.hstack([H, np.eye(n)])
    for col in range(n):
        pivot = col + int(np.argmax(np.abs(aug[col:, col])))
        if aug[pivot, col] == 0.0:
            raise np.linalg.LinAlgError("singular matrix")
        if pivot != col:
            aug[[col, pivot]] = aug[[pivot, col]]
        aug[col] = aug[col] / aug[col, col]
        for row in range(n):
            if row != col:
                aug[row] = aug[row] - aug[row, col] * aug[col]
    return np.asarray(aug[:, n:], dtype=np.float64)
