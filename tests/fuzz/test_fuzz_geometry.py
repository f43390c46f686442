"""Fuzzing the geometry entry points: Kabsch–Umeyama (every solver), RANSAC-KU, the ray-aware
refinement, SO(3)/SE(3) at extreme inputs, and the pipeline's PoseEstimator.

What must hold, whatever Hypothesis draws (degenerate sets, scenes of 1e-4 … 1e4 m, NaN/±inf/
huge values in the invalid slots):

* every output is finite and every rotation is orthonormal with det +1;
* ``ok`` is False for every degenerate set (fewer than 3 valid rows, all coincident, collinear,
  only two distinct points), and RANSAC then reports no inliers, zero rms and the identity;
* ``ok`` is True for a well-spread noise-free set, and the pose is recovered to a tolerance
  derived from float32 rounding: with inputs rounded at EPS32 × extent (extent = largest
  coordinate), the rotation error of a fit is ~ EPS32 × extent / σ₂ (σ₂ the RMS spread of P
  along its second principal axis; measured ≤ 5 in these units), so the suite allows 50;
* values in invalid slots change nothing: results are bitwise equal to the same call with
  those slots zeroed, and rows that are marked valid but hold a non-finite value act as
  invalid ones.

RANSAC's threshold is metric; on a scene of size L a fixed threshold is meaningless at the
extremes (everything is an inlier at L ≪ τ, float32 rounding exceeds τ at L ≫ τ), so its
fuzz tests pass ``threshold = 0.01 L`` (the API takes a traced threshold: no recompilation).
The PoseEstimator's 2 cm threshold is a static configuration; there the suite asserts what
stays correct at every scale for clean data (see ``test_pose_estimator_fuzz``).

Hypothesis examples per property are set in EXAMPLES; TOTAL_EXAMPLES counts them over every
parametrisation.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import event, given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation as SciRot
from strategies import (
    BAD_WEIGHTS,
    EPS32,
    N_POINTS,
    all_finite,
    assert_trees_equal,
    fill_rows,
    fuzz_settings,
    orthonormality_error,
    point_sets,
    poison_values,
    random_unit,
    rotation_error_rad,
    seeds,
    spread_ratio,
)

from kpservo.geometry import Pose, kabsch_umeyama, ransac_kabsch, so3
from kpservo.geometry.kabsch import METHODS
from kpservo.geometry.refine import RayNoise, refine_pose_ray_aware
from kpservo.pipeline.estimate import PoseEstimator, PoseEstimatorConfig

# Examples per property (per parametrisation). Sized so that the whole fuzz suite (this file
# and test_fuzz_identify.py) runs in under ~3 minutes on a 2-core CPU, compilation included.
EXAMPLES = {
    "kabsch_flags_recovery": 200,  # × 3 solvers × 2 (with/without scale)
    "kabsch_invalid_slots": 150,  # × 3 solvers
    "ransac_flags_recovery": 500,
    "ransac_invalid_slots": 200,
    "refine": 300,
    "refine_invalid_slots": 150,
    "so3_exp_log_extreme": 400,
    "so3_log_off_manifold": 300,
    "pose_extreme_translation": 150,
    "pose_estimator": 150,
}
_PARAMETRISATIONS = {"kabsch_flags_recovery": 2 * len(METHODS), "kabsch_invalid_slots": 3}
TOTAL_EXAMPLES = sum(n * _PARAMETRISATIONS.get(k, 1) for k, n in EXAMPLES.items())

FIT_TOL = 50.0  # allowed fit error in units of EPS32 · extent / σ₂ (measured ≤ 5)
MIN_SPREAD = 0.05  # σ₂/σ₁ of a set called well spread (Kabsch's collinear cut is 1e-3)
NUM_HYPOTHESES = 64
MIN_SAMPLE_SINE = 0.1  # ransac_kabsch's default
RANSAC_REL_THRESHOLD = 0.01  # τ / scale; outliers are displaced by ≥ 0.3 · scale


def _sigma2(X: np.ndarray) -> float:
    """RMS spread of the rows of X along their second principal axis (float64), metres."""
    X = np.asarray(X, np.float64)
    return float(np.linalg.svd(X - X.mean(0), compute_uv=False)[1] / np.sqrt(len(X)))


def _fit_tolerances(P: np.ndarray, extent: float) -> tuple[float, float]:
    """(rotation tol rad, translation tol m) for a noise-free fit on the rows P (k, 3)."""
    rot = FIT_TOL * EPS32 * extent / _sigma2(P)
    return rot, rot * extent + FIT_TOL * EPS32 * extent


# ---- Kabsch–Umeyama ----------------------------------------------------------------------


@functools.cache
def _kabsch(method: str, with_scale: bool):
    return jax.jit(functools.partial(kabsch_umeyama, with_scale=with_scale, method=method))


def _poison_weights(w: np.ndarray, rows: np.ndarray, seed: int) -> np.ndarray:
    return fill_rows(w[:, None], rows, list(BAD_WEIGHTS), seed)[:, 0]


@pytest.mark.parametrize("with_scale", [False, True])
@pytest.mark.parametrize("method", METHODS)
@fuzz_settings(EXAMPLES["kabsch_flags_recovery"])
@given(data=st.data())
def test_kabsch_finite_flags_and_recovery(method, with_scale, data):
    ps = data.draw(point_sets(with_scale=with_scale, random_weights=True), label="points")
    inv = ~ps.valid
    values, seed = data.draw(poison_values, label="poison"), data.draw(seeds, label="seed")
    P, Q = fill_rows(ps.P, inv, values, seed), fill_rows(ps.Q, inv, values, seed + 1)
    res = _kabsch(method, with_scale)(P, Q, _poison_weights(ps.weights, inv, seed))

    event(f"kind={ps.kind}")
    assert all_finite(res)
    assert orthonormality_error(res.pose.R) < 1e-5
    if ps.degenerate:
        assert not bool(res.ok), ps.kind
        return
    if ps.inlier_spread() < MIN_SPREAD:  # nearly collinear: ok may go either way
        event("near-collinear: finiteness only")
        return
    event("well spread: recovery checked")
    assert bool(res.ok)
    rot_tol, t_tol = _fit_tolerances(ps.P[ps.valid], ps.extent)
    assert rotation_error_rad(res.pose.R, ps.R) < rot_tol
    assert np.abs(np.asarray(res.pose.t, np.float64) - ps.t).max() < t_tol
    assert abs(float(res.scale) - ps.s) < rot_tol * ps.s
    assert float(res.rms) < FIT_TOL * EPS32 * ps.extent


@pytest.mark.parametrize("method", METHODS)
@fuzz_settings(EXAMPLES["kabsch_invalid_slots"])
@given(
    ps=point_sets(random_weights=True),
    values=poison_values,
    seed=seeds,
    nan_valid=st.integers(0, 3),
)
def test_kabsch_invalid_slots_do_not_matter(method, ps, values, seed, nan_valid):
    """Poisoned invalid rows (values and weights), and valid rows holding NaN, change nothing
    compared with the same rows zeroed with weight 0."""
    fit = _kabsch(method, True)
    rng = np.random.default_rng(seed)
    # A few valid rows get a non-finite coordinate: they must act as weight-0 rows.
    drop = np.zeros(N_POINTS, bool)
    drop[rng.permutation(np.flatnonzero(ps.valid))[:nan_valid]] = True
    poisoned_rows = ~ps.valid | drop
    P = fill_rows(ps.P, ~ps.valid, values, seed)
    Q = fill_rows(ps.Q, ~ps.valid, values, seed + 1)
    P[drop, rng.integers(0, 3, size=drop.sum())] = np.nan
    w = _poison_weights(ps.weights, ~ps.valid, seed)
    dirty = fit(P, Q, w)
    clean_P = np.where(poisoned_rows[:, None], 0.0, ps.P).astype(np.float32)
    clean_Q = np.where(poisoned_rows[:, None], 0.0, ps.Q).astype(np.float32)
    clean = fit(clean_P, clean_Q, np.where(poisoned_rows, 0.0, ps.weights).astype(np.float32))
    assert_trees_equal(dirty, clean)
    assert all_finite(dirty)


# ---- RANSAC-KU -----------------------------------------------------------------------------


@jax.jit
def _ransac(key, P, Q, valid, threshold, min_inliers):
    return ransac_kabsch(
        key,
        P,
        Q,
        valid,
        num_hypotheses=NUM_HYPOTHESES,
        threshold=threshold,
        min_inliers=min_inliers,
    )


def _clean_sample_probability(ps, min_sine: float) -> float:
    """Probability that a uniform 3-subset of the valid rows is all inliers and has
    2·area / longest edge² ≥ min_sine (float64, over all C(n, 3) subsets)."""
    idx = np.flatnonzero(ps.valid)
    if len(idx) < 3:
        return 0.0
    tri = np.array(list(itertools.combinations(idx, 3)))
    X = ps.P.astype(np.float64)[tri]  # (K, 3, 3)
    e01, e02, e12 = X[:, 1] - X[:, 0], X[:, 2] - X[:, 0], X[:, 2] - X[:, 1]
    area2 = np.linalg.norm(np.cross(e01, e02), axis=1)
    longest = np.max(np.stack([np.sum(e * e, axis=1) for e in (e01, e02, e12)]), axis=0)
    good = (area2 >= min_sine * longest) & (longest > 0) & np.all(ps.inlier[tri], axis=1)
    return float(good.mean())


def _assert_failed_cleanly(res) -> None:
    assert not bool(res.ok)
    assert not np.any(np.asarray(res.inliers)) and int(res.num_inliers) == 0
    assert float(res.rms) == 0.0
    np.testing.assert_array_equal(np.asarray(res.pose.R), np.eye(3))
    np.testing.assert_array_equal(np.asarray(res.pose.t), np.zeros(3))


@fuzz_settings(EXAMPLES["ransac_flags_recovery"])
@given(
    ps=point_sets(max_outlier_ratio=0.3),
    values=poison_values,
    seed=seeds,
    min_inliers=st.sampled_from([3, 6]),
)
def test_ransac_finite_flags_and_recovery(ps, values, seed, min_inliers):
    inv = ~ps.valid
    P, Q = fill_rows(ps.P, inv, values, seed), fill_rows(ps.Q, inv, values, seed + 1)
    tau = RANSAC_REL_THRESHOLD * ps.scale
    res = _ransac(jax.random.key(seed), P, Q, ps.valid, np.float32(tau), min_inliers)

    event(f"kind={ps.kind}")
    event(f"ok={bool(res.ok)}")
    assert all_finite(res)
    assert orthonormality_error(res.pose.R) < 1e-5
    inliers = np.asarray(res.inliers)
    assert int(res.num_inliers) == int(inliers.sum())
    assert not np.any(inliers & ~ps.valid)
    if not bool(res.ok):
        _assert_failed_cleanly(res)
    else:
        assert int(res.num_inliers) >= max(min_inliers, 3)
    if ps.degenerate:
        assert not bool(res.ok), ps.kind
        return

    n_in = int(ps.inlier.sum())
    # Well posed: enough inliers, spread out, and a sample that RANSAC accepts (all inliers,
    # sine ≥ 2 × min_sample_sine) drawn with probability ≥ 1 − 1e-6 in NUM_HYPOTHESES tries.
    p_clean = _clean_sample_probability(ps, 2 * MIN_SAMPLE_SINE)
    well_posed = (
        n_in >= max(min_inliers, 8)
        and ps.inlier_spread() >= 2 * MIN_SPREAD
        and (1.0 - p_clean) ** NUM_HYPOTHESES < 1e-6
    )
    if n_in < max(min_inliers, 3):
        assert not bool(res.ok)
    if well_posed:
        event("well posed: ok required")
        assert bool(res.ok)
    # A wrong pose could reach 3 "inliers" (its own sample) only when min_inliers = 3 and
    # outliers exist; otherwise, and always for well-posed sets, ok means correct.
    if bool(res.ok) and (well_posed or min_inliers >= 6 or not ps.outlier.any()):
        event("ok: recovery and inlier set checked")
        np.testing.assert_array_equal(inliers, ps.inlier)
        rot_tol, t_tol = _fit_tolerances(ps.P[ps.inlier], ps.extent)
        assert rotation_error_rad(res.pose.R, ps.R) < rot_tol
        assert np.abs(np.asarray(res.pose.t, np.float64) - ps.t).max() < t_tol


@fuzz_settings(EXAMPLES["ransac_invalid_slots"])
@given(
    ps=point_sets(max_outlier_ratio=0.3),
    values=poison_values,
    seed=seeds,
    nan_valid=st.integers(0, 3),
)
def test_ransac_invalid_slots_do_not_matter(ps, values, seed, nan_valid):
    rng = np.random.default_rng(seed)
    drop = np.zeros(N_POINTS, bool)
    drop[rng.permutation(np.flatnonzero(ps.valid))[:nan_valid]] = True
    P = fill_rows(ps.P, ~ps.valid, values, seed)
    Q = fill_rows(ps.Q, ~ps.valid, values, seed + 1)
    Q[drop, rng.integers(0, 3, size=drop.sum())] = rng.choice([np.nan, np.inf, -np.inf])
    key, tau = jax.random.key(seed), np.float32(RANSAC_REL_THRESHOLD * ps.scale)
    dirty = _ransac(key, P, Q, ps.valid, tau, 6)
    keep = ps.valid & ~drop
    clean = _ransac(
        key,
        np.where(keep[:, None], ps.P, 0.0).astype(np.float32),
        np.where(keep[:, None], ps.Q, 0.0).astype(np.float32),
        keep,
        tau,
        6,
    )
    assert_trees_equal(dirty, clean)


# ---- ray-aware refinement ---------------------------------------------------------------

_NOISE = RayNoise()  # defaults: 2 % depth, 0.3 px, f = 600 px, 0.1 mm floor
_refine = jax.jit(refine_pose_ray_aware)


def _perturbed_init(ps, rng) -> Pose:
    """The true pose (p ↦ R p + t) moved by up to ~0.05 rad and ~0.05 · scale."""
    dR = SciRot.from_rotvec(rng.uniform(-0.03, 0.03, size=3)).as_matrix()
    dt = 0.03 * ps.scale * rng.uniform(-1.0, 1.0, size=3)
    return Pose(jnp.asarray(dR @ ps.R, jnp.float32), jnp.asarray(ps.t + dt, jnp.float32))


@fuzz_settings(EXAMPLES["refine"])
@given(ps=point_sets(in_front=True), values=poison_values, seed=seeds)
def test_refine_finite_and_converges(ps, values, seed):
    inv = ~ps.valid
    P, Q = fill_rows(ps.P, inv, values, seed), fill_rows(ps.Q, inv, values, seed + 1)
    init = _perturbed_init(ps, np.random.default_rng(seed))
    out = _refine(P, Q, ps.valid, init, _NOISE)

    event(f"kind={ps.kind}")
    assert all_finite(out)
    assert orthonormality_error(out.R) < 1e-5
    if not ps.valid.any():  # nothing usable: the start pose comes back unchanged
        assert_trees_equal(out, init)
        return
    if ps.degenerate or ps.inlier_spread() < MIN_SPREAD:
        return  # underdetermined: finite (and damped) is what is promised
    event("well spread: convergence checked")
    # Noise-free data: the minimum (zero cost) is the truth, at every scale; Gauss–Newton
    # from 0.05 rad away converges well inside the 8 iterations.
    rot_tol, t_tol = _fit_tolerances(ps.P[ps.valid], ps.extent)
    assert rotation_error_rad(out.R, ps.R) < rot_tol
    assert np.abs(np.asarray(out.t, np.float64) - ps.t).max() < t_tol


@fuzz_settings(EXAMPLES["refine_invalid_slots"])
@given(
    ps=point_sets(in_front=True, random_weights=True),
    values=poison_values,
    seed=seeds,
)
def test_refine_invalid_slots_do_not_matter(ps, values, seed):
    """Masked-out rows may hold anything: as bool mask, and as float weights whose unused
    entries are 0, negative, NaN or ±inf."""
    inv = ~ps.valid
    P, Q = fill_rows(ps.P, inv, values, seed), fill_rows(ps.Q, inv, values, seed + 1)
    init = _perturbed_init(ps, np.random.default_rng(seed))
    assert_trees_equal(
        _refine(P, Q, ps.valid, init, _NOISE), _refine(ps.P, ps.Q, ps.valid, init, _NOISE)
    )
    w_bad = _poison_weights(ps.weights, inv, seed)
    out = _refine(P, Q, w_bad, init, _NOISE)
    assert_trees_equal(out, _refine(ps.P, ps.Q, ps.weights, init, _NOISE))
    assert all_finite(out)


# ---- SO(3) / SE(3) at extreme inputs -------------------------------------------------------

_exp = jax.jit(so3.exp)
_log = jax.jit(so3.log)
_d_exp = jax.jit(jax.jacfwd(so3.exp))
_d_log = jax.jit(jax.jacrev(so3.log))

# |ω| from denormal-small to 10⁴ rad (many turns), with the special angles exactly.
_big_angles = st.one_of(
    st.sampled_from([0.0, 1e-30, np.pi, 2 * np.pi, 1e4]),
    st.floats(-30.0, 4.0).map(lambda e: float(10.0**e)),
)


@fuzz_settings(EXAMPLES["so3_exp_log_extreme"])
@given(angle=_big_angles, seed=seeds)
def test_so3_exp_log_extreme_angles(angle, seed):
    """exp of |ω| ∈ [0, 1e4] rad is a rotation that matches SciPy at the same float32 input;
    log of it is finite, in the ball of radius π, and maps back to the same rotation; both
    Jacobians are finite. exp's error grows like EPS32·θ: float32 θ² carries a relative
    rounding of EPS32 (an absolute angle error ~ EPS32·θ) before any sine is taken."""
    rng = np.random.default_rng(seed)
    omega = np.asarray(angle * random_unit(rng), np.float32)
    theta = float(np.linalg.norm(omega.astype(np.float64)))
    R = np.asarray(_exp(jnp.asarray(omega)), np.float64)
    assert np.all(np.isfinite(R)) and orthonormality_error(R) < 1e-5
    R_ref = SciRot.from_rotvec(omega.astype(np.float64)).as_matrix()
    assert np.abs(R - R_ref).max() < 2e-6 + 16 * EPS32 * theta
    assert np.all(np.isfinite(np.asarray(_d_exp(jnp.asarray(omega)))))

    R32 = jnp.asarray(R, jnp.float32)
    r = np.asarray(_log(R32), np.float64)
    assert np.all(np.isfinite(r)) and np.linalg.norm(r) <= np.pi * (1 + 1e-6)
    back = SciRot.from_rotvec(r).as_matrix()
    assert np.abs(back - R).max() < 1e-5
    assert np.all(np.isfinite(np.asarray(_d_log(R32))))


@fuzz_settings(EXAMPLES["so3_log_off_manifold"])
@given(
    angle=st.one_of(st.sampled_from([0.0, np.pi]), st.floats(0.0, np.pi)),
    half_turn=st.booleans(),
    drift=st.one_of(st.just(0.0), st.floats(-6.0, -3.0).map(lambda e: float(10.0**e))),
    seed=seeds,
)
def test_so3_log_off_manifold(angle, half_turn, drift, seed):
    """log of a matrix that drifted off SO(3) by up to 1e-3 per entry (accumulated float32
    products; trace can leave [−1, 3]) stays finite, within π, close to the rotation, with
    a finite Jacobian. Half turns are built as 2aaᵀ − I, exactly symmetric also in float32,
    so θ = π exactly (sin θ = 0) is reached, not only approached."""
    rng = np.random.default_rng(seed)
    if half_turn:
        a = random_unit(rng)
        R = 2.0 * np.outer(a, a) - np.eye(3)
    else:
        R = SciRot.from_rotvec(angle * random_unit(rng)).as_matrix()
    R_off = (R + drift * rng.uniform(-1.0, 1.0, size=(3, 3))).astype(np.float32)
    r = np.asarray(_log(jnp.asarray(R_off)), np.float64)
    # |r| ≤ π up to the drift: off SO(3) the axis read from a column is not exactly unit.
    assert np.all(np.isfinite(r)) and np.linalg.norm(r) <= np.pi * (1 + 1e-6) + 10 * drift
    assert np.all(np.isfinite(np.asarray(_d_log(jnp.asarray(R_off)))))
    # As rotations (at π, r and −r coincide); the error is of the order of the drift.
    assert rotation_error_rad(SciRot.from_rotvec(r).as_matrix(), R) < 2e-5 + 30 * drift


@jax.jit
def _pose_roundtrip(xi, points):
    T = Pose.exp(xi)
    ident = T @ T.inverse()
    return T.log(), ident, T.inverse().apply(T.apply(points))


@fuzz_settings(EXAMPLES["pose_extreme_translation"])
@given(angle=st.floats(0.0, np.pi), scale=st.sampled_from([1e-4, 1e-2, 1.0, 1e2, 1e4]), seed=seeds)
def test_pose_extreme_translations(angle, scale, seed):
    """Pose.exp/log pass t through exactly; T ∘ T⁻¹ = I and T⁻¹(T(p)) = p up to float32
    rounding of magnitudes ~ scale, for scenes of 1e-4 … 1e4 m."""
    rng = np.random.default_rng(seed)
    xi = np.concatenate([angle * rng.normal(size=3) / np.sqrt(3.0), scale * rng.normal(size=3)])
    points = scale * rng.uniform(-1.0, 1.0, size=(8, 3))
    xi32 = jnp.asarray(xi, jnp.float32)
    log, ident, back = _pose_roundtrip(xi32, jnp.asarray(points, jnp.float32))
    assert all_finite((log, ident, back))
    np.testing.assert_array_equal(np.asarray(log)[3:], np.asarray(xi32)[3:])
    mag = scale * 4.0  # bound on |t| and |p| (|N(0,1)| < 4 except with prob 1e-4 per draw)
    magnitude = max(mag, float(np.abs(xi[3:]).max()), float(np.abs(points).max()))
    np.testing.assert_allclose(np.asarray(ident.R), np.eye(3), atol=1e-6)
    assert np.abs(np.asarray(ident.t)).max() < 16 * EPS32 * magnitude
    assert np.abs(np.asarray(back, np.float64) - points).max() < 16 * EPS32 * magnitude


# ---- the pipeline's PoseEstimator -------------------------------------------------------

_EST_CFG = PoseEstimatorConfig()  # 256 hypotheses, τ = 2 cm, ≥ 8 inliers, reprojection fit
_INTRINSICS = np.array([600.0, 600.0, 320.0, 240.0])


@pytest.mark.parametrize("refine", ["reprojection", "none"])
@fuzz_settings(EXAMPLES["pose_estimator"])
@given(
    ps=point_sets(in_front=True),
    values=poison_values,
    seed=seeds,
    nan_valid=st.integers(0, 2),
)
def test_pose_estimator_fuzz(refine, ps, values, seed, nan_valid):
    """PoseEstimator on N_POINTS rows (padded to its 64 bucket): finite; invalid slots (and
    valid rows holding NaN) change nothing; ok False with no inliers and the identity for
    degenerate sets. Clean, well-spread data is recovered at every scale even with the fixed
    2 cm threshold: the local-optimisation refit on the consensus set is exact whether
    everything is an inlier (tiny scenes) or the float32 rounding of a 1e4 m scene (~1 mm)
    stays below τ. The reprojection fit (the default) needs a camera's world: recovery is
    checked for it on scenes from 1 cm to 100 m whose current points lie in front of the
    camera (it does not use points nearer than 1 mm, nor any behind), the invariants
    everywhere."""
    cfg = dataclasses.replace(_EST_CFG, refine=refine)
    rng = np.random.default_rng(seed)
    drop = np.zeros(N_POINTS, bool)
    drop[rng.permutation(np.flatnonzero(ps.valid))[:nan_valid]] = True
    P0 = fill_rows(ps.P, ~ps.valid, values, seed)
    P = fill_rows(ps.Q, ~ps.valid, values, seed + 1)
    P[drop, 0] = np.nan
    est = PoseEstimator(cfg, _INTRINSICS, seed=seed % 1000)(P0, P, ps.valid)
    keep = ps.valid & ~drop
    clean = PoseEstimator(cfg, _INTRINSICS, seed=seed % 1000)(
        np.where(keep[:, None], ps.P, 0.0), np.where(keep[:, None], ps.Q, 0.0), keep
    )
    assert_trees_equal(
        (est.R, est.t, est.inliers, est.num_inliers, est.rms, est.ok),
        (clean.R, clean.t, clean.inliers, clean.num_inliers, clean.rms, clean.ok),
    )
    event(f"kind={ps.kind}")
    event(f"ok={est.ok}")
    assert all_finite((est.R, est.t, est.rms))
    assert orthonormality_error(est.R) < 1e-5
    assert not np.any(est.inliers & ~keep)
    if not est.ok:  # whatever the reason (RANSAC's or the estimator's min_inliers)
        assert est.num_inliers == 0 and not est.inliers.any() and est.rms == 0
        np.testing.assert_array_equal(est.R, np.eye(3))
    else:
        assert est.num_inliers == int(est.inliers.sum()) >= _EST_CFG.min_inliers
    if ps.degenerate or keep.sum() < 3:
        assert not est.ok and est.num_inliers == 0 and not est.inliers.any()
        np.testing.assert_array_equal(est.R, np.eye(3))
        np.testing.assert_array_equal(est.t, np.zeros(3))
        return
    in_camera_range = refine != "reprojection" or (
        1e-2 <= ps.scale <= 1e2 and bool(np.all(ps.Q[keep, 2] > 1e-2 * ps.scale))
    )  # the reprojection fit images the current points: they must lie in front of the camera
    if (
        keep.sum() >= _EST_CFG.min_inliers
        and spread_ratio(ps.P[keep]) >= 2 * MIN_SPREAD
        and in_camera_range
    ):
        event("well posed: recovery checked")
        assert est.ok
        rot_tol, t_tol = _fit_tolerances(ps.P[keep], ps.extent)
        assert rotation_error_rad(est.R, ps.R) < rot_tol
        assert np.abs(est.t - ps.t).max() < t_tol
