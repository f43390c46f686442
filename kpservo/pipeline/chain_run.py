"""One articulated run at keypoint level: excitation tracks → ``identify_articulated`` → the
structure scored against the truth → a servo of every joint to a goal configuration.

``run_chain(config, seed)`` is what ``experiments/servo_chain.py`` and
``scripts/servo_chains.py`` run per seed:

* tracks of an excitation (``sim.chain_tracks.chain_tracks``: 120 frames, surface points on
  every link and the ground, depth noise along the ray, pixel noise, self-occlusion; the seed
  draws the excitation, the points and the noise);
* ``identify_articulated`` on them, scored by ``identify.metrics.score_structure``;
* servos from a start to a goal configuration drawn from the seed (uniform in the middle 80 %
  of each joint range), observing the same keypoints with the same noise model at every step
  (``observe_keypoints``; the goal: ``goal_frames`` frames of the still goal scene), one
  controller (``ChainServoConfig``) for all: ``keypoints`` (identified model, estimated q: the
  method), ``truth_model`` (the identification a perfect one would give, q estimated from the
  same keypoints: separates identification from estimation) and ``oracle`` (true joint values,
  true map q̇ = u).

Success on the true link poses (``pipeline.chain_servo.chain_success``): strict (every link
within 2 mm / 0.5° of its goal pose, at the link box's centre) and CNS's rule.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from kpservo.control.chain_servo import ChainServoConfig
from kpservo.control.chain_truth import model_from_truth
from kpservo.identify.articulated import ArticulatedConfig, ArticulatedModel, identify_articulated
from kpservo.identify.metrics import score_structure
from kpservo.identify.segment import SegmentConfig
from kpservo.pipeline.chain_servo import chain_success, servo_chain, servo_chain_oracle
from kpservo.sim.chain import ChainConfig, arm_rpr, arm_rrr, random_chain
from kpservo.sim.chain_tracks import ChainTracks, chain_tracks, observe_keypoints
from kpservo.sim.chain_world import ChainWorld

#: chain worlds by name: seed -> ChainConfig (``random`` draws the chain from the seed too)
WORLDS: dict[str, Callable[[int], ChainConfig]] = {
    "arm_rrr": lambda s: arm_rrr(),
    "arm_rpr": lambda s: arm_rpr(),
    "random": random_chain,
}
SERVO_KINDS = ("keypoints", "truth_model", "oracle")


@dataclasses.dataclass(frozen=True)
class ChainRunConfig:
    """Attributes:
    num_frames: identification frames (one command interval apart).
    depth_sigma_rel: keypoint depth noise, relative, along the ray (1 %: 12 mm at 1.2 m).
    pixel_sigma: keypoint image noise, px.
    goal_frames: still frames of the goal scene averaged for the goal.
    servos: which of ``SERVO_KINDS`` to run.
    """

    num_frames: int = 120
    depth_sigma_rel: float = 0.01
    pixel_sigma: float = 0.5
    goal_frames: int = 20
    servos: tuple[str, ...] = SERVO_KINDS

    def __post_init__(self) -> None:
        if self.num_frames < 3 or self.goal_frames < 1:
            raise ValueError(f"num_frames={self.num_frames} (>= 3), goal_frames={self.goal_frames}")
        if self.depth_sigma_rel < 0 or self.pixel_sigma < 0:
            raise ValueError("depth_sigma_rel and pixel_sigma must be >= 0")
        bad = sorted(set(self.servos) - set(SERVO_KINDS))
        if bad:
            raise ValueError(f"servos {bad}: known are {list(SERVO_KINDS)}")


@dataclasses.dataclass
class ChainRun:
    """What ``run_chain`` produced: ``summary`` (JSON-ready: structure, identification, one
    entry per servo kind) beside the tracks and the model (None when identification failed)."""

    config: ChainConfig
    tracks: ChainTracks
    model: ArticulatedModel | None
    summary: dict
    logs: dict  # servo kind -> ServoResult.log (per-step arrays)


def start_and_goal(config: ChainConfig, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The seed's start and goal configurations (middle 80 % of each joint's range)."""
    draw = np.random.default_rng([seed, 0x5E7])
    lo, hi = np.array(config.joint_ranges).T
    n = config.num_joints
    return lo + (hi - lo) * draw.uniform(0.1, 0.9, n), lo + (hi - lo) * draw.uniform(0.1, 0.9, n)


