"""Hypothesis strategies of the fuzz suite: padded point sets with a valid mask, poison for the
invalid slots, scene scales, rotations, and float64 helpers to judge the results.

Every array drawn here has a fixed shape (point sets padded to ``N_POINTS`` rows), so each
jitted entry point compiles once per test. Hypothesis chooses the structure of an example (the
kind of degeneracy, how many rows are valid and where, the scene scale, the rotation angle,
the poison values); NumPy fills in the coordinates from a Hypothesis-drawn seed, which keeps
generation cheap (one draw per example instead of ~200 floats) while every structural choice
still shrinks.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation as SciRot

# float32 unit roundoff (2⁻²⁴): the tolerances below are small multiples of EPS32 times the
# magnitude that the float32 inputs carry.
EPS32 = float(np.finfo(np.float32).eps) / 2
N_POINTS = 32  # rows of every padded point set
SCALE_MIN_M, SCALE_MAX_M = 1e-4, 1e4

# Shared settings: no deadline (the first example of a test pays the jit compilation),
# derandomized (reproducible in CI), no example database (nothing written to the checkout).
FUZZ = dict(
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


def fuzz_settings(max_examples: int) -> settings:
    """The suite's settings with ``max_examples`` examples."""
    return settings(max_examples=max_examples, **FUZZ)


seeds = st.integers(0, 2**32 - 1)

# Scene scale, metres: the decade ends themselves plus log-uniform values between them.
scales = st.one_of(
    st.sampled_from([SCALE_MIN_M, 1.0, SCALE_MAX_M]),
    st.floats(np.log10(SCALE_MIN_M), np.log10(SCALE_MAX_M)).map(lambda e: float(10.0**e)),
)

# Rotation angles, radians, with the solvers' special cases (identity, half turn) explicitly.
angles = st.one_of(st.sampled_from([0.0, np.pi]), st.floats(0.0, np.pi))

# What an invalid slot may hold: the usual poison, the float32 extremes, and any float32.
POISON = (np.nan, np.inf, -np.inf, 1e30, -1e30, float(np.finfo(np.float32).max), 0.0)
poison_values = st.lists(
    st.one_of(st.sampled_from(POISON), st.floats(width=32)), min_size=1, max_size=6
)
# Weights that must count as "unused" (kabsch: not > 0 or not finite).
BAD_WEIGHTS = (0.0, -0.0, -1.0, -np.inf, np.inf, np.nan)


def fill_rows(x: np.ndarray, rows: np.ndarray, values: list[float], seed: int) -> np.ndarray:
    """Copy of x (N, ...) whose ``rows`` (N,) bool hold ``values`` chosen cell by cell."""
    out = np.array(x, copy=True)
    rng = np.random.default_rng(seed)
    cells = out[rows]
    pick = rng.integers(0, len(values), size=cells.shape)
    out[rows] = np.asarray(values, np.float64)[pick].astype(out.dtype)
    return out


def random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def rotation_about(angle: float, rng: np.random.Generator) -> np.ndarray:
    """(3, 3) float64 rotation by ``angle`` radians about a random axis."""
    return SciRot.from_rotvec(angle * random_unit(rng)).as_matrix()


def rotation_error_rad(R_a, R_b) -> float:
    """Geodesic angle between two rotations (float64), radians."""
    R = np.asarray(R_a, np.float64).T @ np.asarray(R_b, np.float64)
    return float(np.linalg.norm(SciRot.from_matrix(R).as_rotvec()))


def orthonormality_error(R) -> float:
    """max |RᵀR − I| + |det R − 1| in float64."""
    R = np.asarray(R, np.float64)
    return float(np.abs(R.T @ R - np.eye(3)).max() + abs(np.linalg.det(R) - 1.0))


def spread_ratio(X: np.ndarray) -> float:
    """σ₂/σ₁ of the centred rows of X (k, 3) in float64; 0 for fewer than 2 distinct rows."""
    X = np.asarray(X, np.float64)
    if len(X) < 2:
        return 0.0
    sv = np.linalg.svd(X - X.mean(0), compute_uv=False)
    return float(sv[1] / sv[0]) if sv[0] > 0 else 0.0


def all_finite(tree) -> bool:
    """Every leaf of a pytree (jax arrays, NumPy arrays, scalars) is finite."""
    return all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(tree))


