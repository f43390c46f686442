"""Per-world state and results of the batch engine's rollouts (leading axis B when batched).

``IdentResult`` (identification rollout), ``ServoProblem`` (a servo rollout's per-world
constants), ``ServoCarry`` (its scan carry), ``ServoMetrics`` (its outcome), and
``metrics_dict`` (batched results -> {name: (B,) NumPy array}).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from kpservo._struct import pytree_dataclass
from kpservo.control.pd import PDController, PDState
from kpservo.geometry import Pose
from kpservo.identify import ConfigSpace
from kpservo.sim.mjx_world import MJXState


@pytree_dataclass
class IdentResult:
    """Per-world outcome of the identification rollout (leading axis B when batched).

    Attributes:
        T_cam_W: the world's camera extrinsics (Pose (3, 3), (3,) m): plane frame -> camera.
        body_points: (N, 3) body-fixed keypoints in B, metres.
        q0: (3,) true joint positions of the reference frame (m, m, rad).
        P0: (N, 3) measured reference keypoints (camera frame, metres), the observation at reset.
        valid0: (N,) bool, which of them were observed.
        camera_key: (2,) uint32 raw key of the camera's static depth field (the servo rollout
            sees the same camera).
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
    camera_key: jnp.ndarray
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
        pose: the last trusted pose estimate (a start of the next one).
        pose_ok: () bool, ``pose`` holds an estimate.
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
    pose: Any = None
    pose_ok: Any = None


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