def _servo(kind, model, world, kps, rng, q_start, q_goal, cfg, run_cfg) -> tuple[dict, dict]:
    c = world.config

    def observe():
        return observe_keypoints(c, world.link_poses(), kps, rng,
                                 depth_sigma_rel=run_cfg.depth_sigma_rel,
                                 pixel_sigma=run_cfg.pixel_sigma)  # fmt: skip

    t0 = time.perf_counter()
    try:
        if kind == "oracle":
            world.reset(q_start)
            res = servo_chain_oracle(world, q_goal, cfg)
        else:
            world.reset(q_goal)
            obs = [observe() for _ in range(run_cfg.goal_frames)]
            goal = np.array([o[0] for o in obs]), np.array([o[1] for o in obs])
            world.reset(q_start)
            res = servo_chain(model, world, observe, goal, cfg, dt=c.dt_s)
    except ValueError as e:
        return {"status": f"error: {e}", "converged": False, "strict": False, "cns": False}, {}
    held = res.log.get("joint_measured")
    out = {"status": res.status, "converged": bool(res.converged), "steps": int(res.steps),
           "held_joint_steps": int(np.sum(1 - held)) if held is not None and held.size else 0,
           "events": [[int(k), str(w)] for k, w in res.events[:10]],
           "wall_s": time.perf_counter() - t0}  # fmt: skip
    out.update(chain_success(c, q_start, world.joint_values(), q_goal))
    return out, dict(res.log)


def run_chain(
    config: ChainConfig,
    seed: int,
    run_cfg: ChainRunConfig | None = None,
    servo_cfg: ChainServoConfig | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> ChainRun:
    """Identify ``config``'s chain from seeded excitation tracks and servo it (module
    docstring) -> ChainRun. An identification that raises is recorded (``structure.error``)
    and its ``keypoints`` servo skipped; the other servos still run. ``progress(stage, k, n)``
    is told after each stage (tracks, identification, each servo)."""
    rc = run_cfg or ChainRunConfig()
    stages = 2 + len(rc.servos)
    tell = progress or (lambda *_: None)
    tell("chain run", 0, stages)
    n = config.num_joints
    tr = chain_tracks(config, seed, num_frames=rc.num_frames, depth_sigma_rel=rc.depth_sigma_rel,
                      pixel_sigma=rc.pixel_sigma)  # fmt: skip
    scfg = servo_cfg or ChainServoConfig(
        depth_sigma_rel=rc.depth_sigma_rel, pixel_sigma=rc.pixel_sigma,
        focal_px=config.intrinsics().fx,
    )  # fmt: skip
    tell("chain run", 1, stages)
    q_start, q_goal = start_and_goal(config, seed)
    summary: dict = {"world": config.name, "seed": seed, "num_joints": n,
                     "q_start": q_start.tolist(), "q_goal": q_goal.tolist()}  # fmt: skip
    icfg = ArticulatedConfig(segment=SegmentConfig(depth_sigma_rel=rc.depth_sigma_rel),
                             dt_s=tr.dt_s)  # fmt: skip
    t0 = time.perf_counter()
    try:
        model = identify_articulated(tr.P, tr.visible, tr.U, icfg)
    except ValueError as e:
        model = None
        summary["structure"] = {"exact": False, "error": str(e),
                                "joint_types": list(tr.joint_types)}  # fmt: skip
    ident_s = time.perf_counter() - t0
    tell("chain run", 2, stages)
    if model is not None:
        summary["structure"] = score_structure(model, tr)
        summary["identification"] = {
            "wall_s": ident_s,
            "dims": [{"rotation": j.d_r, "translation": j.d_t} for j in model.joints],
            "M": model.M.tolist(),
            "M_relative_residual": float(model.input_fit.relative_residual),
            "M_cond": float(model.input_fit.cond),
            "valid_frames": int(model.q_valid.sum()),
        }
    else:
        summary["identification"] = {"wall_s": ident_s}
    world = ChainWorld(config)
    kps = tr.keypoints()
    logs: dict = {}
    try:
        for kind in rc.servos:
            if kind == "keypoints" and model is None:
                summary[kind] = {"status": "error: identification failed", "converged": False,
                                 "strict": False, "cns": False}  # fmt: skip
                continue
            m = model_from_truth(world, tr) if kind == "truth_model" else model
            rng = np.random.default_rng([seed, 0x0B5])
            summary[kind], logs[kind] = _servo(kind, m, world, kps, rng, q_start, q_goal, scfg, rc)
            tell("chain run", 3 + rc.servos.index(kind), stages)
    finally:
        world.close()
    return ChainRun(config, tr, model, summary, logs)
