"""Discovery of the effective configuration space from a sequence of relative poses.

Paper Section II-A: PCA (by SVD) of the 3×T matrix of translations and of the 3×T matrix of
axis-angle vectors ``r_k = so3.log(R_k)``; the number of significant singular values gives
``d_t`` and ``d_r``; the configuration is ``q = [U_dtᵀ t; U_drᵀ r]`` (the paper's ``f``).

Three departures from the paper's bare recipe, each switchable:

* **Centring** (the paper's remedy for a constant offset): the SVD is taken of the samples
  minus their mean, so a body resting away from the reference pose is not counted as one DoF.
  The map ``f`` itself stays linear (``q_t = U_tᵀ τ``, no offset), so ``q = 0`` is the
  reference pose; the mean's component orthogonal to the active axes is kept (``origin_t``,
  ``origin_r``) only so that ``to_pose`` lands on the identified affine subspace.
* **Pivot compensation** (default): the KU translation of a body turning about a point ``c`` is
  ``t_k = c − R_k c + s_k``; rotation leaks into translation and the input map ``q̇ = M u`` is
  not constant. We use the displacement of one material point ``p*`` instead,
  ``τ_k = R_k p* + t_k − p* = t_k + (R_k − I) p*``, with ``p*`` the point that moves least
  (least squares, regularised toward the reference keypoint centroid along directions that
  the rotations leave unobservable, e.g. along the normal of a plane of rotation).
  ``translation_origin="raw"`` keeps the paper's ``τ_k = t_k``.
* **Rank decision with a noise floor**, see ``_rank`` below.

Everything is fixed-shape (3×3 axes plus masks; ``q`` is (6,) with zeros where inactive), so
``discover_config_space`` can be jitted and vmapped across worlds that find different d.
"""

from __future__ import annotations

from functools import partial
from typing import Literal

import jax
import jax.numpy as jnp

from kpservo._struct import pytree_dataclass, static_field
from kpservo.geometry import Pose, so3
from kpservo.geometry.smallmat import matvec, spd_solve, thin_svd

# Noise floors: the RMS amplitude of the centred samples along one principal direction below
# which it counts as noise. Translation 5 mm: between KU pose noise (≈ 1 mm per axis on
# synthetic planes, scripts/bench_geometry.py) and the smallest motion that must be found (2 cm
# RMS), ~4× margin either side. Rotation, core default 0.57° (0.1° pose noise, 3° motion: the
# same margins).
DEFAULT_NOISE_FLOOR_T_M = 5e-3
DEFAULT_NOISE_FLOOR_R_RAD = 1e-2  # 0.57°
# Rotation floor of identification from TRACKED keypoints, the same at pixel level
# (pipeline.identification) and keypoint level (the batch engine): on tilted planes the
# out-of-plane tilt of per-frame poses from 2 % depth noise reaches 0.6° RMS, which the 0.57°
# floor counts as motion; 3° RMS of real motion is still found.
TRACKED_NOISE_FLOOR_R_RAD = 2e-2  # 1.15°
# The paper's rank threshold: σ_d / σ_{d+1} ≥ 10 (Section III-B).
DEFAULT_RATIO_THRESHOLD = 10.0
# With the commands known (``inputs=``), a direction is motion only if they explain at least this
# share (R²) of its per-step increments. Pose noise is not driven by the inputs: its increments
# give R² ≈ m/T (0.03 for 3 inputs over 120 steps); a driven direction gives R² ≈ 1 − 2σ²/(2σ² +
# step²) (0.97–1.0 on the T-shape, where stereo tilt noise of 1.6–2° RMS rose above the floor
# and read as motion; its R² was 0.000–0.003).
DEFAULT_MIN_EXPLAINED = 0.1

# Slots of the fixed-shape configuration q = [q_t; q_r] (6,): the three translation
# coordinates first, then the three rotation coordinates (inactive entries 0).
CONFIG_DIM = 6
TRANS_SLOTS = slice(0, 3)
ROT_SLOTS = slice(3, 6)

