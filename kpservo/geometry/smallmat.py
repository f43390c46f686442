"""Small dense linear algebra written out as scalar multiply-adds: products, an SPD solve and the
eigenvalues of a symmetric 3×3.

Why: under ``vmap`` over thousands of worlds a 3×3 ``@`` becomes a batched GEMM (its own kernel,
TF32 on GPU unless spelled HIGHEST) and ``jnp.linalg.solve``/``eigvalsh`` become cuSOLVER or
cuBLAS calls (batched LU, triangular solves, pivot permutations: several kernels each). Written
out entry by entry, the same arithmetic is elementwise, exact float32, and XLA fuses it into
whatever surrounds it. Every function takes one instance; leading axes broadcast (``matmul`` and
``matvec``) or vmap at the call site.
"""

from __future__ import annotations

import math

import jax.numpy as jnp


def matmul(A: jnp.ndarray, B: jnp.ndarray) -> jnp.ndarray:
    """A (..., m, k) @ B (..., k, n) for small k, as k broadcast multiply-adds: exact float32
    (no TF32 dot on GPU) and elementwise, so XLA fuses it instead of launching a tiny GEMM."""
    out = A[..., :, 0, None] * B[..., None, 0, :]
    for k in range(1, A.shape[-1]):
        out = out + A[..., :, k, None] * B[..., None, k, :]
    return out


def matvec(A: jnp.ndarray, x: jnp.ndarray) -> jnp.ndarray:
    """A (..., m, k) @ x (..., k) as k multiply-adds (see ``matmul``)."""
    out = A[..., :, 0] * x[..., None, 0]
    for k in range(1, A.shape[-1]):
        out = out + A[..., :, k] * x[..., None, k]
    return out


def rows_times(P: jnp.ndarray, R: jnp.ndarray) -> jnp.ndarray:
    """Row-wise ``R p`` for points P (N, 3) and R (3, 3): ``P @ R.T`` as multiply-adds."""
    return P[:, 0:1] * R[:, 0] + P[:, 1:2] * R[:, 1] + P[:, 2:3] * R[:, 2]


def spd_solve(M: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """x with M x = b for a symmetric positive definite M (n, n), b (n,), by an unrolled LDLᵀ
    factorisation (no square roots, no pivoting; only M's lower triangle is read).

    Branch-free: a pivot that is not positive (M not numerically SPD) makes the result
    non-finite, which callers test for. n is static (6 for the pose normal equations: 21
    unique entries, about 120 multiply-adds for the factor and 70 for the solves).
    (Golub & Van Loan, Matrix Computations, 4th ed., Alg. 4.1.2.)
    """
    n = M.shape[0]
    assert M.shape == (n, n) and b.shape == (n,), (M.shape, b.shape)
    L = [[None] * n for _ in range(n)]
    d = [None] * n
    for j in range(n):
        acc = M[j, j]
        for k in range(j):
            acc = acc - L[j][k] * L[j][k] * d[k]
        # A non-positive pivot would divide into a wrong but finite answer: make it NaN.
        d[j] = jnp.where(acc > 0, acc, jnp.nan)
        for i in range(j + 1, n):
            acc = M[i, j]
            for k in range(j):
                acc = acc - L[i][k] * L[j][k] * d[k]
            L[i][j] = acc / d[j]
    y = [None] * n  # L y = b
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc = acc - L[i][k] * y[k]
        y[i] = acc
    x = [None] * n  # D Lᵀ x = y
    for i in reversed(range(n)):
        acc = y[i] / d[i]
        for k in range(i + 1, n):
            acc = acc - L[k][i] * x[k]
        x[i] = acc
    return jnp.stack(x)


def sym3_eigvalsh(C: jnp.ndarray) -> jnp.ndarray:
    """Eigenvalues (3,) ascending of a symmetric 3×3 C, in closed form (the trigonometric
    solution of the characteristic cubic: O. K. Smith, "Eigenvalues of a symmetric 3 × 3
    matrix", CACM 4(4), 1961). A simple eigenvalue comes out to about float32 ε·‖C‖; a repeated
    pair to only about √ε·‖C‖ (the arccos is ill-conditioned there): so for "how much spread
    is left beside the largest" use trace − λ_max, which is exact to ~ε·‖C‖ when λ_max is
    simple, rather than the middle value.
    """
    assert C.shape == (3, 3), C.shape
    a, b, c = C[0, 0], C[1, 1], C[2, 2]
    d, e, f = C[0, 1], C[0, 2], C[1, 2]
    q = (a + b + c) / 3.0
    off = d * d + e * e + f * f
    p2 = ((a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2.0 * off) / 6.0
    has = p2 > 0
    p = jnp.sqrt(jnp.where(has, p2, 1.0))
    ba, bb, bc = (a - q) / p, (b - q) / p, (c - q) / p
    bd, be, bf = d / p, e / p, f / p
    det_b = ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be)
    phi = jnp.arccos(jnp.clip(det_b / 2.0, -1.0, 1.0)) / 3.0
    hi = jnp.where(has, q + 2.0 * p * jnp.cos(phi), q)
    lo = jnp.where(has, q + 2.0 * p * jnp.cos(phi + 2.0 * math.pi / 3.0), q)
    mid = 3.0 * q - hi - lo
    return jnp.stack([lo, mid, hi])
