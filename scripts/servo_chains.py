"""Servo every joint of a chain world at keypoint level after identifying it (``chain_servo``).

    python scripts/servo_chains.py --world arm_rrr|arm_rpr|random [--seeds 10] [--first-seed 0]
        [--out results/servo_chains_<world>.json]

Per seed: tracks of an excitation (``sim.chain_tracks.chain_tracks``: 120 frames, 80 surface
points a link with the pedestal, 120 on the ground, 1 % depth noise along the ray, 0.5 px,
self-occlusion; the seed draws the excitation, the points and the noise; ``random`` also draws
the chain), ``identify_articulated`` on them, then a servo on the chain world (``ChainWorld``,
velocity servos) from a random start to a random goal configuration (uniform in the middle
80 % of each joint range, drawn from the seed), observing the same keypoints with the same
noise model at every step (``observe_keypoints``; the goal: 20 frames of the still goal scene).
Three servos from the same start to the same goal, one controller (``ChainServoConfig``):

* ``keypoints``: identified model, estimated q (the method);
* ``truth_model``: the identification a perfect one would give (``control.chain_truth``), q
  estimated from the same keypoints (separates identification from estimation);
* ``oracle``: the world's true joint values and the true map (q̇ = u).

Success on the true link poses (``chain_success``): strict (every link within 2 mm / 0.5° of
its goal pose, at the link box's centre) and CNS's rule (translation error < 10 % of the start
distance, rotation error < 10°). Steps: control steps to the controller's convergence (median
over the converged runs). Every case is written as it finishes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from kpservo.control.chain_servo import ChainServoConfig
from kpservo.control.chain_truth import model_from_truth
from kpservo.identify.articulated import ArticulatedConfig, identify_articulated
from kpservo.identify.segment import SegmentConfig
from kpservo.pipeline.chain_servo import (
    chain_success,
    servo_chain,
    servo_chain_oracle,
)
from kpservo.sim.chain import arm_rpr, arm_rrr, random_chain
from kpservo.sim.chain_tracks import chain_tracks, observe_keypoints
from kpservo.sim.chain_world import ChainWorld

DEPTH_SIGMA_REL = 0.01
PIXEL_SIGMA = 0.5
GOAL_FRAMES = 20
WORLDS = {"arm_rrr": lambda s: arm_rrr(), "arm_rpr": lambda s: arm_rpr(), "random": random_chain}


def _servo(kind, model, world, kps, rng, q_start, q_goal, cfg) -> dict:
    c = world.config

    def observe():
        return observe_keypoints(c, world.link_poses(), kps, rng, depth_sigma_rel=DEPTH_SIGMA_REL,
                                 pixel_sigma=PIXEL_SIGMA)  # fmt: skip

    t0 = time.perf_counter()
    try:
        if kind == "oracle":
            world.reset(q_start)
            res = servo_chain_oracle(world, q_goal, cfg)
        else:
            world.reset(q_goal)
            obs = [observe() for _ in range(GOAL_FRAMES)]
            goal = np.array([o[0] for o in obs]), np.array([o[1] for o in obs])
            world.reset(q_start)
            res = servo_chain(model, world, observe, goal, cfg, dt=c.dt_s)
    except ValueError as e:
        return {"status": f"error: {e}", "converged": False, "strict": False, "cns": False}
    out = {"status": res.status, "converged": res.converged, "steps": int(res.steps),
           "held_joint_steps": int(np.sum(1 - res.log["joint_measured"]))
           if "joint_measured" in res.log and res.log["joint_measured"].size else 0,
           "events": [list(e) for e in res.events[:10]],
           "wall_s": time.perf_counter() - t0}  # fmt: skip
    out.update(chain_success(c, q_start, world.joint_values(), q_goal))
    return out


def run_case(config, seed: int) -> dict:
    n = config.num_joints
    tr = chain_tracks(config, seed, depth_sigma_rel=DEPTH_SIGMA_REL, pixel_sigma=PIXEL_SIGMA)
    world = ChainWorld(config)
    case = {"name": config.name, "seed": seed, "joint_types": list(config.joint_types)}
    cfg = ChainServoConfig(depth_sigma_rel=DEPTH_SIGMA_REL, pixel_sigma=PIXEL_SIGMA,
                           focal_px=config.intrinsics().fx)  # fmt: skip
    draw = np.random.default_rng([seed, 0x5E7])
    lo, hi = np.array(config.joint_ranges).T
    q_start = lo + (hi - lo) * draw.uniform(0.1, 0.9, n)
    q_goal = lo + (hi - lo) * draw.uniform(0.1, 0.9, n)
    case["q_start"], case["q_goal"] = q_start.tolist(), q_goal.tolist()
    t0 = time.perf_counter()
    icfg = ArticulatedConfig(segment=SegmentConfig(depth_sigma_rel=DEPTH_SIGMA_REL), dt_s=tr.dt_s)
    try:
        model = identify_articulated(tr.P, tr.visible, tr.U, icfg)
        case["found_types"] = [j.joint_type for j in model.joints]
        case["structure_ok"] = sorted(case["found_types"]) == sorted(config.joint_types) and (
            model.segmentation.num_groups == n + 1
        )
    except ValueError as e:
        model = None
        case["identify_error"], case["structure_ok"] = str(e), False
    case["identify_s"] = time.perf_counter() - t0
    kps = tr.keypoints()
    for kind, m in (("keypoints", model), ("truth_model", model_from_truth(world, tr)),
                    ("oracle", None)):  # fmt: skip
        if kind == "keypoints" and m is None:
            case[kind] = {"status": "error: identification failed", "converged": False,
                          "strict": False, "cns": False}  # fmt: skip
            continue
        rng = np.random.default_rng([seed, 0x0B5])
        case[kind] = _servo(kind, m, world, kps, rng, q_start, q_goal, cfg)
    world.close()
    return case


def _summary(cases: list[dict]) -> dict:
    out = {"cases": len(cases), "structure_ok": sum(c["structure_ok"] for c in cases)}
    for kind in ("keypoints", "truth_model", "oracle"):
        runs = [c[kind] for c in cases]
        steps = [r["steps"] for r in runs if r["converged"]]
        out[kind] = {
            "converged": sum(r["converged"] for r in runs),
            "strict": sum(r["strict"] for r in runs),
            "cns": sum(r["cns"] for r in runs),
            "median_steps": float(np.median(steps)) if steps else None,
            "median_max_err_t_mm": _med([max(r["err_t_mm"]) for r in runs if "err_t_mm" in r]),
            "median_max_err_r_deg": _med([max(r["err_r_deg"]) for r in runs if "err_r_deg" in r]),
        }
    return out


def _med(v):
    return float(np.median(v)) if v else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", choices=sorted(WORLDS), default="arm_rrr")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out_path = args.out or Path(f"results/servo_chains_{args.world}.json")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out = {"world": args.world, "depth_sigma_rel": DEPTH_SIGMA_REL, "pixel_sigma": PIXEL_SIGMA,
           "goal_frames": GOAL_FRAMES, "config": dataclasses.asdict(ChainServoConfig()),
           "cases": []}  # fmt: skip
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        c = run_case(WORLDS[args.world](seed), seed)
        out["cases"].append(c)
        out["summary"] = _summary(out["cases"])
        out_path.write_text(json.dumps(out, indent=1))
        k, t, o = c["keypoints"], c["truth_model"], c["oracle"]
        print(f"seed {seed}: structure {c['structure_ok']} {c.get('found_types')} | keypoints "
              f"{k['status']} {k.get('steps')} strict {k['strict']} cns {k['cns']} | truth "
              f"model {t['status']} {t.get('steps')} {t['strict']} | oracle {o['status']} "
              f"{o.get('steps')} {o['strict']}", flush=True)  # fmt: skip
    _table(out["summary"])


def _table(s: dict) -> None:
    print(f"{s['cases']} cases, structure ok {s['structure_ok']}")
    head = ("servo", "conv", "strict", "cns", "steps", "mm", "deg")
    print(f"{head[0]:12s} " + " ".join(f"{h:>6s}" for h in head[1:]))
    for kind in ("keypoints", "truth_model", "oracle"):
        r = s[kind]
        fmt = lambda v, f: "—" if v is None else format(v, f)  # noqa: E731
        print(f"{kind:12s} {r['converged']:>5d} {r['strict']:>6d} {r['cns']:>4d} "
              f"{fmt(r['median_steps'], '6.0f')} {fmt(r['median_max_err_t_mm'], '6.2f')} "
              f"{fmt(r['median_max_err_r_deg'], '6.2f')}")  # fmt: skip


if __name__ == "__main__":
    main()
