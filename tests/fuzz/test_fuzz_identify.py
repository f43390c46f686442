"""Fuzzing the identification entry points: configuration-space discovery (PCA, rank rule,
pivot compensation) and the input-map fit.

What must hold, whatever Hypothesis draws (all-identity or constant poses, one or no valid
frame, translations of 1e-4 … 1e4 m, commands that are zero, constant or rank-deficient,
commands and maps of 1e-4 … 1e4, NaN/±inf/huge values in unused frames, steps and slots):

* every output is finite (the input map's ``cond`` is finite or +inf, as documented);
* the rank rule returns 0 … 3 as a prefix mask, with sorted, non-negative singular values and
  ``rms = σ/√n``; for sequences of exact ranks (k_t, k_r) it returns exactly (k_t, k_r) at
  every scale when the translation floor is scaled with the scene, and with the default 5 mm
  floor it returns 0 for motion below the floor (scenes ≤ 1 mm) — metric floors make tiny
  motion a non-DoF by design;
* unused frames / steps / inactive slots change nothing (bitwise equal to the same call with
  benign values there);
* the input-map fit reports the rank and sample count of its inputs, ``ok`` False for
  rank-deficient, zero or too-short excitation (and ``fit_input_map`` raises a clear
  ValueError then), ``ok`` True with M recovered for rich excitation at every magnitude;
  non-finite values in *used* steps give ``ok`` False and the "non-finite M" error, never a
  silent NaN.

Examples per property are set in EXAMPLES; TOTAL_EXAMPLES counts them over every
parametrisation.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, event, given
from hypothesis import strategies as st
from strategies import (
    EPS32,
    all_finite,
    assert_trees_equal,
    command_sequences,
    fill_rows,
    fuzz_settings,
    poison_values,
    pose_sequences,
    seeds,
    unused_frames,
)

from kpservo.identify import (
    DEFAULT_NOISE_FLOOR_R_RAD,
    DEFAULT_NOISE_FLOOR_T_M,
    discover_config_space,
    fit_input_map,
    fit_input_map_masked,
    fit_input_map_report,
)
from kpservo.identify.configspace import _rank
from kpservo.identify.inputmap import DEFAULT_MAX_COND

EXAMPLES = {
    "configspace_invariants": 150,  # × 3 translation origins × 2 sequence lengths
    "configspace_true_ranks": 300,
    "rank_rule": 500,
    "inputmap_flags_recovery": 250,  # × 3 option sets
    "inputmap_unused_steps": 150,  # × 3 option sets
    "inputmap_nonfinite_used_step": 150,
    "inputmap_masked": 250,
}
_PARAMETRISATIONS = {
    "configspace_invariants": 6,
    "inputmap_flags_recovery": 3,
    "inputmap_unused_steps": 3,
}
TOTAL_EXAMPLES = sum(n * _PARAMETRISATIONS.get(k, 1) for k, n in EXAMPLES.items())

N_FRAMES = 24
N_STEPS = 40
N_INPUTS = 2  # commands passed to the pivot solver


def _eye_fill(R: np.ndarray, frames: np.ndarray) -> np.ndarray:
    out = R.copy()
    out[frames] = np.eye(3, dtype=R.dtype)
    return out


def _assert_axes_orthonormal(A) -> None:
    A = np.asarray(A, np.float64)
    np.testing.assert_allclose(A.T @ A, np.eye(3), atol=1e-5)


def _assert_prefix(mask) -> int:
    mask = np.asarray(mask)
    d = int(mask.sum())
    np.testing.assert_array_equal(mask, np.arange(3) < d)
    return d


# ---- configuration-space discovery -------------------------------------------------------


@pytest.mark.parametrize("n_frames", [2, N_FRAMES])
@pytest.mark.parametrize("origin", ["pivot", "pivot+inputs", "raw"])
@fuzz_settings(EXAMPLES["configspace_invariants"])
@given(data=st.data())
def test_configspace_invariants(origin, n_frames, data):
    seq = data.draw(pose_sequences(n_frames), label="sequence")
    values, seed = data.draw(poison_values, label="poison"), data.draw(seeds, label="seed")
    rng = np.random.default_rng(seed)
    bad = ~seq.valid
    kwargs = dict(
        translation_origin="raw" if origin == "raw" else "pivot",
        ref_centroid=jnp.asarray(seq.ref_centroid),
        valid=jnp.asarray(seq.valid),
    )
    inputs = clean_inputs = None
    if origin == "pivot+inputs":
        # Steps that touch an unused frame carry no weight: their commands may be poison.
        clean_inputs = rng.normal(size=(n_frames - 1, N_INPUTS)).astype(np.float32)
        step_unused = bad[1:] | bad[:-1]
        inputs = fill_rows(clean_inputs, step_unused, values, seed + 2)
        clean_inputs = np.where(step_unused[:, None], 0.0, clean_inputs).astype(np.float32)
    R = fill_rows(seq.R.reshape(n_frames, 9), bad, values, seed).reshape(n_frames, 3, 3)
    t = fill_rows(seq.t, bad, values, seed + 1)
    cs = discover_config_space(jnp.asarray(R), jnp.asarray(t), inputs=inputs, **kwargs)
    event(f"kind={seq.kind}")

    assert all_finite(cs)
    # Same call with benign values (identity, zero) in the unused frames: bitwise equal.
    benign = discover_config_space(
        jnp.asarray(_eye_fill(seq.R, bad)),
        jnp.asarray(np.where(bad[:, None], 0.0, seq.t).astype(np.float32)),
        inputs=clean_inputs,
        **kwargs,
    )
    assert_trees_equal(cs, benign)

    n = max(int(seq.valid.sum()), 1)
    for sv, rms, axes, mask in (
        (cs.singular_values_t, cs.rms_t, cs.axes_t, cs.mask_t),
        (cs.singular_values_r, cs.rms_r, cs.axes_r, cs.mask_r),
    ):
        sv = np.asarray(sv)
        assert np.all(sv >= 0) and np.all(np.diff(sv) <= 0)
        np.testing.assert_allclose(np.asarray(rms), sv / np.sqrt(n), rtol=1e-5, atol=0)
        _assert_prefix(mask)
        _assert_axes_orthonormal(axes)
    if origin == "raw":
        np.testing.assert_array_equal(np.asarray(cs.pivot), np.zeros(3))
    if seq.valid.sum() <= 1 or seq.kind in ("identity", "still"):
        # No spread after centring: nothing to discover (exactly zero for ≤ 1 frame and for
        # identities; float32 rounding of a constant pose stays far below the floors).
        event("no motion: d = 0 checked")
        assert cs.d_t == 0 and cs.d_r == 0
    if seq.valid.sum() <= 1 or seq.kind == "identity":
        np.testing.assert_array_equal(np.asarray(cs.singular_values_t), np.zeros(3))
        np.testing.assert_array_equal(np.asarray(cs.singular_values_r), np.zeros(3))
    if seq.kind == "identity" and origin != "raw":
        # No rotation constrains the pivot: the regulariser puts it on the reference centroid.
        np.testing.assert_allclose(np.asarray(cs.pivot), seq.ref_centroid, rtol=1e-5, atol=0)


def test_configspace_needs_two_frames_even_when_poisoned():
    """A single frame is a clear error (whatever it holds), not a silent result."""
    for R, t in ((np.eye(3), np.zeros(3)), (np.full((3, 3), np.nan), np.full(3, np.inf))):
        with pytest.raises(ValueError, match="at least 2 poses"):
            discover_config_space(jnp.asarray(R[None], jnp.float32), jnp.asarray(t[None]))
    with pytest.raises(ValueError, match="at least 2 poses"):
        discover_config_space(jnp.zeros((0, 3, 3)), jnp.zeros((0, 3)))


# Decades only: the scaled floor is a static argument, so each value compiles once.
_DECADES = st.sampled_from([10.0**e for e in range(-4, 5)])


@functools.cache
def _discover_raw(noise_floor_t: float):
    return jax.jit(
        functools.partial(
            discover_config_space, translation_origin="raw", noise_floor_t=noise_floor_t
        )
    )


@fuzz_settings(EXAMPLES["configspace_true_ranks"])
@given(
    seq=pose_sequences(N_FRAMES, scale_strategy=_DECADES, min_valid=8, rot_amp=st.floats(0.2, 1.0))
)
def test_configspace_true_ranks_at_every_scale(seq):
    """Exact-rank sequences: (k_t, k_r) is found at every scale with the translation floor
    scaled with the scene (1e-3 × scale; the float32 residue of the inactive directions is
    ~EPS32 × scale, far below); with the default 5 mm floor, scenes of ≤ 1 mm have d_t = 0."""
    valid = seq.valid
    r_c = seq.rotvec[valid] - seq.rotvec[valid].mean(0)
    t_c = seq.t[valid].astype(np.float64) - seq.t[valid].mean(0)
    n = valid.sum()
    rms_t = np.linalg.svd(t_c, compute_uv=False) / np.sqrt(n)
    rms_r = np.linalg.svd(r_c, compute_uv=False) / np.sqrt(n)
    floor_t = 1e-3 * seq.scale
    # The active directions must stand clear of both floors (float64, from the truth).
    assume(seq.k_t == 0 or rms_t[seq.k_t - 1] >= 3 * floor_t)
    assume(seq.k_r == 0 or rms_r[seq.k_r - 1] >= 3 * DEFAULT_NOISE_FLOOR_R_RAD)
    event(f"(k_t, k_r)=({seq.k_t}, {seq.k_r})")
    R, t, v = jnp.asarray(seq.R), jnp.asarray(seq.t), jnp.asarray(valid)

    cs = _discover_raw(floor_t)(R, t, valid=v)
    assert all_finite(cs)
    assert (cs.d_t, cs.d_r) == (seq.k_t, seq.k_r), (seq.kind, seq.scale)
    # The active translation axes span the true directions: projecting the samples onto them
    # leaves only float32 rounding.
    A = np.asarray(cs.axes_t, np.float64)[:, : cs.d_t]
    resid = t_c - t_c @ A @ A.T
    assert np.abs(resid).max() <= 64 * EPS32 * (np.abs(seq.t).max() + seq.scale)

    default = _discover_raw(DEFAULT_NOISE_FLOOR_T_M)(R, t, valid=v)
    if seq.scale <= 1e-3:  # RMS motion < 5 mm: below the metric floor, not a DoF
        event("default floor: sub-floor motion gives d_t = 0")
        assert default.d_t == 0
    elif seq.scale <= 1e3 and (seq.k_t == 0 or rms_t[seq.k_t - 1] >= 3 * DEFAULT_NOISE_FLOOR_T_M):
        # (Above 1e3 m, float32 rounding of the coordinates nears the 5 mm floor.)
        event("default floor: d_t = k_t checked")
        assert default.d_t == seq.k_t
    assert default.d_r == seq.k_r


def _rank_reference(sv, rms, ratio, floor) -> int:
    """The rule of configspace._rank, spelled out in plain Python from its docstring."""
    n_above = 0
    while n_above < 3 and rms[n_above] >= floor:
        n_above += 1
    nxt = [sv[1], sv[2], 0.0]
    gaps = [i + 1 for i in range(n_above) if sv[i] >= ratio * nxt[i]]
    return max(gaps) if gaps else n_above


_sv_value = st.one_of(
    st.just(0.0),
    st.floats(-30.0, 30.0).map(lambda e: float(10.0**e)),
)
_rank_jit = jax.jit(_rank)


@fuzz_settings(EXAMPLES["rank_rule"])
@given(
    sv=st.lists(_sv_value, min_size=3, max_size=3).map(lambda v: sorted(v, reverse=True)),
    n=st.integers(1, 10_000),
    ratio=st.floats(1.0, 1000.0),
    floor=st.one_of(st.just(0.0), st.floats(-12.0, 4.0).map(lambda e: float(10.0**e))),
)
def test_rank_rule_bounds_and_definition(sv, n, ratio, floor):
    sv32 = np.asarray(sv, np.float32)
    rms32 = (sv32 / np.float32(np.sqrt(n))).astype(np.float32)
    d = int(_rank_jit(jnp.asarray(sv32), jnp.asarray(rms32), ratio, floor))
    assert 0 <= d <= 3
    assert d == _rank_reference(
        [float(x) for x in sv32], [float(x) for x in rms32], np.float32(ratio), np.float32(floor)
    )


# ---- input map ------------------------------------------------------------------------------

_OPTIONS = {
    "plain": dict(smoothing=0, robust=False),
    "huber": dict(smoothing=0, robust=True),
    "smoothed": dict(smoothing=3, robust=False),
}


def _expected_samples(valid: np.ndarray, smoothing: int) -> int:
    if smoothing <= 1:
        return int(valid.sum())
    windows = np.lib.stride_tricks.sliding_window_view(valid, smoothing)
    return int(np.all(windows, axis=1).sum())


def _rel_err(A, B) -> float:
    return float(np.linalg.norm(np.asarray(A, np.float64) - B) / np.linalg.norm(B))


def _poisoned(cmd, values, seed):
    """(q, u) with poison in the invalid steps and in the samples no valid step touches."""
    q = fill_rows(cmd.q, unused_frames(cmd.valid), values, seed)
    u = fill_rows(cmd.u, ~cmd.valid, values, seed + 1)
    return q, u


def _benign(cmd):
    q = np.where(unused_frames(cmd.valid)[:, None], 0.0, cmd.q).astype(np.float32)
    u = np.where(~cmd.valid[:, None], 0.0, cmd.u).astype(np.float32)
    return q, u


@pytest.mark.parametrize("option", sorted(_OPTIONS))
@fuzz_settings(EXAMPLES["inputmap_flags_recovery"])
@given(cmd=command_sequences(N_STEPS), values=poison_values, seed=seeds)
def test_inputmap_flags_and_recovery(option, cmd, values, seed):
    opts = _OPTIONS[option]
    q, u = _poisoned(cmd, values, seed)
    fit = fit_input_map_report(q, u, cmd.dt, valid=jnp.asarray(cmd.valid), **opts)
    event(f"kind={cmd.kind}")
    event(f"ok={bool(fit.ok)}")

    m = cmd.u.shape[1]
    assert all_finite((fit.M, fit.singular_values, fit.residual_rms, fit.relative_residual))
    cond = float(fit.cond)
    assert not np.isnan(cond) and cond >= 1.0 - 1e-5  # finite or +inf (never excited)
    n_used = _expected_samples(cmd.valid, opts["smoothing"])
    assert int(fit.num_samples) == max(n_used, 1)
    # Rank of the used (and smoothed) inputs: the kind's rank, capped by the sample count.
    assert int(fit.rank) == min(cmd.rank, n_used), (cmd.kind, n_used)
    expect_ok = int(fit.rank) == m and cond <= DEFAULT_MAX_COND and n_used >= 2 * m
    assert bool(fit.ok) == expect_ok
    if cmd.rank < m or n_used < 2 * m:
        assert not bool(fit.ok)
    if cmd.kind == "generic" and n_used >= 20:
        assert bool(fit.ok)  # ≥ 20 independent Gaussian commands: cond ≈ 1–3

    if bool(fit.ok):
        # Noise-free: exact up to float32 rounding of q (relative EPS32 · |q|/|Δq| per
        # sample, amplified by at most cond ≤ 100); 1e-3 leaves a wide margin.
        assert _rel_err(fit.M, cmd.M) < 1e-3
        np.testing.assert_array_equal(
            np.asarray(fit_input_map(q, u, cmd.dt, valid=jnp.asarray(cmd.valid), **opts)),
            np.asarray(fit.M),
        )
    else:
        with pytest.raises(ValueError, match="excitation too poor"):
            fit_input_map(q, u, cmd.dt, valid=jnp.asarray(cmd.valid), **opts)


@pytest.mark.parametrize("option", sorted(_OPTIONS))
@fuzz_settings(EXAMPLES["inputmap_unused_steps"])
@given(cmd=command_sequences(N_STEPS), values=poison_values, seed=seeds)
def test_inputmap_unused_steps_do_not_matter(option, cmd, values, seed):
    opts = _OPTIONS[option]
    v = jnp.asarray(cmd.valid)
    q, u = _poisoned(cmd, values, seed)
    q0, u0 = _benign(cmd)
    assert_trees_equal(
        fit_input_map_report(q, u, cmd.dt, valid=v, **opts),
        fit_input_map_report(q0, u0, cmd.dt, valid=v, **opts),
    )


@fuzz_settings(EXAMPLES["inputmap_nonfinite_used_step"])
@given(
    cmd=command_sequences(N_STEPS),
    bad=st.sampled_from([np.nan, np.inf, -np.inf]),
    seed=seeds,
    in_u=st.booleans(),
)
def test_inputmap_nonfinite_used_step_is_a_clear_error(cmd, bad, seed, in_u):
    """A NaN/inf inside a *used* step cannot be ignored: ok is False and fit_input_map says
    why, instead of returning a NaN M."""
    assume(cmd.valid.any())
    rng = np.random.default_rng(seed)
    k = int(rng.choice(np.flatnonzero(cmd.valid)))
    q, u = cmd.q.copy(), cmd.u.copy()
    if in_u:
        u[k, rng.integers(u.shape[1])] = bad
    else:
        q[k + rng.integers(2), rng.integers(q.shape[1])] = bad
    fit = fit_input_map_report(q, u, cmd.dt, valid=jnp.asarray(cmd.valid))
    assert not bool(fit.ok)
    with pytest.raises(ValueError, match="non-finite M"):
        fit_input_map(q, u, cmd.dt, valid=jnp.asarray(cmd.valid))


@fuzz_settings(EXAMPLES["inputmap_masked"])
@given(
    cmd=command_sequences(N_STEPS, dim=6),
    mask=st.lists(st.booleans(), min_size=6, max_size=6),
    values=poison_values,
    seed=seeds,
)
def test_inputmap_masked_layout(cmd, mask, values, seed):
    """The fixed (6, 6) form: inactive slots of q and u may hold anything; M is the identity
    on inactive diagonal entries, zero elsewhere off the active block, and the active block
    is the true map between active inputs and active configurations."""
    mask = np.asarray(mask)
    # The plant as the pipeline sees it: inactive inputs do nothing, inactive q stay at 0.
    u_act = np.where(mask[None, :], cmd.u, 0.0)
    M_act = cmd.M * (mask[:, None] & mask[None, :])
    q = np.zeros(cmd.q.shape)
    q[1:] = np.cumsum(cmd.dt * u_act @ M_act.T, axis=0)
    q0, u0 = q.astype(np.float32), u_act.astype(np.float32)
    q_bad = fill_rows(q0.T, ~mask, values, seed).T
    u_bad = fill_rows(u0.T, ~mask, values, seed + 1).T
    v, mask_j = jnp.asarray(cmd.valid), jnp.asarray(mask)
    fit = fit_input_map_masked(q_bad, u_bad, mask_j, cmd.dt, valid=v)
    assert_trees_equal(fit, fit_input_map_masked(q0, u0, mask_j, cmd.dt, valid=v))
    event(f"active={int(mask.sum())}")
    event(f"ok={bool(fit.ok)}")

    assert all_finite((fit.M, fit.singular_values, fit.residual_rms, fit.relative_residual))
    M = np.asarray(fit.M)
    off_block = ~(mask[:, None] & mask[None, :])
    np.testing.assert_array_equal(M[off_block], np.eye(6)[off_block])
    n_used = _expected_samples(cmd.valid, 0)
    if n_used < 2 * mask.sum():
        assert not bool(fit.ok)
    if bool(fit.ok) and mask.any():
        assert _rel_err(M[np.ix_(mask, mask)], cmd.M[np.ix_(mask, mask)]) < 1e-3
