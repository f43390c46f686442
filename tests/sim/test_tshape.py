"""The T-shape world: camera model against the renderer, depth, kinematics, construction."""

from __future__ import annotations

import dataclasses
import math

import cv2
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from _sim_corners import measure_corners

from kpservo.geometry.se3 import Pose
from kpservo.pipeline.protocols import Actuator, RGBDSource
from kpservo.sim.render import RGBDRenderer, procedural_texture
from kpservo.sim.tshape import TShapeConfig, TShapeWorld


def _top_mask(world: TShapeWorld) -> np.ndarray:
    r = RGBDRenderer(world.model, world.config.width, world.config.height, samples=0)
    try:
        seg = r.render_segmentation(world.data, world.camera_id)
    finally:
        r.close()
    return seg == world.geom_ids["top"]


CORNER_CONFIGS = [
    TShapeConfig(seed=1, tilt_deg=0.0, yaw_deg=17.0),
    TShapeConfig(seed=4, tilt_deg=30.0),
    TShapeConfig(seed=2),
    TShapeConfig(seed=9, tilt_deg=25.0, width=320, height=240, fovy_deg=60.0),
]


def test_projected_corners_land_on_rendered_corners():
    """Intrinsics from fovy + OpenCV extrinsics + pixel centres at integers: the projected
    3-D corners of the top face match the corners measured in the rasterised mask."""
    errors = []
    for cfg in CORNER_CONFIGS:
        with TShapeWorld(cfg) as w:
            w.reset(seed=3)
            uv, z = w.project_points(w.top_face_corners())
            meas = measure_corners(_top_mask(w), uv)
            errors.append(meas - uv)
    e = np.concatenate(errors)
    assert np.abs(e).max() < 1.0, np.abs(e).max()
    # A half-pixel convention error (cx = W/2) would bias every corner by -0.5 px.
    assert np.all(np.abs(e.mean(axis=0)) < 0.15), e.mean(axis=0)


def _backproject(depth, mask, K):
    v, u = np.nonzero(mask)
    z = depth[v, u].astype(np.float64)
    return np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], axis=1)


@pytest.mark.parametrize("samples", [4, 0])
def test_depth_of_top_face_is_the_true_plane(samples):
    cfg = TShapeConfig(seed=5, tilt_deg=28.0, antialias_samples=samples)
    with TShapeWorld(cfg) as w:
        w.reset(seed=1)
        frame = w.capture(noisy=False)
        mask = _top_mask(w)
        if samples:  # MSAA resolves edge pixels to either surface: drop the 1-px rim
            mask = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        X = _backproject(frame.depth, mask, w.intrinsics)
        assert len(X) > 1000
        c = X.mean(axis=0)
        _, _, vt = np.linalg.svd(X - c)
        rms_fit = np.sqrt(np.mean(((X - c) @ vt[2]) ** 2))
        assert rms_fit < 1e-3, rms_fit
        # ... and that plane is the top face of the true pose.
        T = w.body_pose_cam()
        n = T.R[:, 2]
        d = n @ (T.R @ np.array([0, 0, cfg.thickness_m]) + T.t)
        assert np.sqrt(np.mean((X @ n - d) ** 2)) < 1e-3
        assert abs(abs(vt[2] @ n) - 1) < 1e-6


def test_depth_matches_mujoco_renderer():
    """One-pass depth agrees with mujoco.Renderer's (a second, independent inversion of the
    reversed-Z buffer). Measured: 2.7e-4 relative apart, ours being the one that matches the
    true plane to micrometres (test above)."""
    with TShapeWorld(TShapeConfig(seed=6)) as w:
        frame = w.capture(noisy=False)
        ref = mujoco.Renderer(w.model, w.config.height, w.config.width)
        try:
            ref.update_scene(w.data, camera="cam")
            ref.enable_depth_rendering()
            d = ref.render()
        finally:
            ref.close()
    close = np.abs(frame.depth - d) < 1e-3 * d
    assert close.mean() > 0.99  # edge pixels may resolve differently under MSAA
    assert 0.5 < float(np.median(d)) < 2.0


