"""PoseEstimator (kpservo.pipeline.estimate): the host side around the compiled kernel, and the
real-time loop's cheaper static settings."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from kpservo.geometry import Pose
from kpservo.geometry.reprojection import ReprojectionNoise, estimate_pose_reprojection
from kpservo.geometry.so3 import exp as so3_exp
from kpservo.pipeline.estimate import (
    REALTIME_ESTIMATOR,
    PoseEstimator,
    PoseEstimatorConfig,
    _estimate_reprojection,
    bucket_size,
)

INTR = np.array([460.0, 460.0, 319.5, 199.5])


def _scene(seed: int, n: int = 300, outliers: float = 0.1):
    """A textured plate ~0.9 m below the camera, tilted a little, moved by a small turn: the
    reference points, the current keypoints (0.2 px noise) and depths (1 % noise), outliers
    (keypoints 5–20 px off) and the true pose."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.1, 0.1, (n, 2))
    P0 = np.column_stack([xy, 0.9 + 0.05 * xy[:, 0] + 0.01 * rng.standard_normal(n)])
    r = np.array([0.02, -0.01, 0.3]) * rng.uniform(0.5, 1.0, 3)
    R = np.asarray(so3_exp(r.astype(np.float32)), np.float64)
    t = np.array([0.02, -0.01, 0.01]) * rng.uniform(-1, 1, 3)
    X = P0 @ R.T + t
    uv = X[:, :2] / X[:, 2:] * INTR[:2] + INTR[2:] + 0.2 * rng.standard_normal((n, 2))
    bad = rng.random(n) < outliers
    ang = rng.uniform(0, 2 * np.pi, n)
    uv[bad] += rng.uniform(5, 20, (bad.sum(), 1)) * np.column_stack([np.cos(ang), np.sin(ang)])[bad]
    z = X[:, 2] * (1 + 0.01 * rng.standard_normal(n))
    P = np.column_stack([(uv - INTR[2:]) / INTR[:2] * z[:, None], z]).astype(np.float32)
    return P0.astype(np.float32), P, uv.astype(np.float32), R, t


def _rot_err_deg(Ra, Rb) -> float:
    c = (np.trace(np.asarray(Ra) @ np.asarray(Rb).T) - 1) / 2
    return math.degrees(math.acos(np.clip(c, -1, 1)))


def _padder(m: int):
    return lambda x: np.concatenate([x, np.zeros((m - len(x),) + x.shape[1:], x.dtype)])


def test_call_k_uses_fold_in_of_the_seed_and_the_last_pose():
    """The estimator's k-th call is estimate_pose_reprojection with key fold_in(key(seed), k)
    and the last trusted pose as its second start (the key is folded inside the compiled
    function). The settings make the result depend on the key: two hypotheses, no LM step and
    half the matches outliers, so another key lands 1e-3 or more away; the right key agrees to
    float32 rounding of two separately compiled programs (1e-7 measured; 1e-5 allowed). With
    the default settings every key converges to the same optimum: the right key was 1.1e-5
    away, another 4e-7, so that check could not tell keys apart (and failed at 1e-6)."""
    cfg = PoseEstimatorConfig(num_hypotheses=2, refine_iterations=0, min_inliers=3)
    est = PoseEstimator(cfg, INTR, seed=3)
    prev, prev_ok = Pose(np.eye(3, dtype=np.float32), np.zeros(3, np.float32)), False
    other_key_gap = []
    for k in range(3):
        P0, P, uv, _, _ = _scene(k, outliers=0.5)
        got = est(P0, P, np.ones(len(P0), bool), uv=uv)
        pad = _padder(bucket_size(len(P0)))  # the estimator pads to its bucket; so the reference
        noise = ReprojectionNoise.default(cfg.pixel_sigma_px, cfg.prior_sigma_rel, cfg.cauchy_px)
        ref, other = (
            estimate_pose_reprojection(
                jax.random.fold_in(jax.random.key(3), k + shift),
                pad(P0),
                pad(uv),
                pad(P[:, 2]),
                pad(np.ones(len(P0), bool)),
                INTR,
                prev,
                prev_ok,
                num_hypotheses=cfg.num_hypotheses,
                threshold=cfg.threshold_m,
                min_inliers=cfg.min_inliers,
                iterations=cfg.refine_iterations,
                inlier_px=cfg.inlier_px,
                noise=noise,
            )
            for shift in (0, 7)
        )
        assert got.ok == bool(ref.ok)
        np.testing.assert_allclose(got.R, np.asarray(ref.pose.R), atol=1e-5)
        np.testing.assert_allclose(got.t, np.asarray(ref.pose.t), atol=1e-5)
        np.testing.assert_array_equal(got.inliers, np.asarray(ref.inliers)[: len(P0)])
        other_key_gap.append(float(np.abs(got.R - np.asarray(other.pose.R)).max()))
        if got.ok:
            prev, prev_ok = Pose(got.R.astype(np.float32), got.t.astype(np.float32)), True
    assert prev_ok and min(other_key_gap) > 1e-3, other_key_gap


def test_no_recompilation_within_a_bucket():
    """Point counts within one bucket, a start or none, fresh keys: one compiled function."""
    est = PoseEstimator(PoseEstimatorConfig(num_hypotheses=32, refine_iterations=2), INTR)
    P0, P, uv, _, _ = _scene(0, n=300)
    est(P0, P, np.ones(300, bool), uv=uv)
    size = _estimate_reprojection._cache_size()
    est.reset()
    for n in (300, 290, 257, 511):
        P0, P, uv, _, _ = _scene(n, n=n)
        assert bucket_size(n) == 512
        est(P0, P, np.ones(n, bool), uv=uv)
    assert _estimate_reprojection._cache_size() == size


@pytest.mark.parametrize("outliers", [0.0, 0.3])
def test_realtime_settings_match_the_default(outliers):
    """REALTIME_ESTIMATOR (fewer hypotheses and LM steps) gives the default's poses: within
    0.1° and 1 mm of it on every frame, and no farther from the truth, with and without
    30 % outliers. The per-frame gap is float32 rounding along two LM paths: 0.040° at most
    under XLA:CPU's fusion emitters, 0.049–0.052° under the legacy emitters kpservo selects
    (docs/architecture.md, "XLA:CPU flags"), against per-frame errors from the truth of
    0.15–0.17° (median) and 0.47° (max) for both settings."""
    default = PoseEstimator(PoseEstimatorConfig(), INTR)
    fast = PoseEstimator(REALTIME_ESTIMATOR, INTR)
    assert REALTIME_ESTIMATOR.refine == PoseEstimatorConfig().refine == "reprojection"
    err_d, err_f = [], []
    for seed in range(20):
        P0, P, uv, R, t = _scene(seed, outliers=outliers)
        a = default(P0, P, np.ones(len(P0), bool), uv=uv)
        b = fast(P0, P, np.ones(len(P0), bool), uv=uv)
        assert a.ok and b.ok
        assert _rot_err_deg(a.R, b.R) < 0.1
        assert np.linalg.norm(a.t - b.t) < 1e-3
        err_d.append(_rot_err_deg(a.R, R))
        err_f.append(_rot_err_deg(b.R, R))
    assert np.median(err_f) <= np.median(err_d) + 0.01
    assert max(err_f) < 0.5
