"""The MuJoCo RVR+ twin: nonholonomic kinematics against closed forms, and its RGB-D camera."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from kpservo.geometry.se2 import integrate as integrate_se2
from kpservo.pipeline.protocols import Actuator, RGBDSource
from kpservo.sim.rvr import RVRTwin, RVRTwinConfig, body_velocity

IDEAL = RVRTwinConfig(track_asymmetry=0.0, slip=0.0, icr_offset_m=0.0, width=320, height=200)


@pytest.fixture(scope="module")
def twin():
    with RVRTwin(dataclasses.replace(IDEAL, depth_sigma_rel=0.0)) as t:
        yield t


def test_protocols(twin):
    assert isinstance(twin, RGBDSource) and isinstance(twin, Actuator)
    assert twin.num_inputs == 2


def test_straight_drive_moves_along_heading():
    tw = RVRTwin(IDEAL)
    th0 = math.radians(30)
    tw.reset(pose_2d=np.array([0.1, -0.05, th0]))
    for _ in range(16):
        tw.apply(np.array([0.05, 0.0]), 0.1)
    x, y, th = tw.pose_2d
    np.testing.assert_allclose(
        [x - 0.1, y + 0.05], 0.08 * np.array([math.cos(th0), math.sin(th0)]), atol=1e-12
    )
    assert th == pytest.approx(th0, abs=1e-12)
    assert tw.time == pytest.approx(1.6)
    # MuJoCo's body pose agrees with the planar state.
    T = tw.T_W_B()
    np.testing.assert_allclose(np.asarray(T.t), [x, y, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.asarray(T.R)[:2, 0], [math.cos(th), math.sin(th)], atol=1e-12)


def test_straight_drive_with_slip_and_asymmetry_matches_closed_form():
    cfg = dataclasses.replace(IDEAL, slip=0.05, track_asymmetry=0.02)
    tw = RVRTwin(cfg)
    v, T = 0.2, 2.0
    for _ in range(20):
        tw.apply(np.array([v, 0.0]), T / 20)
    # Constant twist: v_x = (1 - s) v, w = (1 - s) v a / b: an arc of radius v_x / w.
    vx = (1 - cfg.slip) * v
    w = (1 - cfg.slip) * v * cfg.track_asymmetry / cfg.track_width_m
    r = vx / w
    np.testing.assert_allclose(
        tw.pose_2d, [r * math.sin(w * T), r * (1 - math.cos(w * T)), w * T], atol=1e-12
    )
    assert tw.pose_2d[1] > 0, "a faster right tread drifts left"


def test_turn_in_place_ideal_does_not_translate():
    tw = RVRTwin(IDEAL)
    for _ in range(36):
        tw.apply(np.array([0.0, 0.5]), 0.1)
    x, y, th = tw.pose_2d
    assert th == pytest.approx(1.8, abs=1e-12) and th > 0
    assert math.hypot(x, y) < 1e-12
    tw.apply(np.array([0.0, -0.5]), 0.2)
    assert tw.pose_2d[2] == pytest.approx(1.7, abs=1e-12)


def test_turn_in_place_translation_is_only_the_configured_slip():
    cfg = dataclasses.replace(IDEAL, slip=0.1, icr_offset_m=0.01)
    tw = RVRTwin(cfg)
    for _ in range(36):
        tw.apply(np.array([0.0, 0.5]), 0.1)
    dth = (1 - cfg.slip) * 0.5 * 3.6
    assert tw.pose_2d[2] == pytest.approx(dth, abs=1e-12)
    # Pivoting about a point d ahead moves the centre along a circle of radius d: chord.
    chord = 2 * cfg.icr_offset_m * math.sin(dth / 2)
    assert math.hypot(*tw.pose_2d[:2]) == pytest.approx(chord, abs=1e-12)


def test_integrator_against_fine_euler():
    rng = np.random.default_rng(3)
    for _ in range(20):
        pose, twist, dt = rng.normal(size=3), rng.normal(size=3), 0.3
        p = pose.copy()
        n = 20000
        for _ in range(n):  # forward Euler, float64, converges to the exact flow
            c, s = math.cos(p[2]), math.sin(p[2])
            p = p + dt / n * np.array(
                [c * twist[0] - s * twist[1], s * twist[0] + c * twist[1], twist[2]]
            )
        np.testing.assert_allclose(integrate_se2(pose, twist, dt), p, atol=1e-4)
    # Zero yaw rate takes the Taylor branch without loss.
    np.testing.assert_allclose(
        integrate_se2(np.zeros(3), np.array([1.0, 0.5, 1e-12]), 2.0), [2.0, 1.0, 2e-12], atol=1e-9
    )


def test_saturation_and_bad_input():
    cfg = RVRTwinConfig()
    assert (
        body_velocity(np.array([5.0, 0.0]), dataclasses.replace(cfg, track_asymmetry=0, slip=0))[0]
        == 2.0
    )
    tw = RVRTwin(IDEAL)
    with pytest.raises(ValueError, match="finite"):
        tw.apply(np.array([np.nan, 0.0]), 0.1)
    with pytest.raises(ValueError, match=r"\(2,\)"):
        tw.apply(np.zeros(3), 0.1)
    with pytest.raises(ValueError, match="dt"):
        tw.apply(np.zeros(2), 0.0)
    with pytest.raises(ValueError, match="slip"):
        RVRTwinConfig(slip=1.5)


def test_intrinsics_from_fovy():
    cfg = RVRTwinConfig(fovy_deg=50.0, width=640, height=400)
    k = cfg.intrinsics()
    assert k.fy == pytest.approx(200.0 / math.tan(math.radians(25.0)))
    assert k.fx == k.fy and (k.cx, k.cy) == (319.5, 199.5)


def test_capture_and_floor_depth_full_size():
    cfg = RVRTwinConfig(camera_height_m=1.2, depth_sigma_rel=0.02)
    with RVRTwin(cfg) as tw:
        tw.set_pose_2d(np.array([0.2, 0.1, 0.0]))
        f = tw.capture()
        clean = tw.capture(noisy=False)
    assert f.rgb.shape == (400, 640, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == (400, 640) and f.depth.dtype == np.float32
    assert np.all(np.isfinite(f.depth)) and np.all(f.depth > 0)
    assert f.intrinsics == cfg.intrinsics() and (f.index, clean.index) == (0, 1)
    # Floor = camera height (z-depth, not ray length) away from the corners of the robot.
    assert tw.project_points(tw.top_plate_corners())[0][:, 1].min() > 60  # rows < 40: floor
    np.testing.assert_allclose(clean.depth[:40, :], 1.2, atol=1e-3)
    np.testing.assert_allclose(clean.depth[-30:, :80], 1.2, atol=1e-3)
    # Noise: 2 % of z, zero mean.
    rel = (f.depth[:40] - clean.depth[:40]) / clean.depth[:40]
    assert np.std(rel) == pytest.approx(0.02, rel=0.1) and abs(np.mean(rel)) < 0.002


def test_top_plate_depth_and_projection(twin):
    twin.set_pose_2d(np.array([0.05, -0.03, 0.7]))
    f = twin.capture(noisy=False)
    pts = twin.top_plate_points(200, seed=1) * [0.9, 0.9, 1.0]  # away from the plate's rim
    uv, z = twin.project_points(pts)
    np.testing.assert_allclose(z, twin.config.camera_height_m - twin.config.height_m, atol=1e-12)
    ui, vi = np.rint(uv).astype(int).T
    np.testing.assert_allclose(f.depth[vi, ui], z, atol=2e-3)
    assert twin.in_view(margin_px=5)


def _lk_against_truth(twin, u, dt, flip_rotation=False):
    """Track the top plate with LK between two renders; median distance (px) between the
    tracked points and their prediction through the plate plane and the true relative pose."""
    twin.set_pose_2d(np.array([0.0, 0.0, 0.3]))
    f0, T0 = twin.capture(noisy=False), twin.body_pose_cam()
    twin.apply(np.asarray(u, float), dt)
    f1, T1 = twin.capture(noisy=False), twin.body_pose_cam()
    g0 = cv2.cvtColor(f0.rgb, cv2.COLOR_RGB2GRAY)
    g1 = cv2.cvtColor(f1.rgb, cv2.COLOR_RGB2GRAY)
    mask = np.zeros_like(g0)
    uv_c, _ = twin.project_points(twin.top_plate_corners(), T0)
    cv2.fillConvexPoly(mask, np.rint(uv_c).astype(np.int32), 255)
    mask = cv2.erode(mask, np.ones((9, 9), np.uint8))
    p0 = cv2.goodFeaturesToTrack(g0, 200, 0.01, 3, mask=mask)
    assert p0 is not None and len(p0) >= 30, "the textured top must give keypoints"
    p1, st, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, None, winSize=(21, 21), maxLevel=3)
    ok = st.ravel() == 1
    uv0, uv1 = p0.reshape(-1, 2)[ok], p1.reshape(-1, 2)[ok]
    k = twin.intrinsics
    z0 = twin.config.camera_height_m - twin.config.height_m
    P0 = np.stack(
        [(uv0[:, 0] - k.cx) / k.fx * z0, (uv0[:, 1] - k.cy) / k.fy * z0, np.full(len(uv0), z0)], 1
    )
    rel = RVRTwin.relative_pose(T1, T0)
    R = np.asarray(rel.R)
    if flip_rotation:
        R = R.T
    P1 = P0 @ R.T + np.asarray(rel.t)
    pred = np.stack([k.fx * P1[:, 0] / P1[:, 2] + k.cx, k.fy * P1[:, 1] / P1[:, 2] + k.cy], 1)
    flow = np.median(np.linalg.norm(uv1 - uv0, axis=1))
    return float(np.median(np.linalg.norm(pred - uv1, axis=1))), float(flow)


def test_image_motion_matches_ground_truth(twin):
    """LK flow on the rendered top follows the true pose: checks the MuJoCo -> OpenCV camera
    conversion, the intrinsics and the sign of the heading."""
    err, flow = _lk_against_truth(twin, [0.1, 0.0], 0.3)
    assert flow > 4, "the robot must visibly move"
    assert err < 0.1, f"translation: median error {err:.3f} px"
    # LK's translational window model costs a little accuracy under rotation.
    err, flow = _lk_against_truth(twin, [0.0, 0.4], 0.2)
    err_flipped, _ = _lk_against_truth(twin, [0.0, 0.4], 0.2, flip_rotation=True)
    assert flow > 1 and err < 0.3, f"rotation: median error {err:.3f} px"
    assert err_flipped > 3 * err, "the heading's sign shows in the image"


def test_same_seed_same_frames():
    cfg = dataclasses.replace(IDEAL, velocity_noise_rel=0.05)
    a, b = RVRTwin(cfg), RVRTwin(cfg)
    for tw in (a, b):
        tw.apply(np.array([0.1, 0.3]), 0.5)
    np.testing.assert_array_equal(a.pose_2d, b.pose_2d)
    fa, fb = a.capture(), b.capture()
    np.testing.assert_array_equal(fa.rgb, fb.rgb)
    np.testing.assert_array_equal(fa.depth, fb.depth)
    a.close(), b.close()
