"""Batched closed loops on MJX: identification and servo rollouts, vmapped over worlds.

One world's loop, per control step (paper Section II, keypoint level):

    MJX physics (``substeps`` in lax.scan) → keypoint-level observation (TrackerProfile)
    → ``ransac_kabsch`` against the reference keypoints P_0 → ConfigSpace.to_config (masked)
    → PD → u

written for ONE world and ``jax.vmap``-ed over B worlds, ``lax.scan``-ned over steps, jitted
once, and sharded over every local device along the world axis (``shard_map``: worlds never
talk to each other, so each device runs its shard with no communication).

- **Identification** (``Engine.identify``): reset (the reference frame I_0; its observation is
  P_0), an exploration excitation for T steps, per-step relative poses by RANSAC-KU →
  ``discover_config_space`` → ``fit_input_map_masked`` (M (6, 6) with masks).
- **Servo** (``Engine.servo``): start and goal joint positions drawn per world; the goal
  configuration q* is *measured* through the same observation + RANSAC path at the goal pose
  (the paper's I* against I_0), then PD for up to ``servo_steps`` steps. Metrics are scan
  carries (nothing is stacked per step), so the servo path's memory does not grow with steps.

Everything is fixed-shape: a discovered dimension is a mask. Static sizes (N keypoints, H
hypotheses, substeps, steps) live in ``EngineConfig`` (one compile per config); what sweeps
vary (gains, tracker noise, depth noise, outlier rate, RANSAC threshold) is the traced pytree
``SweepParams``, whose leaves may be scalars or (B,) per world, so one compile serves a sweep
and one batch may hold several sweep cells.

Keys: every random draw has its own key, split from the world's key (clean under
``jax.debug_key_reuse``).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from kpservo._struct import pytree_dataclass
from kpservo.control import make_pd_controller, pd_init, pd_step
from kpservo.control.pd import PDController, PDState
from kpservo.geometry import Pose, so3
from kpservo.geometry.ransac import ransac_kabsch
from kpservo.identify import ConfigSpace, discover_config_space, fit_input_map_masked
from kpservo.sim import observe, tshape
from kpservo.sim.explore import ExploreConfig, explore_jax
from kpservo.sim.mjx_world import MJXState, MJXWorld

WORLD_AXIS = "worlds"

# ---------------------------------------------------------------------------------------------
# Configuration (static) and sweep parameters (traced)
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EngineConfig:
    """Static configuration of the batch engine: one compile per distinct config.

    The plane angles left ``None`` in ``world`` are drawn per world (tilt uniform in
    [0, world.max_tilt_deg]); ``world.substeps`` physics steps make one control step of
    ``world.dt_s`` seconds.
    """

    world: tshape.TShapeConfig = dataclasses.field(default_factory=tshape.TShapeConfig)
    num_keypoints: int = 128  # N body-fixed keypoints per world (top face, uniform)
    num_hypotheses: int = 128  # H RANSAC minimal samples per pose estimate
    ransac_lo_iterations: int = 2  # local-optimisation refits of the best hypothesis
    ransac_min_inliers: int = 6  # fewer final inliers -> RANSAC ok=False (paper: 6)
    ident_steps: int = 120  # T, exploration steps of the identification rollout (paper: 120)
    servo_steps: int = 300  # control steps of the servo rollout
    ident_init_fraction: float = 0.25  # reference pose q0 drawn within this fraction of ranges
    # Start and goal joint positions are drawn within this fraction of the joint ranges; with
    # the reference within 0.25 (hinge ±150°) they stay within 113° of it, clear of log's cut
    # at π, where the rotation chart q_r = axes_rᵀ log R would jump.
    servo_range_fraction: float = 0.5
    tol_t_m: float = 5e-3  # convergence tolerance on the TRUE body translation error, metres
    tol_r_deg: float = 1.0  # convergence tolerance on the TRUE rotation error, degrees
    # Per-actuator command limit (m/s, m/s, rad/s), far above what PD asks on this task; it
    # only keeps a badly identified M from commanding absurd speeds.
    u_max: tuple[float, float, float] = (1.0, 1.0, 10.0)
    hold_steps: int = 5  # PD: consecutive in-tolerance measurements before it stops
    derivative_alpha: float = 0.3  # PD derivative low-pass (see kpservo.control.pd)
    fit_robust: bool = True  # Huber IRLS for the input map (outlier poses from RANSAC slips)
    fit_smoothing: int = 0  # moving-average window of the input-map fit (0: none)
    # Slots of the masked (6,) configuration layout that the world's actuators (v1, v2, w)
    # drive: translations first, then the rotation, as discovered dims are ordered.
    actuator_slots: tuple[int, int, int] = (0, 1, 3)
    expected_dims: tuple[int, int] = (2, 1)  # ground truth (d_t, d_r) of the T-shape

    def __post_init__(self) -> None:
        def bad(name, why):
            raise ValueError(f"EngineConfig.{name}={getattr(self, name)!r}: {why}")

        if self.num_keypoints < 3:
            bad("num_keypoints", "RANSAC-KU needs at least 3 keypoints")
        if self.num_hypotheses < 1:
            bad("num_hypotheses", "must be >= 1")
        if self.ransac_min_inliers < 3:
            bad("ransac_min_inliers", "a pose needs at least 3 inliers")
        if self.ident_steps < 2:
            bad("ident_steps", "need at least 2 steps to identify a configuration space")
        if self.servo_steps < 1:
            bad("servo_steps", "must be >= 1")
        for name in ("ident_init_fraction", "servo_range_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                bad(name, "must lie in [0, 1]")
        if not (self.tol_t_m > 0 and self.tol_r_deg > 0):
            bad("tol_t_m", "tolerances must be positive")
        if len(set(self.actuator_slots)) != 3 or not all(0 <= s < 6 for s in self.actuator_slots):
            bad("actuator_slots", "need 3 distinct slots in 0..5")

    @property
    def dt_s(self) -> float:
        return self.world.dt_s

    @property
    def substeps(self) -> int:
        return self.world.substeps


@pytree_dataclass
class SweepParams:
    """What a sweep varies, as traced leaves (scalars, or (B,) arrays: one value per world).

    Attributes:
        kp: proportional gain per control step (dimensionless; paper 0.2).
        kd: derivative gain per control step (dimensionless; paper 0.3).
        ransac_threshold_m: RANSAC inlier distance, metres.
        profile: the tracker's keypoint-level noise model (``kpservo.sim.observe``'s
            ``TrackerProfile``: pixel noise, depth noise ∝ z, outliers, dropouts).
    """

    kp: Any
    kd: Any
    ransac_threshold_m: Any
    profile: Any


DEFAULT_RANSAC_THRESHOLD_M = 0.02


def make_params(
    kp: float = 0.2,
    kd: float = 0.3,
    ransac_threshold_m: float = DEFAULT_RANSAC_THRESHOLD_M,
    profile: observe.TrackerProfile | None = None,
    **profile_fields,
) -> SweepParams:
    """SweepParams with float32 leaves (scalars, or (B,) arrays for per-world values).

    kp, kd: per-step PD gains (paper: 0.2, 0.3); ransac_threshold_m: metres; profile: a
    TrackerProfile (default ``TrackerProfile()``), whose fields ``profile_fields`` replace
    (e.g. ``depth_sigma_rel=0.01, outlier_rate=0.2``).
    """
    profile = observe.TrackerProfile() if profile is None else profile
    if profile_fields:
        unknown = set(profile_fields) - {f.name for f in dataclasses.fields(profile)}
        if unknown:
            raise ValueError(f"unknown TrackerProfile fields: {sorted(unknown)}")
        profile = dataclasses.replace(profile, **profile_fields)
    profile = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), profile)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return SweepParams(
        kp=f32(kp), kd=f32(kd), ransac_threshold_m=f32(ransac_threshold_m), profile=profile
    )


# ---------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------


@pytree_dataclass
class IdentResult:
    """Per-world outcome of the identification rollout (leading axis B when batched).

    Attributes:
        T_cam_W: the world's camera extrinsics (Pose (3, 3), (3,) m): plane frame -> camera.
        body_points: (N, 3) body-fixed keypoints in B, metres.
        q0: (3,) true joint positions of the reference frame (m, m, rad).
        P0: (N, 3) measured reference keypoints (camera frame, metres), the observation at reset.
        valid0: (N,) bool, which of them were observed.
        space: the identified ConfigSpace (masks; q (6,)).
        M: (6, 6) fitted input map q̇ = M u in the masked layout (identity where inactive).
        fit_ok: () bool, the input-map fit was well posed (rank, conditioning).
        d_t, d_r: () int32 discovered dimensions.
        dims_correct: () bool, (d_t, d_r) == EngineConfig.expected_dims.
        plane_error_deg: () angle between the discovered translation plane's normal and the
            true plane normal (90 when d_t < 2), degrees.
        axis_error_deg: () angle between the first discovered rotation axis and the true
            hinge axis (90 when d_r < 1), degrees.
        ransac_inliers_mean: () mean inlier count over the exploration frames.
        ransac_failures: () int32, frames where RANSAC returned ok=False.
    """

    T_cam_W: Pose
    body_points: jnp.ndarray
    q0: jnp.ndarray
    P0: jnp.ndarray
    valid0: jnp.ndarray
    space: ConfigSpace
    M: jnp.ndarray
    fit_ok: jnp.ndarray
    d_t: jnp.ndarray
    d_r: jnp.ndarray
    dims_correct: jnp.ndarray
    plane_error_deg: jnp.ndarray
    axis_error_deg: jnp.ndarray
    ransac_inliers_mean: jnp.ndarray
    ransac_failures: jnp.ndarray


@pytree_dataclass
class ServoProblem:
    """Per-world constants of a servo rollout (not donated; leading axis B when batched).

    Attributes:
        ident: the world's IdentResult (reference keypoints, space, M).
        controller: PDController built from M and the sweep gains.
        q_goal: (6,) measured goal configuration q* (m, rad; 0 where inactive).
        goal_ok: () bool, RANSAC succeeded at the goal image.
        enabled: () bool, the identified M was usable, so the world is servoed (else u = 0).
        T_goal: true goal body pose in the camera frame.
        q_start_joint, q_goal_joint: (3,) true joint positions (m, m, rad).
        threshold: () RANSAC threshold, metres.
        profile: TrackerProfile.
    """

    ident: IdentResult
    controller: PDController
    q_goal: jnp.ndarray
    goal_ok: jnp.ndarray
    enabled: jnp.ndarray
    T_goal: Pose
    q_start_joint: jnp.ndarray
    q_goal_joint: jnp.ndarray
    threshold: jnp.ndarray
    profile: Any


@pytree_dataclass
class ServoCarry:
    """The servo loop's scan carry (donated between chunks in the benchmark path).

    Attributes:
        world: MJXState.
        obs: observation-model state (dropout bursts etc.).
        pd: PDState.
        key: this world's loop key.
        step: () int32 control steps done.
        last_bad: () int32, last step whose true error was outside tolerance (−1: none).
        done_step: () int32, step at which PD declared convergence (−1: not yet).
        inliers_sum: () float32, Σ RANSAC inliers over steps.
        failures: () int32, RANSAC ok=False count.
        error_t: () true translation error after the last step, metres.
        error_r: () true rotation error after the last step, radians.
    """

    world: MJXState
    obs: Any
    pd: PDState
    key: jax.Array
    step: jnp.ndarray
    last_bad: jnp.ndarray
    done_step: jnp.ndarray
    inliers_sum: jnp.ndarray
    failures: jnp.ndarray
    error_t: jnp.ndarray
    error_r: jnp.ndarray


@pytree_dataclass
class ServoMetrics:
    """Per-world servo outcome (leading axis B when batched).

    Attributes:
        converged: () bool, true error ≤ tol_t_m and ≤ tol_r_deg after the last step.
        steps_to_converge: () int32, control steps after which the true error stayed within
            tolerance to the end (servo_steps when not converged).
        steps_to_done: () int32, step at which PD stopped on its *measured* error
            (servo_steps when it never did).
        final_error_t_m: () true translation error of the body origin at the end, metres.
        final_error_r_deg: () true rotation error at the end, degrees.
        initial_error_t_m: () true start–goal translation distance, metres.
        initial_error_r_deg: () true start–goal rotation angle, degrees.
        ransac_inliers_mean: () mean RANSAC inlier count over the servo steps.
        ransac_failures: () int32, servo steps with RANSAC ok=False.
        goal_ok: () bool, RANSAC succeeded on the goal observation.
        controlled: () bool, the world was servoed (its identified M was usable).
    """

    converged: jnp.ndarray
    steps_to_converge: jnp.ndarray
    steps_to_done: jnp.ndarray
    final_error_t_m: jnp.ndarray
    final_error_r_deg: jnp.ndarray
    initial_error_t_m: jnp.ndarray
    initial_error_r_deg: jnp.ndarray
    ransac_inliers_mean: jnp.ndarray
    ransac_failures: jnp.ndarray
    goal_ok: jnp.ndarray
    controlled: jnp.ndarray


# ---------------------------------------------------------------------------------------------
# Observation model adapter
# ---------------------------------------------------------------------------------------------


class _Observer:
    """``kpservo.sim.observe.observe`` bound to one world's camera and scene geometry."""

    def __init__(self, world: MJXWorld):
        c = world.config
        fx, fy, cx, cy = (float(x) for x in world.intrinsics_array)
        self.intr = jnp.asarray([fx, fy, cx, cy, c.width, c.height], jnp.float32)
        self.scene = observe.SceneGeometry.from_config(c)

    def init(self, n: int) -> observe.ObsState:
        return observe.ObsState.init(n)

    def sample_points(self, key: jax.Array, n: int) -> jnp.ndarray:
        return observe.sample_top_face(key, n, self.scene)

    def __call__(self, key, profile, T_cam_B: Pose, body_points, state):
        """-> (P (N, 3) metres, valid (N,) bool, state)."""
        _, P_cam, valid, state = observe.observe(
            key, profile, T_cam_B, body_points, self.intr, state, self.scene
        )
        return P_cam, valid, state


