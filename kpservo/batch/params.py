"""Static configuration and traced sweep parameters of the batch engine.

- ``EngineConfig``: static (sizes, tolerances, PD settings): one compile per distinct value;
- ``SweepParams``: what a sweep varies, traced leaves (scalars or (B,) per world);
  ``make_params`` builds it.

Configurations use the masked (6,) layout of ``kpservo.identify`` (``TRANS_SLOTS`` then
``ROT_SLOTS``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from kpservo._struct import pytree_dataclass
from kpservo.control import BATCH_SERVO
from kpservo.control.settings import PAPER_KD, PAPER_KP
from kpservo.geometry.ransac import DEFAULT_THRESHOLD_M
from kpservo.identify import CONFIG_DIM, ROT_SLOTS, TRANS_SLOTS
from kpservo.sim import observe, tshape

# The world's actuators (v1, v2, w) drive the first two translation coordinates and the first
# rotation coordinate of q (discovered dims are ordered by decreasing σ): slots (0, 1, 3).
T_SHAPE_ACTUATOR_SLOTS = (TRANS_SLOTS.start, TRANS_SLOTS.start + 1, ROT_SLOTS.start)

# ---------------------------------------------------------------------------------------------
# Configuration (static) and sweep parameters (traced)
# ---------------------------------------------------------------------------------------------


_PD = BATCH_SERVO  # the batch loop's controller settings (kpservo.control.settings)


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
    # Convergence tolerances on the TRUE body error, and the PD's hold count and ė low-pass:
    # control.ControllerConfig's defaults (values and reasons in kpservo/control/settings.py).
    tol_t_m: float = _PD.tol_t_m
    tol_r_deg: float = _PD.tol_r_deg
    # Per-actuator command limit (m/s, m/s, rad/s), far above what PD asks on this task; it
    # only keeps a badly identified M from commanding absurd speeds.
    u_max: tuple[float, float, float] = (1.0, 1.0, 10.0)
    hold_steps: int = _PD.hold_steps
    derivative_alpha: float = _PD.derivative_alpha
    fit_robust: bool = True  # Huber IRLS for the input map (outlier poses from RANSAC slips)
    fit_smoothing: int = 0  # moving-average window of the input-map fit (0: none)
    # Slots of the masked (6,) configuration layout that the world's actuators (v1, v2, w)
    # drive: translations first, then the rotation, as discovered dims are ordered.
    actuator_slots: tuple[int, int, int] = T_SHAPE_ACTUATOR_SLOTS
    expected_dims: tuple[int, int] = (2, 1)  # ground truth (d_t, d_r) of the T-shape
    # The pose estimator, the pixel pipeline's (kpservo.pipeline.estimate): "reprojection"
    # (RANSAC-KU, then the fit on pixels with the depth as a weak prior, started from the KU
    # pose and the last one) or "ku" (RANSAC-KU alone, the paper's).
    estimator: str = "reprojection"
    reprojection_iterations: int = 8  # Levenberg–Marquardt steps of each fit
    reprojection_prior_sigma_rel: float = 0.03  # σ/z of the depth prior
    reprojection_cauchy_px: float = 2.0  # Cauchy kernel scale on the pixel residual
    reprojection_inlier_px: float = 3.0  # reprojection inlier gate, pixels
    # The reference I_0: the mean of this many observations of the still body (K still frames)
    # and the reference points' depth re-measured through the sequence's poses this many times
    # (identification.refine_reference_points); 1 and 0: the single observation, as the paper.
    reference_frames: int = 30
    reference_passes: int = 3
    # Physics substeps: "auto" = the closed-form chain step where the model allows it (the
    # T-shape does), else mjx.step; "mjx" forces mjx.step (kpservo.sim.mjx_world, PHYSICS).
    physics: str = "auto"
    # RANSAC's hypothesis scoring (geometry.ransac.score_hypotheses): "auto" = the expanded
    # GEMM form (on CPU and GPU: the fused form compiles for minutes on an H100 at B >= 4096);
    # "fused"/"expanded" force one.
    scoring: str = "auto"
    # The fixed-count loops inside a step (RANSAC's refits, the LM steps) written out (True) or
    # kept as loops of known trip count (False): fewer kernels against a larger program.
    unroll: bool = False
    # The reprojection fit's LM steps alone written out (None: as ``unroll``): each LM step is
    # then a few fused kernels instead of a loop body's ~15 launches and predicate copies.
    unroll_lm: bool | None = None
    # The LM pass over the points (geometry.reprojection.refine_pose_reprojection): "fused"
    # (one reduction fusion) or "materialized" (per-point factors written out first).
    lm_pass: str = "fused"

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
        if self.estimator not in ("reprojection", "ku"):
            bad("estimator", "must be 'reprojection' or 'ku'")
        if self.lm_pass not in ("fused", "materialized"):
            bad("lm_pass", "must be 'fused' or 'materialized'")
        if self.reference_frames < 1 or self.reference_passes < 0:
            bad("reference_frames", "need reference_frames >= 1 and reference_passes >= 0")
        if self.scoring not in ("auto", "fused", "expanded"):
            bad("scoring", "must be 'auto', 'fused' or 'expanded'")
        if self.physics not in ("auto", "chain", "mjx"):
            bad("physics", "must be 'auto', 'chain' or 'mjx'")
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


DEFAULT_RANSAC_THRESHOLD_M = DEFAULT_THRESHOLD_M  # geometry.ransac: the one home, with its reason


def make_params(
    kp: float = PAPER_KP,
    kd: float = PAPER_KD,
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
