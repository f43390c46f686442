"""The fast engine (closed-form chain physics, fused RANSAC) against today's (mjx.step
substeps, the verbatim pre-speed-issue RANSAC of tests/geometry/_ransac_reference.py) on the
same seeds: identification and servo outcomes equal, floats within float32 rounding."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from kpservo.batch import EngineConfig, make_engine, make_params
from kpservo.batch import kernels as kernels_module


def _reference_module(name: str):
    """tests/geometry/<name>.py as the module ``name`` (registered, so the references' own
    imports of each other by name find it), without adding tests/geometry to the import path."""
    if name in sys.modules:
        return sys.modules[name]
    path = Path(__file__).resolve().parents[1] / "geometry" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


_reference_module("_kabsch_reference")  # imported by name by _ransac_reference
_ransac_reference = _reference_module("_ransac_reference")

B = 8
# The RANSAC-KU estimator: the part the fast engine rewrote (and the one the reference RANSAC
# below replaces). The reprojection fit's accept/reject steps would turn float rounding between
# the two RANSACs into different, equally valid iterates.
CONFIG = EngineConfig(
    num_keypoints=40, num_hypotheses=32, ident_steps=24, servo_steps=30, estimator="ku"
)
NOISE = dict(pixel_sigma_px=0.5, depth_sigma_rel=0.004, outlier_rate=0.1, dropout_rate=0.05)


@pytest.fixture(scope="module")
def runs():
    keys = jax.random.split(jax.random.key(20261217), B)
    params = make_params(**NOISE)
    fast = make_engine(CONFIG, devices=1)
    assert fast.world.physics == "chain"
    out_fast = fast.run(keys, params)
    mp = pytest.MonkeyPatch()

    # The reference predates the static ``scoring``/``unroll`` switches (how the program is laid
    # out, not what it computes): it is called without them.
    def reference(*args, scoring=None, unroll=None, **kwargs):
        return _ransac_reference.ransac_kabsch(*args, **kwargs)

    mp.setattr(kernels_module, "ransac_kabsch", reference)
    try:
        today = make_engine(EngineConfig(**{**CONFIG.__dict__, "physics": "mjx"}), devices=1)
        assert today.world.physics == "mjx"
        out_today = today.run(keys, params)
    finally:
        mp.undo()
    return out_fast, out_today


def test_same_seeds_same_outcomes(runs):
    fast, today = runs
    assert set(fast) == set(today)
    for k in ("d_t", "d_r", "dims_correct", "fit_ok", "converged", "goal_ok", "controlled",
              "steps_to_converge", "steps_to_done", "ransac_failures"):  # fmt: skip
        np.testing.assert_array_equal(fast[k], today[k], err_msg=k)
    assert np.all(fast["ransac_inliers_mean"] > 0)  # the loop ran with real estimates


def test_same_seeds_same_errors_within_float_rounding(runs):
    fast, today = runs
    for k, v in fast.items():
        if np.issubdtype(np.asarray(v).dtype, np.floating):
            np.testing.assert_allclose(v, today[k], rtol=2e-3, atol=2e-5, err_msg=k)
