"""Types of the batch engine: static config, traced sweep parameters, per-world results.

- ``EngineConfig`` (static, one compile per distinct value) and ``SweepParams`` (traced
  leaves, scalars or (B,) per world; ``make_params`` builds it);
- ``IdentResult`` (identification rollout), ``ServoProblem`` (a servo rollout's per-world
  constants), ``ServoCarry`` (its scan carry), ``ServoMetrics`` (its outcome);
- ``metrics_dict``: batched results -> {name: (B,) NumPy array}.

Configurations use the masked (6,) layout of ``kpservo.identify`` (``TRANS_SLOTS`` then
``ROT_SLOTS``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from kpservo._struct import pytree_dataclass
from kpservo.control.pd import PDController, PDState
from kpservo.geometry import Pose
from kpservo.identify import CONFIG_DIM, ROT_SLOTS, TRANS_SLOTS, ConfigSpace
from kpservo.sim import observe, tshape
from kpservo.sim.mjx_world import MJXState

# The world's actuators (v1, v2, w) drive the first two translation coordinates and the first
# rotation coordinate of q (discovered dims are ordered by decreasing σ): slots (0, 1, 3).
T_SHAPE_ACTUATOR_SLOTS = (TRANS_SLOTS.start, TRANS_SLOTS.start + 1, ROT_SLOTS.start)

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
    actuator_slots: tuple[int, int, int] = T_SHAPE_ACTUATOR_SLOTS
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
        slots = self.actuator_slots
        if len(set(slots)) != 3 or not all(0 <= s < CONFIG_DIM for s in slots):
            bad("actuator_slots", f"need 3 distinct slots in 0..{CONFIG_DIM - 1}")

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
