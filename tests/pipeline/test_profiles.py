"""Tracker-profile measurement (kpservo.pipeline.profiles): geometry, estimators on synthetic
reports with known parameters, and one tiny rendered sequence through real trackers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kpservo.batch.ablation import load_profile
from kpservo.pipeline import profiles
from kpservo.sim.tshape import TShapeConfig, camera_pose_in_plane, sample_top_face

CFG = TShapeConfig(fovy_deg=35.0, slide_range_m=0.08, hinge_range_deg=120.0)
K = np.array([500.0, 500.0, 319.5, 199.5])


def _pose(seed=0):
    """A tilted camera looking at the T: T_cam_B as (R, t)."""
    rng = np.random.default_rng(seed)
    T = camera_pose_in_plane(math.radians(25.0), rng.uniform(0, 6.28), rng.uniform(0, 6.28), 1.0)
    R_wc, c = np.asarray(T.R), np.asarray(T.t)
    th = 0.4
    Rz = np.array([[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1]])
    # T_cam_B = T_cam_W ∘ T_W_B with T_W_B = (Rz, (0.03, -0.02, 0))
    R = R_wc.T @ Rz
    t = R_wc.T @ (np.array([0.03, -0.02, 0.0]) - c)
    return R, t


def test_backprojection_inverts_projection_on_the_top_face():
    R, t = _pose()
    P = sample_top_face(CFG, 200, seed=3)
    uv, z = profiles.project_body(P, R, t, K)
    assert np.all(z > 0)
    P_back, on = profiles.backproject_to_top_face(uv, R, t, K, CFG.thickness_m, CFG.bar_size_m,
                                                   CFG.stem_size_m)  # fmt: skip
    assert np.all(on)
    np.testing.assert_allclose(P_back, P, atol=1e-9)


def test_backprojection_flags_pixels_off_the_t():
    R, t = _pose(1)
    # In the notch beside the stem (outside the outline) and far outside the body.
    off = np.array([[0.08, -0.12, CFG.thickness_m], [0.4, 0.4, CFG.thickness_m]])
    uv, _ = profiles.project_body(off, R, t, K)
    _, on = profiles.backproject_to_top_face(uv, R, t, K, CFG.thickness_m, CFG.bar_size_m,
                                              CFG.stem_size_m)  # fmt: skip
    assert not np.any(on)


def _synthetic(rng, F=80, N=300, sigma=0.7, out_rate=0.08, r_max=40.0, drop=0.04, s=0.02,
               e=0.25, depth=0.004, stride=1):  # fmt: skip
    """Reports drawn from exactly the observation model's law (kpservo.sim.observe)."""
    uv_true = rng.uniform(50, 500, (F, N, 2))
    occluded = np.zeros(N, bool)
    rep = np.zeros((F, N), bool)
    uv = np.zeros((F, N, 2))
    r_min = max(3.0, 6 * sigma)
    for k in range(F):
        r = rng.random(N)
        occluded = np.where(occluded, r >= e, r < s)
        dropped = rng.random(N) < drop
        rep[k] = ~occluded & ~dropped
        noise = sigma * rng.standard_normal((N, 2))
        is_out = rng.random(N) < out_rate
        rad = np.sqrt(r_min**2 + rng.random(N) * (r_max**2 - r_min**2))
        ang = rng.uniform(0, 2 * np.pi, N)
        jump = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
        uv[k] = uv_true[k] + np.where(is_out[:, None], jump, noise)
    rel = depth * rng.standard_normal((F, N))
    return profiles.SequenceRecord(uv, uv_true, rep, np.ones((F, N), bool), rel, stride)


def test_estimate_profile_recovers_the_parameters_it_was_drawn_with():
    rng = np.random.default_rng(0)
    recs = [_synthetic(rng) for _ in range(3)]
    est = profiles.estimate_profile(recs, outlier_px=3.0)
    assert est.pixel_sigma_px == pytest.approx(0.7, rel=0.04)
    assert est.outlier_rate == pytest.approx(0.08, abs=0.006)
    assert est.outlier_radius_px == pytest.approx(40.0, rel=0.06)
    assert est.depth_sigma_rel == pytest.approx(0.004, rel=0.04)
    assert est.burst_end_rate == pytest.approx(0.25, rel=0.12)
    assert est.burst_start_rate == pytest.approx(0.02, rel=0.15)
    assert est.dropout_rate == pytest.approx(0.04, abs=0.006)
    assert not est.quantise
    st = est.stats
    assert st["num_reports"] == sum(int(r.reported.sum()) for r in recs)
    assert abs(st["pixel_bias_px"][0]) < 0.02


def test_burst_statistics_counts_runs_exactly():
    # One point: reported at frame 0 (implicit), then . X . X X X . X X  (X = missing).
    miss = np.array([0, 1, 0, 1, 1, 1, 0, 1, 1], bool)
    F = len(miss)
    rec = profiles.SequenceRecord(
        np.zeros((F, 1, 2)), np.zeros((F, 1, 2)), ~miss[:, None], np.ones((F, 1), bool),
        np.zeros((F, 1)),
    )  # fmt: skip
    b = profiles.burst_statistics([rec])
    assert b["num_isolated_gaps"] == 1
    assert b["num_bursts"] == 2 and b["num_bursts_ended"] == 1
    # Informative transitions: the ended run of 3 gives 2 (one stay, one end); the censored run
    # of 2 gives 0 -> e = 1/2.
    assert b["runs_burst_end_rate"] == pytest.approx(0.5)
    # Opportunities: frames 0, 1, 3, 7 (frame 0 is the reference) = 4 of which 2 long starts;
    # s = 2 / 4 / (1 - e) = 1.
    assert b["num_opportunities"] == 4
    assert b["runs_burst_start_rate"] == pytest.approx(1.0)
    assert b["missing_fraction"] == pytest.approx(6 / 9)