TranslationOrigin = Literal["pivot", "raw"]
PivotCriterion = Literal["increment", "displacement"]


@pytree_dataclass
class ConfigSpace:
    """An identified configuration space (fixed shape; a discovered dimension is a mask).

    Configuration ``q = [q_t; q_r]`` (6,): ``q_t = axes_tᵀ τ`` (metres), ``q_r = axes_rᵀ r``
    (radians), entries of inactive directions are 0. ``τ = t + (R − I) pivot`` is the
    displacement of the material point at ``pivot`` (raw KU translation when pivot = 0).

    Attributes:
        axes_t: (3, 3) principal translation directions as columns, by decreasing σ.
        axes_r: (3, 3) principal axis-angle directions as columns, by decreasing σ.
        mask_t: (3,) bool, active translation directions (a prefix: [True]*d_t + [False]*…).
        mask_r: (3,) bool, active rotation directions (a prefix).
        singular_values_t: (3,) singular values of the centred 3×T translation matrix, metres.
        singular_values_r: (3,) same for the axis-angle matrix, radians.
        rms_t: (3,) RMS amplitude along each translation direction, ``σ/√T``, metres.
        rms_r: (3,) RMS amplitude along each rotation direction, radians.
        pivot: (3,) camera-frame point (reference pose) whose displacement is ``τ``, metres;
            zeros for ``translation_origin="raw"``.
        mean_t: (3,) mean of ``τ_k`` over the sequence (0 when not centred), metres.
        mean_r: (3,) mean of ``r_k`` over the sequence (0 when not centred), radians.
        origin_t: (3,) component of ``mean_t`` orthogonal to the active translation axes:
            ``to_pose`` puts ``τ = origin_t + axes_t q_t``, metres.
        origin_r: (3,) same for rotations, radians.
        translation_origin: "pivot" or "raw" (static).
    """

    axes_t: jnp.ndarray
    axes_r: jnp.ndarray
    mask_t: jnp.ndarray
    mask_r: jnp.ndarray
    singular_values_t: jnp.ndarray
    singular_values_r: jnp.ndarray
    rms_t: jnp.ndarray
    rms_r: jnp.ndarray
    pivot: jnp.ndarray
    mean_t: jnp.ndarray
    mean_r: jnp.ndarray
    origin_t: jnp.ndarray
    origin_r: jnp.ndarray
    translation_origin: str = static_field(default="pivot")

    # ---- the paper's f and its way back (single instance; vmap for sequences) ----------

    @property
    def mask(self) -> jnp.ndarray:
        """(6,) bool, active entries of ``q = [q_t; q_r]``."""
        return jnp.concatenate([self.mask_t, self.mask_r])

    def displacement(self, R: jnp.ndarray, t: jnp.ndarray) -> jnp.ndarray:
        """``τ = t + (R − I) pivot``: R (3, 3), t (3,) metres -> (3,) metres."""
        assert R.shape == (3, 3) and t.shape == (3,), (R.shape, t.shape)
        return t + matvec(R, self.pivot) - self.pivot

    def to_config(self, R: jnp.ndarray, t: jnp.ndarray) -> jnp.ndarray:
        """The paper's ``q = f(R, t)``. R: (3, 3), t: (3,) metres -> q (6,) = [q_t (m); q_r (rad)],
        zeros where inactive."""
        assert R.shape == (3, 3) and t.shape == (3,), (R.shape, t.shape)
        q_t = matvec(self.axes_t.T, self.displacement(R, t))
        q_r = matvec(self.axes_r.T, so3.log(R))
        return jnp.where(self.mask, jnp.concatenate([q_t, q_r]), 0.0)

    def to_configs(self, R: jnp.ndarray, t: jnp.ndarray) -> jnp.ndarray:
        """``to_config`` over a sequence. R: (T, 3, 3), t: (T, 3) -> (T, 6)."""
        assert R.ndim == 3 and R.shape[1:] == (3, 3) and t.shape == (R.shape[0], 3)
        return _to_configs(self, R, t)

    def to_pose(self, q: jnp.ndarray) -> Pose:
        """Way back, to draw goals: the pose on the identified subspace with configuration q.

        q: (6,) [q_t (m); q_r (rad)] (inactive entries ignored) -> Pose(R, t) such that
        ``to_config(*to_pose(q)) == q`` on the active entries.
        """
        assert q.shape == (CONFIG_DIM,), q.shape
        q = jnp.where(self.mask, q, 0.0)
        r = self.origin_r + self.axes_r @ q[ROT_SLOTS]
        R = so3.exp(r)
        tau = self.origin_t + self.axes_t @ q[TRANS_SLOTS]
        return Pose(R, tau - (R @ self.pivot - self.pivot))

    # ---- concrete view (outside jit only) ----------------------------------------------

    @property
    def d_t(self) -> int:
        """Number of translational DoF (Python int; not under jit)."""
        return int(jnp.sum(self.mask_t))

    @property
    def d_r(self) -> int:
        """Number of rotational DoF (Python int; not under jit)."""
        return int(jnp.sum(self.mask_r))

    @property
    def d(self) -> int:
        return self.d_t + self.d_r

    def concrete(self) -> tuple[jnp.ndarray, jnp.ndarray]:
        """The active axes: ((3, d_t), (3, d_r)), the paper's ``U_dt`` and ``U_dr``."""
        return self.axes_t[:, : self.d_t], self.axes_r[:, : self.d_r]

    def trim(self, q: jnp.ndarray) -> jnp.ndarray:
        """(..., 6) -> (..., d): keep the active entries ``[q_t[:d_t]; q_r[:d_r]]``."""
        if q.shape[-1] != 6:
            raise ValueError(f"trim expects q (..., 6), got {q.shape}")
        return jnp.concatenate([q[..., : self.d_t], q[..., 3 : 3 + self.d_r]], axis=-1)

    def pad(self, q_d: jnp.ndarray) -> jnp.ndarray:
        """(..., d) -> (..., 6): inverse of ``trim``, zeros where inactive."""
        d_t, d_r = self.d_t, self.d_r
        if q_d.shape[-1] != d_t + d_r:
            raise ValueError(f"pad expects q (..., {d_t + d_r}), got {q_d.shape}")
        lead = q_d.shape[:-1]
        zt = jnp.zeros(lead + (3 - d_t,), q_d.dtype)
        zr = jnp.zeros(lead + (3 - d_r,), q_d.dtype)
        return jnp.concatenate([q_d[..., :d_t], zt, q_d[..., d_t:], zr], axis=-1)


