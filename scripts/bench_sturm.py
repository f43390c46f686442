"""The Sturm-style baseline on the serial-chain worlds: structure accuracy over random chains.

    python scripts/bench_sturm.py [--seeds 20] [--frames 100] [--out results/bench_sturm.json]

Each seed's ``random_chain`` world (kpservo.sim.chain_world) is driven through its joint
ranges by velocity commands (sinusoids per joint, 90 % of each range); its ground-truth link
poses (camera frame) get noise (position σ 3 mm, orientation σ 0.01 rad, 2 % of the frames
of each link replaced by a random pose), and ``identify.sturm.learn_kinematic_tree`` (root =
the base) learns the tree. A chain counts as correct when the tree's edges are the chain's
and every joint type is right; axis errors (degrees, sign ignored) and revolute axis-line
distances (metres) are against ``ChainWorld.joint_axes_cam`` at frame 0.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from kpservo.identify import sturm
from kpservo.identify.metrics import axis_angle_error_deg, line_distance
from kpservo.identify.synthetic import random_rotation, rodrigues
from kpservo.sim.chain import random_chain
from kpservo.sim.chain_world import ChainWorld


def trajectories(world: ChainWorld, frames: int, rng: np.random.Generator):
    lo, hi = world.joint_range.T
    mid, half = (lo + hi) / 2, 0.45 * (hi - lo)
    s = np.arange(frames + 1) / frames
    freq = rng.uniform(0.7, 2.0, world.num_inputs)
    phase = rng.uniform(0, 2 * np.pi, world.num_inputs)
    q = mid + half * np.sin(2 * np.pi * freq * s[:, None] + phase)
    world.reset(q[0])
    axes = world.joint_axes_cam()
    R, t = [], []
    for k in range(frames):
        poses = world.link_poses()
        R.append([p.R for p in poses])
        t.append([p.t for p in poses])
        world.step((q[k + 1] - world.joint_values()) / world.config.dt_s)
    return np.array(R).swapaxes(0, 1), np.array(t).swapaxes(0, 1), axes


def corrupt(R, t, rng, sp=0.003, so=0.01, outliers=0.02):
    R, t = R.copy(), t + rng.normal(scale=sp, size=t.shape)
    for p in range(1, R.shape[0]):  # the base is static but observed too
        for k in range(R.shape[1]):
            R[p, k] = rodrigues(rng.normal(scale=so, size=3)) @ R[p, k]
            if rng.random() < outliers:
                R[p, k] = random_rotation(rng)
                t[p, k] += rng.normal(scale=0.1, size=3)
    R[0] = np.einsum("kij,kjl->kil", [rodrigues(rng.normal(scale=so, size=3)) for _ in R[0]], R[0])
    return R, t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--out", type=Path, default=Path("results/bench_sturm.json"))
    args = ap.parse_args()
    rows = []
    for seed in range(args.seeds):
        config = random_chain(seed)
        rng = np.random.default_rng([seed, 0x57B])
        with ChainWorld(config) as world:
            R, t, (dirs, points) = trajectories(world, args.frames, rng)
        R, t = corrupt(R, t, rng)
        t0 = time.perf_counter()
        tree = sturm.learn_kinematic_tree(R, t, root=0)
        wall = time.perf_counter() - t0
        edges = {(e.parent, e.child): e for e in tree.edges}
        true_edges = {(i - 1, i) for i in range(1, config.num_joints + 1)}
        structure_ok = set(edges) == true_edges
        joints = []
        for i in range(1, config.num_joints + 1):
            e = edges.get((i - 1, i))
            truth = config.joint_types[i - 1]
            row = {"joint": i, "true_type": truth, "type": None if e is None else e.joint_type}
            if e is not None and e.joint_type != "rigid":
                row["axis_error_deg"] = axis_angle_error_deg(e.axis_cam, dirs[i - 1])
                if truth == e.joint_type == "revolute":
                    row["line_distance_m"] = line_distance(
                        e.point_cam, e.axis_cam, points[i - 1], dirs[i - 1]
                    )
            joints.append(row)
        types_ok = all(j["type"] == j["true_type"] for j in joints)
        rows.append({
            "seed": seed, "num_joints": config.num_joints, "joint_types": config.joint_types,
            "structure_ok": structure_ok, "types_ok": types_ok,
            "correct": structure_ok and types_ok, "joints": joints, "wall_s": wall,
        })  # fmt: skip
        print(f"seed {seed:2d} {'-'.join(t[0] for t in config.joint_types):8s} "
              f"structure {'ok ' if structure_ok else 'BAD'} types {'ok ' if types_ok else 'BAD'} "
              f"axis err {[round(j.get('axis_error_deg', np.nan), 2) for j in joints]} "
              f"{wall:.1f} s")  # fmt: skip
    ax = [j["axis_error_deg"] for r in rows for j in r["joints"] if "axis_error_deg" in j]
    ld = [j["line_distance_m"] for r in rows for j in r["joints"] if "line_distance_m" in j]
    out = {
        "case": f"random_chain seeds 0..{args.seeds - 1}, {args.frames} frames, GT link poses "
        "+ N(0, 3 mm) position, N(0, 0.01 rad) orientation, 2 % random-pose outliers",
        "structure_accuracy": float(np.mean([r["structure_ok"] for r in rows])),
        "correct_fraction": float(np.mean([r["correct"] for r in rows])),
        "axis_error_deg_median": float(np.median(ax)) if ax else None,
        "axis_error_deg_max": float(np.max(ax)) if ax else None,
        "line_distance_m_median": float(np.median(ld)) if ld else None,
        "line_distance_m_max": float(np.max(ld)) if ld else None,
        "rows": rows,
    }
    print(f"structure {out['structure_accuracy']:.2f}, structure+types "
          f"{out['correct_fraction']:.2f}, axis error median {out['axis_error_deg_median']} deg, "
          f"line distance median {out['line_distance_m_median']} m")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
