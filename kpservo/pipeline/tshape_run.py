"""End-to-end PBVS on the simulated T-shape: identification, servo, ground-truth baseline.

The scene (plane orientation, start and goal) is drawn from one seed. Everything the method
sees goes through the ``RGBDSource``/``Actuator`` protocols; ground truth is used only to score
the run and to drive the ground-truth baseline controller (paper Fig. 5).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from kpservo.geometry import so3
from kpservo.pipeline.identification import Identification, IdentificationConfig, run_identification
from kpservo.pipeline.servo import Servo, ServoConfig, ServoResult, run_gt_servo
from kpservo.rgbd import Intrinsics, RGBDFrame
from kpservo.sim.explore import ExploreConfig, explore
from kpservo.sim.tshape import TShapeConfig, TShapeWorld


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Start/goal draws of one T-shape scene.

    Attributes:
        start_fraction: start and goal joint positions are drawn uniformly within this fraction
            of each joint's half range.
        min_goal_distance_m: redraw a goal closer than this to the start (translation part).
        min_goal_angle_deg: ...or whose hinge angle differs by less than this.
    """

    start_fraction: float = 0.6
    min_goal_distance_m: float = 0.03
    min_goal_angle_deg: float = 10.0


@dataclasses.dataclass
class TShapeRun:
    """Everything one scene produced."""

    ident: Identification
    servo: ServoResult
    gt_servo: ServoResult | None
    q_start_joint: np.ndarray
    q_goal_joint: np.ndarray
    final_error: dict
    gt_final_error: dict | None
    timings: dict
    ident_pose_error: dict | None = None  # per-frame errors (identification_pose_errors)