def test_lost_for_good_gives_an_absorbing_burst_and_strides_convert_rates():
    F, N = 50, 20
    rep = np.ones((F, N), bool)
    rep[10:, :5] = False  # five points lost at frame 10, never back (plain LK)
    uv = np.zeros((F, N, 2)) + 0.1
    rec = profiles.SequenceRecord(uv, np.zeros((F, N, 2)), rep, np.ones((F, N), bool),
                                   np.zeros((F, N)), stride=1)  # fmt: skip
    est = profiles.estimate_profile([rec])
    assert est.burst_end_rate < 1e-3  # lost points never come back
    # Five of 20 points lost once over 10 chances each: s ≈ 5 / (20 · 10) (MLE of the chain).
    assert est.burst_start_rate == pytest.approx(5 / (5 * 10 + 15 * 49), rel=0.05)
    assert est.dropout_rate < 1e-3
    est3 = profiles.estimate_profile(
        [
            profiles.SequenceRecord(
                rec.uv, rec.uv_true, rec.reported, rec.in_view, rec.depth_rel_error, stride=3
            )
        ]
    )
    assert est3.burst_start_rate == pytest.approx(est.burst_start_rate / 3)


def test_integer_reports_are_detected_as_quantised():
    rng = np.random.default_rng(1)
    rec = _synthetic(rng, F=10, N=50, out_rate=0.0)
    q = profiles.SequenceRecord(np.round(rec.uv), rec.uv_true, rec.reported, rec.in_view,
                                 rec.depth_rel_error)  # fmt: skip
    assert profiles.estimate_profile([q]).quantise
    # Rounding adds uniform noise of variance 1/12 per coordinate.
    est = profiles.estimate_profile([q])
    assert est.pixel_sigma_px == pytest.approx(math.sqrt(0.49 + 1 / 12), rel=0.1)


def test_profile_yaml_round_trips_through_load_profile(tmp_path):
    rng = np.random.default_rng(2)
    est = profiles.estimate_profile([_synthetic(rng, F=20, N=100)])
    path = tmp_path / "synthetic.yaml"
    path.write_text(profiles.profile_yaml("synthetic", est, ["a header", "command: x"]))
    assert path.read_text().startswith("# a header\n")
    prof, p = load_profile(str(path))
    assert p == path
    for k, v in est.profile_fields().items():
        assert getattr(prof, k) == pytest.approx(v, rel=1e-5), k


def test_bad_input_fails_clearly():
    with pytest.raises(ValueError, match="at least one"):
        profiles.estimate_profile([])
    with pytest.raises(ValueError, match="uv_true"):
        profiles.SequenceRecord(np.zeros((2, 3, 2)), np.zeros((2, 4, 2)), np.ones((2, 3), bool),
                                 np.ones((2, 3), bool), np.zeros((2, 3)))  # fmt: skip
    rec = profiles.SequenceRecord(
        np.zeros((2, 3, 2)),
        np.zeros((2, 3, 2)),
        np.zeros((2, 3), bool),
        np.ones((2, 3), bool),
        np.zeros((2, 3)),
    )
    with pytest.raises(ValueError, match="no reports"):
        profiles.estimate_profile([rec])


def test_rendered_sequence_through_real_trackers_and_sift():
    """A few rendered frames: anchored LK is sub-pixel with no outliers, and SIFT's matches
    against I_0 are mostly right; every probe is scored on its own frames."""
    from kpservo.sim.explore import ExploreConfig, explore
    from kpservo.sim.tshape import TShapeWorld
    from kpservo.vision.matchers import make_matcher
    from kpservo.vision.trackers.anchored import AnchoredLKTracker

    cfg = TShapeConfig(seed=5, fovy_deg=35.0, slide_range_m=0.08, hinge_range_deg=120.0)
    with TShapeWorld(cfg) as world:
        u = explore(5, world.joint_range, np.zeros(3), ExploreConfig(steps=6, dt_s=cfg.dt_s))
        probes = [profiles.TrackerProbe("lk_anchored", AnchoredLKTracker(), spacing_px=8),
                  profiles.MatcherProbe("sift", make_matcher("sift"), stride=3)]  # fmt: skip
        recs = profiles.record_profile_sequence(world, u, probes, rng=np.random.default_rng(0))
    lk, sift = recs["lk_anchored"], recs["sift"]
    assert lk.reported.shape[0] == 6 and sift.reported.shape[0] == 2
    assert lk.reported.shape[1] > 30 and np.all(lk.in_view)
    est = profiles.estimate_profile([lk])
    assert est.pixel_sigma_px < 0.2 and est.outlier_rate < 0.02
    # Depth read through a 5×5 median of 2 % i.i.d. noise: about 2 % / 5 · 1.2 (median).
    assert 0.002 < est.depth_sigma_rel < 0.01
    es = profiles.estimate_profile([sift])
    assert es.pixel_sigma_px < 1.0 and es.outlier_rate < 0.3
