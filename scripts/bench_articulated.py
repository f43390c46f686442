"""Identification for N links (``identify.articulated``) on the chain worlds, at keypoint level.

    python scripts/bench_articulated.py [--seeds 20] [--sets arm_rrr arm_rpr random]
        [--out results/bench_articulated.json] [--no-sturm]
    python scripts/bench_articulated.py --merge results/bench_articulated_*.json

Sets: ``arm_rrr`` and ``arm_rpr`` (seed varies the excitation, the points and the noise) and
``random`` (``random_chain(seed)``, seed also varies the chain). Tracks from
``sim.chain_tracks.chain_tracks`` (120 frames, 80 surface points a link with the pedestal,
120 on the ground; 1 % depth noise along the ray, 0.5 px; self-occlusion). Per set: structure
exact (groups, tree and joint types right), median axis-angle error (deg, edges that are true
joints of the right type), median axis-line distance (mm, revolute), median ARI of the groups,
the Sturm et al. baseline's structure accuracy on the same group poses, and the median error of
M against the true map (q̇ = u up to the axis sign; exact structures only). Every case is
written as it finishes, so a partial run leaves its results.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from kpservo.identify.articulated import ArticulatedConfig, identify_articulated
from kpservo.identify.metrics import match_groups, score_structure, structure_ok
from kpservo.identify.segment import SegmentConfig
from kpservo.identify.sturm import SturmConfig, learn_kinematic_tree
from kpservo.sim.chain import arm_rpr, arm_rrr, random_chain
from kpservo.sim.chain_tracks import chain_tracks

DEPTH_SIGMA_REL = 0.01


def run_case(config, seed: int, sturm: bool = True) -> dict:
    tr = chain_tracks(config, seed, depth_sigma_rel=DEPTH_SIGMA_REL)
    n = config.num_joints
    cfg = ArticulatedConfig(segment=SegmentConfig(depth_sigma_rel=DEPTH_SIGMA_REL), dt_s=tr.dt_s)
    t0 = time.perf_counter()
    try:
        model = identify_articulated(tr.P, tr.visible, tr.U, cfg)
    except ValueError as e:
        return {"name": config.name, "seed": seed, "error": str(e), "exact": False}
    wall = time.perf_counter() - t0
    seg = model.segmentation
    st = score_structure(model, tr)
    t1 = time.perf_counter()
    sturm_exact = False
    if sturm and seg.num_groups >= 2:
        sturm_cfg = SturmConfig(sigma_pos_m=0.01, sigma_rot_rad=0.05)
        tree = learn_kinematic_tree(seg.R, seg.t, seg.pose_ok, root=0, config=sturm_cfg)
        s_link = match_groups(tr.labels, seg.labels, np.arange(seg.num_groups))
        s_edges = [(e.parent, e.child, e.joint_type) for e in tree.edges]
        sturm_exact = structure_ok(s_edges, s_link, n, tr.joint_types)[2]
    return {
        "name": config.name,
        "seed": seed,
        "num_joints": n,
        "joint_types": list(tr.joint_types),
        "found_types": st["found_types"],
        "num_groups": st["num_groups"],
        "groups_ok": st["groups_ok"],
        "tree_ok": st["tree_ok"],
        "exact": st["exact"],
        "ari": st["ari"],
        "axis_err_deg": [e for e in st["axis_angle_error_deg"] if e is not None],
        "line_dist_mm": [1e3 * d for d in st["axis_line_distance_m"] if d is not None],
        "M_max_abs_err": st["M_max_abs_err"],
        "sturm_exact": bool(sturm_exact),
        "visible_fraction": float(tr.visible.mean()),
        "wall_s": wall,
        "sturm_wall_s": time.perf_counter() - t1,
    }


def _summary(cases: list[dict]) -> dict:
    def med(key):
        vals = [v for c in cases for v in c.get(key, [])]
        return float(np.median(vals)) if vals else None

    m_err = [c["M_max_abs_err"] for c in cases if c.get("M_max_abs_err") is not None]
    return {
        "cases": len(cases),
        "structure_exact": sum(c["exact"] for c in cases),
        "groups_ok": sum(c.get("groups_ok", False) for c in cases),
        "median_axis_err_deg": med("axis_err_deg"),
        "median_line_dist_mm": med("line_dist_mm"),
        "median_ari": float(np.median([c["ari"] for c in cases if "ari" in c])) if cases else None,
        "min_ari": float(np.min([c["ari"] for c in cases if "ari" in c])) if cases else None,
        "sturm_structure_exact": sum(c.get("sturm_exact", False) for c in cases),
        "median_M_max_abs_err": float(np.median(m_err)) if m_err else None,
        "errors": sum("error" in c for c in cases),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--sets", nargs="+", default=["arm_rrr", "arm_rpr", "random"])
    ap.add_argument("--out", type=Path, default=Path("results/bench_articulated.json"))
    ap.add_argument("--merge", nargs="+", type=Path, help="combine earlier outputs into --out")
    ap.add_argument("--no-sturm", action="store_true", help="skip the Sturm et al. baseline")
    args = ap.parse_args()
    if args.merge:
        out = {"sets": {}}
        for f in args.merge:
            part = json.loads(f.read_text())
            out = {**part, "sets": {**out["sets"], **part["sets"]}}
        args.out.write_text(json.dumps(out, indent=1))
        _table(out)
        return
    make = {"arm_rrr": lambda s: arm_rrr(), "arm_rpr": lambda s: arm_rpr(), "random": random_chain}
    out = {"depth_sigma_rel": DEPTH_SIGMA_REL, "pixel_sigma": 0.5, "frames": 120, "sets": {}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for name in args.sets:
        cases = []
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            c = run_case(make[name](seed), seed, sturm=not args.no_sturm)
            cases.append(c)
            out["sets"][name] = {"summary": _summary(cases), "cases": cases}
            args.out.write_text(json.dumps(out, indent=1))
            print(f"{name} seed {seed}: exact {c['exact']} sturm {c.get('sturm_exact')} "
                  f"ARI {c.get('ari', float('nan')):.2f} types {c.get('found_types')} "
                  f"{c.get('error', '')}", flush=True)  # fmt: skip
    _table(out)


def _table(out: dict) -> None:
    print(f"{'set':10s} {'exact':>6s} {'sturm':>6s} {'axis°':>6s} {'line mm':>8s} {'ARI':>5s}")
    for name, s in out["sets"].items():
        s = s["summary"]
        fmt = lambda v, f: "—" if v is None else format(v, f)  # noqa: E731
        print(f"{name:10s} {s['structure_exact']:>3d}/{s['cases']:<2d} "
              f"{s['sturm_structure_exact']:>3d}/{s['cases']:<2d} "
              f"{fmt(s['median_axis_err_deg'], '6.2f')} {fmt(s['median_line_dist_mm'], '8.1f')} "
              f"{fmt(s['median_ari'], '5.2f')}")  # fmt: skip


if __name__ == "__main__":
    main()