def assert_trees_equal(a, b) -> None:
    """Bitwise equality of two pytrees (NaN == NaN)."""
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# ---- point sets -------------------------------------------------------------------------

# Kinds with a unique rigid fit, and kinds that have none (ok must be False).
GOOD_KINDS = ("generic", "planar", "duplicated")
DEGENERATE_KINDS = ("coincident", "collinear", "few", "two_distinct")


@dataclasses.dataclass(frozen=True)
class PointSet:
    """One correspondence problem padded to N_POINTS rows; Q = s R P + t on inlier rows.

    Attributes:
        P, Q: (N, 3) float32, metres; invalid rows are 0 (poison them with ``fill_rows``).
        valid: (N,) bool. weights: (N,) float32, > 0 on valid rows, 0 elsewhere.
        outlier: (N,) bool, valid rows whose Q was displaced by ≥ 0.3·scale.
        R: (3, 3), t: (3,) metres, s: true similarity (float64; s = 1 unless asked).
        scale: scene size, metres. kind: one of GOOD_KINDS + DEGENERATE_KINDS.
    """

    P: np.ndarray
    Q: np.ndarray
    valid: np.ndarray
    weights: np.ndarray
    outlier: np.ndarray
    R: np.ndarray
    t: np.ndarray
    s: float
    scale: float
    kind: str

    @property
    def degenerate(self) -> bool:
        return self.kind in DEGENERATE_KINDS

    @property
    def inlier(self) -> np.ndarray:
        return self.valid & ~self.outlier

    @property
    def extent(self) -> float:
        """Largest |coordinate| of the used rows (≥ scale), metres: float32 rounds at
        EPS32 × this, so absolute tolerances are multiples of it."""
        used = np.concatenate([self.P[self.valid], self.Q[self.valid]])
        return max(float(np.abs(used).max()) if used.size else 0.0, self.scale)

    def inlier_spread(self) -> float:
        return spread_ratio(self.P[self.inlier])


