"""Keypoint-level observation model: what a tracker would report, from the true body pose.

Pure JAX, one instance per call (vmap over worlds, frames or profiles at the call site). For
body-fixed points P_B (N, 3) on the T's top face and the true pose T_cam_B, ``observe`` returns
the tracker's pixels ``uv`` (N, 2), the back-projected 3-D points ``P`` (N, 3, camera frame) and
a validity mask, modelling (in this order):

1. projection through the pinhole intrinsics; a point is observable if it lies in front of the
   camera, inside the image and on a face turned toward the camera;
2. occlusion bursts: a persistent per-point two-state Markov chain (visible -> occluded with
   probability ``burst_start_rate`` per frame, occluded -> visible with ``burst_end_rate``;
   stationary occluded fraction s / (s + e), mean burst length 1 / e frames);
3. i.i.d. dropouts (``dropout_rate`` per point and frame);
4. pixel noise, N(0, pixel_sigma_px^2) per coordinate;
5. outliers: with ``outlier_rate`` the tracker reports a wrong pixel, uniformly in the annulus
   r in [r_min, outlier_radius_px] around the truth (r_min = max(3 px, 6 sigma), so an outlier
   is never mistaken for noise), clipped into the image; outliers stay ``valid`` (the tracker
   does not know) and are flagged in the returned state for evaluation only;
6. pixel quantisation (``quantise``: integer pixels, as from a detector grid);
7. the depth the tracker reads AT THE REPORTED PIXEL: the ray through uv is cast against the
   scene model (the T's top-face plane where the hit lies inside the T outline, else the
   background plane through the body's bottom face), so an outlier takes the depth of the
   surface it jumped onto; then depth noise z (1 + depth_sigma_rel e), e ~ N(0, 1) mixing an
   i.i.d. part and a spatially correlated part (a random-Fourier-feature field of correlation
   length ``depth_corr_px``, Rahimi & Recht 2007, redrawn every frame), weight
   ``depth_corr_weight`` on the variance;
7b. the stereo camera's error (pixel level: ``sim.render.DepthNoise`` kind "stereo"), where
   ``depth_disparity_sigma_px`` > 0: in the disparity d = f b / z, d' = d + σ_d (√s e_static +
   √(1 − s) e_frame) with e_static a field fixed in image coordinates for the run (its key is
   carried in ``ObsState``) and e_frame one drawn every frame, both of correlation length
   ``depth_stereo_corr_px``; z' = (1 + depth_scale_bias) f b / d';
8. back-projection P = z K^-1 [u, v, 1].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kpservo._struct import pytree_dataclass, static_field
from kpservo.geometry.pinhole import back_project_points, project_points
from kpservo.geometry.se3 import Pose
from kpservo.geometry.smallmat import rows_times
from kpservo.rgbd import Intrinsics


@pytree_dataclass
class TrackerProfile:
    """Parameters of a simulated tracker (leaves can be swept with vmap).

    Attributes:
        pixel_sigma_px: std of the pixel noise per coordinate, pixels.
        depth_sigma_rel: std of the depth noise as a fraction of z (0.02 = OAK-D).
        depth_corr_weight: fraction of the depth-noise variance that is spatially correlated.
        depth_corr_px: correlation length of the correlated depth noise, pixels.
        outlier_rate: probability per point and frame of a wrong pixel.
        outlier_radius_px: largest jump of an outlier, pixels.
        dropout_rate: probability per point and frame of no report (i.i.d.).
        burst_start_rate: probability per frame that a visible point becomes occluded.
        burst_end_rate: probability per frame that an occluded point reappears.
        depth_disparity_sigma_px: stereo σ_d of the depth read at a keypoint, pixels (0: no
            stereo term).
        depth_baseline_m: stereo baseline b, metres (f is the camera's fx).
        depth_static_fraction: share of the stereo variance fixed in image coordinates.
        depth_stereo_corr_px: correlation length of the stereo fields, pixels.
        depth_scale_bias: static relative depth-scale error of the stereo camera.
        quantise: report integer pixels (static).
        num_fourier: random Fourier features of the correlated depth field (static).
    """

    pixel_sigma_px: float = 0.5
    depth_sigma_rel: float = 0.02
    depth_corr_weight: float = 0.0
    depth_corr_px: float = 30.0
    outlier_rate: float = 0.0
    outlier_radius_px: float = 40.0
    dropout_rate: float = 0.0
    burst_start_rate: float = 0.0
    burst_end_rate: float = 0.2
    depth_disparity_sigma_px: float = 0.0
    depth_baseline_m: float = 0.075
    depth_static_fraction: float = 0.7
    depth_stereo_corr_px: float = 6.0
    depth_scale_bias: float = 0.0
    quantise: bool = static_field(default=False)
    num_fourier: int = static_field(default=64)


@pytree_dataclass
class SceneGeometry:
    """What the depth of an arbitrary pixel sees: the T's top face (bar + stem rectangles in B,
    at z = thickness) and the background plane z_B = 0 (the plane of motion).

    Attributes:
        bar_size: (2,) bar length (x) and width (y), metres; centred on B's origin.
        stem_size: (2,) stem width (x) and length (toward -y from the bar's edge), metres.
        thickness: () metres.
    """

    bar_size: jnp.ndarray
    stem_size: jnp.ndarray
    thickness: jnp.ndarray

    @staticmethod
    def from_config(config=None) -> SceneGeometry:
        """From a ``TShapeConfig`` (default: the default one)."""
        if config is None:
            from kpservo.sim.tshape import TShapeConfig

            config = TShapeConfig()
        return SceneGeometry(
            jnp.asarray(config.bar_size_m, jnp.float32),
            jnp.asarray(config.stem_size_m, jnp.float32),
            jnp.asarray(config.thickness_m, jnp.float32),
        )


@pytree_dataclass
class ObsState:
    """Per-point tracker state carried between frames.

    Attributes:
        occluded: (N,) bool, inside an occlusion burst.
        outlier: (N,) bool, the last frame's report was an outlier (for evaluation only).
        static_key: (2,) uint32 raw key of the camera's static depth field (fixed for a run).
    """

    occluded: jnp.ndarray
    outlier: jnp.ndarray
    static_key: jnp.ndarray

    @staticmethod
    def init(n: int, key: jax.Array | None = None) -> ObsState:
        """Fresh state for N points; ``key`` draws the camera's static depth field (default:
        one fixed key, the same camera for every world)."""
        key = jax.random.key(0x57A7) if key is None else key
        return ObsState(jnp.zeros(n, bool), jnp.zeros(n, bool), jax.random.key_data(key))


def intrinsics_array(intr: Intrinsics | jnp.ndarray) -> jnp.ndarray:
    """(6,) float32 [fx, fy, cx, cy, width, height] from an ``Intrinsics`` or such an array."""
    if isinstance(intr, Intrinsics):
        return jnp.array([intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height], jnp.float32)
    intr = jnp.asarray(intr, jnp.float32)
    assert intr.shape == (6,), intr.shape
    return intr


def _dot3(a, b):
    # a·b over the leading axis of size 3 as multiply-adds (a (3, ...) against b (3,)).
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def inside_t(xy: jnp.ndarray, scene: SceneGeometry) -> jnp.ndarray:
    """xy: (..., 2) body-frame points, metres -> (...,) bool, inside the T outline."""
    bw, bh = scene.bar_size[0], scene.bar_size[1]
    sw, sh = scene.stem_size[0], scene.stem_size[1]
    x, y = xy[..., 0], xy[..., 1]
    in_bar = (jnp.abs(x) <= bw / 2) & (jnp.abs(y) <= bh / 2)
    in_stem = (jnp.abs(x) <= sw / 2) & (y <= -bh / 2) & (y >= -bh / 2 - sh)
    return in_bar | in_stem


def scene_depth(
    uv: jnp.ndarray, T_cam_B: Pose, intr: jnp.ndarray, scene: SceneGeometry
) -> jnp.ndarray:
    """z-depth (N,) metres seen at pixels uv (N, 2): the top face where the ray hits it inside
    the T, else the background plane; 0 where the ray misses both (parallel or behind)."""
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    d = jnp.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, jnp.ones_like(uv[:, 0])], axis=1)
    n = T_cam_B.R[:, 2]  # plane normal in the camera frame
    nd = d[:, 0] * n[0] + d[:, 1] * n[1] + d[:, 2] * n[2]
    safe_nd = jnp.where(jnp.abs(nd) > 1e-9, nd, 1.0)
    top_point = T_cam_B.R[:, 2] * scene.thickness + T_cam_B.t
    z_top = jnp.where(jnp.abs(nd) > 1e-9, _dot3(n, top_point) / safe_nd, -1.0)
    z_bg = jnp.where(jnp.abs(nd) > 1e-9, _dot3(n, T_cam_B.t) / safe_nd, -1.0)
    hit_top_B = rows_times(d * z_top[:, None] - T_cam_B.t, T_cam_B.R.T)  # R^T (X - t)
    on_top = (z_top > 0) & inside_t(hit_top_B[:, :2], scene)
    z = jnp.where(on_top, z_top, z_bg)
    return jnp.where(z > 0, z, 0.0)


def _correlated_field(key: jax.Array, uv: jnp.ndarray, length_px, num: int) -> jnp.ndarray:
    # Random Fourier features: sqrt(2/K) sum_k cos(w_k . x + b_k), w ~ N(0, I / l^2) gives a
    # zero-mean, unit-variance field with covariance exp(-|dx|^2 / (2 l^2)) (Rahimi & Recht).
    kw, kb = jax.random.split(key)
    w = jax.random.normal(kw, (num, 2)) / length_px
    b = jax.random.uniform(kb, (num,), maxval=2 * jnp.pi)
    # (N, K) phases as two multiply-adds (a (N, 2) x (2, K) dot would be its own kernel).
    phase = uv[:, 0:1] * w[:, 0] + uv[:, 1:2] * w[:, 1] + b
    return jnp.sqrt(2.0 / num) * jnp.sum(jnp.cos(phase), axis=1)


def observe(
    key: jax.Array,
    profile: TrackerProfile,
    T_cam_B: Pose,
    body_points: jnp.ndarray,
    intrinsics: Intrinsics | jnp.ndarray,
    state: ObsState,
    scene: SceneGeometry | None = None,
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, ObsState]:
    """One frame of simulated tracking (single instance; vmap at the call site).

    Args:
        key: PRNG key for this frame.
        profile: the tracker's error model.
        T_cam_B: true body pose, maps body points to the camera frame (R (3, 3), t (3,) m).
        body_points: (N, 3) float32 body-fixed points, metres (on the top face: see
            ``sample_top_face``).
        intrinsics: ``Intrinsics`` or (6,) [fx, fy, cx, cy, width, height].
        state: ``ObsState`` from the previous frame (``ObsState.init(N)`` at the start).
        scene: geometry for the depth at arbitrary pixels (default: the default T).

    Returns:
        uv: (N, 2) float32 reported pixels (u, v).
        P: (N, 3) float32 back-projected points, camera frame, metres (0 where invalid).
        valid: (N,) bool, reported with a depth reading.
        new_state: ``ObsState``.
    """
    assert body_points.ndim == 2 and body_points.shape[1] == 3, body_points.shape
    n = body_points.shape[0]
    assert state.occluded.shape == (n,), (state.occluded.shape, n)
    intr = intrinsics_array(intrinsics)
    scene = SceneGeometry.from_config() if scene is None else scene
    fx, fy, cx, cy, width, height = (intr[i] for i in range(6))
    k_burst, k_drop, k_pix, k_out, k_oang, k_orad, k_diid, k_dcor = jax.random.split(key, 8)
    k_dst = jax.random.fold_in(k_dcor, 1)  # the stereo frame field (keeps the 8 keys above)

    # 1. Projection and geometric visibility.
    pc = rows_times(body_points.astype(jnp.float32), T_cam_B.R) + T_cam_B.t
    z_true = pc[:, 2]
    z_safe = jnp.where(z_true > 1e-6, z_true, 1.0)
    uv_true = project_points(pc, fx, fy, cx, cy, z=z_safe)
    in_image = (
        (uv_true[:, 0] >= -0.5)
        & (uv_true[:, 0] <= width - 0.5)
        & (uv_true[:, 1] >= -0.5)
        & (uv_true[:, 1] <= height - 0.5)
    )
    facing = _dot3(pc.T, T_cam_B.R[:, 2]) < 0  # the top-face normal points toward the camera
    geometric = (z_true > 1e-6) & in_image & facing

    # 2.-3. Occlusion bursts (persistent Markov chain) and i.i.d. dropouts.
    r = jax.random.uniform(k_burst, (n,))
    occluded = jnp.where(state.occluded, r >= profile.burst_end_rate, r < profile.burst_start_rate)
    dropped = jax.random.uniform(k_drop, (n,)) < profile.dropout_rate

    # 4.-5. Pixel noise and outliers.
    uv = uv_true + profile.pixel_sigma_px * jax.random.normal(k_pix, (n, 2))
    is_out = jax.random.uniform(k_out, (n,)) < profile.outlier_rate
    r_max = jnp.maximum(profile.outlier_radius_px, 1e-3)
    r_min = jnp.minimum(jnp.maximum(3.0, 6.0 * profile.pixel_sigma_px), r_max)
    # Uniform over the annulus: r^2 uniform in [r_min^2, r_max^2].
    rad = jnp.sqrt(r_min**2 + jax.random.uniform(k_orad, (n,)) * (r_max**2 - r_min**2))
    ang = jax.random.uniform(k_oang, (n,), maxval=2 * jnp.pi)
    jump = uv_true + rad[:, None] * jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=1)
    uv = jnp.where(is_out[:, None], jump, uv)
    uv = jnp.stack([jnp.clip(uv[:, 0], 0.0, width - 1), jnp.clip(uv[:, 1], 0.0, height - 1)], 1)

    # 6. Quantisation.
    if profile.quantise:
        uv = jnp.round(uv)

    # 7. Depth read at the reported pixel, with noise.
    z = scene_depth(uv, T_cam_B, intr, scene)
    e_iid = jax.random.normal(k_diid, (n,))
    e_cor = _correlated_field(k_dcor, uv, profile.depth_corr_px, profile.num_fourier)
    w = jnp.clip(profile.depth_corr_weight, 0.0, 1.0)
    e = jnp.sqrt(1.0 - w) * e_iid + jnp.sqrt(w) * e_cor
    z_obs = z * (1.0 + profile.depth_sigma_rel * e)
    # 7b. The stereo camera's disparity error (static field + per-frame field) and scale bias.
    fb = fx * profile.depth_baseline_m
    e_static = _correlated_field(
        jax.random.wrap_key_data(state.static_key), uv, profile.depth_stereo_corr_px,
        profile.num_fourier,
    )  # fmt: skip
    e_frame = _correlated_field(k_dst, uv, profile.depth_stereo_corr_px, profile.num_fourier)
    s = jnp.clip(profile.depth_static_fraction, 0.0, 1.0)
    d = fb / jnp.where(z_obs > 0, z_obs, 1.0)
    d = d + profile.depth_disparity_sigma_px * (jnp.sqrt(s) * e_static + jnp.sqrt(1 - s) * e_frame)
    z_st = (1.0 + profile.depth_scale_bias) * fb / jnp.where(d > 0, d, 1.0)
    stereo = (profile.depth_disparity_sigma_px > 0) | (profile.depth_scale_bias != 0)
    z_obs = jnp.where(stereo & (z_obs > 0), jnp.where(d > 0, z_st, 0.0), z_obs)

    valid = geometric & ~occluded & ~dropped & (z_obs > 0)

    # 8. Back-projection.
    zv = jnp.where(valid, z_obs, 0.0)
    P = back_project_points(uv, zv, fx, fy, cx, cy)
    return (
        uv.astype(jnp.float32),
        P.astype(jnp.float32),
        valid,
        ObsState(occluded=occluded, outlier=is_out & valid, static_key=state.static_key),
    )


def sample_top_face(key: jax.Array, n: int, scene: SceneGeometry | None = None) -> jnp.ndarray:
    """(n, 3) float32 points uniform over the T's top face, in B, metres (JAX twin of
    ``TShapeWorld.top_face_points``; a different random stream)."""
    scene = SceneGeometry.from_config() if scene is None else scene
    bw, bh = scene.bar_size[0], scene.bar_size[1]
    sw, sh = scene.stem_size[0], scene.stem_size[1]
    k1, k2 = jax.random.split(key)
    on_bar = jax.random.uniform(k1, (n,)) < (bw * bh) / (bw * bh + sw * sh)
    r = jax.random.uniform(k2, (n, 2))
    bar = jnp.stack([(r[:, 0] - 0.5) * bw, (r[:, 1] - 0.5) * bh], axis=1)
    stem = jnp.stack([(r[:, 0] - 0.5) * sw, -bh / 2 - r[:, 1] * sh], axis=1)
    xy = jnp.where(on_bar[:, None], bar, stem)
    return jnp.concatenate([xy, jnp.full((n, 1), scene.thickness)], axis=1).astype(jnp.float32)
