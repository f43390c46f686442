"""Simulated lens distortion end to end: the T-shape rendered through k1 = −0.25, SIFT matches,
depth, and the pipeline's pose estimator, with the lens model and without it."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

pytestmark = pytest.mark.slow

tshape = pytest.importorskip("kpservo.sim.tshape")

from kpservo.geometry.se3 import as_numpy  # noqa: E402
from kpservo.pipeline.estimate import PoseEstimator, PoseEstimatorConfig  # noqa: E402
from kpservo.sim.camera import LensWarp  # noqa: E402
from kpservo.vision.camera import frame_points  # noqa: E402
from kpservo.vision.matchers import make_matcher  # noqa: E402

K1 = -0.25
# A near camera and slides at 90 % of their range put the body where the lens bends most.
CONFIG = dict(seed=0, tilt_deg=15.0, azimuth_deg=30.0, yaw_deg=10.0, camera_distance_m=0.7,
              slide_range_m=0.08, depth_sigma_rel=0.002)  # fmt: skip
Q = [
    np.array([0.072, 0.072, 0.0]),
    np.array([-0.072, -0.072, 0.6]),
    np.array([0.072, -0.072, -0.7]),
]


def _body_mask(world, pose) -> np.ndarray:
    """(H, W) bool: raw pixels of the top face (its points projected through the lens)."""
    intr = world.intrinsics
    uv, _ = world.project_points(world.top_face_points(4000, seed=1), pose)
    ij = np.rint(uv).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < intr.width) & (ij[:, 1] >= 0) & (ij[:, 1] < intr.height)
    m = np.zeros((intr.height, intr.width), np.uint8)
    m[ij[ok, 1], ij[ok, 0]] = 1
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
    return cv2.erode(m, np.ones((5, 5), np.uint8)) > 0


@pytest.fixture(scope="module")
def distorted():
    world = tshape.TShapeWorld(tshape.TShapeConfig(lens_coeffs=(K1, 0.0, 0.0, 0.0), **CONFIG))
    frames, poses, masks = [], [], []
    for q in Q:
        world.set_joint_positions(q)
        poses.append(world.body_pose_cam())
        frames.append(world.capture(noisy=True))
        masks.append(_body_mask(world, poses[-1]))
    corners = world.top_face_corners()
    world.close()
    return frames, poses, masks, corners


def test_rendered_frames_are_the_pinhole_rendering_through_the_lens(distorted):
    frames, _, _, _ = distorted
    intr = frames[0].intrinsics
    assert intr.distortion.coeffs == (K1, 0.0, 0.0, 0.0)
    # barrel: the raw corners see rays outside the rendering -> black, no depth reading
    assert frames[0].depth[0, 0] == 0 and frames[0].rgb[0, 0].tolist() == [0, 0, 0]
    # the warp samples the ideal pixel cv2.undistortPoints gives for each raw pixel
    warp = LensWarp(intr)
    raw = np.array([[100.0, 50.0], [600.0, 380.0], [320.0, 200.0]])
    ideal = cv2.undistortPoints(raw.reshape(-1, 1, 2), intr.K, intr.distortion.opencv(), None,
                                intr.K, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                                                  1000, 1e-15)).reshape(-1, 2)  # fmt: skip
    r, c = raw[:, 1].astype(int), raw[:, 0].astype(int)
    np.testing.assert_allclose(np.c_[warp.map_u[r, c], warp.map_v[r, c]], ideal, atol=1e-3)


def _top_face_rms_m(R, t, R_true, t_true, corners) -> float:
    d = corners @ (R - R_true).T + (t - t_true)
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def test_lens_model_gives_smaller_pose_errors_on_distorted_frames(distorted):
    frames, poses, masks, corners = distorted
    matcher = make_matcher("sift")
    R0, t0 = as_numpy(poses[0])
    P_ref = corners @ R0.T + t0  # the top face's corners in the reference camera frame
    errors = {}
    for name in ("lens", "pinhole"):
        intr = frames[0].intrinsics if name == "lens" else frames[0].intrinsics.pinhole()
        fr = [dataclasses.replace(f, intrinsics=intr) for f in frames]
        est = PoseEstimator(PoseEstimatorConfig(), intr)
        for k in (1, 2):
            m = matcher.match(fr[0].rgb, fr[k].rgb, masks[0], masks[k])
            P0, v0 = frame_points(fr[0], m.kpts0, method="median", window=5)
            P1, v1 = frame_points(fr[k], m.kpts1, method="median", window=5)
            assert (v0 & v1).sum() >= 40
            est.reset()
            e = est(P0, P1, v0 & v1, uv=m.kpts1, seen=v0)
            assert e.ok
            Rk, tk = as_numpy(poses[k])
            R_true = Rk @ R0.T
            t_true = tk - R_true @ t0
            errors[name, k] = _top_face_rms_m(e.R, e.t, R_true, t_true, P_ref)
            cos = np.clip((np.trace(e.R.T @ R_true) - 1) / 2, -1, 1)
            rot_deg = np.degrees(np.arccos(cos))
            trans_mm = np.linalg.norm(e.t - t_true) * 1e3
            print(
                f"{name} frame {k}: top face {errors[name, k] * 1e3:.2f} mm RMS, rotation "
                f"{rot_deg:.3f} deg, translation {trans_mm:.2f} mm, {(v0 & v1).sum()} points"
            )
    for k in (1, 2):
        # the lens model's error is small in absolute terms and less than half the pinhole's
        assert errors["lens", k] < 3e-3
        assert errors["lens", k] < 0.5 * errors["pinhole", k]
