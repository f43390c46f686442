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

import jax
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


# ---- thin SVD of a tall matrix with few columns -----------------------------------------------
# ``jnp.linalg.svd`` of a (T, 3) or (T, 6) matrix is, on a GPU, one cuSOLVER ``gesvd`` call per
# matrix (the batched Jacobi solver takes only matrices up to 32 × 32): under ``vmap`` over
# thousands of worlds a host-side loop of thousands of library calls. Below, the same
# factorisation in branch-free array arithmetic that vmaps into a few fused kernels: Householder
# QR of the tall matrix (m reflections), then one-sided (Hestenes) Jacobi on the m × m triangle,
# a fixed number of cyclic sweeps (Golub & Van Loan, 4th ed., Alg. 5.2.1 and Sec. 8.6.3). Both
# are backward stable, so the singular values come out to about float32 ε·σ_max, as LAPACK's.


def _colsum(X: jnp.ndarray) -> jnp.ndarray:
    return jnp.sum(X, axis=0)


def thin_svd(A: jnp.ndarray, sweeps: int | None = None):
    """A (n, m), m small and static -> (U (n, m), s (m,) descending, Vh (m, m)), A = U diag(s) Vh,
    as ``jnp.linalg.svd(A, full_matrices=False)`` (singular vectors up to sign).

    n < m is allowed (zero rows are appended internally and U is cut back to n rows; s then has
    m − n exact zeros at the end). ``sweeps`` (default 6 for m ≤ 3, else 10) cyclic Jacobi sweeps;
    convergence is quadratic, so these are several more than float32 needs. A zero column gives
    a zero singular value and a zero column of U. Non-finite input gives non-finite output.
    """
    n0, m = A.shape
    if n0 < m:
        A = jnp.concatenate([A, jnp.zeros((m - n0, m), A.dtype)])
    n = A.shape[0]
    sweeps = (6 if m <= 3 else 10) if sweeps is None else sweeps
    rows = jnp.arange(n)
    R = A
    reflectors = []
    for j in range(m):  # Householder: zero column j below the diagonal
        x = jnp.where(rows >= j, R[:, j], 0.0)
        norm_x = jnp.sqrt(jnp.sum(x * x))
        alpha = jnp.where(x[j] < 0, norm_x, -norm_x)  # v = x − α e_j without cancellation
        v = x - alpha * (rows == j)
        vv = jnp.sum(v * v)
        beta = jnp.where(vv > 0, 2.0 / jnp.where(vv > 0, vv, 1.0), 0.0)
        R = R - (beta * v)[:, None] * _colsum(v[:, None] * R)[None, :]
        reflectors.append((v, beta))
    # columns of the triangle (exact zeros below the diagonal) and of V = I, as rows of (m, m)
    Bt = jnp.stack([jnp.where(jnp.arange(m) <= j, R[:m, j], 0.0) for j in range(m)])
    Vt = jnp.eye(m, dtype=A.dtype)

    def sweep(_, BV):  # one cyclic sweep: rotate every column pair until they are orthogonal
        B, V = list(BV[0]), list(BV[1])
        for p in range(m):
            for q in range(p + 1, m):
                a, b = jnp.sum(B[p] * B[p]), jnp.sum(B[q] * B[q])
                g = jnp.sum(B[p] * B[q])
                rot = jnp.abs(g) > 1e-30
                zeta = jnp.clip((b - a) / (2.0 * jnp.where(rot, g, 1.0)), -1e18, 1e18)
                t = jnp.where(zeta >= 0, 1.0, -1.0) / (jnp.abs(zeta) + jnp.sqrt(1.0 + zeta * zeta))
                t = jnp.where(rot, t, 0.0)
                c = 1.0 / jnp.sqrt(1.0 + t * t)
                s = c * t
                B[p], B[q] = c * B[p] - s * B[q], s * B[p] + c * B[q]
                V[p], V[q] = c * V[p] - s * V[q], s * V[p] + c * V[q]
        return jnp.stack(B), jnp.stack(V)

    # A loop of static trip count (a scan): one copy of the sweep in the program.
    Bt, Vt = jax.lax.fori_loop(0, sweeps, sweep, (Bt, Vt))
    B = list(Bt)
    V = list(Vt)
    sv = jnp.stack([jnp.sqrt(jnp.sum(b * b)) for b in B])  # (m,)
    # Descending order without a sort: each column's rank among the others (ties by index).
    idx = jnp.arange(m)
    tie = (sv[None, :] == sv[:, None]) & (idx[None, :] < idx[:, None])
    before = (sv[None, :] > sv[:, None]) | tie
    rank = jnp.sum(before, axis=1)  # (m,): the position of column i in the sorted order
    perm = (rank[:, None] == idx[None, :]).astype(A.dtype)  # perm[i, r] = 1 where i goes to r
    s_sorted = _colsum(perm * sv[:, None])
    if n0 < m:  # rank ≤ n0: the last m − n0 values are rounding residue, stated as exact zeros
        s_sorted = jnp.where(idx < n0, s_sorted, 0.0)
    Vm = jnp.stack(V, axis=1)  # (m, m), columns = right singular vectors
    Um = jnp.stack([b / jnp.where(sv[i] > 0, sv[i], 1.0) for i, b in enumerate(B)], axis=1)
    V_sorted = jnp.sum(Vm[:, :, None] * perm[None, :, :], axis=1)
    Um_sorted = jnp.sum(Um[:, :, None] * perm[None, :, :], axis=1)
    U = jnp.concatenate([Um_sorted, jnp.zeros((n - m, m), A.dtype)])  # Q applied below
    for v, beta in reversed(reflectors):
        U = U - (beta * v)[:, None] * _colsum(v[:, None] * U)[None, :]
    return U[:n0], s_sorted, V_sorted.T


def lstsq(A: jnp.ndarray, B: jnp.ndarray, rcond: float | None = None) -> jnp.ndarray:
    """Minimum-norm least-squares X (m, k) of A (n, m) X ≈ B (n, k) through ``thin_svd``, with
    ``jnp.linalg.lstsq``'s cut-off: singular values ≤ rcond · σ_max count as zero (default
    rcond = float ε · max(n, m))."""
    n, m = A.shape
    if rcond is None:
        rcond = float(jnp.finfo(A.dtype).eps) * max(n, m)
    U, s, Vh = thin_svd(A)
    keep = s > rcond * s[0]
    inv = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0)
    UtB = jnp.sum(U[:, :, None] * B[:, None, :], axis=0)  # (m, k)
    return jnp.sum(Vh[:, :, None] * (inv[:, None] * UtB)[:, None, :], axis=0)
