"""Single-world kernels of the batch engine: reset, step and finish of ONE world, pure JAX.

One world's loop, per control step (paper Section II, keypoint level):

    MJX physics (``substeps`` in lax.scan) → keypoint-level observation (TrackerProfile)
    → ``ransac_kabsch`` against the reference keypoints P_0 → ConfigSpace.to_config (masked)
    → PD → u

Every method of ``WorldKernels`` takes and returns one world's values (no batch axis); the
engine (``kpservo.batch.engine``) vmaps them over worlds, jits and shards them.

- **Identification** (``identify``): reset (the reference frame I_0; its observation is P_0),
  an exploration excitation for T steps, per-step relative poses by RANSAC-KU →
  ``discover_config_space`` → ``fit_input_map_masked`` (M (6, 6) with masks).
- **Servo** (``servo_init`` → ``servo_step``/``advance`` → ``finish``): start and goal joint
  positions drawn per world; the goal configuration q* is *measured* through the same
  observation + RANSAC path at the goal pose (the paper's I* against I_0), then PD for up to
  ``servo_steps`` steps. Metrics are scan carries (nothing is stacked per step), so the servo
  path's memory does not grow with steps.

**A RANSAC failure in the servo loop** (``ok=False``: too few inliers) holds the last accepted
q and keeps the PD running on it, so the world is still commanded (the proportional term from
the held q, the derivative term decaying), and the failure is counted (``ransac_failures``).
The pixel-level loops (``kpservo.pipeline``) differ: they command zero on an untrusted step
and restart the controller when the track resumes. Kept as it is: the recorded ablations
(their noisiest cells have servo-step failures) were measured with it.

Keys: every random draw has its own key, split from the world's key (clean under
``jax.debug_key_reuse``).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from kpservo.batch.params import EngineConfig, SweepParams
from kpservo.batch.state import IdentResult, ServoCarry, ServoMetrics, ServoProblem
from kpservo.control import make_pd_controller, pd_init, pd_step
from kpservo.geometry import Pose, so3
from kpservo.geometry.ransac import ransac_kabsch
from kpservo.geometry.reprojection import (
    ReprojectionNoise,
    estimate_pose_reprojection,
    ray_depth_samples,
)
from kpservo.identify import CONFIG_DIM, ConfigSpace, discover_config_space, fit_input_map_masked
from kpservo.identify.configspace import TRACKED_NOISE_FLOOR_R_RAD
from kpservo.sim import observe
from kpservo.sim.explore import ExploreConfig, explore_jax
from kpservo.sim.mjx_world import MJXState, MJXWorld, matmul3

# ---------------------------------------------------------------------------------------------
# Observation model adapter, geometry helpers
# ---------------------------------------------------------------------------------------------


class Observer:
    """``kpservo.sim.observe.observe`` bound to one world's camera and scene geometry."""

    def __init__(self, world: MJXWorld):
        c = world.config
        fx, fy, cx, cy = (float(x) for x in world.intrinsics_array)
        self.intr = jnp.asarray([fx, fy, cx, cy, c.width, c.height], jnp.float32)
        self.scene = observe.SceneGeometry.from_config(c)

    def init(self, n: int, key: jax.Array | None = None) -> observe.ObsState:
        """Fresh observation state; ``key`` draws the camera's static depth field."""
        return observe.ObsState.init(n, key)

    def sample_points(self, key: jax.Array, n: int) -> jnp.ndarray:
        return observe.sample_top_face(key, n, self.scene)

    def __call__(self, key, profile, T_cam_B: Pose, body_points, state):
        """-> (P (N, 3) metres, valid (N,) bool, state)."""
        _, P_cam, valid, state = self.full(key, profile, T_cam_B, body_points, state)
        return P_cam, valid, state

    def full(self, key, profile, T_cam_B: Pose, body_points, state):
        """-> (uv (N, 2) pixels, P (N, 3) metres, valid (N,) bool, state)."""
        return observe.observe(key, profile, T_cam_B, body_points, self.intr, state, self.scene)