def test_kinematics_truth_and_twist():
    cfg = TShapeConfig(seed=7)
    with TShapeWorld(cfg) as w:
        u = np.array([0.03, -0.02, 0.3])
        pts = w.top_face_points(50, seed=1)
        T0 = w.body_pose_cam()
        for _ in range(10):
            w.apply(u)
        np.testing.assert_allclose(w.qpos, 10 * cfg.dt_s * u, atol=1e-9)
        T1 = w.body_pose_cam()
        Tq = w.pose_from_q(w.qpos)
        np.testing.assert_allclose(T1.R, Tq.R, atol=1e-12)
        np.testing.assert_allclose(T1.t, Tq.t, atol=1e-12)
        # Relative pose in the ARCHITECTURE convention: p_k = R p_0 + t (camera frame).
        D = w.relative_pose(T1, T0)
        p0 = pts @ T0.R.T + T0.t
        p1 = pts @ T1.R.T + T1.t
        np.testing.assert_allclose(p0 @ D.R.T + D.t, p1, atol=1e-12)
        angle_deg = math.degrees(math.acos((np.trace(D.R) - 1) / 2))
        assert math.isclose(angle_deg, math.degrees(10 * cfg.dt_s * u[2]), abs_tol=1e-6)
        # Twist: finite difference of body points equals w x p + v.
        q = w.qpos
        h = 1e-6
        pa = pts @ w.pose_from_q(q).R.T + w.pose_from_q(q).t
        Tb = w.pose_from_q(q + h * u)
        pb = pts @ Tb.R.T + Tb.t
        tw = w.body_twist_cam(u)
        np.testing.assert_allclose((pb - pa) / h, np.cross(tw[:3], pa) + tw[3:], atol=1e-6)
        # F: hinge axis = plane normal = camera-frame z of B; origin on the hinge axis.
        F = w.joint_frame()
        np.testing.assert_allclose(F.R[:, 2], T1.R[:, 2], atol=1e-12)
        hinge_cam = T1.R @ np.array([*cfg.hinge_xy_m, 0.0]) + T1.t
        np.testing.assert_allclose(F.t, hinge_cam, atol=1e-12)
        # The paper's adjoint relation: u is the twist [(0, 0, w); (v1, v2, 0)] in F, and
        # Ad(T_cam_F) maps it to the camera-frame twist (kpservo.geometry's adjoint).
        Ad = np.asarray(Pose(jnp.asarray(F.R), jnp.asarray(F.t)).adjoint(), float)
        tw_F = np.array([0.0, 0.0, u[2], u[0], u[1], 0.0])
        np.testing.assert_allclose(Ad @ tw_F, w.body_twist_cam(u), atol=1e-6)


def test_joint_limits_hold_and_actuator_mode_lags():
    with TShapeWorld(TShapeConfig(seed=1)) as w:
        for _ in range(30):
            w.apply(np.array([0.2, -0.2, 2.0]))
        lo, hi = w.joint_range[:, 0], w.joint_range[:, 1]
        span = hi - lo
        assert np.all(w.qpos <= hi + 0.02 * span) and np.all(w.qpos >= lo - 0.02 * span)
    cfg = TShapeConfig(seed=1, velocity_mode="actuator")
    with TShapeWorld(cfg) as w:
        u = np.array([0.02, 0.01, 0.1])
        w.apply(u)
        first = w.qpos.copy()
        assert np.all(first < cfg.dt_s * u) and np.all(first > 0.5 * cfg.dt_s * u)
        for _ in range(5):
            w.apply(u)
        np.testing.assert_allclose(w.data.qvel, u, rtol=1e-6)


def test_visibility_by_depth_test():
    with TShapeWorld(TShapeConfig(seed=8, tilt_deg=20.0)) as w:
        w.reset(seed=2)
        frame = w.capture(noisy=False)
        top = w.top_face_points(200, seed=3)
        # Interior points (away from the edges, where MSAA depth may belong to either side).
        inner = top[np.abs(top[:, 1]) < 0.02]
        assert w.visible(inner, frame.depth).all()
        bottom = inner.copy()
        bottom[:, 2] = 0.0  # the bottom face is hidden under the top face
        assert not w.visible(bottom, frame.depth).any()