@jax.jit
def _to_configs(space: ConfigSpace, R: jnp.ndarray, t: jnp.ndarray) -> jnp.ndarray:
    return jax.vmap(space.to_config)(R, t)


# ---- discovery ------------------------------------------------------------------------


def _principal(X: jnp.ndarray, w: jnp.ndarray, centre: bool):
    """Weighted PCA of samples X (T, 3) with weights w (T,) in {0, 1}.

    Returns (axes (3, 3) columns by decreasing σ, σ (3,), rms (3,), mean (3,)).
    Column signs are fixed (largest-magnitude component positive) so results are repeatable.
    """
    n = jnp.maximum(jnp.sum(w), 1.0)
    mean = jnp.sum(w[:, None] * X, axis=0) / n
    mean = mean if centre else jnp.zeros_like(mean)
    Xc = (X - mean) * w[:, None]
    if Xc.shape[0] < 3:  # keep σ (3,) for T = 2: zero rows change no singular value
        Xc = jnp.concatenate([Xc, jnp.zeros((3 - Xc.shape[0], 3), Xc.dtype)])
    # The paper's SVD of the 3×T matrix, taken as (T, 3) so U's columns come out as Vᵀ's rows
    # (``thin_svd``: array arithmetic, not one library call per world under vmap on a GPU).
    _, sv, Vh = thin_svd(Xc)
    evecs = Vh.T
    idx = jnp.argmax(jnp.abs(evecs), axis=0)
    sign = jnp.where(evecs[idx, jnp.arange(3)] < 0.0, -1.0, 1.0)
    return evecs * sign, sv, sv / jnp.sqrt(n), mean


