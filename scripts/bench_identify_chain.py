"""Time the identification of a three-link chain: 120 frames, about 300 keypoints (CPU).

    python scripts/bench_identify_chain.py [--repeats 3] [--points-per-link 100]
        [--out results/bench_identify_chain.json]

Tracks of ``arm_rrr`` (``sim.chain_tracks``, seed 0, 1 % depth noise, 0.5 px, self-occlusion).
Median wall time over repeats after one warm-up call (which compiles the JAX kernels) of

* ours: ``identify_articulated`` end to end (segmentation, splits, tree, joints fitted over all
  frames, M), and of its segmentation alone (``segment_rigid_groups``);
* the baseline, measured in the same run on the same tracks: the Sturm et al. (2011) pipeline as
  ``scripts/bench_articulated.py`` runs it (our segmentation, then ``learn_kinematic_tree`` on
  the groups' poses),

with the ratio ours / baseline, the structure found (exact or not), the machine's load average
and core count. The acceptance asks for ≤ 5 s for ours.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

from kpservo.identify.articulated import ArticulatedConfig, identify_articulated
from kpservo.identify.metrics import score_structure
from kpservo.identify.segment import SegmentConfig, segment_rigid_groups
from kpservo.identify.sturm import SturmConfig, learn_kinematic_tree
from kpservo.sim.chain import arm_rrr
from kpservo.sim.chain_tracks import chain_tracks
from kpservo.timing import median_time

DEPTH_SIGMA_REL = 0.01


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--points-per-link", type=int, default=100)
    ap.add_argument("--out", type=Path, default=Path("results/bench_identify_chain.json"))
    args = ap.parse_args()
    tr = chain_tracks(
        arm_rrr(), args.seed, points_per_link=args.points_per_link, depth_sigma_rel=DEPTH_SIGMA_REL
    )
    T, K = tr.visible.shape
    seg_cfg = SegmentConfig(depth_sigma_rel=DEPTH_SIGMA_REL)
    cfg = ArticulatedConfig(segment=seg_cfg, dt_s=tr.dt_s)
    sturm_cfg = SturmConfig(sigma_pos_m=0.01, sigma_rot_rad=0.05)
    load_before = os.getloadavg()

    def baseline():
        seg = segment_rigid_groups(tr.P, tr.visible, seg_cfg)
        return learn_kinematic_tree(seg.R, seg.t, seg.pose_ok, root=0, config=sturm_cfg)

    ours_s, ours_times = median_time(
        lambda: identify_articulated(tr.P, tr.visible, tr.U, cfg), args.repeats
    )
    seg_s, seg_times = median_time(
        lambda: segment_rigid_groups(tr.P, tr.visible, seg_cfg), args.repeats
    )
    base_s, base_times = median_time(baseline, args.repeats)
    st = score_structure(identify_articulated(tr.P, tr.visible, tr.U, cfg), tr)
    out = {
        "case": f"arm_rrr seed {args.seed}: {T} frames x {K} keypoints, 1 % depth noise, 0.5 px",
        "ours_median_s": ours_s,
        "ours_times_s": ours_times,
        "segmentation_median_s": seg_s,
        "segmentation_times_s": seg_times,
        "baseline": "Sturm et al. pipeline: our segmentation + learn_kinematic_tree",
        "baseline_median_s": base_s,
        "baseline_times_s": base_times,
        "ratio_ours_to_baseline": ours_s / base_s,
        "acceptance_s": 5.0,
        "structure_exact": bool(st["exact"]),
        "found_types": st["found_types"],
        "ari": st["ari"],
        "load_avg_before": load_before,
        "load_avg_after": os.getloadavg(),
        "cpu_count": os.cpu_count(),
        "machine": platform.platform(),
    }
    print(f"identify {T}x{K}: ours {ours_s:.2f} s (segmentation {seg_s:.2f} s), baseline "
          f"{base_s:.2f} s, ratio {out['ratio_ours_to_baseline']:.2f}; limit 5 s; exact "
          f"{st['exact']} {st['found_types']}; load {load_before[0]:.1f} -> "
          f"{out['load_avg_after'][0]:.1f} on {os.cpu_count()} cores")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