def test_capture_frame_protocols_noise_and_determinism():
    cfg = TShapeConfig(seed=3)
    with TShapeWorld(cfg) as w:
        assert isinstance(w, RGBDSource) and isinstance(w, Actuator) and w.num_inputs == 3
        clean = w.capture(noisy=False)
        noisy = w.capture()
        assert clean.rgb.shape == (400, 640, 3) and clean.rgb.dtype == np.uint8
        assert noisy.depth.shape == (400, 640) and noisy.depth.dtype == np.float32
        assert (clean.index, noisy.index) == (0, 1)
        ok = clean.depth > 0
        rel = (noisy.depth[ok] - clean.depth[ok]) / clean.depth[ok]
        assert abs(rel.std() - 0.02) < 0.001 and abs(rel.mean()) < 0.001
        w.reset()
        w.capture(noisy=False)
        again = w.capture()
        np.testing.assert_array_equal(again.depth, noisy.depth)
        np.testing.assert_array_equal(again.rgb, noisy.rgb)
    cfg2 = dataclasses.replace(cfg, depth_noise_kind="correlated", depth_hole_rate=0.05)
    with TShapeWorld(cfg2) as w:
        clean = w.capture(noisy=False)
        noisy = w.capture()
        holes = (noisy.depth == 0) & (clean.depth > 0)
        assert abs(holes.mean() - 0.05) < 0.01
        ok = (noisy.depth > 0) & (clean.depth > 0)
        e = np.where(ok, noisy.depth / np.where(ok, clean.depth, 1) - 1, np.nan)
        a, b = e[:, :-1].ravel(), e[:, 1:].ravel()
        good = np.isfinite(a) & np.isfinite(b)
        assert np.corrcoef(a[good], b[good])[0, 1] > 0.8  # neighbours share their error
        assert abs(np.nanstd(e) - 0.02) < 0.004


def test_top_texture_is_rich():
    """Trackers need corners and blobs on the top face: Shi-Tomasi and SIFT find many."""
    with TShapeWorld(TShapeConfig(seed=11, tilt_deg=10.0)) as w:
        frame = w.capture(noisy=False)
        mask = cv2.erode(_top_mask(w).astype(np.uint8), np.ones((5, 5), np.uint8))
    grey = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY)
    corners = cv2.goodFeaturesToTrack(grey, 500, 0.01, 3, mask=mask)
    assert corners is not None and len(corners) >= 40
    kps = cv2.SIFT_create().detect(grey, mask)
    assert len(kps) >= 15
    tex = procedural_texture(0, 256, "body")
    assert tex.std() > 40  # not flat


def test_same_seed_same_world_different_seed_different_plane():
    a, b, c = TShapeConfig(seed=5), TShapeConfig(seed=5), TShapeConfig(seed=6)
    assert a.plane_angles_rad() == b.plane_angles_rad() != c.plane_angles_rad()
    tilt, _, _ = a.plane_angles_rad()
    assert 0 <= tilt <= math.radians(30)
    np.testing.assert_array_equal(procedural_texture(3, 64), procedural_texture(3, 64))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(fovy_deg=0.0), "fovy"),
        (dict(fovy_deg=-10.0), "fovy"),
        (dict(top_texture="/nonexistent/tex.png"), "texture file not found"),
        (dict(background_texture="/nonexistent/bg.png"), "texture file not found"),
        (dict(hinge_xy_m=(0.09, -0.1)), "hinge"),
        (dict(velocity_mode="torque"), "velocity_mode"),
        (dict(depth_noise_kind="speckle"), "kind"),
    ],
)
def test_bad_config_fails_at_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TShapeConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(slide_range_m=0.5, tilt_deg=0.0),  # slides carry the body off the image
        dict(fovy_deg=10.0),  # too narrow a view
        dict(camera_distance_m=0.3),  # too close
    ],
)
def test_plane_that_takes_the_body_out_of_view_fails(kwargs):
    with pytest.raises(ValueError, match="out of view"):
        TShapeWorld(TShapeConfig(seed=0, **kwargs))


def test_texture_file_is_used_on_the_top_face(tmp_path):
    p = tmp_path / "red.png"
    img = np.zeros((64, 64, 3), np.uint8)
    img[..., 2] = 255  # BGR on disk: pure red
    cv2.imwrite(str(p), img)
    with TShapeWorld(TShapeConfig(seed=1, top_texture=str(p))) as w:
        frame = w.capture(noisy=False)
        mask = cv2.erode(_top_mask(w).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    rgb = frame.rgb[mask].astype(float)
    assert rgb[:, 0].mean() > 150 and rgb[:, 1].mean() < 30 and rgb[:, 2].mean() < 30


def test_unreadable_texture_fails(tmp_path):
    p = tmp_path / "not_an_image.png"
    p.write_text("hello")
    with pytest.raises(ValueError, match="not a readable image"):
        TShapeWorld(TShapeConfig(top_texture=str(p)))
