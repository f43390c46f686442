"""The world axis sharded over several devices gives the same answers as one device.

Runs in a subprocess: ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` must be set before
jax is imported, and this test process imported jax long ago.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent(
    """
    import json
    import jax
    import numpy as np
    from kpservo.batch import EngineConfig, make_engine, make_params

    assert len(jax.devices()) == 4, jax.devices()
    # reference_passes=0: I_0's averaged depth is elementwise, so P0 must match exactly; the
    # passes re-measure it through poses whose round-off depends on the batching
    cfg = EngineConfig(num_keypoints=32, num_hypotheses=16, ident_steps=60, servo_steps=60,
                       reference_passes=0)
    params = make_params(pixel_sigma_px=0.3, depth_sigma_rel=0.001, outlier_rate=0.05)
    keys = jax.random.split(jax.random.key(7), 8)
    out = {}

    sharded = make_engine(cfg)  # all 4 devices
    ident = sharded.identify(keys, params)
    shards = ident.P0.addressable_shards
    out["num_shards"] = len(shards)
    out["shard_devices"] = sorted({str(s.device) for s in shards})
    out["shard_shapes"] = sorted({tuple(s.data.shape) for s in shards})
    servo = sharded.servo(keys, ident, params)
    out["servo_shards"] = len(servo.converged.addressable_shards)

    single = make_engine(cfg, devices=1)
    ident1 = single.identify(keys, params)
    servo1 = single.servo(keys, ident1, params)

    same = {}
    for name in ("d_t", "d_r", "dims_correct", "fit_ok", "ransac_failures"):
        same[name] = bool(np.array_equal(np.asarray(getattr(ident, name)),
                                         np.asarray(getattr(ident1, name))))
    same["P0"] = bool(np.array_equal(np.asarray(ident.P0), np.asarray(ident1.P0)))
    same["M_maxdiff"] = float(np.max(np.abs(np.asarray(ident.M) - np.asarray(ident1.M))))
    for name in ("converged", "ransac_failures"):
        same["servo_" + name] = bool(np.array_equal(np.asarray(getattr(servo, name)),
                                                    np.asarray(getattr(servo1, name))))
    same["servo_steps_maxdiff"] = int(np.max(np.abs(
        np.asarray(servo.steps_to_converge) - np.asarray(servo1.steps_to_converge))))
    same["final_error_maxdiff"] = float(np.max(np.abs(
        np.asarray(servo.final_error_t_m) - np.asarray(servo1.final_error_t_m))))
    out["same"] = same
    out["converged"] = float(np.mean(np.asarray(servo1.converged)))

    try:
        sharded.identify(keys[:6], params)
        out["bad_batch_error"] = None
    except ValueError as e:
        out["bad_batch_error"] = str(e)
    print("RESULT " + json.dumps(out))
    """
)


@pytest.mark.slow
def test_sharded_over_four_cpu_devices_equals_one_device():
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    env["XLA_FLAGS"] = flags.strip()
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=1800
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    out = json.loads(line[len("RESULT ") :])

    # Every device holds its own contiguous quarter of the worlds.
    assert out["num_shards"] == 4
    assert len(out["shard_devices"]) == 4
    assert out["shard_shapes"] == [[2, 32, 3]]
    assert out["servo_shards"] == 4
    # Identical results to the unsharded run: discrete outcomes exactly; M (entries ~1) and the
    # final errors to float32 round-off grown through the pose fits, since XLA batches the
    # solves differently (2 worlds a device vs 8). M moves most (0.3 % seen): the estimator keeps
    # the better of two Levenberg–Marquardt starts, and where they tie within round-off a frame
    # can land in the other of planar PnP's two nearby minima.
    # The convergence step of a world may move by one step the same way: it is the first step
    # of the hold window, and an error that sits on the tolerance within round-off can enter it
    # one step apart (seen on one world after the LM normal equations were written out as
    # reductions; converged and failures stayed equal).
    same = out["same"]
    tol = {"M_maxdiff": 1e-2, "final_error_maxdiff": 1e-5, "servo_steps_maxdiff": 1}
    bad = {k: v for k, v in same.items() if not (v <= tol[k] if k in tol else v is True)}
    assert not bad, (bad, same)
    assert out["converged"] >= 0.5  # a meaningful comparison: most worlds do converge
    assert out["bad_batch_error"] is not None and "multiple" in out["bad_batch_error"]