def _shape(kind: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) float64 unit-size point pattern of the given kind (before scale and offset)."""
    if kind in ("generic", "few"):
        return rng.uniform(-0.5, 0.5, size=(n, 3))
    if kind == "planar":
        X = rng.uniform(-0.5, 0.5, size=(n, 3))
        X[:, 2] = 0.0
        return X @ rotation_about(rng.uniform(0, np.pi), rng).T
    if kind == "coincident":
        return np.zeros((n, 3))
    if kind == "collinear":
        return np.outer(rng.uniform(-0.5, 0.5, size=n), random_unit(rng))
    distinct = 2 if kind == "two_distinct" else int(rng.integers(3, min(n, 6) + 1))
    base = rng.uniform(-0.5, 0.5, size=(distinct, 3))
    pick = np.concatenate([np.arange(distinct), rng.integers(0, distinct, size=n - distinct)])
    return base[rng.permutation(pick)]


@st.composite
def point_sets(
    draw,
    kinds: tuple[str, ...] = GOOD_KINDS + DEGENERATE_KINDS,
    *,
    with_scale: bool = False,
    max_outlier_ratio: float = 0.0,
    in_front: bool = False,
    random_weights: bool = False,
) -> PointSet:
    """A PointSet of one of ``kinds`` at a drawn scale.

    with_scale: draw s ∈ [0.5, 2] (else s = 1). max_outlier_ratio: displace up to this
    fraction of the valid rows of non-degenerate kinds. in_front: points at depth 1…2 × scale
    in front of a camera at the origin (else centred within ±2 × scale of the origin).
    random_weights: valid rows get weights in [0.2, 5] (else 1).
    """
    kind = draw(st.sampled_from(kinds))
    n_valid = draw(st.integers(0, 2) if kind == "few" else st.integers(3, N_POINTS))
    scale = draw(scales)
    angle = draw(angles)
    rng = np.random.default_rng(draw(seeds))

    valid = np.zeros(N_POINTS, bool)
    valid[rng.permutation(N_POINTS)[:n_valid]] = True
    offset = (
        np.array([0.0, 0.0, 1.5]) + rng.uniform(-0.25, 0.25, size=3)
        if in_front
        else rng.uniform(-2.0, 2.0, size=3)
    )
    P = np.zeros((N_POINTS, 3))
    P[valid] = scale * (_shape(kind, n_valid, rng) + offset)
    R = rotation_about(angle, rng)
    t = 0.3 * scale * rng.normal(size=3)
    s = float(rng.uniform(0.5, 2.0)) if with_scale else 1.0
    Q = np.where(valid[:, None], s * P @ R.T + t, 0.0)

    outlier = np.zeros(N_POINTS, bool)
    if max_outlier_ratio > 0 and kind in GOOD_KINDS:
        ratio = draw(st.floats(0.0, max_outlier_ratio))
        idx = np.flatnonzero(valid)
        out_idx = rng.permutation(idx)[: int(np.floor(ratio * len(idx)))]
        outlier[out_idx] = True
        shift = rng.normal(size=(len(out_idx), 3))
        shift /= np.linalg.norm(shift, axis=1, keepdims=True)
        Q[out_idx] += scale * rng.uniform(0.3, 1.0, size=(len(out_idx), 1)) * shift

    weights = np.where(valid, rng.uniform(0.2, 5.0, N_POINTS) if random_weights else 1.0, 0.0)
    return PointSet(
        P=P.astype(np.float32),
        Q=Q.astype(np.float32),
        valid=valid,
        weights=weights.astype(np.float32),
        outlier=outlier,
        R=R,
        t=t,
        s=s,
        scale=scale,
        kind=kind,
    )


# ---- pose sequences (configuration-space discovery) ---------------------------------------

# (translation rank, rotation rank) of each kind, in the raw translation space; None: drawn.
SEQUENCE_KINDS = {
    "identity": (0, 0),  # every pose is exactly the identity
    "still": (0, 0),  # one constant pose away from the reference
    "line": (1, 0),
    "planar": (2, 1),
    "gantry": (3, 0),
    "rotation_only": (0, None),
    "full": (3, 3),
}


ROT_AMPLITUDES = st.floats(0.05, 1.0)  # radians


@dataclasses.dataclass(frozen=True)
class PoseSequence:
    """T relative poses whose centred translations / axis-angle vectors have exact ranks.

    Attributes:
        R: (T, 3, 3) float32. t: (T, 3) float32, metres. valid: (T,) bool.
        rotvec: (T, 3) float64, the axis-angle vectors (|r| < π, so log(R) = r).
        ref_centroid: (3,) float32, metres. scale: translation amplitude, metres.
        rot_amp: rotation amplitude, radians. k_t, k_r: true ranks. kind: a SEQUENCE_KINDS key.
    """

    R: np.ndarray
    t: np.ndarray
    valid: np.ndarray
    rotvec: np.ndarray
    ref_centroid: np.ndarray
    scale: float
    rot_amp: float
    k_t: int
    k_r: int
    kind: str


def _directions(k: int, rng: np.random.Generator, n: int = 3) -> np.ndarray:
    """(n, k) orthonormal random directions."""
    Qm, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return Qm[:, :k]


@st.composite
def pose_sequences(
    draw,
    n_frames: int,
    *,
    scale_strategy=scales,
    min_valid: int = 0,
    rot_amp=ROT_AMPLITUDES,
) -> PoseSequence:
    """A PoseSequence of ``n_frames`` frames: ``t = c·scale + C_t E_tᵀ`` and
    ``r = r0 + C_r E_rᵀ`` with C uniform in [−1, 1] (× scale, × amplitude)."""
    kind = draw(st.sampled_from(sorted(SEQUENCE_KINDS)))
    k_t, k_r = SEQUENCE_KINDS[kind]
    if k_r is None:
        k_r = draw(st.integers(1, 3))
    scale = draw(scale_strategy)
    amp = draw(rot_amp)
    n_valid = draw(st.integers(min(min_valid, n_frames), n_frames))
    rng = np.random.default_rng(draw(seeds))

    T = n_frames
    t = scale * rng.uniform(-1.0, 1.0, size=(T, k_t)) @ _directions(k_t, rng).T
    # |r| ≤ 0.5 + √3 · amp/√3 < π: log(exp(r)) = r, so the rotation rank is exactly k_r.
    r = (amp / np.sqrt(3.0)) * rng.uniform(-1.0, 1.0, size=(T, k_r)) @ _directions(k_r, rng).T
    if kind != "identity":
        t = t + scale * rng.uniform(-1.0, 1.0, size=3)
        r = r + rng.uniform(-0.5, 0.5, size=3) / np.sqrt(3.0)
    R = SciRot.from_rotvec(r).as_matrix() if kind != "identity" else np.tile(np.eye(3), (T, 1, 1))
    valid = np.zeros(T, bool)
    valid[rng.permutation(T)[:n_valid]] = True
    return PoseSequence(
        R=R.astype(np.float32),
        t=t.astype(np.float32),
        valid=valid,
        rotvec=r,
        ref_centroid=(scale * rng.uniform(-1.0, 1.0, size=3)).astype(np.float32),
        scale=scale,
        rot_amp=amp,
        k_t=k_t,
        k_r=k_r,
        kind=kind,
    )


# ---- command sequences (input-map fitting) -------------------------------------------------

# Rank of the (T, 3) command matrix of each kind (before the valid mask).
COMMAND_KINDS = {
    "generic": 3,
    "zero": 0,
    "zero_column": 2,
    "rank_one": 1,
    "dependent": 2,  # u_2 = α u_0 + β u_1
    "constant": 1,  # the same command at every step
}


@dataclasses.dataclass(frozen=True)
class CommandSequence:
    """Inputs u (T, m) and the noise-free configurations q (T+1, d) of q_{k+1} = q_k + dt M u_k.

    Attributes:
        q: (T+1, d) float32. u: (T, m) float32. valid: (T,) bool steps.
        M: (d, m) float64 true map. dt: seconds. rank: rank of u over all steps.
        kind: a COMMAND_KINDS key. u_scale, m_scale: magnitudes of u and M.
    """

    q: np.ndarray
    u: np.ndarray
    valid: np.ndarray
    M: np.ndarray
    dt: float
    rank: int
    kind: str
    u_scale: float
    m_scale: float


_magnitudes = st.floats(-4.0, 4.0).map(lambda e: float(10.0**e))


@st.composite
def command_sequences(draw, n_steps: int, dim: int = 3) -> CommandSequence:
    """A CommandSequence of ``n_steps`` steps with d = m = ``dim``; u and M of magnitudes in
    1e-4 … 1e4, dt in 1e-3 … 10 s; some steps may be invalid."""
    # Half the examples rich (the only kind that can be ok), half from every kind.
    kind = draw(st.one_of(st.just("generic"), st.sampled_from(sorted(COMMAND_KINDS))))
    u_scale, m_scale = draw(_magnitudes), draw(_magnitudes)
    dt = float(10.0 ** draw(st.floats(-3.0, 1.0)))
    all_valid = draw(st.booleans())
    n_valid = n_steps if all_valid else draw(st.integers(0, n_steps))
    rng = np.random.default_rng(draw(seeds))

    base = rng.normal(size=(n_steps, dim))
    if kind == "zero":
        base[:] = 0.0
    elif kind == "zero_column":
        base[:, rng.integers(dim)] = 0.0
    elif kind == "rank_one":
        base = np.outer(rng.normal(size=n_steps), rng.normal(size=dim))
    elif kind == "dependent":
        a, b = rng.uniform(0.1, 2.0, size=2) * rng.choice([-1.0, 1.0], size=2)
        base[:, 2] = a * base[:, 0] + b * base[:, 1]
    elif kind == "constant":
        base[:] = rng.normal(size=dim)
    u = u_scale * base
    # A well-conditioned M (singular values in [0.5, 2]) times its magnitude.
    M = m_scale * (_directions(dim, rng, dim) @ np.diag(rng.uniform(0.5, 2.0, dim)))
    M = M @ _directions(dim, rng, dim).T
    q = np.zeros((n_steps + 1, dim))
    q[0] = m_scale * u_scale * dt * rng.normal(size=dim)
    q[1:] = q[0] + np.cumsum(dt * u @ M.T, axis=0)
    valid = np.zeros(n_steps, bool)
    valid[rng.permutation(n_steps)[:n_valid]] = True
    return CommandSequence(
        q=q.astype(np.float32),
        u=u.astype(np.float32),
        valid=valid,
        M=M,
        dt=dt,
        rank=COMMAND_KINDS[kind],
        kind=kind,
        u_scale=u_scale,
        m_scale=m_scale,
    )


def unused_frames(valid_steps: np.ndarray) -> np.ndarray:
    """(T,) valid steps -> (T+1,) bool: samples q_k that no valid step touches."""
    touched = np.zeros(len(valid_steps) + 1, bool)
    touched[:-1] |= valid_steps
    touched[1:] |= valid_steps
    return ~touched