def _input_basis(U: jnp.ndarray) -> jnp.ndarray:
    """(K, m) weighted inputs -> (K, m) orthonormal basis of their column span, the columns of
    negligible singular value zeroed (rank-safe)."""
    Uq, s, _ = thin_svd(U)
    return Uq * (s > 1e-6 * jnp.max(s))


def _explained(dX: jnp.ndarray, ww: jnp.ndarray, u: jnp.ndarray, axes: jnp.ndarray) -> jnp.ndarray:
    """Share of each principal direction's per-step motion that the commands explain.

    dX: (T−1, 3) per-step increments, ww: (T−1,) weights of the steps, u: (T−1, m) commands
    (u_k between poses k and k+1), axes: (3, 3) directions as columns. Returns (3,) R² of the
    least-squares fit of dX · a_i on u_k (no intercept, as q̇ = M u has none), in [0, 1].
    """
    sw = jnp.sqrt(ww)[:, None]
    U = jnp.where(ww[:, None] > 0, u, 0.0) * sw  # where: unused steps' inputs may be NaN
    Y = jnp.where(ww[:, None] > 0, dX @ axes, 0.0) * sw
    Uq = _input_basis(U)
    res = Y - Uq @ (Uq.T @ Y)
    tot = jnp.sum(Y**2, axis=0)
    return jnp.where(tot > 0, 1.0 - jnp.sum(res**2, axis=0) / jnp.where(tot > 0, tot, 1.0), 0.0)


def _rank(
    sv: jnp.ndarray,
    rms: jnp.ndarray,
    ratio_threshold: float,
    floor: float,
    explained: jnp.ndarray | None = None,
    min_explained: float = 0.0,
) -> jnp.ndarray:
    """Number of active directions d ∈ {0, 1, 2, 3} from sorted σ (3,) and RMS amplitudes (3,).

    Rule (σ_4 := 0; "above the floor" means RMS amplitude σ_i/√T ≥ floor, a prefix 1..n):
      d = the largest i ≤ n with σ_i ≥ ratio_threshold · σ_{i+1}   (the last clear gap),
      or d = n when no direction above the floor has such a gap     (the floor is the gap).
    So a still body (nothing above the floor) gives 0; when all three are above the floor the
    gap after σ_3 is infinite and d = 3 (full 6-DoF gives (3, 3)); a direction that stands 10×
    above the noise in the next one is kept even if it is 10× below the previous one (planar
    30 cm × 2 cm motion with 1 mm noise gives 2); and a straight line with sideways drift above
    the floor but no 10× gap below it falls back to the first clear gap — the paper's
    σ_1/σ_2 ≥ 10 → rank 1 (Section III-B). With ``explained`` (R² of each direction's
    increments on the commands), "above the floor" also needs R² ≥ ``min_explained``, and stops
    at the first direction that fails (the prefix rule).
    """
    above = rms >= floor
    if explained is not None:
        above = jnp.cumprod(above & (explained >= min_explained)).astype(bool)
    nxt = jnp.concatenate([sv[1:], jnp.zeros(1, sv.dtype)])
    gap = above & (sv >= ratio_threshold * nxt)
    idx = jnp.arange(1, 4)
    n_above = jnp.sum(above)
    d_gap = jnp.max(jnp.where(gap, idx, 0))
    return jnp.where(jnp.any(gap), d_gap, n_above)