def _angle_between_lines_deg(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Unsigned angle between two lines (directions a, b (3,)), degrees in [0, 90]."""
    c = jnp.abs(jnp.dot(a, b)) / jnp.maximum(jnp.linalg.norm(a) * jnp.linalg.norm(b), 1e-12)
    s = jnp.linalg.norm(jnp.cross(a, b)) / jnp.maximum(
        jnp.linalg.norm(a) * jnp.linalg.norm(b), 1e-12
    )
    return jnp.rad2deg(jnp.arctan2(s, c))


def _pose_error(T: Pose, T_goal: Pose) -> tuple[jnp.ndarray, jnp.ndarray]:
    """True error of body pose T vs T_goal: (‖t − t*‖ metres, angle(R R*ᵀ) radians)."""
    return jnp.linalg.norm(T.t - T_goal.t), so3.angle(matmul3(T.R, T_goal.R.T))


class _Reference(NamedTuple):
    """A world's reference frame I_0, drawn from its identification key."""

    state: MJXState  # the world at reset
    T_cam_B0: Pose  # true body pose at reset, camera frame
    obs_state: Any  # observation-model state after observing I_0
    k_explore: jax.Array
    k_loop: jax.Array
    fields: dict  # the IdentResult fields it fixes: T_cam_W, body_points, q0, P0, valid0


# ---------------------------------------------------------------------------------------------
# Single-world kernels
# ---------------------------------------------------------------------------------------------


class WorldKernels:
    """One world's identification and servo rollouts (impure setup here, once: MJCF,
    put_model; every method is then a pure function of its arguments, vmappable)."""

    def __init__(self, config: EngineConfig):
        self.config = config
        self.world = MJXWorld(
            config.world, init_fraction=config.ident_init_fraction, physics=config.physics
        )
        self.observer = Observer(self.world)
        self.explore_config = ExploreConfig(steps=config.ident_steps, dt_s=config.dt_s)
        self.joint_range = jnp.asarray(self.world.joint_range)
        self.slots = jnp.asarray(config.actuator_slots)

    def ransac(self, key, P0, P, valid, threshold):
        """``ransac_kabsch`` with the engine's static sizes. P0, P: (N, 3) metres; valid: (N,);
        threshold: () metres -> RansacResult."""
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
            scoring=cfg.scoring,
            unroll=cfg.unroll,
        )

    def estimate(self, key, P0, valid0, obs, threshold, prev: Pose, prev_ok, pixel_sigma):
        """One frame's pose against the reference, by ``config.estimator``.

        P0, valid0: the reference points; obs: (uv, P, valid) of the frame; prev, prev_ok: the
        last trusted pose (a start of the reprojection fit); pixel_sigma: the tracker's pixel
        σ (the profile's: the keypoint level knows it; at least 0.05 px). -> (Pose, ok,
        num_inliers).
        """
        cfg = self.config
        uv, P, valid = obs
        if cfg.estimator == "ku":
            res = self.ransac(key, P0, P, valid0 & valid, threshold)
            return res.pose, res.ok, res.num_inliers
        noise = ReprojectionNoise(
            jnp.maximum(jnp.asarray(pixel_sigma, jnp.float32), 0.05),
            jnp.float32(cfg.reprojection_prior_sigma_rel),
            jnp.float32(cfg.reprojection_cauchy_px),
        )
        res = estimate_pose_reprojection(
            key, P0, uv, P[:, 2], valid0 & valid, self.observer.intr[:4], prev, prev_ok,
            num_hypotheses=cfg.num_hypotheses, threshold=threshold,
            lo_iterations=cfg.ransac_lo_iterations, min_inliers=cfg.ransac_min_inliers,
            noise=noise, iterations=cfg.reprojection_iterations,
            inlier_px=cfg.reprojection_inlier_px, scoring=cfg.scoring, unroll=cfg.unroll,
            unroll_lm=cfg.unroll_lm, lm_pass=cfg.lm_pass,
        )  # fmt: skip
        return res.pose, res.ok, res.num_inliers

    def _embed_u(self, u3: jnp.ndarray) -> jnp.ndarray:
        """Actuator commands (..., 3) -> the masked layout (..., 6)."""
        out = jnp.zeros(u3.shape[:-1] + (CONFIG_DIM,), u3.dtype)
        return out.at[..., self.slots].set(u3)

    def _reference(self, key: jax.Array, params: SweepParams) -> _Reference:
        """Reset, body keypoints and the observation of I_0 (P_0): shared by ``identify`` and
        ``identify_oracle``, so that the same key gives the same world in both."""
        cfg = self.config
        k_world, k_pts, k_explore, k_obs0, k_loop = jax.random.split(key, 5)
        state = self.world.reset(k_world)
        pts = self.observer.sample_points(k_pts, cfg.num_keypoints)
        T_cam_B0 = self.world.body_pose_cam(state)
        # One camera per world: its static depth field, the same in the servo rollout.
        k_cam = jax.random.fold_in(k_obs0, 1)
        init = self.observer.init(cfg.num_keypoints, k_cam)
        if cfg.reference_frames == 1:
            P0, valid0, obs_state = self.observer(k_obs0, params.profile, T_cam_B0, pts, init)
        else:
            # I_0 as the pixel pipeline records it: the mean of K observations of the still
            # body (one camera: one static depth field; the per-frame parts average out).
            Ps, vs, states = jax.vmap(
                lambda k: self.observer(k, params.profile, T_cam_B0, pts, init)
            )(jax.random.split(k_obs0, cfg.reference_frames))
            count = jnp.sum(vs, axis=0)
            P0 = jnp.sum(jnp.where(vs[..., None], Ps, 0.0), axis=0) / jnp.maximum(count, 1)[:, None]
            valid0 = count >= max(1, cfg.reference_frames // 2)
            P0 = jnp.where(valid0[:, None], P0, 0.0)
            obs_state = jax.tree.map(lambda x: x[0], states)
        fields = dict(
            T_cam_W=state.T_cam_W, body_points=pts, q0=state.data.qpos, P0=P0, valid0=valid0,
            camera_key=jax.random.key_data(k_cam),
        )  # fmt: skip
        return _Reference(state, T_cam_B0, obs_state, k_explore, k_loop, fields)

    def identify(self, key: jax.Array, params: SweepParams) -> IdentResult:
        """Identification rollout of one world: key () -> IdentResult (no batch axis)."""
        cfg = self.config
        ref = self._reference(key, params)
        pts, P0, valid0 = (ref.fields[k] for k in ("body_points", "P0", "valid0"))
        q0, T_cam_W = ref.fields["q0"], ref.fields["T_cam_W"]
        u_seq = explore_jax(ref.k_explore, self.joint_range, q0, self.explore_config)  # (T, 3)
        eye = Pose(jnp.eye(3, dtype=jnp.float32), jnp.zeros(3, jnp.float32))

        def sequence(P0):
            """The excitation with poses against P0 (the same keys, so the same frames, on
            every pass) -> per-step R, t, ok, inliers and the reference-ray depth samples."""
            rays = P0 / jnp.where(P0[:, 2:3] > 0, P0[:, 2:3], 1.0)

            def body(carry, u):
                # The loop key rides in the carry and is split every step (keys as scan xs
                # trip jax.debug_key_reuse under vmap, a false positive of the checker).
                state, obs_state, k, prev, prev_ok = carry
                k, k_o, k_r = jax.random.split(k, 3)
                state = self.world.step(state, u)
                uv, P_k, valid_k, obs_state = self.observer.full(
                    k_o, params.profile, self.world.body_pose_cam(state), pts, obs_state
                )
                pose, ok, inl = self.estimate(
                    k_r, P0, valid0, (uv, P_k, valid_k), params.ransac_threshold_m, prev,
                    prev_ok, params.profile.pixel_sigma_px,
                )  # fmt: skip
                s = ray_depth_samples(P_k, pose.R, pose.t, rays)
                s = jnp.where(ok & valid_k & valid0 & (s > 0), s, jnp.nan)
                prev = Pose(jnp.where(ok, pose.R, prev.R), jnp.where(ok, pose.t, prev.t))
                return (state, obs_state, k, prev, prev_ok | ok), (pose.R, pose.t, ok, inl, s)

            # every pass replays the same frames: the loop key is reused on purpose
            k_loop = jax.random.clone(ref.k_loop)
            init = (ref.state, ref.obs_state, k_loop, eye, jnp.zeros((), bool))
            return jax.lax.scan(body, init, u_seq)[1]

        def refine(P0, S_seq):
            # the reference depth re-measured through the poses (refine_reference_points)
            S = jnp.concatenate([jnp.where(valid0, P0[:, 2], jnp.nan)[None], S_seq])
            count = jnp.sum(jnp.isfinite(S), axis=0)
            z = jnp.nanmedian(jnp.where(count[None] >= 5, S, 0.0), axis=0)
            use = valid0 & (count >= 5) & jnp.isfinite(z)
            rays = P0 / jnp.where(P0[:, 2:3] > 0, P0[:, 2:3], 1.0)
            return jnp.where(use[:, None], rays * z[:, None], P0)

        def one_pass(i, carry):
            # passes 0 … reference_passes−1 refine P0 through the poses; the last pass's poses
            # (against the final P0) are the identification's
            P0, _ = carry
            seq = sequence(P0)
            P0 = jnp.where(i < cfg.reference_passes, refine(P0, seq[4]), P0)
            return P0, seq[:4]

        # A loop, not a Python for: the sequence (120 engine steps in a scan) is then ONE copy
        # in the program however many passes there are (trace, lowering and compile time).
        T = u_seq.shape[0]
        f32 = jnp.float32
        first = (jnp.zeros((T, 3, 3), f32), jnp.zeros((T, 3), f32), jnp.zeros(T, bool),
                 jnp.zeros(T, jnp.int32))  # fmt: skip
        P0, (R_k, t_k, ok_k, inl_k) = jax.lax.fori_loop(
            0, cfg.reference_passes + 1, one_pass, (P0, first)
        )
        ref.fields["P0"] = P0
        # Frame 0 is the reference itself: identity, exactly.
        R_all = jnp.concatenate([jnp.eye(3, dtype=R_k.dtype)[None], R_k])
        t_all = jnp.concatenate([jnp.zeros((1, 3), t_k.dtype), t_k])
        ok_all = jnp.concatenate([jnp.ones((1,), bool), ok_k])
        n0 = jnp.maximum(jnp.sum(valid0), 1)
        centroid = jnp.sum(jnp.where(valid0[:, None], P0, 0.0), axis=0) / n0
        # The floors of identification from tracked keypoints, the pixel pipeline's too.
        space = discover_config_space(
            R_all, t_all, ref_centroid=centroid, valid=ok_all, inputs=u_seq,
            noise_floor_r=TRACKED_NOISE_FLOOR_R_RAD,
        )  # fmt: skip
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
        normal = T_cam_W.R[:, 2]  # plane normal = hinge axis, camera frame
        plane_normal = jnp.cross(space.axes_t[:, 0], space.axes_t[:, 1])
        return IdentResult(
            **ref.fields,
            space=space,
            M=fit.M,
            fit_ok=fit.ok,
            d_t=d_t,
            d_r=d_r,
            dims_correct=(d_t == cfg.expected_dims[0]) & (d_r == cfg.expected_dims[1]),
            plane_error_deg=jnp.where(
                d_t >= 2, _angle_between_lines_deg(plane_normal, normal), 90.0
            ),
            axis_error_deg=jnp.where(
                d_r >= 1, _angle_between_lines_deg(space.axes_r[:, 0], normal), 90.0
            ),
            ransac_inliers_mean=jnp.mean(inl_k.astype(jnp.float32)),
            ransac_failures=jnp.sum(~ok_k).astype(jnp.int32),
        )

    def identify_oracle(self, key: jax.Array, params: SweepParams) -> IdentResult:
        """The identification a perfect excitation and tracker would give, from ground truth.

        Same world draws as ``identify`` (same key → same camera, q0, keypoints, P0), but the
        ConfigSpace is the true one (plane axes, hinge axis, hinge point as pivot) and M is the
        true input map, which in this layout is the identity: q = (Δq1, Δq2, 0, Δq3, 0, 0) and
        the actuators drive slots (0, 1, 3). Isolates the servo stage from identification
        errors (the paper's Fig. 5 comparison), and gives the benchmark a cheap setup.
        """
        cfg = self.config
        ref = self._reference(key, params)
        R_cw = ref.state.T_cam_W.R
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
            pivot=ref.T_cam_B0.apply(hinge_B),
            mean_t=zeros3,
            mean_r=zeros3,
            origin_t=zeros3,
            origin_r=zeros3,
        )
        return IdentResult(
            **ref.fields,
            space=space,
            M=jnp.eye(CONFIG_DIM, dtype=jnp.float32),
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

    def servo_init(self, key: jax.Array, ident: IdentResult, params: SweepParams):
        """Draw start and goal, measure q*, build the PD -> (ServoProblem, ServoCarry)."""
        cfg = self.config
        k_start, k_goal, k_sw, k_gobs, k_gr, k_loop = jax.random.split(key, 6)
        q_goal_joint = self._draw_joint(k_goal)
        q_start_joint = self._draw_joint(k_start)
        # The goal is only looked at, never simulated: the world's forward kinematics suffice.
        T_goal = self.world.pose_from_q(ident.T_cam_W, q_goal_joint)
        obs0 = self.observer.init(cfg.num_keypoints, jax.random.wrap_key_data(ident.camera_key))
        # q*: the goal image measured against I_0 through the same observation + RANSAC path.
        obs_g = self.observer.full(k_gobs, params.profile, T_goal, ident.body_points, obs0)[:3]
        eye = Pose(jnp.eye(3, dtype=jnp.float32), jnp.zeros(3, jnp.float32))
        no = jnp.zeros((), bool)
        pose_g, ok_g, _ = self.estimate(
            k_gr, ident.P0, ident.valid0, obs_g, params.ransac_threshold_m, eye, no,
            params.profile.pixel_sigma_px,
        )  # fmt: skip
        # A failed input-map fit (wrong dims, poor excitation) leaves M singular: such a world
        # is not servoed (u = 0), and its metrics say so, rather than feeding NaN to physics.
        enabled = ident.fit_ok & jnp.all(jnp.isfinite(ident.M))
        M = jnp.where(enabled, ident.M, jnp.eye(CONFIG_DIM, dtype=ident.M.dtype))
        u_max = (
            jnp.full(CONFIG_DIM, jnp.inf, jnp.float32).at[self.slots].set(jnp.asarray(cfg.u_max))
        )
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
            q_goal=ident.space.to_config(pose_g.R, pose_g.t),
            goal_ok=ok_g,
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
            pose=eye,
            pose_ok=no,
        )
        return problem, carry

    def servo_step(self, problem: ServoProblem, c: ServoCarry) -> ServoCarry:
        """One closed-loop control step of one world: observe → RANSAC → q → PD → physics.

        On a RANSAC failure (after the first step) q is the last accepted one (``pd.prev_q``)
        and the PD still runs: see the module docstring for how this differs from the
        pixel-level loops, which command zero.
        """
        cfg = self.config
        ident = problem.ident
        key, k_o, k_r = jax.random.split(c.key, 3)
        T_now = self.world.body_pose_cam(c.world)
        uv, P_k, valid_k, obs = self.observer.full(
            k_o, problem.profile, T_now, ident.body_points, c.obs
        )
        pose, ok, num_inliers = self.estimate(
            k_r, ident.P0, ident.valid0, (uv, P_k, valid_k), problem.threshold, c.pose,
            c.pose_ok, problem.profile.pixel_sigma_px,
        )  # fmt: skip
        q = ident.space.to_config(pose.R, pose.t)
        # A failed estimate would read as the reference pose (identity): hold the last good one.
        q = jnp.where(ok | ~c.pd.started, q, c.pd.prev_q)
        u6, pd, info = pd_step(problem.controller, c.pd, q, problem.q_goal)
        u = u6[self.slots]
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
            inliers_sum=c.inliers_sum + num_inliers.astype(jnp.float32),
            failures=c.failures + (~ok).astype(jnp.int32),
            error_t=e_t,
            error_r=e_r,
            pose=Pose(jnp.where(ok, pose.R, c.pose.R), jnp.where(ok, pose.t, c.pose.t)),
            pose_ok=c.pose_ok | ok,
        )

    def advance(self, problem: ServoProblem, carry: ServoCarry, num_steps: int) -> ServoCarry:
        """``num_steps`` (static) servo steps in ``lax.scan``."""

        def body(c, _):
            return self.servo_step(problem, c), None

        carry, _ = jax.lax.scan(body, carry, None, length=num_steps)
        return carry

    def finish(self, problem: ServoProblem, c: ServoCarry) -> ServoMetrics:
        """The world's ServoMetrics from its carry."""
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

    def servo(self, key, ident: IdentResult, params: SweepParams, num_steps: int):
        """init → ``num_steps`` steps → finish -> ServoMetrics."""
        problem, carry = self.servo_init(key, ident, params)
        return self.finish(problem, self.advance(problem, carry, num_steps))

    @staticmethod
    def run_keys(key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """A world's key -> (identification key, servo key), as ``run`` splits it."""
        k_ident, k_servo = jax.random.split(key)
        return k_ident, k_servo

    def run(self, key, params: SweepParams) -> tuple[IdentResult, ServoMetrics]:
        """Identification then ``servo_steps`` servo steps; the key is split in two."""
        k_ident, k_servo = self.run_keys(key)
        ident = self.identify(k_ident, params)
        return ident, self.servo(k_servo, ident, params, self.config.servo_steps)
