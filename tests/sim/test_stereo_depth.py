"""The stereo depth model at both levels: pixel (sim.render.DepthNoise kind "stereo") and
keypoint (sim.observe's stereo terms), against the closed-form σ_z = z² σ_d / (f b)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpservo.geometry.se3 import Pose
from kpservo.sim.observe import ObsState, TrackerProfile, observe, sample_top_face
from kpservo.sim.render import DepthNoise, apply_depth_noise, static_depth_field

F_PX, B_M = 500.0, 0.075


def _stereo(**kw) -> DepthNoise:
    base = dict(kind="stereo", focal_px=F_PX, baseline_m=B_M, corr_px=6.0, hole_rate=0.0,
                flying_px=0, scale_bias=0.0)  # fmt: skip
    return DepthNoise(**(base | kw))


def _frames(noise: DepthNoise, z: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    static = static_depth_field(noise, z.shape, seed)
    rng = np.random.default_rng(seed + 1)
    return np.stack([apply_depth_noise(z, noise, rng, static) for _ in range(n)])


def test_pixel_sigma_follows_disparity_and_static_part_survives_averaging():
    z = np.full((200, 240), 1.5, np.float32)
    noise = _stereo(disparity_sigma_px=0.2, static_fraction=0.7)
    D = _frames(noise, z, 40)
    expect = 1.5**2 * 0.2 / (F_PX * B_M)  # metres
    assert D[0].std() == pytest.approx(expect, rel=0.1)
    # the mean of many still frames keeps the static share: sqrt(0.7) of the error
    assert D.mean(0).std() == pytest.approx(np.sqrt(0.7 + 0.3 / 40) * expect, rel=0.1)
    # and the frame-to-frame differences carry only the jitter: sqrt(2 * 0.3)
    assert (D[1] - D[0]).std() == pytest.approx(np.sqrt(0.6) * expect, rel=0.1)


def test_pixel_scale_bias_holes_and_spatial_correlation():
    z = np.full((200, 240), 1.0, np.float32)
    D = _frames(_stereo(disparity_sigma_px=0.1, scale_bias=0.005, hole_rate=0.05), z, 1)[0]
    has = D > 0
    assert 1 - has.mean() == pytest.approx(0.05, abs=0.01)
    assert np.median(D[has]) == pytest.approx(1.005, abs=5e-4)
    e = D - np.median(D[has])
    both = has[:, 1:] & has[:, :-1]
    neighbours = np.corrcoef(e[:, 1:][both], e[:, :-1][both])[0, 1]
    assert neighbours > 0.9  # a 6 px field: neighbours share their error
    far = has[:, 60:] & has[:, :-60]
    assert abs(np.corrcoef(e[:, 60:][far], e[:, :-60][far])[0, 1]) < 0.2


def test_flying_pixels_only_near_the_depth_edge_and_between_the_surfaces():
    z = np.full((100, 100), 1.0, np.float32)
    z[:, 50:] = 1.2
    noise = _stereo(disparity_sigma_px=0.0, flying_px=3, flying_fraction=0.5)
    D = _frames(noise, z, 1)[0]
    off = np.abs(D - z) > 1e-4
    cols = np.nonzero(off.any(0))[0]
    assert off.sum() > 0 and cols.min() >= 49 - 3 and cols.max() <= 50 + 3
    assert np.all((D[off] > 1.0) & (D[off] < 1.2))


def test_quantised_disparity_and_clean_when_silent():
    z = np.linspace(0.8, 1.2, 100 * 120, dtype=np.float32).reshape(100, 120)
    D = _frames(_stereo(disparity_sigma_px=0.0, subpixel_bits=3), z, 1)[0]
    d = F_PX * B_M / D
    np.testing.assert_allclose(d * 8, np.round(d * 8), atol=2e-3)
    np.testing.assert_array_equal(_frames(_stereo(disparity_sigma_px=0.0), z, 1)[0], z)


def test_stereo_needs_its_camera_and_names_bad_values():
    with pytest.raises(ValueError, match="focal_px"):
        DepthNoise(kind="stereo")
    with pytest.raises(ValueError, match="static_fraction"):
        _stereo(static_fraction=1.5)
    with pytest.raises(ValueError, match="kind"):
        DepthNoise(kind="tof")
    with pytest.raises(ValueError, match="static field"):
        apply_depth_noise(np.ones((4, 4), np.float32), _stereo(), np.random.default_rng(0))


def _fronto(z: float) -> Pose:
    # the T's top face facing the camera at depth ~z (body z axis toward the camera)
    R = jnp.diag(jnp.array([1.0, -1.0, -1.0]))
    return Pose(R, jnp.array([0.0, 0.0, z]))


INTR = jnp.array([F_PX, F_PX, 320.0, 200.0, 640.0, 400.0], jnp.float32)


def test_keypoint_stereo_sigma_static_share_and_bias():
    pts = sample_top_face(jax.random.key(0), 400)
    base = TrackerProfile(pixel_sigma_px=0.0, depth_sigma_rel=0.0)
    prof = dataclasses.replace(base, depth_disparity_sigma_px=0.2, depth_static_fraction=0.6)
    T = _fronto(1.5)
    k_frames = jax.random.split(jax.random.key(1), 2)

    def two_frames(cam_key):  # one camera (static field), two frames of the still body
        st = ObsState.init(400, cam_key)
        outs = [observe(k, prof, T, pts, INTR, st) for k in k_frames]
        return outs[0][1][:, 2], outs[1][1][:, 2], outs[0][2] & outs[1][2]

    _, P0, v0, _ = observe(k_frames[0], base, T, pts, INTR, ObsState.init(400))
    z1, z2, v = jax.vmap(two_frames)(jax.random.split(jax.random.key(7), 24))
    ok = np.asarray(v & v0[None])
    z0 = np.broadcast_to(np.asarray(P0[:, 2]), ok.shape)
    e1, e2 = (np.asarray(z1) - z0)[ok], (np.asarray(z2) - z0)[ok]
    expect = 1.5**2 * 0.2 / (F_PX * B_M)
    assert np.concatenate([e1, e2]).std() == pytest.approx(expect, rel=0.15)
    # two frames of a still body share the static field: correlation = the static share
    assert np.corrcoef(e1, e2)[0, 1] == pytest.approx(0.6, abs=0.1)
    # different cameras (static keys) have unrelated fields
    e_cam0 = (np.asarray(z1[0]) - z0[0])[ok[0] & ok[1]]
    e_cam1 = (np.asarray(z1[1]) - z0[1])[ok[0] & ok[1]]
    assert abs(np.corrcoef(e_cam0, e_cam1)[0, 1]) < 0.4
    biased = dataclasses.replace(base, depth_scale_bias=0.01)
    _, Pb, vb, _ = observe(k_frames[0], biased, T, pts, INTR, ObsState.init(400))
    m = np.asarray(vb & v0)
    np.testing.assert_allclose(np.asarray(Pb[:, 2])[m], 1.01 * np.asarray(P0[:, 2])[m], rtol=1e-5)