class LensIgnored:
    """An ``RGBDSource`` that shows ``inner``'s frames, pixels untouched (still as its lens
    recorded them), labelled with the pinhole part of its intrinsics only: what the pipeline is
    handed by a user who forgot the camera's lens model. Everything downstream (depth
    back-projection, the estimators' reprojection fits) then treats raw pixels as ideal ones."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self._intrinsics = inner.intrinsics.pinhole()

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def capture(self) -> RGBDFrame:
        return dataclasses.replace(self.inner.capture(), intrinsics=self._intrinsics)

    def close(self) -> None:
        self.inner.close()


def identification_pose_errors(
    ident: Identification, true_poses: list, points_body: np.ndarray
) -> dict[str, np.ndarray]:
    """The identification's per-frame pose error against the truth, split by the plane.

    For frame k, the estimate (R_k, t_k) (reference -> frame k, camera coordinates) against the
    true relative pose D_k = T_cam_B(k) ∘ T_cam_B(0)⁻¹: the error rotation R_k D_kᵀ as a
    rotation vector, split into its component about the plane normal n (the body's z axis in
    I_0) and the rest (tilt); the error of the displacement of the body's centroid,
    (R_k ĉ + t_k − ĉ) − (D_k(c) − c), split into its in-plane part and the part along n, with
    ĉ the centroid of the identification's reference points (the estimator's view of the body)
    and c the true body point on ĉ's ray (where the ray meets the true top face, whose points
    ``points_body`` are): an origin-free measure, in which a camera's depth-scale error s
    scales the displacement by s (where the error at a fixed point would grow with the distance
    of the camera's origin). Frames whose estimate is not ok are left out.
    -> {"about_normal_deg", "tilt_deg", "in_plane_mm", "normal_mm"}: (K,) over frames k ≥ 1.
    """
    T0 = true_poses[0]
    R0, t0 = np.asarray(T0.R, float), np.asarray(T0.t, float)
    n = R0[:, 2]
    c_hat = np.asarray(ident.P0, float)[np.asarray(ident.valid0, bool)].mean(0)
    on_face = float(points_body[:, 2].mean()) * n + t0  # a point of the true top face
    c = c_hat * float(n @ on_face) / float(n @ c_hat)
    out = {k: [] for k in ("about_normal_deg", "tilt_deg", "in_plane_mm", "normal_mm")}
    for k in range(1, len(true_poses)):
        if not ident.pose_ok[k]:
            continue
        Rk, tk = np.asarray(true_poses[k].R, float), np.asarray(true_poses[k].t, float)
        Dr = Rk @ R0.T
        Dt = tk - Dr @ t0
        Re = np.asarray(ident.rotations[k], float) @ Dr.T
        r = np.asarray(so3.log_np(Re))
        rn = float(r @ n)
        moved = np.asarray(ident.rotations[k], float) @ c_hat + ident.translations[k] - c_hat
        e = moved - (Dr @ c + Dt - c)
        en = float(e @ n)
        out["about_normal_deg"].append(abs(np.degrees(rn)))
        out["tilt_deg"].append(np.degrees(np.linalg.norm(r - rn * n)))
        out["in_plane_mm"].append(1e3 * np.linalg.norm(e - en * n))
        out["normal_mm"].append(1e3 * abs(en))
    return {k: np.asarray(v) for k, v in out.items()}


def draw_start_goal(
    world: TShapeWorld, seed: int, cfg: SceneConfig
) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng([int(seed), 0x5E4F0])
    lo, hi = world.joint_range[:, 0], world.joint_range[:, 1]
    half = 0.5 * (hi - lo) * cfg.start_fraction
    mid = 0.5 * (hi + lo)
    start = rng.uniform(mid - half, mid + half)
    for _ in range(1000):
        goal = rng.uniform(mid - half, mid + half)
        if (
            np.linalg.norm(goal[:2] - start[:2]) >= cfg.min_goal_distance_m
            and abs(np.degrees(goal[2] - start[2])) >= cfg.min_goal_angle_deg
        ):
            return start, goal
    raise RuntimeError("could not draw a goal far enough from the start")


def pose_error(world: TShapeWorld, T_goal, points_body: np.ndarray) -> tuple[float, float]:
    """True error now vs the goal pose: (translation m, rotation deg).

    Translation: RMS over the body's top-face points of their distance to where they are at the
    goal (a material, frame-independent measure; for a pure translation it is the displacement).
    Rotation: geodesic angle between the two body orientations.
    """
    T = world.body_pose_cam()
    R, t = np.asarray(T.R), np.asarray(T.t)
    Rg, tg = np.asarray(T_goal.R), np.asarray(T_goal.t)
    d = points_body @ R.T + t - (points_body @ Rg.T + tg)
    et = float(np.sqrt(np.mean(np.sum(d**2, axis=1))))
    er = float(np.degrees(so3.angle(jnp.asarray(Rg.T @ R, jnp.float32))))
    return et, er


def run_tshape(
    world_cfg: TShapeConfig,
    ident_cfg: IdentificationConfig,
    servo_cfg: ServoConfig,
    *,
    explore_cfg: ExploreConfig | None = None,
    scene_cfg: SceneConfig | None = None,
    identification: Identification | str | Path | None = None,
    gt_baseline: bool = True,
    ignore_lens: bool = False,
    logger=None,
    progress: Callable[[str, int, int], None] | None = None,
) -> TShapeRun:
    """One scene end to end. ``identification`` reuses a saved identification (same world).

    ``ignore_lens``: the frames are still rendered through the world's lens, but every stage
    of the pipeline (identification, goal/start matching, the servo's estimator) sees them
    through ``LensIgnored``, i.e. with the pinhole intrinsics. Ground truth is unaffected.
    """
    explore_cfg = explore_cfg or ExploreConfig(dt_s=world_cfg.dt_s)
    scene_cfg = scene_cfg or SceneConfig()
    timings: dict[str, float] = {}
    ident_err = None
    with TShapeWorld(world_cfg) as world:
        camera = LensIgnored(world) if ignore_lens else world  # what the pipeline sees
        points_body = world.top_face_points(200, seed=1)
        world.reset(qpos=np.zeros(3))
        T_ref = world.body_pose_cam()
        t0 = time.perf_counter()
        if identification is None:
            commands = explore(world_cfg.seed, world.joint_range, np.zeros(3), explore_cfg)

            counter = [0]
            true_poses = []

            def on_frame(frame, u):
                true_poses.append(world.body_pose_cam())
                if logger is not None:
                    logger.frame("ident_step", counter[0], frame)
                counter[0] += 1

            ident, _ = run_identification(
                camera, world, commands, world_cfg.dt_s, ident_cfg,
                progress=(lambda k, n: progress("identification", k, n)) if progress else None,
                on_frame=on_frame,
            )  # fmt: skip
            ident_err = identification_pose_errors(ident, true_poses, points_body)
        elif isinstance(identification, Identification):
            ident = identification
        else:
            ident = Identification.load(identification)
        timings["identification_s"] = time.perf_counter() - t0

        q_start, q_goal = draw_start_goal(world, world_cfg.seed, scene_cfg)
        world.reset(qpos=q_goal)
        goal_frame = camera.capture()
        T_goal = world.body_pose_cam()

        t0 = time.perf_counter()
        servo = Servo(ident, servo_cfg)
        q_star = servo.goal_config(goal_frame)
        world.reset(qpos=q_start)

        def truth():
            return pose_error(world, T_goal, points_body)

        def on_step(k, frame, rec):
            if logger is not None:
                logger.frame("servo_step", k, frame, q=rec["q"], q_goal=q_star)

        result = servo.run(
            camera, world, q_star, truth=truth, on_step=on_step,
            progress=(lambda k, n: progress("servo", k, n)) if progress else None,
        )  # fmt: skip
        final = dict(zip(("translation_m", "rotation_deg"), truth(), strict=True))
        timings["servo_s"] = time.perf_counter() - t0

        gt = gt_final = None
        if gt_baseline:
            t0 = time.perf_counter()
            world.reset(qpos=q_start)
            space = ident.space

            def true_config():
                T = world.body_pose_cam()
                D = world.relative_pose(T, T_ref)
                return np.asarray(
                    space.to_config(jnp.asarray(D.R, jnp.float32), jnp.asarray(D.t, jnp.float32))
                )

            T_goal_rel = world.relative_pose(T_goal, T_ref)
            q_goal_true = np.asarray(
                space.to_config(
                    jnp.asarray(T_goal_rel.R, jnp.float32), jnp.asarray(T_goal_rel.t, jnp.float32)
                )
            )
            gt = run_gt_servo(
                ident, world, true_config, q_goal_true, servo_cfg.controller, truth=truth
            )
            gt_final = dict(zip(("translation_m", "rotation_deg"), truth(), strict=True))
            timings["gt_servo_s"] = time.perf_counter() - t0
    return TShapeRun(ident, result, gt, q_start, q_goal, final, gt_final, timings, ident_err)