def _solve_pivot(R, t, w, ref_centroid, criterion, reg_rel, reg_abs, inputs=None):
    """p* = argmin_p Σ_k w_k ‖e_k(p)‖² + λ ‖p − c_ref‖² (linear least squares in p).

    criterion "displacement" (the direct formula): e_k = τ_k(p) = t_k + (R_k − I) p.
    criterion "increment": e_k = τ_{k+1} − τ_k = (t_{k+1} − t_k) + (R_{k+1} − R_k) p, the per-step
    motion of the point. With a random exploration policy positions are random walks, and two
    independent random walks are correlated over a finite sequence (spurious regression): the
    displacement criterion drags p* toward the translations by an amount that does not shrink
    with T (median 17 cm in-plane on the planar test case, T = 120), while increments of
    independent inputs are nearly uncorrelated and the bias falls as 1/√T (≈ 2 cm there).
    With ``inputs`` (T−1, m) (u_k acting between poses k and k+1): the increments are first
    projected off the span of the input sequences, i.e. p* is the point whose per-step motion
    is best explained by a constant linear map of the inputs — exact for a body turning about
    a body-fixed point while being translated (noise-free: p* = c to float precision).
    λ = reg_rel · tr(G)/3 + reg_abs · Σw, with G the normal matrix (units rad²).
    """
    eye = jnp.eye(3, dtype=R.dtype)
    if criterion == "displacement":
        A = R - eye  # (T, 3, 3)
        b = t
        ww = w
    else:
        A = R[1:] - R[:-1]  # (T−1, 3, 3)
        b = t[1:] - t[:-1]
        ww = w[1:] * w[:-1]
        if inputs is not None:
            # where, not only a product: inputs of unused steps may be NaN (0 · NaN is NaN).
            U = jnp.where(ww[:, None] > 0, inputs, 0.0) * ww[:, None]  # (T−1, m)
            Uq = _input_basis(U)
            sw = ww[:, None]
            A = A - jnp.einsum("km,mij->kij", Uq, jnp.einsum("km,kij->mij", Uq, A * sw[..., None]))
            b = b - Uq @ (Uq.T @ (b * sw))
    G = jnp.einsum("k,kij,kil->jl", ww, A, A)
    h = -jnp.einsum("k,kij,ki->j", ww, A, b)
    lam = reg_rel * jnp.trace(G) / 3.0 + reg_abs * jnp.maximum(jnp.sum(ww), 1.0)
    # G + λI is SPD for λ > 0 (λ ≥ reg_abs > 0 by default): an unrolled LDLᵀ, no library LU.
    return spd_solve(G + lam * eye, h + lam * ref_centroid)


