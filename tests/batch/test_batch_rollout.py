"""Batched identification + servo rollouts on MJX (kpservo.batch: types, kernels, engine).

One small engine is compiled once per module (``run`` is a single program) and every test that
varies noise or gains reuses it: SweepParams are traced, so no test recompiles.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpservo.batch import EngineConfig, make_engine, make_params

B = 16
# RANSAC-KU: the thresholds below (plane and hinge axis within 2° at low noise) were set on it.
# With the reprojection estimator (the default) and these 48 keypoints the discovered plane was
# up to 3.4° off on 3 of 16 worlds at LOW noise (2026-12-17): an open question, not hidden here.
CONFIG = EngineConfig(
    num_keypoints=48, num_hypotheses=32, ident_steps=80, servo_steps=100, estimator="ku"
)
# Low noise: sub-pixel tracking, 0.1 % depth noise, a few outliers and dropouts.
LOW = dict(pixel_sigma_px=0.3, depth_sigma_rel=0.001, outlier_rate=0.05, dropout_rate=0.02)
MID = dict(pixel_sigma_px=1.0, depth_sigma_rel=0.006, outlier_rate=0.15, dropout_rate=0.05)
HIGH = dict(pixel_sigma_px=2.0, depth_sigma_rel=0.02, outlier_rate=0.3, dropout_rate=0.1)

INT_KEYS = ("d_t", "d_r", "steps_to_converge", "steps_to_done", "ransac_failures")
BOOL_KEYS = ("dims_correct", "fit_ok", "converged", "goal_ok", "controlled")


@pytest.fixture(scope="module")
def engine():
    return make_engine(CONFIG, devices=1)


@pytest.fixture(scope="module")
def keys():
    return jax.random.split(jax.random.key(20261213), B)


@pytest.fixture(scope="module")
def low_run(engine, keys):
    return engine.run(keys, make_params(**LOW))


@pytest.fixture(scope="module")
def high_run(engine, keys):
    return engine.run(keys, make_params(**HIGH))


def success(m):
    return m["dims_correct"] & m["converged"]


def test_metrics_shapes_types_and_finite(low_run):
    assert set(INT_KEYS + BOOL_KEYS) <= set(low_run)
    for name, v in low_run.items():
        assert v.shape == (B,), (name, v.shape)
        if name in BOOL_KEYS:
            assert v.dtype == bool, name
        else:
            assert np.all(np.isfinite(v)), name
    assert np.all((low_run["d_t"] >= 0) & (low_run["d_t"] <= 3))
    assert np.all((low_run["d_r"] >= 0) & (low_run["d_r"] <= 3))
    assert np.all(low_run["steps_to_converge"] <= CONFIG.servo_steps)
    assert np.all(low_run["ransac_inliers_mean"] <= CONFIG.num_keypoints)
    assert np.all(low_run["final_error_rotation_deg"] <= 180.0)


def test_identification_finds_two_translations_one_rotation_at_low_noise(low_run):
    m = low_run
    assert np.mean(m["dims_correct"]) >= 0.8, (m["d_t"], m["d_r"])
    ok = m["dims_correct"]
    # The discovered plane and hinge axis agree with the world's true plane normal.
    assert np.all(m["plane_error_deg"][ok] < 2.0), m["plane_error_deg"]
    assert np.all(m["axis_error_deg"][ok] < 2.0), m["axis_error_deg"]
    assert np.all(m["fit_ok"][ok])
    assert np.all(m["ident_ransac_failures"] <= 2)


def test_servo_converges_at_low_noise(low_run):
    m = low_run
    # Non-trivial problems: the start is far from the goal in most worlds.
    assert np.median(m["initial_error_translation_m"]) > 0.02
    assert np.median(m["initial_error_rotation_deg"]) > 10.0
    assert np.mean(success(m)) >= 0.8, m
    c = m["converged"]
    assert np.all(m["final_error_translation_m"][c] <= CONFIG.tol_t_m)
    assert np.all(m["final_error_rotation_deg"][c] <= CONFIG.tol_r_deg)
    # PD stops on its measured error, after the true error entered the tolerance or close to it.
    assert np.all(m["steps_to_done"][c] >= 1)
    assert np.median(m["steps_to_converge"][c]) < CONFIG.servo_steps / 2


def test_success_falls_as_noise_rises(engine, keys, low_run, high_run):
    mid = engine.run(keys, make_params(**MID))
    rates = [np.mean(success(m)) for m in (low_run, mid, high_run)]
    assert rates[0] >= rates[1] >= rates[2], rates
    assert rates[0] - rates[2] >= 0.5, rates
    # The final error grows with the noise too (medians over all worlds).
    err = [np.median(m["final_error_translation_m"]) for m in (low_run, high_run)]
    assert err[1] > err[0], err


def test_same_keys_same_result(engine, keys, low_run):
    again = engine.run(keys, make_params(**LOW))
    for name in low_run:
        np.testing.assert_array_equal(again[name], low_run[name], err_msg=name)


def test_per_world_params_equal_separate_runs(engine, keys, low_run, high_run):
    """A (B,) leaf gives each world its own value: one batch can hold several sweep cells."""
    lo, hi = make_params(**LOW), make_params(**HIGH)
    first_half = jnp.arange(B) < B // 2
    mixed = jax.tree_util.tree_map(lambda a, b: jnp.where(first_half, a, b), lo, hi)
    m = engine.run(keys, mixed)
    half = B // 2
    for name in m:
        np.testing.assert_array_equal(m[name][:half], low_run[name][:half], err_msg=name)
        np.testing.assert_array_equal(m[name][half:], high_run[name][half:], err_msg=name)


def test_gains_are_traced_and_matter(engine, keys, low_run):
    """kp = 0 never moves the body: nothing converges that did not start converged."""
    m = engine.run(keys, make_params(kp=0.0, kd=0.0, **LOW))
    np.testing.assert_array_equal(m["d_t"], low_run["d_t"])  # identification unaffected
    np.testing.assert_allclose(
        m["final_error_translation_m"], m["initial_error_translation_m"], atol=1e-5
    )
    assert not np.any(m["converged"])


def test_rollouts_are_key_reuse_clean(engine):
    keys = jax.random.split(jax.random.key(4), 4)  # fresh: the module's keys were used above
    params = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (4,)), make_params(**LOW))
    # ... and the default engine (the reprojection estimator, the reference re-measured
    # through the poses: its passes replay the same loop key through jax.random.clone)
    default = make_engine(dataclasses.replace(CONFIG, estimator="reprojection"), devices=1)
    with jax.debug_key_reuse(True):
        jax.make_jaxpr(jax.vmap(engine.kernels.run))(keys, params)
        jax.make_jaxpr(jax.vmap(default.kernels.run))(jax.random.clone(keys), params)

        # The check is live: a kernel that reuses a key is caught.
        def reuse(k):
            return jax.random.normal(k) + jax.random.normal(k)

        with pytest.raises(Exception, match="(?i)key"):
            jax.make_jaxpr(reuse)(keys[0])


def test_bad_input_fails_clearly(engine, keys):
    with pytest.raises(ValueError, match="keys"):
        engine.run(jnp.zeros((B, 3), jnp.float32))
    bad = dataclasses.replace(make_params(**LOW), kp=jnp.ones(B + 1))
    with pytest.raises(ValueError, match="leading axis"):
        engine.run(keys, bad)
    with pytest.raises(ValueError, match="TrackerProfile"):
        make_params(no_such_field=1.0)
    with pytest.raises(ValueError, match="num_keypoints"):
        EngineConfig(num_keypoints=2)
    with pytest.raises(ValueError, match="devices"):
        make_engine(CONFIG, devices=len(jax.devices()) + 1)


@pytest.mark.slow
def test_chunked_donated_path_equals_servo(engine, keys):
    """servo_init + advance (two donated chunks) + finish == servo, with the oracle
    identification (true configuration space, M = I): every world converges."""
    params = make_params(**LOW)
    ident = engine.identify_oracle(keys, params)
    assert np.all(np.asarray(ident.dims_correct))
    whole = engine.servo(keys, ident, params)
    problem, carry = engine.servo_init(keys, ident, params)
    k = CONFIG.servo_steps // 3
    carry = engine.advance(problem, carry, k)
    carry = engine.advance(problem, carry, CONFIG.servo_steps - k)
    parts = engine.finish(problem, carry)
    for f in dataclasses.fields(whole):
        got, want = np.asarray(getattr(parts, f.name)), np.asarray(getattr(whole, f.name))
        if np.issubdtype(want.dtype, np.floating):  # accumulated sums: last-bit differences
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9, err_msg=f.name)
        else:
            np.testing.assert_array_equal(got, want, err_msg=f.name)
    assert np.mean(np.asarray(whole.converged)) >= 0.9