# ---------------------------------------------------------------------------------------------
# Single-world kernels
# ---------------------------------------------------------------------------------------------


def _angle_between_lines_deg(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Unsigned angle between two lines (directions a, b (3,)), degrees in [0, 90]."""
    c = jnp.abs(jnp.dot(a, b)) / jnp.maximum(jnp.linalg.norm(a) * jnp.linalg.norm(b), 1e-12)
    s = jnp.linalg.norm(jnp.cross(a, b)) / jnp.maximum(
        jnp.linalg.norm(a) * jnp.linalg.norm(b), 1e-12
    )
    return jnp.rad2deg(jnp.arctan2(s, c))


def _pose_error(T: Pose, T_goal: Pose) -> tuple[jnp.ndarray, jnp.ndarray]:
    """True error of body pose T vs T_goal: (‖t − t*‖ metres, angle(R R*ᵀ) radians)."""
    return jnp.linalg.norm(T.t - T_goal.t), so3.angle(T.R @ T_goal.R.T)


def _broadcast_params(params: SweepParams, b: int) -> SweepParams:
    def leaf(x):
        x = jnp.asarray(x)
        if x.ndim == 0:
            return jnp.broadcast_to(x, (b,))
        if x.shape[0] != b:
            raise ValueError(
                f"SweepParams leaves must be scalars or have a leading axis of B={b}, "
                f"got shape {x.shape}"
            )
        return x

    return jax.tree_util.tree_map(leaf, params)


def _as_keys(keys) -> jax.Array:
    keys = jnp.asarray(keys) if not isinstance(keys, jax.Array) else keys
    if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
        if keys.ndim != 1:
            raise ValueError(f"keys must be a (B,) key array, got shape {keys.shape}")
        return keys
    if keys.ndim == 2 and keys.dtype == jnp.uint32:
        return jax.random.wrap_key_data(keys)
    raise ValueError(
        f"keys must be a (B,) typed key array (jax.random.split(jax.random.key(s), B)) or "
        f"(B, 2) uint32 raw keys, got {keys.shape} {keys.dtype}"
    )


class Engine:
    """Jitted, vmapped, sharded identification and servo rollouts (build with ``make_engine``).

    Public methods take ``keys`` (B,) (one per world; B a multiple of the device count) and an
    optional ``SweepParams`` (default ``default_params()``).
    """

    def __init__(self, config: EngineConfig, devices: Sequence[jax.Device] | None = None):
        self.config = config
        self.world = MJXWorld(config.world, init_fraction=config.ident_init_fraction)
        self.observer = _Observer(self.world)
        self.explore_config = ExploreConfig(steps=config.ident_steps, dt_s=config.dt_s)
        self.joint_range = jnp.asarray(self.world.joint_range)
        self.devices = list(jax.devices() if devices is None else devices)
        if not self.devices:
            raise ValueError("no devices to run on")
        self.mesh = Mesh(np.array(self.devices), (WORLD_AXIS,))
        self.sharding = NamedSharding(self.mesh, P(WORLD_AXIS))
        self._slots = jnp.asarray(config.actuator_slots)
        self._jit: dict = {}  # entry point -> its jitted (and sharded) program

    # ---- setup helpers ---------------------------------------------------------------------

    @property
    def num_devices(self) -> int:
        return len(self.devices)

    def default_params(self, **overrides) -> SweepParams:
        """``make_params(**overrides)``: the paper's gains, the default tracker profile."""
        return make_params(**overrides)

    def _distribute(self, fn, num_args: int, donate: tuple[int, ...] = ()):
        """jit(fn) with every argument and output sharded along the world axis."""
        n = self.num_devices
        if n == 1:
            return jax.jit(fn, donate_argnums=donate)
        spec = P(WORLD_AXIS)
        mapped = jax.shard_map(
            fn,
            mesh=self.mesh,
            in_specs=(spec,) * num_args,
            out_specs=spec,
            check_vma=False,
        )
        return jax.jit(
            mapped,
            in_shardings=(self.sharding,) * num_args,
            out_shardings=self.sharding,
            donate_argnums=donate,
        )

    def _prepare(self, keys, params) -> tuple[jax.Array, SweepParams]:
        keys = _as_keys(keys)
        b = keys.shape[0]
        if b % self.num_devices != 0:
            raise ValueError(
                f"the number of worlds B={b} must be a multiple of the device count "
                f"{self.num_devices} (the world axis is split evenly over devices)"
            )
        params = self.default_params() if params is None else params
        params = _broadcast_params(params, b)
        if self.num_devices > 1:
            keys = jax.device_put(keys, self.sharding)
            params = jax.device_put(params, self.sharding)
        return keys, params

    # ---- single-world kernels ---------------------------------------------------------------

    def _ransac(self, key, P0, P, valid, threshold):
        cfg = self.config
        return ransac_kabsch(
            key,
            P0,
            P,
            valid,
            num_hypotheses=cfg.num_hypotheses,
            threshold=threshold,
            lo_iterations=cfg.ransac_lo_iterations,
            min_inliers=cfg.ransac_min_inliers,
        )

    def _embed_u(self, u3: jnp.ndarray) -> jnp.ndarray:
        """Actuator commands (..., 3) -> the masked layout (..., 6)."""
        out = jnp.zeros(u3.shape[:-1] + (6,), u3.dtype)
        return out.at[..., self._slots].set(u3)

    def _identify_one(self, key: jax.Array, params: SweepParams) -> IdentResult:
        cfg = self.config
        k_world, k_pts, k_explore, k_obs0, k_loop = jax.random.split(key, 5)
        state = self.world.reset(k_world)
        pts = self.observer.sample_points(k_pts, cfg.num_keypoints)
        obs_state = self.observer.init(cfg.num_keypoints)
        T_cam_W = state.T_cam_W
        P0, valid0, obs_state = self.observer(
            k_obs0, params.profile, self.world.body_pose_cam(state), pts, obs_state
        )
        q0 = state.data.qpos
        u_seq = explore_jax(k_explore, self.joint_range, q0, self.explore_config)  # (T, 3)

        def body(carry, u):
            # The loop key rides in the carry and is split every step (keys as scan xs trip
            # jax.debug_key_reuse under vmap, a false positive of the checker).
            state, obs_state, k = carry
            k, k_o, k_r = jax.random.split(k, 3)
            state = self.world.step(state, u)
            P_k, valid_k, obs_state = self.observer(
                k_o, params.profile, self.world.body_pose_cam(state), pts, obs_state
            )
            res = self._ransac(k_r, P0, P_k, valid0 & valid_k, params.ransac_threshold_m)
            out = (res.pose.R, res.pose.t, res.ok, res.num_inliers)
            return (state, obs_state, k), out

        _, (R_k, t_k, ok_k, inl_k) = jax.lax.scan(body, (state, obs_state, k_loop), u_seq)
        # Frame 0 is the reference itself: identity, exactly.
        R_all = jnp.concatenate([jnp.eye(3, dtype=R_k.dtype)[None], R_k])
        t_all = jnp.concatenate([jnp.zeros((1, 3), t_k.dtype), t_k])
        ok_all = jnp.concatenate([jnp.ones((1,), bool), ok_k])
        n0 = jnp.maximum(jnp.sum(valid0), 1)
        centroid = jnp.sum(jnp.where(valid0[:, None], P0, 0.0), axis=0) / n0
        space = discover_config_space(
            R_all, t_all, ref_centroid=centroid, valid=ok_all, inputs=u_seq
        )
        q = space.to_configs(R_all, t_all)  # (T+1, 6)
        fit = fit_input_map_masked(
            q,
            self._embed_u(u_seq),
            space.mask,
            cfg.dt_s,
            valid=ok_all[1:] & ok_all[:-1],
            robust=cfg.fit_robust,
            smoothing=cfg.fit_smoothing,
        )
        d_t = jnp.sum(space.mask_t).astype(jnp.int32)
        d_r = jnp.sum(space.mask_r).astype(jnp.int32)
        dims_correct = (d_t == cfg.expected_dims[0]) & (d_r == cfg.expected_dims[1])
        normal = T_cam_W.R[:, 2]  # plane normal = hinge axis, camera frame
        plane_normal = jnp.cross(space.axes_t[:, 0], space.axes_t[:, 1])
        plane_err = jnp.where(d_t >= 2, _angle_between_lines_deg(plane_normal, normal), 90.0)
        axis_err = jnp.where(d_r >= 1, _angle_between_lines_deg(space.axes_r[:, 0], normal), 90.0)
        return IdentResult(
            T_cam_W=T_cam_W,
            body_points=pts,
            q0=q0,
            P0=P0,
            valid0=valid0,
            space=space,
            M=fit.M,
            fit_ok=fit.ok,
            d_t=d_t,
            d_r=d_r,
            dims_correct=dims_correct,
            plane_error_deg=plane_err,
            axis_error_deg=axis_err,
            ransac_inliers_mean=jnp.mean(inl_k.astype(jnp.float32)),
            ransac_failures=jnp.sum(~ok_k).astype(jnp.int32),
        )

    def _identify_oracle_one(self, key: jax.Array, params: SweepParams) -> IdentResult:
        """The identification a perfect excitation and tracker would give, from ground truth.

        Same world draws as ``_identify_one`` (same key → same camera, q0, keypoints, P0), but
        the ConfigSpace is the true one (plane axes, hinge axis, hinge point as pivot) and M is
        the true input map, which in this layout is the identity: q = (Δq1, Δq2, 0, Δq3, 0, 0)
        and the actuators drive slots (0, 1, 3). Isolates the servo stage from identification
        errors (the paper's Fig. 5 comparison), and gives the benchmark a cheap setup.
        """
        cfg = self.config
        k_world, k_pts, _, k_obs0, _ = jax.random.split(key, 5)
        state = self.world.reset(k_world)
        pts = self.observer.sample_points(k_pts, cfg.num_keypoints)
        T_cam_B0 = self.world.body_pose_cam(state)
        P0, valid0, _ = self.observer(
            k_obs0, params.profile, T_cam_B0, pts, self.observer.init(cfg.num_keypoints)
        )
        R_cw = state.T_cam_W.R
        x, y, n = R_cw[:, 0], R_cw[:, 1], R_cw[:, 2]
        hinge_B = jnp.concatenate([jnp.asarray(cfg.world.hinge_xy_m, jnp.float32), jnp.zeros(1)])
        zeros3 = jnp.zeros(3, jnp.float32)
        space = ConfigSpace(
            axes_t=jnp.stack([x, y, n], axis=1),
            axes_r=jnp.stack([n, x, y], axis=1),
            mask_t=jnp.array([True, True, False]),
            mask_r=jnp.array([True, False, False]),
            singular_values_t=zeros3,
            singular_values_r=zeros3,
            rms_t=zeros3,
            rms_r=zeros3,
            pivot=T_cam_B0.apply(hinge_B),
            mean_t=zeros3,
            mean_r=zeros3,
            origin_t=zeros3,
            origin_r=zeros3,
        )
        return IdentResult(
            T_cam_W=state.T_cam_W,
            body_points=pts,
            q0=state.data.qpos,
            P0=P0,
            valid0=valid0,
            space=space,
            M=jnp.eye(6, dtype=jnp.float32),
            fit_ok=jnp.ones((), bool),
            d_t=jnp.full((), 2, jnp.int32),
            d_r=jnp.full((), 1, jnp.int32),
            dims_correct=jnp.asarray(tuple(cfg.expected_dims) == (2, 1)),
            plane_error_deg=jnp.zeros((), jnp.float32),
            axis_error_deg=jnp.zeros((), jnp.float32),
            ransac_inliers_mean=jnp.zeros((), jnp.float32),
            ransac_failures=jnp.zeros((), jnp.int32),
        )

    def _draw_joint(self, key: jax.Array) -> jnp.ndarray:
        f = self.config.servo_range_fraction
        return jax.random.uniform(
            key, (3,), minval=f * self.joint_range[:, 0], maxval=f * self.joint_range[:, 1]
        )

    def _servo_init_one(self, key: jax.Array, ident: IdentResult, params: SweepParams):
        cfg = self.config
        k_start, k_goal, k_sw, k_gobs, k_gr, k_loop = jax.random.split(key, 6)
        q_goal_joint = self._draw_joint(k_goal)
        q_start_joint = self._draw_joint(k_start)
        # The goal is only looked at, never simulated: the world's forward kinematics suffice.
        T_goal = self.world.pose_from_q(ident.T_cam_W, q_goal_joint)
        obs0 = self.observer.init(cfg.num_keypoints)
        # q*: the goal image measured against I_0 through the same observation + RANSAC path.
        P_g, valid_g, _ = self.observer(k_gobs, params.profile, T_goal, ident.body_points, obs0)
        res_g = self._ransac(k_gr, ident.P0, P_g, ident.valid0 & valid_g, params.ransac_threshold_m)
        q_goal = ident.space.to_config(res_g.pose.R, res_g.pose.t)
        # A failed input-map fit (wrong dims, poor excitation) leaves M singular: such a world
        # is not servoed (u = 0), and its metrics say so, rather than feeding NaN to physics.
        enabled = ident.fit_ok & jnp.all(jnp.isfinite(ident.M))
        M = jnp.where(enabled, ident.M, jnp.eye(6, dtype=ident.M.dtype))
        u_max = jnp.full(6, jnp.inf, jnp.float32).at[self._slots].set(jnp.asarray(cfg.u_max))
        controller = make_pd_controller(
            M,
            cfg.dt_s,
            u_max=u_max,
            mask=ident.space.mask,
            kp=params.kp,
            kd=params.kd,
            derivative_alpha=cfg.derivative_alpha,
            tol_t=cfg.tol_t_m,
            tol_r=math.radians(cfg.tol_r_deg),
            hold_steps=cfg.hold_steps,
        )
        state = self.world.reset(k_sw, qpos=q_start_joint, T_cam_W=ident.T_cam_W)
        e_t, e_r = _pose_error(self.world.body_pose_cam(state), T_goal)
        problem = ServoProblem(
            ident=ident,
            controller=controller,
            q_goal=q_goal,
            goal_ok=res_g.ok,
            enabled=enabled,
            T_goal=T_goal,
            q_start_joint=q_start_joint,
            q_goal_joint=q_goal_joint,
            threshold=params.ransac_threshold_m,
            profile=params.profile,
        )
        carry = ServoCarry(
            world=state,
            obs=obs0,
            pd=pd_init(controller),
            key=k_loop,
            step=jnp.zeros((), jnp.int32),
            last_bad=jnp.full((), -1, jnp.int32),
            done_step=jnp.full((), -1, jnp.int32),
            inliers_sum=jnp.zeros((), jnp.float32),
            failures=jnp.zeros((), jnp.int32),
            error_t=e_t,
            error_r=e_r,
        )
        return problem, carry

    def _servo_step_one(self, problem: ServoProblem, c: ServoCarry) -> ServoCarry:
        """One closed-loop control step of one world: observe → RANSAC → q → PD → physics."""
        cfg = self.config
        ident = problem.ident
        key, k_o, k_r = jax.random.split(c.key, 3)
        T_now = self.world.body_pose_cam(c.world)
        P_k, valid_k, obs = self.observer(k_o, problem.profile, T_now, ident.body_points, c.obs)
        res = self._ransac(k_r, ident.P0, P_k, ident.valid0 & valid_k, problem.threshold)
        q = ident.space.to_config(res.pose.R, res.pose.t)
        # A failed estimate would read as the reference pose (identity): hold the last good one.
        q = jnp.where(res.ok | ~c.pd.started, q, c.pd.prev_q)
        u6, pd, info = pd_step(problem.controller, c.pd, q, problem.q_goal)
        u = u6[self._slots]
        u = jnp.where(problem.enabled & jnp.all(jnp.isfinite(u)), u, 0.0)
        world = self.world.step(c.world, u)
        e_t, e_r = _pose_error(self.world.body_pose_cam(world), problem.T_goal)
        within = (e_t <= cfg.tol_t_m) & (e_r <= math.radians(cfg.tol_r_deg))
        return ServoCarry(
            world=world,
            obs=obs,
            pd=pd,
            key=key,
            step=c.step + 1,
            last_bad=jnp.where(within, c.last_bad, c.step),
            done_step=jnp.where(info.done & (c.done_step < 0), c.step, c.done_step),
            inliers_sum=c.inliers_sum + res.num_inliers.astype(jnp.float32),
            failures=c.failures + (~res.ok).astype(jnp.int32),
            error_t=e_t,
            error_r=e_r,
        )

    def _advance_one(self, problem: ServoProblem, carry: ServoCarry, num_steps: int):
        def body(c, _):
            return self._servo_step_one(problem, c), None

        carry, _ = jax.lax.scan(body, carry, None, length=num_steps)
        return carry

    def _finish_one(self, problem: ServoProblem, c: ServoCarry) -> ServoMetrics:
        cfg = self.config
        n = jnp.maximum(c.step, 1)
        e_t0, e_r0 = _pose_error(
            self.world.pose_from_q(problem.ident.T_cam_W, problem.q_start_joint), problem.T_goal
        )
        converged = (c.error_t <= cfg.tol_t_m) & (c.error_r <= math.radians(cfg.tol_r_deg))
        return ServoMetrics(
            converged=converged,
            steps_to_converge=jnp.where(converged, c.last_bad + 1, c.step).astype(jnp.int32),
            steps_to_done=jnp.where(c.done_step >= 0, c.done_step + 1, c.step).astype(jnp.int32),
            final_error_t_m=c.error_t,
            final_error_r_deg=jnp.rad2deg(c.error_r),
            initial_error_t_m=e_t0,
            initial_error_r_deg=jnp.rad2deg(e_r0),
            ransac_inliers_mean=c.inliers_sum / n.astype(jnp.float32),
            ransac_failures=c.failures,
            goal_ok=problem.goal_ok,
            controlled=problem.enabled,
        )

    # ---- batched, jitted, sharded entry points ---------------------------------------------
    # One jit per entry point, each compiled once per EngineConfig (and per step count for
    # ``advance``); SweepParams are traced, so a sweep reuses the compiled code.

    def _servo_full_one(self, key, ident, params, num_steps):
        problem, carry = self._servo_init_one(key, ident, params)
        return self._finish_one(problem, self._advance_one(problem, carry, num_steps))

    def _run_one(self, key, params):
        k_ident, k_servo = jax.random.split(key)
        ident = self._identify_one(k_ident, params)
        servo = self._servo_full_one(k_servo, ident, params, self.config.servo_steps)
        return ident, servo

    def _jitted(self, name, make):
        if name not in self._jit:
            self._jit[name] = make()
        return self._jit[name]

    def identify(self, keys, params: SweepParams | None = None) -> IdentResult:
        """Identification rollouts of B worlds. keys: (B,) -> IdentResult with leading axis B."""
        keys, params = self._prepare(keys, params)
        fn = self._jitted("identify", lambda: self._distribute(jax.vmap(self._identify_one), 2))
        return fn(keys, params)

    def identify_oracle(self, keys, params: SweepParams | None = None) -> IdentResult:
        """Ground-truth identification of the same worlds as ``identify(keys)`` (see
        ``_identify_oracle_one``). keys: (B,) -> IdentResult (B,)."""
        keys, params = self._prepare(keys, params)
        make = lambda: self._distribute(jax.vmap(self._identify_oracle_one), 2)
        return self._jitted("identify_oracle", make)(keys, params)

    def servo(self, keys, ident: IdentResult, params: SweepParams | None = None) -> ServoMetrics:
        """Servo rollouts (``servo_steps`` steps) of identified worlds -> ServoMetrics (B,)."""
        keys, params = self._prepare(keys, params)
        steps = self.config.servo_steps

        def make():
            one = lambda k, i, p: self._servo_full_one(k, i, p, steps)
            return self._distribute(jax.vmap(one), 3)

        return self._jitted("servo", make)(keys, ident, params)

    def run(self, keys, params: SweepParams | None = None) -> dict[str, np.ndarray]:
        """Identification then servo for B worlds, one compiled program -> {metric: (B,)}.

        Each world's key is split in two (identification, servo). Units: metres, degrees.
        """
        keys, params = self._prepare(keys, params)
        fn = self._jitted("run", lambda: self._distribute(jax.vmap(self._run_one), 2))
        ident, servo = fn(keys, params)
        return metrics_dict(ident, servo)

    # ---- benchmark path: init, donated fixed-length chunks, metrics -------------------------

    def servo_init(self, keys, ident: IdentResult, params: SweepParams | None = None):
        """Draw start/goal, measure q*, build PD -> (ServoProblem, ServoCarry), batched."""
        keys, params = self._prepare(keys, params)
        fn = self._jitted("servo_init", lambda: self._distribute(jax.vmap(self._servo_init_one), 3))
        return fn(keys, ident, params)

    def advance(self, problem: ServoProblem, carry: ServoCarry, num_steps: int) -> ServoCarry:
        """``num_steps`` closed-loop steps of every world. ``carry`` is DONATED (its buffers
        hold the result; do not use it afterwards)."""
        num_steps = int(num_steps)

        def make():
            one = lambda p, c: self._advance_one(p, c, num_steps)
            return self._distribute(jax.vmap(one), 2, donate=(1,))

        fn = self._jitted(("advance", num_steps), make)
        with warnings.catch_warnings():
            # Zero-size MJX fields (no contacts, no equality rows) cannot be donated; harmless.
            warnings.filterwarnings("ignore", "Some donated buffers were not usable")
            return fn(problem, carry)

    def finish(self, problem: ServoProblem, carry: ServoCarry) -> ServoMetrics:
        """Per-world ServoMetrics from a carry (batched)."""
        fn = self._jitted("finish", lambda: self._distribute(jax.vmap(self._finish_one), 2))
        return fn(problem, carry)


def metrics_dict(ident: IdentResult, servo: ServoMetrics) -> dict[str, np.ndarray]:
    """Flatten batched results into {name: (B,) NumPy array} (names carry units)."""
    out = {
        "d_t": ident.d_t,
        "d_r": ident.d_r,
        "dims_correct": ident.dims_correct,
        "fit_ok": ident.fit_ok,
        "plane_error_deg": ident.plane_error_deg,
        "axis_error_deg": ident.axis_error_deg,
        "ident_ransac_inliers_mean": ident.ransac_inliers_mean,
        "ident_ransac_failures": ident.ransac_failures,
        "converged": servo.converged,
        "steps_to_converge": servo.steps_to_converge,
        "steps_to_done": servo.steps_to_done,
        "final_error_translation_m": servo.final_error_t_m,
        "final_error_rotation_deg": servo.final_error_r_deg,
        "initial_error_translation_m": servo.initial_error_t_m,
        "initial_error_rotation_deg": servo.initial_error_r_deg,
        "ransac_inliers_mean": servo.ransac_inliers_mean,
        "ransac_failures": servo.ransac_failures,
        "goal_ok": servo.goal_ok,
        "controlled": servo.controlled,
    }
    return {k: np.asarray(v) for k, v in out.items()}


def make_engine(
    config: EngineConfig | None = None, devices: Sequence[jax.Device] | int | None = None
) -> Engine:
    """Build the batch engine (impure setup happens here, once: MJCF, put_model).

    Args:
        config: static engine configuration (default ``EngineConfig()``).
        devices: devices to shard the world axis over: a list, a count (the first n of
            ``jax.devices()``), or None for all local devices.
    """
    config = EngineConfig() if config is None else config
    if isinstance(devices, int):
        avail = jax.devices()
        if not 1 <= devices <= len(avail):
            raise ValueError(f"asked for {devices} devices, {len(avail)} available")
        devices = avail[:devices]
    return Engine(config, devices)