def discover_config_space(
    rotations: jnp.ndarray,
    translations: jnp.ndarray,
    *,
    ratio_threshold: float = DEFAULT_RATIO_THRESHOLD,
    noise_floor_t: float = DEFAULT_NOISE_FLOOR_T_M,
    noise_floor_r: float = DEFAULT_NOISE_FLOOR_R_RAD,
    centre: bool = True,
    translation_origin: TranslationOrigin = "pivot",
    ref_centroid: jnp.ndarray | None = None,
    valid: jnp.ndarray | None = None,
    pivot_criterion: PivotCriterion = "increment",
    pivot_reg_rel: float = 1e-2,
    pivot_reg_abs: float = 1e-6,
    inputs: jnp.ndarray | None = None,
    min_explained: float = DEFAULT_MIN_EXPLAINED,
) -> ConfigSpace:
    """Identify the configuration space from relative poses (paper Section II-A).

    Args:
        rotations: (T, 3, 3) relative rotations R_k (reference → frame k).
        translations: (T, 3) relative KU translations t_k, metres (``p_k = R_k p_0 + t_k``).
        ratio_threshold: σ_d/σ_{d+1} needed for the last active direction (paper: 10).
        noise_floor_t: minimum RMS amplitude (metres) of an active translation direction.
        noise_floor_r: minimum RMS amplitude (radians) of an active rotation direction.
        centre: subtract the sample mean before the SVD (the paper's constant-offset remedy).
        translation_origin: "pivot" (default) uses the displacement of the estimated pivot
            point, ``τ_k = t_k + (R_k − I) p*``; "raw" uses the KU translation as the paper.
        ref_centroid: (3,) metres, the centroid of the reference keypoints; the pivot is
            regularised toward it along directions the rotations do not determine. Default
            0 (the camera origin); passing it keeps the pivot on the body.
        valid: (T,) bool, frames to use (e.g. RANSAC ok); default all. Frames with False, or
            with a non-finite entry in R or t, take no part, so they may hold NaN/inf.
        pivot_criterion: "increment" (default) or "displacement", see ``_solve_pivot``.
        pivot_reg_rel, pivot_reg_abs: pivot regulariser λ = rel·tr(G)/3 + abs·T (rad²).
        inputs: (T−1, m) optional commands of the excitation, u_k acting between poses k and
            k+1; when given (increment criterion), the pivot is the point whose motion is best
            explained by a constant linear input map (see ``_solve_pivot``), and a principal
            direction counts as motion only if the commands explain at least ``min_explained``
            of its per-step increments (R², ``DEFAULT_MIN_EXPLAINED``): pose noise that rises
            above the floor is not driven by them.
        min_explained: that share; 0 turns the test off.

    Returns:
        ConfigSpace (fixed shape; jit/vmap-friendly: all options are Python constants).
    """
    R = jnp.asarray(rotations)
    t = jnp.asarray(translations)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"rotations must be (T, 3, 3), got {R.shape}")
    T = R.shape[0]
    if t.shape != (T, 3):
        raise ValueError(f"translations must be ({T}, 3) to match rotations, got {t.shape}")
    if T < 2:
        raise ValueError(f"need at least 2 poses to identify a configuration space, got {T}")
    if translation_origin not in ("pivot", "raw"):
        raise ValueError(f"translation_origin must be 'pivot' or 'raw', got {translation_origin!r}")
    if pivot_criterion not in ("increment", "displacement"):
        raise ValueError(
            f"pivot_criterion must be 'increment' or 'displacement', got {pivot_criterion!r}"
        )
    if not ratio_threshold >= 1.0:
        raise ValueError(f"ratio_threshold must be ≥ 1, got {ratio_threshold}")
    if not 0.0 <= min_explained < 1.0:
        raise ValueError(f"min_explained must lie in [0, 1), got {min_explained}")
    dtype = jnp.result_type(R.dtype, t.dtype, jnp.float32)
    w = jnp.ones(T, dtype) if valid is None else jnp.asarray(valid).reshape(T).astype(dtype)
    c_ref = (
        jnp.zeros(3, dtype) if ref_centroid is None else jnp.asarray(ref_centroid, dtype).reshape(3)
    )
    u_in = None
    if inputs is not None and translation_origin == "pivot":
        u_in = jnp.asarray(inputs, dtype)
        if u_in.ndim != 2 or u_in.shape[0] != T - 1:
            raise ValueError(f"inputs must be ({T - 1}, m) for {T} poses, got {u_in.shape}")
        if pivot_criterion != "increment":
            raise ValueError("inputs are used by the 'increment' pivot criterion only")
    return _discover(
        R.astype(dtype),
        t.astype(dtype),
        w,
        c_ref,
        u_in,
        ratio_threshold=float(ratio_threshold),
        noise_floor_t=float(noise_floor_t),
        noise_floor_r=float(noise_floor_r),
        centre=bool(centre),
        translation_origin=translation_origin,
        pivot_criterion=pivot_criterion,
        pivot_reg_rel=float(pivot_reg_rel),
        pivot_reg_abs=float(pivot_reg_abs),
        min_explained=float(min_explained),
    )


