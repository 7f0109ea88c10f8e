"""Small dense linear algebra in one fixed order of operations, for what enters the simulation.

numpy's ``@`` and ``np.linalg`` call OpenBLAS and LAPACK, whose kernels are picked by CPU (and by
``OPENBLAS_CORETYPE``): the same loop closes onto other last bits on another machine, and the
simulation carries them into every channel. The matrices here are tiny (the loops' Jacobians,
a few rows by ≤ 10 joints), so products are summed in index order over elementwise products,
which IEEE arithmetic rounds alike on every CPU, and least squares and ranks come from a
one-sided Jacobi SVD in a fixed order of rotations.
"""

from __future__ import annotations

import math

import numpy as np

EPS = float(np.finfo(float).eps)


def matmul(a, b) -> np.ndarray:
    """``a @ b`` for 1-D and 2-D operands (as numpy treats them), each sum in index order."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    left, right = (a[None] if a.ndim == 1 else a), (b[:, None] if b.ndim == 1 else b)
    if left.ndim != 2 or right.ndim != 2 or left.shape[1] != right.shape[0]:
        raise ValueError(f"matmul: shapes {a.shape} and {b.shape} do not chain")
    out = np.zeros((left.shape[0], right.shape[1]))
    for k in range(left.shape[1]):
        out = out + left[:, k, None] * right[None, k, :]
    if a.ndim == 1:
        out = out[0]
    return out[..., 0] if b.ndim == 1 else out


def dot(a, b) -> float:
    """Σ aᵢbᵢ of two vectors, in index order (as ``matmul`` sums)."""
    total = 0.0
    for x, y in zip(np.asarray(a, dtype=float).reshape(-1).tolist(), np.asarray(b, dtype=float).reshape(-1).tolist(), strict=True):
        total += x * y
    return total


def norm(v) -> float:
    v = np.asarray(v, dtype=float).reshape(-1)
    return math.sqrt(dot(v, v))


def _jacobi(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(w, v) with ``a @ v = w``, the columns of w mutually orthogonal and v orthogonal: one-sided
    (Hestenes) Jacobi, column pairs rotated in index order until no pair is off orthogonal."""
    w = np.array(a, dtype=float)
    n = w.shape[1]
    v = np.eye(n)
    for _ in range(64):  # converges quadratically: a handful of sweeps for these sizes
        turned = False
        for p in range(n - 1):
            for q in range(p + 1, n):
                alpha, beta, gamma = dot(w[:, p], w[:, p]), dot(w[:, q], w[:, q]), dot(w[:, p], w[:, q])
                if not abs(gamma) > EPS * math.sqrt(alpha * beta):
                    continue
                turned = True
                zeta = (beta - alpha) / (2 * gamma)
                t = math.copysign(1.0, zeta) / (abs(zeta) + math.sqrt(1 + zeta * zeta))
                c = 1 / math.sqrt(1 + t * t)
                s = c * t
                for m in (w, v):
                    mp, mq = m[:, p].copy(), m[:, q].copy()
                    m[:, p], m[:, q] = c * mp - s * mq, s * mp + c * mq
        if not turned:
            break
    return w, v


def singular_values(a) -> np.ndarray:
    """The singular values of ``a`` (m, n), in column order of the rotation, not sorted."""
    a = np.asarray(a, dtype=float)
    if not a.size:
        return np.zeros(0)
    w, _ = _jacobi(a if a.shape[0] >= a.shape[1] else a.T)
    return np.array([norm(w[:, j]) for j in range(w.shape[1])])


def rank(a, tol: float) -> int:
    """The number of singular values of ``a`` above ``tol`` (``np.linalg.matrix_rank(a, tol)``)."""
    return int((singular_values(a) > tol).sum())


def lstsq(a, b) -> np.ndarray:
    """The least-squares solution of smallest norm of ``a x = b`` (b (m,) or (m, k)): singular
    values below ``max(m, n)·eps`` of the largest count as zero, as ``np.linalg.lstsq(rcond=None)``."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    m, n = a.shape
    rhs = b[:, None] if b.ndim == 1 else b
    x = np.zeros((n, rhs.shape[1]))
    if a.size:
        w, v = _jacobi(a)  # a v_j = w_j = σ_j u_j, so x = Σ v_j (w_j · b) / σ_j²
        squares = np.array([dot(w[:, j], w[:, j]) for j in range(n)])
        cutoff = (max(m, n) * EPS) ** 2 * squares.max(initial=0.0)
        for j in range(n):
            if squares[j] > cutoff and squares[j] > 0:
                x = x + v[:, j, None] * (matmul(w[:, j], rhs) / squares[j])[None, :]
    return x[:, 0] if b.ndim == 1 else x


def gram(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """xᵀy of stacks (n, R, p), (n, R, q) → (n, p, q), summed over R in order."""
    out = np.zeros((x.shape[0], x.shape[2], y.shape[2]))
    for r in range(x.shape[1]):
        out += x[:, r, :, None] * y[:, r, None, :]
    return out


def cholesky_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x of a x = b for stacks of symmetric positive definite a (n, m, m), b (n, m, c): by
    Cholesky, operation for operation as fieldbus.c's cholesky_solve."""
    m = a.shape[1]
    low = np.zeros_like(a)
    for j in range(m):
        d = a[:, j, j].copy()
        for k in range(j):
            d = d - low[:, j, k] * low[:, j, k]
        low[:, j, j] = np.sqrt(d)
        for i in range(j + 1, m):
            s = a[:, i, j].copy()
            for k in range(j):
                s = s - low[:, i, k] * low[:, j, k]
            low[:, i, j] = s / low[:, j, j]
    x = b.copy()
    for i in range(m):  # L y = b
        s = x[:, i].copy()
        for k in range(i):
            s = s - low[:, i, k, None] * x[:, k]
        x[:, i] = s / low[:, i, i, None]
    for i in reversed(range(m)):  # Lᵀ x = y
        s = x[:, i].copy()
        for k in range(i + 1, m):
            s = s - low[:, k, i, None] * x[:, k]
        x[:, i] = s / low[:, i, i, None]
    return x