# Jitted once per shape and option set (eager dispatch of the ~100 small ops was the cost).
@partial(
    jax.jit,
    static_argnames=(
        "ratio_threshold",
        "noise_floor_t",
        "noise_floor_r",
        "centre",
        "translation_origin",
        "pivot_criterion",
        "pivot_reg_rel",
        "pivot_reg_abs",
        "min_explained",
    ),
)
def _discover(
    R,
    t,
    w,
    c_ref,
    u_in,
    *,
    ratio_threshold,
    noise_floor_t,
    noise_floor_r,
    centre,
    translation_origin,
    pivot_criterion,
    pivot_reg_rel,
    pivot_reg_abs,
    min_explained,
) -> ConfigSpace:
    dtype = R.dtype
    # Unused frames (valid False, or any non-finite entry) may hold NaN/inf: give them weight 0
    # and the identity pose before anything multiplies them, since 0 · NaN is NaN.
    finite = jnp.all(jnp.isfinite(R), axis=(1, 2)) & jnp.all(jnp.isfinite(t), axis=1)
    w = jnp.where(finite, w, 0.0)
    use = w > 0
    R = jnp.where(use[:, None, None], R, jnp.eye(3, dtype=dtype))
    t = jnp.where(use[:, None], t, 0.0)
    r = jax.vmap(so3.log)(R)  # (T, 3) radians
    axes_r, sv_r, rms_r, mean_r = _principal(r, w, centre)
    test = u_in is not None and min_explained > 0
    if test:
        ww = w[1:] * w[:-1]
        # the rotation's per-step increment, log(R_{k+1} R_kᵀ): no 2π jump where log R wraps
        dr = jax.vmap(so3.log)(jnp.einsum("kij,klj->kil", R[1:], R[:-1]))
        ex_r = _explained(dr, ww, u_in, axes_r)
        d_r = _rank(sv_r, rms_r, ratio_threshold, noise_floor_r, ex_r, min_explained)
    else:
        d_r = _rank(sv_r, rms_r, ratio_threshold, noise_floor_r)

    if translation_origin == "pivot":
        # The pivot from the poses as the discovered rotation space has them: each rotation's
        # fluctuation off the active rotation directions (per-frame tilt noise of the pose
        # estimates) is removed as a rigid motion about the reference centroid, whose
        # displacement is kept, so it cannot move the pivot through (R − I) p.
        A = axes_r * (jnp.arange(3) < d_r)
        R_hat = jax.vmap(so3.exp)(mean_r + (r - mean_r) @ A @ A.T)
        t_hat = t + jnp.einsum("kij,j->ki", R - R_hat, c_ref)
        pivot = _solve_pivot(
            R_hat, t_hat, w, c_ref, pivot_criterion, pivot_reg_rel, pivot_reg_abs, inputs=u_in
        )
    else:
        pivot = jnp.zeros(3, dtype)
    tau = t + jnp.einsum("kij,j->ki", R, pivot) - pivot
    axes_t, sv_t, rms_t, mean_t = _principal(tau, w, centre)
    if test:
        ex_t = _explained(tau[1:] - tau[:-1], ww, u_in, axes_t)
        d_t = _rank(sv_t, rms_t, ratio_threshold, noise_floor_t, ex_t, min_explained)
    else:
        d_t = _rank(sv_t, rms_t, ratio_threshold, noise_floor_t)

    idx = jnp.arange(3)
    mask_t, mask_r = idx < d_t, idx < d_r
    # Mean component off the active subspace: (I − U_a U_aᵀ) mean.
    origin_t = mean_t - axes_t @ jnp.where(mask_t, axes_t.T @ mean_t, 0.0)
    origin_r = mean_r - axes_r @ jnp.where(mask_r, axes_r.T @ mean_r, 0.0)
    return ConfigSpace(
        axes_t=axes_t,
        axes_r=axes_r,
        mask_t=mask_t,
        mask_r=mask_r,
        singular_values_t=sv_t,
        singular_values_r=sv_r,
        rms_t=rms_t,
        rms_r=rms_r,
        pivot=pivot,
        mean_t=mean_t,
        mean_r=mean_r,
        origin_t=origin_t,
        origin_r=origin_r,
        translation_origin=translation_origin,
    )
